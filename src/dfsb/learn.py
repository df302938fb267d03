"""``dfsb learn``: model-based reinforcement learning on a plant through its Gymnasium env.

Episode 0 explores from rest (an excitation of ``excitation_s`` seconds); every later
episode (from rest, at most ``episode_s`` seconds) refits the model on all data so far
(hyperparameters warm-started; at most ``max_points`` windows, spread evenly), plans a
swing-up on it (``plan_swingup``), runs receding-horizon MPC on the learned model at every
control step (``MPCController``: simulated real time, deadline misses counted), and keeps
the data.  It stops at the first success: swing-up, then |wrap(theta - pi)| < ``success_tol``
held for ``hold_s`` seconds (encoder noise on).  An episode that is balancing when its
``episode_s`` run out goes on until the hold is decided.  After the success the pendulum is
kicked ``kicks`` times, ``kick_every_s`` apart (an angular-velocity impulse of ``kick_rad_s``
on the pendulum joint through MuJoCo); a kick is recovered when the angle is back within
``success_tol`` for the last 0.5 s before the next one.

The env only has to observe positions ([alpha, theta] here: the servo-driven wrist and the
pendulum) and take a set-point; the learned model is a dfsb forward model of theta plus an
ARX model of alpha.  See docs/learn.md.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .arx import ARXModel
from .data import Trajectory, WindowSpec
from .errors import DfsbError
from .control import PlanningDynamics, ilqg, wrap_angle
from .control.mpc import (MPCController, MPCSettings, SetpointLimits, TaskCost, balance_candidates,
                          upright_errors)
from .tasks.furuta import SwingupSettings, plan_swingup, swingup_costs

__all__ = ["KINDS", "LearnSettings", "excitation_setpoints", "kick", "learn", "learn_command"]

KINDS = ("der", "np", "pi", "sp", "pi-der", "sp-der")
EXCITATIONS = ("sin", "trw", "chirp")


@dataclass(frozen=True)
class LearnSettings:
    """Budget and settings of ``learn`` (defaults: docs/learn.md)."""

    excitation: str = "chirp"     # episode 0: "sin" (D_sin), "trw" (D_trw), "chirp" (sweep)
    excitation_s: float = 1.5     # s, episode 0 (<= 10; 1.5 s chosen over 4, 3, 2 on 30 seeds: docs/learn.md)
    excitation_amplitude: float = 0.8   # the chirp's amplitude, a share of u_max (docs/learn.md)
    episode_s: float = 4.0        # s, each learning episode (<= 4)
    hold_s: float = 3.0           # s within success_tol after the swing-up = success
    success_tol: float = 0.2      # rad
    max_episodes: int = 6         # learning episodes after episode 0
    lags: int = 10
    max_points: int = 800         # training windows per fit (the exact fit's budget)
    fit_iter: int = 80            # L-BFGS iterations of the first fit
    refit_iter: int = 30          # of each warm-started refit
    risk_plan_iter: int = 20      # iLQG iterations refining the initial plan with the risk term
    give_up: str = "late"         # end a failed episode and refit: "late" (when a retry could not
    #                               arrive within it; chosen on 20 seeds: docs/learn.md), "never"
    #                               (retry to its end), "first" (at the first failed swing-up)
    plan_model: str = "model"     # swing-up on: "model", "physics" (its physics part: sp kinds),
    #                               "robust" (the plan from rest of lower worst-case cost on both)
    swing: SwingupSettings = field(default_factory=lambda: SwingupSettings(max_iter=60, starts=1))
    mpc: MPCSettings = field(default_factory=MPCSettings)
    kicks: int = 5
    kick_rad_s: float = 1.5
    kick_every_s: float = 2.0
    gif: bool = True

    def __post_init__(self):
        if self.excitation not in EXCITATIONS:
            raise DfsbError(f"excitation must be one of {', '.join(EXCITATIONS)}, not {self.excitation!r}")
        if not 0 < self.excitation_s <= 10 or not 0 < self.episode_s <= 4:
            raise DfsbError("excitation_s must be in (0, 10] s and episode_s in (0, 4] s")
        if self.give_up not in ("never", "late", "first"):
            raise DfsbError(f"give_up must be never, late or first, not {self.give_up!r}")
        if self.plan_model not in ("model", "physics", "robust"):
            raise DfsbError(f"plan_model must be model, physics or robust, not {self.plan_model!r}")
        if not 0 < self.excitation_amplitude <= 1:
            raise DfsbError(f"excitation_amplitude must be in (0, 1], not {self.excitation_amplitude!r}")
        if self.max_episodes < 0 or self.max_points < 10:
            raise DfsbError("max_episodes must be >= 0 and max_points >= 10")


# --------------------------------------------------------------------------- plant access


def _params_of(env):
    """FurutaParams of a dfsb plant env; else limits from the action space and 140 Hz."""
    from .plant.params import FurutaParams

    base = env.unwrapped
    plant = getattr(base, "plant", None)
    if plant is not None and hasattr(plant, "params"):
        return plant.params
    hi = float(np.asarray(env.action_space.high).reshape(-1)[0])
    return FurutaParams(u_max=hi)


def kick(env, dv: float, joint: str = "pendulum") -> float:
    """Add dv (rad/s) to the velocity of MuJoCo joint ``joint`` of the env's simulation
    (``env.unwrapped.plant`` of the dfsb plant, or ``env.unwrapped`` of a Gymnasium MuJoCo env).
    Returns the joint's new velocity."""
    base = env.unwrapped
    sim = getattr(base, "plant", base)
    model, data = getattr(sim, "model", None), getattr(sim, "data", None)
    if model is None or data is None:
        raise DfsbError("kicks need a MuJoCo env (env.unwrapped.plant or env.unwrapped with model, data)")
    adr = int(model.jnt_dofadr[model.joint(joint).id])
    data.qvel[adr] += float(dv)
    return float(data.qvel[adr])


