"""Which part of a closed-loop model does the plant leave?  From a `dfsb learn` run's
episodes.npz, refit the model as `dfsb learn` does before episode 1 (on episode 0, the
exploration), then from measured states of episode 1 predict H steps ahead with the applied
set-points: theta's error (the GP), alpha's error (the ARX servo model), and theta's error when
the GP is fed the measured alpha instead of the ARX's.

    python examples/learn_errors.py RUN_DIR [--kind pi] [--steps 20,40] [--every 20]
"""

import argparse

import numpy as np

from dfsb.arx import ARXModel
from dfsb.control.dynamics import PlanningDynamics
from dfsb.data import Trajectory
from dfsb.experiments import furuta_physics
from dfsb.learn import LearnSettings, _fit, _make_model   # the loop's own model and fit


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--kind", default="pi")
    ap.add_argument("--steps", default="20,40")
    ap.add_argument("--every", type=int, default=20)
    a = ap.parse_args()
    d = np.load(f"{a.run}/episodes.npz")
    s, dt = LearnSettings(), 1 / 140

    def traj(e):
        u = d[f"ep{e}_u"]
        return Trajectory(t=np.arange(len(d[f"ep{e}_theta"])) * dt, source=f"episode {e}",
                          columns={"alpha": d[f"ep{e}_alpha"], "theta": d[f"ep{e}_theta"], "u": np.r_[u, u[-1]]})
    physics = furuta_physics() if a.kind in ("pi", "sp", "pi-der", "sp-der") else None
    model = _make_model(a.kind, s.lags, dt, physics)
    _fit(model, [traj(0)], s, first=True, seed=0)
    dyn = PlanningDynamics(model, ARXModel.select([traj(0)], "alpha", "u"))
    th, al, u = d["ep1_theta"], d["ep1_alpha"], d["ep1_u"]
    print(f"episode 0 theta in [{d['ep0_theta'].min():.2f}, {d['ep0_theta'].max():.2f}] rad")
    print("| H | k | theta_k -> theta_k+H | theta error | alpha error | theta error, measured alpha |")
    print("| --- | --- | --- | --- | --- | --- |")
    sl = dyn.slices["alpha"]
    for H in (int(h) for h in a.steps.split(",")):
        for k in range(a.every, len(u) - H, a.every):
            x = dyn.state_from_history(th[:k + 1], al[:k + 1], u[:k])
            X = dyn.simulate(x, u[k:k + H])[0]
            xt = x.copy()
            for j in range(H):   # theta alone: alpha's history replaced by the measured one
                xt = dyn.step_numpy(xt[None], u[k + j:k + j + 1][None])[0]
                xt[sl] = dyn.state_from_history(th[:k + j + 2], al[:k + j + 2], u[:k + j + 1])[sl]
            print(f"| {H} | {k} | {th[k]:+.2f} -> {th[k + H]:+.2f} | {X[-1, dyn.i_theta] - th[k + H]:+.3f} "
                  f"| {X[-1, dyn.i_alpha] - al[k + H]:+.4f} | {xt[dyn.i_theta] - th[k + H]:+.3f} |")


if __name__ == "__main__":
    main()
