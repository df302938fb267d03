"""Upright linearisations learned from the loop's own data, for the balance LQR
(docs/learn.md, "A better upright linearisation (session 12, uprightlin)").

All of them keep the planner's history state s = [theta_k..theta_{k-M}, alpha_k.., u_{k-1}..]
and every row of the physics part's linearisation (A, B, c) at the upright rest state s* except
the theta row theta_{k+1} - pi = c_0 + a_0'(s - s*) + b_0 u_k, which they re-estimate:

- ``arx_rows`` + ``theta_row``: the rows (d = s - s*, u_k, theta_{k+1} - pi) of the loop's
  trajectories with |wrap(theta_k - pi)| < ``tol`` (each moved onto the upright pi by 2 pi n);
  ``theta_row`` is Bayesian linear regression of the residual of a prior row on [d, u_k, 1],
  w ~ N(0, tau^2 I), noise sigma^2, (tau, sigma) by maximum evidence (R&W eq. 2.30 for the
  linear kernel tau^2 F F'); the posterior mean prior + tau^2 F'(tau^2 F F' + sigma^2 I)^-1 r.
  With the physics part's row as prior (``lqr-arx``) it falls back to the physics part where the
  windows say nothing; with a zero prior and a fixed broad tau (``lqr-arx-free``) it is plain
  ridge least squares.
- ``WeightedPart``: the physics kernel alone conditioned on the GP's windows and, once more, on
  the loop's near-upright windows with noise sigma^2 / ``weight`` (``lqr-pi-upright``; R&W
  eq. 2.25 with a heteroscedastic noise), then linearised as ``balance_candidates`` does.
- ``multistep_dynamics``: the row corrected by a prediction-error fit, the MAP over
  ``horizon``-step open-loop rollouts of the whole affine model on the loop's near-upright
  ``segments`` (``lqr-ms``: four physical directions, ``theta_basis``; ``lqr-ms-full``: the row).
- ``AffineDynamics``: a ``PlanningDynamics`` whose Jacobians are a fixed (A, B) and whose step
  is s+ = s* + c + A (s - s*) + B u: the input of ``Balance`` / ``lqr_terms``.
- ``HistoryKF`` (``lqr-kf``): a Kalman filter of the history state on an affine model;
  ``multi_model_gain`` (``lqr-mm``): one gain for several models; ``true_closed_loop``: a history
  gain closing the loop around the simulator's linearisation (its spectral radius: does the gain
  stabilise the plant?); ``prediction_errors``: the models' 1- and h-step errors on a trajectory.

Robust gains (docs/learn.md, "A robust balance gain (session 13, robustgain)"):
``posterior_theta_row`` / ``posterior_models`` (the physics part's GP posterior of the theta row's
gradient at upright, and models sampled from it), ``gain_family`` (acceleration and jerk weights,
``shaped_weights``, on the ``augment_u_lags`` state), ``structural_models`` (the mismatches a
history model cannot pin down), ``worst_radius``, ``dare_gain``.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import scipy.optimize
import torch

from dfsb.control import mpc as M


class AffineDynamics:
    """``base`` (a PlanningDynamics: its indices, slices, state) with the affine model
    s+ = s* + c + A (s - s*) + B u (s* = ``base.rest_state(pi)``)."""

    def __init__(self, base, A, B, c):
        self._base, self.A_lin, self.B_lin, self.c_lin = base, np.asarray(A), np.asarray(B).reshape(-1, 1), np.asarray(c)
        self.xs = base.rest_state(theta=math.pi)

    def jacobians(self, X, U):
        h = np.asarray(X).shape[0]
        return np.repeat(self.A_lin[None], h, 0), np.repeat(self.B_lin[None], h, 0)

    def step_numpy(self, x, u):
        d = np.asarray(x) - self.xs
        return self.xs + self.c_lin + d @ self.A_lin.T + np.asarray(u) @ self.B_lin.T

    def __getattr__(self, name):
        return getattr(self._base, name)


def linearisation(dyn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B (n,), c) of ``dyn`` at the upright rest state s* = rest_state(pi), u = 0:
    s+ ~ s* + c + A (s - s*) + B u."""
    xs = dyn.rest_state(theta=math.pi)
    fx, fu = dyn.jacobians(torch.from_numpy(xs[None]), torch.zeros((1, 1), dtype=torch.float64))
    c = dyn.step_numpy(xs[None], np.zeros((1, 1)))[0] - xs
    return fx[0], fu[0][:, 0], c


