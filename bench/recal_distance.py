"""Distance-aware calibration study (docs/decisions.md, "Distance-aware calibration (session 7,
varcal)"): fit every kind once per bed and dump what any variance-correction rule needs, so the
rules can be compared on the same fits without refitting:

* per held-out design ("recording", "edge"; dfsb.calibration): z = (y - mean) / sqrt(latent +
  noise) of each held-out window under the GP conditioned on the rest, its distance d to the
  conditioning windows (``calibration.nn_distance`` on ``window_features``), latent / noise;
* per test window (test beds: the bed's test file; ``--inregion``: D_sin and D_trw of the study's
  quick data, trained on D_sin): y, mean, variance with c = 1, d to all training windows,
  latent / noise;
* the model's single scale c and the wall time of the fit and of the distances.

    python bench/recal_distance.py --out DIR --beds arm3-tau1,arm3-tau2 [--kinds ...] [--quick] [--seed S]
    python bench/recal_distance.py --out DIR --inregion --seeds 0-4

Writes DIR/<bed>__<kind>.npz (in region: inregion-s<seed>__<kind>.npz with tests D_sin, D_trw).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recal_inregion import seeds_arg  # noqa: E402  (the in-region study's --seeds parser)

from dfsb import calibration as cal  # noqa: E402
from dfsb.evaluation import scoring_first_step  # noqa: E402
from dfsb.model import DynamicsModel  # noqa: E402
from dfsb.physics import PHYSICS_KINDS  # noqa: E402


# ------------------------------------------------- distance to the data (studied, not adopted: docs/decisions.md)
def window_features(X, layout: dict, positions, inputs=(), periodic=()) -> np.ndarray:
    """Model-agnostic features of history windows X (rows, in a model's layout): per position its
    newest sample (a periodic one as cos and sin), first and second difference of the newest
    samples (velocity and acceleration, up to dt); per input its newest sample."""
    X = X.cpu().numpy() if torch.is_tensor(X) else np.asarray(X, dtype=np.float64)
    cols = []
    for p in positions:
        s = layout[p].start
        q0, q1, q2 = X[:, s], X[:, s + 1], X[:, s + 2]
        if p in periodic:
            cols += [np.cos(q0), np.sin(q0)]
        else:
            cols.append(q0)
        cols += [q0 - q1, q0 - 2 * q1 + q2]
    for u in inputs:
        cols.append(X[:, layout[u].start])
    return np.stack(cols, axis=1)


def feature_scale(F: np.ndarray) -> np.ndarray:
    """Per feature the spread of the training windows' features (std; 1 where constant)."""
    sd = np.std(F, axis=0)
    return np.where(sd > 0, sd, 1.0)


def nn_distance(Q: np.ndarray, R: np.ndarray, scale: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Per row of Q the distance to the nearest row of R, features divided by ``scale``, as an
    RMS over features (1: one training spread per feature); batched torch.cdist."""
    Qt = torch.as_tensor(Q / scale, dtype=torch.float64)
    Rt = torch.as_tensor(R / scale, dtype=torch.float64)
    out = [torch.cdist(q, Rt).min(dim=1).values for q in torch.split(Qt, chunk)]
    return (torch.cat(out) / math.sqrt(Q.shape[1])).numpy()


def dump(model: DynamicsModel, train, tests: dict, max_points: int, path: Path, fit_s: float) -> None:
    gp = model.gp
    w = model.windows(train, max_points=max_points)
    assert torch.allclose(model.prepare(w.X), gp.X), "training windows differ from the GP's"
    origin, span = w.origin, model.spec.first_step + 2
    t0 = time.perf_counter()
    F = window_features(gp.X, model.layout, model.spec.positions, model.spec.inputs,
                            model.config.periodic)
    scale = feature_scale(F)
    out = {"c": model.calibration.scale, "fit_s": fit_s}
    newest = [model.layout[p].start for p in model.spec.positions]
    noise = gp.noise_var * float(gp.y_scale) ** 2
    designs = {"recording": cal.holdout_folds(origin, span)[0],
               "edge": cal.edge_folds(gp.X.cpu().numpy(), origin, newest, span)[0]}
    with torch.no_grad():
        for name, folds in designs.items():
            z, d, r = [], [], []
            for held, cond in folds:
                sub = gp.conditioned_on(cond)
                idx = torch.as_tensor(held, dtype=torch.long)
                mean, latent = sub.predict(gp.X[idx])
                y = gp.y[idx] * gp.y_scale + gp.y_mean
                var = latent + noise
                z.append(((y - mean) / var.sqrt()).numpy())
                d.append(nn_distance(F[held], F[cond], scale))
                r.append((latent / noise).numpy())
            if z:
                out[f"{name}__z"], out[f"{name}__d"], out[f"{name}__r"] = map(np.concatenate, (z, d, r))
        out["held_s"] = time.perf_counter() - t0
        for tname, traj in tests.items():
            t1 = time.perf_counter()
            wt = model.windows([traj], max_points=None)
            keep = wt.origin[:, 1] >= scoring_first_step(model)
            Xt = model.prepare(wt.X[keep])
            mean, latent = gp.predict(Xt)
            Ft = window_features(Xt, model.layout, model.spec.positions, model.spec.inputs,
                                     model.config.periodic)
            t2 = time.perf_counter()
            out[f"test_{tname}__d"] = nn_distance(Ft, F, scale)
            out[f"test_{tname}__dist_s"] = time.perf_counter() - t2
            out[f"test_{tname}__predict_s"] = t2 - t1
            out[f"test_{tname}__y"] = wt.y[keep]
            out[f"test_{tname}__mean"] = mean.numpy()
            out[f"test_{tname}__var"] = latent.numpy() + noise
            out[f"test_{tname}__r"] = (latent / noise).numpy()
    np.savez_compressed(path, **out)


def bed_parser(description: str, kinds: str) -> argparse.ArgumentParser:
    """The test-bed studies' common options: --out, --beds (the arm's three), --kinds, --quick,
    --seed (also bench/recal_posture.py)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--beds", default="arm3-tau1,arm3-tau2,arm3-tau3")
    ap.add_argument("--kinds", default=kinds)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    return ap


def main(argv=None) -> int:
    ap = bed_parser(__doc__.splitlines()[0], "der,np,pi,sp")
    ap.add_argument("--inregion", action="store_true")
    ap.add_argument("--seeds", type=seeds_arg, default=[0])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    kinds = args.kinds.split(",")
    if args.inregion:
        from dfsb import experiments as ex
        from dfsb.plant import standard_datasets
        settings = ex.StudySettings.for_mode(quick=True)
        for seed in args.seeds:
            data = standard_datasets(seed, quick=True)
            for kind in kinds:
                t0 = time.perf_counter()
                model = ex.fit_model(kind, [data["train"]], data["train"].dt, settings, seed, lags=10)
                fit_s = time.perf_counter() - t0
                dump(model, [data["train"]], {"D_sin": data["D_sin"], "D_trw": data["D_trw"]},
                     settings.max_points, args.out / f"inregion-s{seed}__{kind}.npz", fit_s)
                print(f"inregion s{seed} {kind} {fit_s:.1f} s", file=sys.stderr, flush=True)
        return 0
    from dfsb.testbeds import make_bed
    max_points, max_iter = (500, 80) if args.quick else (1000, 200)
    for name in args.beds.split(","):
        bed = make_bed(name, seed=args.seed, quick=args.quick)
        for kind in kinds:
            t0 = time.perf_counter()
            model = DynamicsModel.create(kind, bed.spec, bed.dt,
                                         physics=bed.physics if kind in PHYSICS_KINDS else None,
                                         periodic=bed.periodic)
            model.fit(bed.train, max_points=max_points, max_iter=max_iter, seed=args.seed)
            fit_s = time.perf_counter() - t0
            dump(model, bed.train, {"test": bed.test}, max_points, args.out / f"{name}__{kind}.npz", fit_s)
            print(f"{name} {kind} {fit_s:.1f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
