"""The compiled planner (dfsb.control.compiled) against the reference implementation it
replaces: PlanningDynamics' numpy/torch step, its exact Jacobians and central finite
differences, ilqg's backward pass and iterations, and numpy's exp."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from dfsb.arx import ARXModel
from dfsb.control import (ControlError, PlanningDynamics, QuadraticCost, finite_difference_jacobians,
                          ilqg, rollout, trajectory_costs)
from dfsb.control.compiled import CompiledPlanner, _vexp
from dfsb.control.ilqg import _backward_pass
from dfsb.experiments import make_model
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams
from dfsb.tasks.furuta import SwingupSettings, initial_guesses, swingup_costs

P = FurutaParams()
H = 40


@pytest.fixture(scope="module")
def problem():
    """A 4-lag SP model on 300 windows with its ARX, the swing-up costs, the compiled planner."""
    tr, _ = run_excitation("sin", 6.0, 3)
    model = make_model("sp", 4, tr.dt)
    model.fit([tr], max_points=300, max_iter=15, seed=0)
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    dyn = PlanningDynamics(model, arx)
    rc, tc = swingup_costs(dyn, SwingupSettings(horizon=H, acc_max=80.0), P.dt, P.rate_max, math.pi)
    U = initial_guesses(H, P.dt, P.u_max, P.rate_max, P.pendulum_period)[5]
    return dyn, rc, tc, CompiledPlanner(dyn, rc, tc), U


def test_vexp_matches_numpy_exp():
    x = np.concatenate([np.linspace(-707.0, 5.0, 100_001), [-800.0, -708.5, 0.0, -1e-300, 1e-300]])
    y = x.copy()
    _vexp(y, y.size, np.empty_like(y))
    ref = np.exp(x)
    ok = x >= -708.0
    assert np.max(np.abs(y[ok] / ref[ok] - 1.0)) < 5e-16
    assert np.all(y[~ok] == 0.0) and np.all(ref[~ok] < 3e-308)   # libm's subnormals


@pytest.mark.parametrize("theta0", [0.1, 3.0 + 4 * math.pi])
def test_rollout_equals_the_reference_step(problem, theta0):
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(theta0, 0.05)
    X, Uo = cp.rollout(x0, U)
    assert np.abs(X[0] - dyn.simulate(x0, U)[0]).max() < 1e-10
    # closed-loop candidates of ilqg's line search, several step sizes, a box that clamps
    rng = np.random.default_rng(1)
    k, K = 0.3 * rng.standard_normal(H), 0.05 * rng.standard_normal((H, dyn.n))
    Xbar = X[0] + 0.01 * rng.standard_normal(X[0].shape)
    alphas = [1.0, 0.5, 0.1]
    Xc, Uc = cp.rollout(x0, U, Xbar, k, K, alphas, -0.6, 0.6)
    args = (U[:, None], Xbar, k[:, None], K[:, None, :], alphas, np.full((H, 1), -0.6),
            np.full((H, 1), 0.6))
    with torch.no_grad():
        Xr, Ur = rollout(dyn, x0, *args)
        # the reference's own rounding sensitivity: these random-gain closed loops can amplify
        # an ulp of x0 to 3e-7 over 40 steps (measured on the MAP-II model, theta0 = 15.6)
        Xp, _ = rollout(dyn, x0 * (1.0 + 1e-15), *args)
    tol = max(1e-10, 10.0 * float(np.abs(Xp - Xr).max()))
    assert np.abs(Xc - Xr).max() < tol and np.abs(Uc - Ur[..., 0]).max() < max(1e-12, tol)
    assert (np.abs(Uc) <= 0.6).all() and (np.abs(Uc) == 0.6).any()
    # costs as trajectory_costs, on the same trajectories (the rollouts differ by rounding)
    assert np.allclose(cp.costs(Xr, Ur[..., 0]), trajectory_costs(rc, tc, Xr, Ur), rtol=1e-12)


def test_jacobians_equal_finite_differences_and_the_exact_ones(problem):
    dyn, _, _, cp, U = problem
    X = dyn.simulate(dyn.rest_state(0.2), U)[0][:-1]
    fx, fu = cp.jacobians(X, U)
    Xt, Ut = torch.from_numpy(X.copy()), torch.from_numpy(U[:, None].copy())
    gx, gu = finite_difference_jacobians(dyn, Xt, Ut)
    assert np.abs(fx - gx).max() < 1e-7 and np.abs(fu - gu).max() < 1e-7
    ex, eu = dyn.jacobians(Xt, Ut)
    assert np.abs(fx - ex).max() < 1e-12 and np.abs(fu - eu).max() < 1e-12
    # the fused rollout returns the same gradients along its own trajectory
    Xr, _, Gz = cp.rollout(dyn.rest_state(0.2), U, gradients=True)
    fx2, _ = cp.jacobians(Xr[0, :-1], U)
    assert np.abs(Gz[:, :dyn.n] - (fx2 - dyn.A)[:, dyn.i_theta]).max() < 1e-14


@pytest.mark.parametrize("reg", ["control", "state"])
def test_backward_pass_equals_ilqg(problem, reg):
    dyn, rc, tc, cp, U = problem
    X = dyn.simulate(dyn.rest_state(0.1), U)[0]
    fx, fu = cp.jacobians(X[:-1], U)
    lx, lu, lxx, luu, lux = rc.derivatives(X[:-1], U[:, None])
    lz = np.concatenate([lx, lu], 1)
    lzz = np.concatenate([np.concatenate([lxx, np.swapaxes(lux, 1, 2)], 2), np.concatenate([lux, luu], 2)], 1)
    vx, vxx = tc.derivatives(X[-1])
    lo, hi = np.full((H, 1), -P.u_max), np.full((H, 1), P.u_max)
    ref = _backward_pass(np.concatenate([fx, fu], 2), lz, lzz, vx, vxx, U[:, None], lo, hi, 1e-3, reg)
    got = cp.backward(X, U, cp.gradients(X[:-1], U), -P.u_max, P.u_max, 1e-3, reg)
    assert ref is not None and got is not None
    # rounding differs (structured F'VF): compare at the scale of each array
    assert np.abs(got[0] - ref[0][:, 0]).max() <= 1e-8 * np.abs(ref[0]).max()
    assert np.abs(got[1] - ref[1][:, 0]).max() <= 1e-8 * np.abs(ref[1]).max()
    assert np.allclose(got[2], ref[2], rtol=1e-8) and got[3] == ref[3]


@pytest.mark.parametrize("kw", [dict(max_iter=1, mu_init=1e-6, alphas=[1.0, 0.5, 0.25, 0.1]),
                                dict(max_iter=6), dict(max_iter=4, reg="state")])
def test_plan_equals_ilqg(problem, kw):
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(0.05)
    ref = ilqg(dyn, rc, tc, x0, U[:, None], -P.u_max, P.u_max, dynamics_jac=dyn.jacobians, tol=1e-7, **kw)
    got = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, **kw)
    assert got.iterations == ref.iterations and got.message == ref.message
    assert abs(got.cost - ref.cost) <= 1e-8 * abs(ref.cost)
    assert np.abs(got.U - ref.U).max() < 1e-6 and np.abs(got.X - ref.X).max() < 1e-6
    assert [h["accepted"] for h in got.history] == [h["accepted"] for h in ref.history]


@settings(max_examples=15, deadline=None)
@given(lo=st.floats(-1.0, 0.2), width=st.floats(0.0, 1.2), seed=st.integers(0, 10_000))
def test_planned_setpoints_stay_in_the_box(problem, lo, width, seed):
    dyn, _, _, cp, _ = problem
    rng = np.random.default_rng(seed)
    hi = lo + width
    lo_k = lo + 0.1 * rng.random(H) * width        # a per-step box inside [lo, hi]
    U0 = rng.uniform(-2.0, 2.0, H)
    r = cp.plan(dyn.rest_state(rng.uniform(-1, 1)), U0, lo_k, hi, max_iter=2)
    assert np.all(r.U[:, 0] >= lo_k) and np.all(r.U[:, 0] <= hi)


def test_wrong_costs_are_one_clear_error(problem):
    dyn, rc, _, cp, _ = problem
    with pytest.raises(ControlError, match="PenaltyCost and a QuadraticTerminalCost"):
        cp.set_costs(QuadraticCost(np.eye(dyn.n), np.eye(1)), rc)
    with pytest.raises(ControlError, match="PlanningDynamics"):
        CompiledPlanner(PlanningDynamics(dyn.model, dyn.arx, fast=False), rc, None)


def test_sparse_model_plans_through_the_same_kernels(problem):
    """A sparse SP model (dfsb.sparse: RBF centres = inducing windows) compiles the same way."""
    from dfsb.experiments import furuta_physics, furuta_spec
    from dfsb.model import DynamicsModel

    dyn, rc, tc, _, U = problem
    tr, _ = run_excitation("sin", 6.0, 3)
    sm = DynamicsModel.create("sp", furuta_spec(4), tr.dt, physics=furuta_physics(),
                              r_kind="structured", periodic=("theta",), sparse=25)
    sm.fit([tr], max_points=300, max_iter=10, seed=0)
    sdyn = PlanningDynamics(sm, dyn.arx)
    cp = CompiledPlanner(sdyn, rc, tc)
    assert cp.centres == 25
    x0 = sdyn.rest_state(0.3)
    X, _ = cp.rollout(x0, U)
    assert np.abs(X[0] - sdyn.simulate(x0, U)[0]).max() < 1e-10
    Xt, Ut = torch.from_numpy(X[0, :-1].copy()), torch.from_numpy(U[:, None].copy())
    gx, _ = finite_difference_jacobians(sdyn, Xt, Ut)
    assert np.abs(cp.jacobians(X[0, :-1], U)[0] - gx).max() < 1e-7


def test_kernels_stay_in_bounds(tmp_path):
    """The kernels run without bounds checks; a child process with numba's checks on plans the
    same problem (an out-of-bounds write would corrupt memory silently otherwise)."""
    import os
    import subprocess
    import sys

    code = (
        "import math, numpy as np\n"
        "from dfsb.arx import ARXModel\n"
        "from dfsb.control import PlanningDynamics\n"
        "from dfsb.control.compiled import CompiledPlanner\n"
        "from dfsb.experiments import make_model\n"
        "from dfsb.plant.excitation import run_excitation\n"
        "from dfsb.plant.params import FurutaParams\n"
        "from dfsb.tasks.furuta import SwingupSettings, swingup_costs\n"
        "P = FurutaParams()\n"
        "tr, _ = run_excitation('sin', 3.0, 3)\n"
        "model = make_model('sp', 4, tr.dt)\n"
        "model.fit([tr], max_points=80, max_iter=3, seed=0)\n"
        "dyn = PlanningDynamics(model, ARXModel.fit([tr], 'alpha', 'u', na=2, nb=3))\n"
        "rc, tc = swingup_costs(dyn, SwingupSettings(horizon=8, acc_max=80.0), P.dt, P.rate_max, math.pi)\n"
        "cp = CompiledPlanner(dyn, rc, tc)\n"
        "U = 0.3 * np.sin(np.arange(8.0))\n"
        "for reg in ('control', 'state'):\n"
        "    cp.plan(dyn.rest_state(0.2), U, -P.u_max, P.u_max, max_iter=2, reg=reg)\n"
        "print('in bounds')\n")
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path), OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1] / "src"),
                                           os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "in bounds" in r.stdout, r.stderr[-2000:]
