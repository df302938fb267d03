"""bench/approach_models.py: its first-attempt kinds and pass measure, and one analysis end to end
on episodes run through the Gymnasium env.

Outside facts: the plant's own measured trajectory (MuJoCo) that the models predict; a closed-form
theta(t) for the nearest pass."""

import importlib.util
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dfsb.plant  # noqa: F401  (registers the env)
from dfsb.control.mpc import SetpointLimits
from dfsb.learn import _truth, excitation_setpoints
from dfsb.plant.params import FurutaParams

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("approach_models", ROOT / "bench" / "approach_models.py")
AM = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(AM)
P = FurutaParams()
LIM = SetpointLimits.from_params(P)


def test_nearest_pass_of_a_constant_rate_crossing():
    t = np.arange(60) * AM.DT
    theta = math.pi - 0.7 + 12.0 * t                  # crosses upright at t = 0.7 / 12
    d, rate = AM.nearest_pass(theta)
    k = int(round(0.7 / 12.0 / AM.DT))
    assert d == pytest.approx(abs(theta[k] - math.pi), abs=1e-12)
    assert rate == pytest.approx(12.0, rel=1e-9)
    assert AM.nearest_pass(theta + 2 * math.pi)[0] == pytest.approx(d, abs=1e-9)   # either upright


@pytest.mark.parametrize("episode, entry_rate, kind", [
    ({"success": True, "retries": 0}, 9.0, "held"),
    ({"success": False, "retries": 1, "switches": [{"step": 150}]}, 9.0, "lost"),
    ({"success": True, "retries": 1, "switches": [{"step": 320}]}, 9.0, "pass"),
    ({"success": False, "retries": 1, "switches": []}, -2.0, "slow"),
    ({"success": False, "retries": 1, "switches": []}, None, "far")])
def test_first_attempt_kinds(episode, entry_rate, kind):
    theta = np.full(300, 1.0)
    thd = np.zeros(300)
    if entry_rate is not None:
        theta[140:] = math.pi - 0.2
        thd[140] = entry_rate
    assert AM.first_attempt(episode, theta, thd) == kind


def _run(env, U, seed):
    obs, _ = env.reset(seed=seed)
    al, th, sent, tr = [float(obs[0])], [float(obs[1])], [], []
    for u in U:
        u = LIM.clamp(float(u), sent[-1] if sent else 0.0)
        obs, *_ = env.step(np.array([u]))
        sent.append(u)
        al.append(float(obs[0]))
        th.append(float(obs[1]))
        tr.append(_truth(env))
    return np.array(al), np.array(th), np.array(sent), np.array(tr)


def test_analyse_a_pass_over_the_top(tmp_path):
    """Episode 0: the loop's 1.5 s chirp; episode 1: a resonant sinusoid that swings the pendulum
    over the top at step 137 (138 on the measured angle).  Every model predicts the 50 steps from 25 before the entry; the
    grey box, fitted on the chirp alone, sees the pass as the plant makes it."""
    env = gym.make("dfsb/FurutaWrist-v0")
    a0, t0, u0, T0 = _run(env, excitation_setpoints("chirp", 1.5, 1, P, 0.8), 1)
    k = np.arange(300)
    U1 = 0.8 * P.u_max * np.sin(2 * np.pi * k * P.dt / P.pendulum_period) * np.minimum(1, k / 100)
    a1, t1, u1, T1 = _run(env, U1, 2)
    np.savez(tmp_path / "episodes.npz", ep0_alpha=a0, ep0_theta=t0, ep0_u=u0, ep0_truth=T0,
             ep1_alpha=a1, ep1_theta=t1, ep1_u=u1, ep1_truth=T1)
    (tmp_path / "learn.json").write_text(json.dumps({"seed": 0, "episodes": [
        {"episode": 0, "phase": "excitation"},
        {"episode": 1, "phase": "mpc", "success": False, "retries": 1, "switches": []}]}))
    row = AM.analyse(tmp_path, oracle=True)
    entry = int(np.argmax(np.abs(AM._wrap(t1[:AM.FIRST] - np.pi)) < AM.NEAR))   # measured: 138
    assert row["kind"] == "pass" and row["start"] == entry - AM.LEAD
    for m in AM.MODELS:
        d, rate = row[m]
        assert math.isfinite(d) and math.isfinite(rate)
    plant_d, plant_rate = row["plant"]
    assert plant_d < 0.1 and plant_rate > 5.0
    assert abs(row["grey"][0] - plant_d) < 0.15 and row["grey"][1] > 0.5 * plant_rate
    assert "| pass | 1 |" in AM.table([row])
