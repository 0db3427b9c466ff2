"""canopen's periodic messages on a clock of our choosing (lockstep or the drive process' loop).

canopen starts heartbeat producers with ``Network.send_periodic``, which python-can runs on a
thread of its own. :class:`TimedNetwork` gives them to a :class:`TimerHeap` instead: whoever
owns the heap fires them (:meth:`TimerHeap.fire_due`) on simulated time (the lockstep link) or
in its single-threaded wall-clock loop (the drive process), so no frame is sent from another
thread and lockstep stays deterministic.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from typing import Any

import can
import canopen

__all__ = [
    "TimedNetwork", "TimerHeap", "earliest"]


def earliest(*times: float | None) -> float | None:
    """The earliest of the given event times, ignoring None (None when all are None)."""
    due = [t for t in times if t is not None]
    return min(due) if due else None


class _Periodic:
    """canopen's ``PeriodicMessageTask`` interface (``stop``, ``update``) on a TimerHeap."""

    def __init__(self, heap: TimerHeap, network: canopen.Network, can_id: int,
                 data: bytes | None, period: float, remote: bool) -> None:
        self.heap, self.network = heap, network
        self.can_id, self.data = can_id, bytes(data or b"")
        self.period, self.remote = period, remote
        self.stopped = False
        self.due = heap.clock()  # python-can sends the first one at once, so do we
        heap.push(self)

    def fire(self) -> None:
        if not self.stopped:
            self.network.send_message(self.can_id, self.data, self.remote)
            self.due += self.period
            self.heap.push(self)

    def stop(self) -> None:
        self.stopped = True

    def update(self, data: bytes) -> None:
        self.data = bytes(data)


class TimerHeap:
    """Periodic tasks by due time on ``clock``."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self._heap: list[tuple[float, int, _Periodic]] = []
        self._tie = itertools.count()

    def push(self, task: _Periodic) -> None:
        heapq.heappush(self._heap, (task.due, next(self._tie), task))

    def next_due(self) -> float | None:
        """Due time of the next live task, None if none."""
        heap = self._heap
        while heap and heap[0][2].stopped:
            heapq.heappop(heap)
        return heap[0][0] if heap else None

    def fire_due(self, now: float) -> None:
        """Fire every task due at or before ``now``."""
        heap = self._heap
        while heap and heap[0][0] <= now:
            _, _, task = heapq.heappop(heap)
            task.fire()

    def stop_all(self) -> None:
        """Stop every task."""
        for _, _, task in self._heap:
            task.stop()
        self._heap.clear()


class TimedNetwork(canopen.Network):
    """A canopen network whose ``send_periodic`` tasks run on a :class:`TimerHeap`."""

    on_subscriptions: Callable[[], None] | None = None
    """Called after every subscribe/unsubscribe: the drive process sets its bus' acceptance
    filter to the COB-IDs subscribed, as a CAN controller's is."""

    def __init__(self, bus: can.BusABC, timers: TimerHeap) -> None:
        super().__init__(bus)
        self.timers = timers

    def subscribe(self, can_id: int, callback: Any) -> None:
        super().subscribe(can_id, callback)
        if self.on_subscriptions is not None:
            self.on_subscriptions()

    def unsubscribe(self, can_id: int, callback: Any = None) -> None:
        super().unsubscribe(can_id, callback)
        if self.on_subscriptions is not None:
            self.on_subscriptions()

    def send_periodic(self, can_id: int, data: bytes, period: float,  # type: ignore[override]
                      remote: bool = False) -> _Periodic:
        return _Periodic(self.timers, self, can_id, data, period, remote)
