"""Sparse SP: the PI part exact in weight space, the RBF part by m inducing points.

Model (eq. 9): y = phi(x)^T w + f_RBF(x) + eps, w ~ N(0, diag(g)), f_RBF ~ GP(0, k).
The PI kernel is a finite sum of products of homogeneous polynomials, so it is exactly
k_PI(a, b) = phi0(a)^T diag(g) phi0(b) with explicit monomial features phi0 that do not depend
on the hyperparameters and prior variances g(theta) (multinomial * prod sigma * c; the degree-2
factor uses its symmetry: 869 features for the Furuta model at M = 10, DESIGN.md).

The RBF part is approximated with inducing values u = f(Z) (Z: m windows chosen from the data).
Together the "inducing" variables are [w; u] with prior P = blockdiag(diag(g), K_uu), and the
training objective is the collapsed variational bound of Titsias (2009) (default), or FITC:

    F = log N(y | 0, Q + Lambda) - tr(K_ff - Q_RBF) / (2 s^2)      (Titsias; Lambda = s^2 I)
    F = log N(y | 0, Q + Lambda)                                    (FITC; Lambda = diag(K_ff - Q_RBF) + s^2)
    Q = phi0 diag(g) phi0^T + K_fu K_uu^-1 K_uf     (the PI part is not approximated)

By Woodbury with A = Lp^-1 [phi0 diag(g), K_fu]^T / s (Lp = chol P) and B = I + A A^T:
    -F = n/2 log 2 pi s^2 + log|L_B| + y^T y / 2s^2 - |c|^2 / 2 + (n s_f^2 - tr(A_u A_u^T) s^2) / 2s^2,
    c = L_B^-1 A y / s.
For Titsias everything is a function of sums over samples: phi0^T phi0 and phi0^T y (fixed:
computed once), K_uf K_fu, K_uf phi0, K_uf y, y^T y (the map-reduce of dfsb.distributed).
Where T = L_uu^-1 (K_uf K_fu) L_uu^-T rounds indefinite (large cond(K_uu)) and B's Cholesky fails,
the bound, its gradient and the posterior fall back to the Gram route, V = L_uu^-1 K_uf,
T = V V^T (`_GramSums`; not for FITC nor for dfsb.distributed's sums, which lack K_uf).
One evaluation costs O(n m^2 + n m p + (m + p)^3); FITC's per-sample weights make phi0^T
Lambda^-1 phi0 an O(n p^2) sum at every evaluation (docs/decisions.md has the measurements).

Gradients (Titsias), in two stages: (1) torch autograd through the small (m + p)-sized algebra,
treating the sums S = (K_uf K_fu, K_uf phi0, K_uf y) as leaves, gives dF/dS; (2) the chain rule
to the cross kernel, dF/dK_uf = (G_psi + G_psi^T) K_uf + G_xi phi0^T + g_b y^T, and from it the
RBF hyperparameters in closed form (kernels._RBFTerm's formulas for a cross block). FITC uses
plain autograd (it is the measured alternative, not the default).

Training (`SparseGP.fit`): physics first (the PI part alone, then the RBF and the noise with the
PI hyperparameters held), from the start the bound prefers (an exact GP on 500 windows or the
data-based one), optionally the RBF's output variance capped at OUTPUTSCALE_CAP x var(y) (off by
default: docs/decisions.md), optionally with the inducing windows Z as free parameters
(dF/dZ: K_uu by autograd, K_uf by the same closed-form dF/da chained through the input map).

Prediction (SGPR): mean(x) = phi0(x)^T w_PI + k(x, Z) w_Z, with v = L_B^-T c, w_PI = sqrt(g) v_p,
w_Z = L_uu^-T v_u; var(x) = k(x, x) - |L_uu^-1 k_Z(x)|^2 + |L_B^-1 Lp^-1 k_all(x)|^2.
"""

from __future__ import annotations

import copy
import itertools
import math
import time
from typing import Callable

import numpy as np
import torch

from .errors import ModelError
from .gp import MIN_LOG_NOISE, ExactGP, TrainReport, lbfgs_restarts
from .kernels import RBF, Constant, Kernel, Poly, Product, Semiparametric, Sum, _trainable

METHODS = ("titsias", "fitc")
DEFAULT_INDUCING = 500
# windows the hyperparameters are trained on at most (the posterior uses all): EMPS (24,841)
# trains on all of them; at 10^5 plant windows the L-BFGS runs on 30,000 (docs/decisions.md)
HYPER_POINTS = 30_000
WARM_POINTS = 500       # windows of the exact GP whose fit is the sparse fit's start
# the exact warm start's L-BFGS iterations at most (None, the default: the fit's own max_iter; it
# stops on its own after 34-85 on the scale table). 20 and 50 measured, off: where the warm start
# wins the ranking a shorter one costs the bound's fit more evaluations or a worse end (docs/
# decisions.md, "The exact warm start's iterations (session 17, warmcost)")
WARM_ITER = None
OPTIMISE_INDUCING = False   # `fit`'s default for optimise_inducing (measured on: docs/decisions.md)
# `fit`'s default for inducing_first: Z trained with the hyperparameters from the start (GPyTorch
# SGPR's schedule), then the hyperparameters alone at that Z (docs/decisions.md, session 10, sgprseed)
INDUCING_FIRST = False
WARM_BY_BOUND = True    # `_start_by_bound`: keep the warm start only where the bound prefers it
# `_start_by_bound`: L-BFGS iterations from each start before the bound ranks them (0: ranked
# where they start; docs/decisions.md, session 10, sgprseed)
START_PROBE = 0
# `_start_by_bound`: where the better start is within TRIVIAL_MARGIN of the all-noise model's bound
# (the trivial optimum: noise = var(y), the RBF off), rank the starts after this many iterations
# instead (0: off; docs/decisions.md, "A start at the trivial optimum (session 10, lead)")
TRIVIAL_PROBE = 20
TRIVIAL_MARGIN = 1e-3
CHUNK = 8192            # samples per column block of K_uf
RBF_OFF = 1e-12         # ``rbf_off``: the RBF's output variance, relative to the noise variance
# ``SparseGP.max_outputscale``'s default: s_f^2 <= cap x var(y); None: no cap (the default: with the
# Gram fallback the uncapped fit reaches the lower bound; docs/decisions.md, "The output-scale cap
# off again (session 9, lead)")
OUTPUTSCALE_CAP = None
# evaluations that fell back to the Gram route (`_small_bound`): "bound" (L-BFGS, the noise
# re-fit) and "posterior" (`_factor`); a count for the benches, never read by the library
GRAM_FALLBACKS = {"bound": 0, "posterior": 0, "direct": 0}
# a Gram route that stays chosen within one fit (`_Route`; docs/decisions.md, "A Gram route that
# stays chosen, and the fit's evaluations (session 15, gramstick)"): after GRAM_STICK fallbacks in
# a row the fit's bound evaluations go straight to the Gram route (K_uf K_fu, K_uf phi0, K_uf y
# not formed; counted in GRAM_FALLBACKS["direct"]), the Psi route tried again every GRAM_RETRY
# direct evaluations (0: never). GRAM_STICK 0 (the default: measured, off): the Psi route first
# at every evaluation.
GRAM_STICK = 0
GRAM_RETRY = 10
# `_GramSums`: L_uu^-1 Psi as T L_uu^T (O(m^3)) instead of V K_uf^T (O(n m^2)); the bound's value
# is unchanged, its gradient by the Gram route changes at rounding (docs/decisions.md, "Where a
# sparse fit's seconds go (session 16, fitcost)")
GRAM_M1_BY_T = False
# the sparse fit's L-BFGS-B stop on the relative reduction of -F/n per iteration (None: scipy's
# 2.2e-9; a looser one measured, off: it can stop at the trivial optimum's flat start)
FTOL = None
# the re-selection's run is kept only where its bound -F/n beats the first run's (else the first
# run's hyperparameters and windows come back), and it gets max(10, max_iter // RESELECT_SHARE)
# L-BFGS iterations (session 15: 20 of 200; 4, i.e. 50, before)
KEEP_BETTER_RUN = True
RESELECT_SHARE = 10
JITTER = 1e-6           # K_uu jitter, relative to s_f^2 (GPflow's default; raised tenfold on a failed Cholesky)
# how `fit` re-chooses the inducing windows at the trained hyperparameters: "kmeans++"
# (`select_inducing`) or "greedy-variance" (`greedy_variance`; docs/decisions.md, session 11,
# greedyz). The start's windows are k-means++ under either.
INDUCING_RULES = ("kmeans++", "greedy-variance")
INDUCING_RULE = "kmeans++"
# Lloyd steps of k-means after each of `fit`'s inducing choices (`lloyd_steps`; 0: the k-means++
# windows themselves; docs/decisions.md, "Where a sparse fit's seconds go (session 16, fitcost)")
LLOYD = 0
LLOYD_ON_WINDOWS = False    # `lloyd_steps(on_windows=)`: each centre the training window nearest its mean
GREEDY_TOL = JITTER     # `greedy_variance` stops where no window's residual exceeds this x s_f^2


