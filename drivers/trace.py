"""Record a CAN trace of everything a bus sends and receives, off the hot path, in bounded memory.

The trace is written with python-can's own writers, chosen by the file suffix (``.blf``,
``.asc``, ``.log`` for candump, ``.csv``, ``.trc``...), so it replays with
``python -m can.player FILE`` and opens in the usual tools.

Writing a file inside the 2 ms period is not acceptable, so :class:`TracingBus` only appends the
message to a queue; a background thread drains it into the writer. :meth:`TracingBus.shutdown`
drains everything before closing the file.

Nothing grows with the run's length (a long run is a normal run):

- the queue holds at most ``max_queued`` frames (:data:`DEFAULT_MAX_QUEUED`, about 30 s of
  a 2 ms loop's traffic, a few MB). If the writer falls that far behind (a stalled disk),
  further frames are dropped, never waited for: the servo comes first. They are counted
  (:attr:`TracingBus.frames_dropped`) and the run reports them;
- with ``max_bytes`` the trace rotates at about that size, python-can's own
  :class:`can.SizedRotatingLogger` deciding when (each writer's ``file_size()``: for BLF the
  compressed file plus the uncompressed buffer, so a part ends up smaller). The parts are
  ``FILE``, ``<stem>.001<suffix>``, ``<stem>.002<suffix>``... (as ``--rrd-max-mb``), each a
  complete file that :class:`can.LogReader` reads on its own; read in order, they are the
  whole trace;
- a write error (disk full) stops the trace, not the run: the file is closed so what was
  written stays readable, later frames are counted as dropped, and :attr:`TracingBus.error`
  says what happened.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import can

from drivers.errors import BusConfigError, BusError

__all__ = [
    "DEFAULT_MAX_QUEUED",
    "ROTATING_SUFFIXES",
    "TRACE_SUFFIXES",
    "TracingBus",
    "check_trace_path",
]

#: Trace formats python-can writes and ``python -m can.player`` replays.
TRACE_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc", ".txt")

#: The formats :class:`can.SizedRotatingLogger` can rotate (their writers report a size).
ROTATING_SUFFIXES = (".asc", ".blf", ".csv", ".log", ".txt")

#: Frames the trace queue holds at most: about 30 s of a 2 ms loop (Setpoint, Feedback,
#: heartbeats), some 240 B each.
DEFAULT_MAX_QUEUED = 32_768

_STOP = object()


def check_trace_path(path: str | Path, *, max_bytes: int | None = None) -> Path:
    """Check a trace file name (and rotation size) before anything is opened.

    Raises
    ------
    BusConfigError
        The suffix is not a format python-can writes (or, rotating, one it can rotate), the
        directory does not exist, or ``max_bytes`` is not > 0.
    """
    p = Path(path)
    if p.suffix.lower() not in TRACE_SUFFIXES:
        raise BusConfigError(
            f"CAN trace {p}: unknown format {p.suffix!r} (use one of {', '.join(TRACE_SUFFIXES)})")
    if max_bytes is not None:
        if not max_bytes > 0:
            raise BusConfigError(f"CAN trace {p}: the rotation size must be > 0, got {max_bytes}")
        if p.suffix.lower() not in ROTATING_SUFFIXES:
            raise BusConfigError(
                f"CAN trace {p}: python-can cannot rotate {p.suffix!r} files (use one of "
                f"{', '.join(ROTATING_SUFFIXES)})")
    if not p.parent.exists():
        raise BusConfigError(f"CAN trace {p}: directory {p.parent} does not exist")
    return p


class _PartsLogger(can.SizedRotatingLogger):
    """:class:`can.SizedRotatingLogger` whose parts are FILE, <stem>.001<suffix>, ...

    python-can's own rollover renames the full file to a time-stamped name and starts FILE
    again, so the newest part would carry the plain name; here the first part keeps it and
    the next ones are numbered in order, as the ``.rrd`` rotation does.
    """

    def __init__(self, path: Path, max_bytes: int) -> None:
        super().__init__(base_filename=path, max_bytes=max_bytes)
        self.files: list[Path] = [Path(self.base_filename)]

    def do_rollover(self) -> None:
        self.writer.stop()
        first = self.files[0]
        nxt = first.with_name(f"{first.stem}.{len(self.files):03d}{first.suffix}")
        self.files.append(nxt)
        self._writer = self._get_new_writer(nxt)


class TracingBus(can.BusABC):
    """A bus wrapper that records every frame sent and received to a trace file.

    Parameters
    ----------
    bus : can.BusABC
        The bus to wrap; it is shut down with this one.
    path : str or Path
        Trace file; the suffix picks the python-can writer.
    max_bytes : int, optional
        Rotate at about this many bytes (see the module docstring); ``None``: one file.
    max_queued : int
        Frames waiting for the writer at most; more are dropped and counted.
    writer : can.Listener, optional
        Write to this instead of opening ``path`` (tests inject a stalled writer).
    drain_timeout_s : float
        How long :meth:`shutdown` waits for the writer to finish the queue.
    wait_when_full : bool
        When the queue is full, wait for the writer (at most ``drain_timeout_s`` per frame)
        instead of dropping: for a bus without a deadline (a lockstep drive runs faster than
        the writer and would otherwise lose frames). A real-time bus must not wait.
    """

    def __init__(
        self,
        bus: can.BusABC,
        path: str | Path,
        *,
        max_bytes: int | None = None,
        max_queued: int = DEFAULT_MAX_QUEUED,
        writer: can.Listener | None = None,
        drain_timeout_s: float = 10.0,
        wait_when_full: bool = False,
        **kwargs: Any,
    ) -> None:
        if max_queued < 1:
            raise BusConfigError(f"CAN trace: max_queued must be >= 1, got {max_queued}")
        self._bus = bus
        self._path = Path(path)
        self._parts: _PartsLogger | None = None
        if writer is None:
            try:
                if max_bytes is None:
                    writer = can.Logger(str(self._path))
                else:
                    check_trace_path(self._path, max_bytes=max_bytes)
                    writer = self._parts = _PartsLogger(self._path, int(max_bytes))
            except (ValueError, OSError, BusConfigError) as err:
                raise BusError(f"cannot write CAN trace {self._path}: {err}") from err
        self._writer: can.Listener = writer
        self._max_queued = int(max_queued)
        self._drain_timeout_s = drain_timeout_s
        self._wait_when_full = wait_when_full
        # The bound: frames put (_queued, under the lock: several threads send or receive)
        # minus frames the writer thread has taken (_taken, written by that thread only).
        self._lock = threading.Lock()
        self._queued = 0
        self._taken = 0
        self._dropped_full = 0
        self._lost = 0  # taken after a write error, or left behind by a stalled writer
        #: Frames in the trace files.
        self.frames_written = 0
        #: What stopped the trace (a write error), or None.
        self.error: str | None = None
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="can-trace", daemon=True)
        self._thread.start()
        self._closed = False
        self.channel_info = f"trace({getattr(bus, 'channel_info', '?')}) -> {self._path}"
        super().__init__(channel=str(getattr(bus, "channel", "trace")), **kwargs)

    # ------------------------------------------------------------------ what was recorded
    @property
    def wrapped(self) -> can.BusABC:
        """The bus this one records (a caller that must know what is underneath: a lockstep
        bus makes its frames on demand)."""
        return self._bus

    @property
    def frames_dropped(self) -> int:
        """Frames not in the trace: the queue was full, or the writer had failed."""
        return self._dropped_full + self._lost

    @property
    def files(self) -> list[Path]:
        """The trace files, in order (several when rotating)."""
        return list(self._parts.files) if self._parts is not None else [self._path]

    def report(self) -> dict[str, Any]:
        """The run summary's fields: ``trace_files``, ``trace_frames_written``,
        ``trace_frames_dropped`` and, after a write error, ``trace_error``."""
        out: dict[str, Any] = {
            "trace_files": [str(p) for p in self.files],
            "trace_frames_written": self.frames_written,
            "trace_frames_dropped": self.frames_dropped,
        }
        if self.error is not None:
            out["trace_error"] = self.error
        return out

    # ------------------------------------------------------------------ the bus
    def _record(self, msg: can.Message) -> None:
        if self._wait_when_full and self._queued - self._taken >= self._max_queued:
            deadline = time.monotonic() + self._drain_timeout_s
            while (self._queued - self._taken >= self._max_queued and self._thread.is_alive()
                   and self.error is None and time.monotonic() < deadline):
                time.sleep(0.001)  # lockstep only: no deadline to keep
        with self._lock:
            if self._queued - self._taken >= self._max_queued:
                self._dropped_full += 1
                return
            self._queued += 1
        self._queue.put(msg)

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
        self._record(copy)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._record(msg)
        return msg, False

    # ------------------------------------------------------------------ the writer thread
    def _drain(self) -> None:
        writer = self._writer
        try:
            while True:
                item = self._queue.get()
                if item is _STOP:
                    return
                self._taken += 1
                if self.error is not None:
                    self._lost += 1
                    continue
                assert isinstance(item, can.Message)
                try:
                    writer.on_message_received(item)
                except Exception as err:  # disk full, I/O error, a failed rollover
                    self._lost += 1
                    self.error = f"writing {self.files[-1]}: {err}"
                    self._stop_writer()  # what was written stays readable
                    continue
                self.frames_written += 1
        finally:
            if self.error is None:
                self._stop_writer()

    def _stop_writer(self) -> None:
        try:
            self._writer.stop()
        except Exception as err:  # reported, never raised into the run
            if self.error is None:
                self.error = f"closing {self.files[-1]}: {err}"

    def shutdown(self) -> None:
        """Drain the queue into the file, close it, then shut the wrapped bus down."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join(timeout=self._drain_timeout_s)
        if self._thread.is_alive():
            left = self._queued - self._taken
            self._lost += left
            self.error = (f"the trace writer did not finish within {self._drain_timeout_s:g} s; "
                          f"{left} queued frames not written")
        try:
            self._bus.shutdown()
        finally:
            super().shutdown()