def arx_rows(dyn, trajs, tol: float = 1.0, columns=("theta", "alpha", "u")):
    """(D (N, n), U (N,), Y (N,)) of the trajectories' steps k with |wrap(theta_k - pi)| < tol:
    d_k = s_k - s* with s_k the history state (``state_from_history``) moved onto the upright pi,
    u_k the set-point sent at k, Y = theta_{k+1} - pi on the same shift."""
    th_c, al_c, u_c = columns
    xs = dyn.rest_state(theta=math.pi)
    sl = dyn.slices["theta"]
    lag = max(sl.stop - sl.start, dyn.slices["alpha"].stop - dyn.slices["alpha"].start,
              dyn.slices["u_past"].stop - dyn.slices["u_past"].start)
    D, U, Y = [], [], []
    for tr in trajs:
        th, al, u = (np.asarray(tr.columns[c], dtype=np.float64) for c in (th_c, al_c, u_c))
        for k in np.flatnonzero(np.abs(M.wrap_angle(th - math.pi)) < tol):
            if k < lag or k + 1 >= len(th):
                continue
            shift = math.pi - M.nearest_upright(th[k])
            x = dyn.state_from_history(th[:k + 1], al[:k + 1], u[:k])
            x[sl] += shift
            D.append(x - xs)
            U.append(u[k])
            Y.append(th[k + 1] + shift - math.pi)
    n = dyn.n
    return (np.asarray(D).reshape(-1, n), np.asarray(U), np.asarray(Y))


def theta_row(D, U, Y, prior, tau: float | None = None, min_rows: int = 20):
    """The theta row (a (n,), b, c) of theta_{k+1} - pi = c + a'd + b u: ``prior`` (a, b, c)
    plus the posterior mean of Bayesian linear regression of the residual on F = [d, u, 1] with
    w ~ N(0, tau^2 I) and noise sigma^2; tau (unless given) and sigma by maximum evidence
    log N(r | 0, tau^2 F F' + sigma^2 I) (R&W eq. 2.30).  Fewer than ``min_rows`` rows: the prior.
    Also returns the fit's (tau, sigma, rows)."""
    a0, b0, c0 = prior
    N = len(Y)
    if N < min_rows:
        return (a0, b0, c0), {"tau": None, "sigma": None, "rows": N}
    F = np.c_[D, U, np.ones(N)]
    r = Y - (D @ a0 + b0 * U + c0)
    G, Fr, rr = F.T @ F, F.T @ r, r @ r
    lam_F = np.linalg.eigvalsh(G)

    def nlev(p):                               # -log evidence, p-dim (Woodbury, det lemma)
        t2, s2 = np.exp(2 * p[0]), np.exp(2 * p[1])
        A = G / s2 + np.eye(len(G)) / t2
        m = np.linalg.solve(A, Fr / s2)
        quad = rr / s2 - Fr @ m / s2
        logdet = N * math.log(s2) + np.sum(np.log1p(np.clip(lam_F, 0, None) * t2 / s2))
        return 0.5 * (quad + logdet)

    s0 = math.log(max(np.std(r), 1e-6))
    if tau is None:
        best = min((nlev([lt, s0]), lt) for lt in np.log(np.logspace(-4, 1, 11)))
        res = scipy.optimize.minimize(nlev, [best[1], s0], method="Nelder-Mead",
                                      options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 400})
        lt, ls = res.x
    else:
        lt = math.log(tau)
        ls = scipy.optimize.minimize_scalar(lambda q: nlev([lt, q]), bounds=(s0 - 10, s0 + 2),
                                            method="bounded").x
    t2, s2 = math.exp(2 * lt), math.exp(2 * ls)
    w = np.linalg.solve(G + (s2 / t2) * np.eye(len(G)), Fr)
    n = D.shape[1]
    return (a0 + w[:n], b0 + w[n], c0 + w[n + 1]), {"tau": math.exp(lt), "sigma": math.exp(ls), "rows": N}


def arx_dynamics(dyn, trajs, tol: float = 1.0, prior: str = "physics", tau: float | None = None):
    """``AffineDynamics`` of ``dyn``'s upright linearisation with the theta row from
    ``theta_row`` on the trajectories' near-upright rows (prior: "physics", ``dyn``'s own row;
    "zero", a ridge fit from nothing).  Returns (dynamics, fit info)."""
    A, B, c = linearisation(dyn)
    it = dyn.i_theta
    D, U, Y = arx_rows(dyn, trajs, tol)
    pr = (A[it].copy(), float(B[it]), float(c[it])) if prior == "physics" else (np.zeros(dyn.n), 0.0, 0.0)
    (a, b, c0), info = theta_row(D, U, Y, pr, tau=tau)
    A2, B2, c2 = A.copy(), B.copy(), c.copy()
    A2[it], B2[it], c2[it] = a, b, c0
    return AffineDynamics(dyn, A2, B2, c2), info


