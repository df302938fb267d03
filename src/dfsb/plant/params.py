"""Parameters of the simulated Furuta pendulum on a robot wrist (Appendix 5 of the paper).

One frozen, validated dataclass, :class:`FurutaParams`, in SI units (m, kg, kg m^2, s, rad,
N m). The defaults describe a small 3D-printed pendulum held by the wrist joint of a small
industrial robot through a 3D-printed gripper; the comment of each field gives the reason
for its value. ``docs/plant.md`` tabulates them with the measured figures of the default
plant. Invalid values raise :class:`dfsb.errors.DfsbError` with one line naming the field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from ..errors import DfsbError

__all__ = ["FurutaParams", "INTEGRATORS", "PlantParams"]

#: MuJoCo integrators the plant accepts (``implicitfast`` treats the servo's kv, the
#: compliance damper and the pendulum's viscous damping implicitly; ``RK4`` is for
#: reference runs against the analytic model).
INTEGRATORS = ("implicitfast", "implicit", "Euler", "RK4")


class PlantParams:
    """What every plant's parameter dataclass shares (a mixin of frozen dataclasses): field
    validation with one-line errors naming the class and field, the sampling and physics steps,
    the encoder step, and the dict conversions. Subclasses have the fields ``sample_rate``,
    ``substeps`` and ``counts_per_rev``. Tuple fields (one value per joint) are checked element
    by element and come back from JSON lists as tuples (the dataclass stays hashable)."""

    def _fail(self, message: str) -> None:
        raise DfsbError(f"{type(self).__name__}: {message}")

    def _check_fields(self, positive=(), nonneg=(), integers=()) -> None:
        """Numbers (or tuples of numbers) finite and > 0 / >= 0; integers >= their minimum."""
        for name in (*positive, *nonneg):
            value = getattr(self, name)
            for v in value if isinstance(value, tuple) else (value,):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    self._fail(f"{name} must be a number, got {value!r}")
                if not math.isfinite(v):
                    self._fail(f"{name} must be finite, got {value!r}")
                if name in positive and not v > 0:
                    self._fail(f"{name} must be > 0, got {value!r}")
                if name in nonneg and v < 0:
                    self._fail(f"{name} must be >= 0, got {value!r}")
        for name, low in integers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                self._fail(f"{name} must be an integer >= {low}, got {value!r}")

    @property
    def dt(self) -> float:
        """Sampling period (s)."""
        return 1.0 / self.sample_rate

    @property
    def physics_dt(self) -> float:
        """MuJoCo time step (s)."""
        return self.dt / self.substeps

    @property
    def encoder_step(self) -> float:
        """One encoder count (rad); 0.0 for an ideal (unquantised) encoder."""
        return 2.0 * math.pi / self.counts_per_rev if self.counts_per_rev else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict of the fields."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict[str, Any]):
        """Inverse of :meth:`to_dict`; unknown keys are a DfsbError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise DfsbError(f"{cls.__name__}: unknown parameter(s) {', '.join(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def replace(self, **changes: Any):
        """A validated copy with some fields changed (the plant regenerates its MJCF)."""
        return self.from_dict({**self.to_dict(), **changes})


@dataclass(frozen=True)
class FurutaParams(PlantParams):
    """Physical and interface parameters of the plant (SI units).

    Geometry follows Cazzolato & Prime (2011): the base arm (Arm-1) turns about the vertical
    axis, the pendulum (Arm-2) about the base arm's long axis at distance ``L1``; theta = 0
    hangs down, pi is upright. Inertias are about each body's centre of mass.
    """

    # --- base arm (Arm-1): PLA bar 0.18 m x 12 mm x 8 mm (~70 g) + pendulum encoder and
    # bearing housing (~30 g) at its tip.
    L1: float = 0.15  # m, wrist axis -> pendulum hinge; a hand-sized desk Furuta pendulum
    m1: float = 0.10  # kg, bar 0.07 + encoder/bearing 0.03
    l1: float = 0.108  # m, wrist axis -> Arm-1 centre of mass (0.07*0.09 + 0.03*0.15)/0.1
    J1: float = 2.65e-4  # kg m^2, Arm-1 about its COM, vertical axis (bar 1.9e-4 + offsets)

    # --- pendulum (Arm-2): PLA rod, 0.20 m long, ~12 mm across, 30 g with its hub.
    m2: float = 0.030  # kg
    L2: float = 0.20  # m, total length (drawing only; the dynamics use l2 and J2)
    l2: float = 0.10  # m, hinge -> Arm-2 centre of mass (uniform rod: L2 / 2)
    J2: float = 1.0e-4  # kg m^2, about its COM, perpendicular to the rod: m2 L2^2 / 12
    J2_axial: float = 5.4e-7  # kg m^2, about its own long axis: m2 r^2 / 2, r = 6 mm
    b2: float = 3.0e-5  # N m s/rad, viscous: hinge bearing + air (free decay time ~ 27 s)
    friction2: float = 2.0e-4  # N m, Coulomb (MuJoCo frictionloss): ball bearing + encoder

    # --- wrist (robot joint 6) and its inner position controller.
    J_wrist: float = 0.02  # kg m^2, reflected rotor + gearbox inertia of a small robot's J6
    m_gripper: float = 0.15  # kg, 3D-printed gripper + flange, centred on the wrist axis
    J_gripper: float = 3.0e-4  # kg m^2, gripper + flange about the wrist axis
    servo_freq: float = 12.0  # Hz, closed-loop bandwidth of the joint position loop
    servo_zeta: float = 0.9  # damping ratio of the position loop: no overshoot (repeatable)
    delay: float = 1.0 / 140.0  # s, transport delay of the real-time link: one 140 Hz cycle

    # --- compliance between wrist and base arm (gripper play + elastic 3D-printed arm).
    k_c: float = 2.0  # N m/rad, torsional stiffness of grip + arm: a 5.6 Hz mode; 0.1 rad
    # twist per 0.2 N m (the D_sin data reach ~0.2 rad at their hardest turns)
    d_c: float = 0.02  # N m s/rad, damper: damping ratio ~0.18 (PLA, TPU grip pads, play)

    # --- set-points sent by the user (the input u).
    u_max: float = 1.2  # rad, |set-point| limit: encoder cable / gripper clearance, +-69 deg
    rate_max: float = 8.0  # rad/s, |set-point rate| limit, below J6's ~12 rad/s top speed

    # --- measurement.
    counts_per_rev: int = 4096  # encoder counts per revolution (both encoders); 0 = ideal
    noise_std: float = 2.0e-4  # rad, additive noise: sampling jitter, eccentricity, EMI
    sample_rate: float = 140.0  # Hz, the robot's real-time control cycle (7.1 ms)
    substeps: int = 10  # physics steps per sample: 1.4 kHz, well above every mode

    # --- physics.
    gravity: float = 9.81  # m/s^2
    integrator: str = "implicitfast"  # one of INTEGRATORS

    def __post_init__(self) -> None:
        self._check_fields(
            positive=("L1", "m1", "l1", "J1", "m2", "L2", "l2", "J2", "J2_axial", "J_wrist",
                      "m_gripper", "J_gripper", "servo_freq", "servo_zeta", "k_c", "u_max",
                      "rate_max", "sample_rate", "gravity"),
            nonneg=("b2", "friction2", "delay", "d_c", "noise_std"),
            integers=(("counts_per_rev", 0), ("substeps", 1)),
        )
        if self.integrator not in INTEGRATORS:
            self._fail(f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if self.l2 > self.L2:
            self._fail(f"l2 = {self.l2} must not exceed the pendulum length L2 = {self.L2}")
        if self.J2_axial > 2.0 * self.J2:
            self._fail(f"J2_axial = {self.J2_axial} violates the triangle inequality (<= 2 J2 = {2 * self.J2})")
        if self.delay > 0 and self.delay_steps < 1:
            self._fail(f"delay = {self.delay} s is below one physics step ({self.physics_dt:.3g} s); use 0")

    # ------------------------------------------------------------------ derived values

    @property
    def delay_steps(self) -> int:
        """Transport delay in whole physics steps (how MuJoCo applies it)."""
        return int(round(self.delay / self.physics_dt))

    @property
    def J_wrist_total(self) -> float:
        """Wrist-side inertia about the axis: rotor (armature) + gripper (kg m^2)."""
        return self.J_wrist + self.J_gripper

    @property
    def kp(self) -> float:
        """Servo stiffness (N m/rad), tuned on the wrist-side inertia alone (payload ignored)."""
        return self.J_wrist_total * (2.0 * math.pi * self.servo_freq) ** 2

    @property
    def kv(self) -> float:
        """Servo damping (N m s/rad)."""
        return 2.0 * self.servo_zeta * self.J_wrist_total * 2.0 * math.pi * self.servo_freq

    @property
    def J0_hat(self) -> float:
        """Inertia of Arm-1 + the pendulum's hinge mass about the vertical axis (theta = 0)."""
        return self.J1 + self.m1 * self.l1**2 + self.m2 * self.L1**2 + self.J2_axial

    @property
    def J2_hat(self) -> float:
        """Pendulum inertia about its hinge, J2 + m2 l2^2."""
        return self.J2 + self.m2 * self.l2**2

    @property
    def pendulum_period(self) -> float:
        """Small-oscillation period with the base arm held still (s)."""
        return 2.0 * math.pi * math.sqrt(self.J2_hat / (self.m2 * self.gravity * self.l2))

    @property
    def compliance_freq(self) -> float:
        """Compliance-mode estimate (Hz): spring on Arm-1 with the pendulum free, wrist held.

        Effective inertia J0_hat - (m2 L1 l2)^2 / J2_hat (the pendulum's hinge moves with the
        arm at frequencies above its own); the exact value with the servo comes from
        :func:`dfsb.plant.sim.linear_modes`.
        """
        j_eff = self.J0_hat - (self.m2 * self.L1 * self.l2) ** 2 / self.J2_hat
        return math.sqrt(self.k_c / j_eff) / (2.0 * math.pi)

    # ------------------------------------------------------------------ variants

    def rigid(self, stiffness: float = 1.0e3) -> "FurutaParams":
        """The idealised limit of the reference test: stiff compliance (k_c = ``stiffness``,
        critically damped), no delay, no Coulomb friction, no quantisation, no noise."""
        j_eff = self.J0_hat
        return self.replace(
            k_c=stiffness,
            d_c=2.0 * math.sqrt(stiffness * j_eff),
            delay=0.0,
            friction2=0.0,
            noise_std=0.0,
            counts_per_rev=0,
        )
