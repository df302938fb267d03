"""Exact Gaussian process regression in float64, trained by maximising the marginal likelihood.

y = f(x) + eps, f ~ GP(0, k), eps ~ N(0, s^2) (eq. 1). Targets are standardised internally.
Training: L-BFGS-B (scipy) on the negative log marginal likelihood per point (ML-II, the default),
optionally plus a log-normal hyperprior on the kernel scales around their data-based start
(MAP-II, `hyperprior`) or a one-sided floor below it on the physics scales (`scale_floor`); a
few seeded restarts; Cholesky jitter that escalates when a factorisation fails; the best finite
hyperparameters are always the ones kept (DESIGN.md: L-BFGS on the exact MLL beat Adam).

Gradients (`nll_and_grad`) by the trace formula, not by autograd through the Cholesky:
    dNLL/dtheta = tr(W dK/dtheta) / 2n,   W = K^-1 - alpha alpha^T,   alpha = K^-1 y
(R&W eq. 5.9): one Cholesky and one `cholesky_inverse`, in place in one n x n buffer, and the
kernels' closed-form block gradients (kernels.GramTerm) over one triangle. `nll()` is the
plain autograd reference, kept for tests and for users who want a differentiable graph.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy.optimize import minimize
from torch import nn

from .errors import ModelError
from .kernels import GramTerm, Kernel, Semiparametric, Sum

LOG_BOUND = 18.0          # |raw hyperparameter| bound for L-BFGS-B (exp(18) ~ 6.6e7)
MIN_LOG_NOISE = math.log(1e-6)   # noise variance floor, in standardised units
JITTERS = (0.0, 1e-8, 1e-6, 1e-4, 1e-2)
PREDICT_CHUNK = 4096     # test points per kernel block in predict (bounds memory to ~n x 4096)
BLOCK_ELEMENTS = 1 << 16  # kernel entries per row block of the training sweep (512 kB: in cache)
# torch threads of the blocked kernel sweeps (None: torch's setting). Their many small, memory-bound
# ops gain little from more threads, and on a loaded machine each pays an OpenMP barrier that costs
# more than it gains (bench/gp_speed.md); the Cholesky and its inverse keep the caller's threads.
SWEEP_THREADS: int | None = 1
SP_POSTERIORS = ("auto", "residual", "joint")   # ExactGP.sp_posterior
JOINT_NOISE_RATIO = 2.0   # "auto": the joint SP posterior where it lowers PI's noise variance this much
HYPERPRIOR_WIDTH: float | None = None   # std of the log-normal hyperprior (hyperprior); None: ML-II,
# the default: MAP-II at 2.0 fixed the arm test bed's coverage but cost EMPS (real data) SP 16-31 %
# and the study's SP claims (docs/decisions.md, "The hyperprior's default (session 4, lead)")
PRIOR_SCALES = ("log_sigma", "log_lengthscale", "log_outputscale", "log_c")   # what it covers
HYPERPRIOR_FLOOR: float | None = None   # ExactGP.hyperprior_floor (scale_floor): None, the default: no floor;
# 2.0 fixed the arm's coverage like the width-2 prior but cost EMPS SP as much (docs/decisions.md,
# "Coverage by default (session 5, calib2)")
FLOOR_WIDTH = 1.0                  # std (log units) of scale_floor's one-sided log-normal wall
FLOOR_SCALES = ("log_sigma", "log_c")   # the physics scales scale_floor and raised_scales cover


@contextmanager
def _sweep_threads():
    threads = torch.get_num_threads()
    if SWEEP_THREADS is None or SWEEP_THREADS >= threads:
        yield
        return
    torch.set_num_threads(SWEEP_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def row_blocks(n: int, elements: int | None = None) -> list[tuple[int, int]]:
    """Row blocks [i0, i1) of the upper-triangle sweep, about `elements` entries of K each."""
    elements = BLOCK_ELEMENTS if elements is None else elements
    out, i0 = [], 0
    while i0 < n:
        b = max(16, elements // (n - i0))      # block I = [i0, i1) covers columns [i0, n)
        out.append((i0, min(n, i0 + b)))
        i0 += b
    return out


def _upper_gram(term: GramTerm, buf: torch.Tensor, blocks) -> torch.Tensor:
    """K's upper triangle (diagonal blocks in full) into the row-major `buf`, and buf.mT.

    buf.mT is a column-major view whose lower triangle is that upper triangle (K = K^T): it is
    what LAPACK factors in place (torch's Cholesky reads only the lower triangle; the test file
    tests/test_gp_speed.py checks it), and each row block K[I, i0:] is contiguous in memory.
    """
    n = buf.shape[0]
    with _sweep_threads():
        for i0, i1 in blocks:
            buf[i0:i1, i0:] = term.block((i0, i1), (i0, n))
    return buf.mT


def _factor_in_place(term: GramTerm, buffer: torch.Tensor, s2: float, blocks):
    """Cholesky factor of K + s2 I in `buffer` (column-major view), with `robust_cholesky`'s
    jitter rule: the factored matrix is K + s2 I + jitter * mean(diag(K + s2 I)) I.
    A failed attempt overwrote the buffer, so K is rebuilt before the next jitter."""
    info = torch.empty((), dtype=torch.int32)
    scale = None
    for jitter in JITTERS:
        L = _upper_gram(term, buffer, blocks)
        if scale is None:
            scale = max(float(L.diagonal().mean()) + s2, 1e-300)
        L.diagonal().add_(s2 + jitter * scale)
        torch.linalg.cholesky_ex(L, out=(L, info))
        if int(info) == 0:
            return L, jitter
    raise np.linalg.LinAlgError("kernel matrix is not positive definite even with jitter")


def robust_cholesky(K: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Cholesky factor of K, adding jitter * mean(diag K) if needed; raises if all fail."""
    scale = K.diagonal().mean().clamp(min=1e-300)
    eye = torch.eye(K.shape[0], dtype=K.dtype)
    for jitter in JITTERS:
        L, info = torch.linalg.cholesky_ex(K + (jitter * scale) * eye if jitter else K)
        if int(info) == 0:
            return L, jitter
    raise np.linalg.LinAlgError("kernel matrix is not positive definite even with jitter")


@dataclass
class TrainReport:
    nll: float
    evaluations: int
    seconds: float
    restarts: list[float] = field(default_factory=list)
    message: str = ""



def lbfgs_restarts(module, nll_and_grad: Callable[[], torch.Tensor], start: np.ndarray, bounds, *,
                   max_iter: int, restarts: int, seed: int, progress=None, evaluations: int = 0,
                   what: str = "marginal likelihood",
                   ftol: float | None = None) -> tuple[float, int, list[float], str]:
    """L-BFGS-B on `module`'s flat hyperparameter vector (`_vector`/`_assign`) from `start` and
    `restarts` starts perturbed by N(0, 1), inside `bounds`. `nll_and_grad()` returns the loss
    with the gradients left in the parameters' .grad; an evaluation that fails or is not finite
    scores 1e10. The best finite evaluation is kept (else `start`, with a warning) and assigned.
    `ftol`: L-BFGS-B's stop on the relative reduction of the loss per iteration (None: scipy's
    default, 2.2e-9). Returns (best loss, evaluations counted from `evaluations`, final loss per
    start, message)."""
    rng = np.random.default_rng(seed)
    best = {"f": math.inf, "v": start.copy()}
    count = [evaluations]

    def objective(v):
        module._assign(v)
        count[0] += 1
        module.zero_grad(set_to_none=True)
        try:
            f = float(nll_and_grad())
        except (np.linalg.LinAlgError, RuntimeError):
            return 1e10, np.zeros_like(v)
        g = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                       for p in module.parameters()]).cpu().numpy()
        if not (math.isfinite(f) and np.all(np.isfinite(g))):
            return 1e10, np.zeros_like(v)
        if f < best["f"]:
            best["f"], best["v"] = f, v.copy()
        if progress is not None:
            progress(count[0], f)
        return f, g.astype(np.float64)

    finals, message = [], ""
    for r in range(restarts + 1):
        v0 = start if r == 0 else start + rng.normal(0.0, 1.0, start.shape)
        v0 = np.clip(v0, [b[0] if b[0] is not None else -np.inf for b in bounds],
                     [b[1] if b[1] is not None else np.inf for b in bounds])
        res = minimize(objective, v0, jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": max_iter, "maxfun": int(max_iter * 1.5),
                                **({} if ftol is None else {"ftol": ftol})})
        finals.append(float(res.fun))
        message = str(res.message)
    if not math.isfinite(best["f"]):
        warnings.warn(f"no finite {what} was found; keeping the initial hyperparameters")
        best["v"] = start
    module._assign(best["v"])
    return best["f"], count[0], finals, message