def segments(dyn, trajs, horizon: int, tol: float = 1.0, stride: int = 2):
    """(D0 (N, n), U (N, h), Y (N, h)) of the trajectories' windows of ``horizon`` steps that stay
    within ``tol`` of one upright: the start's history state d_i = s_i - s* (moved onto pi), the
    set-points u_i..u_{i+h-1} and theta_{i+1..i+h} - pi on the same shift; starts every ``stride``."""
    xs = dyn.rest_state(theta=math.pi)
    sl = dyn.slices["theta"]
    lag = max(v.stop - v.start for v in dyn.slices.values())
    D0, U, Y = [], [], []
    for tr in trajs:
        th, al, u = (np.asarray(tr.columns[c], dtype=np.float64) for c in ("theta", "alpha", "u"))
        near = np.abs(M.wrap_angle(th - math.pi)) < tol
        for i in range(lag, len(th) - horizon, stride):
            shift = math.pi - M.nearest_upright(th[i])
            seg = th[i:i + horizon + 1] + shift - math.pi
            if not near[i:i + horizon + 1].all() or np.abs(seg).max() >= tol:
                continue
            x = dyn.state_from_history(th[:i + 1], al[:i + 1], u[:i])
            x[sl] += shift
            D0.append(x - xs)
            U.append(u[i:i + horizon])
            Y.append(seg[1:])
    n = dyn.n
    return np.asarray(D0).reshape(-1, n), np.asarray(U).reshape(-1, horizon), np.asarray(Y).reshape(-1, horizon)


def theta_basis(dyn) -> np.ndarray:
    """Directions (4, n) of the theta row's correction: theta_k - pi (stiffness), theta_k -
    theta_{k-1} (damping), alpha_k - 2 alpha_{k-1} + alpha_{k-2} (the wrist's acceleration) and
    u_{k-1} - alpha_k (the set-point ahead of the measured arm: the compliance and the delay)."""
    E = np.zeros((4, dyn.n))
    t, a, u = dyn.i_theta, dyn.i_alpha, dyn.i_u
    E[0, t] = 1.0
    E[1, t], E[1, t + 1] = 1.0, -1.0
    E[2, a], E[2, a + 1], E[2, a + 2] = 1.0, -2.0, 1.0
    E[3, u], E[3, a] = 1.0, -1.0
    return E


# prior std of the theta row's corrections (``multistep_dynamics``), in the physical units
# they stand for: 30 rad/s^2 per rad on the stiffness (about 40 % of the pendulum's g / l at
# upright), 5 1/s on the damping, 0.5 on the wrist's acceleration, 30 1/s^2 on the set-point
# ahead of the arm and on u_k, 1 rad/s^2 on the constant; fixed before any measurement
PRIOR_STIFF, PRIOR_DAMP, PRIOR_WRIST, PRIOR_INPUT, PRIOR_CONST = 30.0, 5.0, 0.5, 30.0, 1.0


