"""The prior mean chosen on held-out data (``DynamicsModel.choose_prior_mean``) measured on the
same fits (issue 11 items 3 and 6; docs/testbeds.md and docs/decisions.md, "The prior mean chosen
on held-out data (session 13, cvchoice)").

Per bed (or study seed) and kind: the model fitted with prior mean "constant" and with
"reference" (``DynamicsModel.fit``, guards and calibration as the library's defaults), each
scored on the test runs as ``dfsb evaluate`` does (``evaluation.one_step_scores``; --kstep also
RMSE^k of the study's rollouts, ``bench/recal_inregion.py``), and the choice's record on the two
fits (``model.prior_mean_record``: held-out RMSE and NLPD of both per fold design), so every rule
on the designs can be scored against the test's verdict without fitting again. The fit seconds of
each and of the record (the choice costs both fits and the record). --warm: the reference fit
starts at the constant fit's hyperparameters (``warm_start``; the second lever, not the library's).

    python bench/prior_mean_choice.py --out DIR [--quick] [--seed S] [--beds furuta-whirl] [--kinds der,np]
    python bench/prior_mean_choice.py --out DIR --inregion --seeds 0-4 --kinds der,np [--kstep]
    python bench/prior_mean_choice.py --out DIR --inregion --seeds 0-4 --kinds np --kstep --warm std
    python bench/prior_mean_choice.py --summary DIR/*.jsonl

Writes DIR/prior_mean_choice.jsonl (one line per set and kind; --inregion: per seed and kind,
both test runs) and prints the summary.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from recal_inregion import seeds_arg, study_kstep  # noqa: E402

import dfsb.model  # noqa: E402
from dfsb.evaluation import one_step_scores  # noqa: E402
from dfsb.model import prior_mean_record  # noqa: E402

PRIOR_MEANS = ("constant", "reference")
# the rules scored against the test's verdict: the library's (RMSE over every design), NLPD over
# every design, each design's RMSE alone
DESIGNS = (*dfsb.model.PRIOR_MEAN_DESIGNS, "speed-gap")   # measured: the library's and one more


def mean_over(record, designs, what="rmse") -> float:
    """mean_d log(RMSE ratio) (what "rmse") or NLPD difference (reference - constant) over the
    `designs` that have folds (nan where none)."""
    held = [record["held_out"][d] for d in designs if d in record["held_out"]]
    if what == "rmse":
        v = [math.log(h["reference"]["rmse"] / h["constant"]["rmse"]) for h in held]
    else:
        v = [h["reference"]["nlpd"] - h["constant"]["nlpd"] for h in held]
    return sum(v) / len(v) if v else math.nan


# the rules scored against the test's verdict: the library's (RMSE over its designs), NLPD over
# them, each design's RMSE alone
RULES = {"rmse": lambda r: mean_over(r, dfsb.model.PRIOR_MEAN_DESIGNS) < 0,
         "nlpd": lambda r: mean_over(r, dfsb.model.PRIOR_MEAN_DESIGNS, "nlpd") < 0,
         **{f"rmse:{d}": (lambda r, d=d: mean_over(r, (d,)) < 0) for d in DESIGNS}}


def scored(model, traj) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = one_step_scores(model, traj)
    return {"nrmse": s["nrmse"], "nlpd": s["nlpd"], "coverage": s["coverage_2sigma"],
            "reference": s["reference"]["nrmse"], "n": s["n"]}


WARM = None   # --warm: "std" / "target"; None: the reference fit starts as the library's


def warm_start(model, start_gp, units: str) -> None:
    """The second lever (measured here, not the library's): ``model``'s next GP fit starts at
    ``start_gp``'s fitted hyperparameters (``ExactGP.fit(init=False)``), as they are ("std":
    standardised units) or with the noise variance kept in target units ("target": log s_n^2 +
    2 log(y_scale_start / y_scale))."""
    state = {k: v.detach().clone() for k, v in start_gp.state_dict().items()
             if k not in ("X", "y", "y_mean", "y_scale")}
    gp, fit = model.gp, model.gp.fit

    def started(X, y, **options):
        gp.set_data(X, y)
        gp.load_state_dict({**gp.state_dict(), **state})
        if units == "target":
            with torch.no_grad():
                gp.log_noise += 2 * math.log(float(start_gp.y_scale) / float(gp.y_scale))
        gp.fit = fit
        return fit(X, y, **{**options, "init": False})
    gp.fit = started


def both(make, train, max_points, fit_options):
    """{prior mean: (fitted model, fit seconds)} of ``make()`` under each prior mean, and the
    choice's record on the two fits with its seconds."""
    fits = {}
    saved = dfsb.model.PRIOR_MEAN
    for pm in PRIOR_MEANS:
        dfsb.model.PRIOR_MEAN = {k: pm for k in ("der", "np", "pi", "sp", "pi-der", "sp-der")}
        try:
            t0 = time.perf_counter()
            model = make()
            if pm == "reference" and WARM:
                warm_start(model, fits["constant"][0].gp, WARM)
            model.fit(train, max_points=max_points, **fit_options)
            fits[pm] = (model, time.perf_counter() - t0)
        finally:
            dfsb.model.PRIOR_MEAN = saved
    t0 = time.perf_counter()
    origin = fits["constant"][0].windows(train, max_points=max_points).origin
    record = (prior_mean_record({pm: m for pm, (m, _) in fits.items()}, origin, DESIGNS)
              if fits["constant"][0].spec.task == "forward" else None)
    return fits, record, time.perf_counter() - t0


