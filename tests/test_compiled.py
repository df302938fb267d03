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
from dfsb.control.compiled import CompiledPlanner, _vexp, _vexp32
from dfsb.control.ilqg import _backward_pass
from dfsb.experiments import make_model
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams
from dfsb.tasks.furuta import SwingupSettings, initial_guesses, swingup_costs

P = FurutaParams()
H = 40


def _problem(posterior=None):
    """A 4-lag SP model on 300 windows with its ARX, the swing-up costs, the compiled planner."""
    tr, _ = run_excitation("sin", 6.0, 3)
    model = make_model("sp", 4, tr.dt)
    if posterior is not None:
        model.gp.sp_posterior = posterior
    model.fit([tr], max_points=300, max_iter=15, seed=0)
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    dyn = PlanningDynamics(model, arx)
    rc, tc = swingup_costs(dyn, SwingupSettings(horizon=H, acc_max=80.0), P.dt, P.rate_max, math.pi)
    U = initial_guesses(H, P.dt, P.u_max, P.rate_max, P.pendulum_period)[5]
    return dyn, rc, tc, CompiledPlanner(dyn, rc, tc), U


@pytest.fixture(scope="module")
def problem():
    return _problem()


@pytest.fixture(scope="module")
def problem_joint():
    """The same on the joint SP posterior (session 3's SP, the model this line-search test was
    written on: on the default two-stage posterior of this tiny fit no step of the one-iteration
    replan lowers the cost, so "the replan takes the full step" has no case to check)."""
    return _problem("joint")


def test_vexp_matches_numpy_exp():
    x = np.concatenate([np.linspace(-707.0, 5.0, 100_001), [-800.0, -708.5, 0.0, -1e-300, 1e-300]])
    y = x.copy()
    _vexp(y, y.size, np.empty_like(y))
    ref = np.exp(x)
    ok = x >= -708.0
    assert np.max(np.abs(y[ok] / ref[ok] - 1.0)) < 5e-16
    assert np.all(y[~ok] == 0.0) and np.all(ref[~ok] < 3e-308)   # libm's subnormals


def test_vexp32_matches_numpy_exp():
    x = np.concatenate([np.linspace(-86.9, 10.0, 200_001), [-90.0, -87.5, 0.0]]).astype(np.float32)
    y = x.copy()
    _vexp32(y, y.size, np.empty_like(y))
    ref = np.exp(x.astype(np.float64))
    ok = x >= -87.0
    assert np.max(np.abs(y[ok] / ref[ok] - 1.0)) < 3e-7
    assert np.all(y[~ok] == 0.0)


def test_mixed_precision_is_float64_to_single_rounding(problem):
    """precision="mixed" (float32 RBF cross kernel): GP means within 1e-6 of the float64 ones at
    the scale of the mean, gradients within 1e-5, a plan's cost within 1e-5."""
    dyn, rc, tc, cp, U = problem
    mp = CompiledPlanner(dyn, rc, tc, precision="mixed")
    rng = np.random.default_rng(5)
    X = dyn.simulate(dyn.rest_state(0.4), U)[0][:-1] + 0.05 * rng.standard_normal((H, dyn.n))
    Uk = U + 0.1 * rng.standard_normal(H)
    one = np.empty((2, H, dyn.n))
    for j, planner in enumerate((cp, mp)):
        for k in range(H):
            one[j, k] = planner.rollout(X[k], Uk[k:k + 1])[0][0, 1]
    scale = np.abs(one[0, :, dyn.i_theta] - X[:, dyn.i_theta]).max()
    assert np.abs(one[1] - one[0]).max() <= 1e-6 * scale
    g64, g32 = cp.gradients(X, Uk), mp.gradients(X, Uk)
    assert np.abs(g32 - g64).max() <= 1e-5 * np.abs(g64).max()
    x0 = dyn.rest_state(0.05)
    a, b = (pl.plan(x0, U, -P.u_max, P.u_max, max_iter=8) for pl in (cp, mp))
    assert abs(cp.costs(*cp.rollout(x0, b.U[:, 0]))[0] - a.cost) <= 1e-5 * a.cost
    with pytest.raises(ControlError, match="precision"):
        CompiledPlanner(dyn, rc, tc, precision="half")


