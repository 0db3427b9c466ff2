"""Lockstep: the host's canopen network and the emulated CiA 402 drive in one thread.

Both sides are ``canopen.Network`` objects on python-can ``virtual`` buses of one channel.
No notifier threads: every send pumps the channel until it is quiet, delivering each frame to
the other side's ``Network.notify`` in the sending thread, so an SDO answer is queued before
canopen's client starts waiting for it and a TPDO has arrived when the SYNC send returns.
Time is simulated: :class:`Cia402Lockstep` is the host's :class:`~drivers.cia402.clock.HostClock`
(``sleep_until`` advances the drive's time, firing its heartbeat and watchdogs on the way) and
the drive's clock. ``send_periodic`` (canopen's heartbeat producers) runs on that time too.

Any other participant on the channel (a ``can.Logger`` on a third ``virtual`` bus) sees every
frame; :meth:`Cia402Lockstep.add_listener` gets them with simulated timestamps instead (what
``--log-can`` writes). ``drop`` is a fault-injection hook: a predicate on (frame, time) that
drops a frame on its way to the drive; the drive's :class:`~firmware_sim.faults.FaultInjector`
(if it has one) filters every frame both ways as the hil emulator does (drop, duplicate,
latency and jitter on simulated time, bus-off).
"""

from __future__ import annotations

import collections
import heapq
import itertools
import os
import threading
from collections.abc import Callable, Sequence

import can
import canopen
from can.interfaces.virtual import VirtualBus

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_timers import TimedNetwork, TimerHeap, earliest
from firmware_sim.faults import FaultInjector

__all__ = ["Cia402Lockstep"]

_channels = itertools.count()


def _is_service(cob_id: int) -> bool:
    """NMT and SDO: canopen's SDO client waits on the wall clock, so in lockstep these are
    never delayed (dropped and duplicated, yes)."""
    return cob_id == 0 or 0x580 <= cob_id <= 0x67F


class _PumpedBus(can.BusABC):
    """A ``virtual`` bus whose ``send`` pumps the lockstep channel."""

    def __init__(self, inner: VirtualBus, link: Cia402Lockstep) -> None:
        self.inner = inner
        self.link = link
        self.channel_info = f"lockstep {inner.channel_info}"
        super().__init__(channel="lockstep")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        link = self.link
        if len(self.inner.channel) == 2:
            # Only host and drive on the channel: hand the frame over without python-can's
            # per-receiver deepcopy (nobody mutates a frame after sending it).
            link._direct.append((msg, self is link._drive_bus))
        else:
            self.inner.send(msg, timeout)
        link.pump()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(0.0), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


