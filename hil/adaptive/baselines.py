"""Baselines a user would otherwise pick, for side-by-side comparison with the papers' laws.

:class:`PidPositionLaw`
    A fixed-gain PD/PID position loop with velocity feedforward and anti-windup, tuned by
    bandwidth-based pole placement on the rigid-body model J θ̈ = τ.
:class:`NaiveMrac`
    The single-rate MRAC that cancels *all* sampled zeros of the ZOH model. For a plant of
    relative degree r ≥ 2 the fast-sampled ZOH model has zeros on or outside the unit circle
    (Åström et al. 1984; Mizuno section 1; Sogo eq. 2), so cancelling them makes the input
    grow without bound (or ring at the Nyquist frequency) while the *sampled* error stays small.
    That failure is the reason the n-delay limiting-zero MRACS and the zero-relocation filter exist.

Both implement :class:`hil.adaptive.base.ControlLaw` in plain Python floats (cheap per step).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Literal, get_args

import numpy as np

from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue
from hil.adaptive.friction import smooth_sign
from hil.adaptive.options import EstimatorOptions
from hil.adaptive.rls import Rls
from hil.errors import ConfigError, DesignError
from hil.schema import Bool, NonNegFloat, PosFloat, section

__all__ = [
    "REFERENCE_TIMINGS",
    "AntiWindup",
    "NaiveMrac",
    "PidConfig",
    "PidPositionLaw",
    "ReferenceTiming",
    "pid_gains",
]

#: How the PID's integrator is kept from winding up at the torque limit.
AntiWindup = Literal["clamp", "back_calculation", "none"]
_ANTI_WINDUP = get_args(AntiWindup)


#: Which reference the PID compares y(i) with: y_m(i) ("current") or y_m(i + d) ("ahead").
ReferenceTiming = Literal["current", "ahead"]
REFERENCE_TIMINGS: tuple[str, ...] = get_args(ReferenceTiming)


@section
class PidConfig:
    """``[control.pid]`` of a run configuration: the settings of :class:`PidPositionLaw`.

    ``bandwidth_hz`` is the closed-loop natural frequency ω_c/2π; ``inertia_kg_m2`` defaults to
    the preset's rotor inertia. ``ki_ratio`` = K_i / (K_p ω_c) (0 gives PD).
    """

    bandwidth_hz: PosFloat = 20.0
    zeta: PosFloat = 1.0
    ki_ratio: NonNegFloat = 0.0
    inertia_kg_m2: PosFloat | None = None
    velocity_feedforward: Bool = True
    anti_windup: AntiWindup = "clamp"
    kp: NonNegFloat | None = None
    """Explicit gains (``hil tune pid`` writes them): kp, kd, ki replace the bandwidth design."""
    kd: NonNegFloat | None = None
    ki: NonNegFloat | None = None
    reference_timing: ReferenceTiming = "ahead"
    """Compare y(i) with y_m(i) ("current") or with y_m(i + d) ("ahead")."""
    derivative_filter_s: NonNegFloat = 0.0
    inertia_ff_kg_m2: NonNegFloat = 0.0
    """Acceleration feedforward J ÿ_m (0: off); the nominal inertia in a drive's cascade."""
    viscous_ff: NonNegFloat = 0.0
    coulomb_ff_nm: NonNegFloat = 0.0
    friction_velocity: PosFloat = 0.01
    """Width of the smooth sign of ẏ_m in the Coulomb feedforward, output units per second."""

    def check(self) -> Iterator[tuple[str, str]]:
        if (self.kp is None) != (self.kd is None):
            yield "kp", "give kp and kd together (explicit gains), or neither (bandwidth_hz)"
        if self.ki is not None and self.kp is None:
            yield "ki", "explicit ki needs explicit kp and kd"



def pid_gains(
    inertia_kg_m2: float, bandwidth_hz: float, zeta: float = 1.0, ki_ratio: float = 0.0
) -> tuple[float, float, float]:
    r"""Bandwidth-based pole placement for J θ̈ = τ under PD(+I) control.

    With τ = K_p e + K_d ė the closed loop is J s² + K_d s + K_p, placed at
    s² + 2ζω s + ω² (ω = 2π ``bandwidth_hz``):

    .. math:: K_p = J ω^2, \quad K_d = 2 ζ J ω, \quad K_i = \text{ki\_ratio}\, K_p\, ω

    Rule of thumb for choosing ω: keep the phase lost to the loop delay, ω_gc·(d + ½)T with
    the gain crossover ω_gc ≈ 2.06 ω for ζ = 1, below about 30°. For the DD motor (T = 2 ms,
    d = 2) that is ω ≲ 2π·10 Hz, the default used in the examples.

    Returns
    -------
    (kp, kd, ki) : tuple of float
        N·m/rad, N·m·s/rad, N·m/(rad·s).
    """
    if not (inertia_kg_m2 > 0 and bandwidth_hz > 0 and zeta > 0 and ki_ratio >= 0):
        raise DesignError("pid_gains: inertia, bandwidth and zeta must be > 0, ki_ratio >= 0")
    w = 2.0 * math.pi * bandwidth_hz
    kp = inertia_kg_m2 * w * w
    kd = 2.0 * zeta * inertia_kg_m2 * w
    return kp, kd, ki_ratio * kp * w




