"""bench/upright_models.py: the upright linearisations learned from data (docs/learn.md, "A better
upright linearisation (session 12, uprightlin)").

Outside facts: a known linear system in the history state (a model's linearisation with its
stiffness changed by a known amount) whose simulated data the fits must recover.
"""

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from dfsb.data import Trajectory

from test_learn import P, tiny  # noqa: F401  (the fixture)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
_spec = importlib.util.spec_from_file_location("upright_models", ROOT / "bench" / "upright_models.py")
UM = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(UM)

STIFF = 25.0       # rad/s^2 per rad added to the true system's theta row


def _truth(dyn):
    """(A, B, c) of a known system: dyn's upright linearisation with STIFF more stiffness."""
    A, B, c = UM.linearisation(dyn)
    A = A.copy()
    A[dyn.i_theta] += STIFF * P.dt ** 2 * UM.theta_basis(dyn)[0]
    return A, B, c


def _data(dyn, A, B, c, runs=12, steps=60, seed=0):
    """Trajectories of the affine system from small upright offsets under random set-points:
    theta_k = pi + d_k[theta], alpha_k = d_k[alpha], every history consistent with the state."""
    rng = np.random.default_rng(seed)
    it, ia = dyn.i_theta, dyn.i_alpha
    out = []
    for _ in range(runs):
        d = np.zeros(dyn.n)
        d[dyn.slices["theta"]] = rng.uniform(-0.05, 0.05)
        th, al, u = [], [], []
        for _ in range(steps):
            th.append(math.pi + d[it])
            al.append(d[ia])
            u.append(float(np.clip(0.1 * rng.standard_normal() - 2.0 * d[it], -1.0, 1.0)))
            d = c + A @ d + B * u[-1]
        keep = np.abs(np.asarray(th) - math.pi) < 1.0
        n = int(np.argmin(keep)) if not keep.all() else len(th)
        if n > 30:
            out.append(Trajectory(t=np.arange(n) * P.dt, columns={
                "theta": np.asarray(th[:n]), "alpha": np.asarray(al[:n]), "u": np.asarray(u[:n])}))
    return out


def test_multistep_fit_recovers_a_known_stiffness(tiny):  # noqa: F811
    A, B, c = _truth(tiny)
    trajs = _data(tiny, A, B, c)
    fitted, info = UM.multistep_dynamics(tiny, trajs, horizon=10)
    assert info["rows"] >= 10
    A2, B2, c2 = UM.linearisation(fitted)
    it = tiny.i_theta
    # its 10-step predictions match the known system's on fresh data, the dyn's own do not
    test = _data(tiny, A, B, c, runs=6, seed=1)
    D0, U, Y = UM.segments(tiny, test, 10)
    A0, B0, c0 = UM.linearisation(tiny)

    def err(Am, Bm, cm):
        d = D0
        for j in range(10):
            d = cm + d @ Am.T + U[:, j:j + 1] * Bm
        return np.sqrt(np.mean((d[:, it] - Y[:, -1]) ** 2))

    assert err(A2, B2, c2) < 0.2 * err(A0, B0, c0)
    # the stiffness within 20 % (the prior shrinks it towards the model's), the unstable pole
    # nearer the known system's than the model's own
    assert info["p_over_prior"][0] * UM.PRIOR_STIFF == pytest.approx(STIFF, rel=0.2)
    eig = [np.abs(np.linalg.eigvals(m)).max() for m in (A, A2, A0)]
    assert abs(eig[1] - eig[0]) < 0.25 * abs(eig[2] - eig[0])


def test_multistep_fit_without_data_is_the_model_itself(tiny):  # noqa: F811
    fitted, info = UM.multistep_dynamics(tiny, [], horizon=10)
    A, B, c = UM.linearisation(tiny)
    A2, B2, c2 = UM.linearisation(fitted)
    assert info["rows"] == 0
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_array_equal(B, B2)


def test_true_closed_loop_predicts_the_plant_under_a_history_gain(tiny):  # noqa: F811
    """The closed loop of ``true_closed_loop`` (the simulator's linearisation, the history shifts)
    against MuJoCo under the same gain, ideal encoder, no noise, no Coulomb friction, no clamp,
    from upright + 0.01 rad: theta agrees within 5 % of its excursion over 30 samples."""
    from dfsb.control.mpc import MPCSettings, lqr_terms
    from dfsb.plant.sim import FurutaPlant, sample_jacobians

    prm = P.replace(friction2=0.0, counts_per_rev=0, noise_std=0.0)
    Ao, Bo, zs = sample_jacobians(prm)
    t = lqr_terms(tiny, math.pi, MPCSettings(), P.dt)
    K, xs = t["K"], t["xs"]
    Acl = UM.true_closed_loop(K, tiny, Ao, Bo)
    X = np.zeros(len(Acl))
    X[2] = 0.01
    X[len(zs) + tiny.slices["theta"].start:len(zs) + tiny.slices["theta"].stop] = 0.01
    plant = FurutaPlant(prm, seed=0)
    obs = plant.reset(initial_theta=math.pi + 0.01)
    th, al, sent, lin, true = [obs[1]], [obs[0]], [], [], []
    for _ in range(30):
        u = float(-(K @ (tiny.state_from_history(th, al, sent) - xs))[0])
        obs = plant.step(u)
        sent.append(u)
        al.append(obs[0])
        th.append(obs[1])
        X = Acl @ X
        lin.append(X[2])
        true.append(plant.true_state()[2] - math.pi)
    lin, true = np.asarray(lin), np.asarray(true)
    assert np.abs(lin - true).max() < 0.05 * max(np.abs(true).max(), 0.01)


