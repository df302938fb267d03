"""`dfsb evaluate`: one-step nRMSE, k-step open-loop RMSE and prequential online nRMSE of a model.

Online (prequential) evaluation, ref. [6] of the paper (Romeres et al. 2019): the trained model's
GP becomes an `OnlineGP` (same hyperparameters, same standardisation, same training windows),
then every window of the file, in time order, is first predicted and then learned; the budget
keeps the training set bounded (default: the size of the model's training set). Windows go
through `model.prepare` (periodic wrapping) before the GP sees them, as in training.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np
import torch

from .data import Trajectory, describe_outside, load_trajectory
from .errors import DataError
from .metrics import coverage, kstep_rmse, nlpd, nrmse, rmse
from .model import DynamicsModel
from .physics import lags_needed
from .rollout import rollout

DEFAULT_RETRAIN_ITER = 30
#: ``one_step_scores`` warns where at least this share of the scored windows leaves the training
#: range (``DynamicsModel.outside_training``).
OUTSIDE_WARNING = 0.10


@dataclass
class OnlineResult:
    """Per-window prequential predictions on one file, in time order (target units).

    step: the step k of each window in the file; y: its target; fixed_*: the trained model's
    prediction; online_*: the online GP's prediction made before the window was learned (latent
    variance; add `noise_var` for the variance of an observation). update_s: wall time of the
    prequential step of each window (`OnlineGP.update`: predict it, learn it, apply the budget;
    retraining excluded, its total is retrain_s).
    """

    step: np.ndarray
    y: np.ndarray
    fixed_mean: np.ndarray
    fixed_var: np.ndarray
    online_mean: np.ndarray
    online_var: np.ndarray
    update_s: np.ndarray
    budget: int
    policy: str
    retrain_every: int | None = None
    retrains: int = 0
    retrain_s: float = 0.0
    noise_var: float = 0.0

    def summary(self, first_step: int = 0) -> dict:
        """The JSON keys of `dfsb evaluate --online` (nRMSE/RMSE of both on the windows at steps
        >= first_step, costs in microseconds over every window)."""
        n = len(self.y)
        s = self.step >= first_step
        return {
            "nrmse": nrmse(self.fixed_mean[s], self.y[s]), "rmse": rmse(self.fixed_mean[s], self.y[s]),
            "n": int(s.sum()),
            "online_nrmse": nrmse(self.online_mean[s], self.y[s]),
            "online_rmse": rmse(self.online_mean[s], self.y[s]),
            "online_update_us": float(self.update_s.mean() * 1e6) if n else 0.0,
            "online_step_us": float((self.update_s.sum() + self.retrain_s) / max(n, 1) * 1e6),
            "online_budget": int(self.budget), "online_policy": self.policy,
            "online_retrain_every": self.retrain_every, "online_retrains": int(self.retrains),
            "online_retrain_s": float(self.retrain_s),
        }


def _retrainer(model: DynamicsModel, max_iter: int, timer: list, threads: int):
    """retrain(X, y) for OnlineGP: a warm-started L-BFGS refit of a copy of the latest GP on the
    kept data (X already prepared), returning its kernel, noise and standardisation (a two-stage
    SP: the refitted GP itself, for dfsb.online.TwoStageOnlineGP). The refit
    runs with `threads` torch threads (dense Cholesky gains from two)."""
    latest = [model.gp]

    def retrain(X, y):
        t0, before = time.perf_counter(), torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            gp = copy.deepcopy(latest[0])
            gp.fit(X, y, init=False, max_iter=max_iter)
        finally:
            torch.set_num_threads(before)
        latest[0] = gp
        timer[0] += time.perf_counter() - t0
        if getattr(gp, "two_stage", False):   # dfsb.online.TwoStageOnlineGP rebuilds both stages
            return gp
        return gp.kernel, gp.noise_var, float(gp.y_mean), float(gp.y_scale)
    return retrain


def online_predictions(model: DynamicsModel, traj: Trajectory, *, budget: int | None = None,
                       policy: str = "window", retrain_every: int | None = None,
                       retrain_iter: int = DEFAULT_RETRAIN_ITER, threads: int | None = 1,
                       max_samples: int | None = None,
                       progress: Callable[[int, int], None] | None = None) -> OnlineResult:
    """Prequential one-step predictions of `model` on `traj`, learning each window after it.

    budget: samples the online GP keeps (default: the model's training-set size); policy
    "window" drops the oldest, "information" the least informative (dfsb.online.OnlineGP).
    retrain_every K: refit the hyperparameters (warm start, `retrain_iter` L-BFGS iterations) on
    the kept samples every K learned windows; None keeps the trained hyperparameters.
    The first prediction equals the fixed model's whenever the budget holds the training set.
    threads: torch threads during the online loop (restored after; None: leave as is). One by
    default: each step is many small O(n^2) kernels, and on a shared machine two OpenMP threads
    made them 10-30x slower (spin-waiting), as bench/online_speed.py notes.
    max_samples: only the first that many windows of the file; progress(i, n): called every
    1000 windows.
    """
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _online_predictions(model, traj, budget, policy, retrain_every, retrain_iter,
                                   previous, max_samples, progress)
    finally:
        torch.set_num_threads(previous)


def _online_predictions(model, traj, budget, policy, retrain_every, retrain_iter, fit_threads,
                        max_samples, progress) -> OnlineResult:
    from .online import OnlineGP, SparseOnlineGP

    gp = model.gp
    n_train = int(gp.X.shape[0])
    if n_train == 0:
        raise ValueError("the model has no training data (fit it first)")
    budget = n_train if budget is None else int(budget)
    if max_samples is not None and int(max_samples) < 1:
        raise ValueError(f"max_samples must be a positive integer or None, got {max_samples!r}")
    w = model.windows([traj], max_points=None)
    count = len(w) if max_samples is None else min(len(w), int(max_samples))
    X = model.prepare(w.X[:count])
    y = torch.as_tensor(w.y[:count], dtype=torch.float64)
    fixed_mean, fixed_var = gp.predict(X)
    timer = [0.0]
    options = {}
    if retrain_every:
        options = {"retrain": _retrainer(model, retrain_iter, timer, fit_threads),
                   "retrain_every": int(retrain_every)}
    from .sparse import SparseGP
    online_class = SparseOnlineGP if isinstance(gp, SparseGP) else OnlineGP
    ogp = online_class.from_gp(gp, budget=budget, policy=policy, **options)
    n = len(y)
    mean, var = np.empty(n), np.empty(n)
    update_s = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        retrain_before, t0 = timer[0], clock()
        m, v = ogp.update(X[i:i + 1], y[i:i + 1])
        update_s[i] = clock() - t0 - (timer[0] - retrain_before)
        mean[i], var[i] = float(m[0]), float(v[0])
        if progress is not None and (i + 1) % 1000 == 0:
            progress(i + 1, n)
    return OnlineResult(
        step=w.origin[:count, 1].copy(), y=np.asarray(w.y[:count], float), fixed_mean=fixed_mean.numpy(),
        fixed_var=fixed_var.numpy(), online_mean=mean, online_var=var, update_s=update_s,
        budget=budget, policy=policy,
        retrain_every=int(retrain_every) if retrain_every else None, retrains=ogp.retrains,
        retrain_s=timer[0], noise_var=float(ogp.noise_var + ogp.jitter) * ogp.y_scale ** 2)


def scoring_first_step(model: DynamicsModel) -> int:
    """First step k scored in a file: that of the longest windows any kind with this model's
    --lags and --der-pole reads (der's filters: `lags_needed("der", ...)`), so np, pi and sp are
    scored on the same windows as der, and `n` does not depend on the kind."""
    cfg = model.config
    longest = replace(cfg.spec, lags=lags_needed("der", cfg.spec.lags, cfg.der_pole))
    return longest.first_step


def reference_prediction(model: DynamicsModel, traj: Trajectory, steps: np.ndarray):
    """The trivial predictor of DESIGN.md on windows at `steps`: (kind, prediction or None).

    forward: constant velocity, y_k = target_{k+1} - target_k guessed as target_k - target_{k-1};
    inverse: the training targets' mean (None for a model file that holds neither)."""
    if model.spec.task == "forward":
        target = traj.column(model.spec.target)
        return "constant_velocity", target[steps] - target[steps - 1]
    mean = model.training_target_mean()
    return "training_mean", None if mean is None else np.full(len(steps), mean)


def outside_training(model: DynamicsModel, X, source: str) -> dict | None:
    """``DynamicsModel.outside_training`` of windows X, with a warning naming `source` where at
    least ``OUTSIDE_WARNING`` of them leave the training range (one warning location: `dfsb
    evaluate --plot` scores and plots the same windows, and says it once)."""
    outside = model.outside_training(X)
    if outside is not None and outside["share"] >= OUTSIDE_WARNING:
        warnings.warn(f"{source}: {100 * outside['share']:.0f} % of the windows leave the "
                      f"training range ({describe_outside(outside)}): the model extrapolates there")
    return outside


def one_step_scores(model: DynamicsModel, traj: Trajectory, *, calibrated: bool = True) -> dict:
    """nRMSE, RMSE, NLPD and 2-sigma coverage of the one-step predictive distribution
    N(mean, c(x)^2 (latent var + noise var)) (c: the model's held-out ``calibration_scale``, per
    window c(x) >= c with ``calibration_method`` "latent"; 1 and "none" with ``calibrated``
    False; ``DynamicsModel.predictive``; plus g^T Sigma_x g where ``input_noise`` names its
    source; the noise part times the low-speed factor where ``low_speed`` names its variant;
    plus the high-speed noise term where ``high_speed`` names its variant;
    latent the variance-only floor's where ``variance_floor`` gives its margin),
    and the reference's nRMSE, on the scored
    windows of `traj` (steps >= `scoring_first_step`), and which of those windows leave the
    training range (``DynamicsModel.outside_training``; None for older files). Warns when the
    model is worse than the reference, and where ``OUTSIDE_WARNING`` of the windows leave the
    training range."""
    w = model.windows([traj], max_points=None)
    keep = w.origin[:, 1] >= scoring_first_step(model)
    if not keep.any():
        raise DataError(f"{traj.source}: no window to score: the file has {len(traj)} samples, "
                        f"scoring starts at step {scoring_first_step(model)}")
    X, y, steps = w.X[keep], w.y[keep], w.origin[keep, 1]
    mean, var = model.predictive(X, calibrated=calibrated)
    out = {"nrmse": nrmse(mean, y), "rmse": rmse(mean, y), "n": int(len(y)),
           "nlpd": nlpd(mean, var, y), "coverage_2sigma": coverage(mean, var, y),
           "calibration_scale": model.calibration.scale if calibrated else 1.0,
           "calibration_method": model.calibration.method if calibrated else "none",
           "input_noise": (model.calibration.input_noise["source"]
                           if calibrated and model.calibration.input_noise else "none"),
           "low_speed": (model.calibration.low_speed["variant"]
                         if calibrated and model.calibration.low_speed else "none"),
           "variance_floor": (model.calibration.variance_floor["margin"]
                              if model.calibration.variance_floor else "none"),
           "high_speed": (model.calibration.high_speed["variant"]
                          if calibrated and model.calibration.high_speed else "none")}
    kind, ref = reference_prediction(model, traj, steps)
    out["reference"] = {"kind": kind, "nrmse": None if ref is None else nrmse(ref, y)}
    out["outside_training"] = outside_training(model, X, traj.source)
    if ref is None:
        warnings.warn("the model file holds no training targets: no training-mean reference")
    elif out["nrmse"] > out["reference"]["nrmse"]:
        warnings.warn(f"{traj.source}: the model's nRMSE {out['nrmse']:.4g} is worse than the "
                      f"{kind.replace('_', '-')} reference's {out['reference']['nrmse']:.4g}",
                      stacklevel=2)
    return out


def evaluate_file(model_path, data_path, *, kstep: int | None = None, known: Sequence[str] = (),
                  starts: int = 50, seed: int = 0, online: bool = False,
                  budget: int | None = None, policy: str = "window",
                  retrain_every: int | None = None,
                  retrain_iter: int = DEFAULT_RETRAIN_ITER) -> dict:
    """{"nrmse", "rmse", "n", "nlpd", "coverage_2sigma", "calibration_scale",
    "calibration_method", "input_noise", "low_speed", "variance_floor", "high_speed", "reference",
    "outside_training"} of
    one-step predictions on
    the scored windows (`one_step_scores`: the same windows for every kind), plus "kstep_rmse"
    (K floats) with kstep, plus with `online` the prequential "online_nrmse", "online_rmse" (on
    the same windows; every window is learned) and the mean costs per sample
    "online_update_us" (predict + learn + budget), "online_step_us" (the same with retraining
    amortised) and the options used (see `online_predictions`). The model and the data may also
    be given loaded (a DynamicsModel, a Trajectory)."""
    model = model_path if isinstance(model_path, DynamicsModel) else DynamicsModel.load(model_path)
    spec = model.spec
    needed = (*spec.positions, *spec.inputs, spec.target)
    traj = (data_path if isinstance(data_path, Trajectory)
            else load_trajectory(data_path, required=needed))
    out = one_step_scores(model, traj)
    if online:
        res = online_predictions(model, traj, budget=budget, policy=policy,
                                 retrain_every=retrain_every, retrain_iter=retrain_iter)
        summary = res.summary(first_step=scoring_first_step(model))
        out.update({k: v for k, v in summary.items() if k.startswith("online_")})
    if kstep:
        from .rollout import default_starts
        res = rollout(model, traj, kstep, starts=default_starts(traj, model, kstep, starts),
                      known=known, seed=seed)
        out["kstep_rmse"] = [float(v) for v in kstep_rmse(res.errors)]
    return out
