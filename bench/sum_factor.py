"""A sum-of-positions factor against its hand expansion (docs/decisions.md, issue 11).

A toy 3-axis arm: q1..q3 sums of two random sinusoids, tau2 = 0.2 qdd3 cos(q3) + 3 cos(q2 + q3)
+ noise (qdd3 by numpy.gradient). The same PI model written twice: with the factor
{var = ["q2", "q3"], fn = "cos"}, and expanded by hand into cos q2 cos q3 and sin q2 sin q3.
Both are fitted on one run and scored on another and on a run with 1.6x wider postures. The
two fits run one after the other in this process, so they see the same load. The last stdout
line is one JSON object.

    .venv/bin/python bench/sum_factor.py [--n 1500] [--max-points 1000] [--lags 10]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from dfsb.data import Trajectory, WindowSpec
from dfsb.evaluation import one_step_scores
from dfsb.model import DynamicsModel
from dfsb.physics import PhysicalModel

COMMON = """target = "tau2"
[[term]]
factors = [{var = "q3", order = 2}, {var = "q3", fn = "cos"}]
[[term]]
factors = []
"""
SUM = COMMON + """[[term]]
factors = [{var = ["q2", "q3"], fn = "cos"}]
"""
EXPANDED = COMMON + """[[term]]
factors = [{var = "q2", fn = "cos"}, {var = "q3", fn = "cos"}]
[[term]]
factors = [{var = "q2", fn = "sin"}, {var = "q3", fn = "sin"}]
"""


def arm(seed: int, n: int, amp: float = 1.0, dt: float = 0.01) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    cols = {f"q{i}": amp * (0.9 * np.sin((0.7 + 0.4 * i) * t + rng.uniform(0, 6))
                            + 0.5 * np.sin((2.1 + i) * t + rng.uniform(0, 6))) for i in (1, 2, 3)}
    qdd3 = np.gradient(np.gradient(cols["q3"], dt), dt)
    cols["tau2"] = (0.2 * qdd3 * np.cos(cols["q3"]) + 3 * np.cos(cols["q2"] + cols["q3"])
                    + 0.02 * rng.normal(size=n))
    return Trajectory(t=t, columns=cols, source=f"arm seed {seed}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1500)
    ap.add_argument("--max-points", type=int, default=1000)
    ap.add_argument("--lags", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train, test, wide = arm(0, args.n), arm(1, args.n), arm(2, args.n, amp=1.6)
    spec = WindowSpec(task="inverse", target="tau2", positions=("q1", "q2", "q3"), lags=args.lags)
    row = {"n_train": args.max_points, "lags": args.lags}
    for name, text in (("sum", SUM), ("expanded", EXPANDED)):
        model = DynamicsModel.create("pi", spec, train.dt, physics=PhysicalModel.from_toml(text))
        t0 = time.perf_counter()
        report = model.fit([train], max_points=args.max_points)
        row[name] = {"fit_s": round(time.perf_counter() - t0, 2), "evaluations": report.evaluations,
                     "nll": round(report.nll, 4),
                     "hyperparameters": sum(p.numel() for p in model.gp.parameters()),
                     "test_nrmse": one_step_scores(model, test)["nrmse"],
                     "wide_nrmse": one_step_scores(model, wide)["nrmse"]}
        print(f"{name}: {row[name]}")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
