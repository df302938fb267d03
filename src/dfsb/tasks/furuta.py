"""Open-loop iLQG swing-up of the Furuta pendulum on a learned model (Appendix 5.1, Figure 5).

The swing-up as settings and cost terms on the generic control package: the planning
dynamics (``dfsb.control.PlanningDynamics``: the learned SP model of theta plus its alpha ARX
model on histories) and the box-constrained iLQG (``dfsb.control.ilqg``).  The cost (``swingup_costs``) asks for theta at
+pi or -pi with theta_H - theta_{H-1} = 0 at the horizon end, small set-points, set-point rates
and accelerations, a stiff hinge above 95 % of the plant's rate limit, and a hinge on the wrist
acceleration the ARX predicts beyond what the training data contain (else the plan lives off
the ARX model's spurious high-frequency gain); the box of the iLQG is [-u_max, u_max].  Several resonant sinusoids seed the optimiser; both directions are planned and
the plan with the lower model cost is kept (the plant is never consulted while planning).

The plan is then played open loop on the MuJoCo plant from rest (``swingup_on_plant``).
Success (DESIGN.md, "Metrics"): within the last ``SUCCESS_WINDOW_S`` of the plan the plant's
pendulum is within ``THETA_TOL`` of upright (mod 2 pi) while slower than ``SPEED_TOL`` (the
thresholds of ``dfsb.plant.swingup``).  See docs/swingup.md.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..control import (ILQGResult, PenaltyCost, PlanningDynamics, QuadraticTerminalCost, ilqg,
                       trajectory_costs, wrap_angle)
from ..errors import DfsbError

__all__ = [
    "SPEED_TOL",
    "SUCCESS_WINDOW_S",
    "THETA_TOL",
    "SwingupPlan",
    "SwingupSettings",
    "evaluate_on_plant",
    "initial_guesses",
    "plan_swingup",
    "swingup_command",
    "swingup_costs",
    "swingup_on_plant",
    "swingup_mpc",
    "swingup_rounds",
    "with_trajectory_data",
    "pendulum_energy",
    "training_acceleration",
]

THETA_TOL = 0.3          # rad, |theta - pi| (mod 2 pi) counted as upright (DESIGN.md)
SPEED_TOL = 1.0          # rad/s, |theta_dot| counted as "small" (as dfsb.plant.swingup)
SUCCESS_WINDOW_S = 0.25  # s, the part of the plan's end where success is looked for
RMSE_STEPS = 100         # predicted-vs-plant RMSE over steps 1..100 (0.71 s, the paper's claim)


@dataclass(frozen=True)
class SwingupSettings:
    """Horizon, weights and optimiser budget of the swing-up (defaults: docs/swingup.md)."""

    horizon: int = 180            # steps of 1/140 s: 1.29 s (the plant's own feasibility
    #                               search, dfsb.plant.swingup, first reaches upright at 1.29 s)
    tail: int = 70                # steps played after the plan (set-point held), figure only
    q_theta: float = 200.0        # terminal weight on (theta_H - target)^2, rad^-2
    q_speed: float = 2.0          # terminal weight on ((theta_H - theta_{H-1}) / dt)^2, (rad/s)^-2
    q_alpha_end: float = 0.0      # terminal weight on alpha_H^2 (the arm centred at the arrival), rad^-2
    r_u: float = 1e-3             # running weight on u_k^2
    r_du: float = 2e-5            # on the set-point rate^2, (rad/s)^-2
    r_ddu: float = 1e-7           # on the set-point acceleration^2, (rad/s^2)^-2
    w_rate: float = 100.0         # hinge above rate_fraction * rate_max
    rate_fraction: float = 0.95
    w_acc: float = 1e-2           # hinge on the ARX wrist acceleration above acc_max
    acc_max: float | None = None  # rad/s^2; None: the largest |alpha_ddot| of the training windows
    max_iter: int = 150           # iLQG iterations per run
    starts: int = 2               # initial guesses optimised per direction
    targets: tuple = (math.pi, -math.pi)


def training_acceleration(model, name: str) -> float:
    """Largest |q_k - 2 q_{k-1} + q_{k-2}| / dt^2 of a position over the model's training
    windows: where the model has seen the wrist move, and so where its predictions hold."""
    sl = model.layout[name]
    X = model.gp.X
    if X is None or sl.stop - sl.start < 3:
        return float("inf")
    a = (X[:, sl.start] - 2 * X[:, sl.start + 1] + X[:, sl.start + 2]).abs().max()
    return float(a) / model.config.dt ** 2


def swingup_costs(dyn: "PlanningDynamics", settings: SwingupSettings, dt: float, rate_max: float,
                  target: float):
    """(running, terminal) costs of the swing-up towards ``target`` (pi or -pi).

    Running: set-point effort, rate (+ a hinge above ``rate_fraction`` of the plant's limit),
    acceleration, and a hinge on the wrist acceleration that the ARX predicts, above the largest
    one in the training data (keeps the plan where the ARX and GP models were identified).
    Terminal: (theta_H - target)^2 and ((theta_H - theta_{H-1}) / dt)^2 (near-zero speed), and
    with ``q_alpha_end`` > 0 alpha_H^2 (the arm near its centre at the arrival).
    """
    s = settings
    n, iu, ia = dyn.n, dyn.i_u, dyn.i_alpha
    acc_max = s.acc_max if s.acc_max is not None else training_acceleration(dyn.model, dyn.other)

    def z(**coef):
        c = np.zeros(n + 1)
        for idx, v in coef.items():
            c[n if idx == "u" else int(idx[1:])] = v
        return c
    terms = [
        ("u", z(u=1.0), s.r_u, 0.0, np.inf),
        ("rate", z(**{"u": 1 / dt, f"x{iu}": -1 / dt}), s.r_du, s.w_rate, s.rate_fraction * rate_max),
        ("acc", z(**{"u": 1 / dt ** 2, f"x{iu}": -2 / dt ** 2, f"x{iu + 1}": 1 / dt ** 2}), s.r_ddu, 0.0, np.inf),
        ("alpha_acc", z(**{f"x{ia}": 1 / dt ** 2, f"x{ia + 1}": -2 / dt ** 2, f"x{ia + 2}": 1 / dt ** 2}),
         0.0, s.w_acc, acc_max),
    ]
    running = PenaltyCost(n, terms)
    e0 = np.zeros(n)
    e0[dyn.i_theta] = 1.0
    e1 = np.zeros(n)
    e1[dyn.i_theta] = 1.0
    e1[dyn.i_theta + 1] = -1.0
    Qf = s.q_theta * np.outer(e0, e0) + s.q_speed / dt ** 2 * np.outer(e1, e1)
    if s.q_alpha_end > 0:
        ea = np.zeros(n)
        ea[ia] = 1.0
        Qf = Qf + s.q_alpha_end * np.outer(ea, ea)
    x_ref = np.zeros(n)
    x_ref[dyn.i_theta:dyn.i_theta + 2] = target
    return running, QuadraticTerminalCost(Qf, x_ref)


def initial_guesses(horizon: int, dt: float, u_max: float, rate_max: float,
                    period: float) -> np.ndarray:
    """Resonant pumping set-points (G, H): sinusoids near the pendulum's natural frequency
    (1/period and below, since large swings are slower), constant or growing amplitude, both
    signs, faded in over 0.25 s (no rate step from rest), rate- and range-limited like the
    plant's limiter."""
    from ..plant.sim import limit_setpoints
    from ..plant.params import FurutaParams

    t = np.arange(horizon) * dt
    T = horizon * dt
    p = FurutaParams(u_max=u_max, rate_max=0.9 * rate_max, sample_rate=1.0 / dt)
    out = []
    f0 = 1.0 / period
    fade = np.sin(0.5 * np.pi * np.minimum(t / 0.25, 1.0)) ** 2
    for f in (0.75 * f0, 0.85 * f0, 0.95 * f0, 1.05 * f0):
        for amp in (0.5, 0.9):
            for env in (np.ones_like(t), np.minimum(1.0, 0.3 + t / T)):
                for sign in (1.0, -1.0):
                    req = sign * amp * u_max * fade * env * np.sin(2 * np.pi * f * t)
                    out.append(limit_setpoints(req, p))
    return np.asarray(out)


# --------------------------------------------------------------------------- planning


@dataclass
class SwingupPlan:
    """The chosen plan: set-points U (H,), predicted states X (H+1, n), its target, cost,
    the iLQG result and a table of every run (guess, target, cost, iterations, time)."""

    U: np.ndarray
    X: np.ndarray
    target: float
    cost: float
    result: ILQGResult
    runs: list
    seconds: float

    @property
    def theta(self) -> np.ndarray:
        return self.X[:, 0]


def plan_swingup(dyn: PlanningDynamics, params=None, settings: SwingupSettings | None = None,
                 quiet: bool = True, guesses: np.ndarray | None = None,
                 compiled: bool = False) -> SwingupPlan:
    """iLQG from the best ``settings.starts`` guesses towards each target; the plan with the
    lowest model cost wins.  ``guesses`` (G, H): set-point sequences to consider besides the
    resonant sinusoids (e.g. a previous plan).  ``compiled``: the same iterations by
    ``CompiledPlanner`` (plans equal to rounding) where the model has a compiled form, ``ilqg``
    where it has none (generic kernel parts, e.g. pi-der)."""
    from ..plant.params import FurutaParams

    p = params or FurutaParams()
    s = settings or SwingupSettings()
    dt = 1.0 / p.sample_rate
    t0 = time.perf_counter()
    x0 = dyn.rest_state()
    G = initial_guesses(s.horizon, dt, p.u_max, p.rate_max, p.pendulum_period)
    if guesses is not None:
        G = np.vstack([np.clip(np.atleast_2d(guesses), -p.u_max, p.u_max), G])
    XG = dyn.simulate(x0, G)
    planner = None
    if compiled:
        from ..control.compiled import CompiledPlanner
        try:
            planner = CompiledPlanner(dyn, *swingup_costs(dyn, s, dt, p.rate_max, s.targets[0]))
        except DfsbError:
            planner = None
    runs, best = [], None
    for target in s.targets:
        rc, tc = swingup_costs(dyn, s, dt, p.rate_max, target)
        if planner is not None:
            planner.set_costs(rc, tc)
            gc = planner.costs(XG, G)
        else:
            gc = trajectory_costs(rc, tc, XG, G[:, :, None])
        for g in np.argsort(gc)[: s.starts]:
            t1 = time.perf_counter()
            if planner is not None:
                res = planner.plan(x0, G[g], -p.u_max, p.u_max, max_iter=s.max_iter, tol=1e-7)
            else:
                res = ilqg(dyn, rc, tc, x0, G[g][:, None], -p.u_max, p.u_max,
                           max_iter=s.max_iter, dynamics_jac=dyn.jacobians, tol=1e-7)
            runs.append({"guess": int(g), "target": float(target), "guess_cost": float(gc[g]),
                         "cost": float(res.cost), "iterations": res.iterations,
                         "message": res.message, "seconds": time.perf_counter() - t1,
                         "theta_end": float(res.X[-1, 0])})
            if not quiet:
                print(f"[dfsb swingup] target {target:+.3f}: guess {g} cost {gc[g]:.4g} -> "
                      f"{res.cost:.4g} in {res.iterations} iterations "
                      f"({runs[-1]['seconds']:.1f} s, {res.message})", file=sys.stderr, flush=True)
            if best is None or res.cost < best[1].cost:
                best = (target, res)
    target, res = best
    return SwingupPlan(U=res.U[:, 0].copy(), X=res.X.copy(), target=float(target),
                       cost=float(res.cost), result=res, runs=runs,
                       seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------- the plant


def evaluate_on_plant(plan: SwingupPlan, dyn: PlanningDynamics, params=None, seed: int = 0,
                      settings: SwingupSettings | None = None) -> dict:
    """Play the plan open loop on the MuJoCo plant from rest (plus ``tail`` steps holding the
    last set-point) and score it against DESIGN.md's swing-up metric."""
    from ..plant.params import FurutaParams
    from ..plant.sim import FurutaPlant, limit_setpoints

    p = params or FurutaParams()
    s = settings or SwingupSettings()
    Hh = plan.U.shape[0]
    req = np.concatenate([plan.U, np.full(max(s.tail, 1), plan.U[-1])])
    sent = limit_setpoints(req, p)
    limiter = float(np.abs(sent - req).max())
    # the model's prediction of what is actually sent (the plan itself unless the limiter acts)
    X_sent = dyn.simulate(dyn.rest_state(), sent[:Hh])[0] if limiter > 0 else plan.X
    sim = FurutaPlant(p, seed=seed).simulate(req, initial_theta=0.0)
    theta = sim.measured.column("theta")
    theta_dot = sim.truth["theta_dot"]
    err = wrap_angle(theta - np.pi)
    k_rmse = np.arange(1, min(RMSE_STEPS, Hh) + 1)
    rmse = float(np.sqrt(np.mean((X_sent[k_rmse, 0] - theta[k_rmse]) ** 2)))
    rmse_all = float(np.sqrt(np.mean((X_sent[1:, 0] - theta[1:Hh + 1]) ** 2)))
    win = np.arange(max(0, Hh - int(round(SUCCESS_WINDOW_S * p.sample_rate))), Hh + 1)
    ok = win[(np.abs(err[win]) < THETA_TOL) & (np.abs(theta_dot[win]) < SPEED_TOL)]
    kb = int(win[np.argmin(err[win] ** 2 + (theta_dot[win] / 10.0) ** 2)])
    upright = np.flatnonzero(np.abs(err) < THETA_TOL)
    w0 = 2 * np.pi / p.pendulum_period
    theta_dot_pred = np.diff(X_sent[:, 0]) * p.sample_rate   # backward differences, k = 1..H
    e_plant = pendulum_energy(theta[1:Hh + 1], theta_dot[1:Hh + 1], w0)
    e_pred = pendulum_energy(X_sent[1:, 0], theta_dot_pred, w0)
    return {
        "keys": {"success": bool(ok.size), "final_theta_error": float(abs(err[Hh])),
                 "predicted_vs_plant_rmse": rmse},
        "t": sim.measured.t, "theta_plant": theta, "theta_dot_plant": theta_dot,
        "alpha_plant": sim.measured.column("alpha"), "u_sent": sent, "theta_pred": X_sent[:, 0],
        "alpha_pred": X_sent[:, dyn.i_alpha], "truth": sim.truth, "measured": sim.measured,
        "detail": {
            "final_theta_dot": float(theta_dot[Hh]),
            "final_theta_error_predicted": float(abs(wrap_angle(X_sent[Hh, 0] - np.pi))),
            "final_theta_dot_predicted": float((X_sent[Hh, 0] - X_sent[Hh - 1, 0]) * p.sample_rate),
            "success_steps": [int(k) for k in ok],
            "first_success_step": int(ok[0]) if ok.size else None,
            "best_step": kb, "best_theta_error": float(abs(err[kb])),
            "best_theta_dot": float(theta_dot[kb]),
            "first_upright_step": int(upright[0]) if upright.size else None,
            "predicted_vs_plant_rmse_whole_plan": rmse_all,
            "energy_end_plant": float(e_plant[-1]), "energy_end_predicted": float(e_pred[-1]),
            "energy_max_plant": float(e_plant.max()), "energy_max_predicted": float(e_pred.max()),
            "rate_limiter_max_change": limiter,
            "max_abs_setpoint": float(np.abs(sent[:Hh]).max()),
            "max_abs_rate": float(np.abs(np.diff(sent[:Hh], prepend=0.0)).max() * p.sample_rate),
        },
    }


def pendulum_energy(theta, theta_dot, w0: float) -> np.ndarray:
    """Energy of the pendulum alone in units of the upright rest value (1 = exactly enough to
    stand upright, 0 = hanging at rest): (1 - cos theta) / 2 + (theta_dot / w0)^2 / 4, w0 the
    small-oscillation frequency (arm held still)."""
    theta, theta_dot = np.asarray(theta), np.asarray(theta_dot)
    return 0.5 * (1.0 - np.cos(theta)) + 0.25 * (theta_dot / w0) ** 2


def _diagnose(ev: dict, plan: SwingupPlan, Hh: int) -> str:
    """One sentence on why a failed swing-up failed (plan vs model vs plant)."""
    d = ev["detail"]
    if ev["keys"]["success"]:
        return (f"swing-up reached |theta - pi| < {THETA_TOL} rad with |theta_dot| < {SPEED_TOL} "
                f"rad/s at step {d['first_success_step']} of {Hh}")
    if d["final_theta_error_predicted"] > THETA_TOL or abs(d["final_theta_dot_predicted"]) > SPEED_TOL:
        return ("the plan itself does not reach upright on the model (predicted |theta - pi| = "
                f"{d['final_theta_error_predicted']:.3f} rad, theta_dot = "
                f"{d['final_theta_dot_predicted']:.2f} rad/s): an optimiser or horizon problem")
    more = "more" if d["energy_end_plant"] > d["energy_end_predicted"] else "less"
    return ("the model's plan reaches upright but the plant does not follow it: model error "
            f"(predicted-vs-plant RMSE {ev['keys']['predicted_vs_plant_rmse']:.3f} rad over the "
            f"first {RMSE_STEPS} steps, {d['predicted_vs_plant_rmse_whole_plan']:.3f} rad over "
            f"the whole plan; at the plan's end the plant's pendulum has {more} energy than "
            f"predicted: {d['energy_end_plant']:.2f} vs {d['energy_end_predicted']:.2f} of the "
            "upright rest energy)")


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: None if o != o else o))
    os.replace(tmp, path)


