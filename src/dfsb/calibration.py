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

Where c acts (``DynamicsModel.predictive``): one-step predictive distributions, i.e. ``dfsb
evaluate`` (NLPD, coverage_2sigma), ``dfsb predict``'s std, the test beds. Where it does not:
``DynamicsModel.predict`` (latent variance) and everything built on it, rollouts' particles and
control's GP-variance risk term: c is measured on one-step errors, not on how k-step errors
compound, and the risk term's weight was tuned on the uncalibrated variance
(docs/decisions.md, "Held-out calibration (session 6, recal)").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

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

    @property
    def n(self) -> int:
        return int(sum(f["n"] for f in self.by_fold.values()))

    @property
    def folds(self) -> str:
        return "; ".join(f["how"] for f in self.by_fold.values()) or "none"

    def to_json(self) -> dict:
        d = asdict(self)
        d.update(n=self.n, folds=self.folds)
        return d

    @classmethod
    def from_json(cls, d: dict | None) -> "Calibration":
        """A stored calibration; None (files written before it): scale 1."""
        if not d:
            return cls()
        return cls(scale=float(d["scale"]), raw=float(d["raw"]), rule=d.get("rule", DEFAULT_RULE),
                   by_fold=dict(d.get("by_fold", {})))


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


def edge_folds(X: np.ndarray, origin: np.ndarray, columns, span: int, share: float = HOLDOUT_SHARE,
               min_windows: int = MIN_WINDOWS) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """One fold that leaves the training region's edges, the way an off-region test does:
    the ``share`` of windows whose values in ``columns`` of X (e.g. each position's newest
    sample) are the most outlying (max over columns of the two-sided empirical rank), conditioned
    on the windows that share no sample with any of them (same file, steps >= ``span`` apart)."""
    X, origin = np.asarray(X), np.asarray(origin)
    n = len(X)
    ranks = np.argsort(np.argsort(X[:, list(columns)], axis=0, kind="stable"), axis=0) / max(n - 1, 1)
    out = np.max(np.abs(ranks - 0.5), axis=1)
    n_held = int(math.ceil(share * n))
    held = np.sort(np.argsort(-out, kind="stable")[:n_held])
    keep = np.ones(n, dtype=bool)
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
    cond = np.flatnonzero(keep)
    if n_held < min_windows or len(cond) < min_windows:
        return [], "none (too few windows)"
    return [(held, cond)], f"range edges ({share:.0%} most outlying), gap {span} steps"


def held_out_z(gp, folds) -> np.ndarray:
    """z = (y - mean) / sqrt(latent + noise) of every held-out window, pooled over ``folds``
    (standardised units: the fitted standardisation is kept, so it cancels)."""
    out = []
    for held, cond in folds:
        sub = gp.conditioned_on(cond)
        idx = torch.as_tensor(held, dtype=torch.long, device=gp.X.device)
        mean, latent = sub.predict(gp.X[idx])
        y = gp.y[idx] * gp.y_scale + gp.y_mean
        var = latent + gp.noise_var * gp.y_scale ** 2
        out.append(((y - mean) / var.sqrt()).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def scale_from_z(z: np.ndarray, rule: str = DEFAULT_RULE) -> float:
    """The rule's raw scale (before the floor at 1): "quantile": quantile_0.95(|z|) / 1.96;
    "rms": sqrt(mean z^2)."""
    if rule not in RULES:
        raise ValueError(f"calibration rule must be one of {RULES}, got {rule!r}")
    z = np.asarray(z, dtype=np.float64)
    if rule == "rms":
        return float(np.sqrt(np.mean(z * z)))
    return float(np.quantile(np.abs(z), COVERAGE) / Z_COVERAGE)


def fold_summary(gp, folds, how: str, rule: str = DEFAULT_RULE) -> dict | None:
    """{raw, z_rms, coverage_2sigma, n, how} of one fold design; None without finite z."""
    if not folds:
        return None
    with torch.no_grad():
        z = held_out_z(gp, folds)
    z = z[np.isfinite(z)]
    if len(z) == 0:
        return None
    return {"raw": scale_from_z(z, rule), "z_rms": float(np.sqrt(np.mean(z * z))),
            "coverage_2sigma": float(np.mean(np.abs(z) <= 2.0)), "n": int(len(z)), "how": how}


def calibrate(gp, origin: np.ndarray, span: int, columns=None, rule: str = DEFAULT_RULE,
              designs=None) -> Calibration:
    """The held-out calibration of a fitted ``gp`` whose training windows have ``origin``:
    c = max(1, the largest scale of the fold ``designs``), "recording" (``holdout_folds``) and
    "edge" (``edge_folds`` on the window columns ``columns``, e.g. each position's newest
    sample; skipped when None); ``designs`` None: ``FOLD_DESIGNS`` as set when called."""
    designs = FOLD_DESIGNS if designs is None else designs
    by_fold = {}
    if "recording" in designs:
        out = fold_summary(gp, *holdout_folds(origin, span), rule)
        if out:
            by_fold["recording"] = out
    if "edge" in designs and columns is not None and len(columns):
        out = fold_summary(gp, *edge_folds(gp.X.cpu().numpy(), origin, columns, span), rule)
        if out:
            by_fold["edge"] = out
    if not by_fold:
        return Calibration(rule=rule)
    raw = max(f["raw"] for f in by_fold.values())
    return Calibration(scale=max(1.0, raw), raw=raw, rule=rule, by_fold=by_fold)