class PidPositionLaw(ControlLaw):
    r"""Fixed-gain PID position loop with feedforward: the cascade a servo drive ships.

    .. math::

        τ(i) = K_p e(i) + K_i x_I(i) + K_d D_f(i)
               + J_{ff}\,\ddot y_m + b_{ff}\,\dot y_m + f_{ff}\,\mathrm{sgn}_ε(\dot y_m),
        \qquad e(i) = r(i) − y(i)

    Reference timing (``reference_timing``): ``"current"`` compares y(i) with r(i) = y_m(i),
    the position commanded *now* (the law keeps the last d values of y_m(i + d) the loop hands
    it); ``"ahead"`` with r(i) = y_m(i + d), which leads the loop delay but makes a stiff loop
    carry a lead error of about d·T·ẏ_m.

    Derivative: D_f is the backward difference of (ṙ·[velocity_feedforward] − ẏ), i.e. of the
    error (velocity feedforward K_d ṙ) or of the measurement only, through a first-order
    low-pass of time constant ``derivative_filter_s`` (backward Euler; 0: unfiltered).

    Feedforward: ẏ_m and ÿ_m over the interval the torque of period i acts on,
    [(i + d − 1)T, (i + d)T): ẏ_m = (y_m(i+d) − y_m(i+d−1))/T and
    ÿ_m = (y_m(i+d) − 2y_m(i+d−1) + y_m(i+d−2))/T² (known in advance, no measurement in it).
    ``inertia_ff_kg_m2`` is the inertia of the acceleration feedforward (the nominal inertia),
    ``viscous_ff`` (N·m·s/rad) and ``coulomb_ff_nm`` (with the smooth sign of width
    ``friction_velocity``) the friction feedforward.

    Anti-windup: ``"clamp"`` stops integrating while the output is saturated in the direction
    of the error (conditional integration); ``"back_calculation"`` feeds
    (u_applied − u_unsat)/T_t back into the integrator. Bumpless start: the first step takes
    all histories from the first samples (no derivative kick), the integrator starts at zero.

    Parameters
    ----------
    period_s : float
        T, s.
    n : int
        Sub-period outputs per period (all equal).
    kp, kd, ki : float
        Gains in input units per output unit (N·m/rad, N·m·s/rad, N·m/(rad·s)).
    torque_limit_nm : float or None
        Output saturation (input units).
    delay_periods : int
        d: the loop hands the law y_m(i + d).
    velocity_feedforward : bool
        Differentiate the error (True) or only the measurement (False).
    anti_windup : str
        ``"clamp"``, ``"back_calculation"`` or ``"none"``.
    tracking_time_s : float or None
        T_t for back-calculation (default kd / (2 kp), i.e. 1/ω for ζ = 1).
    reference_timing : str
        ``"current"`` (y_m(i)) or ``"ahead"`` (y_m(i + d)).
    derivative_filter_s : float
        Time constant of the derivative low-pass, s (0: none).
    inertia_ff_kg_m2, viscous_ff, coulomb_ff_nm, friction_velocity : float
        Feedforward of J ÿ_m, b ẏ_m and f sgn_ε(ẏ_m) (0: off); ε in output units per s.
    """

    def __init__(
        self,
        *,
        period_s: float,
        n: int,
        kp: float,
        kd: float,
        ki: float = 0.0,
        torque_limit_nm: float | None = None,
        delay_periods: int = 1,
        velocity_feedforward: bool = True,
        anti_windup: AntiWindup = "clamp",
        tracking_time_s: float | None = None,
        reference_timing: ReferenceTiming = "ahead",
        derivative_filter_s: float = 0.0,
        inertia_ff_kg_m2: float = 0.0,
        viscous_ff: float = 0.0,
        coulomb_ff_nm: float = 0.0,
        friction_velocity: float = 0.01,
    ) -> None:
        if not period_s > 0:
            raise DesignError("PidPositionLaw: period_s must be > 0")
        if n < 1:
            raise DesignError("PidPositionLaw: n must be >= 1")
        if delay_periods < 1:
            raise DesignError("PidPositionLaw: delay_periods must be >= 1")
        if anti_windup not in _ANTI_WINDUP:
            raise DesignError(f"PidPositionLaw: anti_windup must be one of {_ANTI_WINDUP}")
        if reference_timing not in REFERENCE_TIMINGS:
            raise DesignError(
                f"PidPositionLaw: reference_timing must be one of {REFERENCE_TIMINGS}"
            )
        values = (kp, kd, ki, derivative_filter_s, inertia_ff_kg_m2, viscous_ff, coulomb_ff_nm)
        if not all(math.isfinite(v) and v >= 0 for v in values):
            raise DesignError(
                "PidPositionLaw: gains, filter time and feedforward terms must be finite, >= 0"
            )
        if not friction_velocity >= 0:
            raise DesignError("PidPositionLaw: friction_velocity must be >= 0")
        self.n = n
        self.delay_periods = delay_periods
        self.period_s = period_s
        self.kp = kp
        self.kd = kd
        self.ki = ki
        self.torque_limit_nm = torque_limit_nm
        self.velocity_feedforward = velocity_feedforward
        self.anti_windup = anti_windup
        self.reference_timing = reference_timing
        self.derivative_filter_s = derivative_filter_s
        self.inertia_ff_kg_m2 = inertia_ff_kg_m2
        self.viscous_ff = viscous_ff
        self.coulomb_ff_nm = coulomb_ff_nm
        self.friction_velocity = friction_velocity
        if tracking_time_s is None:
            # ω = kp / (kd / (2ζ)) with ζ = 1 gives 1/ω = kd / (2 kp).
            tracking_time_s = kd / (2.0 * kp) if kp > 0 else period_s
        self.tracking_time_s = max(tracking_time_s, period_s)
        self._alpha = derivative_filter_s / (derivative_filter_s + period_s)
        self._out = np.zeros(n)
        self.reset()

    def reset(self) -> None:
        """Clear the integrator and the signal history (the next step is a bumpless start)."""
        self._started = False
        self._y_prev = 0.0
        self._r_prev = 0.0
        self._ym: list[float] = []  # y_m(i + d), y_m(i + d - 1), ... (max(d, 2) + 1 values)
        self._dfilt = 0.0
        self._integral = 0.0
        self._u_unsat = 0.0
        self._u = 0.0
        self._e = 0.0
        self._out[:] = 0.0

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        """One period: returns n equal torques (see the class docstring)."""
        t = self.period_s
        d = self.delay_periods
        ym = self._ym
        if not self._started:
            ym[:] = [y_m_ahead] * (max(d, 2) + 1)
        else:
            ym.insert(0, y_m_ahead)
            ym.pop()
        r = ym[0] if self.reference_timing == "ahead" else ym[d]
        if not self._started:
            self._y_prev = y
            self._r_prev = r
        e = r - y
        raw = ((r - self._r_prev) if self.velocity_feedforward else 0.0) - (y - self._y_prev)
        raw /= t
        self._dfilt = self._alpha * self._dfilt + (1.0 - self._alpha) * raw
        self._y_prev = y
        self._r_prev = r
        u_unsat = self.kp * e + self.kd * self._dfilt + self.ki * self._integral
        if self.inertia_ff_kg_m2 or self.viscous_ff or self.coulomb_ff_nm:
            y0, y1, y2 = ym[0], ym[1], ym[2]
            v_ff = (y0 - y1) / t
            a_ff = (y0 - 2.0 * y1 + y2) / (t * t)
            u_unsat += (
                self.inertia_ff_kg_m2 * a_ff
                + self.viscous_ff * v_ff
                + self.coulomb_ff_nm * smooth_sign(v_ff, self.friction_velocity)
            )
        self._started = True
        u = u_unsat
        lim = self.torque_limit_nm
        saturated = False
        if lim is not None:
            if u > lim:
                u, saturated = lim, True
            elif u < -lim:
                u, saturated = -lim, True
        if self.ki > 0.0:
            if self.anti_windup == "clamp":
                if not (saturated and e * u_unsat > 0.0):
                    self._integral += e * t
            elif self.anti_windup == "back_calculation":
                self._integral += t * (e + (u - u_unsat) / (self.ki * self.tracking_time_s))
            else:
                self._integral += e * t
        self._u_unsat = u_unsat
        self._u = u
        self._e = e
        self._out.fill(u)
        return self._out.copy()

    def set_gain(self, name: str, value: float) -> None:
        """Change ``kp``, ``ki`` or ``kd`` between periods (a live change,
        :mod:`hil.realtime.live`).

        A change of ``ki`` is bumpless: the integral is rescaled so that ki·∫e, the
        integral action in the torque, is the same before and after.
        """
        if name not in ("kp", "ki", "kd"):
            raise ConfigError(f"set_gain: kp, ki or kd, got {name!r}")
        v = float(value)
        if not (math.isfinite(v) and v >= 0.0):
            raise ConfigError(f"{name}: must be finite and >= 0, got {value!r}")
        if name == "ki":
            old = self.ki
            if old > 0.0 and v > 0.0:
                self._integral *= old / v
            elif v == 0.0:
                self._integral = 0.0
        setattr(self, name, v)

    def record_applied(self, u_applied: Sequence[float]) -> None:
        """Use the torque the plant really got for back-calculation anti-windup."""
        if not len(u_applied):
            return
        applied = float(u_applied[-1])
        if self.anti_windup == "back_calculation" and self.ki > 0.0:
            self._integral += self.period_s * (applied - self._u) / (self.ki * self.tracking_time_s)
        self._u = applied

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """Error, integrator state, unsaturated and applied output."""
        return {
            "error": self._e,
            "integral": self._integral,
            "u_unsat": self._u_unsat,
            "u": self._u,
        }


