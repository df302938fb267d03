"""A grey-box upright model with the compliance as a hidden state (docs/learn.md, "An upright
model with the compliance (session 15, greybox)"): the balance of ``MPCSettings.grey_balance``
(``GreyBalance``) and bench/catch_counterfactual.py's ``lqr-grey`` candidate.

The model, from the measured wrist angle alpha (the servo's output) to the pendulum angle theta
(0 hanging), with the base arm's angle beta behind the compliant wrist unmeasured:

    spring = -w^2 (beta - a) - 2 z w (beta' - a'),   a(t) = alpha(t - d dt)   (delay d samples)
    pend   = -g0 sin(theta) - c theta' - fc tanh(theta' / 0.1) + eta beta'^2 sin(theta) cos(theta)
    (1 + sigma sin^2) beta'' + rho cos(theta) theta'' = spring + rho sin(theta) theta'^2
                                            - 2 sigma sin(theta) cos(theta) beta' theta'   (the arm)
    theta'' + kappa cos(theta) beta'' = pend                (the Furuta pendulum driven by the arm)

with sigma = rho / kappa (J2_hat / J0_hat in the Lagrangian: the arm's inertia change with theta)

(Cazzolato & Prime's pendulum row with the arm's inertia and the wrist's spring; at upright,
cos(theta) = -1.)  alpha is piecewise linear between samples (first-order hold).  Parameters
p = (w, z, d, rho, kappa, g0, c, fc, eta), identified from the loop's measured trajectories only
(``fit``):

1. equation error (variable projection): on a grid of (w, z, d, rho), the least-squares
   (kappa, g0, c, fc, eta) of theta''_k (second differences) on the terms above, beta'' the
   spring's response to the measured alpha (``arm_states`` with sigma = 0: the arm row's
   inertia change and Coriolis term left out, as kappa is not known yet);
2. multi-step output error from the N_STARTS best grid points (the best kept) (``scipy.optimize.least_squares``): from
   every start k, the hidden arm state (beta, beta') from ``arm_states`` (the arm row driven by the
   measured alpha and the measured pendulum, its sigma terms included), theta_k
   measured and theta'_k its central difference; RK4 over H samples with the measured alpha;
   residuals theta_sim - theta_meas over the H steps, weighted NEAR_W where the start is within
   NEAR rad of upright.

For the balance (``GreyModel``): the model linearised at upright and sampled (expm with the
first-order hold), beside the loop's ARX for alpha on the set-points, on the state
s = [beta, beta', theta - pi, theta', alpha_k .. alpha_{k-na+1}, u_{k-1} .. u_{k-nu}]; a DARE gain
with the loop's LQR weights (``lqr``); an extended Kalman filter of [beta, beta', theta, theta']
on theta, alpha its known input (``GreyEKF``); the LTI controller (the filter at its steady
state) closed around the simulator's linearised plant for the spectral radius
(``closed_loop_radius``, a diagnostic).
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

NAMES = ("w", "z", "d", "rho", "kappa", "g0", "c", "fc", "eta")
LO = np.array([2 * math.pi * 1.0, 0.01, 0.0, -1.0, -3.0, 1.0, 0.0, 0.0, -3.0])
HI = np.array([2 * math.pi * 20.0, 2.0, 2.0, 1.0, 3.0, 300.0, 5.0, 5.0, 3.0])
HORIZON = 15       # samples of the output-error fit
NEAR, NEAR_W = 1.0, 4.0   # rad from upright, weight of those starts (fixed before scoring)
MAX_STARTS = 2500  # starts of the output-error fit at most (strided)
FC_V = 0.1         # rad/s: the Coulomb term's tanh scale
GRID_HZ = (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 13.0)
GRID_Z = (0.05, 0.15, 0.4)
GRID_D = (0.0, 1.0, 2.0)
GRID_RHO = (0.0, 0.2, 0.4)
N_STARTS = 2       # output-error fits from the best equation-error grid points


@dataclass
class Data:
    """The loop's trajectories, concatenated: per trajectory (alpha, theta) arrays."""
    segs: list
    dt: float

    @classmethod
    def from_trajectories(cls, trajs, dt: float) -> "Data":
        segs = [(np.asarray(t.columns["alpha"], np.float64), np.asarray(t.columns["theta"], np.float64))
                for t in trajs if len(t.columns["theta"]) > HORIZON + 4]
        return cls(segs, dt)


