"""dfsb learn (dfsb.learn) and its receding-horizon MPC (dfsb.control.mpc) on tiny budgets.

Outside facts: torch autograd for the MPC cost's derivatives, the closed-loop spectral radius
for the LQR, MuJoCo's own joint velocity for the kick, the plant's limiter and the limits'
definition (hypothesis) for the set-points.
"""

import json
from dataclasses import replace
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

import dfsb.plant  # noqa: F401  (registers the env)
from dfsb.arx import ARXModel
from dfsb.cli import main
from dfsb.control.costs import _grad_hess_rows
from dfsb.experiments import make_model
from dfsb.errors import DfsbError
from dfsb.learn import LearnSettings, _task_costs, excitation_setpoints, kick, learn
from dfsb.control import PlanningDynamics
from dfsb.control.mpc import (Balance, BalanceQP, MPCController, MPCSettings, SetpointLimits, TaskCost,
                              balance_candidates, lqr_terms, lqr_upright, nearest_upright,
                              upright_errors)
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams
from dfsb.tasks.furuta import SwingupSettings, plan_swingup, swingup_costs

P = FurutaParams()
LIM = SetpointLimits.from_params(P)
TINY_SWING = SwingupSettings(horizon=30, tail=5, max_iter=3, starts=1)


@pytest.fixture(scope="module")
def tiny():
    tr, _ = run_excitation("sin", 6.0, 3)
    model = make_model("sp", 4, tr.dt)
    model.fit([tr], max_points=250, max_iter=12, seed=0)
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    return PlanningDynamics(model, arx)


def _controller(dyn, **kw):
    ms = MPCSettings(**{"horizon": 8, "alphas": (1.0, 0.5), **kw})
    ctrl = MPCController(dyn, LIM, lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt), ms,
                         balance_dyn=balance_candidates(dyn)["physics"])
    H = 20
    U = 0.3 * np.sin(np.arange(H) * 0.2)
    X = dyn.simulate(dyn.rest_state(), U)[0]
    ctrl.start(U, X, math.pi, H)
    return ctrl


# ------------------------------------------------------------------ limits


@settings(max_examples=300, deadline=None)
@given(u=st.floats(allow_nan=True, allow_infinity=True, width=64),
       prev=st.floats(-P.u_max, P.u_max))
def test_clamp_stays_in_box_and_rate(u, prev):
    out = LIM.clamp(u, prev)
    assert abs(out) <= P.u_max
    assert abs(out - prev) <= P.rate_max * P.dt * (1 + 1e-12)
    assert not LIM.violates(out, prev)


def test_clamp_matches_the_plant_limiter():
    from dfsb.plant.sim import limit_setpoints
    rng = np.random.default_rng(0)
    req = rng.normal(0, 1.5, 200)
    ours, prev = [], 0.0
    for r in req:
        prev = LIM.clamp(r, prev)
        ours.append(prev)
    np.testing.assert_allclose(ours, limit_setpoints(req, P), atol=1e-15)


measurement = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                        st.floats(-50, 50), st.just(math.pi))


