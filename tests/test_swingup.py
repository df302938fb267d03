"""The iLQG swing-up (dfsb.tasks.furuta on dfsb.control) on a tiny SP model trained here on a few hundred windows.

References are independent of the planner: ``dfsb.rollout.rollout`` for the planning
dynamics, central finite differences and ``torch.func`` (``control.dynamics_jacobians``) for the
Jacobian, ``gp.mean_function`` for the compiled GP mean, torch autograd for the cost derivatives.
"""

import json
import math

import numpy as np
import pytest
import torch

from dfsb.arx import ARXModel
from dfsb.control import (PenaltyCost, PlanningDynamics, dynamics_jacobians, finite_difference_jacobians,
                          running_cost_derivatives, wrap_angle)
from dfsb.data import Trajectory
from dfsb.errors import DfsbError
from dfsb.experiments import make_model
from dfsb.model import DynamicsModel
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams
from dfsb.rollout import history_needed, rollout
from dfsb.gp import CompiledMean
from dfsb.tasks.furuta import (
    SwingupSettings,
    initial_guesses,
    plan_swingup,
    swingup_command,
    swingup_costs,
    swingup_mpc,
    swingup_on_plant,
    with_trajectory_data,
)

P = FurutaParams()
TINY = SwingupSettings(horizon=50, tail=10, max_iter=6, starts=1)


@pytest.fixture(scope="module")
def tiny():
    """A 4-lag SP model on ~300 windows of 6 s of plant data, with its alpha ARX."""
    tr, _ = run_excitation("sin", 6.0, 3)
    model = make_model("sp", 4, tr.dt)
    model.fit([tr], max_points=300, max_iter=15, seed=0)
    arx = ARXModel.fit([tr], "alpha", "u", na=2, nb=3)
    model.attach_arx(arx)
    return model, arx, tr


def smooth_setpoints(H, seed, amp=0.8):
    rng = np.random.default_rng(seed)
    t = np.arange(H) * P.dt
    u = sum(rng.uniform(0.1, 0.4) * np.sin(2 * np.pi * f * t + rng.uniform(0, 6)) for f in (0.9, 1.4, 2.1))
    return amp * u / max(1.0, np.abs(u).max())


def rest_trajectory(U, L, theta0):
    """A file holding the rest history (L+1 samples) then the set-points U: what rollout() reads."""
    H = len(U)
    n = L + H + 1
    theta = np.full(n, theta0)
    return Trajectory(t=np.arange(n) * P.dt,
                      columns={"alpha": np.zeros(n), "theta": theta,
                               "u": np.concatenate([np.zeros(L), U, [0.0]])})


@pytest.mark.parametrize("theta0", [0.0, 3.0 + 4 * math.pi])
@pytest.mark.parametrize("fast", [True, False])
def test_planning_dynamics_reproduces_rollout(tiny, theta0, fast):
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx, fast=fast)
    H = 60
    U = smooth_setpoints(H, 1)
    X = dyn.simulate(dyn.rest_state(theta=theta0), U)[0]
    L = history_needed(model)
    ref = rollout(model, rest_trajectory(U, L, theta0), H, starts=[L], predictors={"alpha": arx})
    assert np.abs(X[1:, dyn.i_theta] - ref.mean[0]).max() < 1e-9
    # the torch path (autograd mode) is the same function
    with torch.enable_grad():
        x = torch.from_numpy(X[:-1])
        Xt = dyn(x, torch.from_numpy(U[:, None])).detach().numpy()
    assert np.abs(Xt - X[1:]).max() < 1e-9
    # alpha is the ARX's open-loop prediction, and the histories shift
    assert np.allclose(X[1:, dyn.i_alpha + 1], X[:-1, dyn.i_alpha])
    assert np.allclose(X[1:, dyn.i_u], U)


def test_compiled_mean_equals_the_gp_mean(tiny):
    model, _, tr = tiny
    cm = CompiledMean(model.gp)
    assert cm.generic == 0  # every term of the SP kernel is compiled
    W = model.prepare(model.windows([tr], max_points=200).X)
    W = torch.cat([W, W + 0.3 * torch.randn(W.shape, generator=torch.Generator().manual_seed(0),
                                            dtype=torch.float64)])
    with torch.no_grad():
        ref = model.gp.mean_function()(W)
    assert torch.allclose(cm(W), ref, atol=1e-10, rtol=0)
    assert np.allclose(cm.numpy(W.numpy()), ref.numpy(), atol=1e-10, rtol=0)