def delayed(a: np.ndarray, d: float) -> np.ndarray:
    """a(k - d) by linear interpolation, a(j < 0) = a(0)."""
    n = np.arange(len(a), dtype=np.float64)
    return np.interp(n - d, n, a)


def second_diff(x: np.ndarray, dt: float) -> np.ndarray:
    """x''_k = (x_{k+1} - 2 x_k + x_{k-1}) / dt^2 (0 at the ends)."""
    out = np.zeros_like(x)
    out[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) / dt ** 2
    return out


def arm_states(w, z, d, rho, alpha, theta, dt, sigma: float = 0.0, iterations: int = 2):
    """(beta, beta', beta'') of the arm row of the module docstring's model driven by
    a = alpha(t - d) (first-order hold) and the measured pendulum (central differences):

        beta'' = -w^2 (beta - a) - 2 z w (beta' - a') - r,
        r = rho (cos(theta) theta'' - sin(theta) theta'^2) + sigma sin^2(theta) beta''
            + 2 sigma sin(theta) cos(theta) beta' theta',

    from rest at the first sample.  r is held over each sample (the mean of its ends); its beta
    terms (the arm's inertia change and Coriolis term, sigma = rho / kappa) are taken from the
    previous solution, ``iterations`` times from the linear time-invariant filter that leaves
    them out (sigma = 0: that filter alone, as before session 21).  Leaving them out biased
    every fit on large swings: episode 0's 1.5 s chirp gave z 0.54 and rho 0.17 (median
    |log ratio| to ``plant_values``, seeds 100-111), two iterations 0.03 and 0.005
    (docs/learn.md, "The hidden arm state's missing terms (session 21, lead)")."""
    thd = np.zeros_like(theta)
    thd[1:-1] = (theta[2:] - theta[:-2]) / (2 * dt)
    r = rho * (np.cos(theta) * second_diff(theta, dt) - np.sin(theta) * thd * thd)
    respond = _spring_response(w, z, d, alpha, dt)
    beta, bd, bdd = respond(r)
    if sigma:
        s, c = np.sin(theta), np.cos(theta)
        for _ in range(iterations):
            beta, bd, bdd = respond(r + sigma * (s * s * bdd + 2 * s * c * bd * thd))
    return beta, bd, bdd


def _spring_response(w, z, d, alpha, dt):
    """``arm_states``' linear filter: the spring from rest driven by a = alpha(t - d) and a
    reaction r, as a function of r (held over each sample: the mean of its ends) -> (beta,
    beta', beta''); the sampled filter and the response to a are computed once."""
    a = delayed(alpha, d) - alpha[0]
    v = np.r_[np.diff(a), 0.0] / dt
    Mc = np.zeros((5, 5))
    Mc[0, 1] = 1.0
    Mc[1] = [-w * w, -2 * z * w, w * w, 2 * z * w, -1.0]
    Mc[2, 3] = 1.0
    E = scipy.linalg.expm(Mc * dt)
    Phi, G = E[:2, :2], E[:2, 2:]
    tfs = [scipy.signal.ss2tf(Phi, G[:, j:j + 1], np.eye(2), np.zeros((2, 1))) for j in range(3)]
    driven = np.zeros((2, len(a)))
    for (num, den), u in zip(tfs[:2], (a, v)):
        for o in range(2):
            driven[o] += scipy.signal.lfilter(num[o], den, u)

    def respond(r):
        r = 0.5 * (r + np.r_[r[1:], r[-1]])
        num, den = tfs[2]
        xs = driven + np.stack([scipy.signal.lfilter(num[o], den, r) for o in range(2)])
        bd = xs[1]
        bdd = -w * w * (xs[0] - a) - 2 * z * w * (bd - v) - r
        return xs[0] + alpha[0], bd, bdd
    return respond


def _sigma(p) -> float:
    """sigma = rho / kappa (0 where kappa is 0): ``accel``'s and, through ``arm_states``, the fit's."""
    return float(p[3] / p[4]) if p[4] != 0 else 0.0


