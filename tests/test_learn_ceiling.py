"""examples/learn_ceiling.py: the loop's MPC episode replayed on a fixed model, and the
failure-phase split.

Outside facts: the loop's own recorded episode (learn() on the plant env, compute counted as
instant so nothing depends on timing) is the reference the replay must reproduce set-point for
set-point; the phase split is checked on traces built to be each case.
"""

import importlib.util
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import dfsb.plant  # noqa: F401  (registers the env)
from dfsb.arx import ARXModel
from dfsb.control import PlanningDynamics
from dfsb.control.mpc import MPCSettings, SetpointLimits
from dfsb.experiments import furuta_physics
from dfsb.learn import (LearnSettings, _balance_dynamics, _fit, _make_model, _params_of, _plan_episode,
                        _play_episode, learn)
from dfsb.tasks.furuta import SwingupSettings


def _example():
    path = Path(__file__).resolve().parents[1] / "examples" / "learn_ceiling.py"
    spec = importlib.util.spec_from_file_location("learn_ceiling_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TINY = LearnSettings(excitation_s=2.0, episode_s=0.6, max_episodes=1, lags=4, max_points=150,
                     fit_iter=8, refit_iter=4, swing=SwingupSettings(horizon=30, tail=5, max_iter=3, starts=1),
                     mpc=MPCSettings(horizon=6, alphas=(1.0,), budget_ms=None), kicks=0, gif=False)


def test_replayed_episode_on_the_loops_model_is_the_loops_episode(tmp_path):
    """The ceiling's pieces (the stored exploration as training data, _fit, _plan_episode,
    _play_episode from the env seed the loop used) give episode 1's set-points exactly."""
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 6)
    learn(env, "sp", tmp_path, settings=TINY, seed=3, quiet=True)
    d = np.load(tmp_path / "episodes.npz")
    mod = _example()
    trajs = mod._episodes_of(tmp_path, "0")
    assert len(trajs) == 1 and np.array_equal(trajs[0].columns["theta"], d["ep0_theta"])
    p = _params_of(env)
    model = _make_model("sp", TINY.lags, p.dt, furuta_physics())
    _, wins = _fit(model, trajs, TINY, first=True, seed=3)
    dyn = PlanningDynamics(model, ARXModel.select(trajs, "alpha", "u"))
    name, bal, _ = _balance_dynamics(dyn, wins, TINY)
    pdyn, plan, U, X, _ = _plan_episode(dyn, name, bal, p, TINY, None)
    assert np.allclose(X[:, 0], d["ep1_plan_theta"], atol=0)
    ss_env = np.random.SeedSequence(3).spawn(2)[1]      # the loop's episode seeds
    seed1 = int(np.random.default_rng(ss_env).integers(2 ** 31, size=TINY.max_episodes + 1)[1])
    ctrl, log, _, summ = _play_episode(env, pdyn, bal, plan.target, U, X, p,
                                       SetpointLimits.from_params(p), TINY, seed1, kicks=False)
    assert np.array_equal(np.asarray(log.sent), d["ep1_u"])
    assert np.array_equal(np.asarray(log.theta), d["ep1_theta"])
    assert (summ["success_step"] is not None) == json.loads((tmp_path / "learn.json").read_text())["episodes"][1]["success"]


def test_phase_split_of_constructed_traces():
    mod = _example()
    n = 400
    hang = 0.3 * np.sin(np.arange(n + 1) * 0.05)                 # never near upright
    assert mod.phase(hang, np.zeros(n), False)["phase"] == "no arrival"
    over = np.linspace(0, 2 * math.pi, n + 1)                    # passes upright at step 200, no LQR
    r = mod.phase(over, np.zeros(n), False)
    assert r["phase"] == "arrived, no catch" and abs(r["k_min"] - 200) <= 1
    assert r["first_arrived"] and r["arrive_speed"] == pytest.approx(2 * math.pi / n * 140, rel=1e-6)
    late = np.r_[np.zeros(300), np.linspace(0, math.pi, n - 299)]   # arrives only at the end
    assert not mod.phase(late, np.zeros(n), False)["first_arrived"]
    ph = np.zeros(n, dtype=np.int8)
    ph[190:230] = 2
    r = mod.phase(over, ph, False)
    assert r["phase"] == "caught, fell" and r["first_lqr"] == 190 and r["lqr_steps"] == 40
    assert mod.phase(over, ph, True)["phase"] == "success"