def multistep_dynamics(dyn, trajs, horizon: int = 10, tol: float = 1.0, basis: bool = True,
                       min_segments: int = 10):
    """``AffineDynamics`` of ``dyn``'s upright linearisation (A, B, c) with its theta row
    corrected by a prediction-error fit over ``horizon`` steps: the MAP of
    sum_i (1/h) sum_{m<=h} (theta^_{i+m}(p) - theta_{i+m})^2 / s_e^2 + sum_j (p_j / t_j)^2
    over the correction p of the theta row (``basis``: the four ``theta_basis`` directions plus
    the u_k and constant terms, prior stds t_j the PRIOR_* above in per-step units; else every
    entry of the row, t_j = PRIOR_STIFF dt^2), theta^ the rollouts of the whole affine model (the
    ARX row and the shifts included) open loop on the segments' set-points (``segments``), each
    segment one observation with error variance s_e^2 = the prior model's mean squared error.
    Fewer than ``min_segments`` segments: ``dyn``'s own linearisation."""
    A, B, c = linearisation(dyn)
    it = dyn.i_theta
    D0, U, Y = segments(dyn, trajs, horizon, tol)
    N = len(D0)
    info = {"rows": int(N)}
    if N < min_segments:
        return AffineDynamics(dyn, A, B, c), info
    dt = dyn.model.config.dt
    if basis:
        E = theta_basis(dyn)
        t = np.array([PRIOR_STIFF * dt ** 2, PRIOR_DAMP * dt, PRIOR_WRIST, PRIOR_INPUT * dt ** 2,
                      PRIOR_INPUT * dt ** 2, PRIOR_CONST * dt ** 2])
    else:
        E = np.eye(dyn.n)
        t = np.full(dyn.n + 2, PRIOR_STIFF * dt ** 2)
    m = E.shape[0]

    def rollout(p):
        Ap, Bp, cp = A.copy(), B.copy(), c.copy()
        Ap[it] += p[:m] @ E
        Bp[it] += p[m]
        cp[it] += p[m + 1]
        d, out = D0, np.empty_like(Y)
        for j in range(horizon):
            d = cp + d @ Ap.T + U[:, j:j + 1] * Bp
            out[:, j] = d[:, it]
        return out, (Ap, Bp, cp)

    s_e = math.sqrt(max(np.mean((rollout(np.zeros(m + 2))[0] - Y) ** 2), 1e-12))

    def resid(p):
        return np.r_[((rollout(p)[0] - Y) / (s_e * math.sqrt(horizon))).ravel(), p / t]

    sol = scipy.optimize.least_squares(resid, np.zeros(m + 2), method="lm", x_scale=t)
    _, (A2, B2, c2) = rollout(sol.x)
    info.update({"p_over_prior": [float(v) for v in sol.x / t], "s_e": s_e,
                 "mse_ratio": float(np.mean((rollout(sol.x)[0] - Y) ** 2)) / s_e ** 2})
    return AffineDynamics(dyn, A2, B2, c2), info


class WeightedPart(M._PartGP):
    """The physics kernel alone conditioned on the GP's windows (noise sigma^2) plus the extra
    windows X2 (prepared) with targets y2 (target units) at noise sigma^2 / ``weight``
    (R&W eq. 2.25, heteroscedastic): the physics part with the near-upright data weighted up."""

    def __init__(self, gp, kernel, X2, y2, weight: float):
        self._gp, self.kernel = gp, kernel
        s2 = float(gp.physics_log_noise.exp()) if getattr(gp, "two_stage", False) else float(gp.noise_var)
        with torch.no_grad():
            X2 = torch.as_tensor(X2, dtype=torch.float64)
            self.X = torch.cat([gp.X, X2])
            self.y = torch.cat([gp.y, gp.standardise(X2, y2)])
            K = kernel(self.X, self.X)
            noise = torch.cat([torch.full((gp.X.shape[0],), s2, dtype=torch.float64),
                               torch.full((X2.shape[0],), s2 / weight, dtype=torch.float64)])
            K.diagonal().add_(noise + 1e-10 * float(K.diagonal().mean()))
            L = torch.linalg.cholesky(K)
            self._fac = (L, torch.cholesky_solve(self.y[:, None], L)[:, 0])


def pi_upright_dynamics(dyn, trajs, tol: float = 1.0, weight: float = 10.0):
    """The physics part of ``dyn``'s SP model (or ``dyn`` itself, the physics view of
    ``balance_candidates``) conditioned with the trajectories' windows whose
    newest theta is within ``tol`` of upright weighted ``weight`` x (``WeightedPart``), as a
    PlanningDynamics.  Returns (dynamics, number of upright windows)."""
    from dfsb.control.dynamics import PlanningDynamics

    model = dyn.model
    w = model.windows(trajs)
    th = np.asarray(w.X)[:, model.layout[dyn.target].start]
    near = np.abs(M.wrap_angle(th - math.pi)) < tol
    part = model.gp              # the balance dynamics' physics view (a _PartGP) or the SP's GP
    gp, kern = (part._gp, part.kernel) if isinstance(part, M._PartGP) else (part, part.kernel.physics)
    view = copy.copy(model)
    view.gp = WeightedPart(gp, kern, model.prepare(np.asarray(w.X)[near]), np.asarray(w.y)[near], weight)
    return PlanningDynamics(view, dyn.arx), int(near.sum())


