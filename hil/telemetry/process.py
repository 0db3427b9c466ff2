"""Telemetry recorded by a child process: the control process only stores rows in shared memory.

Why a process and not the recorder's background thread. In one process, every Rerun call
holds the GIL the control thread needs to read its Feedback: ``send_columns`` of a 500-row
column takes about 0.3 ms, and a probe thread sleeping 0.2 ms at a time overslept by up to
0.8 ms while 30 such calls ran. Measured with ``tools/bench_loop.py --host-rt-priority 10`` on
this project's 2-core VM (30 s runs over the pty, T = 2 ms): 0 host-late misses without
telemetry, 37 per 10,000 with the in-process recorder (the host's wake-up lateness p99.9 from
0.3 ms to 11 ms), 1.3 per 10,000 with this one. The control process of a
:class:`ProcessTelemetry` makes no Rerun call at all; the child process runs the ordinary
:class:`~hil.telemetry.recorder.Telemetry` (batches, rotation, write checks) on its own
interpreter and GIL.

The hand-over, per period, is a store of one row into a ring in shared memory (an anonymous
``memfd`` on Linux, an unlinked temporary file elsewhere), followed by a store of the row
count: no system call, no allocation, no lock. The child polls the ring every
:data:`POLL_S`. The ring holds :data:`RING_SECONDS` of periods; if the child falls that far
behind, rows are dropped and counted (``rows_dropped``), the control loop never waits.
Events (rare) go over the child's stdin as JSON lines on a non-blocking pipe (a full pipe drops
the event and counts it). The row count is published after the row's values; a reader on
another CPU sees the stores in that order on x86-64 (total store order), the platform this
project runs its real-time tests on.

Only file sinks (:class:`~hil.telemetry.sinks.RrdSink`) are recorded this way: a live viewer
sink starts and owns a viewer process that the run's caller keeps using afterwards, so it stays
in-process (:func:`supports`). What the child fails at is loud as in-process: a write failure
is printed at once by the child, ``stats().write_error`` says so, and the run exits 1; a child
that dies is itself a telemetry fault.

Protocol (stdin/stdout of ``python -m hil.telemetry.process``, one JSON object per line):
the parent sends the spec, the child answers ``{"ok": true}`` once the sink is open (or the
error); then ``{"columns": [...]}``, ``{"event": [period, time_s, text, level]}``, and
``{"close": true}``, answered with ``{"stats": {...}}`` when the file is complete.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import json
import math
import mmap
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from hil.telemetry.errors import TelemetryConfigError, TelemetryError

__all__ = ["MAX_COLUMNS", "POLL_S", "RING_SECONDS", "ProcessTelemetry", "supports"]

#: Columns a ring row has room for (the loop logs about 40).
MAX_COLUMNS = 256
#: How often the child looks at the ring, s.
POLL_S = 0.01
#: Control time the ring holds before rows are dropped, s.
RING_SECONDS = 10.0
#: Bound on the child's start (importing numpy and Rerun, opening the file), s.
START_TIMEOUT_S = 30.0

# Header words (int64) before the rows.
_H_WIDTH, _H_WRITTEN, _H_READ, _H_CHILD_ROWS, _H_CHILD_FAILED, _H_FILES = range(6)
_HEADER_WORDS = 8
#: Events are truncated to fit one atomic pipe write.
_EVENT_MAX_BYTES = 3800


def supports(sink: Any) -> bool:
    """Whether ``sink`` can be recorded by a child process (an :class:`RrdSink` whose free
    space is measured by the filesystem, not by an injected function)."""
    from hil.telemetry.sinks import RrdSink

    return type(sink) is RrdSink and not sink.free_bytes_injected


def _shared_file(size: int) -> int:
    """A file descriptor of ``size`` zero bytes that a child can map (never on disk by name)."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("hil-telemetry-ring", 0)
    else:  # pragma: no cover - non-Linux POSIX
        fd, name = tempfile.mkstemp(prefix="hil-telemetry-ring-")
        os.unlink(name)
    os.ftruncate(fd, size)
    return fd


