"""Why SP recovers little of a term removed from furuta.toml: where the gap PI_full - PI_cut lies.

    python bench/sp_missing.py --seeds 0,1 --terms 0,3 --full /tmp/full --cut /tmp/drop{term}

Reads the pi models that `bench/sp_parts.py` cached (--full: its cache without --drop-term,
--cut: with --drop-term I, "{term}" replaced by I), refits the study's SP on the cut physics
(--sp-r-kind as there) and prints per window set (the training windows, D_sin, D_trw), RMS in
rad per step:
  gap     m_full - m_cut, what SP should put back (R&W eq. 2.25 means of both PIs);
  term    PI_full's own component of the removed term, k_i(x, X) alpha (alpha = K^-1 y);
  others  gap - term: how the remaining terms of PI_cut changed (corr(term, others) near -1:
          they imitate the removed term on those windows);
  rbf     m_SP - m_cut, SP's correction, with cos(gap, rbf) (1: the right correction).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sp_parts  # noqa: E402

from dfsb import experiments as ex  # noqa: E402
from dfsb.features import R_KINDS  # noqa: E402
from dfsb.model import DynamicsModel  # noqa: E402
from dfsb.plant import standard_datasets  # noqa: E402


def rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(v ** 2)))


def case(seed: int, term: int, full: Path, cut: Path, sp_r_kind: str | None) -> list[str]:
    data = standard_datasets(seed, True)
    pifull = DynamicsModel.load(full / f"seed{seed}/pi.pt")
    picut = DynamicsModel.load(cut / f"seed{seed}/pi.pt")
    choice = json.loads((cut / f"seed{seed}/choice.json").read_text())
    physics = ex.furuta_physics
    sp_parts.drop_term(term)
    try:
        torch.manual_seed(seed)
        settings = ex.StudySettings.for_mode(True)
        sp = ex.fit_model("sp", [data["train"]], data["train"].dt, settings, seed,
                          lags=choice["lags"], r_kind=sp_r_kind or choice["r_kind"])
    finally:
        ex.furuta_physics = physics
    _, alpha = pifull.gp._factor()
    lines = []
    for name in ("train", "D_sin", "D_trw"):
        w = pifull.windows([data[name]])
        with torch.no_grad():
            comp = (pifull.gp.kernel.parts[term](pifull.prepare(w.X), pifull.gp.X) @ alpha
                    * pifull.gp.y_scale).numpy()
        m_full, m_cut, m_sp = (m.predict(w.X, with_var=False)[0].numpy() for m in (pifull, picut, sp))
        gap, rbf = m_full - m_cut, m_sp - m_cut
        others = gap - comp
        lines.append(f"seed {seed} term {term} {name:5s}: gap {rms(gap):.2e} term {rms(comp):.2e} "
                     f"others {rms(others):.2e} corr(term, others) {np.corrcoef(comp, others)[0, 1]:+.2f}"
                     f" rbf {rms(rbf):.2e} cos(gap, rbf) "
                     f"{gap @ rbf / (np.linalg.norm(gap) * np.linalg.norm(rbf) + 1e-300):+.2f}")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--terms", default="0,3")
    ap.add_argument("--full", type=Path, required=True, help="sp_parts.py's cache, full physics")
    ap.add_argument("--cut", required=True, help="its cache with --drop-term I ('{term}' for I)")
    ap.add_argument("--sp-r-kind", default=None, choices=R_KINDS)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    for seed in sp_parts.seeds_arg(a.seeds):
        for term in sp_parts.seeds_arg(a.terms):
            for line in case(seed, term, a.full, Path(a.cut.format(term=term)), a.sp_r_kind):
                print(line, flush=True)


if __name__ == "__main__":
    main()
