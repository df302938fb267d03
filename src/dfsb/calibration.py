"""Held-out calibration of the predictive variance (issue 11 item 5, "honest uncertainty").

ML-II point estimates of the hyperparameters are overconfident where a test run leaves the
training region (docs/decisions.md, "Honest uncertainty"). After a fit, the training windows
are split the way a test file leaves them (``holdout_folds``): with two or more recordings, one
recording is held out at a time (each in turn, pooled); with one recording, its last
``HOLDOUT_SHARE`` in time, with a gap of one window span so that no held-out window shares a
sample with the conditioning windows. The GP is conditioned with its *fitted* hyperparameters
(no refit: one Cholesky of the rest, ``condition``) on the remaining windows and predicts the
held-out ones: z = (y - mean) / std, std of an observation (latent + noise).

The variance scale (``scale_from_z``, rule "quantile", the default) is the coverage-matching
c = quantile_0.95(|z|) / 1.96, floored at 1 (never below the model's own variance): the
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

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

HOLDOUT_SHARE = 0.2      # one recording: the last fifth of its windows in time is held out
MIN_WINDOWS = 20         # fewer held-out or conditioning windows than this: no calibration
COVERAGE = 0.95          # the "quantile" rule matches this two-sided coverage on held-out z
Z_COVERAGE = 1.959963984540054   # the standard normal's 0.975 quantile
RULES = ("quantile", "rms")
DEFAULT_RULE = "quantile"
CALIBRATE = True          # DynamicsModel.fit calibrates by default (docs/decisions.md, session 6)


@dataclass
class Calibration:
    """A model's predictive-std scale ``scale`` (>= 1) and how it was measured: ``raw`` (the
    rule's value before the floor at 1), ``z_rms``, ``coverage_2sigma`` of the held-out windows
    before scaling, ``n`` held-out windows, ``folds`` (how they were held out), ``rule``."""

    scale: float = 1.0
    raw: float = 1.0
    z_rms: float = math.nan
    coverage_2sigma: float = math.nan
    n: int = 0
    folds: str = "none"
    rule: str = DEFAULT_RULE

    def to_json(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict | None) -> "Calibration":
        """A stored calibration; None (files written before it): scale 1."""
        if not d:
            return cls()
        known = {k: (math.nan if v is None else v) for k, v in d.items()
                 if k in cls.__dataclass_fields__}
        return cls(**known)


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


def condition(gp, idx: np.ndarray):
    """A copy of ``gp`` (exact, two-stage SP or sparse) with the same hyperparameters and
    standardisation, conditioned on its training windows ``idx`` only (no refit)."""
    sub = copy.deepcopy(gp)
    idx_t = torch.as_tensor(np.asarray(idx), dtype=torch.long, device=gp.X.device)
    sub.X, sub.y = gp.X[idx_t], gp.y[idx_t]
    sub._cache = None
    if hasattr(sub, "_stats"):
        sub._stats = None
    if hasattr(sub, "_residual_cache"):
        del sub._residual_cache
    return sub


def held_out_z(gp, folds) -> np.ndarray:
    """z = (y - mean) / sqrt(latent + noise) of every held-out window, pooled over ``folds``
    (standardised units: the fitted standardisation is kept, so it cancels)."""
    out = []
    for held, cond in folds:
        sub = condition(gp, cond)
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


def calibrate(gp, origin: np.ndarray, span: int, rule: str = DEFAULT_RULE) -> Calibration:
    """The held-out calibration of a fitted ``gp`` whose training windows have ``origin``."""
    folds, how = holdout_folds(origin, span)
    if not folds:
        return Calibration(folds=how, rule=rule)
    with torch.no_grad():
        z = held_out_z(gp, folds)
    z = z[np.isfinite(z)]
    if len(z) == 0:
        return Calibration(folds=how + ", no finite z", rule=rule)
    raw = scale_from_z(z, rule)
    return Calibration(scale=max(1.0, raw), raw=raw, z_rms=float(np.sqrt(np.mean(z * z))),
                       coverage_2sigma=float(np.mean(np.abs(z) <= 2.0)), n=int(len(z)),
                       folds=how, rule=rule)
