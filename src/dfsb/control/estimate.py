"""State estimates from measured positions: an extended Kalman filter, generic and on the
planning history state (docs/learn.md, "A state estimate at the switch (session 14, nlfilter)").

``ExtendedKalmanFilter``: x_{k+1} = f(x_k, u_k) + w_k, w_k ~ N(0, Q(x_k, u_k));
y_k = C x_k + v_k, v_k ~ N(0, R).  Predict with F = df/dx at (x_k, u_k):
x^- = f(x, u), P^- = F P F' + Q; update: S = C P^- C' + R, G = P^- C' S^-1,
x = x^- + G (y - C x^-), P = (I - G C) P^- (I - G C)' + G R G' (Joseph form).  On a linear f it
is the Kalman filter.

``history_ekf``: the filter on a ``PlanningDynamics`` (the learned model's nonlinear mean on the
history state s = [theta_k.., alpha_k.., u_{k-1}..]): y = the newest theta and alpha, process
noise only on the two rows the models predict (theta_{k+1}: the GP's latent variance at the
window plus its noise less the measurement's share; alpha_{k+1}: ``q_alpha``), none on the
history shifts and the set-points (known exactly).  Its estimate s^ is what a history-state gain
reads in place of ``state_from_history``; the filtered positions are in s^'s histories.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["ExtendedKalmanFilter", "encoder_variance", "history_ekf", "rate"]


def encoder_variance(params) -> float:
    """Variance of one encoder reading's error: a uniform count (step^2 / 12) plus the additive
    noise (noise_std^2)."""
    return params.encoder_step ** 2 / 12 + params.noise_std ** 2


class ExtendedKalmanFilter:
    """The EKF of the module docstring.  ``f(x, u) -> x+`` and ``jac(x, u) -> F`` on 1-D
    arrays; ``Q(x, u) -> (n, n)`` (or a constant array); ``C`` (p, n), ``R`` (p, p)."""

    def __init__(self, f, jac, Q, C, R, x0, P0):
        self.f, self.jac = f, jac
        self.Q = Q if callable(Q) else (lambda x, u, _Q=np.asarray(Q, dtype=np.float64): _Q)
        self.C, self.R = np.atleast_2d(np.asarray(C, dtype=np.float64)), np.atleast_2d(np.asarray(R, dtype=np.float64))
        self.x = np.asarray(x0, dtype=np.float64).copy()
        self.P = np.asarray(P0, dtype=np.float64).copy()

    def predict(self, u) -> np.ndarray:
        F = self.jac(self.x, u)
        Qk = self.Q(self.x, u)
        self.x = np.asarray(self.f(self.x, u), dtype=np.float64)
        self.P = F @ self.P @ F.T + Qk
        return self.x

    def update(self, y) -> np.ndarray:
        """Corrects x with the measurement y; returns the normalised innovation L^-1 (y - C x^-)
        (S = L L'): N(0, I) when the model and noise are right."""
        C, R = self.C, self.R
        nu = np.atleast_1d(np.asarray(y, dtype=np.float64)) - C @ self.x
        S = C @ self.P @ C.T + R
        G = np.linalg.solve(S, C @ self.P).T          # P C' S^-1 (S, P symmetric)
        self.x = self.x + G @ nu
        I_GC = np.eye(len(self.x)) - G @ C
        self.P = I_GC @ self.P @ I_GC.T + G @ R @ G.T
        self.P = 0.5 * (self.P + self.P.T)
        return np.linalg.solve(np.linalg.cholesky(S), nu)


def history_ekf(dyn, x0: np.ndarray, meas_var: float, q_alpha: float, variance: bool = True,
                q_floor: float | None = None) -> ExtendedKalmanFilter:
    """The EKF on ``dyn`` (a ``PlanningDynamics``) from the history state ``x0``
    (``state_from_history`` of the measurements), each measured entry with variance
    ``meas_var`` (``encoder_variance``), the set-points exact.  Process noise on theta_{k+1}:
    the GP's latent variance at the window (``variance``) plus max(sigma_n^2 - 2 meas_var,
    ``q_floor``) (the targets Delta theta carry two readings' error; ``q_floor`` defaults to
    ``meas_var``); on alpha_{k+1}: ``q_alpha`` (e.g. the ARX's one-step residual variance)."""
    n, it, ia = dyn.n, dyn.i_theta, dyn.i_alpha
    gp = dyn.model.gp
    base = max(float(gp.target_noise_var) - 2.0 * meas_var, meas_var if q_floor is None else q_floor)
    var = gp.variance_function() if variance else None     # standardised units (x y_scale^2)
    scale2 = float(gp.y_scale) ** 2

    def f(x, u):
        return dyn.step_numpy(x[None], np.array([[float(u)]]))[0]

    def jac(x, u):
        fx, _ = dyn.jacobians(torch.from_numpy(x[None]), torch.tensor([[float(u)]], dtype=torch.float64))
        return fx[0]

    def Q(x, u):
        Qk = np.zeros((n, n))
        q = base
        if var is not None:
            with torch.no_grad():
                W = dyn.window(torch.from_numpy(x[None]), torch.tensor([[float(u)]], dtype=torch.float64))
                q += scale2 * float(var(dyn.model.prepare(W))[0])
        Qk[it, it], Qk[ia, ia] = q, q_alpha
        return Qk

    C = np.eye(n)[[it, ia]]
    P0 = np.zeros((n, n))
    for name in ("theta", "alpha"):
        sl = dyn.slices[name]
        P0[sl, sl] = meas_var * np.eye(sl.stop - sl.start)
    return ExtendedKalmanFilter(f, jac, Q, C, meas_var * np.eye(2), x0, P0)


def rate(h: np.ndarray, dt: float) -> float:
    """d/dt of a history h (newest first) at its newest sample: the second-order backward
    difference (3 h_0 - 4 h_1 + h_2) / (2 dt), exact for quadratic motion."""
    return float((3.0 * h[0] - 4.0 * h[1] + h[2]) / (2.0 * dt))

