"""In-region honesty of the held-out calibration (dfsb.calibration): the study's quick data per
seed, every kind fitted on D_sin (training), scored on the D_sin and D_trw test runs as ``dfsb
evaluate --json`` does, with the calibration scale c and with c = 1 (the same fit).

    python bench/recal_inregion.py --seeds 0-2 [--kinds der,np,pi,sp] [--full] > out.jsonl

One JSON line per seed, kind and test set: nrmse, nlpd, coverage_2sigma (the default method),
the same with c = 1 (nlpd_c1, coverage_c1) and with each calibration method (by_method: "scale",
"latent"; the same fit, ``Calibration.with_method``), c, the latent correction and its folds. The study's settings (quick: 800 windows, 80
iterations, M = 10).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import torch

from dfsb import calibration as cal
from dfsb import experiments as ex
from dfsb.evaluation import one_step_scores
from dfsb.plant import standard_datasets


def seeds_arg(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=seeds_arg, default=[0])
    ap.add_argument("--kinds", default="der,np,pi,sp")
    ap.add_argument("--full", action="store_true", help="the full study's data and settings")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    settings = ex.StudySettings.for_mode(quick=not args.full)
    for seed in args.seeds:
        data = standard_datasets(seed, quick=not args.full)
        train = data["train"]
        for kind in args.kinds.split(","):
            model = ex.fit_model(kind, [train], train.dt, settings, seed, lags=10)
            c = model.calibration
            for name in ("D_sin", "D_trw"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    s = one_step_scores(model, data[name])
                    r = one_step_scores(model, data[name], calibrated=False)
                    by_method = {}
                    for m in cal.METHODS:
                        model.config.extra["calibration"] = c.with_method(m).to_json()
                        sm = one_step_scores(model, data[name])
                        by_method[m] = {"nlpd": sm["nlpd"], "coverage_2sigma": sm["coverage_2sigma"]}
                    model.config.extra["calibration"] = c.to_json()
                print(json.dumps({"seed": seed, "kind": kind, "test": name, "nrmse": s["nrmse"],
                                  "nlpd": s["nlpd"], "coverage_2sigma": s["coverage_2sigma"],
                                  "nlpd_c1": r["nlpd"], "coverage_c1": r["coverage_2sigma"],
                                  "by_method": by_method, "method": c.method, "latent": c.latent,
                                  "c": c.scale, "c_raw": c.raw, "folds": c.folds}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
