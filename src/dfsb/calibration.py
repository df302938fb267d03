"""Held-out calibration of the predictive variance (issue 11 item 5, "honest uncertainty").

ML-II point estimates of the hyperparameters are overconfident where a test run leaves the
training region (docs/decisions.md, "Honest uncertainty"). After a fit, the training windows
are held out in two designs, each the way a test file can leave them:

* "recording" (``holdout_folds``): with two or more recordings, one recording at a time (each in
  turn, pooled); with one recording, its last ``HOLDOUT_SHARE`` in time;
* "edge" (``edge_folds``): the ``HOLDOUT_SHARE`` of windows at the edges of the training region
  (the most outlying newest positions, by empirical rank), conditioned on the interior;

always with a gap of one window span, so that no held-out window shares a sample with the
conditioning windows. The GP is conditioned with its *fitted* hyperparameters (no refit: one
Cholesky of the rest, ``ExactGP.conditioned_on``) on the remaining windows and predicts the held-out ones:
z = (y - mean) / std, std of an observation (latent + noise). Each design gives a scale; c is
the larger (a test may leave the data either way), floored at 1.

A design's scale (``scale_from_z``, rule "quantile", the default) is the coverage-matching
quantile_0.95(|z|) / 1.96; c is floored at 1 (never below the model's own variance): the
one-step predictive std becomes c * sqrt(latent + noise), so 95 % of the held-out |z| fall
inside +-1.96 c. A quantile, not rms(z): the few large errors of real data (EMPS's
external-force pulse edges) would inflate rms(z) everywhere. Rule "rms" (c = max(1, rms z))
is kept for comparison. The means are untouched.

Method "latent" (``latent_correction``, ``Calibration.scales``; not the default, docs/decisions.md,
"Distance-aware calibration (session 7, varcal)"): per window c(x) = max(c, sqrt(alpha (1 + rho
r) / (1 + r))), r = the GP's latent / noise variance ratio at x, alpha and rho a 0.95-quantile
fit on the same held-out z (both designs pooled): the latent part may need more inflation than
the noise part where a window lies off the data. Measured at every fit, so a stored model can
switch (``Calibration.with_method``).

Input noise (``input_noise_calibration``, ``Calibration.input_noise``; on for pi and sp with
the source "resolution", ``model.INPUT_NOISE``; docs/decisions.md, "Noise on the inputs (session
12, nigp)"): the windows
are histories of noisy, quantised positions, and noise on an input x enters the target through
the mean's slope: to first order (McHutchon & Rasmussen 2011, "Gaussian process training with
input noise", NIGP) the predictive variance gains g(x)^T Sigma_x g(x), g = d mean / d x (autograd
of the posterior mean, ``input_term``), Sigma_x diagonal with one variance s_p per position p, the
same at every lag: v(x) = c_in^2 (latent + beta noise + sum_p s_p |g_p(x)|^2), beta: the share
of the fitted (homoscedastic) noise that is output noise, the rest being the input term's
average. s_p and beta from one of ``INPUT_SOURCES``: "heldout", the maximum of the held-out
designs' Gaussian likelihood of y - mean over s >= 0, beta >= ``BETA_MIN``
(``fit_input_variances``); "resolution", s_p the position noise read from the training windows
(4th differences, ``position_noise``) and beta = 1 - mean(term @ s) / noise over the training
windows (NIGP's noise refit with the input term, one step, the kernel kept); "additive", the
same s_p with beta = 1 (the term only adds). c_in: the "quantile" rule on the held-out z with
the term, floored at 1, as c.

Noise that rises as a joint stops (``low_speed_calibration``, ``Calibration.low_speed``; on for
sp with the variant "heldout-keep", ``model.LOW_SPEED``; docs/decisions.md, "Noise that rises as a joint stops (session
13, lowspeed)"): a joint held by static friction (stiction) has its torque anywhere within the
friction band, which no function of the motion says, so the noise part of the predictive
variance is made input-dependent: v(x) = c_ls^2 (latent [+ term s] + n0 f(x) / m), f(x) = 1 +
sum_p a_p exp(-(v_p / s_p)^2), v_p = |x_p,k - x_p,k-2| / (2 dt) the speed of position p at the
window's newest samples (``window_speeds``), n0 the noise part of the calibration below it
([beta] noise). a_p >= 0, s_p > 0 maximise the Gaussian likelihood (``fit_low_speed``) of the
held-out designs' residuals (source "heldout") or of the training windows' in-sample residuals
with a free level (source "train": a parametric fit to the squared residuals, as the "most
likely heteroscedastic GP", Kersting et al. 2007, fits a second GP); m = 1 (form "add": f only
widens) or f's mean over the training windows (form "mean": the ML-II noise stays their average).
c_ls: the quantile rule on the held-out z with the factor, floored at 1; form "keep" (m = 1):
floored at the calibration's own scale (c_in or c) as well, so no window's variance falls.

Noise that rises with speed (``high_speed_calibration``, ``Calibration.high_speed``; pi's and
sp's default "typical-ml", ``model.HIGH_SPEED``; docs/decisions.md, "Noise that rises with speed
(session 17, speednoise)" and "The high-speed term for pi and sp (session 19)"):
the mirror of the low-speed factor for a test run faster than the training data. On top of the
calibrated variance v_c(x) above (every part of it kept), v(x) = v_c(x) + c^2 n0 sum_p b_p
(v_p / r_p)^2, v_p the window's speed (``window_speeds``), r_p the RMS speed of position p over
the training windows, c^2 n0 the calibrated noise part (c the final std scale, n0 [beta] noise).
b_p >= 0 from the held-out designs' residuals (``HIGH_SPEED_DESIGNS``: the calibration's and the
20 % fastest windows, ``fast_folds``) under the Gaussian likelihood with variances v(x)
(``fit_high_speed``): variant "bound": each b_p raised one at a time to the largest value whose
NLL rise over the maximum is <= ``HIGH_SPEED_DELTA`` = 1.92 nats (the one-parameter 95 %
profile-likelihood bound; the others at the maximum), then together; "ml": the maximum itself.
Form "beyond" (variants "beyond-bound", "beyond-ml"): (max(0, v_p - m_p) / r_p)^2 in place of
(v_p / r_p)^2, m_p the largest speed of position p among the windows the GP is conditioned on
(at prediction every training window, ``train_speed_max``; in a held-out fold its conditioning
windows): 0 at every speed the data saw, rising only beyond. Form "typical" (variant
"typical-ml"): (max(0, v_p - s_p) / r_p)^2, s_p the RMS speed of the windows the GP is conditioned
on (at prediction s_p = r_p): 0 up to the typical speed, an edge that no single window sets.

Where c acts (``DynamicsModel.predictive``): one-step predictive distributions, i.e. ``dfsb
evaluate`` (NLPD, coverage_2sigma), ``dfsb predict``'s std, the test beds. Where it does not:
``DynamicsModel.predict`` (latent variance) and everything built on it, rollouts' particles and
control's GP-variance risk term: c is measured on one-step errors, not on how k-step errors
compound, and the risk term's weight was tuned on the uncalibrated variance
(docs/decisions.md, "Held-out calibration (session 6, recal)").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

HOLDOUT_SHARE = 0.2      # one recording: the last fifth of its windows in time is held out
MIN_WINDOWS = 20         # fewer held-out or conditioning windows than this: no calibration
COVERAGE = 0.95          # the "quantile" rule matches this two-sided coverage on held-out z
Z_COVERAGE = 1.959963984540054   # the standard normal's 0.975 quantile
RULES = ("quantile", "rms")
DEFAULT_RULE = "quantile"
CALIBRATE = True          # DynamicsModel.fit calibrates by default (docs/decisions.md, session 6)
FOLD_DESIGNS = ("recording", "edge")   # c = the larger of the two designs' scales
# "scale": one c for every window; "latent": c(x) = max(c, the latent correction at x's
# latent / noise ratio) (``latent_correction``; docs/decisions.md, "Distance-aware calibration
# (session 7, varcal)")
METHODS = ("scale", "latent")
DEFAULT_METHOD = "scale"
RHO_MAX = 10.0            # the latent part's scale is at most RHO_MAX times the noise part's
RHO_GRID = np.concatenate([[1.0], np.geomspace(1.05, RHO_MAX, 60)])
# Input noise (module doc): the sources of Sigma_x that ``input_noise_calibration`` measures
INPUT_SOURCES = ("heldout", "resolution", "additive")
INPUT_CHUNK = 2048        # windows per backward pass of ``input_term``
BETA_MIN = 0.05           # the output noise keeps at least this share of the fitted noise
# Noise that rises as a joint stops (module doc): where ``low_speed_calibration``'s a_p, s_p come
# from, and whether the fitted noise stays the training windows' average ("mean") or is only added
# to ("add"; "keep": and the std scale is never below the calibration's without the factor)
LOW_SPEED_SOURCES = ("heldout", "train")
LOW_SPEED_FORMS = ("add", "mean", "keep")
LOW_SPEED_VARIANTS = tuple(f"{s}-{f}" for s in LOW_SPEED_SOURCES for f in LOW_SPEED_FORMS)
LOW_SPEED_SPAN = 2        # v_p = |x_p,k - x_p,k-2| / (2 dt)
LOW_SPEED_GRID_N = 12     # candidate widths s_p per position (``speed_grid``)
LOW_SPEED_A_MAX = 1e3     # a_p <= this: a stuck joint's noise variance at most ~1000x the fitted one
LOW_SPEED_BINS = (0.0, 0.05, 0.10, 0.25, 0.5, 1.0)   # training-speed quantiles of ``speed_bins``
# Noise that rises with speed (module doc): the variants of ``high_speed_calibration``, the fold
# designs whose held-out residuals bound b_p, the profile-likelihood rise of the "bound" variant
HIGH_SPEED_VARIANTS = ("bound", "ml", "beyond-bound", "beyond-ml", "typical-ml")
HIGH_SPEED_DESIGNS = ("recording", "edge", "fast")
HIGH_SPEED_DELTA = 1.920729410347062    # chi-square(1) 0.95 quantile / 2
HIGH_SPEED_B_MAX = 1e4                  # b_p <= this (the bound's bracket)
HIGH_SPEED_BINS = (0.0, 0.5, 0.75, 0.9, 0.99, 1.0)   # training-speed quantiles of its by_speed


@dataclass
class Calibration:
    """A model's predictive-std scale ``scale`` = max(1, ``raw``) and how it was measured:
    ``raw`` the largest of the fold designs' scales (``by_fold``: per design its ``raw`` scale,
    ``z_rms``, ``coverage_2sigma`` of the held-out windows before scaling, ``n`` held-out
    windows and ``how`` they were held out), ``rule``. ``n``, ``folds``: over the designs used."""

    scale: float = 1.0
    raw: float = 1.0
    rule: str = DEFAULT_RULE
    by_fold: dict = field(default_factory=dict)
    method: str = "scale"
    latent: dict | None = None    # {alpha, rho, n} (``latent_correction``), used by method "latent"
    # the input-noise term (module doc) where on: {source, positions, var (s_p per position, in
    # position units^2), beta (output-noise share), scale (c_in), raw, by_fold}; None: off
    input_noise: dict | None = None
    # the low-speed noise factor (module doc) where on: {variant, source, form, positions, span,
    # a, s, norm, scale (c_ls), raw, by_fold, by_speed}; None: off
    low_speed: dict | None = None
    # the variance-only floor (``ExactGP.variance_floor``) where on: {margin, raised (parameter
    # name: its raised log scales, ``gp.raised_scales``), terms (how many were raised)}: every
    # held-out z above was measured on that floored variance; None: off
    variance_floor: dict | None = None
    # the high-speed noise term (module doc) where on: {variant, positions, span, r, b, unit,
    # by_fold, by_speed, ...}; None: off
    high_speed: dict | None = None

    def with_method(self, method: str) -> "Calibration":
        """The same measurement, applied by ``method`` ("scale" or "latent")."""
        if method not in METHODS:
            raise ValueError(f"calibration method must be one of {METHODS}, got {method!r}")
        return replace(self, method=method)

    def scales(self, ratio) -> np.ndarray:
        """Per window the std scale c(x) for the GP's latent / noise variance ratio ``ratio``
        at x: ``scale`` everywhere (method "scale"), or max(``scale``, sqrt(alpha (1 + rho r) /
        (1 + r))) (method "latent": the noise part scaled by alpha, the latent part by alpha rho,
        never below the single scale)."""
        ratio = np.asarray(ratio, dtype=np.float64)
        c = np.full(ratio.shape, self.scale)
        if self.method == "latent" and self.latent:
            a, rho = float(self.latent["alpha"]), float(self.latent["rho"])
            c = np.maximum(c, np.sqrt(a * (1.0 + rho * ratio) / (1.0 + ratio)))
        return c

    def variance(self, latent, noise: float, term=None, speed=None) -> np.ndarray:
        """The calibrated predictive variance at windows with the GP's ``latent`` variance and
        ``noise`` variance: c(x)^2 (latent + noise) (``scales``), or, with ``input_noise`` on,
        c_in^2 (latent + beta noise + term @ s), ``term`` the (n, positions) |g_p(x)|^2 of
        ``input_term``; with ``low_speed`` on, c_ls^2 (latent [+ term @ s] + n0 f(x) / m), n0 =
        [beta] noise, f = ``low_speed_factor`` at the windows' ``speed`` (``window_speeds``);
        with ``high_speed`` on, plus unit sum_p b_p (v_p / r_p)^2 (``high_speed_term``; form
        "beyond": v_p - m_p where above m_p, the training windows' largest speed, else 0; form
        "typical": v_p - r_p where above r_p, their RMS speed, else 0)."""
        if self.high_speed is not None:
            if speed is None:
                raise ValueError("the high-speed noise needs the windows' speeds")
            hs = self.high_speed
            below = replace(self, high_speed=None).variance(latent, noise, term, speed)
            beyond = {"beyond": hs.get("train_speed_max"), "typical": hs["r"]}.get(hs.get("form"))
            return below + float(hs["unit"]) * high_speed_term(speed, hs["b"], hs["r"], beyond)
        latent = np.asarray(latent, dtype=np.float64)
        if self.low_speed is not None:
            if speed is None:
                raise ValueError("the low-speed noise needs the windows' speeds")
            ls, inp = self.low_speed, self.input_noise
            u, n0 = latent, noise
            if inp is not None:
                if term is None:
                    raise ValueError("the input-noise calibration needs the mean's input term")
                u = latent + np.asarray(term) @ np.asarray(inp["var"], dtype=np.float64)
                n0 = noise * float(inp.get("beta", 1.0))
            f = low_speed_factor(speed, ls["a"], ls["s"]) / float(ls.get("norm", 1.0))
            return (u + n0 * f) * float(ls["scale"]) ** 2
        if self.input_noise is None:
            return (latent + noise) * self.scales(latent / noise) ** 2
        if term is None:
            raise ValueError("the input-noise calibration needs the mean's input term")
        s = np.asarray(self.input_noise["var"], dtype=np.float64)
        beta = float(self.input_noise.get("beta", 1.0))
        return (latent + beta * noise + np.asarray(term) @ s) * float(self.input_noise["scale"]) ** 2

    def with_input_noise(self, measured: dict | None) -> "Calibration":
        """The same measurement with the input-noise term ``measured`` (one source's entry of
        ``input_noise_calibration``) on, or off (None)."""
        return replace(self, input_noise=dict(measured) if measured else None)

    def with_low_speed(self, measured: dict | None) -> "Calibration":
        """The same measurement with the low-speed noise ``measured`` (one variant's entry of
        ``low_speed_calibration``) on, or off (None)."""
        return replace(self, low_speed=dict(measured) if measured else None)

    def with_high_speed(self, measured: dict | None) -> "Calibration":
        """The same measurement with the high-speed noise ``measured`` (one variant's entry of
        ``high_speed_calibration``) on, or off (None)."""
        return replace(self, high_speed=dict(measured) if measured else None)

    @property
    def noise_unit(self) -> float:
        """The calibrated noise part's factor: (the final std scale)^2 times the share of the
        fitted noise kept as output noise (beta with the input-noise term, else 1)."""
        if self.low_speed is not None:
            c = float(self.low_speed["scale"])
        elif self.input_noise is not None:
            c = float(self.input_noise["scale"])
        else:
            c = float(self.scale)
        beta = float(self.input_noise.get("beta", 1.0)) if self.input_noise else 1.0
        return c * c * beta

    @property
    def n(self) -> int:
        return int(sum(f["n"] for f in self.by_fold.values()))

    @property
    def folds(self) -> str:
        return "; ".join(f["how"] for f in self.by_fold.values()) or "none"

    def to_json(self) -> dict:
        d = asdict(self)
        d.update(n=self.n, folds=self.folds)
        for key in ("input_noise", "low_speed", "variance_floor", "high_speed"):   # off: as a dfsb without it wrote
            if d[key] is None:
                del d[key]
        return d

    @classmethod
    def from_json(cls, d: dict | None) -> "Calibration":
        """A stored calibration; None (files written before it): scale 1."""
        if not d:
            return cls()
        return cls(scale=float(d["scale"]), raw=float(d["raw"]), rule=d.get("rule", DEFAULT_RULE),
                   by_fold=dict(d.get("by_fold", {})), method=d.get("method", "scale"),
                   latent=dict(d["latent"]) if d.get("latent") else None,
                   input_noise=dict(d["input_noise"]) if d.get("input_noise") else None,
                   low_speed=dict(d["low_speed"]) if d.get("low_speed") else None,
                   variance_floor=dict(d["variance_floor"]) if d.get("variance_floor") else None,
                   high_speed=dict(d["high_speed"]) if d.get("high_speed") else None)


def holdout_folds(origin: np.ndarray, span: int, share: float = HOLDOUT_SHARE,
                  min_windows: int = MIN_WINDOWS) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Held-out folds of training windows with origins (file, step k): [(held, conditioning)]
    index arrays, and a description. Two or more files: each file held out in turn, conditioned
    on the others. One file: its last ``share`` of windows (by step), conditioned on the windows
    at least ``span`` steps before the first of them (a window at step k reads samples
    k - first_step .. k + 1, span = first_step + 2: no sample is shared). Folds with fewer than
    ``min_windows`` held-out or conditioning windows are dropped."""
    origin = np.asarray(origin)
    files = np.unique(origin[:, 0])
    folds = []
    if len(files) >= 2:
        for f in files:
            held = np.flatnonzero(origin[:, 0] == f)
            cond = np.flatnonzero(origin[:, 0] != f)
            if len(held) >= min_windows and len(cond) >= min_windows:
                folds.append((held, cond))
        return folds, f"leave one recording out ({len(folds)} of {len(files)})"
    steps = origin[:, 1]
    order = np.argsort(steps, kind="stable")
    n_held = int(math.ceil(share * len(steps)))
    if n_held < min_windows:
        return [], "none (too few windows)"
    start = steps[order[len(steps) - n_held]]
    held = np.flatnonzero(steps >= start)
    cond = np.flatnonzero(steps <= start - span)
    if len(cond) < min_windows:
        return [], "none (too few windows)"
    return [(held, cond)], f"last {share:.0%} of the recording, gap {span} steps"