def prediction_errors(models: dict, state_fn, th, al, sent, i0: int, n: int, horizon: int = 20,
                      every: int = 5) -> dict:
    """RMS error of theta predicted 1 and ``horizon`` steps ahead, open loop on the set-points
    sent, by each affine model (A, B (n,), c, s*, theta slice) in ``models``, from the history
    states s_i (``state_fn(th[:i+1], al[:i+1], sent[:i])``, moved onto the upright pi) at
    i = i0, i0 + every, .. while i + horizon <= i0 + n: the models' upright dynamics against
    the plant's measured theta."""
    out = {}
    starts = list(range(i0, i0 + n - horizon + 1, every))
    if not starts:
        return out
    for name, (A, B, c, xs, sl) in models.items():
        e1, eh = [], []
        for i in starts:
            shift = math.pi - M.nearest_upright(th[i])
            d = state_fn(th[:i + 1], al[:i + 1], sent[:i])
            d[sl] += shift
            d = d - xs
            for m in range(horizon):
                d = c + A @ d + B * sent[i + m]
                if m == 0:
                    e1.append(d[sl.start] + math.pi - shift - th[i + 1])
            eh.append(d[sl.start] + math.pi - shift - th[i + horizon])
        out[name] = (float(np.sqrt(np.mean(np.square(e1)))), float(np.sqrt(np.mean(np.square(eh)))))
    return out


class HistoryKF:
    """u = -K d^ with d^ a Kalman filter's estimate of d = s - s* on the affine model in the
    history state, d+ = c + A d + B u + w, y = [theta_k - pi, alpha_k] + v (the newest entries
    of the theta and alpha histories): w on the two rows the model predicts (theta_{k+1},
    alpha_{k+1}; variance ``q`` each: its one-step error), none on the shifts and the set-points
    (known exactly), v ~ N(0, (encoder step^2 / 12 + noise_std^2) I).  Started ``start`` samples
    before the first call from the measured history state (variance ``q`` on the measured
    entries) and run through the history: the learned model with the loop's measurements, filtered
    (oracle-lqg's estimate on the learned model instead of the simulator's)."""

    def __init__(self, A, B, c, K, dyn, params, q: float = 1e-6, start: int = 20):
        self.A, self.B, self.c, self.K = np.asarray(A), np.asarray(B).reshape(-1), np.asarray(c), np.asarray(K)
        self.dyn, self.start = dyn, start
        self.xs = dyn.rest_state(theta=math.pi)
        n, it, ia = dyn.n, dyn.i_theta, dyn.i_alpha
        self.C = np.eye(n)[[it, ia]]
        self.W = np.zeros((n, n))
        self.W[it, it] = self.W[ia, ia] = q
        self.V = (params.encoder_step ** 2 / 12 + params.noise_std ** 2) * np.eye(2)
        self.meas = np.zeros(n)
        self.meas[dyn.slices["theta"]] = self.meas[dyn.slices["alpha"]] = q
        self.d, self.shift = None, 0.0

    def _update(self, th, al):
        y = np.array([th + self.shift - math.pi, al])
        S = self.C @ self.P @ self.C.T + self.V
        G = self.P @ self.C.T @ np.linalg.inv(S)
        self.d = self.d + G @ (y - self.C @ self.d)
        self.P = (np.eye(len(self.d)) - G @ self.C) @ self.P

    def _predict(self, u):
        self.d = self.c + self.A @ self.d + self.B * u
        self.P = self.A @ self.P @ self.A.T + self.W

    def __call__(self, th, al, sent, plant) -> float:
        if self.d is None:
            self.shift = math.pi - M.nearest_upright(th[-1])
            j0 = max(1, len(th) - 1 - self.start)
            x = self.dyn.state_from_history(th[:j0 + 1], al[:j0 + 1], sent[:j0])
            x[self.dyn.slices["theta"]] += self.shift
            self.d, self.P = x - self.xs, np.diag(self.meas)
            self._update(th[j0], al[j0])
            for j in range(j0 + 1, len(th)):
                self._predict(sent[j - 1])
                self._update(th[j], al[j])
        else:
            self._predict(sent[-1])
            self._update(th[-1], al[-1])
        return float(-(self.K @ self.d)[0])