def _play_measurements(ctrl, meas, stale):
    """``ctrl.act`` on the readings ``meas``, each repeated ``stale`` times more (a dropout: the
    same reading again); every set-point in the box and within one rate step of the last."""
    prev, last = 0.0, (0.0, 0.0)
    for (th, al), rep in zip(meas, stale * (len(meas) // len(stale) + 1)):
        for _ in range(rep + 1):        # a dropout: the same reading again
            u = ctrl.act(th if rep == 0 else last[0], al if rep == 0 else last[1])
            assert abs(u) <= P.u_max
            assert abs(u - prev) <= P.rate_max * P.dt * (1 + 1e-12)
            prev = u
        last = (th, al)
    assert ctrl.violations == 0


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(meas=st.lists(st.tuples(measurement, measurement), min_size=1, max_size=25),
       stale=st.lists(st.integers(0, 4), min_size=1, max_size=25),
       balance=st.sampled_from(["mpc", "basin", "angle"]), terminal_lqr=st.sampled_from([0.0, 1.0]),
       window_lqr=st.sampled_from([0.0, 1.0]), switch_jump=st.sampled_from([0.0, 1.0]))
def test_setpoints_never_leave_the_limits(tiny, meas, stale, balance, terminal_lqr, window_lqr, switch_jump):
    """Whatever the measurements (noise, garbage, NaN, dropouts that repeat a stale reading
    for a few steps), every set-point is in the box and within one rate step of the last
    (the MPC alone, or with the LQR switched in by its basin or by the angle; with or without
    the LQR's cost-to-go in the replans' terminal cost or on their basin-window stage; with
    catches deferred for their jump)."""
    kw = {"balance": "mpc"} if balance == "mpc" else {"balance": "lqr", "switch": balance}
    kw["terminal_lqr"] = terminal_lqr
    kw["window_lqr"] = window_lqr
    kw["switch_jump"] = switch_jump
    ctrl = _controller(tiny, budget_ms=None, **kw)
    assert (ctrl._bal is None) == (balance == "mpc")
    _play_measurements(ctrl, meas, stale)


def _grey(dyn):
    """A grey-box balance (``MPCSettings.grey_balance``) on ``dyn``'s alpha rows with the plant
    config's values (``greybox.plant_values``: no fit, fast)."""
    from dfsb.tasks import furuta_greybox as greybox
    from dfsb.control.estimate import encoder_variance

    p = greybox.plant_values(P)
    m = greybox.GreyModel(p, dyn, P.dt)
    V = encoder_variance(P)
    return greybox.GreyBalance(p, m, m.lqr(MPCSettings(), P.dt), greybox.process_noise(1e-3, V, P.dt), V, P.dt)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(meas=st.lists(st.tuples(measurement, measurement), min_size=1, max_size=25),
       stale=st.lists(st.integers(0, 4), min_size=1, max_size=25), switch=st.sampled_from(["basin", "angle"]))
def test_grey_balance_setpoints_never_leave_the_limits(tiny, meas, stale, switch):
    """grey_balance: whatever the measurements (garbage, NaN, stale repeats), every set-point is
    in the box and within one rate step of the last."""
    ctrl = _controller(tiny, budget_ms=None, switch=switch, grey_balance=True)
    ctrl.grey = _grey(tiny)
    ctrl.start(ctrl.U, ctrl.X, math.pi, 20)
    _play_measurements(ctrl, meas, stale)


def test_grey_balance_takes_over_at_upright_and_holds_the_plant(tiny):
    """grey_balance on MuJoCo's plant from upright + 0.05 rad: the basin check switches at once,
    the set-points are the grey box's (clamped), and the pendulum stays within 0.1 rad for 2 s."""
    from dfsb.plant.sim import FurutaPlant

    plant = FurutaPlant(P, seed=3)
    obs = plant.reset(initial_theta=math.pi + 0.05)
    ctrl = _controller(tiny, budget_ms=None, grey_balance=True)
    ctrl.grey = _grey(tiny)
    ctrl.start(ctrl.U, ctrl.X, math.pi, 20)
    worst = 0.0
    for k in range(280):
        u = ctrl.act(float(obs[1]), float(obs[0]))
        obs = plant.step(u)
        worst = max(worst, abs(plant.true_state()[2] - math.pi))
    assert set(ctrl.phases) == {"lqr"} and ctrl.grey.ms
    assert worst < 0.1


def test_lqr_takes_over_at_upright_rest_and_stays_in_the_limits(tiny):
    """Measured at upright rest from the start: the basin check switches to the LQR at once."""
    ctrl = _controller(tiny, budget_ms=None)
    prev = 0.0
    for k in range(30):
        u = ctrl.act(math.pi + 0.01 * math.sin(k), 0.0)
        assert abs(u) <= P.u_max and abs(u - prev) <= P.rate_max * P.dt * (1 + 1e-12)
        prev = u
    assert ctrl.phases[0] == "lqr" and set(ctrl.phases) == {"lqr"}
    assert ctrl.switches[0][0] == 0 and ctrl.basin_ms
    # the recorded jump: the LQR's first set-point from the last sent (0), in rate steps
    step = P.rate_max * P.dt
    x0 = tiny.state_from_history([math.pi], [0.0], [])
    assert ctrl.switches[0][3] * step == pytest.approx(ctrl._bal.u(x0, math.pi), rel=1e-9, abs=1e-12)
    assert ctrl.sent[0] == pytest.approx(np.clip(ctrl.switches[0][3], -1, 1) * step, rel=1e-9, abs=1e-12)


# ------------------------------------------------------------------ MPC pieces


@pytest.mark.parametrize("risk", [0.0, 0.05])
def test_task_cost_derivatives_match_autograd(tiny, risk):
    dyn = tiny
    s = MPCSettings(risk=risk)
    rc, _ = swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, math.pi)
    H = 12
    cost = TaskCost(dyn, rc, H, 5, math.pi, s, P.dt)
    rng = np.random.default_rng(1)
    U = rng.normal(0, 0.4, (H, 1))
    X = dyn.simulate(dyn.rest_state(theta=2.5), U[:, 0])[0][:H] + rng.normal(0, 0.01, (H, dyn.n))
    lx, lu, lxx, luu, lux = cost.derivatives(X, U)
    n = dyn.n
    K = torch.arange(H)
    grad, hess = _grad_hess_rows(lambda z: cost(z[:, :n], z[:, n:], K),
                                 torch.from_numpy(np.concatenate([X, U], 1)))
    grad, hess = grad.detach().numpy(), hess.detach().numpy()
    np.testing.assert_allclose(lx, grad[:, :n], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lu, grad[:, n:], rtol=1e-6, atol=1e-8)
    if risk == 0:   # exact Hessian; with the risk term it is Gauss-Newton (PSD), not exact
        np.testing.assert_allclose(lxx, hess[:, :n, :n], rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(luu, hess[:, n:, n:], rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(lux, hess[:, n:, :n], rtol=1e-6, atol=1e-8)
    else:
        extra = lxx - TaskCost(dyn, rc, H, 5, math.pi, MPCSettings(), P.dt).derivatives(X, U)[2]
        assert np.linalg.eigvalsh(extra).min() > -1e-9


def test_risk_term_is_larger_off_the_data(tiny):
    """The variance term is small on training windows and large far from them."""
    dyn = tiny
    cost = TaskCost(dyn, PenaltyFree(dyn.n), 1, 1, math.pi, MPCSettings(risk=1.0), P.dt)
    on = dyn.rest_state(theta=0.0)[None]          # at rest hanging: in the data
    off = dyn.rest_state(theta=1.5)[None]         # the wrist at 42 rad/s: never in the data
    sl = dyn.slices["alpha"]
    off[0, sl] = 0.3 * np.arange(sl.stop - sl.start)
    u = torch.zeros(1, 1, dtype=torch.float64)
    with torch.no_grad():
        v_on = float(cost.var(torch.from_numpy(on), u))
        v_off = float(cost.var(torch.from_numpy(off), u))
    assert v_off > 10 * v_on


class PenaltyFree:
    """A zero running cost with PenaltyCost's interface."""

    def __init__(self, n):
        self.n = n

    def __call__(self, x, u, k):
        return x[:, 0] * 0.0

    def derivatives(self, X, U):
        H, n = X.shape
        return (np.zeros((H, n)), np.zeros((H, 1)), np.zeros((H, n, n)), np.zeros((H, 1, 1)),
                np.zeros((H, 1, n)))


def test_lqr_stabilises_the_linearised_model(tiny):
    dyn = tiny
    K, xs = lqr_upright(dyn, math.pi, MPCSettings(), P.dt)
    fx, fu = dyn.jacobians(torch.from_numpy(xs[None]), torch.zeros(1, 1, dtype=torch.float64))
    rho = np.abs(np.linalg.eigvals(fx[0] - fu[0] @ K)).max()
    assert rho < 1.0
    assert nearest_upright(0.1 + 3 * math.pi) == pytest.approx(3 * math.pi)
    assert nearest_upright(-2.9) == pytest.approx(-math.pi)


def test_physics_candidate_is_the_physics_part_conditioned_alone(tiny):
    """The balance LQR's "physics" linearisation is the SP's physics kernel conditioned alone on
    the SP's data (the PI model inside it): ExactGP.predict of that kernel, noise and data."""
    from dfsb.gp import ExactGP

    dyn = tiny
    cands = balance_candidates(dyn)
    assert set(cands) == {"model", "physics"}
    gp = dyn.model.gp
    # a two-stage SP's physics stage has its own noise (ExactGP.physics_log_noise)
    s2 = float(gp.physics_log_noise.exp()) if gp.two_stage else gp.noise_var
    ref = ExactGP(gp.kernel.physics, noise_var=s2, center=gp.center)
    ref.set_data(gp.X, gp.y * gp.y_scale + gp.y_mean)
    rng = np.random.default_rng(0)
    X = dyn.rest_state(theta=math.pi)[None] + 0.3 * rng.standard_normal((6, dyn.n))
    u = torch.from_numpy(0.2 * rng.standard_normal((6, 1)))
    Z = dyn.model.prepare(dyn.window(torch.from_numpy(X), u))
    want, _ = ref.predict(Z, with_var=False)
    got = cands["physics"].delta_theta(torch.from_numpy(X), u).detach().numpy()
    assert got == pytest.approx(want.numpy(), rel=1e-6, abs=1e-9)
    full, _ = gp.predict(Z, with_var=False)
    assert np.abs(got - full.numpy()).max() > 0          # a different posterior than the SP's
    tr, _ = run_excitation("sin", 3.0, 5)
    w = dyn.model.windows([tr])
    errs = upright_errors(cands, w.X, w.y, tol=4.0)      # hanging data: every window counts
    assert set(errs) == {"model", "physics"} and all(v > 0 for v in errs.values())
    assert upright_errors(cands, w.X[:5], w.y[:5]) == {"model": None, "physics": None}


def test_basin_check_catches_at_rest_upright_and_not_when_falling_fast(tiny):
    """The basin of the LQR on the SP model's physics part (what dfsb learn balances with)."""
    d = balance_candidates(tiny)["physics"]
    b = Balance(d, math.pi, MPCSettings(), LIM)
    rho = np.abs(np.linalg.eigvals(b.A - np.outer(b.B, b.K))).max()
    assert rho < 1.0
    up = d.rest_state(theta=math.pi)
    assert b.catches(up, 0.0, math.pi)
    assert b.catches(d.rest_state(theta=3 * math.pi), 0.0, 3 * math.pi)   # any upright
    assert b.catches(d.rest_state(theta=math.pi + 0.05), 0.0, math.pi)
    assert not b.catches(d.rest_state(theta=0.0), 0.0, math.pi)          # hanging
    fast = up.copy()
    fast[d.slices["theta"]] += 40.0 * P.dt * np.arange(fast[d.slices["theta"]].size)  # 40 rad/s
    assert not b.catches(fast, 0.0, math.pi)


def test_basin_box_refuses_catches_whose_simulated_setpoint_reaches_it(tiny):
    """basin_box < 1: the catch is refused when the simulated LQR set-point reaches that fraction
    of u_max; the same catch is accepted with a box fraction above the simulation's largest |u|."""
    d = balance_candidates(tiny)["physics"]
    x = d.rest_state(theta=math.pi + 0.15)
    b = Balance(d, math.pi, MPCSettings(), LIM)
    assert b.catches(x, 0.0, math.pi)
    z, u, umax = x - b.xs, 0.0, 0.0                        # the check's own simulation, |u| largest
    for _ in range(MPCSettings().basin_steps):
        v = float(-(b.K @ z)[0])
        u = min(max(u + min(max(v - u, -LIM.rate_max * LIM.dt), LIM.rate_max * LIM.dt), -LIM.u_max), LIM.u_max)
        umax = max(umax, abs(u))
        z = b.c + b.A @ z + b.B * u
    assert 0 < umax < LIM.u_max
    frac = umax / LIM.u_max
    assert not Balance(d, math.pi, MPCSettings(basin_box=0.9 * frac), LIM).catches(x, 0.0, math.pi)
    assert Balance(d, math.pi, MPCSettings(basin_box=min(1.0, 1.1 * frac)), LIM).catches(x, 0.0, math.pi)
    with pytest.raises(DfsbError):
        MPCSettings(basin_box=0.0)


def _upright_state(d, th0, rate, alpha, u_past):
    """A state near upright: theta = pi + th0 moving at ``rate`` rad/s (its history back in
    time), the arm's history at ``alpha``, the set-point history at ``u_past``."""
    x = d.rest_state(theta=math.pi)
    j = np.arange(x[d.slices["theta"]].size)
    x[d.slices["theta"]] = math.pi + th0 - rate * P.dt * j
    x[d.slices["alpha"]] = alpha
    x[d.slices["u_past"]] = u_past
    return x


class _Affine:
    """The physics part with its step replaced by its own affine linearisation at upright
    (s+ = s* + c + A (s - s*) + B u): a nonlinear check on it must decide as the linear one."""

    def __init__(self, d):
        self._d = d
        self.xs = d.rest_state(theta=math.pi)
        fx, fu = d.jacobians(torch.from_numpy(self.xs[None]), torch.zeros(1, 1, dtype=torch.float64))
        self.fx, self.fu = fx[0], fu[0]
        self.c = d.step_numpy(self.xs[None], np.zeros((1, 1)))[0] - self.xs

    def step_numpy(self, x, u):
        return self.xs + self.c + (x - self.xs) @ self.fx.T + u @ self.fu.T

    def jacobians(self, X, U):
        return np.repeat(self.fx[None], X.shape[0], 0), np.repeat(self.fu[None], X.shape[0], 0)

    def __getattr__(self, name):
        return getattr(self._d, name)


def _random_upright_states(d, n, seed):
    rng = np.random.default_rng(seed)
    return [_upright_state(d, rng.uniform(-0.8, 0.8), rng.uniform(-12, 12), rng.uniform(-1, 1),
                           rng.uniform(-1, 1)) for _ in range(n)]


def test_nonlinear_basin_check_on_a_linear_model_decides_as_the_linear_check(tiny):
    """basin_model "nonlinear" simulates the model itself; on a model that IS its linearisation
    at upright it takes the same decisions as "linear" (which simulates A, B, c) on 200 states
    around upright (both accepted and refused among them)."""
    a = _Affine(balance_candidates(tiny)["physics"])
    lin = Balance(a, math.pi, MPCSettings(), LIM)
    nl = Balance(a, math.pi, MPCSettings(basin_model="nonlinear"), LIM)
    assert nl._compiled is None and nl.check_dyn is a          # no compiled form: step_numpy
    np.testing.assert_allclose(nl.A, a.fx)
    np.testing.assert_allclose(nl.K, lin.K)
    got = [(lin.catches(x, float(x[a.i_u]), math.pi), nl.catches(x, float(x[a.i_u]), math.pi))
           for x in _random_upright_states(a, 200, 3)]
    assert all(p == q for p, q in got)
    assert 10 < sum(p for p, _ in got) < 190


def test_nonlinear_basin_check_compiled_equals_its_numpy_steps(tiny):
    """CompiledCatch (numba, the planner's compiled GP mean) takes the decisions of the same
    check stepped by PlanningDynamics.step_numpy, on the physics part and on the full SP mean."""
    d = balance_candidates(tiny)["physics"]
    for kw in ({"basin_model": "nonlinear"}, {"basin_model": "mean"}):
        fast = Balance(d, math.pi, MPCSettings(**kw), LIM, mean_dyn=tiny)
        slow = Balance(d, math.pi, MPCSettings(**kw), LIM, mean_dyn=tiny)
        slow._compiled = None
        assert fast._compiled is not None
        assert fast.check_dyn is (d if kw["basin_model"] == "nonlinear" else tiny)
        got = [(fast.catches(x, 0.0, math.pi), slow.catches(x, 0.0, math.pi))
               for x in _random_upright_states(d, 100, 4)]
        assert all(p == q for p, q in got) and 5 < sum(p for p, _ in got) < 95


def test_nonlinear_basin_check_refuses_a_catch_the_model_loses(tiny):
    """0.75 rad past upright moving back at 3 rad/s: the linearisation under the clamped LQR
    holds it (the linear check accepts), the physics model itself under the same clamped LQR
    (this test's own loop: LIM.clamp, step_numpy) falls over; the nonlinear check refuses it."""
    d = balance_candidates(tiny)["physics"]
    lin = Balance(d, math.pi, MPCSettings(), LIM)
    nl = Balance(d, math.pi, MPCSettings(basin_model="nonlinear"), LIM)
    x0 = _upright_state(d, 0.75, -3.0, 0.0, 0.0)
    x, u, worst = x0.copy(), 0.0, 0.0
    for _ in range(MPCSettings().basin_steps):
        u = LIM.clamp(lin.u(x, math.pi), u)
        x = d.step_numpy(x[None], np.array([[u]]))[0]
        worst = max(worst, abs(x[d.i_theta] - math.pi))
    assert worst > 1.0                                       # the model falls
    assert lin.catches(x0, 0.0, math.pi)
    assert not nl.catches(x0, 0.0, math.pi)
    assert nl.catches(d.rest_state(theta=math.pi + 0.05), 0.0, math.pi)
    assert nl.catches(d.rest_state(theta=3 * math.pi), 0.0, 3 * math.pi)   # any upright
    with pytest.raises(DfsbError):
        MPCSettings(basin_model="physics")


def test_terminal_lqr_adds_the_lqrs_cost_to_go_scaled_to_the_angle_term(tiny):
    """terminal_lqr = r: the replans' terminal cost is the swing-up's plus w (x - s*)' P (x - s*),
    P the LQR's cost-to-go (the Bellman equation d'P d = stage(d, -K d) + d+' P d+ on its
    linearisation, checked here), w such that a pure angle offset costs r x the task's own
    angle term; at any upright; 0 leaves the task's terminal cost unchanged."""
    r = 2.0
    ctrl = _controller(tiny, budget_ms=None, terminal_lqr=r)
    base = _controller(tiny, budget_ms=None, terminal_lqr=0.0)
    b = ctrl._bal
    t = lqr_terms(b.dyn, math.pi, ctrl.s, P.dt)
    np.testing.assert_allclose(b.P, t["P"])
    rng = np.random.default_rng(7)
    for _ in range(5):                                    # Bellman: P is the cost-to-go of u = -K d
        dv = rng.normal(0, 0.1, b.dyn.n)
        u = -t["K"] @ dv
        nxt = t["A"] @ dv + t["B"] @ u
        stage = dv @ t["Q"] @ dv + 2 * dv @ t["N"] @ u + u @ t["R"] @ u
        assert dv @ b.P @ dv == pytest.approx(stage + nxt @ b.P @ nxt, rel=1e-6)
    sl = b.dyn.slices["theta"]
    for tgt in (math.pi, -math.pi):
        ctrl._costs_for(tgt)
        base._costs_for(tgt)
        xs = b.dyn.rest_state(theta=tgt)
        e = np.zeros(b.dyn.n)
        e[sl] = 1.0
        task = lambda x: float(base.terminal(torch.from_numpy(x[None]))[0])     # noqa: E731
        ours = lambda x: float(ctrl.terminal(torch.from_numpy(x[None]))[0])     # noqa: E731
        assert ours(xs + 0.1 * e) == pytest.approx((1 + r) * task(xs + 0.1 * e), rel=1e-9)
        assert ours(xs) == pytest.approx(0.0, abs=1e-12) and task(xs) == pytest.approx(0.0, abs=1e-12)
        w = r * task(xs + e) / float(e @ b.P @ e)
        for _ in range(5):
            x = xs + rng.normal(0, 0.2, b.dyn.n)
            assert ours(x) == pytest.approx(task(x) + w * (x - xs) @ b.P @ (x - xs), rel=1e-9)
    plain = swingup_costs(tiny, TINY_SWING, P.dt, P.rate_max, math.pi)[1]
    base._costs_for(math.pi)
    assert base.terminal.Qf.tolist() == plain.Qf.tolist()              # 0: the task's own terminal cost
    with pytest.raises(DfsbError):
        MPCSettings(terminal_lqr=-1.0)


@pytest.mark.parametrize("r", [0.0, 1.0, 3.0])
def test_switch_jump_defers_a_catch_whose_first_lqr_setpoint_is_far(tiny, r):
    """switch_jump = r: a catch the basin check accepts is taken only while the LQR's first
    set-point is within r rate steps of the last one sent (0: always, the default rule); here
    the LQR asks for the last set-point + 2 rate steps, so r = 1 defers every catch (the MPC
    plays) and r = 3 or 0 switches at once, recording the jump 2."""
    ctrl = _controller(tiny, budget_ms=None, switch_jump=r)
    step = P.rate_max * P.dt
    b = ctrl._bal
    b.catches = lambda x, u_prev, target: True
    b.u = lambda x, target: (ctrl.sent[-1] if ctrl.sent else 0.0) + 2.0 * step
    for _ in range(5):
        ctrl.act(math.pi, 0.0)
    if r == 1.0:
        assert ctrl.switches == [] and ctrl.jump_refusals == 5 and "lqr" not in ctrl.phases
    else:
        assert ctrl.switches[0][0] == 0 and ctrl.switches[0][3] == pytest.approx(2.0)
        assert ctrl.jump_refusals == 0 and ctrl.phases[0] == "lqr"
    with pytest.raises(DfsbError):
        MPCSettings(switch_jump=-1.0)


def test_window_lqr_prices_the_cost_to_go_on_the_stage_entering_the_basin_window(tiny):
    """window_lqr = r: a swing-up replan's running cost gains w (x_j - s*)' P (x_j - s*) on the
    first stage j >= 1 whose warm-start theta is within basin_stay of the upright, and nothing on
    the other stages; w e'P e = r x the task's terminal angle term (e: every theta lag + 1); its
    derivatives are autograd's and the compiled planner's costs the torch form's."""
    from dfsb.control.compiled import CompiledPlanner
    from dfsb.control.costs import trajectory_costs

    r = 1.5
    ctrl = _controller(tiny, budget_ms=None, window_lqr=r)
    b, n, it = ctrl._bal, tiny.n, tiny.i_theta
    H = 16
    ctrl.X = np.array(ctrl.X, copy=True)
    ctrl.X[:, it] = np.linspace(math.pi - 2.0, math.pi + 0.2, len(ctrl.X))     # enters the window once
    j_true = int(np.flatnonzero(np.abs(ctrl.X[1:H, it] - math.pi) < ctrl.s.basin_stay)[0]) + 1
    win = ctrl._window_term(0, H)
    assert win[0] == j_true
    rc, tc = swingup_costs(tiny, TINY_SWING, P.dt, P.rate_max, math.pi)
    ours = TaskCost(tiny, rc, H, H, math.pi, ctrl.s, P.dt, window=win)
    base = TaskCost(tiny, rc, H, H, math.pi, ctrl.s, P.dt)
    xs = tiny.rest_state(theta=math.pi)
    e = np.zeros(n)
    e[tiny.slices["theta"]] = 1.0
    w = r * float(tc(torch.from_numpy((xs + e)[None]))[0]) / float(e @ b.P @ e)
    rng = np.random.default_rng(5)
    X = xs + rng.normal(0, 0.3, (H, n))
    U = rng.normal(0, 0.4, (H, 1))
    with torch.no_grad():
        d = (ours(torch.from_numpy(X), torch.from_numpy(U), torch.arange(H))
             - base(torch.from_numpy(X), torch.from_numpy(U), torch.arange(H))).numpy()
    want = np.zeros(H)
    want[j_true] = w * (X[j_true] - xs) @ b.P @ (X[j_true] - xs)
    np.testing.assert_allclose(d, want, rtol=1e-9, atol=1e-9)
    lx, lu, lxx, luu, lux = ours.derivatives(X, U)
    grad, hess = _grad_hess_rows(lambda z: ours(z[:, :n], z[:, n:], torch.arange(H)),
                                 torch.from_numpy(np.concatenate([X, U], 1)))
    np.testing.assert_allclose(lx, grad.detach().numpy()[:, :n], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lxx, hess.detach().numpy()[:, :n, :n], rtol=1e-6, atol=1e-8)
    cp = CompiledPlanner(tiny, ours, tc)
    Xr, Ur = cp.rollout(xs + 0.1 * e, U[:, 0])
    assert np.allclose(cp.costs(Xr, Ur), trajectory_costs(ours, tc, Xr, Ur[..., None]), rtol=1e-12)
    ctrl.X[:, it] = math.pi - 2.0                                      # never in the window: no term
    assert ctrl._window_term(0, H) is None
    with pytest.raises(DfsbError):
        MPCSettings(window_lqr=-1.0)


def test_controller_counts_the_nonlinear_check_into_its_step(tiny):
    """basin_model "mean" in the controller: the check runs on the planner's model and its CPU
    time is recorded per check, as the linear one."""
    ctrl = _controller(tiny, budget_ms=None, basin_model="mean")
    assert ctrl._bal.check_dyn is tiny and ctrl._bal._compiled is not None
    for k in range(5):
        ctrl.act(math.pi + 0.01 * math.sin(k), 0.0)
    assert ctrl.phases[0] == "lqr" and len(ctrl.basin_ms) == 1 and ctrl.basin_ms[0] > 0


@pytest.mark.parametrize("H", [20, 40])
def test_balance_qp_unconstrained_first_setpoint_is_the_lqrs(tiny, H):
    """With the box and rate inactive (limits far away) and the drift c = 0, the finite-horizon
    QP with the LQR's stage cost and the DARE's P as terminal cost gives the LQR's first move
    u_0 = -K d_0 (Bellman: P is the cost-to-go of the infinite-horizon problem)."""
    d = balance_candidates(tiny)["physics"]
    b = Balance(d, math.pi, MPCSettings(), LIM)
    t = lqr_terms(d, math.pi, MPCSettings(), P.dt)
    far = SetpointLimits(1e6, 1e9, P.dt)
    qp = BalanceQP(b.A, b.B, np.zeros_like(b.c), t["Q"], t["R"], t["N"], t["P"], far, H, eps=1e-10,
                   max_iter=20000)
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = d.rest_state(theta=math.pi) + 0.05 * rng.standard_normal(d.n)
        dev = b._deviation(x, math.pi)
        U = qp.solve(dev, float(x[d.i_u]))
        assert U is not None
        assert U[0] == pytest.approx(b.u(x, math.pi), abs=1e-6)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(th0=st.floats(-0.8, 0.8), rate=st.floats(-15, 15), alpha=st.floats(-1.2, 1.2),
       u_prev=st.floats(-1.5, 1.5))
def test_balance_qp_plans_within_box_and_rate(tiny, th0, rate, alpha, u_prev):
    """Every set-point of the constrained plan is within the box and one rate step of the one
    before it (the first from the last sent, clipped to the box), whatever the state."""
    b = _balance_qp(tiny)
    x = _upright_state(b.dyn, th0, rate, alpha, u_prev)
    U = b.qp.solve(b._deviation(x, math.pi), u_prev)
    prev = min(max(u_prev, -LIM.u_max), LIM.u_max)
    plan = U if U is not None else [b.u_constrained(x, math.pi, u_prev)]
    for u in plan:
        assert abs(u) <= LIM.u_max + 1e-12
        assert abs(u - prev) <= LIM.rate_max * LIM.dt * (1 + 1e-9) + 1e-12
        prev = u
    u0 = b.u_constrained(x, math.pi, u_prev)
    assert not LIM.violates(u0, min(max(u_prev, -LIM.u_max), LIM.u_max))


_BQP = {}


def _balance_qp(tiny, H=40):
    if H not in _BQP:
        _BQP[H] = Balance(balance_candidates(tiny)["physics"], math.pi, MPCSettings(balance_qp_horizon=H), LIM)
    return _BQP[H]


def test_balance_qp_holds_a_catch_the_clamped_lqr_loses(tiny):
    """On the linear model itself (A, B, c at upright): from theta 0.12 rad past upright moving
    away at 11.2 rad/s, the arm at +0.99 rad and its set-point at -0.99, the clamped LQR
    (u = clamp(-K d)) loses the pendulum; the constrained plan (horizon 40) brings it back."""
    b = _balance_qp(tiny)
    d = b.dyn
    x = _upright_state(d, 0.12, 11.2, 0.99, -0.99)

    def run(qp):
        dev, u = b._deviation(x, math.pi), -0.99
        b.qp.reset()
        for _ in range(300):
            nxt = b.qp.solve(dev, u)[0] if qp else LIM.clamp(float(-(b.K @ dev)[0]), u)
            assert not LIM.violates(nxt, u)
            u = nxt
            dev = b.c + b.A @ dev + b.B * u
            if abs(dev[d.i_theta]) > 1.0:
                return False
        return abs(dev[d.i_theta]) < 0.05

    assert not run(False)
    assert run(True)


def test_controller_balances_with_the_qp_and_times_it(tiny):
    """balance_qp_horizon > 0: the LQR steps send the constrained plan's first set-point (timed
    per step); over budget a step is a miss and sends the previous plan's next set-point."""
    ctrl = _controller(tiny, balance_qp_horizon=20, budget_ms=None)
    assert ctrl._bal is not None and ctrl._bal.qp is not None
    ctrl.mode = "lqr"
    for k in range(5):
        ctrl.act(math.pi + 0.05, 0.0)
    assert ctrl.phases[-5:] == ["lqr"] * 5 and len(ctrl.balance_qp_ms) == 5
    assert ctrl.violations == 0 and ctrl.misses == 0
    plan = ctrl._bal.qp.U.copy()
    ctrl.s = MPCSettings(**{**ctrl.s.__dict__, "budget_ms": 1e-9})
    u = ctrl.act(math.pi + 0.05, 0.0)
    assert ctrl.misses == 1 and u == pytest.approx(LIM.clamp(plan[1], ctrl.sent[-2]))
    with pytest.raises(DfsbError):
        MPCSettings(balance_qp_horizon=-1)


def test_late_replan_plays_the_previous_plan(tiny):
    """A replan over budget is a deadline miss; that step sends the previous plan's set-point."""
    ctrl = _controller(tiny, budget_ms=1e-9, feedback=False)
    u0 = ctrl.act(0.0, 0.0)
    assert ctrl.misses == 1 and ctrl.phases == ["stale"]
    assert u0 == pytest.approx(LIM.clamp(ctrl.U[0] if ctrl.pending is None else 0.3 * np.sin(0.0), 0.0))
    ctrl2 = _controller(tiny, budget_ms=None)
    ctrl2.act(0.0, 0.0)
    assert ctrl2.misses == 0 and ctrl2.phases == ["mpc"]



@pytest.mark.parametrize("approach", [0, 12])
def test_approach_horizon_plans_past_the_arrival_with_balance_stages(tiny, monkeypatch, approach):
    """Before the planned arrival k_up (20 here) the replan's horizon is k_up - k, or
    ``approach_horizon`` where that is longer; the stages from k_up - k on carry the balance
    terms (weights 1), the ones before none; the plan's length is the horizon."""
    import dfsb.control.mpc as mpc_module

    seen = []

    class Spy(TaskCost):
        def __init__(self, dyn, penalty, H, first_balance, *a, **k):
            super().__init__(dyn, penalty, H, first_balance, *a, **k)
            seen.append((H, first_balance, self.w[:, 0].copy()))

    monkeypatch.setattr(mpc_module, "TaskCost", Spy)
    ctrl = _controller(tiny, budget_ms=None, approach_horizon=approach)
    for k in range(16):
        ctrl.act(0.3 * k / 16, 0.0)
    for k, (H, first, w) in enumerate(seen):
        assert first == 20 - k
        assert H == max(20 - k, approach)
        assert w[:first].sum() == 0 and np.all(w[first:] == 1.0)
    assert len(ctrl.U) == max(20 - 15, approach)
    assert ctrl.violations == 0

@pytest.mark.parametrize("miss, gain", [(1e-3, 0.2), (2e-2, 0.5), (-4e-3, 0.05)])
def test_disturbance_estimate_is_the_ema_of_the_models_clipped_miss(tiny, miss, gain):
    """A plant that is the model plus a constant ``miss`` on each step's Delta theta: after m
    updates (from the second step on) d = c (1 - (1 - g)^m), c the miss clipped to
    ``disturbance_clip``, and the replans predict with it (each planned step's theta is the
    model's step + d); gain 0 keeps d at 0."""
    ctrl = _controller(tiny, budget_ms=None, disturbance_gain=gain)
    dyn = tiny
    x = dyn.rest_state()
    steps = 12
    for k in range(steps):
        u = ctrl.act(x[dyn.i_theta], x[dyn.i_alpha])
        x = dyn.step_numpy(x[None], np.array([[u]]))[0]
        x[dyn.i_theta] += miss
    c = max(min(miss, ctrl.s.disturbance_clip), -ctrl.s.disturbance_clip)
    m = steps - 1
    assert ctrl.disturbance == pytest.approx(c * (1 - (1 - gain) ** m), rel=1e-6, abs=1e-12)
    assert len(ctrl.disturbances) == steps and ctrl.violations == 0
    j = len(ctrl.sent) - 1 - ctrl.plan_k          # the last replan (after its step's update) on
    X, U = np.asarray(ctrl.X), np.asarray(ctrl.U)
    nxt = dyn.step_numpy(X[j:j + 1], U[j:j + 1, None])[0]
    assert X[j + 1, dyn.i_theta] - nxt[dyn.i_theta] == pytest.approx(ctrl.disturbances[-1], abs=1e-9)
    off = _controller(tiny, budget_ms=None)
    for k in range(3):
        off.act(0.01 * k, 0.0)
    assert off.disturbance == 0.0 and off.disturbances == []


# ------------------------------------------------------------------ env, kicks, loop


def test_kick_changes_the_pendulum_velocity():
    env = gym.make("dfsb/FurutaWrist-v0")
    env.reset(seed=0)
    plant = env.unwrapped.plant
    before = plant.true_state()[5]
    after = kick(env, 2.0)
    assert after == pytest.approx(before + 2.0)
    assert plant.true_state()[5] == pytest.approx(before + 2.0)
    env.step(np.zeros(1))
    assert plant.true_state()[5] > 1.0       # the impulse moved the pendulum
    env2 = gym.make("dfsb/FurutaWrist-v0")
    env2.reset(seed=0)
    env2.step(np.zeros(1))
    assert abs(env2.unwrapped.plant.true_state()[5]) < 0.1


@pytest.mark.parametrize("kind", ["chirp", "sin", "trw"])
def test_excitations_respect_the_limits(kind):
    u = excitation_setpoints(kind, 3.0, 0, P)
    assert len(u) == 420
    assert np.abs(u).max() <= P.u_max
    assert np.abs(np.diff(u, prepend=0.0)).max() <= P.rate_max * P.dt * (1 + 1e-9)


def test_chirp_amplitude_scales_the_sweep(tmp_path, monkeypatch):
    """``excitation_amplitude`` A: the chirp is A x u_max at most (the same sweep, scaled, where
    the rate limit does not bind), ``--excitation-amplitude`` reaches the settings, and an
    amplitude outside (0, 1] is one clear error."""
    lo, hi = (excitation_setpoints("chirp", 1.5, 3, P, a) for a in (0.15, 0.3))
    assert np.abs(lo).max() <= 0.15 * P.u_max + 1e-12 and np.abs(lo).max() > 0.12 * P.u_max
    np.testing.assert_allclose(2 * lo, hi, rtol=1e-9, atol=1e-12)
    assert np.abs(np.diff(hi, prepend=0.0)).max() <= P.rate_max * P.dt * (1 + 1e-9)
    import dfsb.learn as dl
    seen = []
    monkeypatch.setattr(dl, "learn_command", lambda *a, settings=None, **kw:
                        seen.append(settings) or {"limit_violations": 0})
    assert main(["learn", "--kind", "sp", "--excitation-amplitude", "0.45", "--out", str(tmp_path)]) == 0
    assert main(["learn", "--kind", "sp", "--out", str(tmp_path)]) == 0
    assert [x.excitation_amplitude for x in seen] == [0.45, LearnSettings().excitation_amplitude]
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(DfsbError, match="excitation_amplitude"):
            LearnSettings(excitation_amplitude=bad)


def test_arm_end_weight_plans_arrive_with_the_arm_nearer_its_centre(tiny):
    """``SwingupSettings.q_alpha_end`` (measured in the loop in session 22, docs/learn.md; off by
    default): on the same model and budget the plan with the weight ends with the arm nearer the
    centre of its box than the plan without it, and the loop's replans (``_task_costs``) pay the
    same terminal weight."""
    s = LearnSettings().swing
    ends = {}
    for q in (0.0, 50.0):
        plan = plan_swingup(tiny, P, replace(s, max_iter=10, q_alpha_end=q), compiled=True)
        ends[q] = abs(plan.X[-1, tiny.i_alpha])
    assert ends[50.0] < 0.75 * ends[0.0]
    _, t1 = _task_costs(tiny, replace(s, q_alpha_end=50.0), P)(math.pi)
    _, t0 = _task_costs(tiny, replace(s, q_alpha_end=0.0), P)(math.pi)
    assert t1.Qf[tiny.i_alpha, tiny.i_alpha] - t0.Qf[tiny.i_alpha, tiny.i_alpha] == 50.0


def test_default_exploration_is_a_short_sweep_within_the_limits(tmp_path):
    """The default episode 0 (the 1.5 s chirp, docs/learn.md) on the plant: 210 set-points in
    the box and the rate limit, a sweep that speeds up (zero crossings of its second half closer
    together than of its first: 0.5 -> 2 Hz), and the loop runs exactly that much of it."""
    d = LearnSettings().excitation_s
    u = excitation_setpoints("chirp", d, 0, P)
    assert len(u) == round(d * 140)
    assert np.abs(u).max() <= P.u_max
    assert np.abs(np.diff(u, prepend=0.0)).max() <= P.rate_max * P.dt * (1 + 1e-9)
    zc = np.flatnonzero(np.diff(np.sign(u[u != 0])) != 0)
    gaps = np.diff(zc)
    assert gaps[len(gaps) // 2:].mean() < gaps[: len(gaps) // 2].mean()
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 6)
    res = learn(env, "sp", tmp_path, settings=LearnSettings(max_episodes=0, gif=False), seed=0, quiet=True)
    assert res["episodes"][0]["duration_s"] == pytest.approx(d)
    assert res["limit_violations"] == 0


CONTRACT = {"success", "interaction_s", "episodes", "kicks", "limit_violations"}
EPISODE_KEYS = {"seconds", "success", "balance_s", "replan_ms_median", "replan_ms_p99",
                "deadline_misses"}


@pytest.mark.parametrize("risk,grey", [(0.0, False), (0.01, False), (0.0, True)])
def test_learn_end_to_end_tiny(tmp_path, risk, grey):
    s = LearnSettings(excitation_s=2.0, episode_s=0.6, max_episodes=2, lags=4, max_points=150,
                      fit_iter=8, refit_iter=4, swing=TINY_SWING, risk_plan_iter=2,
                      mpc=MPCSettings(horizon=6, alphas=(1.0,), risk=risk, grey_balance=grey), kicks=0, gif=False)
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 6)
    learn(env, "sp", tmp_path, settings=s, seed=1, quiet=True)
    on_disk = json.loads((tmp_path / "learn.json").read_text())
    assert CONTRACT <= set(on_disk)
    assert on_disk["limit_violations"] == 0
    assert isinstance(on_disk["success"], bool)
    assert on_disk["interaction_s"] is None or on_disk["interaction_s"] > 0
    assert set(on_disk["kicks"]) == {"tried", "recovered"}
    eps = on_disk["episodes"]
    assert len(eps) == 3 and all(EPISODE_KEYS <= set(e) for e in eps)
    assert eps[1]["replan_ms_median"] > 0 and eps[1]["replan_ms_p99"] >= eps[1]["replan_ms_median"]
    assert [e["seconds"] for e in eps] == sorted(e["seconds"] for e in eps)
    # each MPC episode lasts episode_s, unless it succeeds or its controller gives up (the
    # swing-up failed and no retry fits: "give_up" late), which ends it early to refit
    assert eps[0]["seconds"] == pytest.approx(2.0, abs=0.01)
    for prev, e in zip(eps, eps[1:]):
        played = e["seconds"] - prev["seconds"]
        assert (played == pytest.approx(0.6, abs=0.01) or e["success"]
                or (e["gave_up"] and 0 < played < 0.6)), eps
    assert (tmp_path / "fig_learning.png").stat().st_size > 0
    assert (tmp_path / "report.md").read_text().startswith("# dfsb learn")
    assert on_disk["settings"]["mpc"]["grey_balance"] is grey
    if grey:                              # its fit per episode, recorded
        assert all(set(e["grey"]["p"]) == {"w", "z", "d", "rho", "kappa", "g0", "c", "fc", "eta"}
                   for e in eps[1:] if e["grey"] is not None)
    else:
        assert all(e["grey"] is None for e in eps[1:])


def test_learn_end_to_end_with_a_model_without_a_compiled_form(tmp_path):
    """pi-der's filtered-derivative kernel has generic parts (no CompiledMean form): the plans
    from rest and the replans fall back to ilqg instead of stopping the run."""
    s = LearnSettings(excitation_s=2.0, episode_s=0.6, max_episodes=1, lags=4, max_points=150,
                      fit_iter=8, refit_iter=4, swing=TINY_SWING, risk_plan_iter=2,
                      mpc=MPCSettings(horizon=6, alphas=(1.0,)), kicks=0, gif=False)
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 6)
    learn(env, "pi-der", tmp_path, settings=s, seed=1, quiet=True)
    on_disk = json.loads((tmp_path / "learn.json").read_text())
    assert on_disk["limit_violations"] == 0 and len(on_disk["episodes"]) == 2


def test_learn_cli_errors(tmp_path, capsys):
    assert main(["learn", "--kind", "sp", "--seed", "-1", "--out", str(tmp_path)]) == 2
    assert "seed" in capsys.readouterr().err
    assert main(["learn", "--kind", "sp", "--risk", "-1", "--out", str(tmp_path)]) == 2
    assert "risk" in capsys.readouterr().err
    assert main(["learn", "--kind", "sp", "--anytime", "1.5", "--out", str(tmp_path)]) == 2
    assert "anytime" in capsys.readouterr().err
    assert main(["learn", "--kind", "sp", "--alternate", "--out", str(tmp_path)]) == 2
    assert "alternate needs anytime" in capsys.readouterr().err


def test_learn_cli_basin_model_reaches_the_settings(tmp_path, monkeypatch):
    """--basin-model and --terminal-lqr go into LearnSettings.mpc (default linear, the default
    terminal_lqr) and its JSON."""
    import dfsb.learn as dl
    from dfsb.learn import _settings_json

    seen = []
    monkeypatch.setattr(dl, "learn_command", lambda *a, settings=None, **kw:
                        seen.append(settings) or {"limit_violations": 0})
    assert main(["learn", "--kind", "sp", "--basin-model", "mean", "--terminal-lqr", "0.5",
                 "--window-lqr", "2", "--switch-jump", "1.5", "--out", str(tmp_path)]) == 0
    assert main(["learn", "--kind", "sp", "--out", str(tmp_path)]) == 0
    assert [x.mpc.basin_model for x in seen] == ["mean", "linear"]
    assert [x.mpc.terminal_lqr for x in seen] == [0.5, MPCSettings().terminal_lqr]
    assert _settings_json(seen[0])["mpc"]["basin_model"] == "mean"
    assert _settings_json(seen[0])["mpc"]["terminal_lqr"] == 0.5
    assert [x.mpc.window_lqr for x in seen] == [2.0, MPCSettings().window_lqr]
    assert [x.mpc.switch_jump for x in seen] == [1.5, MPCSettings().switch_jump]
    with pytest.raises(SystemExit):
        main(["learn", "--kind", "sp", "--basin-model", "physics", "--out", str(tmp_path)])


def test_swing_up_retry_from_the_measured_state(tiny):
    """Still hanging 20 steps after the planned arrival: the guess of lowest model cost from the
    measured state becomes a new swing-up plan arriving a guess-length later."""
    dyn = tiny
    G = np.stack([0.4 * np.sin(np.arange(25) * f) for f in (0.05, 0.1, 0.2)])
    ms = MPCSettings(horizon=8, alphas=(1.0,), budget_ms=None)
    ctrl = MPCController(dyn, LIM, lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt),
                         ms, guesses=lambda: G)
    U = np.zeros(10)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, 10)
    for _ in range(31):
        ctrl.act(0.0, 0.0)
    assert ctrl.retries == 1
    assert ctrl.k_up == 30 + 25
    assert any(np.allclose(ctrl.U[: len(g)], g) for g in G) or ctrl.plan_k > 30