def fold_with_gap(held: np.ndarray, origin: np.ndarray, span: int) -> tuple[np.ndarray, np.ndarray]:
    """(held, conditioning) index arrays: the windows ``held`` and every other window that shares
    no sample with any of them (same file and steps >= ``span`` apart, or another file)."""
    origin = np.asarray(origin)
    held = np.sort(np.asarray(held, dtype=np.int64))
    keep = np.ones(len(origin), dtype=bool)
    keep[held] = False
    for f in np.unique(origin[held, 0]):
        hk = np.sort(origin[held[origin[held, 0] == f], 1])
        same = np.flatnonzero((origin[:, 0] == f) & keep)
        k = origin[same, 1]
        pos = np.searchsorted(hk, k)
        near = np.full(len(k), np.iinfo(np.int64).max)
        has_right = pos < len(hk)
        near[has_right] = hk[pos[has_right]] - k[has_right]
        has_left = pos > 0
        near[has_left] = np.minimum(near[has_left], k[has_left] - hk[pos[has_left] - 1])
        keep[same[near < span]] = False
    return held, np.flatnonzero(keep)


def edge_folds(X: np.ndarray, origin: np.ndarray, columns, span: int, share: float = HOLDOUT_SHARE,
               min_windows: int = MIN_WINDOWS) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """One fold that leaves the training region's edges, the way an off-region test does:
    the ``share`` of windows whose values in ``columns`` of X (e.g. each position's newest
    sample) are the most outlying (max over columns of the two-sided empirical rank), conditioned
    on the windows that share no sample with any of them (``fold_with_gap``)."""
    X, origin = np.asarray(X), np.asarray(origin)
    n = len(X)
    ranks = np.argsort(np.argsort(X[:, list(columns)], axis=0, kind="stable"), axis=0) / max(n - 1, 1)
    out = np.max(np.abs(ranks - 0.5), axis=1)
    n_held = int(math.ceil(share * n))
    held, cond = fold_with_gap(np.argsort(-out, kind="stable")[:n_held], origin, span)
    if n_held < min_windows or len(cond) < min_windows:
        return [], "none (too few windows)"
    return [(held, cond)], f"range edges ({share:.0%} most outlying), gap {span} steps"


