"""RLS adaptive model following with relocated sample zeros (Sogo and Tashita, section 4).

The plant seen by the law is the ZOH-sampled C(s)G(s): the relocation post-filter
C(s) = (s - q)/(s - p) (Sogo eqs. 21-23) sits *in series with the plant*, between the hold
and G(s) (it is analogue hardware, or part of the emulated plant), so the law never runs it.
Its job is to move the sample zeros of H(z) (eq. 24: -0.4505, 0.3681 instead of -0.973 of
eq. 2) far enough inside the unit circle that a controller may cancel them.

Controller structure (the paper names the parts but not the equations; we chose the
Åström-Wittenmark indirect self-tuner with full zero cancellation, written in Mizuno's
notation so it shares the implementation of :class:`hil.adaptive.mracs.NDelayMracs` with
n = 1, B_L = 1, B* = 1). With the RLS estimate of eq. (29),

    Â(z^-1) y(k) = z^-d B̂(z^-1) u(k),   Â = 1 + α̂_1 z^-1 + ..., B̂ = β̂_1 + β̂_2 z^-1 + ...

and the feedback poles π_k of eq. (27), A*(z^-1) = Π_k (1 - π_k z^-1), the law is

    R u(k) = A* y_d(k + d) - S y(k),    R = L B̂,   S = D̂,   Â L + z^-d D̂ = A*

i.e. the pole-placement identity A R1 + z^-d S = A_o A_m with R = B̂ R1 (all zeros
cancelled), R1 = L, observer A_o = 1 and A_m = A*. The closed loop is B̂ A* y = B̂ A* y_d:
y follows y_d with the error dynamics of the π_k, and B̂'s zeros become (hidden) closed-loop
poles — hence the need for relocation, and the guard below.

The desired output y_d is the response of the reference model H_m (eq. 28) to the command;
as printed H_m has DC gain 980.1, so :func:`sogo_reference_model` divides it out (erratum).
The law takes y_d(k + d) directly (ControlLaw protocol): filter the command through H_m
outside the law (:func:`sogo_desired_output`, or ``hil.reference.dispatch``).

Guard: before every redesign the zeros of B̂ are checked (closed forms up to degree 2);
estimates with a zero at |z| >= ``zero_radius_max`` are flagged in telemetry
(``unstable_zero``) and, with ``on_unstable_zero="hold"`` (default), not used — the law
keeps the last safe design. ``"flag"`` reproduces the paper's unguarded adaptive controller
(Fig. 9). Units: y and y_d in plant output units (rad for a motor), u in input units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.signal import lfilter

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.adaptive.mracs import NDelayMracs, UnstableZeroPolicy
from hil.adaptive.options import EstimatorOptions
from hil.design.limiting_zeros import Coeffs
from hil.design.poly import max_zero_radius, pfrom_zeros
from hil.design.relocation import (
    filter_tf,
    relocation_filter_for_plant,
    zoh_pulse_tf,
)
from hil.errors import ConfigError

__all__ = [
    "SOGO_ESTIMATOR",
    "SOGO_GAIN",
    "SOGO_PERIOD_S",
    "SOGO_TIME_CONSTANT_S",
    "RelocatedZeroAmf",
    "sogo_desired_output",
    "sogo_plant",
    "sogo_reference_model",
]

#: DC motor of Sogo eq. (1)/(26): G(s) = K / (s (T s + 1)), K = 65.3, T = 0.123 s, τ = 0.01 s.
SOGO_GAIN = 65.3
SOGO_TIME_CONSTANT_S = 0.123
SOGO_PERIOD_S = 0.01
#: The estimator of :meth:`RelocatedZeroAmf.sogo_design` (Sogo gives none: our choice, as in
#: examples/sogo_*.toml): forgetting λ1 = 0.98, P(0) = 100 I, no covariance band.
SOGO_ESTIMATOR = EstimatorOptions(p0=100.0, lambda1=0.98)


def sogo_plant(
    *,
    with_filter: bool = True,
    time_constant_s: float = SOGO_TIME_CONSTANT_S,
    gain: float = SOGO_GAIN,
    period_s: float = SOGO_PERIOD_S,
    design_time_constant_s: float = SOGO_TIME_CONSTANT_S,
) -> tuple[FloatArray, FloatArray]:
    """Continuous plant C(s)G(s) (or G(s)) of Sogo section 5, descending powers of s.

    The filter (eq. 22) is designed once for the nominal time constant
    ``design_time_constant_s`` and kept when the plant's time constant changes (section 3).
    """
    if not (time_constant_s > 0.0 and design_time_constant_s > 0.0):
        raise ConfigError("time constants must be > 0")
    num = np.array([float(gain)])
    den = np.array([float(time_constant_s), 1.0, 0.0])
    if not with_filter:
        return num / time_constant_s, den / time_constant_s
    q, p = relocation_filter_for_plant(
        [gain], [design_time_constant_s, 1.0, 0.0], period_s
    )
    fn, fd = filter_tf(q, p)
    num_cg = np.polymul(fn, num) / time_constant_s
    den_cg = np.polymul(fd, den) / time_constant_s
    return num_cg, den_cg


def sogo_reference_model() -> tuple[FloatArray, FloatArray]:
    """H_m of eq. (28) with unit DC gain: (b, a) in ascending powers of z^-1.

    H_m(z) = (z - 0.01)^2 / (z - 0.9)^3 / 980.1 = z^-1 b(z^-1) / a(z^-1); the returned ``b``
    includes the leading z^-1 (b[0] = 0), so ``scipy.signal.lfilter(b, a, r)`` gives y_d.
    """
    num = np.polynomial.polynomial.polypow([1.0, -0.01], 2)  # (1 - 0.01 z^-1)^2
    den = np.polynomial.polynomial.polypow([1.0, -0.9], 3)
    dc = float(np.sum(num) / np.sum(den))
    return np.concatenate([[0.0], num / dc]), np.asarray(den, dtype=float)


def sogo_desired_output(periods: int, *, period_s: float = SOGO_PERIOD_S) -> FloatArray:
    """y_d(k), k = 0..periods-1: the 4 s, 50 % unit pulse train through H_m (section 5, Fig. 4).

    r = 1 for 4(k-1) <= t < 4k - 2 and 0 for 4k - 2 <= t < 4k.
    """
    t = np.arange(periods) * period_s
    r = (np.mod(t, 4.0) < 2.0 - 1e-9).astype(float)
    b, a = sogo_reference_model()
    return np.asarray(lfilter(b, a, r), dtype=float)


class RelocatedZeroAmf(NDelayMracs):
    """RLS adaptive model following with pole-zero cancellation (Sogo section 4).

    Parameters
    ----------
    na : int
        Order of Â (3 with the relocation filter, eq. 29; 2 for the bare motor).
    nb : int
        Number of numerator coefficients β̂_1..β̂_nb (3 with the filter, eq. 29).
    feedback_poles : sequence of float
        π_1..π_k of eq. (27) (real, inside the unit circle); A* = Π (1 - π_k z^-1). Give at
        least ``na - d + 1`` poles (Sogo: three with the filter, two without).
    theta0 : sequence of float
        Initial (α̂_1..α̂_na, β̂_1..β̂_nb).
    delay_periods : int
        d (1 for the ZOH plant).
    estimator : EstimatorOptions, optional
        The estimator's options, whole (:class:`hil.adaptive.options.EstimatorOptions`; its
        defaults when None; Sogo gives none). The regressor is
        (-y(k-1).., u(k-d)..u(k-d-nb+1)), unscaled.
    input_limit : float
        |u| limit inside the law, input units.
    zero_radius_max : float
        Largest |zero| of B̂ that may be cancelled (default 1.0).
    on_unstable_zero : {"hold", "flag"}
        See module docstring.
    generated : bool
        Run the generated step where the structure has one (see :class:`NDelayMracs`).
    """

    def __init__(
        self,
        *,
        na: int,
        nb: int,
        feedback_poles: Coeffs,
        theta0: Coeffs,
        delay_periods: int = 1,
        estimator: EstimatorOptions | None = None,
        input_limit: float = math.inf,
        zero_radius_max: float = 1.0,
        on_unstable_zero: UnstableZeroPolicy = "hold",
        generated: bool = True,
    ) -> None:
        poles = [float(x) for x in feedback_poles]
        if not poles or any(not abs(x) < 1.0 for x in poles):
            raise ConfigError("feedback_poles: need real poles with |π_k| < 1")
        if int(nb) != nb or nb < 1:
            raise ConfigError(f"nb: must be an integer >= 1, got {nb}")
        a_star = pfrom_zeros(poles)  # Π (1 - π z^-1): zeros in z of z^k A*(z^-1) are the π
        self.feedback_poles = poles
        super().__init__(
            n=1,
            delay_periods=delay_periods,
            nd=na,
            m=nb - 1,
            b_l=[[1.0]],
            a_star=[float(x) for x in a_star],
            theta0=theta0,
            b_star=(1.0,),
            omega=None,
            estimator=estimator,
            input_limit=input_limit,
            normalize_regressor=False,
            zero_radius_max=zero_radius_max,
            on_unstable_zero=on_unstable_zero,
            generated=generated,
        )

    @classmethod
    def sogo_design(
        cls,
        *,
        with_filter: bool = True,
        pole: float = 0.01,
        theta0: Coeffs | None = None,
        estimator: EstimatorOptions | None = None,
        input_limit: float = math.inf,
        on_unstable_zero: UnstableZeroPolicy = "hold",
    ) -> RelocatedZeroAmf:
        """Sogo section 5: τ = 0.01 s, π_1 = π_2 (= π_3) = ``pole`` (0.01 or 0.8).

        ``theta0`` defaults to the exact pulse transfer function of the nominal plant
        (T = 0.123 s), with the filter (eq. 24) or without (eq. 2). ``estimator`` defaults
        to :data:`SOGO_ESTIMATOR` (λ1 = 0.98, P(0) = 100 I: our choices, the paper gives none).
        """
        num, den = sogo_plant(with_filter=with_filter)
        h = zoh_pulse_tf(num, den, SOGO_PERIOD_S)
        na = int(h.a.size - 1)
        b = np.trim_zeros(np.asarray(h.b, dtype=float), "b")
        nb = max(int(b.size), na)
        b = np.concatenate([b, np.zeros(nb - b.size)])
        nominal = [float(x) for x in h.a[1:]] + [float(x) for x in b]
        return cls(
            na=na,
            nb=nb,
            feedback_poles=[pole] * na,
            theta0=nominal if theta0 is None else theta0,
            delay_periods=h.delay_periods,
            estimator=SOGO_ESTIMATOR if estimator is None else estimator,
            input_limit=input_limit,
            on_unstable_zero=on_unstable_zero,
        )

    def b_hat_zero_radius(self) -> float:
        """Largest |zero| of the B̂ currently estimated (inf if β̂_1 = 0)."""
        th = self.theta
        return max_zero_radius(th[self.nd :])

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """As :meth:`NDelayMracs.telemetry`, plus ``zero_radius`` (max |zero| of B̂)."""
        out = dict(super().telemetry())
        out["zero_radius"] = float(self.b_hat_zero_radius())
        return out

    @staticmethod
    def regressor_layout(na: int, nb: int) -> Sequence[str]:
        """Names of the θ entries, eq. (29): alpha_1..alpha_na, beta_1..beta_nb."""
        return [f"alpha_{k + 1}" for k in range(na)] + [f"beta_{k + 1}" for k in range(nb)]