def true_closed_loop(K, dyn, Ao, Bo) -> np.ndarray:
    """The closed loop of a history-state gain u = -K (s - s*) on the simulator's linearised
    sample map z+ = Ao z + Bo u (``sample_jacobians``: z = [alpha, beta, theta, rates,
    u_{k-1}, u_{k-2}]), noise-free and unclamped: the matrix of [z_k; s_k - s*] whose s carries
    the measured theta_k = z[2], alpha_k = z[0] and the set-points through ``dyn``'s history
    shifts.  Its spectral radius below 1: the gain stabilises the plant at upright."""
    n, nz = dyn.n, len(Ao)
    Bo = np.asarray(Bo).reshape(-1)
    it, ia, iu = dyn.i_theta, dyn.i_alpha, dyn.i_u
    S = np.asarray(dyn.A, dtype=np.float64).copy()          # the shifts; model rows replaced
    S[it], S[ia], S[iu] = 0.0, 0.0, 0.0
    T = np.zeros((n, nz))
    T[it], T[ia] = Ao[2], Ao[0]
    bh = np.zeros(n)
    bh[it], bh[ia], bh[iu] = Bo[2], Bo[0], 1.0
    Acl = np.block([[Ao, np.zeros((nz, n))], [T, S]])
    b = np.r_[Bo, bh]
    return Acl - np.outer(b, np.r_[np.zeros(nz), np.asarray(K).reshape(-1)])


def multi_model_gain(models, Q, R, N, K0, iters: int = 200, tol: float = 1e-9):
    """One gain K for several linear models (A_i, B_i) of the same state (a multi-model LQR):
    the fixed point of K = (sum_i R + B_i'P_i B_i)^-1 sum_i (B_i'P_i A_i + N'), P_i the cost of K
    on model i (the Lyapunov equation P_i = Q_K + (A_i - B_i K)' P_i (A_i - B_i K), Q_K = Q - N K
    - K'N' + K'RK), from K0; None where K0 or an iterate leaves a model unstable."""
    import scipy.linalg as sl

    K = np.asarray(K0, dtype=np.float64)
    for _ in range(iters):
        num, den = np.zeros_like(K), np.zeros((K.shape[0], K.shape[0]))
        QK = Q - N @ K - K.T @ N.T + K.T @ R @ K
        for A, B in models:
            Acl = A - B @ K
            if np.abs(np.linalg.eigvals(Acl)).max() >= 1.0:
                return None
            P = sl.solve_discrete_lyapunov(Acl.T, QK)
            num += B.T @ P @ A + N.T
            den += R + B.T @ P @ B
        Kn = np.linalg.solve(den, num)
        if np.abs(Kn - K).max() <= tol * max(1.0, np.abs(K).max()):
            return Kn
        K = Kn
    return K


def posterior_theta_row(dyn) -> tuple[np.ndarray, np.ndarray]:
    """Mean (n + 1,) and covariance (n + 1, n + 1) of the theta row's model part [a, b] of
    ``dyn`` (a PlanningDynamics on a GP, e.g. the physics part ``balance_dyn``) at the upright
    rest state s*, u = 0: the GP posterior of the gradient of f at the window w* (R&W eq. 9.1's
    derivative observations, conditioned on the data instead),
    E[grad f] = dk(w*, X)/dw* alpha,  Cov[grad f] = d2k(a, b)/da db|_(w*, w*) - G'(K + s^2 I)^-1 G,
    G = dk(X, w*)/dw*, in target units (x y_scale, x y_scale^2; a prior mean m0 adds its fixed
    gradient to the mean), mapped onto the state and the control as ``jacobians`` maps the mean's
    gradient.  The shifts (theta_k -> theta_{k+1}) are not in it: A's theta row = e_theta' + a."""
    gp = dyn.model.gp
    kern = gp.kernel
    L, alpha = gp._factor()
    X = gp.X
    xs = dyn.rest_state(theta=math.pi)
    w0 = dyn.window(torch.from_numpy(xs[None]), torch.zeros((1, 1), dtype=torch.float64))
    ws = dyn.model.prepare(w0)[0].detach()
    D = ws.numel()
    params = [p for p in gp.parameters() if p.requires_grad]
    try:
        for p in params:
            p.requires_grad_(False)
        with torch.enable_grad():
            G = torch.autograd.functional.jacobian(lambda a: kern(a[None], X)[0], ws)      # (N, D)
            H = torch.autograd.functional.jacobian(
                lambda b: torch.autograd.functional.jacobian(lambda a: kern(a[None], b[None])[0, 0], ws,
                                                             create_graph=True), ws)      # (D, D)
    finally:
        for p in params:
            p.requires_grad_(True)
    scale = float(gp.y_scale)
    mean_w = (G.T @ alpha).numpy() * scale
    if getattr(gp, "prior_w", None) is not None:
        mean_w = mean_w + gp.prior_w.detach().numpy()
    V = torch.linalg.solve_triangular(L, G, upper=False)
    cov_w = ((H - V.T @ V).numpy()) * scale ** 2
    cov_w = 0.5 * (cov_w + cov_w.T)
    M_ = np.zeros((dyn.n + 1, D))          # window column -> [state, u]
    M_[dyn._state_idx, dyn._state_cols] = 1.0
    M_[dyn.n, dyn._ctrl_col] = 1.0
    return M_ @ mean_w, M_ @ cov_w @ M_.T


