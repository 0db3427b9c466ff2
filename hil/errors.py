"""Controller-side errors, on the one tree rooted at :class:`drivers.errors.HilError`."""

from __future__ import annotations

from drivers.errors import (
    BusError,
    CrcError,
    DriveError,
    DriveFault,
    DriveRefused,
    DriveTimeout,
    FieldRangeError,
    FrameError,
    HilError,
    ParameterError,
    ProtocolError,
)

__all__ = [
    "BusError",
    "ConfigError",
    "CrcError",
    "DesignError",
    "DriveError",
    "DriveFault",
    "DriveRefused",
    "DriveTimeout",
    "EstimatorError",
    "FieldRangeError",
    "FrameError",
    "HilError",
    "ParameterError",
    "ProtocolError",
]


class ConfigError(ParameterError):
    """A configuration value is missing, of the wrong type or out of range.

    The message names every bad field (``plant.period_s: must be > 0``).
    """


class DesignError(ParameterError):
    """A control-design computation got inputs it cannot work with (non-proper plant, n < 1...)."""


class EstimatorError(HilError, ArithmeticError):
    """An estimate or covariance became non-finite or left its safe band."""