# ------------------------------------------------------------------ robust gains (session 13, robustgain)


def _physics(dyn):
    from dfsb.control.mpc import balance_candidates

    return balance_candidates(dyn)["physics"]


def test_posterior_theta_row_matches_finite_differences_of_the_gp(tiny):  # noqa: F811
    """Mean and variance of v'[a, b] (a random direction v) from ``posterior_theta_row`` against
    central differences of the GP itself at the upright rest state: the compiled mean
    (``step_numpy``) for the mean, and the joint posterior of f(w* + h v), f(w* - h v) (k(., .)
    - k(., X)(K + s^2 I)^-1 k(X, .), R&W eq. 2.24) for the variance."""
    import torch

    dyn = _physics(tiny)
    m, C = UM.posterior_theta_row(dyn)
    xs = dyn.rest_state(theta=math.pi)
    A, B, _ = UM.linearisation(dyn)
    it = dyn.i_theta
    # the mean is the linearisation's theta row without the shift theta_k -> theta_{k+1}
    np.testing.assert_allclose(m[:-1] + np.eye(dyn.n)[it], A[it], atol=1e-9)
    rng = np.random.default_rng(3)
    v = np.zeros(dyn.n + 1)
    v[dyn.slices["theta"]] = rng.standard_normal(dyn.slices["theta"].stop)
    v[dyn.slices["alpha"]] = rng.standard_normal(dyn.slices["alpha"].stop - dyn.slices["alpha"].start)
    v /= np.linalg.norm(v)
    h = 1e-4
    step = [dyn.step_numpy((xs + s * h * v[:-1])[None], np.array([[s * h * v[-1]]]))[0, it] for s in (1, -1)]
    assert (step[0] - step[1]) / (2 * h) - v[:-1] @ np.eye(dyn.n)[it] == pytest.approx(v @ m, rel=1e-4, abs=1e-7)
    gp = dyn.model.gp
    W = torch.cat([dyn.model.prepare(dyn.window(torch.from_numpy((xs + s * h * v[:-1])[None]),
                                                torch.full((1, 1), s * h * v[-1], dtype=torch.float64)))
                   for s in (1, -1)])
    with torch.no_grad():
        L, _ = gp._factor()
        Kx = gp.kernel(W, gp.X)
        Vs = torch.linalg.solve_triangular(L, Kx.T, upper=False)
        S = (gp.kernel(W, W) - Vs.T @ Vs).numpy() * float(gp.y_scale) ** 2
    var_fd = (S[0, 0] + S[1, 1] - 2 * S[0, 1]) / (2 * h) ** 2
    assert v @ C @ v == pytest.approx(var_fd, rel=2e-2)


def test_posterior_models_average_to_the_posterior_mean(tiny):  # noqa: F811
    """The sampled models' theta rows average to the posterior mean's linearisation within
    sampling error (4 standard errors per entry), every other row is the linearisation's."""
    dyn = _physics(tiny)
    A, B, _ = UM.linearisation(dyn)
    m, C = UM.posterior_theta_row(dyn)
    S = 400
    ms = UM.posterior_models(dyn, S, seed=1)
    it = dyn.i_theta
    rows = np.array([np.r_[Ai[it], Bi[it, 0]] for Ai, Bi in ms])
    se = np.sqrt(np.clip(np.diag(C), 0, None) / S)
    assert np.all(np.abs(rows.mean(0) - np.r_[A[it], B[it]]) <= 4 * se + 1e-12)
    np.testing.assert_allclose(np.cov(rows.T), C, atol=0.25 * np.abs(C).max())
    other = np.arange(dyn.n) != it
    for Ai, Bi in ms[:5]:
        np.testing.assert_array_equal(Ai[other], A[other])
        np.testing.assert_array_equal(Bi[other, 0], B[other])