@pytest.mark.parametrize("spread", [0.3, 1.0, 3.0])
def test_mixed_gradients_away_from_the_data(problem, spread):
    """Away from the training windows most centres' a_i k_i are tiny (float32 subnormals, flushed
    to 0 below 1e-30 in the mixed gradient): the mixed means and gradients still equal float64's
    to single rounding, and both Jacobians equal central differences of the reference dynamics."""
    dyn, rc, tc, cp, U = problem
    mp = CompiledPlanner(dyn, rc, tc, precision="mixed")
    rng = np.random.default_rng(11)
    X = dyn.simulate(dyn.rest_state(0.4), U)[0][:-1] + spread * rng.standard_normal((H, dyn.n))
    Uk = U + spread * rng.standard_normal(H)
    g64, g32 = cp.gradients(X, Uk), mp.gradients(X, Uk)
    assert np.abs(g32 - g64).max() <= 1e-5 * np.abs(g64).max()
    m64 = np.array([cp.rollout(X[k], Uk[k:k + 1])[0][0, 1, dyn.i_theta] for k in range(H)])
    m32 = np.array([mp.rollout(X[k], Uk[k:k + 1])[0][0, 1, dyn.i_theta] for k in range(H)])
    assert np.abs(m32 - m64).max() <= 1e-6 * max(np.abs(m64 - X[:, dyn.i_theta]).max(), 1e-12) + 1e-12
    # against central differences of the reference dynamics (PlanningDynamics, torch)
    gx, gu = finite_difference_jacobians(dyn, torch.from_numpy(X.copy()), torch.from_numpy(Uk[:, None].copy()))
    for planner, tol in ((cp, 1e-7), (mp, 1e-5)):
        fx, fu = planner.jacobians(X, Uk)
        scale = max(np.abs(gx[:, dyn.i_theta]).max(), 1.0)
        assert np.abs(fx - gx).max() <= tol * scale and np.abs(fu - gu).max() <= tol * scale


def test_search_steps_are_where_the_running_cost_passes_the_cutoff(problem):
    """``search_steps``: a stopped candidate stopped at the first step where its running cost
    (summed from the cost object itself, on the candidate rolled out in full) passes the cutoff
    (the plan's cost, then the cheapest finished candidate's); a finished one took H steps."""
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(0.6)
    X, Uo, Gz = cp.rollout(x0, U, u_min=-P.u_max, u_max=P.u_max, gradients=True)
    c0 = cp.costs(X, Uo)[0]
    k, K, dV, _ = cp.backward(X[0], Uo[0], Gz, -P.u_max, P.u_max, 1e-6)
    rng = np.random.default_rng(3)
    for kk in (k, k + 0.3 * rng.standard_normal(H)):
        alphas = [1.0, 0.5, 0.25, 0.1, 0.01]
        Xf, Uf, full = cp.search(x0, Uo[0], X[0], kk, K, alphas, -P.u_max, P.u_max, np.inf)
        assert np.array_equal(cp.search_steps, np.full(len(alphas), H))
        with torch.no_grad():
            stage = np.stack([rc(torch.from_numpy(Xf[a, :H]), torch.from_numpy(Uf[a][:, None]), 0).numpy()
                              for a in range(len(alphas))])
        cum = np.cumsum(stage, 1)
        _, _, cs = cp.search(x0, Uo[0], X[0], kk, K, alphas, -P.u_max, P.u_max, c0)
        thr, want = c0, []
        for a in range(len(alphas)):
            over = np.nonzero(cum[a] > thr)[0]
            want.append(int(over[0]) if over.size else H)
            if not over.size:
                thr = min(thr, full[a])
        assert cp.search_steps.tolist() == want
        assert np.all(np.isfinite(cs) == (np.asarray(want) == H))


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


