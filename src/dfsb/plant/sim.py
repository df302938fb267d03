"""MuJoCo simulation of the plant: set-points in, encoder measurements out, at 140 Hz.

Sample k (time k/140 s) is measured first, then the set-point u_k is limited (rate, then
range), written to the servo, and the physics advances ``substeps`` steps; MuJoCo's actuator
delay makes the servo see u_k one transport delay later. Measured are the wrist encoder
(alpha) and the pendulum encoder (theta, unwrapped, 0 hanging down), rounded to whole counts
plus Gaussian noise, and the set-point sent (u). The base arm's angle beta after the
compliance is in the truth only.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..data import Trajectory
from ..errors import DfsbError
from .mjcf import JOINTS, build_model
from .params import FurutaParams

__all__ = ["FurutaPlant", "SimResult", "check_seed", "limit_setpoints", "linear_modes", "measure",
           "sample_jacobians"]


@dataclass
class SimResult:
    """``measured``: Trajectory (t, alpha, theta, u); ``truth``: true signals at the same times.

    truth keys: ``t``, ``alpha``, ``beta``, ``theta`` (rad), ``alpha_dot``, ``beta_dot``,
    ``theta_dot`` (rad/s), ``u_requested`` (the set-points before the limits).
    """

    measured: Trajectory
    truth: dict[str, np.ndarray] = field(default_factory=dict)


def check_seed(seed: int) -> int:
    """A seed as numpy takes it: an integer >= 0 (DfsbError otherwise)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise DfsbError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def limit_setpoints(requested: np.ndarray, p: FurutaParams, previous: float = 0.0) -> np.ndarray:
    """The set-points actually sent: rate-limited to ``rate_max`` from ``previous``, then
    clipped to +-``u_max`` (the robot's interface refuses anything else)."""
    req = np.asarray(requested, dtype=np.float64).reshape(-1)
    if not np.isfinite(req).all():
        raise DfsbError("set-points must be finite numbers")
    step = p.rate_max * p.dt
    out = np.empty_like(req)
    prev = float(previous)
    for k, r in enumerate(req):
        prev = min(max(prev + min(max(r - prev, -step), step), -p.u_max), p.u_max)
        out[k] = prev
    return out


def measure(angles: np.ndarray, p: FurutaParams, rng: np.random.Generator) -> np.ndarray:
    """Encoder readings of true angles: nearest whole count, then + N(0, noise_std^2)."""
    q = np.asarray(angles, dtype=np.float64)
    if p.encoder_step > 0:
        q = np.round(q / p.encoder_step) * p.encoder_step
    if p.noise_std > 0:
        q = q + rng.normal(0.0, p.noise_std, size=q.shape)
    return q


class FurutaPlant:
    """The simulated Furuta pendulum on a robot wrist (MuJoCo).

    ``simulate`` is a pure function of (params, seed, set-points, initial_theta): the noise
    generator restarts from ``seed`` at every call. ``reset``/``step`` drive the same plant
    one sample at a time (the Gymnasium environment uses them). Assigning ``params``
    regenerates the MJCF and the model.
    """

    def __init__(self, params: FurutaParams | None = None, seed: int = 0) -> None:
        self.seed = check_seed(seed)
        self.params = FurutaParams() if params is None else params

    # ------------------------------------------------------------------ model

    @property
    def params(self) -> FurutaParams:
        """The parameters; setting them rebuilds the MuJoCo model from a new MJCF."""
        return self._params

    @params.setter
    def params(self, value: FurutaParams) -> None:
        if not isinstance(value, FurutaParams):
            raise DfsbError(f"params must be FurutaParams, got {type(value).__name__}")
        self._params = value
        self.model = build_model(value)
        self.data = mujoco.MjData(self.model)
        self._qadr = [int(self.model.jnt_qposadr[self.model.joint(n).id]) for n in JOINTS]
        self._vadr = [int(self.model.jnt_dofadr[self.model.joint(n).id]) for n in JOINTS]
        self.reset()

    # ------------------------------------------------------------------ stepping

    def reset(self, initial_theta: float = 0.0, seed: int | None = None) -> np.ndarray:
        """Rest state (alpha = beta = 0, pendulum at ``initial_theta``); returns the measurement."""
        if seed is not None:
            self.seed = check_seed(seed)
        if not np.isfinite(initial_theta):
            raise DfsbError(f"initial_theta must be a finite angle, got {initial_theta!r}")
        self.rng = np.random.default_rng(self.seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr[2]] = float(initial_theta)
        mujoco.mj_forward(self.model, self.data)
        self.last_u = 0.0
        return self.measure()

    def true_state(self) -> np.ndarray:
        """[alpha, beta, theta, alpha_dot, beta_dot, theta_dot] now."""
        qa, qc, qt = (self.data.qpos[i] for i in self._qadr)
        va, vc, vt = (self.data.qvel[i] for i in self._vadr)
        return np.array([qa, qa + qc, qt, va, va + vc, vt])

    def measure(self) -> np.ndarray:
        """Measured [alpha, theta] now (quantised + noise)."""
        s = self.true_state()
        return measure(s[[0, 2]], self.params, self.rng)

    def step(self, setpoint: float) -> np.ndarray:
        """Send one set-point (limited), advance one sample; returns the new measurement."""
        self._advance(float(limit_setpoints([setpoint], self.params, self.last_u)[0]))
        return self.measure()

    def _advance(self, u: float) -> None:
        self.data.ctrl[0] = u
        self.last_u = u
        mujoco.mj_step(self.model, self.data, nstep=self.params.substeps)

    def snapshot(self) -> tuple:
        """The full simulation state (MuJoCo data incl. the delay buffer, last set-point)."""
        return copy.copy(self.data), self.last_u

    def restore(self, snap: tuple) -> None:
        """Return to a :meth:`snapshot` (which stays reusable)."""
        self.data, self.last_u = copy.copy(snap[0]), snap[1]

    def run(self, setpoints: np.ndarray) -> np.ndarray:
        """Send set-points (limited) from the current state; true states (T, 6) before each."""
        u = limit_setpoints(setpoints, self.params, self.last_u)
        states = np.empty((u.shape[0], 6))
        for k, uk in enumerate(u):
            states[k] = self.true_state()
            self._advance(uk)
        return states

    # ------------------------------------------------------------------ whole runs

    def simulate(self, setpoints: np.ndarray, initial_theta: float = 0.0) -> SimResult:
        """Run a set-point sequence from rest; one sample per set-point."""
        p = self.params
        req = np.asarray(setpoints, dtype=np.float64).reshape(-1)
        if req.shape[0] < 2:
            raise DfsbError(f"simulate needs at least 2 set-points, got {req.shape[0]}")
        u = limit_setpoints(req, p)
        self.reset(initial_theta)
        states = self.run(u)
        t = np.arange(u.shape[0]) * p.dt
        meas = measure(states[:, [0, 2]], p, self.rng)
        traj = Trajectory(
            t=t,
            columns={"alpha": meas[:, 0], "theta": meas[:, 1], "u": u},
            source="<dfsb plant>",
            meta={"plant": p.to_dict(), "seed": self.seed, "initial_theta": float(initial_theta)},
        )
        names = ("alpha", "beta", "theta", "alpha_dot", "beta_dot", "theta_dot")
        truth = {"t": t, **{n: states[:, i].copy() for i, n in enumerate(names)}, "u_requested": req}
        return SimResult(measured=traj, truth=truth)