@pytest.mark.parametrize("max_retries, last_step, retries", [(0, None, 0), (None, 40, 0), (None, 60, 1)])
def test_failed_swing_up_gives_up_when_no_retry_fits(tiny, max_retries, last_step, retries):
    """Still hanging 20 steps after the planned arrival: a retry (25 steps) is started only
    while it can arrive by ``last_step`` and ``max_retries`` allows; otherwise the controller
    gives up (the loop then ends the episode) and its set-points stay in the limits."""
    dyn = tiny
    G = np.stack([0.4 * np.sin(np.arange(25) * f) for f in (0.05, 0.1, 0.2)])
    ms = MPCSettings(horizon=8, alphas=(1.0,), budget_ms=None, max_retries=max_retries)
    ctrl = MPCController(dyn, LIM, lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt),
                         ms, guesses=lambda: G)
    U = np.zeros(10)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, 10, last_step=last_step)
    prev, gave_up_at = 0.0, None
    for k in range(80):
        u = ctrl.act(0.0, 0.0)
        assert not LIM.violates(u, prev)
        prev = u
        if ctrl.gave_up and gave_up_at is None:
            gave_up_at = k
    assert ctrl.retries == retries
    # the first failure is seen at step 30 (k_up + 20); a retry there arrives at 55, the next
    # failure is seen at 75
    assert gave_up_at == (30 if retries == 0 else 75)


