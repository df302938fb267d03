"""dfsb.tasks.furuta_greybox: the grey-box upright model with the compliance as a hidden state.

Outside facts: MuJoCo's plant (``run_excitation``'s measured and true trajectories, the base
arm's true angle beta behind the compliance) and the simulator's linearised sample map
(``sample_jacobians``).
"""

import math

import numpy as np
import pytest

from dfsb.tasks import furuta_greybox as GB
from dfsb.control.estimate import encoder_variance
from dfsb.control.mpc import MPCSettings
from dfsb.plant.excitation import run_excitation
from dfsb.plant.params import FurutaParams
from dfsb.plant.sim import sample_jacobians

from test_learn import tiny  # noqa: F401  (the fixture: a PlanningDynamics with the loop's ARX rows)


P = FurutaParams()


@pytest.fixture(scope="module")
def sin_data():
    tr, truth = run_excitation("sin", 6.0, 3)
    return tr, truth


def test_fit_on_the_plant_recovers_the_compliance(sin_data):
    """From MuJoCo's measured alpha and theta only (a run that whirls over the top, max |theta|
    8.1 rad): every parameter near the config's (``plant_values``): the spring's frequency, the
    coupling and gravity terms within 5 %, the damping ratio z within 10 %, the pendulum's
    viscous and Coulomb friction within 20 %.  Before session 21 the hidden arm state left out the
    arm row's inertia change and Coriolis terms (``arm_states``' sigma): z 0.82, rho 1.10, c 0."""
    tr, truth = sin_data
    p, info = GB.fit([tr], P.dt)
    ref = GB.plant_values(P)
    assert info["cost"] < info["cost0"]
    ratio = dict(zip(GB.NAMES, p / np.where(ref == 0, 1.0, ref)))
    for name, tol in (("w", 0.05), ("rho", 0.05), ("kappa", 0.05), ("g0", 0.05), ("z", 0.1), ("c", 0.2), ("fc", 0.2)):
        assert abs(ratio[name] - 1) < tol, (name, ratio[name])
    # the arm estimate behind the compliance (as the fit builds it) beats taking it as the wrist (beta = alpha)
    al, th = tr.columns["alpha"], tr.columns["theta"]
    beta, _, _ = GB.arm_states(*p[:4], al, th, P.dt, sigma=GB._sigma(p))
    tb, ta = np.asarray(truth["beta"]), np.asarray(truth["alpha"])
    assert np.sqrt(np.mean((beta - tb) ** 2)) < 0.5 * np.sqrt(np.mean((ta - tb) ** 2))


def test_structure_with_the_config_values_predicts_the_plant(sin_data):
    """The model with the simulator's config values (``plant_values``), driven by the measured
    alpha, predicts MuJoCo's theta 15 samples ahead within 0.05 rad (RMS over starts), and the arm
    from ``arm_states`` follows the true beta (the twist beta - alpha to a twentieth, and five
    times closer than without the arm row's sigma terms)."""
    tr, truth = sin_data
    data = GB.Data.from_trajectories([tr], P.dt)
    p = GB.plant_values(P)
    starts = GB._starts(data, 15)
    r = GB.residuals(p, data, starts, 15).reshape(len(starts), 15)
    w = np.where(np.abs(np.angle(np.exp(1j * (np.asarray(tr.columns["theta"])[[k for _, k in starts]] - math.pi))))
                 < GB.NEAR, GB.NEAR_W, 1.0)
    assert np.sqrt(np.mean((r[:, -1] / np.sqrt(w)) ** 2)) < 0.05
    al, th = tr.columns["alpha"], tr.columns["theta"]
    tw = np.asarray(truth["beta"]) - np.asarray(truth["alpha"])
    rms = {}
    for sigma in (0.0, GB._sigma(p)):         # without and with the arm row's sigma terms
        beta, _, _ = GB.arm_states(*p[:4], al, th, P.dt, sigma=sigma)
        rms[sigma] = np.sqrt(np.mean((beta - np.asarray(truth["beta"])) ** 2))
    # measured: 0.011 rad without, 0.0009 with (twist 0.043 RMS)
    assert rms[GB._sigma(p)] < np.sqrt(np.mean(tw ** 2)) / 20
    assert rms[GB._sigma(p)] < rms[0.0] / 5


def test_sampled_upright_model_is_the_nonlinear_step(tiny):  # noqa: F811
    """GreyModel's rows [beta, beta', phi, phi'] equal one RK4 sample of the nonlinear model
    (Coulomb term 0) from a small deviation at upright, alpha lags held (to 1e-3 of the step's change)."""
    p = GB.plant_values(P)
    p[7] = 0.0
    for d in (0.0, 0.6, 1.5):
        p[2] = d
        m = GB.GreyModel(p, tiny, P.dt)
        s = np.zeros(m.n)
        s[:4] = [0.01, -0.05, 0.02, 0.1]
        s[m.ia:m.iu] = 0.004                  # alpha constant at 0.004 rad
        s[m.iu:] = 0.004
        nxt = m.A @ s + m.B * 0.004 + m.c
        a_next = (1 - (d % 1)) * nxt[m.ia + int(d)] + (d % 1) * nxt[m.ia + int(d) + 1]
        x = np.array([s[0], s[1], math.pi + s[2], s[3]])
        ref = GB.rk4(p, x, 0.004, a_next, P.dt)
        ref[2] -= math.pi
        step = np.abs(ref - s[:4]).max()
        assert np.abs(nxt[:4] - ref).max() < 1e-3 * step + 1e-9, (d, nxt[:4], ref)


