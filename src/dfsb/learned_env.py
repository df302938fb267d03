"""A learned model as a Gymnasium environment: ``gymnasium.make("dfsb/Learned-v0", model=PATH)``.

The dynamics are those the planner uses (``PlanningDynamics``): a forward model of its target
(e.g. theta, by the GP) together with the ARX model stored in the same file for its other
position (e.g. the servo-driven wrist alpha, fitted with ``dfsb fit --arx alpha:u``). The state
is the history those two models read, newest first,

    s_k = [theta_k .. theta_{k-M},  alpha_k .. alpha_{k-Ma},  u_{k-1} .. u_{k-P}],

and one step with the action u_k (the set-point) is

    theta_{k+1} = theta_k + m(x_{k-})   (GP posterior mean; ``sample=True``: a draw from
                                         N(m, var + noise), the model's one-step predictive),
    alpha_{k+1} = ARX(alpha_k.., u_k, u_{k-1}..),   every history shifted by one.

* action: Box(1,) within +-``u_max`` (default: the largest |u| in the model's training windows,
  the range the model has seen); no rate limit (the plant's is not stored in a model file);
* observation: the measured positions in the model's order (``--positions``: alpha, theta as
  the plant env gives them), or with ``observe="history"`` the whole state s_k;
* reward: ``reward(obs, action, next_obs) -> float`` if given, else the plant env's swing-up
  reward on the model's target, r = (1 - cos theta_{k+1}) / 2 - 0.01 (u / u_max)^2;
* an episode starts at rest (all histories constant, theta = 0 hanging down; a random theta
  offset with ``options={"theta_std": s}``, or a given state with ``options={"state": s0}``)
  and is truncated after ``max_steps`` (default 420 = 3 s at 140 Hz); it terminates only if the
  model's state stops being finite;
* ``render_mode="rgb_array"``: the state drawn on the default plant's MuJoCo model (the base
  arm at alpha, the pendulum at theta).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import ModelError

__all__ = ["LearnedEnv", "default_reward"]

Reward = Callable[[np.ndarray, np.ndarray, np.ndarray], float]


def default_reward(theta_next: float, u: float, u_max: float) -> float:
    """The plant env's swing-up reward: (1 - cos theta) / 2 - 0.01 (u / u_max)^2, in [-0.01, 1]."""
    return float(0.5 * (1.0 - np.cos(theta_next)) - 0.01 * (u / u_max) ** 2)


class LearnedEnv(gym.Env):
    """A forward model + its ARX model stepped as an environment (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35}

    def __init__(self, model, *, reward: Reward | None = None, sample: bool = False,
                 max_steps: int = 420, u_max: float | None = None, observe: str = "positions",
                 render_mode: str | None = None) -> None:
        from .model import DynamicsModel

        if not isinstance(model, DynamicsModel):
            model = DynamicsModel.load(Path(model))
        arx = model.arx_predictors()
        if len(arx) != 1:
            raise ModelError(f"dfsb/Learned-v0 needs a forward model with one ARX model of its other "
                             f"position (dfsb fit --arx POS:INPUT); this one has {len(arx)}")
        arx = next(iter(arx.values()))
        from .control.dynamics import PlanningDynamics

        self.dynamics = PlanningDynamics(model, arx, fast=True)
        if observe not in ("positions", "history"):
            raise ModelError(f"observe must be 'positions' or 'history', got {observe!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ModelError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.model = model
        self.reward_fn = reward
        self.sample = bool(sample)
        self.max_steps = int(max_steps)
        self.observe = observe
        self.render_mode = render_mode
        self.u_max = float(u_max) if u_max is not None else self._training_u_max()
        dyn = self.dynamics
        self._obs_index = np.array([dyn.i_theta if name == dyn.target else dyn.i_alpha
                                    for name in model.spec.positions])
        n_obs = dyn.n if observe == "history" else len(self._obs_index)
        self.action_space = spaces.Box(-self.u_max, self.u_max, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float64)
        self._noise = model.gp.target_noise_var
        self._state = dyn.rest_state()
        self._steps = 0
        self._renderer = None

    def _training_u_max(self) -> float:
        sl = self.model.layout.get(self.dynamics.input)
        if sl is None:
            raise ModelError("the model reads no input window, so its set-point range is unknown: "
                             "give u_max=...")
        u = self.model.gp.X[:, sl].numpy()
        top = float(np.max(np.abs(u))) if u.size else 0.0
        if not top > 0:
            raise ModelError("the model's training set-points are all zero: give u_max=...")
        return top

    # ------------------------------------------------------------------ gymnasium API
    def _obs(self) -> np.ndarray:
        s = self._state
        return (s.copy() if self.observe == "history" else s[self._obs_index]).astype(np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "state" in options:
            state = np.asarray(options["state"], dtype=np.float64).reshape(-1)
            if state.shape != (self.dynamics.n,):
                raise ModelError(f"options['state'] must have {self.dynamics.n} entries, got {state.size}")
            self._state = state.copy()
        else:
            theta0 = 0.0
            std = float(options.get("theta_std", 0.0))
            if std > 0:
                theta0 = float(self.np_random.normal(0.0, std))
            self._state = self.dynamics.rest_state(theta=theta0)
        self._steps = 0
        return self._obs(), {"u": 0.0}

    def step(self, action):
        import torch

        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -self.u_max, self.u_max))
        dyn, x, U = self.dynamics, self._state[None], np.array([[u]])
        obs = self._obs()
        nxt = dyn.step_numpy(x, U)[0]
        info: dict[str, Any] = {"u": u}
        if self.sample:
            _, var = self.model.predict(dyn.window(torch.from_numpy(x), torch.from_numpy(U)))
            std = float(np.sqrt(float(var[0]) + self._noise))
            nxt[dyn.i_theta] += std * float(self.np_random.standard_normal())
            info["std"] = std
        self._state = nxt
        self._steps += 1
        new_obs = self._obs()
        if self.reward_fn is None:
            reward = default_reward(nxt[dyn.i_theta], u, self.u_max)
        else:
            reward = float(self.reward_fn(obs, np.array([u]), new_obs))
        terminated = not bool(np.all(np.isfinite(nxt)))
        truncated = self._steps >= self.max_steps
        return new_obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .plant.mjcf import build_model  # dfsb.plant first: it picks the GL backend
        from .plant.params import FurutaParams
        from .plant.viz import frame_renderer

        import mujoco

        if self._renderer is None:
            self._mj_model = build_model(FurutaParams())
            self._mj_data = mujoco.MjData(self._mj_model)
            self._renderer = frame_renderer(self._mj_model)
        dyn = self.dynamics
        self._mj_data.qpos[:] = [self._state[dyn.i_alpha], 0.0, self._state[dyn.i_theta]]
        mujoco.mj_forward(self._mj_model, self._mj_data)
        self._renderer.update_scene(self._mj_data, camera="view")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