# ----------------------------------------------------------------------------- PI features
class PrimalFeatures:
    """k_PI(a, b) = phi0(a)^T diag(g) phi0(b) for a sum of products of Poly and Constant kernels.

    A factor (x^T S x')^p contributes the monomials x_i1 ... x_ip (i1 <= ... <= ip) with weight
    multinomial(p; counts) prod sigma_ik; a product of factors the Kronecker product of theirs.
    """

    def __init__(self, terms: list[Kernel]):
        self.terms = []
        for k in terms:
            parts = list(k.parts) if isinstance(k, Product) else [k]
            polys, consts = [], []
            for p in parts:
                if isinstance(p, Poly):
                    if _trainable(p.inputs):
                        raise ModelError("the sparse engine needs fixed PI input maps (a trainable "
                                         "map inside a polynomial kernel cannot go to weight space)")
                    d, deg = p.inputs.out_dim, p.degree
                    combos = torch.tensor(list(itertools.combinations_with_replacement(range(d), deg)),
                                          dtype=torch.long).reshape(-1, deg)
                    counts = torch.zeros(len(combos), d, dtype=torch.float64)
                    counts.scatter_add_(1, combos, torch.ones(combos.shape, dtype=torch.float64))
                    log_mult = (math.lgamma(deg + 1)
                                - torch.lgamma(counts + 1).sum(1)).to(torch.float64)
                    polys.append((p, combos, counts, log_mult))
                elif isinstance(p, Constant):
                    consts.append(p)
                else:
                    raise ModelError(f"the sparse engine cannot put a {type(p).__name__} kernel "
                                     f"inside a product into weight space")
            self.terms.append((k, polys, consts))
        self.sizes = [int(np.prod([len(c) for _, c, _, _ in polys])) if polys else 1
                      for _, polys, _ in self.terms]
        self.p = int(sum(self.sizes))

    def features(self, X: torch.Tensor) -> torch.Tensor:
        """phi0(X) (n, p), independent of the hyperparameters."""
        out = []
        with torch.no_grad():
            for _, polys, _ in self.terms:
                f = torch.ones(X.shape[0], 1, dtype=X.dtype, device=X.device)
                for p, combos, _, _ in polys:
                    x = p.inputs(X)
                    m = x[:, combos.to(X.device)].prod(-1)            # (n, k)
                    f = (f[:, :, None] * m[:, None, :]).reshape(X.shape[0], -1)
                out.append(f)
        return torch.cat(out, 1) if out else torch.zeros(X.shape[0], 0, dtype=X.dtype,
                                                         device=X.device)

    def log_g(self) -> torch.Tensor:
        """log prior variances of the features (differentiable in the kernels' parameters)."""
        out = []
        for _, polys, consts in self.terms:
            lg = torch.zeros(1, dtype=torch.float64, device=self.device)
            for p, _, counts, log_mult in polys:
                lf = log_mult.to(p.log_sigma.device) + counts.to(p.log_sigma.device) @ p.log_sigma
                lg = (lg[:, None] + lf[None, :]).reshape(-1)
            for c in consts:
                lg = lg + c.log_c
            out.append(lg)
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64, device=self.device)

    @property
    def device(self):
        for k, _, _ in self.terms:
            for p in k.parameters():
                return p.device
        return torch.device("cpu")

    def full_weights(self, w: torch.Tensor) -> dict[int, torch.Tensor]:
        """Per term (by id of its kernel), w in CompiledMean's Kronecker basis of the unscaled
        factor features (each monomial's weight on its sorted-index entry)."""
        out, start = {}, 0
        for (k, polys, _), size in zip(self.terms, self.sizes):
            wt = w[start:start + size]
            start += size
            if not polys:
                out[id(k)] = wt.clone()
                continue
            flat = torch.zeros(1, dtype=torch.long)
            total = 1
            for p, combos, _, _ in polys:
                d = p.inputs.out_dim
                idx = torch.zeros(len(combos), dtype=torch.long)
                for t in range(combos.shape[1]):
                    idx = idx * d + combos[:, t]
                width = d ** combos.shape[1]
                flat = (flat[:, None] * width + idx[None, :]).reshape(-1)
                total *= width
            full = torch.zeros(total, dtype=torch.float64)
            full.index_add_(0, flat, wt.cpu())
            out[id(k)] = full
        return out


def numpy_map(imap, D: int):
    """(P, fn, scale) with imap(W) = fn(scale * W @ P) for a linear input map or a transform of
    one (numpy evaluation without torch's per-call overhead), else None."""
    from .gp import _NUMPY_FN
    from .kernels import Block, Concat, Difference, Projected, Transform
    from .physics import _Head

    def linear(m):
        if isinstance(m, Block):
            return True
        if isinstance(m, Concat):
            return all(linear(c) for c in m.parts)
        return isinstance(m, (Difference, Projected, _Head)) and linear(m.inner)
    eye = torch.eye(D, dtype=torch.float64)
    with torch.no_grad():
        if linear(imap):
            return imap(eye).numpy().copy(), None, 1.0
        if isinstance(imap, Transform) and imap.fn in _NUMPY_FN and linear(imap.inner):
            return imap.inner(eye).numpy().copy(), _NUMPY_FN[imap.fn], imap.scale
    return None