@pytest.mark.parametrize("give_up, episode_s", [("first", 0.6), (None, 0.5)])
def test_learn_gives_up_a_failed_episode_early(tmp_path, give_up, episode_s):
    """A learning episode whose swing-up fails (30 steps planned) ends at k_up + 20 steps when
    give_up="first", and by default ("late") when a retry (30 steps) could not arrive within
    the episode (50 + 30 > 70 steps); the interaction counts only the steps run."""
    kw = {} if give_up is None else {"give_up": give_up}
    s = LearnSettings(excitation_s=2.0, episode_s=episode_s, max_episodes=1, lags=4, max_points=150,
                      fit_iter=8, refit_iter=4, swing=TINY_SWING, **kw,
                      mpc=MPCSettings(horizon=6, alphas=(1.0,)), kicks=0, gif=False)
    env = gym.make("dfsb/FurutaWrist-v0", max_steps=10 ** 6)
    res = learn(env, "sp", tmp_path, settings=s, seed=1, quiet=True)
    ep = res["episodes"][1]
    assert not ep["success"] and ep["gave_up"] and ep["retries"] == 0
    assert ep["duration_s"] == pytest.approx((TINY_SWING.horizon + 21) / 140.0)
    assert ep["seconds"] == pytest.approx(2.0 + ep["duration_s"])
    assert res["limit_violations"] == 0


