"""k-step open-loop prediction: the model's predictions fed back into its own history.

Signals live in buffers of shape (B, time), B = starting points x (1 mean + P particles). At each
step the window x_{k-} (eq. 5) is cut from the buffers, the GP predicts Delta target_{k+1}, and the
target's buffer is extended; positions named `known` and the inputs come from the file (as the
paper takes alpha), other positions from `predictors` (e.g. the ARX model of alpha). Particles
sample the one-step predictive distribution N(mean, var + noise) at every step, which carries the
model's uncertainty along the horizon (Monte-Carlo confidence bands).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

from .data import Trajectory
from .errors import DfsbError
from .model import DynamicsModel

# A predictor maps the buffers (name -> (B, t+1) tensor, up to the current step) to the next value.
Predictor = Callable[[Mapping[str, torch.Tensor]], torch.Tensor]


@dataclass
class RolloutResult:
    starts: np.ndarray          # (S,) step index k0 of each rollout start
    mean: np.ndarray            # (S, K) target at k0+1 .. k0+K, mean propagated
    truth: np.ndarray           # (S, K) the file's target at the same steps
    particles: np.ndarray | None = None   # (S, P, K) sampled rollouts

    @property
    def errors(self) -> np.ndarray:
        return self.mean - self.truth


def history_needed(model: DynamicsModel, predictors: Mapping[str, Predictor] | None = None) -> int:
    """Past samples a rollout needs: the model's lags and those of its predictors (e.g. ARX)."""
    lags = [model.spec.lags, model.spec.input_lags]
    lags += [int(getattr(p, "lags", 0)) for p in (predictors or {}).values()]
    return max(lags)


def default_starts(traj: Trajectory, model: DynamicsModel, horizon: int, count: int = 50,
                   predictors: Mapping[str, Predictor] | None = None) -> np.ndarray:
    """`count` starting steps spread evenly over the trajectory, leaving room for the horizon."""
    lo, hi = history_needed(model, predictors), len(traj) - 1 - horizon
    if hi < lo:
        raise DfsbError(f"{traj.source}: {len(traj)} samples are too few for a {horizon}-step "
                        f"rollout after {lo} lags")
    return np.unique(np.linspace(lo, hi, count).round().astype(int))


def window_at(model: DynamicsModel, buffers: Mapping[str, torch.Tensor], k: int) -> torch.Tensor:
    """The window x_{k-} of every batch row, cut from signal buffers (eq. 5)."""
    spec = model.spec
    parts = []
    for name in spec.positions:
        newest = k + 1 if spec.task == "inverse" else k
        parts.append(buffers[name][:, newest - np.arange(spec.lags + 1)])
    for name in spec.inputs:
        parts.append(buffers[name][:, k - np.arange(spec.input_lags + 1)])
    return torch.cat(parts, dim=1)


def check_rollout(model: DynamicsModel, known: Sequence[str] = (),
                  predictors: Mapping[str, Predictor] | None = None) -> None:
    """DfsbError unless rollouts of `model` can run: a forward model, `known` naming positions
    other than the target, every other position known or predicted (cheap: call it first)."""
    spec = model.spec
    if spec.task != "forward":
        raise DfsbError("k-step rollouts need a forward model")
    target, predictors = spec.target, predictors or {}
    for name in known:
        if name == target:
            raise DfsbError(f"--known {name}: {name!r} is the target, which the rollout "
                            "predicts; --known names the other positions, read from the file")
        if name not in spec.positions:
            raise DfsbError(f"--known {name}: not one of the model's positions "
                            f"({', '.join(spec.positions)})")
    for name in spec.positions:
        if name != target and name not in known and name not in predictors:
            raise DfsbError(f"position {name!r} is neither the target nor --known: "
                            f"cannot roll it out (add --known {name})")


def rollout(model: DynamicsModel, traj: Trajectory, horizon: int, *, starts: Sequence[int] | None = None,
            known: Sequence[str] = (), predictors: Mapping[str, Predictor] | None = None,
            particles: int = 0, seed: int = 0) -> RolloutResult:
    """Open-loop rollouts of the target from each start for `horizon` steps (forward models)."""
    spec = model.spec
    predictors = dict(predictors or {})
    check_rollout(model, known, predictors)
    target = spec.target
    starts = np.asarray(default_starts(traj, model, horizon, predictors=predictors)
                        if starts is None else starts, dtype=int)
    L = history_needed(model, predictors)
    if starts.min() < L or starts.max() + horizon >= len(traj):
        raise DfsbError(f"{traj.source}: rollout starts must lie in [{L}, {len(traj) - 1 - horizon}]")
    S, P = len(starts), particles
    reps = 1 + P
    gen = torch.Generator().manual_seed(seed)
    idx = starts[:, None] + np.arange(-L, horizon + 1)[None, :]          # (S, L+K+1)
    names = set(spec.positions) | set(spec.inputs) | set(known)
    for p in predictors.values():
        names |= set(getattr(p, "reads", ()))
    file = {n: torch.as_tensor(traj.column(n)[idx], dtype=torch.float64).repeat_interleave(reps, 0)
            for n in names}
    predicted = {target, *predictors}
    buffers = {n: (v[:, : L + 1].clone() if n in predicted else v) for n, v in file.items()}
    noise = model.gp.noise_var * float(model.gp.y_scale) ** 2
    is_particle = torch.ones(S * reps, dtype=torch.bool)
    is_particle[::reps] = False
    for j in range(horizon):
        k = L + j
        cur = {n: b[:, : k + 1] for n, b in buffers.items()}
        mean, var = model.predict(window_at(model, cur, k), with_var=P > 0)
        step = mean
        if P > 0:
            draw = torch.randn(mean.shape, generator=gen, dtype=torch.float64)
            step = torch.where(is_particle, mean + (var + noise).sqrt() * draw, mean)
        nxt = {target: buffers[target][:, k] + step}
        for name, pred in predictors.items():
            nxt[name] = pred(cur)
        for name, value in nxt.items():
            buffers[name] = torch.cat([buffers[name], value[:, None]], dim=1)
    out = buffers[target][:, L + 1:].numpy().reshape(S, reps, horizon)
    truth = traj.column(target)[idx[:, L + 1:]]
    return RolloutResult(starts=starts, mean=out[:, 0], truth=truth,
                         particles=out[:, 1:] if P > 0 else None)
