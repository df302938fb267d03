"""Which model sees the swing-up's final approach coming (docs/learn.md, "The first swing-up's
pass over the top: the wrist's compliance (session 23, lead)").

For each run of `dfsb learn` (learn.json + episodes.npz with the simulator's ``truth``, e.g. from
``examples/learn_ceiling.py loop``): learning episode 1's first attempt (steps < 200) is sorted
into ``held`` (succeeded without a retry), ``lost`` (caught by the balance, then lost), ``pass``
(first came within 0.35 rad of upright faster than 5 rad/s: over the top), ``slow`` (within 0.35
rad, slower, no catch) or ``far`` (never within 0.35 rad).  For ``held`` and ``pass``, episode 1's
models are rebuilt from episode 0 as the loop builds them (`dfsb.learn._fit`: sp, the first fit's
iterations, its seed) and each predicts the next 50 steps from the measured state 25 steps before
the plant first came within 0.35 rad (at least step 100), open loop under the set-points the loop
sent:

- ``sp``: the loop's own model (the measured wrist angle alpha as the arm input) and ``physics``,
  its physics part (`balance_candidates`);
- ``sp-beta``: the same model with the arm behind the wrist's compliance, beta, estimated from the
  measured alpha and theta (`furuta_greybox.arm_states`, with the grey-box parameters fitted on
  episode 0) in place of alpha, for training, for the start state and for its ARX;
- ``grey``: the grey-box model itself (`furuta_greybox.fit` on episode 0; RK4 from beta, beta'
  of `arm_states`, theta and its central difference, under the measured, delayed alpha);
- ``sp-true-beta`` (``--oracle``): the sp model on the simulator's own beta and theta.

Per model: the nearest distance to upright over the 50 steps and |theta'| there, beside the
plant's.  A model that sees a pass over the top predicts a small distance at a high rate.

    OMP_NUM_THREADS=1 PYTHONPATH=src python bench/approach_models.py RUN_DIR [RUN_DIR ...] [--oracle] [--out OUT.json]
        [--plot OUT.png]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

DT = 1.0 / 140.0
NEAR = 0.35          # rad: "came within" upright
FAST = 5.0           # rad/s: faster than this at the first entry is a pass over the top
FIRST = 200          # steps: the first attempt (the swing-up plan is 180 steps)
LEAD, AHEAD = 25, 50 # steps before the entry the prediction starts; steps predicted


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def nearest_pass(theta, dt: float = DT) -> tuple[float, float]:
    """(min |wrap(theta - pi)|, |theta'| there by a central difference) of a theta series."""
    th = np.asarray(theta, dtype=np.float64)
    e = np.abs(_wrap(th - np.pi))
    i = int(e.argmin())
    j0, j1 = max(i - 1, 0), min(i + 1, len(th) - 1)
    return float(e[i]), float(abs(th[j1] - th[j0]) / (max(j1 - j0, 1) * dt))


def first_attempt(episode: dict, theta_true, theta_dot_true) -> str:
    """held / lost / pass / slow / far of an MPC episode's first attempt (module docstring)."""
    if episode["success"] and episode["retries"] == 0:
        return "held"
    sw = episode.get("switches") or []
    if sw and sw[0]["step"] < FIRST:
        return "lost"
    e = np.abs(_wrap(np.asarray(theta_true[:FIRST]) - np.pi))
    if (e < NEAR).any():
        i = int(np.argmax(e < NEAR))
        return "pass" if abs(theta_dot_true[i]) > FAST else "slow"
    return "far"


def _trajectory(alpha, theta, u, source):
    from dfsb.learn import _Log

    lg = _Log([alpha[0], theta[0]])
    for k in range(len(u)):
        lg.add(u[k], [alpha[k + 1], theta[k + 1]], None)
    return lg.trajectory(DT, source)


def _sp_prediction(alpha0, theta0, u0, alpha1, theta1, u1, S, seed):
    """(sp, physics) predictions of theta over AHEAD steps from step S of episode 1, the models
    fitted on episode 0 as the loop fits them (the arm input: whatever alpha0 / alpha1 are)."""
    from dfsb import learn as L
    from dfsb.arx import ARXModel
    from dfsb.control.dynamics import PlanningDynamics
    from dfsb.control.mpc import balance_candidates
    from dfsb.experiments import furuta_physics

    s = L.LearnSettings()
    trajs = [_trajectory(alpha0, theta0, u0, "episode 0")]
    model = L._make_model("sp", s.lags, DT, furuta_physics())
    L._fit(model, trajs, s, first=True, seed=seed)
    dyn = PlanningDynamics(model, ARXModel.select(trajs, "alpha", "u"))
    x0 = dyn.state_from_history(theta1[:S + 1], alpha1[:S + 1], u1[:S])
    out = {}
    for name, d in (("sp", dyn), ("physics", balance_candidates(dyn)["physics"])):
        out[name] = d.simulate(x0, u1[S:S + AHEAD])[0][:, d.i_theta]
    return out


def analyse(run: Path, oracle: bool = False, paths: bool = False) -> dict | None:
    """One run's row: its episode-1 first-attempt kind and, for held / pass, each model's
    (distance, rate) beside the plant's (``paths``: and each one's theta over the 50 steps, under
    "paths"); None without an episode 1 or the simulator's truth."""
    from dfsb.tasks import furuta_greybox as G

    r = json.loads((run / "learn.json").read_text())
    z = np.load(run / "episodes.npz")
    eps = [e for e in r["episodes"] if e.get("episode") == 1]
    if not eps or "ep1_truth" not in z.files or "ep0_truth" not in z.files:
        return None
    e = eps[0]
    T1 = z["ep1_truth"]
    kind = first_attempt(e, T1[:, 2], T1[:, 5])
    row = {"run": str(run), "seed": r.get("seed"), "kind": kind}
    if kind not in ("held", "pass"):
        return row
    a0, t0, u0 = z["ep0_alpha"], z["ep0_theta"], z["ep0_u"]
    a1, t1, u1 = z["ep1_alpha"], z["ep1_theta"], z["ep1_u"]
    err = np.abs(_wrap(t1[:FIRST] - np.pi))
    entry = int(np.argmax(err < NEAR))
    S = max(entry - LEAD, 100)
    if S + AHEAD + 1 > len(t1):
        return row
    seed = int(r.get("seed") or 0)
    row["start"] = S
    traj = {"plant": t1[S:S + AHEAD + 1]}
    traj.update(_sp_prediction(a0, t0, u0, a1, t1, u1, S, seed))
    p, _ = G.fit([_trajectory(a0, t0, u0, "episode 0")], DT)

    def beta_hat(alpha, theta):
        return G.arm_states(p[0], p[1], p[2], p[3], np.asarray(alpha), np.asarray(theta), DT,
                            sigma=G._sigma(p))[0]
    traj["sp-beta"] = _sp_prediction(beta_hat(a0, t0), t0, u0, beta_hat(a1, t1), t1, u1, S, seed)["sp"]
    beta, bd, _ = G.arm_states(p[0], p[1], p[2], p[3], a1[:S + 2], t1[:S + 2], DT, sigma=G._sigma(p))
    ad = G.delayed(a1, p[2])
    x = np.array([beta[S], bd[S], t1[S], (t1[S + 1] - t1[S - 1]) / (2 * DT)])
    grey = [x[2]]
    for j in range(AHEAD):
        x = G.rk4(p, x, ad[S + j], ad[S + j + 1], DT)
        grey.append(x[2])
    traj["grey"] = np.asarray(grey)
    if oracle:
        T0 = z["ep0_truth"]
        b0, tt0 = np.r_[a0[0], T0[:, 1]], np.r_[t0[0], T0[:, 2]]
        b1, tt1 = np.r_[a1[0], T1[:, 1]], np.r_[t1[0], T1[:, 2]]
        traj["sp-true-beta"] = _sp_prediction(b0, tt0, u0, b1, tt1, u1, S, seed)["sp"]
    for name, th in traj.items():
        row[name] = nearest_pass(th)
    if paths:
        row["paths"] = {name: np.asarray(th, dtype=float).tolist() for name, th in traj.items()}
    return row


MODELS = ("plant", "sp", "physics", "sp-beta", "grey", "sp-true-beta")


def table(rows) -> str:
    """Markdown: per kind, the median (distance, |rate|) of each model."""
    lines = ["| first attempt | runs | " + " | ".join(m for m in MODELS) + " |",
             "| --- | ---: | " + " | ".join("---" for _ in MODELS) + " |"]
    for kind in ("pass", "held"):
        sel = [r for r in rows if r and r["kind"] == kind and "plant" in r]
        if not sel:
            continue
        cells = []
        for m in MODELS:
            v = np.array([r[m] for r in sel if m in r])
            cells.append("-" if not len(v) else f"{np.median(v[:, 0]):.2f} rad at {np.median(v[:, 1]):.1f} rad/s")
        lines.append(f"| {kind} | {len(sel)} | " + " | ".join(cells) + " |")
    counts = {}
    for r in rows:
        if r:
            counts[r["kind"]] = counts.get(r["kind"], 0) + 1
    lines.append("")
    lines.append("first attempts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return "\n".join(lines)


def plot(rows, path: Path, most: int = 6) -> None:
    """theta about the nearest upright over the 50 steps, each model beside the plant, for up to
    ``most`` passes and as many held first attempts (rows analysed with ``paths``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if r and "paths" in r]
    sel = [r for r in sel if r["kind"] == "pass"][:most] + [r for r in sel if r["kind"] == "held"][:most]
    if not sel:
        return
    cols = min(len(sel), most)
    nrow = (len(sel) + cols - 1) // cols
    fig, axes = plt.subplots(nrow, cols, figsize=(3.2 * cols, 2.8 * nrow), squeeze=False, sharey=True)
    style = {"plant": ("k", 2.2), "sp": ("tab:red", 1.2), "physics": ("tab:orange", 0.8),
             "sp-beta": ("tab:blue", 1.2), "grey": ("tab:green", 1.2), "sp-true-beta": ("tab:purple", 0.8)}
    for ax, r in zip(axes.flat, sel):
        t = np.arange(AHEAD + 1) * DT * 1e3
        up = math.pi * round(r["paths"]["plant"][LEAD] / math.pi)
        up = up if round(up / math.pi) % 2 else up + math.pi
        for name, th in r["paths"].items():
            c, lw = style.get(name, ("0.5", 1.0))
            ax.plot(t, np.asarray(th) - up, color=c, lw=lw, label=name)
        ax.axhline(0.0, color="0.6", lw=0.5)
        ax.set_ylim(-2.5, 2.5)
        ax.set_title(f"seed {r['seed']}: {r['kind']}", fontsize=9)
        ax.set_xlabel("ms from the start")
    for ax in axes.flat[len(sel):]:
        ax.axis("off")
    axes[0, 0].set_ylabel("theta - upright (rad)")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Episode 1's final approach: the plant and each model's prediction under the set-points sent",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (learn.json + episodes.npz)")
    ap.add_argument("--oracle", action="store_true", help="also the sp model on the simulator's beta")
    ap.add_argument("--out", type=Path, help="the rows as JSON")
    ap.add_argument("--plot", type=Path, help="a PNG of up to 6 passes and 6 held approaches")
    a = ap.parse_args(argv)
    rows = []
    for run in a.runs:
        row = analyse(run, oracle=a.oracle, paths=a.plot is not None)
        rows.append(row)
        if row:
            print(json.dumps({k: v for k, v in row.items() if k != "paths"}), file=sys.stderr, flush=True)
    if a.plot:
        plot(rows, a.plot)
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