def test_grey_lqg_with_the_config_values_stabilises_the_plant(tiny):  # noqa: F811
    """The LQR on the sampled model with the config values, behind its steady-state filter, closes
    the simulator's linearised plant with a spectral radius below 1 (as the oracle's own 0.976)."""
    p = GB.plant_values(P)
    m = GB.GreyModel(p, tiny, P.dt)
    K = m.lqr(MPCSettings(), P.dt)
    V = encoder_variance(P)
    L = GB.steady_gain(m, GB.process_noise(1e-3, V, P.dt), V)
    A, B, _ = sample_jacobians(P)
    assert GB.closed_loop_radius(m, K, L, A, B) < 1.0


def test_ekf_tracks_the_arm_and_the_pendulum_rate(sin_data):
    """The EKF with the config values, started 100 samples in and run 200 samples on MuJoCo's
    measured data: its arm angle within a third of the twist's RMS, its theta rate better than
    the one-step difference."""
    tr, truth = sin_data
    al, th = np.asarray(tr.columns["alpha"]), np.asarray(tr.columns["theta"])
    p = GB.plant_values(P)
    V = encoder_variance(P)
    f = GB.GreyEKF(p, GB.process_noise(2e-3, V, P.dt), V, P.dt)
    f.start(th, al, 100)
    eb, et, ed = [], [], []
    for j in range(101, 300):
        f.step(th, al)
        eb.append(f.x[0] - truth["beta"][j])
        et.append(f.x[3] - truth["theta_dot"][j])
        ed.append((th[j] - th[j - 1]) / P.dt - truth["theta_dot"][j])
    tw = np.asarray(truth["beta"][101:300]) - np.asarray(truth["alpha"][101:300])
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    assert rms(eb) < rms(tw) / 3
    assert rms(et) < rms(ed)


def test_compiled_theta_path_is_the_rk4_steps():
    """theta_path (compiled) equals ``rk4`` stepped in numpy under the same wrist angles."""
    p = GB.plant_values(P)
    x0 = np.array([0.1, 0.5, 2.0, 6.0])
    a = 0.3 * np.sin(np.arange(121) * 0.05)
    x, ref = x0.copy(), [x0[2]]
    for j in range(120):
        x = GB.rk4(p, x, a[j], a[j + 1], P.dt)
        ref.append(x[2])
    assert np.abs(GB.theta_path(p, x0, a, P.dt) - np.array(ref)).max() < 1e-12


def test_grey_guide_offsets_are_the_grey_step_minus_the_models(tiny, sin_data):  # noqa: F811
    """MPCSettings.grey_guide: the replan's stage offsets D_j are the grey box's Delta theta (numpy
    ``rk4`` from its filter's state, under the model's predicted alpha delayed by d) minus the
    model's own (``PlanningDynamics.simulate``, the reference step) along the warm start; planned
    with them, each stage's theta is the model's step + D_j."""
    from dfsb.control.mpc import MPCController, SetpointLimits
    from dfsb.tasks.furuta import swingup_costs
    from test_learn import TINY_SWING

    tr, _ = sin_data
    dyn = tiny
    lim = SetpointLimits.from_params(P)
    grey = GB.GreyBalance.fit([tr], dyn, MPCSettings(), encoder_variance(P), P.dt)
    assert grey is not None
    ctrl = MPCController(dyn, lim, lambda tgt: swingup_costs(dyn, TINY_SWING, P.dt, P.rate_max, tgt),
                         MPCSettings(horizon=8, alphas=(1.0,), budget_ms=None, grey_guide=True))
    ctrl.grey = grey
    H = 20
    U = 0.3 * np.sin(np.arange(H) * 0.2)
    ctrl.start(U, dyn.simulate(dyn.rest_state(), U)[0], math.pi, H)
    al, th = np.asarray(tr.columns["alpha"]), np.asarray(tr.columns["theta"])
    for k in range(6):                         # measured samples of a real run, the filter behind them
        ctrl.theta, ctrl.alpha = list(th[:40 + k]), list(al[:40 + k])
        ctrl.sent = list(np.asarray(tr.columns["u"])[:39 + k])
        grey.observe(ctrl.theta, ctrl.alpha)
    x = dyn.state_from_history(ctrl.theta, ctrl.alpha, ctrl.sent)
    planner = ctrl._planner()
    U0 = 0.2 * np.cos(np.arange(H) * 0.3)
    ctrl._grey_offsets(planner, x, U0)
    X0 = dyn.simulate(x, U0)[0]
    a = GB.delayed(np.r_[al[42:45], X0[1:, dyn.i_alpha]], grey.p[2])[2:]   # the last 3 measured, then predicted
    g, ref = grey.ekf.x.copy(), [grey.ekf.x[2]]
    for j in range(H):
        g = GB.rk4(grey.p, g, a[j], a[j + 1], P.dt)
        ref.append(g[2])
    D = np.diff(ref) - np.diff(X0[:, dyn.i_theta])
    assert np.abs(planner._D - D).max() < 1e-9 and np.abs(D).max() > 1e-6
    Xp, _ = planner.rollout(x, U0)
    for j in range(H):
        step = dyn.step_numpy(Xp[0, j:j + 1], U0[j:j + 1, None])[0]
        assert Xp[0, j + 1, dyn.i_theta] - step[dyn.i_theta] == pytest.approx(D[j], abs=1e-9)
    planner.set_stage_offsets(np.zeros(0))
    assert np.abs(planner.rollout(x, U0)[0][0] - X0).max() < 1e-10
