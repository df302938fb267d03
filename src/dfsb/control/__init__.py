"""Trajectory optimisation and model-predictive control on learned models.

One package, one room per concept (docs/architecture.md):

* ``ilqg.py``: box-constrained iLQG (Tassa 2014), its batched rollout and dynamics Jacobians;
* ``boxqp.py``: the projected-Newton box QP of its backward pass;
* ``costs.py``: quadratic, penalty (hinge) and terminal costs with exact derivatives;
* ``dynamics.py``: a learned forward model plus its ARX model as planning dynamics on histories;
* ``estimate.py``: an extended Kalman filter, on the history state of those dynamics.

Tasks (the swing-up, ...) are settings and cost terms on top, in ``dfsb.tasks``.
"""

from .boxqp import BoxQPResult, boxqp
from .costs import (PenaltyCost, QuadraticCost, QuadraticTerminalCost, running_cost_derivatives,
                    terminal_cost_derivatives, trajectory_costs)
from .dynamics import PlanningDynamics, finite_difference_jacobians, wrap_angle
from .ilqg import ControlError, ILQGResult, dynamics_jacobians, ilqg, rollout

__all__ = [
    "BoxQPResult",
    "ControlError",
    "ILQGResult",
    "PenaltyCost",
    "PlanningDynamics",
    "QuadraticCost",
    "QuadraticTerminalCost",
    "boxqp",
    "dynamics_jacobians",
    "finite_difference_jacobians",
    "ilqg",
    "rollout",
    "running_cost_derivatives",
    "terminal_cost_derivatives",
    "trajectory_costs",
    "wrap_angle",
]