def accel(p, x, a, v):
    """(beta'', theta'') of the module docstring's model at x = [beta, beta', theta, theta'] (..., 4)."""
    w, z, _, rho, kappa, g0, c, fc, eta = p
    b, bd, th, thd = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    s, cs = np.sin(th), np.cos(th)
    sig = _sigma(p)
    spring = -w * w * (b - a) - 2 * z * w * (bd - v) + rho * s * thd * thd - 2 * sig * s * cs * bd * thd
    pend = -g0 * s - c * thd - fc * np.tanh(thd / FC_V) + eta * bd * bd * s * cs
    m11 = 1.0 + sig * s * s
    det = m11 - rho * kappa * cs * cs
    return (spring - rho * cs * pend) / det, (m11 * pend - kappa * cs * spring) / det


def rk4(p, x, a0, a1, dt):
    """One sample of the model by RK4, a(t) linear from a0 to a1 (first-order hold)."""
    v = (a1 - a0) / dt

    def f(x, a):
        bdd, tdd = accel(p, x, a, v)
        return np.stack([x[..., 1], bdd, x[..., 3], tdd], axis=-1)
    am = 0.5 * (a0 + a1)
    k1 = f(x, a0)
    k2 = f(x + 0.5 * dt * k1, am)
    k3 = f(x + 0.5 * dt * k2, am)
    k4 = f(x + dt * k3, a1)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def theta_path(p, x0, a, dt: float) -> np.ndarray:
    """theta_0..theta_H of the model by RK4 from x0 = [beta, beta', theta, theta'] under a
    (H + 1,), the (delayed) wrist angle at each sample (first-order hold): ``rk4`` step by step,
    compiled (the MPC's ``grey_guide`` runs it at every replan: under 0.1 ms for 180 steps, where
    ``rk4`` in numpy takes 5-9 ms; equal to ``rk4`` to rounding, a test)."""
    out = np.empty(len(a))
    _compiled_theta_path()(np.asarray(p, dtype=np.float64), _sigma(p), np.asarray(x0, dtype=np.float64),
                           np.ascontiguousarray(a, dtype=np.float64), float(dt), out)
    return out


@functools.cache
def _compiled_theta_path():
    """``_theta_path`` through numba, compiled on first use (numba is imported only then)."""
    from ..control.compiled import _njit

    return _njit(_theta_path)


def _theta_path(p, sig, x0, a, dt, out):
    """``theta_path``'s loop: ``accel`` and ``rk4`` on scalars (the same equations, in the same order)."""
    w, z, rho, kappa, g0, c, fc, eta = p[0], p[1], p[3], p[4], p[5], p[6], p[7], p[8]

    def f(b, bd, th, thd, aa, v):
        s, cs = math.sin(th), math.cos(th)
        spring = -w * w * (b - aa) - 2 * z * w * (bd - v) + rho * s * thd * thd - 2 * sig * s * cs * bd * thd
        pend = -g0 * s - c * thd - fc * math.tanh(thd / FC_V) + eta * bd * bd * s * cs
        m11 = 1.0 + sig * s * s
        det = m11 - rho * kappa * cs * cs
        return bd, (spring - rho * cs * pend) / det, thd, (m11 * pend - kappa * cs * spring) / det

    b, bd, th, thd = x0[0], x0[1], x0[2], x0[3]
    out[0] = th
    h = 0.5 * dt
    for j in range(a.shape[0] - 1):
        a0, a1 = a[j], a[j + 1]
        v = (a1 - a0) / dt
        am = 0.5 * (a0 + a1)
        k1 = f(b, bd, th, thd, a0, v)
        k2 = f(b + h * k1[0], bd + h * k1[1], th + h * k1[2], thd + h * k1[3], am, v)
        k3 = f(b + h * k2[0], bd + h * k2[1], th + h * k2[2], thd + h * k2[3], am, v)
        k4 = f(b + dt * k3[0], bd + dt * k3[1], th + dt * k3[2], thd + dt * k3[3], a1, v)
        b = b + dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        bd = bd + dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        th = th + dt / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        thd = thd + dt / 6.0 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
        out[j + 1] = th


def _starts(data: Data, horizon: int):
    out = []
    for i, (al, th) in enumerate(data.segs):
        for k in range(2, len(th) - horizon - 1):
            out.append((i, k))
    stride = max(1, int(math.ceil(len(out) / MAX_STARTS)))
    return out[::stride]


