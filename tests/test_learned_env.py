"""dfsb/Learned-v0: a learned model (GP + its ARX model) as a Gymnasium environment."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dfsb  # noqa: F401  (registers the environments)
from dfsb.arx import ARXModel
from dfsb.data import WindowSpec
from dfsb.errors import ModelError
from dfsb.learned_env import LearnedEnv
from dfsb.model import DynamicsModel
from dfsb.plant.excitation import run_excitation
from dfsb.plant.gl import loadable
from dfsb.rollout import rollout

HEADLESS_GL = loadable("egl") or loadable("osmesa")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small NP model of theta on 4 s of the plant, with the ARX model of alpha."""
    traj, _ = run_excitation("sin", 4.0, 5)
    spec = WindowSpec(task="forward", target="theta", positions=("alpha", "theta"), inputs=("u",), lags=4)
    model = DynamicsModel.create("np", spec, traj.dt, periodic=("theta",))
    model.attach_arx(ARXModel.fit([traj], "alpha", "u", na=2, nb=4))
    model.fit([traj], max_points=300, max_iter=20)
    path = tmp_path_factory.mktemp("learned") / "tiny.pt"
    model.save(path)
    return path, traj


def test_check_env_passes(tiny):
    path, _ = tiny
    for kwargs in ({}, {"sample": True}, {"observe": "history"}):
        env = gym.make("dfsb/Learned-v0", model=str(path), render_mode="rgb_array" if HEADLESS_GL else None,
                       **kwargs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # advice only (e.g. "use a normalised action space")
            check_env(env.unwrapped, skip_render_check=not HEADLESS_GL)
        env.close()


def history_state(env: LearnedEnv, traj, k: int) -> np.ndarray:
    """The planner's state s_k read off the file: theta_k.., alpha_k.., u_{k-1}.. (newest first)."""
    dyn = env.dynamics
    th, al, u = (traj.column(c) for c in ("theta", "alpha", "u"))
    s = np.empty(dyn.n)
    for name, sig, first in (("theta", th, k), ("alpha", al, k), ("u_past", u, k - 1)):
        sl = dyn.slices[name]
        s[sl] = sig[first - np.arange(sl.stop - sl.start)]
    return s


def test_steps_follow_the_models_rollout(tiny):
    """From a state of the file, stepping with the file's set-points gives what dfsb.rollout
    predicts for theta (GP mean fed back, alpha by the stored ARX model)."""
    path, traj = tiny
    env = LearnedEnv(path)
    model = DynamicsModel.load(path)
    k0, K = 200, 60
    ref = rollout(model, traj, K, starts=[k0], predictors=model.arx_predictors())
    obs, _ = env.reset(seed=0, options={"state": history_state(env, traj, k0)})
    np.testing.assert_allclose(obs, [traj.column("alpha")[k0], traj.column("theta")[k0]])
    theta = []
    for j in range(K):
        obs, r, terminated, truncated, info = env.step([traj.column("u")[k0 + j]])
        theta.append(obs[1])
        assert not terminated and np.isfinite(r)
    np.testing.assert_allclose(theta, ref.mean[0], atol=1e-9)
    assert np.sqrt(np.mean((np.array(theta) - ref.truth[0]) ** 2)) < 0.2  # a usable model


def test_sampled_steps_are_seeded_and_spread_by_the_predictive_std(tiny):
    path, _ = tiny

    def episode(seed):
        env = LearnedEnv(path, sample=True, max_steps=30)
        env.reset(seed=seed)
        out = [env.step([0.3 * np.sin(0.2 * k)]) for k in range(30)]
        return np.array([o[0] for o in out]), [o[4]["std"] for o in out], out[-1][3]

    a, std, truncated = episode(1)
    b, _, _ = episode(1)
    c, _, _ = episode(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and truncated
    assert min(std) > 0


def test_reward_is_a_callable_and_the_default_is_the_plants(tiny):
    path, _ = tiny
    calls = []

    def reward(obs, action, next_obs):
        calls.append((obs.copy(), action.copy(), next_obs.copy()))
        return -abs(next_obs[0])

    env = LearnedEnv(path, reward=reward)
    env.reset(seed=0)
    obs, r, *_ = env.step([0.2])
    assert r == -abs(obs[0]) and len(calls) == 1 and calls[0][1][0] == pytest.approx(0.2)
    plain = LearnedEnv(path)
    plain.reset(seed=0, options={"state": plain.dynamics.rest_state(theta=np.pi)})
    _, r_up, *_ = plain.step([0.0])
    assert r_up > 0.95                       # upright pays (1 - cos pi) / 2 = 1, as on the plant
    assert plain.action_space.high[0] == pytest.approx(np.max(np.abs(DynamicsModel.load(path).gp.X[:, -1].numpy())))


def test_a_model_without_arx_is_one_clear_error(tiny, tmp_path):
    path, _ = tiny
    model = DynamicsModel.load(path)
    model.config.extra.pop("arx")
    model.save(tmp_path / "noarx.pt")
    with pytest.raises(ModelError, match="one ARX model"):
        gym.make("dfsb/Learned-v0", model=str(tmp_path / "noarx.pt"))
