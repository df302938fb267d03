"""Test beds off the training region: data (reproducible from a seed) and the scoring of every
model kind on them (issue 11, item 6).

* ``arm3_bed``: inverse dynamics of one joint of the 3-joint arm (``dfsb.plant.arm3``), trained
  on two "sin" tracking runs (working postures), tested on a "reach" run whose postures lie
  partly outside them;
* ``furuta_bed``: the Furuta pendulum's forward model, trained on D_sin (the study's training
  set) and tested on D_whirl (swings over the top: angles the training data never reached);
* ``emps_bed``: the real EMPS joint, trained on DATA_EMPS.mat, tested on DATA_EMPS_PULSES.mat.

``score_bed`` fits each kind on the training files and scores it on the test file exactly as
``dfsb evaluate --json`` does (``dfsb.evaluation.one_step_scores``: the same windows for every
kind, der's longer filters do not change ``n``): nRMSE, the trivial reference's nRMSE
(constant-velocity guess for forward models, the training mean for inverse ones), NLPD (noise
included) and the share of targets within mean +- 2 std, with the predictive std scaled by the
model's held-out calibration c (``dfsb.calibration``, its default method), the same without
(``uncalibrated``) and with each method (``by_method``: "scale", "latent"; the same fit) and
each source of the input-noise term (``by_input``: ``calibration.INPUT_SOURCES``; the same fit,
``DynamicsModel.measure_input_noise``) and each variant of the low-speed noise factor on top of
the default (``by_low_speed``: ``calibration.LOW_SPEED_VARIANTS``, ``DynamicsModel.measure_low_speed``); plus z_rms = RMS of (y - mean) / std
(1 for an honest Gaussian; 10: errors ten times the predicted std). ``outside_share`` measures
how far a test run leaves the training region: per position, the share of test samples outside the training range.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import calibration as cal
from .data import Trajectory, WindowSpec, any_outside, load_trajectory, outside_windows
from .errors import DfsbError
from .evaluation import one_step_scores, scoring_first_step
from .gp import PROFILE, SANDWICH
from .metrics import coverage, nlpd, nrmse, rmse
from .model import VARIANCE_FLOOR_MARGIN, DynamicsModel
from .physics import MODEL_KINDS, PHYSICS_KINDS, PhysicalModel

__all__ = [
    "BEDS",
    "Bed",
    "arm3_bed",
    "emps_bed",
    "furuta_bed",
    "make_bed",
    "reliability",
    "outside_share",
]

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Bed:
    """One test bed: training files, a test file, the window spec and the physical model."""

    name: str
    spec: WindowSpec
    train: list[Trajectory]
    test: Trajectory
    physics: PhysicalModel
    periodic: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)
    test_truth: dict | None = None   # simulated beds: the test run's true signals, the target's by its name

    @property
    def dt(self) -> float:
        return self.train[0].dt


def outside_share(train: Sequence[Trajectory], test: Trajectory, columns: Sequence[str]) -> dict:
    """Per column: the share of test samples outside [min, max] of the training samples."""
    out = {}
    for c in columns:
        lo = min(float(tr.column(c).min()) for tr in train)
        hi = max(float(tr.column(c).max()) for tr in train)
        x = test.column(c)
        out[c] = float(np.mean((x < lo) | (x > hi)))
    return out


def by_range(model: DynamicsModel, X, y, mean, var) -> dict:
    """{"inside", "outside"}: the scored windows X inside and outside the model's training range
    (``data.outside_windows``, any quantity outside), each with "n", the RMSE over the whole
    test's target std ("nrmse", so the two add up to the bed's) and the 2-sigma coverage."""
    flags = outside_windows(model.prepare(X).numpy(), model.spec, model.config.dt,
                            model.config.extra["training_range"])
    out_mask = any_outside(flags, len(y))
    spread = float(np.std(y))
    res = {}
    for part, m in (("inside", ~out_mask), ("outside", out_mask)):
        res[part] = {"n": int(m.sum()),
                     "nrmse": rmse(mean[m], y[m]) / spread if m.any() else None,
                     "coverage_2sigma": coverage(mean[m], var[m], y[m]) if m.any() else None}
    return res


# ----------------------------------------------------------------------------- the beds
ARM3_DURATIONS = {"train": (60.0, 30.0), "test": (30.0, 20.0)}   # s: (full, quick)


def arm3_bed(seed: int = 0, quick: bool = False, target: str = "tau2", lags: int = 10) -> Bed:
    """arm3 inverse dynamics of ``target``: two "sin" runs to train on, one "reach" run to test.

    Three generators spawned from ``seed`` (one per run). Positions q1, q2, q3; the shipped
    physics file of the joint."""
    from .plant.arm3 import JOINTS, TORQUES, arm3_physics_text, run_arm3

    i = 1 if quick else 0
    streams = np.random.SeedSequence(int(seed)).spawn(3)
    runs = []
    for k, (exc, ss) in enumerate(zip(("sin", "sin", "reach"), streams)):
        dur = ARM3_DURATIONS["test" if k == 2 else "train"][i]
        traj, truth = run_arm3(exc, dur, int(ss.generate_state(1)[0]))
        runs.append(traj)
    spec = WindowSpec(task="inverse", target=target, positions=JOINTS, lags=lags)
    physics = PhysicalModel.from_toml(arm3_physics_text(target), f"dfsb/plant/arm3_{target}.toml")
    return Bed(f"arm3-{target}", spec, runs[:2], runs[2], physics,
                   info={"outside": outside_share(runs[:2], runs[2], JOINTS), "seed": int(seed),
                         "quick": bool(quick)},
               test_truth={**truth, target: truth["tau"][:, TORQUES.index(target)]})


WHIRL_S = 20.0  # s, the Furuta bed's test run


def furuta_bed(seed: int = 0, quick: bool = False, lags: int = 10) -> Bed:
    """Furuta forward model of theta: the study's D_sin training set, a D_whirl test run (its
    own stream spawned from ``seed``, ``WHIRL_S`` long in both modes: over seeds 0-9 it passed
    the top 2-13 times and spent 17-47 % of the time above horizontal; 10 s runs sometimes
    never passed the top)."""
    from .experiments import furuta_physics, furuta_spec
    from .plant.excitation import passes_over_top, run_excitation, standard_datasets

    train = standard_datasets(seed, quick)["train"]
    ss = np.random.SeedSequence([int(seed), 11]).spawn(1)[0]
    test, truth = run_excitation("whirl", WHIRL_S, int(ss.generate_state(1)[0]))

    def above(tr):
        return float(np.mean(np.cos(tr.column("theta")) < 0.0))
    info = {"outside": outside_share([train], test, ("alpha", "theta")),
            "above_horizontal": {"train": above(train), "test": above(test)},
            "passes_over_top": {"train": passes_over_top(train.column("theta")),
                                "test": passes_over_top(test.column("theta"))},
            "seed": int(seed), "quick": bool(quick)}
    return Bed("furuta-whirl", furuta_spec(lags), [train], test, furuta_physics(),
                   periodic=("theta",), info=info, test_truth=truth)


def emps_data_dir(folder: str | os.PathLike | None = None) -> Path:
    """``folder``, else $DFSB_EMPS, else ../shared/data/emps beside the repository."""
    for cand in (folder, os.environ.get("DFSB_EMPS"), REPO.parent / "shared" / "data" / "emps"):
        if cand and (Path(cand) / "DATA_EMPS.mat").is_file():
            return Path(cand)
    raise DfsbError("EMPS data not found (give the folder or set DFSB_EMPS); it holds "
                    "DATA_EMPS.mat and DATA_EMPS_PULSES.mat")


def emps_bed(folder: str | os.PathLike | None = None, lags: int = 10,
             physics: str | os.PathLike | None = None) -> Bed:
    """EMPS inverse dynamics of vir from qm: DATA_EMPS.mat to train, DATA_EMPS_PULSES.mat to
    test; physics examples/emps/emps.toml of the checkout unless given."""
    d = emps_data_dir(folder)
    train = load_trajectory(d / "DATA_EMPS.mat", required=("qm", "vir"))
    test = load_trajectory(d / "DATA_EMPS_PULSES.mat", required=("qm", "vir"))
    path = Path(physics) if physics else REPO / "examples" / "emps" / "emps.toml"
    spec = WindowSpec(task="inverse", target="vir", positions=("qm",), lags=lags)
    return Bed("emps", spec, [train], test, PhysicalModel.load(path),
                   info={"outside": outside_share([train], test, ("qm",))})


#: The beds by name: name -> (function, keyword arguments); quick/seed are passed where taken.
BEDS: dict[str, tuple[Callable[..., Bed], dict]] = {
    "arm3-tau1": (arm3_bed, {"target": "tau1"}),
    "arm3-tau2": (arm3_bed, {"target": "tau2"}),
    "arm3-tau3": (arm3_bed, {"target": "tau3"}),
    "furuta-whirl": (furuta_bed, {}),
    "emps": (emps_bed, {}),
}


def make_bed(name: str, seed: int = 0, quick: bool = False) -> Bed:
    try:
        fn, kwargs = BEDS[name]
    except KeyError:
        raise DfsbError(f"unknown test bed {name!r} (choose from {', '.join(BEDS)})") from None
    if fn is emps_bed:
        return fn(**kwargs)
    return fn(seed=seed, quick=quick, **kwargs)


# ----------------------------------------------------------------------------- scoring
def noise_floor(bed: Bed, steps: np.ndarray) -> float | None:
    """nRMSE on the windows of ``steps`` (their k) of an oracle that knows the test run's
    noiseless target (``Bed.test_truth[target]``), so that its only error is the logged target's
    measurement noise: the floor no model of the logged target can get below. Forward
    (y = q_{k+1} - q_k, q_k measured): the oracle predicts q*_{k+1} - q_k, missing the noise of
    q_{k+1} only (a lower bound: a model must also infer q_k's noise from the history);
    inverse (y = tau_k): tau*_k. None for real data (no truth)."""
    if bed.test_truth is None:
        return None
    k = np.asarray(steps, dtype=np.int64)
    meas = bed.test.column(bed.spec.target)
    truth = np.asarray(bed.test_truth[bed.spec.target], dtype=np.float64)
    if bed.spec.task == "forward":
        y, oracle = meas[k + 1] - meas[k], truth[k + 1] - meas[k]
    else:
        y, oracle = meas[k], truth[k]
    return nrmse(oracle, y)


def variance_scores(mean, var, y) -> dict:
    """{nlpd, coverage_2sigma, z_rms} of targets y under N(mean, var): one variance of a fit
    scored (the beds' per-source and per-variant columns)."""
    return {"nlpd": nlpd(mean, var, y), "coverage_2sigma": coverage(mean, var, y),
            "z_rms": float(np.sqrt(np.mean((y - mean) ** 2 / var)))}


@dataclass
class Scores:
    """``summary``: the JSON-ready scores of a bed; ``predictions``: per kind the test targets,
    predictive means and standard deviations (noise included) on the common windows."""

    summary: dict
    predictions: dict[str, dict[str, np.ndarray]]


def score_bed(bed: Bed, kinds: Sequence[str] = MODEL_KINDS, *, max_points: int = 1000,
              max_iter: int = 200, seed: int = 0, floor: float | None = None,
              progress: Callable[[str], None] | None = None, low_speed: bool = True,
              variance_floor: float | None = VARIANCE_FLOOR_MARGIN, high_speed: bool = True) -> Scores:
    """Fit every kind on ``bed.train`` and score it on the test file as ``dfsb evaluate --json``
    does (``evaluation.one_step_scores``: the same windows for every kind, the reference, NLPD
    and 2-sigma coverage with the noise and the held-out calibration scale c, dfsb.calibration),
    plus z_rms, the same scores with c = 1 (``uncalibrated``: the same fit, so the same means)
    and the predictions for the reliability plot. ``floor``: ``ExactGP.hyperprior_floor`` of the
    physics kinds (None: the default, none). ``low_speed`` False: no ``by_low_speed`` (each
    variant's measurement, about 2 s a kind). ``variance_floor``: the physics kinds are also
    scored with each variance floor the default is not, the same fit calibrated again
    (``DynamicsModel.measure_variance_floor``; ``by_variance_floor``: "off", "on" (that margin),
    "profile" (``gp.profile_scales``, with its joint rise, s_j and seconds), "sandwich" (P plus
    ``gp.sandwich_excess``, with its bandwidth, rank, training ratio and seconds)); None: not.
    ``high_speed``: each variant of the high-speed noise term on top of the default
    (``by_high_speed``: ``calibration.HIGH_SPEED_VARIANTS``, ``DynamicsModel.measure_high_speed``,
    with its wall ``seconds``: one measurement gives every variant).

    A kind whose fit or prediction raises is reported with its ``error`` (one line). Fit time
    ``fit_s`` is wall time on this machine."""
    say = progress or (lambda _msg: None)
    rows: dict[str, dict] = {}
    predictions: dict[str, dict[str, np.ndarray]] = {}
    n, reference, steps = None, None, None
    for kind in kinds:
        t0 = time.perf_counter()
        try:
            model = DynamicsModel.create(
                kind, bed.spec, bed.dt, physics=bed.physics if kind in PHYSICS_KINDS else None,
                periodic=bed.periodic)
            if floor is not None and kind in PHYSICS_KINDS:
                model.gp.hyperprior_floor = floor
            report = model.fit(bed.train, max_points=max_points, max_iter=max_iter, seed=seed)
            fit_s = time.perf_counter() - t0
            with warnings.catch_warnings():   # "worse than the reference": the table says it
                warnings.simplefilter("ignore")
                scores = one_step_scores(model, bed.test)
            w = model.windows([bed.test], max_points=None)
            keep = w.origin[:, 1] >= scoring_first_step(model)
            mean, latent = (a.numpy() for a in model.predict(w.X[keep], floored=True))
            noise = model.gp.noise_var * float(model.gp.y_scale) ** 2
            var, y = latent + noise, w.y[keep]
            std = np.sqrt(var)
            calib = model.calibration
            # c = 1 and each calibration method's scores of the same windows, from the same fit
            # (one_step_scores(calibrated=False) / another method without predicting again)
            raw = {"nlpd": nlpd(mean, var, y), "coverage_2sigma": coverage(mean, var, y)}
            scale_x = {m: calib.with_method(m).scales(latent / noise) for m in cal.METHODS}
            by_method = {m: {"nlpd": nlpd(mean, c * c * var, y),
                             "coverage_2sigma": coverage(mean, c * c * var, y),
                             "z_rms": float(np.sqrt(np.mean(((y - mean) / (c * std)) ** 2))),
                             "c_median": float(np.median(c)), "c_max": float(np.max(c))}
                         for m, c in scale_x.items()}
            # the input-noise term of each source (alone: no low- or high-speed term), measured on the
            # fit's own training windows
            origin = model.windows(bed.train, max_points=max_points).origin
            measured = model.measure_input_noise(origin)
            term = model.input_term(w.X[keep])
            by_input, std_input = {}, {}
            for source, entry in measured.items():
                v_in = (calib.with_low_speed(None).with_high_speed(None).with_input_noise(entry)
                        .variance(latent, noise, term))
                std_input[source] = np.sqrt(v_in)
                by_input[source] = {**variance_scores(mean, v_in, y),
                                    "scale": entry["scale"], "var": entry["var"], "beta": entry["beta"]}
            # the low-speed noise factor of each variant on top of the default, the same fit
            speed = model.window_speeds(w.X[keep])
            by_low, std_low = {}, {}
            for variant, entry in (model.measure_low_speed(origin, calib) if low_speed else {}).items():
                v_ls = calib.with_low_speed(entry).variance(latent, noise, term, speed)
                std_low[variant] = np.sqrt(v_ls)
                by_low[variant] = {**variance_scores(mean, v_ls, y),
                                   **{k: entry[k] for k in ("scale", "a", "s", "norm", "by_fold",
                                                            "by_speed")}}
            v_default = calib.variance(latent, noise, term, speed)   # what one_step_scores scored
            by_high, std_high = {}, {}
            t_hs = time.perf_counter()
            measured_high = model.measure_high_speed(origin, calib) if high_speed else {}
            t_hs = time.perf_counter() - t_hs        # every variant's b from one fit of the designs
            for variant, entry in measured_high.items():
                v_hs = calib.with_high_speed(entry).variance(latent, noise, term, speed)
                std_high[variant] = np.sqrt(v_hs)
                by_high[variant] = {**variance_scores(mean, v_hs, y), "seconds": round(t_hs, 3),
                                    **{k: entry[k] for k in ("form", "b", "r", "unit", "ml", "bound", "rise",
                                                             "n", "train_speed_max", "by_fold",
                                                             "by_speed")}}
            by_floor, std_floor = {}, {}
            if variance_floor is not None and kind in PHYSICS_KINDS:   # the same fit, the floor switched
                # "on": the margin's floor, "off": none, "profile": the profile-likelihood floor
                # (gp.profile_scales, its cost beside the fit's), each the default is not
                switched = [None if calib.variance_floor else variance_floor]
                if (calib.variance_floor or {}).get("margin") != PROFILE:
                    switched.append(PROFILE)
                else:                  # the profile floor by default: off and the margin's
                    switched.append(variance_floor)
                if (calib.variance_floor or {}).get("margin") != SANDWICH:
                    switched.append(SANDWICH)   # gp.sandwich_excess on top of the profile floor
                for margin in switched:
                    other = model.measure_variance_floor(origin, margin)
                    _, v_fl = model.predictive(w.X[keep], calibration=other)
                    name = ((margin if margin in (PROFILE, SANDWICH) else "on") if other.variance_floor
                            else "off")
                    std_floor[name] = np.sqrt(v_fl)
                    record = other.variance_floor or {}
                    by_floor[name] = {**variance_scores(mean, v_fl, y), "scale": other.scale,
                                      "terms": record.get("terms", 0),
                                      **{k: record[k] for k in ("rise", "seconds", "margins", "sandwich")
                                         if k in record}}
        except Exception as exc:  # reported per kind: the table shows what failed and why
            rows[kind] = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0][:300]}
            say(f"{bed.name} {kind}: {rows[kind]['error']}")
            continue
        if n is None:
            n, reference, steps = scores["n"], scores["reference"], w.origin[keep, 1]
        if scores["n"] != n:
            raise AssertionError(f"{bed.name}: {kind} was scored on {scores['n']} windows, not {n}")
        rows[kind] = {"nrmse": scores["nrmse"], "rmse": scores["rmse"], "nlpd": scores["nlpd"],
                      "coverage_2sigma": scores["coverage_2sigma"],
                      "z_rms": float(np.sqrt(np.mean((y - mean) ** 2 / v_default))),
                      "calibration_scale": calib.scale,
                      "calibration_method": calib.method,
                      "input_noise": calib.input_noise["source"] if calib.input_noise else "none",
                      "calibration": calib.to_json(),
                      "uncalibrated": {"nlpd": raw["nlpd"], "coverage_2sigma": raw["coverage_2sigma"],
                                       "z_rms": float(np.sqrt(np.mean(((y - mean) / std) ** 2)))},
                      "low_speed": calib.low_speed["variant"] if calib.low_speed else "none",
                      "by_method": by_method, "by_input": by_input, "by_low_speed": by_low,
                      "by_high_speed": by_high,
                      "high_speed": calib.high_speed["variant"] if calib.high_speed else "none",
                      "by_variance_floor": by_floor,
                      "variance_floor": (calib.variance_floor or {}).get("terms", "off"),
                      "fit_s": round(fit_s, 2), "nll": float(report.nll),
                      "windows": int(model.gp.X.shape[0])}
        if "range_guard" in model.config.extra:    # DynamicsModel.guard_range's decision
            rows[kind]["range_guard"] = model.config.extra["range_guard"]
        rows[kind]["outside_training"] = {**scores["outside_training"],
                                          **by_range(model, w.X[keep], y, mean, v_default)}
        if "prior_mean_choice" in model.config.extra:   # DynamicsModel.choose_prior_mean's
            rows[kind]["prior_mean_choice"] = model.config.extra["prior_mean_choice"]
        rows[kind]["prior_mean"] = model.config.prior_mean
        predictions[kind] = {"y": y, "mean": mean, "std": np.sqrt(v_default),
                             "std_uncalibrated": std, "ratio": latent / noise,
                             **{f"std_{m}": scale_x[m] * std for m in cal.METHODS},
                             **{f"std_input_{k}": v for k, v in std_input.items()},
                             **{f"std_low_{k}": v for k, v in std_low.items()},
                             **{f"std_high_{k}": v for k, v in std_high.items()},
                             **{f"std_floor_{k}": v for k, v in std_floor.items()},
                             "input_term": term, "speed": speed}
        say(f"{bed.name} {kind}: fitted in {fit_s:.1f} s, nRMSE {scores['nrmse']:.3f}")
    if reference is None:
        raise DfsbError(f"{bed.name}: no kind could be fitted ({rows})")
    summary = {"bed": bed.name, "task": bed.spec.task, "target": bed.spec.target,
               "n": int(n), "n_train_files": len(bed.train), "reference": reference,
               "noise_floor": noise_floor(bed, steps), "kinds": rows,
               "goals": goals(rows, reference["nrmse"]), "info": bed.info}
    return Scores(summary, predictions)


def reliability(std: np.ndarray, abs_err: np.ndarray, bins: int = 12) -> dict[str, np.ndarray]:
    """Binned calibration: predicted std in quantile bins against the RMS of the observed error
    there (an honest Gaussian model lies on the line rms = std)."""
    order = np.argsort(std)
    groups = np.array_split(order, min(bins, max(1, len(std))))
    return {"std": np.array([std[g].mean() for g in groups]),
            "rms_error": np.array([np.sqrt(np.mean(abs_err[g] ** 2)) for g in groups]),
            "count": np.array([len(g) for g in groups])}


def goals(rows: dict[str, dict], reference: float) -> dict:
    """Issue 11's goals on a bed: each kind's nRMSE / the reference's (<= 1 wanted), and PI's and
    SP's nRMSE / min(der, np) (<= 0.5 wanted off the training region); None where not scored."""
    score = {k: r["nrmse"] for k, r in rows.items() if "nrmse" in r}
    base = min((score[k] for k in ("der", "np") if k in score), default=None)
    return {"vs_reference": {k: v / reference for k, v in score.items()},
            "physics_vs_nonparametric": {k: (score[k] / base if base and k in score else None)
                                         for k in ("pi", "sp", "pi-der", "sp-der")}}