def held_out_predictions(gp, folds, groups=None):
    """Per fold: (y, mean, latent) of its held-out windows in the targets' units, the GP
    conditioned on the fold's other windows with its fitted hyperparameters (no refit; the
    latent variance the variance-only floor's where ``gp.variance_floor`` is set, ``ExactGP.floored``);
    with ``groups``, also the windows' ``input_term`` under that conditioned GP."""
    out = []
    for held, cond in folds:
        sub = gp.conditioned_on(cond)
        idx = torch.as_tensor(held, dtype=torch.long, device=gp.X.device)
        mean, latent = sub.predict(gp.X[idx], floored=True)
        row = (gp.targets()[idx], mean, latent)
        out.append(row if groups is None else row + (input_term(sub, gp.X[idx], groups),))
    return out


def held_out_residuals(gp, folds_by: dict, groups, payload) -> dict:
    """{design: (e, *arrays, how)} over ``folds_by`` ({design: (folds, how)}, empty designs
    skipped): per fold the held-out residuals e = y - mean of the GP conditioned on the fold's
    other windows (``held_out_predictions``, with the windows' ``input_term`` where ``groups`` is
    given) and the arrays ``payload(held, cond, latent, term)`` returns (latent as numpy, term
    None without ``groups``; its first a variance), each concatenated over the folds and kept
    where e and that variance are finite; a design with no such window is left out. The one loop
    of the input-noise, low- and high-speed calibrations."""
    data = {}
    for name, (folds, how) in folds_by.items():
        if not folds:
            continue
        with torch.no_grad():
            rows = held_out_predictions(gp, folds, groups)
        e, parts = [], []
        for (held, cond), row in zip(folds, rows):
            y, mean, latent = row[:3]
            e.append((y - mean).cpu().numpy())
            parts.append(payload(held, cond, latent.cpu().numpy(), row[3] if groups is not None else None))
        e = np.concatenate(e)
        arrays = [np.concatenate(a) for a in zip(*parts)]
        ok = np.isfinite(e) & np.isfinite(arrays[0])
        if ok.any():
            data[name] = (e[ok], *(a[ok] for a in arrays), how)
    return data


