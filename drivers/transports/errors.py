"""Errors raised by the emulated-adapter transports.

Each class derives from the project tree (:class:`drivers.errors.BusError`, itself an
:class:`OSError`) *and* from python-can's :class:`can.CanOperationError`, so code written
against python-can (``except can.CanError``) and code written against this project
(``except HilError``) both catch them.
"""

from __future__ import annotations

import can

from drivers.errors import BusError, HilError

__all__ = ["TransportClosed", "TransportConfigError", "TransportError", "TransportTimeout"]


class TransportError(BusError, can.CanOperationError):
    """A transport could not carry a frame (unsupported frame kind, I/O failure).

    Parameters
    ----------
    message : str
        Human-readable description.
    """

    def __init__(self, message: str = "") -> None:
        super().__init__(message)
        # python-can's CanError normally sets this in its own __init__, which the MRO skips.
        self.error_code: int | None = None


class TransportTimeout(TransportError, TimeoutError):
    """A frame could not be handed to the transport within the send timeout (buffer full)."""


class TransportClosed(TransportError):
    """The endpoint or hub has been shut down."""


class TransportConfigError(HilError, ValueError):
    """Bad transport configuration (for example a non-loopback bind address)."""
