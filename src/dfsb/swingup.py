"""Open-loop iLQG swing-up of the Furuta pendulum on a learned model (Appendix 5.1, Figure 5).

The learned SP model predicts Delta theta_{k+1} from the histories x_{k-} = [alpha_{k-}, theta_{k-}]
(eq. 5); the ARX model stored with it predicts alpha_{k+1} from past alpha and set-points.  For
planning, the state is exactly what those two models read, newest first:

    s_k = [theta_k .. theta_{k-M},  alpha_k .. alpha_{k-Ma},  u_{k-1} .. u_{k-P}]

and the control is the new wrist set-point u_k.  One step is

    theta_{k+1} = theta_k + m(prepare(x_{k-}))      (GP posterior mean, periodic wrap as in training)
    alpha_{k+1} = ARX(alpha_k.., u_k, u_{k-1}..)     (linear)
    and every history shifts by one.

Its Jacobian is a constant matrix (the shifts, the ARX row, theta_k -> theta_{k+1}) plus one
dense row, the gradient of the GP mean, which one reverse pass gives for the whole horizon
(``PlanningDynamics.jacobians``; the paper used numerical differentiation, kept here as
``finite_difference_jacobians`` for comparison).  The cost (``swingup_costs``) asks for theta at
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

from .control import ILQGResult, QuadraticTerminalCost, ilqg
from .errors import DfsbError
from .gp import CompiledMean

__all__ = [
    "SPEED_TOL",
    "SUCCESS_WINDOW_S",
    "THETA_TOL",
    "PlanningDynamics",
    "PenaltyCost",
    "SwingupPlan",
    "SwingupSettings",
    "evaluate_on_plant",
    "finite_difference_jacobians",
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
    "wrap_angle",
]

THETA_TOL = 0.3          # rad, |theta - pi| (mod 2 pi) counted as upright (DESIGN.md)
SPEED_TOL = 1.0          # rad/s, |theta_dot| counted as "small" (as dfsb.plant.swingup)
SUCCESS_WINDOW_S = 0.25  # s, the part of the plan's end where success is looked for
RMSE_STEPS = 100         # predicted-vs-plant RMSE over steps 1..100 (0.71 s, the paper's claim)


def wrap_angle(a):
    """a mapped into [-pi, pi)."""
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi




# --------------------------------------------------------------------------- dynamics
class PlanningDynamics:
    """x_{k+1} = f(x_k, u_k) on the history state of a forward model plus its ARX model.

    ``model``: a forward ``DynamicsModel`` whose positions are its target (theta, learned by
    the GP) and the ARX model's output (alpha); inputs, if the model reads any, must be the
    ARX input (the set-point, i.e. the control).  Batched torch float64, as ``ilqg`` wants.
    ``fast``: the GP mean through ``CompiledMean`` (else ``gp.mean_function()``, the reference).
    """

    def __init__(self, model, arx, fast: bool = True):
        spec = model.spec
        if spec.task != "forward":
            raise DfsbError("swing-up planning needs a forward model (Delta theta_{k+1})")
        others = [p for p in spec.positions if p != spec.target]
        if spec.target not in spec.positions or others != [arx.output]:
            raise DfsbError(f"swing-up planning needs a model of positions ({spec.target!r}, "
                            f"{arx.output!r}); this one reads {', '.join(spec.positions)}")
        if any(name != arx.input for name in spec.inputs):
            raise DfsbError(f"the model reads inputs {', '.join(spec.inputs)}; only the ARX input "
                            f"{arx.input!r} (the set-point) can be planned")
        self.model, self.arx = model, arx
        self.target, self.other, self.input = spec.target, arx.output, arx.input
        M = spec.lags
        nq = M + 1
        na = max(M + 1, arx.na, 3)    # >= 3: the wrist acceleration of the cost
        nu = max(arx.nb - 1, spec.input_lags if spec.inputs else 0, 2)  # >= 2: set-point acceleration
        self.slices = {"theta": slice(0, nq), "alpha": slice(nq, nq + na),
                       "u_past": slice(nq + na, nq + na + nu)}
        self.n, self.m = nq + na + nu, 1
        self.i_theta, self.i_alpha, self.i_u = 0, nq, nq + na
        # window column -> state index (-1: the control u_k)
        cols = []
        for name in spec.positions:
            base = self.i_theta if name == self.target else self.i_alpha
            cols += [base + j for j in range(M + 1)]
        for _ in spec.inputs:
            cols += [-1] + [self.i_u + j for j in range(spec.input_lags)]
        cols = np.asarray(cols)
        self.window_dim = cols.size
        self._ctrl_col = np.flatnonzero(cols < 0)
        self._state_cols = np.flatnonzero(cols >= 0)
        self._state_idx = cols[cols >= 0]
        # the linear part: x_{k+1} = A x_k + B u_k (+ the GP mean on row i_theta)
        A = np.zeros((self.n, self.n))
        B = np.zeros((self.n, 1))
        A[0, 0] = 1.0
        A[1:nq, 0:nq - 1] = np.eye(nq - 1)
        c = np.asarray(arx.coef, dtype=np.float64)
        A[self.i_alpha, self.i_alpha:self.i_alpha + arx.na] = c[:arx.na]
        B[self.i_alpha, 0] = c[arx.na]
        A[self.i_alpha, self.i_u:self.i_u + arx.nb - 1] = c[arx.na + 1:arx.na + arx.nb]
        A[self.i_alpha + 1:self.i_alpha + na, self.i_alpha:self.i_alpha + na - 1] = np.eye(na - 1)
        B[self.i_u, 0] = 1.0
        A[self.i_u + 1:self.i_u + nu, self.i_u:self.i_u + nu - 1] = np.eye(nu - 1)
        self.A, self.B = A, B
        self.offset = np.zeros(self.n)
        self.offset[self.i_alpha] = c[-1]
        self._AT, self._BT = torch.from_numpy(A.T.copy()), torch.from_numpy(B.T.copy())
        self._off = torch.from_numpy(self.offset)
        self._sidx = torch.from_numpy(self._state_idx)
        self.fast = bool(fast)
        self._mean = CompiledMean(model.gp) if fast else model.gp.mean_function()
        self._params = [p for p in model.gp.parameters()]

    # ---------------------------------------------------------------- pieces
    def window(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The model's window x_{k-} (eq. 5, unwrapped) of states x (B, n) and controls u (B, 1)."""
        W = x.new_empty((x.shape[0], self.window_dim))
        W[:, self._state_cols] = x[:, self._sidx]
        if self._ctrl_col.size:
            W[:, self._ctrl_col] = u[:, :1]
        return W

    def delta_theta(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """GP posterior mean of Delta theta_{k+1}, through ``model.prepare`` (periodic wrap)."""
        return self._mean(self.model.prepare(self.window(x, u)))

    def prepare_numpy(self, W: np.ndarray) -> np.ndarray:
        """``model.prepare`` (``wrap_periodic``) in numpy, in place: each periodic history
        shifted by a multiple of 2 pi so that its newest sample lies in [-pi, pi)."""
        for name in self.model.config.periodic:
            sl = self.model.layout[name]
            shift = (2 * math.pi) * np.floor((W[:, sl.start] + math.pi) / (2 * math.pi))
            W[:, sl] -= shift[:, None]
        return W

    def step_numpy(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step in numpy (the rollout path: no autograd, lower overhead)."""
        W = np.empty((x.shape[0], self.window_dim))
        W[:, self._state_cols] = x[:, self._state_idx]
        if self._ctrl_col.size:
            W[:, self._ctrl_col] = u[:, :1]
        d = self._mean.numpy(self.prepare_numpy(W)) if self.fast else \
            self.delta_theta(torch.from_numpy(x), torch.from_numpy(u)).detach().numpy()
        nxt = x @ self.A.T + u @ self.B.T + self.offset
        nxt[:, self.i_theta] += d
        return nxt

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step, batched: numpy under ``torch.no_grad()`` (ilqg's rollouts), else torch
        (differentiable, e.g. by ``torch.func`` in ``control.dynamics_jacobians``)."""
        if not torch.is_grad_enabled():
            return torch.from_numpy(self.step_numpy(x.numpy(), u.numpy()))
        nxt = torch.addmm(self._off, x, self._AT) + u @ self._BT
        d = self.delta_theta(x, u)
        return torch.cat([nxt[:, :1] + d[:, None], nxt[:, 1:]], dim=1)

    def jacobians(self, X: torch.Tensor, U: torch.Tensor):
        """Exact (f_x (H, n, n), f_u (H, n, 1)): the constant A, B plus the GP mean's
        gradient on row theta_{k+1}, all H gradients from one reverse pass (rows independent)."""
        X = torch.as_tensor(X, dtype=torch.float64)
        U = torch.as_tensor(U, dtype=torch.float64).reshape(X.shape[0], 1)
        grads = [p.requires_grad for p in self._params]
        try:
            for p in self._params:  # no graph through the hyperparameters
                p.requires_grad_(False)
            with torch.enable_grad():
                W = self.window(X.detach(), U.detach()).requires_grad_(True)
                d = self._mean(self.model.prepare(W))
                (g,) = torch.autograd.grad(d.sum(), W)
        finally:
            for p, r in zip(self._params, grads):
                p.requires_grad_(r)
        g = g.numpy()
        Hh = X.shape[0]
        fx = np.repeat(self.A[None], Hh, axis=0)
        fu = np.repeat(self.B[None], Hh, axis=0)
        np.add.at(fx, (slice(None), self.i_theta, self._state_idx), g[:, self._state_cols])
        if self._ctrl_col.size:
            fu[:, self.i_theta, 0] += g[:, self._ctrl_col].sum(1)
        return fx, fu

    # ---------------------------------------------------------------- helpers
    def rest_state(self, theta: float = 0.0, alpha: float = 0.0) -> np.ndarray:
        """All histories constant: the pendulum at rest (theta = 0 hangs down), set-points 0."""
        x = np.zeros(self.n)
        x[self.slices["theta"]] = theta
        x[self.slices["alpha"]] = alpha
        return x

    def simulate(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States (B, H+1, n) of set-point sequences U (B, H) or (H,) from x0, open loop."""
        U = np.atleast_2d(np.asarray(U, dtype=np.float64))
        B, Hh = U.shape
        X = np.empty((B, Hh + 1, self.n))
        X[:, 0] = np.asarray(x0, dtype=np.float64)[None]
        for k in range(Hh):
            X[:, k + 1] = self.step_numpy(X[:, k], U[:, k:k + 1])
        return X


def finite_difference_jacobians(dynamics, X, U, eps: float = 1e-6):
    """Central finite differences of ``dynamics`` (the paper's numerical linearisation):
    (f_x (H, n, n), f_u (H, n, m)) from one batched call of 2 (n + m) H perturbed points."""
    X = torch.as_tensor(X, dtype=torch.float64)
    U = torch.as_tensor(U, dtype=torch.float64)
    Hh, n = X.shape
    m = U.shape[1]
    Z = torch.cat([X, U], 1)
    E = eps * torch.eye(n + m, dtype=torch.float64)
    P = torch.cat([Z[:, None, :] + E[None], Z[:, None, :] - E[None]], 1).reshape(-1, n + m)
    with torch.no_grad():
        F = dynamics(P[:, :n], P[:, n:]).reshape(Hh, 2, n + m, n)
    J = ((F[:, 0] - F[:, 1]) / (2 * eps)).permute(0, 2, 1).numpy()  # (H, n, n + m)
    return J[:, :, :n], J[:, :, n:]


# --------------------------------------------------------------------------- costs


class PenaltyCost:
    """Running cost sum_j 0.5 r_j g_j^2 + 0.5 w_j max(|g_j| - g_j^max, 0)^2 of linear
    combinations g_j = c_j^T [x; u] of state and control (set-point, its rate and
    acceleration, the wrist acceleration on the ARX history, ...); exact gradient and
    Hessian in ``derivatives`` (the fast path of ``ilqg``, like ``QuadraticCost``).

    ``terms``: (name, c (n + m,), r, w, g_max) tuples.
    """

    def __init__(self, n: int, terms):
        self.n = n
        self.names = [t[0] for t in terms]
        self.C = np.array([t[1] for t in terms], dtype=np.float64)      # (J, n + m)
        self.r = np.array([t[2] for t in terms], dtype=np.float64)
        self.w = np.array([t[3] for t in terms], dtype=np.float64)
        self.gmax = np.array([t[4] for t in terms], dtype=np.float64)
        self._t = {k: torch.from_numpy(v) for k, v in
                   (("C", self.C), ("r", self.r), ("w", self.w), ("gmax", self.gmax))}

    def __call__(self, x, u, k):
        g = torch.cat([x, u], 1) @ self._t["C"].T
        over = torch.relu(g.abs() - self._t["gmax"])
        return 0.5 * (g * g) @ self._t["r"] + 0.5 * (over * over) @ self._t["w"]

    def values(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """g_j along a trajectory, (H, J)."""
        return np.concatenate([X, U], 1) @ self.C.T

    def derivatives(self, X: np.ndarray, U: np.ndarray):
        n = self.n
        g = self.values(X, U)                                            # (H, J)
        over = np.maximum(np.abs(g) - self.gmax, 0.0)
        d1 = self.r * g + self.w * over * np.sign(g)                     # dl/dg
        d2 = self.r + self.w * (over > 0)                                # d2l/dg2
        lz = d1 @ self.C                                                 # (H, n + m)
        lzz = np.einsum("hj,ja,jb->hab", d2, self.C, self.C)
        return lz[:, :n], lz[:, n:], lzz[:, :n, :n], lzz[:, n:, n:], lzz[:, n:, :n]


@dataclass(frozen=True)
class SwingupSettings:
    """Horizon, weights and optimiser budget of the swing-up (defaults: docs/swingup.md)."""

    horizon: int = 180            # steps of 1/140 s: 1.29 s (the plant's own feasibility
    #                               search, dfsb.plant.swingup, first reaches upright at 1.29 s)
    tail: int = 70                # steps played after the plan (set-point held), figure only
    q_theta: float = 200.0        # terminal weight on (theta_H - target)^2, rad^-2
    q_speed: float = 2.0          # terminal weight on ((theta_H - theta_{H-1}) / dt)^2, (rad/s)^-2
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
    Terminal: (theta_H - target)^2 and ((theta_H - theta_{H-1}) / dt)^2 (near-zero speed).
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
    x_ref = np.zeros(n)
    x_ref[dyn.i_theta:dyn.i_theta + 2] = target
    return running, QuadraticTerminalCost(Qf, x_ref)


def initial_guesses(horizon: int, dt: float, u_max: float, rate_max: float,
                    period: float) -> np.ndarray:
    """Resonant pumping set-points (G, H): sinusoids near the pendulum's natural frequency
    (1/period and below, since large swings are slower), constant or growing amplitude, both
    signs, faded in over 0.25 s (no rate step from rest), rate- and range-limited like the
    plant's limiter."""
    from .plant.sim import limit_setpoints
    from .plant.params import FurutaParams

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
                 quiet: bool = True, guesses: np.ndarray | None = None) -> SwingupPlan:
    """iLQG from the best ``settings.starts`` guesses towards each target; the plan with the
    lowest model cost wins.  ``guesses`` (G, H): set-point sequences to consider besides the
    resonant sinusoids (e.g. a previous plan)."""
    from .control import _trajectory_costs
    from .plant.params import FurutaParams

    p = params or FurutaParams()
    s = settings or SwingupSettings()
    dt = 1.0 / p.sample_rate
    t0 = time.perf_counter()
    x0 = dyn.rest_state()
    G = initial_guesses(s.horizon, dt, p.u_max, p.rate_max, p.pendulum_period)
    if guesses is not None:
        G = np.vstack([np.clip(np.atleast_2d(guesses), -p.u_max, p.u_max), G])
    XG = dyn.simulate(x0, G)
    runs, best = [], None
    for target in s.targets:
        rc, tc = swingup_costs(dyn, s, dt, p.rate_max, target)
        gc = _trajectory_costs(rc, tc, XG, G[:, :, None])
        for g in np.argsort(gc)[: s.starts]:
            t1 = time.perf_counter()
            res = ilqg(dyn, rc, tc, x0, G[g][:, None], -p.u_max, p.u_max, max_iter=s.max_iter,
                       dynamics_jac=dyn.jacobians, tol=1e-7)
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
    from .plant.params import FurutaParams
    from .plant.sim import FurutaPlant, limit_setpoints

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
    from .figures import fig5_swingup
    from .plant.params import FurutaParams

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    p = params or FurutaParams()
    s = settings or (SwingupSettings(max_iter=120, starts=1) if quick else SwingupSettings())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # many small operations: one thread is fastest (control.py)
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
            from .plant.viz import render_gif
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

    from .data import Trajectory
    from .model import DynamicsModel

    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "m.pt")
        new = DynamicsModel.load(Path(tmp) / "m.pt")
    L = max(new.spec.lags, new.spec.input_lags)
    cols = {k: np.concatenate([np.full(L, v[0]), v]) for k, v in traj.columns.items()}
    padded = Trajectory(t=np.arange(len(traj) + L) * traj.dt, columns=cols, source=traj.source)
    w = new.windows([padded], max_points=None)
    gp = new.gp
    y = (torch.as_tensor(w.y, dtype=torch.float64) - gp.y_mean) / gp.y_scale
    gp.X = torch.cat([gp.X, new.prepare(w.X)])
    gp.y = torch.cat([gp.y, y])
    gp._cache = None
    return new


def swingup_rounds(model, arx, out, rounds: int = 3, seed: int = 0, quiet: bool = False, *,
                   params=None, settings: SwingupSettings | None = None) -> dict:
    """Model-based RL rounds (a diagnostic, not the study's metric): plan, play on the plant,
    condition the GP on the run (``with_trajectory_data``, hyperparameters fixed), replan
    warm-started from the last plan, until success or ``rounds`` extra rounds.  Writes
    ``out/fig5_round{r}.png``; returns {"rounds": [...], "success_round": r or None}."""
    from .figures import fig5_swingup
    from .plant.params import FurutaParams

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
    from .plant.params import FurutaParams
    from .plant.sim import FurutaPlant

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
                x = dyn.rest_state()
                for j in range(dyn.slices["theta"].stop - dyn.slices["theta"].start):
                    x[dyn.i_theta + j] = theta[max(k - j, 0)]
                for j in range(dyn.slices["alpha"].stop - dyn.slices["alpha"].start):
                    x[dyn.i_alpha + j] = alpha[max(k - j, 0)]
                for j in range(dyn.slices["u_past"].stop - dyn.slices["u_past"].start):
                    x[dyn.i_u + j] = sent[k - 1 - j] if k - 1 - j >= 0 else 0.0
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
    from .model import DynamicsModel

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
