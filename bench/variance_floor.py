"""The variance-only floor (``ExactGP.variance_floor``) against today's default and session 5's
fit-time floor (``ExactGP.hyperprior_floor``), issue 11 item 5 (docs/testbeds.md, "A variance-only
floor (session 14, floor)").

    python bench/variance_floor.py emps [--floor 2] [--max-points N] > emps.jsonl
        EMPS sp as the README's command fits it (every window, the sparse engine with 128 inducing
        windows; --max-points N: the exact engine on N windows), scored on DATA_EMPS_PULSES as
        ``dfsb evaluate --json`` does, with the floor off and on from the one fit
        (``DynamicsModel.measure_variance_floor``); --floor M: the fit with the fit-time floor
        (the exact engine only: the sparse engine's bound does not read it).
    python bench/variance_floor.py table --today DIR... --a DIR... [--inregion F --inregion-a F]
        The per-cell table (nRMSE, NLPD . coverage; today / A / B) of examples/testbeds.py runs
        (DIR/testbeds.json, matched by set, bed and kind; B read from today's run's
        by_variance_floor) and the adoption rule's verdict.
    python bench/variance_floor.py profile --today DIR... [--inregion F]
        today / B / P (the profile-likelihood floor, ``gp.profile_scales``) on the same fits
        (by_variance_floor "on" and "profile"), both verdicts, P's cost beside the fit's
        (docs/testbeds.md, "A floor the data bound (session 15, profloor)").
    python bench/variance_floor.py sandwich --today DIR... [--inregion F]
        today (P) / S (P plus the physics weights' HAC sandwich excess, ``gp.sandwich_excess``)
        on the same fits (by_variance_floor "sandwich"), the verdict, S's cost beside the fit's
        (docs/testbeds.md, "The weights' sandwich (session 16, covgap)").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

LOW, HIGH = 0.90, 0.98


def emps(args) -> int:
    from dfsb.evaluation import one_step_scores
    from dfsb.model import VARIANCE_FLOOR_MARGIN, DynamicsModel
    from dfsb.testbeds import make_bed
    bed = make_bed("emps")
    sparse = 0 if args.max_points else 128          # cli.AUTO_INDUCING: the README command
    model = DynamicsModel.create("sp", bed.spec, bed.dt, physics=bed.physics, sparse=sparse)
    if args.floor is not None:
        model.gp.hyperprior_floor = args.floor
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(bed.train, max_points=args.max_points, max_iter=200, seed=0)
    fit_s = time.perf_counter() - t0
    origin = model.windows(bed.train, max_points=args.max_points).origin
    c = model.calibration
    other = model.measure_variance_floor(origin, None if c.variance_floor else VARIANCE_FLOOR_MARGIN)
    candidates = [("default", c), ("on" if other.variance_floor else "off", other)]
    if (c.variance_floor or {}).get("margin") != "profile":     # P: the profile-likelihood floor
        candidates.append(("profile", model.measure_variance_floor(origin, "profile")))
    if (c.variance_floor or {}).get("margin") != "sandwich":    # S: P + the HAC sandwich's excess
        candidates.append(("sandwich", model.measure_variance_floor(origin, "sandwich")))
    out = {"windows": int(model.gp.X.shape[0]), "sparse": sparse, "floor": args.floor,
           "fit_s": round(fit_s, 1), "default_floor": (c.variance_floor or {}).get("terms", "off")}
    for name, calib in candidates:
        stored = model.config.extra["calibration"]
        model.config.extra["calibration"] = calib.to_json()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                s = one_step_scores(model, bed.test)
        finally:
            model.config.extra["calibration"] = stored
        record = calib.variance_floor or {}
        out[name] = {"nrmse": s["nrmse"], "nlpd": s["nlpd"], "coverage_2sigma": s["coverage_2sigma"],
                     "scale": calib.scale, "terms": record.get("terms", "off"),
                     **{k: record[k] for k in ("rise", "seconds", "margins", "sandwich") if k in record}}
    print(json.dumps(out), flush=True)
    return 0


def cells(dirs) -> dict:
    """{(set, bed, kind): {nrmse, nlpd, coverage, B: {nlpd, coverage} | None}} of the pi and sp
    rows of examples/testbeds.py runs; set "quickS" / "fullS" from each run's settings."""
    out = {}
    for d in dirs:
        saved = json.loads((Path(d) / "testbeds.json").read_text())
        meta = saved["meta"]
        name = f"{'quick' if meta['quick'] else 'full'}{meta['seed']}"
        for bed in saved["beds"]:
            for kind, r in bed["kinds"].items():
                if kind not in ("pi", "sp") or "nrmse" not in r:
                    continue
                out[(name, bed["bed"], kind)] = {
                    "nrmse": r["nrmse"], "nlpd": r["nlpd"], "coverage": r["coverage_2sigma"],
                    **switched(r), "fit_s": r.get("fit_s")}
    return out