def held_out_rmse(gp, folds) -> float:
    """RMS of y - mean over every held-out window of ``folds`` (``held_out_predictions``,
    pooled; the targets' units)."""
    err = [(y - mean).cpu().numpy() for y, mean, _ in held_out_predictions(gp, folds)]
    return float(np.sqrt(np.mean(np.concatenate(err) ** 2)))


def held_out_z(gp, folds, with_ratio: bool = False):
    """z = (y - mean) / sqrt(latent + noise) of every held-out window, pooled over ``folds``
    (standardised units: the fitted standardisation is kept, so it cancels); ``with_ratio``:
    (z, latent / noise of the conditioned GP at each held-out window)."""
    out, ratio = [], []
    noise = gp.target_noise_var
    for y, mean, latent in held_out_predictions(gp, folds):
        out.append(((y - mean) / (latent + noise).sqrt()).cpu().numpy())
        ratio.append((latent / noise).cpu().numpy())
    z = np.concatenate(out) if out else np.zeros(0)
    if with_ratio:
        return z, np.concatenate(ratio) if ratio else np.zeros(0)
    return z


def latent_correction(z: np.ndarray, ratio: np.ndarray, grid=None) -> dict | None:
    """The two-part correction of held-out z: c(r)^2 = alpha (1 + rho r) / (1 + r), r = latent /
    noise at the window (the noise part's variance scaled by alpha, the latent part's by alpha
    rho, rho in ``grid``, default ``RHO_GRID``: 1 .. ``RHO_MAX``), fitted as the 0.95 quantile
    regression of log|z| on log c(r): for each rho, sqrt(alpha) = q95(|z| / shape) / 1.96 (the
    "quantile" rule on the reshaped z), and the rho of least pinball loss (a quantile fit, so a
    few large errors do not dominate). {alpha, rho, n}; None without 20 finite z."""
    z, ratio = np.asarray(z, dtype=np.float64), np.asarray(ratio, dtype=np.float64)
    ok = np.isfinite(z) & np.isfinite(ratio) & (ratio >= 0)
    if ok.sum() < MIN_WINDOWS:
        return None
    lz, r = np.log(np.maximum(np.abs(z[ok]), 1e-300)), ratio[ok]
    best = None
    for rho in RHO_GRID if grid is None else grid:
        e = lz - 0.5 * np.log((1.0 + rho * r) / (1.0 + r))
        a = np.quantile(e, COVERAGE)
        loss = float(np.mean(np.where(e > a, COVERAGE * (e - a), (1 - COVERAGE) * (a - e))))
        if best is None or loss < best[0] - 1e-12:
            best = (loss, a, float(rho))
    return {"alpha": float(np.exp(2 * best[1]) / Z_COVERAGE ** 2), "rho": best[2],
            "n": int(ok.sum())}


def scale_from_z(z: np.ndarray, rule: str = DEFAULT_RULE) -> float:
    """The rule's raw scale (before the floor at 1): "quantile": quantile_0.95(|z|) / 1.96;
    "rms": sqrt(mean z^2)."""
    if rule not in RULES:
        raise ValueError(f"calibration rule must be one of {RULES}, got {rule!r}")
    z = np.asarray(z, dtype=np.float64)
    if rule == "rms":
        return float(np.sqrt(np.mean(z * z)))
    return float(np.quantile(np.abs(z), COVERAGE) / Z_COVERAGE)


