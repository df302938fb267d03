"""The second embedded plant ``arm3``: a torque-driven 3-joint serial arm (base yaw q1, shoulder
q2, elbow q3) of small-industrial proportions, for multi-joint inverse dynamics off the training
postures.

One validated dataclass, :class:`Arm3Params`; the MJCF text is generated from it
(:func:`to_mjcf`, ``arm3_default.xml`` is its output for the defaults); :func:`simulate` runs a
position reference through the arm's joint controller (PD with gravity feed-forward) in MuJoCo
and logs what a robot controller logs at 250 Hz: quantised joint encoders q1..q3 and the
joint torques tau1..tau3 (the applied torque plus the noise of its current measurement). The
rigid-body terms (:func:`mass_matrix`, :func:`gravity_torque`) are the textbook equations of
this arm, written out independently of the MJCF; the tests compare them with MuJoCo.

Kinematics (world z up, gravity -z): the base turns about z (q1); the shoulder axis is
horizontal through the yaw axis, q2 = 0 with the upper arm horizontal, q2 > 0 raising it; the
elbow axis is parallel at distance ``L2``, q3 the fore-arm's angle relative to the upper arm.
Each link's centre of mass lies on its axis at ``c2``/``c3``; principal inertias (about the
link axis, the joint axis, the third axis) are explicit. Each joint has a gear with reflected
rotor inertia ``gear^2 * rotor_inertia`` (MuJoCo ``armature``), viscous ``damping`` and Coulomb
``frictionloss``, and a torque actuator limited to +-``tau_max``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from ..data import Trajectory
from ..errors import DfsbError
from .excitation import _fade, random_sines
from .params import INTEGRATORS, PlantParams
from .sim import SimResult, check_seed, measure

__all__ = [
    "ARM3_EXCITATIONS",
    "Arm3Params",
    "DEFAULT_XML",
    "JOINTS",
    "TORQUES",
    "arm3_physics_text",
    "build_model",
    "gravity_torque",
    "mass_matrix",
    "reference",
    "run_arm3",
    "simulate",
    "to_mjcf",
]

#: Joint (and measured position column) names, base to tip; torque columns in the same order.
JOINTS = ("q1", "q2", "q3")
TORQUES = ("tau1", "tau2", "tau3")
DEFAULT_XML = Path(__file__).with_name("arm3_default.xml")

#: Excitations: PD tracking of random sums of sinusoids whose reference spans a posture range
#: (rad, per joint). "sin" stays in the working postures; "reach" shares part of them and
#: reaches outside on every joint (shoulder raised higher, elbow stretched and folded further).
ARM3_EXCITATIONS = {
    "sin": ((-0.8, 0.8), (-0.3, 0.5), (0.5, 1.5)),
    "reach": ((-1.6, 1.6), (0.0, 1.2), (0.0, 2.3)),
}
#: Frequencies (Hz) of the reference's sinusoids: slow, large industrial motions.
FREQ = (0.08, 0.7)
RAMP = 1.0  # s, the reference fades in from the range's centre (where the arm starts at rest)


@dataclass(frozen=True)
class Arm3Params(PlantParams):
    """Physical, controller and measurement parameters of the arm (SI; per-joint tuples base
    to tip). Link inertias are about each link's centre of mass: (along the link, about the
    joint axis, the third axis)."""

    # --- base (turret) about the yaw axis: a cast housing with the shoulder motor.
    I1: float = 0.25  # kg m^2

    # --- upper arm: 0.45 m aluminium casting with the elbow motor near its far end.
    L2: float = 0.45  # m, shoulder -> elbow
    m2: float = 9.0  # kg
    c2: float = 0.21  # m, shoulder -> centre of mass (casting 0.18, elbow motor at 0.42)
    I2: tuple[float, float, float] = (0.025, 0.20, 0.20)  # kg m^2: along, joint axis, third

    # --- fore-arm with wrist and a 3 kg payload at its tip.
    L3: float = 0.40  # m, elbow -> tool point (drawing; the dynamics use c3 and I3)
    m3: float = 6.0  # kg, fore-arm 2.5 + wrist 0.5 + payload 3
    c3: float = 0.28  # m, elbow -> centre of mass
    I3: tuple[float, float, float] = (0.012, 0.11, 0.11)  # kg m^2

    # --- drives: gear ratio and rotor inertia (reflected: gear^2 * rotor_inertia), friction.
    gear: tuple[float, float, float] = (120.0, 120.0, 100.0)
    rotor_inertia: tuple[float, float, float] = (2.0e-5, 2.0e-5, 1.2e-5)  # kg m^2 (motor side)
    damping: tuple[float, float, float] = (3.0, 3.0, 1.5)  # N m s/rad, viscous (joint side)
    frictionloss: tuple[float, float, float] = (4.0, 5.0, 2.5)  # N m, Coulomb (joint side)
    tau_max: tuple[float, float, float] = (150.0, 250.0, 120.0)  # N m, actuator limits

    # --- joint controller (PD + gravity feed-forward), bandwidth per joint.
    servo_freq: tuple[float, float, float] = (3.0, 3.0, 3.5)  # Hz
    servo_zeta: float = 1.0

    # --- measurement.
    counts_per_rev: int = 2**18  # joint-side encoder counts (motor encoder x gear); 0 = ideal
    noise_std: float = 2.0e-6  # rad, additive encoder noise (about a tenth of a count)
    torque_noise_std: tuple[float, float, float] = (0.4, 0.6, 0.3)  # N m, current measurement
    sample_rate: float = 250.0  # Hz, the controller's logging rate
    substeps: int = 8  # physics steps per sample: 2 kHz

    # --- physics.
    gravity: float = 9.81
    integrator: str = "implicitfast"

    def __post_init__(self) -> None:
        per_joint = ("I2", "I3", "gear", "rotor_inertia", "damping", "frictionloss", "tau_max",
                     "servo_freq", "torque_noise_std")
        for name in per_joint:
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == 3):
                self._fail(f"{name} must be 3 numbers (one per joint), got {value!r}")
        self._check_fields(
            positive=("I1", "L2", "m2", "c2", "I2", "L3", "m3", "c3", "I3", "gear",
                      "rotor_inertia", "tau_max", "servo_freq", "servo_zeta", "sample_rate",
                      "gravity"),
            nonneg=("damping", "frictionloss", "noise_std", "torque_noise_std"),
            integers=(("counts_per_rev", 0), ("substeps", 1)),
        )
        if self.integrator not in INTEGRATORS:
            self._fail(f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if self.c2 > self.L2:
            self._fail(f"c2 = {self.c2} must not exceed the upper-arm length L2 = {self.L2}")
        for name in ("I2", "I3"):
            a, b, c = getattr(self, name)
            if a > b + c or b > a + c or c > a + b:
                self._fail(f"{name} = {getattr(self, name)} violates the triangle inequality")

    @property
    def armature(self) -> tuple[float, ...]:
        """Reflected rotor inertia per joint, gear^2 * rotor_inertia (kg m^2)."""
        return tuple(g * g * j for g, j in zip(self.gear, self.rotor_inertia))

    def ideal(self, friction: bool = True) -> "Arm3Params":
        """The noise-free, unquantised arm of the reference tests (Coulomb friction optional)."""
        changes = {"noise_std": 0.0, "counts_per_rev": 0, "torque_noise_std": (0.0, 0.0, 0.0)}
        if not friction:
            changes["frictionloss"] = (0.0, 0.0, 0.0)
        return self.replace(**changes)


# ----------------------------------------------------------------------------- MJCF
def _f(x: float) -> str:
    return repr(float(x))


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


@functools.lru_cache(maxsize=32)
def to_mjcf(params: Arm3Params) -> str:
    """The MJCF text for ``params`` (cached: the parameters are frozen)."""
    p, arm = params, params.armature
    h = 0.40  # shoulder height above the floor (drawing only: the yaw axis passes through it)

    def joint(i: int, axis: str) -> str:
        return (f'<joint name="{JOINTS[i]}" type="hinge" axis="{axis}" armature="{_f(arm[i])}" '
                f'damping="{_f(p.damping[i])}" frictionloss="{_f(p.frictionloss[i])}"/>')

    motors = "\n".join(
        f'    <motor name="{TORQUES[i]}" joint="{JOINTS[i]}" gear="1" '
        f'ctrlrange="{_f(-p.tau_max[i])} {_f(p.tau_max[i])}"/>' for i in range(3))
    return f"""<mujoco model="dfsb_arm3">
  <!-- Generated by dfsb.plant.arm3.to_mjcf from Arm3Params; do not edit by hand. -->
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{_f(p.physics_dt)}" integrator="{p.integrator}" gravity="0 0 {_f(-p.gravity)}">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light pos="0.5 -0.8 1.8" dir="-0.3 0.4 -1"/>
    <camera name="view" mode="fixed" pos="1.6 -1.6 1.2" xyaxes="0.707 0.707 0 -0.3 0.3 0.9"/>
    <geom name="floor" type="plane" size="2 2 0.01" rgba=".8 .8 .8 1" contype="0" conaffinity="0"/>
    <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 {_f(h - 0.12)}" size="0.09" rgba=".3 .3 .3 1" contype="0" conaffinity="0"/>
    <body name="base" pos="0 0 {_f(h)}">
      {joint(0, "0 0 1")}
      <inertial pos="0 0 0" mass="12.0" diaginertia="{_f(p.I1)} {_f(p.I1)} {_f(p.I1)}"/>
      <geom name="turret" type="cylinder" fromto="0 0 -0.12 0 0 0.05" size="0.08" rgba=".95 .6 .1 1" contype="0" conaffinity="0"/>
      <body name="upper">
        {joint(1, "0 -1 0")}
        <inertial pos="{_f(p.c2)} 0 0" mass="{_f(p.m2)}" diaginertia="{_v(p.I2)}"/>
        <geom name="upper" type="capsule" fromto="0 0 0 {_f(p.L2)} 0 0" size="0.05" rgba=".95 .6 .1 1" contype="0" conaffinity="0"/>
        <body name="fore" pos="{_f(p.L2)} 0 0">
          {joint(2, "0 -1 0")}
          <inertial pos="{_f(p.c3)} 0 0" mass="{_f(p.m3)}" diaginertia="{_v(p.I3)}"/>
          <geom name="fore" type="capsule" fromto="0 0 0 {_f(p.L3)} 0 0" size="0.035" rgba=".9 .9 .9 1" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
