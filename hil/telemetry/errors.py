"""The telemetry error, on the project's one error tree."""

from __future__ import annotations

from drivers.errors import HilError, ParameterError

__all__ = ["TelemetryConfigError", "TelemetryError"]


class TelemetryError(HilError, RuntimeError):
    """A telemetry sink could not be opened (no display, viewer did not start...) or was misused.

    Raised at construction time, never from the per-period hot path
    (:meth:`hil.telemetry.Telemetry.record` only counts problems).
    """


class TelemetryConfigError(TelemetryError, ParameterError):
    """A bad argument to a telemetry constructor (batch size, n, period, no sinks)."""
