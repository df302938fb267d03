"""Covariance functions in float64 (Section 2 of the paper).

A kernel reads named input blocks of the window matrix X (a position's history, an input) through
*input maps*, so kernels compose without index arithmetic:

    theta = Block("theta", layout)                  # X[:, layout["theta"]]
    k = Poly(Transform(theta, "cos"), degree=1) * Poly(Block("alpha", layout), degree=1)

Positive hyperparameters are stored as logs. Every kernel has `forward(A, B)`, `diag(A)` and
`init_from_data(X)`, which sets scale-aware starting values before training.

Training (gp.py) goes through `gram_term(X)`, a `GramTerm`: the kernel on fixed training inputs
for one marginal-likelihood evaluation, evaluated block by block. `block(I, J)` is K_IJ = k(X_I, X_J)
without autograd; `block_grad(I, J, M)` accumulates d sum(M * K_IJ)/d theta in closed form (a few
b x n elementwise products and thin matmuls per kernel, no n x n x p tensors, no autograd graph
over kernel matrices); `finish()` adds the totals to each parameter's `.grad`. The GP sweeps one
triangle only (K and the MLL weights are symmetric), in row blocks that stay in cache, so the
kernel matrix is the only n x n array the kernels write. Trainable input maps (the feature
matrices R) get their gradient by the chain rule: the n x d gradient of the kernel's features is
backpropagated by autograd through the small map. Any other kernel gets the generic route
(`forward` and autograd per block), correct but without the closed forms.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .errors import ModelError
from .features import FeatureMap, FixedR

TRANSFORMS = {
    "sin": torch.sin,
    "cos": torch.cos,
    "sign": torch.sign,
    "tanh": torch.tanh,
    "abs": torch.abs,
}


# ----------------------------------------------------------------------------- input maps
class InputMap(nn.Module):
    """X (N, D) -> (N, d): the part of a window a kernel reads."""

    out_dim: int


class Block(InputMap):
    """The raw columns of one block (a history [q_k, ..., q_{k-M}], or an input)."""

    def __init__(self, name: str, layout: dict[str, slice]):
        super().__init__()
        if name not in layout:
            raise ModelError(f"no input block {name!r}; the windows hold {', '.join(layout)}")
        self.name = name
        sl = layout[name]
        self.start, self.stop = sl.start, sl.stop
        self.out_dim = self.stop - self.start

    def forward(self, X):
        return X[:, self.start:self.stop]


class Difference(InputMap):
    """Backward differences of order d of a history, divided by dt^d: (q_k - q_{k-1}) / dt, ..."""

    def __init__(self, inner: InputMap, order: int, dt: float):
        super().__init__()
        if order >= inner.out_dim:
            raise ModelError(f"a difference of order {order} needs more than {inner.out_dim - 1} lags")
        self.inner, self.order, self.dt = inner, order, dt
        self.out_dim = inner.out_dim - order

    def forward(self, X):
        h = self.inner(X)
        for _ in range(self.order):
            h = (h[:, :-1] - h[:, 1:]) / self.dt
        return h


class Transform(InputMap):
    """g(scale * h) applied elementwise to a history: guideline 3 of Section 2.1."""

    def __init__(self, inner: InputMap, fn: str, scale: float = 1.0):
        super().__init__()
        if fn not in TRANSFORMS:
            raise ModelError(f"unknown transform {fn!r}; known: {', '.join(TRANSFORMS)}")
        self.inner, self.fn, self.scale = inner, fn, float(scale)
        self.out_dim = inner.out_dim

    def forward(self, X):
        return TRANSFORMS[self.fn](self.scale * self.inner(X))


class Projected(InputMap):
    """xi = R h (eq. 6) for a feature matrix R of Appendix 4."""

    def __init__(self, inner: InputMap, R: FeatureMap):
        super().__init__()
        self.inner, self.R = inner, R
        self.out_dim = R.out_dim

    def forward(self, X):
        return self.R(self.inner(X))


class Concat(InputMap):
    """Several input maps side by side."""

    def __init__(self, parts: list[InputMap]):
        super().__init__()
        self.parts = nn.ModuleList(parts)
        self.out_dim = sum(p.out_dim for p in parts)

    def forward(self, X):
        return torch.cat([p(X) for p in self.parts], dim=1)


class LinearCombination(Projected):
    """The history of s = sum_i c_i q_i: sum_i c_i [q_i,k, ..., q_i,k-M] (blocks of one length).

    A fixed R = [c_1 I, c_2 I, ...] on the blocks side by side, so it composes with differences
    and transforms like a block, and CompiledMean compiles it as a linear map.
    """

    def __init__(self, names, coef, layout: dict[str, slice]):
        blocks = [Block(n, layout) for n in names]
        widths = {b.out_dim for b in blocks}
        if len(widths) > 1:
            raise ModelError("a sum of variables needs histories of one length ("
                             + ", ".join(f"{b.name} has {b.out_dim}" for b in blocks)
                             + " samples; --lags and --input-lags set them)")
        if len(coef) != len(blocks):
            raise ModelError(f"a sum of {len(blocks)} variables needs {len(blocks)} coefficients")
        L = blocks[0].out_dim
        R = torch.cat([float(c) * torch.eye(L, dtype=torch.float64) for c in coef], 1)
        super().__init__(Concat(blocks), FixedR(R))
        self.names, self.coef = tuple(names), tuple(int(c) for c in coef)


# ----------------------------------------------------------------------------- gram terms
Span = tuple[int, int]      # rows or columns [start, stop) of the training inputs


def _trainable(module: nn.Module) -> bool:
    return any(p.requires_grad for p in module.parameters())


def _accumulate(p: torch.Tensor, g) -> None:
    """p.grad += g, as autograd's backward would."""
    if p.requires_grad:
        g = torch.as_tensor(g, dtype=p.dtype).detach().reshape(p.shape)
        p.grad = g.clone() if p.grad is None else p.grad + g