def _truth(env):
    plant = getattr(env.unwrapped, "plant", None)
    return plant.true_state() if plant is not None and hasattr(plant, "true_state") else None


def excitation_setpoints(kind: str, duration: float, seed: int, p,
                         amplitude: float = LearnSettings.excitation_amplitude) -> np.ndarray:
    """Set-points of episode 0: D_sin / D_trw of dfsb.plant.excitation without the taming
    (which simulates the plant), or a resonance sweep ("chirp": 0.5 -> 2.0 Hz, ``amplitude``
    x u_max, faded in over 0.5 s, random phase); all within the box and 98 % of the rate limit."""
    from .plant.excitation import sum_of_sines, triangle_waves
    from .plant.sim import limit_setpoints

    if kind == "sin":
        u = sum_of_sines(duration, seed, p, max_passes=None)
    elif kind == "trw":
        u = triangle_waves(duration, seed, p, max_passes=None)
    else:
        rng = np.random.default_rng(seed)
        t = np.arange(int(round(duration * p.sample_rate))) * p.dt
        f0, f1 = 0.5, 2.0
        phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t ** 2 / max(t[-1], p.dt)) + rng.uniform(0, 2 * np.pi)
        fade = np.sin(0.5 * np.pi * np.clip(t / 0.5, 0, 1)) ** 2
        u = amplitude * p.u_max * fade * np.sin(phase)
        u = limit_setpoints(u, p.replace(rate_max=0.98 * p.rate_max))
    return np.clip(u, -p.u_max, p.u_max)


# --------------------------------------------------------------------------- model


def _make_model(kind, lags, dt, physics):
    from .model import DynamicsModel

    spec = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), lags=lags)
    needs = kind in ("pi", "sp", "pi-der", "sp-der")
    return DynamicsModel.create(kind, spec, dt, physics=physics if needs else None,
                                periodic=("theta",))


def _fit(model, trajs, s: LearnSettings, first: bool, seed: int):
    w = model.windows(trajs, max_points=s.max_points)
    torch.manual_seed(seed)
    return model.gp.fit(model.prepare(w.X), w.y, max_iter=s.fit_iter if first else s.refit_iter,
                        init=first, seed=seed), w


