"""Record a CAN trace of everything a bus sends and receives, off the hot path.

The trace is written with python-can's own writers, chosen by the file suffix (``.blf``,
``.asc``, ``.log`` for candump, ``.csv``, ``.trc``...), so it replays with
``python -m can.player FILE`` and opens in the usual tools.

Writing a file inside the 2 ms period is not acceptable, so :class:`TracingBus` only appends the
message to a queue; a background thread drains it into the writer. :meth:`TracingBus.shutdown`
drains everything before closing the file.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import can

from drivers.errors import BusConfigError, BusError

__all__ = ["TRACE_SUFFIXES", "TracingBus", "check_trace_path"]

#: Trace formats python-can writes and ``python -m can.player`` replays.
TRACE_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc", ".txt")

_STOP = object()


def check_trace_path(path: str | Path) -> Path:
    """Check a trace file name before anything is opened.

    Raises
    ------
    BusConfigError
        The suffix is not a format python-can writes, or the directory does not exist.
    """
    p = Path(path)
    if p.suffix.lower() not in TRACE_SUFFIXES:
        raise BusConfigError(
            f"CAN trace {p}: unknown format {p.suffix!r} (use one of {', '.join(TRACE_SUFFIXES)})")
    if not p.parent.exists():
        raise BusConfigError(f"CAN trace {p}: directory {p.parent} does not exist")
    return p


class TracingBus(can.BusABC):
    """A bus wrapper that records every frame sent and received to a trace file.

    Parameters
    ----------
    bus : can.BusABC
        The bus to wrap; it is shut down with this one.
    path : str or Path
        Trace file; the suffix picks the python-can writer.
    """

    def __init__(self, bus: can.BusABC, path: str | Path, **kwargs: Any) -> None:
        self._bus = bus
        self._path = Path(path)
        try:
            self._writer = can.Logger(str(self._path))
        except (ValueError, OSError) as err:
            raise BusError(f"cannot write CAN trace {self._path}: {err}") from err
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="can-trace", daemon=True)
        self._thread.start()
        self._closed = False
        self.frames_recorded = 0
        self.channel_info = f"trace({getattr(bus, 'channel_info', '?')}) -> {self._path}"
        super().__init__(channel=str(getattr(bus, "channel", "trace")), **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus, then queue a copy for the trace (marked as transmitted)."""
        self._bus.send(msg, timeout)
        copy = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            dlc=msg.dlc,
            data=msg.data,
            is_rx=False,
            channel=msg.channel,
        )
        self._queue.put(copy)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._queue.put(msg)
        return msg, False

    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            assert isinstance(item, can.Message)
            self._writer.on_message_received(item)
            self.frames_recorded += 1

    def shutdown(self) -> None:
        """Drain the queue into the file, close it, then shut the wrapped bus down."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join(timeout=10.0)
        try:
            self._writer.stop()
        finally:
            self._bus.shutdown()
            super().shutdown()
