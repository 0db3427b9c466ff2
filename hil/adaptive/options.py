"""The estimator's options: one object, one default each, passed whole to every RLS law.

``[estimator]`` of a run configuration is this object plus the initial estimate (see
:class:`hil.config.run.EstimatorConfig`); :class:`~hil.adaptive.mracs.NDelayMracs`,
:class:`~hil.adaptive.amf.RelocatedZeroAmf` and :class:`~hil.adaptive.baselines.NaiveMrac`
take it as ``estimator=`` and hand it to :meth:`hil.adaptive.rls.Rls.from_options`.

There is no hidden cap: trace P is bounded only by ``trace_min``/``trace_max`` as given
(default: no band).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated, Literal

from pydantic import Field

from hil.schema import Bool, Float, Int, NonNegFloat, PosFloat, Unbounded, section

__all__ = [
    "P0",
    "ROBUST_FEEDBACK",
    "ROBUST_GATE",
    "ROBUST_OPTIONS",
    "ROBUST_P0",
    "BandPolicy",
    "EstimatorOptions",
    "NonFinitePolicy",
]

#: What trace P leaving its band does (:class:`hil.adaptive.rls.Rls`).
BandPolicy = Literal["clamp", "reset"]
#: What a non-finite estimate does (:class:`hil.adaptive.rls.Rls`).
NonFinitePolicy = Literal["freeze", "raise"]

#: P(0): a scalar (P(0) = p0·I) or the diagonal of P(0), one entry per parameter.
P0 = PosFloat | Annotated[tuple[PosFloat, ...], Field(min_length=1)]


@section
class EstimatorOptions:
    """RLS settings (Mizuno eqs. 38-41).

    Attributes
    ----------
    adaptive : bool
        False: fixed gains (θ stays at θ(0); the other options are unused).
    p0 : float or tuple of float
        P(0) = p0·I, or diag(p0), in (parameter units)^2.
    lambda1, lambda2 : float
        Forgetting weights of eq. (41): 0 < λ1 <= 1, 0 <= λ2 < 2.
    dead_zone : float
        δ in output units (rad for the DD motor): |ε| <= δ means no update.
    trace_min, trace_max : float
        Covariance band on trace P (0 and inf: no band).
    band_policy : {"clamp", "reset"}
        What happens when trace P leaves the band (:class:`hil.adaptive.rls.Rls`).
    on_nonfinite : {"freeze", "raise"}
        What a non-finite estimate does (:class:`hil.adaptive.rls.Rls`).
    filter_pole : float
        c of the regressor filter F(z^-1) = ((1 - c) / (1 - c z^-1))^2 applied to y and ξ
        before the update (0: no filter). docs/robust_law.md.
    load_gain : float
        The fraction g of the prediction error an update of the load terms alone (see
        ``excitation_acc``) takes up: a fixed time constant T / g, the law's integral action
        at rest; 0: the gain of their block of P. docs/robust_law.md.
    excitation_acc : float
        With load terms: while |ÿ_m| stays below this (output units/s²) over the
        regressor's window (rest, creep, small moves), an update moves the load terms only
        (with ``load_gain``) and leaves P as it is: the inertia estimate does not absorb a
        load torque or friction, and nothing winds P up (0: no gate). docs/robust_law.md.
    reset_error, reset_updates : float, int
        Covariance resetting: P goes back to P(0) when the RMS prediction error of the
        last ~``reset_updates`` full updates exceeds ``reset_error`` (output units; 0:
        never): a plant change (payload) then is learned at the start's speed, while
        between changes λ1 = 1 averages the noise. docs/robust_law.md.
    excitation_velocity : float
        With load terms: while |ẏ_m| has been below this (output units/s) within the last
        ``excitation_hold`` periods (a start from rest, a reversal: stiction and the
        friction's sign change, which the smooth Coulomb term does not model, at the largest
        acceleration) there is no update at all, the load terms' included (below
        ``excitation_acc`` that gate decides); 0: no such gate. docs/robust_law.md.
    excitation_hold : int
        The window of ``excitation_velocity``, periods (it covers the breakaway and the
        regressor filter's memory). docs/robust_law.md.
    random_walk : float or tuple of float
        Q: P grows by diag(Q) at every full update (random-walk parameters, the Kalman
        filter's process noise: P, hence the gain, never falls below what tracks a change of
        that size per period); same coordinates as ``p0``; 0: ordinary RLS.
    """

    adaptive: Bool = True
    p0: P0 = 100.0
    lambda1: Annotated[Float, Field(gt=0.0, le=1.0)] = 1.0
    lambda2: Annotated[Float, Field(ge=0.0, lt=2.0)] = 1.0
    dead_zone: NonNegFloat = 0.0
    trace_min: NonNegFloat = 0.0
    trace_max: Annotated[Unbounded, Field(gt=0.0)] = math.inf
    band_policy: BandPolicy = "clamp"
    on_nonfinite: NonFinitePolicy = "freeze"
    filter_pole: Annotated[Float, Field(ge=0.0, lt=1.0)] = 0.0
    load_gain: Annotated[Float, Field(ge=0.0, le=1.0)] = 0.0
    excitation_acc: NonNegFloat = 0.0
    reset_error: NonNegFloat = 0.0
    reset_updates: Annotated[Int, Field(ge=1)] = 25
    random_walk: NonNegFloat | Annotated[tuple[NonNegFloat, ...], Field(min_length=1)] = 0.0
    excitation_velocity: NonNegFloat = 0.0
    excitation_hold: Annotated[Int, Field(ge=1)] = 7

    def check(self) -> Iterator[tuple[str, str]]:
        if self.trace_min >= self.trace_max:
            yield "trace_min", f"must be < trace_max ({self.trace_max:g})"


#: The robust set measured in docs/robust_law.md for the DD motor laws with load terms
#: (T = 2 ms, encoder noise up to 1 count): the regressor filter under the dead zone, the
#: excitation gate, forgetting only on exciting data, covariance resetting on a persistent
#: prediction error. Not the default:
#: it does not meet every target of issue 17 (docs/robust_law.md says which).
ROBUST_OPTIONS: dict[str, float | int] = {
    "filter_pole": 0.5,
    "excitation_acc": 3.0,
    "load_gain": 0.1,
    "lambda1": 0.995,
    "reset_error": 3e-5,
    "reset_updates": 25,
}


#: The feedback design that goes with :data:`ROBUST_OPTIONS` (``[control.mracs]`` fields of
#: :class:`hil.adaptive.mracs.NDelayMracs`) under the shipped A* = (1 - 0.6 z^-1)^2: one zero
#: of D̂ at z = -1, integral action, and the observer A_o = (1 - 0.7 z^-1)^3. The torque step
#: RMS at σ = 1 count falls from 0.48 to 0.052 N·m (the PID: 0.027) and a load torque at rest
#: is held by the integrator (1.2 counts instead of 10, with P(0) = :data:`ROBUST_P0`); the
#: Coulomb compensation's smooth sign 0.3× as wide while the reference slows down (a 0.01 rad
#: move rests 1.0 count off instead of 5.0); not the default: docs/robust_law.md has the
#: trade-off table and the targets it still misses.
ROBUST_FEEDBACK: dict[str, list[float] | int | bool | float] = {
    "observer": [1.0, -2.1, 1.47, -0.343],
    "rolloff": 1,
    "integral": True,
    "friction_stop_ratio": 0.3,
}

#: P(0) of the robust law (with :data:`ROBUST_FEEDBACK`) for the demo's θ = (a_1, a_2, b_0,
#: bias, Coulomb, viscous): the file's P(0) with the bias entry 0.1 instead of 1. With
#: integral action the integrator takes a constant torque up at once, and a bias learned
#: slowly (on moves only) no longer trades off against the Coulomb term within one move when
#: a payload change resets P: the 0.3× payload at σ = 1 is learned in 0.46-0.52 s (seeds
#: 1-5) instead of 0.5-1.4 s. Not for the estimator alone (there the bias is the only
#: integral action: the 0.3× payload at σ = 1 is then never learned within 10 %).
ROBUST_P0: tuple[float, ...] = (1e-6, 1e-6, 10.0, 0.1, 1.0, 0.01)

#: The velocity gate of the robust law (with :data:`ROBUST_FEEDBACK`'s integral action, in
#: ``[estimator]`` beside :data:`ROBUST_OPTIONS` and :data:`ROBUST_P0`): no update within 7
#: periods of |ẏ_m| below 0.03 rad/s (a step's start, a sine's reversal: stiction and the
#: friction's sign change at the largest acceleration, which a full update taught the
#: inertia). Commissioned against the auto-tuned PID, the step + sine's worst RMS ratio falls
#: from 3.1 to 0.91 and the worst inertia estimate from 1.13 to 1.06 (docs/robust_law.md).
#: Not for the estimator alone (without integral action its creep then ends with Ĵ 0.89).
ROBUST_GATE: dict[str, float | int] = {
    "excitation_velocity": 0.03,
    "excitation_hold": 7,
}
