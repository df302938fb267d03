"""A trained dynamics model: which windows it reads, its kernel, its GP; saved as one file.

The file is a `torch.save` archive of plain data (loadable with `weights_only=True`):
a JSON description (format, dfsb version, task, columns, lags, kernel spec, physical-model text)
plus the GP state (hyperparameters and training windows).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from . import __version__
from . import calibration as cal
from .data import (DEFAULT_MAX_POINTS, Trajectory, WindowSpec, Windows, make_windows, outside_ranges,
                   window_quantities, window_ranges)
from .errors import ModelError
from .gp import PROFILE, PROFILE_PRUNED, SANDWICH, ExactGP, TrainReport, variance_floor_record
from .metrics import nlpd, rmse
from .physics import DEFAULT_DER_POLE, PhysicalModel, build_kernel, centers_targets, lags_needed

FORMAT = "dfsb-model"
FORMAT_VERSION = 1
# |mean| / spread of the training targets above which a physics model without a constant warns
OFFSET_WARNING = 0.5
# A sparse SP whose RBF part predicts held-out training windows worse than its PI part alone
# becomes that PI part (``DynamicsModel.guard_rbf``; docs/decisions.md, "Every window by default,
# the RBF guard, a bound that lost its precision (session 8, lead)")
RBF_GUARD = True
GUARD_TOLERANCE = 1.02   # kept where held-out RMSE sp <= this x pi's on every design (issue 11's 2 %)
# An RBF-only model (np) refitted with its lengthscales bounded at the training range of their
# inputs replaces the ML-II fit where it predicts held-out training windows better (on since the
# end of session 10: it fixes the arm's yaw np fits, 1.07-23.5x the reference, and switched 1 of
# 10 in-region fits of the study's data at +6 % / +2 %) (``DynamicsModel.guard_range``; docs/decisions.md, "The
# range guard (session 10, npguard)" and "The range guard on by default (session 10, lead)")
RANGE_GUARD = True
RANGE_GUARD_KINDS = ("np",)   # der measured too: it never failed its reference where the bound helps,
# and the rule switched one in-region der fit at a cost (+27 % / +93 % nRMSE, study seed 1)
RANGE_CAP = 1.0          # the candidate's lengthscales l_d <= RANGE_CAP x the range of input d
# The prior mean of a forward model (ModelConfig.prior_mean): "constant" (the training targets'
# mean for centred kinds, 0 for the physics kinds) or "reference", the trivial reference of
# ``dfsb evaluate``, m0(x) = target_k - target_{k-1} (constant velocity) plus that constant on
# the residual (``ExactGP.prior_w``). Inverse models: their reference (the training mean) is
# the prior mean already, so "reference" changes nothing. The default per kind (docs/decisions.md,
# "The reference as prior mean (session 11, cvmean)")
PRIOR_MEANS = ("constant", "reference")
# "heldout" (a setting, never what a file holds): ``fit`` fits both PRIOR_MEANS and keeps the one
# that predicts the held-out training windows better (``choose_prior_mean``); PRIOR_MEAN may name it
# per kind. Off by default: the held-out designs favour the reference on nearly every der/np fit,
# in region too (the in-region costs stay: np +60 % on one cell), and keep "constant" on the quick
# whirl der cell that needs it (docs/decisions.md, "The prior mean chosen on held-out data (session
# 13, cvchoice)")
PRIOR_MEAN_CHOICE = "heldout"
# the fold designs of the choice: the calibration's (another recording / the last fifth in time,
# the position range's edges) and the 20 % of windows fastest in some position ("speed", ``speed_folds``)
PRIOR_MEAN_DESIGNS = ("recording", "edge", "speed")
SPEED_GAP_KEPT = 0.6   # "speed-gap" (measured, not in PRIOR_MEAN_DESIGNS): conditioned on the 60 % slowest
PRIOR_MEAN: dict[str, str] = {}   # kind -> default where not "constant". pi and sp met the
# adoption rule (prediction within 0.5 % everywhere measured) but stay "constant": as a default it
# changes the SP model that control and dfsb learn plan on, which the rule did not measure (9 tests
# of control scenarios and hand-written posteriors assume the constant mean). der and np, which
# gain most off the region (quick seed 0 furuta-whirl 2.52x / 1.82x -> 0.84x / 1.23x the
# reference), did not meet it: in region up to +11 % / +60 % one step on single cells.
# Noise on the inputs (``calibration.input_noise_calibration``): kind -> the source of Sigma_x
# (``calibration.INPUT_SOURCES``) whose term g^T Sigma_x g ``fit`` adds to the one-step predictive
# variance; a kind not named has none. pi and sp met the adoption rule with "resolution" (off the
# region: cells in 0.90-0.98 13 -> 15 and 8 -> 13 of 25, mean NLPD lower, no cell worse by more
# than 0.005 nats; in region none pushed out); der and np did not with any source (EMPS der
# +0.70 nats, cells pushed out) (docs/decisions.md, "Noise on the inputs (session 12, nigp)")
INPUT_NOISE: dict[str, str] = {"pi": "resolution", "sp": "resolution"}
# Noise that rises as a joint stops (``calibration.low_speed_calibration``): kind -> the variant
# (``calibration.LOW_SPEED_VARIANTS``) whose factor f(x) = 1 + sum_p a_p exp(-(v_p / s_p)^2) on
# the noise part ``fit`` adds to the one-step predictive variance; a kind not named has none
# (docs/decisions.md, "Noise that rises as a joint stops (session 13, lowspeed)"). sp met the
# adoption rule with "heldout-keep" (off the region: cells in 0.90-0.98 13 -> 14 of 25, mean NLPD
# 0.338 -> 0.296, no cell worse by more than 0.001 nats; in region none pushed out); pi (15 -> 15),
# der and np did not with any variant
LOW_SPEED: dict[str, str] = {"sp": "heldout-keep"}
# Noise that rises with speed (``calibration.high_speed_calibration``): kind -> the variant
# (``calibration.HIGH_SPEED_VARIANTS``) whose term unit sum_p b_p phi_p(v_p) ``fit`` adds to the
# calibrated one-step predictive variance; a kind not named has none (docs/decisions.md, "Noise
# that rises with speed (session 17, speednoise)" and "The high-speed term for pi and sp (session
# 19)").
# "typical-ml" (phi_p = (max(0, v_p - s_p) / r_p)^2, s_p the conditioning windows' RMS speed) for
# pi and sp, each by the pooled rule fixed before its own fresh batteries (sp: quick 22-29, full
# 6-7, in region seeds 25-34: off region 20 -> 22 of 40 cells in [0.90, 0.98], none pushed out,
# mean NLPD change -0.0094 [95 % cluster bootstrap -0.0167, -0.0033], in region 16 -> 17 of 20;
# pi: quick 30-37, full 8-9, in region 35-44: 27 -> 30 of 40, none out, -0.0132 [-0.0263,
# -0.0049], in region 14 -> 16 of 20). Per battery it had missed single cells at the range's
# edges (sessions 17-18: quick 14-17 gained none; in region seed 21 D_sin 0.980 -> 0.981)
HIGH_SPEED: dict[str, str] = {"pi": "typical-ml", "sp": "typical-ml"}
# The variance-only floor (``ExactGP.variance_floor``): kind -> a margin m (log units; the pruned
# physics scales raised to start - m, ``gp.raised_scales``) or "profile" (each pruned scale raised
# to the largest value whose NLL rise on the training data is <= 1.92 nats, ``gp.profile_scales``);
# the one-step predictive variance (and the held-out calibration measured on it) is then the
# posterior's at the raised scales, the mean unchanged; a kind not named has none. pi and sp:
# "profile", which met the adoption rule (off the region 29 -> 35 of 50 cells in 0.90-0.98, none
# pushed out, NLPD lower or equal on 49; in region none pushed out; EMPS README sp unchanged;
# docs/decisions.md, "A floor the data bound (session 15, profloor)"); m = 2 pushed full seed 1's
# yaw joint over 0.98 ("A variance-only floor (session 14, floor)"). "sandwich": "profile" plus
# the physics weights' HAC sandwich excess (``gp.sandwich_excess``), the default for pi and sp
# since it met the same rule (35 -> 36 of 50, none pushed out, NLPD lower or equal on 42; in
# region none pushed out; EMPS README sp 0.914 -> 0.915; docs/decisions.md, "The weights'
# sandwich (session 16, covgap)"); "profile" is one --variance-floor away
VARIANCE_FLOOR: dict[str, float | str] = {"pi": "sandwich", "sp": "sandwich"}
# m: session 5's floor margin (chosen on quick seed 0, not retuned); the same value is the profile
# floor's test of a pruned scale (``gp.PROFILE_PRUNED``: below start - m), so it is held there once
VARIANCE_FLOOR_MARGIN = PROFILE_PRUNED


@dataclass
class ModelConfig:
    """Everything needed to rebuild the kernel of a model (stored as JSON in the model file)."""

    kind: str
    spec: WindowSpec
    dt: float
    physics_text: str | None = None
    r_kind: str = "structured"
    rank: int = 3
    der_pole: float = DEFAULT_DER_POLE
    periodic: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)
    sparse: int = 0                 # inducing points of the RBF part (0: the exact GP)
    sparse_method: str = "titsias"  # "titsias" (variational bound) or "fitc" (dfsb.sparse)
    prior_mean: str | None = None   # PRIOR_MEANS; None: the kind's default (PRIOR_MEAN)

    def to_json(self) -> dict:
        """The JSON description; ``prior_mean`` only where not "constant", so such a file is
        what a dfsb before the setting wrote (and one with it fails there loudly)."""
        d = asdict(self)
        d["spec"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.spec).items()}
        d["periodic"] = list(self.periodic)
        if (d["prior_mean"] or PRIOR_MEAN.get(self.kind, "constant")) == "constant":
            del d["prior_mean"]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "ModelConfig":
        """From ``to_json``'s description; a file without ``prior_mean`` has the constant one."""
        s = dict(d["spec"])
        for k in ("positions", "inputs"):
            s[k] = tuple(s[k])
        return cls(**{**d, "spec": WindowSpec(**s), "periodic": tuple(d.get("periodic", ())),
                      "prior_mean": d.get("prior_mean", "constant")})