def test_numpy_wrap_is_model_prepare(tiny):
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx)
    W = torch.from_numpy(np.random.default_rng(0).uniform(-20, 20, (200, dyn.window_dim)))
    assert torch.equal(torch.from_numpy(dyn.prepare_numpy(W.numpy().copy())), model.prepare(W))


def test_exact_jacobian_equals_finite_differences_and_autodiff(tiny):
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx)
    rng = np.random.default_rng(2)
    X = dyn.simulate(dyn.rest_state(), smooth_setpoints(40, 2))[0][:-1]
    X = X + rng.normal(0, 0.05, X.shape)
    X[:, dyn.slices["theta"]] += rng.uniform(-2.5, 2.5, (X.shape[0], 1))  # away from the wrap
    U = rng.uniform(-1, 1, (X.shape[0], 1))
    fx, fu = dyn.jacobians(torch.from_numpy(X), torch.from_numpy(U))
    gx, gu = finite_difference_jacobians(dyn, X, U, eps=1e-6)
    scale = max(np.abs(fx).max(), 1.0)
    assert np.abs(fx - gx).max() < 1e-6 * scale
    assert np.abs(fu - gu).max() < 1e-6 * scale
    ax, au = dynamics_jacobians(dyn, torch.from_numpy(X), torch.from_numpy(U), "rev")
    assert np.abs(fx - ax.numpy()).max() < 1e-10
    assert np.abs(fu - au.numpy()).max() < 1e-10
    # only the theta_{k+1} row is state dependent; the rest is the constant shift/ARX matrix
    rows = np.arange(dyn.n) != dyn.i_theta
    assert np.array_equal(fx[:, rows], np.broadcast_to(dyn.A[rows], fx[:, rows].shape))


def test_penalty_cost_derivatives_match_autograd(tiny):
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx)
    rc, _ = swingup_costs(dyn, SwingupSettings(acc_max=50.0), P.dt, P.rate_max, math.pi)
    assert isinstance(rc, PenaltyCost)
    rng = np.random.default_rng(4)
    X = rng.normal(0, 0.3, (30, dyn.n))
    U = rng.normal(0, 0.3, (30, 1))  # rates of tens of rad/s: the hinges are active
    exact = rc.derivatives(X, U)
    ref = running_cost_derivatives(lambda x, u, k: rc(x, u, k), torch.from_numpy(X), torch.from_numpy(U))
    for a, b in zip(exact, ref):
        assert np.allclose(a, b, rtol=1e-9, atol=1e-6)


def test_terminal_arm_weight_adds_alpha_squared_only(tiny):
    """q_alpha_end > 0: the terminal cost grows by q_alpha_end alpha_H^2 / 2 (QuadraticTerminalCost's
    one half), nothing else; 0 (the default) is the old cost."""
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx)
    _, t0 = swingup_costs(dyn, SwingupSettings(acc_max=50.0), P.dt, P.rate_max, math.pi)
    _, t1 = swingup_costs(dyn, SwingupSettings(acc_max=50.0, q_alpha_end=40.0), P.dt, P.rate_max, math.pi)
    d = t1.Qf - t0.Qf
    assert d[dyn.i_alpha, dyn.i_alpha] == 40.0
    d[dyn.i_alpha, dyn.i_alpha] = 0.0
    assert not d.any() and np.array_equal(t0.x_ref, t1.x_ref) and t1.x_ref[dyn.i_alpha] == 0.0


def test_plan_respects_the_box_and_guesses_the_rate(tiny):
    model, arx, _ = tiny
    G = initial_guesses(100, P.dt, P.u_max, P.rate_max, P.pendulum_period)
    assert np.abs(G).max() <= P.u_max + 1e-12
    assert np.abs(np.diff(G, axis=1, prepend=0.0)).max() <= P.rate_max * P.dt + 1e-12
    dyn = PlanningDynamics(model, arx)
    plan = plan_swingup(dyn, P, SwingupSettings(horizon=60, max_iter=8, starts=1, targets=(math.pi,)))
    assert plan.U.shape == (60,)
    assert np.abs(plan.U).max() <= P.u_max + 1e-12
    assert np.allclose(dyn.simulate(dyn.rest_state(), plan.U)[0], plan.X, atol=1e-9)