def _balance_dynamics(dyn, windows, s: LearnSettings):
    """(name, dynamics, one-step errors near upright) of the balance LQR's linearisation:
    ``balance_model``, or ("auto") the physics part of the posterior mean where the model has
    one and its LQR stabilises, else the whole mean (docs/learn.md: the SP mean's GP part
    spoils the slope at upright, where the data pass fast)."""
    from .control.mpc import lqr_upright

    cands = balance_candidates(dyn)
    errs = upright_errors(cands, windows.X, windows.y)
    choice = s.mpc.balance_model
    if choice != "auto":
        if choice not in cands:
            raise DfsbError(f"balance model {choice!r} needs a model with a physics part (sp, sp-der)")
        return choice, cands[choice], errs
    order = sorted(cands, key=lambda k: k != "physics")   # physics part first (docs/learn.md)
    for name in order:                 # the best-predicting one with a stabilising LQR
        try:
            lqr_upright(cands[name], math.pi, s.mpc, dyn.model.config.dt)
        except DfsbError:
            continue
        return name, cands[name], errs
    return "none", None, errs


# --------------------------------------------------------------------------- episodes


class _Log:
    """Measured histories of one episode and what the loop needs of them."""

    def __init__(self, obs):
        self.alpha, self.theta, self.sent, self.truth = [float(obs[0])], [float(obs[1])], [], []

    def add(self, u, obs, truth):
        self.sent.append(float(u))
        self.alpha.append(float(obs[0]))
        self.theta.append(float(obs[1]))
        if truth is not None:
            self.truth.append(truth)

    def trajectory(self, dt, source) -> Trajectory:
        u = np.asarray(self.sent + [self.sent[-1] if self.sent else 0.0])
        return Trajectory(t=np.arange(len(self.theta)) * dt,
                          columns={"alpha": np.asarray(self.alpha), "theta": np.asarray(self.theta), "u": u},
                          source=source)


def _violations(sent, applied, lim: SetpointLimits) -> int:
    """Set-points outside the box or the rate limit, or changed by the plant's own limiter."""
    bad, prev = 0, 0.0
    for u, a in zip(sent, applied):
        bad += lim.violates(u, prev) or (a is not None and abs(a - u) > 1e-12)
        prev = u
    return int(bad)


def _run_episode(env, ctrl, lim, s: LearnSettings, seed: int, kicks: bool):
    """One episode with the MPC: returns the log and a summary (success step, balance, kicks)."""
    obs, info = env.reset(seed=seed)
    log = _Log(obs)
    applied = []
    hz = 1.0 / lim.dt
    n_max = int(round(s.episode_s * hz))
    n_hold = int(round(s.hold_s * hz))
    run, best, success_step = 0, 0, None
    k = 0
    kick_at, kick_log = [], []
    rng = np.random.default_rng(seed)
    while True:
        if success_step is None:
            if k >= n_max and (run == 0 or k >= n_max + n_hold):
                break
            if getattr(ctrl, "gave_up", False):   # the swing-up failed, no retry fits: refit now
                break
        else:
            if not kicks or s.kicks == 0:
                break
            j = k - success_step
            every = int(round(s.kick_every_s * hz))
            if j >= every * (s.kicks + 1):
                break
            if j > 0 and j % every == 0 and len(kick_at) < s.kicks:
                sign = 1.0 if rng.random() < 0.5 else -1.0
                before = _truth(env)
                after = kick(env, sign * s.kick_rad_s)
                kick_at.append(k)
                kick_log.append({"step": k, "dv": sign * s.kick_rad_s,
                                 "theta_dot_before": None if before is None else float(before[5]),
                                 "theta_dot_after": after})
        u = ctrl.act(log.theta[-1], log.alpha[-1])
        obs, _, _, _, info = env.step(np.array([u]))
        applied.append(info.get("u") if isinstance(info, dict) else None)
        log.add(u, obs, _truth(env))
        k += 1
        err = abs(wrap_angle(log.theta[-1] - math.pi))
        run = run + 1 if err < s.success_tol else 0
        best = max(best, run)
        if success_step is None and run >= n_hold:
            success_step = k
    every = int(round(s.kick_every_s * hz))
    recovered = 0
    th = np.asarray(log.theta)
    for ka in kick_at:
        end = min(ka + every, len(th) - 1)
        tail = th[max(end - int(0.5 * hz), ka + 1):end + 1]
        recovered += bool(tail.size) and bool(np.all(np.abs(wrap_angle(tail - math.pi)) < s.success_tol))
    t_end = success_step if success_step is not None else k
    return log, applied, {
        "steps": k, "counted_steps": t_end, "success_step": success_step,
        "balance_s": best / hz, "kicks_tried": len(kick_at), "kicks_recovered": int(recovered),
        "kicks": kick_log,
    }