def test_rescue_replans_a_swing_up_the_plan_no_longer_reaches(tiny):
    """A plan of zeros never reaches upright on the model: at the first rescue check (step 20)
    the swing-up is re-planned from the measured state towards both uprights, and the plan kept
    costs no more on the model than the old plan from that state (iLQG accepts only descents)
    towards either upright; set-points stay in the limits."""
    from dfsb.control import trajectory_costs

    dyn = tiny
    ms = MPCSettings(horizon=8, alphas=(1.0,), budget_ms=None, rescue_iter=5, rescue_every=20,
                     rescue_min_steps=20)
    costs_for = lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt)  # noqa: E731
    ctrl = MPCController(dyn, LIM, costs_for, ms)
    H = 70
    U = np.zeros(H)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, H)
    prev = 0.0
    for k in range(21):
        if k == 20:
            x = dyn.state_from_history(ctrl.theta + [0.0], ctrl.alpha + [0.0], ctrl.sent)
            old = np.clip(ctrl.U[20 - ctrl.plan_k:][: H - 20], -LIM.u_max, LIM.u_max)

            def cost(Useq, tgt):
                rc, tc = costs_for(tgt)
                X = dyn.simulate(x, Useq[None])
                return float(trajectory_costs(TaskCost(dyn, rc, H - 20, H - 20, tgt, ms, P.dt), tc, X,
                                              Useq[None, :, None])[0])
            old_cost = min(cost(old, math.pi), cost(old, -math.pi))
        u = ctrl.act(0.0, 0.0)
        assert not LIM.violates(u, prev)
        prev = u
        if k == 19:
            assert ctrl.rescues == 0          # checks every 20 steps from step 20
    assert ctrl.rescues == 1 and ctrl.plan_k == 20
    assert ctrl.target in (math.pi, -math.pi) and ctrl._cost_target == ctrl.target
    assert cost(ctrl.U, ctrl.target) <= old_cost + 1e-9


