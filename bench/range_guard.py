"""The range guard (``DynamicsModel.guard_range``) measured with and without on the same fits
(issue 11 item 6; docs/testbeds.md and docs/decisions.md, "The range guard (session 10, npguard)").

Per bed and kind (der, np; der is measured, not guarded by the library): the ML-II fit as ``examples/testbeds.py`` makes it (default settings,
calibrated), scored on the test file as ``dfsb evaluate`` does (``evaluation.one_step_scores``);
then a copy refitted with its RBF lengthscales bounded at the training range of their inputs
(``guard_range(force=True)``, calibrated again), scored the same way; the guard's record (held-out
RMSE per fold design of the ML-II fit, the capped fit and the conditioning mean) and what it
would choose ("capped": where the designs' geometric mean of held-out RMSE is lower); beside
it, not used by the guard, both fits' held-out RMSE on the posture-region designs of
``bench/recal_posture.py`` ("radial", "sides", "blocks").

    python bench/range_guard.py --out DIR [--seed S] [--quick] [--beds arm3-tau1,...] [--kinds der,np]
    python bench/range_guard.py --out DIR --inregion --seeds 0-2 > inregion.jsonl

Writes DIR/range_guard.jsonl (one line per bed and kind) and prints a markdown table.
"""

from __future__ import annotations

import copy
import json
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recal_distance import bed_parser  # noqa: E402
from recal_inregion import seeds_arg  # noqa: E402
from recal_posture import inregion_fits, posture_designs  # noqa: E402

from dfsb import calibration as cal  # noqa: E402

from dfsb.evaluation import one_step_scores  # noqa: E402
from dfsb.model import DynamicsModel  # noqa: E402
from dfsb.physics import PHYSICS_KINDS  # noqa: E402


def scored(model, test) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = one_step_scores(model, test)
    return {"nrmse": s["nrmse"], "nlpd": s["nlpd"], "coverage": s["coverage_2sigma"],
            "c": s["calibration_scale"], "reference": s["reference"]["nrmse"], "n": s["n"]}


def compare(model, train, tests: dict, *, max_points, max_iter, seed) -> dict:
    """The fitted (ML-II) ``model`` and its range-bounded refit on the same windows of ``train``,
    each scored on every test trajectory of ``tests``; the guard's record; the posture designs."""
    ml = {name: scored(model, traj) for name, traj in tests.items()}
    capped = copy.deepcopy(model)
    w = model.windows(train, max_points=max_points)
    record = capped.guard_range(w.X, w.y, w.origin, force=True, max_iter=max_iter, seed=seed)
    row = {"ml": ml, "record": record}
    if record is None:
        return row
    capped.calibrate(w.origin)
    row["capped_fit"] = {name: scored(capped, traj) for name, traj in tests.items()}
    # not the guard's: the posture-region designs of bench/recal_posture.py, held-out RMSE of both
    span, newest = model._fold_span_columns()
    extra = posture_designs(model.gp.X.numpy(), w.origin, newest, span, None)
    with torch.no_grad():
        row["posture_designs"] = {name: {"ml": cal.held_out_rmse(model.gp, folds),
                                         "capped": cal.held_out_rmse(capped.gp, folds)}
                                  for name, folds in extra.items() if folds}
    return row


def study(bed, kind, *, max_points, max_iter, seed) -> dict:
    t0 = time.perf_counter()
    model = DynamicsModel.create(kind, bed.spec, bed.dt,
                                 physics=bed.physics if kind in PHYSICS_KINDS else None,
                                 periodic=bed.periodic)
    model.fit(bed.train, max_points=max_points, max_iter=max_iter, seed=seed)
    row = compare(model, bed.train, {"test": bed.test}, max_points=max_points, max_iter=max_iter,
                  seed=seed)
    row = {"bed": bed.name, "kind": kind, **{k: v["test"] if k in ("ml", "capped_fit") else v
                                             for k, v in row.items()}}
    row["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"{bed.name} {kind}: {row['seconds']} s", file=sys.stderr, flush=True)
    return row


def inregion(seeds, kinds) -> list[dict]:
    """The study's quick data per seed (as ``bench/recal_inregion.py``): each kind fitted on D_sin,
    ML-II and the range-bounded refit scored on D_sin and D_trw."""
    rows = []
    for seed, kind, data, settings, model in inregion_fits(seeds, kinds):
        row = compare(model, [data["train"]], {n: data[n] for n in ("D_sin", "D_trw")},
                      max_points=settings.max_points, max_iter=settings.max_iter, seed=seed)
        rows.append({"seed": seed, "kind": kind, **row})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def summary(rows: list[dict]) -> str:
    lines = ["| bed | kind | reference | ML-II: nRMSE · cov | capped: nRMSE · cov | held-out RMSE "
             "ML / capped / mean per design | guard picks |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        rec, ml, cp = r["record"], r["ml"], r.get("capped_fit")
        held = "; ".join(f"{d} {v['ml']:.3g} / {v['capped']:.3g} / {v['mean']:.3g}"
                         for d, v in (rec or {}).get("held_out", {}).items())
        lines.append(f"| {r['bed']} | {r['kind']} | {ml['reference']:.3f} | {ml['nrmse']:.3f} · "
                     f"{ml['coverage']:.3f} | "
                     + (f"{cp['nrmse']:.3f} · {cp['coverage']:.3f}" if cp else "") + f" | {held} | "
                     + ("" if rec is None else ("capped" if rec["capped"] else "ML-II")) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = bed_parser(__doc__.splitlines()[0], "der,np")
    ap.add_argument("--inregion", action="store_true",
                    help="the study's quick data (fitted on D_sin, scored on D_sin and D_trw); JSON lines")
    ap.add_argument("--seeds", type=seeds_arg, default=[0], help="with --inregion")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import dfsb.model
    dfsb.model.RANGE_GUARD = False   # the fit is ML-II's; compare() forces the bounded refit beside it
    # measured on every kind asked for, also those the library does not guard (der)
    dfsb.model.RANGE_GUARD_KINDS = tuple({*dfsb.model.RANGE_GUARD_KINDS, *args.kinds.split(",")})
    if args.inregion:
        inregion(args.seeds, args.kinds.split(","))
        return 0
    from dfsb.testbeds import make_bed
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {"max_points": 500, "max_iter": 80} if args.quick else {"max_points": 1000, "max_iter": 200}
    beds = {name: make_bed(name, seed=args.seed, quick=args.quick) for name in args.beds.split(",")}
    rows = [study(bed, kind, seed=args.seed, **settings)
            for bed in beds.values() for kind in args.kinds.split(",")]
    (args.out / "range_guard.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(summary(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
