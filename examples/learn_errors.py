"""Which part of a closed-loop model does the plant leave?  From `dfsb learn` runs'
episodes.npz, refit the model as `dfsb learn` does before episode 1 (on episode 0, the
exploration), then from measured states of episode 1 predict H steps ahead with the applied
set-points: theta's error (the GP), alpha's error (the ARX servo model), and theta's error when
the GP is fed the measured alpha instead of the ARX's.

    python examples/learn_errors.py RUN_DIR [--kind pi] [--steps 20,40] [--every 20]
    python examples/learn_errors.py RUN_DIR [RUN_DIR ...] --summary [--with-episode-1]

--summary: one line over all runs, H = the first of --steps: RMS theta error of windows inside
episode 0's angle and speed range and outside it, and the constant-velocity guess's;
--with-episode-1 refits on episodes 0 and 1 (in-sample: the model class's own error).
"""

import argparse

import numpy as np

from dfsb.arx import ARXModel
from dfsb.control.dynamics import PlanningDynamics, wrap_angle
from dfsb.data import Trajectory
from dfsb.experiments import furuta_physics
from dfsb.learn import LearnSettings, _fit, _make_model   # the loop's own model and fit

DT = 1 / 140


def fitted(d, kind, episodes):
    """The loop's model and ARX, fitted on ``episodes`` of a run's episodes.npz."""
    def traj(e):
        u = d[f"ep{e}_u"]
        return Trajectory(t=np.arange(len(d[f"ep{e}_theta"])) * DT, source=f"episode {e}",
                          columns={"alpha": d[f"ep{e}_alpha"], "theta": d[f"ep{e}_theta"], "u": np.r_[u, u[-1]]})
    s, trajs = LearnSettings(), [traj(e) for e in episodes]
    physics = furuta_physics() if kind in ("pi", "sp", "pi-der", "sp-der") else None
    model = _make_model(kind, s.lags, DT, physics)
    _fit(model, trajs, s, first=True, seed=0)
    return PlanningDynamics(model, ARXModel.select(trajs, "alpha", "u"))


def table(d, dyn, steps, every):
    th, al, u = d["ep1_theta"], d["ep1_alpha"], d["ep1_u"]
    print(f"episode 0 theta in [{d['ep0_theta'].min():.2f}, {d['ep0_theta'].max():.2f}] rad")
    print("| H | k | theta_k -> theta_k+H | theta error | alpha error | theta error, measured alpha |")
    print("| --- | --- | --- | --- | --- | --- |")
    sl = dyn.slices["alpha"]
    for H in steps:
        for k in range(every, len(u) - H, every):
            x = dyn.state_from_history(th[:k + 1], al[:k + 1], u[:k])
            X = dyn.simulate(x, u[k:k + H])[0]
            xt = x.copy()
            for j in range(H):   # theta alone: alpha's history replaced by the measured one
                xt = dyn.step_numpy(xt[None], u[k + j:k + j + 1][None])[0]
                xt[sl] = dyn.state_from_history(th[:k + j + 2], al[:k + j + 2], u[:k + j + 1])[sl]
            print(f"| {H} | {k} | {th[k]:+.2f} -> {th[k + H]:+.2f} | {X[-1, dyn.i_theta] - th[k + H]:+.3f} "
                  f"| {X[-1, dyn.i_alpha] - al[k + H]:+.4f} | {xt[dyn.i_theta] - th[k + H]:+.3f} |")


def errors(d, dyn, H, every):
    """(inside, outside, constant velocity): theta errors at k + H of episode 1's windows, split
    by whether the window stays within episode 0's largest |wrapped theta| and step."""
    th, al, u, t0 = d["ep1_theta"], d["ep1_alpha"], d["ep1_u"], d["ep0_theta"]
    reach, speed = np.abs(wrap_angle(t0)).max(), np.abs(np.diff(t0)).max()
    inside, outside, cv = [], [], []
    for k in range(every, len(u) - H, every):
        x = dyn.state_from_history(th[:k + 1], al[:k + 1], u[:k])
        e = dyn.simulate(x, u[k:k + H])[0][-1, dyn.i_theta] - th[k + H]
        seg = th[k:k + H + 1]
        out = np.abs(wrap_angle(seg)).max() > reach or np.abs(np.diff(seg)).max() > speed
        (outside if out else inside).append(e)
        cv.append(th[k] + H * (th[k] - th[k - 1]) - th[k + H])
    return inside, outside, cv


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--kind", default="pi")
    ap.add_argument("--steps", default="20,40")
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--summary", action="store_true")
    ap.add_argument("--with-episode-1", action="store_true")
    a = ap.parse_args()
    steps = [int(h) for h in a.steps.split(",")]
    episodes = (0, 1) if a.with_episode_1 else (0,)
    if not a.summary:
        d = np.load(f"{a.runs[0]}/episodes.npz")
        table(d, fitted(d, a.kind, episodes), steps, a.every)
        return
    parts = [[], [], []]
    for run in a.runs:
        d = np.load(f"{run}/episodes.npz")
        for acc, v in zip(parts, errors(d, fitted(d, a.kind, episodes), steps[0], a.every)):
            acc += v
    rms = [float(np.sqrt(np.mean(np.square(v)))) if v else float("nan") for v in parts]
    print(f"{len(a.runs)} runs, {a.kind} fitted on episode(s) {episodes}, H = {steps[0]}: theta RMS error "
          f"inside episode 0's range {rms[0]:.3f} (n = {len(parts[0])}), outside {rms[1]:.3f} "
          f"(n = {len(parts[1])}), all {float(np.sqrt(np.mean(np.square(parts[0] + parts[1])))):.3f}; "
          f"constant-velocity guess {rms[2]:.3f}")


if __name__ == "__main__":
    main()