@pytest.mark.parametrize("margin", [0.5, 1.0])
def test_spread_rescue_runs_in_the_background_and_is_adopted_at_its_step(tiny, margin):
    """``rescue_spread``: the rescue check at step 20 starts a background re-plan from the state
    the model predicts at step 20 + 10; until then each step runs at most two of its iterations
    (no budget: two) beside its own replan, and at step 30 it is adopted exactly when, rolled out
    from the measured state closed loop (each plan's iLQG gains), it costs under ``rescue_margin``
    x the running plan (recomputed here step by step on the model; with margin 1 any descent is adopted, and this one descends); set-points stay
    in the limits."""
    from dfsb.control import trajectory_costs

    dyn = tiny
    ms = MPCSettings(horizon=8, alphas=(1.0, 0.5, 0.2), budget_ms=None, rescue_iter=20, rescue_every=20,
                     rescue_min_steps=20, rescue_spread=10, rescue_margin=margin)
    costs_for = lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt)  # noqa: E731
    ctrl = MPCController(dyn, LIM, costs_for, ms)
    H = 70
    U = np.clip(np.random.default_rng(0).normal(0.0, 0.3, H), -LIM.u_max, LIM.u_max)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, H)
    prev, iters = 0.0, []
    for k in range(31):
        if k == 30:
            x = dyn.state_from_history(ctrl.theta + [0.0], ctrl.alpha + [0.0], ctrl.sent)
            j0 = 30 - ctrl.plan_k          # the running plan closed loop (its iLQG gains) on the model
            Xs, Us = [x], []
            for j in range(H - 30):
                u = ctrl.U[j0 + j] + float(ctrl.Kfb[j0 + j, 0] @ (Xs[-1] - ctrl.X[j0 + j]))
                Us.append(min(max(u, -LIM.u_max), LIM.u_max))
                Xs.append(dyn.simulate(Xs[-1], np.array([[Us[-1]]]))[0, 1])
            rc, tc = costs_for(ctrl._cost_target)
            rc = TaskCost(dyn, rc, H - 30, H - 30, ctrl._cost_target, ms, P.dt)
            Us = np.array(Us)
            old_cost = float(trajectory_costs(rc, tc, np.array(Xs)[None], Us[None, :, None])[0])
        u = ctrl.act(0.0, 0.0)
        assert not LIM.violates(u, prev)
        prev = u
        if 20 < k < 30:
            assert ctrl._bg is not None and ctrl._bg["ks"] == 30
            iters.append(ctrl._bg_iters_step)
    assert all(0 < n <= 2 for n in iters)
    (entry,) = ctrl.rescue_log
    assert entry["k"] == 20 and entry["ks"] == 30 and sum(entry["iters"]) == sum(iters)
    assert entry["running"] == pytest.approx(old_cost, rel=1e-6)
    assert entry["adopted"] == (entry["rescue"] < margin * entry["running"])
    assert entry["rescue"] < entry["running"]
    if entry["adopted"]:
        assert ctrl.rescues == 1 and ctrl.plan_k == 30
        assert ctrl.target == entry["target"] and ctrl._cost_target == ctrl.target
    else:
        assert ctrl.rescues == 0 and margin < 1.0