def hyperprior(module: nn.Module, centre: np.ndarray, width: float | None, n: int) -> float:
    """The negative log hyperprior per point, with its gradient added to each parameter's .grad:

        sum_j (theta_j - c_j)^2 / (2 width^2 n)   over the kernels' log scales (PRIOR_SCALES),

    i.e. log-normal priors (std ``width`` in log units) centred on the data-based start ``c``
    (kernels' ``init_from_data``: lengthscales at the input spread, polynomial scales at
    E[k(x, x)] ~ 1, output scales at the targets'), so the fit is MAP-II, not ML-II. Per point, like
    the NLL: the data outweigh it as n grows. Why (docs/decisions.md, "Honest uncertainty"): ML-II
    on ~100 ARD scales prunes terms the training region does not need (log Sigma to e^-21) and the
    posterior is then certain that they are zero off that region. The noise and the feature
    maps' filter parameters (no data-based start) are left free. ``width`` None: no prior (0).
    Parameters are matched to ``centre`` in ``module.parameters()`` order (``_vector``)."""
    if width is None:
        return 0.0
    return _log_normal_penalty(module, centre, lambda name, p: name.rsplit(".", 1)[-1] in PRIOR_SCALES,
                               width, n)


def _log_normal_penalty(module: nn.Module, centre: np.ndarray, covers, width: float, n: int,
                        margin: float | None = None) -> float:
    """sum_j d_j^2 / (2 width^2 n) over the parameters ``covers(name, p)`` selects, d = theta - c
    (``hyperprior``) or, with ``margin``, min(0, theta - (c - margin)) (``scale_floor``); the
    gradient d / (width^2 n) is added to each parameter's .grad. ``centre`` is matched to the
    parameters in ``module.parameters()`` order (``_vector``)."""
    value, i = 0.0, 0
    for name, p in module.named_parameters():
        k = p.numel()
        if covers(name, p) and p.requires_grad:
            c = torch.from_numpy(centre[i:i + k]).to(p.dtype)
            if margin is not None:
                c = c - margin
            d = p.detach().reshape(-1) - c
            if margin is not None:
                d = d.clamp(max=0.0)
            value += float(d @ d) / (2.0 * width * width * n)
            g = (d / (width * width * n)).reshape(p.shape)
            p.grad = g if p.grad is None else p.grad + g
        i += k
    return value


def physics_terms(kernel: Kernel) -> list[Kernel]:
    """The basis-function terms of the physics part of ``kernel``: a Semiparametric kernel's
    physics Sum, or those of a kernel with no RBF in it (PI, pi-der); [] for a nonparametric one."""
    if isinstance(kernel, Semiparametric):
        kernel = kernel.physics
    elif any(hasattr(m, "log_lengthscale") for m in kernel.modules()):
        return []
    return list(kernel.parts) if type(kernel) is Sum else [kernel]


def scale_floor(module: nn.Module, centre: np.ndarray, margin: float | None, n: int,
                width: float = FLOOR_WIDTH) -> float:
    """A one-sided log-normal hyperprior (a soft floor) on the physics terms' log scales, per
    point, its gradient added to each parameter's .grad:

        sum_j min(0, theta_j - (c_j - margin))^2 / (2 width^2 n)

    over the polynomial and constant scales (log Sigma, log c) of ``physics_terms(module.kernel)``,
    c the data-based start (``init_from_data``: E[k(x, x)] ~ 1 per factor). Free above c - margin
    (ML-II there): a term or lag the physics file names may shrink e^margin-fold below the start,
    not to e^-21 (what ML-II did on the arm, docs/decisions.md "Honest uncertainty"). Parameters
    are matched to ``centre`` in ``module.parameters()`` order. ``margin`` None: no floor (0)."""
    if margin is None:
        return 0.0
    covered = _floor_covered(module.kernel)
    return _log_normal_penalty(module, centre, lambda name, p: id(p) in covered, width, n, margin)


def _floor_covered(kernel: Kernel) -> set[int]:
    """ids of the physics terms' log scales (``FLOOR_SCALES``) that the floors cover."""
    return {id(p) for t in physics_terms(kernel) for name, p in t.named_parameters()
            if name.rsplit(".", 1)[-1] in FLOOR_SCALES}


@torch.no_grad()
def _data_starts(gp: "ExactGP") -> dict[str, torch.Tensor]:
    """{"kernel.<name>": the data-based start c at the training windows} of every kernel
    parameter (``init_from_data`` on a copy of the kernel)."""
    start = copy.deepcopy(gp.kernel)
    start.init_from_data(gp.X)
    return {f"kernel.{n}": p.detach().clone() for n, p in start.named_parameters()}


@torch.no_grad()
def raised_scales(gp: "ExactGP", margin: float,
                  starts: dict[str, torch.Tensor] | None = None) -> dict[str, list[float]]:
    """The variance-only floor's scales: {parameter name: max(theta, c - margin)} of every physics
    log scale (``scale_floor``'s set) of which some element lies below c - margin, c the
    data-based start at the training windows (``_data_starts``, or ``starts`` where given): the
    terms ML-II pruned, each raised to the floor's edge ("A variance-only floor (session 14,
    floor)" in docs/decisions.md)."""
    starts = _data_starts(gp) if starts is None else starts
    covered = _floor_covered(gp.kernel)
    out = {}
    for name, p in gp.kernel.named_parameters():
        if id(p) in covered:
            edge = starts[f"kernel.{name}"].reshape(p.shape) - margin
            if bool((p.detach() < edge).any()):
                out[f"kernel.{name}"] = torch.maximum(p.detach(), edge).reshape(-1).tolist()
    return out


PROFILE = "profile"          # ExactGP.variance_floor: the profile-likelihood floor (profile_scales)
PROFILE_DELTA = 1.92        # nats: half the chi-square(1) 0.95 quantile (3.841 / 2), fixed by the statistics
PROFILE_PRUNED = 2.0        # a physics scale counts as pruned below start - this (raised_scales' test)
PROFILE_MAX_FEATURES = 8000  # more physics features than this (a p x p matrix): no profile floor


def _physics_objective(gp: "ExactGP"):
    """(features phi0, whitened sums) of the objective the fit minimised over the physics
    scales, as a Bayesian linear regression y = phi0(X) w + e, w ~ N(0, diag(g)), e ~ N(0, S):
    S = s^2 I with the physics stage's noise (PI; a two-stage SP's physics stage; the sparse
    engine's PI stage) or S = K_NP(X, X) + s^2 I (a joint SP, the RBF part held). Returns
    (PrimalFeatures of a copy of the kernel, the copy, M = phi0^T S^-1 phi0, c = phi0^T S^-1 y)."""
    features, kernel, A, b = _whitened_regression(gp)
    return features, kernel, A.T @ A, A.T @ b


def _whitened_regression(gp: "ExactGP"):
    """``_physics_objective``'s regression whitened, b = A w + e, e ~ N(0, I): A = S^-1/2 phi0(X),
    b = S^-1/2 y (S^-1/2 = 1 / s or the Cholesky factor's inverse of K_NP + s^2 I, lower
    triangular: row i of A and b reads windows <= i only). Returns (features, kernel copy, A, b)."""
    from .sparse import PrimalFeatures, SparseGP
    kernel = copy.deepcopy(gp.kernel)
    features = PrimalFeatures(physics_terms(kernel))
    if features.p > PROFILE_MAX_FEATURES:
        raise ModelError(f"{features.p} physics features (more than {PROFILE_MAX_FEATURES})")
    Phi, y = features.features(gp.X), gp.y
    if isinstance(gp, SparseGP):
        pi = getattr(gp, "pi_log_noise", math.nan)
        s2 = math.exp(pi) if math.isfinite(pi) else gp.noise_var
    elif gp.two_stage:
        s2 = float(gp.physics_log_noise.exp())
    elif isinstance(gp.kernel, Semiparametric):    # joint SP: S = K_NP + s^2 I
        S = gp.kernel.nonparametric(gp.X, gp.X) + gp.noise_var * torch.eye(gp.X.shape[0], dtype=torch.float64)
        L, _ = robust_cholesky(S)
        A = torch.linalg.solve_triangular(L, Phi, upper=False)
        b = torch.linalg.solve_triangular(L, y[:, None], upper=False)[:, 0]
        return features, kernel, A, b
    else:
        s2 = gp.noise_var
    return features, kernel, Phi / math.sqrt(s2), y / math.sqrt(s2)


