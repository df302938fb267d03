"""A user's physical model, and the kernels built from it (Section 2.1, eqs. 2, 7-9).

The model is a TOML file: `target = "theta"` and one `[[term]]` per basis function of phi, each a
product of factors `{var, coef, order, power, fn, scale}` (docs/physics.md: every key, and the
kernel each factor becomes). From one file we build

* `derivative_features(...)`: phi(q, qd, qdd) with causal filtered derivatives (eq. 7), for the
  derivative-based PI/SP baselines;
* `derivative_free_kernel(...)`: the PI kernel by the paper's three guidelines (eq. 8):
    1. a position/velocity/acceleration factor of degree p becomes k_poly^p on that variable's
       history; a factor of derivative order r reads the history's r-th backward differences
       (the causal FIRs that annihilate polynomials of degree < r), order 0 the whole history;
    2. the kernel reads the history of the factor's own variable;
    3. a factor g(q) becomes k_poly^p on g of the newest sample, g(q_k).
  A factor g(qd) of a *derivative* (e.g. Coulomb friction sign(qd)) is neither a polynomial nor a
  transform of the position; we apply g to the history of order-th backward differences,
  g((q_k - q_{k-1})/dt, ...), which keeps the kernel derivative-free in the sense of the paper
  (no filter to design). docs/decisions.md has why, with the figures that decided each rule.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import torch

from .errors import ModelError
from .features import (FixedR, filtered_derivative_rows, fir_lags_for, increments_matrix,
                       make_feature_map)
from .kernels import (RBF, TRANSFORMS, Block, Concat, Constant, Difference, InputMap, Kernel,
                      LinearCombination, Poly, Product, Projected, Semiparametric, Sum,
                      Transform)

MODEL_KINDS = ("der", "np", "pi", "sp", "pi-der", "sp-der")
DEFAULT_DER_POLE = 0.6


@dataclass(frozen=True)
class Factor:
    """One factor of a term: g(scale * s)^power, s = the order-th derivative of sum_i coef_i var_i.

    `var` is a tuple of positions (one name for a plain factor, several for a sum such as
    q2 + q3); `coef` their integer coefficients (all 1 unless given). A plain name is accepted.
    """

    var: tuple[str, ...]
    order: int = 0
    power: int = 1
    fn: str | None = None
    scale: float = 1.0
    coef: tuple[int, ...] | None = None

    def __post_init__(self):
        var = (self.var,) if isinstance(self.var, str) else tuple(self.var)
        coef = (1,) * len(var) if self.coef is None else tuple(int(c) for c in self.coef)
        object.__setattr__(self, "var", var)
        object.__setattr__(self, "coef", coef)

    @property
    def is_sum(self) -> bool:
        return self.coef != (1,)

    def describe(self) -> str:
        """'q1', "q1''", "(q1 - q2)'", 'cos(q2 + q3)', 'sin(2*(q1 + q2))^2', '(q1 + q2)', ..."""
        s, sum_ = _linear_text(self.var, self.coef), self.is_sum

        def atom(text):
            return f"({text})" if sum_ else text
        if self.order:
            s, sum_ = atom(s) + "'" * self.order, False
        if self.fn is not None:
            s, sum_ = f"{self.fn}({s if self.scale == 1 else f'{self.scale:g}*' + atom(s)})", False
        s = atom(s)
        return s if self.power == 1 else f"{s}^{self.power}"


def _linear_text(names, coef) -> str:
    """'q2', 'q2 + q3', 'q1 - 2*q2', '2*q1' for sum_i coef_i name_i."""
    parts = []
    for i, (n, c) in enumerate(zip(names, coef)):
        mag = "" if abs(c) == 1 else f"{abs(c)}*"
        sign = ("-" if c < 0 else "") if i == 0 else (" - " if c < 0 else " + ")
        parts.append(f"{sign}{mag}{n}")
    return "".join(parts)


@dataclass(frozen=True)
class Term:
    factors: tuple[Factor, ...]

    def describe(self) -> str:
        return " * ".join(f.describe() for f in self.factors) or "1"


@dataclass(frozen=True)
class PhysicalModel:
    """The basis functions phi of a physical model, f = phi^T w (eq. 2)."""

    target: str
    terms: tuple[Term, ...]
    text: str = ""
    source: str = "<string>"

    @classmethod
    def from_toml(cls, text: str, source: str = "<string>") -> "PhysicalModel":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ModelError(f"{source}: not valid TOML ({exc})") from None
        target = doc.get("target")
        if not isinstance(target, str) or not target:
            raise ModelError(f"{source}: needs a string `target = \"COLUMN\"`")
        raw_terms = doc.get("term")
        if not isinstance(raw_terms, list) or not raw_terms:
            raise ModelError(f"{source}: needs at least one [[term]]")
        unknown_top = set(doc) - {"target", "term", "name", "description"}
        if unknown_top:
            raise ModelError(f"{source}: unknown keys {sorted(unknown_top)}")
        terms = tuple(_parse_term(t, i, source) for i, t in enumerate(raw_terms, 1))
        return cls(target=target, terms=terms, text=text, source=source)

    @classmethod
    def load(cls, path) -> "PhysicalModel":
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ModelError(f"{p}: cannot read the physical model ({exc.strerror})") from None
        return cls.from_toml(text, str(p))

    def variables(self) -> set[str]:
        return {v for t in self.terms for f in t.factors for v in f.var}

    def check_variables(self, layout: dict[str, slice]) -> None:
        """ModelError naming every variable the terms use that the windows do not hold."""
        unknown, where = [], []
        for i, term in enumerate(self.terms, 1):
            missing = [v for f in term.factors for v in f.var if v not in layout]
            if missing:
                where.append(f"term {i}: {term.describe()}")
                unknown += [v for v in missing if v not in unknown]
        if unknown:
            raise ModelError(
                f"{self.source}: unknown variables {unknown} ({'; '.join(where)}); the model's "
                f"positions/inputs are {', '.join(layout)}")

    def phi(self, derivs: dict, n: int, dtype=torch.float64) -> torch.Tensor:
        """phi(q, qd, qdd) of eq. 7 at n samples, one column per term, from given derivatives:
        ``derivs`` maps each variable to an (n, 3) tensor [q, qd, qdd] (the derivative
        baselines' filtered differences, or a simulator's true state)."""
        cols = []
        for term in self.terms:
            val = torch.ones(n, dtype=dtype)
            for f in term.factors:
                # the derivatives of sum_i c_i q_i are sum_i c_i of theirs (linear filters)
                x = sum(c * derivs[v][:, f.order] for v, c in zip(f.var, f.coef))
                if f.fn is not None:
                    x = TRANSFORMS[f.fn](f.scale * x)
                val = val * x ** f.power
            cols.append(val)
        return torch.stack(cols, dim=1)


FACTOR_KEYS = ("var", "coef", "order", "power", "fn", "scale")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _parse_factor(f, where: str) -> Factor:
    """One factor table: `var` a name or a list of names (their sum), `coef` integers for a
    signed sum, `order` 0-2, `power` >= 1, `fn` a known transform, `scale` a number."""
    if not isinstance(f, dict) or "var" not in f:
        raise ModelError(f"{where}: each factor is a table with at least `var`")
    extra = set(f) - set(FACTOR_KEYS)
    if extra:
        raise ModelError(f"{where}: unknown factor keys {sorted(extra)}; known: {', '.join(FACTOR_KEYS)}")
    var = f["var"]
    names = [var] if isinstance(var, str) else var
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise ModelError(f"{where}: var must be a position name or a non-empty list of names "
                         f"(got {var!r})")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ModelError(f"{where}: var lists {twice} more than once (use coef for multiples)")
    coef = f.get("coef")
    if coef is not None:
        if not isinstance(coef, list) or len(coef) != len(names):
            raise ModelError(f"{where}: coef must be a list of {len(names)} integer(s), one per "
                             f"name in var (got {coef!r})")
        if not all(_is_int(c) and c != 0 for c in coef):
            raise ModelError(f"{where}: coef entries must be non-zero integers (got {coef!r})")
    order, power = f.get("order", 0), f.get("power", 1)
    if not _is_int(order) or order not in (0, 1, 2):
        raise ModelError(f"{where}: order must be 0, 1 or 2 (got {order!r})")
    if not _is_int(power) or power < 1:
        raise ModelError(f"{where}: power must be a positive integer (got {power!r})")
    fn = f.get("fn")
    if fn is not None and fn not in TRANSFORMS:
        raise ModelError(f"{where}: unknown fn {fn!r}; known: {', '.join(TRANSFORMS)}")
    scale = f.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise ModelError(f"{where}: scale must be a finite number (got {scale!r})")
    if "scale" in f and fn is None:
        raise ModelError(f"{where}: scale is the frequency of a transform: it needs fn")
    return Factor(tuple(names), order, power, fn, float(scale), tuple(coef) if coef else None)


def _parse_term(raw, index: int, source: str) -> Term:
    where = f"{source}: term {index}"
    if not isinstance(raw, dict) or set(raw) - {"factors", "name"}:
        raise ModelError(f"{where}: a [[term]] holds `factors = [...]` (and an optional name)")
    factors = raw.get("factors", [])
    if not isinstance(factors, list):
        raise ModelError(f"{where}: `factors` must be a list of tables")
    return Term(tuple(_parse_factor(f, where) for f in factors))


# ----------------------------------------------------------------------------- derivative-free
def _history(f: Factor, layout) -> InputMap:
    """The history the factor reads: its variable's block, or for a sum sum_i c_i q_i the same
    linear map of the blocks (the derivatives of a sum are the sums of the derivatives, so every
    order below treats it like one position)."""
    if not f.is_sum:
        return Block(f.var[0], layout)
    return LinearCombination(f.var, f.coef, layout)


def _factor_input(f: Factor, layout, dt: float) -> InputMap:
    """What the polynomial kernel of one factor reads (guidelines 1-3; docs/decisions.md):

    q (order 0)     the history in its difference basis [q_k, q_k - q_{k-1}, ...] (level kept);
    q^(r), r > 0    r-th backward differences of the history, Delta^r q_{k-j} / dt^r: exactly the
                    causal FIRs that annihilate polynomials of degree < r (still learned, still
                    derivative-free), so a velocity term cannot use the position level, nor an
                    acceleration term a ramp, as a stand-in for a position term;
    g(q)            g of the newest sample, g(q_k): a static function of the position (a FIR on
                    g(q_{k-j}) mixed sin(q) with velocity-like differences of sin(q));
    g(q^(r))        g applied to the history of r-th differences (e.g. sign(qd)).
    """
    h: InputMap = _history(f, layout)
    if f.fn is None:
        if f.order == 0:
            return Projected(h, FixedR(increments_matrix(h.out_dim - 1)))
        return Difference(h, f.order, dt)
    return Transform(Difference(h, f.order, dt) if f.order else _Head(h, 0), f.fn, f.scale)


def _probe(layout) -> torch.Tensor:
    """A fixed random window matrix (64, D) on which two input maps are compared: 64 rows, so
    that even sign() features of two different maps (one bit per value) cannot agree by chance."""
    width = max(sl.stop for sl in layout.values())
    return torch.randn(64, width, generator=torch.Generator().manual_seed(1234), dtype=torch.float64)


def _term_signature(parts: list[Poly], probe: torch.Tensor) -> tuple:
    """What a product of polynomial kernels is as a function: each factor's degree and its input
    map's values on the probe windows, sorted (a product does not depend on its order). Two terms
    with equal signatures build the same kernel whatever `_factor_input` reads; only bytes and
    ints are compared, so every factor has one."""
    with torch.no_grad():
        return tuple(sorted((p.degree, tuple(p.inputs(probe).shape),
                             p.inputs(probe).numpy().tobytes()) for p in parts))


def derivative_free_kernel(model: PhysicalModel, layout, dt: float) -> Kernel:
    """k_PI on histories by the three guidelines of Section 2.1 (eq. 8, with the erratum in
    docs/physics.md)."""
    model.check_variables(layout)
    terms, seen, probe = [], set(), _probe(layout)
    for i, term in enumerate(model.terms, 1):
        try:
            parts = [Poly(_factor_input(f, layout, dt), degree=f.power) for f in term.factors]
        except ModelError as exc:
            raise ModelError(f"{model.source}: term {i} ({term.describe()}): {exc}") from None
        # Terms that map to the same kernel span the same functions: keep one, as a sum of
        # identical kernels only adds redundancy (qd and qdd read different differences).
        signature = _term_signature(parts, probe)
        if signature in seen:
            continue
        seen.add(signature)
        if not parts:
            terms.append(Constant())
        else:
            terms.append(parts[0] if len(parts) == 1 else Product(*parts))
    return terms[0] if len(terms) == 1 else Sum(*terms)


# ----------------------------------------------------------------------------- derivative-based
class PhiFeatures(InputMap):
    """phi(q, qd, qdd) of eq. 7 with causal filtered differences (fixed poles)."""

    def __init__(self, model: PhysicalModel, layout, dt: float, lags: int, pole: float):
        super().__init__()
        model.check_variables(layout)
        self.model = model
        self.blocks = torch.nn.ModuleDict({v: Block(v, layout) for v in sorted(model.variables())})
        self.register_buffer("D", filtered_derivative_rows(lags, dt, pole, pole))
        self.out_dim = len(model.terms)
        for i, term in enumerate(model.terms, 1):
            for f in term.factors:
                short = [v for v in f.var if f.order > 0 and self.blocks[v].out_dim < lags + 1]
                if short:
                    raise ModelError(f"{model.source}: term {i} ({term.describe()}): "
                                     f"{f.describe()} needs the filtered derivatives of "
                                     f"{short[0]!r}, whose windows hold "
                                     f"{self.blocks[short[0]].out_dim} sample(s) of the "
                                     f"{lags + 1} they need")

    def _derivatives(self, h):
        """[q, qd, qdd] of a history block; an input block without history gives [u_k]."""
        n = self.D.shape[1]
        return h[:, :n] @ self.D.T if h.shape[1] >= n else h[:, :1]

    def forward(self, X):
        derivs = {v: self._derivatives(b(X)) for v, b in self.blocks.items()}
        return self.model.phi(derivs, X.shape[0], X.dtype)


def derivative_inputs(names, layout, dt: float, lags: int, pole: float) -> InputMap:
    """[q, qd, qdd] by fixed-pole filtered differences for each named history block."""
    R = filtered_derivative_rows(lags, dt, pole, pole)
    return Concat([Projected(_Head(Block(n, layout), lags), FixedR(R)) for n in names])


class _Head(InputMap):
    """The newest lags+1 samples of a history block."""

    def __init__(self, inner: InputMap, lags: int):
        super().__init__()
        self.inner, self.n = inner, lags + 1
        self.out_dim = min(inner.out_dim, self.n)

    def forward(self, X):
        return self.inner(X)[:, : self.n]


def der_lags(pole: float) -> int:
    """History length the fixed-pole filters need (tail below 1e-3)."""
    return fir_lags_for(pole)


# ----------------------------------------------------------------------------- model kinds
def build_kernel(kind: str, layout: dict[str, slice], positions, inputs, dt: float, *,
                 physics: PhysicalModel | None = None, r_kind: str = "structured",
                 lags: int = 10, der_pole: float = DEFAULT_DER_POLE, rank: int = 3) -> Kernel:
    """The kernel of a model kind.

    der     RBF on filtered-difference [q, qd, qdd] of each position, plus inputs (f_der)
    np      RBF on xi = R q_{k-} of each position, plus inputs (eq. 6)
    pi      derivative-free PI kernel from the physical model (eq. 8)
    sp      pi + np (eq. 9)
    pi-der  linear kernel on the derivative-based phi (eq. 7)
    sp-der  pi-der + der
    """
    if kind not in MODEL_KINDS:
        raise ModelError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")
    if kind in PHYSICS_KINDS and physics is None:
        raise ModelError(f"model {kind!r} needs a physical model (--physics FILE.toml)")
    input_maps = [Block(u, layout) for u in inputs]
    if kind in ("der", "pi-der", "sp-der"):
        short = [q for q in positions if layout[q].stop - layout[q].start <= der_lags(der_pole)]
        if short:
            raise ModelError(f"the filtered derivatives (pole {der_pole:g}) need "
                             f"{der_lags(der_pole)} lags; the windows of {short[0]!r} hold fewer")

    def rbf_der():
        return RBF(Concat([derivative_inputs(positions, layout, dt, der_lags(der_pole), der_pole),
                           *input_maps]))

    def rbf_np():
        feats = [Projected(_Head(Block(q, layout), lags), make_feature_map(r_kind, lags, dt, rank))
                 for q in positions]
        return RBF(Concat([*feats, *input_maps]))

    if kind == "der":
        return rbf_der()
    if kind == "np":
        return rbf_np()
    if kind == "pi":
        return derivative_free_kernel(physics, layout, dt)
    if kind == "sp":
        return Semiparametric(derivative_free_kernel(physics, layout, dt), rbf_np())
    phi = Poly(PhiFeatures(physics, layout, dt, der_lags(der_pole), der_pole), degree=1)
    return phi if kind == "pi-der" else Semiparametric(phi, rbf_der())


PHYSICS_KINDS = ("pi", "sp", "pi-der", "sp-der")


def centers_targets(kind: str) -> bool:
    """Whether a model kind's GP subtracts the target mean: only the purely nonparametric ones.

    A physics kernel is a sum of homogeneous polynomials of its basis functions, which cannot
    represent a constant: centring would add one (e.g. the mean of Delta theta is 14.9 rad /
    4200 samples when the training pendulum turned over, and the quick seed-2 f_PI collapsed to
    NLL/n -1.07 with the gravity and coupling terms switched off; -2.20 uncentred). A physical
    model that needs an offset says so with an empty [[term]] (a constant kernel).
    """
    return kind not in PHYSICS_KINDS


def lags_needed(kind: str, lags: int, der_pole: float = DEFAULT_DER_POLE) -> int:
    """History length the windows must hold for a model kind (der filters may need more)."""
    return max(lags, der_lags(der_pole)) if kind in ("der", "pi-der", "sp-der") else lags
