"""The held-out calibration on EMPS with the sparse engine (128 inducing windows, 5000 windows)
and the exact sp for comparison: fit and calibration CPU time, coverage and NLPD with c and c = 1.

    python bench/recal_sparse_emps.py > out.jsonl      (EMPS data: $DFSB_EMPS or ../shared/data/emps)
"""
import time, warnings, json, torch
from dfsb.testbeds import make_bed
from dfsb.model import DynamicsModel
from dfsb.evaluation import one_step_scores
torch.set_num_threads(1)
bed = make_bed("emps")
for kind, sparse, mp in (("sp", 128, 5000), ("np", 128, 5000), ("sp", 0, 1000)):
    m = DynamicsModel.create(kind, bed.spec, bed.dt, physics=bed.physics if kind != "np" else None, sparse=sparse)
    w = m.windows(bed.train, max_points=mp)
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fit_windows(w.X, w.y, max_iter=80 if sparse else 200)
    t1 = time.process_time()
    c = m.calibrate(w.origin)
    t2 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = one_step_scores(m, bed.test); r = one_step_scores(m, bed.test, calibrated=False)
    print(json.dumps({"kind": kind, "sparse": sparse, "windows": mp, "fit_cpu_s": t1 - t0, "calibrate_cpu_s": t2 - t1,
                      "nrmse": s["nrmse"], "cov_c1": r["coverage_2sigma"], "cov": s["coverage_2sigma"],
                      "nlpd_c1": r["nlpd"], "nlpd": s["nlpd"], "c": c.scale,
                      "by_fold": {k: round(v["raw"], 3) for k, v in c.by_fold.items()}}), flush=True)
