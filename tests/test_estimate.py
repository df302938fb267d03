"""dfsb.control.estimate: the extended Kalman filter and its history-state form.

Outside facts: the textbook Kalman filter (its covariance recursion P = (I - G C) P^-, written
here) and its steady state, the filter DARE (scipy.linalg.solve_discrete_are on (A', C')); a
pendulum theta'' = -(g / l) sin theta simulated with known noise; innovations of a filter whose
model and noise are the truth are white with unit variance.
"""

import math

import numpy as np
import scipy.linalg
import torch

from dfsb.control.estimate import ExtendedKalmanFilter, encoder_variance, history_ekf, rate
from dfsb.plant.params import FurutaParams

from test_learn import tiny  # noqa: F401  (the fixture: a small SP PlanningDynamics)


def _linear_system():
    dt = 0.01
    A = np.array([[1.0, dt, 0.0], [-0.3 * dt, 1.0 - 0.05 * dt, dt], [0.0, 0.0, 0.9]])
    B = np.array([0.0, 0.0, 0.1])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Q = np.diag([1e-8, 1e-5, 1e-6])
    R = np.diag([1e-6, 4e-6])
    return A, B, C, Q, R


def test_on_a_linear_model_it_is_the_kalman_filter():
    A, B, C, Q, R = _linear_system()
    rng = np.random.default_rng(0)
    x0, P0 = np.array([0.1, -0.2, 0.0]), np.diag([1e-3, 1e-2, 1e-3])
    ekf = ExtendedKalmanFilter(lambda x, u: A @ x + B * u, lambda x, u: A, Q, C, R, x0, P0)
    x, P = x0.copy(), P0.copy()                     # the textbook filter
    for k in range(400):
        u = math.sin(0.05 * k)
        y = rng.normal(size=2) * 1e-3 + np.array([0.1, 0.0])
        ekf.predict(u)
        x, P = A @ x + B * u, A @ P @ A.T + Q
        ekf.update(y)
        G = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        x, P = x + G @ (y - C @ x), (np.eye(3) - G @ C) @ P
        np.testing.assert_allclose(ekf.x, x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ekf.P, P, rtol=0, atol=1e-9)
    ekf.predict(0.0)                                # the steady state: the filter DARE's P^-
    Pss = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
    np.testing.assert_allclose(ekf.P, Pss, rtol=1e-6, atol=1e-12)


def _pendulum(steps=3000, seed=1):
    """theta'' = -(g/l) sin theta - b theta' + u (explicit Euler at 200 Hz), theta measured with
    N(0, r) noise, process noise N(0, q) on the rate; returns (f, F, Q, R, states, y, u)."""
    dt, w2, b, q, r = 0.005, 40.0, 0.2, 1e-4, 1e-6

    def f(x, u):
        return np.array([x[0] + dt * x[1], x[1] + dt * (-w2 * math.sin(x[0]) - b * x[1] + u)])

    def F(x, u):
        return np.array([[1.0, dt], [-dt * w2 * math.cos(x[0]), 1.0 - dt * b]])

    rng = np.random.default_rng(seed)
    x = np.array([2.5, 0.0])                        # large swings: sin is far from linear
    xs, ys, us = [], [], []
    for k in range(steps):
        u = 3.0 * math.sin(0.01 * k)
        xs.append(x)
        ys.append(x[0] + rng.normal(0.0, math.sqrt(r)))
        us.append(u)
        x = f(x, u) + np.array([0.0, rng.normal(0.0, math.sqrt(q))])
    return f, F, np.diag([0.0, q]), np.array([[r]]), np.array(xs), np.array(ys), np.array(us), dt


def test_on_a_nonlinear_pendulum_it_beats_the_measured_differences():
    f, F, Q, R, xs, ys, us, dt = _pendulum()
    ekf = ExtendedKalmanFilter(f, F, Q, np.array([[1.0, 0.0]]), R, np.array([ys[0], 0.0]), np.diag([R[0, 0], 10.0]))
    ekf.update([ys[0]])
    est = [ekf.x.copy()]
    for k in range(1, len(ys)):
        ekf.predict(us[k - 1])
        ekf.update([ys[k]])
        est.append(ekf.x.copy())
    est = np.array(est)[100:]
    truth = xs[100:]
    diff_rate = (ys[100:] - ys[99:-1]) / dt
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rms(est[:, 1] - truth[:, 1]) < 0.3 * rms(diff_rate - truth[:, 1])
    assert rms(est[:, 0] - truth[:, 0]) < rms(ys[100:] - truth[:, 0])
    assert abs(truth[:, 0]).max() > 2.0                # it did swing far from linear