def residuals(p, data: Data, starts, horizon: int) -> np.ndarray:
    """The weighted multi-step output errors theta_sim - theta_meas (starts x horizon, flat)."""
    dt = data.dt
    X, A, T, W = [], [], [], []
    by = {}
    for i, k in starts:
        by.setdefault(i, []).append(k)
    for i, ks in by.items():
        al, th = data.segs[i]
        beta, bd, _ = arm_states(p[0], p[1], p[2], p[3], al, th, dt, sigma=_sigma(p))
        ad = delayed(al, p[2])
        ks = np.asarray(ks)
        thd = (th[ks + 1] - th[ks - 1]) / (2 * dt)
        X.append(np.stack([beta[ks], bd[ks], th[ks], thd], axis=1))
        idx = ks[:, None] + np.arange(horizon + 1)[None]
        A.append(ad[idx])
        T.append(th[idx[:, 1:]])
        near = np.abs(np.angle(np.exp(1j * (th[ks] - math.pi)))) < NEAR
        W.append(np.where(near, NEAR_W, 1.0))
    x, A, T, W = np.concatenate(X), np.concatenate(A), np.concatenate(T), np.concatenate(W)
    out = np.empty_like(T)
    for j in range(horizon):
        x = rk4(p, x, A[:, j], A[:, j + 1], dt)
        out[:, j] = x[:, 2]
    return ((out - T) * np.sqrt(W)[:, None]).ravel()


def equation_error(data: Data, w, z, d, rho=0.0):
    """Least squares (kappa, g0, c, fc, eta) of theta'' on the pendulum row at (w, z, d, rho),
    the arm from ``arm_states``, and its residual sum of squares."""
    rows, ys = [], []
    dt = data.dt
    for al, th in data.segs:
        _, bd, bdd = arm_states(w, z, d, rho, al, th, dt)
        thd = np.zeros_like(th)
        thd[1:-1] = (th[2:] - th[:-2]) / (2 * dt)
        s, cs = np.sin(th), np.cos(th)
        F = np.stack([-cs * bdd, -s, -thd, -np.tanh(thd / FC_V), bd * bd * s * cs], axis=1)
        rows.append(F[2:-2])
        ys.append(second_diff(th, dt)[2:-2])
    F, y = np.concatenate(rows), np.concatenate(ys)
    coef, *_ = np.linalg.lstsq(F, y, rcond=None)
    return coef, float(np.sum((y - F @ coef) ** 2))


def fit(trajs, dt: float, horizon: int = HORIZON, p0=None) -> tuple[np.ndarray, dict]:
    """p (NAMES) from the loop's trajectories (module docstring: the equation-error grid, then
    the multi-step output error); info: the grid's best, the cost before / after, the one-step
    RMS residual."""
    data = Data.from_trajectories(trajs, dt)
    starts = _starts(data, horizon)
    if p0 is None:
        grid = []
        for hz in GRID_HZ:
            for z in GRID_Z:
                for d in GRID_D:
                    for rho in GRID_RHO:
                        coef, sse = equation_error(data, 2 * math.pi * hz, z, d, rho)
                        grid.append((sse, [2 * math.pi * hz, z, d, rho, *coef]))
        grid.sort(key=lambda g: g[0])
        inits = [np.array(g[1]) for g in grid[:N_STARTS]]
    else:
        inits = [np.asarray(p0, np.float64)]
    best = None
    for q in inits:
        q = np.clip(q, LO + 1e-9, HI - 1e-9)
        r0 = residuals(q, data, starts, horizon)
        sol = scipy.optimize.least_squares(residuals, q, bounds=(LO, HI), args=(data, starts, horizon),
                                           x_scale=np.array([10.0, 0.1, 0.5, 0.1, 0.3, 10.0, 0.1, 0.1, 0.3]),
                                           max_nfev=60 * len(q), xtol=1e-6, ftol=1e-8)
        if best is None or sol.cost < best[1].cost:
            best = (q, sol, float(r0 @ r0))
    p0, sol, c0 = best
    one = residuals(sol.x, data, starts, 1)
    info = {"p0": p0.tolist(), "p": sol.x.tolist(), "cost0": c0, "cost": float(sol.fun @ sol.fun),
            "starts": len(starts), "samples": int(sum(len(s[1]) for s in data.segs)), "nfev": int(sol.nfev),
            "one_step_rms": float(np.sqrt(np.mean(one ** 2)))}
    return sol.x, info


