"""The furuta-whirl test bed over many steps (docs/testbeds.md, "Many steps ahead on furuta-whirl:
the wrist's compliance (session 23, lead)"): open-loop theta rollouts on the whirl test run, the
measured wrist angle alpha known, from evenly spaced starts, for the kinds (``dfsb.rollout``) and
for the grey box with the compliance as a hidden state (``furuta_greybox.fit`` on the same
training run; each start causal: beta, beta' by ``arm_states`` on the histories up to it, theta'
by a backward second-order difference; ``theta_path`` under the delayed alpha), beside the
constant-velocity guess.  Prints RMSE^k of theta at k = 1, 10, 25 and 50.

    OMP_NUM_THREADS=1 PYTHONPATH=src python bench/whirl_kstep.py [--seed S] [--quick] [--kinds pi,sp,np] [--starts 60]
"""
from __future__ import annotations

import argparse

import numpy as np

HORIZON = 50
KS = (1, 10, 25, 50)


def grey_rollouts(train, test, starts, horizon: int = HORIZON) -> np.ndarray:
    """(S, horizon) theta of the grey box fitted on ``train`` from each start of ``test``."""
    from dfsb.tasks import furuta_greybox as G

    dt = test.dt
    p, _ = G.fit(train, dt)
    th, al = test.column("theta"), test.column("alpha")
    ad = G.delayed(al, p[2])
    out = np.empty((len(starts), horizon))
    for i, k in enumerate(starts):
        beta, bd, _ = G.arm_states(p[0], p[1], p[2], p[3], al[:k + 1], th[:k + 1], dt, sigma=G._sigma(p))
        x = np.array([beta[k], bd[k], th[k], (3 * th[k] - 4 * th[k - 1] + th[k - 2]) / (2 * dt)])
        out[i] = G.theta_path(p, x, ad[k:k + horizon + 1], dt)[1:]
    return out


def kstep_table(seed: int = 0, quick: bool = True, kinds=("pi", "sp", "np"), n_starts: int = 60,
                horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """RMSE^k (k = 1..horizon) of theta per model on the bed's test run."""
    from dfsb.model import DynamicsModel
    from dfsb.rollout import rollout
    from dfsb.testbeds import make_bed

    bed = make_bed("furuta-whirl", seed=seed, quick=quick)
    th = bed.test.column("theta")
    starts = np.linspace(40, len(th) - horizon - 2, n_starts).astype(int)
    truth = th[starts[:, None] + np.arange(1, horizon + 1)[None]]
    pred = {"grey": grey_rollouts(bed.train, bed.test, starts, horizon)}
    for kind in kinds:
        m = DynamicsModel.create(kind, bed.spec, bed.dt, physics=bed.physics if kind in ("pi", "sp") else None,
                                 periodic=bed.periodic)
        m.fit(bed.train, max_points=500 if quick else 1000, max_iter=80 if quick else 200, seed=0)
        pred[kind] = rollout(m, bed.test, horizon, starts=starts, known=("alpha",)).mean
    pred["constant velocity"] = th[starts][:, None] + (th[starts] - th[starts - 1])[:, None] * np.arange(1, horizon + 1)[None]
    return {name: np.sqrt(np.mean((P - truth) ** 2, axis=0)) for name, P in pred.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--kinds", default="pi,sp,np")
    ap.add_argument("--starts", type=int, default=60)
    a = ap.parse_args(argv)
    rows = kstep_table(a.seed, a.quick, tuple(k for k in a.kinds.split(",") if k), a.starts)
    print("| model | " + " | ".join(f"k = {k}" for k in KS) + " |")
    print("| --- | " + " | ".join("---:" for _ in KS) + " |")
    for name, rm in rows.items():
        print(f"| {name} | " + " | ".join(f"{rm[k - 1]:.4f}" for k in KS) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
