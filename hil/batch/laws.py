"""The per-case settings of a batched MRACS case (hil.batch.support builds them).

Everything else of a case's law (its structure and design constants) is read from the scalar
law built for its group, so the compiled kernel (:mod:`hil.batch.jit`) and the scalar step
share them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MracsCase"]


@dataclass(frozen=True)
class MracsCase:
    """The per-case settings of one MRACS case: θ(0) (eq. 36 units), P(0) and the RLS options.

    ``p0`` is the full matrix in the estimator's (normalized) coordinates, ``trace0`` its
    trace summed as :class:`hil.adaptive.rls.Rls` sums it.
    """

    theta0: list[float]
    p0: list[list[float]]
    trace0: float
    lambda1: float
    lambda2: float
    dead_zone: float
    trace_min: float
    trace_max: float
