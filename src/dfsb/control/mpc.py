"""Receding-horizon MPC at the plant's rate, in simulated real time (issue 12, items 2-4).

At every control step k the controller receives the measured positions, rebuilds the
planning state s_k (the histories a ``PlanningDynamics`` reads, newest first) and replans
with ``ilqg`` warm-started from the previous plan shifted by the steps that passed (compiled:
``CompiledPlanner``, the same iterations, for every cost below).

Simulated real time: each replan's compute is timed (thread CPU time, i.e. what one
dedicated core would need; wall time is recorded too).  A replan that takes c > budget
(1/140 s = 7.14 ms) is late: the set-points of the steps it occupies, j = ceil(c / dt) - 1,
come from the previous plan (its next set-points, with its iLQG feedback gains when
``feedback``), each such replan counts one deadline miss, and the new plan takes over at
step k + j at its own index j, as an asynchronous real controller would.
With ``anytime`` = F > 0 a replan iterates further while the step's compute plus its longest
iteration so far stays under F x budget (``CompiledPlanner.plan(stop_at=...)``); with
``alternate`` a swing-up also iterates a plan towards the other upright from the measured state
in the time left, taken over when it costs under ``alternate_margin`` x the replan (both off:
measured, docs/learn.md "anytime iterations and the alternate plan").

Cost (``TaskCost``): the task's running ``PenaltyCost`` and terminal cost (``costs_for(target)``,
e.g. the swing-up costs of ``dfsb.tasks.furuta``: set-point effort, rate and acceleration, the
rate hinge, the wrist-acceleration hinge; terminal angle and speed), plus
balance stage terms on the steps at or after the planned arrival ``k_up``,
    q_bal (theta - target)^2 + q_bal_speed ((theta_k - theta_{k-1}) / dt)^2 + q_alpha alpha^2,
so one cost covers swing-up (a horizon that shrinks to k_up) and balance (a receding
horizon of ``horizon`` steps).  With ``risk > 0`` each stage also pays
    risk * log(1 + var_k / s_n^2),
var_k the GP's latent predictive variance of Delta theta at that stage's window and s_n^2 its
noise variance: plans through regions without data cost more (Gauss-Newton Hessian).

Balance alternative (``balance="lqr"``): near upright, u = -K (s - s*) with K from the
discrete Riccati equation of the same model linearised at the upright rest state s*.

Limits: every set-point leaves through ``SetpointLimits.clamp`` (the box +-u_max after the rate
limit from the previous set-point), whatever the measurements (non-finite ones hold the last
good measurement, as does one beyond ``MAX_ANGLE``): set-points never leave the box or the rate
limit (a property test).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from ..errors import DfsbError
from .costs import PenaltyCost, QuadraticTerminalCost, risk_terms
from .dynamics import wrap_angle
from .ilqg import ilqg

__all__ = ["Balance", "BalanceQP", "MPCController", "MPCSettings", "SetpointLimits", "TaskCost",
           "balance_candidates", "lqr_upright", "nearest_upright", "upright_errors"]


MAX_ANGLE = 1e4   # rad: a reading beyond this is a broken measurement (the last good one is held)


@dataclass(frozen=True)
class SetpointLimits:
    """The set-point box +-u_max (rad) and rate limit rate_max (rad/s) at step dt (s)."""

    u_max: float
    rate_max: float
    dt: float

    @classmethod
    def from_params(cls, p) -> "SetpointLimits":
        return cls(float(p.u_max), float(p.rate_max), float(p.dt))

    def clamp(self, u: float, previous: float) -> float:
        """u rate-limited from ``previous`` and then clipped to the box; a non-finite u holds
        ``previous`` (itself clipped)."""
        prev = min(max(float(previous), -self.u_max), self.u_max)
        if not math.isfinite(u):
            return prev
        step = self.rate_max * self.dt
        return min(max(prev + min(max(u - prev, -step), step), -self.u_max), self.u_max)

    def violates(self, u: float, previous: float, tol: float = 1e-9) -> bool:
        """True when u is outside the box or more than one rate step from ``previous``."""
        return (not math.isfinite(u) or abs(u) > self.u_max + tol
                or abs(u - previous) > self.rate_max * self.dt * (1 + 1e-9) + tol)


@dataclass(frozen=True)
class MPCSettings:
    """Replanning, balance and risk settings of ``MPCController`` (docs/learn.md)."""

    horizon: int = 40             # receding horizon in the balance phase (steps of dt)
    approach_horizon: int = 0     # swing-up: the horizon shrinks to the planned arrival k_up, never below
    #                               this many steps; the stages past k_up carry the balance terms (0: off)
    disturbance_gain: float = 0.0 # > 0 (offset-free MPC): d <- (1 - g) d + g r each MPC step, r the model's
    #                               one-step miss on the measured theta (clipped to disturbance_clip); every
    #                               replan's predicted step adds d to Delta theta (compiled planner only); 0: off
    disturbance_clip: float = 5e-3  # rad per step: |r| at most this (a stale or broken reading moves d little)
    grey_guide: bool = False      # MPC replans: stage k's Delta theta offset by the grey box's (grey_balance's
    #                               filter state, the warm start's predicted alpha) minus the model's along the
    #                               warm start (compiled planner only; needs the grey balance)
    iterations: int = 1           # iLQG iterations per replan (real-time iteration); with anytime: at least
    anytime: float = 0.0          # > 0: further iterations on the same replan while the step's compute
    #                               (CPU, the basin check included) plus the longest iteration so far stays
    #                               under this fraction of budget_ms (compiled planner only); 0: off
    anytime_max: int = 10         # anytime: iterations per replan at most
    alternate: bool = False       # swing-up: a second plan through the other upright, iterated from the
    #                               measured state in each step's time left under anytime x budget
    alternate_margin: float = 0.5 # it becomes the plan when its model cost < margin x the replan's
    alternate_min_steps: int = 30 # ... while this many steps remain to the arrival at least
    alphas: tuple = (1.0, 0.5, 0.2)
    budget_ms: float | None = 1e3 / 140.0   # None: compute counted as instant (no misses)
    feedback: bool = True         # late steps: previous plan + its iLQG feedback gains
    balance: str = "lqr"          # "lqr" (switch near upright) or "mpc" (the same cost)
    switch_tol: float = 0.35      # rad, |wrap(theta - pi)| below which "lqr" takes over
    q_bal: float = 20.0           # balance stage weights (per step)
    q_bal_speed: float = 0.02
    q_alpha: float = 1.0
    risk: float = 0.0             # weight of log(1 + var / s_n^2) per stage; 0: off
    retry_tol: float = 1.5        # rad: this far from upright 20 steps after k_up, swing up again
    max_retries: int | None = None  # swing-up retries per episode (None: any); one more = give up
    rescue_iter: int = 0          # swing-up re-plan from the measured state (both targets, this many
    #                               iterations) when the plan's predicted arrival misses; 0: off
    rescue_every: int = 20        # steps between rescue checks
    rescue_tol: float = 0.5       # rad: predicted |theta(k_up) - target| that calls for a rescue
    rescue_min_steps: int = 60    # steps to the arrival at least (a shorter swing-up cannot recover)
    rescue_spread: int = 0        # > 0: the rescue runs in the background over this many steps (its
    #                               iterations fitted into each step's budget), from the predicted state
    rescue_margin: float = 0.5    # spread rescue: adopted when its cost < margin x the running plan's
    mu_init: float = 1.0          # iLQG's initial regularisation per replan (1e-6 in bench/mpc_speed.py)
    compiled: bool = True         # replans by CompiledPlanner (else ilqg; the same plans)
    line_search: str = "batched"  # "batched" (best of alphas) or "backtracking" (first acceptable)
    precision: str = "float64"    # compiled GP mean: "float64" (ilqg's plans) or "mixed" (float32 RBF)
    switch: str = "basin"         # "basin": LQR once the model's LQR basin holds the state;
    #                               "angle": once |wrap(theta - pi)| < switch_tol
    basin_steps: int = 105        # steps the basin check simulates (0.75 s)
    basin_stay: float = 0.8       # rad: |theta - upright| bound along the simulated catch
    basin_end: float = 0.1        # rad: where the simulated catch must end ...
    basin_end_speed: float = 1.0  # rad/s: ... and how slow
    basin_box: float = 1.0        # the simulated catch's set-point must stay below this x u_max
    #                               (1.0: only the box itself clamps it, the default)
    basin_model: str = "linear"   # the model the basin check simulates under the clamped LQR:
    #                               "linear" (the LQR's affine linearisation at upright), "nonlinear"
    #                               (the model the LQR was linearised from, in full: the physics
    #                               part for sp), "mean" (the planner's GP mean)
    balance_qp_horizon: int = 0   # > 0: the balance plans its set-points over this many steps by a
    #                               constrained linear MPC on the LQR's linearisation (stage cost the
    #                               LQR's Q / R / N, terminal the DARE's P, box and rate as hard
    #                               constraints, OSQP) instead of clamping u = -K (s - s*); 0: off
    balance_model: str = "auto"   # LQR linearisation: "auto" (the physics part where the model has
    #                               one, else the model), "model", "physics"
    lqr_q_theta: float = 10.0
    lqr_q_speed: float = 0.5
    lqr_q_alpha: float = 2.0
    lqr_r_rate: float = 1e-2
    lqr_r_acc: float = 1e-5       # on the set-point acceleration: no chatter at the rate limit
    terminal_lqr: float = 0.0     # > 0: the replans' terminal cost gains the balance LQR's cost-to-go
    #                               w (s_H - s*)' P (s_H - s*) (P the DARE's solution), w scaled so that
    #                               for a pure angle offset it is this x the task's own terminal angle
    #                               term: the swing-up arrives in a state, arm and set-point history
    #                               included, that the (rate-limited) LQR catches cheaply; 0: off
    switch_jump: float = 0.0      # > 0: a catch the basin check accepts is deferred (the MPC plays
    #                               the step, the check runs again at the next) while the LQR's first
    #                               set-point -K (s - s*) is more than this many rate steps
    #                               (rate_max dt) from the last one sent; 0: off
    window_lqr: float = 0.0       # > 0: a swing-up replan also pays w (x_j - s*)' P (x_j - s*) on the
    #                               stage j where its warm start first enters the basin window
    #                               (|theta - upright| < basin_stay), w scaled as terminal_lqr's
    #                               (this x the task's terminal angle term for an angle offset): the
    #                               state the LQR takes over is priced, not the arrival at k_up; 0: off
    grey_balance: bool = True     # the balance's set-points from the LQR (the weights above) on a
    #                               grey-box upright model with the compliance as a hidden state
    #                               (dfsb.tasks.furuta_greybox, fitted on the loop's data each episode),
    #                               fed its extended Kalman filter run at every step; the switch
    #                               (basin check) stays the history model's; False: the LQR on the
    #                               history model (before session 15)

    def __post_init__(self):
        if self.switch not in ("basin", "angle"):
            raise DfsbError(f"switch must be 'basin' or 'angle', not {self.switch!r}")
        if self.balance_model not in ("auto", "model", "physics"):
            raise DfsbError(f"balance_model must be auto, model or physics, not {self.balance_model!r}")
        if self.balance not in ("mpc", "lqr"):
            raise DfsbError(f"balance must be 'mpc' or 'lqr', not {self.balance!r}")
        if not self.risk >= 0:
            raise DfsbError(f"the risk weight must be >= 0, got {self.risk!r}")
        if self.precision not in ("float64", "mixed"):
            raise DfsbError(f"precision must be 'float64' or 'mixed', not {self.precision!r}")
        if self.line_search not in ("batched", "backtracking"):
            raise DfsbError(f"line_search must be 'batched' or 'backtracking', not {self.line_search!r}")
        if self.rescue_spread < 0 or not 0 < self.rescue_margin <= 1:
            raise DfsbError("rescue_spread must be >= 0 and rescue_margin in (0, 1]")
        if self.basin_model not in ("linear", "nonlinear", "mean"):
            raise DfsbError(f"basin_model must be linear, nonlinear or mean, not {self.basin_model!r}")
        if not 0 < self.basin_box <= 1:
            raise DfsbError(f"basin_box must be in (0, 1], got {self.basin_box!r}")
        if not self.terminal_lqr >= 0:
            raise DfsbError(f"terminal_lqr must be >= 0, got {self.terminal_lqr!r}")
        if not self.switch_jump >= 0:
            raise DfsbError(f"switch_jump must be >= 0, got {self.switch_jump!r}")
        if not self.window_lqr >= 0:
            raise DfsbError(f"window_lqr must be >= 0, got {self.window_lqr!r}")
        if not 0 <= self.disturbance_gain <= 1 or not self.disturbance_clip > 0:
            raise DfsbError(f"disturbance_gain must be in [0, 1] and disturbance_clip > 0, got "
                            f"{self.disturbance_gain!r} and {self.disturbance_clip!r}")
        if self.approach_horizon < 0:
            raise DfsbError(f"approach_horizon must be >= 0, got {self.approach_horizon!r}")
        if self.balance_qp_horizon < 0:
            raise DfsbError(f"balance_qp_horizon must be >= 0, got {self.balance_qp_horizon!r}")
        if self.horizon < 2 or self.iterations < 1:
            raise DfsbError("MPC horizon must be >= 2 and iterations >= 1")
        if not 0 <= self.anytime <= 1 or self.anytime_max < 1:
            raise DfsbError("anytime must be a fraction of the budget in [0, 1] and anytime_max >= 1")
        if self.alternate and (not self.anytime > 0 or not 0 < self.alternate_margin <= 1):
            raise DfsbError("alternate needs anytime > 0 (its share of the budget) and alternate_margin in (0, 1]")


def _held_rest(U: np.ndarray, shift: int, length: int) -> np.ndarray:
    """``length`` set-points of plan U from index ``shift`` on (at least its last one), held at
    the last one past its end: a plan shifted to a later step as a warm start."""
    rest = U[min(shift, len(U) - 1):shift + length]
    return np.concatenate([rest, np.full(max(length - len(rest), 0), rest[-1])])


def nearest_upright(theta: float) -> float:
    """The upright angle pi + 2 pi n nearest to theta."""
    return float(theta - wrap_angle(theta - math.pi))


# --------------------------------------------------------------------------- cost


class _Variance:
    """Latent GP variance of Delta theta at the planning states' windows, differentiable:
    var(w) = (k(w, w) - |L^-1 k(X, w)|^2) y_scale^2 (R&W eq. 2.26), in units of the noise."""

    def __init__(self, dyn):
        gp = dyn.model.gp
        self.dyn, self.gp = dyn, gp
        self.var = gp.variance_function()    # summed over a two-stage SP's stages (gp.parts())
        self.noise = float(gp.noise_var)     # standardised units: var / y_scale^2 / noise_var

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        Z = self.dyn.model.prepare(self.dyn.window(x, u))
        return self.var(Z) / self.noise


class TaskCost:
    """Running cost of one replan: the swing-up ``PenaltyCost`` terms, balance stage terms on
    the stages at or after ``k_up - k0``, the risk term and, with ``window`` = (j, Cw, offw, rw),
    extra quadratic rows 0.5 rw_i (Cw_i'[x_j; u_j] - offw_i)^2 on stage j alone (the LQR's
    cost-to-go at the basin window, ``MPCSettings.window_lqr``).  Stage weights ``w`` (H, J):
    row i of ``C`` counts w[k, i] times on stage k."""

    def __init__(self, dyn, penalty: PenaltyCost, H: int, first_balance: int, target: float,
                 s: MPCSettings, dt: float, window=None):
        self.dyn, self.pen, self.n = dyn, penalty, dyn.n
        self.target = float(target)
        n = dyn.n
        it, ia = dyn.i_theta, dyn.i_alpha
        C = np.zeros((3, n + 1))
        C[0, it] = 1.0                                   # theta - target
        C[1, it], C[1, it + 1] = 1.0 / dt, -1.0 / dt     # theta rate
        C[2, ia] = 1.0                                   # alpha
        r = np.array([s.q_bal, s.q_bal_speed, s.q_alpha])
        off = np.array([self.target, 0.0, 0.0])
        w = np.zeros((H, 3))
        w[max(first_balance, 0):] = 1.0
        if window is not None:
            j, Cw, offw, rw = window
            C, r, off = np.vstack([C, Cw]), np.r_[r, rw], np.r_[off, offw]
            ww = np.zeros((H, len(rw)))
            if 0 <= j < H:
                ww[j] = 1.0
            w = np.concatenate([w, ww], 1)
        self.C, self.r, self.off, self.w = C, r, off, w
        self.risk = float(s.risk)
        self.var = _Variance(dyn) if self.risk > 0 else None
        self._C, self._r, self._off, self._w = (torch.from_numpy(a) for a in (C, r, off, w))

    def __call__(self, x, u, k):
        out = self.pen(x, u, k)
        g = torch.cat([x, u], 1) @ self._C.T - self._off
        out = out + (0.5 * (g * g) * self._r * self._w[k]).sum(-1)
        if self.var is not None:
            out = out + self.risk * torch.log1p(self.var(x, u))
        return out

    def derivatives(self, X: np.ndarray, U: np.ndarray):
        lx, lu, lxx, luu, lux = (np.array(a) for a in self.pen.derivatives(X, U))
        n = self.n
        Hh = X.shape[0]
        wr = self.w[:Hh] * self.r                                      # (H, J)
        g = np.concatenate([X, U], 1) @ self.C.T - self.off           # (H, J)
        lz = (wr * g) @ self.C                                         # (H, n + 1)
        lzz = np.einsum("hj,ja,jb->hab", wr, self.C, self.C)
        if self.var is not None:   # exact gradient, Gauss-Newton Hessian (costs.risk_terms)
            _, gz, gzz = risk_terms(self.var, self.risk, X, U, derivatives=True)
            lz = lz + gz
            lzz = lzz + gzz
        lx = lx + lz[:, :n]
        lu = lu + lz[:, n:]
        lxx = lxx + lzz[:, :n, :n]
        luu = luu + lzz[:, n:, n:]
        lux = lux + lzz[:, n:, :n]
        return lx, lu, lxx, luu, lux


def lqr_upright(dyn, target: float, s: MPCSettings, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, s*) of ``lqr_terms``: u = -K (s - s*)."""
    t = lqr_terms(dyn, target, s, dt)
    return t["K"], t["xs"]