def plant_values(params) -> np.ndarray:
    """The structure's parameters from the simulator's config (a diagnostic only; never fitted
    to): w^2 = k_c / J0_hat, z = d_c / (2 J0_hat w), rho = m2 L1 l2 / J0_hat (the arm's share
    of the reaction), kappa = m2 L1 l2 / J2_hat, g0 = m2 g l2 / J2_hat, c = b2 / J2_hat,
    fc = friction2 / J2_hat, eta = 1, d = 0 (the plant's transport delay lies before the servo,
    so before the measured alpha, not between alpha and the arm)."""
    p = params
    w = math.sqrt(p.k_c / p.J0_hat)
    m = p.m2 * p.L1 * p.l2
    return np.array([w, p.d_c / (2 * p.J0_hat * w), 0.0, m / p.J0_hat, m / p.J2_hat,
                     p.m2 * p.gravity * p.l2 / p.J2_hat, p.b2 / p.J2_hat, p.friction2 / p.J2_hat, 1.0])


# --------------------------------------------------------------------------- the balance


class GreyModel:
    """s_{k+1} = A s_k + B u_k + c on s = [beta, beta', theta - pi, theta', alpha lags (na),
    u lags (nu)]: the model linearised at upright (Coulomb term left out), sampled with the
    first-order hold of a(t) = alpha(t - d dt); the alpha and set-point rows the loop's
    (``dyn``: a ``PlanningDynamics``, its ARX row and shifts)."""

    def __init__(self, p, dyn, dt: float):
        self.p, self.dt = np.asarray(p, np.float64), dt
        w, z, d, rho, kappa, g0, c, _, _ = self.p
        sa, su = dyn.slices["alpha"], dyn.slices["u_past"]
        na, nu = sa.stop - sa.start, su.stop - su.start
        self.na, self.nu = na, nu
        self.ia, self.iu = 4, 4 + na
        n = 4 + na + nu
        self.n = n
        det = 1.0 - rho * kappa
        # continuous [beta, beta', phi, phi', a, a'] (cos(theta) = -1, sin(theta) = -phi)
        Mc = np.zeros((6, 6))
        spring = np.array([-w * w, -2 * z * w, 0.0, 0.0, w * w, 2 * z * w])
        pend = np.array([0.0, 0.0, g0, -c, 0.0, 0.0])
        Mc[0, 1] = Mc[2, 3] = Mc[4, 5] = 1.0
        Mc[1] = (spring + rho * pend) / det
        Mc[3] = (pend + kappa * spring) / det
        Mc[5] = 0.0
        E = scipy.linalg.expm(Mc * dt)
        Phi, Ga, Gv = E[:4, :4], E[:4, 4], E[:4, 5]
        G0, G1 = Ga - Gv / dt, Gv / dt
        i, f = int(math.floor(d)), d - math.floor(d)
        if i + 1 >= na:
            i, f = na - 2, 1.0
        e0 = np.zeros(n)
        e0[self.ia + i], e0[self.ia + i + 1] = 1.0 - f, f       # a_k on the alpha lags
        # the loop's alpha and u rows, mapped onto this state
        idx = np.r_[np.arange(sa.start, sa.stop), np.arange(su.start, su.stop)]
        A = np.zeros((n, n))
        B = np.zeros(n)
        cc = np.zeros(n)
        A[4:, 4:] = dyn.A[np.ix_(idx, idx)]
        B[4:] = dyn.B[idx, 0]
        cc[4:] = dyn.offset[idx]
        # a_{k+1} = (1 - f) alpha_{k+1-i} + f alpha_{k-i}: lags i, i + 1 of the NEXT state
        # (its lag 0 the ARX row, the others shifts of this state's)
        e1 = np.zeros(n)
        e1[self.ia + i], e1[self.ia + i + 1] = 1.0 - f, f
        nxt_A, nxt_B, nxt_c = e1 @ A, e1 @ B, e1 @ cc
        A[:4, :4] = Phi
        A[:4] += np.outer(G0, e0) + np.outer(G1, nxt_A)
        B[:4] = G1 * nxt_B
        cc[:4] = G1 * nxt_c
        self.A, self.B, self.c = A, B, cc
        self.Phi, self.G0, self.G1 = Phi, G0, G1

    def lqr_weights(self, s, dt: float):
        """(Q, R, N) of ``lqr``'s stage cost s'Qs + 2 s'N u + u'Ru on this model's state."""
        n = self.n
        e = np.eye(n + 1)
        th, thd, al, u1, u2, uk = e[2], e[3], e[self.ia], e[self.iu], e[self.iu + 1], e[n]
        terms = [(s.lqr_q_theta, th), (s.lqr_q_speed, thd), (s.lqr_q_alpha, al),
                 (s.lqr_r_rate / dt ** 2, uk - u1), (s.lqr_r_acc / dt ** 4, uk - 2 * u1 + u2), (1e-3, uk)]
        Qz = sum(wt * np.outer(v, v) for wt, v in terms) + 1e-6 * np.diag(np.r_[np.ones(n), 0.0])
        return Qz[:n, :n], Qz[n:, n:], Qz[:n, n:]

    def lqr(self, s, dt: float) -> np.ndarray:
        """K (n,) of the DARE with the loop's weights (``lqr_terms``'): q_theta (theta - pi)^2
        + q_speed theta'^2 + q_alpha alpha_k^2 + r_rate ((u_k - u_{k-1}) / dt)^2
        + r_acc ((u_k - 2 u_{k-1} + u_{k-2}) / dt^2)^2 + 1e-3 u_k^2 (+ 1e-6 |s|^2)."""
        Q, R, N = self.lqr_weights(s, dt)
        Bm = self.B[:, None]
        P = scipy.linalg.solve_discrete_are(self.A, Bm, Q, R, s=N)
        K = np.linalg.solve(R + Bm.T @ P @ Bm, Bm.T @ P @ self.A + N.T)[0]
        if not np.isfinite(K).all() or np.abs(np.linalg.eigvals(self.A - np.outer(self.B, K))).max() >= 1.0:
            raise ValueError("no stabilising gain on the grey-box model")
        return K


