"""Noise that rises as a joint stops (dfsb.calibration's low-speed factor): the adoption rule's
tables from the test beds' and the in-region bench's outputs, where the errors lie by speed, and
the reliability plots before / after (docs/testbeds.md, "Noise that rises as a joint stops
(session 13, lowspeed)").

    python examples/testbeds.py [--quick] --seed S --beds arm3-tau1,arm3-tau2,arm3-tau3,furuta-whirl,emps --kinds der,np,pi,sp --out DIR/quickS   # (fullS)
    python bench/recal_inregion.py --seeds 0-4 > DIR/inregion.jsonl
    python bench/low_speed.py DIR [--plots]

Reads DIR/{quick0,quick1,quick2,full0,full1}/testbeds.json (those present), their
predictions_<bed>.npz and DIR/inregion.jsonl. Prints per cell (set, bed, kind) NLPD · 2-sigma
coverage today (the default calibration) and with each variant of the factor (the same fit:
``by_low_speed``), the rule's verdict per variant and kind, the held-out and training windows'
mean z^2 in the slowest speed bins (``by_speed``, the calibration's record) and the test windows'
coverage at |v_j| < 0.05 (arm3: the target's own joint j) and above, before / after. --plots: DIR/reliability_<set>_<bed>.png,
today (solid) against heldout-mean's and heldout-keep's (dashed; sp's default), per kind.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dfsb.calibration import LOW_SPEED_VARIANTS
from dfsb.testbeds import reliability

SETS = ("quick0", "quick1", "quick2", "full0", "full1")
LOW, HIGH = 0.90, 0.98
SLOW = 0.05          # rad/s: the noise-floor study's stiction windows (docs/testbeds.md, "Noise floors")
NLPD_WORST, INREGION_NLPD = 0.10, 0.02


def inside(c) -> bool:
    return LOW <= c <= HIGH


def cells(root: Path) -> list[dict]:
    """One row per (set, bed, kind): today's and every variant's NLPD and coverage."""
    out = []
    for s in SETS:
        f = root / s / "testbeds.json"
        if not f.is_file():
            continue
        for bed in json.loads(f.read_text())["beds"]:
            for kind, row in bed["kinds"].items():
                if "error" in row:
                    continue
                out.append({"set": s, "bed": bed["bed"], "kind": kind, "nrmse": row["nrmse"],
                            "today": (row["nlpd"], row["coverage_2sigma"]),
                            **{v: (e["nlpd"], e["coverage_2sigma"]) for v, e in row["by_low_speed"].items()},
                            "entry": row["by_low_speed"]})
    return out


def inregion(root: Path) -> list[dict]:
    f = root / "inregion.jsonl"
    if not f.is_file():
        return []
    out = []
    for line in f.read_text().splitlines():
        r = json.loads(line)
        out.append({"set": f"seed {r['seed']}", "bed": r["test"], "kind": r["kind"], "nrmse": r["nrmse"],
                    "today": (r["nlpd"], r["coverage_2sigma"]),
                    **{v: (e["nlpd"], e["coverage_2sigma"]) for v, e in r["by_low_speed"].items()}})
    return out


def verdict(off: list[dict], inr: list[dict], variant: str, kind: str) -> dict:
    """The rule (fixed before measuring) for ``variant`` on ``kind``'s cells."""
    o = [c for c in off if c["kind"] == kind]
    i = [c for c in inr if c["kind"] == kind]
    n_today = sum(inside(c["today"][1]) for c in o)
    n_new = sum(inside(c[variant][1]) for c in o)
    d = [c[variant][0] - c["today"][0] for c in o]
    worst = max(range(len(o)), key=lambda j: d[j]) if o else None
    fe = [c for c in o if c["bed"] in ("furuta-whirl", "emps")]
    fe_today, fe_new = sum(inside(c["today"][1]) for c in fe), sum(inside(c[variant][1]) for c in fe)
    pushed = [c for c in i if inside(c["today"][1]) and not inside(c[variant][1])]
    m_today, m_new = (float(np.mean([c[k][0] for c in o])) for k in ("today", variant))
    i_today = float(np.mean([c["today"][0] for c in i])) if i else float("nan")
    i_new = float(np.mean([c[variant][0] for c in i])) if i else float("nan")
    ok = {"1": n_new > n_today, "2": m_new < m_today and (max(d) if d else 0) <= NLPD_WORST,
          "3": (not pushed and i_new - i_today <= INREGION_NLPD) if i else None,
          "4": fe_new >= fe_today}
    return {"kind": kind, "variant": variant, "cells": (n_today, n_new, len(o)), "nlpd": (m_today, m_new),
            "worst": (d[worst], o[worst]) if o else None, "fe": (fe_today, fe_new),
            "pushed": pushed, "inregion_nlpd": (i_today, i_new), "ok": ok,
            "met": all(v is not False for v in ok.values()) and ok["3"] is not None}


def fmt(p) -> str:
    return f"{p[0]:.3f} · {p[1]:.3f}" + ("" if inside(p[1]) else " ✗")


