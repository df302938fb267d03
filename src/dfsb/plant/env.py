"""Gymnasium environment of the plant: ``gymnasium.make("dfsb/FurutaWrist-v0")``.

* action: the wrist set-point (rad), Box(1,) within +-u_max (rate-limited by the robot);
* observation: the measured angles only, [alpha, theta] (rad, encoder counts + noise,
  theta unwrapped, 0 hanging down);
* reward: swing-up to upright, r = (1 - cos theta) / 2 - 0.01 (u / u_max)^2, in [-0.01, 1],
  from the measured theta;
* an episode starts at rest hanging down (a small random offset of theta with
  ``options={"theta_std": ...}``) and is truncated after ``max_steps`` samples (default
  420 = 3 s); it never terminates;
* ``info`` carries the set-point sent and the true beta, theta, theta_dot (diagnostics only);
* ``render_mode="rgb_array"`` renders in this process; without a display, ``dfsb.plant`` has
  set ``MUJOCO_GL`` to EGL or OSMesa before MuJoCo was imported (``dfsb.plant.gl``; a user's
  ``MUJOCO_GL`` wins).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .. import envs as _envs  # noqa: F401  (registers the ids)
from .params import FurutaParams
from .sim import FurutaPlant

__all__ = ["ENV_ID", "FurutaWristEnv"]

ENV_ID = "dfsb/FurutaWrist-v0"


class FurutaWristEnv(gym.Env):
    """The Furuta pendulum on a position-controlled robot wrist, 140 Hz steps."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 35}

    def __init__(
        self,
        params: FurutaParams | None = None,
        max_steps: int = 420,
        render_mode: str | None = None,
    ) -> None:
        self.plant = FurutaPlant(params)
        p = self.plant.params
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.action_space = spaces.Box(-p.u_max, p.u_max, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self._steps = 0
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        theta0 = 0.0
        std = float((options or {}).get("theta_std", 0.0))
        if std > 0:
            theta0 = float(self.np_random.normal(0.0, std))
        plant_seed = int(self.np_random.integers(2**31))  # noise stream follows the env's seed
        obs = self.plant.reset(initial_theta=theta0, seed=plant_seed)
        self._steps = 0
        return obs, self._info()

    def step(self, action):
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -self.plant.params.u_max, self.plant.params.u_max))
        obs = self.plant.step(u)
        self._steps += 1
        reward = 0.5 * (1.0 - np.cos(obs[1])) - 0.01 * (self.plant.last_u / self.plant.params.u_max) ** 2
        truncated = self._steps >= self.max_steps
        return obs, float(reward), False, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        s = self.plant.true_state()
        return {"u": self.plant.last_u, "beta": s[1], "theta_true": s[2], "theta_dot": s[5]}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .viz import frame_renderer

        if self._renderer is None:
            self._renderer = frame_renderer(self.plant.model)
        self._renderer.update_scene(self.plant.data, camera="view")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