class ProcessTelemetry:
    """The :class:`~hil.telemetry.recorder.Telemetry` interface the loop uses, recorded by a
    child process (see the module docstring).

    Parameters are those of :class:`~hil.telemetry.recorder.Telemetry`; ``sink`` must satisfy
    :func:`supports`. The child is started, and the sink opened, before this returns.

    Raises
    ------
    TelemetryError
        The sink cannot be opened, or the child did not start.
    """

    def __init__(
        self,
        sink: Any,
        *,
        recording_name: str,
        n: int,
        period_s: float,
        application_id: str = "hil",
        batch_size: int = 500,
        config: Mapping[str, Any] | str | None = None,
        flush_interval_s: float | None = 1.0,
        recording_id: str | None = None,
        blueprint: bool = True,
        ring_seconds: float = RING_SECONDS,
        group_axes: Sequence[str] | None = None,
    ) -> None:
        if not supports(sink):
            raise TelemetryConfigError(
                f"a telemetry process records .rrd files only, not {sink.description}")
        if not period_s > 0.0 or n < 1 or batch_size < 1:
            raise TelemetryConfigError("n, period_s and batch_size must be positive")
        if not ring_seconds > 0.0:
            raise TelemetryConfigError(f"ring_seconds must be > 0, got {ring_seconds}")
        from hil.telemetry.config_text import to_toml

        self.sink = sink
        self.recording_name = recording_name
        self.period_s = float(period_s)
        self._ring_rows = max(2 * batch_size, math.ceil(ring_seconds / period_s))
        size = 8 * (_HEADER_WORDS + self._ring_rows * (2 + MAX_COLUMNS))
        self._closed = False
        self._closing = False
        self._columns: tuple[str, ...] = ()
        self._index: dict[str, int] = {}
        self._width = 0
        self._written = 0
        self._rows_recorded = 0
        self._ring_dropped = 0
        self._rows_after_close = 0
        self._events_recorded = 0
        self._events_dropped = 0
        self._unknown_keys = 0
        self._unknown_seen: set[str] = set()
        self._final: Any = None
        self._child_error = ""
        try:
            fd = _shared_file(size)
        except OSError as err:
            raise TelemetryError(f"cannot allocate the telemetry ring ({size / 1e6:.0f} MB): "
                                 f"{err.strerror or err}") from err
        try:
            self._map = mmap.mmap(fd, size)
            spec = {
                "fd": fd, "size": size, "ring_rows": self._ring_rows,
                "path": str(sink.path), "max_bytes": sink.max_bytes,
                "reserve_bytes": sink.reserve_bytes,
                "recording_name": recording_name, "n": n, "period_s": self.period_s,
                "application_id": application_id, "batch_size": batch_size,
                "config_text": (config if isinstance(config, str) or config is None
                                else to_toml(config)),
                "flush_interval_s": flush_interval_s, "recording_id": recording_id,
                "blueprint": blueprint, "parent_pid": os.getpid(),
                # a group's recording (hil/multiaxis/realtime.py): its row-per-axis layout
                "group_axes": list(group_axes) if group_axes else None,
            }
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "hil.telemetry.process"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd,),
                process_group=0)  # a terminal's Ctrl-C is the parent's (it closes the child)
        finally:
            os.close(fd)  # the mapping and the child keep the memory
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._stdin: IO[bytes] = self._proc.stdin
        self._stdout: IO[bytes] = self._proc.stdout
        self._out_buf = b""
        self._header = memoryview(self._map).cast("q")[:_HEADER_WORDS]
        self._data = memoryview(self._map)[8 * _HEADER_WORDS:].cast("d")
        try:
            self._send_blocking(spec, START_TIMEOUT_S)
            reply = self._reply(START_TIMEOUT_S)
        except BaseException:  # a timeout, a dead child, or Ctrl-C while it starts
            self._kill()
            raise
        if not reply.get("ok"):
            self._kill()
            raise TelemetryError(str(reply.get("error", "telemetry process failed to start")))
        os.set_blocking(self._stdin.fileno(), False)
        atexit.register(self.close)

    # ------------------------------------------------------------------ set-up

    def fix_columns(self, columns: Sequence[str]) -> None:
        """Fix the columns (before the drive is enabled); later calls are ignored."""
        if self._columns:
            return
        cols = tuple(str(c) for c in columns)
        if not cols or len(set(cols)) != len(cols):
            raise TelemetryError(f"telemetry needs distinct columns, got {cols}")
        if len(cols) > MAX_COLUMNS:
            raise TelemetryError(f"at most {MAX_COLUMNS} telemetry columns, got {len(cols)}")
        self._columns = cols
        self._index = {c: j + 2 for j, c in enumerate(cols)}
        self._width = 2 + len(cols)
        self._nan_row = memoryview(bytearray(8 * self._width)).cast("d")
        for j in range(self._width):
            self._nan_row[j] = math.nan
        self._header[_H_WIDTH] = self._width
        os.set_blocking(self._stdin.fileno(), True)
        try:
            self._send_blocking({"columns": list(cols)}, START_TIMEOUT_S)
        finally:
            os.set_blocking(self._stdin.fileno(), False)

    # ------------------------------------------------------------------ hot path

    def record(self, period: int, time_s: float, values: Mapping[str, float]) -> None:
        """Store one period's values in the ring (no system call; a key that is not a
        column is ignored and counted, a column without a value is a gap)."""
        if self._closed:
            self._rows_after_close += 1
            return
        if not self._columns:
            self.fix_columns(tuple(values))
        self._rows_recorded += 1
        w = self._written
        if w - self._header[_H_READ] >= self._ring_rows:
            self._ring_dropped += 1  # the child is far behind: drop, never wait
            return
        width = self._width
        base = (w % self._ring_rows) * width
        data = self._data
        data[base:base + width] = self._nan_row
        data[base] = period
        data[base + 1] = time_s
        index = self._index
        for key, value in values.items():
            j = index.get(key)
            if j is None:
                self._unknown(period, time_s, key)
            else:
                data[base + j] = value
        self._written = w + 1
        self._header[_H_WRITTEN] = w + 1

    def _unknown(self, period: int, time_s: float, key: str) -> None:
        self._unknown_keys += 1
        if key not in self._unknown_seen:
            self._unknown_seen.add(key)
            self.log_event(period, time_s, f"telemetry: key {key!r} is not a column; ignored",
                           "WARN")

    def log_event(self, period: int, time_s: float, text: str, level: str = "INFO") -> None:
        """Send an event to the child (one non-blocking pipe write; a full pipe drops it)."""
        if self._closed:
            return
        self._events_recorded += 1
        body = str(text)[:1000]
        while True:  # one atomic pipe write: cut the text, never the line
            data = (json.dumps({"event": [int(period), float(time_s), body, str(level)]},
                               ensure_ascii=False) + "\n").encode()
            if len(data) <= _EVENT_MAX_BYTES:
                break
            body = body[: len(body) * 3 // 4]
        try:
            if os.write(self._stdin.fileno(), data) != len(data):  # pragma: no cover
                self._events_dropped += 1
        except (BlockingIOError, BrokenPipeError, OSError):
            self._events_dropped += 1

    # ------------------------------------------------------------------ pipes

    def _send_blocking(self, obj: Mapping[str, Any], timeout_s: float) -> None:
        data = (json.dumps(obj) + "\n").encode()
        fd = self._stdin.fileno()
        deadline = time.monotonic() + timeout_s
        view = memoryview(data)
        while view:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise TelemetryError("telemetry process does not read its input")
            _, ready, _ = select.select([], [fd], [], left)
            if not ready:
                continue
            try:
                view = view[os.write(fd, view):]
            except BlockingIOError:
                continue
            except OSError as err:
                raise TelemetryError(f"telemetry process is gone: {err}") from err

    def _reply(self, timeout_s: float) -> dict[str, Any]:
        """The child's next answer (a line that is not one of ours, e.g. a library's print,
        is skipped)."""
        fd = self._stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\n" not in self._out_buf:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise TelemetryError(
                        f"telemetry process did not answer within {timeout_s:g} s")
                ready, _, _ = select.select([fd], [], [], left)
                if not ready:
                    continue
                chunk = os.read(fd, 65536)
                if not chunk:
                    code = self._proc.poll()
                    raise TelemetryError(f"telemetry process exited (code {code})")
                self._out_buf += chunk
            line, self._out_buf = self._out_buf.split(b"\n", 1)
            try:
                reply = json.loads(line)
            except ValueError:
                continue
            if isinstance(reply, dict) and ("ok" in reply or "stats" in reply):
                return reply

    def _kill(self) -> None:
        with contextlib.suppress(OSError):
            self._proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(5.0)
        for f in (self._stdin, self._stdout):
            with contextlib.suppress(OSError):
                f.close()

    # ------------------------------------------------------------------ public

    @property
    def columns(self) -> tuple[str, ...]:
        return self._columns

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def description(self) -> str:
        return str(self.sink.description)

    @property
    def pid(self) -> int:
        """The child's process id."""
        return int(self._proc.pid)

    def stats(self) -> Any:
        """A snapshot of the counters (final after :meth:`close`)."""
        if self._final is not None:
            return self._final
        failed = bool(self._header[_H_CHILD_FAILED]) or self._proc.poll() is not None
        rows = int(self._header[_H_CHILD_ROWS])
        return self._stats({"rows_written": rows, "rows_recorded": self._written},
                           "writing failed (see the telemetry process's message)" if failed
                           else "")

    def _stats(self, child: Mapping[str, Any], write_error: str) -> Any:
        """The counters: this process's, and the child's (its final ones, or what the ring's
        header says). Rows published but never taken by the child count as dropped."""
        from hil.telemetry.buffers import TelemetryStats

        ncols = len(self._columns)
        written = int(child["rows_written"])
        return TelemetryStats(
            columns=ncols, rows_recorded=self._rows_recorded, rows_written=written,
            samples_recorded=self._rows_recorded * ncols,
            samples_written=int(child.get("samples_written", written * ncols)),
            batches_sent=int(child.get("batches_sent", 0)),
            buffers_allocated=int(child.get("buffers_allocated", 0)),
            max_pending_batches=int(child.get("max_pending_batches", 0)),
            events_recorded=self._events_recorded,
            events_written=int(child.get("events_written", 0)),
            unknown_keys=self._unknown_keys, rows_after_close=self._rows_after_close,
            send_errors=int(child.get("send_errors", 0)) + self._events_dropped,
            last_error=str(child.get("last_error", ""))
            or (f"{self._events_dropped} events dropped (pipe full)" if self._events_dropped
                else ""),
            rows_dropped=self._ring_dropped + int(child.get("rows_dropped", 0))
            + max(0, self._written - int(child["rows_recorded"])),
            write_error=write_error,
            files=tuple(child.get("files", ())) or self._files_so_far())

    def _files_so_far(self) -> tuple[str, ...]:
        """The files the child has started, named as the sink names them (known even when
        the child died before it could say)."""
        # The first file is open before the constructor returns.
        return tuple(str(self.sink.part(k)) for k in range(max(1, int(self._header[_H_FILES]))))

    def raise_if_failed(self) -> None:
        """Raise :class:`TelemetryError` if the recording failed."""
        problem = self.stats().write_error
        if problem:
            raise TelemetryError(f"telemetry to {self.description} failed: {problem}")

    def close(self, timeout_s: float = 30.0) -> Any:
        """Let the child write what the ring holds and finalise the file; the final counters.

        Idempotent and bounded by ``timeout_s``; safe from ``finally`` and ``atexit``.
        """
        if self._closed or self._closing:
            return self.stats()
        self._closing = True
        self._closed = True
        child: dict[str, Any] = {}
        problem = ""
        deadline = time.monotonic() + timeout_s
        try:
            os.set_blocking(self._stdin.fileno(), True)
            self._send_blocking({"close": True}, timeout_s)
            child = self._reply(max(0.0, deadline - time.monotonic())).get("stats", {})
            self._proc.wait(max(0.1, deadline - time.monotonic()))
        except (TelemetryError, OSError, ValueError, subprocess.TimeoutExpired) as err:
            problem = f"telemetry process: {err}"
        except BaseException:  # Ctrl-C while the child finishes: do not wait any longer
            self._kill()
            raise
        self._kill()
        if self._proc.returncode not in (0, None) and not problem and not child:
            problem = f"telemetry process exited with code {self._proc.returncode}"
        if not child:  # the child died or hung: what it wrote is what the header says
            rows = int(self._header[_H_CHILD_ROWS])
            child = {"rows_written": rows, "rows_recorded": rows}
        self._final = self._stats(child, str(child.get("write_error", "")) or problem)
        self.sink.files = [Path(f) for f in self._final.files]  # its description names them
        with contextlib.suppress(Exception):
            self._header.release()
            self._data.release()
            self._nan_row.release() if self._width else None
            self._map.close()
        atexit.unregister(self.close)
        return self._final

    def __enter__(self) -> ProcessTelemetry:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------- child


