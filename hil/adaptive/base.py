"""The interface every control law implements.

A law is a clock-free object: the period and the number of sub-period inputs are fixed
at construction, and one call to :meth:`ControlLaw.step` is one control period. Timing,
I/O and unit conversion live in the loop (:mod:`hil.realtime.controller`, :mod:`hil.realtime.loop`).

Units: a law works in the plant's *output units* and *input units* as given to it (for the
DD motor presets: position in rad, torque in N·m). Conversions to encoder counts and mN·m
happen at the wire, in ``drivers``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol, cast, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["ControlLaw", "FloatArray", "TelemetryValue", "estimate_names", "format_estimates",
           "unit_label"]

FloatArray = NDArray[np.float64]
TelemetryValue = float | FloatArray


@runtime_checkable
class ControlLaw(Protocol):
    """One control period in, n sub-period inputs out.

    This is everything the loop, the simulator and the runner call (:mod:`hil.realtime.controller`,
    :mod:`hil.realtime.loop`, :mod:`hil.offline.sim`, :mod:`hil.realtime.runner`): ``n``,
    ``delay_periods``,
    :meth:`step_list` (or :meth:`step`), :meth:`step_missing`, :meth:`record_applied`,
    :meth:`telemetry`, and :meth:`reset`. A law may implement it structurally; one that
    subclasses it explicitly inherits :meth:`step_list` as :meth:`step` converted to a list,
    and :meth:`step_missing` as an ordinary step on the extrapolated measurement.

    Attributes
    ----------
    n : int
        Number of sub-period inputs u_1..u_n per period (1 for single-rate laws).
    delay_periods : int
        The plant delay d (in periods of T) the law is designed for; the loop passes the
        reference ``d`` periods ahead, y_m(i + d).
    """

    n: int
    delay_periods: int

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        """Run one period.

        Parameters
        ----------
        y : float
            Measured output y(i), output units.
        y_m_ahead : float
            Desired output y_m(i + d), output units.

        Returns
        -------
        ndarray, shape (n,)
            u_1(i)..u_n(i), input units, already limited to the law's torque limit. The law
            assumes these are applied unless :meth:`record_applied` says otherwise.
        """
        ...

    def step_list(self, y: float, y_m_ahead: float) -> list[float]:
        """:meth:`step` returning a list of Python floats: what the loop calls every period.

        Do not mutate the returned list (it may be the law's own). The default converts
        :meth:`step`; a law with a faster list path overrides it (both must give the same
        floats).
        """
        return cast(list[float], self.step(y, y_m_ahead).tolist())

    def step_missing(self, y_extrapolated: float, y_m_ahead: float) -> list[float]:
        """A period whose measurement was lost on the bus (the loop knows from the Feedback
        sequence that the drive advanced more than one period).

        The loop passes a constant-velocity extrapolation of the last two measurements; the
        returned inputs are never sent (the drive held its last value, which the loop tells
        the law with :meth:`record_applied` before the next step). The default runs an
        ordinary step on the extrapolation; a law with a model overrides it to predict y
        from its own estimate and to skip every estimator update whose regressor holds the
        predicted sample (:meth:`hil.adaptive.mracs.NDelayMracs.step_missing`).
        """
        return self.step_list(y_extrapolated, y_m_ahead)

    def record_applied(self, u_applied: Sequence[float]) -> None:
        """Tell the law what the plant really got for the inputs last returned by :meth:`step`.

        Called by the loop when the drive clamped the torque or missed the setpoint (it then
        holds the last sub-period value), always *before* the next :meth:`step`: the drive
        reports what it latched in the Feedback that starts the next period. The regressor must
        use the applied input so a miss or a clamp never corrupts the estimates.
        """
        ...

    def reset(self) -> None:
        """Return to the initial estimates and clear all signal history."""
        ...

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """Internal signals for logging: estimates, trace P, v, model-reference error, ...

        Keys are stable names (``"theta"``, ``"trace_p"``, ``"v"``, ``"u"``, ``"mr_error"``);
        values are floats or 1-D float arrays. Must be cheap (no copies beyond small arrays).
        """
        ...


def estimate_names(law: object, size: int) -> tuple[list[str], list[str]]:
    """The names and units of a law's ``size`` estimates: its ``parameter_names`` and
    ``parameter_units`` where it has them, else ``theta0..`` with no unit."""
    names = getattr(law, "parameter_names", None)
    if names is None or len(names) != size:
        return [f"theta{k}" for k in range(size)], [""] * size
    units = getattr(law, "parameter_units", None)
    if units is None or len(units) != size:
        units = [""] * size
    return list(names), list(units)


def unit_label(symbol: str, y_unit: str = "y", u_unit: str = "u") -> str:
    """A law's unit symbol (``1``, ``y``, ``u``, ``y/u``) written with the plant's units."""
    symbols = {"1": "(pure number)", "y": y_unit, "u": u_unit, "y/u": f"{y_unit}/({u_unit})"}
    return symbols.get(symbol, symbol)


def format_estimates(names: Sequence[str], values: Sequence[float],
                     units: Sequence[str] = (), *, indent: str = "  ", y_unit: str = "y",
                     u_unit: str = "u") -> list[str]:
    """One aligned line per estimate, about 6 significant digits: ``a1  -2``; a law's unit
    symbols ``y`` and ``u`` are written as ``y_unit`` and ``u_unit`` (rad, N·m)."""
    width = max((len(n) for n in names), default=0)
    units = [unit_label(x, y_unit, u_unit) for x in units] if units else [""] * len(names)
    return [f"{indent}{name:<{width}}  {value:>12.6g}" + (f"  {unit}" if unit else "")
            for name, value, unit in zip(names, values, units, strict=True)]