def z_summary(z: np.ndarray, rule: str, how: str) -> dict:
    """{raw (the rule's scale, ``scale_from_z``), z_rms, coverage_2sigma, n, how} of one fold
    design's held-out z (every calibration's per-design record)."""
    return {"raw": scale_from_z(z, rule), "z_rms": float(np.sqrt(np.mean(z * z))),
            "coverage_2sigma": float(np.mean(np.abs(z) <= 2.0)), "n": int(len(z)), "how": how}


def fold_summary(gp, folds, how: str, rule: str = DEFAULT_RULE, _zr: list | None = None) -> dict | None:
    """{raw, z_rms, coverage_2sigma, n, how} of one fold design; None without finite z.
    ``_zr``: a list to which the design's (z, latent / noise ratio) is appended."""
    if not folds:
        return None
    with torch.no_grad():
        z, ratio = held_out_z(gp, folds, with_ratio=True)
    keep = np.isfinite(z)
    z, ratio = z[keep], ratio[keep]
    if len(z) == 0:
        return None
    if _zr is not None:
        _zr.append((z, ratio))
    return z_summary(z, rule, how)


def design_folds(gp, origin: np.ndarray, span: int, columns=None, designs=None) -> dict:
    """{design: (folds, how)} of the fold ``designs`` (None: ``FOLD_DESIGNS``): "recording"
    (``holdout_folds``) and "edge" (``edge_folds`` on the window columns ``columns`` of the
    GP's training windows; skipped when None)."""
    designs = FOLD_DESIGNS if designs is None else designs
    out = {}
    if "recording" in designs:
        out["recording"] = holdout_folds(origin, span)
    if "edge" in designs and columns is not None and len(columns):
        out["edge"] = edge_folds(gp.X.cpu().numpy(), origin, columns, span)
    return out


def calibrate(gp, origin: np.ndarray, span: int, columns=None, rule: str = DEFAULT_RULE,
              designs=None, method: str | None = None) -> Calibration:
    """The held-out calibration of a fitted ``gp`` whose training windows have ``origin``:
    c = max(1, the largest scale of the fold ``designs``), "recording" (``holdout_folds``) and
    "edge" (``edge_folds`` on the window columns ``columns``, e.g. each position's newest
    sample; skipped when None); ``designs`` None: ``FOLD_DESIGNS`` as set when called.
    Also the ``latent_correction`` of the designs' pooled held-out z, used where ``method``
    (None: ``DEFAULT_METHOD``) is "latent" (``Calibration.scales``)."""
    method = DEFAULT_METHOD if method is None else method
    if method not in METHODS:
        raise ValueError(f"calibration method must be one of {METHODS}, got {method!r}")
    by_fold, zr = {}, []
    for name, (folds, how) in design_folds(gp, origin, span, columns, designs).items():
        out = fold_summary(gp, folds, how, rule, _zr=zr)
        if out:
            by_fold[name] = out
    if not by_fold:
        return Calibration(rule=rule, method=method)
    raw = max(f["raw"] for f in by_fold.values())
    # measured for either method (a few ms), so a stored model can switch (``with_method``)
    latent = latent_correction(np.concatenate([z for z, _ in zr]), np.concatenate([r for _, r in zr]))
    return Calibration(scale=max(1.0, raw), raw=raw, rule=rule, by_fold=by_fold, method=method,
                       latent=latent)


# ------------------------------------------------------------------ noise on the inputs (NIGP)
def input_term(gp, X, groups) -> np.ndarray:
    """(n, len(groups)): per window of X (prepared, as the GP reads them) and column group p,
    |g_p(x)|^2 = sum_{j in group p} (d mean / d x_j)^2, the mean's gradient in target units by
    autograd (``mean_function``; rows are independent, so one backward pass of the summed mean
    per chunk gives every row's gradient). The first-order variance that input noise of
    variance s_p on each column of group p adds is term @ s (McHutchon & Rasmussen 2011)."""
    X = torch.as_tensor(X, dtype=torch.float64)
    mean = gp.mean_function()
    out = []
    with torch.enable_grad():
        for chunk in torch.split(X, INPUT_CHUNK):
            x = chunk.detach().clone().requires_grad_(True)
            (g,) = torch.autograd.grad(mean(x).sum(), x)
            g2 = (g * g).detach()
            out.append(torch.stack([g2[:, list(cols)].sum(1) for cols in groups], 1))
    if not out:
        return np.zeros((0, len(groups)))
    return torch.cat(out).cpu().numpy()


def position_noise(X, groups) -> np.ndarray:
    """Per column group (one position's history, consecutive samples): the variance of its
    measurement noise read from the windows, mean (4th difference)^2 / 70 (white noise of
    variance s has var(Delta^4) = 70 s; a smooth motion's 4th difference, about its 4th
    derivative times dt^4, lies far below a quantisation step's q^2 / 12 at these rates)."""
    X = np.asarray(X, dtype=np.float64)
    out = []
    for cols in groups:
        d4 = np.diff(X[:, list(cols)], n=4, axis=1)
        out.append(float(np.mean(d4 * d4) / 70.0) if d4.size else 0.0)
    return np.asarray(out)


def fit_input_variances(e, latent, noise: float, term) -> tuple[float, np.ndarray]:
    """(beta, s): beta >= ``BETA_MIN`` and s >= 0 (one per column of ``term``) maximising the
    Gaussian likelihood of residuals e with variances w = latent + beta noise + term @ s, i.e.
    minimising sum log w + e^2 / w (L-BFGS-B from beta = 1, s = 0; s scaled by noise /
    mean(term_p))."""
    from scipy.optimize import minimize

    e, v, T = (np.asarray(a, dtype=np.float64) for a in (e, latent, term))
    unit = np.where(T.mean(0) > 0, noise / np.maximum(T.mean(0), 1e-300), 0.0)
    A = np.concatenate([np.full((len(e), 1), noise), T * unit], 1)

    def f(t):
        w = v + A @ t
        r = e * e / w
        return float(np.sum(np.log(w) + r)), A.T @ ((1.0 - r) / w)

    start = np.concatenate([[1.0], np.zeros(T.shape[1])])
    best = minimize(f, start, jac=True, method="L-BFGS-B",
                    bounds=[(BETA_MIN, None)] + [(0.0, None)] * T.shape[1])
    return float(best.x[0]), np.maximum(best.x[1:], 0.0) * unit