def lqr_terms(dyn, target: float, s: MPCSettings, dt: float, at=None) -> dict:
    """(K (1, n), s* (n,)): infinite-horizon LQR of the model linearised at the upright rest
    state s* (theta histories at ``target``, alpha and set-points 0), u = -K (s - s*);
    stage cost on z = [s, u]: q_theta (theta - target)^2 + q_speed theta_rate^2 + q_alpha alpha^2
    + r_rate ((u_k - u_{k-1}) / dt)^2 + r_acc ((u_k - 2 u_{k-1} + u_{k-2}) / dt^2)^2 + 1e-3 u^2
    (the set-point terms give the Riccati equation's cross term N).  Returned as a dict: K, xs,
    A, B (the linearisation at s*), Q, R, N (the stage cost s'Qs + 2 s'N u + u'R u) and P (the
    DARE's solution).  ``at`` = (x0, u0): A, B are the Jacobians at that state and set-point
    instead (a state-dependent Riccati gain, u = -K(x0) (s - s*); bench/catch_counterfactual.py)."""
    xs = dyn.rest_state(theta=target)
    x0, u0 = (xs, 0.0) if at is None else (np.asarray(at[0], dtype=np.float64), float(at[1]))
    fx, fu = dyn.jacobians(torch.from_numpy(x0[None]), torch.full((1, 1), u0, dtype=torch.float64))
    A, B = fx[0], fu[0]
    n = dyn.n
    e = np.eye(n + 1)
    th, th1, al, up, up1, uk = (e[dyn.i_theta], e[dyn.i_theta + 1], e[dyn.i_alpha], e[dyn.i_u],
                                e[dyn.i_u + 1], e[n])
    terms = [(s.lqr_q_theta, th), (s.lqr_q_speed / dt ** 2, th - th1), (s.lqr_q_alpha, al),
             (s.lqr_r_rate / dt ** 2, uk - up), (s.lqr_r_acc / dt ** 4, uk - 2 * up + up1),
             (1e-3, uk)]
    Qz = sum(w * np.outer(c, c) for w, c in terms) + 1e-6 * np.diag(np.r_[np.ones(n), 0.0])
    Q, R, N = Qz[:n, :n], Qz[n:, n:], Qz[:n, n:]
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    except (np.linalg.LinAlgError, ValueError):
        P = _riccati_iteration(A, B, Q, R, N)    # the Schur method failed: value iteration
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    if not np.isfinite(K).all() or np.abs(np.linalg.eigvals(A - B @ K)).max() >= 1.0:
        raise DfsbError("no stabilising LQR on the model at upright")
    return {"K": K, "xs": xs, "A": A, "B": B, "Q": Q, "R": R, "N": N, "P": P}


