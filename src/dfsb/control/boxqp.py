"""Box-constrained quadratic programme by projected Newton (Tassa, Mansard & Todorov,
"Control-Limited Differential Dynamic Programming", ICRA 2014, Sec. III; the steps and defaults of
the authors' ``boxQP.m``): the feedforward step of ``dfsb.control.ilqg``'s backward pass."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["BoxQPResult", "boxqp"]


@dataclass
class BoxQPResult:
    """Solution of ``min 0.5 x'Hx + g'x  s.t.  lower <= x <= upper`` by ``boxqp``.

    status: -1 Hessian not positive definite, 0 no descent direction, 1 maximum iterations,
    2 maximum line-search steps, 4 improvement below tolerance, 5 gradient norm below
    tolerance, 6 all dimensions clamped (codes of Tassa's ``boxQP.m``).  ``chol`` is the
    lower Cholesky factor of ``H[free][:, free]`` (None when nothing is free or on failure).
    """

    x: np.ndarray
    status: int
    free: np.ndarray
    chol: np.ndarray | None
    iterations: int


def _chol_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    return scipy.linalg.cho_solve((L, True), b, check_finite=False)


def boxqp(
    H: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iter: int = 100,
    min_grad: float = 1e-8,
    min_rel_improve: float = 1e-8,
    step_dec: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    """Projected-Newton box QP (Tassa 2014, Sec. III; the steps and defaults of ``boxQP.m``).

    Each iteration splits the dimensions into clamped (at a bound with the gradient pushing
    outwards) and free ones, takes a Newton step on the free subspace with the clamped ones
    held, and backtracks along the projected (clamped) path with an Armijo test.  ``x0``
    warm-starts the solver (it is clamped into the box first).
    """
    H = np.asarray(H, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    m = g.shape[0]
    if m == 1:
        return _boxqp_1d(H, g, lower, upper)
    if x0 is None:  # mean of the finite bounds, as boxQP.m
        flo, fhi = np.isfinite(lower), np.isfinite(upper)
        x = np.where(flo & fhi, 0.5 * (lower + upper), np.where(flo, lower, np.where(fhi, upper, 0.0)))
    else:
        x = np.asarray(x0, dtype=np.float64).copy()
    x[~np.isfinite(x)] = 0.0
    x = np.clip(x, lower, upper)

    value = x @ g + 0.5 * x @ H @ x
    oldvalue = value
    status = 0
    chol = None
    free = np.ones(m, dtype=bool)
    clamped = np.zeros(m, dtype=bool)
    old_clamped = clamped
    it = 0
    for it in range(1, max_iter + 1):
        if status != 0:
            break
        if it > 1 and (oldvalue - value) < min_rel_improve * abs(oldvalue):
            status = 4
            break
        oldvalue = value
        grad = g + H @ x
        old_clamped = clamped
        clamped = ((x == lower) & (grad > 0)) | ((x == upper) & (grad < 0))
        free = ~clamped
        if clamped.all():
            status = 6
            break
        if it == 1 or np.any(old_clamped != clamped):
            try:
                chol = np.linalg.cholesky(H[np.ix_(free, free)])
            except np.linalg.LinAlgError:
                chol = None
                status = -1
                break
        if np.linalg.norm(grad[free]) < min_grad:
            status = 5
            break
        grad_clamped = g + H @ (x * clamped)
        search = np.zeros(m)
        search[free] = -_chol_solve(chol, grad_clamped[free]) - x[free]
        sdotg = search @ grad
        if sdotg >= 0:  # no descent direction (should not happen)
            break
        step = 1.0
        xc = np.clip(x + step * search, lower, upper)
        vc = xc @ g + 0.5 * xc @ H @ xc
        while (vc - oldvalue) / (step * sdotg) < armijo:
            step *= step_dec
            xc = np.clip(x + step * search, lower, upper)
            vc = xc @ g + 0.5 * xc @ H @ xc
            if step < min_step:
                status = 2
                break
        x = xc
        value = vc
    else:
        status = 1
    if status == -1 or not free.any():
        chol = None
    return BoxQPResult(x=x, status=status, free=free, chol=chol, iterations=it)


def _boxqp_1d(H, g, lower, upper) -> BoxQPResult:
    """One dimension: the projected-Newton fixed point is the clamped Newton point, exactly."""
    h = float(H.reshape(-1)[0])
    if not h > 0.0:
        return BoxQPResult(np.zeros(1), -1, np.ones(1, dtype=bool), None, 1)
    x = min(max(-float(g[0]) / h, float(lower[0])), float(upper[0]))
    grad = float(g[0]) + h * x
    clamped = (x == lower[0] and grad > 0) or (x == upper[0] and grad < 0)
    if clamped:
        return BoxQPResult(np.array([x]), 6, np.zeros(1, dtype=bool), None, 1)
    return BoxQPResult(np.array([x]), 5, np.ones(1, dtype=bool), np.array([[math.sqrt(h)]]), 1)