def swingup_on_plant(model, arx, out, seed: int = 0, quick: bool = False, quiet: bool = False,
                     *, params=None, settings: SwingupSettings | None = None,
                     gif: bool = True) -> dict:
    """Plan on the model, play on the plant, draw ``out/fig5_swingup.png`` (and
    ``out/swingup.gif`` where headless rendering works).  Returns {"keys": {success,
    final_theta_error, predicted_vs_plant_rmse}, "detail": {...}} (the study's contract)."""
    from ..figures import fig5_swingup
    from ..plant.params import FurutaParams

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    p = params or FurutaParams()
    s = settings or (SwingupSettings(max_iter=120, starts=1) if quick else SwingupSettings())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # many small operations: one thread is fastest (dfsb.control)
    try:
        dyn = PlanningDynamics(model, arx)
        plan = plan_swingup(dyn, p, s, quiet=quiet)
    finally:
        torch.set_num_threads(threads)
    ev = evaluate_on_plant(plan, dyn, p, seed, s)
    Hh = s.horizon
    note = _diagnose(ev, plan, Hh)
    hist = plan.result.history
    it_ms = 1e3 * np.mean([sum(h["time"].values()) for h in hist]) if hist else float("nan")
    detail = {
        **ev["detail"],
        "note": note,
        "horizon_steps": Hh, "horizon_s": Hh / p.sample_rate, "target": plan.target,
        "plan_cost": plan.cost, "iterations": plan.result.iterations,
        "converged": plan.result.converged, "message": plan.result.message,
        "planning_s": plan.seconds, "ms_per_iteration": float(it_ms), "runs": plan.runs,
        "success_rule": (f"|wrap(theta - pi)| < {THETA_TOL} rad and |theta_dot| < {SPEED_TOL} "
                         f"rad/s at some step of the last {SUCCESS_WINDOW_S} s of the plan; "
                         "final_theta_error at the plan's last step"),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(s).items()},
        "seed": seed, "quick": bool(quick),
        "u_plan": [float(v) for v in plan.U],
        "theta_plan": [float(v) for v in ev["theta_pred"]],
        "theta_plant": [float(v) for v in ev["theta_plant"][:Hh + 1]],
    }
    fig5_swingup(ev["t"], ev["theta_pred"], ev["theta_plant"], ev["u_sent"], -p.u_max, p.u_max,
                 out / "fig5_swingup.png", ev["keys"]["success"], horizon=Hh * p.dt,
                 target=plan.target, alpha=ev["alpha_plant"], alpha_plan=ev["alpha_pred"],
                 window=(max(0, Hh - int(round(SUCCESS_WINDOW_S * p.sample_rate))) * p.dt, Hh * p.dt),
                 rmse=ev["keys"]["predicted_vs_plant_rmse"])
    detail["gif"] = None
    if gif:
        try:
            from ..plant.viz import render_gif
            render_gif(p, ev["truth"], out / "swingup.gif", max_seconds=(Hh + s.tail) * p.dt)
            detail["gif"] = "swingup.gif"
        except Exception as exc:  # rendering is optional: no OpenGL, no GIF
            detail["gif_skipped"] = " ".join(str(exc).split())[:300]
    if not quiet:
        k = ev["keys"]
        print(f"[dfsb swingup] {'success' if k['success'] else 'no success'}: |theta - pi| at the "
              f"plan's end {k['final_theta_error']:.3f} rad, predicted-vs-plant RMSE "
              f"{k['predicted_vs_plant_rmse']:.3f} rad ({note})", file=sys.stderr, flush=True)
    return {"keys": ev["keys"], "detail": detail}


