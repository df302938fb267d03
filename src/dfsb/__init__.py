"""dfsb: derivative-free semiparametric Bayesian models of robot dynamics from positions only."""

__version__ = "0.1.0"

_EXPORTS = {
    "Trajectory": "data", "WindowSpec": "data", "load_trajectory": "data",
    "save_trajectory": "data", "make_windows": "data",
    "PhysicalModel": "physics", "build_kernel": "physics",
    "ExactGP": "gp", "DynamicsModel": "model", "rollout": "rollout", "ARXModel": "arx",
}


def __getattr__(name):  # lazy, so that `dfsb --help` does not import torch
    if name in _EXPORTS:
        import importlib
        return getattr(importlib.import_module(f"dfsb.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'dfsb' has no attribute {name!r}")


def _register_envs_with_gymnasium() -> None:
    """``gymnasium.make("dfsb/...")`` after ``import dfsb``, without importing Gymnasium here
    (0.3 s, 4x ``dfsb --help``): registered now if Gymnasium is loaded, else right after its
    import (a one-shot import hook). Gymnasium >= 1.0 has no plugin loading (dfsb.envs)."""
    import sys

    if "gymnasium" in sys.modules:
        import dfsb.envs  # noqa: F401  (registers on import)
        return

    import importlib.abc
    import importlib.util

    class _AfterGymnasium(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "gymnasium":
                return None
            sys.meta_path.remove(self)
            spec = importlib.util.find_spec(name)
            loader = getattr(spec, "loader", None)
            if loader is None or not hasattr(loader, "exec_module"):
                return spec
            run = loader.exec_module

            def exec_module(module):
                run(module)
                try:
                    import dfsb.envs  # noqa: F401
                except Exception as exc:  # never break gymnasium's import
                    import warnings
                    warnings.warn(f"dfsb could not register its Gymnasium environments: {exc}")

            loader.exec_module = exec_module
            return spec

    sys.meta_path.insert(0, _AfterGymnasium())


_register_envs_with_gymnasium()
