"""The off-training-region test beds (dfsb.testbeds): every model kind on each bed, as a table.

    .venv/bin/python examples/testbeds.py --out DIR [--quick] [--seed 0] [--beds a,b] [--kinds k,l]

Writes DIR/testbeds.json (per bed: n, the reference, per kind nRMSE, RMSE, NLPD, 2-sigma coverage,
fit time, and how far the test run leaves the training region), DIR/testbeds.md (the table) and
DIR/reliability_<bed>.png (per kind: predicted std against the observed error, binned, with the
ideal line; dotted: before the held-out calibration, dashed / dash-dot: the single scale / the
latent correction where not the default) and DIR/predictions_<bed>.npz (per kind the test targets,
means and stds: KIND__y, KIND__mean, KIND__std (calibrated, default method),
KIND__std_uncalibrated, KIND__std_scale, KIND__std_latent, KIND__std_input_heldout,
KIND__std_input_resolution, KIND__std_input_additive (the input-noise term of each source,
dfsb.calibration), KIND__input_term (per window and position |d mean / d x_p|^2),
KIND__std_low_VARIANT (each variant of the low-speed noise factor on top of the default,
calibration.LOW_SPEED_VARIANTS), KIND__std_high_VARIANT (each variant of the high-speed noise term
on top of the default, calibration.HIGH_SPEED_VARIANTS), KIND__speed (per window and position its speed), KIND__ratio:
the GP's latent / noise variance ratio r at each window, so another rule c(r) can be scored offline). The table shows each kind's
calibration scale c and NLPD · coverage with c = 1, the single scale and the latent correction
(dfsb.calibration's methods; the same fit). --quick: shorter arm3/Furuta runs and fewer training windows.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))          # run from a checkout without installing

import numpy as np  # noqa: E402
import torch  # noqa: E402

from dfsb.data import describe_outside  # noqa: E402
from dfsb.physics import MODEL_KINDS  # noqa: E402
from dfsb.model import VARIANCE_FLOOR_MARGIN  # noqa: E402
from dfsb.testbeds import BEDS, goals, make_bed, reliability, score_bed  # noqa: E402

QUICK_BEDS = ("arm3-tau2", "arm3-tau3", "furuta-whirl", "emps")


def table(results: list[dict]) -> str:
    """Markdown: one row per bed and kind; NLPD · coverage with c = 1, the single scale c and
    the latent correction c(x) (the same fit; older JSON without ``by_method``: blank)."""
    lines = ["| bed | n | kind | nRMSE | reference | NLPD | coverage 2σ | z rms | c | "
             "c = 1: NLPD · cov | scale: NLPD · cov | latent: NLPD · cov (c(x) median, max) | "
             "input heldout: NLPD · cov (c_in) | input resolution: NLPD · cov (c_in) | "
             "input additive: NLPD · cov (c_in) | fit s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        ref = f"{r['reference']['nrmse']:.3f} ({r['reference']['kind'].replace('_', ' ')})"
        for kind, row in r["kinds"].items():
            if "error" in row:
                lines.append(f"| {r['bed']} | {r['n']} | {kind} | failed: {row['error'][:80]} | {ref} | | | | | | | | | | | |")
                continue
            bm = row.get("by_method", {})
            cell = {m: (f"{bm[m]['nlpd']:.3f} · {bm[m]['coverage_2sigma']:.3f}" if m in bm else "")
                    for m in ("scale", "latent")}
            if "latent" in bm:
                cell["latent"] += f" ({bm['latent']['c_median']:.2f}, {bm['latent']['c_max']:.2f})"
            bi = row.get("by_input", {})
            inp = {s: (f"{bi[s]['nlpd']:.3f} · {bi[s]['coverage_2sigma']:.3f} ({bi[s]['scale']:.2f})"
                       if s in bi else "") for s in ("heldout", "resolution", "additive")}
            unc = row.get("uncalibrated", row)
            lines.append(f"| {r['bed']} | {r['n']} | {kind} | {row['nrmse']:.3f} | {ref} | "
                         f"{row['nlpd']:.3f} | {row['coverage_2sigma']:.3f} | "
                         f"{row.get('z_rms', float('nan')):.2f} | "
                         f"{row.get('calibration_scale', 1.0):.2f} | "
                         f"{unc['nlpd']:.3f} · {unc['coverage_2sigma']:.3f} | {cell['scale']} | "
                         f"{cell['latent']} | {inp['heldout']} | {inp['resolution']} | {inp['additive']} | "
                         f"{row['fit_s']:.0f} |")
    return "\n".join(lines)


def goal_lines(results: list[dict]) -> str:
    """Issue 11's goals per bed: kinds worse than the reference; PI/SP against 0.5 min(der, np)."""
    out = []
    for r in results:
        g = r["goals"]
        worse = [k for k, v in g["vs_reference"].items() if v > 1.0]
        ratios = ", ".join(f"{k} {v:.2f}" for k, v in g["physics_vs_nonparametric"].items()
                           if v is not None)
        floor = r.get("noise_floor")
        floor = "" if floor is None else f"; noise floor {floor:.4f} (reference {r['reference']['nrmse']:.4f})"
        out.append(f"- {r['bed']}: worse than the reference: {', '.join(worse) or 'none'}; "
                   f"nRMSE / min(der, np): {ratios or 'n/a'} (goal <= 0.5 for pi, sp){floor}")
    return "\n".join(out)