class NumpyFeatures:
    """a(W) = [sqrt(g) phi0(W), L_uu^-1 k_Z(W)] and k(W, W) - |L_uu^-1 k_Z(W)|^2 of a trained
    SparseGP in numpy (the per-sample features of the online form), when every input map is
    linear or a transform of a linear map; `None` from `build` otherwise."""

    @classmethod
    def build(cls, gp, Luu, sg):
        D = gp.X.shape[1]
        self = cls()
        self.terms = []
        for _, polys, _ in gp.primal.terms:
            factors = []
            for p, combos, _, _ in polys:
                m = numpy_map(p.inputs, D)
                if m is None:
                    return None
                factors.append((m, combos.numpy()))
            self.terms.append(factors)
        self.sg = sg.cpu().numpy()
        self.rbf = None
        if gp.rbf is not None:
            m = numpy_map(gp.rbf.inputs, D)
            if m is None or m[1] is not None:
                return None
            with torch.no_grad():
                inv_ls = (1.0 / gp.rbf.log_lengthscale.exp()).numpy()
                b = gp.rbf.inputs(gp.Z).numpy() * inv_ls
                s2f = float((2 * gp.rbf.log_outputscale).exp())
            self.rbf = (m[0] * inv_ls, b, (b * b).sum(1), math.log(s2f), s2f,
                        np.linalg.inv(Luu.cpu().numpy()))
        return self

    def __call__(self, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = W.shape[0]
        parts = []
        for factors in self.terms:
            f = np.ones((k, 1))
            for (P, fn, scale), combos in factors:
                x = W @ P
                if fn is not None:
                    x = fn(scale * x)
                mono = x[:, combos].prod(-1)
                f = (f[:, :, None] * mono[:, None, :]).reshape(k, -1)
            parts.append(f)
        out = [np.concatenate(parts, 1) * self.sg] if parts else [np.zeros((k, 0))]
        resid = np.zeros(k)
        if self.rbf is not None:
            Pr, b, bb, log_s2f, s2f, Luu_inv = self.rbf
            a = W @ Pr
            e = a @ b.T
            e -= 0.5 * (a * a).sum(1)[:, None]
            e -= 0.5 * bb[None, :]
            np.minimum(e, 0.0, out=e)
            V = np.exp(e + log_s2f) @ Luu_inv.T
            out.append(V)
            resid = np.maximum(s2f - (V * V).sum(1), 0.0)
        return np.concatenate(out, 1), resid


def split_kernel(kernel: Kernel) -> tuple[list[Kernel], RBF | None]:
    """(weight-space PI terms, the RBF part or None) of a pi / np / sp kernel."""
    def flat(k):
        return [q for part in k.parts for q in flat(part)] if isinstance(k, Sum) else [k]
    parts = flat(kernel)
    primal, rbfs = [], []
    for k in parts:
        (rbfs if isinstance(k, RBF) else primal).append(k)
    if len(rbfs) > 1:
        raise ModelError("the sparse engine takes at most one RBF part")
    return primal, (rbfs[0] if rbfs else None)


# ----------------------------------------------------------------------------- RBF cross kernel
def _rbf_cross(a: torch.Tensor, b: torch.Tensor, log_s2: float) -> torch.Tensor:
    """s2 exp(-|a_i - b_j|^2 / 2) for scaled features a (m, d), b (c, d)."""
    K = a @ b.T
    K.mul_(2.0).sub_((a * a).sum(1)[:, None]).sub_((b * b).sum(1)[None, :])
    return K.clamp_(max=0.0).mul_(0.5).add_(log_s2).exp_()


def select_inducing(kernel: RBF, X: torch.Tensor, m: int, seed: int = 0,
                    start: list[int] | tuple[int, ...] = ()) -> torch.Tensor:
    """Indices of m distinct training windows by k-means++ seeding (D^2 sampling) in the RBF's
    scaled features x / l: each next window is drawn with probability proportional to its
    squared distance from the nearest chosen one (seeded). O(n m d). `start`: windows already
    chosen (`greedy_variance`'s, where its residual vanished); the draw fills up to m from them.
    Measured against the
    alternatives (docs/decisions.md, ## sparse): a pivoted Cholesky at the start hyperparameters
    stopped at 113 windows on EMPS (the long start lengthscales make the RBF numerically
    low-rank), and farthest-point sampling picks the periphery of the data cloud (22-input
    synthetic Furuta windows, n = 10^4, m = 256: the fit ended at noise variance 1, test RMSE
    0.39 against GPyTorch's 0.041)."""
    n = X.shape[0]
    m = min(int(m), n)
    if len(start) >= m:
        return torch.tensor(list(start)[:m], dtype=torch.long)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        a = kernel._scaled(X)
        a = (a - a.mean(0)).cpu()
        pending = [int(v) for v in start] if len(start) else [int(rng.integers(n))]
        dist = torch.full((n,), math.inf, dtype=torch.float64)
        chosen = []
        for i in pending[:-1]:
            chosen.append(i)
            torch.minimum(dist, ((a - a[i]) ** 2).sum(1), out=dist)
        i = pending[-1]
        while len(chosen) < m:
            chosen.append(i)
            torch.minimum(dist, ((a - a[i]) ** 2).sum(1), out=dist)
            total = float(dist.sum())
            if not total > 0.0:                          # only duplicates (or NaN features) left
                break
            if math.isinf(total):                        # distances overflowed: the farthest
                i = int(torch.argmax(dist))
            else:
                i = int(np.searchsorted(np.cumsum(dist.numpy()), rng.uniform(0.0, total)))
                i = min(i, n - 1)
            if not dist[i] > 0.0:
                i = int(torch.argmax(dist))
    return torch.tensor(chosen, dtype=torch.long)


def lloyd_steps(kernel: RBF, X: torch.Tensor, idx: torch.Tensor, steps: int,
                on_windows: bool = False) -> torch.Tensor:
    """Inducing windows from the windows X[idx] by `steps` Lloyd iterations of k-means (Lloyd
    1982): each window goes to its nearest centre in the RBF's scaled features x / l, each centre
    becomes the mean of its windows in window space (the scaled feature's mean where the input map
    is linear; a centre with no windows stays); `on_windows`: then the training window nearest
    to that mean (a window another centre holds: the centre stays). O(steps n m d)."""
    with torch.no_grad():
        a = kernel._scaled(X)
        mu = a.mean(0)
        a = a - mu
        aa = (a * a).sum(1)
        Z = X[idx].clone()

        def nearest(c, rows):       # for each of `rows` (scaled, centred), its nearest centre
            cc = (c * c).sum(1)
            out = torch.empty(rows.shape[0], dtype=torch.long)
            for j0 in range(0, rows.shape[0], CHUNK):
                out[j0:j0 + CHUNK] = (cc[None, :] - 2.0 * rows[j0:j0 + CHUNK] @ c.T).argmin(1)
            return out
        held = idx.clone()
        for _ in range(int(steps)):
            near = nearest(kernel._scaled(Z) - mu, a)
            count = torch.bincount(near, minlength=Z.shape[0]).to(X.dtype)
            total = X.new_zeros(Z.shape).index_add_(0, near, X)
            keep = count > 0
            mean = Z.clone()
            mean[keep] = total[keep] / count[keep, None]
            if not on_windows:
                Z = mean
                continue
            snap = (aa[None, :] - 2.0 * (kernel._scaled(mean) - mu) @ a.T).argmin(1)
            for j in range(Z.shape[0]):
                i = int(snap[j])
                if i != int(held[j]) and not bool((held == i).any()):
                    held[j] = i
            Z = X[held].clone()
    return Z


def greedy_variance(kernel: RBF, X: torch.Tensor, m: int,
                    tol: float = GREEDY_TOL) -> tuple[torch.Tensor, torch.Tensor]:
    """(indices, residual) of up to m windows by greedy conditional variance (Burt, Rasmussen &
    van der Wilk 2020, JMLR, Algorithm 1; a pivoted Cholesky of K_ff): each next window is the
    argmax (ties: the lowest index) of the Nystrom residual r = diag(K_ff - K_fu K_uu^-1 K_uf),
    the summand of the Titsias trace term tr(K_ff - Q_ff) / (2 s^2). With L the rows of the
    partial Cholesky, l_j = (k(X, x_i) - L^T L[:, i]) / sqrt(r_i) and r -= l_j^2. Stops early
    where max r <= tol s_f^2 (a window that adds less than K_uu's jitter; `choose_inducing` then
    fills up to m by k-means++). The residual (n,) is in units of s_f^2, at the chosen set.
    O(n m^2)."""
    n = X.shape[0]
    m = min(int(m), n)
    with torch.no_grad():
        a = kernel._scaled(X)
        a = a - a.mean(0)
        L = a.new_zeros(m, n)
        r = a.new_ones(n)
        chosen = []
        for j in range(m):
            i = int(torch.argmax(r))
            if not float(r[i]) > tol:
                break
            chosen.append(i)
            row = _rbf_cross(a[i:i + 1], a, 0.0)[0]
            row -= L[:j].T @ L[:j, i]
            row /= math.sqrt(float(r[i]))
            L[j] = row
            r -= row * row
            r.clamp_(min=0.0)
            r[i] = 0.0
    return torch.tensor(chosen, dtype=torch.long), r


def _check_rule(rule: str) -> None:
    if rule not in INDUCING_RULES:
        raise ModelError(f"the inducing rule must be one of {', '.join(INDUCING_RULES)}, "
                         f"got {rule!r}")


# ----------------------------------------------------------------------------- the sparse GP
class SparseGP(ExactGP):
    """Sparse SP GP (see the module doc): `fit`, `predict`, `nll`, `nll_and_grad`."""

    _route = None       # the bound's route during `fit` (`_Route`), None outside a fit

    def __init__(self, kernel: Kernel, m: int = DEFAULT_INDUCING, noise_var: float = 0.01,
                 center: bool = True, method: str = "titsias"):
        super().__init__(kernel, noise_var=noise_var, center=center)
        if method not in METHODS:
            raise ModelError(f"sparse method must be one of {', '.join(METHODS)}, got {method!r}")
        if int(m) < 1:
            raise ModelError(f"the number of inducing points must be >= 1, got {m}")
        self.m, self.method = int(m), method
        self.max_outputscale = OUTPUTSCALE_CAP
        primal_terms, rbf = split_kernel(kernel)
        object.__setattr__(self, "rbf", rbf)        # a view into self.kernel, not a submodule
        self.primal = PrimalFeatures(primal_terms)
        self.register_buffer("Z", torch.zeros(0, 0, dtype=torch.float64))
        self._stats = None      # data sums that do not depend on the hyperparameters

    # ------------------------------------------------------------------ data
    def set_data(self, X, y) -> None:
        device = self.log_noise.device
        super().set_data(torch.as_tensor(X, dtype=torch.float64).to(device),
                         torch.as_tensor(y, dtype=torch.float64).to(device))
        self._stats = None

    def _restrict(self, idx: torch.Tensor) -> None:
        super()._restrict(idx)
        self._stats = None

    def set_inducing(self, Z) -> None:
        self.Z = torch.as_tensor(Z, dtype=torch.float64, device=self.X.device)
        self._cache = None

    def _point(self) -> tuple:
        """Where the fit stands: (the hyperparameter vector, a copy; the inducing windows)."""
        return self._vector(), self.Z

    def _restore(self, point: tuple) -> None:
        """Back to a `_point`."""
        self._assign(point[0])
        self.set_inducing(point[1])

    def choose_inducing(self, seed: int = 0, rule: str = "kmeans++", lloyd: int = 0) -> None:
        """m training windows as the inducing windows, by `rule` (``INDUCING_RULES``):
        "kmeans++" (`select_inducing`) or "greedy-variance" (`greedy_variance`, filled up to m by
        k-means++ where its residual vanishes; ``greedy_picks``: how many it chose); then
        `lloyd` Lloyd steps of k-means from them (`lloyd_steps`)."""
        _check_rule(rule)
        if self.rbf is None:
            self.Z = self.X[:0]
            return
        if rule == "greedy-variance":
            idx, _ = greedy_variance(self.rbf, self.X, self.m)
            self.greedy_picks = len(idx)
            idx = select_inducing(self.rbf, self.X, self.m, seed, start=idx.tolist())   # fills up to m
        else:
            idx = select_inducing(self.rbf, self.X, self.m, seed)
        self.set_inducing(lloyd_steps(self.rbf, self.X, idx, lloyd, LLOYD_ON_WINDOWS) if lloyd
                          else self.X[idx])

    def fixed_stats(self) -> dict:
        """phi0 (n, p), phi0^T phi0, phi0^T y, y^T y: computed once per data set."""
        if self._stats is None:
            Phi = self.primal.features(self.X)
            self._stats = {"Phi": Phi, "PtP": Phi.T @ Phi, "Pty": Phi.T @ self.y,
                           "yy": float(self.y @ self.y), "n": self.X.shape[0]}
        return self._stats

    # ------------------------------------------------------------------ the bound
    def _kuu(self, Z) -> tuple[torch.Tensor, torch.Tensor]:
        """(K_uu + jitter, its Cholesky factor), differentiable."""
        Kuu = self.rbf(Z, Z)
        s2f = (2 * self.rbf.log_outputscale).exp()
        eye = torch.eye(Z.shape[0], dtype=torch.float64, device=Z.device)
        jitter = JITTER
        while True:
            L, info = torch.linalg.cholesky_ex(Kuu + jitter * s2f * eye)
            if int(info) == 0:
                return Kuu, L
            jitter *= 10.0
            if jitter > 1e-2:
                raise np.linalg.LinAlgError("K_uu is not positive definite even with jitter")

    def _small_bound(self, n, yy, PtP, Pty, Psi, Xi, b, tr_kff, with_factors=False, gram=None,
                     route=None, direct=False):
        """-F (not per point) from the sums; every argument may carry autograd. Where B's
        Cholesky fails or a term comes out negative (T = L_uu^-1 Psi L_uu^-T indefinite by
        rounding) and `gram` (a `_GramSums`) is given, once more by the Gram route (counted in
        GRAM_FALLBACKS). `direct` (with `gram`): the Gram route only (Psi, Xi, b are then
        only the leaves of the gradient, their values unused); `route` (`_Route`) is told
        whether a Psi-first evaluation fell back."""
        if direct and gram is not None:
            GRAM_FALLBACKS["direct"] += 1
            return self._small_bound_at(n, yy, PtP, Pty, Psi, Xi, b, tr_kff, with_factors,
                                        gram=gram)
        try:
            value = self._small_bound_at(n, yy, PtP, Pty, Psi, Xi, b, tr_kff, with_factors)
        except (RuntimeError, np.linalg.LinAlgError):
            if gram is None:
                raise
        else:
            if route is not None:
                route.record(False)
            return value
        GRAM_FALLBACKS["posterior" if with_factors else "bound"] += 1
        if route is not None:
            route.record(True)
        return self._small_bound_at(n, yy, PtP, Pty, Psi, Xi, b, tr_kff, with_factors, gram=gram)

    def _small_bound_at(self, n, yy, PtP, Pty, Psi, Xi, b, tr_kff, with_factors=False, gram=None):
        """`_small_bound`'s algebra; with `gram` the values of L_uu^-1 Xi, L_uu^-1 Psi L_uu^-T and
        L_uu^-1 b are the Gram route's (B = I + R R^T / s^2, R = [sqrt(g) phi0^T; V], PSD by
        construction), their gradients the same functions' (`_Solved`)."""
        s2 = self.log_noise.exp()
        lg = self.primal.log_g()
        sg = (0.5 * lg).exp()
        p = PtP.shape[0]
        if self.rbf is not None:
            _, Luu = self._kuu(self.Z)
            m = Luu.shape[0]
            if gram is None:
                Wx = torch.linalg.solve_triangular(Luu, Xi, upper=False) * sg[None, :]    # (m, p)
                T = torch.linalg.solve_triangular(Luu, Psi, upper=False)
                T = torch.linalg.solve_triangular(Luu, T.mT, upper=False)             # Luu^-1 Psi Luu^-T
                bu = torch.linalg.solve_triangular(Luu, b[:, None], upper=False)[:, 0]
            else:           # the same functions of (Luu, Psi, Xi, b), valued by V = Luu^-1 K_uf
                M1, Tv, Wv, bv = gram.values(Luu.detach())
                Wx = _Solved.apply(Luu, Xi, Wv) * sg[None, :]
                T = _Solved.apply(Luu, _Solved.apply(Luu, Psi, M1).mT, Tv)
                bu = _Solved.apply(Luu, b[:, None], bv[:, None])[:, 0]
            T = 0.5 * (T + T.mT)
        else:
            Luu, m = None, 0
        top = sg[:, None] * PtP * sg[None, :]
        if m:
            Bm = torch.cat([torch.cat([top, Wx.mT], 1), torch.cat([Wx, T], 1)], 0)
            rhs = torch.cat([sg * Pty, bu])
        else:
            Bm, rhs = top, sg * Pty
        eye = torch.eye(p + m, dtype=torch.float64, device=PtP.device)
        if with_factors:
            LB = torch.linalg.cholesky(eye + Bm / s2)
            c = torch.linalg.solve_triangular(LB, (rhs / s2)[:, None], upper=False)[:, 0]
            half_logdet, half_quad = LB.diagonal().log().sum(), 0.5 * (c @ c)
        else:
            half_logdet, half_quad = _LogdetQuad.apply(eye + Bm / s2, rhs / s2)
        quad = 0.5 * yy / s2 - half_quad
        value = 0.5 * n * torch.log(2 * math.pi * s2) + half_logdet + quad
        trace = 0.0
        if m and self.method == "titsias":
            trace = 0.5 * (tr_kff - T.diagonal().sum()) / s2
            value = value + trace
        if with_factors:
            return value, (LB, Luu, sg, c)
        _check_bound_terms(half_logdet, quad, 0.5 * yy / s2, trace, 0.5 * tr_kff / s2)
        return value

    def _sums(self, fx, fz, log_s2f, Phi, y, sums: bool = True):
        """K_uf (m, n) and the sums K_uf K_fu, K_uf phi0, K_uf y, column block by block (with
        `sums` off, zeros of their shapes: the Gram route's leaves, `_Route`)."""
        n = fx.shape[0]
        c0 = fx.mean(0)
        a, bx = fz - c0, fx - c0
        Kuf = torch.empty(fz.shape[0], n, dtype=torch.float64, device=fx.device)
        for j0 in range(0, n, CHUNK):
            Kuf[:, j0:j0 + CHUNK] = _rbf_cross(a, bx[j0:j0 + CHUNK], log_s2f)
        if not sums:
            m = Kuf.shape[0]
            return Kuf, Kuf.new_zeros(m, m), Kuf.new_zeros(m, Phi.shape[1]), Kuf.new_zeros(m), a, bx
        Psi = Kuf @ Kuf.T
        Xi = Kuf @ Phi
        b = Kuf @ y
        return Kuf, Psi, Xi, b, a, bx

    def nll_and_grad(self, buffer=None) -> torch.Tensor:
        """-F / n with its gradient added to each parameter's `.grad` (module doc, two stages)."""
        if self.method == "fitc" or self.rbf is None:
            value = self.nll()
            value.backward()
            return value.detach()
        st = self.fixed_stats()
        n, Phi, y = st["n"], st["Phi"], self.y
        r = self.rbf
        ell = r.log_lengthscale.detach().exp()
        log_s2f = float(2 * r.log_outputscale.detach())
        trainable_x = _trainable(r.inputs)
        with torch.enable_grad() if trainable_x else torch.no_grad():
            fx_graph = r.inputs(self.X)
        fx = fx_graph.detach() / ell
        route = self._route
        direct = route is not None and route.direct()
        with torch.no_grad():
            fz = r.inputs(self.Z) / ell
            Kuf, Psi, Xi, b, a, bx = self._sums(fx, fz, log_s2f, Phi, y, sums=not direct)
        leaves = [t.clone().requires_grad_(True) for t in (Psi, Xi, b)]
        tr_kff = n * (2 * r.log_outputscale).exp()
        with torch.enable_grad():
            value = self._small_bound(n, st["yy"], st["PtP"], st["Pty"], *leaves, tr_kff,
                                      gram=_GramSums(Kuf, Phi, y), route=route,
                                      direct=direct) / n
            value.backward()
        Gpsi, Gxi, gb = (t.grad for t in leaves)
        with torch.no_grad():
            Gs = Gpsi + Gpsi.T
            d = fx.shape[1]
            g_ell = torch.zeros(d, dtype=torch.float64, device=fx.device)
            g_s = 0.0
            dA = torch.zeros_like(a)
            dB = torch.zeros_like(bx) if trainable_x else None
            right = torch.cat([bx, bx * bx, torch.ones_like(bx[:, :1])], 1)
            for j0 in range(0, n, CHUNK):
                j1 = min(n, j0 + CHUNK)
                K = Kuf[:, j0:j1]
                H = Gs @ K
                H.addmm_(Gxi, Phi[j0:j1].T).addr_(gb, y[j0:j1]).mul_(K)   # dF/dK_uf * K_uf
                P = H @ right[j0:j1]                                         # [H b, H b^2, H 1]
                Hb, Hb2, h1 = P[:, :d], P[:, d:2 * d], P[:, 2 * d]
                g_ell += (a * (a * h1[:, None] - 2.0 * Hb)).sum(0) + Hb2.sum(0)
                g_s += 2.0 * float(h1.sum())
                dA += Hb - h1[:, None] * a
                if dB is not None:
                    Q = H.T @ torch.cat([a, torch.ones_like(a[:, :1])], 1)
                    dB[j0:j1] = Q[:, :d] - Q[:, d:] * bx[j0:j1]
        _add_grad(r.log_lengthscale, g_ell)
        _add_grad(r.log_outputscale, torch.tensor(g_s, dtype=torch.float64, device=fx.device))
        # chain through the input maps: d/dfeature = d/dscaled / ell (Z and, if trainable, X)
        if trainable_x or self.Z.requires_grad:      # Z itself when optimised (`fit`)
            with torch.enable_grad():
                fzg = r.inputs(self.Z)
                fzg.backward(dA / ell)
                if dB is not None:
                    fx_graph.backward(dB / ell)
        return value.detach()

    def nll(self) -> torch.Tensor:
        """-F / n by plain autograd over the dense sums (reference for tests; FITC's route)."""
        st = self.fixed_stats()
        n, Phi, y = st["n"], st["Phi"], self.y
        if self.rbf is None:
            return self._small_bound(n, st["yy"], st["PtP"], st["Pty"], None, None, None, 0.0) / n
        Kuf = self.rbf(self.Z, self.X)
        if self.method == "titsias":
            tr_kff = n * (2 * self.rbf.log_outputscale).exp()
            return self._small_bound(n, st["yy"], st["PtP"], st["Pty"], Kuf @ Kuf.T, Kuf @ Phi,
                                     Kuf @ y, tr_kff) / n
        # FITC: Lambda_i = k_ii - q_ii + s^2; rows weighted by Lambda^-1/2, then the same algebra
        _, Luu = self._kuu(self.Z)
        V = torch.linalg.solve_triangular(Luu, Kuf, upper=False)
        lam = (2 * self.rbf.log_outputscale).exp() - (V * V).sum(0) + self.log_noise.exp()
        s2 = self.log_noise.exp()
        w = (s2 / lam)                                          # rescale to reuse _small_bound
        Kw, Pw, yw = Kuf * w.sqrt(), Phi * w.sqrt()[:, None], y * w.sqrt()
        value = self._small_bound(n, yw @ yw, Pw.T @ Pw, Pw.T @ yw, Kw @ Kw.T, Kw @ Pw, Kw @ yw, 0.0)
        return (value + 0.5 * torch.log(lam / s2).sum()) / n

    # ------------------------------------------------------------------ training
    def fit(self, X, y, *, max_iter: int = 200, restarts: int = 0, seed: int = 0,
            init: bool = True, progress: Callable[[int, float], None] | None = None,
            reselect: bool = True, device: str = "cpu",
            hyper_points: int | None = HYPER_POINTS,
            optimise_inducing: bool | None = None,
            inducing_first: bool | None = None,
            inducing_rule: str | None = None) -> TrainReport:
        """L-BFGS-B on -F/n (module doc). A Semiparametric kernel is trained physics first, as
        the exact GP is (`ExactGP.physics_first`): the PI part alone (exact in weight space),
        then the RBF part and the noise with the PI hyperparameters held. Then: the exact warm
        start (`_warm_start`) or the data-based start, whichever the bound prefers with the
        inducing windows chosen there and the noise re-fitted (`_start_by_bound`,
        `_refit_noise`), L-BFGS (the RBF output scale capped: `_cap_outputscale`); with `reselect` the windows are chosen once more
        at the trained hyperparameters and a short warm-started second run follows (kept where
        its bound is the better: ``KEEP_BETTER_RUN``, ``RESELECT_SHARE``), which with
        `optimise_inducing` also moves Z by the bound's gradient (a full-length run; off by
        default: docs/decisions.md). `device`: train there (e.g. "cuda"), then return to the CPU.
        `hyper_points`: above this many windows the hyperparameters and inducing windows are
        trained on that many evenly spread ones, and the posterior is then computed from every
        window (one O(n (m^2 + m p + p^2)) pass; the map-reduce of dfsb.distributed).
        `inducing_first` (default ``INDUCING_FIRST``): after the start, L-BFGS on the bound over
        the hyperparameters and Z together (as GPyTorch's SGPR trains), then over the
        hyperparameters alone at that Z, with no re-selection. `inducing_rule` (default
        ``INDUCING_RULE``): how the re-selection chooses (`choose_inducing`)."""
        if inducing_rule is None:
            inducing_rule = INDUCING_RULE
        _check_rule(inducing_rule)
        if optimise_inducing is None:
            optimise_inducing = OPTIMISE_INDUCING
        if inducing_first is None:
            inducing_first = INDUCING_FIRST
        if device != "cpu":
            self.to(device)
            try:
                return self.fit(X, y, max_iter=max_iter, restarts=restarts, seed=seed, init=init,
                                progress=progress, reselect=reselect, device="cpu",
                                hyper_points=hyper_points, optimise_inducing=optimise_inducing,
                                inducing_first=inducing_first, inducing_rule=inducing_rule)
            finally:
                self.to("cpu")
                self._stats = self._cache = None
        self._route = _Route(GRAM_STICK, GRAM_RETRY)
        try:
            return self._fit_here(X, y, max_iter, restarts, seed, init, progress, reselect,
                                  hyper_points, optimise_inducing, inducing_first, inducing_rule)
        finally:
            self._route = None

    def _fit_here(self, X, y, max_iter, restarts, seed, init, progress, reselect, hyper_points,
                  optimise_inducing, inducing_first, inducing_rule) -> TrainReport:
        """`fit` on this device, the bound's route held for the fit (`_Route`)."""
        X = torch.as_tensor(X, dtype=torch.float64)
        y = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        subset = hyper_points is not None and X.shape[0] > int(hyper_points)
        if subset:
            from .data import _even_indices
            idx = torch.from_numpy(_even_indices(X.shape[0], int(hyper_points)))
            self.set_data(X[idx], y[idx])
        else:
            self.set_data(X, y)
        t0 = time.perf_counter()
        self._held = ()
        first = None
        if init:
            self.kernel.init_from_data(self.X)
            with torch.no_grad():
                self.log_noise.fill_(math.log(0.01))
            if (isinstance(self.kernel, Semiparametric) and self.physics_first
                    and self.rbf is not None):
                first = self._fit_physics_first(max_iter, restarts, seed, progress)
                self._held = tuple(f"kernel.parts.0.{n}"
                                   for n, _ in self.kernel.physics.named_parameters())
            self._start_by_bound(max_iter, seed)
        else:
            self.choose_inducing(seed)
        partial = self.rbf is not None and self.Z.shape[0] < self.X.shape[0]
        joint = None
        if inducing_first and partial:
            joint = self._minimise(max_iter, 0, seed, progress, with_z=True)
        report = self._minimise(max_iter, restarts, seed, progress)
        if joint is not None:
            report.evaluations += joint.evaluations
        elif reselect and partial:
            kept = self._point()
            self.choose_inducing(seed, inducing_rule, lloyd=LLOYD)
            if optimise_inducing:
                second = self._minimise(max_iter, 0, seed, progress, with_z=True)
            else:
                second = self._minimise(max(10, max_iter // RESELECT_SHARE), 0, seed, progress)
            if not math.isfinite(second.nll) or (KEEP_BETTER_RUN and second.nll > report.nll):
                self._restore(kept)     # no evaluation at the re-chosen windows stood (or worse)
                second.nll = report.nll
            report = TrainReport(nll=second.nll, evaluations=report.evaluations + second.evaluations,
                                 seconds=0.0, restarts=report.restarts, message=second.message)
        if first is not None:
            report.evaluations += first.evaluations
        if subset:        # every window, with the subset's standardisation and hyperparameters
            device = self.log_noise.device
            self.X = X.to(device)
            self.y = self.standardise(self.X, y.to(device))
            self._stats = self._cache = None
            self._factor()
        report.seconds = time.perf_counter() - t0
        return report

    def _fit_physics_first(self, max_iter, restarts, seed, progress) -> TrainReport:
        """Stage 1 of a semiparametric fit, the exact GP's policy (`ExactGP.physics_first`): the
        physics kernel alone, exact in weight space on the same windows and scaling; the RBF
        then starts at the size of what it leaves (output scale = the residual noise std) and
        the physics hyperparameters are held (`_held`) through the warm start and the bound."""
        physics = SparseGP(self.kernel.physics, m=self.m, center=self.center)
        y = self.y * self.y_scale + self.y_mean
        report = physics.fit(self.X, y, max_iter=max_iter, restarts=restarts, seed=seed,
                             progress=progress, hyper_points=None)
        with torch.no_grad():
            self.log_noise.copy_(physics.log_noise)
            self.rbf.log_outputscale.fill_(0.5 * float(physics.log_noise))
        self.pi_log_noise = float(physics.log_noise.detach())   # the PI part's own fit (``rbf_off``)
        self._stats = self._cache = None
        return report

    @torch.no_grad()
    def rbf_off(self) -> "SparseGP":
        """A copy whose RBF part is switched off: output scale RBF_OFF x the noise variance (so
        the posterior is the PI part's, to rounding) and, after a physics-first fit, the PI
        stage's own noise: the PI model inside this SP (``DynamicsModel.guard_rbf``). Same
        structure, so prediction, rollouts, control and the model file need nothing new."""
        off = copy.deepcopy(self)
        if off.rbf is None:
            return off
        if math.isfinite(getattr(self, "pi_log_noise", math.nan)):
            off.log_noise.fill_(self.pi_log_noise)
        off.rbf.log_outputscale.fill_(0.5 * (float(off.log_noise) + math.log(RBF_OFF)))
        off._cache = None
        return off

    def _start_by_bound(self, max_iter: int, seed: int) -> None:
        """The exact warm start (`_warm_start`) or the data-based start, whichever gives the lower
        bound -F/n after the inducing windows are chosen there and the noise is re-fitted
        (`_refit_noise`); with ``WARM_BY_BOUND`` off, the warm start always. Why: on 22-input
        windows of a near-linear target the exact GP on 500 windows ends at the trivial optimum
        (noise variance 1, the RBF off) and the sparse fit stays there (docs/decisions.md).
        With ``START_PROBE`` > 0 the bound ranks each start after that many L-BFGS iterations
        from it, and the fit goes on from the winner's start point (the trivial optimum can win by
        1e-4 at the start point and lose by 0.8 after 20 iterations: bench seed 4, m = 128).
        Where the probe is off and the better start's bound is within ``TRIVIAL_MARGIN`` of the
        all-noise model's (`_all_noise_bound`: the winner explains nothing, so the ranking at the
        start points says nothing), ``TRIVIAL_PROBE`` iterations rank them instead."""
        start = self._vector()
        self._warm_start(max_iter, seed)
        self.choose_inducing(seed, lloyd=LLOYD)
        warm = self._refit_noise()
        if not WARM_BY_BOUND or warm is None:
            return
        warm_at = self._point()
        self._assign(start)
        self.choose_inducing(seed, lloyd=LLOYD)
        data = self._refit_noise()
        if data is None:
            self._restore(warm_at)
            return
        data_at = self._point()
        probe = START_PROBE
        if not probe and min(warm, data) >= self._all_noise_bound() - TRIVIAL_MARGIN:
            probe = TRIVIAL_PROBE
        if probe:
            data = self._probe(probe)
            self._restore(warm_at)
            warm = self._probe(probe)
        self._restore(data_at if data < warm else warm_at)

    def _probe(self, iterations: int) -> float:
        """-F/n after `iterations` L-BFGS iterations from here (the hyperparameters are left
        where the probe ended)."""
        return self._minimise(iterations, 0, 0, None).nll

    def _all_noise_bound(self) -> float:
        """-F/n of the trivial optimum, every target noise: (log(2 pi v) + 1) / 2, v = mean y^2
        of the (standardised) targets."""
        return 0.5 * (math.log(2 * math.pi * float((self.y ** 2).mean())) + 1.0)

    @torch.no_grad()
    def _refit_noise(self) -> float | None:
        """The noise variance that minimises the bound at the current kernel and inducing windows
        (1-D, bounded; the sums do not depend on it, so each step costs only the small algebra).
        The warm start's exact GP on 500 spread windows can end at a noise far below what m
        inducing windows explain, and the trace term tr(K_ff - Q) / s^2 then makes L-BFGS switch
        the RBF off (docs/decisions.md, ## Sparse on EMPS (session 4)). Returns the bound -F/n
        there (None where the noise is held or there is no RBF)."""
        if self.rbf is None or "log_noise" in self._held:
            return None
        from scipy.optimize import minimize_scalar
        st = self.fixed_stats()
        r = self.rbf
        ell = r.log_lengthscale.exp()
        log_s2f = float(2 * r.log_outputscale)
        Kuf, Psi, Xi, b, _, _ = self._sums(r.inputs(self.X) / ell, r.inputs(self.Z) / ell,
                                           log_s2f, st["Phi"], self.y)
        gram = _GramSums(Kuf, st["Phi"], self.y)
        tr = st["n"] * math.exp(log_s2f)

        route = self._route

        def bound(v):
            self.log_noise.fill_(float(v))
            try:
                return float(self._small_bound(st["n"], st["yy"], st["PtP"], st["Pty"], Psi, Xi,
                                               b, tr, gram=gram, route=route,
                                               direct=route is not None and route.direct())) / st["n"]
            except (RuntimeError, np.linalg.LinAlgError):
                return math.inf
        start = float(self.log_noise)
        res = minimize_scalar(bound, bounds=(MIN_LOG_NOISE, max(start, 0.0) + 2.0),
                              method="bounded", options={"xatol": 1e-3})
        at_start = bound(start)
        best, value = ((float(res.x), float(res.fun)) if math.isfinite(res.fun) and res.fun < at_start
                       else (start, at_start))
        self.log_noise.fill_(best)
        self._cache = None
        return value if math.isfinite(value) else None

    def _bounds(self):
        """ExactGP's boxes, zero-width on the held (physics) hyperparameters, the RBF's output
        scale capped (`_cap_outputscale`)."""
        return self._cap_outputscale(self, _hold(self, getattr(self, "_held", ())))

    def _cap_outputscale(self, gp, bounds, units: float = 1.0):
        """`bounds` of `gp` (this model or its warm start) with the RBF's output variance at most
        ``max_outputscale`` x the targets' variance: s_f^2 <= c var(y), i.e. log s_f <= log(c) / 2
        in standardised units (None: unchanged; ``units``: var(y) of `gp`'s units in ours)."""
        cap = getattr(self, "max_outputscale", None)
        if cap is None or self.rbf is None:
            return bounds
        top = 0.5 * math.log(cap / units)
        out = []
        for p in gp.parameters():
            for _ in range(p.numel()):
                lo, hi = bounds[len(out)]
                if p is self.rbf.log_outputscale:
                    hi = top if hi is None else min(hi, top)
                    lo = hi if lo is not None and lo > hi else lo
                out.append((lo, hi))
        return out

    def _warm_start(self, max_iter: int, seed: int) -> None:
        """Start hyperparameters from an exact GP on WARM_POINTS evenly spread windows.

        From the data-based start the bound's trace term can dominate when m inducing windows
        cover the inputs poorly, and L-BFGS then switches the RBF part off (noise variance 1:
        sklearn's check_regressors_train, 200 points in 10-D, m = 32: R^2 0.00002 without, the
        exact GP's 0.80 with; docs/decisions.md). The exact subset fit costs O(500^3) per step;
        its L-BFGS runs at most ``WARM_ITER`` iterations (None: `max_iter`).
        """
        n = self.X.shape[0]
        if self.rbf is None or n <= self.m:
            return
        from .data import _even_indices
        idx = torch.from_numpy(_even_indices(n, min(n, WARM_POINTS))).to(self.X.device)
        exact = ExactGP(self.kernel, center=self.center).to(self.log_noise.device)
        y = self.y * self.y_scale + self.y_mean
        exact.set_data(self.X[idx], y[idx])
        ratio = float(exact.y_scale / self.y_scale) ** 2     # its standardised units to ours
        with torch.no_grad():       # the noise (held or not) starts from ours, in its units
            exact.log_noise.fill_(float(self.log_noise) - math.log(ratio))
        bounds = self._cap_outputscale(exact, _hold(exact, self._held), ratio)
        buffer = torch.empty(len(idx), len(idx), dtype=torch.float64)
        try:
            lbfgs_restarts(exact, lambda: exact.nll_and_grad(buffer), exact._vector(), bounds,
                           max_iter=max_iter if WARM_ITER is None else min(max_iter, WARM_ITER),
                           restarts=0, seed=seed)
        except (np.linalg.LinAlgError, RuntimeError):
            return
        with torch.no_grad():
            self.log_noise.fill_(max(math.log(exact.noise_var * ratio), math.log(1e-6)))

    def _minimise(self, max_iter, restarts, seed, progress, with_z: bool = False) -> TrainReport:
        if with_z:      # the inducing windows join the hyperparameters (_WithInducing)
            joint = _WithInducing(self)
            try:
                nll, evaluations, finals, message = lbfgs_restarts(
                    joint, self.nll_and_grad, joint._vector(), joint._bounds(), max_iter=max_iter,
                    restarts=restarts, seed=seed, progress=progress, what="bound", ftol=FTOL)
            finally:
                joint.release()
        else:
            nll, evaluations, finals, message = lbfgs_restarts(
                self, self.nll_and_grad, self._vector(), self._bounds(), max_iter=max_iter,
                restarts=restarts, seed=seed, progress=progress, what="bound", ftol=FTOL)
        return TrainReport(nll=nll, evaluations=evaluations, seconds=0.0, restarts=finals,
                           message=message)

    # ------------------------------------------------------------------ prediction
    @torch.no_grad()
    def _factor(self):
        """Cached (LB, Luu, sqrt g, w_PI, w_Z) of the trained model (module doc)."""
        if self._cache is None:
            st = self.fixed_stats()
            n, Phi, y = st["n"], st["Phi"], self.y
            if self.rbf is not None:
                r = self.rbf
                ell = r.log_lengthscale.exp()
                Kuf, Psi, Xi, b, _, _ = self._sums(r.inputs(self.X) / ell, r.inputs(self.Z) / ell,
                                                   float(2 * r.log_outputscale), Phi, y)
            else:
                Kuf = Psi = Xi = b = None
            if self.method == "fitc" and self.rbf is not None:
                _, Luu = self._kuu(self.Z)
                V = torch.linalg.solve_triangular(Luu, self.rbf(self.Z, self.X), upper=False)
                lam = float((2 * self.rbf.log_outputscale).exp()) - (V * V).sum(0) + self.noise_var
                w = (self.noise_var / lam).sqrt()
                Kw = self.rbf(self.Z, self.X) * w
                Pw, yw = Phi * w[:, None], y * w
                _, (LB, Luu, sg, c) = self._small_bound(n, yw @ yw, Pw.T @ Pw, Pw.T @ yw, Kw @ Kw.T,
                                                        Kw @ Pw, Kw @ yw, 0.0, with_factors=True)
                self._cache = self._weights(LB, Luu, sg, c)
            else:
                self._cache = self.posterior({"n": n, "yy": st["yy"], "PtP": st["PtP"],
                                              "Pty": st["Pty"], "Psi": Psi, "Xi": Xi, "b": b},
                                             gram=None if Kuf is None else _GramSums(Kuf, Phi, y))
        return self._cache

    @torch.no_grad()
    def posterior(self, sums: dict, gram=None):
        """(LB, Luu, sqrt g, w_PI, w_Z) from the sums over samples (Titsias; dfsb.distributed);
        `gram` (`_GramSums`, needs K_uf): the Gram route where B's Cholesky fails."""
        tr = sums["n"] * float((2 * self.rbf.log_outputscale).exp()) if self.rbf is not None else 0.0
        _, (LB, Luu, sg, c) = self._small_bound(sums["n"], sums["yy"], sums["PtP"], sums["Pty"],
                                                sums.get("Psi"), sums.get("Xi"), sums.get("b"), tr,
                                                with_factors=True, gram=gram)
        return self._weights(LB, Luu, sg, c)

    @staticmethod
    def _weights(LB, Luu, sg, c):
        v = torch.linalg.solve_triangular(LB.mT, c[:, None], upper=True)[:, 0]
        p = sg.shape[0]
        w_pi = sg * v[:p]
        w_z = (torch.linalg.solve_triangular(Luu.mT, v[p:, None], upper=True)[:, 0]
               if Luu is not None else v[p:])
        return (LB, Luu, sg, w_pi, w_z)

    def weight_space(self) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """(Z, w_Z, PI weights per term in CompiledMean's basis): mean = phi^T w_PI + k(x, Z) w_Z
        in standardised units (CompiledMean scales and offsets)."""
        _, _, _, w_pi, w_z = self._factor()
        return self.Z, w_z, self.primal.full_weights(w_pi)

    def _predict(self, Xs, *, with_var: bool = True):
        """Posterior mean and latent variance of f at Xs in target units (module doc)."""
        Xs = torch.as_tensor(Xs, dtype=torch.float64, device=self.X.device)
        means, variances = [], []
        with torch.no_grad():
            LB, Luu, sg, w_pi, w_z = self._factor()
            for chunk in torch.split(Xs, CHUNK):
                phi = self.primal.features(chunk)
                mean = phi @ w_pi
                if self.rbf is not None:
                    Kzs = self.rbf(self.Z, chunk)
                    mean = mean + Kzs.T @ w_z
                means.append(mean * self.y_scale + self.y_mean + self.prior_mean(chunk))
                if with_var:
                    parts = [sg[:, None] * phi.T]
                    var = torch.zeros(chunk.shape[0], dtype=torch.float64, device=Xs.device)
                    if self.rbf is not None:
                        Vu = torch.linalg.solve_triangular(Luu, Kzs, upper=False)
                        parts.append(Vu)
                        var = self.rbf.diag(chunk) - (Vu * Vu).sum(0)
                    W = torch.linalg.solve_triangular(LB, torch.cat(parts, 0), upper=False)
                    variances.append((var + (W * W).sum(0)).clamp(min=0.0) * self.y_scale ** 2)
        mean = torch.cat(means) if means else torch.zeros(0, dtype=torch.float64)
        return mean, (torch.cat(variances) if with_var and variances else None)

    def mean_function(self):
        _, _, _, w_pi, w_z = self._factor()
        scale, offset = self.y_scale, self.y_mean

        def mean(Xs):
            out = self.primal_mean(Xs, w_pi)
            if self.rbf is not None:
                out = out + self.rbf(Xs, self.Z) @ w_z
            return out * scale + offset + self.prior_mean(Xs)
        return mean

    def primal_mean(self, Xs, w_pi):
        """phi0(Xs)^T w_PI, differentiable in Xs."""
        out = []
        for _, polys, _ in self.primal.terms:
            f = torch.ones(Xs.shape[0], 1, dtype=torch.float64, device=Xs.device)
            for p, combos, _, _ in polys:
                m = p.inputs(Xs)[:, combos.to(Xs.device)].prod(-1)
                f = (f[:, :, None] * m[:, None, :]).reshape(Xs.shape[0], -1)
            out.append(f)
        if not out:
            return torch.zeros(Xs.shape[0], dtype=torch.float64)
        return torch.cat(out, 1) @ w_pi


def _hold(gp: ExactGP, held: tuple[str, ...]):
    """`ExactGP._bounds` of `gp` with zero-width boxes on the parameters named in `held`."""
    bounds = ExactGP._bounds(gp)
    if not held:
        return bounds
    names = [n for n, p in gp.named_parameters() for _ in range(p.numel())]
    return [(float(v), float(v)) if n in held else b
            for n, v, b in zip(names, gp._vector(), bounds)]


class _WithInducing:
    """A SparseGP's hyperparameters and its inducing windows Z as one vector for
    `gp.lbfgs_restarts`: Z becomes a leaf that requires grad, so `nll_and_grad` leaves dF/dZ in
    Z.grad (through K_uu by autograd, through K_uf by the closed-form dF/da chained through the
    RBF's input map); `release` puts it back as a plain buffer."""

    def __init__(self, gp: SparseGP):
        self.gp = gp
        gp.Z = gp.Z.detach().clone().requires_grad_(True)

    def parameters(self):
        return [*self.gp.parameters(), self.gp.Z]

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.gp.zero_grad(set_to_none=set_to_none)
        self.gp.Z.grad = None

    def _vector(self) -> np.ndarray:
        return np.concatenate([self.gp._vector(), self.gp.Z.detach().reshape(-1).cpu().numpy()])

    def _bounds(self):
        return self.gp._bounds() + [(None, None)] * self.gp.Z.numel()

    def _assign(self, v: np.ndarray) -> None:
        k = self.gp.Z.numel()
        self.gp._assign(v[:len(v) - k])
        with torch.no_grad():
            self.gp.Z.copy_(torch.from_numpy(v[len(v) - k:]).reshape(self.gp.Z.shape))

    def release(self) -> None:
        self.gp.Z = self.gp.Z.detach().clone()
        self.gp._cache = None


def _check_bound_terms(half_logdet, quad, quad_scale, trace, trace_scale, rtol: float = 1e-7):
    """Raise where the bound's algebra lost its precision. In exact arithmetic each of its three
    terms is >= 0: log|B| / 2 (B = I + ... >= I), y^T C^-1 y / 2 (C >= s^2 I; ``quad_scale`` =
    y^T y / (2 s^2) is its size) and the Titsias trace tr(K_ff - Q_ff) / (2 s^2) (``trace_scale``
    = tr(K_ff) / (2 s^2)), so -F / n >= log(2 pi s^2) / 2. Far out in the hyperparameter box (EMPS,
    m = 64: RBF output scale 2.9e4, lengthscales down to 2e-7) the trace term came out at -4.7e19,
    the triangular solves of K_uu being rounding there: the fit reported NLL/n -1.9e15 and kept it
    as its best (validation nRMSE 0.1765; 0.1599 with this check). Raising here makes L-BFGS-B
    score the step 1e10 and back off (``gp.lbfgs_restarts``)."""
    checks = ((half_logdet, 1.0), (quad, quad_scale), (trace, trace_scale))
    for term, scale in checks:
        t, sc = float(torch.as_tensor(term).detach()), abs(float(torch.as_tensor(scale).detach()))
        if not math.isfinite(t) or t < -rtol * max(sc, 1.0) - 1e-9:
            raise np.linalg.LinAlgError("the sparse bound lost its precision (a term that "
                                        f"cannot be negative is {t:.3g})")


class _GramSums:
    """The Gram route's values from K_uf (m, n): with V = L_uu^-1 K_uf, column block by block
    (memory O(m CHUNK) beside K_uf), V K_uf^T = L_uu^-1 Psi, V V^T = L_uu^-1 Psi L_uu^-T (PSD by
    construction, where the Psi route's sandwich rounds indefinite at large cond(K_uu)),
    V phi0 = L_uu^-1 Xi and V y = L_uu^-1 b; cached for the last L_uu (the noise re-fit).
    With ``GRAM_M1_BY_T``, L_uu^-1 Psi (read only by the gradient, `_Solved`) is T L_uu^T
    (Psi = L_uu T L_uu^T): O(m^3) instead of the O(n m^2) product V K_uf^T."""

    def __init__(self, Kuf, Phi, y):
        self.Kuf, self.Phi, self.y, self._at = Kuf, Phi, y, None

    @torch.no_grad()
    def values(self, Luu):
        if self._at is not None and torch.equal(self._at[0], Luu):
            return self._at[1]
        Kuf, m = self.Kuf, Luu.shape[0]
        by_t = GRAM_M1_BY_T
        M1 = None if by_t else Kuf.new_zeros(m, m)
        T = Kuf.new_zeros(m, m)
        W = Kuf.new_zeros(m, self.Phi.shape[1])
        bv = Kuf.new_zeros(m)
        for j0 in range(0, Kuf.shape[1], CHUNK):
            K = Kuf[:, j0:j0 + CHUNK]
            V = torch.linalg.solve_triangular(Luu, K, upper=False)
            if not by_t:
                M1.addmm_(V, K.T)
            T.addmm_(V, V.T)
            W.addmm_(V, self.Phi[j0:j0 + CHUNK])
            bv.addmv_(V, self.y[j0:j0 + CHUNK])
        if by_t:                # L_uu^-1 Psi = L_uu^-1 L_uu V V^T L_uu^T = T L_uu^T: O(m^3)
            M1 = T @ Luu.T
        self._at = (Luu.clone(), (M1, T, W, bv))
        return self._at[1]


class _Route:
    """Which route one fit's bound evaluations take (a fit-level state: `SparseGP.fit` holds one
    through its L-BFGS runs, the start ranking and the noise re-fits): the Psi route first until
    `stick` evaluations in a row fell back to the Gram route, then the Gram route directly, with
    the Psi route tried again every `retry` direct evaluations (0: never); a retry that stands
    returns the fit to the Psi route. `stick` 0: the Psi route first always (today's)."""

    def __init__(self, stick: int, retry: int):
        self.stick, self.retry = int(stick), int(retry)
        self.row = 0            # consecutive fallbacks
        self.direct_calls = 0   # direct evaluations since the route stuck

    def direct(self) -> bool:
        """Whether the next evaluation goes straight to the Gram route (call once per evaluation)."""
        if not self.stick or self.row < self.stick:
            return False
        if self.retry and self.direct_calls >= self.retry:
            self.direct_calls = 0
            return False
        self.direct_calls += 1
        return True

    def record(self, fell_back: bool) -> None:
        """The outcome of an evaluation that tried the Psi route first."""
        self.row = self.row + 1 if fell_back else 0


class _Solved(torch.autograd.Function):
    """X = L^-1 B (L lower triangular) whose value is given (computed another way, `_GramSums`);
    backward as for the solve: dB = L^-T G, dL = -tril(dB X^T)."""

    @staticmethod
    def forward(ctx, L, B, value):
        ctx.save_for_backward(L, value)
        return value.clone()

    @staticmethod
    def backward(ctx, G):
        L, X = ctx.saved_tensors
        gB = torch.linalg.solve_triangular(L.mT, G, upper=True)
        return -(gB @ X.mT).tril(), gB, None


class _LogdetQuad(torch.autograd.Function):
    """(log|B| / 2, v^T B^-1 v / 2) for SPD B, with the closed-form backward
    d/dB = g1 B^-1 / 2 - g2 beta beta^T / 2, d/dv = g2 beta (beta = B^-1 v): one
    cholesky_inverse instead of autograd through the Cholesky (3x faster at m + p = 1000)."""

    @staticmethod
    def forward(ctx, B, v):
        L = torch.linalg.cholesky(B)
        beta = torch.cholesky_solve(v[:, None], L)[:, 0]
        ctx.save_for_backward(L, beta)
        return L.diagonal().log().sum(), 0.5 * (v @ beta)

    @staticmethod
    def backward(ctx, g1, g2):
        L, beta = ctx.saved_tensors
        gB = torch.cholesky_inverse(L).mul_(0.5 * g1).sub_(torch.outer(beta, beta).mul_(0.5 * g2))
        return gB, g2 * beta


def _add_grad(p: torch.Tensor, g: torch.Tensor) -> None:
    if p.requires_grad:
        g = g.detach().reshape(p.shape).to(p.dtype)
        p.grad = g.clone() if p.grad is None else p.grad + g
