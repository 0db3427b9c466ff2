"""A status line on stderr while a run starts and runs (``hil demo``, ``hil run``).

Stages are one line each (``stage("starting the drive emulator")``), so a slow start is
never silent; while the loop runs, a terminal gets one line rewritten twice a second with the
period, the time and the figures so far (read from :attr:`hil.realtime.loop.ControlLoop.result`,
which
is safe to read from another thread). Not a terminal (a pipe, CI, ``--json`` captured):
stages only, no rewritten line.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO

__all__ = ["StatusLine"]


class StatusLine:
    """Stage lines and a live line; use as a context manager around the run."""

    def __init__(self, period_s: float, num_periods: int | None, *,
                 stream: TextIO | None = None, interval_s: float = 0.5) -> None:
        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._period_s = period_s
        self._num = num_periods
        self._interval_s = interval_s
        self._loop: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._live_shown = False

    def stage(self, text: str) -> None:
        """One line: what the command is doing now, with the time since it started."""
        self._clear()
        print(f"[{time.monotonic() - self._t0:5.1f} s] {text}", file=self._stream, flush=True)

    def watch(self, loop: Any) -> None:
        """Show ``loop``'s progress (call from the runner's ``observe`` hook)."""
        self._loop = loop
        if self._tty and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="hil-status", daemon=True)
            self._thread.start()

    def line(self) -> str | None:
        """The live line for the loop's state now (None before the first period)."""
        loop = self._loop
        if loop is None:
            return None
        res = loop.result
        k = res.periods
        if k == 0:
            return None
        brief = res.summary_brief()
        rms = brief["rms_error_counts"]
        total = f" / {self._num}" if self._num else ""
        return (f"period {k}{total} ({k * self._period_s:.1f} s)  RMS "
                + (f"{rms:.1f}" if rms is not None else "-") + f" counts  misses "
                f"{brief['misses']}  lost {brief['lost_feedback_periods']}")

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            text = self.line()
            if text is not None:
                self._stream.write("\r\x1b[2K" + text)
                self._stream.flush()
                self._live_shown = True

    def _clear(self) -> None:
        if self._live_shown:
            self._stream.write("\r\x1b[2K")
            self._stream.flush()
            self._live_shown = False

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._clear()

    def __enter__(self) -> StatusLine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
