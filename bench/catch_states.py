"""The plant's state at each LQR catch of `dfsb learn` runs, from the simulator's true state that
episodes.npz stores (``ep{i}_truth``: alpha, beta, theta and their rates; diagnosis only, the loop
never reads it), held catches against those that fell (docs/learn.md, "A catch that starts in
the set-point's rate limit (session 10, slowcatch)"):

- the pendulum's energy in units of the upright rest value, E = (1 - cos theta) / 2 +
  (theta_dot / w0)^2 / 4 (`dfsb.tasks.furuta.pendulum_energy`, w0 = sqrt(m2 g l2 / J2_hat) of
  the plant's parameters, the arm held), and E with theta_dot replaced by the pendulum's
  generalised momentum over J2_hat, theta_dot + (m2 L1 l2 / J2_hat) cos(theta) beta_dot (the
  moving arm's share; Cazzolato & Prime's M12 / M22);
- where a fall goes: over the top to the other side, or back to the side it came from;
- the share of the catch's first 30 LQR steps whose set-point moved by the full rate step;
- the jump at the switch, |u_LQR - u_prev| / rate step: the LQR's first (unclamped) set-point
  -K (s - s*) against the last one sent (learn.json's ``switches[i]["jump"]``, runs from session
  11 on; older runs: the first LQR step's |du| / rate step, exact where it is under 1).

    PYTHONPATH=src python bench/catch_states.py RUN_DIR [RUN_DIR ...]
"""
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from learn_ceiling import lqr_catches  # noqa: E402

from dfsb.plant.params import FurutaParams  # noqa: E402
from dfsb.tasks.furuta import pendulum_energy  # noqa: E402

P = FurutaParams()
W0 = math.sqrt(P.m2 * P.gravity * P.l2 / P.J2_hat)
C12 = P.m2 * P.L1 * P.l2 / P.J2_hat
STEP = P.rate_max / P.sample_rate
EDGES = (0.0, 0.9, 1.0, 1.1, 1.2, 1.4, np.inf)


def catches(run: Path) -> list:
    meta = json.loads((run / "learn.json").read_text())
    d = np.load(run / "episodes.npz")
    out = []
    for e in meta["episodes"][1:]:
        i = e["episode"]
        ph, u, tr = d[f"ep{i}_phase"], d[f"ep{i}_u"], d[f"ep{i}_truth"]
        lqr = np.flatnonzero(ph == 2)
        segs = np.split(lqr, np.flatnonzero(np.diff(lqr) > 1) + 1) if lqr.size else []
        jumps = {w["step"]: w["jump"] for w in e.get("switches", []) if "jump" in w}
        for c, sg in zip(lqr_catches(ph, u, e["success"], P.u_max), segs):
            k0 = int(sg[0])
            a, b, th, ad, bd, thd = tr[k0]
            err = (tr[k0:sg[-1] + 2, 2] - math.pi + math.pi) % (2 * math.pi) - math.pi
            crossed = bool((np.sign(err) != np.sign(err[0])).any())
            du = np.abs(np.diff(u[max(k0 - 1, 0):k0 + 30]))
            out.append({"held": c["held"], "episode": i, "error": abs(err[0]), "rate": abs(thd),
                        "E": float(pendulum_energy(th, thd, W0)),
                        "E_momentum": float(pendulum_energy(th, thd + C12 * math.cos(th) * bd, W0)),
                        "side": None if c["held"] else ("other" if crossed and np.sign(err[-1]) != np.sign(err[0])
                                                        else "back"),
                        "at_rate": float(np.mean(du >= STEP * (1 - 1e-6))) if du.size else 0.0,
                        "jump": abs(jumps[k0]) if k0 in jumps else None,
                        "first_du": float(du[0] / STEP) if du.size else 0.0,
                        "rate_steps": np.r_[du >= STEP * (1 - 1e-6), np.full(30, np.nan)][:30],
                        "box_after": c["box_after"]})
    return out


def main(runs) -> None:
    rows = [c for r in runs for c in catches(Path(r))]
    held = [r for r in rows if r["held"]]
    fell = [r for r in rows if not r["held"]]
    print(f"w0 {W0:.3f} rad/s; with upright energy the pendulum moves at {W0 * 2 * math.sin(0.375):.2f} rad/s "
          f"0.75 rad from upright (arm still)")
    print(f"{len(rows)} LQR catches: {len(held)} held, {len(fell)} fell "
          f"({sum(r['side'] == 'back' for r in fell)} back to the side they came from, "
          f"{sum(r['side'] == 'other' for r in fell)} over the top)")
    print("| catches | median error (rad) | median rate (rad/s) | median E | median E (momentum) "
          "| median share of the first 30 LQR steps at the rate limit |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, g in (("held", held), ("fell", fell)):
        med = {k: np.median([r[k] for r in g]) if g else math.nan for k in ("error", "rate", "E", "E_momentum", "at_rate")}
        print(f"| {name} ({len(g)}) | {med['error']:.2f} | {med['rate']:.1f} | {med['E']:.2f} | "
              f"{med['E_momentum']:.2f} | {med['at_rate']:.2f} |")
    print("\n| catches | median jump at the switch, rate steps (quartiles) | share over one rate step "
          "| median first |du| / rate step | share of the first LQR step at the rate limit |")
    print("| --- | --- | --- | --- | --- |")
    for name, g in (("held", held), ("fell", fell)):
        j = np.array([r["jump"] for r in g if r["jump"] is not None])
        f = np.array([r["first_du"] for r in g])
        js = (f"{np.median(j):.2f} ({np.percentile(j, 25):.2f}-{np.percentile(j, 75):.2f})"
              if j.size else "-")
        print(f"| {name} ({len(g)}) | {js} | {np.mean(j > 1) if j.size else math.nan:.2f} | "
              f"{np.median(f) if f.size else math.nan:.2f} | {np.mean(f >= 1 - 1e-6) if f.size else math.nan:.2f} |")
    print("\n| catches | share at the rate limit, LQR steps 0-4 | 5-9 | 10-14 | 15-19 | 20-24 | 25-29 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, g in (("held", held), ("fell", fell)):
        A = np.array([r["rate_steps"] for r in g], dtype=float).reshape(len(g), 6, 5) if g else None
        cells = " | ".join(f"{np.nanmean(A[:, b]):.2f}" for b in range(6)) if g else "- | - | - | - | - | -"
        print(f"| {name} ({len(g)}) | {cells} |")
    print("\n| E at the switch | held / catches (pendulum E) | held / catches (momentum E) |")
    print("| --- | --- | --- |")
    for lo, hi in zip(EDGES[:-1], EDGES[1:]):
        cell = []
        for k in ("E", "E_momentum"):
            g = [r for r in rows if lo <= r[k] < hi]
            cell.append(f"{sum(r['held'] for r in g)} / {len(g)}")
        print(f"| [{lo}, {hi}) | {cell[0]} | {cell[1]} |")
    print("\n| learning episode | held / catches |")
    print("| --- | --- |")
    for ep in sorted({r["episode"] for r in rows}):
        g = [r for r in rows if r["episode"] == ep]
        print(f"| {ep} | {sum(r['held'] for r in g)} / {len(g)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