def input_noise_calibration(gp, origin: np.ndarray, span: int, columns, groups, positions,
                            rule: str = DEFAULT_RULE, designs=None) -> dict:
    """{source: {source, positions, var, scale, raw, by_fold}} for every ``INPUT_SOURCES``
    (module doc): per fold design the held-out y - mean, v = latent + noise and ``input_term``
    (the GP conditioned on the rest, its fitted hyperparameters); beta, s by
    ``fit_input_variances`` on the designs pooled ("heldout"), or s = ``position_noise`` of the
    training windows and beta = max(``BETA_MIN``, 1 - mean(term s) / noise) over them
    ("resolution") or beta = 1 ("additive"); then per design the rule's scale of z = (y - mean) / sqrt(latent + beta
    noise + term s), c_in = max(1, the largest). {} without a fold design."""
    noise = gp.target_noise_var
    data = {}
    folds_by = design_folds(gp, origin, span, columns, designs)
    for name, (e, v, T, how) in held_out_residuals(
            gp, folds_by, groups, lambda _held, _cond, latent, term: (latent, term)).items():
        ok = np.all(np.isfinite(T), 1)
        if ok.any():
            data[name] = (e[ok], v[ok], T[ok], how)
    if not data:
        return {}
    pooled = [np.concatenate([d[i] for d in data.values()]) for i in range(3)]
    s_res = position_noise(gp.X.cpu().numpy(), groups)
    train_term = float(np.mean(input_term(gp, gp.X, groups) @ s_res))
    found = {"heldout": fit_input_variances(pooled[0], pooled[1], noise, pooled[2]),
             "resolution": (max(BETA_MIN, 1.0 - train_term / noise), s_res),
             "additive": (1.0, s_res)}
    out = {}
    for source, (beta, s) in found.items():
        by_fold = {}
        for name, (e, v, T, how) in data.items():
            z = e / np.sqrt(v + beta * noise + T @ s)
            by_fold[name] = z_summary(z, rule, how)
        raw = max(f["raw"] for f in by_fold.values())
        out[source] = {"source": source, "positions": list(positions),
                       "var": [float(x) for x in s], "beta": float(beta),
                       "scale": max(1.0, raw), "raw": raw,
                       "by_fold": by_fold}
    return out


# ------------------------------------------------------------------ noise that rises as a joint stops
def window_speeds(X, groups, dt: float, span: int = None) -> np.ndarray:
    """(n, len(groups)): per window and position p (its history's columns ``groups[p]``, newest
    first) the speed |x_p,k - x_p,k-span| / (span dt) of its newest samples (``LOW_SPEED_SPAN``:
    a difference over two steps, which halves a quantised encoder's speed noise of one step)."""
    span = LOW_SPEED_SPAN if span is None else int(span)
    X = np.asarray(X.cpu() if torch.is_tensor(X) else X, dtype=np.float64)
    return np.stack([np.abs(X[:, g.start] - X[:, g.start + span]) / (span * dt) for g in groups], 1)


def low_speed_factor(speed, a, s) -> np.ndarray:
    """f(x) = 1 + sum_p a_p exp(-(v_p / s_p)^2): the noise variance's factor at windows with
    speeds ``speed`` (n, P): 1 + a_p where position p stands still, 1 where all move fast."""
    speed = np.asarray(speed, dtype=np.float64)
    a, s = np.asarray(a, dtype=np.float64), np.asarray(s, dtype=np.float64)
    return 1.0 + np.exp(-(speed / s) ** 2) @ a


def speed_grid(speed: np.ndarray) -> list[np.ndarray]:
    """Per position the candidate widths s_p of ``fit_low_speed``: ``LOW_SPEED_GRID_N`` values
    geometrically between the 1 % and 50 % quantiles of its |speed| on the training windows
    (a stuck joint's speeds: the lowest ones; a width above the median would make the term a
    second homoscedastic noise)."""
    out = []
    for v in np.asarray(speed, dtype=np.float64).T:
        pos = v[v > 0]
        lo = max(np.quantile(v, 0.01), pos.min() if len(pos) else 1e-12)
        hi = max(np.quantile(v, 0.5), 2 * lo)
        out.append(np.geomspace(lo, hi, LOW_SPEED_GRID_N))
    return out


