"""Per-run telemetry recorder: an O(1) append on the control thread, Rerun off it.

The control loop calls :meth:`Telemetry.record` once per period. That call only writes
the period's values into preallocated column buffers (one list per entity path);
when a buffer is full (``batch_size`` rows) or ``flush_interval_s`` of control time has
passed, it is handed to a background thread through a ``deque`` and a spare buffer takes
its place. The background thread sends each column with ``RecordingStream.send_columns``
on two timelines, control time in seconds (``time``, a duration) and the period index
(``period``, a sequence), then recycles the buffer. Rerun is never called on the control
thread: ``rr.log`` of one scalar costs ~34 µs median with ms outliers, ``send_columns``
~0.3 µs per sample in batches of 500 (docs/architecture.md#telemetry).

A key absent from a period's row (the loop decimates its auxiliary signals, see
:mod:`hil.realtime.period_log`) or whose value is NaN writes no sample: a column's chunk holds
only the rows where it has a value.

Memory is bounded: beyond the spares, at most :data:`MAX_EXTRA_BUFFERS` more buffers are
allocated; past that the rows of the batch being filled are dropped and counted
(:attr:`TelemetryStats.rows_dropped`). Write failures are loud (docs/telemetry.md): a file
sink is flushed and checked after every batch (complete frames, free-space reserve, rotation);
a failed write stops the recording, keeps the file readable, counts the later rows as dropped
and sets :attr:`TelemetryStats.write_error`; the servo goes on, the run exits 1.

Threading contract: one producer thread calls :meth:`record`, :meth:`record_row` and
:meth:`log_event`; :meth:`close` may be called from that thread, a ``finally``, an
``atexit`` hook or a signal handler, any number of times.
"""

from __future__ import annotations

import atexit
import collections
import math
import sys
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr

from hil.telemetry import paths
from hil.telemetry.blueprint import series_lines
from hil.telemetry.buffers import Batch as _Batch
from hil.telemetry.buffers import TelemetryStats, send_events, send_static
from hil.telemetry.buffers import deprioritise_this_thread as _deprioritise_this_thread
from hil.telemetry.config_text import to_toml
from hil.telemetry.errors import TelemetryConfigError, TelemetryError
from hil.telemetry.sinks import TelemetrySink

__all__ = ["EVENT_LEVELS", "Telemetry", "TelemetryStats"]

#: Levels accepted by :meth:`Telemetry.log_event` (Rerun ``TextLogLevel`` names).
EVENT_LEVELS = ("CRITICAL", "ERROR", "WARN", "INFO", "DEBUG", "TRACE")

_SPARE_BUFFERS = 3
#: Buffers allocated beyond the spares when the background thread falls behind, at most.
MAX_EXTRA_BUFFERS = 8
#: Bound on the flush that checks each batch reached a file sink.
_WRITE_TIMEOUT_S = 10.0
#: How often the flusher looks for sealed batches and events. The producer never signals
#: it: ``Event.set`` takes a non-reentrant lock, and ``close()`` from a signal handler that
#: interrupted it would deadlock. Plain attribute stores and deque appends cannot.
_POLL_S = 0.02

#: The flusher sleeps this long between its Rerun calls (each holds the GIL for ~30-40 µs
#: per 500-row column). ``sleep(0)`` releases the GIL but can take it back before a
#: waiting control thread has been scheduled, which then waits up to the switch interval
#: (5 ms by default); a real sleep leaves the GIL to it. In an interleaved A/B run this
#: cut the added wake-latency p99 from ~330 to ~180 µs (tools/bench_telemetry.py --ab).
_YIELD_S = 50e-6