class Cia402Lockstep:
    """Host network + emulated drive on one ``virtual`` channel (see the module docstring).

    Parameters
    ----------
    make_drive : callable
        ``make_drive(clock) -> Cia402Drive`` (the clock is this link's simulated time).
    channel : str, optional
        The ``virtual`` channel name (default: a fresh one).
    listeners : sequence of can.Listener
        Added before the drive boots (see :meth:`add_listener`).
    """

    simulated = True

    def __init__(self, make_drive: Callable[[Callable[[], float]], Cia402Drive],
                 channel: str | None = None, listeners: Sequence[can.Listener] = ()) -> None:
        self.now_s = 0.0
        self._timers = TimerHeap(self.now)
        self._delayed: list[tuple[float, int, can.Message, canopen.Network, bool]] = []
        self._tie = itertools.count()
        self._last_arrival = {True: 0.0, False: 0.0}  # per direction (to the drive or not)
        self._pumping = False
        self._listeners: list[can.Listener] = list(listeners)
        self.drop: Callable[[can.Message, float], bool] | None = None
        self.dropped = 0
        self.frames = 0
        self.channel = channel or f"cia402-lockstep-{os.getpid()}-{next(_channels)}"
        self._host_raw = VirtualBus(channel=self.channel)
        self._drive_raw = VirtualBus(channel=self.channel)
        self._direct: collections.deque[tuple[can.Message, bool]] = collections.deque()
        self._host_bus = _PumpedBus(self._host_raw, self)
        self._drive_bus = _PumpedBus(self._drive_raw, self)
        self.host_network = TimedNetwork(self._host_bus, self._timers)
        self.drive_network = TimedNetwork(self._drive_bus, self._timers)
        self.drive = make_drive(self.now)
        faults = self.drive.faults
        self.faults: FaultInjector | None = faults if isinstance(faults, FaultInjector) else None
        """The drive's fault injector, applied to every frame on the link (both ways)."""
        self.drive.attach(self.drive_network)
        self.pump()

    # ------------------------------------------------------------------ HostClock
    def now(self) -> float:
        """Simulated time, s."""
        return self.now_s

    def sleep_until(self, t_s: float) -> None:
        """Advance simulated time to ``t_s`` (timers and drive watchdogs fire on the way)."""
        while True:
            nxt = self._next_event()
            if nxt is None or nxt > t_s:
                break
            self._step_to(nxt)
        if t_s > self.now_s:
            self.now_s = t_s

    def run_until(self, predicate: Callable[[], bool], timeout_s: float,
                  cond: threading.Condition | None = None) -> bool:
        """Advance simulated time event by event until ``predicate()`` or the timeout."""
        end = self.now_s + timeout_s
        while not predicate():
            nxt = self._next_event()
            if nxt is None or nxt > end:
                self.sleep_until(end)
                return predicate()
            self._step_to(nxt)
        return True

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of simulated time pass."""
        self.sleep_until(self.now_s + dt_s)

    # ------------------------------------------------------------------ plumbing
    def add_listener(self, listener: can.Listener) -> None:
        """Give ``listener`` every frame on the channel, stamped with simulated time."""
        self._listeners.append(listener)

    def _next_event(self) -> float | None:
        delayed = self._delayed[0][0] if self._delayed else None
        return earliest(self._timers.next_due(), delayed, self.drive.next_deadline())

    def _step_to(self, t_s: float) -> None:
        if t_s > self.now_s:
            self.now_s = t_s
        self._timers.fire_due(self.now_s)
        delayed = self._delayed
        while delayed and delayed[0][0] <= self.now_s:
            _, _, frame, net, _ = heapq.heappop(delayed)
            self._arrive(frame, net)
        self.pump()
        self.drive.tick(self.now_s)

    def pump(self) -> None:
        """Deliver every queued frame, both ways, until the channel is quiet."""
        if self._pumping:
            return
        self._pumping = True
        try:
            sides = ((self._drive_raw, self.drive_network, True),
                     (self._host_raw, self.host_network, False))
            direct = self._direct
            host_net, drive_net = self.host_network, self.drive_network
            moved = True
            while moved:
                moved = False
                while direct:
                    msg, from_drive = direct.popleft()
                    moved = True
                    self._deliver(msg, host_net if from_drive else drive_net, not from_drive)
                if len(self._host_raw.channel) == 2:
                    continue  # nobody else on the channel: the virtual queues stay empty
                for raw, net, to_drive in sides:
                    q = raw.queue
                    while not q.empty():
                        msg = q.get_nowait()
                        moved = True
                        self._deliver(msg, net, to_drive)
        finally:
            self._pumping = False

    def _deliver(self, msg: can.Message, net: canopen.Network, to_drive: bool) -> None:
        now = self.now_s
        if to_drive and self.drop is not None and self.drop(msg, now):
            self.dropped += 1
            return
        faults = self.faults
        if faults is not None:
            # the emulator's fault injection: drop, duplicate, latency + jitter, bus-off
            out = faults.filter_rx(msg, now) if to_drive else faults.filter_tx(msg, now)
            for t, frame in out:
                if t > now and not _is_service(frame.arbitration_id):
                    # one CAN bus: frames of one sender never overtake each other
                    t = max(t, self._last_arrival[to_drive])
                    self._last_arrival[to_drive] = t
                    heapq.heappush(self._delayed, (t, next(self._tie), frame, net, to_drive))
                else:
                    self._arrive(frame, net)
            return
        self._arrive(msg, net)

    def _arrive(self, msg: can.Message, net: canopen.Network) -> None:
        now = self.now_s
        self.frames += 1
        msg.timestamp = now
        for listener in self._listeners:
            listener.on_message_received(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            return
        net.notify(msg.arbitration_id, msg.data, now)

    def close(self) -> None:
        """Remove torque on the drive and shut both buses down."""
        self.drive.power_down()
        self._timers.stop_all()
        self.host_network.bus.shutdown()  # type: ignore[union-attr]
        self.drive_network.bus.shutdown()  # type: ignore[union-attr]

    def __enter__(self) -> Cia402Lockstep:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
