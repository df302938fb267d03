"""Fit the full study's SP forward model with its alpha ARX, for the planner benches.

The same steps as ``dfsb reproduce`` (``dfsb.experiments.reproduce``) writes ``models/sp.pt``
with, without the rest of the study: ``standard_datasets(seed)["train"]`` (60 s D_sin),
``ARXModel.select`` for alpha, R and M of f_NP (``select_np``, or the given ``--lags`` /
``--r-kind``: the full study picks M = 14 and a diagonal R at seed 0), ``fit_model("sp")`` at the
full-study settings (2000 training windows = 2000 RBF centres, 200 L-BFGS iterations), the ARX
attached, saved.

    python bench/fit_study_model.py --out out/sp_full_seed0.pt [--seed 0] [--select]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/sp_full_seed0.pt", metavar="PATH")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--select", action="store_true",
                    help="choose R and M by the study's validation (select_np, 12 fits) instead of "
                         "--lags / --r-kind")
    ap.add_argument("--lags", type=int, default=14, help="M of f_NP (the full study's choice at seed 0)")
    ap.add_argument("--r-kind", default="diagonal", help="R of f_NP (the full study's choice at seed 0)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import numpy as np
    import torch

    from dfsb.arx import ARXModel
    from dfsb.experiments import StudySettings, fit_model, select_np
    from dfsb.plant import standard_datasets

    torch.set_num_threads(args.threads)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    settings = StudySettings.for_mode(False)
    t0 = time.perf_counter()
    train = standard_datasets(args.seed, False)["train"]
    arx = ARXModel.select([train], "alpha", "u", horizon=settings.horizon)
    lags, r_kind = args.lags, args.r_kind
    if args.select:
        choice = select_np(train, train.dt, settings, args.seed, quiet=False)
        lags, r_kind = choice["lags"], choice["r_kind"]
    t1 = time.perf_counter()
    model = fit_model("sp", [train], train.dt, settings, args.seed, lags=lags, r_kind=r_kind, quiet=False)
    model.attach_arx(arx)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    t2 = time.perf_counter()
    print(f"{out}: sp, M = {lags}, R {r_kind}, {model.gp.X.shape[0]} training windows, alpha ARX "
          f"na = {arx.na}, nb = {arx.nb}; NLL/n {model.report.nll:.4f}; data + ARX"
          f"{' + selection' if args.select else ''} {t1 - t0:.1f} s, fit {t2 - t1:.1f} s "
          f"(one thread, load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
