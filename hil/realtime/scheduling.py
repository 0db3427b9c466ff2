"""Real-time process helpers: CPU pinning, garbage-collector freeze, deadline waits, stop signals.

These are the knobs researchers know from real-time targets. None of them is required for
correctness; all of them are reported in the run's timing data so their effect is visible.

Notes (``docs/architecture.md#real-time-options``): ``time.sleep`` to a deadline wakes late by
a scheduler tick or more; sleeping to shortly before the deadline and then spinning wakes on
time, at the price of a busy core (``tools/bench_loop.py --busy-poll`` prints the wake-up
lateness of both on the machine it runs on). Spinning under a real-time scheduling class is
throttled by the kernel (stalls of tens of ms), so :func:`wait_until` refuses to spin when the
process runs under ``SCHED_FIFO``/``SCHED_RR``.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import time
from collections.abc import Callable, Iterator
from types import FrameType

import numpy as np
from numpy.typing import NDArray

from drivers.errors import ParameterError

__all__ = [
    "StopFlag",
    "current_realtime_priority",
    "gc_frozen",
    "percentiles_us",
    "pin_to_cpu",
    "realtime_priority_active",
    "realtime_thread",
    "wait_until",
]


def pin_to_cpu(cpu: int) -> None:
    """Pin the calling process to one CPU.

    Raises
    ------
    ParameterError
        If ``cpu`` is not one of the CPUs this process may run on.
    """
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        raise ParameterError(f"cpu {cpu} is not available (allowed: {sorted(allowed)})")
    os.sched_setaffinity(0, {cpu})


def current_realtime_priority() -> int:
    """The calling thread's real-time priority (FIFO or RR), 0 under normal scheduling."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            return int(os.sched_getparam(0).sched_priority)
    except (OSError, AttributeError):  # pragma: no cover - platform without the calls
        pass
    return 0


def realtime_priority_active() -> bool:
    """Whether this process runs under a real-time scheduling class (FIFO or RR)."""
    try:
        policy = os.sched_getscheduler(0)
    except OSError:  # pragma: no cover - platform without the call
        return False
    return policy in (os.SCHED_FIFO, os.SCHED_RR)


@contextlib.contextmanager
def realtime_thread(priority: int) -> Iterator[bool]:
    """Run the calling thread under ``SCHED_FIFO`` ``priority`` for the block, as ``chrt -f``
    would run a controller; yields whether the system allowed it (0: unchanged, False).

    The previous policy is restored on exit. Only this thread changes (pid 0 is the calling
    thread on Linux), so threads started inside the block inherit the priority.
    """
    if priority <= 0:
        yield False
        return
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        # Already real-time at least this high (``chrt -f 50``): never lower it.
        keep = old[0] in (os.SCHED_FIFO, os.SCHED_RR) and old[1] >= priority
        if not keep:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        yield False
        return
    if keep:
        yield True
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, old[0], os.sched_param(old[1]))


@contextlib.contextmanager
def gc_frozen(enabled: bool = True) -> Iterator[None]:
    """Disable the cyclic garbage collector for the duration of a run.

    Everything allocated before the run is moved to the permanent generation (``gc.freeze``)
    so a collection after the run does not walk it either. The previous state is restored on
    exit, whatever the exit path.
    """
    if not enabled:
        yield
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def wait_until(
    deadline_s: float,
    *,
    spin_s: float = 0.0,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> float:
    """Wait until ``clock() >= deadline_s``; return the lateness in seconds.

    Parameters
    ----------
    deadline_s : float
        Absolute deadline on ``clock``.
    spin_s : float
        Sleep until ``deadline_s - spin_s``, then busy-wait the rest. Ignored (no spin) under a
        real-time scheduling class, where spinning starves the kernel.
    clock, sleep : callable
        Injectable for tests.
    """
    if spin_s > 0.0 and realtime_priority_active():
        spin_s = 0.0
    remaining = deadline_s - spin_s - clock()
    if remaining > 0.0:
        sleep(remaining)
    if spin_s > 0.0:
        while clock() < deadline_s:
            pass
    return clock() - deadline_s


class StopFlag:
    """A stop request set by SIGINT/SIGTERM handlers and checked once per period.

    Use as a context manager in the main thread: the previous handlers are restored on exit.
    The flag records which signal asked to stop, so exit codes can tell Ctrl-C from SIGTERM.
    """

    def __init__(self) -> None:
        self.signal_number: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self.signal_number is not None

    def request(self, signal_number: int = signal.SIGINT) -> None:
        """Ask the loop to stop at the next period (what the signal handlers call)."""
        if self.signal_number is None:
            self.signal_number = signal_number

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        self.request(signum)

    def __enter__(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous.clear()


def percentiles_us(samples_s: NDArray[np.float64]) -> dict[str, float]:
    """Median, p99, p99.9 and max of a sample of durations, in microseconds.

    NaN entries (periods where the figure does not exist) are ignored.
    """
    finite = samples_s[np.isfinite(samples_s)]
    if finite.size == 0:
        return {"median_us": float("nan"), "p99_us": float("nan"),
                "p999_us": float("nan"), "max_us": float("nan")}
    us = finite * 1e6
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99.0)),
        "p999_us": float(np.percentile(us, 99.9)),
        "max_us": float(np.max(us)),
    }