def with_trajectory_data(model, traj):
    """A copy of ``model`` whose GP is also conditioned on the windows of ``traj`` (a plant run
    from rest; its first sample is repeated as the rest history before it).  The
    hyperparameters and the target normalisation stay as trained: no refit."""
    import tempfile

    from ..data import Trajectory
    from ..model import DynamicsModel

    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "m.pt")
        new = DynamicsModel.load(Path(tmp) / "m.pt")
    L = max(new.spec.lags, new.spec.input_lags)
    cols = {k: np.concatenate([np.full(L, v[0]), v]) for k, v in traj.columns.items()}
    padded = Trajectory(t=np.arange(len(traj) + L) * traj.dt, columns=cols, source=traj.source)
    w = new.windows([padded], max_points=None)
    gp = new.gp
    X = new.prepare(w.X)
    y = gp.standardise(X, w.y)
    gp.X = torch.cat([gp.X, X])
    gp.y = torch.cat([gp.y, y])
    gp._cache = None
    return new


def swingup_rounds(model, arx, out, rounds: int = 3, seed: int = 0, quiet: bool = False, *,
                   params=None, settings: SwingupSettings | None = None) -> dict:
    """Model-based RL rounds (a diagnostic, not the study's metric): plan, play on the plant,
    condition the GP on the run (``with_trajectory_data``, hyperparameters fixed), replan
    warm-started from the last plan, until success or ``rounds`` extra rounds.  Writes
    ``out/fig5_round{r}.png``; returns {"rounds": [...], "success_round": r or None}."""
    from ..figures import fig5_swingup
    from ..plant.params import FurutaParams

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    p = params or FurutaParams()
    s = settings or SwingupSettings()
    cur, prev, table = model, None, []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for r in range(rounds + 1):
            dyn = PlanningDynamics(cur, arx)
            plan = plan_swingup(dyn, p, s, quiet=quiet, guesses=prev)
            ev = evaluate_on_plant(plan, dyn, p, seed + r, s)
            d = ev["detail"]
            table.append({"round": r, "training_points": int(cur.gp.X.shape[0]), **ev["keys"],
                          "final_theta_dot": d["final_theta_dot"], "best_theta_error": d["best_theta_error"],
                          "best_theta_dot": d["best_theta_dot"], "energy_end_plant": d["energy_end_plant"],
                          "energy_end_predicted": d["energy_end_predicted"], "plan_cost": plan.cost,
                          "predicted_vs_plant_rmse_whole_plan": d["predicted_vs_plant_rmse_whole_plan"]})
            fig5_swingup(ev["t"], ev["theta_pred"], ev["theta_plant"], ev["u_sent"], -p.u_max, p.u_max,
                         out / f"fig5_round{r}.png", ev["keys"]["success"], horizon=s.horizon * p.dt,
                         target=plan.target, alpha=ev["alpha_plant"], alpha_plan=ev["alpha_pred"],
                         rmse=ev["keys"]["predicted_vs_plant_rmse"])
            if not quiet:
                k = ev["keys"]
                print(f"[dfsb swingup] round {r}: success {k['success']}, final |theta - pi| "
                      f"{k['final_theta_error']:.3f} rad, RMSE {k['predicted_vs_plant_rmse']:.3f} rad",
                      file=sys.stderr, flush=True)
            if ev["keys"]["success"]:
                break
            cur, prev = with_trajectory_data(cur, ev["measured"]), plan.U[None]
    finally:
        torch.set_num_threads(threads)
    ok = [t["round"] for t in table if t["success"]]
    return {"rounds": table, "success_round": ok[0] if ok else None}


