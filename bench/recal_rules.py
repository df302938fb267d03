"""The held-out calibration's rules compared on one fit per kind (docs/decisions.md, "Held-out
calibration (session 6, recal)"): the recording and the edge design, each with the 95 % quantile
and the rms rule, the test file's coverage and NLPD under each c (the means are the same).

    python bench/recal_rules.py --beds arm3-tau1,arm3-tau2,arm3-tau3 [--quick] [--seed S] > out.jsonl
    python bench/recal_rules.py --beds study     # the study's quick D_sin fit, D_sin/D_trw tests
"""
import json, warnings, argparse
import numpy as np, torch
from dfsb import calibration as cal
from dfsb.testbeds import make_bed, Bed
from dfsb.model import DynamicsModel
from dfsb.physics import PHYSICS_KINDS
from dfsb.evaluation import scoring_first_step
from dfsb import experiments as ex
from dfsb.plant import standard_datasets
from dfsb.metrics import coverage, nlpd

ap = argparse.ArgumentParser()
ap.add_argument("--beds"); ap.add_argument("--kinds", default="der,np,pi,sp")
ap.add_argument("--quick", action="store_true"); ap.add_argument("--seed", type=int, default=0)
a = ap.parse_args()
torch.set_num_threads(1)
for name in a.beds.split(","):
    if name.startswith("study"):
        d = standard_datasets(a.seed, quick=True)
        bed = Bed("study", ex.furuta_spec(10), [d["train"]], d["D_sin"], ex.furuta_physics(), periodic=("theta",))
        tests = {"D_sin": d["D_sin"], "D_trw": d["D_trw"]}
        mp, mi = 800, 80
    else:
        bed = make_bed(name, seed=a.seed, quick=a.quick); tests = {"test": bed.test}
        mp, mi = (500, 80) if a.quick else (1000, 200)
    for kind in a.kinds.split(","):
        model = DynamicsModel.create(kind, bed.spec, bed.dt, physics=bed.physics if kind in PHYSICS_KINDS else None, periodic=bed.periodic)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            w = model.windows(bed.train, max_points=mp)
            model.fit_windows(w.X, w.y, max_iter=mi, seed=a.seed)
        gp, span = model.gp, model.spec.first_step + 2
        Xp = model.prepare(w.X).numpy()
        cols = [model.layout[p].start for p in model.spec.positions]
        rules = {}
        for fname, (folds, how) in {"recording": cal.holdout_folds(w.origin, span),
                                    "edge": cal.edge_folds(Xp, w.origin, cols, span)}.items():
            z = cal.held_out_z(gp, folds)
            rules[fname + "/q95"] = max(1, cal.scale_from_z(z))
            rules[fname + "/rms"] = max(1, cal.scale_from_z(z, "rms"))
            rules[fname + "/q95raw"] = cal.scale_from_z(z)
        for tname, tr in tests.items():
            wt = model.windows([tr], max_points=None)
            keep = wt.origin[:, 1] >= scoring_first_step(model)
            m, v = model.predictive(wt.X[keep], calibrated=False)
            y = wt.y[keep]
            row = {"bed": name, "seed": a.seed, "quick": a.quick, "kind": kind, "test": tname,
                   "nrmse": float(np.sqrt(np.mean((y - m) ** 2)) / np.std(y)), "cov_c1": coverage(m, v, y), "nlpd_c1": nlpd(m, v, y)}
            for r, c in rules.items():
                if r.endswith("raw"):
                    row[r] = c; continue
                row["c_" + r] = c; row["cov_" + r] = coverage(m, c * c * v, y); row["nlpd_" + r] = nlpd(m, c * c * v, y)
            print(json.dumps(row), flush=True)