def switched(r: dict) -> dict:
    """{"B": the margin's floor, "P": the profile floor} of a row's by_variance_floor (None: absent)."""
    out = {}
    for name, key in (("B", "on"), ("P", "profile"), ("S", "sandwich")):
        b = r.get("by_variance_floor", {}).get(key)
        out[name] = None if b is None else {"nlpd": b["nlpd"], "coverage": b["coverage_2sigma"],
                                            "terms": b["terms"], "rise": b.get("rise"),
                                            "seconds": b.get("seconds"), "sandwich": b.get("sandwich")}
    return out


def inside(c: float) -> bool:
    return LOW <= c <= HIGH


def cell_text(nlpd: float, cov: float) -> str:
    return f"{nlpd:.3f} · {cov:.3f}" + ("" if inside(cov) else " ✗")


def verdict(today: dict, cand: dict, name: str) -> dict:
    """The adoption rule's clauses (1)-(3) over the cells both have (docs/testbeds.md)."""
    keys = [k for k in today if k in cand]
    if not keys:        # e.g. runs where the candidate is already the default: nothing to compare
        return {"candidate": name, "cells": 0,
                "note": f"no cell holds both today's and {name}'s scores (is {name} the runs' default?)"}
    before = sum(inside(today[k]["coverage"]) for k in keys)
    after = sum(inside(cand[k]["coverage"]) for k in keys)
    out = [k for k in keys if inside(today[k]["coverage"]) and not inside(cand[k]["coverage"])]
    better = sum(cand[k]["nlpd"] <= today[k]["nlpd"] + 1e-12 for k in keys)
    worst = max((cand[k]["nrmse"] / today[k]["nrmse"], k) for k in keys)
    return {"candidate": name, "cells": len(keys), "in_range": [before, after],
            "pushed_out": [list(k) for k in out], "nlpd_lower_or_equal": better,
            "mean_nlpd": [float(np.mean([today[k]["nlpd"] for k in keys])),
                          float(np.mean([cand[k]["nlpd"] for k in keys]))],
            "worst_nrmse_ratio": [worst[0], list(worst[1])],
            "rule_1": after > before and not out, "rule_2": better > len(keys) / 2,
            "rule_3": worst[0] <= 1.02}


def inregion(path) -> dict:
    """{(seed, kind, test): {today, B}} coverage and NLPD of a bench/recal_inregion.py run."""
    out = {}
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        out[(r["seed"], r["kind"], r["test"])] = {
            "nrmse": r["nrmse"], "nlpd": r["nlpd"], "coverage": r["coverage_2sigma"], **switched(r)}
    return out


def print_cost(name: str, cost: list[tuple[float, float]]) -> None:
    """One JSON line: the range of a candidate's seconds and of the fits', and their ratio."""
    if cost:
        ratio = [a / b for a, b in cost]
        print(json.dumps({name: [min(a for a, _ in cost), max(a for a, _ in cost)],
                          "fit_seconds": [min(b for _, b in cost), max(b for _, b in cost)],
                          "ratio_median": float(np.median(ratio)), "ratio_max": max(ratio)}))


