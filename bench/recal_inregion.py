"""In-region honesty of the held-out calibration (dfsb.calibration): the study's quick data per
seed, every kind fitted on D_sin (training), scored on the D_sin and D_trw test runs as ``dfsb
evaluate --json`` does, with the calibration scale c and with c = 1 (the same fit).

    python bench/recal_inregion.py --seeds 0-2 [--kinds der,np,pi,sp] [--full] > out.jsonl
    python bench/recal_inregion.py --seeds 0-4 --prior-mean reference --kstep > ref.jsonl
    python bench/recal_inregion.py --seeds 0-4 --input-noise off > nigp.jsonl   # session 12's
    python bench/recal_inregion.py --seeds 0-4 > lowspeed.jsonl                 # session 13's
    python bench/recal_inregion.py --seeds 0-4 --kinds pi,sp [--floor 2] > floor.jsonl  # session 14's
    python bench/recal_inregion.py --seeds 0-4 --kinds pi,sp --lean > high.jsonl        # session 17's

One JSON line per seed, kind and test set: nrmse, nlpd, coverage_2sigma (the default method),
the same with c = 1 (nlpd_c1, coverage_c1) and with each calibration method (by_method: "scale",
"latent"; the same fit, ``Calibration.with_method``) and each source of the input-noise term
(by_input: "heldout", "resolution"; the same fit, ``DynamicsModel.measure_input_noise``) and
each variant of the low-speed noise factor on top of the default (by_low_speed; the same fit,
``DynamicsModel.measure_low_speed``) and, for pi and sp, the variance-only floor switched the
other way from the default (by_variance_floor: "on" / "off", and "profile": the
profile-likelihood floor, its NLL rise and seconds; the same fit calibrated again,
``DynamicsModel.measure_variance_floor``), c, the
latent correction and its folds; by_high_speed: each variant of the high-speed noise term on top
of the default (the same fit, ``DynamicsModel.measure_high_speed``); --lean: only that (no
by_input, by_low_speed, by_variance_floor). The study's settings (quick: 800 windows, 80
iterations, M = 10). --prior-mean: every kind's ``dfsb.model.PRIOR_MEAN`` (as ``dfsb fit
--prior-mean``); --kstep: also "kstep_rmse", RMSE^k (k = 1..100) of the mean open-loop rollouts
with alpha from the ARX model, at the study's starts (``experiments.reproduce``'s: spread by
the SP model's history, kept where every kind's history fits). --floor M: every fit with
session 5's one-sided floor on the physics scales (``ExactGP.hyperprior_floor``, as ``dfsb fit
--physics-floor``).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import torch

from dfsb import calibration as cal
from dfsb import experiments as ex
from dfsb.arx import ARXModel
from dfsb.evaluation import one_step_scores
from dfsb.gp import ExactGP
from dfsb.model import VARIANCE_FLOOR_MARGIN
from dfsb.physics import PHYSICS_KINDS
from dfsb.metrics import kstep_rmse
from dfsb.plant import standard_datasets
from dfsb.rollout import default_starts, history_needed, rollout


def seeds_arg(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def study_kstep(model, traj, arx, settings) -> list[float]:
    """RMSE^k, k = 1..horizon, of the mean rollouts (alpha from ``arx``) at the study's starts."""
    longest = max(history_needed(ex.make_model(k, 10, traj.dt), {"alpha": arx}) for k in ("der", "sp"))
    starts = default_starts(traj, ex.make_model("sp", 10, traj.dt), settings.horizon, settings.starts)
    res = rollout(model, traj, settings.horizon, starts=starts[starts >= longest],
                  predictors={"alpha": arx})
    return [float(v) for v in kstep_rmse(res.errors)]