# ------------------------------------------------------------------ anytime iterations


class _TickClock:
    """A fake compute clock: every reading advances ``tick`` s (the controller reads it at the
    start and end of each replan, the planner before each iteration after the first)."""

    def __init__(self, tick):
        self.t, self.tick = 0.0, tick

    def __call__(self):
        self.t += self.tick
        return self.t


@pytest.mark.parametrize("frac", [0.3, 0.75, 0.85])
def test_anytime_replans_fill_the_budget_fraction_and_never_miss(tiny, frac):
    """``anytime``: with every iteration taking 1 ms of (fake) compute, each replan runs the
    iterations that fit ``frac`` x 7.14 ms (the replan's own overhead counted), never fewer than
    one, and no replan is late (the fraction leaves room for the 1 ms after the last iteration);
    the set-points stay in the limits.  Off (0), one iteration."""
    budget = 1e3 / 140
    ctrl = _controller(tiny, budget_ms=budget, anytime=frac, anytime_max=50)
    ctrl.clock = _TickClock(1e-3)
    prev = 0.0
    for k in range(12):
        u = ctrl.act(0.2 * math.sin(0.3 * k), 0.0)
        assert not LIM.violates(u, prev)
        prev = u
    assert ctrl.misses == 0 and len(ctrl.replan_iters) == 12
    assert max(ctrl.replan_ms) <= frac * budget + 1.0 + 1e-9    # the end-of-replan reading
    # readings: start, planner start, one per further iteration, end -> iterations + 2 ms;
    # the next iteration starts only if (now + 1 ms) <= start + frac * budget
    want = max(1, math.floor(frac * budget) - 1)
    assert all(n <= want for n in ctrl.replan_iters)
    assert max(ctrl.replan_iters) == want
    off = _controller(tiny, budget_ms=budget)
    off.clock = _TickClock(1e-3)
    for k in range(5):
        off.act(0.2 * math.sin(0.3 * k), 0.0)
    assert off.replan_iters == [1] * 5 and off.misses == 0