def test_simulate_equals_planning_dynamics(problem):
    dyn, _, _, cp, _ = problem
    G = initial_guesses(H, P.dt, P.u_max, P.rate_max, P.pendulum_period)
    x0 = dyn.rest_state(0.3, -0.1)
    assert np.abs(cp.simulate(x0, G) - dyn.simulate(x0, G)).max() < 1e-10


def test_theta_offset_adds_to_every_predicted_step(problem):
    """set_theta_offset(d): each compiled step is the reference step with d added to theta
    (x_{k+1} = f(x_k, u_k) + d e_theta, rollouts and plans alike); 0 gives the model's own back."""
    dyn, _, _, cp, U = problem
    x0 = dyn.rest_state(0.4, 0.05)
    d = 1.7e-3
    ref = [x0]
    for u in U:
        nxt = dyn.step_numpy(ref[-1][None], np.array([[u]]))[0]
        nxt[dyn.i_theta] += d
        ref.append(nxt)
    try:
        cp.set_theta_offset(d)
        X, _ = cp.rollout(x0, U)
        assert np.abs(X[0] - np.array(ref)).max() < 1e-10
        assert np.abs(cp.simulate(x0, U[None])[0] - np.array(ref)).max() < 1e-10
    finally:
        cp.set_theta_offset(0.0)
    assert np.abs(cp.rollout(x0, U)[0][0] - dyn.simulate(x0, U)[0]).max() < 1e-10


