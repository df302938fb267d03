"""Where the furuta-whirl bed's one-step errors lie (docs/testbeds.md, "The reference as prior mean
(session 11, cvmean)"): the test windows grouped by whether theta_k (wrapped into [-pi, pi), as the
models read it) and Delta theta_k = theta_k - theta_{k-1} lie inside the training windows' range;
per group and kind the share of the squared error, the RMSE against the constant-velocity
reference's, and the least-squares line prediction ~ a Delta theta_k + b (the truth's a is ~1).

    python examples/testbeds.py --quick --beds furuta-whirl --kinds der,np,pi,sp --out DIR
    python bench/whirl_errors.py DIR [--seed 0] [--full]

Reads DIR/predictions_furuta-whirl.npz (KIND__y, KIND__mean) and rebuilds the bed's windows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from dfsb.evaluation import scoring_first_step
from dfsb.model import DynamicsModel
from dfsb.testbeds import make_bed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full", action="store_true", help="the full bed (default: --quick's)")
    args = ap.parse_args(argv)
    bed = make_bed("furuta-whirl", seed=args.seed, quick=not args.full)
    P = np.load(args.dir / "predictions_furuta-whirl.npz")
    kinds = sorted({k.split("__")[0] for k in P.files})
    m = DynamicsModel.create("np", bed.spec, bed.dt, periodic=bed.periodic)
    s = m.layout["theta"].start

    def angles(trajs, keep=None):
        w = m.windows(trajs, max_points=None)
        X = m.prepare(w.X if keep is None else w.X[keep(w)]).numpy()
        return X[:, s], X[:, s] - X[:, s + 1]
    th, dth = angles([bed.test], lambda w: w.origin[:, 1] >= scoring_first_step(m))
    tht, dtht = angles(bed.train)
    y = P[f"{kinds[0]}__y"]
    out_th = (th < tht.min()) | (th > tht.max())
    out_v = (dth < dtht.min()) | (dth > dtht.max())
    groups = {"inside": ~out_th & ~out_v, "theta_k outside": out_th & ~out_v,
              "Delta theta_k outside": ~out_th & out_v, "both outside": out_th & out_v}
    sse = {k: np.sum((P[f"{k}__mean"] - y) ** 2) for k in kinds}
    print(f"training range: theta [{tht.min():.3f}, {tht.max():.3f}] rad, Delta theta "
          f"[{dtht.min():.4f}, {dtht.max():.4f}] rad per step")
    print("| windows | n | " + " | ".join(f"{k}: share of SSE · RMSE · slope a" for k in kinds)
          + " | reference RMSE | truth's slope a |")
    print("| --- " * (len(kinds) + 4) + "|")
    for name, g in groups.items():
        if g.sum() < 5:
            continue
        cells = []
        for k in kinds:
            e = P[f"{k}__mean"][g] - y[g]
            a = np.polyfit(dth[g], P[f"{k}__mean"][g], 1)[0]
            cells.append(f"{np.sum(e ** 2) / sse[k]:.2f} · {np.sqrt(np.mean(e ** 2)):.4f} · {a:.3f}")
        ref = np.sqrt(np.mean((dth[g] - y[g]) ** 2))
        print(f"| {name} | {int(g.sum())} | " + " | ".join(cells)
              + f" | {ref:.4f} | {np.polyfit(dth[g], y[g], 1)[0]:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