def _task_costs(dyn, swing, p):
    """costs_for(target) of the MPC: the swing-up's running and terminal costs."""
    def costs_for(target):
        return swingup_costs(dyn, swing, p.dt, p.rate_max, target)
    return costs_for


def _robust_plan(dyn, phys, p, s: LearnSettings, previous, plan):
    """The plan from rest that is good on the model AND on its physics part: plans optimised
    on each (``plan``: on ``dyn``), the one with the lower worst-case cost of the two kept
    (min over plans of max over models, each model's cost from its own prediction)."""
    from .control import trajectory_costs

    other = plan_swingup(phys, p, s.swing, guesses=previous, compiled=s.mpc.compiled)
    best = None
    for cand in (plan, other):
        U = np.asarray(cand.U, dtype=np.float64)
        worst = -np.inf
        for d in (dyn, phys):
            rc, tc = swingup_costs(d, s.swing, p.dt, p.rate_max, cand.target)
            X = d.simulate(d.rest_state(), U)
            worst = max(worst, float(trajectory_costs(rc, tc, X, U[None, :, None])[0]))
        if best is None or worst < best[0]:
            best = (worst, cand)
    from types import SimpleNamespace
    c = best[1]
    X = dyn.simulate(dyn.rest_state(), np.asarray(c.U))[0]      # the MPC's model's prediction
    return SimpleNamespace(U=np.asarray(c.U).copy(), X=X, target=c.target, cost=best[0],
                           seconds=plan.seconds + other.seconds)


def _retry_guesses(swing, p):
    """guesses() of the MPC's swing-up retries: the task's resonant sinusoids."""
    from .tasks.furuta import initial_guesses

    G = initial_guesses(swing.horizon, p.dt, p.u_max, p.rate_max, p.pendulum_period)
    return lambda: G


def _plan_episode(dyn, bal_name, bal_dyn, p, s: LearnSettings, prev_plan):
    """A learning episode's swing-up from rest: (the MPC's dynamics, the plan, its set-points U,
    its states X, seconds).  On ``dyn`` (or its physics part, ``plan_model``), warm-started
    with ``prev_plan`` (G, H) as extra guesses; refined with the risk term when ``mpc.risk``."""
    t0 = time.perf_counter()
    pdyn = bal_dyn if (s.plan_model == "physics" and bal_name == "physics") else dyn
    plan = plan_swingup(pdyn, p, s.swing, guesses=prev_plan, compiled=s.mpc.compiled)
    if s.plan_model == "robust" and bal_name == "physics":
        plan = _robust_plan(dyn, bal_dyn, p, s, prev_plan, plan)
    U, X = plan.U, plan.X
    if s.mpc.risk > 0 and s.risk_plan_iter > 0:   # the initial plan with the risk term too
        rc0, tc = swingup_costs(dyn, s.swing, p.dt, p.rate_max, plan.target)
        rc = TaskCost(dyn, rc0, len(U), len(U), plan.target, s.mpc, p.dt)
        res = ilqg(dyn, rc, tc, dyn.rest_state(), U[:, None], -p.u_max, p.u_max,
                   max_iter=s.risk_plan_iter, dynamics_jac=dyn.jacobians, tol=1e-7)
        U, X = res.U[:, 0].copy(), res.X
    return pdyn, plan, U, X, time.perf_counter() - t0