def test_stage_offsets_add_to_their_stages_only(problem):
    """set_stage_offsets(D): stage k < len(D) of a rollout adds D[k] to its step's theta, later
    stages none; the line search's candidates and the plans step the same way; empty: none."""
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(0.4, 0.05)
    D = 1e-3 * np.cos(np.arange(H // 2))
    ref = [x0]
    for k, u in enumerate(U):
        nxt = dyn.step_numpy(ref[-1][None], np.array([[u]]))[0]
        nxt[dyn.i_theta] += D[k] if k < len(D) else 0.0
        ref.append(nxt)
    try:
        cp.set_stage_offsets(D)
        X, _ = cp.rollout(x0, U)
        assert np.abs(X[0] - np.array(ref)).max() < 1e-10
        K = np.zeros((H, dyn.n))
        Xs, _, _ = cp.search(x0, U, X[0], np.zeros(H), K, [1.0], -P.u_max, P.u_max)
        assert np.abs(Xs[0] - X[0]).max() < 1e-12
    finally:
        cp.set_stage_offsets(np.zeros(0))
    assert np.abs(cp.rollout(x0, U)[0][0] - dyn.simulate(x0, U)[0]).max() < 1e-10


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


def _task_cost(dyn, rc, risk, first_balance=H // 2):
    from dfsb.control.mpc import MPCSettings, TaskCost
    return TaskCost(dyn, rc, H, first_balance, math.pi, MPCSettings(risk=risk), P.dt)


@pytest.mark.parametrize("risk", [0.0, 0.3])
def test_task_cost_compiled_equals_its_torch_form(problem, risk):
    """Balance stage terms and the GP-variance risk: the compiled costs are TaskCost's torch
    costs, the risk's gradient is central finite differences of the cost, its Hessian the
    Gauss-Newton form of TaskCost.derivatives."""
    dyn, rc, tc, _, U = problem
    task = _task_cost(dyn, rc, risk)
    cp = CompiledPlanner(dyn, task, tc)
    rng = np.random.default_rng(3)
    k, K = 0.3 * rng.standard_normal(H), 0.05 * rng.standard_normal((H, dyn.n))
    x0 = dyn.rest_state(2.9, 0.1)
    X, _ = cp.rollout(x0, U)
    Xc, Uc = cp.rollout(x0, U, X[0], k, K, [1.0, 0.3], -P.u_max, P.u_max)
    ref = trajectory_costs(task, tc, Xc, Uc[..., None])
    assert np.allclose(cp.costs(Xc, Uc), ref, rtol=1e-12)
    if risk == 0:
        assert cp.risk_derivatives(X[0, :-1], U) is None
        return
    Xs, Us = Xc[0, :-1], Uc[0]
    gz, gzz = cp.risk_derivatives(Xs, Us)
    lx, lu, lxx, luu, lux = task.derivatives(Xs, Us[:, None])
    lx0, lu0, lxx0, luu0, lux0 = _task_cost(dyn, rc, 0.0).derivatives(Xs, Us[:, None])
    # TaskCost's derivatives minus those without the risk (at the scale of the penalty terms)
    assert np.abs(gz[:, :dyn.n] - (lx - lx0)).max() <= 1e-12 * np.abs(lx).max()
    assert np.abs(gz[:, dyn.n] - (lu - lu0)[:, 0]).max() <= 1e-12 * np.abs(lu).max()
    assert np.abs(gzz[:, :dyn.n, :dyn.n] - (lxx - lxx0)).max() <= 1e-12 * np.abs(lxx).max()
    assert np.abs(gzz[:, dyn.n, :dyn.n] - (lux - lux0)[:, 0]).max() <= 1e-12 * np.abs(lxx).max()
    from dfsb.control.costs import risk_terms
    eps = 1e-6
    Z = np.concatenate([Xs, Us[:, None]], 1)
    for j in (dyn.i_theta, dyn.i_theta + 1, dyn.i_alpha, dyn.n):
        Zp, Zm = Z.copy(), Z.copy()
        Zp[:, j] += eps
        Zm[:, j] -= eps
        fd = (risk_terms(task.var, risk, Zp[:, :-1], Zp[:, -1]) -
              risk_terms(task.var, risk, Zm[:, :-1], Zm[:, -1])) / (2 * eps)
        assert np.abs(fd - gz[:, j]).max() <= 1e-6 * max(1.0, np.abs(gz[:, j]).max())


@pytest.mark.parametrize("risk,kw", [(0.0, dict(max_iter=1, mu_init=1e-6, alphas=[1.0, 0.5, 0.25, 0.1])),
                                     (0.0, dict(max_iter=5)),
                                     (0.3, dict(max_iter=3, alphas=[1.0, 0.5, 0.2])),
                                     (0.3, dict(max_iter=2, reg="state", line_search="backtracking")),
                                     (0.0, dict(max_iter=5, line_search="backtracking",
                                                alphas=[1.0, 0.5, 0.25, 0.1]))])
def test_task_cost_plan_equals_ilqg(problem, risk, kw):
    """The closed loop's replan cost (TaskCost: penalty + balance stages + risk) planned by the
    compiled planner equals ilqg on the same problem, batched and backtracking line search."""
    dyn, rc, tc, _, U = problem
    task = _task_cost(dyn, rc, risk, first_balance=H // 3)
    cp = CompiledPlanner(dyn, task, tc)
    x0 = dyn.rest_state(2.6, 0.05)
    ref = ilqg(dyn, task, tc, x0, U[:, None], -P.u_max, P.u_max, dynamics_jac=dyn.jacobians, tol=1e-7, **kw)
    got = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, **kw)
    assert got.iterations == ref.iterations and got.message == ref.message
    assert [h["accepted"] for h in got.history] == [h["accepted"] for h in ref.history]
    # the accepted step sizes (a rejected step's reported alpha depends on pruning, below)
    assert ([h["alpha"] for h in got.history if h["accepted"]]
            == [h["alpha"] for h in ref.history if h["accepted"]])
    assert abs(got.cost - ref.cost) <= 1e-8 * abs(ref.cost)
    assert np.abs(got.U - ref.U).max() < 1e-6 and np.abs(got.X - ref.X).max() < 1e-6
    full = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, prune=False, **kw)
    assert [h["alpha"] for h in full.history] == [h["alpha"] for h in ref.history]


@pytest.mark.parametrize("risk", [0.0, 0.3])
def test_pruned_line_search_is_the_same_search(problem, risk):
    """Candidates stopped at the cutoff really cost more than it (rolled out in full here); the
    others' costs are ``costs``; plans with and without pruning are identical."""
    dyn, rc, tc, _, U = problem
    cp = CompiledPlanner(dyn, _task_cost(dyn, rc, risk), tc)
    rng = np.random.default_rng(7)
    x0 = dyn.rest_state(1.0)
    X, Uo = cp.rollout(x0, U, u_min=-P.u_max, u_max=P.u_max)
    alphas = [1.0, 0.5, 0.25, 0.1, 0.01]
    k, K = 0.5 * rng.standard_normal(H), 0.05 * rng.standard_normal((H, dyn.n))
    c0 = cp.costs(X, Uo)[0]
    Xf, Uf = cp.rollout(x0, Uo[0], X[0], k, K, alphas, -P.u_max, P.u_max)
    full = cp.costs(Xf, Uf)
    for cutoff in (c0, float(np.median(full)), np.inf):
        Xc, Uc, cs = cp.search(x0, Uo[0], X[0], k, K, alphas, -P.u_max, P.u_max, cutoff)
        kept = np.isfinite(cs)
        assert np.allclose(cs[kept], full[kept], rtol=1e-12)
        assert np.all(full[~kept] > cutoff)
        assert not kept.any() or np.abs(Xc[kept] - Xf[kept]).max() < 1e-12
        assert kept.all() if cutoff == np.inf else kept[np.argmin(full)] == (full.min() <= cutoff)
    assert (~np.isfinite(cp.search(x0, Uo[0], X[0], k, K, alphas, -P.u_max, P.u_max, c0)[2])).any()
    for kw in (dict(max_iter=6), dict(max_iter=1, mu_init=1e-6, alphas=alphas)):
        a = cp.plan(x0, U, -P.u_max, P.u_max, **kw)
        b = cp.plan(x0, U, -P.u_max, P.u_max, prune=False, **kw)
        assert a.cost == b.cost and np.array_equal(a.U, b.U) and np.array_equal(a.X, b.X)
        assert [h["accepted"] for h in a.history] == [h["accepted"] for h in b.history]


def test_backtracking_takes_the_first_acceptable_step(problem_joint):
    """Backtracking (z_min = 0) takes the first step size that lowers the cost, recomputed here
    from the plan's own gains (none: rejected); the batched search the lowest cost among them."""
    dyn, rc, tc, cp, U = problem_joint
    alphas = [1.0, 0.5, 0.25, 0.1, 0.01]
    rest = dyn.rest_state(0.05)
    pl = cp.plan(rest, U, -P.u_max, P.u_max, max_iter=40)
    shifted = np.concatenate([pl.U[1:, 0], pl.U[-1:, 0]])
    far = dyn.rest_state(2.5)
    cases = [(rest, U), (pl.X[1], shifted),            # a guess; an MPC replan (full step)
             (far, cp.plan(far, U, -P.u_max, P.u_max, max_iter=30).U[:, 0])]
    seen = []
    for x0, Uw in cases:
        b = cp.plan(x0, Uw, -P.u_max, P.u_max, max_iter=1, mu_init=1e-6, alphas=alphas,
                    line_search="backtracking")
        a = cp.plan(x0, Uw, -P.u_max, P.u_max, max_iter=1, mu_init=1e-6, alphas=alphas)
        X0, U0 = cp.rollout(x0, Uw, u_min=-P.u_max, u_max=P.u_max)
        c0 = cp.costs(X0, U0)[0]
        Xc, Uc = cp.rollout(x0, U0[0], X0[0], b.k[:, 0], b.K[:, 0], alphas, -P.u_max, P.u_max)
        c = cp.costs(Xc, Uc)
        first = next((i for i in range(len(alphas)) if c[i] < c0), None)
        seen.append(first)
        assert b.history[0]["accepted"] == (first is not None) == a.history[0]["accepted"]
        if first is None:
            assert b.cost == a.cost == pytest.approx(c0, rel=1e-12)
            continue
        assert b.history[0]["alpha"] == alphas[first]
        assert b.cost == pytest.approx(c[first], rel=1e-12)
        assert a.cost == pytest.approx(c.min(), rel=1e-12) and a.cost <= b.cost
    assert 0 in seen                     # the replan takes the full step
    with pytest.raises(ControlError, match="line_search"):
        cp.plan(rest, U, -P.u_max, P.u_max, line_search="armijo")


@pytest.mark.parametrize("risk,balance", [(0.0, "mpc"), (0.2, "lqr")])
def test_closed_loop_replans_compiled_equal_ilqg(problem, risk, balance):
    """MPCController with every replan compiled (balance stages from step k_up - H on, the risk
    term) sends the set-points that ilqg's replans send, step by step, on a noisy plant."""
    from dfsb.control.mpc import MPCController, MPCSettings, SetpointLimits
    from dfsb.plant.sim import FurutaPlant

    dyn, rc, tc, cp, U = problem
    pl = cp.plan(dyn.rest_state(), U, -P.u_max, P.u_max, max_iter=15)
    sent = {}
    for compiled in (True, False):
        ms = MPCSettings(horizon=12, alphas=(1.0, 0.5, 0.2), budget_ms=None, compiled=compiled,
                         risk=risk, balance=balance, line_search="backtracking" if risk else "batched")
        ctrl = MPCController(dyn, SetpointLimits.from_params(P),
                             lambda tgt: swingup_costs(dyn, SwingupSettings(horizon=H, acc_max=80.0),
                                                       P.dt, P.rate_max, tgt), ms)
        ctrl.start(pl.U[:, 0], pl.X, math.pi, 20)     # arrival at step 20: balance stages from step 8
        plant = FurutaPlant(P, seed=4)
        m = plant.reset(0.0)
        out = []
        for _ in range(30):
            u = ctrl.act(m[1], m[0])
            out.append(u)
            m = plant.step(u)
        sent[compiled] = np.array(out)
        assert ctrl.phases.count("mpc") >= 20
    assert np.abs(sent[True] - sent[False]).max() < 1e-6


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
    with pytest.raises(ControlError, match="PenaltyCost \\(or a TaskCost\\) and a QuadraticTerminalCost"):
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
        "cp.set_stage_offsets(np.full(5, 1e-3))   # shorter than the plan: the later stages have none\n"
        "cp.plan(dyn.rest_state(0.2), U, -P.u_max, P.u_max, max_iter=2)\n"
        "print('in bounds')\n")
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path), OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1] / "src"),
                                           os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "in bounds" in r.stdout, r.stderr[-2000:]


