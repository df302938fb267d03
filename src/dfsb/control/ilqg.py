"""Box-constrained iLQG: control-limited differential dynamic programming.

Generic trajectory optimisation for any differentiable discrete-time dynamics
``x_{k+1} = f(x_k, u_k)``, running cost ``l(x_k, u_k, k)``, terminal cost ``l_f(x_H)`` and
box bounds ``u_min <= u_k <= u_max`` (Tassa, Mansard & Todorov, "Control-Limited
Differential Dynamic Programming", ICRA 2014, below "Tassa 2014"; regularisation and line
search from Tassa, Erez & Todorov, "Synthesis and stabilization of complex behaviors
through online trajectory optimization", IROS 2012, below "Tassa 2012").  The steps follow
the authors' reference implementation (``iLQG.m`` / ``boxQP.m``):

* backward pass: quadratic model of Q (Tassa 2014, Sec. II), feedforward term from the
  box-constrained QP solved by projected Newton (``boxqp.boxqp``, Tassa 2014, Sec. III), feedback
  gain on the free subspace only, clamped directions get zero gain (Sec. III);
* Levenberg-Marquardt schedule for the regularisation ``mu`` (Tassa 2012, Sec. II);
* batched backtracking line search: all step sizes ``alpha`` are rolled out in one batched
  forward pass, the step with the largest cost reduction is accepted when the ratio of
  actual to expected reduction exceeds ``z_min`` (Tassa 2012, Sec. II);
* termination on relative cost change, gradient norm, or ``mu`` too large.

Dynamics and costs (``costs.py``) are batched torch float64 functions; their derivatives along the
trajectory come from ``torch.func`` in one vmapped call (no loop over time).  The backward
pass runs in numpy, which is faster than torch for these small matrices (see
``bench/ilqg_speed.py``).  The work is many small operations: ``torch.set_num_threads(1)``
is usually fastest, and much faster on a machine whose cores are busy.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ..errors import DfsbError
from .boxqp import _chol_solve, boxqp
from .costs import running_cost_derivatives, terminal_cost_derivatives, trajectory_costs

__all__ = [
    "ControlError",
    "ILQGResult",
    "dynamics_jacobians",
    "ilqg",
    "rollout",
]


class ControlError(DfsbError, ValueError):
    """Invalid input to the trajectory optimiser (shapes, bounds, non-finite start)."""


# --------------------------------------------------------------------------- derivatives
#
# All derivatives use that a batched function treats its B rows independently: the
# gradient of the row sum gives every row's gradient, and one cotangent (or tangent)
# direction broadcast to all rows gives one Jacobian row (column) of every sample.  So each
# is one call of the natively batched function, vmapped over the few directions only.


def _row_colouring(S: np.ndarray) -> np.ndarray:
    """Greedy colouring of the rows of a sparsity pattern: rows of one colour have
    disjoint column supports, so one reverse pass recovers all of them (Curtis-Powell-Reid
    compression applied to rows)."""
    colours = np.full(S.shape[0], -1)
    unions: list[np.ndarray] = []
    for i in np.argsort(-S.sum(1), kind="stable"):
        for c, used in enumerate(unions):
            if not (used & S[i]).any():
                colours[i] = c
                used |= S[i]
                break
        else:
            colours[i] = len(unions)
            unions.append(S[i].copy())
    return colours


def dynamics_jacobians(dynamics, X: torch.Tensor, U: torch.Tensor, mode: str = "rev",
                       sparsity: np.ndarray | None = None, chunk: int | None = None):
    """f_x (H, n, n) and f_u (H, n, m) at all (X[k], U[k]) in one vmapped torch.func call.

    mode "rev": one vector-Jacobian product per output direction (n of them), "fwd": one
    Jacobian-vector product per input direction (n + m).  ``sparsity`` (n, n + m) bool, a
    structural pattern of [f_x f_u], lets "rev" share one direction among outputs with
    disjoint supports (e.g. the shifted entries of a history state): exact, and fewer passes.
    ``chunk`` directions are vmapped at a time (None: all); 1 is faster for dynamics with
    large intermediates (a GP mean over thousands of points), None for cheap ones.
    """
    Hh, n = X.shape
    m = U.shape[1]
    if sparsity is not None:
        S = np.asarray(sparsity, dtype=bool)
        if S.shape != (n, n + m):
            raise ControlError(f"jac_sparsity has shape {S.shape}; expected ({n}, {n + m})")
        colours = _row_colouring(S)
        E = torch.zeros(int(colours.max()) + 1, n, dtype=X.dtype)
        E[torch.from_numpy(colours), torch.arange(n)] = 1.0
    else:
        E = torch.eye(n, dtype=X.dtype)
    if mode == "rev" or sparsity is not None:
        with torch.enable_grad():
            _, vjp = torch.func.vjp(dynamics, X, U)
            gx, gu = torch.func.vmap(vjp, chunk_size=chunk)(E[:, None, :].expand(-1, Hh, -1))
        R = torch.cat([gx, gu], dim=2)  # (directions, H, n + m)
        if sparsity is not None:
            R = R[torch.from_numpy(colours)] * torch.from_numpy(S)[:, None, :]
        J = R.permute(1, 0, 2)
    elif mode == "fwd":
        Ez = torch.eye(n + m, dtype=X.dtype)[:, None, :].expand(-1, Hh, -1)

        def push(ex, eu):
            return torch.func.jvp(dynamics, (X, U), (ex, eu))[1]

        with warnings.catch_warnings():  # torch 2.13's forward AD warns about torch.jit.script
            warnings.filterwarnings("ignore", message=".*torch.jit.script.*", category=DeprecationWarning)
            J = torch.func.vmap(push, chunk_size=chunk)(Ez[..., :n], Ez[..., n:]).permute(1, 2, 0)
    else:
        raise ControlError(f"jac_mode must be 'rev' or 'fwd', not {mode!r}")
    return J[:, :, :n], J[:, :, n:]


# --------------------------------------------------------------------------- rollout


def rollout(dynamics, x0, U_bar, X_bar=None, k_ff=None, K_fb=None, alphas=(1.0,),
            u_min=None, u_max=None, timing: dict | None = None):
    """Batched closed-loop forward pass (Tassa 2014, Sec. II; parallel line search of
    ``iLQG.m``) for all step sizes at once.

    ``u_k = clamp(U_bar[k] + alpha k_ff[k] + K_fb[k] (x_k - X_bar[k]))`` for every alpha;
    returns numpy X (A, H+1, n), U (A, H, m).  Without gains it rolls out ``clamp(U_bar)``.
    """
    U_bar = np.asarray(U_bar, dtype=np.float64)
    Hh, m = U_bar.shape
    x0 = np.asarray(x0, dtype=np.float64)
    n = x0.shape[0]
    a = np.asarray(alphas, dtype=np.float64).reshape(-1, 1)
    A = a.shape[0]
    lo = np.broadcast_to(-np.inf if u_min is None else u_min, (Hh, m))
    hi = np.broadcast_to(np.inf if u_max is None else u_max, (Hh, m))
    # open-loop part of every candidate, (H, A, m), in one operation
    if k_ff is None:
        Uff = np.broadcast_to(U_bar[:, None, :], (Hh, A, m))
    else:
        Uff = U_bar[:, None, :] + a[None] * k_ff[:, None, :]
    feedback = K_fb is not None and X_bar is not None
    X = np.empty((Hh + 1, A, n))
    Un = np.empty((Hh, A, m))
    x = np.repeat(x0[None], A, axis=0)
    X[0] = x
    t_dyn = 0.0
    with torch.no_grad():
        for k in range(Hh):
            u = Uff[k] + (x - X_bar[k]) @ K_fb[k].T if feedback else Uff[k]
            u = np.minimum(np.maximum(u, lo[k]), hi[k])
            Un[k] = u
            t0 = time.perf_counter()
            X[k + 1] = dynamics(torch.from_numpy(x), torch.from_numpy(u)).numpy()
            t_dyn += time.perf_counter() - t0
            x = X[k + 1]
    if timing is not None:
        timing["dynamics_s"] = timing.get("dynamics_s", 0.0) + t_dyn
    return X.transpose(1, 0, 2), Un.transpose(1, 0, 2)


# --------------------------------------------------------------------------- backward pass


def _backward_pass(fz, lz, lzz, vx, vxx, U, lo, hi, mu, reg):
    """Backward pass with box-constrained feedforward (Tassa 2014, Sec. III; ``back_pass``
    of ``iLQG.m``).

    fz (H, n, n+m) = [f_x f_u]; lz (H, n+m), lzz (H, n+m, n+m) the running-cost gradient
    and Hessian in z = (x, u).  Q (Tassa 2014, Sec. II) is formed blockwise in z.  Returns
    (k (H, m), K (H, m, n), dV (2,), number of free control components) or None when a
    regularised Q_uu is not positive definite (the caller increases mu).
    """
    Hh, n, nm = fz.shape
    m = nm - n
    k_ff = np.zeros((Hh, m))
    K_fb = np.zeros((Hh, m, n))
    dV1 = dV2 = 0.0
    n_free = 0
    Vx, Vxx = vx, vxx
    mu_eye = mu * np.eye(m)
    state_reg = reg == "state"
    lo_d, hi_d = lo - U, hi - U
    for i in range(Hh - 1, -1, -1):
        F = fz[i]
        Qz = lz[i] + Vx @ F
        Qzz = lzz[i] + F.T @ (Vxx @ F)
        Qx, Qu = Qz[:n], Qz[n:]
        Qxx, Qux, Quu = Qzz[:n, :n], Qzz[n:, :n], Qzz[n:, n:]
        if state_reg:  # Tassa 2012: V_xx + mu I inside Q_uu and Q_ux (regType 2)
            Fu = F[:, n:]
            QuuF = Quu + mu * (Fu.T @ Fu)
            QuxF = Qux + mu * (Fu.T @ F[:, :n])
        else:  # Q_uu + mu I (regType 1 of iLQG.m)
            QuuF = Quu + mu_eye
            QuxF = Qux
        if m == 1:
            # one control: the box QP's solution is the clamped Newton point (_boxqp_1d)
            h, q, quu = QuuF[0, 0], Qu[0], Quu[0, 0]
            if not h > 0.0:
                return None
            a, b = lo_d[i, 0], hi_d[i, 0]
            x = min(max(-q / h, a), b)
            g = q + h * x
            k_ff[i, 0] = x
            dV1 += x * q
            dV2 += 0.5 * x * x * quu
            qux = Qux[0]
            if (x == a and g > 0.0) or (x == b and g < 0.0):  # clamped: zero gain
                Vx = Qx + qux * x
                Vxx = Qxx
            else:
                kv = QuxF[0] * (-1.0 / h)
                K_fb[i, 0] = kv
                n_free += 1
                Vx = Qx + kv * (quu * x + q) + qux * x
                Vxx = Qxx + np.outer(kv, 2.0 * qux + quu * kv)
            Vxx = 0.5 * (Vxx + Vxx.T)
            continue
        QuuF = 0.5 * (QuuF + QuuF.T)
        # feedforward: box QP warm-started from the neighbouring step (as iLQG.m does)
        res = boxqp(QuuF, Qu, lo_d[i], hi_d[i], k_ff[min(i + 1, Hh - 1)])
        if res.status < 1:
            return None
        kk = res.x
        Kk = K_fb[i]
        if res.chol is not None and res.free.any():  # gain on the free subspace only
            Kk[res.free] = -_chol_solve(res.chol, QuxF[res.free])
            n_free += int(res.free.sum())
        k_ff[i] = kk
        Quu_k = Quu @ kk
        dV1 += kk @ Qu
        dV2 += 0.5 * (kk @ Quu_k)
        Vx = Qx + Kk.T @ (Quu_k + Qu) + Qux.T @ kk
        Vxx = Qxx + Kk.T @ (2.0 * Qux + Quu @ Kk)  # symmetrised below: K'Qux + Qux'K + K'QuuK
        Vxx = 0.5 * (Vxx + Vxx.T)
    return k_ff, K_fb, np.array([dV1, dV2]), n_free


# --------------------------------------------------------------------------- iLQG


@dataclass
class ILQGResult:
    """Result of ``ilqg``.

    X (H+1, n) states, U (H, m) controls within the bounds, cost of (X, U), iterations
    (backward passes done), converged (a tolerance was met; False when stopped by max_iter,
    mu > mu_max or the callback), history (one dict per iteration: cost, mu, alpha,
    expected, actual, ratio, accepted, g_norm, time = {dynamics_s, jacobians_s, backward_s,
    forward_s}), message (why it stopped), k and K (last feedforward / feedback gains).
    Times: dynamics_s is spent inside ``dynamics`` during the line search, forward_s the rest
    of the line search (control law, costs); jacobians_s covers dynamics and cost
    derivatives.  The first entry also has initial_rollout_s (rolling out U0).
    """

    X: np.ndarray
    U: np.ndarray
    cost: float
    iterations: int
    converged: bool
    history: list[dict] = field(default_factory=list)
    message: str = ""
    k: np.ndarray | None = None
    K: np.ndarray | None = None


def _np(a) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def _box(b, H, m, name):
    a = np.asarray(b, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(m, float(a))
    try:
        return np.ascontiguousarray(np.broadcast_to(a, (H, m)))
    except ValueError:
        raise ControlError(f"{name} has shape {a.shape}; expected ({m},) or ({H}, {m})") from None


def ilqg(
    dynamics: Callable,
    running_cost: Callable,
    terminal_cost: Callable,
    x0,
    U0,
    u_min,
    u_max,
    *,
    max_iter: int = 100,
    tol: float = 1e-6,
    mu_init: float = 1.0,
    alphas=10.0 ** -np.linspace(0, 3, 11),
    callback: Callable | None = None,
    verbose: bool = False,
    dynamics_jac: Callable | None = None,
    jac_mode: str = "rev",
    jac_sparsity: np.ndarray | None = None,
    jac_chunk: int | None = None,
    tol_grad: float = 1e-4,
    mu_min: float = 1e-6,
    mu_max: float = 1e10,
    mu_factor: float = 1.6,
    z_min: float = 0.0,
    reg: str = "control",
    line_search: str = "batched",
) -> ILQGResult:
    """Box-constrained iLQG (Tassa 2014, with the regularisation schedule of Tassa 2012).

    dynamics(x (B, n), u (B, m)) -> (B, n); running_cost(x, u, k) -> (B,) with k a (B,)
    int64 tensor of time indices; terminal_cost(x (B, n)) -> (B,): batched torch float64
    functions, differentiable by torch.func (derivatives in one vmapped call).  Optional
    ``dynamics_jac(X (H, n), U (H, m)) -> (fx (H, n, n), fu (H, n, m))`` replaces automatic
    differentiation; ``jac_mode`` ("rev" or "fwd"), ``jac_sparsity`` (a structural (n, n + m)
    bool pattern of [f_x f_u], cheaper for history-state dynamics) and ``jac_chunk`` are
    passed to ``dynamics_jacobians``.  A cost with a ``derivatives`` method
    (``QuadraticCost``, ``QuadraticTerminalCost``) supplies exact derivatives directly.

    x0: the initial state (n,), or (H+1, n) the rollout of U0 (pre-rolled, e.g. the shifted
    plan in MPC): the initial rollout is then skipped and the caller vouches for it.
    u_min, u_max: (m,) or (H, m), may be infinite.  U0 (H, m) is clamped into the box.
    tol: relative cost change of an accepted step that counts as converged; tol_grad: the
    gradient-norm test of iLQG.m (mean over k of max_j |k_j| / (|u_j| + 1)), applied when
    mu < 1e-5 or when every control component is clamped.
    mu: Levenberg-Marquardt regularisation, ``reg="control"`` adds mu I to Q_uu,
    ``reg="state"`` adds mu I to V_xx (Tassa 2012).  ``line_search``: "batched" rolls all
    ``alphas`` out at once and takes the largest reduction; "backtracking" tries them in order
    and takes the first with actual / expected reduction > z_min (Tassa's serial search, about
    one rollout when the full step is good).  callback(info) is called after
    each iteration with the history entry plus X, U; returning True stops.
    """
    if reg not in ("control", "state"):
        raise ControlError(f"reg must be 'control' or 'state', not {reg!r}")
    if line_search not in ("batched", "backtracking"):
        raise ControlError(f"line_search must be 'batched' or 'backtracking', not {line_search!r}")
    x0 = np.asarray(x0, dtype=np.float64)
    U0 = np.asarray(U0, dtype=np.float64)
    if U0.ndim == 1:
        U0 = U0[:, None]
    if U0.ndim != 2 or U0.shape[0] < 1:
        raise ControlError(f"U0 has shape {U0.shape}; expected (H, m)")
    Hh, m = U0.shape
    X_pre = None
    if x0.ndim == 2:  # a pre-rolled trajectory of U0 (as iLQG.m accepts)
        if x0.shape[0] != Hh + 1:
            raise ControlError(f"a pre-rolled x0 needs H + 1 = {Hh + 1} states, not {x0.shape[0]}")
        X_pre, x0 = x0, x0[0]
    x0 = x0.reshape(-1)
    lo, hi = _box(u_min, Hh, m, "u_min"), _box(u_max, Hh, m, "u_max")
    if np.any(lo > hi) or np.isnan(lo).any() or np.isnan(hi).any():
        raise ControlError("u_min must be <= u_max everywhere")
    alphas = np.asarray(alphas, dtype=np.float64).reshape(-1)

    U = np.clip(U0, lo, hi)
    t_init = time.perf_counter()
    if X_pre is None:
        Xa, Ua = rollout(dynamics, x0, U, u_min=lo, u_max=hi)
    else:
        if not np.array_equal(U, U0):
            raise ControlError("a pre-rolled x0 needs U0 within the bounds")
        Xa, Ua = X_pre[None], U[None]
    X, U = Xa[0], Ua[0]
    cost = float(trajectory_costs(running_cost, terminal_cost, Xa, Ua)[0])
    if not (np.isfinite(cost) and np.isfinite(X).all()):
        raise ControlError("the initial rollout of U0 is not finite")
    t_init = time.perf_counter() - t_init

    mu, dmu = float(mu_init), 1.0
    k_ff = K_fb = None
    history: list[dict] = []
    converged, message = False, "maximum iterations reached"
    derivs = None
    it = 0

    def increase_mu():
        nonlocal mu, dmu
        dmu = max(dmu * mu_factor, mu_factor)
        mu = max(mu * dmu, mu_min)

    for it in range(1, max_iter + 1):
        timing = {"dynamics_s": 0.0, "jacobians_s": 0.0, "backward_s": 0.0, "forward_s": 0.0}
        if it == 1:
            timing["initial_rollout_s"] = t_init
        # ---- derivatives along the trajectory (only when it changed)
        if derivs is None:
            t0 = time.perf_counter()
            Xt, Ut = torch.from_numpy(X[:-1].copy()), torch.from_numpy(U.copy())
            if dynamics_jac is not None:
                fx, fu = dynamics_jac(Xt, Ut)
            else:
                fx, fu = dynamics_jacobians(dynamics, Xt, Ut, jac_mode, jac_sparsity, jac_chunk)
            fz = np.concatenate([_np(fx), _np(fu)], 2)
            lx, lu, lxx, luu, lux = running_cost_derivatives(running_cost, Xt, Ut)
            lz = np.concatenate([lx, lu], 1)
            lxu = np.swapaxes(lux, 1, 2)
            lzz = np.concatenate([np.concatenate([lxx, lxu], 2), np.concatenate([lux, luu], 2)], 1)
            vx, vxx = terminal_cost_derivatives(terminal_cost, torch.from_numpy(X[-1].copy()))
            derivs = (fz, lz, lzz, vx, vxx)
            timing["jacobians_s"] = time.perf_counter() - t0
        # ---- backward pass, increasing mu until Q_uu is positive definite
        t0 = time.perf_counter()
        bp = None
        while True:
            bp = _backward_pass(*derivs, U, lo, hi, mu, reg)
            if bp is not None:
                break
            increase_mu()
            if mu > mu_max:
                break
        timing["backward_s"] = time.perf_counter() - t0
        entry = {"iteration": it, "cost": cost, "mu": mu, "alpha": None, "expected": 0.0,
                 "actual": 0.0, "ratio": None, "accepted": False, "g_norm": None, "time": timing}
        if bp is None:
            history.append(entry)
            message = "mu exceeded mu_max in the backward pass"
            break
        k_ff, K_fb, dV, n_free = bp
        g_norm = float(np.mean(np.max(np.abs(k_ff) / (np.abs(U) + 1.0), axis=1)))
        entry["g_norm"] = g_norm
        # Tassa's test needs mu small, else k is small only through mu; with every control
        # component clamped (n_free == 0) the step does not depend on mu at all.
        if g_norm < tol_grad and (mu < 1e-5 or n_free == 0):
            dmu = min(dmu / mu_factor, 1.0 / mu_factor)
            mu = mu * dmu * (mu > mu_min)
            history.append(entry)
            converged, message = True, "gradient norm below tol_grad"
            if verbose:
                print(f"iLQG {it:3d} cost {cost:.9g}  g_norm {g_norm:.3g}  converged")
            break
        # ---- line search: all alphas in one batched rollout, or one at a time (backtracking)
        t0 = time.perf_counter()
        best = None
        for cand in ([alphas] if line_search == "batched" else [alphas[i:i + 1] for i in range(len(alphas))]):
            Xa, Ua = rollout(dynamics, x0, U, X, k_ff, K_fb, cand, lo, hi, timing)
            ca = trajectory_costs(running_cost, terminal_cost, Xa, Ua)
            accepted, j, dcost, alpha, expected, z = line_search_pick(cost, ca, Xa, cand, dV, z_min)
            if best is None or dcost > best[0]:
                best = (dcost, alpha, expected, z, accepted, Xa[j], Ua[j], float(ca[j]))
            if accepted:
                break
        dcost, alpha, expected, z, accepted, Xw, Uw, cost_w = best
        timing["forward_s"] = time.perf_counter() - t0 - timing["dynamics_s"]
        entry.update(alpha=alpha, expected=float(expected), actual=dcost, ratio=float(z),
                     accepted=accepted, mu=mu)
        if accepted:
            X, U, old_cost, cost = Xw, Uw, cost, cost_w
            entry["cost"] = cost
            derivs = None
            dmu = min(dmu / mu_factor, 1.0 / mu_factor)
            mu = mu * dmu * (mu > mu_min)
        else:
            increase_mu()
        history.append(entry)
        if verbose:
            print(f"iLQG {it:3d} cost {cost:.9g}  reduction {dcost:.3g}  expected {expected:.3g}"
                  f"  alpha {alpha:.3g}  mu {entry['mu']:.3g}  {'accepted' if accepted else 'rejected'}")
        if callback is not None and callback(dict(entry, X=X, U=U)):
            message = "stopped by callback"
            break
        if accepted and dcost < tol * abs(old_cost):
            converged, message = True, "relative cost change below tol"
            break
        if not accepted and mu > mu_max:
            message = "mu exceeded mu_max in the line search"
            break
    return ILQGResult(X=X, U=U, cost=cost, iterations=it, converged=converged,
                      history=history, message=message, k=k_ff, K=K_fb)


def line_search_pick(cost, costs, Xc, alphas, dV, z_min):
    """(accepted, index, reduction, alpha, expected, ratio) of the largest cost reduction among
    the candidates (``ilqg``'s acceptance test: actual / expected reduction > z_min)."""
    dcosts = cost - costs
    dcosts[~np.isfinite(dcosts) | ~np.isfinite(Xc).all(axis=(1, 2))] = -np.inf
    w = int(np.argmax(dcosts))
    dcost, alpha = float(dcosts[w]), float(alphas[w])
    expected = -alpha * (dV[0] + alpha * dV[1])
    z = dcost / expected if expected > 0 else float(np.sign(dcost))
    return bool(np.isfinite(dcost) and z > z_min), w, dcost, alpha, expected, z