def posterior_models(dyn, n_samples: int, seed: int = 0, inflate: float = 1.0):
    """``n_samples`` linear models (A_i, B_i (n, 1)) of ``dyn`` at upright whose theta rows
    [a_i, b_i] are drawn from ``posterior_theta_row`` (covariance x ``inflate``^2), every other
    row (shifts, ARX) the nominal linearisation's."""
    A, B, _ = linearisation(dyn)
    m, C = posterior_theta_row(dyn)
    it = dyn.i_theta
    lam, V = np.linalg.eigh(C)
    Lc = V * np.sqrt(np.clip(lam, 0.0, None)) * inflate
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_samples):
        r = m + Lc @ rng.standard_normal(len(m))
        Ai, Bi = A.copy(), B.copy()
        Ai[it] = A[it] - m[:-1] + r[:-1]       # the nominal row carries the shift; replace its GP part
        Bi[it] = B[it] - m[-1] + r[-1]
        out.append((Ai, Bi.reshape(-1, 1)))
    return out


# --------------------------------------------------------------------------- robust gains
# (docs/learn.md, "A robust balance gain (session 13, robustgain)")


def augment_u_lags(A, B, dyn, extra: int = 1):
    """(A, B) of ``dyn``'s history state with ``extra`` older set-points u_{k-nu-1}.. appended
    (shifted in from the oldest u_past entry; no model row reads them): the state a gain on
    the set-point's third difference needs when u_past holds only two."""
    n = A.shape[0]
    Aa = np.zeros((n + extra, n + extra))
    Aa[:n, :n] = A
    last = dyn.slices["u_past"].stop - 1
    for j in range(extra):
        Aa[n + j, last if j == 0 else n + j - 1] = 1.0
    Ba = np.r_[np.asarray(B, dtype=np.float64).reshape(n, -1), np.zeros((extra, 1))]
    return Aa, Ba


def augmented_view(dyn, extra: int = 1):
    """What ``true_closed_loop`` reads of ``dyn`` (n, the indices, the shift matrix A) for the
    state of ``augment_u_lags``."""
    import types

    A, _ = augment_u_lags(np.asarray(dyn.A, dtype=np.float64), dyn.B, dyn, extra)
    return types.SimpleNamespace(n=dyn.n + extra, i_theta=dyn.i_theta, i_alpha=dyn.i_alpha, i_u=dyn.i_u, A=A)


def augmented_state(dyn, th, al, sent, extra: int = 1) -> np.ndarray:
    """The history state of ``augment_u_lags`` from the measured histories: ``state_from_history``
    plus the ``extra`` set-points before u_past's oldest (0 before the start)."""
    x = dyn.state_from_history(th, al, sent)
    nu = dyn.slices["u_past"].stop - dyn.slices["u_past"].start
    old = [sent[-(nu + 1 + j)] if len(sent) >= nu + 1 + j else 0.0 for j in range(extra)]
    return np.r_[x, old]


def shaped_weights(Q, R, N, dyn, dt: float, r_jerk: float, extra: int = 1):
    """(Q, R, N) of the LQR stage cost on the ``augment_u_lags`` state (zeros for the added
    lags) plus r_jerk ((u_k - 3 u_{k-1} + 3 u_{k-2} - u_{k-3}) / dt^3)^2: a weight that grows as
    omega^6 with frequency, against loop gain where the model is not identified."""
    n = Q.shape[0]
    na = n + extra
    Qz = np.zeros((na + 1, na + 1))
    Qz[:n, :n], Qz[:n, na:], Qz[na:, :n], Qz[na:, na:] = Q, N, N.T, R
    Qz[n:na, n:na] = 1e-6 * np.eye(extra)          # lqr_terms' regularisation on the added lags
    if r_jerk:
        iu = dyn.i_u
        lag = [iu, iu + 1, iu + 2] if dyn.slices["u_past"].stop - iu >= 3 else [iu, iu + 1, n]
        v = np.zeros(na + 1)
        v[na], v[lag[0]], v[lag[1]], v[lag[2]] = 1.0, -3.0, 3.0, -1.0
        Qz += r_jerk / dt ** 6 * np.outer(v, v)
    return Qz[:na, :na], Qz[na:, na:], Qz[:na, na:]