def beds(args) -> list[dict]:
    from dfsb.physics import PHYSICS_KINDS
    from dfsb.testbeds import make_bed
    settings = {"max_points": 500, "max_iter": 80} if args.quick else {"max_points": 1000, "max_iter": 200}
    rows = []
    for name in args.beds.split(","):
        bed = make_bed(name, seed=args.seed, quick=args.quick)
        for kind in args.kinds.split(","):
            def make(kind=kind):
                return dfsb.model.DynamicsModel.create(
                    kind, bed.spec, bed.dt, physics=bed.physics if kind in PHYSICS_KINDS else None,
                    periodic=bed.periodic)
            fits, record, record_s = both(make, bed.train, settings["max_points"],
                                          {"max_iter": settings["max_iter"], "seed": args.seed})
            row = {"set": f"{'quick' if args.quick else 'full'} {args.seed}", "bed": name,
                   "kind": kind, "record": record, "record_s": round(record_s, 2),
                   **{pm: {"test": scored(m, bed.test), "fit_s": round(s, 2),
                           "prior_mean": m.config.prior_mean} for pm, (m, s) in fits.items()}}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def inregion(args) -> list[dict]:
    from dfsb import experiments as ex
    from dfsb.arx import ARXModel
    from dfsb.plant import standard_datasets
    settings = ex.StudySettings.for_mode(quick=True)
    rows = []
    for seed in args.seeds:
        data = standard_datasets(seed, quick=True)
        train = data["train"]
        arx = ARXModel.select([train], "alpha", "u", horizon=settings.horizon) if args.kstep else None
        for kind in args.kinds.split(","):
            fits, record, record_s = both(lambda kind=kind: ex.make_model(kind, 10, train.dt), [train],
                                          settings.max_points,
                                          {"max_iter": settings.max_iter, "seed": seed})
            for name in ("D_sin", "D_trw"):
                row = {"set": f"study {seed}", "bed": name, "kind": kind, "record": record,
                       "record_s": round(record_s, 2)}
                for pm, (m, s) in fits.items():
                    row[pm] = {"test": scored(m, data[name]), "fit_s": round(s, 2)}
                    if arx is not None:
                        row[pm]["kstep_rmse"] = study_kstep(m, data[name], arx, settings)
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def chosen(row, rule="rmse") -> str:
    return "reference" if row["record"] and RULES[rule](row["record"]) else "constant"