</mujoco>
"""


def build_model(params: Arm3Params) -> mujoco.MjModel:
    """Compile the MJCF of ``params`` into a fresh ``MjModel``."""
    return mujoco.MjModel.from_xml_string(to_mjcf(params))


def write_default_xml(path: str | Path = DEFAULT_XML) -> Path:
    """Write the MJCF of the default parameters (regenerates the shipped file)."""
    path = Path(path)
    path.write_text(to_mjcf(Arm3Params()))
    return path


# ----------------------------------------------------------------------------- textbook terms
def mass_matrix(p: Arm3Params, q) -> np.ndarray:
    """M(q) of the arm with the reflected rotor inertias, from its kinetic energy
    T = 1/2 sum_i (m_i |v_ci|^2 + w_i^T I_i w_i): with b = q2 + q3,
    M11 = I1 + a1 + I2x sin^2 q2 + I2z cos^2 q2 + m2 c2^2 cos^2 q2 + I3x sin^2 b + I3z cos^2 b
          + m3 (L2 cos q2 + c3 cos b)^2,
    M22 = a2 + I2y + m2 c2^2 + I3y + m3 (L2^2 + c3^2 + 2 L2 c3 cos q3),
    M23 = I3y + m3 (c3^2 + L2 c3 cos q3), M33 = a3 + I3y + m3 c3^2, M12 = M13 = 0."""
    _, q2, q3 = (float(v) for v in q)
    b = q2 + q3
    a1, a2, a3 = p.armature
    (I2x, I2y, I2z), (I3x, I3y, I3z) = p.I2, p.I3
    m11 = (p.I1 + a1 + I2x * math.sin(q2) ** 2 + (I2z + p.m2 * p.c2**2) * math.cos(q2) ** 2
           + I3x * math.sin(b) ** 2 + I3z * math.cos(b) ** 2
           + p.m3 * (p.L2 * math.cos(q2) + p.c3 * math.cos(b)) ** 2)
    m23 = I3y + p.m3 * (p.c3**2 + p.L2 * p.c3 * math.cos(q3))
    m22 = a2 + I2y + p.m2 * p.c2**2 + I3y + p.m3 * (p.L2**2 + p.c3**2 + 2 * p.L2 * p.c3 * math.cos(q3))
    m33 = a3 + I3y + p.m3 * p.c3**2
    return np.array([[m11, 0.0, 0.0], [0.0, m22, m23], [0.0, m23, m33]])


def gravity_torque(p: Arm3Params, q) -> np.ndarray:
    """g(q) = dV/dq, V = g (m2 c2 sin q2 + m3 (L2 sin q2 + c3 sin(q2 + q3)))."""
    q = np.asarray(q, dtype=np.float64)
    q2, b = q[..., 1], q[..., 1] + q[..., 2]
    g3 = p.gravity * p.m3 * p.c3 * np.cos(b)
    g2 = p.gravity * (p.m2 * p.c2 + p.m3 * p.L2) * np.cos(q2) + g3
    return np.stack([np.zeros_like(g2), g2, g3], axis=-1)


def _gains(p: Arm3Params) -> tuple[np.ndarray, np.ndarray]:
    """PD gains per joint, kp = J w^2, kd = 2 zeta J w, on the diagonal of M at q = (0, 0, pi/2)."""
    J = np.diag(mass_matrix(p, (0.0, 0.0, 0.5 * math.pi)))
    w = 2.0 * math.pi * np.asarray(p.servo_freq)
    return J * w**2, 2.0 * p.servo_zeta * J * w


# ----------------------------------------------------------------------------- excitation
def reference(duration: float, seed: int, ranges, params: Arm3Params | None = None) -> np.ndarray:
    """Joint position reference (T, 3) at the sample rate: per joint a random sum of 3-6
    sinusoids (``FREQ`` Hz, random amplitudes and phases), scaled to span its posture range
    ``ranges[j] = (low, high)`` and faded in from the range's centre over ``RAMP`` s."""
    p = Arm3Params() if params is None else params
    ranges = np.asarray(ranges, dtype=np.float64)
    if ranges.shape != (3, 2) or not np.isfinite(ranges).all() or (ranges[:, 1] <= ranges[:, 0]).any():
        raise DfsbError(f"posture ranges must be 3 pairs (low < high) in rad, got {ranges.tolist()}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise DfsbError(f"duration must be a positive number of seconds, got {duration!r}")
    n = int(round(duration * p.sample_rate))
    if n < 2:
        raise DfsbError(f"duration {duration} s is shorter than two samples at {p.sample_rate:g} Hz")
    rng = np.random.default_rng(check_seed(seed))
    t = np.arange(n) * p.dt
    mid, half = ranges.mean(axis=1), 0.5 * (ranges[:, 1] - ranges[:, 0])
    out = np.empty((n, 3))
    for j in range(3):
        s = random_sines(rng, t, FREQ)
        out[:, j] = mid[j] + half[j] * _fade(t, RAMP) * s / np.abs(s).max()
    return out


# ----------------------------------------------------------------------------- simulation
def simulate(params: Arm3Params, q_ref: np.ndarray, seed: int = 0) -> SimResult:
    """Track ``q_ref`` (T, 3) from rest at q_ref[0]: at each sample k measure (q_k quantised +
    noise), apply tau_k = g(q) + kp (q_ref - q) + kd (qd_ref - qd) (true state, clipped to
    +-tau_max, held for the sample), and log tau_k + N(0, torque_noise_std^2). ``truth``: t,
    q, qd, qacc (MuJoCo's at the start of the sample, under tau_k) and tau (applied), (T, 3)
    each. A pure function of (params, q_ref, seed)."""
    p = params
    q_ref = np.asarray(q_ref, dtype=np.float64)
    if q_ref.ndim != 2 or q_ref.shape[1] != 3 or q_ref.shape[0] < 2 or not np.isfinite(q_ref).all():
        raise DfsbError(f"q_ref must be finite with shape (T >= 2, 3), got {q_ref.shape}")
    rng = np.random.default_rng(check_seed(seed))
    model = build_model(p)
    data = mujoco.MjData(model)
    data.qpos[:] = q_ref[0]
    qd_ref = np.gradient(q_ref, p.dt, axis=0)
    kp, kd = _gains(p)
    lim = np.asarray(p.tau_max)
    T = q_ref.shape[0]
    q, qd, qacc, tau = (np.empty((T, 3)) for _ in range(4))
    for k in range(T):
        q[k], qd[k] = data.qpos, data.qvel
        tau[k] = np.clip(gravity_torque(p, q[k]) + kp * (q_ref[k] - q[k]) + kd * (qd_ref[k] - qd[k]),
                         -lim, lim)
        data.ctrl[:] = tau[k]
        mujoco.mj_forward(model, data)
        qacc[k] = data.qacc
        mujoco.mj_step(model, data, nstep=p.substeps)
    meas = measure(q, p, rng)
    logged = tau + rng.normal(size=tau.shape) * np.asarray(p.torque_noise_std)
    t = np.arange(T) * p.dt
    traj = Trajectory(
        t=t,
        columns={**{n: meas[:, i] for i, n in enumerate(JOINTS)},
                 **{n: logged[:, i] for i, n in enumerate(TORQUES)}},
        source="<dfsb arm3>",
        meta={"plant": "arm3", "params": p.to_dict(), "seed": int(seed)},
    )
    return SimResult(measured=traj, truth={"t": t, "q": q, "qd": qd, "qacc": qacc, "tau": tau})


def run_arm3(excitation: str, duration: float, seed: int, params: Arm3Params | None = None,
             ranges=None) -> tuple[Trajectory, dict[str, np.ndarray]]:
    """Simulate excitation ``excitation`` (a key of ``ARM3_EXCITATIONS``, or any name with
    explicit ``ranges``): (measured Trajectory, truth). Reference and noise use two generators
    spawned from ``seed``."""
    if ranges is None:
        try:
            ranges = ARM3_EXCITATIONS[excitation]
        except KeyError:
            raise DfsbError(f"unknown arm3 excitation {excitation!r} (choose from "
                            f"{', '.join(ARM3_EXCITATIONS)})") from None
    p = Arm3Params() if params is None else params
    ss_ref, ss_noise = np.random.SeedSequence(check_seed(seed)).spawn(2)
    q_ref = reference(duration, int(ss_ref.generate_state(1)[0]), ranges, p)
    res = simulate(p, q_ref, int(ss_noise.generate_state(1)[0]))
    res.measured.meta.update({"excitation": excitation, "excitation_seed": int(seed),
                              "duration": float(duration),
                              "postures": [list(map(float, r)) for r in ranges]})
    res.measured.source = f"<dfsb arm3: {excitation} seed {seed}>"
    res.truth["q_ref"] = q_ref
    return res.measured, res.truth


def arm3_physics_text(target: str) -> str:
    """The shipped physics file of one joint's torque (``tau1``, ``tau2`` or ``tau3``)."""
    if target not in TORQUES:
        raise DfsbError(f"arm3 has torques {', '.join(TORQUES)}, not {target!r}")
    return resources.files("dfsb.plant").joinpath(f"arm3_{target}.toml").read_text()