def process_noise(one_step_rms: float, V: float, dt: float) -> np.ndarray:
    """Q (4, 4) of [beta, beta', theta, theta']: a white acceleration on each rate whose one-step
    theta error is the fit's one-step residual less the readings' share, max(r^2 - 2V, V):
    q = 4 max(r^2 - 2V, V) / dt^4, Q_i = q [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] (the same q on the arm)."""
    q = 4.0 * max(one_step_rms ** 2 - 2 * V, V) / dt ** 4
    g = np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]]) * q
    Q = np.zeros((4, 4))
    Q[:2, :2] = g
    Q[2:, 2:] = g
    return Q


class GreyEKF:
    """The extended Kalman filter of x = [beta, beta', theta, theta'] on the nonlinear model
    (``rk4``; F by central differences), alpha its known input (measured), y = theta + v,
    v ~ N(0, V); started ``start`` samples before the switch from the arm state of
    ``arm_states`` (variances 1e-4 rad^2, 1e-2 (rad/s)^2) and theta, its backward difference
    (V, 1e-2) at that sample, run through the measured history to the switch."""

    def __init__(self, p, Q, V: float, dt: float):
        self.p, self.Q, self.V, self.dt = np.asarray(p, np.float64), Q, V, dt
        self.x = self.P = None

    def _a(self, al, j):
        """a(j) = alpha(j - d) on the measured alpha history (linear interpolation, a(<0) = alpha_0)."""
        t = j - self.p[2]
        i0 = int(math.floor(t))
        f = t - i0
        lo, hi = max(i0, 0), max(min(i0 + 1, len(al) - 1), 0)
        return (1 - f) * al[lo] + f * al[hi] if i0 >= 0 else al[0]

    def start(self, th, al, j0: int):
        th, al = np.asarray(th[:j0 + 1], np.float64), np.asarray(al[:j0 + 1], np.float64)
        beta, bd, _ = arm_states(*self.p[:4], al, th, self.dt, sigma=_sigma(self.p))
        thd = (th[-1] - th[-2]) / self.dt if len(th) > 1 else 0.0
        self.x = np.array([beta[-1], bd[-1], th[-1], thd])
        self.P = np.diag([1e-4, 1e-2, self.V, 1e-2])
        self.j = j0

    def step(self, th, al):
        """Predict from sample j to j + 1 (alpha measured to j + 1), update on theta_{j+1}; a
        non-finite reading leaves the estimate as it is."""
        j, dt = self.j, self.dt
        a0, a1 = self._a(al, j), self._a(al, j + 1)
        if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(th[j + 1])):
            self.j = j + 1                # a bad reading: the estimate held, the sample skipped
            return
        h = np.array([1e-6, 1e-5, 1e-6, 1e-5])
        X = np.vstack([self.x, self.x + np.diag(h), self.x - np.diag(h)])   # one batched RK4
        Y = rk4(self.p, X, a0, a1, dt)
        xp, F = Y[0], ((Y[1:5] - Y[5:9]) / (2 * h)[:, None]).T
        P = F @ self.P @ F.T + self.Q
        S = P[2, 2] + self.V
        g = P[:, 2] / S
        self.x = xp + g * (th[j + 1] - xp[2])
        IKC = np.eye(4) - np.outer(g, np.eye(4)[2])
        self.P = IKC @ P @ IKC.T + self.V * np.outer(g, g)   # Joseph form
        self.j = j + 1

    def run_to(self, th, al, j: int):
        while self.j < j:
            self.step(th, al)