def outside_lines(results: list[dict]) -> str:
    out = []
    for r in results:
        info = r["info"]
        parts = [f"{c}: {v:.0%}" for c, v in info.get("outside", {}).items()]
        extra = ""
        if "above_horizontal" in info:
            a, p = info["above_horizontal"], info["passes_over_top"]
            extra = (f"; time above horizontal train {a['train']:.0%}, test {a['test']:.0%}; "
                     f"passes over the top train {p['train']}, test {p['test']}")
        out.append(f"- {r['bed']}: test samples outside the training range: {', '.join(parts)}{extra}")
        for kind, row in r["kinds"].items():
            o = row.get("outside_training")
            if not o:
                continue
            part = " / ".join(f"{p} {o[p]['n']}: " + (f"{o[p]['nrmse']:.3f} · {o[p]['coverage_2sigma']:.3f}"
                                                    if o[p]["n"] else "-") for p in ("inside", "outside"))
            out.append(f"  - {kind}: {o['share']:.0%} of the scored windows leave its training windows' "
                       f"range ({describe_outside(o) or 'none'}); nRMSE · coverage {part}")
    return "\n".join(out)


def plot_reliability(bed: str, predictions: dict, path: Path) -> None:
    """Per kind: binned predicted std against the RMS of the observed error, log-log."""
    import matplotlib

    matplotlib.use("Agg", force=False)   # files only (no environment change: tests run notebooks)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    lo, hi = np.inf, 0.0
    for kind, p in predictions.items():
        rel = reliability(p["std"], np.abs(p["y"] - p["mean"]))
        line, = ax.plot(rel["std"], rel["rms_error"], "o-", ms=3, label=kind)
        lo = min(lo, rel["std"].min(), rel["rms_error"].min())
        hi = max(hi, rel["std"].max(), rel["rms_error"].max())
        for key, style in (("std_uncalibrated", ":"), ("std_scale", "--"), ("std_latent", "-."),
                           ("std_input_heldout", (0, (1, 3, 5, 3))),
                           ("std_input_resolution", (0, (6, 2)))):
            if key in p and not np.allclose(p[key], p["std"]):
                raw = reliability(p[key], np.abs(p["y"] - p["mean"]))
                ax.plot(raw["std"], raw["rms_error"], ls=style, lw=1, color=line.get_color(), alpha=0.7)
                lo = min(lo, raw["std"].min())
                hi = max(hi, raw["std"].max())
    lo, hi = max(lo, hi * 1e-6) * 0.8, hi * 1.25
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="ideal (rms error = std)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("predicted std (noise incl.), bin mean; solid: default calibration,\n"
                  "dotted: c = 1, dashed: single scale, dash-dot: latent c(x),\n"
                  "input noise: long dash-dot held-out Sigma_x, long dash resolution", fontsize=8)
    ax.set_ylabel("observed RMS error in the bin")
    ax.set_title(f"reliability: {bed}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, metavar="DIR")
    ap.add_argument("--quick", action="store_true", help="shorter runs, 500 training windows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--beds", default=None, help=f"comma-separated, of {', '.join(BEDS)}")
    ap.add_argument("--kinds", default=",".join(MODEL_KINDS))
    ap.add_argument("--max-points", type=int, default=None, help="training windows (default 1000; quick 500)")
    ap.add_argument("--max-iter", type=int, default=None, help="L-BFGS iterations (default 200; quick 80)")
    ap.add_argument("--floor", type=float, default=None, metavar="M",
                    help="ExactGP.hyperprior_floor of the physics kinds (as dfsb fit --physics-floor)")
    ap.add_argument("--range-guard", action=argparse.BooleanOptionalAction, default=None,
                    help="dfsb.model.RANGE_GUARD (default on): np keeps the range-bounded refit where "
                         "it predicts held-out training windows better (DynamicsModel.guard_range)")
    ap.add_argument("--prior-mean", choices=("constant", "reference", "heldout"), default=None,
                    help="every kind's prior mean of a forward model (dfsb.model.PRIOR_MEAN, as "
                         "dfsb fit --prior-mean; default: the library's per kind)")
    ap.add_argument("--input-noise", default=None, metavar="SOURCE",
                    help="every kind's input-noise term (dfsb.model.INPUT_NOISE, as dfsb fit "
                         "--input-noise): heldout, resolution, additive or off; default: the "
                         "library's per kind")
    ap.add_argument("--lean", action="store_true",
                    help="score only the default and the high-speed noise variants (no low-speed "
                         "variants, no switched variance floors: the same fit, less time)")
    ap.add_argument("--high-speed-noise", default=None, metavar="VARIANT",
                    help="every kind's high-speed noise term (dfsb.model.HIGH_SPEED, as dfsb fit "
                         "--high-speed-noise): bound, ml, beyond-bound, beyond-ml, typical-ml or off; default: the "
                         "library's per kind")
    ap.add_argument("--render", action="store_true",
                    help="only rewrite DIR/testbeds.md from DIR/testbeds.json (no fitting)")
    args = ap.parse_args(argv)
    if args.render:
        saved = json.loads((args.out / "testbeds.json").read_text())
        for r in saved["beds"]:
            r["goals"] = goals(r["kinds"], r["reference"]["nrmse"])
        return write(args.out, saved["beds"], saved["meta"])
    torch.set_num_threads(1)
    import dfsb.model
    if args.range_guard is not None:
        dfsb.model.RANGE_GUARD = args.range_guard
    if args.prior_mean is not None:
        dfsb.model.PRIOR_MEAN = {k: args.prior_mean for k in MODEL_KINDS}
    beds = args.beds.split(",") if args.beds else list(QUICK_BEDS if args.quick else BEDS)
    kinds = args.kinds.split(",")
    if args.input_noise is not None:
        dfsb.model.INPUT_NOISE = {} if args.input_noise == "off" else {k: args.input_noise for k in kinds}
    if args.high_speed_noise is not None:
        dfsb.model.HIGH_SPEED = ({} if args.high_speed_noise == "off"
                                 else {k: args.high_speed_noise for k in kinds})
    max_points = args.max_points or (500 if args.quick else 1000)
    max_iter = args.max_iter or (80 if args.quick else 200)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.perf_counter()
    for name in beds:
        bed = make_bed(name, seed=args.seed, quick=args.quick)
        scores = score_bed(bed, kinds, max_points=max_points, max_iter=max_iter, seed=args.seed,
                           floor=args.floor, low_speed=not args.lean,
                           variance_floor=None if args.lean else VARIANCE_FLOOR_MARGIN, progress=lambda m: print(f"[testbeds] {m}", file=sys.stderr, flush=True))
        results.append(scores.summary)
        if scores.predictions:
            plot_reliability(name, scores.predictions, args.out / f"reliability_{name}.png")
            np.savez_compressed(args.out / f"predictions_{name}.npz",
                                **{f"{k}__{a}": v for k, p in scores.predictions.items()
                                   for a, v in p.items()})
    import dfsb
    meta = {"seed": args.seed, "quick": args.quick, "max_points": max_points,
            "max_iter": max_iter, "floor": args.floor, "range_guard": dfsb.model.RANGE_GUARD,
            "prior_mean": {k: dfsb.model.PRIOR_MEAN.get(k, "constant") for k in kinds},
            "input_noise": {k: dfsb.model.INPUT_NOISE.get(k, "off") for k in kinds},
            "high_speed": {k: dfsb.model.HIGH_SPEED.get(k, "off") for k in kinds}, "lean": args.lean,
            "dfsb_version": dfsb.__version__,
            "seconds": round(time.perf_counter() - t0, 1), "load": os.getloadavg()}
    return write(args.out, results, meta)


def write(out: Path, results: list[dict], meta: dict) -> int:
    (out / "testbeds.json").write_text(json.dumps({"meta": meta, "beds": results}, indent=1))
    md = (f"# Test beds off the training region\n\n{table(results)}\n\n"
          f"Goals (issue 11):\n\n{goal_lines(results)}\n\n"
          f"How far each test run leaves the training region:\n\n{outside_lines(results)}\n\n"
          f"Settings: {json.dumps(meta)}\n")
    (out / "testbeds.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
