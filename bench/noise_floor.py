"""The simulated beds' noise floors, and where PI's whirl error lies (docs/testbeds.md, "Noise
floors (session 12, lead)").

Per bed and seed: the nRMSE of the oracle that knows the test run's noiseless target
(``testbeds.noise_floor``: its only error is the logged target's measurement noise) beside the
trivial reference's. With ``--physics-limit``: the bed's physics file evaluated on the
simulator's true state (``PhysicalModel.phi`` of the true q, qd, qdd: no derivative estimated,
no input noise), its weights by least squares on the test run itself, scored against the logged
target: the best any model restricted to the file's terms can do, and where its residual lies
(the share of squared error at joint-velocity reversals). With ``--residuals`` also: PI fitted as the beds fit it, and its one-step
residual on the furuta-whirl test run correlated with quantities of the simulator's true state
(the wrist's compliance: the base arm beta behind the measured wrist alpha; the pendulum's jerk;
Coulomb friction), and the share of it a least-squares fit on all of them explains.

    python bench/noise_floor.py [--quick] [--seeds 0-2] [--physics-limit] [--residuals]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from dfsb.evaluation import scoring_first_step
from dfsb.metrics import nrmse
from dfsb.model import DynamicsModel
from dfsb.testbeds import make_bed, noise_floor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recal_inregion import seeds_arg  # noqa: E402  (the benches' --seeds parser)

SIMULATED = ("arm3-tau1", "arm3-tau2", "arm3-tau3", "furuta-whirl")


def whirl_residuals(bed, quick: bool, seed: int) -> None:
    """PI's residual on the whirl test windows against true-state quantities at step k."""
    model = DynamicsModel.create("pi", bed.spec, bed.dt, physics=bed.physics, periodic=bed.periodic)
    model.fit(bed.train, max_points=500 if quick else 1000, max_iter=80 if quick else 200, seed=seed)
    w = model.windows([bed.test], max_points=None)
    mean = model.predict(w.X)[0].numpy()
    r, k = w.y - mean, w.origin[:, 1]
    tr, dt = bed.test_truth, bed.dt
    th = tr["theta"]
    thd, ald, bed_ = tr["theta_dot"], tr["alpha_dot"], tr["beta_dot"]

    def d(v):
        return np.gradient(v, dt)
    aldd, bedd, thdd = d(ald), d(bed_), d(thd)
    quantities = {
        "measurement noise of theta_{k+1}": bed.test.column("theta")[k + 1] - th[k + 1],
        "(beta_dd - alpha_dd) cos theta (compliance)": ((bedd - aldd) * np.cos(th))[k],
        "beta_ddd cos theta (compliance)": (d(bedd) * np.cos(th))[k],
        "(beta_d^2 - alpha_d^2) sin 2 theta (compliance)": ((bed_ ** 2 - ald ** 2) * np.sin(2 * th))[k],
        "alpha_d^2 sin 2 theta": (ald ** 2 * np.sin(2 * th))[k],
        "theta_ddd (jerk)": d(thdd)[k],
        "sign(theta_d) (Coulomb)": np.sign(thd[k]),
        "theta_d |theta_d|": (thd * np.abs(thd))[k],
    }
    print(f"  PI one-step nRMSE {nrmse(mean, w.y):.4f}; residual autocorrelation lag 1 "
          f"{np.corrcoef(r[1:], r[:-1])[0, 1]:+.2f}, lag 2 {np.corrcoef(r[2:], r[:-2])[0, 1]:+.2f}")
    for name, q in quantities.items():
        c = np.corrcoef(q, r)[0, 1]
        print(f"  {name:48s} corr {c:+.3f}  R^2 {c * c:.3f}")
    F = np.column_stack([np.ones_like(r)] + [q for n, q in quantities.items() if "noise" not in n])
    left = r - F @ np.linalg.lstsq(F, r, rcond=None)[0]
    print(f"  all state quantities together (not the noise): R^2 {1 - left.var() / r.var():.3f}, "
          f"PI's nRMSE with that part removed {np.sqrt(np.mean(left ** 2)) / np.std(w.y):.4f}")


def physics_limit(bed, steps) -> str:
    """The file's terms on the true state at the windows' steps k, least squares on the test run."""
    tr, k, dt = bed.test_truth, np.asarray(steps), bed.dt
    meas = bed.test.column(bed.spec.target)
    if bed.spec.task == "inverse":
        derivs = {f"q{i + 1}": np.stack([tr["q"][k, i], tr["qd"][k, i], tr["qacc"][k, i]], 1)
                  for i in range(tr["q"].shape[1])}
        y, known = meas[k], 0.0
    else:           # Delta theta_{k+1} from the true state at k; theta_k's own noise is known
        derivs = {v: np.stack([tr[v][k], tr[f"{v}_dot"][k], np.gradient(tr[f"{v}_dot"], dt)[k]], 1)
                  for v in ("alpha", "theta")}
        y, known = meas[k + 1] - meas[k], tr["theta"][k] - meas[k]
    phi = bed.physics.phi({v: torch.as_tensor(d) for v, d in derivs.items()}, len(k)).numpy()
    F = np.column_stack([phi, np.ones(len(k))])
    r = (y - known) - F @ np.linalg.lstsq(F, y - known, rcond=None)[0]
    out = f"physics file on the true state {np.sqrt(np.mean(r ** 2)) / np.std(y):.4f}"
    if bed.spec.task == "inverse":
        j = int(bed.spec.target[-1]) - 1
        slow = np.abs(tr["qd"][k, j]) < 0.05
        out += (f" ({np.mean(slow):.0%} of the windows at |qd{j + 1}| < 0.05 rad/s carry "
                f"{np.sum(r[slow] ** 2) / np.sum(r ** 2):.0%} of its squared error)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=seeds_arg, default=[0, 1, 2])
    ap.add_argument("--physics-limit", action="store_true",
                    help="the physics file's terms on the simulator's true state")
    ap.add_argument("--residuals", action="store_true", help="PI's whirl residual (fits PI)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| set | seed | bed | noise floor | reference | floor / reference |")
    print("| --- | --- | --- | --- | --- | --- |")
    for seed in args.seeds:
        for name in SIMULATED:
            bed = make_bed(name, seed=seed, quick=args.quick)
            model = DynamicsModel.create("np", bed.spec, bed.dt)    # only its windows are used
            w = model.windows([bed.test], max_points=None)
            keep = w.origin[:, 1] >= scoring_first_step(model)
            steps = w.origin[keep, 1]
            floor = noise_floor(bed, steps)
            ref = nrmse(reference(bed, steps), w.y[keep])
            print(f"| {'quick' if args.quick else 'full'} | {seed} | {name} | {floor:.4f} | "
                  f"{ref:.4f} | {floor / ref:.2f} |", flush=True)
            if args.physics_limit:
                print(f"  {physics_limit(bed, steps)}", flush=True)
            if args.residuals and name == "furuta-whirl":
                whirl_residuals(bed, args.quick, seed)
    return 0


def reference(bed, steps):
    """dfsb evaluate's trivial reference: constant velocity (forward), the training mean (inverse)."""
    q = bed.test.column(bed.spec.target)
    if bed.spec.task == "forward":
        return q[steps] - q[steps - 1]
    return np.full(len(steps), np.mean(np.concatenate([t.column(bed.spec.target) for t in bed.train])))


if __name__ == "__main__":
    sys.exit(main())