def _prior_penalty(gp: "ExactGP", values: torch.Tensor, centre: torch.Tensor) -> float:
    """The fit's hyperprior and scale floor on one physics log-scale vector, in nats (x n of
    ``hyperprior`` + ``scale_floor`` per point; 0 where both are off, the default)."""
    from .sparse import SparseGP
    out = 0.0
    if isinstance(gp, SparseGP):     # the sparse bound adds no prior
        return out
    if gp.hyperprior_width is not None:
        out += float(((values - centre) ** 2).sum()) / (2 * gp.hyperprior_width ** 2)
    if gp.hyperprior_floor is not None:
        d = (values - (centre - gp.hyperprior_floor)).clamp(max=0.0)
        out += float((d * d).sum()) / (2 * FLOOR_WIDTH ** 2)
    return out


@torch.no_grad()
def profile_scales(gp: "ExactGP", delta: float = PROFILE_DELTA,
                   pruned: float = PROFILE_PRUNED) -> tuple[dict[str, list[float]], dict]:
    """The profile-likelihood floor: for each pruned physics log-scale vector theta_j (an
    element below its data-based start c_j - ``pruned``, ``raised_scales``' test), every other
    hyperparameter at its ML-II value, the path t_j(s) = max(theta_j, c_j - s) (s from "no
    raise" down to 0: every element at its start) and the smallest s_j >= 0 at which the fit's
    objective (``_physics_objective``, plus its hyperprior where on) rises by at most ``delta``
    nats (1.92: the one-parameter 95 % likelihood-ratio bound):

        rise(D) = 1/2 log det(I + D^1/2 W D^1/2) - 1/2 |(I + D^1/2 W D^1/2)^-1/2 D^1/2 u|^2,

    D = diag(g(t) - g(theta)) on the term's features, W = phi0^T K^-1 phi0 and u = phi0^T K^-1 y
    at the ML-II fit (matrix determinant lemma and Woodbury, O(p^3) once, each evaluation
    O(|term|^3)); Brent's method on [0, s_max]. Each bound is found with the others at ML-II;
    all are then raised together for the variance. Returns ({parameter name: raised values},
    {"delta", "margins" (s_j per raised name), "rise" (the joint raise's NLL rise on the
    training data, nats), "seconds"}). A physics part with no weight-space form (a trainable
    input map inside a term, or more than ``PROFILE_MAX_FEATURES`` features) raises nothing
    (today's variance) and says why in "skipped"."""
    from scipy.optimize import brentq
    t0 = time.perf_counter()
    starts = {n: v.reshape(-1) for n, v in _data_starts(gp).items()}
    candidates = raised_scales(gp, pruned, starts)
    info = {"delta": float(delta), "margins": {}, "rise": 0.0}
    if not candidates:
        info["seconds"] = time.perf_counter() - t0
        return {}, info
    try:
        features, kernel, M, c = _physics_objective(gp)
    except ModelError as exc:     # no weight-space form (a trainable map inside a physics term)
        info.update(skipped=str(exc), seconds=time.perf_counter() - t0)
        return {}, info
    params = {f"kernel.{n}": p for n, p in kernel.named_parameters()}
    fitted = {n: params[n].detach().clone().reshape(-1) for n in candidates}
    g0 = features.log_g().exp()
    h = g0.sqrt()
    L0, _ = robust_cholesky(torch.eye(len(g0), dtype=torch.float64) + h[:, None] * M * h[None, :])
    Z = torch.linalg.solve_triangular(L0, h[:, None] * M, upper=False)
    W = M - Z.T @ Z                                        # phi0^T K^-1 phi0 at the ML-II fit
    u = c - Z.T @ torch.linalg.solve_triangular(L0, (h * c)[:, None], upper=False)[:, 0]

    def g_at(values: dict) -> torch.Tensor:
        for n, v in values.items():
            params[n].copy_(v.reshape(params[n].shape))
        g = features.log_g().exp()
        for n in values:
            params[n].copy_(fitted[n].reshape(params[n].shape))
        return g

    def rise(values: dict) -> float:
        d = (g_at(values) - g0).clamp(min=0.0)
        S = torch.nonzero(d > 0).reshape(-1)
        penalty = sum(_prior_penalty(gp, v, starts[n]) - _prior_penalty(gp, fitted[n], starts[n])
                      for n, v in values.items())
        if len(S) == 0:
            return penalty
        r = d[S].sqrt()
        C, _ = robust_cholesky(torch.eye(len(S), dtype=torch.float64) + r[:, None] * W[S][:, S] * r[None, :])
        v = torch.linalg.solve_triangular(C, (r * u[S])[:, None], upper=False)[:, 0]
        return float(C.diagonal().log().sum() - 0.5 * (v @ v)) + penalty

    raised = {}
    for n in candidates:
        theta, centre = fitted[n], starts[n]
        top = float((centre - theta).max())                # s >= top: nothing raised

        def excess(s, theta=theta, centre=centre, n=n):
            return rise({n: torch.maximum(theta, centre - s)}) - delta
        s = 0.0 if excess(0.0) <= 0 else brentq(excess, 0.0, top, xtol=1e-10, rtol=1e-12)
        if s < top:
            raised[n] = torch.maximum(theta, centre - s).tolist()
            info["margins"][n] = float(s)
    info["rise"] = rise({n: torch.as_tensor(v, dtype=torch.float64) for n, v in raised.items()})
    info["seconds"] = time.perf_counter() - t0
    return raised, info


SANDWICH = "sandwich"   # ExactGP.variance_floor: the profile floor plus the sandwich's excess (sandwich_excess)


def bartlett_bandwidth(U: np.ndarray) -> float:
    """Andrews' (1991, Econometrica 59, eq. 6.4) plug-in bandwidth of the Bartlett kernel from an
    AR(1) fitted to each column u_a of the scores U (n, p), equal weights:

        L = 1.1447 (alpha n)^1/3,  alpha = sum_a 4 rho_a^2 s_a^4 / ((1 - rho_a)^6 (1 + rho_a)^2)
                                          / sum_a s_a^4 / (1 - rho_a)^4,

    rho_a the least-squares lag-1 coefficient, s_a^2 the innovations' variance; at most n - 1.
    Columns that are zero everywhere are left out; none left: 0 (no lags, White's HC0)."""
    n = U.shape[0]
    a, b = U[1:], U[:-1]
    den = (b * b).sum(0)
    keep = den > 0
    if n < 3 or not keep.any():
        return 0.0
    rho = np.clip((a * b).sum(0)[keep] / den[keep], -1 + 1e-9, 1 - 1e-9)
    s2 = ((a[:, keep] - rho * b[:, keep]) ** 2).mean(0)
    num = (4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)).sum()
    alpha = num / (s2 ** 2 / (1 - rho) ** 4).sum()
    return float(min(1.1447 * (alpha * n) ** (1 / 3), n - 1))


def hac_meat(U: np.ndarray, bandwidth: float) -> np.ndarray:
    """Newey-West (1987) long-run covariance of the scores U (n, p): sum_{|l| <= L} (1 - |l| /
    (L + 1)) sum_t u_t u_{t+l}^T = U^T T U, T_ij = max(0, 1 - |i - j| / (L + 1)) (Bartlett; PSD,
    a Fejer kernel), T U by FFT convolution along time (O(n log n p + n p^2)). L = 0: U^T U."""
    from scipy.signal import fftconvolve
    L = int(math.floor(bandwidth))
    if L < 1:
        return U.T @ U
    w = 1 - np.abs(np.arange(-L, L + 1)) / (L + 1)
    TU = fftconvolve(U, w[:, None], mode="same", axes=0)
    B = U.T @ TU
    return (B + B.T) / 2