def linear_modes(params: FurutaParams, theta: float = 0.0) -> list[tuple[float, float]]:
    """Oscillatory modes (frequency Hz, damping ratio) of the plant linearised at rest at
    ``theta`` (0 hanging), servo closed, no delay: the compliance, servo and pendulum modes."""
    p = params.replace(delay=0.0, friction2=0.0)
    model = build_model(p)
    data = mujoco.MjData(model)
    data.qpos[int(model.jnt_qposadr[model.joint("pendulum").id])] = theta
    mujoco.mj_forward(model, data)
    nv = model.nv
    A = np.zeros((2 * nv, 2 * nv))
    mujoco.mjd_transitionFD(model, data, 1e-7, True, A, None, None, None)
    lam = np.log(np.linalg.eigvals(A).astype(complex)) / model.opt.timestep
    modes = sorted(
        {(round(abs(z) / (2 * np.pi), 6), round(-z.real / abs(z), 6)) for z in lam if z.imag > 1e-6}
    )
    return [(float(f), float(z)) for f, z in modes]


def _servo_lags(params: FurutaParams) -> list[int]:
    """Per physics substep j of sample k, the lag i of the set-point u_{k-i} the delayed servo
    holds: MuJoCo's zero-order-hold delay of D - 1/2 physics steps (``mjcf``) reads the set-point
    written D physics steps before, i = ceil((D - j) / S), S = substeps."""
    D, S = params.delay_steps, params.substeps
    return [-((j - D) // S) for j in range(S)]


def sample_jacobians(params: FurutaParams, theta: float = np.pi, past: int = 2,
                     eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, z*) of the plant's sample map z_{k+1} = f(z_k, u_k) linearised at rest at
    ``theta`` (pi: upright) by central differences, z = [alpha, beta, theta, alpha_dot,
    beta_dot, theta_dot] (``true_state``) + the past set-points [u_{k-1}, ..., u_{k-L}]
    (L = ``past``, or more when the delay needs them): the actuator delay as states, each
    substep's servo holding u_{k-i} of ``_servo_lags`` (checked against the delayed plant in
    tests/test_catch_counterfactual.py).  Coulomb friction (MuJoCo's frictionloss) is left out:
    it is not differentiable at rest."""
    lags = _servo_lags(params)
    L = max(int(past), max(lags))
    model = build_model(params.replace(delay=0.0, friction2=0.0))
    data = mujoco.MjData(model)
    qadr = [int(model.jnt_qposadr[model.joint(n).id]) for n in JOINTS]
    vadr = [int(model.jnt_dofadr[model.joint(n).id]) for n in JOINTS]
    tr = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])   # qpos -> (alpha, beta, theta)
    inv = np.linalg.inv(tr)

    def f(z, u):
        mujoco.mj_resetData(model, data)
        data.qpos[qadr], data.qvel[vadr] = inv @ z[:3], inv @ z[3:6]
        held = np.r_[u, z[6:]]                       # held[i] = u_{k-i}
        for i in lags:
            data.ctrl[0] = held[i]
            mujoco.mj_step(model, data)
        return np.r_[tr @ data.qpos[qadr], tr @ data.qvel[vadr], held[:L]]

    zs = np.zeros(6 + L)
    zs[2] = float(theta)
    A = np.empty((zs.size, zs.size))
    for i in range(zs.size):
        d = np.zeros(zs.size)
        d[i] = eps
        A[:, i] = (f(zs + d, 0.0) - f(zs - d, 0.0)) / (2 * eps)
    B = ((f(zs, eps) - f(zs, -eps)) / (2 * eps))[:, None]
    return A, B, zs