def dare_gain(A, B, Q, R, N):
    """K of the discrete Riccati equation (cross term N), or None where it has no stabilising one."""
    import scipy.linalg as sl

    try:
        P = sl.solve_discrete_are(A, B, Q, R, s=N)
    except (np.linalg.LinAlgError, ValueError):
        return None
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
    if not np.isfinite(K).all() or np.abs(np.linalg.eigvals(A - B @ K)).max() >= 1.0:
        return None
    return K


def worst_radius(K, models) -> float:
    """max_i of the spectral radius of A_i - B_i K over ``models`` [(A_i, B_i)]."""
    return max(float(np.abs(np.linalg.eigvals(A - B @ K)).max()) for A, B in models)


def _shift_lags(c: np.ndarray, f: float) -> np.ndarray:
    """Coefficients c_j on lags j = 0, 1, .. moved a fraction f of a sample older (f < 0: newer),
    (1 - f) c_j + f c_{j-1} for f > 0, their sum kept (what leaves the last lag stays there)."""
    out = (1.0 - abs(f)) * c
    if f > 0:
        out[1:] += f * c[:-1]
        out[-1] += f * c[-1]
    else:
        out[:-1] += -f * c[1:]
        out[0] += -f * c[0]
    return out


def structural_models(A, B, dyn, coupling_shift: float = 0.5, input_gain: float = 0.1,
                      input_shift: float = 0.5):
    """The learned linearisation with the mismatches a history model cannot pin down from data
    that pass upright fast, each alone: the theta row's wrist (alpha) coefficients a fraction
    ``coupling_shift`` of a sample older and newer (the compliance's and the delay's timing), the
    ARX row's set-point coefficients x (1 -+ ``input_gain``) (the servo's gain) and
    ``input_shift`` of a sample older (its delay).  A, B may carry ``augment_u_lags``' extra lags."""
    B = np.asarray(B, dtype=np.float64).reshape(A.shape[0], -1)
    it, ia = dyn.i_theta, dyn.i_alpha
    sa, su = dyn.slices["alpha"], dyn.slices["u_past"]
    out = []
    for f in (-coupling_shift, coupling_shift):
        A2 = A.copy()
        A2[it, sa] = _shift_lags(A[it, sa], f)
        out.append((A2, B))
    for g in (1.0 - input_gain, 1.0 + input_gain):
        A2, B2 = A.copy(), B.copy()
        A2[ia, su] *= g
        B2[ia] *= g
        out.append((A2, B2))
    A2, B2 = A.copy(), B.copy()
    c = _shift_lags(np.r_[B[ia, 0], A[ia, su]], input_shift)
    B2[ia, 0], A2[ia, su] = c[0], c[1:]
    out.append((A2, B2))
    return out


# the family a robust gain is picked from (``gain_family``): set-point acceleration weights
# (the loop's 1e-5 first) and third-difference (jerk) weights, fixed before any measurement
FAMILY_ACC = (1e-5, 3e-5, 1e-4)
FAMILY_JERK = (1e-9, 3e-9, 1e-8, 3e-8, 1e-7)


def gain_family(dyn, s, dt: float, extra: int = 1):
    """(A, B, [(label, K)]) on the ``augment_u_lags`` state: the LQR of ``dyn``'s upright
    linearisation with the loop's weights (``lqr_terms``) but the set-point acceleration weight
    of each FAMILY_ACC, then the loop's with each FAMILY_JERK third-difference weight
    (``shaped_weights``); members without a stabilising gain are left out."""
    from dataclasses import replace

    out, AB = [], None
    for r_acc in FAMILY_ACC:
        t = M.lqr_terms(dyn, math.pi, replace(s, lqr_r_acc=r_acc), dt)
        A, B = augment_u_lags(t["A"], t["B"], dyn, extra)
        AB = AB or (A, B)
        jerks = (0.0,) + (FAMILY_JERK if r_acc == FAMILY_ACC[0] else ())
        for r_jerk in jerks:
            K = dare_gain(A, B, *shaped_weights(t["Q"], t["R"], t["N"], dyn, dt, r_jerk, extra))
            if K is not None:
                out.append((f"acc {r_acc:g}" + (f" jerk {r_jerk:g}" if r_jerk else ""), K))
    return AB[0], AB[1], out