def swingup_mpc(model, arx, replan_every: int = 10, seed: int = 0, *, params=None,
                settings: SwingupSettings | None = None, iterations: int = 10,
                min_remaining: int = 15, quiet: bool = True) -> dict:
    """Shrinking-horizon MPC on the plant (a diagnostic beside the open-loop metric, not in
    real time): plan to reach upright at step H as ``plan_swingup`` does, play ``replan_every``
    set-points, rebuild the history state from the *measured* angles and the set-points sent,
    replan (warm start: the rest of the previous plan, ``iterations`` iLQG iterations) until
    fewer than ``min_remaining`` steps are left, play the rest, and score like the open loop.
    The measurements restart the model's prediction at every replan, which removes the drift
    an open-loop plan accumulates."""
    from ..plant.params import FurutaParams
    from ..plant.sim import FurutaPlant

    p = params or FurutaParams()
    s = settings or SwingupSettings()
    Hh = s.horizon
    dyn = PlanningDynamics(model, arx)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        plan = plan_swingup(dyn, p, s)
        target, U = plan.target, plan.U.copy()
        plant = FurutaPlant(p, seed=seed)
        m0 = plant.reset(0.0)
        alpha, theta, sent = [m0[0]], [m0[1]], []
        n_replans, replan_s = 0, []
        k = 0
        while k < Hh + s.tail:
            if 0 < k < Hh and (k % replan_every == 0) and Hh - k >= min_remaining:
                x = dyn.state_from_history(theta, alpha, sent)
                rc, tc = swingup_costs(dyn, replace(s, horizon=Hh - k), p.dt, p.rate_max, target)
                t1 = time.perf_counter()
                res = ilqg(dyn, rc, tc, x, U[k:Hh, None], -p.u_max, p.u_max, max_iter=iterations,
                           dynamics_jac=dyn.jacobians, tol=1e-7)
                replan_s.append(time.perf_counter() - t1)
                U[k:Hh] = res.U[:, 0]
                n_replans += 1
            u = U[k] if k < Hh else U[Hh - 1]
            meas = plant.step(u)
            sent.append(plant.last_u)
            alpha.append(meas[0])
            theta.append(meas[1])
            k += 1
    finally:
        torch.set_num_threads(threads)
    theta = np.asarray(theta)
    # the plant's true speed is not kept by step(): central differences of the measurement
    theta_dot = np.gradient(theta) * p.sample_rate
    err = wrap_angle(theta - np.pi)
    win = np.arange(max(0, Hh - int(round(SUCCESS_WINDOW_S * p.sample_rate))), Hh + 1)
    ok = win[(np.abs(err[win]) < THETA_TOL) & (np.abs(theta_dot[win]) < SPEED_TOL)]
    if not quiet:
        print(f"[dfsb swingup] MPC every {replan_every} steps: success {bool(ok.size)}, final "
              f"|theta - pi| {abs(err[Hh]):.3f} rad", file=sys.stderr, flush=True)
    return {"success": bool(ok.size), "final_theta_error": float(abs(err[Hh])),
            "final_theta_dot": float(theta_dot[Hh]), "first_success_step": int(ok[0]) if ok.size else None,
            "best_theta_error": float(np.abs(err[win]).min()), "replans": n_replans,
            "replan_ms_mean": 1e3 * float(np.mean(replan_s)) if replan_s else 0.0,
            "seconds": time.perf_counter() - t0, "theta": theta, "u_sent": np.asarray(sent),
            "alpha": np.asarray(alpha), "theta_plan0": plan.theta, "target": target}


