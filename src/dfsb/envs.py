"""dfsb's Gymnasium environments, registered by id (cheap: imports neither torch nor MuJoCo).

    dfsb/FurutaWrist-v0   the simulated plant            dfsb.plant.env:FurutaWristEnv
    dfsb/Learned-v0       a learned model, model=PATH    dfsb.learned_env:LearnedEnv

Gymnasium >= 1.0 loads no plugins: ``import dfsb`` registers them (when Gymnasium is imported,
before or after dfsb), as does ``gymnasium.make("dfsb.envs:dfsb/Learned-v0", ...)`` or
``gymnasium.register_envs(dfsb.envs)``. Gymnasium 0.26-0.29 calls :func:`register_envs` itself
at ``import gymnasium`` through the ``gymnasium.envs`` entry point in pyproject.toml.
"""

from __future__ import annotations

__all__ = ["ENV_IDS", "register_envs"]

ENV_IDS = {
    "dfsb/FurutaWrist-v0": "dfsb.plant.env:FurutaWristEnv",
    "dfsb/Learned-v0": "dfsb.learned_env:LearnedEnv",
}


def register_envs() -> None:
    """Register every dfsb environment that Gymnasium does not know yet (idempotent)."""
    from gymnasium.envs.registration import register, registry

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


register_envs()
