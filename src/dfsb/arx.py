"""Linear ARX model of a servo-driven position (the wrist angle alpha of Appendix 5).

The robot's inner controller makes alpha a deterministic function of the set-points, so it is
identified by least squares rather than learned by a GP:
    q_{k+1} = sum_{i<na} a_i q_{k-i} + sum_{j<nb} b_j u_{k-j} + c.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from .data import Trajectory

# relative validation-error margin within which the smaller ARX model is preferred (select)
PARSIMONY_TOLERANCE = 0.02


@dataclass
class ARXModel:
    output: str
    input: str
    na: int
    nb: int
    coef: np.ndarray   # [a_0..a_{na-1}, b_0..b_{nb-1}, c]

    @property
    def reads(self) -> tuple[str, str]:
        return (self.output, self.input)

    @property
    def lags(self) -> int:
        return max(self.na, self.nb) - 1

    @staticmethod
    def _regressors(q: np.ndarray, u: np.ndarray, na: int, nb: int):
        L = max(na, nb) - 1
        k = np.arange(L, len(q) - 1)
        cols = [q[k - i] for i in range(na)] + [u[k - j] for j in range(nb)] + [np.ones(len(k))]
        return np.stack(cols, axis=1), q[k + 1]

    @classmethod
    def fit(cls, trajs: Sequence[Trajectory], output: str, input: str, na: int = 3,
            nb: int = 6) -> "ARXModel":
        """Least-squares fit on all trajectories (windows never cross files)."""
        parts = [cls._regressors(t.column(output), t.column(input), na, nb) for t in trajs]
        A = np.concatenate([p[0] for p in parts])
        b = np.concatenate([p[1] for p in parts])
        coef, *_ = np.linalg.lstsq(A, b, rcond=None)
        return cls(output, input, na, nb, coef)

    @classmethod
    def select(cls, trajs: Sequence[Trajectory], output: str, input: str,
               na_grid=(1, 2, 3, 4, 6), nb_grid=(2, 4, 6, 8, 12), horizon: int = 100,
               fraction: float = 0.75, tolerance: float = PARSIMONY_TOLERANCE) -> "ARXModel":
        """Orders by the open-loop `horizon`-step error on the last part of each trajectory, then
        a refit on all the data with the chosen orders.

        Parsimony: of the orders whose validation error is within `tolerance` (relative) of the
        best, the one with the fewest coefficients (then the fewest output lags) is chosen. On
        smooth excitation every order reaches the encoder's noise floor, the ranking among them is
        noise, and the larger models buy it with large alternating input coefficients that
        amplify sharp set-point turns: measured on the study's D_trw (quick seeds 0-2, the
        report's 30 starts), one-step / 100-step error 8.3e-3 / 1.7e-2, 5.8e-3 / 5.0e-3 and
        1.2e-2 / 8.9e-3 rad for the best-ranked orders (4, 4), (4, 4), (1, 12); 5.4e-3 / 1.1e-2,
        3.2e-3 / 2.8e-3 and 6.7e-3 / 1.2e-3 for the parsimonious (1, 4), (2, 4), (1, 4).
        """
        fit_part = [t.segment(0, int(len(t) * fraction)) for t in trajs]
        val_part = [t.segment(int(len(t) * fraction)) for t in trajs]
        scores = {}
        for na in na_grid:
            for nb in nb_grid:
                m = cls.fit(fit_part, output, input, na, nb)
                errs = []
                for v in val_part:
                    q = v.column(output)
                    if len(v) < m.lags + horizon + 2:
                        continue
                    for s in np.linspace(m.lags, len(v) - horizon - 1, 10).astype(int):
                        errs.append(m.simulate(v, s, horizon) - q[s + 1: s + horizon + 1])
                scores[(na, nb)] = float(np.sqrt(np.mean(np.square(errs)))) if errs else np.inf
        best_err = min(scores.values())
        if not np.isfinite(best_err):
            return cls.fit(trajs, output, input, 3, 6)
        near = [k for k, e in scores.items() if e <= (1.0 + tolerance) * best_err]
        return cls.fit(trajs, output, input, *min(near, key=lambda k: (k[0] + k[1], k[0])))

    def __call__(self, buffers: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Next output from (B, t+1) buffers: a rollout predictor."""
        q, u = buffers[self.output], buffers[self.input]
        c = torch.as_tensor(self.coef, dtype=q.dtype)
        past_q = q[:, -self.na:].flip(1)      # [q_k, q_{k-1}, ...]
        past_u = u[:, -self.nb:].flip(1)
        return past_q @ c[: self.na] + past_u @ c[self.na: self.na + self.nb] + c[-1]

    def one_step(self, traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        """(prediction, target) of every one-step-ahead output of `traj`: the regression
        q_{k+1} = sum_i a_i q_{k-i} + sum_j b_j u_{k-j} + c at the fitted coefficients, on the
        file's own outputs and inputs."""
        A, b = self._regressors(traj.column(self.output), traj.column(self.input), self.na, self.nb)
        return A @ self.coef, b

    def simulate(self, traj: Trajectory, start: int, steps: int) -> np.ndarray:
        """Open-loop prediction of the output for `steps` steps after `start` (inputs from file)."""
        q = traj.column(self.output)[: start + 1].astype(float).copy()
        u = traj.column(self.input)
        L = self.lags
        buf = list(q[start - L: start + 1])
        out = []
        for k in range(start, start + steps):
            past_q = np.array(buf[-1: -self.na - 1: -1])
            past_u = u[k - np.arange(self.nb)]
            nxt = past_q @ self.coef[: self.na] + past_u @ self.coef[self.na: -1] + self.coef[-1]
            buf.append(nxt)
            out.append(nxt)
        return np.array(out)