def fit_low_speed(e, base, n0: float, speed, grid, train_speed=None, free_scale: bool = False,
                  sweeps: int = 2):
    """(a, s): a_p in [0, ``LOW_SPEED_A_MAX``], s_p in ``grid[p]`` maximising the Gaussian
    likelihood of residuals e (minimising sum log w + e^2 / w) with variances w = base + n0
    f(x) / m, f = ``low_speed_factor``; m = mean f over ``train_speed`` (form "mean": the fitted
    noise stays the training windows' average) or 1 (form "add"); ``free_scale``: w = b f / m with
    b = mean(e^2 m / f) (source "train": in-sample residuals, their level shrunk by the fit).
    s by coordinate sweeps over the grid, a by L-BFGS-B at each candidate."""
    from scipy.optimize import minimize

    e2 = np.asarray(e, dtype=np.float64) ** 2
    base = np.asarray(base, dtype=np.float64)
    speed = np.asarray(speed, dtype=np.float64)
    P = speed.shape[1]

    def parts(s):
        phi = np.exp(-(speed / s) ** 2)
        mphi = None if train_speed is None else np.exp(-(train_speed / s) ** 2).mean(0)
        return phi, mphi

    def nll(a, phi, mphi):
        f = 1.0 + phi @ a
        if mphi is not None:
            f = f / (1.0 + mphi @ a)
        w = np.mean(e2 / f) * f if free_scale else base + n0 * f
        return float(np.sum(np.log(w) + e2 / w))

    def best_a(s, start):
        phi, mphi = parts(s)
        r = minimize(nll, start, args=(phi, mphi), method="L-BFGS-B",
                     bounds=[(0.0, LOW_SPEED_A_MAX)] * P)
        return r.fun, np.clip(r.x, 0.0, LOW_SPEED_A_MAX)

    s = np.array([g[len(g) // 2] for g in grid])
    a = np.zeros(P)
    best = best_a(s, a)
    for _ in range(sweeps):
        for p in range(P):
            for cand in grid[p]:
                trial = s.copy()
                trial[p] = cand
                for start in (best[1], np.where(np.arange(P) == p, 1.0, best[1])):
                    got = best_a(trial, start)
                    if got[0] < best[0] - 1e-9:
                        best, s = got, trial
    # then a and log s together from the grid's best (the grid is coarse: 1.4x steps)
    lo, hi = np.log([g[0] for g in grid]), np.log([g[-1] for g in grid])

    def joint(t):
        return nll(t[:P], *parts(np.exp(t[P:])))

    r = minimize(joint, np.concatenate([best[1], np.log(s)]), method="L-BFGS-B",
                 bounds=[(0.0, LOW_SPEED_A_MAX)] * P + list(zip(lo, hi)))
    if r.fun < best[0]:
        return np.clip(r.x[:P], 0.0, LOW_SPEED_A_MAX), np.exp(r.x[P:])
    return best[1], s


def low_speed_calibration(gp, origin: np.ndarray, span: int, columns, groups, positions, dt: float,
                          base: Calibration, rule: str = DEFAULT_RULE, designs=None,
                          variants=None) -> dict:
    """{variant: entry} for every ``LOW_SPEED_VARIANTS`` (module doc): the noise part of the
    predictive variance ``base`` (with its input-noise term where on: v = latent + term s +
    n0, n0 = beta noise; else v = latent + n0, n0 = noise) times f(x) / m (``low_speed_factor``
    of the window's speeds, ``window_speeds``), a_p and s_p by ``fit_low_speed`` on the held-out
    designs' residuals (source "heldout") or the training windows' in-sample residuals ("train"),
    m = 1 (forms "add", "keep") or f's mean over the training windows ("mean"); then c_ls = max(1,
    the largest design's rule scale of z = (y - mean) / sqrt(v)); form "keep": c_ls at least the
    scale of ``base`` (c_in with the input term, else c): the factor only widens. Each entry: {variant, source, form,
    positions, span, a, s, norm, scale, raw, by_fold, by_speed}; by_speed: per design and
    position mean z^2 before / after in bins of the training speeds' quantiles; ``variants``
    (None: all): only those. {} without a fold design."""
    inp = base.input_noise
    noise = gp.target_noise_var
    n0 = noise * (float(inp.get("beta", 1.0)) if inp else 1.0)
    s_in = np.asarray(inp["var"], dtype=np.float64) if inp else None
    base_scale = float(inp["scale"]) if inp else float(base.scale)   # form "keep"'s floor
    Xall = gp.X.cpu().numpy()
    train_speed = window_speeds(Xall, groups, dt)
    grid = speed_grid(train_speed)
    data = held_out_residuals(   # per design: (e, u = latent [+ term s], speeds, how)
        gp, design_folds(gp, origin, span, columns, designs), groups if inp else None,
        lambda held, _cond, latent, term: (latent + (term @ s_in if inp else 0.0), train_speed[held]))
    if not data:
        return {}
    pooled = [np.concatenate([d[i] for d in data.values()]) for i in range(3)]
    variants = LOW_SPEED_VARIANTS if variants is None else tuple(variants)
    e_train = None
    if any(v.startswith("train") for v in variants):
        with torch.no_grad():
            e_train = (gp.targets() - gp.predict(gp.X, with_var=False)[0]).cpu().numpy()
    edges = np.quantile(train_speed, LOW_SPEED_BINS, axis=0)       # (bins, P)
    out, fits = {}, {}
    for source in LOW_SPEED_SOURCES:
        for form in LOW_SPEED_FORMS:
            if f"{source}-{form}" not in variants:
                continue
            norm_speed = train_speed if form == "mean" else None
            key = (source, form == "mean")       # "add" and "keep" share their fit
            if key not in fits and source == "heldout":
                fits[key] = fit_low_speed(pooled[0], pooled[1], n0, pooled[2], grid, norm_speed)
            elif key not in fits:
                fits[key] = fit_low_speed(e_train, np.zeros(len(e_train)), n0, train_speed, grid,
                                          norm_speed, free_scale=True)
            a, s = fits[key]
            norm = float(np.mean(low_speed_factor(train_speed, a, s))) if form == "mean" else 1.0
            by_fold, by_speed = {}, {}
            for name, (e, u, V, how) in data.items():
                z0 = e / np.sqrt(u + n0)
                z = e / np.sqrt(u + n0 * low_speed_factor(V, a, s) / norm)
                by_fold[name] = z_summary(z, rule, how)
                by_speed[name] = speed_bins(V, edges, z0, z)
            raw = max(f["raw"] for f in by_fold.values())
            floor = base_scale if form == "keep" else 1.0
            variant = f"{source}-{form}"
            out[variant] = {"variant": variant, "source": source, "form": form,
                            "positions": list(positions), "span": LOW_SPEED_SPAN,
                            "a": [float(x) for x in a], "s": [float(x) for x in s], "norm": norm,
                            "scale": max(1.0, floor, raw), "raw": raw, "by_fold": by_fold,
                            "by_speed": by_speed}
    return out


def speed_bins(V, edges, *z) -> list:
    """Per position p: [[upper speed, windows, mean z^2 of each of ``z``], ...] over the bins
    between ``edges[:, p]`` (speed quantiles of the training windows; the last bin is open)."""
    out = []
    for p in range(V.shape[1]):
        rows, lo = [], -np.inf
        for i, hi in enumerate(list(edges[1:-1, p]) + [np.inf]):
            m = (V[:, p] >= lo) & (V[:, p] < hi) if i else V[:, p] < hi
            rows.append([float(hi), int(m.sum())] + [float(np.mean(zz[m] ** 2)) if m.any() else None
                                                       for zz in z])
            lo = hi
        out.append(rows)
    return out


# ------------------------------------------------------------------ noise that rises with speed
def high_speed_term(speed, b, r, beyond=None) -> np.ndarray:
    """sum_p b_p (v_p / r_p)^2 at windows with speeds ``speed`` (n, P): the high-speed noise
    variance in units of the calibrated noise part (0 at rest, b_p at position p's RMS speed);
    with ``beyond`` = m (P,) or (n, P): sum_p b_p (max(0, v_p - m_p) / r_p)^2 (0 up to m_p)."""
    return high_speed_features(speed, r, beyond) @ np.asarray(b, dtype=np.float64)


def high_speed_features(speed, r, beyond=None) -> np.ndarray:
    """(n, P) phi_p = (v_p / r_p)^2, or (max(0, v_p - m_p) / r_p)^2 with ``beyond`` = m."""
    speed = np.asarray(speed, dtype=np.float64)
    if beyond is not None:
        speed = np.maximum(speed - np.asarray(beyond, dtype=np.float64), 0.0)
    return (speed / np.asarray(r, dtype=np.float64)) ** 2


def fast_folds(speed: np.ndarray, origin: np.ndarray, span: int, share: float = HOLDOUT_SHARE,
               min_windows: int = MIN_WINDOWS) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """One fold of the ``share`` of windows fastest in some position (max over positions of the
    one-sided empirical rank of |v_p|), conditioned on the windows that share no sample with any
    of them (``fold_with_gap``): a test run faster than the training data."""
    speed = np.asarray(speed, dtype=np.float64)
    n = len(speed)
    ranks = np.argsort(np.argsort(speed, axis=0, kind="stable"), axis=0) / max(n - 1, 1)
    n_held = int(math.ceil(share * n))
    held, cond = fold_with_gap(np.argsort(-ranks.max(1), kind="stable")[:n_held], origin, span)
    if n_held < min_windows or len(cond) < min_windows:
        return [], "none (too few windows)"
    return [(held, cond)], f"fastest {share:.0%} in some position, gap {span} steps"


def fit_high_speed(e, base, unit: float, phi, delta: float = HIGH_SPEED_DELTA) -> dict:
    """{ml, bound, nll, rise}: b >= 0 maximising the Gaussian likelihood of residuals e with
    variances base + unit phi b (phi (n, P): (v_p / r_p)^2; L-BFGS-B from 0), and per p the
    largest b_p whose NLL rise over the maximum is <= ``delta`` with the others at the maximum
    (Brent's method on a geometric bracket, capped at ``HIGH_SPEED_B_MAX``); rise: the NLL rise
    with every b_p at its bound together."""
    from scipy.optimize import brentq, minimize

    e2 = np.asarray(e, dtype=np.float64) ** 2
    base = np.asarray(base, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    P = phi.shape[1]

    def f(b):
        w = base + unit * (phi @ b)
        return float(0.5 * np.sum(np.log(w) + e2 / w)), 0.5 * unit * (phi.T @ ((1.0 - e2 / w) / w))

    r = minimize(f, np.zeros(P), jac=True, method="L-BFGS-B", bounds=[(0.0, HIGH_SPEED_B_MAX)] * P)
    ml = np.clip(r.x, 0.0, HIGH_SPEED_B_MAX)
    at_zero, at_ml = f(np.zeros(P))[0], f(ml)[0]
    best = min(at_ml, at_zero)
    if at_zero <= at_ml:
        ml = np.zeros(P)
    bound = ml.copy()
    for p in range(P):
        def rise(x, p=p):
            b = ml.copy()
            b[p] = x
            return f(b)[0] - best - delta
        lo, hi = ml[p], max(ml[p] * 2.0, 1e-3)
        while rise(hi) < 0 and hi < HIGH_SPEED_B_MAX:
            lo, hi = hi, min(hi * 4.0, HIGH_SPEED_B_MAX)
        bound[p] = hi if rise(hi) < 0 else brentq(rise, lo, hi, xtol=1e-10, rtol=1e-8)
    return {"ml": ml, "bound": bound, "nll": best, "rise": f(bound)[0] - best}


def high_speed_form(variant: str) -> str:
    """The form of a ``HIGH_SPEED_VARIANTS`` name: "beyond", "typical" (its prefix) or "all"."""
    head = variant.split("-")[0]
    return head if head in ("beyond", "typical") else "all"


def high_speed_calibration(gp, origin: np.ndarray, span: int, columns, groups, positions,
                           dt: float, base: Calibration, rule: str = DEFAULT_RULE, designs=None,
                           variants=None) -> dict:
    """{variant: entry} for ``HIGH_SPEED_VARIANTS`` (or ``variants``; module doc): per held-out
    design (``designs``, None: ``HIGH_SPEED_DESIGNS``) the residuals y - mean and the calibrated
    variance ``base`` gives them (``Calibration.variance`` with the conditioned GP's latent
    variance, input term and the windows' speeds), b by ``fit_high_speed`` on the designs pooled
    (phi = (v_p / r_p)^2, r_p the training windows' RMS speed, unit = ``base.noise_unit`` times
    the fitted noise; form "beyond": phi = (max(0, v_p - m_p) / r_p)^2, m_p the fold's
    conditioning windows' largest speed; form "typical": m_p their RMS speed). Each entry:
    {variant, form ("all", "beyond" or "typical"),
    positions, span, r, b, unit, ml, bound, rise, n, train_speed_max, by_fold (z with the
    term), by_speed (per design and position mean z^2 before / after in bins of the training
    speeds' quantiles ``HIGH_SPEED_BINS``)}. {} without a fold design."""
    designs = HIGH_SPEED_DESIGNS if designs is None else tuple(designs)
    noise = gp.target_noise_var
    Xall = gp.X.cpu().numpy()
    train_speed = window_speeds(Xall, groups, dt)
    r = np.sqrt(np.mean(train_speed ** 2, axis=0))
    r = np.where(r > 0, r, 1.0)
    unit = base.noise_unit * noise
    folds_by = design_folds(gp, origin, span, columns, [d for d in designs if d != "fast"])
    if "fast" in designs:
        folds_by["fast"] = fast_folds(train_speed, origin, span)
    inp = base.input_noise
    below = base.with_high_speed(None)      # the variance the term goes on top of
    def payload(held, cond, latent, term):   # the variance below, the speeds, each form's edge
        V = train_speed[held]
        return (below.variance(latent, noise, term, V), V,
                np.broadcast_to(train_speed[cond].max(0), V.shape),
                np.broadcast_to(np.sqrt(np.mean(train_speed[cond] ** 2, axis=0)), V.shape))
    data = {}
    for name, (e, v, V, M, S, how) in held_out_residuals(gp, folds_by, groups if inp else None,
                                                         payload).items():
        ok = v > 0
        if ok.any():
            data[name] = (e[ok], v[ok], V[ok], {"beyond": M[ok], "typical": S[ok], "all": None}, how)
    if not data:
        return {}
    e, v, V = (np.concatenate([d[i] for d in data.values()]) for i in range(3))
    edge = {form: (None if form == "all" else np.concatenate([d[3][form] for d in data.values()]))
            for form in ("all", "beyond", "typical")}
    variants = HIGH_SPEED_VARIANTS if variants is None else tuple(variants)
    fits = {form: fit_high_speed(e, v, unit, high_speed_features(V, r, edge[form]))
            for form in {high_speed_form(x) for x in variants}}
    edges = np.quantile(train_speed, HIGH_SPEED_BINS, axis=0)
    out = {}
    for variant in variants:
        form = high_speed_form(variant)
        fit = fits[form]
        b = fit[variant.removeprefix(f"{form}-")]
        by_fold, by_speed = {}, {}
        for name, (ed, vd, Vd, Ed, how) in data.items():
            z0 = ed / np.sqrt(vd)
            z = ed / np.sqrt(vd + unit * high_speed_term(Vd, b, r, Ed[form]))
            by_fold[name] = z_summary(z, rule, how)
            by_speed[name] = speed_bins(Vd, edges, z0, z)
        out[variant] = {"variant": variant, "form": form, "positions": list(positions), "span": LOW_SPEED_SPAN,
                        "r": [float(x) for x in r], "b": [float(x) for x in b], "unit": float(unit),
                        "ml": [float(x) for x in fit["ml"]], "bound": [float(x) for x in fit["bound"]],
                        "rise": float(fit["rise"]), "n": int(len(e)),
                        "train_speed_max": [float(x) for x in train_speed.max(0)],
                        "by_fold": by_fold, "by_speed": by_speed}
    return out