def wrap_periodic(X: torch.Tensor, layout: dict[str, slice], periodic: Sequence[str]) -> torch.Tensor:
    """Shift each periodic history by a multiple of 2 pi so its newest sample lies in [-pi, pi).

    The window stays continuous inside (differences are unchanged), and an angle that went over
    the top n times reads like one that did not. Applied identically in training and rollouts.
    """
    if not periodic:
        return X
    X = X.clone()
    for name in periodic:
        sl = layout[name]
        shift = 2 * math.pi * torch.floor((X[:, sl.start] + math.pi) / (2 * math.pi))
        X[:, sl] -= shift[:, None]
    return X


def _brief(exc: Exception, limit: int = 300) -> str:
    """An exception as one line: its type and message, whitespace collapsed, cut at `limit`."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_variant(what: str, value: str, choices) -> None:
    """A calibration term's variant must be one of ``choices`` (or "off", handled by the caller)."""
    if value not in choices:
        raise ModelError(f"{what} must be one of {', '.join(choices)} or off, got {value!r}")


class DynamicsModel:
    """A GP model of y_k (forward: target_{k+1} - target_k; inverse: target_k) on history windows."""

    def __init__(self, config: ModelConfig, physics_source: str = "physical model"):
        """physics_source: the name the physical model's errors carry (its file, when known)."""
        self.config = config
        cfg = config
        for name in cfg.periodic:
            if name not in cfg.spec.positions:
                raise ModelError(f"periodic column {name!r} is not one of the positions")
        self.physics = (PhysicalModel.from_toml(cfg.physics_text, physics_source)
                        if cfg.physics_text else None)
        if cfg.prior_mean is None:
            cfg.prior_mean = PRIOR_MEAN.get(cfg.kind, "constant")
        # "heldout": fit() chooses (choose_prior_mean); the model is "constant" until it has
        self.chooses_prior_mean = cfg.prior_mean == PRIOR_MEAN_CHOICE and cfg.spec.task == "forward"
        if cfg.prior_mean == PRIOR_MEAN_CHOICE:
            cfg.prior_mean = "constant"
        if cfg.prior_mean not in PRIOR_MEANS:
            raise ModelError(f"prior_mean must be one of {', '.join(PRIOR_MEANS + (PRIOR_MEAN_CHOICE,))}, "
                             f"got {cfg.prior_mean!r}")
        self.spec = replace(cfg.spec, lags=lags_needed(cfg.kind, cfg.spec.lags, cfg.der_pole))
        kernel = build_kernel(cfg.kind, self.spec.layout, self.spec.positions, self.spec.inputs,
                              cfg.dt, physics=self.physics, r_kind=cfg.r_kind,
                              lags=cfg.spec.lags, der_pole=cfg.der_pole, rank=cfg.rank)
        if cfg.sparse:
            from .sparse import SparseGP
            self.gp = SparseGP(kernel, m=cfg.sparse, center=centers_targets(cfg.kind),
                               method=cfg.sparse_method)
        else:
            self.gp = ExactGP(kernel, center=centers_targets(cfg.kind))
            # a range-guarded fit keeps its lengthscale bound for later refits (guard_range)
            self.gp.lengthscale_cap = cfg.extra.get("lengthscale_cap")
        self.gp.prior_w = self.reference_weights() if cfg.prior_mean == "reference" else None
        self.report: TrainReport | None = None

    @classmethod
    def create(cls, kind: str, spec: WindowSpec, dt: float, *, physics: PhysicalModel | None = None,
               **options) -> "DynamicsModel":
        return cls(ModelConfig(kind=kind, spec=spec, dt=dt,
                               physics_text=physics.text if physics else None, **options),
                   physics_source=physics.source if physics else "physical model")

    @property
    def layout(self) -> dict[str, slice]:
        return self.spec.layout

    def reference_weights(self) -> torch.Tensor | None:
        """w of the constant-velocity reference as a linear mean on the window, x^T w =
        target_k - target_{k-1} (``evaluation.reference_prediction``; periodic wrapping shifts
        both alike); None for an inverse model (its reference is the training mean)."""
        if self.spec.task != "forward":
            return None
        w = torch.zeros(self.spec.dim, dtype=torch.float64)
        start = self.layout[self.spec.target].start
        w[start], w[start + 1] = 1.0, -1.0
        return w

    # ------------------------------------------------------------------ companion ARX models
    def attach_arx(self, arx) -> None:
        """Store a linear ARX model of a servo-driven position with this model (e.g. alpha)."""
        entry = {"output": arx.output, "input": arx.input, "na": arx.na, "nb": arx.nb,
                 "coef": [float(c) for c in arx.coef]}
        self.config.extra.setdefault("arx", {})[arx.output] = entry

    def arx_predictors(self) -> dict:
        """The stored ARX models by the position they predict (rollout predictors)."""
        from .arx import ARXModel
        return {name: ARXModel(e["output"], e["input"], e["na"], e["nb"], np.asarray(e["coef"]))
                for name, e in self.config.extra.get("arx", {}).items()}

    # ------------------------------------------------------------------ data
    def windows(self, trajs: Sequence[Trajectory], max_points: int | None = None) -> Windows:
        """History windows of the trajectories as this model reads them."""
        for tr in trajs:
            if abs(tr.dt - self.config.dt) > 1e-6 * self.config.dt:
                raise ModelError(f"{tr.source}: sampling step {tr.dt:g} s differs from the "
                                 f"model's {self.config.dt:g} s")
        return make_windows(trajs, self.spec, max_points=max_points)

    def prepare(self, X) -> torch.Tensor:
        X = torch.as_tensor(np.asarray(X) if not torch.is_tensor(X) else X, dtype=torch.float64)
        return wrap_periodic(X, self.layout, self.config.periodic)

    # ------------------------------------------------------------------ training and prediction
    def fit(self, trajs: Sequence[Trajectory], *, max_points: int | None = DEFAULT_MAX_POINTS,
            max_iter: int = 200, restarts: int = 0, seed: int = 0,
            progress: Callable[[int, float], None] | None = None,
            device: str = "cpu", optimise_inducing: bool = False,
            calibrate: bool | None = None, calibration_method: str | None = None,
            range_guard: bool | None = None, inducing_rule: str | None = None,
            input_noise: str | None = None, low_speed: str | None = None,
            variance_floor: float | str | None = None, high_speed: str | None = None) -> TrainReport:
        """Train on the windows of `trajs`; a sparse model may train on another torch `device`
        (the trained model comes back to the CPU) and optimise its inducing windows.
        `calibrate` (None: ``calibration.CALIBRATE``): then measure the held-out scale of the
        predictive std (``dfsb.calibration``; ``calibration``, ``predictive``) by
        `calibration_method` (None: ``calibration.DEFAULT_METHOD``; "scale" or "latent").
        `range_guard` (None: ``RANGE_GUARD``): an np model decides between the ML-II fit and a
        range-bounded refit on held-out windows first (``guard_range``); a bound saved with a
        loaded model is dropped first, so the guard compares ML-II with the bounded refit again
        (a fit without the guard keeps the bound). `inducing_rule` (None:
        ``sparse.INDUCING_RULE``): how a sparse fit re-chooses its inducing windows.
        `input_noise` (None: ``INPUT_NOISE`` of the kind; "off": none): the calibration adds the
        input-noise term of that source (``calibrate``); `low_speed` (None: ``LOW_SPEED`` of the
        kind; "off": none): and the low-speed noise factor of that variant; `high_speed` (None:
        ``HIGH_SPEED`` of the kind; "off": none): and the high-speed noise term; `variance_floor`
        (None: ``VARIANCE_FLOOR`` of the kind; "off": none): the variance-only floor's margin,
        the calibration measured on its variance. A model made with
        prior_mean "heldout" fits both prior means this way and keeps one (``choose_prior_mean``)."""
        w = self.windows(trajs, max_points=max_points)
        guard = RANGE_GUARD if range_guard is None else range_guard
        if guard and self._range_guarded:   # the guard decides the bound anew: ML-II unbounded
            self.gp.lengthscale_cap = None
            self.config.extra.pop("lengthscale_cap", None)
        options = dict(max_iter=max_iter, restarts=restarts, seed=seed, progress=progress,
                       device=device, optimise_inducing=optimise_inducing,
                       inducing_rule=inducing_rule)
        other = None
        if self.chooses_prior_mean:   # the other candidate, from the description before the fit
            other = DynamicsModel(ModelConfig.from_json(
                {**self.config.to_json(), "prior_mean": "reference"}))
        report = self._fit_guarded(w, guard, options)
        if other is not None:
            other._fit_guarded(w, guard, options)
            if self.choose_prior_mean({"constant": self, "reference": other}, w.origin) == "reference":
                self.gp, self.report = other.gp, other.report
                self.config.prior_mean, self.config.extra = "reference", other.config.extra
                report = other.report
        if cal.CALIBRATE if calibrate is None else calibrate:
            source = INPUT_NOISE.get(self.config.kind) if input_noise is None else input_noise
            slow = LOW_SPEED.get(self.config.kind) if low_speed is None else low_speed
            floor = VARIANCE_FLOOR.get(self.config.kind) if variance_floor is None else variance_floor
            fast = HIGH_SPEED.get(self.config.kind) if high_speed is None else high_speed
            self.calibrate(w.origin, method=calibration_method,
                           input_noise=None if source == "off" else source,
                           low_speed=None if slow == "off" else slow,
                           variance_floor=None if floor == "off" else floor,
                           high_speed=None if fast == "off" else fast)
        return report

    def _fit_guarded(self, w: Windows, guard: bool, options: dict) -> TrainReport:
        """``fit_windows`` on windows `w`, then the RBF guard and (`guard`) the range guard."""
        report = self.fit_windows(w.X, w.y, **options, _caller_depth=3)
        if RBF_GUARD:
            self.guard_rbf(w.origin)
        if guard:
            self.guard_range(w.X, w.y, w.origin, max_iter=options["max_iter"],
                             restarts=options["restarts"], seed=options["seed"])
        return report

    @staticmethod
    def choose_prior_mean(models: dict, origin: np.ndarray) -> str:
        """Of `models` ({"constant": fitted model, "reference": the same fitted with the reference
        prior mean}, on the same windows from ``origin``), the prior mean whose fit predicts the
        held-out windows of the fold designs better (``prior_mean_record``): "reference" where
        mean_d log(RMSE_reference,d / RMSE_constant,d) < 0 over the designs d of
        ``PRIOR_MEAN_DESIGNS`` (each weighted alike, as ``guard_range``), else "constant" (also
        where no design has folds). The record is stored as ``config.extra["prior_mean_choice"]``
        of every model in `models` (so also of the one kept)."""
        record = prior_mean_record(models, origin)
        for m in models.values():
            m.config.extra["prior_mean_choice"] = record
        return record["chosen"]

    def guard_rbf(self, origin: np.ndarray) -> dict | None:
        """A sparse SP keeps its RBF part only where it predicts held-out training windows no
        worse (within ``GUARD_TOLERANCE``) than its PI part alone (``SparseGP.rbf_off``), on
        every fold design of the calibration (``calibration.design_folds``: another recording /
        the last fifth in time, and the range edges; each with its fitted hyperparameters, no
        refit); else the model becomes that PI part. The record {"kept", "held_out": {design:
        {"sp", "pi"}}} (held-out RMSE of both per design) is stored as
        ``config.extra["rbf_guard"]``. Why (docs/decisions.md, "Every window by default, the RBF
        guard, a bound that lost its precision (session 8, lead)"): on every window of arm3-tau3
        the sparse SP scored 2.5-4.7x PI's test nRMSE off the training postures, on EMPS m = 256
        1.2x; the held-out designs saw both. None where there is nothing to guard (not a sparse
        SP, or no fold design)."""
        gp = self.gp
        if not self.config.sparse or getattr(gp, "rbf", None) is None or self.physics is None:
            return None
        designs = cal.design_folds(gp, origin, *self._fold_span_columns())
        off = gp.rbf_off()
        with torch.no_grad():
            held_out = {name: {"sp": cal.held_out_rmse(gp, folds), "pi": cal.held_out_rmse(off, folds)}
                        for name, (folds, _how) in designs.items() if folds}
        if not held_out:
            return None
        record = {"kept": all(r["sp"] <= GUARD_TOLERANCE * r["pi"] for r in held_out.values()),
                  "held_out": held_out}
        if not record["kept"]:
            self.gp = off
        self.config.extra["rbf_guard"] = record
        return record

    def guard_range(self, X, y, origin: np.ndarray, force: bool | None = None,
                    **fit_options) -> dict | None:
        """An RBF-only model (``RANGE_GUARD_KINDS``: np; exact GP) fitted by ML-II against the same
        kind refitted on the same windows X, y with every RBF lengthscale bounded at the
        training range of its input, l_d <= ``RANGE_CAP`` (max x_d - min x_d)
        (``ExactGP.lengthscale_cap``; ``fit_options`` as ``fit_windows``'s): both predict the
        held-out windows of every fold design of the calibration (``calibration.design_folds``:
        another recording / the last fifth in time, and the range edges; each conditioned on the
        rest with its fitted hyperparameters, ``calibration.held_out_rmse``), and the capped fit
        replaces the ML-II one where it predicts them better on the designs' geometric mean,
        mean_d log(RMSE_capped,d / RMSE_ML,d) < 0 (each design weighted alike; "lower on every
        design" kept the yaw fits, whose edge design favours ML-II slightly). Why (docs/decisions.md,
        "The range guard (session 10, npguard)"): ML-II's RBF on the arm's yaw joint extrapolated
        a trend off the training postures (test nRMSE 1.07 and 8.8 against the training mean's
        1), which the bound removes; on the shoulder and elbow the bound costs accuracy. The
        record {"capped", "log_ratio", "cap", "held_out": {design: {"ml", "capped", "mean"}}}
        (held-out RMSE; "mean": the conditioning windows' mean target, the prior mean) is
        stored as ``config.extra["range_guard"]``. None where there is nothing to guard (another kind, a
        sparse GP, no fold design): the model is unchanged. ``force`` True / False: that fit
        whatever the designs say (the record still says what they said; for measurement)."""
        if not self._range_guarded:
            return None
        gp = self.gp
        designs = {name: folds for name, (folds, _how)
                   in cal.design_folds(gp, origin, *self._fold_span_columns()).items() if folds}
        if not designs:
            return None
        alt = DynamicsModel(ModelConfig.from_json(self.config.to_json()))
        alt.gp.lengthscale_cap = RANGE_CAP
        alt.fit_windows(X, y, **fit_options, _caller_depth=2)
        yt = (gp.y * gp.y_scale + gp.y_mean).cpu().numpy()
        held_out = {}
        with torch.no_grad():
            for name, folds in designs.items():
                mean = np.concatenate([yt[h] - yt[c].mean() for h, c in folds])
                held_out[name] = {"ml": cal.held_out_rmse(gp, folds),
                                  "capped": cal.held_out_rmse(alt.gp, folds),
                                  "mean": float(np.sqrt(np.mean(mean ** 2)))}
        log_ratio = float(np.mean([math.log(r["capped"] / r["ml"]) for r in held_out.values()]))
        record = {"capped": log_ratio < 0.0, "log_ratio": log_ratio, "cap": RANGE_CAP,
                  "held_out": held_out}
        if record["capped"] if force is None else force:
            self.gp, self.report = alt.gp, alt.report
            self.config.extra["lengthscale_cap"] = RANGE_CAP   # warm refits stay bounded
        else:
            self.config.extra.pop("lengthscale_cap", None)
        self.config.extra["range_guard"] = record
        return record

    @property
    def _range_guarded(self) -> bool:
        """Whether ``guard_range`` applies: an exact GP of a ``RANGE_GUARD_KINDS`` kind."""
        return self.config.kind in RANGE_GUARD_KINDS and not self.config.sparse

    def speed_columns(self) -> np.ndarray:
        """(n, positions) each position's velocity (x_k - x_(k-1)) / dt on the GP's training
        windows (``data.window_quantities``, the training range's; the constant-velocity
        reference's reading; ``speed_folds`` ranks it)."""
        q = window_quantities(self.gp.X.cpu().numpy(), self.spec, self.config.dt)
        return np.stack([q[p]["velocity"] for p in self.spec.positions], 1)

    def _fold_span_columns(self) -> tuple[int, list[int]]:
        """The held-out folds' gap (a window's span, so no held-out window shares a sample with
        the conditioning ones) and the window columns of each position's newest sample."""
        return self.spec.first_step + 2, [self.layout[p].start for p in self.spec.positions]

    def calibrate(self, origin: np.ndarray, rule: str = cal.DEFAULT_RULE,
                  method: str | None = None, input_noise: str | None = None,
                  low_speed: str | None = None, variance_floor: float | None = None,
                  high_speed: str | None = None) -> cal.Calibration:
        """Measure and store the held-out scale of the predictive std (``dfsb.calibration``)
        for the fitted GP, whose training windows came from (file, step) ``origin``;
        ``input_noise`` (one of ``calibration.INPUT_SOURCES``, None: off): with that source's
        input-noise term (``measure_input_noise``); ``low_speed`` (one of
        ``calibration.LOW_SPEED_VARIANTS``, None: off): with that low-speed noise factor on top
        (``measure_low_speed``); ``high_speed`` (one of ``calibration.HIGH_SPEED_VARIANTS``, None:
        off): and the high-speed noise term on top (``measure_high_speed``); ``variance_floor`` (a margin m > 0, "profile": each pruned
        scale to its profile-likelihood bound, ``gp.profile_scales``; "sandwich": "profile" plus
        the physics weights' HAC sandwich excess, ``gp.sandwich_excess``; None: off): everything
        measured on the variance-only floor's latent variance (``ExactGP.floored``), recorded as
        the calibration's ``variance_floor``."""
        if len(origin) != self.gp.X.shape[0]:
            raise ModelError(f"calibrate: {len(origin)} origins for {self.gp.X.shape[0]} "
                             f"training windows")
        if (variance_floor is not None and variance_floor not in (PROFILE, SANDWICH)
                and not float(variance_floor) > 0):
            raise ModelError(f"variance_floor must be > 0 (log units), {PROFILE!r} or {SANDWICH!r}, "
                             f"got {variance_floor}")
        floor = F = None
        if variance_floor is not None and self.physics is not None:
            floor, F = variance_floor_record(self.gp, variance_floor)
        self._use_floor(floor)
        if floor is not None and variance_floor == SANDWICH:
            self.gp._sandwich = F          # measured with the record: not again on first use
        result = cal.calibrate(self.gp, origin, *self._fold_span_columns(), rule, method=method)
        result = replace(result, variance_floor=floor)
        if input_noise is not None:
            if input_noise not in cal.INPUT_SOURCES:
                raise ModelError(f"input_noise must be one of {', '.join(cal.INPUT_SOURCES)} or "
                                 f"off, got {input_noise!r}")
            result = result.with_input_noise(self.measure_input_noise(origin, rule).get(input_noise))
        if low_speed is not None:
            _check_variant("low_speed", low_speed, cal.LOW_SPEED_VARIANTS)
            result = result.with_low_speed(
                self.measure_low_speed(origin, result, rule, (low_speed,)).get(low_speed))
        if high_speed is not None:
            _check_variant("high_speed", high_speed, cal.HIGH_SPEED_VARIANTS)
            result = result.with_high_speed(
                self.measure_high_speed(origin, result, rule, (high_speed,)).get(high_speed))
        self.config.extra["calibration"] = result.to_json()
        return result

    def measure_variance_floor(self, origin: np.ndarray, margin: float | None) -> cal.Calibration:
        """The stored calibration's settings (rule, method, input-noise source, low-speed
        variant) measured again on the same fit with the variance-only floor at ``margin``
        (None: off); nothing stored (score it with ``predictive(calibration=...)``)."""
        stored, c = self.config.extra.get("calibration"), self.calibration
        try:
            return self.calibrate(origin, c.rule, method=c.method,
                                  input_noise=c.input_noise["source"] if c.input_noise else None,
                                  low_speed=c.low_speed["variant"] if c.low_speed else None,
                                  variance_floor=margin,
                                  high_speed=c.high_speed["variant"] if c.high_speed else None)
        finally:
            self.config.extra["calibration"] = stored
            self._use_floor(c.variance_floor)

    def measure_input_noise(self, origin: np.ndarray, rule: str = cal.DEFAULT_RULE) -> dict:
        """{source: input-noise term} of every ``calibration.INPUT_SOURCES`` for the fitted GP
        (``calibration.input_noise_calibration``; nothing stored: ``calibrate`` stores one)."""
        return cal.input_noise_calibration(self.gp, origin, *self._fold_span_columns(),
                                           self.input_groups, self.spec.positions, rule)

    def measure_low_speed(self, origin: np.ndarray, base: cal.Calibration,
                          rule: str = cal.DEFAULT_RULE, variants=None) -> dict:
        """{variant: low-speed noise factor} of every ``calibration.LOW_SPEED_VARIANTS`` (or of
        ``variants``) on top of the calibration ``base`` (its input-noise term where on) for the
        fitted GP (``calibration.low_speed_calibration``; nothing stored: ``calibrate`` stores one)."""
        return cal.low_speed_calibration(self.gp, origin, *self._fold_span_columns(),
                                         self.input_groups, self.spec.positions, self.config.dt,
                                         base, rule, variants=variants)

    def measure_high_speed(self, origin: np.ndarray, base: cal.Calibration,
                           rule: str = cal.DEFAULT_RULE, variants=None) -> dict:
        """{variant: high-speed noise term} of every ``calibration.HIGH_SPEED_VARIANTS`` (or of
        ``variants``) on top of the calibration ``base`` for the fitted GP
        (``calibration.high_speed_calibration``; nothing stored: ``calibrate`` stores one)."""
        return cal.high_speed_calibration(self.gp, origin, *self._fold_span_columns(),
                                          self.input_groups, self.spec.positions, self.config.dt,
                                          base, rule, variants=variants)

    def window_speeds(self, X, span: int | None = None) -> np.ndarray:
        """(n, positions) |x_p,k - x_p,k-span| / (span dt) at windows X (``calibration.window_speeds``)."""
        return cal.window_speeds(self.prepare(X), self.input_groups, self.config.dt, span)

    @property
    def input_groups(self) -> list[range]:
        """Per position the window columns of its history (one input-noise variance each)."""
        return [range(self.layout[p].start, self.layout[p].stop) for p in self.spec.positions]

    def input_term(self, X) -> np.ndarray:
        """(n, positions) |d mean / d x_p|^2 at windows X (``calibration.input_term``)."""
        return cal.input_term(self.gp, self.prepare(X), self.input_groups)

    @property
    def calibration(self) -> cal.Calibration:
        """The stored calibration (scale 1 for a model fitted without, or an older file)."""
        return cal.Calibration.from_json(self.config.extra.get("calibration"))

    def _use_floor(self, record: dict | None) -> None:
        """The GP's variance-only floor as a calibration's ``variance_floor`` record says
        (None: off; ``ExactGP.variance_floor``, ``floor_raised``)."""
        margin = None if record is None else (record["margin"] if record["margin"] in (PROFILE, SANDWICH)
                                              else float(record["margin"]))
        raised = None if record is None else record["raised"]
        if self.gp.variance_floor != margin or self.gp.floor_raised != raised:
            self.gp.variance_floor, self.gp.floor_raised = margin, raised
            self.gp.__dict__.pop("_floor_twin", None)
            self.gp.__dict__.pop("_sandwich", None)

    def fit_windows(self, X, y, *, max_iter: int = 200, restarts: int = 0, seed: int = 0,
                    progress: Callable[[int, float], None] | None = None,
                    device: str = "cpu", optimise_inducing: bool = False,
                    inducing_rule: str | None = None, _caller_depth: int = 1) -> TrainReport:
        """Train on history windows X (eq. 5, in this model's layout) and targets y
        (``fit`` on trajectories, ``dfsb.sklearn.DFSBRegressor`` on window arrays)."""
        y = np.asarray(y, dtype=np.float64)
        X = self.prepare(X)
        self._check_offset(X, y, stacklevel=2 + _caller_depth)  # the warning names the user's line
        self.config.extra["target_mean"] = float(np.mean(y))   # the inverse models' reference
        self.config.extra["training_range"] = window_ranges(X.numpy(), self.spec, self.config.dt)
        self.config.extra.pop("calibration", None)   # measured for a fit (``fit``), not kept over one
        self._use_floor(None)
        torch.manual_seed(seed)
        options = {"device": device} if device != "cpu" else {}
        if options and not self.config.sparse:
            raise ModelError("only the sparse engine runs on another device (use sparse=M)")
        if optimise_inducing:
            if not self.config.sparse:
                raise ModelError("only the sparse engine has inducing windows (use sparse=M)")
            options["optimise_inducing"] = True
        if inducing_rule is not None:
            if not self.config.sparse:
                raise ModelError("only the sparse engine has inducing windows (use sparse=M)")
            options["inducing_rule"] = inducing_rule
        self.report = self.gp.fit(X, y, max_iter=max_iter, restarts=restarts,
                                  seed=seed, progress=progress, **options)
        return self.report

    def _check_offset(self, X: torch.Tensor, y: np.ndarray, stacklevel: int = 3) -> None:
        """Warn when a physics model without a constant term meets targets with a clear offset:
        its targets are not centred (docs/decisions.md), so the offset must be a [[term]]. The
        targets are the GP's, y - m0(x) under a prior mean (``ExactGP.prior_w``; X prepared)."""
        if self.gp.center or self.physics is None or any(not t.factors for t in self.physics.terms):
            return
        if self.gp.prior_w is not None:
            y = y - self.gp.prior_mean(X).cpu().numpy()
        mean, spread = float(np.mean(y)), float(np.std(y))
        if abs(mean) > OFFSET_WARNING * spread:
            times = f"{abs(mean) / spread:.2g} times" if spread > 0 else "far above"
            warnings.warn(f"the training targets have mean {mean:.4g}, {times} "
                          f"their spread, and the physical model has no constant term: add an empty "
                          f"[[term]] (factors = []) if the offset is real", stacklevel=stacklevel)

    def outside_training(self, X) -> dict | None:
        """Which windows X leave the training windows' range (``data.outside_ranges`` of the
        ranges stored at fit, ``config.extra["training_range"]``: per position its newest
        sample, velocity and acceleration by backward differences, per input its value; X
        prepared as the GP reads it); None for a file written before dfsb stored them."""
        ranges = self.config.extra.get("training_range")
        if ranges is None:
            return None
        return outside_ranges(self.prepare(X).numpy(), self.spec, self.config.dt, ranges)

    def training_target_mean(self) -> float | None:
        """Mean of the training targets: stored at fit; for files written before that, the mean
        of the training windows the GP keeps (the same windows for an exact GP); None if none."""
        if "target_mean" in self.config.extra:
            return float(self.config.extra["target_mean"])
        y = self.gp.y
        if y.numel() == 0:
            return None
        return float(self.gp.y_mean + self.gp.y_scale * y.mean())

    def predict(self, X, *, with_var: bool = True, floored: bool = False):
        """Mean and latent variance of y at windows X (numpy in, torch out); uncalibrated (what
        rollouts and control read; one-step predictive distributions: ``predictive``);
        ``floored``: the variance-only floor's latent variance where the calibration has it on
        (``ExactGP.floored``; the mean is the same)."""
        return self.gp.predict(self.prepare(X), with_var=with_var, floored=floored)

    def predictive(self, X, *, calibrated: bool = True, calibration: cal.Calibration | None = None):
        """Mean and variance of an observed y at windows X (numpy in, numpy out): latent plus
        noise variance, times c(x)^2 (``calibration.scales``: the single scale c, or with method
        "latent" c(x) >= c at each window's latent / noise ratio) unless ``calibrated`` is False;
        with the input-noise term on, c_in^2 (latent + noise + g(x)^T Sigma_x g(x))
        (``Calibration.variance``, ``input_term``); with the low-speed noise on, its noise part
        times f(x) / m at the windows' speeds (``window_speeds``); with the high-speed noise on,
        plus its term at those speeds; with the variance-only floor
        on (the calibration's ``variance_floor``), latent is its variance (``ExactGP.floored``).
        ``calibration``: that one instead of the stored one (the same fit scored another way)."""
        c = self.calibration if calibration is None else calibration
        self._use_floor(c.variance_floor)
        try:
            mean, latent = self.predict(X, floored=True)
        finally:
            if calibration is not None:
                self._use_floor(self.calibration.variance_floor)
        latent = latent.numpy()
        noise = self.gp.target_noise_var
        var = latent + noise
        if calibrated:
            slow = c.low_speed or c.high_speed
            speed = self.window_speeds(X, slow["span"]) if slow else None
            var = c.variance(latent, noise, self.input_term(X) if c.input_noise else None, speed)
        return mean.numpy(), var

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        path = Path(path)
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "dfsb_version": __version__,
            "description": json.dumps(self.config.to_json()),
            "report": json.dumps(asdict(self.report) if self.report else None),
            "state": {k: v.detach().clone() for k, v in self.gp.state_dict().items()},
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            torch.save(payload, tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path) -> "DynamicsModel":
        path = Path(path)
        try:
            payload = torch.load(path, weights_only=True)
        except FileNotFoundError:
            raise ModelError(f"{path}: no such model file") from None
        except Exception as exc:  # a broken or foreign file: one clear line
            raise ModelError(f"{path}: not a dfsb model file ({type(exc).__name__})") from None
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ModelError(f"{path}: not a dfsb model file")
        if payload.get("format_version") != FORMAT_VERSION:
            raise ModelError(f"{path}: model format {payload.get('format_version')} was written by "
                             f"dfsb {payload.get('dfsb_version')}; this dfsb {__version__} reads "
                             f"format {FORMAT_VERSION} only: refit the model")
        written = f"written by dfsb {payload.get('dfsb_version')}, read by dfsb {__version__}"
        try:
            config = ModelConfig.from_json(json.loads(payload["description"]))
            state = payload["state"]
            X, y = state["X"], state["y"]
            report = json.loads(payload.get("report") or "null")
            report = TrainReport(**report) if report else None
        except Exception as exc:
            raise ModelError(f"{path}: its description or training data cannot be read ({written}: "
                             f"{_brief(exc)}); the file is damaged or from an incompatible "
                             f"dfsb") from None
        try:   # the file reads; what fails now is rebuilding its kernel from the description
            model = cls(config)
        except ModelError as exc:
            raise ModelError(f"{path}: cannot rebuild the {config.kind} model it describes "
                             f"({written}): {exc}") from None
        except Exception as exc:
            raise ModelError(f"{path}: cannot rebuild the {config.kind} model it describes "
                             f"({written}): {_brief(exc)}") from None
        try:
            model.gp.X, model.gp.y = X, y
            if "Z" in state:                      # a sparse model's inducing windows
                model.gp.Z = state["Z"]
            # files written before the two-stage SP: one joint GP (the posterior they were fitted as)
            state = {"physics_log_noise": torch.tensor(math.nan, dtype=torch.float64), **state}
            model.gp.load_state_dict(state)
        except Exception as exc:
            raise ModelError(f"{path}: its stored hyperparameters do not fit the {config.kind} "
                             f"kernel that this dfsb builds from its description ({written}: "
                             f"{_brief(exc)}); refit the model") from None
        model.report = report
        model._use_floor(model.calibration.variance_floor)
        return model