def test_innovations_are_white_with_unit_variance_on_the_models_own_data():
    f, F, Q, R, xs, ys, us, dt = _pendulum(steps=4000, seed=2)
    ekf = ExtendedKalmanFilter(f, F, Q, np.array([[1.0, 0.0]]), R, xs[0], np.diag([1e-8, 1e-8]))
    z = [ekf.update([ys[0]])[0]]
    for k in range(1, len(ys)):
        ekf.predict(us[k - 1])
        z.append(ekf.update([ys[k]])[0])
    z = np.array(z)
    assert abs(np.var(z) - 1.0) < 0.1                 # 4000 samples: sd of the variance ~0.02
    assert abs(np.mean(z[1:] * z[:-1])) < 0.06         # lag-1 autocorrelation ~0


def test_history_ekf_on_a_learned_model_is_consistent_on_its_own_data(tiny):  # noqa: F811
    """On data simulated from the learned model itself (its mean, the filter's process noise,
    encoder-sized readings) the history filter's innovations have unit variance, and its rate
    beats the one-step difference."""
    dyn = tiny
    p = FurutaParams()
    v = encoder_variance(p)
    assert math.isclose(v, (2 * math.pi / 4096) ** 2 / 12 + 2e-4 ** 2)
    x0 = dyn.rest_state(theta=0.3)
    ekf = history_ekf(dyn, x0, v, q_alpha=1e-7, variance=False)
    rng = np.random.default_rng(4)
    x = x0.copy()
    zs, err_f, err_d, prev_y, u_prev = [], [], [], None, 0.0
    for k in range(600):
        u = 0.8 * math.sin(0.03 * k)
        y = np.array([x[dyn.i_theta], x[dyn.i_alpha]]) + rng.normal(0.0, math.sqrt(v), 2)
        if k:
            ekf.predict(u_prev)
        zs.append(ekf.update(y))
        if prev_y is not None and k > 50:
            true_rate = (x[0] - x[1]) / p.dt                 # the history's own newest difference
            h = ekf.x[dyn.slices["theta"]]
            err_f.append((h[0] - h[1]) / p.dt - true_rate)
            err_d.append((y[0] - prev_y[0]) / p.dt - true_rate)
        Qk = ekf.Q(x, u)
        w = np.zeros(dyn.n)
        w[dyn.i_theta] = rng.normal(0.0, math.sqrt(Qk[dyn.i_theta, dyn.i_theta]))
        w[dyn.i_alpha] = rng.normal(0.0, math.sqrt(Qk[dyn.i_alpha, dyn.i_alpha]))
        x = dyn.step_numpy(x[None], np.array([[u]]))[0] + w
        prev_y, u_prev = y, u
    z = np.array(zs[20:])
    assert np.all(np.abs(np.var(z, axis=0) - 1.0) < 0.2)
    assert np.sqrt(np.mean(np.square(err_f))) < 0.85 * np.sqrt(np.mean(np.square(err_d)))
    # the autograd Jacobian the filter linearises with is the finite-difference one
    J = ekf.jac(x, 0.1)
    eps = 1e-6
    Jn = np.stack([(ekf.f(x + eps * e, 0.1) - ekf.f(x - eps * e, 0.1)) / (2 * eps) for e in np.eye(dyn.n)], 1)
    np.testing.assert_allclose(J, Jn, atol=1e-5)
    assert torch.is_grad_enabled()


def test_rate_is_exact_for_quadratic_motion():
    dt = 0.01
    t = -np.arange(3) * dt                            # newest first
    h = 1.0 + 2.0 * t + 3.0 * t ** 2
    assert math.isclose(rate(h, dt), 2.0, abs_tol=1e-9)
