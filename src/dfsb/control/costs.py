"""Costs for ``dfsb.control.ilqg``: quadratic and penalty (hinge) running costs, a quadratic
terminal cost, their exact derivatives, and the derivatives of any other batched torch cost by
``torch.func``.

A running cost is ``l(x (B, n), u (B, m), k (B,)) -> (B,)``, a terminal cost ``l_f(x (B, n)) ->
(B,)``, both batched torch float64; a cost with a ``derivatives`` method supplies exact
derivatives (the fast path of ``ilqg``), else ``torch.func`` differentiates it.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "PenaltyCost",
    "QuadraticCost",
    "QuadraticTerminalCost",
    "running_cost_derivatives",
    "terminal_cost_derivatives",
    "trajectory_costs",
]


class QuadraticCost:
    """Running cost ``0.5 dx'Q dx + 0.5 du'R du + dx'N du`` with ``dx = x - x_ref[k]``,
    ``du = u - u_ref[k]``; exact analytic derivatives (the fast path of ``ilqg``).

    ``x_ref`` is (n,) or (H, n), ``u_ref`` is (m,) or (H, m); ``N`` is (n, m).
    """

    def __init__(self, Q, R, x_ref=None, u_ref=None, N=None):
        self.Q = np.asarray(Q, dtype=np.float64)
        self.R = np.asarray(R, dtype=np.float64)
        n, m = self.Q.shape[0], self.R.shape[0]
        self.N = np.zeros((n, m)) if N is None else np.asarray(N, dtype=np.float64)
        self.x_ref = np.zeros(n) if x_ref is None else np.asarray(x_ref, dtype=np.float64)
        self.u_ref = np.zeros(m) if u_ref is None else np.asarray(u_ref, dtype=np.float64)
        self._t = {k: torch.from_numpy(v) for k, v in vars(self).items() if isinstance(v, np.ndarray)}

    def _ref(self, name, k):
        r = self._t[name]
        return r if r.ndim == 1 else r[k]

    def __call__(self, x, u, k):
        dx = x - self._ref("x_ref", k)
        du = u - self._ref("u_ref", k)
        t = self._t
        return (
            0.5 * ((dx @ t["Q"]) * dx).sum(-1)
            + 0.5 * ((du @ t["R"]) * du).sum(-1)
            + ((dx @ t["N"]) * du).sum(-1)
        )

    def derivatives(self, X: np.ndarray, U: np.ndarray):
        """(lx, lu, lxx, luu, lux) at steps k = 0..H-1 for X (H, n), U (H, m)."""
        H = X.shape[0]
        xr = self.x_ref if self.x_ref.ndim == 1 else self.x_ref[:H]
        ur = self.u_ref if self.u_ref.ndim == 1 else self.u_ref[:H]
        dx, du = X - xr, U - ur
        Qs = 0.5 * (self.Q + self.Q.T)
        Rs = 0.5 * (self.R + self.R.T)
        lx = dx @ Qs + du @ self.N.T
        lu = du @ Rs + dx @ self.N
        lxx = np.broadcast_to(Qs, (H,) + Qs.shape)
        luu = np.broadcast_to(Rs, (H,) + Rs.shape)
        lux = np.broadcast_to(self.N.T, (H,) + self.N.T.shape)
        return lx, lu, lxx, luu, lux


class QuadraticTerminalCost:
    """Terminal cost ``0.5 (x - x_ref)' Qf (x - x_ref)`` with exact analytic derivatives."""

    def __init__(self, Qf, x_ref=None):
        self.Qf = np.asarray(Qf, dtype=np.float64)
        self.x_ref = np.zeros(self.Qf.shape[0]) if x_ref is None else np.asarray(x_ref, dtype=np.float64)
        self._Qf = torch.from_numpy(self.Qf)
        self._xr = torch.from_numpy(self.x_ref)

    def __call__(self, x):
        dx = x - self._xr
        return 0.5 * ((dx @ self._Qf) * dx).sum(-1)

    def derivatives(self, x: np.ndarray):
        """(vx, vxx) at x (n,)."""
        Qs = 0.5 * (self.Qf + self.Qf.T)
        return (x - self.x_ref) @ Qs, Qs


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


