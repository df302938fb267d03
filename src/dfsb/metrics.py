"""Error measures of DESIGN.md: nRMSE of one-step predictions, RMSE^k of open-loop rollouts, and
the calibration of the predictive distribution (NLPD, 2-sigma coverage)."""

from __future__ import annotations

import numpy as np


def rmse(pred, truth) -> float:
    pred, truth = np.asarray(pred, float), np.asarray(truth, float)
    return float(np.sqrt(np.mean((pred - truth) ** 2)))


def nrmse(pred, truth) -> float:
    """RMSE(prediction, truth) / std(truth)."""
    return rmse(pred, truth) / float(np.std(np.asarray(truth, float)))


def kstep_rmse(errors: np.ndarray) -> np.ndarray:
    """RMSE^k over starting points: errors (S, K) -> (K,), k = 1..K."""
    return np.sqrt(np.mean(np.asarray(errors, float) ** 2, axis=0))


def kstep_band(errors: np.ndarray, level: float = 0.95, draws: int = 500, seed: int = 0):
    """Bootstrap confidence band of RMSE^k over starting points: (lower (K,), upper (K,))."""
    e2 = np.asarray(errors, float) ** 2
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, e2.shape[0], size=(draws, e2.shape[0]))
    boot = np.sqrt(e2[picks].mean(axis=1))                       # (draws, K)
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return lo, hi


def kstep_median_abs(errors: np.ndarray) -> np.ndarray:
    """Median over starting points of |error| after k steps, k = 1..K: robust to the few rollouts
    that cross a separatrix (the pendulum goes over the top in the model and not on the plant,
    an error near 2 pi that dominates RMSE^k)."""
    return np.median(np.abs(np.asarray(errors, float)), axis=0)


def diverged_fraction(errors: np.ndarray, threshold: float) -> float:
    """Share of rollouts whose error at the last step exceeds `threshold`."""
    return float(np.mean(np.abs(np.asarray(errors, float))[:, -1] > threshold))


def nlpd(mean, var, truth) -> float:
    """Mean negative log predictive density of the truth under N(mean, var), var the predictive
    variance (latent + noise), in the target's units: mean of 1/2 log(2 pi var) + (y - mean)^2 / 2 var."""
    mean, var, truth = (np.asarray(a, float) for a in (mean, var, truth))
    var = np.maximum(var, np.finfo(float).tiny)
    return float(np.mean(0.5 * np.log(2 * np.pi * var) + 0.5 * (truth - mean) ** 2 / var))


def coverage(mean, var, truth, k: float = 2.0) -> float:
    """Share of the truth within mean +- k predictive std (var: latent + noise variance)."""
    mean, var, truth = (np.asarray(a, float) for a in (mean, var, truth))
    return float(np.mean(np.abs(truth - mean) <= k * np.sqrt(np.maximum(var, 0.0))))
