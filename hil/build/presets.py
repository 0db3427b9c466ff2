"""NDelayMracs designs: from a nominal G(s), and the ready-made ones of Mizuno, Minamihama and
Asai (2007), sections 6 and 7.

The DD-motor design takes the rotor inertia and the torque limit from the motor model
(:data:`firmware_sim.motor.DMB1045`), so each of those figures is written once.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from firmware_sim.motor import DMB1045
from hil.adaptive.mracs import NDelayMracs
from hil.adaptive.options import EstimatorOptions
from hil.design.limiting_zeros import Coeffs, limiting_zero_design
from hil.errors import ConfigError

__all__ = [
    "DD_MOTOR_ESTIMATOR",
    "PLANT49_DEN",
    "PLANT49_NUM",
    "dd_motor",
    "from_transfer_function",
    "mizuno_section6",
    "mizuno_section6_estimator",
]

#: Mizuno eq. (49): G(s) = (s + 5) / ((s + 1)(s + 2)(s + 3)(s + 4)), descending powers of s.
PLANT49_NUM: tuple[float, ...] = (1.0, 5.0)
PLANT49_DEN: tuple[float, ...] = (1.0, 10.0, 35.0, 50.0, 24.0)


def from_transfer_function(
    num: Coeffs,
    den: Coeffs,
    *,
    period_s: float,
    n: int,
    relative_degree: int | None = None,
    delay_periods: int | None = None,
    theta0: Coeffs | None = None,
    shared_b_n: bool = False,
    **law_options: Any,
) -> NDelayMracs:
    """Design for a nominal G(s): B_jL, nd, m from its limiting-zero model.

    ``theta0`` defaults to the nominal model's θ (eq. 36; with ``shared_b_n`` the mean of
    the B_jN); ``delay_periods`` to the model's d (pass 2 over the drive's double buffer).
    Every other keyword (``a_star`` is required) goes to
    :class:`hil.adaptive.mracs.NDelayMracs` unchanged, with its defaults.
    """
    theta_nom, b_l, nd, d_model = limiting_zero_design(
        num, den, period_s=period_s, n=n, relative_degree=relative_degree
    )
    m = (len(theta_nom) - nd) // n - 1
    if shared_b_n:
        b_all = np.asarray(theta_nom[nd:]).reshape(n, m + 1)
        theta_nom = theta_nom[:nd] + [float(x) for x in b_all.mean(axis=0)]
    return NDelayMracs(
        n=n,
        delay_periods=d_model if delay_periods is None else delay_periods,
        nd=nd,
        m=m,
        b_l=b_l,
        theta0=theta_nom if theta0 is None else theta0,
        shared_b_n=shared_b_n,
        **law_options,
    )


def mizuno_section6_estimator(n: int) -> EstimatorOptions:
    """The estimator of :func:`mizuno_section6`: λ1 = 1, λ2 = 0 (P constant: normalized-gradient
    adaptation), P(0) = diag(1e4 for the four a_k, 0.1 for the b_jk, normalized regressor).
    P(0) is not given in the paper: our choice, tuned on the section-6 reference."""
    return EstimatorOptions(p0=(1e4,) * 4 + (0.1,) * (2 * n), lambda1=1.0, lambda2=0.0)


#: The estimator of :func:`dd_motor`: Mizuno section 7's P(0) = 0.1 (normalized regressor),
#: λ1 = λ2 = 1, δ = 0.001 rad, and trace P held at or below 1e3 (our choice).
DD_MOTOR_ESTIMATOR = EstimatorOptions(p0=0.1, dead_zone=0.001, trace_max=1e3)


def mizuno_section6(
    n: int = 3,
    *,
    theta0: Coeffs | None = None,
    estimator: EstimatorOptions | None = None,
    omega: Coeffs | None = (1.0, -1.0),
    generated: bool = True,
) -> NDelayMracs:
    """The simulation design of Mizuno section 6 for plant (49).

    T = 0.03 s, d = 1, n = 2 or 3, A* = (1 - 0.85 z^-1)^4, B* = 1, Ω = 1 - z^-1; the
    estimator :func:`mizuno_section6_estimator` unless given. ``theta0`` defaults to the
    least-squares limiting-zero fit of (49).
    """
    a_star = [float(x) for x in np.polynomial.polynomial.polypow([1.0, -0.85], 4)]
    return from_transfer_function(
        PLANT49_NUM,
        PLANT49_DEN,
        period_s=0.03,
        n=n,
        a_star=a_star,
        relative_degree=3,
        theta0=theta0,
        omega=omega,
        estimator=mizuno_section6_estimator(n) if estimator is None else estimator,
        generated=generated,
    )


def dd_motor(
    *,
    period_s: float = 0.002,
    n: int = 2,
    delay_periods: int = 1,
    inertia_kg_m2: float = DMB1045.inertia_kgm2,
    torque_limit_nm: float = DMB1045.rated_torque_nm,
    estimator: EstimatorOptions = DD_MOTOR_ESTIMATOR,
    omega: Coeffs | None = (1.0, -1.0),
    shared_b_n: bool = False,
    generated: bool = True,
) -> NDelayMracs:
    """The DD-motor design of Mizuno section 7 (model 1/(J s^2), eq. 51).

    T = 2 ms, n = 2, r = 2, A* = (1 - 0.7 z^-1)^2, B* = 1, the estimator
    :data:`DD_MOTOR_ESTIMATOR` unless given. Units: y in rad, u in N·m. θ0 from the
    nominal inertia (``inertia_kg_m2``, default the DMB1045 rotor; pass a wrong value to
    start from wrong estimates); the estimate of b_j0 = 1/J is projected onto
    b_j0 >= 1e-3 / J_nominal. ``delay_periods`` = 2 over the drive's double buffer. The torque
    limit defaults to the DMB1045's rated torque.
    """
    if not inertia_kg_m2 > 0.0:
        raise ConfigError(f"inertia_kg_m2: must be > 0, got {inertia_kg_m2}")
    return from_transfer_function(
        [1.0 / inertia_kg_m2],
        [1.0, 0.0, 0.0],
        period_s=period_s,
        n=n,
        a_star=[1.0, -1.4, 0.49],
        relative_degree=2,
        delay_periods=delay_periods,
        omega=omega,
        estimator=estimator,
        b0_min=1e-3 / inertia_kg_m2,
        input_limit=torque_limit_nm,
        shared_b_n=shared_b_n,
        generated=generated,
    )