class Telemetry:
    """Recorder of one run's telemetry into a Rerun recording (one ``RecordingStream``).

    Parameters
    ----------
    sink : TelemetrySink
        Where the recording goes (:class:`~hil.telemetry.sinks.RrdSink`,
        :class:`~hil.telemetry.sinks.WebViewerSink`, ...). Opened here.
    recording_name : str
        Name shown in the viewer's recording list.
    n : int
        Sub-period inputs per period (stored as a recording property).
    period_s : float
        Control period T in seconds (stored as a recording property).
    application_id : str
        Rerun application id (the viewer keeps one blueprint per application id).
    batch_size : int
        Rows per buffer handed to the background thread (500 = 1 s at T = 2 ms).
    config : Mapping or str or None
        The resolved run configuration, stored as a static TOML ``TextDocument`` at
        ``config`` (a mapping is rendered with :func:`~hil.telemetry.config_text.to_toml`).
    columns : sequence of str or None
        The scalar entity paths, in order. ``None``: the keys of the first
        :meth:`record` call. Fixed afterwards.
    flush_interval_s : float or None
        Also hand a partly filled buffer over once this much control time has passed
        since its first row, so a live viewer lags by at most about this much.
    recording_id : str or None
        Rerun recording id; a fresh UUID by default (so runs never merge).
    blueprint : bool
        Send :func:`~hil.telemetry.blueprint.servo_blueprint` with the recording.
    wait_when_full : bool
        When the bounded buffer pool is exhausted, wait for the background thread instead
        of dropping rows: for producers without a deadline (a lockstep run, ``hil sim``).

    Raises
    ------
    TelemetryError
        If the sink cannot be opened or an argument is invalid.
    """

    def __init__(
        self,
        sink: TelemetrySink,
        *,
        recording_name: str,
        n: int,
        period_s: float,
        application_id: str = "hil",
        batch_size: int = 500,
        config: Mapping[str, Any] | str | None = None,
        columns: Sequence[str] | None = None,
        flush_interval_s: float | None = 1.0,
        recording_id: str | None = None,
        blueprint: bool = True,
        wait_when_full: bool = False,
    ) -> None:
        if batch_size < 1:
            raise TelemetryConfigError(f"batch_size must be >= 1, got {batch_size}")
        if n < 1:
            raise TelemetryConfigError(f"n must be >= 1, got {n}")
        if not period_s > 0.0:
            raise TelemetryConfigError(f"period_s must be > 0, got {period_s}")
        self.sink = sink
        self.recording_name = recording_name
        self.n = n
        self.period_s = float(period_s)
        self.batch_size = batch_size
        self.flush_interval_s = math.inf if flush_interval_s is None else float(flush_interval_s)

        # Producer-side state (control thread).
        self._closed = False
        self._columns: tuple[str, ...] | None = None
        self._batch: _Batch | None = None
        self._rows_recorded = 0
        self._events_recorded = 0
        self._unknown_keys = 0
        self._unknown_seen: set[str] = set()
        self._rows_after_close = 0
        self._buffers_allocated = 0

        # Hand-over (deque append/popleft are atomic).
        # _queue holds every batch given to the producer, oldest first, the one being
        # filled last; the flusher takes sealed ones from the left. Sealing is one
        # attribute store, so close() from a signal handler can never send a batch twice
        # or lose one, whatever bytecode of record() it interrupted.
        self._queue: collections.deque[_Batch] = collections.deque()
        self._free: collections.deque[_Batch] = collections.deque()
        self._events: collections.deque[tuple[int, float, str, str]] = collections.deque()
        self._stop_requested = False
        self._flusher_ready = threading.Event()  # set once the flusher has reniced itself

        # Consumer-side counters (background thread only).
        self._rows_written = 0
        self._samples_written = 0
        self._batches_sent = 0
        self._events_written = 0
        self._send_errors = 0
        self._last_error = ""
        self._max_pending = 0
        self._styled: set[str] = set()
        self._rows_dropped = 0
        self._write_error = ""
        self._stream_stuck = False  # a failed file write left Rerun's writer unusable
        self._last_period = -1
        self._config_text = None if config is None else (
            config if isinstance(config, str) else to_toml(config))
        self._send_blueprint = blueprint
        self._wait_when_full = wait_when_full

        self._rec = rr.RecordingStream(
            application_id, recording_id=recording_id or uuid.uuid4().hex
        )
        try:
            rerun_sinks = sink.open()
            self._rec.set_sinks(*rerun_sinks)
            self._send_static()
            written = getattr(sink, "written", None)
            if written is not None:  # the file's start is known good: a failure keeps it
                self._rec.flush(timeout_sec=_WRITE_TIMEOUT_S)
                written()
        except TelemetryError:
            self._rec.disconnect()
            raise
        except Exception as err:
            self._rec.disconnect()
            raise TelemetryError(
                f"could not open telemetry sink {sink.description}: {err}") from err
        if columns is not None:
            self._fix_columns(columns)

        self._thread = threading.Thread(
            target=self._run, name=f"telemetry-{recording_name}", daemon=True
        )
        self._thread.start()
        atexit.register(self.close)

    def _send_static(self, *, rotated: bool = False) -> None:
        """What every file of the recording starts with: name, properties, config (and in the
        first file the blueprint: Rerun 0.41 keeps about 1.4 MB per blueprint sent, which
        would grow with every rotated file)."""
        send_static(self._rec, self.recording_name, self._config_text,
                    {"n": self.n, "period_s": self.period_s, "batch_size": self.batch_size},
                    blueprint=self._send_blueprint and not rotated)

    # ------------------------------------------------------------------ hot path

    def record(self, period: int, time_s: float, values: Mapping[str, float]) -> None:
        """Record one period's values (the per-period hot-path call; never calls Rerun).

        Parameters
        ----------
        period : int
            Period index i (the ``period`` timeline).
        time_s : float
            Control time of the period in seconds (the ``time`` timeline), normally ``i T``.
        values : Mapping[str, float]
            Entity path -> value. Columns missing in this period are NaN (a gap in the
            plot); keys that are not columns are ignored and counted.
        """
        if self._closed:
            self._rows_after_close += 1
            return
        batch = self._batch
        if batch is None:
            self._fix_columns(tuple(values))
            batch = self._batch
            assert batch is not None
        r = batch.rows
        if r == 0:
            batch.t0_s = time_s
        batch.period[r] = period
        batch.time_s[r] = time_s
        by_key = batch.by_key
        try:
            for key, value in values.items():
                by_key[key][r] = value
        except KeyError:
            self._record_slow(batch, r, values)
        batch.rows = r + 1
        self._rows_recorded += 1
        if r + 1 == batch.capacity or time_s - batch.t0_s >= self.flush_interval_s:
            self._hand_off(batch)

    def record_row(self, period: int, time_s: float, row: Sequence[float]) -> None:
        """Record one period's values given in :attr:`columns` order (no key look-ups).

        Raises
        ------
        TelemetryError
            If the columns are not known yet (give ``columns=`` or call :meth:`record` first)
            or ``row`` does not have one value per column.
        """
        if self._closed:
            self._rows_after_close += 1
            return
        batch = self._batch
        if batch is None:
            raise TelemetryError("record_row needs the columns: pass columns= or call record()")
        r = batch.rows
        if r == 0:
            batch.t0_s = time_s
        batch.period[r] = period
        batch.time_s[r] = time_s
        cols = batch.cols
        if len(row) != len(cols):
            raise TelemetryError(f"record_row: expected {len(cols)} values, got {len(row)}")
        for col, value in zip(cols, row, strict=True):
            col[r] = value
        batch.rows = r + 1
        self._rows_recorded += 1
        if r + 1 == batch.capacity or time_s - batch.t0_s >= self.flush_interval_s:
            self._hand_off(batch)

    def log_event(self, period: int, time_s: float, text: str, level: str = "INFO") -> None:
        """Record a fault, warning or note (a ``TextLog`` at ``events``); never calls Rerun.

        Parameters
        ----------
        period, time_s : int, float
            When it happened (both timelines).
        text : str
            The message.
        level : str
            One of :data:`EVENT_LEVELS` (case-insensitive; ``WARNING`` means ``WARN``).
        """
        if self._closed:
            return
        lvl = level.upper()
        if lvl == "WARNING":
            lvl = "WARN"
        if lvl not in EVENT_LEVELS:
            lvl = "INFO"
        self._events.append((int(period), float(time_s), str(text), lvl))
        self._events_recorded += 1

    def _record_slow(self, batch: _Batch, r: int, values: Mapping[str, float]) -> None:
        by_key = batch.by_key
        for key, value in values.items():
            column = by_key.get(key)
            if column is None:
                self._unknown_keys += 1
                if key not in self._unknown_seen:
                    self._unknown_seen.add(key)
                    self.log_event(
                        int(batch.period[r]),
                        float(batch.time_s[r]),
                        f"telemetry: key {key!r} is not a column; ignored",
                        "WARN",
                    )
            else:
                column[r] = value

    def _fix_columns(self, columns: Sequence[str]) -> None:
        cols = tuple(str(c) for c in columns)
        if not cols:
            raise TelemetryError("telemetry needs at least one column")
        if len(set(cols)) != len(cols):
            raise TelemetryError(f"duplicate telemetry columns in {cols}")
        reserved = {paths.EVENTS, paths.CONFIG}
        if reserved & set(cols):
            raise TelemetryError(f"columns may not use the reserved paths {sorted(reserved)}")
        self._columns = cols
        self._batch = _Batch(cols, self.batch_size)
        self._queue.append(self._batch)
        for _ in range(_SPARE_BUFFERS):
            self._free.append(_Batch(cols, self.batch_size))

    def fix_columns(self, columns: Sequence[str]) -> None:
        """Fix the columns (and allocate the buffers) now, if they are not fixed yet.

        The loop calls this before the drive is enabled, so the first :meth:`record` of a
        run allocates nothing.
        """
        if self._columns is None:
            self._fix_columns(columns)

    def _hand_off(self, batch: _Batch) -> None:
        if not self._free and self._wait_when_full and self._buffers_allocated >= MAX_EXTRA_BUFFERS:
            deadline = time.monotonic() + 60.0
            while not self._free and self._thread.is_alive() and time.monotonic() < deadline:
                time.sleep(0.001)
        try:
            fresh = self._free.popleft()
        except IndexError:  # background thread behind: grow, within a bound
            if self._buffers_allocated >= MAX_EXTRA_BUFFERS:
                self._rows_dropped += batch.rows  # still ours (not sealed): reuse it
                batch.reset()
                return
            assert self._columns is not None
            fresh = _Batch(self._columns, self.batch_size)
            self._buffers_allocated += 1
        batch.sealed = True
        self._queue.append(fresh)
        self._batch = fresh

    # ------------------------------------------------------------ background

    def _run(self) -> None:
        _deprioritise_this_thread()
        self._flusher_ready.set()
        while True:
            # Read before draining: close() seals the last batch before requesting the stop.
            stopping = self._stop_requested
            self._drain()
            if stopping:
                return
            time.sleep(_POLL_S)

    def _drain(self) -> None:
        queue = self._queue
        self._max_pending = max(self._max_pending, len(queue) - 1)
        while queue and queue[0].sealed:
            batch = queue.popleft()
            if batch.rows:
                self._send_batch(batch)
            batch.reset()
            self._free.append(batch)
        if self._events:
            self._send_events()

    def _send_batch(self, batch: _Batch) -> None:
        rows = batch.rows
        assert self._columns is not None
        if not self._write_error:
            self._rotate_if_due()
        if self._write_error:
            self._rows_dropped += rows
            return
        try:
            times = np.array(batch.time_s[:rows], dtype=np.float64)
            periods = np.array(batch.period[:rows], dtype=np.int64)
            indexes = [
                rr.TimeColumn(paths.TIME_TIMELINE, duration=times),
                rr.TimeColumn(paths.PERIOD_TIMELINE, sequence=periods),
            ]
        except Exception as err:  # counted, the run goes on
            self._send_errors += 1
            self._last_error = repr(err)
            return
        written = 0
        for j, path in enumerate(self._columns):
            try:
                if path not in self._styled:
                    self._styled.add(path)
                    self._rec.log(path, series_lines(path), static=True)
                try:
                    scalars = np.fromiter(batch.cols[j], dtype=np.float64, count=rows)
                except (TypeError, ValueError):  # None -> NaN; a bad value still raises
                    scalars = np.array(batch.cols[j][:rows], dtype=np.float64)
                present = ~np.isnan(scalars)
                written += 1
                if not present.any():
                    continue  # no value of this column in the batch: no chunk
                index = indexes
                if not present.all():
                    index = [rr.TimeColumn(paths.TIME_TIMELINE, duration=times[present]),
                             rr.TimeColumn(paths.PERIOD_TIMELINE, sequence=periods[present])]
                    scalars = scalars[present]
                time.sleep(_YIELD_S)
                self._rec.send_columns(
                    path,
                    indexes=index,
                    columns=rr.Scalars.columns(scalars=scalars),
                    strict=True,
                )
            except Exception as err:  # counted, the run goes on
                self._send_errors += 1
                self._last_error = repr(err)
            time.sleep(_YIELD_S)
        if self._check_written(int(periods[-1])):
            if written == len(self._columns):
                self._rows_written += rows
            self._samples_written += written * rows
            self._batches_sent += 1
        else:
            self._rows_dropped += rows

    def _check_written(self, last_period: int) -> bool:
        """After a batch: flush it to a file sink and check it got there (frames, reserve).

        Returns whether the batch is known written (always true for sinks without a file).
        """
        sink: Any = self.sink
        check = getattr(sink, "written", None)
        if check is None:
            return True
        try:
            self._rec.flush(timeout_sec=_WRITE_TIMEOUT_S)
        except Exception as err:  # Rerun's file writer failed (ENOSPC, EIO) or hung
            self._stream_stuck = True
            recovered = sink.recover()
            self._fail(f"{err}; the file holds at least periods up to {self._last_period}"
                       + (f" ({recovered})" if recovered else ""))
            return False
        try:
            problem = check()
        except OSError as err:  # the sink's own look at the file failed
            problem = f"{err.strerror or err}"
        self._last_period = last_period
        if problem:
            self._fail(f"{problem}; stopped at period {last_period}, the file is complete")
            self._rec.disconnect()  # finalised while the reserve leaves room for its footer
            return True
        return True

    def _rotate_if_due(self) -> None:
        """Before a batch: start the next file if the current one is full (so none is empty)."""
        sink: Any = self.sink
        due = getattr(sink, "should_rotate", None)
        if due is None or not due():
            return
        finished = getattr(sink, "current", None)
        self._rec.set_sinks(*sink.rotate())  # finalises the finished file
        self._styled.clear()
        self._send_static(rotated=True)
        problem = sink.verify(finished) if finished is not None else None
        if problem:
            self._fail(problem)

    def _fail(self, message: str) -> None:
        self._write_error = message
        print(f"telemetry: writing {self.sink.description} failed: {message}; nothing more "
              "is recorded, the run will exit 1", file=sys.stderr, flush=True)

    def _send_events(self) -> None:
        events: list[tuple[int, float, str, str]] = []
        while self._events:
            events.append(self._events.popleft())
        try:
            send_events(self._rec, events)
            self._events_written += len(events)
        except Exception as err:  # counted, the run goes on
            self._send_errors += 1
            self._last_error = repr(err)

    # ----------------------------------------------------------------- public

    @property
    def columns(self) -> tuple[str, ...]:
        """The scalar entity paths, in ``record_row`` order (empty until fixed)."""
        return self._columns or ()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def description(self) -> str:
        """Where the data went (for the run summary)."""
        return self.sink.description

    @property
    def recording(self) -> rr.RecordingStream:
        """The underlying stream (for tests and one-off static logging; not thread-confined)."""
        return self._rec

    def stats(self) -> TelemetryStats:
        """A snapshot of the counters (final after :meth:`close`)."""
        ncols = len(self._columns or ())
        return TelemetryStats(
            columns=ncols,
            rows_recorded=self._rows_recorded,
            rows_written=self._rows_written,
            samples_recorded=self._rows_recorded * ncols,
            samples_written=self._samples_written,
            batches_sent=self._batches_sent,
            buffers_allocated=self._buffers_allocated,
            max_pending_batches=self._max_pending,
            events_recorded=self._events_recorded,
            events_written=self._events_written,
            unknown_keys=self._unknown_keys,
            rows_after_close=self._rows_after_close,
            send_errors=self._send_errors,
            last_error=self._last_error,
            rows_dropped=self._rows_dropped,
            write_error=self._write_error,
            files=tuple(str(f) for f in getattr(self.sink, "files", ())),
        )

    def raise_if_failed(self) -> None:
        """Raise :class:`TelemetryError` if a write failure stopped the recording."""
        if self._write_error:
            raise TelemetryError(f"telemetry to {self.sink.description} failed: "
                                 f"{self._write_error}")

    def close(self, timeout_s: float = 30.0) -> TelemetryStats:
        """Flush everything and finalise the sink (the ``.rrd`` is complete on return).

        Idempotent and safe from ``finally``, ``atexit`` and signal handlers: a second or
        re-entrant call returns at once. Every wait is bounded by ``timeout_s``.

        Returns
        -------
        TelemetryStats
            The final counters; ``rows_written == rows_recorded`` unless ``send_errors``.
        """
        if self._closed:
            return self.stats()
        self._closed = True
        if self._batch is not None:
            self._batch.sealed = True
        self._stop_requested = True
        deadline = time.monotonic() + timeout_s
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._send_errors += 1
            self._last_error = f"background flush did not finish within {timeout_s:g} s"
        if self._stream_stuck:
            # Rerun's file writer died mid-write: its flush, disconnect and even its atexit
            # shutdown would block for ever. The file was cut back to what is known good.
            atexit.unregister(rr.rerun_shutdown)
            self.sink.close()
            atexit.unregister(self.close)
            return self.stats()
        try:
            self._rec.flush(timeout_sec=max(0.0, deadline - time.monotonic()))
        except Exception as err:  # still disconnect, still report
            self._send_errors += 1
            self._last_error = repr(err)
        try:
            self._rec.disconnect()  # finalises file sinks: footer written, file closed
            verify = getattr(self.sink, "verify", None)
            problem = verify() if verify is not None else None
            if problem and not self._write_error:  # the writer failed after the last check
                self._fail(problem)
        finally:
            self.sink.close()
            atexit.unregister(self.close)
        return self.stats()

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