class _Features:
    """x = inputs(X) for all training points, plus, for a trainable map, its autograd graph and
    an accumulator dx of d objective / dx, backpropagated once by `finish`."""

    def __init__(self, inputs: InputMap, X: torch.Tensor):
        if _trainable(inputs):
            with torch.enable_grad():
                self.graph = inputs(X)
            self.x = self.graph.detach()
            self.dx = torch.zeros_like(self.x)
        else:
            with torch.no_grad():
                self.x = inputs(X)
            self.graph = self.dx = None

    def finish(self) -> None:
        if self.graph is not None:
            self.graph.backward(self.dx)


class GramTerm:
    """A kernel on fixed training inputs X for one marginal-likelihood evaluation.

    block(I, J)          K_IJ = k(X_I, X_J), detached (I, J: (start, stop) ranges)
    block_grad(I, J, M)  accumulate d sum(M * K_IJ)/d theta for a weight M of K_IJ's shape
    finish()             add the accumulated gradients to the parameters' .grad

    Generic route, for any kernel: `forward` on the block, and autograd through that block only.
    """

    def __init__(self, kernel: "Kernel", X: torch.Tensor):
        self.kernel, self.X = kernel, X

    def block(self, I: Span, J: Span) -> torch.Tensor:
        with torch.no_grad():
            return self.kernel(self.X[I[0]:I[1]], self.X[J[0]:J[1]])

    def block_grad(self, I: Span, J: Span, M: torch.Tensor) -> None:
        with torch.enable_grad():
            K = self.kernel(self.X[I[0]:I[1]], self.X[J[0]:J[1]])
        if K.requires_grad:
            K.backward(M)

    def finish(self) -> None:
        pass