@torch.no_grad()
def weight_sandwich(A: torch.Tensor, b: torch.Tensor, h: torch.Tensor,
                    bandwidth: float | None = None) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The pieces of the sandwich of b = A w + e, e ~ N(0, I), w ~ N(0, H^2), H = diag(h), in
    H-scaled form (no division by a pruned scale): (C^-1, H B H, L) with C = I + H A^T A H, so the
    posterior covariance is V = H C^-1 H and the sandwich V B V = H C^-1 (H B H) C^-1 H; B =
    ``hac_meat`` of the scores a_t r_t, r = b - A w the posterior mean's residuals, at bandwidth
    L (None: ``bartlett_bandwidth``)."""
    C = torch.eye(len(h), dtype=torch.float64) + h[:, None] * (A.T @ A) * h[None, :]
    Ci = torch.cholesky_inverse(robust_cholesky(C)[0])
    w = h * (Ci @ (h * (A.T @ b)))
    U = (A * (b - A @ w)[:, None]).numpy()
    bw = bartlett_bandwidth(U) if bandwidth is None else float(bandwidth)
    B = torch.as_tensor(hac_meat(U, bw))
    return Ci, h[:, None] * B * h[None, :], bw


@torch.no_grad()
def sandwich_excess(gp: "ExactGP") -> tuple[torch.Tensor | None, dict]:
    """The physics weights' misspecification-robust covariance (Huber-White sandwich, HAC) in
    excess of the model-based posterior's, as a factor F (p, k) with extra(x) = |phi0(x) F|^2.

    The regression the fit's physics stage solved (``_whitened_regression``: b = A w + e, w ~
    N(0, G = diag(g)) at the ML-II scales) has posterior covariance V = (G^-1 + A^T A)^-1 =
    H C^-1 H (H = G^1/2, C = I + H A^T A H) and posterior mean w = V A^T b, which solves the
    estimating equation sum_t a_t (b_t - a_t^T w) - G^-1 w = 0. Its sandwich covariance is
    V B V, B = the long-run covariance of the scores u_t = a_t r_t, r = b - A w (``hac_meat``,
    Bartlett at Andrews' bandwidth, ``bartlett_bandwidth``: the windows of a time series are
    autocorrelated). Where the residuals are white with the assumed variance, E B ~ A^T A and
    V B V ~ V - V G^-1 V <= V. The excess kept is the PSD part of V B V - V = H Q H, Q = C^-1
    H B H C^-1 - C^-1 (eigenvalues clipped at 0), so the variance never falls below the
    model-based one. Returns (F = H Q+^1/2 or None where there is nothing to add, {"bandwidth",
    "rank", "ratio": tr(phi V B V phi) / tr(phi V phi) on the training windows, "seconds"}); a
    physics part with no weight-space form gives (None, {"skipped": why})."""
    t0 = time.perf_counter()
    try:
        features, _, A, b = _whitened_regression(gp)
    except ModelError as exc:
        return None, {"skipped": str(exc), "seconds": time.perf_counter() - t0}
    if features.p == 0:
        return None, {"skipped": "no physics features", "seconds": time.perf_counter() - t0}
    h = features.log_g().exp().sqrt()
    Ci, HBH, bw = weight_sandwich(A, b, h)
    Q = Ci @ HBH @ Ci - Ci
    lam, vec = torch.linalg.eigh((Q + Q.T) / 2)
    pos = lam > lam.abs().max() * 1e-12 if len(lam) else lam > 0
    F = h[:, None] * vec[:, pos] * lam[pos].sqrt()[None, :]
    Phi = features.features(gp.X)
    model_tr = float(((Phi * h) @ Ci * (Phi * h)).sum())
    info = {"bandwidth": bw, "rank": int(pos.sum()),
            "ratio": (model_tr + float(((Phi @ F) ** 2).sum())) / model_tr if model_tr > 0 else 1.0,
            "seconds": time.perf_counter() - t0}
    return (F if int(pos.sum()) else None), info


def variance_floor_record(gp: "ExactGP", setting) -> tuple[dict, torch.Tensor | None]:
    """The variance-only floor at ``setting``, the one place that chooses its form: a margin m > 0
    raises each pruned physics scale to start - m (``raised_scales``); ``PROFILE`` raises it to
    its profile-likelihood bound (``profile_scales``); ``SANDWICH`` is ``PROFILE`` plus the
    weights' HAC excess (``sandwich_excess``). Returns the calibration's record ({"margin",
    "raised", "terms"}, with the profile's and the sandwich's details) and the sandwich's factor F
    (None where the setting is not ``SANDWICH`` or it adds nothing)."""
    if setting in (PROFILE, SANDWICH):
        raised, info = profile_scales(gp)
        record = {"margin": setting, "raised": raised, "terms": len(raised), **info}
    else:
        raised = raised_scales(gp, float(setting))
        record = {"margin": float(setting), "raised": raised, "terms": len(raised)}
    F = None
    if setting == SANDWICH:
        F, record["sandwich"] = sandwich_excess(gp)
    return record, F


class ExactGP(nn.Module):
    """Exact GP with kernel `kernel` and Gaussian noise; `fit`, `predict`, `nll`."""

    physics_first = True
    """A semiparametric kernel (kernels.Semiparametric) is trained physics first: the physics part
    alone, then the nonparametric part and the noise with the physics hyperparameters held
    (docs/decisions.md). False: all hyperparameters jointly from the start (eq. 9 as written)."""

    sp_posterior = "auto"
    """How a physics-first SP's posterior is formed (docs/decisions.md, "SP never worse than its
    parts (session 4)"). "residual" (two stages): PI's posterior from PI alone (noise s_PI^2),
    the nonparametric GP fitted to what PI's posterior mean leaves, r = y - m_PI(X); mean
    m_PI(x) + m_NP(x), latent variance var_PI(x) + var_NP(x), observation noise the residual
    GP's. "joint": one GP with k_PI + k_NP (eq. 9), the physics hyperparameters held. "auto"
    (the default): joint where it lowers PI's noise variance at least JOINT_NOISE_RATIO-fold
    (the physics visibly misses an effect), else residual (`_fit_auto`)."""
    hyperprior_width: float | None = HYPERPRIOR_WIDTH
    """Std (log units) of the log-normal hyperprior around the start (``hyperprior``); None: ML-II."""
    hyperprior_floor: float | None = HYPERPRIOR_FLOOR
    """Margin (log units) of the one-sided floor below the start on the physics terms' scales
    (``scale_floor``); None: no floor."""
    variance_floor: float | str | None = None
    """The variance-only floor's margin m (log units; None: off): ``predict(floored=True)``
    keeps this GP's mean and takes the latent variance from a copy whose pruned physics scales
    are raised to start - m (``raised_scales``, ``floored``); ``PROFILE``: each to its own
    profile-likelihood bound (``profile_scales``); ``SANDWICH``: ``PROFILE``'s plus the physics
    weights' HAC sandwich excess (``sandwich_excess``). Set by ``DynamicsModel.calibrate``;
    the training objective never reads it."""
    floor_raised: dict | None = None
    """``raised_scales`` of the full fit (None: not measured yet); conditioned copies keep it."""
    lengthscale_cap: float | None = None
    """Each RBF lengthscale bounded above in the fit by this x the training range of its input,
    l_d <= cap (max_i x_d(X_i) - min_i x_d(X_i)) (an L-BFGS-B box, ``_bounds``, set at the start's
    input map: an input whose map learns its own scale, np's velocity and acceleration rows of the
    structured R, can be rescaled by the fit; the position levels and der's inputs cannot); None:
    no cap.
    Set by ``DynamicsModel.guard_range`` for its candidate fit (docs/decisions.md, "The range
    guard (session 10, npguard)")."""

    prior_w: torch.Tensor | None = None
    """A fixed linear prior mean on the windows, m0(x) = x^T w (None: m0 = 0): the GP models
    y - m0(x) (centred on its mean where ``center``), and every prediction adds m0 back, so
    f ~ GP(m0 + const, k). Set by ``DynamicsModel`` for ``prior_mean="reference"`` (forward
    models: m0(x) = target_k - target_{k-1}, the constant-velocity reference; docs/decisions.md,
    "The reference as prior mean (session 11, cvmean)")."""

    def __init__(self, kernel: Kernel, noise_var: float = 0.01, center: bool = True):
        """`center`: subtract the training targets' mean (the prior mean is then that constant).
        Physics kernels take `center=False`: their basis functions say what the mean structure
        is, and a homogeneous polynomial cannot represent a constant shift (docs/decisions.md)."""
        super().__init__()
        self.kernel = kernel
        self.center = center
        self.log_noise = nn.Parameter(torch.tensor(math.log(noise_var), dtype=torch.float64))
        self.register_buffer("X", torch.zeros(0, 0, dtype=torch.float64))
        self.register_buffer("y", torch.zeros(0, dtype=torch.float64))
        self.register_buffer("y_mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("y_scale", torch.ones((), dtype=torch.float64))
        # log s_PI^2 of a two-stage SP's physics stage (standardised units); NaN: one joint GP
        self.register_buffer("physics_log_noise", torch.tensor(math.nan, dtype=torch.float64))
        self._cache = None

    # ------------------------------------------------------------------ data and likelihood
    @property
    def noise_var(self) -> float:
        """Noise variance in standardised target units."""
        return float(self.log_noise.detach().exp())

    @property
    def target_noise_var(self) -> float:
        """Noise variance in target units, sigma_n^2 y_scale^2 (the predictive's noise part)."""
        return self.noise_var * float(self.y_scale) ** 2

    @property
    def two_stage(self) -> bool:
        """True for a residual (two-stage) SP: see `sp_posterior`."""
        return isinstance(self.kernel, Semiparametric) and math.isfinite(float(self.physics_log_noise))

    def prior_mean(self, X: torch.Tensor):
        """m0(X) = X w of ``prior_w`` in target units (0.0 without one)."""
        if self.prior_w is None:
            return 0.0
        return X @ self.prior_w.to(X)

    def standardise(self, X, y) -> torch.Tensor:
        """Targets y at windows X in this GP's standardised units, (y - m0(X) - y_mean) / y_scale."""
        X = torch.as_tensor(X, dtype=torch.float64)
        y = torch.as_tensor(y, dtype=torch.float64, device=X.device).reshape(-1)
        return (y - self.prior_mean(X) - self.y_mean) / self.y_scale

    def targets(self) -> torch.Tensor:
        """The training targets in target units, y * y_scale + y_mean + m0(X)."""
        return self.y * self.y_scale + self.y_mean + self.prior_mean(self.X)

    def set_data(self, X, y) -> None:
        X = torch.as_tensor(X, dtype=torch.float64)
        y = torch.as_tensor(y, dtype=torch.float64, device=X.device).reshape(-1)
        self.X = X
        y = y - self.prior_mean(X)
        self.y_mean = y.mean() if self.center else torch.zeros((), dtype=torch.float64)
        spread = (y - self.y_mean).square().mean().sqrt() if y.numel() > 1 else torch.ones(())
        self.y_scale = spread.to(torch.float64).clamp(min=1e-12)
        self.y = (y - self.y_mean) / self.y_scale
        self._cache = None

    def _objective(self) -> tuple[Kernel, torch.Tensor]:
        """(kernel, targets) of the marginal likelihood that training maximises: this GP's, or
        for a two-stage SP its second stage's, the nonparametric kernel on the residuals."""
        if self.two_stage:
            return self.kernel.nonparametric, self.residuals()
        return self.kernel, self.y

    def nll(self) -> torch.Tensor:
        """Negative log marginal likelihood per point, standardised targets (Rasmussen eq. 2.30);
        a two-stage SP's is that of its residual stage (`_objective`)."""
        kernel, y = self._objective()
        n = self.X.shape[0]
        K = kernel(self.X, self.X) + self.log_noise.exp() * torch.eye(n, dtype=torch.float64)
        L, _ = robust_cholesky(K)
        a = torch.cholesky_solve(y[:, None], L)
        return 0.5 * (y @ a[:, 0]) / n + L.diagonal().log().sum() / n + 0.5 * math.log(2 * math.pi)

    def nll_and_grad(self, buffer: torch.Tensor | None = None) -> torch.Tensor:
        """`nll()` (as a detached scalar), with its gradient added to each parameter's `.grad`.

        The objective of `nll().backward()`, jitter included, by the trace formula:
            dNLL/dtheta   = sum(G * dK/dtheta),   G = (K^-1 - alpha alpha^T) / 2n,
            dNLL/dlog s^2 = tr(G) s^2.
        With jitter j the factored matrix gains j * mean(diag(K + s^2 I)) I, so G gains j tr(G)/n I
        and the noise gradient a factor (1 + j). G and K are symmetric, so both sweeps visit the
        upper triangle only: row block I, columns [i0, n), weights doubled right of the diagonal
        block. K, its Cholesky factor and K^-1 share one n x n `buffer` (reusable across calls).
        """
        n = self.X.shape[0]
        if buffer is None or buffer.shape != (n, n) or not buffer.is_contiguous():
            buffer = torch.empty(n, n, dtype=torch.float64)
        blocks = row_blocks(n)
        kernel, y = self._objective()
        with torch.no_grad():
            term = kernel.gram_term(self.X)
            s2 = float(self.log_noise.detach().exp())
            L, jitter = _factor_in_place(term, buffer, s2, blocks)
            v = torch.linalg.solve_triangular(L, y[:, None], upper=False)
            alpha = torch.linalg.solve_triangular(L.mT, v, upper=True)[:, 0]
            value = (0.5 * (y @ alpha) / n + L.diagonal().log().sum() / n
                     + 0.5 * math.log(2 * math.pi))
            torch.cholesky_inverse(L, out=L)          # buffer now holds K^-1 (upper triangle used)
            c = 0.5 / n
            trG = c * (float(buffer.diagonal().sum()) - float(alpha @ alpha))
            extra = jitter * trG / n                   # jitter's share of G's diagonal
        if self.log_noise.requires_grad:
            g = torch.tensor(trG * s2 * (1.0 + jitter), dtype=torch.float64)
            self.log_noise.grad = g if self.log_noise.grad is None else self.log_noise.grad + g
        with torch.no_grad(), _sweep_threads():
            for i0, i1 in blocks:
                # weight 2 right of the diagonal block: it stands for the mirrored lower entries
                M = torch.addr(buffer[i0:i1, i0:], alpha[i0:i1], alpha[i0:], beta=2 * c, alpha=-2 * c)
                D = M[:, :i1 - i0]
                D *= 0.5
                if extra:
                    D.diagonal().add_(extra)
                term.block_grad((i0, i1), (i0, n), M)
        term.finish()
        return value

    # ------------------------------------------------------------------ training
    def _vector(self) -> np.ndarray:
        return torch.cat([p.detach().reshape(-1) for p in self.parameters()]).cpu().numpy().copy()

    def _assign(self, v: np.ndarray) -> None:
        i = 0
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.from_numpy(v[i:i + p.numel()]).reshape(p.shape))
                i += p.numel()
        self._cache = None

    def _bounds(self):
        """L-BFGS-B boxes: log/logit parameters within LOG_BOUND of their data-based start.

        Relative, not absolute: the start already carries the data's scale (e.g. Sigma of a
        polynomial kernel on 1 kHz position increments starts near e^16), and an absolute box
        cut off the weights of acceleration-like terms (EMPS pi nRMSE 0.31 -> 0.18 with it).
        """
        bounds = []
        for name, p in self.named_parameters():
            start = p.detach().reshape(-1).cpu().numpy()
            top = self._lengthscale_top(name)
            for j, v in enumerate(start):
                if name == "log_noise":
                    bounds.append((MIN_LOG_NOISE, max(LOG_BOUND, float(v) + LOG_BOUND)))
                elif "log" in name:
                    lo, hi = float(v) - LOG_BOUND, float(v) + LOG_BOUND
                    if top is not None:
                        hi = min(hi, float(top[j]))
                        lo = min(lo, hi)
                    bounds.append((lo, hi))
                else:
                    bounds.append((None, None))
        return bounds

    def _lengthscale_top(self, name: str) -> np.ndarray | None:
        """log(``lengthscale_cap`` x the training range of each input) of the RBF whose
        parameter ``name`` is (its ``log_lengthscale``); None: not capped."""
        if self.lengthscale_cap is None or not name.endswith("log_lengthscale"):
            return None
        with torch.no_grad():
            F = self.get_submodule(name.rsplit(".", 1)[0]).inputs(self.X)
            span = (F.max(0).values - F.min(0).values).clamp(min=1e-12)
        return (span * self.lengthscale_cap).log().cpu().numpy()

    def fit(self, X, y, *, max_iter: int = 200, restarts: int = 0, seed: int = 0,
            init: bool = True, progress: Callable[[int, float], None] | None = None) -> TrainReport:
        """Maximise the marginal likelihood from the data-based start and `restarts` perturbed ones.

        A Semiparametric kernel is trained in two stages when `physics_first` (the default):
        `_fit_physics_first`, then the rest with the physics hyperparameters held (L-BFGS-B
        boxes of zero width): with `sp_posterior` "residual" on the marginal likelihood of the
        residuals (`_objective`), with "joint" on that of the joint GP. `init=False` on a
        two-stage SP refits both stages warm."""
        self.set_data(X, y)
        first = None
        if self.sp_posterior not in SP_POSTERIORS:
            raise ModelError(f"sp_posterior must be one of {SP_POSTERIORS}, got {self.sp_posterior!r}")
        if init:
            self.kernel.init_from_data(self.X)
            with torch.no_grad():
                self.log_noise.fill_(math.log(0.01))
                self.physics_log_noise.fill_(math.nan)
            if isinstance(self.kernel, Semiparametric) and self.physics_first:
                first = self._fit_physics_first(X, y, max_iter, restarts, seed, progress,
                                                residual=self.sp_posterior == "residual")
                if self.sp_posterior == "auto":
                    return self._fit_auto(first, max_iter, restarts, seed, progress)
        elif self.two_stage:   # warm refit of a two-stage SP: both stages from where they are
            first = self._fit_physics_first(X, y, max_iter, restarts, seed, progress, init=False)
        return self._train(first, max_iter, restarts, seed, progress)

    def _fit_auto(self, first: TrainReport, max_iter, restarts, seed, progress) -> TrainReport:
        """sp_posterior "auto": the joint stage 2 first; kept if the nonparametric part lowers the
        noise variance at least JOINT_NOISE_RATIO-fold below PI's (s_PI^2 / s_SP^2: the physics
        visibly misses an effect, and the RBF may correct its estimate), else the stage-2
        start is restored and the posterior is the two-stage one (`sp_posterior`)."""
        start = {n: p.detach().clone() for n, p in self.named_parameters()}
        joint = self._train(first, max_iter, restarts, seed, progress)
        ratio = math.exp(float(start["log_noise"]) - float(self.log_noise.detach()))
        if ratio >= JOINT_NOISE_RATIO:
            joint.message = (f"joint SP posterior (noise variance {ratio:.3g}x below PI's, >= "
                             f"{JOINT_NOISE_RATIO:g}); {joint.message}")
            return joint
        with torch.no_grad():
            for n, p in self.named_parameters():
                p.copy_(start[n])
            self.physics_log_noise.copy_(start["log_noise"])
        self._cache = None
        first = TrainReport(nll=first.nll, evaluations=joint.evaluations, seconds=joint.seconds)
        report = self._train(first, max_iter, restarts, seed, progress)
        report.message = (f"two-stage SP posterior (jointly the noise variance fell only "
                          f"{ratio:.3g}x below PI's, < {JOINT_NOISE_RATIO:g}); {report.message}")
        return report

    def _train(self, first: TrainReport | None, max_iter, restarts, seed, progress) -> TrainReport:
        """L-BFGS-B on the marginal likelihood (`_objective`); after a physics stage `first`, with
        the physics hyperparameters held (zero-width boxes)."""
        held = ()
        if first is not None:
            held = tuple(f"kernel.parts.0.{n}" for n, _ in self.kernel.physics.named_parameters())
        start = self._vector()
        bounds = self._bounds()
        if held:
            names = [n for n, p in self.named_parameters() for _ in range(p.numel())]
            bounds = [(float(v), float(v)) if n in held else b for n, v, b in zip(names, start, bounds)]
        n = self.X.shape[0]
        buffer = torch.empty(n, n, dtype=torch.float64)   # K / L / K^-1, reused by every call
        t0 = time.perf_counter()
        # the residual stage of a two-stage SP stays ML-II: its start (output scale = PI's
        # residual std) is no prior belief, and switching the RBF off where the physics is
        # complete is what keeps SP at PI (docs/decisions.md, "SP never worse ... (session 4)")
        width = None if self.two_stage else self.hyperprior_width
        floor = None if self.two_stage else self.hyperprior_floor

        def prior():
            return hyperprior(self, start, width, n) + scale_floor(self, start, floor, n)

        def objective():   # MAP-II: the NLL plus the hyperprior around the start
            return self.nll_and_grad(buffer) + prior()
        nll, evaluations, finals, message = lbfgs_restarts(
            self, objective, start, bounds, max_iter=max_iter,
            restarts=restarts, seed=seed, progress=progress,
            evaluations=first.evaluations if first else 0, what="marginal likelihood")
        nll -= prior()   # report the NLL itself (no .grad use after)
        self.zero_grad(set_to_none=True)
        seconds = time.perf_counter() - t0 + (first.seconds if first else 0.0)
        if self.two_stage:
            message = f"two-stage SP: NLL/n of the residuals (physics stage {first.nll:.4f}); {message}"
        return TrainReport(nll=nll, evaluations=evaluations, seconds=seconds,
                           restarts=finals, message=message)

    def _fit_physics_first(self, X, y, max_iter, restarts, seed, progress,
                           init: bool = True, residual: bool = True) -> TrainReport:
        """Stage 1 of a semiparametric fit: the physics kernel alone (same data, same scaling);
        the nonparametric part then starts at the size of what it leaves (output scale = the
        residual noise std, standardised units). `init=False`: a warm refit of a two-stage SP
        (physics and nonparametric hyperparameters from where they are)."""
        physics = ExactGP(self.kernel.physics, center=self.center)
        physics.prior_w = self.prior_w      # the same targets y - m0(X)
        # an instance's prior settings hold for its physics stage too
        physics.hyperprior_width = self.hyperprior_width
        physics.hyperprior_floor = self.hyperprior_floor
        if not init:
            with torch.no_grad():
                physics.log_noise.copy_(self.physics_log_noise)
        report = physics.fit(X, y, max_iter=max_iter, restarts=restarts, seed=seed,
                             progress=progress, init=init)
        with torch.no_grad():
            self.physics_log_noise.copy_(physics.log_noise)
            if init:
                self.log_noise.copy_(physics.log_noise)
                rbfs = [m for m in self.kernel.nonparametric.modules() if hasattr(m, "log_outputscale")]
                for k in rbfs:
                    k.log_outputscale.fill_(0.5 * float(physics.log_noise))
            if not residual:
                self.physics_log_noise.fill_(math.nan)
        self._cache = None
        return report

    def conditioned_on(self, idx) -> "ExactGP":
        """A copy with the same hyperparameters and standardisation, conditioned on the training
        windows ``idx`` only (no refit: held-out calibration, dfsb.calibration)."""
        if self.variance_floor is not None:
            self._floor_raised()          # measured at the full fit's starts, kept by the copy
            self._sandwich_factor()       # the same: the full fit's residuals
        sub = self._copy()
        sub._restrict(torch.as_tensor(np.asarray(idx), dtype=torch.long, device=self.X.device))
        return sub

    def _copy(self) -> "ExactGP":
        """A deep copy without the cached variance-floor twin (``floored``)."""
        twin = self.__dict__.pop("_floor_twin", None)
        try:
            return copy.deepcopy(self)
        finally:
            if twin is not None:
                self._floor_twin = twin

    def _floor_raised(self) -> dict:
        """``floor_raised``, measured on first use (``variance_floor_record`` at
        ``variance_floor``; the sandwich's factor with it where that is ``SANDWICH``)."""
        if self.floor_raised is None:
            record, F = variance_floor_record(self, self.variance_floor)
            self.floor_raised = record["raised"]
            if self.variance_floor == SANDWICH:
                self.__dict__.setdefault("_sandwich", F)
        return self.floor_raised

    def _sandwich_factor(self) -> torch.Tensor | None:
        """``sandwich_excess``' factor F of the full fit where ``variance_floor`` is ``SANDWICH``
        (None otherwise or where it adds nothing), measured on first use; conditioned copies
        keep the full fit's (``conditioned_on``)."""
        if self.variance_floor != SANDWICH:
            return None
        if "_sandwich" not in self.__dict__:
            self._sandwich = sandwich_excess(self)[0]
        return self._sandwich

    @torch.no_grad()
    def floored(self) -> "ExactGP":
        """The variance-only floor's twin: this GP (same data, noise, standardisation) with the
        pruned physics scales raised to start - ``variance_floor`` (``raised_scales``); its
        latent variance is k'(x, x) - k'(x, X) (K' + s^2 I)^-1 k'(X, x) at the raised kernel k'
        (weight space in the sparse engine: those features' prior variances raised). This GP
        itself where the floor is off or raises nothing. Cached for the hyperparameters and data."""
        if self.variance_floor is None or not self._floor_raised():
            return self
        key = (id(self.X), tuple(self.X.shape), float(self.X.sum()), float(self.physics_log_noise),
               self._vector().tobytes())
        cached = self.__dict__.get("_floor_twin")
        if cached is not None and cached[0] == key:
            return cached[1]
        twin = self._copy()
        twin.variance_floor, twin._cache = None, None
        params = dict(twin.named_parameters())
        for name, values in self.floor_raised.items():
            p = params[name]
            p.copy_(torch.as_tensor(values, dtype=p.dtype, device=p.device).reshape(p.shape))
        twin.__dict__.pop("_residual_cache", None)
        self._floor_twin = (key, twin)
        return twin

    def _restrict(self, idx: torch.Tensor) -> None:
        self.X, self.y = self.X[idx], self.y[idx]
        self._cache = None
        self.__dict__.pop("_residual_cache", None)

    def residuals(self) -> torch.Tensor:
        """r = y - m_PI(X): what a two-stage SP's physics stage leaves on the training windows
        (standardised units), m_PI(X) = K_PI (K_PI + s_PI^2 I)^-1 y (R&W eq. 2.25). Cached for
        the physics hyperparameters, its noise and the data it was computed at."""
        key = (id(self.X), id(self.y), tuple(self.X.shape), float(self.X.sum()), float(self.y.sum()),
               float(self.physics_log_noise),
               tuple(p.detach().cpu().numpy().tobytes() for p in self.kernel.physics.parameters()))
        if getattr(self, "_residual_cache", (None,))[0] != key:
            L, a = self._physics_factor()
            with torch.no_grad():
                fitted = torch.cat([self.kernel.physics(chunk, self.X) @ a
                                    for chunk in torch.split(self.X, PREDICT_CHUNK)])
            self._residual_cache = (key, self.y - fitted)
        return self._residual_cache[1]

    # ------------------------------------------------------------------ prediction
    @torch.no_grad()
    def _solve(self, kernel: Kernel, s2: float, y: torch.Tensor):
        """(L, alpha): the Cholesky factor of k(X, X) + s2 I (column-major) and alpha = that^-1 y."""
        n = self.X.shape[0]
        L, _ = _factor_in_place(kernel.gram_term(self.X), torch.empty(n, n, dtype=torch.float64),
                                s2, row_blocks(n))
        v = torch.linalg.solve_triangular(L, y[:, None], upper=False)
        return L, torch.linalg.solve_triangular(L.mT, v, upper=True)[:, 0]

    def _factor(self):
        """(L, alpha): the Cholesky factor of K + s^2 I (column-major) and K^-1 y, cached.
        A two-stage SP has one per stage: `parts()`."""
        if self.two_stage:
            raise ModelError("a two-stage SP has one posterior per stage: use ExactGP.parts()")
        if self._cache is None:
            self._cache = self._solve(self.kernel, self.noise_var, self.y)
        return self._cache

    def _physics_factor(self):
        """(L_PI, alpha_PI) of a two-stage SP's physics stage (noise s_PI^2)."""
        return self._solve(self.kernel.physics, float(self.physics_log_noise.exp()), self.y)

    def parts(self) -> list[tuple[Kernel, torch.Tensor, torch.Tensor]]:
        """The posterior as a sum of GPs on the training windows X: [(kernel, L, alpha), ...];
        mean(x) = sum k(x, X) alpha, latent variance sum k(x, x) - |L^-1 k(X, x)|^2.
        One GP: [(kernel, L, K^-1 y)]; a two-stage SP: the physics stage on y and the
        nonparametric stage on its residuals r (`residuals`), cached."""
        if not self.two_stage:
            L, alpha = self._factor()
            return [(self.kernel, L, alpha)]
        if self._cache is None:
            L1, a1 = self._physics_factor()
            L2, a2 = self._solve(self.kernel.nonparametric, self.noise_var, self.residuals())
            self._cache = [(self.kernel.physics, L1, a1), (self.kernel.nonparametric, L2, a2)]
        return self._cache

    def predict(self, Xs, *, with_var: bool = True, floored: bool = False):
        """Posterior mean and latent variance of f at Xs, in target units (eqs. 2.25-2.26 of R&W;
        a two-stage SP sums its stages', `parts`). ``floored``: the variance of the variance-only
        floor's twin (``floored()``; where ``variance_floor`` is set), the mean this GP's."""
        twin = self.floored() if floored and with_var else self
        if twin is not self:
            mean, var = self._predict(Xs, with_var=False)[0], twin._predict(Xs)[1]
        else:
            mean, var = self._predict(Xs, with_var=with_var)
        F = self._sandwich_factor() if floored and with_var else None
        if F is not None:             # ``SANDWICH``: + |phi0(x) F|^2, the weights' HAC excess
            from .sparse import PrimalFeatures
            features = PrimalFeatures(physics_terms(self.kernel))
            Xs = torch.as_tensor(Xs, dtype=torch.float64)
            extra = torch.cat([(features.features(c) @ F).pow(2).sum(1)
                               for c in torch.split(Xs, PREDICT_CHUNK)]) if len(Xs) else var[:0]
            var = var + extra * self.y_scale ** 2
        return mean, var

    def _predict(self, Xs, *, with_var: bool = True):
        Xs = torch.as_tensor(Xs, dtype=torch.float64)
        means, variances = [], []
        with torch.no_grad():
            parts = self.parts()
            for chunk in torch.split(Xs, PREDICT_CHUNK):
                m, var = 0.0, 0.0
                for kernel, L, alpha in parts:
                    Ks = kernel(chunk, self.X)
                    m = m + Ks @ alpha
                    if with_var:
                        v = torch.linalg.solve_triangular(L, Ks.T, upper=False)
                        var = var + (kernel.diag(chunk) - (v * v).sum(0)).clamp(min=0.0)
                means.append(m * self.y_scale + self.y_mean + self.prior_mean(chunk))
                if with_var:
                    variances.append(var * self.y_scale ** 2)
        mean = torch.cat(means) if means else torch.zeros(0, dtype=torch.float64)
        return mean, (torch.cat(variances) if with_var and variances else None)

    def mean_function(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """A differentiable posterior mean x -> m(x) in target units (for Jacobians in control)."""
        parts = self.parts()
        X, scale, offset = self.X, self.y_scale, self.y_mean

        def mean(Xs):
            return sum(k(Xs, X) @ alpha for k, _, alpha in parts) * scale + offset + self.prior_mean(Xs)
        return mean

    def variance_function(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """A differentiable latent variance x -> var(x) in standardised units (R&W eq. 2.26,
        summed over `parts`), e.g. for a risk term in control."""
        parts = self.parts()
        X = self.X

        def variance(Xs):
            out = 0.0
            for k, L, _ in parts:
                v = torch.linalg.solve_triangular(L, k(X, Xs), upper=False)
                out = out + (k.diag(Xs) - (v * v).sum(0)).clamp(min=0.0)
            return out
        return variance


# --------------------------------------------------------------------------- weight-space mean


class CompiledMean:
    """The GP posterior mean m(x) = k(x, X) alpha * scale + offset (+ m0(x), ``ExactGP.prior_w``, in
    the linear part) with everything that does not
    depend on x computed once: the same function as ``ExactGP.mean_function`` (to rounding),
    evaluated in torch (differentiable, ``__call__``) or numpy (``numpy``, for rollouts: numpy's
    per-operation overhead is several times lower on these small arrays).

    Every linear input map (blocks, differences, R projections, heads, concatenations) becomes
    one column block of a single matrix P, so all features of all kernels are ``W @ P`` (one
    matmul) followed by the transforms (sin, cos, ...).  Polynomial parts go to weight space:
    a product of polynomial kernels (x^T S b)^p ... is linear in the Kronecker product of its
    factors' features, so its whole contribution is phi(x)^T w with w = sum_i alpha_i phi(X_i)
    precomputed (size prod d^p, independent of the number of training points; degree-1 terms
    on linear features collapse into one vector on the window).  RBF kernels keep their cross
    kernel against the cached training features.  Anything else falls back to the kernel's own
    ``forward`` (torch only; correct, just slower).
    """

    MAX_WEIGHTS = 50_000   # largest weight-space expansion of one product term

    def __init__(self, gp):
        from . import kernels as K

        self._K = K
        with torch.no_grad():
            # a sparse GP (dfsb.sparse) gives its weight space: RBF centres = the inducing
            # windows with weights w_Z, and each PI term's weights directly
            weight_space = getattr(gp, "weight_space", None)
            if weight_space is not None:
                X, alpha, self._poly_w = weight_space()
                parts = [(gp.kernel, alpha)]
            else:   # one GP, or a two-stage SP's stages, each with its own alpha (gp.parts())
                parts = [(k, a) for k, _, a in gp.parts()]
                X, alpha, self._poly_w = gp.X, parts[0][1], {}
            self.D = X.shape[1]
            self.scale = float(gp.y_scale)
            self.offset = float(gp.y_mean)
            self._eye = torch.eye(self.D, dtype=torch.float64)
            self._P: list[torch.Tensor] = []    # linear column blocks
            self._leaves: list[tuple] = []      # ("cols", slice, fn name | None, scale) | ("map", module)
            self._leaf_ids: dict[int, int] = {}
            self._ncol = 0
            self.w_lin = torch.zeros(self.D, dtype=torch.float64)
            self.terms: list[tuple] = []
            self.X, self.alpha = X, alpha
            for kernel, a in parts:
                self._build(kernel, X, a)
            if gp.prior_w is not None:      # m0(x) = x^T w: linear on the window, unscaled
                self.w_lin += gp.prior_w.to(self.w_lin) / self.scale
            self.P = torch.cat(self._P, 1) if self._P else torch.zeros(self.D, 0, dtype=torch.float64)
        self.generic = sum(t[0] in ("generic", "map") for t in self.terms) + sum(
            leaf[0] == "map" for leaf in self._leaves)
        self._np = self._to_numpy() if not self.generic else None
        if self._poly_w and any(t[0] == "generic" for t in self.terms):
            raise ModelError("CompiledMean: a sparse model's term has no weight-space form")

    # ---------------------------------------------------------------- compile
    def _linear_matrix(self, imap):
        """P with imap(W) = W @ P when imap is a composition of linear maps, else None."""
        K = self._K
        from .physics import _Head

        def is_linear(m):
            if isinstance(m, K.Block):
                return True
            if isinstance(m, K.Concat):
                return all(is_linear(c) for c in m.parts)
            return isinstance(m, (K.Difference, K.Projected, _Head)) and is_linear(m.inner)
        return imap(self._eye).detach().clone() if is_linear(imap) else None

    def _leaf(self, imap) -> int:
        """Index of the features of one input map (shared when the same module recurs)."""
        if id(imap) in self._leaf_ids:
            return self._leaf_ids[id(imap)]
        K = self._K
        P, fn, scale = self._linear_matrix(imap), None, 1.0
        if P is None and isinstance(imap, K.Transform) and imap.fn in _NUMPY_FN:
            P = self._linear_matrix(imap.inner)
            fn, scale = imap.fn, imap.scale
        if P is None:
            leaf = ("map", imap)
        else:
            sl = slice(self._ncol, self._ncol + P.shape[1])
            self._ncol = sl.stop
            self._P.append(P)
            leaf = ("cols", sl, fn, scale)
        self._leaves.append(leaf)
        self._leaf_ids[id(imap)] = len(self._leaves) - 1
        return len(self._leaves) - 1

    def _build(self, k, X, alpha):
        K = self._K
        if isinstance(k, K.Sum):
            for part in k.parts:
                self._build(part, X, alpha)
            return
        parts = list(k.parts) if isinstance(k, K.Product) else [k]
        if not all(isinstance(p, (K.Poly, K.RBF, K.Constant)) for p in parts):
            self.terms.append(("generic", k, alpha))
            return
        const = 1.0
        for p in parts:
            if isinstance(p, K.Constant):
                const *= float(p.log_c.exp())
        polys = [p for p in parts if isinstance(p, K.Poly)]
        rbfs = [p for p in parts if isinstance(p, K.RBF)]
        a = const * alpha
        # weight space of the polynomial factors: phi(x) = kron of each factor's scaled features
        factors = []  # (leaf, power)
        Phi = torch.ones(X.shape[0], 1, dtype=torch.float64)
        size = 1
        for p in polys:
            b = p.inputs(X) * p.log_sigma.exp()
            size *= b.shape[1] ** p.degree
            if size > self.MAX_WEIGHTS:
                break
            for _ in range(p.degree):
                Phi = (Phi[:, :, None] * b[:, None, :]).reshape(X.shape[0], -1)
            factors.append((self._leaf(p.inputs), p.degree))
        if size > self.MAX_WEIGHTS:
            self.terms.append(("generic", k, alpha))
            return
        if rbfs:  # cross kernel: prod_rbf k_rbf(x, X_i) * (phi(x)^T phi(X_i)) summed with alpha
            rb = []
            for r in rbfs:
                ls = r.log_lengthscale.exp()
                b = r.inputs(X) / ls
                rb.append((self._leaf(r.inputs), (1.0 / ls).clone(), b.T.contiguous(), (b * b).sum(1),
                           float((2 * r.log_outputscale).exp())))
            self.terms.append(("rbf", rb, factors, Phi.T.contiguous() if factors else None, a))
            return
        w = self._poly_w[id(k)] if id(k) in self._poly_w else Phi.T @ a   # (size,)
        if not factors:
            self.offset += self.scale * float(w[0])
            return
        if len(factors) == 1 and factors[0][1] == 1:
            leaf = self._leaves[factors[0][0]]
            if leaf[0] == "cols" and leaf[2] is None:  # linear features: one vector on W
                self.w_lin += self.P_block(leaf[1]) @ w
                return
        self.terms.append(("poly", factors, w))

    def P_block(self, sl: slice) -> torch.Tensor:
        start = 0
        for P in self._P:
            if start == sl.start:
                return P
            start += P.shape[1]
        raise AssertionError("column block not found")

    def _to_numpy(self):
        def cv(v):
            return v.detach().cpu().numpy().copy() if torch.is_tensor(v) else v
        terms = []
        for t in self.terms:
            if t[0] == "poly":
                terms.append(("poly", t[1], cv(t[2])))
            else:
                # numpy form of s2 exp(-|a - b|^2 / 2): exp(min(a.b - |a|^2/2 + c, log s2)),
                # c = log s2 - |b|^2 / 2 precomputed (the min is the clamp |a - b|^2 >= 0)
                rb = [(lf, cv(il), cv(Bt), cv(math.log(s2) - 0.5 * bb), math.log(s2))
                      for lf, il, Bt, bb, s2 in t[1]]
                terms.append(("rbf", rb, t[2], cv(t[3]), cv(t[4])))
        return {"P": cv(self.P), "w_lin": cv(self.w_lin), "terms": terms}

    # ---------------------------------------------------------------- evaluate
    @staticmethod
    def _kron(feats, factors, B):
        phi = None
        for leaf, power in factors:
            f = feats[leaf]
            for _ in range(power):
                phi = f if phi is None else (phi[:, :, None] * f[:, None, :]).reshape(B, -1)
        return phi

    def __call__(self, W: torch.Tensor) -> torch.Tensor:
        """m(W) for windows W (B, D), torch (differentiable in W)."""
        B = W.shape[0]
        Z = W @ self.P
        feats = []
        for leaf in self._leaves:
            if leaf[0] == "map":
                feats.append(leaf[1](W))
            else:
                z = Z[:, leaf[1]]
                feats.append(z if leaf[2] is None else self._K.TRANSFORMS[leaf[2]](leaf[3] * z))
        out = W @ self.w_lin
        for t in self.terms:
            if t[0] == "poly":
                out = out + self._kron(feats, t[1], B) @ t[2]
            elif t[0] == "rbf":
                c = None
                for leaf, inv_ls, Bt, bb, s2 in t[1]:
                    a = feats[leaf] * inv_ls
                    sq = (a * a).sum(1, keepdim=True) + bb - 2.0 * (a @ Bt)
                    k = s2 * torch.exp(-0.5 * sq.clamp(min=0.0))
                    c = k if c is None else c * k
                if t[2]:
                    c = c * (self._kron(feats, t[2], B) @ t[3])
                out = out + c @ t[4]
            else:
                out = out + t[1](W, self.X) @ t[2]
        return out * self.scale + self.offset

    def numpy(self, W: np.ndarray) -> np.ndarray:
        """m(W) in numpy (no autograd); falls back to torch for generic terms."""
        if self._np is None:
            with torch.no_grad():
                return self(torch.from_numpy(W)).numpy()
        d = self._np
        B = W.shape[0]
        Z = W @ d["P"]
        feats = []
        for _, sl, fn, scale in self._leaves:
            z = Z[:, sl]
            feats.append(z if fn is None else _NUMPY_FN[fn](scale * z))
        out = W @ d["w_lin"]
        for t in d["terms"]:
            if t[0] == "poly":
                out += self._kron(feats, t[1], B) @ t[2]
            else:
                c = None
                for leaf, inv_ls, Bt, cb, logs2 in t[1]:
                    a = feats[leaf] * inv_ls
                    k = a @ Bt
                    k += cb
                    k -= 0.5 * (a * a).sum(1)[:, None]
                    np.minimum(k, logs2, out=k)
                    np.exp(k, out=k)
                    c = k if c is None else c * k
                if t[2]:
                    c = c * (self._kron(feats, t[2], B) @ t[3])
                out += c @ t[4]
        return out * self.scale + self.offset


_NUMPY_FN = {"sin": np.sin, "cos": np.cos, "sign": np.sign, "tanh": np.tanh, "abs": np.abs}