class _Child:
    """The recorder side: reads the ring and commands, drives an ordinary ``Telemetry``."""

    def __init__(self, spec: Mapping[str, Any]) -> None:
        from hil.telemetry.recorder import Telemetry
        from hil.telemetry.sinks import RrdSink

        self.map = mmap.mmap(int(spec["fd"]), int(spec["size"]))
        os.close(int(spec["fd"]))
        self.header = memoryview(self.map).cast("q")[:_HEADER_WORDS]
        self.ring_rows = int(spec["ring_rows"])
        self.parent_pid = int(spec["parent_pid"])
        self.sink = RrdSink(spec["path"], max_bytes=spec["max_bytes"],
                            reserve_bytes=int(spec["reserve_bytes"]))
        self.tel = Telemetry(
            self.sink, recording_name=spec["recording_name"], n=int(spec["n"]),
            period_s=float(spec["period_s"]), application_id=spec["application_id"],
            batch_size=int(spec["batch_size"]), config=spec["config_text"],
            flush_interval_s=spec["flush_interval_s"], recording_id=spec["recording_id"],
            blueprint=bool(spec["blueprint"]), wait_when_full=True)
        if spec.get("group_axes"):
            from hil.telemetry.blueprint import group_blueprint

            self.tel.recording.send_blueprint(group_blueprint(list(spec["group_axes"]), False),
                                              make_active=True, make_default=True)
        self.rows: Any = None

    def columns(self, cols: Sequence[str]) -> None:
        import numpy as np

        self.tel.fix_columns(cols)
        width = 2 + len(cols)
        self.rows = np.frombuffer(self.map, dtype=np.float64, offset=8 * _HEADER_WORDS,
                                  count=self.ring_rows * width).reshape(self.ring_rows, width)

    def drain(self) -> None:
        if self.rows is None:
            return
        header, rows, cap = self.header, self.rows, self.ring_rows
        r, w = header[_H_READ], header[_H_WRITTEN]
        record = self.tel.record_row
        while r < w:
            end = min(w, r + cap - r % cap)  # up to the ring's end
            block = rows[r % cap:r % cap + (end - r)].tolist()  # a copy: the slots are free
            header[_H_READ] = end
            for row in block:
                record(int(row[0]), row[1], row[2:])
            r = end
        st = self.tel.stats()
        header[_H_CHILD_ROWS] = st.rows_written
        header[_H_FILES] = len(st.files)
        if st.write_error:
            header[_H_CHILD_FAILED] = 1

    def parent_alive(self) -> bool:
        return os.getppid() == self.parent_pid