def _play_episode(env, pdyn, bal_dyn, target, U, X, p, lim, s: LearnSettings, seed: int, kicks: bool,
                  grey=None):
    """One MPC episode from the env's reset(seed): the controller on ``pdyn`` (balance LQR on
    ``bal_dyn``, or ``grey``: a ``greybox.GreyBalance`` for grey_balance) started with the
    swing-up plan (U, X) towards ``target``; returns the controller, the log, the set-points the
    plant applied and ``_run_episode``'s summary."""
    ms = replace(s.mpc, max_retries=0) if s.give_up == "first" else s.mpc
    ctrl = MPCController(pdyn, lim, _task_costs(pdyn, s.swing, p), ms,
                         guesses=_retry_guesses(s.swing, p), balance_dyn=bal_dyn)
    ctrl.grey = grey
    ctrl.start(U, X, target, len(U),
               last_step=int(round(s.episode_s * p.sample_rate)) if s.give_up == "late" else None)
    log, applied, summ = _run_episode(env, ctrl, lim, s, seed, kicks=kicks)
    return ctrl, log, applied, summ


def _episode_cost(theta, n):
    """Mean of (1 + cos theta) / 2 over the first n steps: 0 upright, 1 hanging at rest."""
    th = np.asarray(theta[1:n + 1])
    return float(np.mean(0.5 * (1.0 + np.cos(th)))) if th.size else float("nan")


def _fmt_err(errs):
    return ", ".join(f"{k} {'-' if v is None else f'{v:.2e}'}" for k, v in errs.items())


def _fmt_sw(sw):
    return " ".join(f"{w['step']}:{w['error']:.2f}/{w['rate']:+.1f}" for w in sw[:4]) or "none"


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else None


