"""Direct-drive servo motor physics: exact linear part, friction, lag, saturation, encoder.

Model (angle θ rad, velocity ω rad/s, motor torque τ_m N·m, commanded torque u N·m):

.. math::

    \\dot\\theta = \\omega, \\qquad
    J \\dot\\omega = \\tau_m - b\\,\\omega + f + \\tau_{load}, \\qquad
    T_c \\dot\\tau_m = \\mathrm{sat}(u) - \\tau_m,

with J = rotor inertia × load factor, b viscous friction, f the Coulomb friction torque and
T_c the current-loop lag (without lag τ_m = sat(u)). The commanded torques u_1..u_n of one
period are held on successive T/n sub-intervals (Mizuno 2007, eq. (3)); the linear part is
advanced across each sub-interval by its exact matrix exponential (see
:func:`firmware_sim.plant.discretize`), so with ``friction=False, current_lag=False`` the
motor is exactly :class:`firmware_sim.plant.LtiPlant` of 1/(J s²).

Coulomb friction approximation: f is held constant over a sub-interval, computed from the
state at its start (f = −τ_c sign ω). If ω crosses zero inside the sub-interval, the crossing
time t_c is found by linear interpolation of ω; then either the driving torque is within the
stiction level τ_s and the motor sticks (ω = 0, angle taken at t_c), or it reverses and the
friction impulse after t_c is corrected to the flipped sign (Δω = ±2τ_c(h−t_c)/J,
Δθ = ±τ_c(h−t_c)²/J). Both are exact when the net torque is constant over the sub-interval
(no lag, no viscous friction); otherwise the error is of order h²·(b/J + 1/T_c)·τ_c/J per
event. At rest (ω = 0) the motor stays stuck while |τ_drive| <= τ_s (τ_drive from the state at
the start of the sub-interval) and breaks away with f = −τ_c sign τ_drive otherwise. The
motor torque τ_m keeps following its lag while stuck.

Load-inertia steps (``load_steps``) change J at the first sub-interval boundary at or after
the given time, keeping ω continuous (a parameter change, not a collision: momentum is not
conserved).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from firmware_sim.plant import PlantError, discretize

__all__ = [
    "DMB1045", "PRESETS", "EncoderNoise", "MotorParams", "MotorPlant"]

_TWO_PI = 2.0 * math.pi
_NOISE_BLOCK = 4096


@dataclass(frozen=True, slots=True)
class MotorParams:
    """Parameters of a direct-drive servo motor and its drive's current loop.

    Attributes
    ----------
    inertia_kgm2 : float
        Rotor inertia J, kg·m².
    rated_torque_nm : float
        Rated (continuous) torque, N·m.
    rated_speed_rps : float
        Rated speed, revolutions per second.
    rated_output_w : float
        Rated output power, W.
    counts_per_rev : int
        Encoder resolution, counts per revolution.
    viscous_nm_s_per_rad : float
        Viscous friction b, N·m·s/rad.
    coulomb_nm : float
        Coulomb (kinetic) friction τ_c, N·m.
    stiction_nm : float
        Static friction τ_s (>= τ_c), N·m: the torque needed to break away from rest.
    current_lag_s : float
        First-order current-loop (torque) lag time constant T_c, s.
    torque_limit_nm : float
        Torque the amplifier can deliver; commands beyond ±limit are clamped, N·m.
    """

    inertia_kgm2: float
    rated_torque_nm: float
    rated_speed_rps: float
    rated_output_w: float
    counts_per_rev: int
    viscous_nm_s_per_rad: float
    coulomb_nm: float
    stiction_nm: float
    current_lag_s: float
    torque_limit_nm: float

    def __post_init__(self) -> None:
        positive = ("inertia_kgm2", "rated_torque_nm", "rated_speed_rps", "torque_limit_nm")
        for name in positive:
            v = getattr(self, name)
            if not math.isfinite(v) or v <= 0.0:
                raise PlantError(f"MotorParams.{name}: must be finite and > 0, got {v!r}")
        for name in (
            "rated_output_w",
            "viscous_nm_s_per_rad",
            "coulomb_nm",
            "stiction_nm",
            "current_lag_s",
        ):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0.0:
                raise PlantError(f"MotorParams.{name}: must be finite and >= 0, got {v!r}")
        if isinstance(self.counts_per_rev, bool) or not isinstance(self.counts_per_rev, int):
            raise PlantError("MotorParams.counts_per_rev: must be an int")
        if self.counts_per_rev < 1:
            raise PlantError(f"MotorParams.counts_per_rev: must be >= 1, got {self.counts_per_rev}")
        if self.stiction_nm < self.coulomb_nm:
            raise PlantError("MotorParams.stiction_nm: must be >= coulomb_nm")


#: Yokogawa DMB1045 (Mizuno 2007, Table 1: 380 W, 30 N·m, 2 rps, 655,360 counts/rev,
#: 23e-3 kg·m²). Not in the table, chosen as typical DD-motor figures:
#: Coulomb friction 0.3 N·m (1 % of rated torque), stiction 0.36 N·m (1.2 × Coulomb);
#: viscous 0.01 N·m·s/rad (0.13 N·m, 0.4 % of rated torque, at the rated 4π rad/s);
#: current-loop lag 0.25 ms (a ~640 Hz current-loop bandwidth, typical of DD servo
#: amplifiers: it is 1/4 of the T/n = 1 ms sub-interval at T = 2 ms, n = 2, so it
#: visibly smooths each sub-period step without dominating). Torque limit 30 N·m: the rated
#: torque, as the demo configures the drive (the amplifier's peak may be higher).
DMB1045 = MotorParams(
    inertia_kgm2=23e-3,
    rated_torque_nm=30.0,
    rated_speed_rps=2.0,
    rated_output_w=380.0,
    counts_per_rev=655_360,
    viscous_nm_s_per_rad=0.01,
    coulomb_nm=0.3,
    stiction_nm=0.36,
    current_lag_s=0.25e-3,
    torque_limit_nm=30.0,
)

#: The motor presets by name (``hil emulate --preset``, ``[plant] preset``).
PRESETS: Mapping[str, MotorParams] = MappingProxyType({"DMB1045": DMB1045})

# (phi01, phi02, phi11, phi12, phi22, g0u, g1u, g2u, g0f, g1f): exact sub-interval map.
_Coeffs = tuple[float, float, float, float, float, float, float, float, float, float]


class EncoderNoise:
    """One encoder's seeded measurement noise, whole counts, one draw per period.

    ``round(σ · N(0, 1))`` from ``numpy.random.default_rng(seed)``, drawn in blocks of
    ``_NOISE_BLOCK``: the reading at the start is exact (:meth:`restart`), each :meth:`draw`
    (after a period) takes the next value. :class:`MotorPlant` and each joint of
    :class:`firmware_sim.arm.ArmPlant` read their encoder's noise from one of these.
    """

    def __init__(self, std_counts: float, seed: int) -> None:
        s = float(std_counts)
        if not math.isfinite(s) or s < 0.0:
            raise PlantError(f"noise_counts_std: must be finite and >= 0, got {std_counts!r}")
        self.std_counts = s
        self.seed = int(seed)
        self.restart()

    def restart(self) -> None:
        """Back to the start of the stream; the current value is 0 (an exact reading)."""
        self._rng = np.random.default_rng(self.seed)
        self._buf: list[int] = []
        self.counts = 0

    def draw(self) -> None:
        """Take the next value (nothing without noise)."""
        if self.std_counts <= 0.0:
            return
        if not self._buf:
            draws = np.rint(self._rng.standard_normal(_NOISE_BLOCK) * self.std_counts)
            self._buf = [int(v) for v in draws[::-1]]
        self.counts = self._buf.pop()


class MotorPlant:
    """Exact n-delay simulation of a DD motor with friction, lag, saturation and encoder.

    Parameters
    ----------
    params : MotorParams
        Motor parameters (e.g. :data:`DMB1045`).
    period_s : float
        Control period T, s.
    n : int
        Torque setpoints per period, each held for T/n.
    seed : int, optional
        Seed of the numpy Generator used for encoder noise; runs are reproducible.
    friction : bool, optional
        Model viscous, Coulomb and static friction (False: none of them).
    current_lag : bool, optional
        Model the first-order current-loop lag (False: τ_m = sat(u) instantly).
    load_steps : sequence of (time_s, factor), optional
        Load-inertia steps: J = ``inertia_kgm2 × factor`` from ``time_s`` on.
    noise_counts_std : float, optional
        Standard deviation of Gaussian encoder noise, counts (rounded to whole counts, one
        draw per period from the first :meth:`advance` on; the reading at the start is exact:
        :meth:`restart_noise`).
    """

    def __init__(
        self,
        params: MotorParams,
        *,
        period_s: float,
        n: int,
        seed: int = 0,
        friction: bool = True,
        current_lag: bool = True,
        load_steps: Sequence[tuple[float, float]] = (),
        noise_counts_std: float = 0.0,
    ) -> None:
        if not isinstance(params, MotorParams):
            raise PlantError("params: must be a MotorParams")
        p = float(period_s)
        if not math.isfinite(p) or p <= 0.0:
            raise PlantError(f"period_s: must be finite and > 0, got {period_s!r}")
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise PlantError(f"n: must be an integer >= 1, got {n!r}")
        steps: list[tuple[float, float]] = []
        for k, item in enumerate(load_steps):
            try:
                t_s, factor = (float(item[0]), float(item[1]))
            except (TypeError, ValueError, IndexError) as err:
                raise PlantError(f"load_steps[{k}]: must be (time_s, factor)") from err
            if not math.isfinite(t_s) or t_s < 0.0:
                raise PlantError(f"load_steps[{k}]: time_s must be finite and >= 0")
            if not math.isfinite(factor) or factor <= 0.0:
                raise PlantError(f"load_steps[{k}]: factor must be finite and > 0")
            steps.append((t_s, factor))
        steps.sort(key=lambda s: s[0])
        self._params = params
        self._period_s = p
        self._n = int(n)
        self._sub_s = p / self._n
        self._friction = bool(friction)
        self._lag = bool(current_lag) and params.current_lag_s > 0.0
        self._load_steps = tuple(steps)
        self._noise = EncoderNoise(noise_counts_std, seed)
        self._noisy = self._noise.std_counts > 0.0
        self._limit = params.torque_limit_nm
        self._coulomb = params.coulomb_nm if self._friction else 0.0
        self._stiction = params.stiction_nm if self._friction else 0.0
        self._counts_per_rad = params.counts_per_rev / _TWO_PI
        self._cache: dict[float, _Coeffs] = {}
        #: Optional encoder glitch injection: ``hook(counts) -> counts`` in encoder_counts().
        self.encoder_hook: Callable[[int], int] | None = None
        self.reset()

    # ------------------------------------------------------------------ setup
    def _coeffs(self, factor: float) -> _Coeffs:
        c = self._cache.get(factor)
        if c is not None:
            return c
        prm = self._params
        j = prm.inertia_kgm2 * factor
        b = prm.viscous_nm_s_per_rad if self._friction else 0.0
        h = self._sub_s
        if self._lag:
            tc = prm.current_lag_s
            a = np.array([[0.0, 1.0, 0.0], [0.0, -b / j, 1.0 / j], [0.0, 0.0, -1.0 / tc]])
            bm = np.array([[0.0, 0.0], [0.0, 1.0 / j], [1.0 / tc, 0.0]])  # columns: u, f
            phi, gam = discretize(a, bm, h)
            c = (
                float(phi[0, 1]),
                float(phi[0, 2]),
                float(phi[1, 1]),
                float(phi[1, 2]),
                float(phi[2, 2]),
                float(gam[0, 0]),
                float(gam[1, 0]),
                float(gam[2, 0]),
                float(gam[0, 1]),
                float(gam[1, 1]),
            )
        else:
            # Same realization as LtiPlant(1/(J s^2)): x = (theta, omega), input u + f.
            a = np.array([[0.0, 1.0], [0.0, -b / j]])
            bv = np.array([0.0, 1.0 / j])
            phi, gam = discretize(a, bv, h)
            g0, g1 = float(gam[0]), float(gam[1])
            c = (float(phi[0, 1]), 0.0, float(phi[1, 1]), 0.0, 0.0, g0, g1, 0.0, g0, g1)
        self._cache[factor] = c
        return c

    def reset(self) -> None:
        """Back to rest at θ = 0, t = 0, no load step applied, noise generator re-seeded."""
        self._theta = 0.0
        self._omega = 0.0
        self._tau_m = 0.0
        self._sub_index = 0
        self._periods = 0
        self._clamped = False
        self._load_torque = 0.0
        self._next_step = 0
        self._next_step_time = self._load_steps[0][0] if self._load_steps else math.inf
        self.set_load_inertia_factor(1.0)
        self.restart_noise()

    def restart_noise(self) -> None:
        """Restart the encoder-noise stream from its seed.

        The reading now (the host's origin, period 0) is exact; each :meth:`advance` then
        takes the next draw. The drive calls this when it is enabled
        (:class:`firmware_sim.firmware.DriveFirmware`), so that a host, whose positions are
        relative to its first reading after enable, sees the very noise ``hil sim`` gives,
        however many periods the drive ran before: the noise is on the measurement relative
        to the start, and the start is where the host says zero is.
        """
        self._noise.restart()

    # ------------------------------------------------------------- controls
    def set_load_inertia_factor(self, factor: float) -> None:
        """Set J = rotor inertia × ``factor`` from the next sub-interval (ω continuous)."""
        f = float(factor)
        if not math.isfinite(f) or f <= 0.0:
            raise PlantError(f"factor: must be finite and > 0, got {factor!r}")
        self._factor = f
        self._inv_j = 1.0 / (self._params.inertia_kgm2 * f)
        self._c = self._coeffs(f)

    def set_load_torque(self, torque_nm: float) -> None:
        """External load (disturbance) torque added at the shaft from the next sub-interval, N·m."""
        t = float(torque_nm)
        if not math.isfinite(t):
            raise PlantError(f"torque_nm: must be finite, got {torque_nm!r}")
        self._load_torque = t

    def set_state(
        self,
        *,
        position_rad: float = 0.0,
        velocity_rad_s: float = 0.0,
        motor_torque_nm: float = 0.0,
    ) -> None:
        """Overwrite the mechanical and current-loop state (tests, initial conditions)."""
        vals = (float(position_rad), float(velocity_rad_s), float(motor_torque_nm))
        if not all(math.isfinite(v) for v in vals):
            raise PlantError(f"set_state: values must be finite, got {vals}")
        self._theta, self._omega, self._tau_m = vals

    # ------------------------------------------------------------ properties
    @property
    def params(self) -> MotorParams:
        """The motor parameters."""
        return self._params

    @property
    def period_s(self) -> float:
        """Control period T, s."""
        return self._period_s

    @property
    def n(self) -> int:
        """Torque setpoints per period."""
        return self._n

    @property
    def time_s(self) -> float:
        """Simulated time, s (end of the last advanced period)."""
        return self._sub_index * self._sub_s

    @property
    def periods(self) -> int:
        """Periods advanced since construction or :meth:`reset`."""
        return self._periods

    @property
    def position_rad(self) -> float:
        """Shaft angle θ, rad (multi-turn, continuous)."""
        return self._theta

    @property
    def velocity_rad_s(self) -> float:
        """Shaft velocity ω, rad/s."""
        return self._omega

    @property
    def motor_torque_nm(self) -> float:
        """Torque the motor currently produces τ_m (after clamp and lag), N·m."""
        return self._tau_m

    @property
    def clamped(self) -> bool:
        """True if any commanded torque of the last period exceeded ±torque_limit_nm."""
        return self._clamped

    @property
    def load_inertia_factor(self) -> float:
        """Current J / rotor inertia."""
        return self._factor

    @property
    def inertia_kgm2(self) -> float:
        """Current total inertia J, kg·m²."""
        return self._params.inertia_kgm2 * self._factor

    def output(self) -> float:
        """Sampled plant output: θ, rad (unquantised; see :meth:`encoder_counts`)."""
        return self._theta

    def encoder_counts(self) -> int:
        """Multi-turn encoder reading, counts (unbounded python int).

        ``floor(θ · counts_per_rev / 2π)`` plus this period's noise draw and the optional
        :attr:`encoder_hook`. The int32 wire wrap is :func:`drivers.units.wrap_int32`'s job.
        """
        counts = math.floor(self._theta * self._counts_per_rad) + self._noise.counts
        hook = self.encoder_hook
        if hook is not None:
            counts = int(hook(counts))
        return counts

    # ------------------------------------------------------------- stepping
    def advance(self, torques_nm: Sequence[float]) -> float:
        """Apply the n commanded torques over the next period.

        Parameters
        ----------
        torques_nm : sequence of float, length n
            Commanded torques u_1..u_n, N·m, each held for T/n; clamped to ±torque_limit_nm.

        Returns
        -------
        float
            θ at the end of the period, rad.
        """
        if len(torques_nm) != self._n:
            raise PlantError(f"torques_nm: need {self._n} values, got {len(torques_nm)}")
        if type(torques_nm) is np.ndarray:
            torques_nm = torques_nm.tolist()  # python floats are ~3x faster below
        start_index = self._sub_index
        limit = self._limit
        lag = self._lag
        friction = self._friction
        coulomb = self._coulomb
        stiction = self._stiction
        load = self._load_torque
        th, om, tm = self._theta, self._omega, self._tau_m
        clamped = False
        for u in torques_nm:
            if self._sub_index * self._sub_s >= self._next_step_time - 1e-12:
                self._apply_load_steps()
            c = self._c
            if u > limit:
                u = limit
                clamped = True
            elif u < -limit:
                u = -limit
                clamped = True
            elif u != u:
                self._sub_index = start_index
                raise PlantError("torques_nm: NaN torque")
            if not friction:
                f = load
            elif om > 0.0:
                f = load - coulomb
            elif om < 0.0:
                f = load + coulomb
            elif (tm if lag else u) + load > stiction:
                f = load - coulomb
            elif (tm if lag else u) + load < -stiction:
                f = load + coulomb
            else:
                # stuck: only the current loop moves
                if lag:
                    tm = c[4] * tm + c[7] * u
                else:
                    tm = u
                self._sub_index += 1
                continue
            th1 = th + c[0] * om + c[1] * tm + c[5] * u + c[8] * f
            om1 = c[2] * om + c[3] * tm + c[6] * u + c[9] * f
            tm = c[4] * tm + c[7] * u if lag else u
            if friction and (om1 <= 0.0 < om or om1 >= 0.0 > om):
                # omega crossed zero at t_cross (linear interpolation of omega)
                t_cross = self._sub_s * om / (om - om1)
                drive_end = (tm if lag else u) + load
                if -stiction <= drive_end <= stiction:
                    th1 = th + 0.5 * om * t_cross  # stick at the crossing
                    om1 = 0.0
                else:
                    # reversal: friction flips sign at t_cross, not at the next sub-interval
                    rest = self._sub_s - t_cross
                    sgn = 1.0 if om > 0.0 else -1.0
                    om1 += sgn * 2.0 * coulomb * rest * self._inv_j
                    th1 += sgn * coulomb * rest * rest * self._inv_j
                    if sgn * om1 > 0.0:
                        om1 = 0.0
            th, om = th1, om1
            self._sub_index += 1
        self._theta, self._omega, self._tau_m = th, om, tm
        self._clamped = clamped
        self._periods += 1
        if self._noisy:
            self._noise.draw()
        return th

    def _apply_load_steps(self) -> None:
        t = self._sub_index * self._sub_s
        steps = self._load_steps
        while self._next_step < len(steps) and steps[self._next_step][0] <= t + 1e-12:
            self.set_load_inertia_factor(steps[self._next_step][1])
            self._next_step += 1
        self._next_step_time = (
            steps[self._next_step][0] if self._next_step < len(steps) else math.inf
        )

    def __repr__(self) -> str:
        return (
            f"MotorPlant(J={self.inertia_kgm2} kg·m², period_s={self._period_s}, n={self._n}, "
            f"friction={self._friction}, current_lag={self._lag})"
        )
