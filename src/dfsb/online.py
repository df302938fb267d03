"""Online updates of a trained exact GP under a data budget (ref. [6], Romeres et al. 2019).

Hyperparameters are fixed (trained offline, optionally retrained every few samples); online only
the training set changes. The Cholesky factor L of K = k(X, X) + s^2 I is extended by one block
row per `add` and downdated by one rank-one update per removal, O(n^2) each, instead of the
O(n^3) refit. Alongside L the whitened targets beta = L^-1 y are kept: predictions need only
L^-1 k(X, x*) and beta, and a removal rotates beta with the same Givens rotations as L.

Storage: L lives in the top-left corner of a contiguous (N, N) buffer holding blockdiag(L, I),
N >= n, so appending rows happens in place and every triangular solve runs on a contiguous
matrix (the padding rows solve to zero).
"""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
import torch

from .errors import ModelError

ROWS = 64            # rows per chunk of the rank-one update (keeps each chunk in cache)
JITTER0 = 1e-10      # first jitter, relative to mean(diag K), when a factorisation fails
JITTER_MAX = 1e-2    # give up above this relative jitter
POLICIES = ("window", "information")
PREDICT_CHUNK = 4096  # test points per block in predict (bounds memory to ~n x 4096)


# ----------------------------------------------------------------------------- rank-one update
def _sweep(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(w, a, g) of the closed-form Givens sweep for w = L^-1 x:
    rho_k^2 = 1 + sum_{l<k} w_l^2, a_k = rho_{k+1} / rho_k, g_k = w_k / (rho_k rho_{k+1})."""
    rho_next = torch.sqrt(1.0 + torch.cumsum(w * w, 0))
    rho = torch.cat([rho_next.new_ones(1), rho_next[:-1]])
    return w, rho_next / rho, w / (rho * rho_next)


def _rotate_rows(R, x, sweep, out, work):
    """out = R a + (x - cumsum(R w)) g, row by row: the sweep applied to rows [R | x]."""
    w, a, g = (v[:R.shape[1]] for v in sweep)
    torch.mul(R, w, out=work)
    torch.cumsum(work, 1, out=work)
    torch.sub(x[:, None], work, out=work)
    work.mul_(g)
    torch.addcmul(work, R, a, out=out)


def _update_into(src, x, sweep, dst, work: torch.Tensor, rows: int = ROWS) -> None:
    """dst = chol(src src^T + x x^T) for lower-triangular src (m, m); sweep = _sweep(src^-1 x).

    Column k of the Givens (hyperbolic-free) cholupdate rotates (L[:, k], x^(k)) with
    x^(k) = (x - L[:, :k] w[:k]) / rho_k; closing the recurrence gives, for i >= k,
    L'_ik = a_k L_ik + g_k (x_i - sum_{l<=k} L_il w_l)  (see `_sweep`), O(m^2).
    dst may alias src shifted up-left (rows are copied out before they are overwritten);
    entries of dst above the diagonal outside each chunk's diagonal block are left untouched.
    `work` is a scratch buffer of at least 2 * rows * m elements.
    """
    m = src.shape[0]
    for r0 in range(0, m, rows):
        r1 = min(r0 + rows, m)
        size = (r1 - r0) * r1
        R = work[:size].view(r1 - r0, r1)
        R.copy_(src[r0:r1, :r1])
        scratch = work[size:2 * size].view_as(R)
        _rotate_rows(R, x[r0:r1], sweep, dst[r0:r1, :r1], scratch)
        dst[r0:r1, r0:r1].tril_()


def cholupdate(L: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Cholesky factor of L L^T + x x^T for lower-triangular L (m, m) and x (m,), O(m^2)."""
    out = torch.zeros_like(L)
    if L.shape[0]:
        w = torch.linalg.solve_triangular(L, x[:, None], upper=False)[:, 0]
        _update_into(L, x, _sweep(w), out, L.new_empty(2 * ROWS * L.shape[0]))
    return out


# ----------------------------------------------------------------------------- online GP
class OnlineGP:
    """Exact GP whose training set changes online: `add`, `remove`, `predict`, `update`.

    kernel(A, B) -> (na, nb) and kernel.diag(A) -> (na,) act on standardised targets
    (y - y_mean) / y_scale with noise variance `noise_var` in those units.
    budget: at most this many samples are kept (None: unbounded), by
      policy="window": drop the oldest;
      policy="information": drop the sample whose removal loses the least information about f,
        Delta I_i = I(f; y_D) - I(f; y_D\\i) = 1/2 log(sigma2_loo_i / s2),
        sigma2_loo_i = 1 / [K^-1]_ii (leave-one-out predictive variance of y_i, K with noise),
        s2 = noise_var + jitter, from log det K = log det K_-i + log sigma2_loo_i; i.e. drop
        argmax_i [K^-1]_ii. diag(K^-1) is maintained in O(n^2) per add and removal.
    prior_w: a fixed linear prior mean m0(x) = x^T w in target units (``ExactGP.prior_w``; None:
      0): the kernel then acts on (y - m0(x) - y_mean) / y_scale and predictions add m0 back.
    retrain(X, y) -> (kernel, noise_var) or (kernel, noise_var, y_mean, y_scale), called on the
      kept data (target units) every `retrain_every` added samples, after which the factor is
      rebuilt from scratch; the 4-tuple also replaces the target standardisation (an ExactGP
      refit standardises with the kept data's mean and std, and its kernel and noise variance are
      in those units).
    A non-positive pivot in an update triggers a rebuild with jitter (a RuntimeWarning);
    the jitter then stays part of the noise (`jitter`) until the next retraining.
    """

    def __init__(self, kernel: Callable, noise_var: float, X, y, *, budget: int | None = None,
                 policy: str = "window", y_mean: float = 0.0, y_scale: float = 1.0,
                 retrain: Callable | None = None, retrain_every: int | None = None,
                 prior_w: torch.Tensor | None = None):
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
        if budget is not None and int(budget) < 1:
            raise ValueError(f"budget must be a positive integer or None, got {budget!r}")
        if (retrain is None) != (retrain_every is None) or (retrain_every is not None
                                                            and int(retrain_every) < 1):
            raise ValueError("give both retrain and a positive retrain_every, or neither")
        self.kernel, self.noise_var = kernel, float(noise_var)
        self.budget = None if budget is None else int(budget)
        self.policy = policy
        self.y_mean, self.y_scale = float(y_mean), float(y_scale)
        self.prior_w = None if prior_w is None else torch.as_tensor(prior_w, dtype=torch.float64)
        self.retrain, self.retrain_every = retrain, retrain_every
        self.jitter = 0.0
        self.retrains = 0
        self._since_retrain = 0
        self._work = torch.empty(0, dtype=torch.float64)
        X, y = self._as_data(X, y)
        if self.budget is not None and policy == "window":
            X, y = X[-self.budget:], y[-self.budget:]
        self._X, self._y = X, self._standardise(X, y)
        self._rebuild()
        self._enforce_budget()

    @classmethod
    def from_gp(cls, gp, **kwargs) -> "OnlineGP":
        """Start from a trained GP: gp.kernel, noise_var, X, y (standardised), y_mean, y_scale
        and, where it has one, prior_w (``ExactGP.prior_w``: targets y - m0(X) standardised).
        A two-stage SP (gp.two_stage) gives a `TwoStageOnlineGP`."""
        if getattr(gp, "two_stage", False):
            return TwoStageOnlineGP.from_gp(gp, **kwargs)
        y_mean, y_scale = float(gp.y_mean), float(gp.y_scale)
        prior_w = getattr(gp, "prior_w", None)
        y = torch.as_tensor(gp.y, dtype=torch.float64).detach() * y_scale + y_mean
        if prior_w is not None:
            y = y + gp.X @ prior_w
        return cls(gp.kernel, float(gp.noise_var), gp.X, y, y_mean=y_mean, y_scale=y_scale,
                   prior_w=prior_w, **kwargs)

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self._X.shape[0]

    @property
    def X(self) -> torch.Tensor:
        """Kept inputs (n, D), oldest first (information policy: in arrival order)."""
        return self._X

    @property
    def y(self) -> torch.Tensor:
        """Kept targets (n,) in target units."""
        return self._y * self.y_scale + self.y_mean + self._prior(self._X)

    def _prior(self, X: torch.Tensor):
        """m0(X) (``prior_w``; 0.0 without)."""
        return 0.0 if self.prior_w is None else X @ self.prior_w

    def _standardise(self, X: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return (y - self._prior(X) - self.y_mean) / self.y_scale

    @property
    def L(self) -> torch.Tensor:
        """Cholesky factor of k(X, X) + (noise_var + jitter) I (a view; do not modify)."""
        n = len(self)
        return self._F[:n, :n]

    @property
    def alpha(self) -> torch.Tensor:
        """Weights K^-1 (y - y_mean) / y_scale, by one triangular solve (O(n^2))."""
        return self._solve(self._beta[:, None], transpose=True)[:, 0]

    def removal_loss(self) -> torch.Tensor:
        """Delta I_i = 1/2 log(1 / (s2 [K^-1]_ii)) >= 0 for every kept sample (see class doc)."""
        pinv = self._pinv if self._pinv is not None else self._pinv_from_factor()
        return -0.5 * torch.log((self.noise_var + self.jitter) * pinv)

    # ------------------------------------------------------------------ public operations
    def predict(self, Xs) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and latent variance of f at Xs, in target units.

        The variance of a new observation is var + y_scale**2 * (noise_var + jitter).
        """
        means, variances = [], []
        for chunk in torch.split(self._as_inputs(Xs), PREDICT_CHUNK):
            A = self._solve(self._kern(self._X, chunk))
            means.append(A.mT @ self._beta * self.y_scale + self._prior(chunk))
            variances.append((self._kdiag(chunk) - (A * A).sum(0)).clamp(min=0.0))
        mean = torch.cat(means) if means else torch.zeros(0, dtype=torch.float64)
        var = torch.cat(variances) if variances else torch.zeros(0, dtype=torch.float64)
        return mean + self.y_mean, var * self.y_scale ** 2

    def add(self, X, y) -> None:
        """Learn samples X (k, D) or (D,), y (k,): one block Cholesky extension, then the budget
        (window: the oldest samples leave after the new ones are in; same kept set and factor
        as removing them first)."""
        X, y = self._as_data(X, y)
        self._learn(X, y)

    def update(self, X, y) -> tuple[torch.Tensor, torch.Tensor]:
        """Prequential step: predict X, then learn (X, y); returns the prediction made first.

        Same result as predict(X) then add(X, y), but L^-1 k(X_kept, X) is computed once and
        serves both the prediction and the block extension.
        """
        X, y = self._as_data(X, y)
        if len(X) > PREDICT_CHUNK or (self.budget is not None and len(X) > self.budget):
            prediction = self.predict(X)
            self._learn(X, y)
            return prediction
        A = self._solve(self._kern(self._X, X))
        mean = A.mT @ self._beta
        var = (self._kdiag(X) - (A * A).sum(0)).clamp(min=0.0)
        prediction = (mean * self.y_scale + self.y_mean + self._prior(X), var * self.y_scale ** 2)
        self._learn(X, y, cross=A)
        return prediction

    def _learn(self, X: torch.Tensor, y: torch.Tensor, cross: torch.Tensor | None = None) -> None:
        """add() on checked tensors; cross = L^-1 k(X_kept, X) if already known."""
        if self.budget is not None and self.policy == "window" and len(X) > self.budget:
            X, y, cross = X[-self.budget:], y[-self.budget:], None
        self._append(X, self._standardise(X, y), cross)
        self._enforce_budget()
        self._since_retrain += len(X)
        if self.retrain is not None and self._since_retrain >= self.retrain_every:
            self._since_retrain = 0
            result = tuple(self.retrain(self._X, self.y))
            if len(result) not in (2, 4):
                raise ValueError("retrain must return (kernel, noise_var) or "
                                 "(kernel, noise_var, y_mean, y_scale)")
            if len(result) == 4:
                y = self.y
                self.y_mean, self.y_scale = float(result[2]), float(result[3])
                self._y = self._standardise(self._X, y)
            self.kernel, self.noise_var, self.jitter = result[0], float(result[1]), 0.0
            self.retrains += 1
            self._rebuild()

    def remove(self, i: int) -> None:
        """Forget sample i (negative indices count from the newest): rank-one downdate, O(n^2)."""
        self._delete(range(len(self))[i])

    # ------------------------------------------------------------------ factor algebra
    def _solve(self, B: torch.Tensor, transpose: bool = False) -> torch.Tensor:
        """L^-1 B (or L^-T B) for B (n, k), on the padded contiguous buffer."""
        n, N = len(self), self._F.shape[0]
        if N > n:
            B = torch.cat([B, B.new_zeros(N - n, B.shape[1])])
        F = self._F.mT if transpose else self._F
        return torch.linalg.solve_triangular(F, B, upper=transpose)[:n]

    def _reserve(self, k: int) -> None:
        """Make room for k more rows in the buffer (geometric growth, capped by the budget)."""
        n, N = len(self), self._F.shape[0]
        if n + k <= N:
            return
        size = max(n + k, N + N // 4 + 8)
        if self.budget is not None:
            size = min(size, max(n + k, self.budget + (self.policy == "information")))
        F = torch.eye(size, dtype=torch.float64)
        F[:n, :n] = self._F[:n, :n]
        self._F = F

    def _rebuild(self, escalate: bool = False) -> None:
        """Factor k(X, X) + (noise + jitter) I from scratch, raising the jitter until it works
        (at least once if `escalate`: an update met a non-positive pivot)."""
        n, K = len(self), self._kern(self._X, self._X)
        scale, jitter = (K.diagonal().mean().item() if n else 1.0), self.jitter
        if escalate:
            jitter = max(10.0 * jitter, JITTER0 * scale)
        eye = torch.eye(n, dtype=torch.float64)
        while True:
            L, info = torch.linalg.cholesky_ex(K + (self.noise_var + jitter) * eye)
            if int(info) == 0:
                break
            jitter = max(10.0 * jitter, JITTER0 * scale)
            if jitter > JITTER_MAX * scale:
                raise ModelError(f"online GP: kernel matrix of {n} samples is not positive "
                                 f"definite even with jitter {jitter:.1e}")
        if jitter != self.jitter:
            warnings.warn(f"online GP: non-positive Cholesky pivot; factor rebuilt from scratch "
                          f"with jitter {jitter:.1e}", RuntimeWarning, stacklevel=3)
        self.jitter = jitter
        self._F = L.contiguous()                                       # row-major: rows are chunked
        self._beta = self._solve(self._y[:, None])[:, 0]
        self._pinv = self._pinv_from_factor() if self.policy == "information" else None

    def _pinv_from_factor(self) -> torch.Tensor:
        """diag(K^-1) as column sums of (L^-1)^2, O(n^3)."""
        Linv = self._solve(torch.eye(len(self), dtype=torch.float64))
        return (Linv * Linv).sum(0)

    def _append(self, Xn: torch.Tensor, yn: torch.Tensor, B: torch.Tensor | None = None) -> None:
        """Block extension: L21 = (L^-1 K12)^T, L22 = chol(K22 - L21 L21^T), beta and diag(K^-1).
        B: L^-1 K12 if the caller has it already."""
        n, k = len(self), len(Xn)
        if k == 0:
            return
        if B is None:
            B = self._solve(self._kern(self._X, Xn))                   # (n, k) = L21^T
        S = self._kern(Xn, Xn) + (self.noise_var + self.jitter) * torch.eye(k, dtype=torch.float64)
        L22, info = torch.linalg.cholesky_ex(S - B.mT @ B)
        if int(info) != 0:                                             # non-positive pivot
            self._X, self._y = torch.cat([self._X, Xn]), torch.cat([self._y, yn])
            self._rebuild(escalate=True)
            return
        z = torch.linalg.solve_triangular(L22, (yn - B.mT @ self._beta)[:, None], upper=False)
        if self._pinv is not None:                 # K^-1 gains W W^T on top, S^-1 at the corner
            W = torch.linalg.solve_triangular(L22, self._solve(B, transpose=True).mT, upper=False)
            L22inv = torch.linalg.solve_triangular(L22, torch.eye(k, dtype=torch.float64),
                                                   upper=False)
            self._pinv = torch.cat([self._pinv + (W * W).sum(0), (L22inv * L22inv).sum(0)])
        self._reserve(k)
        self._F[n:n + k, :n] = B.mT
        self._F[n:n + k, n:n + k] = L22
        self._X, self._y = torch.cat([self._X, Xn]), torch.cat([self._y, yn])
        self._beta = torch.cat([self._beta, z[:, 0]])

    def _delete(self, i: int) -> None:
        """Remove row/column i: L33 <- chol(L33 L33^T + l32 l32^T), written one place up-left."""
        n, F = len(self), self._F
        e = torch.zeros(n, 1, dtype=torch.float64)
        e[i] = 1.0
        u = self._solve(e)[:, 0]                                       # L^-1 e_i
        w = -F[i, i] * u[i + 1:]                                       # L33^-1 l32
        x = F[i + 1:n, i].clone()                                      # l32
        if self._pinv is not None:                                     # K^-1 e_i
            p = self._solve(u[:, None], transpose=True)[:, 0]
            self._pinv = (self._pinv - p * p / p[i])[torch.arange(n) != i]
        beta3 = self._beta[None, i + 1:].clone()                      # rotated like L33
        if n - i > 1:
            sweep = _sweep(w)
            _rotate_rows(self._beta[None, i + 1:], self._beta[i:i + 1], sweep, beta3,
                         torch.empty_like(beta3))
            if self._work.numel() < 2 * ROWS * n:                     # scratch, reused
                self._work = F.new_empty(2 * ROWS * F.shape[0])
            F[i:n - 1, :i] = F[i + 1:n, :i].clone()
            _update_into(F[i + 1:n, i + 1:n], x, sweep, F[i:n - 1, i:n - 1], self._work)
        F[n - 1, :n] = 0.0
        F[n - 1, n - 1] = 1.0
        self._beta = torch.cat([self._beta[:i], beta3[0]])
        keep = torch.arange(n) != i
        self._X, self._y = self._X[keep], self._y[keep]

    def _enforce_budget(self) -> None:
        while self.budget is not None and len(self) > self.budget:
            self._delete(0 if self.policy == "window" else int(torch.argmax(self._pinv)))

    # ------------------------------------------------------------------ kernel and data
    def _kern(self, A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
        if not (len(A) and len(B)):
            return torch.zeros(len(A), len(B), dtype=torch.float64)
        with torch.no_grad():
            return torch.as_tensor(self.kernel(A, B), dtype=torch.float64).reshape(len(A), len(B))

    def _kdiag(self, A: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            try:
                d = self.kernel.diag(A)
            except (AttributeError, NotImplementedError):
                d = torch.stack([self._kern(a[None], a[None])[0, 0] for a in A]) if len(A) \
                    else torch.zeros(0)
            return torch.as_tensor(d, dtype=torch.float64).reshape(len(A))

    def _as_inputs(self, X) -> torch.Tensor:
        X = torch.as_tensor(X, dtype=torch.float64).detach()
        X = X[None] if X.ndim == 1 else X
        if X.ndim != 2 or (hasattr(self, "_X") and X.shape[1] != self._X.shape[1]):
            dim = self._X.shape[1] if hasattr(self, "_X") else "D"
            raise ValueError(f"inputs must have shape (k, {dim}), got {tuple(X.shape)}")
        return X

    def _as_data(self, X, y) -> tuple[torch.Tensor, torch.Tensor]:
        X = self._as_inputs(X)
        y = torch.as_tensor(y, dtype=torch.float64).detach().reshape(-1)
        if len(y) != len(X):
            raise ValueError(f"{len(X)} inputs but {len(y)} targets")
        return X, y


# ----------------------------------------------------------------------------- two-stage SP
class TwoStageOnlineGP:
    """Online form of a two-stage SP (dfsb.gp.ExactGP.sp_posterior = "residual"): one `OnlineGP`
    for the physics stage on y (noise s_PI^2) and one for the nonparametric stage on the
    residuals r. Starts from the batch stages exactly (r = y - m_PI(X) of the training windows);
    each new sample is learnt by the physics stage first, then its residual y - m_PI(x), with the
    physics posterior that includes it (the batch definition), by the second stage. Earlier
    residuals are not revised when the physics stage learns more. Mean and latent variance are
    the stages' sums (ExactGP.predict). Retraining: every `retrain_every` learned samples,
    retrain(X, y) on the physics stage's kept samples returns a refitted two-stage ExactGP, from
    which both stages are rebuilt on those samples."""

    def __init__(self, physics: "OnlineGP", residual: "OnlineGP", retrain=None,
                 retrain_every=None):
        if (retrain is None) != (retrain_every is None) or (retrain_every is not None
                                                            and int(retrain_every) < 1):
            raise ValueError("give both retrain and a positive retrain_every, or neither")
        self.physics, self.residual = physics, residual
        self.policy, self.budget = physics.policy, physics.budget
        self.retrain, self.retrain_every = retrain, retrain_every
        self.retrains = 0
        self._since_retrain = 0

    @classmethod
    def from_gp(cls, gp, *, budget=None, policy="window", retrain=None, retrain_every=None):
        physics, residual = cls._stages(gp, budget, policy)
        return cls(physics, residual, retrain, retrain_every)

    @staticmethod
    def _stages(gp, budget, policy):
        y_mean, y_scale = float(gp.y_mean), float(gp.y_scale)
        r = gp.residuals().detach() * y_scale
        physics = OnlineGP(gp.kernel.physics, float(gp.physics_log_noise.exp()), gp.X,
                           gp.targets().detach(), budget=budget, policy=policy, y_mean=y_mean,
                           y_scale=y_scale, prior_w=gp.prior_w)   # m0 with the physics stage
        residual = OnlineGP(gp.kernel.nonparametric, float(gp.noise_var), gp.X, r,
                            budget=budget, policy=policy, y_scale=y_scale)
        return physics, residual

    def __len__(self) -> int:
        return len(self.physics)

    @property
    def noise_var(self) -> float:
        return self.residual.noise_var

    @property
    def jitter(self) -> float:
        return self.residual.jitter

    @property
    def y_scale(self) -> float:
        return self.residual.y_scale

    def predict(self, Xs) -> tuple[torch.Tensor, torch.Tensor]:
        m1, v1 = self.physics.predict(Xs)
        m2, v2 = self.residual.predict(Xs)
        return m1 + m2, v1 + v2

    def update(self, X, y) -> tuple[torch.Tensor, torch.Tensor]:
        """Prequential step: predict X, then learn (X, y) in both stages."""
        m1, v1 = self.physics.update(X, y)
        y = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        r = y - self.physics.predict(X)[0]
        m2, v2 = self.residual.update(X, r)
        self._since_retrain += len(y)
        if self.retrain is not None and self._since_retrain >= self.retrain_every:
            self._since_retrain = 0
            gp = self.retrain(self.physics.X, self.physics.y)
            if not getattr(gp, "two_stage", False):
                raise ValueError("retrain of a two-stage SP must return the refitted two-stage GP")
            self.physics, self.residual = self._stages(gp, self.budget, self.policy)
            self.retrains += 1
        return m1 + m2, v1 + v2

    def add(self, X, y) -> None:
        self.update(X, y)


# ----------------------------------------------------------------------------- sparse online GP
class SparseOnlineGP:
    """Online form of a trained sparse SP (dfsb.sparse.SparseGP): hyperparameters and inducing
    windows fixed, the data of a sliding window enter only through sums.

    Each sample x becomes a(x) = [sqrt(g) phi0(x), L_uu^-1 k_Z(x)] (q = p + m values), and the
    posterior over the whitened weights is N(P^-1 r, P^-1) with
        P = I + sum_i a_i a_i^T / s^2,   r = sum_i a_i y_i / s^2     (Titsias / SGPR, module doc
    of dfsb.sparse), so mean(x) = a(x)^T P^-1 r and var(x) = k(x, x) - |L_uu^-1 k_Z(x)|^2 +
    a(x)^T P^-1 a(x), the same as SparseGP.predict on the same samples. Adding a sample and
    dropping the oldest are two Sherman-Morrison updates of P^-1, O(q^2) whatever the budget;
    every `refresh` samples P^-1 is rebuilt from the window's stored a_i (O(budget q^2)) so
    that rounding cannot accumulate. Only the window policy (the oldest leaves) is offered.
    """

    def __init__(self, gp, *, budget: int | None = None, refresh: int = 1000):
        from .sparse import SparseGP
        if not isinstance(gp, SparseGP):
            raise ModelError("SparseOnlineGP needs a sparse model (fit --sparse M)")
        if budget is not None and int(budget) < 1:
            raise ValueError(f"budget must be a positive integer or None, got {budget!r}")
        self.gp = gp
        self.budget = None if budget is None else int(budget)
        self.refresh = int(refresh)
        self.noise_var, self.jitter = float(gp.noise_var), 0.0
        self.y_mean, self.y_scale = float(gp.y_mean), float(gp.y_scale)
        self.retrains = 0
        with torch.no_grad():
            _, self._Luu, self._sg, _, _ = gp._factor()
        from .sparse import NumpyFeatures
        self._numpy = NumpyFeatures.build(gp, self._Luu, self._sg) if gp.rbf is None or \
            self._Luu is not None else None
        X, y = gp.X, gp.y
        if self.budget is not None:
            X, y = X[-self.budget:], y[-self.budget:]
        A, _ = self._features(X)
        cap = max(len(A), 1) if self.budget is None else self.budget
        self._A = np.zeros((cap, A.shape[1]))
        self._y = np.zeros(cap)
        self._A[:len(A)], self._y[:len(A)] = A, y.cpu().numpy()
        self._n, self._head = len(A), 0          # samples kept; ring-buffer slot of the oldest
        self._since = 0
        self._rebuild()

    @classmethod
    def from_gp(cls, gp, *, budget=None, policy="window", retrain=None, retrain_every=None,
                **kwargs) -> "SparseOnlineGP":
        if policy != "window":
            raise ModelError(f"online updates of a sparse model keep a window (policy "
                             f"{policy!r} is for exact models)")
        if retrain is not None or retrain_every is not None:
            raise ModelError("online retraining is for exact models; a sparse model keeps its "
                             "hyperparameters and inducing windows online")
        return cls(gp, budget=budget, **kwargs)

    def __len__(self) -> int:
        return self._n

    # ------------------------------------------------------------------ algebra
    @torch.no_grad()
    def _features(self, X: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(a(X) (k, q), k(x, x) - |L_uu^-1 k_Z(x)|^2 (k,)) in standardised units."""
        gp = self.gp
        X = torch.as_tensor(X, dtype=torch.float64)
        X = X[None] if X.ndim == 1 else X
        if self._numpy is not None:
            return self._numpy(X.numpy())
        parts = [gp.primal.features(X) * self._sg]
        resid = torch.zeros(X.shape[0], dtype=torch.float64)
        if gp.rbf is not None:
            V = torch.linalg.solve_triangular(self._Luu, gp.rbf(gp.Z, X), upper=False)
            parts.append(V.T)
            resid = (gp.rbf.diag(X) - (V * V).sum(0)).clamp(min=0.0)
        return torch.cat(parts, 1).numpy(), resid.numpy()

    def _prior(self, X) -> torch.Tensor | float:
        """m0(X) of the sparse GP (``ExactGP.prior_mean``; 0.0 without)."""
        X = torch.as_tensor(X, dtype=torch.float64)
        return self.gp.prior_mean(X[None] if X.ndim == 1 else X)

    def _standardise(self, X, y) -> np.ndarray:
        """y in the GP's standardised units (``ExactGP.standardise``), numpy."""
        X = torch.as_tensor(X, dtype=torch.float64)
        return self.gp.standardise(X[None] if X.ndim == 1 else X, y).cpu().numpy()

    def _rows(self) -> np.ndarray:
        cap = self._A.shape[0]
        idx = (self._head + np.arange(self._n)) % cap
        return idx

    def _rebuild(self) -> None:
        idx = self._rows()
        A, y = self._A[idx], self._y[idx]
        s2 = self.noise_var
        P = np.eye(A.shape[1]) + A.T @ A / s2
        L = np.linalg.cholesky(P)
        Linv = np.linalg.inv(L)
        self._Pinv = Linv.T @ Linv
        self._r = A.T @ y / s2
        self._since = 0

    def _rank_one(self, a: np.ndarray, sign: float) -> None:
        """P += sign a a^T / s^2 by Sherman-Morrison on P^-1."""
        u = self._Pinv @ a
        self._Pinv -= np.outer(u, u) * (sign / (self.noise_var + sign * (a @ u)))

    # ------------------------------------------------------------------ public operations
    def predict(self, Xs) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and latent variance at Xs, target units."""
        A, resid = self._features(Xs)
        mean = A @ (self._Pinv @ self._r)
        var = resid + np.einsum("ij,ij->i", A @ self._Pinv, A)
        return (torch.from_numpy(mean * self.y_scale + self.y_mean) + self._prior(Xs),
                torch.from_numpy(np.maximum(var, 0.0) * self.y_scale ** 2))

    def update(self, X, y) -> tuple[torch.Tensor, torch.Tensor]:
        """Prequential step: predict X, then learn (X, y) (dropping the oldest beyond the budget)."""
        A, resid = self._features(X)
        yv = self._standardise(X, y)
        mean, var = np.empty(len(A)), np.empty(len(A))
        for i, a in enumerate(A):
            w = self._Pinv @ a
            mean[i], var[i] = a @ (self._Pinv @ self._r), resid[i] + a @ w
            self._learn(a, yv[i])
        return (torch.from_numpy(mean * self.y_scale + self.y_mean) + self._prior(X),
                torch.from_numpy(np.maximum(var, 0.0) * self.y_scale ** 2))

    def add(self, X, y) -> None:
        A, _ = self._features(X)
        for a, t in zip(A, self._standardise(X, y)):
            self._learn(a, t)

    def _learn(self, a: np.ndarray, t: float) -> None:
        s2 = self.noise_var
        cap = self._A.shape[0]
        if self.budget is not None and self._n == self.budget:     # drop the oldest
            old = self._head
            self._rank_one(self._A[old], -1.0)
            self._r -= self._A[old] * (self._y[old] / s2)
            self._A[old], self._y[old] = a, t                         # its slot takes the new one
            self._head = (self._head + 1) % cap
        else:
            if self._n == cap:                                        # unbounded: grow
                self._A = np.concatenate([self._A, np.zeros_like(self._A)])
                self._y = np.concatenate([self._y, np.zeros_like(self._y)])
                cap = self._A.shape[0]
            slot = (self._head + self._n) % cap
            self._A[slot], self._y[slot] = a, t
            self._n += 1
        self._rank_one(a, 1.0)
        self._r += a * (t / s2)
        self._since += 1
        if self._since >= self.refresh:
            self._rebuild()