def learn(env, kind: str, out, *, physics=None, settings: LearnSettings | None = None,
          seed: int = 0, quiet: bool = False) -> dict:
    """Run the loop on ``env`` (a Gymnasium env observing [alpha, theta], action: set-point);
    write out/learn.json, out/fig_learning.png, out/learn.gif (when rendering works) and
    out/report.md; return the learn.json object."""
    s = settings or LearnSettings()
    if kind not in KINDS:
        raise DfsbError(f"unknown kind {kind!r} (choose from {', '.join(KINDS)})")
    if kind in ("pi", "sp", "pi-der", "sp-der") and physics is None:
        from .experiments import furuta_physics
        physics = furuta_physics()
    from .plant.sim import check_seed
    seed = check_seed(seed)
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DfsbError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    p = _params_of(env)
    lim = SetpointLimits.from_params(p)
    hz = p.sample_rate
    ss_exc, ss_env = np.random.SeedSequence(seed).spawn(2)   # independent of max_episodes
    exc_seed = int(ss_exc.generate_state(1)[0])
    ep_seed = [int(v) for v in np.random.default_rng(ss_env).integers(2 ** 31, size=s.max_episodes + 1)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t_start = time.perf_counter()

    def say(msg):
        if not quiet:
            print(f"[dfsb learn] {msg}", file=sys.stderr, flush=True)

    episodes, trajs, logs = [], [], []
    interaction, success, success_at = 0.0, False, None
    kicks = {"tried": 0, "recovered": 0}
    violations = 0
    try:
        # ---- episode 0: exploration
        obs, _ = env.reset(seed=ep_seed[0])
        log = _Log(obs)
        applied = []
        for u in excitation_setpoints(s.excitation, s.excitation_s, exc_seed, p, s.excitation_amplitude):
            u = lim.clamp(float(u), log.sent[-1] if log.sent else 0.0)
            obs, _, _, _, info = env.step(np.array([u]))
            applied.append(info.get("u"))
            log.add(u, obs, _truth(env))
        violations += _violations(log.sent, applied, lim)
        trajs.append(log.trajectory(p.dt, "episode 0"))
        interaction += len(log.sent) / hz
        th = np.asarray(log.theta)
        episodes.append({"episode": 0, "phase": "excitation", "excitation": s.excitation,
                         "seconds": interaction, "duration_s": len(log.sent) / hz, "success": False,
                         "balance_s": 0.0, "replan_ms_median": None, "replan_ms_p99": None,
                         "deadline_misses": 0, "cost": _episode_cost(log.theta, len(log.sent)),
                         "theta_range": [float(th.min()), float(th.max())]})
        logs.append(log)
        say(f"episode 0: {s.excitation} excitation {len(log.sent) / hz:.1f} s, theta in "
            f"[{th.min():.2f}, {th.max():.2f}] rad")
        model = _make_model(kind, s.lags, p.dt, physics)
        prev_plan = None
        for e in range(1, s.max_episodes + 1):
            t0 = time.perf_counter()
            rep, wins = _fit(model, trajs, s, first=(e == 1), seed=seed)
            arx = ARXModel.select(trajs, "alpha", "u")
            fit_s = time.perf_counter() - t0
            dyn = PlanningDynamics(model, arx)
            bal_name, bal_dyn, bal_err = _balance_dynamics(dyn, wins, s)
            pdyn, plan, U, X, plan_s = _plan_episode(dyn, bal_name, bal_dyn, p, s, prev_plan)
            prev_plan = U[None]
            grey = None
            if s.mpc.grey_balance:        # the grey-box balance, fitted on the same data
                from .tasks import furuta_greybox as greybox
                from .control.estimate import encoder_variance

                tg = time.perf_counter()
                grey = greybox.GreyBalance.fit(trajs, pdyn, s.mpc, encoder_variance(p), p.dt)
                if grey is not None:
                    grey.info["fit_s"] = time.perf_counter() - tg
            ctrl, log, applied, summ = _play_episode(env, pdyn, bal_dyn, plan.target, U, X, p, lim,
                                                     s, ep_seed[e], kicks=True, grey=grey)
            violations += _violations(log.sent, applied, lim) + ctrl.violations
            counted = summ["counted_steps"] / hz
            ok = summ["success_step"] is not None
            if ok and not success:
                success, success_at = True, interaction + counted
            interaction += counted if ok else summ["steps"] / hz
            kicks["tried"] += summ["kicks_tried"]
            kicks["recovered"] += summ["kicks_recovered"]
            n_steps = int(round(s.episode_s * hz))
            episodes.append({
                "episode": e, "phase": "mpc", "seconds": interaction, "duration_s": summ["steps"] / hz,
                "success": ok, "balance_s": summ["balance_s"],
                "replan_ms_median": _pct(ctrl.replan_ms, 50), "replan_ms_p99": _pct(ctrl.replan_ms, 99),
                "deadline_misses": int(ctrl.misses), "replans": len(ctrl.replan_ms),
                "replan_iterations_mean": (float(np.mean(ctrl.replan_iters)) if ctrl.replan_iters else None),
                "alternate_iterations_mean": (float(np.mean(ctrl.alt_iters)) if ctrl.alt_iters else None),
                "alternate_switches": [{"step": a, "cost": b, "alternate": c} for a, b, c in ctrl.alt_switches],
                "stale_steps": int(ctrl.stale_steps),
                "replan_wall_ms_median": _pct(ctrl.replan_wall_ms, 50),
                "lqr_steps": int(sum(ph == "lqr" for ph in ctrl.phases)), "retries": int(ctrl.retries), "rescues": int(ctrl.rescues),
                "rescue_log": [{k: (float(v) if isinstance(v, float) else v) for k, v in r.items()}
                               for r in ctrl.rescue_log],
                "gave_up": bool(ctrl.gave_up),
                "balance_model": bal_name, "upright_rmse": bal_err,
                "switches": [{"step": a, "error": b, "rate": c, "jump": d} for a, b, c, d in ctrl.switches],
                "jump_refusals": ctrl.jump_refusals,
                "disturbance_abs_max": (float(np.max(np.abs(ctrl.disturbances)))
                                        if ctrl.disturbances else None),
                "basin_ms_median": _pct(ctrl.basin_ms, 50), "basin_ms_p99": _pct(ctrl.basin_ms, 99),
                "balance_qp_ms_median": _pct(getattr(ctrl, "balance_qp_ms", []), 50),
                "balance_qp_ms_p99": _pct(getattr(ctrl, "balance_qp_ms", []), 99),
                "cost": _episode_cost(log.theta, n_steps), "n_train": int(model.gp.X.shape[0]),
                "fit_s": fit_s, "fit_nll": float(rep.nll), "plan_s": plan_s,
                "plan_theta_end": float(plan.X[-1, 0]), "target": plan.target,
                "kicks_tried": summ["kicks_tried"], "kicks_recovered": summ["kicks_recovered"],
                "kicks": summ["kicks"],
                "grey": (None if grey is None else {
                    "p": dict(zip(greybox.NAMES, map(float, grey.p))), "fit_cost": grey.info.get("cost"),
                    "fit_s": grey.info.get("fit_s"),
                    "ms_median": _pct(grey.ms, 50), "ms_p99": _pct(grey.ms, 99),
                    "ms_max": float(max(grey.ms)) if grey.ms else None}),
            })
            log.plan_theta = X[:, 0].copy()
            log.phases = list(ctrl.phases)
            log.disturbances = list(ctrl.disturbances)
            logs.append(log)
            # keep the data (up to the success; the kick phase is not training data)
            n_keep = summ["counted_steps"] if ok else summ["steps"]
            keep = _Log([log.alpha[0], log.theta[0]])
            for j in range(n_keep):
                keep.add(log.sent[j], [log.alpha[j + 1], log.theta[j + 1]], None)
            trajs.append(keep.trajectory(p.dt, f"episode {e}"))
            ep = episodes[-1]
            say(f"episode {e}: {'SUCCESS' if ok else 'no success'}, balance {ep['balance_s']:.2f} s, "
                f"cost {ep['cost']:.3f}, interaction {interaction:.1f} s, replans {ep['replans']} "
                f"(median {ep['replan_ms_median'] or 0:.1f} ms, p99 {ep['replan_ms_p99'] or 0:.1f} ms, "
                f"{ep['deadline_misses']} misses), fit {fit_s:.1f} s on {ep['n_train']} windows, "
                f"plan {plan_s:.1f} s, balance on {bal_name} ({_fmt_err(bal_err)}), switches "
                f"{_fmt_sw(ep['switches'])}" + (f", kicks {summ['kicks_recovered']}/{summ['kicks_tried']}"
                                          if summ["kicks_tried"] else ""))
            if ok:
                break
    finally:
        torch.set_num_threads(threads)
    result = {
        "success": bool(success), "interaction_s": success_at, "episodes": episodes,
        "kicks": kicks, "limit_violations": int(violations),
        "kind": kind, "seed": int(seed), "wall_s": time.perf_counter() - t_start,
        "settings": _settings_json(s),
        "replan_time": "thread CPU time of each replan (one dedicated core); wall time in "
                       "replan_wall_ms_median",
    }
    _write_json(out / "learn.json", result)
    arrays = {}
    for i, lg in enumerate(logs):
        arrays[f"ep{i}_theta"], arrays[f"ep{i}_alpha"] = np.asarray(lg.theta), np.asarray(lg.alpha)
        arrays[f"ep{i}_u"] = np.asarray(lg.sent)
        if getattr(lg, "plan_theta", None) is not None:
            arrays[f"ep{i}_plan_theta"] = lg.plan_theta
        if getattr(lg, "phases", None):   # per step: 0 MPC, 1 stale plan, 2 LQR
            code = {"mpc": 0, "stale": 1, "lqr": 2}
            arrays[f"ep{i}_phase"] = np.asarray([code.get(ph, 3) for ph in lg.phases], dtype=np.int8)
        if getattr(lg, "disturbances", None):   # disturbance_gain: the estimate d per step
            arrays[f"ep{i}_disturbance"] = np.asarray(lg.disturbances)
        if lg.truth:                      # the simulator's state (diagnosis only, never planned on)
            arrays[f"ep{i}_truth"] = np.asarray(lg.truth)
    np.savez_compressed(out / "episodes.npz", **arrays)
    _figure(episodes, logs, p.dt, s, out / "fig_learning.png", kind, seed)
    result_gif = None
    if s.gif and logs and len(logs[-1].truth) > 1:
        try:
            from .plant.viz import render_gif
            T = np.asarray(logs[-1].truth)
            truth = {"alpha": T[:, 0], "beta": T[:, 1], "theta": T[:, 2]}
            render_gif(p, truth, out / "learn.gif", max_seconds=len(T) / hz)
            result_gif = "learn.gif"
        except Exception as exc:     # rendering is optional: no OpenGL, no GIF
            result["gif_skipped"] = " ".join(str(exc).split())[:300]
    result["gif"] = result_gif
    _write_json(out / "learn.json", result)
    _report(result, out / "report.md")
    say(f"{'success' if success else 'no success'} after {len(episodes) - 1} episodes, "
        f"{interaction:.1f} s of interaction; kicks {kicks['recovered']}/{kicks['tried']}; "
        f"{violations} limit violations; {out / 'learn.json'}")
    return result


def _settings_json(s: LearnSettings) -> dict:
    d = asdict(s)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: None if o != o else o))
    os.replace(tmp, path)