class GreyBalance:
    """The balance on the grey box for one controller: u = -K s^ (``GreyModel.lqr``), s^ =
    [the filter's beta, beta', theta - the nearest upright, theta' (``GreyEKF``), the measured
    alpha lags, the set-points sent].  ``observe`` advances the filter to the newest sample
    (started at sample ``start`` of the histories, or at the first call); ``u`` observes, then
    returns the set-point (unclamped: the controller clamps).  CPU ms per sample observed (the
    filter, plus the gain at a ``u``) in ``ms``."""

    def __init__(self, p, model: GreyModel, K, Q, V: float, dt: float, info=None):
        self.p, self.model, self.K, self.Q, self.V, self.dt = p, model, K, Q, V, dt
        self.info = info or {}
        self.reset()

    @classmethod
    def fit(cls, trajs, dyn, settings, V: float, dt: float):
        """Fitted on ``trajs`` (``fit``), the alpha rows of ``dyn``, the LQR weights of
        ``settings``; None where the gain does not stabilise the model or the fit fails."""
        try:
            p, info = fit(trajs, dt)
            model = GreyModel(p, dyn, dt)
            K = model.lqr(settings, dt)
        except (ValueError, np.linalg.LinAlgError):
            return None
        return cls(p, model, K, process_noise(info["one_step_rms"], V, dt), V, dt, info)

    def reset(self) -> None:
        self.ekf = GreyEKF(self.p, self.Q, self.V, self.dt)
        self.ms = []

    def observe(self, theta, alpha, start: int | None = None) -> None:
        t0 = time.process_time()
        f = self.ekf
        if f.x is None:
            if len(theta) < 3:
                return
            f.start(theta, alpha, max(2, len(theta) - 1 if start is None else start))
        f.run_to(theta, alpha, len(theta) - 1)
        self.ms.append(1e3 * (time.process_time() - t0))

    def state(self, alpha, sent, target: float):
        """s^ of the class docstring (theta about ``target``), or None before the filter starts."""
        m, x = self.model, self.ekf.x
        if x is None:
            return None
        s = np.zeros(m.n)
        s[:4] = x
        s[2] = x[2] - target
        idx = np.maximum(len(alpha) - 1 - np.arange(m.na), 0)
        s[m.ia:m.iu] = np.asarray(alpha, dtype=np.float64)[idx]
        j = len(sent) - 1 - np.arange(m.nu)
        s[m.iu:] = [sent[i] if i >= 0 else 0.0 for i in j]
        return s

    def u(self, theta, alpha, sent, target: float) -> float:
        self.observe(theta, alpha)
        t0 = time.process_time()
        s = self.state(alpha, sent, target)
        if s is None:                     # fewer than 3 samples: nothing to balance on yet
            return 0.0
        u = float(-(self.K @ s))
        self.ms[-1] += 1e3 * (time.process_time() - t0)
        return u


def steady_gain(model: GreyModel, Q, V: float) -> np.ndarray:
    """L (4,) of the linear filter of the model's [beta, beta', phi, phi'] on phi at its steady
    state (the DARE of the dual), alpha known."""
    C = np.array([[0.0, 0.0, 1.0, 0.0]])
    P = scipy.linalg.solve_discrete_are(model.Phi.T, C.T, Q, np.array([[V]]))
    return (P @ C.T / (C @ P @ C.T + V))[:, 0]