def one_step_scores_with(model, traj, calibration) -> dict:
    """``one_step_scores`` of ``model`` with ``calibration`` in place of its stored one."""
    stored = model.config.extra["calibration"]
    model.config.extra["calibration"] = calibration.to_json()
    try:
        return one_step_scores(model, traj)
    finally:
        model.config.extra["calibration"] = stored


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=[0])
    ap.add_argument("--kinds", default="der,np,pi,sp")
    ap.add_argument("--full", action="store_true", help="the full study's data and settings")
    ap.add_argument("--prior-mean", choices=("constant", "reference", "heldout"), default=None)
    ap.add_argument("--kstep", action="store_true", help="also RMSE^k of the study's rollouts")
    ap.add_argument("--input-noise", default=None, metavar="SOURCE",
                    help="every kind's dfsb.model.INPUT_NOISE (heldout, resolution, additive or "
                         "off; session 12's runs: off, the default then)")
    ap.add_argument("--floor", type=float, default=None, metavar="M",
                    help="ExactGP.hyperprior_floor of every fit (session 5's fit-time floor)")
    ap.add_argument("--lean", action="store_true",
                    help="only the default and by_high_speed (the same fits, less time)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.floor is not None:
        ExactGP.hyperprior_floor = args.floor
    if args.input_noise is not None:
        import dfsb.model
        kinds = args.kinds.split(",")
        dfsb.model.INPUT_NOISE = {} if args.input_noise == "off" else {k: args.input_noise for k in kinds}
    if args.prior_mean is not None:
        import dfsb.model
        from dfsb.physics import MODEL_KINDS
        dfsb.model.PRIOR_MEAN = {k: args.prior_mean for k in MODEL_KINDS}
    settings = ex.StudySettings.for_mode(quick=not args.full)
    for seed in args.seeds:
        data = standard_datasets(seed, quick=not args.full)
        train = data["train"]
        arx = ARXModel.select([train], "alpha", "u", horizon=settings.horizon) if args.kstep else None
        for kind in args.kinds.split(","):
            model = ex.fit_model(kind, [train], train.dt, settings, seed, lags=10)
            c = model.calibration
            origin = model.windows([train], max_points=settings.max_points).origin
            measured = {} if args.lean else model.measure_input_noise(origin)
            low = {} if args.lean else model.measure_low_speed(origin, c)
            high = model.measure_high_speed(origin, c)
            floors = {}     # the same fit, the floor switched: "on"/"off" (the margin's), "profile"
            if kind in PHYSICS_KINDS and not args.lean:
                b = model.measure_variance_floor(origin, None if c.variance_floor else VARIANCE_FLOOR_MARGIN)
                floors["on" if b.variance_floor else "off"] = b
                if (c.variance_floor or {}).get("margin") != "profile":
                    floors["profile"] = model.measure_variance_floor(origin, "profile")
                else:        # the profile floor by default: off (above) and the margin's
                    floors["on"] = model.measure_variance_floor(origin, VARIANCE_FLOOR_MARGIN)
                if (c.variance_floor or {}).get("margin") != "sandwich":   # P + the HAC sandwich
                    floors["sandwich"] = model.measure_variance_floor(origin, "sandwich")
            for name in ("D_sin", "D_trw"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    s = one_step_scores(model, data[name])
                    r = one_step_scores(model, data[name], calibrated=False)
                    by_method = {}
                    for m in cal.METHODS:
                        sm = one_step_scores_with(model, data[name], c.with_method(m))
                        by_method[m] = {"nlpd": sm["nlpd"], "coverage_2sigma": sm["coverage_2sigma"]}
                    by_input = {}
                    for source, entry in measured.items():
                        si = one_step_scores_with(model, data[name],
                                                  c.with_low_speed(None).with_input_noise(entry))
                        by_input[source] = {"nlpd": si["nlpd"], "coverage_2sigma": si["coverage_2sigma"],
                                            "scale": entry["scale"], "var": entry["var"],
                                            "beta": entry["beta"]}
                    by_low = {}
                    for variant, entry in low.items():
                        sl = one_step_scores_with(model, data[name], c.with_low_speed(entry))
                        by_low[variant] = {"nlpd": sl["nlpd"], "coverage_2sigma": sl["coverage_2sigma"],
                                           "scale": entry["scale"], "a": entry["a"], "s": entry["s"],
                                           "norm": entry["norm"]}
                    by_high = {}
                    for variant, entry in high.items():
                        sh = one_step_scores_with(model, data[name], c.with_high_speed(entry))
                        by_high[variant] = {"nlpd": sh["nlpd"], "coverage_2sigma": sh["coverage_2sigma"],
                                            "nrmse": sh["nrmse"], "b": entry["b"], "r": entry["r"],
                                            "ml": entry["ml"], "bound": entry["bound"]}
                    by_floor = {}
                    for key, floored in floors.items():
                        sf = one_step_scores_with(model, data[name], floored)
                        record = floored.variance_floor or {}
                        by_floor[key] = {
                            "nlpd": sf["nlpd"], "coverage_2sigma": sf["coverage_2sigma"],
                            "scale": floored.scale, "terms": record.get("terms", 0),
                            **{k: record[k] for k in ("rise", "seconds", "margins") if k in record}}
                extra = {"kstep_rmse": study_kstep(model, data[name], arx, settings)} if arx else {}
                print(json.dumps({**extra, "prior_mean": model.config.prior_mean, "seed": seed, "kind": kind, "test": name, "nrmse": s["nrmse"],
                                  "nlpd": s["nlpd"], "coverage_2sigma": s["coverage_2sigma"],
                                  "nlpd_c1": r["nlpd"], "coverage_c1": r["coverage_2sigma"],
                                  "by_method": by_method, "by_input": by_input, "by_low_speed": by_low, "by_variance_floor": by_floor,
                                  "by_high_speed": by_high,
                                  "floor": args.floor, "method": c.method, "latent": c.latent,
                                  "c": c.scale, "c_raw": c.raw, "folds": c.folds}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