def _figure(episodes, logs, dt, s, path, kind, seed) -> None:
    """Top: per episode, the cost (mean (1 + cos theta) / 2) and the longest balance; bottom:
    |wrap(theta - pi)| of every episode (0 = upright, pi = hanging), the success band shaded."""
    from .figures import _plt

    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.4))
    ax = axes[0]
    ep = [e["episode"] for e in episodes]
    ax.plot(ep, [e["cost"] for e in episodes], "o-", color="C3", label="cost: mean (1 + cos theta) / 2")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("episode (0 = excitation)")
    ax.set_xticks(ep)   # whole episodes, not fractions of one
    ax.set_ylabel("cost (0 upright, 1 hanging)", color="C3")
    ax2 = ax.twinx()
    ax2.plot(ep, [e["balance_s"] for e in episodes], "s--", color="C0", label="longest balance")
    ax2.set_ylabel("longest balance (s)", color="C0")
    for e in episodes:
        if e["success"]:
            ax.axvline(e["episode"], color="C2", lw=1.0)
    ax.set_title(f"dfsb learn: {kind}, seed {seed}"
                 + (" (success: green line)" if any(e["success"] for e in episodes) else ""))
    ax.grid(alpha=0.3)
    ax = axes[1]
    cmap = plt.get_cmap("viridis")
    for i, log in enumerate(logs):
        th = np.asarray(log.theta)
        ax.plot(np.arange(len(th)) * dt, np.abs(wrap_angle(th - math.pi)), lw=0.8,
                color="0.6" if i == 0 else cmap(i / max(len(logs) - 1, 1)), label=f"episode {i}")
    ax.axhspan(0, s.success_tol, color="C2", alpha=0.2)
    ax.set_ylim(0, math.pi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|wrap(theta - pi)| (rad)")
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _report(r: dict, path: Path) -> None:
    inter = "-" if r["interaction_s"] is None else f"{r['interaction_s']:.2f} s"
    lines = [f"# dfsb learn: {r['kind']}, seed {r['seed']}", "",
             f"success: {r['success']}; interaction to success: {inter}; kicks recovered "
             f"{r['kicks']['recovered']} of {r['kicks']['tried']}; limit violations "
             f"{r['limit_violations']}; wall time {r['wall_s']:.0f} s.", "",
             "| episode | seconds so far | success | balance s | cost | replans | replan ms median / p99 "
             "| deadline misses | windows |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for e in r["episodes"]:
        rm = ("-" if e["replan_ms_median"] is None
              else f"{e['replan_ms_median']:.1f} / {e['replan_ms_p99']:.1f}")
        lines.append(f"| {e['episode']} | {e['seconds']:.2f} | {e['success']} | {e['balance_s']:.2f} | "
                     f"{e['cost']:.3f} | {e.get('replans', 0)} | {rm} | {e['deadline_misses']} | "
                     f"{e.get('n_train', '-')} |")
    lines += ["", "Replan times are thread CPU time (what one dedicated core needs).",
              "Figures: fig_learning.png" + (", learn.gif (the final episode)" if r.get("gif") else ""), ""]
    path.write_text("\n".join(lines))


def learn_command(kind: str, out, *, physics_path=None, episodes: int | None = None, seed: int = 0,
                  quiet: bool = False, settings: LearnSettings | None = None) -> dict:
    """``dfsb learn``: the loop on ``gymnasium.make("dfsb/FurutaWrist-v0")``."""
    import gymnasium as gym

    from . import plant  # noqa: F401  (registers the env)
    from .physics import PhysicalModel

    s = settings or LearnSettings()
    if episodes is not None:
        s = replace(s, max_episodes=int(episodes))
    physics = PhysicalModel.load(physics_path) if physics_path else None
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 9)
    try:
        return learn(env, kind, out, physics=physics, settings=s, seed=seed, quiet=quiet)
    finally:
        env.close()
