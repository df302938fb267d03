"""Excitation set-point sequences and the standard data sets of the study.

* D_sin (``sum_of_sines``): 10 s segments, each a sum of 3-6 sinusoids with random
  amplitudes, frequencies (0.2-2.5 Hz, around the pendulum's 1.35 Hz) and phases, faded in
  from and out to rest over 0.5 s and scaled to a random peak of 40-95 % of the set-point
  limit;
* D_trw (``triangle_waves``): runs of 1-4 equal triangle waves, each run of a random
  amplitude (15-95 % of the limit) and period (0.4-3 s, no steeper than the rate limit
  allows), starting and ending at zero so that the sequence is continuous.

Each segment (run) is then tamed on the noise-free plant (:func:`_tame`): shrunk until the
pendulum passes the top at most ``MAX_PASSES`` times in it, so that the data swing widely and
go over the top now and then without whirling for whole segments. Both stay within 98 % of
``u_max`` and ``rate_max`` (the plant's limiter never acts on them). Every random number
comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ..data import Trajectory
from ..errors import DfsbError
from .params import FurutaParams
from .sim import FurutaPlant, check_seed as _seed

__all__ = [
    "DURATIONS",
    "EXCITATIONS",
    "excitation",
    "passes_over_top",
    "random_sines",
    "run_excitation",
    "standard_datasets",
    "sum_of_sines",
    "triangle_waves",
]

#: Durations (s) of the standard data sets: (full, quick).
DURATIONS = {"train": (60.0, 30.0), "D_sin": (20.0, 10.0), "D_trw": (20.0, 10.0)}

_MARGIN = 0.98  # fraction of the limits the excitations may use
SEGMENT = 10.0  # s, length of one D_sin segment (one random sum of sinusoids)
SIN_PEAK = (0.4, 0.95)  # peak of a D_sin segment, fraction of u_max (uniform)
SIN_FREQ = (0.2, 2.5)  # Hz, frequencies of the D_sin sinusoids (around the pendulum's 1.35 Hz)
#: D_whirl: D_sin's construction near the pendulum's resonance at a high peak and untamed, so
#: that the pendulum swings up and whirls over the top (the large-angle test bed's test run).
WHIRL_PEAK = (0.8, 0.95)
WHIRL_FREQ = (0.9, 1.6)
TRW_PEAK = (0.15, 0.95)  # amplitude of a D_trw segment, fraction of u_max (uniform)
MAX_PASSES = 2  # passes over the top allowed per segment (see _tame)
TAME_TRIES = 8  # shrink a whirling segment at most this many times
COAST = 3.0  # s at rest after a segment in which the passes over the top are counted too


def _samples(duration: float, p: FurutaParams) -> int:
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise DfsbError(f"duration must be a positive number of seconds, got {duration!r}")
    n = int(round(duration * p.sample_rate))
    if n < 2:
        raise DfsbError(f"duration {duration} s is shorter than two samples at {p.sample_rate:g} Hz")
    return n


def _fit_limits(u: np.ndarray, p: FurutaParams, peak: float) -> float:
    """The factor scaling u to the peak ``peak`` (rad), less if its steepest step would
    break the rate limit (u starts from rest, 0)."""
    steps = np.abs(np.diff(u, prepend=0.0)).max()
    return float(min(peak / np.abs(u).max(), _MARGIN * p.rate_max * p.dt / steps))


def sum_of_sines(
    duration: float, seed: int, params: FurutaParams | None = None, max_passes: int | None = MAX_PASSES,
    peak: tuple[float, float] = SIN_PEAK, freq: tuple[float, float] = SIN_FREQ,
) -> np.ndarray:
    """D_sin set-points (rad) at the sample rate: 10 s segments, each a fresh random sum of
    sinusoids in ``freq`` (Hz) scaled to a random peak in ``peak`` (fraction of u_max)."""
    p = FurutaParams() if params is None else params
    rng = np.random.default_rng(seed)
    t = np.arange(_samples(duration, p)) * p.dt
    u = np.zeros_like(t)
    segments = []
    for start in np.arange(0.0, t[-1] + p.dt, SEGMENT):
        seg = np.flatnonzero((t >= start - 1e-9) & (t < start + SEGMENT - 1e-9))
        ts = t[seg] - start
        us = random_sines(rng, ts, freq)
        us *= _fade(ts) * _fade(ts[-1] - ts)  # from and back to rest
        if np.abs(us).max() > 0:
            u[seg] = us * _fit_limits(us, p, rng.uniform(*peak) * p.u_max)
        segments.append(slice(seg[0], seg[-1] + 1))
    return _tame(u, segments, p, max_passes)


def triangle_waves(
    duration: float, seed: int, params: FurutaParams | None = None, max_passes: int | None = MAX_PASSES
) -> np.ndarray:
    """D_trw set-points (rad) at the sample rate; one segment per run of equal triangles."""
    p = FurutaParams() if params is None else params
    rng = np.random.default_rng(seed)
    n = _samples(duration, p)
    knots_t, knots_u, bounds = [0.0], [0.0], [0.0]
    while knots_t[-1] < n * p.dt:
        amp = rng.uniform(*TRW_PEAK) * p.u_max
        period = max(rng.uniform(0.4, 3.0), 4.0 * amp / (_MARGIN * p.rate_max))
        sign = rng.choice([-1.0, 1.0])
        for _ in range(int(rng.integers(1, 5))):
            t0 = knots_t[-1]
            knots_t += [t0 + period / 4, t0 + 3 * period / 4, t0 + period]
            knots_u += [sign * amp, -sign * amp, 0.0]
        bounds.append(knots_t[-1])
    t = np.arange(n) * p.dt
    u = np.interp(t, knots_t, knots_u)
    u *= min(1.0, _fit_limits(u, p, np.abs(u).max()))
    edges = np.searchsorted(t, bounds)
    segments = [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    return _tame(u, segments, p, max_passes)


def _tame(u: np.ndarray, segments: list[slice], p: FurutaParams, max_passes: int | None) -> np.ndarray:
    """Play the segments in turn on the noise-free plant and shrink each by 25 % (at most
    ``TAME_TRIES`` times) until the pendulum passes the top at most ``max_passes`` times in
    it and the ``COAST`` seconds at rest after it (no whirl carried on), as an experimenter turns the amplitude down when the pendulum starts to whirl.
    ``max_passes=None``: u unchanged. Segments start and end at rest, so u stays continuous."""
    if max_passes is None:
        return u
    u = u.copy()
    plant = FurutaPlant(p)
    for seg in segments:
        snap = plant.snapshot()
        for _ in range(TAME_TRIES):
            theta = plant.run(u[seg])[:, 2]
            end = plant.snapshot()
            coast = plant.run(np.zeros(int(COAST * p.sample_rate)))[:, 2]  # still whirling?
            if passes_over_top(np.concatenate([theta, coast])) <= max_passes:
                plant.restore(end)
                break
            plant.restore(snap)
            u[seg] *= 0.75
        else:
            plant.restore(snap)
            plant.run(u[seg])
    return u


def passes_over_top(theta: np.ndarray) -> int:
    """How many times an unwrapped theta passes the upright position (pi + 2 pi n)."""
    return int(np.count_nonzero(np.diff(np.floor((np.asarray(theta) - np.pi) / (2.0 * np.pi)))))


def random_sines(rng: np.random.Generator, t: np.ndarray, freq: tuple[float, float]) -> np.ndarray:
    """sum_i a_i sin(2 pi f_i t + phi_i) over 3-6 sinusoids: f_i uniform in ``freq`` (Hz), a_i in
    [0.2, 1], phi_i in [0, 2 pi) (drawn in that order from ``rng``)."""
    n = int(rng.integers(3, 7))
    f = rng.uniform(freq[0], freq[1], n)
    amp = rng.uniform(0.2, 1.0, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    return (amp[:, None] * np.sin(2.0 * np.pi * f[:, None] * t + phase[:, None])).sum(axis=0)


def _fade(x: np.ndarray, width: float = 0.5) -> np.ndarray:
    """Raised-cosine ramp from 0 (x <= 0) to 1 (x >= width)."""
    return np.sin(0.5 * np.pi * np.clip(x / width, 0.0, 1.0)) ** 2


EXCITATIONS = {
    "sin": sum_of_sines,
    "trw": triangle_waves,
    "whirl": functools.partial(sum_of_sines, max_passes=None, peak=WHIRL_PEAK, freq=WHIRL_FREQ),
}


def excitation(kind: str, duration: float, seed: int, params: FurutaParams | None = None) -> np.ndarray:
    """Set-points of excitation ``kind`` (``"sin"`` = D_sin, ``"trw"`` = D_trw, ``"whirl"`` =
    D_whirl: large angles, over the top)."""
    try:
        make = EXCITATIONS[kind]
    except KeyError:
        raise DfsbError(f"unknown excitation {kind!r} (choose from {', '.join(EXCITATIONS)})") from None
    return make(duration, _seed(seed), params)



def run_excitation(
    kind: str, duration: float, seed: int, params: FurutaParams | None = None
) -> tuple[Trajectory, dict[str, np.ndarray]]:
    """Simulate excitation ``kind`` on the plant: (measured Trajectory, truth).

    The excitation and the plant's noise use two generators spawned from ``seed``.
    """
    ss_exc, ss_plant = np.random.SeedSequence(_seed(seed)).spawn(2)
    plant = FurutaPlant(params, seed=int(ss_plant.generate_state(1)[0]))
    res = plant.simulate(excitation(kind, duration, int(ss_exc.generate_state(1)[0]), plant.params))
    res.measured.meta.update({"excitation": kind, "excitation_seed": int(seed), "duration": float(duration)})
    res.measured.source = f"<dfsb plant: {kind} seed {seed}>"
    return res.measured, res.truth


def standard_datasets(seed: int, quick: bool = False) -> dict[str, Trajectory]:
    """The study's data on the default plant: ``train`` (D_sin), test ``D_sin``, test ``D_trw``.

    Durations in :data:`DURATIONS` (60/20/20 s; quick 30/10/10 s). Each set has its own
    seed stream spawned from ``seed``, so the D_sin test set is another realisation than
    the training set. Deterministic for a given seed.
    """
    streams = np.random.SeedSequence(_seed(seed)).spawn(3)
    out: dict[str, Trajectory] = {}
    for (name, (full, short)), ss in zip(DURATIONS.items(), streams):
        kind = "trw" if name == "D_trw" else "sin"
        traj, _ = run_excitation(kind, short if quick else full, int(ss.generate_state(1)[0]))
        traj.meta.update({"dataset": name, "dataset_seed": int(seed), "quick": bool(quick)})
        out[name] = traj
    return out
