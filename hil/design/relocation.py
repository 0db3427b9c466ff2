"""Relocation of sample zeros by a post-filter to the ZOH (Sogo and Tashita).

For a second-order plant G(s) = K/((s - p_1)(s - p_2)) sampled with period τ, the filter

.. math:: C(s) = \\frac{s - q}{s - p}                                   \\qquad \\text{(Sogo 21)}

makes C(s)G(s) a plant with (n, m) = (3, 1), whose two sample zeros have the Taylor series

.. math::

    \\gamma_1(\\tau) = -1 + \\frac{a_1 - b_1/b_0}{3}\\tau
                      - \\frac{(a_1 - b_1/b_0)^2}{3^2}\\frac{\\tau^2}{2!} + \\dots   \\qquad (19)

    \\gamma_2(\\tau) = 1 - \\frac{b_1}{b_0}\\tau
                      + \\frac{(b_1/b_0)^2}{2!}\\tau^2 + \\dots                 \\qquad (20)

with a_1 = -(p_1 + p_2 + p), b_1/b_0 = -q. Minimizing |γ_1|, |γ_2| of the truncated
series gives

.. math:: q = -1/\\tau, \\qquad p = -4/\\tau - (p_1 + p_2)               \\qquad (22)

(both truncated zeros then sit at ∓1/2). Pulse transfer functions are written
H(z) = gain · Π(z - zeros) / Π(z - poles).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from hil.design.ndelay import continuous_tf, ndelay_model
from hil.design.poly import ComplexArray, FloatArray, pzeros
from hil.errors import DesignError

__all__ = [
    "PulseTransferFunction",
    "filter_tf",
    "filtered_pulse_tf",
    "numerator_series_31",
    "relocation_filter",
    "relocation_filter_for_plant",
    "sample_zero_series",
    "zoh_pulse_tf",
]


@dataclass(frozen=True)
class PulseTransferFunction:
    """H(z) = z^-d b(z^-1) / a(z^-1) = gain · Π(z - zeros) / Π(z - poles).

    Attributes
    ----------
    gain : float
        Leading coefficient of the numerator in powers of z.
    zeros, poles : ndarray of complex
        z-plane zeros and poles.
    b, a : ndarray
        Numerator and denominator, ascending powers of z^-1 (a[0] = 1).
    delay_periods : int
        d (1 for a strictly proper plant without dead time).
    """

    gain: float
    zeros: ComplexArray
    poles: ComplexArray
    b: FloatArray
    a: FloatArray
    delay_periods: int


def _check_tau(tau_s: float) -> float:
    if not (np.isfinite(tau_s) and tau_s > 0.0):
        raise DesignError(f"period must be > 0 s, got {tau_s}")
    return float(tau_s)


def zoh_pulse_tf(num: ArrayLike, den: ArrayLike, period_s: float) -> PulseTransferFunction:
    """Pulse transfer function of G(s) = num/den behind a ZOH (Sogo eqs. 4-8).

    Parameters
    ----------
    num, den : array_like
        G(s) in descending powers of s, strictly proper.
    period_s : float
        Sampling period τ, seconds.
    """
    model = ndelay_model(num, den, _check_tau(period_s), 1)
    b = model.b[0]
    nz = np.flatnonzero(b)
    gain = float(b[nz[0]]) if nz.size else 0.0
    return PulseTransferFunction(
        gain=gain,
        zeros=pzeros(b),
        poles=pzeros(model.a),
        b=np.array(b),
        a=np.array(model.a),
        delay_periods=model.delay_periods,
    )


def relocation_filter(p1: complex, p2: complex, tau_s: float) -> tuple[float, float]:
    """Zero and pole (q, p) of the relocation filter C(s) = (s - q)/(s - p) (Sogo eq. 22).

    Parameters
    ----------
    p1, p2 : complex
        Poles of the second-order plant (real, or a conjugate pair), rad/s.
    tau_s : float
        Sampling period τ, seconds.

    Returns
    -------
    q, p : float
        q = -1/τ, p = -4/τ - (p_1 + p_2).
    """
    tau = _check_tau(tau_s)
    total = complex(p1) + complex(p2)
    if abs(total.imag) > 1e-9 * max(1.0, abs(total)):
        raise DesignError("relocation_filter: p1, p2 must be real or a conjugate pair")
    return -1.0 / tau, -4.0 / tau - total.real


def relocation_filter_for_plant(
    num: ArrayLike, den: ArrayLike, tau_s: float
) -> tuple[float, float]:
    """(q, p) of eq. (22) for G(s) = num/den, which must be second order with no zeros."""
    bn, an = continuous_tf(num, den)
    if an.size != 3 or bn.size != 1:
        raise DesignError(
            "the relocation filter (Sogo eq. 22) is for a second-order plant without zeros: "
            f"got deg num = {bn.size - 1}, deg den = {an.size - 1}"
        )
    # p1 + p2 = -a_1 for the monic s^2 + a_1 s + a_2
    return relocation_filter(-an[1], 0.0, tau_s)


def filter_tf(q: float, p: float) -> tuple[FloatArray, FloatArray]:
    """C(s) = (s - q)/(s - p) as (num, den) in descending powers of s (Sogo eq. 21)."""
    return np.array([1.0, -float(q)]), np.array([1.0, -float(p)])


def filtered_pulse_tf(
    num: ArrayLike, den: ArrayLike, period_s: float, q: float, p: float
) -> PulseTransferFunction:
    """Pulse transfer function of C(s) G(s) behind a ZOH (Sogo eqs. 24-25)."""
    bn, an = continuous_tf(num, den)
    fn, fd = filter_tf(q, p)
    return zoh_pulse_tf(np.polymul(fn, bn), np.polymul(fd, an), period_s)


def sample_zero_series(a1: float, b1_over_b0: float, tau_s: float) -> tuple[float, float]:
    """Second-order Taylor series of the two sample zeros of an (n, m) = (3, 1) plant.

    Sogo eqs. (19)-(20), for G(s) = (b_0 s + b_1)/(s^3 + a_1 s^2 + a_2 s + a_3).

    Returns
    -------
    gamma_1, gamma_2 : float
        The zero near -1 (limiting zero) and the one near 1 (from the continuous zero).
    """
    tau = _check_tau(tau_s)
    x = a1 - b1_over_b0
    gamma1 = -1.0 + x / 3.0 * tau - x**2 / 9.0 * tau**2 / 2.0
    gamma2 = 1.0 - b1_over_b0 * tau + b1_over_b0**2 / 2.0 * tau**2
    return gamma1, gamma2


def numerator_series_31(
    a1: float, a2: float, b0: float, b1: float, tau_s: float
) -> tuple[float, float, float]:
    """Numerator coefficients β_1..β_3 of the ZOH pulse TF to order τ^4 (Sogo eqs. 16-18).

    H(z) = (β_1 z^2 + β_2 z + β_3)/(z^3 + ...) for G(s) = (b_0 s + b_1)/(s^3 + a_1 s^2 + ...).
    Eq. (16) is used with the erratum of docs/papers.md: its τ^4 term is
    (a_1^2 b_0 - a_2 b_0 - a_1 b_1) τ^4/4!, not -(a_2 b_0 + a_1 b_1) τ^4/4!.
    """
    tau = _check_tau(tau_s)
    t2, t3, t4 = tau**2 / 2.0, tau**3 / 6.0, tau**4 / 24.0
    beta1 = b0 * t2 + (-a1 * b0 + b1) * t3 + (a1**2 * b0 - a2 * b0 - a1 * b1) * t4
    beta2 = (-a1 * b0 + 4.0 * b1) * t3 + (2.0 * a1**2 * b0 - 8.0 * a1 * b1) * t4
    beta3 = -b0 * t2 + (2.0 * a1 * b0 + b1) * t3 + ((-3.0 * a1**2 + a2) * b0 - 3.0 * a1 * b1) * t4
    return beta1, beta2, beta3