def closed_loop_radius(model: GreyModel, K, L, Ao, Bo) -> float:
    """The spectral radius of the LTI controller (u = -K m, m = [x^, alpha lags, u lags], x^ the
    linear filter with gain L at its steady state, predicting with the model's sampled upright
    dynamics and the measured alpha) closed around the simulator's linearised sample map
    z+ = Ao z + Bo u (z = [alpha, beta, theta, rates, u lags], deviations from upright rest),
    noise-free and unclamped (a diagnostic: below 1 the controller stabilises the plant)."""
    nz, n, na = len(Ao), model.n, model.na
    Bo = np.asarray(Bo).reshape(-1)
    ia, iu = model.ia, model.iu
    # the controller memory's next value as a linear map of [z; m] and u
    Mz, Mm, Mu = np.zeros((n, nz)), np.zeros((n, n)), np.zeros(n)
    # alpha lags: alpha_{k+1} = Ao[0] z + Bo[0] u, shifted
    Mz[ia] = Ao[0]
    Mu[ia] = Bo[0]
    for r in range(1, na):
        Mm[ia + r, ia + r - 1] = 1.0
    Mu[iu] = 1.0
    for r in range(1, model.nu):
        Mm[iu + r, iu + r - 1] = 1.0
    # x^+ = (I - L C)(Phi x^ + G0 a_k + G1 a_{k+1}) + L phi_{k+1}; a_k, a_{k+1} from the lags
    d = model.p[2]
    i, f = int(math.floor(d)), d - math.floor(d)
    if i + 1 >= na:
        i, f = na - 2, 1.0
    e0 = np.zeros(n)
    e0[ia + i], e0[ia + i + 1] = 1 - f, f
    e1 = np.zeros(n)                      # on the NEXT memory
    e1[ia + i], e1[ia + i + 1] = 1 - f, f
    C = np.array([0.0, 0.0, 1.0, 0.0])
    IKC = np.eye(4) - np.outer(L, C)
    # a_{k+1} = e1 . m_{k+1} (the alpha rows of m_{k+1} filled above)
    pre_m = np.zeros((4, n))
    pre_m[:, :4] = model.Phi
    pre_m += np.outer(model.G0, e0)
    Xz = IKC @ np.outer(model.G1, e1 @ Mz) + np.outer(L, Ao[2])
    Xm = IKC @ (pre_m + np.outer(model.G1, e1 @ Mm))
    Xu = IKC @ model.G1 * (e1 @ Mu) + L * Bo[2]
    Mz[:4], Mm[:4], Mu[:4] = Xz, Xm, Xu
    Acl = np.block([[Ao, np.zeros((nz, n))], [Mz, Mm]])
    b = np.r_[Bo, Mu]
    Acl = Acl - np.outer(b, np.r_[np.zeros(nz), np.asarray(K)])
    return float(np.abs(np.linalg.eigvals(Acl)).max())


def alpha_to_theta(p, freqs_hz, dt: float) -> np.ndarray:
    """The model's upright frequency response from the wrist angle alpha to theta (complex, at
    ``freqs_hz``): C (s I - A)^-1 (B_a + s B_v) e^{-s d dt} of the linearised continuous model."""
    w, z, d, rho, kappa, g0, c, _, _ = np.asarray(p, np.float64)
    det = 1.0 - rho * kappa
    spring = np.array([-w * w, -2 * z * w, 0.0, 0.0, w * w, 2 * z * w])
    pend = np.array([0.0, 0.0, g0, -c, 0.0, 0.0])
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    rb, rt = (spring + rho * pend) / det, (pend + kappa * spring) / det
    A[1], A[3] = rb[:4], rt[:4]
    Ba, Bv = np.array([0.0, rb[4], 0.0, rt[4]]), np.array([0.0, rb[5], 0.0, rt[5]])
    out = []
    for f in np.atleast_1d(freqs_hz):
        s_ = 2j * math.pi * f
        x = np.linalg.solve(s_ * np.eye(4) - A, Ba + s_ * Bv)
        out.append(x[2] * np.exp(-s_ * d * dt))
    return np.asarray(out)


def plant_alpha_to_theta(Ao, Bo, freqs_hz, dt: float) -> np.ndarray:
    """The simulator's alpha -> theta response at upright: the ratio of its sampled u -> theta and
    u -> alpha responses (``sample_jacobians``' z = [alpha, beta, theta, ...]) at z = e^{j w dt}."""
    Bo = np.asarray(Bo).reshape(-1)
    out = []
    for f in np.atleast_1d(freqs_hz):
        zz = np.exp(2j * math.pi * f * dt)
        x = np.linalg.solve(zz * np.eye(len(Ao)) - Ao, Bo)
        out.append(x[2] / x[0])
    return np.asarray(out)