def test_end_to_end_on_the_plant_writes_figure_and_keys(tiny, tmp_path):
    model, arx, _ = tiny
    res = swingup_on_plant(model, arx, tmp_path, seed=0, quick=True, quiet=True, settings=TINY, gif=False)
    keys = res["keys"]
    assert set(keys) == {"success", "final_theta_error", "predicted_vs_plant_rmse"}
    assert isinstance(keys["success"], bool)
    assert 0.0 <= keys["final_theta_error"] <= math.pi
    assert np.isfinite(keys["predicted_vs_plant_rmse"])
    assert (tmp_path / "fig5_swingup.png").stat().st_size > 10_000
    assert res["detail"]["note"]
    assert len(res["detail"]["theta_plan"]) == TINY.horizon + 1
    json.dumps(res)  # results.json takes it as it is


def test_swingup_command_writes_json_and_needs_the_arx(tiny, tmp_path, capsys):
    model, _, _ = tiny
    path = tmp_path / "sp.pt"
    model.save(path)
    res = swingup_command(path, tmp_path / "out", seed=1, quiet=True, settings=TINY)
    saved = json.loads((tmp_path / "out" / "swingup.json").read_text())
    assert saved["swingup"] == res["keys"]
    assert (tmp_path / "out" / "fig5_swingup.png").exists()
    assert "swing-up" in capsys.readouterr().out
    bare = DynamicsModel.load(path)
    bare.config.extra.pop("arx")
    bare.save(tmp_path / "bare.pt")
    with pytest.raises(DfsbError, match="no ARX model"):
        swingup_command(tmp_path / "bare.pt", tmp_path / "out2", quiet=True, settings=TINY)


def test_wrap_angle():
    assert np.allclose(wrap_angle([math.pi, -math.pi, 3 * math.pi + 0.1, 0.2]), [-math.pi, -math.pi, -math.pi + 0.1, 0.2])


def test_with_trajectory_data_conditions_on_a_run_without_refitting(tiny):
    model, arx, tr = tiny
    run = Trajectory(t=tr.t[:80], columns={k: v[:80] for k, v in tr.columns.items()})
    new = with_trajectory_data(model, run)
    assert new.gp.X.shape[0] == model.gp.X.shape[0] + 80 - 1
    assert torch.equal(new.gp.log_noise, model.gp.log_noise)
    assert model.gp.X.shape[0] == 300  # the original is untouched
    w = new.windows([run], max_points=None)
    before = np.abs(model.predict(w.X, with_var=False)[0].numpy() - w.y).mean()
    after = np.abs(new.predict(w.X, with_var=False)[0].numpy() - w.y).mean()
    assert after < before


def test_mpc_diagnostic_runs_and_replans(tiny):
    model, arx, _ = tiny
    r = swingup_mpc(model, arx, replan_every=10, settings=SwingupSettings(horizon=40, tail=5, max_iter=3, starts=1,
                                                                          targets=(math.pi,)),
                    iterations=2, min_remaining=15)
    assert r["replans"] == 2  # at steps 10 and 20; step 30 leaves fewer than 15 steps
    assert r["theta"].shape == (46,)
    assert np.abs(r["u_sent"]).max() <= P.u_max + 1e-12


@pytest.mark.parametrize("k", [0, 1, 3, 40])
def test_state_from_history_is_the_newest_first_window(tiny, k):
    """s_k = [theta_k..theta_{k-M}, alpha_k.., u_{k-1}..], rest before the start, set-points 0."""
    model, arx, _ = tiny
    dyn = PlanningDynamics(model, arx)
    rng = np.random.default_rng(k)
    theta, alpha, sent = rng.standard_normal(k + 1), rng.standard_normal(k + 1), rng.standard_normal(k)
    x = dyn.state_from_history(theta, alpha, sent)
    for name, h, lag0 in (("theta", theta, 0), ("alpha", alpha, 0), ("u_past", sent, 1)):
        sl = dyn.slices[name]
        for j in range(sl.stop - sl.start):
            i = k - lag0 - j
            want = (h[max(i, 0)] if name != "u_past" else (h[i] if i >= 0 else 0.0))
            assert x[sl.start + j] == want