def _poly_div_first(a_star: Sequence[float], a: Sequence[float], d: int) -> tuple[list[float],
                                                                                   list[float]]:
    """Solve A L + z^-d D = A* (Mizuno eq. 25) by long division: L = first d terms of A*/A.

    Polynomials ascending in z^-1; ``a`` monic. Returns (L, D), deg L = d − 1.
    """
    na = max(len(a), len(a_star))
    aa = list(a) + [0.0] * (na + d - len(a))
    rem = list(a_star) + [0.0] * (na + d - len(a_star))
    ell: list[float] = []
    for k in range(d):
        c = rem[k]
        ell.append(c)
        for j in range(len(aa)):
            if k + j < len(rem):
                rem[k + j] -= c * aa[j]
    dpoly = rem[d:]
    while len(dpoly) > 1 and dpoly[-1] == 0.0:
        dpoly.pop()
    return ell, dpoly


class NaiveMrac(ControlLaw):
    """Single-rate MRAC that cancels all sampled zeros (the scheme the papers replace).

    ZOH model (Mizuno eq. 6 with n = 1): A(z^-1) y(i) = z^-d B(z^-1) u(i), with B the *full*
    sampled numerator (all its zeros, stable or not). The model-reference law (eq. 22 with
    B* = B, i.e. every zero cancelled) is

    .. math:: L(z^{-1}) B(z^{-1}) u(i) = A^*(z^{-1}) y_m(i+d) − D(z^{-1}) y(i)

    with A L + z^-d D = A* (eq. 25). The sampled output then follows A* exactly, but u has
    the zeros of B as poles: for relative degree r ≥ 2 the input grows without bound (zero
    outside the unit circle) or rings undamped at the Nyquist frequency (zero at −1).

    With ``adaptive=True`` the parameters θ = (a_1..a_na, b_0..b_nb) are estimated by RLS
    (eqs. 38–41, regressor with −y as in the errata) and L, D re-solved every period.

    Parameters
    ----------
    a, b : sequence of float
        Initial/true A(z^-1) (monic) and B(z^-1), ascending powers of z^-1.
    delay_periods : int
        d ≥ 1.
    a_star : sequence of float
        A*(z^-1), monic.
    estimator : EstimatorOptions, optional
        The estimator's options, whole (:class:`hil.adaptive.options.EstimatorOptions`, its
        defaults when None); ``adaptive = False`` keeps θ fixed. Inside the dead zone P is
        not updated either.
    torque_limit_nm : float or None
        Output saturation (input units); None lets the input grow (the point of the baseline).
    """

    def __init__(
        self,
        a: Sequence[float],
        b: Sequence[float],
        *,
        delay_periods: int = 1,
        a_star: Sequence[float] = (1.0,),
        estimator: EstimatorOptions | None = None,
        torque_limit_nm: float | None = None,
    ) -> None:
        a = [float(x) for x in a]
        b = [float(x) for x in b]
        a_star = [float(x) for x in a_star]
        if delay_periods < 1:
            raise DesignError("NaiveMrac: delay_periods must be >= 1")
        if not a or a[0] != 1.0:
            raise DesignError("NaiveMrac: A(z^-1) must be monic")
        if not b or b[0] == 0.0:
            raise DesignError("NaiveMrac: b_0 must be non-zero (no extra delay in B)")
        if not a_star or a_star[0] != 1.0:
            raise DesignError("NaiveMrac: A*(z^-1) must be monic")
        self.n = 1
        self.delay_periods = delay_periods
        self.na = len(a) - 1
        self.nb = len(b)
        self._theta0 = [float(x) for x in a[1:]] + [float(x) for x in b]
        self.a_star = [float(x) for x in a_star]
        self.estimator = EstimatorOptions() if estimator is None else estimator
        self.adaptive = self.estimator.adaptive
        self.torque_limit_nm = torque_limit_nm
        self.reset()

    def reset(self) -> None:
        """Back to the initial θ and P(0); clear the signal history."""
        d = self.delay_periods
        self.rls = Rls.from_options(
            self._theta0, self.estimator, dead_zone_freezes_covariance=True
        )
        self.theta = self.rls.theta
        self._y_hist = [0.0] * max(self.na, 1)  # y(i-1), y(i-2), ...
        self._u_hist = [0.0] * (self.nb + d + 8)  # u(i-1), u(i-2), ...
        self._ym_hist = [0.0] * (len(self.a_star) + d + 2)  # y_m(i+d), y_m(i+d-1), ...
        self._y_now_hist = [0.0] * (self.na + 8)  # y(i), y(i-1), ...
        self._started = False
        self._u = 0.0
        self._mr_error = 0.0
        self._eps = 0.0
        self._solve()

    def _solve(self) -> None:
        a = [1.0, *self.theta[: self.na]]
        self._b = self.theta[self.na :]
        self._l, self._d = _poly_div_first(self.a_star, a, self.delay_periods)
        # L·B, used on u(i), u(i-1), ...
        lb = [0.0] * (len(self._l) + len(self._b) - 1)
        for i, li in enumerate(self._l):
            for j, bj in enumerate(self._b):
                lb[i + j] += li * bj
        self._lb = lb

    def _rls(self, y: float) -> None:
        """One RLS update (eqs. 38–41) with ξ(i−1) = (−y(i−1).., u(i−d)..)."""
        d = self.delay_periods
        xi = [-v for v in self._y_hist[: self.na]] + self._u_hist[d - 1 : d - 1 + self.nb]
        self._eps = self.rls.update(y, xi)
        if self.rls.theta is not self.theta:  # moved (outside the dead zone)
            self.theta = self.rls.theta
            self._solve()

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        """One period: u(i) from the law above (one value, n = 1)."""
        if self.adaptive and self._started:
            self._rls(y)
        self._started = True
        self._y_now_hist.insert(0, y)
        self._y_now_hist.pop()
        self._ym_hist.insert(0, y_m_ahead)
        self._ym_hist.pop()
        rhs = sum(c * v for c, v in zip(self.a_star, self._ym_hist, strict=False))
        rhs -= sum(c * v for c, v in zip(self._d, self._y_now_hist, strict=False))
        lb = self._lb
        acc = rhs
        for k in range(1, len(lb)):
            acc -= lb[k] * self._u_hist[k - 1]
        u = acc / lb[0] if lb[0] != 0.0 else self._u
        lim = self.torque_limit_nm
        if lim is not None:
            u = min(max(u, -lim), lim)
        # Model-reference error e(i) = y(i) - y_m(i) (y_m(i) is d entries back).
        d = self.delay_periods
        self._mr_error = y - self._ym_hist[d] if len(self._ym_hist) > d else 0.0
        self._u = u
        self._u_hist.insert(0, u)
        self._u_hist.pop()
        self._y_hist.insert(0, y)
        self._y_hist.pop()
        return np.array([u])

    def record_applied(self, u_applied: Sequence[float]) -> None:
        """Replace the last input in the regressor by the one the plant really got."""
        if len(u_applied):
            self._u = float(u_applied[-1])
            self._u_hist[0] = self._u

    @property
    def parameter_names(self) -> list[str]:
        """Names of the entries of θ: a1..a_na, then b0..b_{nb-1}."""
        return [f"a{k + 1}" for k in range(self.na)] + [f"b{k}" for k in range(self.nb)]

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """θ̂, trace P, u, the model-reference and prediction errors."""
        return {
            "theta": np.array(self.theta),
            "trace_p": self.rls.trace_p,
            "u": self._u,
            "mr_error": self._mr_error,
            "eps": self._eps,
        }
