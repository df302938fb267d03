"""The constrained balance (``MPCSettings.balance_qp_horizon``, ``BalanceQP``) against the
clamped LQR on the linear model they share, and its solve time (docs/learn.md, "A box-respecting
balance (session 7, cbal)").

The model: the tests' tiny SP (6 s sine excitation, 250 windows), its physics part linearised at
upright (what ``dfsb learn`` balances with).  From random near-upright states (theta within 0.8
rad of pi moving at up to 14 rad/s, the arm's and the set-point's histories at random values in
+-1.1 rad) both controllers run 300 steps on that linear model; "held" = |theta - pi| < 0.05 rad
at the end without leaving 1 rad.  Then cold solves (no warm start) of the QP from such states,
N = 20, 40, 60, CPU ms.  One JSON line per measurement.

    OMP_NUM_THREADS=1 PYTHONPATH=src python bench/balance_qp.py [--states 300]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from dfsb.arx import ARXModel
from dfsb.control import PlanningDynamics
from dfsb.control.mpc import Balance, MPCSettings, SetpointLimits, balance_candidates
from dfsb.experiments import make_model
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams


def _state(d, dt, th0, rate, alpha, u_past):
    x = d.rest_state(theta=math.pi)
    j = np.arange(x[d.slices["theta"]].size)
    x[d.slices["theta"]] = math.pi + th0 - rate * dt * j
    x[d.slices["alpha"]] = alpha
    x[d.slices["u_past"]] = u_past
    return x


def _held(b, lim, x, u0, qp: bool) -> bool:
    dev, u = b._deviation(x, math.pi), u0
    b.qp.reset()
    for _ in range(300):
        u = b.qp.solve(dev, u)[0] if qp else lim.clamp(float(-(b.K @ dev)[0]), u)
        dev = b.c + b.A @ dev + b.B * u
        if abs(dev[b.it]) > 1.0:
            return False
    return abs(dev[b.it]) < 0.05


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=40)
    args = ap.parse_args(argv)
    p = FurutaParams()
    lim = SetpointLimits.from_params(p)
    tr, _ = run_excitation("sin", 6.0, 3)
    model = make_model("sp", 4, tr.dt)
    model.fit([tr], max_points=250, max_iter=12, seed=0)
    dyn = PlanningDynamics(model, ARXModel.fit([tr], "alpha", "u", na=2, nb=3))
    d = balance_candidates(dyn)["physics"]
    b = Balance(d, math.pi, MPCSettings(balance_qp_horizon=args.horizon), lim)
    rng = np.random.default_rng(3)
    held = {"lqr": 0, "qp": 0, "qp_only": 0, "lqr_only": 0}
    for _ in range(args.states):
        th0, rate = rng.uniform(-0.8, 0.8), rng.uniform(-14, 14)
        al, u0 = rng.uniform(-1.1, 1.1), rng.uniform(-1.1, 1.1)
        x = _state(d, lim.dt, th0, rate, al, u0)
        a, q = _held(b, lim, x, u0, False), _held(b, lim, x, u0, True)
        held["lqr"] += a
        held["qp"] += q
        held["qp_only"] += q and not a
        held["lqr_only"] += a and not q
    print(json.dumps({"bench": "balance_qp_linear_model", "horizon": args.horizon,
                      "states": args.states, **{k: int(v) for k, v in held.items()}}), flush=True)
    for H in (20, 40, 60):
        bh = Balance(d, math.pi, MPCSettings(balance_qp_horizon=H), lim)
        ts = []
        for _ in range(200):
            x = _state(d, lim.dt, rng.uniform(-0.8, 0.8), rng.uniform(-14, 14), rng.uniform(-1.1, 1.1), 0.0)
            bh.qp.reset()
            t0 = time.thread_time()
            bh.qp.solve(bh._deviation(x, math.pi), 0.0)
            ts.append(1e3 * (time.thread_time() - t0))
        print(json.dumps({"bench": "balance_qp_cold_solve_ms", "horizon": H, "p50": round(float(np.median(ts)), 3),
                          "p99": round(float(np.percentile(ts, 99)), 3), "max": round(float(max(ts)), 3),
                          "failures": bh.qp.failures}), flush=True)


if __name__ == "__main__":
    main()