def _riccati_iteration(A, B, Q, R, N, iters: int = 20000, tol: float = 1e-10):
    """P of the discrete Riccati equation by its fixed-point iteration (from P = Q), for pairs
    the Schur method of scipy finds too ill-conditioned."""
    P = Q.copy()
    for _ in range(iters):
        G = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
        Pn = Q + A.T @ P @ A - (A.T @ P @ B + N) @ G
        Pn = 0.5 * (Pn + Pn.T)
        if not np.isfinite(Pn).all():
            raise DfsbError("no LQR solution on the model at upright (the Riccati iteration diverged)")
        if np.abs(Pn - P).max() <= tol * max(1.0, np.abs(P).max()):
            return Pn
        P = Pn
    return P


class _PartGP:
    """A GP of one part of a sum kernel conditioned alone on the same data: the same X, y,
    noise and hyperparameters, alpha = (K_part + s^2 I)^-1 y (R&W eq. 2.25).  For the SP
    kernel trained physics first, its physics part alone is the PI model of those data."""

    two_stage = False

    def __init__(self, gp, kernel):
        self._gp, self.kernel = gp, kernel
        # a two-stage SP's physics stage has its own noise (gp.physics_log_noise): with it this
        # is exactly that stage (dfsb.gp.ExactGP.parts)
        s2 = (float(gp.physics_log_noise.exp()) if getattr(gp, "two_stage", False)
              else float(gp.noise_var))
        with torch.no_grad():
            K = kernel(gp.X, gp.X)
            K.diagonal().add_(s2 + 1e-10 * float(K.diagonal().mean()))
            L = torch.linalg.cholesky(K)
            self._fac = (L, torch.cholesky_solve(gp.y[:, None], L)[:, 0])

    def _factor(self):
        return self._fac

    def parts(self):
        return [(self.kernel, *self._fac)]

    def __getattr__(self, name):
        return getattr(self._gp, name)


def balance_candidates(dyn) -> dict:
    """Linearisations the balance LQR may use: ``"model"`` (the posterior mean of ``dyn``)
    and, for a model with a physics part (a ``Semiparametric`` kernel: sp, sp-der), ``"physics"``:
    that part alone conditioned on the same data (``_PartGP``: the PI model inside the SP)."""
    import copy

    from ..kernels import Semiparametric
    from .dynamics import PlanningDynamics

    out = {"model": dyn}
    kern = dyn.model.gp.kernel
    if isinstance(kern, Semiparametric):
        view = copy.copy(dyn.model)
        view.gp = _PartGP(dyn.model.gp, kern.physics)
        out["physics"] = PlanningDynamics(view, dyn.arx)
    return out


def upright_errors(candidates: dict, W: np.ndarray, y: np.ndarray, tol: float = 0.5) -> dict:
    """One-step RMSE of each candidate's linearisation at the upright rest window W*,
    Delta theta ~ m(W*) + grad m(W*) (W - W*), on the data windows W (raw, (N, D)) whose newest
    theta lies within ``tol`` of upright (each shifted by 2 pi n onto W*'s upright); y (N,) the
    measured Delta theta.  None where there are fewer than 10 such windows."""
    any_dyn = next(iter(candidates.values()))
    sl = any_dyn.model.layout[any_dyn.target]
    W = np.asarray(W, dtype=np.float64)
    th = W[:, sl.start]
    near = np.abs(wrap_angle(th - math.pi)) < tol
    if near.sum() < 10:
        return {name: None for name in candidates}
    Wn = W[near].copy()
    Wn[:, sl] -= (th[near] - wrap_angle(th[near] - math.pi) - math.pi)[:, None]   # onto +pi
    ws = np.zeros(W.shape[1])
    ws[sl] = math.pi
    out = {}
    for name, d in candidates.items():
        x = torch.from_numpy(ws[None]).requires_grad_(True)
        params = [q for q in d.model.gp.parameters() if q.requires_grad]
        try:
            for q in params:
                q.requires_grad_(False)
            with torch.enable_grad():
                m = d._mean(d.model.prepare(x))
                (g,) = torch.autograd.grad(m.sum(), x)
        finally:
            for q in params:
                q.requires_grad_(True)
        pred = float(m.detach()[0]) + (Wn - ws) @ g[0].numpy()
        out[name] = float(np.sqrt(np.mean((pred - np.asarray(y)[near]) ** 2)))
    return out


