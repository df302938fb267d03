"""Noise that rises with speed (dfsb.calibration's high-speed term): the diagnosis, every cell,
the adoption rule's verdict and the reliability plots (docs/testbeds.md, "Noise that rises with
speed (session 17, speednoise)").

    python examples/testbeds.py [--quick] --seed S --beds arm3-tau1,arm3-tau2,arm3-tau3,furuta-whirl,emps \
        --kinds pi,sp --lean --out DIR/quickS            # (full: without --quick) today + each variant
    python bench/recal_inregion.py --seeds 0-4 --kinds pi,sp --lean > DIR/inregion.jsonl
    python bench/high_speed.py diag DIR/quick0 ...       # z^2 by speed, test and held-out
    python bench/high_speed.py verdict DIR/quick0 ... --inregion DIR/inregion.jsonl
    python bench/high_speed.py plots DIR/quick0 ... --out PLOTDIR   # reliability, with and without
    python bench/high_speed.py pooled --battery A=DIR/quick14,...:DIR/inregion.jsonl --battery B=...
                                                         # every battery pooled, a bootstrap interval

The rule (fixed before the battery; per kind pi, sp): (1) more cells in [0.90, 0.98] than
today's, none of today's pushed out; (2) mean NLPD lower, no cell worse by more than 0.10 nats;
(3) in region none pushed out, mean NLPD not worse by more than 0.02; (4) nRMSE unchanged.
Variants: bound, ml (phi = (v / r)^2) and beyond-bound, beyond-ml (phi = (max(0, v - m) / r)^2,
added after the first battery) and typical-ml (phi = (max(0, v - s) / r)^2, s the RMS speed,
added after the third); the verdict scores each that every run has. Met by pi beyond-ml
only, and again on fresh quick seeds 3-5, but not on fresh full 2 and quick 6-9; sp typical-ml met
it on quick 10-13 + full 3 and on quick 6-9 + full 2 but missed clause 1 alone on fresh quick 14-17
+ full 4, and a pooled rule in region on fresh quick 18-21 + full 5 (session 18); then a pooled
rule fixed before fresh quick 22-29 + full 6-7 (``pooled``: NLPD interval below 0, the range
counted once) held, so sp's default is typical-ml, and the same rule for pi on fresh quick
30-37 + full 8-9 held too (session 19: model.HIGH_SPEED = {"pi": "typical-ml", "sp":
"typical-ml"}). The runs above score every variant on top of the default with the library's
HIGH_SPEED as it was then ({}): pass --high-speed-noise off to examples/testbeds.py to score them
on the same default again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

LO, HI = 0.90, 0.98
VARIANTS = ("bound", "ml", "beyond-bound", "beyond-ml", "typical-ml")


def cells(dirs):
    """[(set, bed, kind, row)] of each run directory's testbeds.json (set: the directory's name)."""
    out = []
    for d in dirs:
        d = Path(d)
        for r in json.loads((d / "testbeds.json").read_text())["beds"]:
            for kind, row in r["kinds"].items():
                if "error" not in row:
                    out.append((d.name, r["bed"], kind, row))
    return out


def inside(c):
    return LO <= c <= HI


def verdict_kind(rows, inregion, kind, variant):
    """The rule's four clauses for ``kind`` and ``variant`` over off-region ``rows`` and the
    in-region lines."""
    rs = [r for r in rows if r[2] == kind]
    t_in = sum(inside(r[3]["coverage_2sigma"]) for r in rs)
    v_in = sum(inside(r[3]["by_high_speed"][variant]["coverage_2sigma"]) for r in rs)
    pushed = [f"{s} {b}" for s, b, _, r in rs if inside(r["coverage_2sigma"])
              and not inside(r["by_high_speed"][variant]["coverage_2sigma"])]
    d = [r[3]["by_high_speed"][variant]["nlpd"] - r[3]["nlpd"] for r in rs]
    worst = max(d)
    t_nlpd = float(np.mean([r[3]["nlpd"] for r in rs]))
    v_nlpd = float(np.mean([r[3]["by_high_speed"][variant]["nlpd"] for r in rs]))
    out = {"kind": kind, "variant": variant, "cells": len(rs), "in_range": [t_in, v_in],
           "pushed_out": pushed, "mean_nlpd": [t_nlpd, v_nlpd], "worst_nlpd_rise": worst,
           "rule_1": v_in > t_in and not pushed, "rule_2": v_nlpd < t_nlpd and worst <= 0.10,
           "rule_4": True}
    if inregion is not None:
        li = [x for x in inregion if x["kind"] == kind]
        ip = [f"{x['seed']} {x['test']}" for x in li if inside(x["coverage_2sigma"])
              and not inside(x["by_high_speed"][variant]["coverage_2sigma"])]
        a = float(np.mean([x["nlpd"] for x in li]))
        b = float(np.mean([x["by_high_speed"][variant]["nlpd"] for x in li]))
        nr = max(abs(x["by_high_speed"][variant]["nrmse"] / x["nrmse"] - 1) for x in li)
        out.update(inregion_cells=len(li),
                   inregion_in_range=[sum(inside(x["coverage_2sigma"]) for x in li),
                                      sum(inside(x["by_high_speed"][variant]["coverage_2sigma"]) for x in li)],
                   inregion_pushed_out=ip, inregion_mean_nlpd=[a, b], inregion_nrmse_change=nr,
                   rule_3=not ip and b - a <= 0.02, rule_4=nr == 0.0)
    out["met"] = all(out.get(f"rule_{i}", False) for i in (1, 2, 3, 4))
    return out


def verdict(args):
    rows = cells(args.dirs)
    inregion = None
    if args.inregion:
        inregion = [json.loads(line) for line in Path(args.inregion).read_text().splitlines() if line.strip()]
    mark = lambda c: "" if inside(c) else " ✗"
    vs = [v for v in VARIANTS if all(v in r[3]["by_high_speed"] for r in rows)
          and (inregion is None or all(v in x["by_high_speed"] for x in inregion))]
    cell = lambda e: f"{e['nlpd']:.3f} · {e['coverage_2sigma']:.3f}{mark(e['coverage_2sigma'])}"
    print("| set | bed | kind | nRMSE | today | " + " | ".join(vs) + " | b (bound; beyond-bound) |")
    print("| --- " * (6 + len(vs)) + "|")
    for s, bed, kind, r in rows:
        hs = r["by_high_speed"]
        bb = "; ".join(", ".join(f"{x:.3g}" for x in hs[v]["b"]) for v in ("bound", "beyond-bound") if v in vs)
        print(f"| {s} | {bed} | {kind} | {r['nrmse']:.3f} | {cell(r)} | "
              + " | ".join(cell(hs[v]) for v in vs) + f" | {bb} |")
    if inregion:
        print("\n| seed | test | kind | nRMSE | today | " + " | ".join(vs) + " |")
        print("| --- " * (5 + len(vs)) + "|")
        for x in inregion:
            hs = x["by_high_speed"]
            print(f"| {x['seed']} | {x['test']} | {x['kind']} | {x['nrmse']:.3f} | {cell(x)} | "
                  + " | ".join(cell(hs[v]) for v in vs) + " |")
    print()
    for kind in ("pi", "sp"):
        for variant in vs:
            print(json.dumps(verdict_kind(rows, inregion, kind, variant)))
    share = [r["by_high_speed"]["bound"]["seconds"] / r["fit_s"] for _, _, _, r in rows
             if "seconds" in r["by_high_speed"].get("bound", {})]
    if share:   # what switching it on adds to a fit (one measurement gives every variant)
        print(json.dumps({"cost_share_of_fit": {"cells": len(share), "median": float(np.median(share)),
                                                 "max": float(np.max(share))},
                          "seconds": {"median": float(np.median([r["by_high_speed"]["bound"]["seconds"]
                                                                 for *_, r in rows])),
                                      "max": float(np.max([r["by_high_speed"]["bound"]["seconds"]
                                                           for *_, r in rows]))}}))
    return 0


def pooled(args):
    """Every battery pooled (``--battery NAME=DIR,DIR,...[:INREGION]``): per kind and variant the
    off-region cells in range today -> variant and those pushed out, the in-region ones likewise,
    and the mean NLPD change (variant - today) over every off-region cell with a 95 % cluster
    bootstrap interval (the run directories, one seed's fits each, resampled with replacement;
    2000 draws, seed 0). An instrument for a rule fixed beforehand, not a verdict."""
    batteries = []
    for spec in args.battery:
        name, _, rest = spec.partition("=")
        dirs, _, inr = rest.partition(":")
        rows = cells(dirs.split(","))
        lines = ([json.loads(x) for x in Path(inr).read_text().splitlines() if x.strip()]
                 if inr else [])
        batteries.append((name, rows, lines))
    rng = np.random.default_rng(0)
    rows = [r for _, rs, _ in batteries for r in rs]
    lines = [x for _, _, li in batteries for x in li] or None
    of = {r[0]: b for b, rs, _ in batteries for r in rs}       # run directory -> its battery
    for kind in ("pi", "sp"):
        rs = [r for r in rows if r[2] == kind]
        for variant in VARIANTS:
            if not rs or not all(variant in r[3]["by_high_speed"] for r in rs) \
                    or not all(variant in x["by_high_speed"] for x in lines or ()):
                continue
            v = verdict_kind(rows, lines, kind, variant)    # the counts, over every battery at once
            d = {}                      # (battery, run directory) -> its cells' NLPD change
            for r in rs:
                d.setdefault((of[r[0]], r[0]), []).append(r[3]["by_high_speed"][variant]["nlpd"]
                                                          - r[3]["nlpd"])
            clusters = sorted(d)
            draws = [float(np.mean(np.concatenate([d[clusters[i]] for i in
                                                   rng.integers(0, len(clusters), len(clusters))])))
                     for _ in range(2000)]
            by_battery = {}             # battery -> its cells' changes, in the rows' order
            for (b, _), changes in d.items():
                by_battery.setdefault(b, []).extend(changes)
            print(json.dumps({
                "kind": kind, "variant": variant, "batteries": [b for b, _, _ in batteries],
                "cells": v["cells"], "in_range": v["in_range"], "pushed_out": v["pushed_out"],
                "mean_nlpd_change": v["mean_nlpd"][1] - v["mean_nlpd"][0],
                "mean_nlpd_change_95": [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))],
                "per_battery_nlpd_change": {b: float(np.mean(by_battery[b])) for b, _, _ in batteries},
                "worst_cell_rise": v["worst_nlpd_rise"],
                "inregion_cells": v.get("inregion_cells", 0),
                "inregion_in_range": v.get("inregion_in_range", [0, 0]),
                "inregion_pushed_out": v.get("inregion_pushed_out", [])}))
    return 0


def diag(args):
    """Per cell and position: test z^2 (today's std) by the test speed over the training
    windows' largest, and the held-out designs' mean z^2 in the training speeds' top bins."""
    print("| set | bed | kind | position | test speed / training max: q50, q90, max | share > 1 | "
          "test z² by speed / training max: <0.5, 0.5-1, 1-1.5, >1.5 (windows) | "
          "held-out 'fast' z² by training-speed quantile: <q50, q50-75, q75-90, q90-99, >q99 | b ml, bound |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for d in args.dirs:
        d = Path(d)
        for r in json.loads((d / "testbeds.json").read_text())["beds"]:
            p = np.load(d / f"predictions_{r['bed']}.npz")
            for kind, row in r["kinds"].items():
                hs = row["by_high_speed"]["bound"]
                y, m, s, sp = (p[f"{kind}__{a}"] for a in ("y", "mean", "std", "speed"))
                z2 = ((y - m) / s) ** 2
                for j, pos in enumerate(row["calibration"].get("input_noise", {}).get("positions")
                                        or [f"p{j}" for j in range(sp.shape[1])]):
                    rel = sp[:, j] / hs["train_speed_max"][j]
                    q = np.quantile(rel, [0.5, 0.9, 1.0])
                    parts = []
                    for lo, hi in ((0, 0.5), (0.5, 1), (1, 1.5), (1.5, np.inf)):
                        k = (rel >= lo) & (rel < hi)
                        parts.append(f"{z2[k].mean():.2f} ({k.sum()})" if k.any() else "-")
                    fast = hs["by_speed"].get("fast")
                    held = ", ".join(f"{b[2]:.2f}" if b[2] is not None else "-" for b in fast[j]) if fast else "-"
                    print(f"| {d.name} | {r['bed']} | {kind} | {pos} | {q[0]:.2f}, {q[1]:.2f}, {q[2]:.2f} | "
                          f"{np.mean(rel > 1):.2f} | {' / '.join(parts)} | {held} | "
                          f"{hs['ml'][j]:.3g}, {hs['bound'][j]:.3g} |")
    return 0


def plots(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from dfsb.testbeds import reliability

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for d in args.dirs:
        d = Path(d)
        for f in sorted(d.glob("predictions_*.npz")):
            bed = f.stem.split("_", 1)[1]
            if args.beds and bed not in args.beds.split(","):
                continue
            p = np.load(f)
            fig, ax = plt.subplots(figsize=(5.5, 4.5))
            lo, hi = np.inf, 0.0
            keys = ("std", *(f"std_high_{v}" for v in VARIANTS))
            for kind, ls in (("pi", "-"), ("sp", "--")):      # a colour per variant, a line per kind
                if f"{kind}__y" not in p:
                    continue
                err = np.abs(p[f"{kind}__y"] - p[f"{kind}__mean"])
                for i, key in enumerate(keys):
                    if f"{kind}__{key}" not in p:
                        continue
                    rel = reliability(p[f"{kind}__{key}"], err)
                    ax.plot(rel["std"], rel["rms_error"], ls=ls, color=f"C{i}", marker="o", ms=3,
                            label=f"{kind} {key.replace('std_high_', '') if key != 'std' else 'today'}")
                    lo, hi = min(lo, rel["std"].min(), rel["rms_error"].min()), max(hi, rel["std"].max(), rel["rms_error"].max())
            ax.plot([lo * 0.8, hi * 1.25], [lo * 0.8, hi * 1.25], "k--", lw=1, label="ideal")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("predicted std (bin mean)")
            ax.set_ylabel("observed RMS error in the bin")
            ax.set_title(f"{d.name} {bed}: today / + high-speed noise")
            ax.legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(out / f"reliability_{d.name}_{bed}.png", dpi=100)
            plt.close(fig)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("diag", "verdict", "plots", "pooled"))
    ap.add_argument("dirs", nargs="*")
    ap.add_argument("--battery", action="append", default=[],
                    help="pooled: NAME=DIR,DIR,...[:INREGION.jsonl] (repeat per battery)")
    ap.add_argument("--inregion", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--beds", default=None)
    args = ap.parse_args(argv)
    return {"diag": diag, "verdict": verdict, "plots": plots, "pooled": pooled}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())
