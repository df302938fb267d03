"""Controller ceiling of `dfsb learn`: the loop's MPC episodes on a FIXED model, and where the
closed loop's failed episodes fail.

    python examples/learn_ceiling.py ceiling OUT.json RUN_DIR [RUN_DIR ...] [--episodes all|0,1]
        [--max-points 800] [--fit-iter 80] [--seeds 0-19] [--mpc KEY=VALUE ...] [--swing KEY=VALUE ...]
    python examples/learn_ceiling.py loop OUT SEEDS --label TAG [--episodes 5] [--mpc|--swing|--learn KEY=VALUE ...]
    python examples/learn_ceiling.py phases RUN_DIR [RUN_DIR ...]
    python examples/learn_ceiling.py table OUT.json [OUT.json ...]
    python examples/learn_ceiling.py loop-errors RUN_DIR [RUN_DIR ...]

ceiling: pool the measured traces of ``--episodes`` (``all``: every stored episode; a successful
episode up to its success, as the loop keeps it) of the runs' episodes.npz, fit the loop's
model on them (`dfsb.learn._make_model` / `_fit`, the first fit's L-BFGS iterations, at most
``--max-points`` windows spread evenly; the ARX re-selected), choose the balance linearisation
(`_balance_dynamics`), plan the swing-up from rest once (`_plan_episode`) and play one MPC
episode from rest per env seed (`_play_episode`: the loop's own controller, retries and
give-up, success = swing-up + 3 s within 0.2 rad), the model never refitted.  Env seeds are
1_000_000 + the given seeds (not the loop's own episode seeds).  ``--mpc`` / ``--swing``
override `MPCSettings` / `SwingupSettings` fields (e.g. ``--mpc budget_ms=None``).

loop: `dfsb learn` (sp, --no-gif, one thread) per seed with any settings field overridden.

phases: of each run's MPC episodes (learn.json + episodes.npz), the failure phase (`phase`), and
of the LQR catches, how many held and how many fell after the set-point reached its box.

table: one markdown row per ceiling result.

loop-errors: the loop's own episode-1 model's 20-step theta error on the windows ``ceiling
--errors-on`` uses (the reference for a fixed model's held-out error).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ARRIVE_TOL = 0.5     # rad: a swing-up "arrives" when |wrap_angle(theta - pi)| gets below this
K_UP = 180           # the loop's swing-up horizon (SwingupSettings.horizon)


def phase(theta, phases, success: bool, k_up: int = K_UP, tol: float = ARRIVE_TOL) -> dict:
    """Where an MPC episode failed, from its measured theta (steps 0..n) and per-step controller
    phases (0 MPC, 1 stale, 2 LQR; step k's set-point):

    - ``success``: the loop's success;
    - ``no arrival``: |wrap_angle(theta - pi)| never below ``tol`` in the whole episode (no swing-up,
      first or retry, came near upright);
    - ``arrived, no catch``: it came within ``tol`` but the LQR never took over (the basin check
      refused every state, or the MPC's balance stages alone did not hold it);
    - ``caught, fell``: the LQR took over and the pendulum left it (or the episode ended).

    Also: whether the FIRST swing-up arrived (within ``tol`` by step k_up + 20), the closest
    approach to upright and its step, the first LQR step."""
    from dfsb.control.dynamics import wrap_angle

    th = np.asarray(theta, dtype=float)
    err = np.abs(wrap_angle(th - np.pi))
    rate = np.abs(np.gradient(th)) * 140.0          # rad/s, central differences
    ph = np.asarray(phases)
    lqr = np.flatnonzero(ph == 2)
    first = err[:k_up + 21]
    near = err < tol
    out = {"first_arrived": bool(first.size and first.min() < tol),
           "first_min": float(first.min()) if first.size else math.nan,
           "min_err": float(err.min()), "k_min": int(err.argmin()),
           "arrive_speed": float(rate[near].min()) if near.any() else None,
           "first_lqr": int(lqr[0]) if lqr.size else None, "lqr_steps": int(lqr.size)}
    if success:
        out["phase"] = "success"
    elif not (err < tol).any():
        out["phase"] = "no arrival"
    elif not lqr.size:
        out["phase"] = "arrived, no catch"
    else:
        out["phase"] = "caught, fell"
    return out


def lqr_catches(phases, u, success: bool, u_max: float = 1.2) -> list:
    """The episode's LQR stretches (consecutive steps in phase 2): per stretch its length, whether
    it held (the success's last stretch) and the steps from its start to the first set-point at
    the box |u| = u_max (None: never there)."""
    ph, u = np.asarray(phases), np.asarray(u)
    lqr = np.flatnonzero(ph == 2)
    segs = np.split(lqr, np.flatnonzero(np.diff(lqr) > 1) + 1) if lqr.size else []
    out = []
    for j, sg in enumerate(segs):
        at_box = sg[np.abs(u[sg]) >= u_max - 1e-9]
        out.append({"steps": int(sg.size), "held": bool(success and j == len(segs) - 1),
                    "box_after": int(at_box[0] - sg[0]) if at_box.size else None})
    return out


# --------------------------------------------------------------------------- data and model


def theta_errors(dyn, theta, alpha, u, H: int = 20, every: int = 10, last: int = 200) -> list:
    """The model's H-step theta errors (rad, predicted - measured at k + H) from the measured
    states at k = every, 2 every, ... while k + H <= last, with the set-points applied: what
    `examples/learn_errors.py` measures (there 0.40 rad RMS for the loop's episode-1 model)."""
    th, al, u = np.asarray(theta), np.asarray(alpha), np.asarray(u)
    out = []
    for k in range(every, min(len(u), last) - H + 1, every):
        x = dyn.state_from_history(th[:k + 1], al[:k + 1], u[:k])
        out.append(float(dyn.simulate(x, u[k:k + H])[0][-1, dyn.i_theta] - th[k + H]))
    return out


def openloop(env, U, X, lim, dyn, seed: int = 999_999) -> dict:
    """The swing-up plan's set-points played open loop on the plant from rest: how far the plant
    leaves the planned theta (X[:, 0]), and the model's 20-step error along what it did."""
    from dfsb.learn import _Log

    obs, _ = env.reset(seed=seed)
    lg = _Log(obs)
    for u in U:
        u = lim.clamp(float(u), lg.sent[-1] if lg.sent else 0.0)
        obs, *_ = env.step(np.array([u]))
        lg.add(u, obs, None)
    th = np.asarray(lg.theta)
    dev = np.abs(th - X[:len(th), 0])
    over = np.flatnonzero(dev > 0.3)
    err = theta_errors(dyn, lg.theta, lg.alpha, lg.sent, last=len(U))
    return {"theta_end": float(th[-1]), "max_dev": float(dev.max()),
            "dev_03_step": int(over[0]) if over.size else None, "err20_rms": _rms(err),
            "theta": th.tolist()}


def _rms(v) -> float | None:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None


def _episodes_of(run: Path, which) -> list:
    """The run's stored episodes as Trajectories, as the loop keeps them (a success up to its
    success step: the balance after it and the kicks are not training data)."""
    from dfsb.data import Trajectory

    d = np.load(run / "episodes.npz")
    meta = json.loads((run / "learn.json").read_text())
    n_ep = len(meta["episodes"])
    idx = range(n_ep) if which == "all" else [int(e) for e in which.split(",") if int(e) < n_ep]
    out = []
    for e in idx:
        th, al, u = d[f"ep{e}_theta"], d[f"ep{e}_alpha"], d[f"ep{e}_u"]
        ep = meta["episodes"][e]
        n = len(u)
        if ep["success"]:        # the loop keeps a successful episode up to its success
            n = min(n, int(round((ep["seconds"] - meta["episodes"][e - 1]["seconds"]) * 140.0)))
        out.append(Trajectory(t=np.arange(n + 1) / 140.0, source=f"{run.name} episode {e}",
                              columns={"alpha": al[:n + 1], "theta": th[:n + 1], "u": np.r_[u[:n], u[n - 1]]}))
    return out


def _settings(args, base=None):
    from dfsb.control.mpc import MPCSettings
    from dfsb.learn import LearnSettings
    from dfsb.tasks.furuta import SwingupSettings

    def parse(pairs, cls):
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {}
        for pair in pairs or []:
            k, v = pair.split("=", 1)
            if k not in names:
                sys.exit(f"{cls.__name__} has no field {k!r}")
            try:
                kw[k] = ast.literal_eval(v)     # numbers, True/False, None, tuples
            except (ValueError, SyntaxError):
                kw[k] = v                       # a word: "mpc", "angle", ...
        return kw

    if base is None:                      # ceiling: the fit's budget from the command line
        s = LearnSettings(gif=False, kicks=0)
        s = replace(s, max_points=args.max_points, fit_iter=args.fit_iter)
    else:
        s = replace(base, **parse(args.learn, LearnSettings))
    return replace(s, mpc=replace(s.mpc, **parse(args.mpc, MPCSettings)),
                   swing=replace(s.swing, **parse(args.swing, SwingupSettings)))


def _seeds(text: str) -> list:
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def ceiling(args) -> dict:
    import gymnasium as gym
    import torch

    import dfsb.plant  # noqa: F401  (registers the env)
    from dfsb.arx import ARXModel
    from dfsb.control import PlanningDynamics
    from dfsb.control.mpc import SetpointLimits
    from dfsb.experiments import furuta_physics
    from dfsb.learn import _balance_dynamics, _fit, _make_model, _params_of, _plan_episode, _play_episode

    from dfsb.cli import bound_threads

    bound_threads(1)
    torch.set_num_threads(1)
    s = _settings(args)
    runs = [Path(r) for r in args.runs]
    trajs = [t for r in runs for t in _episodes_of(r, args.episodes)]
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 9)
    p = _params_of(env)
    lim = SetpointLimits.from_params(p)
    t0 = time.perf_counter()
    model = _make_model(args.kind, s.lags, p.dt, furuta_physics())
    rep, wins = _fit(model, trajs, s, first=True, seed=args.fit_seed)
    dyn = PlanningDynamics(model, ARXModel.select(trajs, "alpha", "u"))
    fit_s = time.perf_counter() - t0
    bal_name, bal_dyn, bal_err = _balance_dynamics(dyn, wins, s)
    pdyn, plan, U, X, plan_s = _plan_episode(dyn, bal_name, bal_dyn, p, s, None)
    print(f"fit {fit_s:.0f} s on {int(model.gp.X.shape[0])} of {sum(len(t.t) for t in trajs)} steps "
          f"({len(trajs)} episodes of {len(runs)} runs), nll {float(rep.nll):.3f}; balance on {bal_name}; "
          f"plan {plan_s:.0f} s, cost {float(plan.cost):.3g}, theta_H {float(X[-1, 0]):+.2f} -> {plan.target:+.2f}",
          flush=True)
    ol = openloop(env, U, X, lim, dyn)
    print(f"the plan played open loop on the plant (env seed 999999): theta at k_up {ol['theta_end']:+.2f} "
          f"(planned {float(X[-1, 0]):+.2f}), |plant - plan| max {ol['max_dev']:.2f} rad (first above 0.3 rad "
          f"at step {ol['dev_03_step']}); the model's 20-step theta RMS along it {ol['err20_rms']:.3f} rad",
          flush=True)
    held = {}          # the fixed model's 20-step error on other runs' episode 1 (held-out data)
    for r in args.errors_on or []:
        d = np.load(Path(r) / "episodes.npz")
        held[r] = theta_errors(dyn, d["ep1_theta"], d["ep1_alpha"], d["ep1_u"])
    if held:
        print(f"20-step theta RMS error on episode 1 of {len(held)} held-out runs (first 200 steps): "
              f"{_rms(sum(held.values(), [])):.3f} rad", flush=True)
    eps = []
    for sd in _seeds(args.seeds):
        ctrl, log, applied, summ = _play_episode(env, pdyn, bal_dyn, plan.target, U, X, p, lim, s,
                                                 1_000_000 + sd, kicks=False)
        ok = summ["success_step"] is not None
        code = {"mpc": 0, "stale": 1, "lqr": 2}
        codes = [code.get(c, 3) for c in ctrl.phases]
        ph = phase(log.theta, codes, ok)
        err = theta_errors(dyn, log.theta, log.alpha, log.sent)
        eps.append({"seed": sd, "success": ok, "steps": summ["steps"], "balance_s": summ["balance_s"],
                    "theta_err20": err, "theta_err20_rms": _rms(err),
                    "catches": lqr_catches(codes, log.sent, ok, p.u_max),
                    "retries": int(ctrl.retries), "gave_up": bool(ctrl.gave_up),
                    "misses": int(ctrl.misses), "replans": len(ctrl.replan_ms),
                    "switches": [list(w) for w in ctrl.switches], **ph})
        print(f"seed {sd}: {'SUCCESS' if ok else ph['phase']}, balance {summ['balance_s']:.2f} s, first swing-up "
              f"min {ph['first_min']:.2f} rad, retries {ctrl.retries}, misses {ctrl.misses}/{len(ctrl.replan_ms)}, "
              f"20-step theta error {_rms(err):.2f} rad RMS",
              flush=True)
    env.close()
    res = {"runs": [str(r) for r in runs], "episodes": args.episodes, "kind": args.kind,
           "max_points": s.max_points, "fit_iter": s.fit_iter, "n_train": int(model.gp.X.shape[0]),
           "steps_pooled": sum(len(t.t) for t in trajs), "fit_s": fit_s, "fit_nll": float(rep.nll),
           "balance_model": bal_name, "plan_cost": float(plan.cost), "plan_theta_end": float(X[-1, 0]),
           "target": float(plan.target), "mpc": args.mpc or [], "swing": args.swing or [],
           "label": args.label, "results": eps, "openloop": ol,
           "theta_err20_rms_played": _rms(sum((e["theta_err20"] for e in eps), [])),
           "theta_err20_rms_held_out": _rms(sum(held.values(), [])) if held else None,
           "held_out_runs": list(held),
           "success": sum(e["success"] for e in eps), "played": len(eps)}
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(f"{res['success']} / {res['played']} episodes succeeded; {args.out}")
    return res


def loop(args) -> None:
    """`dfsb learn --kind KIND --episodes N --no-gif --threads 1` per seed with settings overrides
    (``--mpc`` / ``--swing`` / ``--learn KEY=VALUE``), into OUT/<label>_s<seed>/ (skipped when
    its learn.json exists), so that learn_seeds.py --summary / --table and ``phases`` read them."""
    from dfsb.cli import bound_threads
    from dfsb.learn import LearnSettings, learn_command

    restore = bound_threads(1)
    try:
        s = _settings(args, base=LearnSettings(gif=False))
        for sd in _seeds(args.seeds):
            out = Path(args.out) / f"{args.label}_s{sd}"
            if (out / "learn.json").exists():
                continue
            r = learn_command(args.kind, out, episodes=args.episodes, seed=sd, quiet=True, settings=s)
            n = len(r["episodes"]) - 1
            print(f"seed {sd}: {'success' if r['success'] else 'no success'} after {n} episodes, "
                  f"interaction {r['interaction_s']}", flush=True)
    finally:
        restore()


def loop_errors(args) -> None:
    """The loop's own episode-1 model (refitted on episode 0 as `dfsb learn` does, by
    `examples/learn_errors.py`'s ``fitted``) and its 20-step theta error on episode 1's first 200
    steps, the same windows ``ceiling --errors-on`` scores a fixed model on."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("learn_errors", Path(__file__).with_name("learn_errors.py"))
    le = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(le)
    allerr = []
    for run in args.runs:
        d = np.load(Path(run) / "episodes.npz")
        dyn = le.fitted(d, args.kind, (0,))
        err = theta_errors(dyn, d["ep1_theta"], d["ep1_alpha"], d["ep1_u"])
        allerr += err
        print(f"{run}: {_rms(err):.3f} rad RMS (n = {len(err)})", flush=True)
    print(f"{len(args.runs)} runs, the loop's episode-1 model: 20-step theta RMS error {_rms(allerr):.3f} rad "
          f"(n = {len(allerr)})")


# --------------------------------------------------------------------------- tables


PHASES = ("success", "no arrival", "arrived, no catch", "caught, fell")


def phases(args) -> None:
    """Per learning-episode number and over all: the failure phases of the runs' MPC episodes."""
    rows, catches = {}, []
    for run in map(Path, args.runs):
        meta = json.loads((run / "learn.json").read_text())
        d = np.load(run / "episodes.npz")
        for e in meta["episodes"]:
            if e["episode"] == 0:
                continue
            i = e["episode"]
            ph = phase(d[f"ep{i}_theta"], d[f"ep{i}_phase"], e["success"])
            rows.setdefault(i, []).append(ph)
            rows.setdefault("all", []).append(ph)
            catches += lqr_catches(d[f"ep{i}_phase"], d[f"ep{i}_u"], e["success"])
    if args.detail:
        print("| run | episode | phase | first swing-up: closest (rad) | slowest within 0.5 rad (rad/s) "
              "| LQR switches: step, rad, rad/s | LQR steps | retries | balance s |")
        print("| --- " * 9 + "|")
        for run in map(Path, args.runs):
            meta = json.loads((run / "learn.json").read_text())
            d = np.load(run / "episodes.npz")
            for e in meta["episodes"][1:]:
                i = e["episode"]
                ph = phase(d[f"ep{i}_theta"], d[f"ep{i}_phase"], e["success"])
                sw = " ".join(f"{w['step']}:{w['error']:.2f}/{w['rate']:+.1f}" for w in e["switches"]) or "-"
                sp = "-" if ph["arrive_speed"] is None else f"{ph['arrive_speed']:.1f}"
                print(f"| {run.name.split('_')[-1]} | {i} | {ph['phase']} | {ph['first_min']:.2f} | {sp} | {sw} "
                      f"| {ph['lqr_steps']} | {e['retries']} | {e['balance_s']:.2f} |")
        print()
    print("| learning episode | played | " + " | ".join(PHASES) + " | first swing-up arrived "
          "(within 0.5 rad by step 200) | of the successes: first swing-up arrived |")
    print("| --- " * (len(PHASES) + 4) + "|")
    for key in sorted((k for k in rows if k != "all")) + ["all"]:
        r = rows[key]
        cnt = [sum(x["phase"] == ph for x in r) for ph in PHASES]
        ok = [x for x in r if x["phase"] == "success"]
        print(f"| {key} | {len(r)} | " + " | ".join(str(c) for c in cnt)
              + f" | {sum(x['first_arrived'] for x in r)} | {sum(x['first_arrived'] for x in ok)} of {len(ok)} |")
    held = [c for c in catches if c["held"]]
    fell = [c for c in catches if not c["held"]]
    print(f"\nLQR catches (stretches of LQR steps): {len(catches)}; held to the success {len(held)} "
          f"({sum(c['box_after'] is not None for c in held)} of them touched the set-point box); fell {len(fell)}, "
          f"{sum(c['box_after'] is not None for c in fell)} of them after the set-point reached the box "
          f"(median {np.median([c['box_after'] for c in fell if c['box_after'] is not None] or [math.nan]):.0f} "
          f"steps after the switch)")


def table(args) -> None:
    def f2(v):
        return "-" if v is None else f"{v:.2f}"

    print("| model | data | windows | overrides | balance on | plan theta_H | success / played | "
          + " | ".join(PHASES[1:]) + " | first swing-up arrived | deadline misses / replans "
          "| 20-step theta RMS: played / held-out (rad) | LQR catches: held / fell (of them after the box) |")
    print("| --- " * (11 + len(PHASES) - 1) + "|")
    for f in args.results:
        r = json.loads(Path(f).read_text())
        eps = r["results"]
        cnt = [sum(e["phase"] == ph for e in eps) for ph in PHASES[1:]]
        over = " ".join(r.get("mpc", []) + r.get("swing", [])) or "-"
        print(f"| {r.get('label') or Path(f).stem} | {len(r['runs'])} runs, episodes {r['episodes']} "
              f"({r['steps_pooled']} steps) | {r['n_train']} | {over} | {r['balance_model']} | {r['plan_theta_end']:+.2f} "
              f"| {r['success']} / {r['played']} ({r['success'] / max(r['played'], 1):.2f}) | "
              + " | ".join(str(c) for c in cnt)
              + f" | {sum(e['first_arrived'] for e in eps)} | {sum(e['misses'] for e in eps)} / "
              f"{sum(e['replans'] for e in eps)} | {f2(r.get('theta_err20_rms_played'))} / "
              f"{f2(r.get('theta_err20_rms_held_out'))} | {_catch_cell(eps)} |")


def _catch_cell(eps) -> str:
    if not all("catches" in e for e in eps):
        return "-"
    c = [x for e in eps for x in e["catches"]]
    fell = [x for x in c if not x["held"]]
    return f"{sum(x['held'] for x in c)} / {len(fell)} ({sum(x['box_after'] is not None for x in fell)})"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("ceiling")
    c.add_argument("out")
    c.add_argument("runs", nargs="+")
    c.add_argument("--kind", default="sp")
    c.add_argument("--episodes", default="all")
    c.add_argument("--max-points", type=int, default=800)
    c.add_argument("--fit-iter", type=int, default=80)
    c.add_argument("--fit-seed", type=int, default=0)
    c.add_argument("--seeds", default="0-19")
    c.add_argument("--mpc", action="append", metavar="KEY=VALUE")
    c.add_argument("--swing", action="append", metavar="KEY=VALUE")
    c.add_argument("--label", default=None)
    c.add_argument("--errors-on", nargs="+", metavar="RUN_DIR",
                   help="also the fixed model's 20-step theta error on these runs' episode 1")
    lp = sub.add_parser("loop")
    lp.add_argument("out")
    lp.add_argument("seeds")
    lp.add_argument("--label", required=True)
    lp.add_argument("--kind", default="sp")
    lp.add_argument("--episodes", type=int, default=5)
    lp.add_argument("--mpc", action="append", metavar="KEY=VALUE")
    lp.add_argument("--swing", action="append", metavar="KEY=VALUE")
    lp.add_argument("--learn", action="append", metavar="KEY=VALUE")
    ph = sub.add_parser("phases")
    ph.add_argument("runs", nargs="+")
    ph.add_argument("--detail", action="store_true", help="also one row per episode")
    le = sub.add_parser("loop-errors")
    le.add_argument("runs", nargs="+")
    le.add_argument("--kind", default="sp")
    t = sub.add_parser("table")
    t.add_argument("results", nargs="+")
    a = ap.parse_args(argv)
    {"ceiling": ceiling, "loop": loop, "phases": phases, "table": table, "loop-errors": loop_errors}[a.cmd](a)


if __name__ == "__main__":
    main()