def summary(rows: list[dict]) -> str:
    """Per row: both fits' test nRMSE (x the reference), the test's verdict, each design's and
    rule's verdict; then per rule and kind: agreement with the test and the chosen fit's change
    against "constant"."""
    lines = ["| set | bed | kind | ref | constant nRMSE (x ref) · cov | reference nRMSE (x ref) · cov "
             "| test says | held-out RMSE change r / c, %: " + " · ".join(DESIGNS)
             + " | log ratio | NLPD diff | rule picks |",
             "| --- " * 10 + "| --- |"]
    for r in rows:
        c, f = r["constant"]["test"], r["reference"]["test"]
        rec = r["record"] or {"held_out": {}}
        held = " · ".join(f"{100 * (v['reference']['rmse'] / v['constant']['rmse'] - 1):+.0f}"
                          if (v := rec["held_out"].get(d)) else "-" for d in DESIGNS)
        test = "reference" if f["nrmse"] < c["nrmse"] else "constant"
        lines.append(f"| {r['set']} | {r['bed']} | {r['kind']} | {c['reference']:.3f} | "
                     f"{c['nrmse']:.4f} ({c['nrmse'] / c['reference']:.2f}) · {c['coverage']:.3f} | "
                     f"{f['nrmse']:.4f} ({f['nrmse'] / f['reference']:.2f}) · {f['coverage']:.3f} | "
                     f"{test} ({100 * (f['nrmse'] / c['nrmse'] - 1):+.1f} %) | {held} | "
                     f"{mean_over(rec, dfsb.model.PRIOR_MEAN_DESIGNS):+.3f} | "
                     f"{mean_over(rec, dfsb.model.PRIOR_MEAN_DESIGNS, 'nlpd'):+.3f} | {chosen(r)} |")
    lines += ["", "| rule | kind | cells | agrees with the test | mean change vs constant | worst "
              "cell | mean RMSE^100 change | cells > 1.0 x ref | cov in [0.90, 0.98] constant -> choice |",
              "| --- " * 9 + "|"]
    for rule in RULES:
        for kind in sorted({r["kind"] for r in rows}):
            sel = [r for r in rows if r["kind"] == kind and r["record"]]
            if not sel:
                continue
            agree = sum((chosen(r, rule) == "reference") == (r["reference"]["test"]["nrmse"] <
                                                              r["constant"]["test"]["nrmse"]) for r in sel)
            ch = [r[chosen(r, rule)] for r in sel]
            rel = [p["test"]["nrmse"] / r["constant"]["test"]["nrmse"] - 1 for p, r in zip(ch, sel)]
            k100 = [p["kstep_rmse"][-1] / r["constant"]["kstep_rmse"][-1] - 1
                    for p, r in zip(ch, sel) if "kstep_rmse" in p]
            over = sum(p["test"]["nrmse"] > p["test"]["reference"] for p in ch)
            inside = lambda p: 0.90 <= p["test"]["coverage"] <= 0.98  # noqa: E731
            lines.append(f"| {rule} | {kind} | {len(sel)} | {agree} | {100 * sum(rel) / len(rel):+.2f} % "
                         f"| {100 * max(rel):+.1f} % | "
                         + (f"{100 * sum(k100) / len(k100):+.1f} %" if k100 else "-")
                         + f" | {over} | {sum(inside(r['constant']) for r in sel)} -> "
                           f"{sum(inside(p) for p in ch)} |")
    lines += ["", "| kind | fits | fit s constant | fit s reference | record s | the choice / constant |",
              "| --- " * 6 + "|"]
    for kind in sorted({r["kind"] for r in rows}):
        fits = {(r["set"], r["kind"]): r for r in rows if r["kind"] == kind}.values()   # one per fit
        tc, tr = (sum(r[pm]["fit_s"] for r in fits) for pm in PRIOR_MEANS)
        rec = sum(r["record_s"] for r in fits)
        lines.append(f"| {kind} | {len(fits)} | {tc:.1f} | {tr:.1f} | {rec:.1f} | {(tc + tr + rec) / tc:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--beds", default="furuta-whirl")
    ap.add_argument("--kinds", default="der,np")
    ap.add_argument("--inregion", action="store_true",
                    help="the study's quick data (fitted on D_sin, scored on D_sin and D_trw)")
    ap.add_argument("--seeds", type=seeds_arg, default=[0], help="with --inregion")
    ap.add_argument("--kstep", action="store_true", help="with --inregion: RMSE^k of the rollouts")
    ap.add_argument("--warm", choices=("std", "target"), default=None,
                    help="the reference fit starts at the constant fit's hyperparameters (std: as "
                         "they are; target: the noise variance in target units; warm_start)")
    ap.add_argument("--summary", nargs="+", type=Path, metavar="JSONL",
                    help="only print the summary of earlier runs' JSON lines")
    args = ap.parse_args(argv)
    if args.summary:
        rows = [json.loads(line) for p in args.summary for line in p.read_text().splitlines() if line]
        print(summary(rows))
        return 0
    torch.set_num_threads(1)
    global WARM
    WARM = args.warm
    rows = inregion(args) if args.inregion else beds(args)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "prior_mean_choice.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(summary(rows), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
