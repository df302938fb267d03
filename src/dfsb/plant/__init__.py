"""The simulated Furuta pendulum on a robot wrist (Appendix 5 of the paper).

``FurutaParams`` (parameters), ``FurutaPlant`` (MuJoCo simulation at 140 Hz), the analytic
reference (``dfsb.plant.analytic``), the excitations D_sin / D_trw and ``standard_datasets``,
``simulate_command`` (``dfsb simulate``) and the Gymnasium environment ``dfsb/FurutaWrist-v0``
(registered on import, as by ``import dfsb``). Importing it first picks a headless OpenGL
backend for MuJoCo's renderer where there is no display (``dfsb.plant.gl``). See docs/plant.md.
"""

from .gl import choose_backend as _choose_gl

_choose_gl()  # before any module below imports mujoco

from .commands import simulate_command
from .env import ENV_ID, FurutaWristEnv
from .excitation import DURATIONS, excitation, passes_over_top, standard_datasets
from .params import FurutaParams
from .sim import FurutaPlant, SimResult, limit_setpoints

__all__ = [
    "DURATIONS",
    "ENV_ID",
    "FurutaParams",
    "FurutaPlant",
    "FurutaWristEnv",
    "SimResult",
    "excitation",
    "limit_setpoints",
    "passes_over_top",
    "simulate_command",
    "standard_datasets",
]