def slow_lines(root: Path) -> list[str]:
    """Mean z^2 in the slowest 5 % (by the training speeds) of the held-out and training
    windows (the calibration's by_speed), and the test windows' 2-sigma coverage at |v_j| < SLOW
    and above, before / after (heldout-mean), for pi and the arm's own joint."""
    lines = ["| set | bed | kind | held-out z^2 slowest 5 % / rest (today -> heldout-mean) | test windows at \\|v_j\\| < 0.05: n, cov today -> heldout-mean -> heldout-keep | rest: cov today -> heldout-mean -> heldout-keep |",
             "| --- | --- | --- | --- | --- | --- |"]
    for s in SETS:
        d = root / s
        if not (d / "testbeds.json").is_file():
            continue
        beds = json.loads((d / "testbeds.json").read_text())["beds"]
        for bed in beds:
            name = bed["bed"]
            if not name.startswith("arm3"):
                continue
            j = int(name[-1]) - 1
            npz = np.load(d / f"predictions_{name}.npz")
            for kind in ("pi", "sp", "der", "np"):
                row = bed["kinds"].get(kind)
                if not row or "by_low_speed" not in row:
                    continue
                bs = row["by_low_speed"]["heldout-mean"]["by_speed"]
                held = []
                for design, per in bs.items():
                    b = per[j]
                    rest_n = sum(r[1] for r in b[1:])
                    rest = sum(r[1] * r[2] for r in b[1:]) / max(rest_n, 1)
                    rest_a = sum(r[1] * r[3] for r in b[1:]) / max(rest_n, 1)
                    held.append(f"{design} {b[0][2]:.2f} / {rest:.2f} -> {b[0][3]:.2f} / {rest_a:.2f}")
                y, m, v = npz[f"{kind}__y"], npz[f"{kind}__mean"], npz[f"{kind}__speed"][:, j]
                slow = v < SLOW

                def cov(key, mask):
                    return float(np.mean(np.abs(y - m)[mask] <= 2 * npz[f"{kind}__{key}"][mask]))

                lines.append(f"| {s} | {name} | {kind} | {'; '.join(held)} | {int(slow.sum())}: "
                             f"{cov('std', slow):.2f} -> {cov('std_low_heldout-mean', slow):.2f} -> "
                             f"{cov('std_low_heldout-keep', slow):.2f} | {cov('std', ~slow):.3f} -> "
                             f"{cov('std_low_heldout-mean', ~slow):.3f} -> {cov('std_low_heldout-keep', ~slow):.3f} |")
    return lines


def plots(root: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for s in SETS:
        d = root / s
        for f in sorted(d.glob("predictions_*.npz")):
            bed = f.stem.split("_", 1)[1]
            if not (bed.startswith("arm3") or bed == "emps"):
                continue
            p = np.load(f)
            kinds = sorted({k.split("__")[0] for k in p.files})
            fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
            for ax, variant in zip(axes, ("heldout-mean", "heldout-keep")):
                lo, hi = np.inf, 0.0
                for kind in kinds:
                    err = np.abs(p[f"{kind}__y"] - p[f"{kind}__mean"])
                    rel = reliability(p[f"{kind}__std"], err)
                    line, = ax.plot(rel["std"], rel["rms_error"], "o-", ms=3, label=kind)
                    new = reliability(p[f"{kind}__std_low_{variant}"], err)
                    ax.plot(new["std"], new["rms_error"], "s--", ms=3, lw=1, color=line.get_color())
                    lo = min(lo, rel["std"].min(), new["std"].min(), rel["rms_error"].min())
                    hi = max(hi, rel["std"].max(), new["std"].max(), rel["rms_error"].max())
                ax.plot([lo * 0.8, hi * 1.25], [lo * 0.8, hi * 1.25], "k:", lw=1)
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.set_title(f"{s} {bed}: today (solid) vs {variant} (dashed)", fontsize=9)
                ax.set_xlabel("predicted std, bin mean")
                ax.set_ylabel("observed RMS error in the bin")
                ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(root / f"reliability_{s}_{bed}.png", dpi=100)
            plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--plots", action="store_true")
    args = ap.parse_args(argv)
    off, inr = cells(args.root), inregion(args.root)
    vs = LOW_SPEED_VARIANTS
    print("| set | bed | kind | nRMSE | today | " + " | ".join(vs) + " |")
    print("| --- " * (5 + len(vs)) + "|")
    for c in off + inr:
        print(f"| {c['set']} | {c['bed']} | {c['kind']} | {c['nrmse']:.3f} | {fmt(c['today'])} | "
              + " | ".join(fmt(c[v]) for v in vs) + " |")
    print("\n| variant | kind | (1) cells in range: today -> with (of n) | (2) mean NLPD; worst cell | "
          "(3) in region: pushed out; mean NLPD | (4) Furuta+EMPS cells | rule |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for v in vs:
        for kind in ("der", "np", "pi", "sp"):
            r = verdict(off, inr, v, kind)
            if not r["worst"]:
                continue
            w, wc = r["worst"]
            pushed = ", ".join(f"{c['set']} {c['bed']} {c['today'][1]:.3f} -> {c[v][1]:.3f}" for c in r["pushed"])
            print(f"| {v} | {kind} | {r['cells'][0]} -> {r['cells'][1]} (of {r['cells'][2]}) | "
                  f"{r['nlpd'][0]:.3f} -> {r['nlpd'][1]:.3f}; {w:+.3f} ({wc['set']} {wc['bed']}) | "
                  f"{len(r['pushed'])}{' (' + pushed + ')' if pushed else ''}; {r['inregion_nlpd'][0]:.3f} -> "
                  f"{r['inregion_nlpd'][1]:.3f} | {r['fe'][0]} -> {r['fe'][1]} | "
                  f"{'met' if r['met'] else 'not met (' + ','.join(k for k, ok in r['ok'].items() if not ok) + ')'} |")
    print()
    print("\n".join(slow_lines(args.root)))
    if args.plots:
        plots(args.root)
    return 0


if __name__ == "__main__":
    sys.exit(main())