def print_inregion(path, names: tuple[str, ...], today_label: str) -> None:
    """The in-region lines of a bench/recal_inregion.py run (today and each candidate of
    ``names``: "B", "P", "S") and each candidate's verdict."""
    base = inregion(path)
    print("\nin region:")
    print(f"| seed | test | kind | nRMSE | {today_label} | " + " | ".join(names) + " |")
    print("| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in names) + " |")
    for k in sorted(base):
        v = base[k]
        cells_ = [cell_text(v[c]["nlpd"], v[c]["coverage"]) if v[c] else "-" for c in names]
        print(f"| {k[0]} | {k[2]} | {k[1]} | {v['nrmse']:.3f} | {cell_text(v['nlpd'], v['coverage'])} | "
              + " | ".join(cells_) + " |")
    for c in names:
        sub = {k: {"nrmse": v["nrmse"], **v[c]} for k, v in base.items() if v[c]}
        print(json.dumps({"in_region": c, **verdict(base, sub, c)}))


def profile_table(args) -> int:
    """today / B / P on the same fits (by_variance_floor "on" and "profile"), the verdicts, the
    in-region lines and P's cost beside the fit's."""
    today = cells(args.today)
    cand = {c: {k: {"nrmse": v["nrmse"], **v[c]} for k, v in today.items() if v[c] is not None}
            for c in ("B", "P")}
    print("| set | bed | kind | nRMSE | today | B (raised) | P (raised; joint rise, nats) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k in sorted(today, key=lambda k: (k[0].startswith("full"), k[0], k[1], k[2])):
        t, b, p = today[k], cand["B"].get(k), cand["P"].get(k)
        cb = f"{cell_text(b['nlpd'], b['coverage'])} ({b['terms']})" if b else "-"
        cp = (f"{cell_text(p['nlpd'], p['coverage'])} ({p['terms']}; {p['rise']:.2f})"
              if p and p.get("rise") is not None else
              f"{cell_text(p['nlpd'], p['coverage'])} ({p['terms']})" if p else "-")
        print(f"| {k[0]} | {k[1]} | {k[2]} | {t['nrmse']:.3f} | {cell_text(t['nlpd'], t['coverage'])} "
              f"| {cb} | {cp} |")
    print()
    for name in ("B", "P"):
        print(json.dumps(verdict(today, cand[name], name)))
    print_cost("profile_seconds", [(v["P"]["seconds"], v["fit_s"]) for v in today.values()
                                   if v["P"] and v["P"].get("seconds") is not None and v.get("fit_s")])
    if args.inregion:
        print_inregion(args.inregion, ("B", "P"), "today")
    return 0


def sandwich_table(args) -> int:
    """today (the profile floor, the default) / S (``gp.sandwich_excess`` on top) on the same
    fits (by_variance_floor "sandwich"), the verdicts, the in-region lines and S's cost (the
    profile floor's and the sandwich's seconds) beside the fit's."""
    today = cells(args.today)
    cand = {k: {"nrmse": v["nrmse"], **v["S"]} for k, v in today.items() if v["S"] is not None}
    print("| set | bed | kind | nRMSE | today (P) | S (bandwidth; training ratio) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for k in sorted(today, key=lambda k: (k[0].startswith("full"), k[0], k[1], k[2])):
        t, c = today[k], cand.get(k)
        extra = (c or {}).get("sandwich") or {}
        cs = (f"{cell_text(c['nlpd'], c['coverage'])}"
              + (f" ({extra['bandwidth']:.1f}; {extra['ratio']:.2f})" if "bandwidth" in extra else "")
              if c else "-")
        print(f"| {k[0]} | {k[1]} | {k[2]} | {t['nrmse']:.3f} | {cell_text(t['nlpd'], t['coverage'])} | {cs} |")
    print()
    print(json.dumps(verdict(today, cand, "S")))
    rows = [v for v in today.values() if v["S"] and v["S"].get("seconds") is not None and v.get("fit_s")]
    print_cost("S_seconds", [(v["S"]["seconds"] + (v["S"]["sandwich"] or {}).get("seconds", 0.0), v["fit_s"])
                             for v in rows])
    print_cost("sandwich_seconds", [((v["S"]["sandwich"] or {}).get("seconds", 0.0), v["fit_s"]) for v in rows])
    if args.inregion:
        print_inregion(args.inregion, ("S",), "today (P)")
    return 0


def table(args) -> int:
    today = cells(args.today)
    a = cells(args.a) if args.a else {}
    b = {k: {"nrmse": v["nrmse"], **v["B"]} for k, v in today.items() if v["B"] is not None}
    print("| set | bed | kind | nRMSE today / A | today | A | B (pruned scales raised) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    order = sorted(today, key=lambda k: (k[0].startswith("full"), k[0], k[1], k[2]))
    for k in order:
        t = today[k]
        ta = a.get(k)
        na = f" / {ta['nrmse']:.3f}" if ta else ""
        ca = cell_text(ta["nlpd"], ta["coverage"]) if ta else "-"
        cb = f"{cell_text(b[k]['nlpd'], b[k]['coverage'])} ({b[k]['terms']})" if k in b else "-"
        print(f"| {k[0]} | {k[1]} | {k[2]} | {t['nrmse']:.3f}{na} | {cell_text(t['nlpd'], t['coverage'])} "
              f"| {ca} | {cb} |")
    print()
    for name, cand in (("A", a), ("B", b)):
        if cand:
            print(json.dumps(verdict(today, cand, name)))
    for name, path in (("B", args.inregion), ("A", args.inregion_a)):
        if path is None:
            continue
        base = inregion(args.inregion)
        cand = ({k: {"nrmse": v["nrmse"], **v["B"]} for k, v in base.items() if v["B"]} if name == "B"
                else inregion(path))
        print(f"\nin region, {name}:")
        print("| seed | test | kind | nRMSE today / cand | today | cand |")
        print("| --- | --- | --- | --- | --- | --- |")
        for k in sorted(base):
            if k in cand:
                print(f"| {k[0]} | {k[2]} | {k[1]} | {base[k]['nrmse']:.3f} / {cand[k]['nrmse']:.3f} | "
                      f"{cell_text(base[k]['nlpd'], base[k]['coverage'])} | "
                      f"{cell_text(cand[k]['nlpd'], cand[k]['coverage'])} |")
        print(json.dumps({"in_region": name, **verdict(base, cand, name)}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("emps")
    e.add_argument("--floor", type=float, default=None)
    e.add_argument("--max-points", type=int, default=None)
    t = sub.add_parser("table")
    t.add_argument("--today", nargs="+", type=Path, required=True)
    t.add_argument("--a", nargs="*", type=Path, default=[])
    t.add_argument("--inregion", type=Path, default=None)
    t.add_argument("--inregion-a", type=Path, default=None)
    pt = sub.add_parser("profile")
    pt.add_argument("--today", nargs="+", type=Path, required=True)
    pt.add_argument("--inregion", type=Path, default=None)
    st = sub.add_parser("sandwich")
    st.add_argument("--today", nargs="+", type=Path, required=True)
    st.add_argument("--inregion", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    return {"emps": emps, "table": table, "profile": profile_table,
            "sandwich": sandwich_table}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