def test_anytime_settings_are_checked():
    with pytest.raises(Exception, match="anytime"):
        MPCSettings(anytime=1.5)
    with pytest.raises(Exception, match="anytime"):
        MPCSettings(anytime=0.5, anytime_max=0)


@pytest.mark.parametrize("margin", [0.5, 1.0])
def test_alternate_plan_through_the_other_upright_takes_over_only_when_cheaper(tiny, margin):
    """``alternate``: a swing-up planned towards +pi whose set-points swing the pendulum the other
    way; each step a second plan towards -pi is iterated from the measured state within the
    (fake-clock) budget fraction, no step is late, and it takes over exactly when its model cost
    is under ``margin`` x the replan's: the switch's recorded cost is the torch TaskCost of the
    installed plan rolled out on the model from that step's state, and the replans go on towards
    that upright."""
    from dfsb.control import trajectory_costs

    dyn = tiny
    ms = MPCSettings(horizon=8, alphas=(1.0, 0.5, 0.2), anytime=0.75, anytime_max=6, alternate=True,
                     alternate_margin=margin, alternate_min_steps=10)
    costs_for = lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt)  # noqa: E731
    ctrl = MPCController(dyn, LIM, costs_for, ms)
    ctrl.clock = _TickClock(1e-3)
    H = 60
    U = np.clip(-0.6 * np.sin(np.arange(H) * 2 * math.pi / 45), -LIM.u_max, LIM.u_max)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, H)
    prev, checked = 0.0, 0
    for k in range(30):
        x = dyn.state_from_history(ctrl.theta + [0.0], ctrl.alpha + [0.0], ctrl.sent)
        n_sw, before = len(ctrl.alt_switches), ctrl.target
        u = ctrl.act(0.0, 0.0)
        assert not LIM.violates(u, prev)
        prev = u
        if len(ctrl.alt_switches) > n_sw:
            step, cost, alt = ctrl.alt_switches[-1]
            assert step == k and alt < margin * cost
            other = -before                # the uprights +-pi
            assert ctrl.target == other and ctrl._cost_target == other and ctrl.plan_k == k
            Hh = H - k
            Ua = np.clip(ctrl.U, -LIM.u_max, LIM.u_max)
            X = dyn.simulate(x, Ua[None])
            rc, tc = costs_for(other)
            rc = TaskCost(dyn, rc, Hh, Hh, other, ms, P.dt)
            ref = float(trajectory_costs(rc, tc, X, Ua[None, :, None])[0])
            assert ref == pytest.approx(alt, rel=1e-6)
            checked += 1
    assert ctrl.misses == 0
    assert len(ctrl.alt_iters) > 0 and max(ctrl.alt_iters) >= 1
    if margin == 1.0:            # any lower cost takes over (and back): this case has some
        assert checked >= 1
