"""Opening a CAN bus the way python-can tools do.

``open_bus`` resolves its configuration exactly like ``can.Bus``: explicit arguments win, then
``can.rc``, then the ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG``
environment variables, then the config files (``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
``~/.canrc``) — all through :func:`can.util.load_config`. Any python-can interface works by
name (socketcan, slcan, virtual, socketcand, pcan, kvaser, ...); two defaults are adjusted
for the transports used here:

- ``slcan`` on a pseudo-terminal (``/dev/pts/*``): ``sleep_after_open=0`` unless given
  (python-can otherwise sleeps 2 s after opening, for real USB adapters that reset);
- ``socketcand``: ``tcp_tune=True`` unless given, and the TCP endpoint is probed first with a
  short timeout, because python-can's client otherwise retries a refused connection for 10 s.

Every failure is a :class:`drivers.errors.BusError` naming the interface and channel.
"""

from __future__ import annotations

import contextlib
import logging
import socket
from typing import Any

import can
import can.util

from drivers.errors import BusConfigError, BusError

__all__ = [
    "SOCKETCAND_PROBE_TIMEOUT_S",
    "close_bus",
    "open_bus",
    "resolve_bus_config",
]

SOCKETCAND_PROBE_TIMEOUT_S = 2.0
"""How long ``open_bus`` waits for a socketcand server's TCP port before giving up."""


class SocketcandPartialReadFilter(logging.Filter):
    """Drops python-can's "Got incomplete message => waiting for more data" warning.

    python-can's socketcand client (``can/interfaces/socketcand/socketcand.py``, 4.x) reads the
    TCP stream 1024 bytes at a time and logs that WARNING whenever a read ends inside a frame.
    TCP is a byte stream, so that is normal whenever more than one read's worth is queued (a
    burst, or a host that woke up late) or the server's send was split; the client keeps the
    partial frame and completes it on the next read, and no frame is lost. Only that record is
    dropped: "Incomplete message exceeds 200 chars => Discarding" (a real loss) still shows.
    """

    PREFIX = "Got incomplete message"

    def __init__(self) -> None:
        super().__init__()
        self.dropped = 0  #: records dropped so far

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage().startswith(self.PREFIX):
            self.dropped += 1
            return False
        return True


#: Installed once on python-can's socketcand logger when this module is imported.
SOCKETCAND_PARTIAL_READ_FILTER = SocketcandPartialReadFilter()
logging.getLogger("can.interfaces.socketcand.socketcand").addFilter(
    SOCKETCAND_PARTIAL_READ_FILTER)


def resolve_bus_config(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    *,
    fd: bool = False,
    config_file: str | None = None,
    context: str | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """Resolve a bus configuration with python-can's precedence, without opening anything.

    Parameters
    ----------
    interface, channel, bitrate : optional
        Explicit values; ``None`` means "take it from python-can's configuration sources".
    fd : bool
        Request CAN FD (``fd=True`` passed to the backend). ``False`` leaves whatever the
        configuration sources say.
    config_file : str or None
        A python-can config file to read instead of the default ones.
    context : str or None
        python-can config context (section name; env var suffix ``_<context>``).
    **kwargs
        Backend-specific arguments, passed through (explicit, so they win).

    Returns
    -------
    dict
        The configuration ``can.Bus(**config)`` accepts, with ``interface`` and ``channel`` keys.

    Raises
    ------
    BusError
        No interface configured anywhere, or an unknown interface name, or an invalid value.
    """
    explicit: dict[str, Any] = dict(kwargs)
    if interface is not None:
        explicit["interface"] = interface
    if channel is not None:
        explicit["channel"] = channel
    if bitrate is not None:
        explicit["bitrate"] = bitrate
    if fd:
        explicit["fd"] = True
    try:
        config = dict(can.util.load_config(path=config_file, config=explicit, context=context))
    except (can.CanError, ValueError, TypeError, OSError) as err:
        raise BusConfigError(
            f"cannot configure CAN bus (interface={interface!r}, channel={channel!r}): {err}"
            + (
                "; give an interface or set CAN_INTERFACE / ~/.canrc"
                if explicit.get("interface") is None
                else ""
            )
        ) from err
    if config.get("interface") is None:  # pragma: no cover - load_config raises first
        raise BusConfigError("no CAN interface given (argument, CAN_INTERFACE or ~/.canrc)")
    name = config["interface"]
    chan = config.get("channel")
    if name == "slcan" and isinstance(chan, str) and chan.startswith("/dev/pts/"):
        config.setdefault("sleep_after_open", 0)
    if name == "socketcand":
        config.setdefault("tcp_tune", True)
    return config


def _probe_tcp(host: Any, port: Any, timeout_s: float) -> None:
    with socket.create_connection((str(host), int(port)), timeout=timeout_s):
        pass


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    *,
    fd: bool = False,
    config_file: str | None = None,
    context: str | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus, configured the way python-can tools are.

    Parameters
    ----------
    interface : str or None
        python-can interface name (``"socketcan"``, ``"slcan"``, ``"virtual"``,
        ``"socketcand"``, or any other installed backend). ``None``: from ``can.rc``,
        ``CAN_INTERFACE`` or the config files.
    channel : optional
        Channel (``"can0"``, ``"vcan0"``, ``"/dev/ttyACM0"``, ``"/dev/pts/5"``, a virtual
        channel name, the socketcand bus name...). ``None``: from the configuration sources.
    bitrate : int or None
        Nominal bitrate in bit/s; ``None``: from the configuration sources or the backend default.
    fd : bool
        Open the bus for CAN FD frames (needed for SetpointFD, n > 3).
    config_file, context : str or None
        See :func:`resolve_bus_config`.
    **kwargs
        Backend-specific arguments (``host``/``port`` for socketcand, ``sleep_after_open``
        for slcan, ``receive_own_messages`` ...).

    Returns
    -------
    can.BusABC
        The open bus; the caller shuts it down (it is a context manager).

    Raises
    ------
    BusError
        The bus could not be configured or opened; the message names interface and channel,
        and the original exception is chained.
    """
    config = resolve_bus_config(
        interface, channel, bitrate, fd=fd, config_file=config_file, context=context, **kwargs
    )
    name = config["interface"]
    chan = config.get("channel")
    where = f"interface={name!r}, channel={chan!r}"
    if name not in can.interfaces.VALID_INTERFACES:
        raise BusConfigError(
            f"cannot open CAN bus ({where}): unknown python-can interface {name!r} "
            f"(known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})"
        )
    if name == "socketcand":
        host, port = config.get("host"), config.get("port")
        if host is None or port is None:
            raise BusConfigError(
                f"cannot open CAN bus ({where}): socketcand needs host= and port=")
        try:
            _probe_tcp(host, port, SOCKETCAND_PROBE_TIMEOUT_S)
        except OSError as err:
            raise BusError(
                f"cannot open CAN bus ({where}): socketcand server {host}:{port} unreachable: {err}"
            ) from err
    try:
        return can.Bus(ignore_config=True, **config)
    except (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError) as err:
        raise BusError(f"cannot open CAN bus ({where}): {err}") from err


def close_bus(bus: can.BusABC) -> None:
    """Shut a bus down, never raising: the far end may already be gone (an slcan adapter whose
    pty closed first refuses python-can's closing ``C``). Used on exit paths."""
    with contextlib.suppress(can.CanError, OSError, ValueError):
        bus.shutdown()
