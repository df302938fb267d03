"""Planning dynamics on histories: a learned forward model plus its ARX model as the
discrete-time system ``x_{k+1} = f(x_k, u_k)`` that ``dfsb.control.ilqg`` optimises.

The learned model (e.g. SP) predicts Delta q_{k+1} of its target q from the histories x_{k-}
(eq. 5); the ARX model stored with it predicts the servo-driven position a_{k+1} from past a and
set-points.  For planning, the state is exactly what those two models read, newest first:

    s_k = [q_k .. q_{k-M},  a_k .. a_{k-Ma},  u_{k-1} .. u_{k-P}]

and the control is the new set-point u_k.  One step is

    q_{k+1} = q_k + m(prepare(x_{k-}))      (GP posterior mean, periodic wrap as in training)
    a_{k+1} = ARX(a_k.., u_k, u_{k-1}..)     (linear)
    and every history shifts by one.

Its Jacobian is a constant matrix (the shifts, the ARX row, q_k -> q_{k+1}) plus one dense row,
the gradient of the GP mean, which one reverse pass gives for the whole horizon
(``PlanningDynamics.jacobians``; the paper used numerical differentiation, kept here as
``finite_difference_jacobians`` for comparison).  See docs/swingup.md.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import DfsbError
from ..gp import CompiledMean

__all__ = ["PlanningDynamics", "finite_difference_jacobians", "wrap_angle"]


def wrap_angle(a):
    """a mapped into [-pi, pi)."""
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi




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
            raise DfsbError("planning needs a forward model (Delta q_{k+1} of its target)")
        others = [p for p in spec.positions if p != spec.target]
        if spec.target not in spec.positions or others != [arx.output]:
            raise DfsbError(f"planning needs a model of positions ({spec.target!r}, "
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

    def state_from_history(self, target, other, sent) -> np.ndarray:
        """The state s_k from measured histories, oldest first: ``target`` (theta_0..theta_k),
        ``other`` (alpha_0..alpha_k) and the set-points ``sent`` before step k (u_0..u_{k-1});
        samples before the start repeat the first one (rest), set-points before it are 0."""
        target, other = np.asarray(target, dtype=np.float64), np.asarray(other, dtype=np.float64)
        sent = np.asarray(sent, dtype=np.float64).reshape(-1)
        x = np.zeros(self.n)
        for name, h in (("theta", target), ("alpha", other)):
            sl = self.slices[name]
            idx = np.maximum(h.size - 1 - np.arange(sl.stop - sl.start), 0)
            x[sl] = h[idx]
        sl = self.slices["u_past"]
        j = sent.size - 1 - np.arange(sl.stop - sl.start)
        x[sl] = np.where(j >= 0, sent[np.maximum(j, 0)] if sent.size else 0.0, 0.0)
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
