"""A coupled two-link planar arm with a direct-drive motor at each joint (issue 19).

Geometry and state. Joint 1 turns link 1 about the base; joint 2 (the elbow, at distance l1
along link 1) turns link 2 relative to link 1. q1 is link 1's angle from the x axis, q2 the
relative angle of link 2 (what motor 2's encoder measures: its stator is on link 1, its rotor on
link 2). Each joint has a DD motor (:class:`firmware_sim.motor.MotorParams`, e.g.
:data:`firmware_sim.motor.DMB1045`): its rotor inertia, viscous, Coulomb and static friction,
current-loop lag, torque limit and encoder are the single-axis motor's.

Dynamics (Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, 2006, section 7.4.1, the
planar elbow manipulator), τ_m the motor torques, f the Coulomb friction torques:

.. math::

    M(q)\\,\\ddot q + c(q, \\dot q) + g(q) = \\tau_m - B\\,\\dot q + f, \\qquad
    T_{c,i}\\,\\dot\\tau_{m,i} = \\mathrm{sat}(u_i) - \\tau_{m,i},

    M_{11} = a + 2\\beta\\cos q_2, \\quad M_{12} = M_{21} = d + \\beta\\cos q_2, \\quad M_{22} = d,

    c_1 = -\\beta\\sin q_2\\,(2\\dot q_1\\dot q_2 + \\dot q_2^2), \\quad
    c_2 = \\beta\\sin q_2\\,\\dot q_1^2,

with, for link i of mass m_i, centre of mass at l_ci and inertia I_ci about it, a point mass
m_e at the elbow (motor 2, stator and rotor, carried by link 1), a payload m_p at the tip of
link 2, and rotor inertias J_m1 (turns with q1) and J_m2 (turns with link 2, i.e. with q1 + q2):

- s = m_2 l_c2 + m_p l_2 (link 2's first moment about the elbow), β = l_1 s;
- d = I_c2 + m_2 l_c2² + m_p l_2² + J_m2 (link 2's inertia about the elbow);
- a = I_c1 + m_1 l_c1² + (m_e + m_2 + m_p) l_1² + J_m1 + d.

Gravity acts along −y with ``gravity_m_s2`` (0 for a SCARA in the horizontal plane, the
default): g_1 = g[(m_1 l_c1 + (m_e + m_2 + m_p) l_1) cos q_1 + s cos(q_1 + q_2)],
g_2 = g s cos(q_1 + q_2); the potential energy is
g[(m_1 l_c1 + (m_e + m_2 + m_p) l_1) sin q_1 + s sin(q_1 + q_2)].

Integration (deterministic, fixed step). Each period T is split into n sub-intervals of T/n on
which the commanded torques are held (Mizuno 2007, eq. (3), as :class:`MotorPlant`); each
sub-interval is split into ``substeps`` classical RK4 steps. The current lag is linear in τ_m
with a constant input over a sub-interval, so it is not integrated: RK4's stages use the exact
τ_m(t) = u + (τ_m0 − u) e^{−t/T_c}, which keeps the lag (T_c = 0.25 ms against T/n = 1 ms)
from making the step stiff. Everything is plain python float arithmetic in a fixed order, so two
runs with the same inputs are bit-identical on one machine (the basis of lockstep = ``hil sim``).

Coulomb friction, as in :class:`firmware_sim.motor.MotorPlant` but per RK4 step instead of per
sub-interval: f_i = −τ_c sign ω_i is held over the step from the state at its start. A joint at
rest (ω_i = 0) stays stuck (ω_i = 0, q_i fixed, the step solved with that joint constrained)
while the torque that would accelerate it, τ_m,i − b ω_i − c_i − g_i minus the coupling
M_ij q̈_j of the other joint, is within ±τ_s; beyond that it breaks away with
f_i = −τ_c sign(drive). This is decided at the start of each RK4 step, so a breakaway is seen
up to one step late (the granularity :class:`MotorPlant` has per sub-interval). A joint whose
velocity changes sign within a step is stopped at the crossing (ω_i = 0, q_i advanced by
ω_i t_c / 2, t_c from linear interpolation of ω_i) and the next step decides whether it sticks
or reverses. The error is of order h · τ_c / M_ii per event with h = T/(n · substeps); a motion
that does not reverse is not affected. A joint can be *locked* (``locked=(False, True)``): it
is held stuck whatever the torque (an arm with a brake on that joint); with joint 2 locked,
joint 1 is the single DD motor with J = M_11(q2) up to the integration error
(``tests/test_arm.py`` checks it against :class:`MotorPlant`: 0.017 counts over 1 s with
friction and lag at the default 4 steps per T/n, rounding without the lag).

Encoder noise (optional, per joint): :class:`firmware_sim.motor.EncoderNoise`, the
single-axis motor's own seeded stream. Not modelled: joint end stops
(``ArmParams.q2_range_rad`` is the range the preset is designed for, not a stop), encoder
glitches, load-inertia steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from firmware_sim.motor import DMB1045, EncoderNoise, MotorParams
from firmware_sim.plant import PlantError

__all__ = ["ARM_PRESETS", "DD_ARM2", "ArmParams", "ArmPlant", "LinkParams"]

_TWO_PI = 2.0 * math.pi
JOINTS = 2


def _finite(value: float, name: str, *, positive: bool = False) -> None:
    if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
        raise PlantError(f"{name}: must be finite and {'> 0' if positive else '>= 0'}, "
                         f"got {value!r}")


@dataclass(frozen=True, slots=True)
class LinkParams:
    """One rigid link.

    Attributes
    ----------
    length_m : float
        Joint axis to the next joint axis (link 2: to the tip), m.
    mass_kg : float
        Mass of the link structure, kg.
    com_m : float
        Distance from the link's own joint axis to its centre of mass, m.
    inertia_com_kgm2 : float
        Inertia about the centre of mass, perpendicular to the plane, kg·m².
    """

    length_m: float
    mass_kg: float
    com_m: float
    inertia_com_kgm2: float

    def __post_init__(self) -> None:
        _finite(self.length_m, "LinkParams.length_m", positive=True)
        _finite(self.mass_kg, "LinkParams.mass_kg")
        _finite(self.com_m, "LinkParams.com_m")
        _finite(self.inertia_com_kgm2, "LinkParams.inertia_com_kgm2")


@dataclass(frozen=True, slots=True)
class ArmParams:
    """A two-link planar arm with a DD motor at each joint.

    Attributes
    ----------
    link1, link2 : LinkParams
        The links (base to elbow, elbow to tip).
    elbow_mass_kg : float
        Point mass at the elbow carried by link 1: motor 2 (stator and rotor), kg.
    payload_kg : float
        Point mass at the tip of link 2, kg.
    motor1, motor2 : MotorParams
        The joint motors (rotor inertia, friction, lag, torque limit, encoder).
    q2_range_rad : (float, float)
        The range of joint 2 the arm is designed for (the inertia ratio of joint 1 is quoted
        over it), rad. Not an end stop.
    gravity_m_s2 : float
        Gravity along −y (0: the arm moves in a horizontal plane, a SCARA), m/s².
    """

    link1: LinkParams
    link2: LinkParams
    elbow_mass_kg: float
    payload_kg: float
    motor1: MotorParams = DMB1045
    motor2: MotorParams = DMB1045
    q2_range_rad: tuple[float, float] = (-math.pi, math.pi)
    gravity_m_s2: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.link1, LinkParams) or not isinstance(self.link2, LinkParams):
            raise PlantError("ArmParams.link1, link2: must be LinkParams")
        if not isinstance(self.motor1, MotorParams) or not isinstance(self.motor2, MotorParams):
            raise PlantError("ArmParams.motor1, motor2: must be MotorParams")
        _finite(self.elbow_mass_kg, "ArmParams.elbow_mass_kg")
        _finite(self.payload_kg, "ArmParams.payload_kg")
        _finite(self.gravity_m_s2, "ArmParams.gravity_m_s2")
        lo, hi = self.q2_range_rad
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise PlantError(f"ArmParams.q2_range_rad: need finite lo < hi, got {(lo, hi)!r}")

    # Lumped parameters of M(q) (module docstring).
    @property
    def first_moment2_kgm(self) -> float:
        """s = m_2 l_c2 + m_p l_2: link 2's first moment of mass about the elbow, kg·m."""
        return self.link2.mass_kg * self.link2.com_m + self.payload_kg * self.link2.length_m

    @property
    def inertia_terms(self) -> tuple[float, float, float]:
        """(a, β, d) of M11 = a + 2β cos q2, M12 = d + β cos q2, M22 = d, kg·m²."""
        l1, l2 = self.link1, self.link2
        d = (l2.inertia_com_kgm2 + l2.mass_kg * l2.com_m**2 + self.payload_kg * l2.length_m**2
             + self.motor2.inertia_kgm2)
        carried = self.elbow_mass_kg + l2.mass_kg + self.payload_kg
        a = (l1.inertia_com_kgm2 + l1.mass_kg * l1.com_m**2 + carried * l1.length_m**2
             + self.motor1.inertia_kgm2 + d)
        return a, l1.length_m * self.first_moment2_kgm, d

    def mass_matrix(self, q2_rad: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """M(q) (it depends on q2 only), kg·m²."""
        a, beta, d = self.inertia_terms
        c = math.cos(q2_rad)
        m12 = d + beta * c
        return ((a + 2.0 * beta * c, m12), (m12, d))

    def joint1_inertia_ratio(self) -> float:
        """max / min of M11 over ``q2_range_rad``: how much joint 1's inertia varies."""
        a, beta, _ = self.inertia_terms
        lo, hi = self.q2_range_rad
        cmax = 1.0 if lo <= 0.0 <= hi else max(math.cos(lo), math.cos(hi))
        cmin = -1.0 if _contains_pi(lo, hi) else min(math.cos(lo), math.cos(hi))
        return (a + 2.0 * beta * cmax) / (a + 2.0 * beta * cmin)


def _contains_pi(lo: float, hi: float) -> bool:
    k = math.ceil((lo - math.pi) / _TWO_PI)
    return math.pi + k * _TWO_PI <= hi


#: A SCARA-like direct-drive arm (horizontal plane) with two DMB1045 motors. Chosen so that
#: joint 1's inertia M11 varies about 3x over joint 2's ±150° (a SCARA elbow's usual range;
#: the links would collide near 180°): link 1 0.30 m, 2.0 kg aluminium beam (centre of mass at
#: 0.15 m, ml²/12 = 0.015 kg·m²); motor 2 at the elbow 4.5 kg (not a datasheet figure: a typical
#: mass of a 30 N·m DD motor); link 2 0.25 m, 1.5 kg beam (0.125 m, 7.8125e-3 kg·m²); payload
#: 4.0 kg at the tip. Then a = 1.28725, β = 0.35625, d = 0.30425 kg·m²: M11 = 1.99975 kg·m²
#: at q2 = 0 (87x the rotor inertia) and 0.67021 kg·m² at ±150°, a ratio of 2.98 (3.5 over a
#: full turn); M22 = 0.30425 kg·m² (13x the rotor inertia).
DD_ARM2 = ArmParams(
    link1=LinkParams(length_m=0.30, mass_kg=2.0, com_m=0.15, inertia_com_kgm2=0.015),
    link2=LinkParams(length_m=0.25, mass_kg=1.5, com_m=0.125, inertia_com_kgm2=7.8125e-3),
    elbow_mass_kg=4.5,
    payload_kg=4.0,
    q2_range_rad=(-math.radians(150.0), math.radians(150.0)),
)


#: The coupled plants of a multi-axis run file's ``[plant] preset`` (docs/multi_axis.md);
#: single motors are :data:`firmware_sim.motor.PRESETS`.
ARM_PRESETS: Mapping[str, ArmParams] = MappingProxyType({"DD_ARM2": DD_ARM2})

#: Noise draws taken from the generator at a time (the stream does not depend on it).


class ArmPlant:
    """Deterministic fixed-step simulation of the two-link DD arm under the n-delay input.

    The interface is :class:`firmware_sim.motor.MotorPlant`'s with one entry per joint:
    :meth:`advance` takes the n torques of each joint, :meth:`output` and
    :meth:`encoder_counts` return one value per joint.

    Parameters
    ----------
    params : ArmParams
        The arm (e.g. :data:`DD_ARM2`).
    period_s : float
        Control period T, s.
    n : int
        Torque setpoints per period and joint, each held for T/n.
    substeps : int, optional
        RK4 steps per T/n sub-interval (default 4: at T = 2 ms, n = 2 a 250 µs step).
    friction : bool, optional
        Model each motor's viscous, Coulomb and static friction.
    current_lag : bool, optional
        Model each motor's first-order current-loop lag.
    locked : (bool, bool), optional
        Hold a joint at its angle whatever the torque (a brake).
    noise_counts_std : (float, float), optional
        Per joint, σ of the encoder's Gaussian noise, counts (:class:`EncoderNoise`; the
        single-axis motor's stream for the same seed).
    seeds : (int, int), optional
        Per joint, the seed of that noise.
    """

    def __init__(
        self,
        params: ArmParams,
        *,
        period_s: float,
        n: int,
        substeps: int = 4,
        friction: bool = True,
        current_lag: bool = True,
        locked: tuple[bool, bool] = (False, False),
        noise_counts_std: tuple[float, float] = (0.0, 0.0),
        seeds: tuple[int, int] = (0, 0),
    ) -> None:
        if not isinstance(params, ArmParams):
            raise PlantError("params: must be an ArmParams")
        p = float(period_s)
        if not math.isfinite(p) or p <= 0.0:
            raise PlantError(f"period_s: must be finite and > 0, got {period_s!r}")
        for name, v in (("n", n), ("substeps", substeps)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise PlantError(f"{name}: must be an integer >= 1, got {v!r}")
        if len(locked) != JOINTS:
            raise PlantError(f"locked: need {JOINTS} flags, got {len(locked)}")
        if len(noise_counts_std) != JOINTS or len(seeds) != JOINTS:
            raise PlantError(f"noise_counts_std, seeds: need {JOINTS} values each")
        self._noise = tuple(EncoderNoise(s, seed)
                            for s, seed in zip(noise_counts_std, seeds, strict=True))
        self._noisy = any(nz.std_counts > 0.0 for nz in self._noise)
        self._params = params
        self._period_s = p
        self._n = n
        self._substeps = substeps
        self._sub_s = p / n
        self._h = self._sub_s / substeps
        self._friction = bool(friction)
        self._locked = (bool(locked[0]), bool(locked[1]))
        motors = (params.motor1, params.motor2)
        self._limit = tuple(m.torque_limit_nm for m in motors)
        self._b = tuple(m.viscous_nm_s_per_rad if self._friction else 0.0 for m in motors)
        self._coulomb = tuple(m.coulomb_nm if self._friction else 0.0 for m in motors)
        self._stiction = tuple(m.stiction_nm if self._friction else 0.0 for m in motors)
        self._counts_per_rad = tuple(m.counts_per_rev / _TWO_PI for m in motors)
        lag = bool(current_lag)
        # Exact lag decay over half and a whole RK4 step, per joint (1.0: no lag).
        self._lag = tuple(lag and m.current_lag_s > 0.0 for m in motors)
        self._decay_half = tuple(
            math.exp(-0.5 * self._h / m.current_lag_s) if on else 0.0
            for m, on in zip(motors, self._lag, strict=True))
        self._decay_full = tuple(
            math.exp(-self._h / m.current_lag_s) if on else 0.0
            for m, on in zip(motors, self._lag, strict=True))
        self._a, self._beta, self._d = params.inertia_terms
        g = params.gravity_m_s2
        self._g1 = g * (params.link1.mass_kg * params.link1.com_m
                        + (params.elbow_mass_kg + params.link2.mass_kg + params.payload_kg)
                        * params.link1.length_m)
        self._g2 = g * params.first_moment2_kgm
        self.reset()

    def reset(self) -> None:
        """Back to rest at q = (0, 0), t = 0, the encoder noise restarted."""
        self._q = [0.0, 0.0]
        self._w = [0.0, 0.0]
        self._tm = [0.0, 0.0]
        self._sub_index = 0
        self._periods = 0
        self._clamped = (False, False)
        self.restart_noise()

    def restart_noise(self, joint: int | None = None) -> None:
        """Restart the encoder noise of ``joint`` (0 or 1; None: both) from its seed: the
        reading now is exact (as :meth:`firmware_sim.motor.MotorPlant.restart_noise`)."""
        for j, nz in enumerate(self._noise):
            if joint is None or joint == j:
                nz.restart()

    def set_state(
        self,
        *,
        position_rad: Sequence[float] = (0.0, 0.0),
        velocity_rad_s: Sequence[float] = (0.0, 0.0),
        motor_torque_nm: Sequence[float] = (0.0, 0.0),
    ) -> None:
        """Overwrite joint angles, velocities and motor torques (tests, initial poses).

        A locked joint keeps velocity 0 whatever is given."""
        vals = [[float(v) for v in seq] for seq in (position_rad, velocity_rad_s, motor_torque_nm)]
        if any(len(v) != JOINTS for v in vals) or not all(
                math.isfinite(x) for v in vals for x in v):
            raise PlantError(f"set_state: need {JOINTS} finite values each, got {vals}")
        self._q, self._w, self._tm = vals
        for j in range(JOINTS):
            if self._locked[j]:
                self._w[j] = 0.0

    # ------------------------------------------------------------ properties
    @property
    def params(self) -> ArmParams:
        """The arm parameters."""
        return self._params

    @property
    def period_s(self) -> float:
        """Control period T, s."""
        return self._period_s

    @property
    def n(self) -> int:
        """Torque setpoints per period and joint."""
        return self._n

    @property
    def joints(self) -> int:
        """Number of joints (2)."""
        return JOINTS

    @property
    def time_s(self) -> float:
        """Simulated time, s (end of the last advanced period)."""
        return self._sub_index * self._sub_s

    @property
    def periods(self) -> int:
        """Periods advanced since construction or :meth:`reset`."""
        return self._periods

    @property
    def position_rad(self) -> tuple[float, float]:
        """Joint angles (q1, q2), rad."""
        return self._q[0], self._q[1]

    @property
    def velocity_rad_s(self) -> tuple[float, float]:
        """Joint velocities, rad/s."""
        return self._w[0], self._w[1]

    @property
    def motor_torque_nm(self) -> tuple[float, float]:
        """Torques the motors produce now (after clamp and lag), N·m."""
        return self._tm[0], self._tm[1]

    @property
    def clamped(self) -> tuple[bool, bool]:
        """Per joint: True if a commanded torque of the last period exceeded its limit."""
        return self._clamped

    def mass_matrix(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """M(q) at the current pose, kg·m²."""
        return self._params.mass_matrix(self._q[1])

    def energy_j(self) -> tuple[float, float]:
        """(kinetic ½ q̇ᵀM(q)q̇, potential) at the current state, J."""
        (m11, m12), (_, m22) = self.mass_matrix()
        w1, w2 = self._w
        kinetic = 0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)
        q1, q2 = self._q
        return kinetic, self._g1 * math.sin(q1) + self._g2 * math.sin(q1 + q2)

    def output(self) -> tuple[float, float]:
        """Sampled plant output: the joint angles, rad (unquantised)."""
        return self._q[0], self._q[1]

    def encoder_counts(self) -> tuple[int, int]:
        """Each joint motor's multi-turn encoder, ``floor(q · counts_per_rev / 2π)`` plus this
        period's noise draw, counts."""
        n1, n2 = self._noise
        return (math.floor(self._q[0] * self._counts_per_rad[0]) + n1.counts,
                math.floor(self._q[1] * self._counts_per_rad[1]) + n2.counts)

    # ------------------------------------------------------------- stepping
    def _rhs(self, q1: float, q2: float, w1: float, w2: float, t1: float, t2: float
             ) -> tuple[float, float, float, float, float]:
        """(r1, r2, M11, M12, M22) of M q̈ = r for net applied torques t (motor + Coulomb):
        r = t − B q̇ − c(q, q̇) − g(q)."""
        beta = self._beta
        c = math.cos(q2)
        hs = beta * math.sin(q2)
        r1 = t1 - self._b[0] * w1 + hs * (2.0 * w1 * w2 + w2 * w2)
        r2 = t2 - self._b[1] * w2 - hs * w1 * w1
        if self._g1 != 0.0 or self._g2 != 0.0:
            g12 = self._g2 * math.cos(q1 + q2)
            r1 -= self._g1 * math.cos(q1) + g12
            r2 -= g12
        m22 = self._d
        return r1, r2, self._a + 2.0 * beta * c, m22 + beta * c, m22

    def _accel(self, q1: float, q2: float, w1: float, w2: float, t1: float, t2: float,
               stuck1: bool, stuck2: bool) -> tuple[float, float]:
        """Joint accelerations, stuck joints constrained to zero acceleration."""
        r1, r2, m11, m12, m22 = self._rhs(q1, q2, w1, w2, t1, t2)
        if stuck1:
            return 0.0, (0.0 if stuck2 else r2 / m22)
        if stuck2:
            return r1 / m11, 0.0
        det = m11 * m22 - m12 * m12
        return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det

    def _drive_torques(self, u: tuple[float, float]) -> tuple[float, float, bool, bool]:
        """Coulomb torques and stuck flags for the next RK4 step, from the state at its start."""
        t = [self._tm[j] if self._lag[j] else u[j] for j in range(JOINTS)]
        f = [0.0, 0.0]
        stuck = [self._locked[0], self._locked[1]]
        candidates = []
        for j in range(JOINTS):
            if stuck[j]:
                continue
            if self._w[j] > 0.0:
                f[j] = -self._coulomb[j]
            elif self._w[j] < 0.0:
                f[j] = self._coulomb[j]
            elif self._friction:
                stuck[j] = True
                candidates.append(j)
        # A stuck joint breaks away when the torque that would accelerate it (the other's
        # acceleration taken with it held: drive_j = r_j - M_jk a_k) exceeds stiction; a
        # breakaway changes the other's, so repeat until nothing changes.
        q1, q2 = self._q
        w1, w2 = self._w
        changed = True
        while changed:
            changed = False
            for j in candidates:
                if not stuck[j]:
                    continue
                a = self._accel(q1, q2, w1, w2, t[0] + f[0], t[1] + f[1], stuck[0], stuck[1])
                r1, r2, _, m12, _ = self._rhs(q1, q2, w1, w2, t[0] + f[0], t[1] + f[1])
                drive = r1 - m12 * a[1] if j == 0 else r2 - m12 * a[0]
                if drive > self._stiction[j]:
                    stuck[j], f[j], changed = False, -self._coulomb[j], True
                elif drive < -self._stiction[j]:
                    stuck[j], f[j], changed = False, self._coulomb[j], True
        return f[0], f[1], stuck[0], stuck[1]

    def _rk4_step(self, u: tuple[float, float]) -> None:
        f1, f2, s1, s2 = self._drive_torques(u)
        h = self._h
        q1, q2 = self._q
        w1, w2 = self._w
        # motor torque at the step's start, middle and end (exact lag, or the clamped command)
        tm0 = self._tm
        tq = []
        for j in range(JOINTS):
            if self._lag[j]:
                e0 = tm0[j] - u[j]
                tq.append((tm0[j], u[j] + e0 * self._decay_half[j],
                           u[j] + e0 * self._decay_full[j]))
            else:
                tq.append((u[j], u[j], u[j]))
        (ta1, tb1, tc1), (ta2, tb2, tc2) = tq
        acc = self._accel
        k1a, k1b = acc(q1, q2, w1, w2, ta1 + f1, ta2 + f2, s1, s2)
        hh = 0.5 * h
        k2a, k2b = acc(q1 + hh * w1, q2 + hh * w2, w1 + hh * k1a, w2 + hh * k1b,
                       tb1 + f1, tb2 + f2, s1, s2)
        v2a, v2b = w1 + hh * k1a, w2 + hh * k1b
        k3a, k3b = acc(q1 + hh * v2a, q2 + hh * v2b, w1 + hh * k2a, w2 + hh * k2b,
                       tb1 + f1, tb2 + f2, s1, s2)
        v3a, v3b = w1 + hh * k2a, w2 + hh * k2b
        k4a, k4b = acc(q1 + h * v3a, q2 + h * v3b, w1 + h * k3a, w2 + h * k3b,
                       tc1 + f1, tc2 + f2, s1, s2)
        v4a, v4b = w1 + h * k3a, w2 + h * k3b
        h6 = h / 6.0
        nq1 = q1 + h6 * (w1 + 2.0 * v2a + 2.0 * v3a + v4a)
        nq2 = q2 + h6 * (w2 + 2.0 * v2b + 2.0 * v3b + v4b)
        nw1 = w1 + h6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        nw2 = w2 + h6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
        if self._friction:
            # a velocity sign change inside the step: stop at the crossing (the next step
            # decides between sticking and reversing)
            if nw1 <= 0.0 < w1 or nw1 >= 0.0 > w1:
                nq1 = q1 + 0.5 * w1 * (h * w1 / (w1 - nw1))
                nw1 = 0.0
            if nw2 <= 0.0 < w2 or nw2 >= 0.0 > w2:
                nq2 = q2 + 0.5 * w2 * (h * w2 / (w2 - nw2))
                nw2 = 0.0
        self._q = [nq1, nq2]
        self._w = [nw1, nw2]
        self._tm = [tc1, tc2]

    def advance(self, torques_nm: Sequence[Sequence[float]]) -> tuple[float, float]:
        """Apply each joint's n commanded torques over the next period.

        Parameters
        ----------
        torques_nm : sequence of 2 sequences of n floats
            ``torques_nm[j]`` = u_1..u_n of joint j, N·m, each held for T/n; clamped to the
            joint motor's ±torque_limit_nm.

        Returns
        -------
        (float, float)
            The joint angles at the end of the period, rad.
        """
        if len(torques_nm) != JOINTS:
            raise PlantError(f"torques_nm: need {JOINTS} joints, got {len(torques_nm)}")
        rows: list[list[float]] = []
        clamped = [False, False]
        for j, row in enumerate(torques_nm):
            if len(row) != self._n:
                raise PlantError(f"torques_nm[{j}]: need {self._n} values, got {len(row)}")
            vals = []
            lim = self._limit[j]
            for v in row:
                x = float(v)
                if x != x:
                    raise PlantError(f"torques_nm[{j}]: NaN torque")
                if x > lim or x < -lim:
                    clamped[j] = True
                    x = lim if x > 0.0 else -lim
                vals.append(x)
            rows.append(vals)
        for k in range(self._n):
            u = (rows[0][k], rows[1][k])
            for _ in range(self._substeps):
                self._rk4_step(u)
            self._sub_index += 1
        self._clamped = (clamped[0], clamped[1])
        self._periods += 1
        if self._noisy:
            for nz in self._noise:
                nz.draw()
        return self._q[0], self._q[1]

    def __repr__(self) -> str:
        return (f"ArmPlant(period_s={self._period_s}, n={self._n}, substeps={self._substeps}, "
                f"friction={self._friction}, current_lag={self._lag}, locked={self._locked})")
