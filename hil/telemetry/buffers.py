"""Buffers and counters of :class:`hil.telemetry.Telemetry` (split from the recorder)."""

from __future__ import annotations

import math
import os
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import rerun as rr

from hil.telemetry import paths
from hil.telemetry.blueprint import servo_blueprint

__all__ = ["Batch", "TelemetryStats", "deprioritise_this_thread", "send_events", "send_static"]


@dataclass(frozen=True, slots=True)
class TelemetryStats:
    """Counters of one recorder (a snapshot; see :meth:`Telemetry.stats`).

    Attributes
    ----------
    columns : int
        Number of scalar entity paths per period.
    rows_recorded, rows_written : int
        Periods accepted by ``record``/``record_row`` and periods sent to Rerun.
    samples_recorded, samples_written : int
        The same in scalar samples (rows x columns).
    batches_sent : int
        Buffers sent by the background thread.
    buffers_allocated : int
        Buffers allocated beyond the initial pool because the background thread was behind.
    max_pending_batches : int
        Largest number of full buffers waiting for the background thread.
    events_recorded, events_written : int
        Events accepted by ``log_event`` and sent to Rerun.
    unknown_keys : int
        Values ignored because their key was not a column (columns are fixed).
    rows_after_close : int
        ``record`` calls after ``close`` (ignored).
    send_errors : int
        Rerun calls that raised in the background thread (their rows are not written).
    last_error : str
        Message of the last such error, or ``""``.
    rows_dropped : int
        Periods not written: after a write failure, or because the background thread was so
        far behind that the bounded buffer pool was exhausted.
    write_error : str
        The write failure that stopped the recording (disk full, I/O error), or ``""``. The
        files keep everything up to it and stay readable.
    files : tuple of str
        The files written (more than one with size-based rotation).
    """

    columns: int
    rows_recorded: int
    rows_written: int
    samples_recorded: int
    samples_written: int
    batches_sent: int
    buffers_allocated: int
    max_pending_batches: int
    events_recorded: int
    events_written: int
    unknown_keys: int
    rows_after_close: int
    send_errors: int
    last_error: str
    rows_dropped: int = 0
    write_error: str = ""
    files: tuple[str, ...] = ()


def deprioritise_this_thread() -> None:
    """Make the calling (flusher) thread yield the CPU to the control thread (Linux).

    A thread inherits its creator's policy: if the controller already runs under
    SCHED_FIFO/RR, the flusher would compete at real-time priority. Move it back to
    SCHED_OTHER and nice it by +10. Best effort: refused changes are ignored.
    """
    tid = threading.get_native_id()
    if hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_OTHER"):
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    if sys.platform.startswith("linux"):
        try:  # on Linux, setpriority(PRIO_PROCESS, tid) renices this thread only
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + 10))
        except OSError:
            pass


class Batch:
    """Column buffers for up to ``capacity`` periods (``cols[j]`` is column ``j``).

    Plain lists, not numpy arrays: a list store costs about half a numpy scalar store on
    the control thread (4 vs 8 µs per 28-value row with cold caches); the background
    thread converts each column to float64 once per batch.
    """

    __slots__ = (
        "by_key", "capacity", "cols", "nans", "period", "rows", "sealed", "t0_s", "time_s"
    )

    def __init__(self, columns: Sequence[str], capacity: int) -> None:
        self.capacity = capacity
        self.rows = 0
        self.sealed = False  # True: full (or closing), owned by the flusher from now on
        self.t0_s = 0.0
        self.period: list[int] = [0] * capacity
        self.time_s: list[float] = [0.0] * capacity
        self.nans: list[Any] = [math.nan] * capacity
        self.cols: list[list[Any]] = [list(self.nans) for _ in columns]
        self.by_key: dict[str, list[Any]] = dict(zip(columns, self.cols, strict=True))

    def reset(self) -> None:
        for col in self.cols:  # a key missing in a period is NaN, not a stale value
            col[:] = self.nans
        self.rows = 0
        self.sealed = False


def send_events(rec: rr.RecordingStream, events: Sequence[tuple[int, float, str, str]]) -> None:
    """Send ``(period, time_s, text, level)`` events as one ``TextLog`` column batch."""
    rec.send_columns(
        paths.EVENTS,
        indexes=[
            rr.TimeColumn(paths.TIME_TIMELINE, duration=[e[1] for e in events]),
            rr.TimeColumn(paths.PERIOD_TIMELINE, sequence=[e[0] for e in events]),
        ],
        columns=rr.TextLog.columns(text=[e[2] for e in events], level=[e[3] for e in events]),
        strict=True,
    )


def send_static(rec: rr.RecordingStream, name: str, config_text: str | None,
                properties: dict[str, Any], *, blueprint: bool) -> None:
    """The static start of every file of a recording: blueprint, name, properties, config."""
    if blueprint:
        rec.send_blueprint(servo_blueprint(), make_active=True, make_default=True)
    rec.send_recording_name(name)
    rec.send_property("hil", rr.AnyValues(**properties))
    if config_text is not None:
        rec.log(paths.CONFIG, rr.TextDocument(config_text, media_type=rr.MediaType.TEXT),
                static=True)