class BalanceQP:
    """Constrained linear MPC of the balance: on the affine model d_{j+1} = A d_j + B u_j + c
    (d = s - s*, the LQR's linearisation) it minimises
    sum_{j<H} (d_j'Q d_j + 2 d_j'N u_j + R u_j^2) + d_H'P d_H (the LQR's stage cost, the DARE's P
    as terminal cost: with the constraints inactive and c = 0 its first set-point is the LQR's
    -K d_0) over the set-points u_0..u_{H-1}, subject to |u_j| <= u_max and
    |u_j - u_{j-1}| <= rate_max dt (u_{-1} the last sent), both hard: a condensed QP in H
    variables with 2H linear constraints solved by OSQP (boxqp's box cannot hold both), warm-
    started from the previous plan shifted by one step.  The plan is then passed through the
    rate-and-box clamp in order, so that the solver's tolerance never leaves the limits."""

    def __init__(self, A, B, c, Q, R, N, P, limits: "SetpointLimits", horizon: int,
                 eps: float = 1e-5, max_iter: int = 2000):
        import osqp
        import scipy.sparse as sp

        A, B, c = (np.asarray(a, dtype=np.float64) for a in (A, B, c))
        B = B.reshape(-1)
        n, H = A.shape[0], int(horizon)
        Q, P = np.asarray(Q, dtype=np.float64), np.asarray(P, dtype=np.float64)
        Nv, R = np.asarray(N, dtype=np.float64).reshape(-1), float(np.asarray(R).reshape(-1)[0])
        Sx, Su, Sc = np.eye(n), np.zeros((n, H)), np.zeros(n)     # d_j = Sx d_0 + Su U + Sc
        Hq, Gx, gc = np.zeros((H, H)), np.zeros((H, n)), np.zeros(H)
        for j in range(H + 1):
            W = Q if j < H else P
            Hq += Su.T @ W @ Su
            Gx += Su.T @ W @ Sx
            gc += Su.T @ W @ Sc
            if j == H:
                break
            nu = Su.T @ Nv                                       # cross term 2 d_j' N u_j
            Hq[:, j] += nu
            Hq[j, :] += nu
            Hq[j, j] += R
            Gx[j] += Nv @ Sx
            gc[j] += Nv @ Sc
            Sx, Su, Sc = A @ Sx, A @ Su, A @ Sc + c
            Su[:, j] += B
        self.Hq, self.Gx, self.gc = 0.5 * (Hq + Hq.T), Gx, gc   # cost U'Hq U + 2 U'(Gx d0 + gc)
        self.H, self.lim = H, limits
        self.step = limits.rate_max * limits.dt
        D = sp.eye(H, format="csc") - sp.eye(H, k=-1, format="csc")
        self._Ac = sp.vstack([sp.eye(H, format="csc"), D], format="csc")
        self._lo = np.r_[-limits.u_max * np.ones(H), -self.step * np.ones(H)]
        self._hi = -self._lo.copy()
        self._prob = osqp.OSQP()
        self._prob.setup(sp.triu(sp.csc_matrix(2.0 * self.Hq), format="csc"), np.zeros(H), self._Ac,
                         self._lo.copy(), self._hi.copy(), eps_abs=eps, eps_rel=eps, polishing=False,
                         max_iter=max_iter, verbose=False, warm_starting=True)
        self.U = None                    # the last plan (for the warm start and a late step)
        self.failures = 0

    def reset(self) -> None:
        self.U = None

    def solve(self, d0: np.ndarray, u_prev: float) -> np.ndarray | None:
        """The plan U (H,) from the deviation d0 with u_{-1} = u_prev, or None when OSQP fails."""
        um = self.lim.u_max
        up = min(max(float(u_prev), -um), um)
        lo, hi = self._lo.copy(), self._hi.copy()
        lo[self.H], hi[self.H] = up - self.step, up + self.step
        q = 2.0 * (self.Gx @ d0 + self.gc)
        self._prob.update(q=q, l=lo, u=hi)
        if self.U is not None:
            self._prob.warm_start(x=np.r_[self.U[1:], self.U[-1]])
        res = self._prob.solve(raise_error=False)
        x = res.x
        if x is None or not np.all(np.isfinite(x)) or res.info.status_val not in (1, 2):
            self.failures += 1           # 1 solved, 2 solved inaccurate (OSQP's codes)
            self.U = None
            return None
        U = np.empty(self.H)
        prev = up
        for j in range(self.H):          # the limits exactly (OSQP's tolerance is eps)
            prev = U[j] = self.lim.clamp(float(x[j]), prev)
        self.U = U
        return U


class Balance:
    """The LQR balance u = -K (s - s*) of a linearisation (A, B, c) at the upright rest state
    s*, and its basin: ``catches(x, u_prev)`` simulates a model under the LQR with the set-point
    limits (box and rate: the nonlinearity that bounds the basin) for ``basin_steps`` steps and
    says whether theta stays within ``basin_stay`` of upright and ends within ``basin_end`` at
    speed below ``basin_end_speed`` (with ``basin_box`` < 1: and its set-point stays below
    basin_box x u_max).  The model (``basin_model``): "linear", the affine model
    s_{j+1} = s* + c + A (s_j - s*) + B u_j; "nonlinear", ``dyn`` itself; "mean", ``mean_dyn``
    (the planner's model; ``dyn`` when not given), both compiled (``CompiledCatch``) where the
    model has a compiled form, else stepped by ``step_numpy``."""

    def __init__(self, dyn, target: float, s: "MPCSettings", limits: "SetpointLimits", mean_dyn=None):
        t = lqr_terms(dyn, target, s, limits.dt)
        self.K, self.xs, self.P = t["K"], t["xs"], t["P"]
        self.A, self.B = t["A"], t["B"][:, 0]
        self.c = dyn.step_numpy(self.xs[None], np.zeros((1, 1)))[0] - self.xs
        self.dyn, self.lim, self.s = dyn, limits, s
        self.it = dyn.i_theta
        self.target = float(target)
        self.check_dyn = {"linear": None, "nonlinear": dyn,
                          "mean": mean_dyn if mean_dyn is not None else dyn}[s.basin_model]
        self._compiled = None
        if self.check_dyn is not None:
            from .compiled import CompiledCatch
            try:
                self._compiled = CompiledCatch(self.check_dyn)
                self.catches(self.xs, 0.0, self.target)      # compiles now, not in a timed step
            except DfsbError:                                # no compiled form: step_numpy
                self._compiled = None
        # balance_qp_horizon > 0: the constrained linear MPC on the same linearisation and cost
        self.qp = (BalanceQP(self.A, self.B, self.c, t["Q"], t["R"], t["N"], t["P"], limits,
                             s.balance_qp_horizon) if s.balance_qp_horizon > 0 else None)

    def rest_state(self, target: float) -> np.ndarray:
        """s* with its theta history at ``target`` (an upright; alpha and the set-points 0)."""
        xs = self.xs.copy()
        xs[self.dyn.slices["theta"]] = target
        return xs

    @functools.cached_property
    def p_rows(self) -> np.ndarray:
        """Rows R of P = R'R, sqrt(l_i) v_i' of P = V diag(l) V' (l_i > 1e-12 max l): the LQR's
        cost-to-go as a sum of squares (``MPCSettings.window_lqr``)."""
        lam, V = np.linalg.eigh(0.5 * (self.P + self.P.T))
        keep = lam > 1e-12 * lam.max()
        return np.sqrt(lam[keep])[:, None] * V[:, keep].T

    def _deviation(self, x: np.ndarray, target: float) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) - self.rest_state(target)

    def u(self, x: np.ndarray, target: float) -> float:
        return float(-(self.K @ self._deviation(x, target))[0])

    def u_constrained(self, x: np.ndarray, target: float, u_prev: float) -> float:
        """The first set-point of the constrained plan from x (``BalanceQP.solve``), within the
        box and one rate step of ``u_prev``; the clamped LQR's when there is no QP or it fails."""
        if self.qp is None:
            return self.lim.clamp(self.u(x, target), u_prev)
        U = self.qp.solve(self._deviation(x, target), u_prev)
        return float(U[0]) if U is not None else self.lim.clamp(self.u(x, target), u_prev)

    def catches(self, x: np.ndarray, u_prev: float, target: float) -> bool:
        s, lim, it = self.s, self.lim, self.it
        z = np.asarray(x, dtype=np.float64).copy()
        z[self.dyn.slices["theta"]] += self.target - target     # onto this LQR's upright
        if self._compiled is not None:
            return self._compiled.catches(z, u_prev, self.K, self.xs, s, lim)
        d = z - self.xs
        step, um = lim.rate_max * lim.dt, lim.u_max
        u = float(u_prev)
        linear = self.check_dyn is None      # hoisted: the check runs at every step near upright
        for _ in range(s.basin_steps):
            v = float(-(self.K @ d)[0])
            u = min(max(u + min(max(v - u, -step), step), -um), um)
            if s.basin_box < 1.0 and abs(u) >= s.basin_box * um:
                return False
            if linear:
                d = self.c + self.A @ d + self.B * u
            else:
                d = self.check_dyn.step_numpy((self.xs + d)[None], np.array([[u]]))[0] - self.xs
            if not abs(d[it]) < s.basin_stay or not np.isfinite(d[it]):
                return False
        return abs(d[it]) < s.basin_end and abs(d[it] - d[it + 1]) / lim.dt < s.basin_end_speed