def _leave_the_control_cpu() -> None:
    """Normal scheduling on every CPU, before Rerun starts its threads (they inherit it).

    A child inherits its parent's policy and affinity: started from a controller under
    ``chrt -f`` or pinned with ``[timing] cpu``, the recorder and Rerun's threads would compete
    with the control thread at its own priority on its own CPU (a FIFO-10 thread on that CPU
    woke up to 21 ms late while a recorder at FIFO 10 wrote a backlog, 0.3 ms otherwise).
    """
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    with contextlib.suppress(OSError):
        os.nice(10)


def _child_main() -> int:
    _leave_the_control_cpu()
    # The terminal's Ctrl-C and a group SIGTERM are the parent's to handle: it closes this
    # recorder after torque-off, so the file gets every period it ran. (The child also has
    # its own process group, so a terminal's Ctrl-C does not reach it before this line.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # A file-size limit is a write error (EFBIG, reported and the file cut back), not death.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    out = sys.stdout.buffer
    fd_in = sys.stdin.fileno()

    def reply(obj: Mapping[str, Any]) -> None:
        out.write((json.dumps(obj) + "\n").encode())
        out.flush()

    buf = b""
    child: _Child | None = None
    eof = False
    orphaned = False  # the parent is gone: read what it sent before dying, then end
    while not eof:
        ready, _, _ = select.select([fd_in], [], [], 0.0 if orphaned else POLL_S)
        if ready:
            chunk = os.read(fd_in, 65536)
            eof = not chunk
            buf += chunk
        elif orphaned:  # nothing more in the pipe: every message the parent sent is read
            eof = True
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            msg = json.loads(line)
            if child is None:
                try:
                    child = _Child(msg)
                except Exception as err:
                    reply({"ok": False, "error": str(err)})
                    return 1
                reply({"ok": True})
            elif "columns" in msg:
                child.columns(msg["columns"])
            elif "event" in msg:
                p, t, text, level = msg["event"]
                child.tel.log_event(int(p), float(t), str(text), str(level))
            elif msg.get("close"):
                eof = True
                break
        if child is not None:
            child.drain()
            # A parent that died (killed mid-run) may have sent its columns and rows just
            # before: the pipe is read to its end before the last drain, never abandoned.
            orphaned = orphaned or not child.parent_alive()
    if child is None:
        return 1
    child.drain()
    stats = child.tel.close()
    with contextlib.suppress(OSError, ValueError):
        reply({"stats": dataclasses.asdict(stats)})
    return 0


if __name__ == "__main__":
    sys.exit(_child_main())
