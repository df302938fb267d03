"""Where the 2-sigma shortfall is along a test run (issue 11 item 5; docs/testbeds.md, "The
weights' sandwich (session 16, covgap)"): per cell of examples/testbeds.py runs, z = (y - mean)
/ std along the test trajectory, the bulk against the tails.

    python bench/z_along.py --runs DIR... [--cells set:bed,...] [--std std] [--png F]

Per (run, bed, kind): coverage, z rms, the median-based scale median|z| / 0.6745 (1 for N(0, 1);
equal to z rms where the shortfall is the bulk, below it where it is the tails), the share
|z| > 4, the share of the misses (|z| > 2) that lie in stretches of >= 20 consecutive windows, the
latent share of the variance (1 - noise / var, median; at the misses), the autocorrelation of z
at lags 1, 25 and 100 windows, the slow share (the variance of z's 25-window moving average over
z's variance: near 0 for white z, near 1 for a slowly drifting mean error), and the inputs most
often outside the training range (the run's outside_training). ``--std``: the npz key suffix of the
std scored (``std``: the run's default; ``std_floor_sandwich`` etc.). ``--png``: z along the run
and its QQ plot against N(0, 1), pi, one row per cell.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def stretches(miss: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True in ``miss``."""
    edges = np.diff(np.r_[0, miss.astype(int), 0])
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def cell_rows(run: Path, bed: str, std_key: str) -> list[dict]:
    d = np.load(run / f"predictions_{bed}.npz")
    saved = json.loads((run / "testbeds.json").read_text())
    b = next(x for x in saved["beds"] if x["bed"] == bed)
    out = []
    for kind in ("pi", "sp"):
        if f"{kind}__y" not in d:
            continue
        y, m = d[f"{kind}__y"].ravel(), d[f"{kind}__mean"].ravel()
        s, r = d[f"{kind}__{std_key}"].ravel(), d[f"{kind}__ratio"].ravel()
        s_ml = d[f"{kind}__std_floor_off"].ravel() if f"{kind}__std_floor_off" in d else d[f"{kind}__std"].ravel()
        z = (y - m) / s
        a, miss = np.abs(z), np.abs(z) > 2
        runs = stretches(miss)
        latent = 1 - s_ml ** 2 / (1 + r) / s ** 2       # noise = the ML-II variance / (1 + latent / noise)
        by = b["kinds"][kind]["outside_training"]["by"]
        top = sorted(((v, f"{p}.{q[:3]}") for p, dd in by.items() for q, v in dd.items()), reverse=True)[:3]
        zc = z - z.mean()
        acf = [float(np.corrcoef(zc[:-lag], zc[lag:])[0, 1]) for lag in (1, 25, 100)]
        slow = float(np.convolve(zc, np.ones(25) / 25, "valid").var() / zc.var())
        out.append({"cell": f"{run.name} {bed} {kind}", "z": z, "acf": acf, "slow": slow, "coverage": float((a <= 2).mean()),
                    "z_rms": float(np.sqrt((z * z).mean())), "median_scale": float(np.median(a) / 0.6745),
                    "z4": float((a > 4).mean()), "in_stretches": float(runs[runs >= 20].sum() / max(miss.sum(), 1)),
                    "latent": float(np.median(latent)),
                    "latent_at_misses": float(np.median(latent[miss])) if miss.any() else float("nan"),
                    "outside": " ".join(f"{n} {v:.2f}" for v, n in top)})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True)
    ap.add_argument("--cells", default=None, help="run:bed,... (default: every bed of every run)")
    ap.add_argument("--std", default="std")
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args(argv)
    runs = {p.name: p for p in args.runs}
    pairs = ([tuple(c.split(":")) for c in args.cells.split(",")] if args.cells else
             [(n, x["bed"]) for n, p in runs.items()
              for x in json.loads((p / "testbeds.json").read_text())["beds"]])
    rows = [r for n, bed in pairs for r in cell_rows(runs[n], bed, args.std)]
    print("| cell | cov 2σ | z rms | median-based scale | share abs z > 4 | misses in stretches >= 20 "
          "| latent share (median; at misses) | acf of z at 1, 25, 100 windows | slow share "
          "| most outside the training range (share) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['cell']} | {r['coverage']:.3f} | {r['z_rms']:.2f} | {r['median_scale']:.2f} | "
              f"{r['z4']:.3f} | {r['in_stretches']:.2f} | {r['latent']:.2f}; {r['latent_at_misses']:.2f} | "
              f"{' / '.join(f'{a:.2f}' for a in r['acf'])} | {r['slow']:.2f} | {r['outside']} |")
    if args.png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from scipy.stats import norm
        pis = [r for r in rows if r["cell"].endswith(" pi")]
        fig, axs = plt.subplots(len(pis), 2, figsize=(13, 2.2 * len(pis)), squeeze=False,
                                gridspec_kw={"width_ratios": [4, 1]})
        for ax, r in zip(axs, pis):
            z = r["z"]
            w = max(2, min(200, len(z) // 10))
            ax[0].plot(z, ",", alpha=0.5)
            ax[0].plot(np.arange(w // 2, w // 2 + len(z) - w + 1),
                       np.sqrt(np.convolve(z * z, np.ones(w) / w, "valid")), "r", lw=1)
            for lvl in (-2, 2):
                ax[0].axhline(lvl, color="k", lw=0.5)
            ax[0].set_ylim(-8, 8)
            ax[0].set_title(f"{r['cell']}: z along the test run, rolling rms ({w})", fontsize=8)
            q = np.sort(z)
            ax[1].plot(norm.ppf((np.arange(len(q)) + 0.5) / len(q)), q, ".", ms=1)
            ax[1].plot([-4, 4], [-4, 4], "k", lw=0.5)
            ax[1].set_xlim(-4.5, 4.5)
            ax[1].set_ylim(-8, 8)
            ax[1].set_title("QQ against N(0, 1)", fontsize=8)
        plt.tight_layout()
        plt.savefig(args.png, dpi=80)
    return 0


if __name__ == "__main__":
    sys.exit(main())