# ------------------------------------------------------------------ anytime iterations


class _IterationClock:
    """A fake clock for ``plan(stop_at=..., clock=...)``: the planner reads it at its start and
    before every iteration after the first, so call j returns the end of iteration j: the sum of
    the first j of ``durations`` (each iteration "takes" its duration)."""

    def __init__(self, durations):
        self.ends = np.concatenate([[0.0], np.cumsum(durations)])
        self.calls = 0

    def __call__(self):
        t = float(self.ends[min(self.calls, len(self.ends) - 1)])
        self.calls += 1
        return t


@settings(max_examples=25, deadline=None)
@given(d=st.floats(1e-4, 5e-3), ratio=st.floats(0.2, 9.5), min_iter=st.integers(1, 3))
def test_anytime_iterations_stop_at_the_budget(problem, d, ratio, min_iter):
    """Iterations of a predictable time d and a budget of ratio x d: exactly the iterations that
    end within it, floor(ratio) (at least min_iter; at most max_iter, or fewer when it converges),
    and the plan is the one of max_iter = that number."""
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(0.05)
    frac = ratio - math.floor(ratio)
    if min(frac, 1 - frac) < 1e-6:       # no ties at an iteration's end
        return
    max_iter = 8
    got = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=max_iter, min_iter=min_iter,
                  stop_at=ratio * d, clock=_IterationClock([d] * (max_iter + 1)))
    ref = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=max_iter)
    want = min(max(math.floor(ratio), min_iter), max_iter)
    if ref.iterations < want:            # converged (or mu ran out) before the budget did
        assert got.iterations == ref.iterations and got.message == ref.message
    else:
        assert got.iterations == want
        if want < max_iter:
            assert got.message == "time budget reached"
    same = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=got.iterations)
    assert got.cost == same.cost and np.array_equal(got.U, same.U)