def _grad_hess_rows(fun, Z: torch.Tensor):
    """Per-row gradient (B, d) and Hessian (B, d, d) of ``fun(Z) -> (B,)``, rows independent."""
    d = Z.shape[1]
    with torch.enable_grad():
        grad, vjp = torch.func.vjp(torch.func.grad(lambda z: fun(z).sum()), Z)
        (hess,) = torch.func.vmap(vjp)(torch.eye(d, dtype=Z.dtype)[:, None, :].expand(-1, Z.shape[0], -1))
    hess = hess.permute(1, 0, 2)
    return grad, 0.5 * (hess + hess.transpose(1, 2))


def running_cost_derivatives(running_cost, X: torch.Tensor, U: torch.Tensor):
    """(lx, lu, lxx, luu, lux) of ``running_cost`` at steps k = 0..H-1 (torch.func, batched)."""
    if hasattr(running_cost, "derivatives"):
        return running_cost.derivatives(X.numpy(), U.numpy())
    n = X.shape[1]
    K = torch.arange(X.shape[0])
    grad, hess = _grad_hess_rows(lambda z: running_cost(z[:, :n], z[:, n:], K), torch.cat([X, U], 1))
    grad, hess = grad.detach().numpy(), hess.detach().numpy()
    return grad[:, :n], grad[:, n:], hess[:, :n, :n], hess[:, n:, n:], hess[:, n:, :n]


def terminal_cost_derivatives(terminal_cost, x: torch.Tensor):
    """(vx, vxx) of ``terminal_cost`` at x (n,) by torch.func."""
    if hasattr(terminal_cost, "derivatives"):
        return terminal_cost.derivatives(x.numpy())
    grad, hess = _grad_hess_rows(terminal_cost, x.reshape(1, -1))
    return grad[0].detach().numpy(), hess[0].detach().numpy()


def trajectory_costs(running_cost, terminal_cost, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Total cost (A,) of trajectories X (A, H+1, n), U (A, H, m), one batched call each."""
    A, Hh, m = U.shape
    n = X.shape[2]
    with torch.no_grad():
        K = torch.arange(Hh).repeat(A)
        lr = running_cost(torch.from_numpy(np.ascontiguousarray(X[:, :Hh]).reshape(A * Hh, n)),
                          torch.from_numpy(np.ascontiguousarray(U).reshape(A * Hh, m)), K)
        lf = terminal_cost(torch.from_numpy(np.ascontiguousarray(X[:, Hh])))
    return lr.reshape(A, Hh).sum(1).numpy() + lf.numpy()


def risk_terms(var, risk: float, X: np.ndarray, U: np.ndarray, derivatives: bool = False):
    """c_k = risk log(1 + var_k) of ``TaskCost`` (var: its ``_Variance``, the latent GP variance
    of Delta theta in units of the noise, R&W eq. 2.26) at X (B, n), U (B,); with
    ``derivatives`` also its exact gradient gz (B, n + 1) (autograd, no graph through the
    hyperparameters) and the Gauss-Newton Hessian gz gz' / (2 max(c, 1e-12)) of
    ``TaskCost.derivatives``."""
    Xt = torch.from_numpy(np.ascontiguousarray(X, dtype=np.float64))
    Ut = torch.from_numpy(np.ascontiguousarray(U, dtype=np.float64).reshape(-1, 1))
    if not derivatives:
        with torch.no_grad():
            return (risk * torch.log1p(var(Xt, Ut))).numpy()
    Xt.requires_grad_(True)
    Ut.requires_grad_(True)
    params = [q for q in var.gp.parameters() if q.requires_grad]
    try:
        for q in params:
            q.requires_grad_(False)
        with torch.enable_grad():
            c = risk * torch.log1p(var(Xt, Ut))
            gx, gu = torch.autograd.grad(c.sum(), (Xt, Ut), allow_unused=True)
    finally:
        for q in params:
            q.requires_grad_(True)
    gu = torch.zeros_like(Ut) if gu is None else gu
    gz = torch.cat([gx, gu], 1).detach().numpy()
    cv = np.maximum(c.detach().numpy(), 1e-12)
    return c.detach().numpy(), gz, gz[:, :, None] * gz[:, None, :] / (2.0 * cv[:, None, None])
