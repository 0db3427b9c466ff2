"""The project's one error tree.

Every exception raised on purpose by ``drivers``, ``firmware_sim`` or ``hil`` derives
from :class:`HilError` and also from the built-in it behaves like, so callers can catch
either (``except TimeoutError`` works for :class:`DriveTimeout`). The root lives here,
in the lowest package, because ``drivers`` may import only python-can and the standard
library; :mod:`hil.errors` re-exports it and adds the controller-side classes.
"""

from __future__ import annotations

__all__ = [
    "BusConfigError",
    "BusError",
    "CrcError",
    "DriveError",
    "DriveFault",
    "DriveRefused",
    "DriveTimeout",
    "FeedbackIntegrityError",
    "FieldRangeError",
    "FrameError",
    "HilError",
    "ParameterError",
    "ProtocolError",
]


class HilError(Exception):
    """Root of every error this project raises on purpose."""


class ParameterError(HilError, ValueError):
    """A constructor or function got an argument it cannot work with; the message names it.

    The one type every bad constructor argument in ``hil`` and ``firmware_sim`` raises
    (directly or as a subclass: ``hil.errors.ConfigError``, ``hil.errors.DesignError``,
    ``firmware_sim.plant.PlantError``, ``hil.telemetry.errors.TelemetryConfigError``), so
    ``except ParameterError`` catches them all and ``except ValueError`` keeps working.
    """


class ProtocolError(HilError):
    """Something on the wire does not follow the drive protocol."""


class FrameError(ProtocolError, ValueError):
    """A frame that cannot be decoded: wrong length, unknown id, bad CRC or sequence."""


class BusError(HilError, OSError):
    """The CAN bus could not be opened, was lost or refused a frame."""


class BusConfigError(BusError, ValueError):
    """The bus configuration itself is wrong (unknown interface name, missing channel or host)."""


class DriveError(HilError):
    """The drive did not do what the host asked."""


class DriveTimeout(DriveError, TimeoutError):
    """No answer (heartbeat, status or feedback) from the drive within the timeout."""


class DriveRefused(DriveError):
    """The drive refused a command (wrong state or bad argument); carries its reply."""

    def __init__(self, message: str, *, result_code: int = 0) -> None:
        super().__init__(message)
        self.result_code = result_code


class DriveFault(DriveError):
    """The drive reported a fault; torque is off until a fault reset.

    Parameters
    ----------
    message : str
        Human-readable description.
    fault_code : int
        The drive's fault code (see ``drivers.protocol.FaultCode``).
    """

    def __init__(self, message: str, *, fault_code: int) -> None:
        super().__init__(message)
        self.fault_code = fault_code


class FeedbackIntegrityError(DriveError):
    """More Feedback frames of this node were rejected (duplicate, older, unconfirmed jump) than
    a transport explains: another sender uses the drive's Feedback identifier (a second node
    with the same id, or a replay). The host cannot trust the link and stops with torque off.
    """


class FieldRangeError(ProtocolError, ValueError):
    """A message field outside the range its wire encoding can carry.

    Parameters
    ----------
    field : str
        The offending field, e.g. ``"Setpoint.torques_mnm[2]"``.
    message : str
        What is wrong with it.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class CrcError(FrameError):
    """A periodic frame whose end-to-end CRC-8 does not match (dropped, counted, never applied)."""