@settings(max_examples=25, deadline=None)
@given(durations=st.lists(st.floats(1e-4, 5e-3), min_size=9, max_size=9), ratio=st.floats(1.0, 12.0))
def test_anytime_iterations_never_run_late_when_they_get_no_slower(problem, durations, ratio):
    """Iteration times that never grow (the longest so far predicts the next): whenever more
    than the one forced iteration runs, the last one ends by ``stop_at``."""
    dyn, rc, tc, cp, U = problem
    durations = sorted(durations, reverse=True)
    stop = ratio * durations[0]
    got = cp.plan(dyn.rest_state(0.05), U, -P.u_max, P.u_max, tol=1e-7, max_iter=8, stop_at=stop,
                  clock=_IterationClock(durations))
    if got.iterations > 1:
        assert sum(durations[:got.iterations]) <= stop * (1 + 1e-12)


@pytest.mark.parametrize("theta0", [0.05, 1.0, 2.6])
def test_more_iterations_never_cost_more_on_the_model(problem, theta0):
    """From the same start and warm start, n iterations (anytime or fixed) end at a model cost
    no higher than n - 1 (each accepted step lowers it): 8 <= 3 <= 1 <= the warm start."""
    dyn, rc, tc, cp, U = problem
    x0 = dyn.rest_state(theta0)
    X, Uo = cp.rollout(x0, np.clip(U, -P.u_max, P.u_max), u_min=-P.u_max, u_max=P.u_max)
    c = [float(cp.costs(X, Uo)[0])]
    for n in (1, 3, 8):
        c.append(cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=n, alphas=(1.0, 0.5, 0.2)).cost)
    assert all(b <= a * (1 + 1e-12) for a, b in zip(c, c[1:]))
    assert c[-1] < c[0]


def test_mixed_plans_cost_what_float64_plans_cost(problem):
    """``precision="mixed"`` (float32 RBF cross kernel) with 1-10 iterations from five starts:
    its plan, rolled out and costed on the float64 model, costs within 1e-4 of the float64
    plan's (measured: within 3e-6)."""
    dyn, rc, tc, cp, U = problem
    cm = CompiledPlanner(dyn, rc, tc, precision="mixed")
    for theta0 in (0.05, 1.0, 2.0, 2.6, 3.0):
        x0 = dyn.rest_state(theta0)
        for n in (1, 3, 10):
            a = cp.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=n, alphas=(1.0, 0.5, 0.2))
            b = cm.plan(x0, U, -P.u_max, P.u_max, tol=1e-7, max_iter=n, alphas=(1.0, 0.5, 0.2))
            X, Uo = cp.rollout(x0, b.U[:, 0], u_min=-P.u_max, u_max=P.u_max)
            assert abs(float(cp.costs(X, Uo)[0]) - a.cost) <= 1e-4 * abs(a.cost)
