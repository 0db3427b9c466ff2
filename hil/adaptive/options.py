"""The estimator's options: one object, one default each, passed whole to every RLS law.

``[estimator]`` of a run configuration is this object plus the initial estimate (see
:class:`hil.config.EstimatorConfig`); :class:`~hil.adaptive.mracs.NDelayMracs`,
:class:`~hil.adaptive.amf.RelocatedZeroAmf` and :class:`~hil.adaptive.baselines.NaiveMrac`
take it as ``estimator=`` and hand it to :meth:`hil.adaptive.rls.Rls.from_options`.

There is no hidden cap: trace P is bounded only by ``trace_min``/``trace_max`` as given
(default: no band).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated

from pydantic import Field

from hil.adaptive.rls import BandPolicy, NonFinitePolicy
from hil.schema import Bool, Float, NonNegFloat, PosFloat, Unbounded, section

__all__ = ["P0", "EstimatorOptions"]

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

    def check(self) -> Iterator[tuple[str, str]]:
        if self.trace_min >= self.trace_max:
            yield "trace_min", f"must be < trace_max ({self.trace_max:g})"