# ----------------------------------------------------------------------------- kernels
class Kernel(nn.Module):
    """Base class: k(A, B) for window matrices A (na, D) and B (nb, D)."""

    def diag(self, A: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def gram_term(self, X: torch.Tensor) -> GramTerm:
        """This kernel on the training inputs X, blockwise with closed-form gradients (training)."""
        return GramTerm(self, X)

    def init_from_data(self, X: torch.Tensor) -> None:
        """Set starting hyperparameters from the training inputs (no-op by default)."""

    def __add__(self, other):
        return Sum(self, other)

    def __mul__(self, other):
        return Product(self, other)


class RBF(Kernel):
    """k(a, b) = s^2 exp(-1/2 sum_d (x_d(a) - x_d(b))^2 / l_d^2) with ARD lengthscales l."""

    def __init__(self, inputs: InputMap):
        super().__init__()
        self.inputs = inputs
        self.log_lengthscale = nn.Parameter(torch.zeros(inputs.out_dim, dtype=torch.float64))
        self.log_outputscale = nn.Parameter(torch.zeros((), dtype=torch.float64))

    def _scaled(self, A):
        return self.inputs(A) / self.log_lengthscale.exp()

    def forward(self, A, B):
        a, b = self._scaled(A), self._scaled(B)
        sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
        return (2 * self.log_outputscale).exp() * torch.exp(-0.5 * sq.clamp(min=0.0))

    def diag(self, A):
        return (2 * self.log_outputscale).exp().expand(A.shape[0])

    def gram_term(self, X):
        return _RBFTerm(self, X)

    @torch.no_grad()
    def init_from_data(self, X):
        x = self.inputs(X)
        spread = x.std(0).clamp(min=1e-6)
        self.log_lengthscale.copy_((spread * math.sqrt(x.shape[1])).log())
        self.log_outputscale.fill_(math.log(0.5))


class Poly(Kernel):
    """Homogeneous polynomial kernel (x(a)^T Sigma x(b))^p with diagonal Sigma (eq. 3).

    With degree 1 this is the linear kernel phi(a)^T Sigma phi(b) of eq. 2.
    """

    def __init__(self, inputs: InputMap, degree: int = 1):
        super().__init__()
        if degree < 1:
            raise ModelError(f"polynomial kernel degree must be >= 1, got {degree}")
        self.inputs, self.degree = inputs, int(degree)
        self.log_sigma = nn.Parameter(torch.zeros(inputs.out_dim, dtype=torch.float64))

    def forward(self, A, B):
        a = self.inputs(A)
        b = self.inputs(B) if B is not A else a
        return ((a * self.log_sigma.exp()) @ b.T) ** self.degree

    def diag(self, A):
        a = self.inputs(A)
        return ((a * a) * self.log_sigma.exp()).sum(1) ** self.degree

    def gram_term(self, X):
        return _PolyTerm(self, X)

    @torch.no_grad()
    def init_from_data(self, X):
        # Sigma_d = 1 / (d * E[x_d^2]) gives E[k(a, a)] ~ 1 for each factor.
        x = self.inputs(X)
        ms = (x * x).mean(0).clamp(min=1e-12)
        self.log_sigma.copy_(-(ms * x.shape[1]).log())


class Sum(Kernel):
    """k = sum_i k_i (e.g. SP = PI + NP, eq. 9)."""

    def __init__(self, *parts: Kernel):
        super().__init__()
        self.parts = nn.ModuleList(parts)

    def forward(self, A, B):
        return sum(k(A, B) for k in self.parts)

    def diag(self, A):
        return sum(k.diag(A) for k in self.parts)

    def gram_term(self, X):
        return _SumTerm(self, X)

    def init_from_data(self, X):
        for k in self.parts:
            k.init_from_data(X)


class Semiparametric(Sum):
    """k_SP = k_PI + k_NP (eq. 9): a physics kernel plus a nonparametric one.

    Trained physics first (`ExactGP.fit`): the physics part alone by the marginal likelihood,
    then the nonparametric part and the noise on what it leaves, the physics hyperparameters held
    (docs/decisions.md: trained jointly, the RBF took over part of the physics and SP
    extrapolated worse than PI). Its posterior is the joint GP of k_PI + k_NP or the two-stage
    one (`ExactGP.sp_posterior`, `ExactGP.parts`).
    """

    def __init__(self, physics: Kernel, nonparametric: Kernel):
        super().__init__(physics, nonparametric)

    @property
    def physics(self) -> Kernel:
        return self.parts[0]

    @property
    def nonparametric(self) -> Kernel:
        return self.parts[1]


class Product(Kernel):
    """k = prod_i k_i (guideline 1: a product of factors becomes a product of kernels)."""

    def __init__(self, *parts: Kernel):
        super().__init__()
        self.parts = nn.ModuleList(parts)

    def forward(self, A, B):
        out = self.parts[0](A, B)
        for k in self.parts[1:]:
            out = out * k(A, B)
        return out

    def diag(self, A):
        out = self.parts[0].diag(A)
        for k in self.parts[1:]:
            out = out * k.diag(A)
        return out

    def gram_term(self, X):
        return _ProductTerm(self, X)

    def init_from_data(self, X):
        for k in self.parts:
            k.init_from_data(X)


class Constant(Kernel):
    """k(a, b) = c: the kernel of a constant basis function (a term with no factors)."""

    def __init__(self):
        super().__init__()
        self.log_c = nn.Parameter(torch.zeros((), dtype=torch.float64))

    def forward(self, A, B):
        return self.log_c.exp().expand(A.shape[0], B.shape[0])

    def diag(self, A):
        return self.log_c.exp().expand(A.shape[0])

    def gram_term(self, X):
        return _ConstantTerm(self, X)


# ----------------------------------------------------------------------------- closed-form terms
class _RBFTerm(GramTerm):
    """K_ij = s^2 exp(-|z_i - z_j|^2 / 2), z = (x - mean x) / l.

    Block: exp([z_I, r_I, 1] [z_J, 1, r_J]^T) with r = log s - |z|^2 / 2 (one thin matmul and one
    exp). Gradient, with H = M * K_IJ and one matmul H [z_J, z_J^2, 1]:
        d/dlog l_d sum(H (z_id - z_jd)^2) = z_Id^2 . (H 1) + 1 . (H z_Jd^2) - 2 z_Id . (H z_J)_d
        d/dlog s   = 2 sum(H)
        d/dz_I     = (H z_J) - (H 1) z_I,   d/dz_J = (H^T z_I) - (H^T 1) z_J   (trainable R only)
    """

    def __init__(self, kernel: RBF, X):
        self.k, self.f = kernel, _Features(kernel.inputs, X)
        x = self.f.x
        self.ell = kernel.log_lengthscale.detach().exp()
        z = (x - x.mean(0)) / self.ell
        r = 0.5 * float(2 * kernel.log_outputscale.detach()) - 0.5 * (z * z).sum(1, keepdim=True)
        one = torch.ones_like(r)
        self.z, self.left, self.right = z, torch.cat([z, r, one], 1), torch.cat([z, one, r], 1)
        self.right_grad = torch.cat([z, z * z, one], 1)
        self.g_ell = torch.zeros_like(self.ell)
        self.g_s = torch.zeros((), dtype=torch.float64)
        self.dz = torch.zeros_like(z) if self.f.graph is not None else None
        self._cache = None

    def block(self, I, J):
        K = (self.left[I[0]:I[1]] @ self.right[J[0]:J[1]].T).exp_()
        self._cache = (I, J, K)
        return K

    def block_grad(self, I, J, M):
        K = self._cache[2] if self._cache and self._cache[:2] == (I, J) else self.block(I, J)
        H = M * K
        d = self.z.shape[1]
        zI, zJ = self.z[I[0]:I[1]], self.z[J[0]:J[1]]
        P = H @ self.right_grad[J[0]:J[1]]                 # [H z_J, H z_J^2, H 1]
        Hz, Hz2, h1 = P[:, :d], P[:, d:2 * d], P[:, 2 * d]
        self.g_ell += (zI * (zI * h1[:, None] - 2.0 * Hz)).sum(0) + Hz2.sum(0)
        self.g_s += 2.0 * h1.sum()
        if self.dz is not None:
            Q = H.T @ torch.cat([zI, torch.ones_like(zI[:, :1])], 1)   # [H^T z_I, H^T 1]
            self.dz[I[0]:I[1]] += Hz - h1[:, None] * zI
            self.dz[J[0]:J[1]] += Q[:, :d] - Q[:, d:] * zJ

    def finish(self):
        _accumulate(self.k.log_lengthscale, self.g_ell)
        _accumulate(self.k.log_outputscale, self.g_s)
        if self.dz is not None:     # z = (x - mean x) / l
            self.f.dx += (self.dz - self.dz.mean(0)) / self.ell
            self.f.finish()


class _PolyTerm(GramTerm):
    """K = K0^p, K0 = x S x^T, S = diag(sigma). With Mp = M * K0^(p-1) (M itself for p = 1):
        d/dlog sigma_d sum(M * K_IJ) = p sigma_d sum_i x_Id (Mp x_J)_d
        d/dx_I = p (Mp x_J) S,   d/dx_J = p (Mp^T x_I) S                   (trainable map only)
    one thin matmul per block instead of d n x n tensors dK/dlog sigma_d.
    """

    def __init__(self, kernel: Poly, X):
        self.k, self.f, self.p = kernel, _Features(kernel.inputs, X), kernel.degree
        self.sigma = kernel.log_sigma.detach().exp()
        self.xs = self.f.x * self.sigma
        self.g_sigma = torch.zeros_like(self.sigma)
        self._cache = None

    def block(self, I, J):
        K0 = self.xs[I[0]:I[1]] @ self.f.x[J[0]:J[1]].T
        K = K0 if self.p == 1 else K0 * K0 if self.p == 2 else K0 ** self.p
        self._cache = (I, J, K0, K)
        return K

    def block_grad(self, I, J, M):
        if not (self._cache and self._cache[:2] == (I, J)):
            self.block(I, J)
        K0, p = self._cache[2], self.p
        Mp = M if p == 1 else M * K0 if p == 2 else M * K0 ** (p - 1)
        MxJ = Mp @ self.f.x[J[0]:J[1]]
        self.add_grad(I, J, Mp, MxJ)

    def add_grad(self, I, J, Mp, MxJ):
        """Accumulate from MxJ = Mp x_J (and Mp itself for a trainable map)."""
        xI = self.f.x[I[0]:I[1]]
        self.g_sigma += self.p * self.sigma * (xI * MxJ).sum(0)
        if self.f.dx is not None:
            self.f.dx[I[0]:I[1]] += self.p * MxJ * self.sigma
            self.f.dx[J[0]:J[1]] += self.p * (Mp.T @ xI) * self.sigma

    def finish(self):
        _accumulate(self.k.log_sigma, self.g_sigma)
        self.f.finish()


class _LinearGroupTerm(GramTerm):
    """A sum of degree-1 Poly kernels as one thin matmul [x_1 S_1, x_2 S_2, ...] [x_1, x_2, ...]^T;
    its gradient needs one matmul M [x_1, x_2, ...] per block, split per kernel."""

    def __init__(self, polys: list[_PolyTerm]):
        self.polys = polys
        self.xs = torch.cat([t.xs for t in polys], 1)
        self.x = torch.cat([t.f.x for t in polys], 1)
        self.widths = [t.f.x.shape[1] for t in polys]

    def block(self, I, J):
        return self.xs[I[0]:I[1]] @ self.x[J[0]:J[1]].T

    def block_grad(self, I, J, M):
        MxJ = torch.split(M @ self.x[J[0]:J[1]], self.widths, 1)
        for t, mx in zip(self.polys, MxJ):
            t.add_grad(I, J, M, mx)

    def finish(self):
        for t in self.polys:
            t.finish()


class _CompositeTerm(GramTerm):
    """A term of parts (`self.terms`): their blocks reduced by `op` (a new tensor: each part keeps
    its own block for block_grad, so nothing is accumulated into one), `finish` passed on."""

    terms: list

    def _reduce(self, I, J, op):
        Ks = [t.block(I, J) for t in self.terms]
        K = op(Ks[0], Ks[1]) if len(Ks) > 1 else Ks[0].clone()
        for Kj in Ks[2:]:
            op(K, Kj, out=K)
        return K

    def finish(self):
        for t in self.terms:
            t.finish()


class _SumTerm(_CompositeTerm):
    """K = sum_i K_i; every part receives the same weight M. Degree-1 Poly parts are grouped."""

    def __init__(self, kernel: Sum, X):
        terms = [k.gram_term(X) for k in kernel.parts]
        linear = [t for t in terms if isinstance(t, _PolyTerm) and t.p == 1]
        self.terms = [t for t in terms if not (isinstance(t, _PolyTerm) and t.p == 1)]
        if len(linear) > 1:
            self.terms.append(_LinearGroupTerm(linear))
        else:
            self.terms += linear

    def block(self, I, J):
        return self._reduce(I, J, torch.add)

    def block_grad(self, I, J, M):
        for t in self.terms:
            t.block_grad(I, J, M)


class _ProductTerm(_CompositeTerm):
    """K = prod_i K_i; part i receives the weight M * prod_{j != i} K_j (product rule)."""

    def __init__(self, kernel: Product, X):
        self.terms = [k.gram_term(X) for k in kernel.parts]
        self.trainable = [_trainable(k) for k in kernel.parts]

    def block(self, I, J):
        return self._reduce(I, J, torch.mul)

    def block_grad(self, I, J, M):
        Ks = [t.block(I, J) for t in self.terms]     # each part caches its block for block_grad
        for i, t in enumerate(self.terms):
            if self.trainable[i]:
                Mi = M
                for j, Kj in enumerate(Ks):
                    if j != i:
                        Mi = Mi * Kj
                t.block_grad(I, J, Mi)


class _ConstantTerm(GramTerm):
    """K = c 1 1^T; d/dlog c sum(M * K) = c sum(M)."""

    def __init__(self, kernel: Constant, X):
        self.k, self.c = kernel, kernel.log_c.detach().exp()
        self.g = torch.zeros((), dtype=torch.float64)

    def block(self, I, J):
        return self.c.expand(I[1] - I[0], J[1] - J[0]).clone()

    def block_grad(self, I, J, M):
        self.g += self.c * M.sum()

    def finish(self):
        _accumulate(self.k.log_c, self.g)
