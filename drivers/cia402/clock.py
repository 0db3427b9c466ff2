"""The host's sense of time for the CiA 402 driver: wall clock, or a lockstep link's.

In CANopen the host is the SYNC producer, so the driver itself paces the bus: before SYNC ``c``
it waits until ``t0 + c·T/n`` (:meth:`HostClock.sleep_until`) and every wait for a reply is a
bounded :meth:`HostClock.run_until`. :class:`RealtimeClock` does both on ``time.perf_counter``
(sleep, then spin the last ``spin_s``); the lockstep link of the emulator
(:class:`firmware_sim.cia402_lockstep.Cia402Lockstep`) implements the same protocol on simulated
time, where a wait advances the emulated drive instead of the wall clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["HostClock", "RealtimeClock", "SteppedClock"]


class HostClock(Protocol):
    """What :class:`drivers.cia402.client.Cia402Client` needs from a clock."""

    simulated: bool

    def now(self) -> float:
        """Time now, s."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at (not before) time ``t_s``."""
        ...

    def run_until(
        self, predicate: Callable[[], bool], timeout_s: float, cond: threading.Condition
    ) -> bool:
        """Wait until ``predicate()`` (re-checked when ``cond`` is notified) or the timeout."""
        ...


class RealtimeClock:
    """Wall clock (``time.perf_counter``); frames arrive on canopen's notifier thread.

    Parameters
    ----------
    spin_s : float
        :meth:`sleep_until` sleeps until this long before the instant, then spins.
    """

    simulated = False

    def __init__(self, spin_s: float = 150e-6) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        """``time.perf_counter()``."""
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        """Sleep, then spin to ``t_s`` (returns at once if it has passed)."""
        remaining = t_s - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t_s:
            pass

    def run_until(
        self, predicate: Callable[[], bool], timeout_s: float, cond: threading.Condition
    ) -> bool:
        """``cond.wait_for(predicate, timeout_s)``."""
        with cond:
            return bool(cond.wait_for(predicate, max(timeout_s, 0.0)))


class SteppedClock:
    """Lockstep across processes: SYNCs as fast as the drive answers, time advanced per SYNC.

    ``now`` is the SYNC schedule's own time (``sleep_until`` jumps to the instant without
    waiting); replies are still awaited on the wall clock, each wait bounded by
    ``max(timeout, min_wait_s)`` so a slow transport is not taken for a dead drive. The drive
    must not judge SYNC loss on the wall clock at the cycle time (``--pace lockstep``).
    """

    simulated = True

    def __init__(self, min_wait_s: float = 2.0) -> None:
        self.min_wait_s = min_wait_s
        self._now = 0.0

    def now(self) -> float:
        """Schedule time, s."""
        return self._now

    def sleep_until(self, t_s: float) -> None:
        """Jump to ``t_s`` (no waiting)."""
        if t_s > self._now:
            self._now = t_s

    def run_until(
        self, predicate: Callable[[], bool], timeout_s: float, cond: threading.Condition
    ) -> bool:
        """``cond.wait_for(predicate, max(timeout_s, min_wait_s))`` on the wall clock."""
        with cond:
            return bool(cond.wait_for(predicate, max(timeout_s, self.min_wait_s)))