def swingup_command(model_path, out, seed: int = 0, quiet: bool = False,
                    settings: SwingupSettings | None = None) -> dict:
    """``dfsb swingup --model MODEL --out DIR``: load the model and its stored ARX model,
    swing up on the plant, write fig5_swingup.png and swingup.json, print a summary."""
    from ..model import DynamicsModel

    model = DynamicsModel.load(model_path)
    arxs = model.arx_predictors()
    others = [p for p in model.spec.positions if p != model.spec.target]
    name = others[0] if len(others) == 1 else "alpha"
    if name not in arxs:
        raise DfsbError(f"{model_path}: the model has no ARX model of {name!r} stored with it "
                        "(fit one with ARXModel.select and model.attach_arx, as dfsb reproduce does)")
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DfsbError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    res = swingup_on_plant(model, arxs[name], out, seed=seed, quick=False, quiet=quiet,
                           settings=settings)
    _write_json(out / "swingup.json", {"swingup": res["keys"], "swingup_detail": res["detail"],
                                       "model": str(model_path)})
    k, d = res["keys"], res["detail"]
    print(f"swing-up {'succeeded' if k['success'] else 'failed'}: closest in the last "
          f"{SUCCESS_WINDOW_S} s |theta - pi| = {d['best_theta_error']:.3f} rad at "
          f"{d['best_theta_dot']:.2f} rad/s (step {d['best_step']}); at the plan's end "
          f"{k['final_theta_error']:.3f} rad, {d['final_theta_dot']:.2f} rad/s; "
          f"predicted-vs-plant RMSE over the first {RMSE_STEPS} steps = "
          f"{k['predicted_vs_plant_rmse']:.3f} rad; plan {d['iterations']} iLQG iterations in "
          f"{d['planning_s']:.1f} s; {out / 'fig5_swingup.png'}, {out / 'swingup.json'}")
    return res