def test_shifted_lags_delay_an_fir_by_one_sample():
    """``_shift_lags`` with f = 1 is the same FIR one sample later (y_k = sum c_j x_{k-j-1}), f = -1
    one sample earlier where that fits, and both keep the sum (the DC gain)."""
    c = np.array([0.5, 0.3, -0.2, 0.1, 0.0])
    np.testing.assert_allclose(UM._shift_lags(c, 1.0), [0.0, 0.5, 0.3, -0.2, 0.1])
    np.testing.assert_allclose(UM._shift_lags(np.r_[0.0, c[:4]], -1.0), c[:4].tolist() + [0.0])
    for f in (0.5, -0.5, 0.3):
        assert UM._shift_lags(c, f).sum() == pytest.approx(c.sum())


def test_shaped_weights_price_the_third_difference(tiny):  # noqa: F811
    """On the set-points u_j = (j dt)^3 (a constant third difference 6 dt^3) the jerk term adds
    r_jerk (6 dt^3 / dt^3)^2 = 36 r_jerk to the stage cost; with r_jerk = 0 the cost is lqr_terms'."""
    from dfsb.control.mpc import MPCSettings, lqr_terms

    dt = P.dt
    t = lqr_terms(tiny, math.pi, MPCSettings(), dt)
    sent = [(j * dt) ** 3 for j in range(12)]
    uk = (12 * dt) ** 3
    th = [math.pi] * 13
    al = [0.0] * 13
    z = np.r_[UM.augmented_state(tiny, th, al, sent) - np.r_[t["xs"], 0.0], uk]
    nu = tiny.slices["u_past"].stop - tiny.slices["u_past"].start
    assert z[-2] == pytest.approx(sent[-(nu + 1)])

    def cost(r):
        Q, R, N = UM.shaped_weights(t["Q"], t["R"], t["N"], tiny, dt, r)
        Z = np.block([[Q, N], [N.T, R]])
        return z @ Z @ z

    r = 1e-8
    assert cost(r) - cost(0.0) == pytest.approx(36 * r, rel=1e-6)
    n = tiny.n
    zz = np.r_[z[:n], z[-1]]
    Z0 = np.block([[t["Q"], t["N"]], [t["N"].T, t["R"]]])
    assert cost(0.0) == pytest.approx(zz @ Z0 @ zz + 1e-6 * z[n] ** 2, rel=1e-9)


def test_structural_servo_gain_is_the_model_driven_by_a_scaled_set_point(tiny):  # noqa: F811
    """``structural_models``' servo-gain pair (x0.9, x1.1) is the learned linearisation driven by
    0.9 u and 1.1 u: from upright rest under the same set-points their theta and alpha
    trajectories equal the nominal model's under the scaled set-points (the theta row reads the
    set-point only through alpha).  And the ``gain_family`` member picked for the smallest worst
    radius on them is the loop's own gain or one with a smaller worst radius."""
    from dfsb.control.mpc import MPCSettings

    dyn = _physics(tiny)
    A, B, fam = UM.gain_family(dyn, MPCSettings(), P.dt)
    assert B[dyn.i_theta, 0] == 0.0
    models = UM.structural_models(A, B, dyn)
    u = 0.2 * np.sin(0.3 * np.arange(40))
    keep = np.r_[np.arange(dyn.slices["theta"].start, dyn.slices["theta"].stop),
                 np.arange(dyn.slices["alpha"].start, dyn.slices["alpha"].stop)]
    for (Ag, Bg), g in zip(models[2:4], (0.9, 1.1)):
        x, y = np.zeros(len(A)), np.zeros(len(A))
        for uk in u:
            x = Ag @ x + Bg[:, 0] * uk
            y = A @ y + B[:, 0] * g * uk
            np.testing.assert_allclose(x[keep], y[keep], atol=1e-12)
    worst = [UM.worst_radius(K, models[2:4]) for _, K in fam]
    assert fam[0][0] == "acc 1e-05" and min(worst) <= worst[0]


def test_an_unread_extra_lag_leaves_the_closed_loops_unchanged(tiny):  # noqa: F811
    """A gain [K, 0] on the ``augment_u_lags`` state has the spectral radius of K on the learned
    model and (``augmented_view``) on the simulator's linearisation: a delay line nothing reads
    only adds eigenvalues at 0."""
    from dfsb.control.mpc import MPCSettings, lqr_terms
    from dfsb.plant.sim import sample_jacobians

    t = lqr_terms(tiny, math.pi, MPCSettings(), P.dt)
    Aa, Ba = UM.augment_u_lags(t["A"], t["B"], tiny)
    Ka = np.c_[t["K"], 0.0]

    def radius(M):
        return np.abs(np.linalg.eigvals(M)).max()

    assert radius(Aa - Ba @ Ka) == pytest.approx(radius(t["A"] - t["B"] @ t["K"]), rel=1e-9)
    Ao, Bo, _ = sample_jacobians(P)
    assert radius(UM.true_closed_loop(Ka, UM.augmented_view(tiny), Ao, Bo)) == pytest.approx(
        radius(UM.true_closed_loop(t["K"], tiny, Ao, Bo)), rel=1e-9)