def prior_mean_record(models: dict, origin: np.ndarray, designs=PRIOR_MEAN_DESIGNS) -> dict:
    """Held-out RMSE and NLPD (mean of 0.5 log(2 pi v) + (y - mean)^2 / 2v, v = latent + noise,
    uncalibrated) of each fitted model of `models` ({prior mean: DynamicsModel}, the same windows)
    on the fold `designs`: "recording" and "edge" (``calibration.design_folds``), "speed" (the
    windows fastest in some position, ``speed_folds``); each fold conditioned on the rest with
    the model's fitted hyperparameters (``calibration.held_out_predictions``). {"chosen",
    "log_ratio": mean_d log(RMSE_reference,d / RMSE_constant,d), "nlpd_diff": mean_d
    (NLPD_reference,d - NLPD_constant,d), "held_out": {design: {prior mean: {"rmse", "nlpd"}}}};
    "chosen" is "reference" where log_ratio < 0."""
    base = models["constant"]
    span, newest = base._fold_span_columns()
    folds = {name: f for name, (f, _how) in cal.design_folds(base.gp, origin, span, newest).items()
             if f and name in designs}
    for name, kept in (("speed", 1.0), ("speed-gap", SPEED_GAP_KEPT)):
        if name in designs:
            f, _how = speed_folds(base, origin, kept)
            if f:
                folds[name] = f
    held_out = {}
    with torch.no_grad():
        for name, f in folds.items():
            held_out[name] = {}
            for pm, m in models.items():
                rows = cal.held_out_predictions(m.gp, f)
                y, mean, latent = (torch.cat(part).cpu().numpy() for part in zip(*rows))
                var = latent + m.gp.target_noise_var
                held_out[name][pm] = {"rmse": rmse(mean, y), "nlpd": nlpd(mean, var, y)}
    if not held_out:
        return {"chosen": "constant", "log_ratio": None, "nlpd_diff": None, "held_out": {}}
    log_ratio = float(np.mean([math.log(r["reference"]["rmse"] / r["constant"]["rmse"])
                               for r in held_out.values()]))
    nlpd_diff = float(np.mean([r["reference"]["nlpd"] - r["constant"]["nlpd"]
                               for r in held_out.values()]))
    return {"chosen": "reference" if log_ratio < 0.0 else "constant", "log_ratio": log_ratio,
            "nlpd_diff": nlpd_diff, "held_out": held_out}


def speed_folds(model: DynamicsModel, origin: np.ndarray, kept: float = 1.0):
    """The ``calibration.edge_folds`` fold of the windows most outlying in some position's newest
    velocity (x_k - x_(k-1)) / dt (``DynamicsModel.speed_columns``): the fastest 20 % held out, as a
    test run faster than the training data leaves it; ``kept`` < 1: conditioned only on the
    ``kept`` share of windows least outlying (a band between them dropped: "speed-gap")."""
    speed = model.speed_columns()
    span = model._fold_span_columns()[0]
    folds, how = cal.edge_folds(speed, origin, range(speed.shape[1]), span)
    if kept >= 1.0 or not folds:
        return folds, how
    n = len(speed)
    ranks = np.argsort(np.argsort(speed, axis=0, kind="stable"), axis=0) / max(n - 1, 1)
    order = np.argsort(np.max(np.abs(ranks - 0.5), axis=1), kind="stable")
    slow = np.zeros(n, dtype=bool)
    slow[order[:int(kept * n)]] = True
    (held, cond), = folds
    cond = cond[slow[cond]]
    if len(cond) < cal.MIN_WINDOWS:
        return [], "none (too few windows)"
    return [(held, cond)], f"{how}, conditioned on the {kept:.0%} slowest"
