"""bench/held_select.py (the exact SP's stage-2 modes by held-out designs): its one-start-at-a-time
restarts reach the library's own best mode, its PI part is the PI model fitted alone, and its
selection rules pick what they say."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import torch

from dfsb import gp as gpmod
from dfsb.gp import ExactGP
from test_two_stage import data, kernel

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("held_select", ROOT / "bench" / "held_select.py")
hs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(hs)


def joint_sp(X, y):
    """An SP after stage 1 (the physics kernel alone), joint stage 2 not yet fitted."""
    gp = ExactGP(kernel("sp"), center=False)
    gp.sp_posterior = "joint"
    gp.set_data(X, y)
    gp.kernel.init_from_data(gp.X)
    first = gp._fit_physics_first(X, y, 60, 0, 0, None, residual=False)
    return gp, first


def test_per_start_reaches_the_library_restarts_best_mode():
    X, y = data(80)
    gp, first = joint_sp(X, y)
    state = {k: v.clone() for k, v in gp.state_dict().items()}
    library = gp._train(first, 60, 2, 0, None)
    best = gp._vector()
    gp.load_state_dict(state)
    ends = []
    original, run = hs.per_start(ends)
    gpmod.lbfgs_restarts = run
    try:
        mine = gp._train(first, 60, 2, 0, None)
    finally:
        gpmod.lbfgs_restarts = original
    assert len(ends) == 3
    assert math.isclose(mine.nll, library.nll, rel_tol=1e-9, abs_tol=1e-12)
    np.testing.assert_allclose(gp._vector(), best, atol=1e-9)


def test_physics_part_predicts_as_the_pi_model_fitted_alone():
    X, y = data(80)
    gp, _first = joint_sp(X, y)
    pi = hs.physics_part(gp, float(gp.log_noise.detach()))
    alone = ExactGP(kernel("pi"), center=False)
    alone.fit(X, y, max_iter=60)
    Xs = torch.as_tensor(np.random.default_rng(5).uniform(-1.5, 1.5, size=(30, 8)))
    for a, b in zip(pi.predict(Xs), alone.predict(Xs)):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-6, atol=1e-9)


def test_rules_pick_by_the_held_out_geometric_mean_and_guard_against_pi():
    pi = {"held_out": {"recording": 1.0, "edge": 1.0}, "nrmse": 0.5}

    def mode(post, start, loss, ratio, rec, edge, nrmse):
        return {"posterior": post, "start": start, "loss": loss, "noise_ratio": ratio,
                "held_out": {"recording": rec, "edge": edge}, "nrmse": nrmse}
    modes = [mode("joint", 0, -2.0, 10.0, 0.9, 1.03, 0.1),    # best likelihood, edge 3 % behind PI
             mode("joint", 1, -1.0, 1.5, 0.8, 0.9, 0.2),      # geometric mean 0.849
             mode("residual", 0, -1.5, 1.5, 0.6, 1.1, 0.3),   # 0.812: least, but edge 10 % behind
             mode("residual", 1, -1.2, 1.5, 0.95, 0.95, 0.4)]
    picks = hs.rules({"modes": modes, "pi": pi})
    assert picks["L"]["nrmse"] == 0.1 and picks["B"]["nrmse"] == 0.1   # joint (ratio >= 2)
    assert picks["A"]["posterior"] == "pi"                              # 1.03 > GUARD_TOLERANCE
    assert picks["H"]["posterior"] == "pi"                              # residual/0, guarded
    assert picks["Ha"]["nrmse"] == 0.2                                  # joint/1