# --------------------------------------------------------------------------- controller


class MPCController:
    """Receding-horizon iLQG on a ``PlanningDynamics`` at every step, in simulated real time.

    ``costs_for(target) -> (running PenaltyCost, terminal cost)``: the task's costs towards an
    upright ``target``.  ``guesses()`` -> (G, H) set-point sequences (e.g. the task's resonant
    sinusoids): when the pendulum is still ``retry_tol`` from upright 20 steps after the planned
    arrival (or fell), the one of lowest model cost from the measured state becomes the plan of a
    new swing-up arriving H steps later.  ``start(U, X, target, k_up)``: the initial plan (set-points U (H,), states X (H+1, n),
    from rest), its upright target and arrival step.  ``act(theta, alpha)`` with the
    measurements of step k (appended to the histories) returns the set-point u_k, always
    within ``limits``.  Per replan: CPU and wall milliseconds, deadline misses.
    """

    on_switch = None
    """Off by default; a method ``f(ctrl, k, x, prev)`` (``MPCController.on_switch = f``, or
    ``f(k, x, prev)`` on one instance): called at each switch to the LQR, after the switch is
    recorded and before its first set-point is sent, with the step k, the state x built from
    the measured histories and the last set-point sent (``bench/catch_counterfactual.py``
    branches the plant there).  It must leave the controller as it found it."""

    def __init__(self, dyn, limits: SetpointLimits, costs_for, settings: MPCSettings | None = None,
                 guesses=None, balance_dyn=None):
        self.dyn, self.lim, self.costs_for, self.guesses = dyn, limits, costs_for, guesses
        self.s = settings or MPCSettings()
        self.balance_dyn = balance_dyn if balance_dyn is not None else dyn
        self.penalty, self.terminal = None, None
        self._bal = None
        self.grey = None                # grey_balance: a ``greybox.GreyBalance`` (set by the loop)
        self.clock = time.thread_time   # the compute clock of the deadline count (a test may fake it)

    # ---------------------------------------------------------------- episode
    def start(self, U, X, target: float, k_up: int, last_step: int | None = None) -> None:
        """``last_step``: the episode's last step; a retry that cannot arrive by it (or one
        past ``max_retries``) is not started and ``gave_up`` is set instead."""
        self.last_step = last_step
        self.gave_up = False
        self.U = np.asarray(U, dtype=np.float64).reshape(-1).copy()
        self.X = np.asarray(X, dtype=np.float64).copy()
        self.Kfb = None
        self.plan_k = 0                 # absolute step of U[0]
        self.target, self.k_up = float(target), int(k_up)
        self.theta, self.alpha, self.sent = [], [], []
        self.busy_until = 0             # a late replan occupies steps < busy_until
        self.pending = None             # (plan_k, U, X, K) taking over at busy_until
        self.replan_ms, self.replan_wall_ms, self.misses, self.stale_steps = [], [], 0, 0
        self.replan_iters = []          # per (regular) replan: the iLQG iterations it ran
        self._alt, self.alt_iters, self.alt_switches = None, [], []   # alternate: candidate, per step, (k, costs)
        self.violations = 0
        self.mode = "mpc"
        self.phases = []                # per step: "mpc", "stale" or "lqr"
        self.retries = 0
        self.rescues, self._rescue_k = 0, 0
        self._bg, self.rescue_log = None, []   # spread rescue in progress; per rescue: a dict
        self.basin_ms, self._pre_c, self._pre_w = [], 0.0, 0.0
        self.balance_qp_ms = []         # balance_qp_horizon > 0: per constrained balance step, CPU ms
        self.jump_refusals = 0          # switch_jump > 0: catches deferred for their jump
        self.disturbance, self._x_prev = 0.0, None   # disturbance_gain: the estimate d, the last state
        self.disturbances = []          # disturbance_gain: d at each step (after its update)
        if getattr(self, "_compiled", None):   # a restarted controller: no offsets carried over
            self._compiled.set_theta_offset(0.0)
            self._compiled.set_stage_offsets(np.zeros(0))
        if self.grey is not None:       # grey_balance: its filter from this episode's first sample
            self.grey.reset()
        self.switches = []              # per switch to the LQR: (step, |theta - upright|, rate, the
        #                                 LQR's first set-point - the last sent, in rate steps)
        if self.s.balance == "lqr" and self._bal is None:   # once per controller (same model)
            try:
                self._bal = Balance(self.balance_dyn, math.pi, self.s, self.lim, mean_dyn=self.dyn)
            except DfsbError:           # no stabilising LQR on this model: the MPC balances
                self._bal = None
        self._costs_for(self.target)
        if self.s.grey_guide:           # compile its kernels before any replan is timed
            from ..tasks.furuta_greybox import theta_path
            theta_path(np.r_[1.0, 0.1, 0.0, 0.1, 1.0, 1.0, 0.0, 0.0, 0.0], np.zeros(4), np.zeros(2), self.lim.dt)
            planner = self._planner() if self.s.compiled else None
            if planner is not None:
                planner.rollout(self.X[0], self.U[:2])   # the plain rollout of _grey_offsets

    def _costs_for(self, target):
        rc, tc = self.costs_for(target)
        self._task_terminal = tc
        if self.s.terminal_lqr > 0 and self._bal is not None and isinstance(tc, QuadraticTerminalCost):
            tc = self._lqr_terminal(tc, target)
        self.penalty, self.terminal, self._cost_target = rc, tc, target
        if getattr(self, "_compiled", None):
            self._compiled.set_costs(rc, tc)

    def _lqr_terminal(self, tc: QuadraticTerminalCost, target: float) -> QuadraticTerminalCost:
        """terminal_lqr = r > 0: 0.5 (x - x_ref)' Qf (x - x_ref) + w (x - s*)' P (x - s*), s* the
        balance's upright rest state at ``target`` (theta histories there, alpha and set-points
        0), P the DARE's solution of its LQR (the LQR's cost-to-go from x_H on its
        linearisation), w = r (0.5 e'Qf e) / (e'P e) with e the pure angle offset (every theta
        lag +1): for it the added term is r x the task's own.  One quadratic, Qf + 2 w P about
        s*, which equals x_ref wherever the task's Qf weighs it."""
        xs = self._bal.rest_state(target)
        used = np.flatnonzero(np.abs(tc.Qf).sum(0) + np.abs(tc.Qf).sum(1))
        if not np.allclose(tc.x_ref[used], xs[used]):
            raise DfsbError("terminal_lqr: the task's terminal reference is not the upright rest state")
        w = self._lqr_scale(tc, self.s.terminal_lqr)
        return QuadraticTerminalCost(tc.Qf + 2.0 * w * self._bal.P, xs)

    def _lqr_scale(self, tc: QuadraticTerminalCost, r: float) -> float:
        """w = r (0.5 e'Qf e) / (e'P e), e the pure angle offset (every theta lag + 1): the scale
        at which w e'P e is r x the task's terminal angle term."""
        e = np.zeros(len(self._bal.xs))
        e[self._bal.dyn.slices["theta"]] = 1.0
        return r * 0.5 * float(e @ tc.Qf @ e) / float(e @ self._bal.P @ e)

    def _window_term(self, k: int, Hh: int):
        """window_lqr > 0, during a swing-up: (j, Cw, offw, rw) of ``TaskCost`` for the first stage
        j >= 1 at which the warm start (the running plan's states from step k on) is within
        ``basin_stay`` of the target upright, with the rows sqrt(l_i) v_i' of P = V diag(l) V'
        (u's column 0), offw_i = sqrt(l_i) v_i's* and rw = 2 w: on stage j they add
        w (x_j - s*)' P (x_j - s*).  None when no stage before the arrival is in the window."""
        tc = self._task_terminal
        if not isinstance(tc, QuadraticTerminalCost) or k >= self.k_up:
            return None
        j0 = k - self.plan_k
        th = np.asarray(self.X)[j0:j0 + Hh, self.dyn.i_theta] if j0 >= 0 else np.zeros(0)
        inside = np.flatnonzero(np.abs(wrap_angle(th[1:] - self._cost_target)) < self.s.basin_stay)
        if not inside.size:
            return None
        R = self._bal.p_rows
        xs = self._bal.rest_state(self._cost_target)
        Cw = np.concatenate([R, np.zeros((len(R), 1))], 1)
        rw = np.full(len(R), 2.0 * self._lqr_scale(tc, self.s.window_lqr))
        return int(inside[0]) + 1, Cw, R @ xs, rw

    def _planner(self):
        """The compiled planner of the replans (numba; built on first use), or None for a model
        without a compiled form (generic kernel parts: ``ilqg`` plans)."""
        if getattr(self, "_compiled", None) is None:
            from .compiled import CompiledPlanner
            try:
                self._compiled = CompiledPlanner(self.dyn, self.penalty, self.terminal,
                                                 precision=self.s.precision)
            except DfsbError:
                self._compiled = False
        return self._compiled or None

    def _measure(self, theta, alpha):
        ok = (math.isfinite(theta) and math.isfinite(alpha)
              and abs(theta) < MAX_ANGLE and abs(alpha) < MAX_ANGLE)
        if not ok and self.theta:          # a broken reading: hold the last good one
            theta, alpha = self.theta[-1], self.alpha[-1]
        elif not ok:
            theta, alpha = 0.0, 0.0
        self.theta.append(float(theta))
        self.alpha.append(float(alpha))

    def _planned(self, k: int, x: np.ndarray | None) -> float:
        """Set-point of the current plan at step k (held past its end), with feedback."""
        j = k - self.plan_k
        if j >= len(self.U):
            return float(self.U[-1])
        u = float(self.U[max(j, 0)])
        if self.s.feedback and self.Kfb is not None and x is not None and 0 <= j < len(self.Kfb):
            u += float(self.Kfb[j, 0] @ (x - self.X[j]))
        return u

    def act(self, theta: float, alpha: float) -> float:
        k = len(self.sent)
        self._measure(theta, alpha)
        prev = self.sent[-1] if self.sent else 0.0
        if self.grey is not None and self.mode != "lqr":   # grey_balance: its filter at every sample
            self.grey.observe(self.theta, self.alpha)
        x = self.dyn.state_from_history(self.theta, self.alpha, self.sent)
        if self.pending is not None and k >= self.busy_until:
            self.plan_k, self.U, self.X, self.Kfb = self.pending
            self.pending = None
        err = wrap_angle(self.theta[-1] - math.pi)
        self._pre_c = self._pre_w = 0.0
        if self.s.disturbance_gain > 0:
            self._observe_disturbance(x)
        if self._bal is not None and self.mode != "lqr":
            tgt = nearest_upright(self.theta[-1])
            if self.s.switch == "angle":
                catch = k >= self.k_up // 2 and abs(err) < self.s.switch_tol
            elif abs(err) < self.s.basin_stay:
                c0, w0 = self.clock(), time.perf_counter()
                catch = self._bal.catches(x, prev, tgt)
                self._pre_c, self._pre_w = self.clock() - c0, time.perf_counter() - w0
                self.basin_ms.append(1e3 * self._pre_c)
            else:
                catch = False
            jump = (self._bal.u(x, tgt) - prev) / (self.lim.rate_max * self.lim.dt) if catch else 0.0
            if catch and self.s.switch_jump > 0 and abs(jump) > self.s.switch_jump:
                catch = False                 # switch_jump: deferred, the MPC plays this step
                self.jump_refusals += 1
            if catch:
                self.mode = "lqr"
                if self._bal.qp is not None:
                    self._bal.qp.reset()
                self.switches.append((k, float(abs(err)),
                                      float((self.theta[-1] - self.theta[-2]) / self.lim.dt)
                                      if len(self.theta) > 1 else 0.0, float(jump)))
                if self.on_switch is not None:
                    self.on_switch(k, x, prev)
        if self.mode == "lqr":
            if abs(err) > 1.0:          # fell: back to MPC on the balance cost
                self.mode = "mpc"
            else:
                self._bg = None
                self.phases.append("lqr")
                if self.grey is not None:
                    return self._send(self.grey.u(self.theta, self.alpha, self.sent,
                                                  nearest_upright(self.theta[-1])), prev)
                if self._bal.qp is None:
                    return self._send(self._bal.u(x, nearest_upright(self.theta[-1])), prev)
                return self._send(self._balance_qp(x, prev), prev)
        if k < self.busy_until:
            self.phases.append("stale")
            self.stale_steps += 1
            return self._send(self._planned(k, x), prev)
        if self._bg is not None:
            self._rescue_advance(k, x)
        if self._needs_rescue(k):
            if self.s.rescue_spread > 0:
                self._rescue_begin(k, x)
                self._replan(k, x)
            else:
                self._rescue(k, x)
        elif self.guesses is not None and k >= self.k_up + 20 and abs(err) > self.s.retry_tol:
            if self._may_retry(k):
                self._retry(k, x)
            else:                         # the swing-up failed and no retry fits: give up
                self.gave_up = True
                self._replan(k, x)
        else:
            self._replan(k, x)
        if self.pending is not None:      # late: this step from the previous plan
            self.phases.append("stale")
            self.stale_steps += 1
            return self._send(self._planned(k, x), prev)
        self.phases.append("mpc")
        return self._send(self._planned(k, x), prev)

    def _grey_offsets(self, planner, x: np.ndarray, U0: np.ndarray) -> None:
        """grey_guide: D_j = (theta^g_{j+1} - theta^g_j) - (theta_{j+1} - theta_j) along the warm start
        U0, theta the model's rollout from x and theta^g the grey box's (``furuta_greybox.theta_path``)
        from the grey balance's filter state [beta, beta', theta, theta'] under the rollout's alpha
        (the measured alpha before it, delayed by the grey box's d); the planner's stage offsets
        (``CompiledPlanner.set_stage_offsets``), none where the filter has not started."""
        from ..tasks import furuta_greybox as greybox

        planner.set_stage_offsets(np.zeros(0))
        g = self.grey
        if g is None or g.ekf.x is None or not np.isfinite(U0).all():
            return
        X0 = planner.rollout(x, U0)[0][0]
        i, ia = self.dyn.i_theta, self.dyn.i_alpha
        past = np.asarray(self.alpha[-3:], dtype=np.float64)
        past = np.r_[np.full(3 - len(past), past[0]), past]
        a = greybox.delayed(np.r_[past, X0[1:, ia]], float(g.p[2]))[2:]
        th = greybox.theta_path(g.p, g.ekf.x, a, self.lim.dt)
        D = np.diff(th) - np.diff(X0[:, i])
        if np.isfinite(D).all():
            planner.set_stage_offsets(D)

    def _observe_disturbance(self, x: np.ndarray) -> None:
        """disturbance_gain = g > 0: d <- (1 - g) d + g clip(theta_k - theta^(x_{k-1}, u_{k-1}), c), with
        theta^ the model's one-step prediction without d (offset-free MPC: a constant disturbance on
        Delta theta, estimated from the measured misses), then every replan predicts with d.  Off in the
        LQR phase; its compute counts in the step's (as the basin check's)."""
        prev_x, self._x_prev = self._x_prev, x
        planner = self._planner() if self.s.compiled else None
        if prev_x is None or self.mode == "lqr" or not self.sent or planner is None:
            self.disturbances.append(self.disturbance)
            return
        c0, w0 = self.clock(), time.perf_counter()
        i = self.dyn.i_theta
        X, _ = planner.rollout(prev_x, np.array([self.sent[-1]]))
        miss = float(x[i] - (X[0, 1, i] - self.disturbance))
        if math.isfinite(miss):
            c, g = self.s.disturbance_clip, self.s.disturbance_gain
            self.disturbance = (1.0 - g) * self.disturbance + g * min(max(miss, -c), c)
            planner.set_theta_offset(self.disturbance)
        self.disturbances.append(self.disturbance)
        self._pre_c += self.clock() - c0
        self._pre_w += time.perf_counter() - w0

    def _balance_qp(self, x: np.ndarray, prev: float) -> float:
        """balance_qp_horizon > 0: this step's constrained balance set-point, its compute (with
        this step's basin check) timed; over budget it is a deadline miss and the step sends the
        previous plan's next set-point (held when there is none)."""
        qp = self._bal.qp
        old = qp.U
        c0 = self.clock()
        u = self._bal.u_constrained(x, nearest_upright(self.theta[-1]), prev)
        c = self.clock() - c0 + self._pre_c
        self.balance_qp_ms.append(1e3 * c)
        self._pre_c = self._pre_w = 0.0
        if self.s.budget_ms is not None and 1e3 * c > self.s.budget_ms:
            self.misses += 1
            return float(old[1]) if old is not None and len(old) > 1 else prev
        return u

    def _send(self, u: float, prev: float) -> float:
        out = self.lim.clamp(u, prev)
        if self.lim.violates(out, prev):
            self.violations += 1          # cannot happen (clamp); counted, not assumed
        self.sent.append(out)
        return out

    # ---------------------------------------------------------------- replanning
    def _replan(self, k: int, x: np.ndarray) -> None:
        s, dt = self.s, self.lim.dt
        if k >= self.k_up:                # balance: aim at the nearest upright
            tgt = nearest_upright(self.theta[-1])
            if tgt != self._cost_target:
                self._costs_for(tgt)
        Hh = self.k_up - k if k < self.k_up else s.horizon   # swing-up: shrink to k_up (no balance stages)
        if k < self.k_up and Hh < s.approach_horizon:       # ... or past it, with balance stages there
            Hh = s.approach_horizon
        j0 = k - self.plan_k
        U0 = self.U[min(j0, len(self.U) - 1):]
        U0 = np.concatenate([U0, np.full(max(Hh - len(U0), 0), U0[-1])])[:Hh]
        U0 = np.clip(U0, -self.lim.u_max, self.lim.u_max)
        windowed = s.window_lqr > 0 and self._bal is not None
        task = functools.partial(TaskCost, self.dyn, self.penalty, Hh, self.k_up - k, self._cost_target, s, dt)
        rc = None if windowed else task()
        planner = self._planner() if s.compiled else None      # built before the clock starts
        c0, w0 = self.clock(), time.perf_counter()
        if windowed:                      # window_lqr: its stage term is found within the replan's time
            rc = task(window=self._window_term(k, Hh))
        max_iter, stop_at = s.iterations, None
        t_end = (c0 - self._pre_c + s.anytime * s.budget_ms / 1e3
                 if s.anytime > 0 and s.budget_ms is not None else math.inf)
        fast = planner is not None and np.abs(x).max() < MAX_ANGLE and np.isfinite(U0).all()
        alt = s.alternate and fast and k < self.k_up - s.alternate_min_steps
        if s.grey_guide and fast:         # within the replan's time
            self._grey_offsets(planner, x, U0)
        if s.anytime > 0 and not alt:   # anytime: this step's compute (basin check included) up to anytime x budget
            max_iter = max(s.iterations, s.anytime_max)
            stop_at = None if math.isinf(t_end) else t_end
        # every TaskCost (penalty, balance stages, risk) plans compiled: the same iterations as ilqg
        try:
            with np.errstate(all="ignore"):   # garbage measurements: non-finite rollouts
                if fast:
                    planner.set_costs(rc, self.terminal)
                    res = planner.plan(x, U0, -self.lim.u_max, self.lim.u_max,
                                       max_iter=max_iter, tol=1e-7, alphas=s.alphas,
                                       mu_init=s.mu_init, line_search=s.line_search,
                                       stop_at=stop_at, clock=self.clock, min_iter=s.iterations)
                else:
                    res = ilqg(self.dyn, rc, self.terminal, x, U0[:, None], -self.lim.u_max,
                               self.lim.u_max, max_iter=s.iterations, dynamics_jac=self.dyn.jacobians,
                               tol=1e-7, alphas=s.alphas, mu_init=s.mu_init, line_search=s.line_search)
            plan = (k, res.U[:, 0].copy(), res.X, res.K)
            self.replan_iters.append(int(res.iterations))
        except DfsbError:                 # a non-finite rollout: keep the previous plan
            plan = None
        if not alt:
            self._alt = None
        elif plan is not None:
            plan = self._alternate(k, x, U0, plan, float(res.cost), planner, c0, t_end)
        self._install(plan, k, self.clock() - c0, time.perf_counter() - w0)

    def _alternate(self, k, x, U0, plan, cost, planner, c0, t_end):
        """The second swing-up candidate (``alternate``): a plan of the same horizon towards the
        other upright, warm-started from its own last plan shifted (first: this replan's warm
        start), iterated from the measured state while this step's compute plus its longest
        iteration stays under ``t_end`` (none when even one is not predicted to fit: the main
        replan's time stands in for it).  Returns the plan this step installs: the candidate's,
        with its target taken over, when its model cost is under ``alternate_margin`` x the
        replan's ``cost`` (both from the measured state, each towards its own upright)."""
        s, dt = self.s, self.lim.dt
        Hh = self.k_up - k
        other = self._uprights()[1]
        a = self._alt
        if a is None or a["target"] != other or a["k_up"] != self.k_up:
            a = self._alt = {"target": other, "k_up": self.k_up, "k": k, "U": U0.copy(), "cost": None}
        Ua = _held_rest(a["U"], k - a["k"], Hh)
        now = self.clock()
        if now + (now - c0) > t_end:     # no time left this step
            self.alt_iters.append(0)
            return plan
        rc0, tc = self.costs_for(other)
        try:
            with np.errstate(all="ignore"):
                planner.set_costs(TaskCost(self.dyn, rc0, Hh, Hh, other, s, dt), tc)
                res = planner.plan(x, Ua, -self.lim.u_max, self.lim.u_max, max_iter=s.anytime_max,
                                   tol=1e-7, alphas=s.alphas, mu_init=s.mu_init,
                                   line_search=s.line_search, stop_at=t_end, clock=self.clock)
        except DfsbError:
            self._alt = None
            return plan
        self.alt_iters.append(int(res.iterations))
        a.update(k=k, U=res.U[:, 0].copy(), cost=float(res.cost))
        if not (np.isfinite(res.cost) and res.cost < s.alternate_margin * cost):
            return plan
        self.alt_switches.append((k, cost, float(res.cost)))
        self.target = other
        self._costs_for(other)            # the replans go on towards the other upright
        self._alt = None
        return (k, res.U[:, 0].copy(), res.X, res.K)

    def _needs_rescue(self, k: int) -> bool:
        """During a swing-up: every ``rescue_every`` steps, while ``rescue_min_steps`` remain,
        does the current plan (from the last replan) still predict the arrival within
        ``rescue_tol``?"""
        s = self.s
        if self._bg is not None:
            return False
        if s.rescue_iter <= 0 or k >= self.k_up - s.rescue_min_steps or k - self._rescue_k < s.rescue_every:
            return False
        j = k - self.plan_k
        if j < 0 or len(self.X) - 1 - j < 1:
            return False
        return abs(float(self.X[-1, self.dyn.i_theta]) - self._cost_target) > s.rescue_tol

    def _rescue(self, k: int, x: np.ndarray) -> None:
        """Re-plan the rest of the swing-up from the measured state: ``rescue_iter`` iterations
        towards each upright (warm-started from the current plan), the lower model cost kept.
        One real-time iteration per step cannot leave a plan the plant has fallen off (measured:
        docs/learn.md); the compute counts like a replan (a deadline miss: stale steps)."""
        s, dt = self.s, self.lim.dt
        self._rescue_k = k
        Hh = self.k_up - k
        U0 = self._plan_rest(k, Hh)
        planner = self._planner() if s.compiled else None
        c0, w0 = self.clock(), time.perf_counter()
        best = None
        for tgt in self._uprights():
            rc0, tc = self.costs_for(tgt)
            rc = TaskCost(self.dyn, rc0, Hh, Hh, tgt, s, dt)
            try:
                with np.errstate(all="ignore"):
                    if planner is not None and np.abs(x).max() < MAX_ANGLE:
                        planner.set_costs(rc, tc)
                        res = planner.plan(x, U0, -self.lim.u_max, self.lim.u_max, max_iter=s.rescue_iter,
                                           tol=1e-7)
                    else:
                        res = ilqg(self.dyn, rc, tc, x, U0[:, None], -self.lim.u_max, self.lim.u_max,
                                   max_iter=s.rescue_iter, dynamics_jac=self.dyn.jacobians, tol=1e-7)
            except DfsbError:
                continue
            if np.isfinite(res.cost) and (best is None or res.cost < best[0]):
                best = (float(res.cost), tgt, res)
        c, wall = self.clock() - c0, time.perf_counter() - w0
        if best is None:
            self._costs_for(self._cost_target)
            return self._replan(k, x)
        _, tgt, res = best
        self.rescues += 1
        self.target = tgt
        self._costs_for(tgt)              # the replans go on towards the chosen upright
        self._install((k, res.U[:, 0].copy(), res.X, res.K), k, c, wall)

    # ------------------------------------------------- spread rescue (within the budget)
    def _rescue_begin(self, k: int, x: np.ndarray) -> None:
        """Start a background rescue adopted at step ks = k + ``rescue_spread``: from the state
        the model predicts at ks under the running plan, one warm start (the running plan's
        rest) per upright; ``_rescue_advance`` runs their iterations between replans, as many
        as fit in each step's budget (the compute counts into that step)."""
        s, dt = self.s, self.lim.dt
        planner = self._planner() if s.compiled else None
        if planner is None or not np.abs(x).max() < MAX_ANGLE:
            return
        c0, w0 = self.clock(), time.perf_counter()
        self._rescue_k = k
        D = s.rescue_spread
        ks = k + D
        Hh = self.k_up - ks
        U = self._plan_rest(k, Hh + D)
        with np.errstate(all="ignore"):
            xs = planner.rollout(x, U[:D], u_min=-self.lim.u_max, u_max=self.lim.u_max)[0][0, -1]
        if Hh >= 20 and np.isfinite(xs).all():
            cands = []
            for tgt in self._uprights():
                rc0, tc = self.costs_for(tgt)
                cands.append({"target": tgt, "rc": TaskCost(self.dyn, rc0, Hh, Hh, tgt, s, dt), "tc": tc,
                              "U": U[D:].copy(), "cost": None, "mu": 1.0, "iters": 0, "done": False})
            self._bg = {"k": k, "ks": ks, "x": xs, "cands": cands, "iter_ms": [], "turn": 0}
        self._pre_c += self.clock() - c0
        self._pre_w += time.perf_counter() - w0

    def _rescue_advance(self, k: int, x: np.ndarray) -> None:
        """At ks: adopt the background plan of lowest cost when, rolled out from the measured
        state, it costs under ``rescue_margin`` x the running plan's rest (each on its own
        upright's cost); before ks: its next iterations, while the step's compute (this, the
        basin check and the replan, estimated by the last one) stays under 90 % of the budget."""
        s, bg = self.s, self._bg
        planner = self._planner()
        c0, w0 = self.clock(), time.perf_counter()
        if k >= bg["ks"]:
            self._bg = None
            self._rescue_k = k
            self._rescue_adopt(k, x, bg, planner)
        else:
            est_rep = max(self.replan_ms[-3:] or [1.0])
            budget = s.budget_ms if s.budget_ms is not None else math.inf
            left = [c for c in bg["cands"] if not c["done"]]
            n = 0
            while left:
                used = 1e3 * (self.clock() - c0 + self._pre_c)
                est_it = float(np.median(bg["iter_ms"])) if bg["iter_ms"] else est_rep
                if math.isinf(budget):
                    if n >= 2:
                        break
                elif used + est_it + est_rep > 0.9 * budget:
                    break
                cand = left[bg["turn"] % len(left)]
                bg["turn"] += 1
                t1 = self.clock()
                self._rescue_iterate(cand, bg["x"], planner)
                bg["iter_ms"].append(1e3 * (self.clock() - t1))
                n += 1
                left = [c for c in bg["cands"] if not c["done"]]
            self._bg_iters_step = n
        self._pre_c += self.clock() - c0
        self._pre_w += time.perf_counter() - w0

    def _rescue_iterate(self, cand: dict, xs: np.ndarray, planner) -> None:
        """One iLQG iteration of a background candidate (mu carried between steps)."""
        s = self.s
        try:
            with np.errstate(all="ignore"):
                planner.set_costs(cand["rc"], cand["tc"])
                res = planner.plan(xs, cand["U"], -self.lim.u_max, self.lim.u_max, max_iter=1,
                                   tol=1e-7, mu_init=cand["mu"], alphas=s.alphas)
        except DfsbError:
            cand["done"] = True
            return
        cand["iters"] += 1
        if not np.isfinite(res.cost):
            cand["done"] = True
            return
        h = res.history[-1] if res.history else {}
        mu = float(h.get("mu", cand["mu"]))
        mu = mu / 1.6 if h.get("accepted") else mu * 1.6
        cand["mu"] = min(max(mu, 1e-6), 1e10)
        cand["U"], cand["cost"] = res.U[:, 0].copy(), float(res.cost)
        cand["X"], cand["K"] = res.X, (None if res.K is None else res.K.reshape(res.K.shape[0], -1))
        if res.converged or cand["iters"] >= s.rescue_iter or cand["mu"] >= 1e10:
            cand["done"] = True

    def _rescue_adopt(self, k: int, x: np.ndarray, bg: dict, planner) -> None:
        s, dt = self.s, self.lim.dt
        Hh = self.k_up - k
        if Hh < 2:
            return
        lo, hi = -self.lim.u_max, self.lim.u_max

        def cost(U, tgt, Xb=None, K=None):
            rc0, tc = self.costs_for(tgt)
            planner.set_costs(TaskCost(self.dyn, rc0, len(U), len(U), tgt, s, dt), tc)
            fb = K is not None and len(K) >= len(U) and len(Xb) >= len(U)
            with np.errstate(all="ignore"):
                if fb:   # closed loop under the model: the plan's gains around its states
                    X, Uo = planner.rollout(x, U, Xb[:len(U)], np.zeros(len(U)), K[:len(U)],
                                            u_min=lo, u_max=hi)
                else:
                    X, Uo = planner.rollout(x, U, u_min=lo, u_max=hi)
                c = float(planner.costs(X, Uo)[0])
            return (c if np.isfinite(c) else math.inf), X[0], Uo[0]

        j0 = k - self.plan_k
        Ur = self._plan_rest(k, Hh)
        Kr = None if self.Kfb is None else self.Kfb[j0:].reshape(-1, self.dyn.n)
        c_run = cost(Ur, self._cost_target, self.X[j0:], Kr)[0]
        best = None
        for cand in bg["cands"]:
            if cand["cost"] is None:
                continue
            Uc = cand["U"][:Hh]
            c, X, Uo = cost(Uc, cand["target"], cand.get("X"), cand.get("K"))
            if best is None or c < best[0]:
                best = (c, cand, X, Uo)
        entry = {"k": bg["k"], "ks": k, "running": c_run, "iters": [c["iters"] for c in bg["cands"]],
                 "adopted": False}
        if best is not None:
            entry.update(rescue=best[0], target=best[1]["target"])
            if best[0] < s.rescue_margin * c_run:
                entry["adopted"] = True
                self.rescues += 1
                self.target = best[1]["target"]
                K = best[1].get("K")
                self.plan_k, self.U, self.X = k, best[3].copy(), best[2]
                self.Kfb = None if K is None else K[:Hh, None, :]
        self.rescue_log.append(entry)
        self._costs_for(self.target if entry["adopted"] else self._cost_target)

    def _plan_rest(self, k: int, length: int) -> np.ndarray:
        """The running plan's set-points from step k on, in the box, held at the last one to
        ``length`` steps (a rescue's warm start and its comparison)."""
        return np.clip(_held_rest(self.U, k - self.plan_k, length), -self.lim.u_max, self.lim.u_max)

    def _uprights(self) -> tuple[float, float]:
        """The swing-up's upright target and the other one, 2 pi away (a rescue tries both)."""
        t = self._cost_target
        return t, t - 2 * math.pi * math.copysign(1.0, t)

    def _may_retry(self, k: int) -> bool:
        if self.s.max_retries is not None and self.retries >= self.s.max_retries:
            return False
        H = np.atleast_2d(self.guesses()).shape[1]
        return self.last_step is None or k + H <= self.last_step

    def _retry(self, k: int, x: np.ndarray) -> None:
        """A new swing-up from the measured state: the guess of lowest model cost."""
        from .costs import trajectory_costs

        c0, w0 = self.clock(), time.perf_counter()
        tgt = nearest_upright(self.theta[-1])
        self._costs_for(tgt)
        G = np.clip(np.atleast_2d(self.guesses()), -self.lim.u_max, self.lim.u_max)
        with np.errstate(all="ignore"):
            X = self.dyn.simulate(x, G)
            rc = TaskCost(self.dyn, self.penalty, G.shape[1], G.shape[1], tgt, self.s, self.lim.dt)
            cost = trajectory_costs(rc, self.terminal, X, G[:, :, None])
        cost[~np.isfinite(cost)] = np.inf
        if not np.isfinite(cost).any():
            return self._replan(k, x)
        b = int(np.argmin(cost))
        self._bg = None
        self.k_up, self.target, self.retries = k + G.shape[1], tgt, self.retries + 1
        self._install((k, G[b].copy(), X[b], None), k, self.clock() - c0,
                      time.perf_counter() - w0)

    def _install(self, plan, k: int, c: float, wall: float) -> None:
        """Use a new plan now, or after the steps its compute c (s) occupied (a deadline miss)."""
        dt = self.lim.dt
        s = self.s
        c, wall = c + self._pre_c, wall + self._pre_w     # this step's basin check, if any
        self._pre_c = self._pre_w = 0.0
        self.replan_ms.append(1e3 * c)
        self.replan_wall_ms.append(1e3 * wall)
        if plan is None:
            return
        late = s.budget_ms is not None and 1e3 * c > s.budget_ms
        if late:
            self.misses += 1
            self.busy_until = k + max(1, math.ceil(c / dt) - 1) if c > dt else k + 1
            self.pending = plan
        else:
            self.plan_k, self.U, self.X, self.Kfb = plan
