"""Pacing for the drive firmware on a python-can bus: lockstep or real time.

The :class:`Emulator` moves frames between any :class:`can.BusABC` (``virtual``,
``SlcanPtyEndpoint``, ``SocketcandHub.local_bus()``, a real interface) and a pure
:class:`~firmware_sim.firmware.DriveFirmware`, through an optional
:class:`~firmware_sim.faults.FaultInjector`, and decides when period boundaries happen.

Emulator time is the drive's control time (s). Every frame carries an arrival time on it:
under lockstep, a host frame is sent at the time the host last heard from the drive (its
computation takes no simulated time) plus any injected latency; under real-time pacing, at the
wall-clock instant it was read plus any injected latency.

Lockstep, single thread (in-process ``virtual`` bus, deterministic). The raw calls::

    from firmware_sim.emulator import Emulator
    emu = Emulator.on_virtual("drive0", firmware)          # emulator side of channel "drive0"
    host = can.Bus(interface="virtual", channel="drive0")  # the host's side
    emu.service()                                          # boot: Status, Feedback 0, heartbeat
    fb = decode(host.recv(0))[1] ...                       # Feedback i
    host.send(encode_setpoint(1, fb.seq, torques_mnm))     # Setpoint i
    emu.service()                                          # reads it, ends the period
    fb = ... host.recv(0) ...                              # Feedback i+1 is already queued

``service()`` reads every frame waiting on its bus, answers commands, buffers the setpoint,
then ends the period (the host calling it means it has sent all it will send: the simulated
deadline has passed) and sends the boundary's frames. ``poll()`` does the first part only
(no simulated time passes).

With the host-side :class:`drivers.client.DriveClient`, whose calls block on replies, use
:class:`LockstepHostBus`: its ``recv`` pumps the emulator while the host waits (``poll()``
first, so commands are answered at no cost in simulated time, then ``service()``). The whole
protocol then runs in one thread, deterministically, and the host code is the same as on a
real bus::

    emu = Emulator.on_virtual("drive0", firmware)
    bus = emu.host_bus("drive0")            # LockstepHostBus on the same virtual channel
    client = DriveClient(bus, node_id=1)
    client.wait_heartbeat(1.0); client.configure(0.002, 3, 30.0, 5); client.enable()
    fb = client.recv_feedback(1.0)          # Feedback i (the period ends inside this call)
    while ...:
        client.send_setpoint(fb.seq, law(fb))   # Setpoint i, applied over [(i+1)T, (i+2)T)
        fb = client.recv_feedback(1.0)          # Feedback i+1
    client.torque_off(); bus.shutdown(); emu.close()

While only these two are on the channel, frames skip python-can's per-receiver ``deepcopy``
(see :class:`LockstepHostBus`); a third participant (``can.logger`` style listener) sees every
frame as usual.

Lockstep, threaded (:meth:`Emulator.run`, or :meth:`Emulator.start` for a thread; the
``python -m firmware_sim --pace lockstep`` process): a period ends as soon as its expected
setpoint is buffered, or when ``lockstep_timeout_s`` of wall-clock time passed without it (a
miss, counted in :attr:`EmulatorCounters.lockstep_timeouts`). While no setpoint is expected
(disabled, faulted) periods advance every ``idle_period_s`` of wall clock.

Real time (:meth:`Emulator.run` with ``pace="realtime"``): boundaries at ``t0 + iT`` on
``time.perf_counter``, reached by sleeping to ``spin_s`` before the boundary and then
spinning; physics is exact at the nominal instants regardless of wake-up lateness. The
setpoint window closes ``guard_s`` before the boundary: a setpoint after it is late (a miss).

Miss attribution (``drivers/PROTOCOL.md``, "Miss attribution"). The host's budget is
``T - guard`` measured from the moment the Feedback it answers really left. When the emulator
sent that Feedback late (its own wake-up was late), the window stays open up to
``max_extension_s`` longer so the host still gets its budget; if even that does not cover it, a
miss at that boundary is the emulator's (``drive_stalled``: not counted toward the watchdog, not
against the host). A wake-up later than ``stall_s`` past its target (this process was not
running) gives the frames it finds queued the benefit of the doubt: they count as read at the
intended wake-up. Frames the fault injector drops or corrupts make a miss the transport's.

Arbitration and acceptance filtering, as a drive's CAN controller does: the emulator's bus is
set to accept only this node's identifiers (``bus.set_filters``; the pty and socketcand
transports apply it before decoding, so foreign traffic costs almost nothing), anything else
that still arrives is counted and dropped before it reaches the firmware, and frames read
together (up to ``max_frames_per_wakeup`` per wake-up, after which the clock and the deadlines
are checked again) are handled lowest identifier first: Command, then Setpoint, then the rest.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Literal

import can
from can.interfaces.virtual import VirtualBus

from drivers.errors import ParameterError
from drivers.protocol import DriveState, Function, Status, encode
from firmware_sim.faults import FaultInjector
from firmware_sim.firmware import DriveFirmware

__all__ = ["Emulator", "EmulatorCounters", "LockstepHostBus", "Pace", "raise_thread_priority"]

Pace = Literal["lockstep", "realtime"]

# Received: (time, arbitration id, tie, frame), frames with the same time go lowest identifier
# first. Transmitted: (time, tie, arbitration id, frame), first in, first out.
_Entry = tuple[float, int, int, can.Message]
_HOST_TO_DRIVE = frozenset(
    int(f) for f in (Function.COMMAND, Function.SETPOINT, Function.SETPOINT_FD,
                     Function.HEARTBEAT_HOST)
)
_SETPOINT_FUNCTIONS = frozenset((int(Function.SETPOINT), int(Function.SETPOINT_FD)))
_FEEDBACK = int(Function.FEEDBACK)


@dataclass
class EmulatorCounters:
    """What the pacing layer counted (the firmware's own counters are on the firmware)."""

    rx_frames: int = 0
    """Frames read from the bus."""
    foreign_frames: int = 0
    """Frames not for this drive (other nodes, drive-to-host types), dropped on arrival."""
    tx_frames: int = 0
    """Frames written to the bus."""
    tx_errors: int = 0
    """Frames the bus refused (buffer full, transport gone)."""
    lockstep_timeouts: int = 0
    """Threaded lockstep: periods ended by the wall-clock deadline with a setpoint expected."""
    late_wakeups: int = 0
    """Real time: boundaries processed more than one period after their nominal instant."""
    max_lateness_s: float = 0.0
    """Real time: worst boundary lateness, s."""
    slips: int = 0
    """Real time with ``slip_after_s``: stalls of this process cut out of the schedule."""
    slipped_s: float = 0.0
    """Real time with ``slip_after_s``: total wall time cut out, s."""
    stalled_wakeups: int = 0
    """Real time: wake-ups more than ``stall_s`` after their target (this process not running)."""
    max_stall_s: float = 0.0
    """Real time: the longest of those, s."""
    extended_windows: int = 0
    """Real time: periods whose window stayed open longer because the Feedback left late."""
    max_feedback_lateness_s: float = 0.0
    """Real time: worst send time of a Feedback after its boundary was due (the nominal
    instant, or later when the window stayed open for the host), s: the emulator's own."""
    realtime_priority: int = 0
    """Real time: the SCHED_FIFO priority the pacing thread got (0: normal scheduling)."""

    def as_dict(self) -> dict[str, float]:
        """All counters by name."""
        return asdict(self)


class Emulator:
    """A drive on a bus: firmware + fault injection + pacing (see the module docstring).

    Parameters
    ----------
    bus : can.BusABC
        The drive's side of the bus.
    firmware : DriveFirmware
        The firmware; its ``faults`` injector (if any) also filters frames here.
    pace : {"lockstep", "realtime"}
        Pacing used by :meth:`run`. ``service``/``poll`` are lockstep whatever this says.
    guard_s : float or None
        Real time: the setpoint window closes this long before the boundary
        (default T/10).
    lockstep_timeout_s : float
        Threaded lockstep: wall-clock wait for an expected setpoint before the period ends
        as a miss.
    idle_period_s : float or None
        Threaded lockstep: wall-clock length of a period in which no setpoint is expected
        (default: the control period).
    spin_s : float
        Real time: busy-wait this long before each boundary (after sleeping).
    slip_after_s : float or None
        Real time: when this process itself wakes up more than this late (a VM stall, the
        emulator starved of CPU), shift the wall-clock schedule by the stall instead of
        processing the overdue boundaries back to back (counted in ``slips``/``slipped_s``).
        None (default): strict, boundaries stay locked to ``t0 + iT`` (the misses of the
        overdue boundaries are then the emulator's, see "Miss attribution").
    stall_s : float
        Real time: a wake-up this much later than its target is a stall of this process.
    max_extension_s : float or None
        Real time: how much longer the setpoint window may stay open when the Feedback left
        late (default T/2).
    max_frames_per_wakeup : int
        Frames read per wake-up before the clock and the deadlines are checked again.
    realtime_priority : int or None
        Real time: run the pacing thread under ``SCHED_FIFO`` at this priority (1..99) when
        the system permits it (else normal scheduling; ``counters.realtime_priority`` says
        which), so the drive's periodic work comes before other processes, as a drive
        firmware's control loop does. The thread spins at most ``spin_s`` per period.
    acceptance_filter : bool
        Set the bus to accept only this node's identifiers, on a bus that filters before
        decoding (one that implements ``_apply_filters``); on others the same check happens
        on arrival (counted in ``foreign_frames``).
    clock : callable
        Wall clock, s (injectable).
    """

    def __init__(
        self,
        bus: can.BusABC,
        firmware: DriveFirmware,
        *,
        pace: Pace = "lockstep",
        guard_s: float | None = None,
        lockstep_timeout_s: float = 1.0,
        idle_period_s: float | None = None,
        spin_s: float = 200e-6,
        slip_after_s: float | None = None,
        stall_s: float = 200e-6,
        max_extension_s: float | None = None,
        max_frames_per_wakeup: int = 32,
        acceptance_filter: bool = True,
        realtime_priority: int | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if pace not in ("lockstep", "realtime"):
            raise ParameterError(f"pace must be 'lockstep' or 'realtime', got {pace!r}")
        self.bus = bus
        self.firmware = firmware
        self.pace: Pace = pace
        self.faults: FaultInjector | None = (
            firmware.faults if isinstance(firmware.faults, FaultInjector) else None
        )
        self.guard_s = guard_s
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.idle_period_s = idle_period_s
        self.spin_s = float(spin_s)
        self.slip_after_s = slip_after_s
        if not stall_s > 0.0 or max_frames_per_wakeup < 1:
            raise ParameterError("stall_s must be > 0 and max_frames_per_wakeup >= 1")
        self.stall_s = float(stall_s)
        self.max_extension_s = max_extension_s
        self.max_frames_per_wakeup = int(max_frames_per_wakeup)
        if realtime_priority is not None and not 1 <= realtime_priority <= 99:
            raise ParameterError(f"realtime_priority must be 1..99, got {realtime_priority}")
        self.realtime_priority = realtime_priority
        self.clock = clock
        self.counters = EmulatorCounters()
        self._node = firmware.node_id
        self._fb_sent_wall: float | None = None  # when the last Feedback left (real time)
        self._fb_due_wall = 0.0  # when its boundary was due (nominal, or after the host's wait)
        # Pushed down only to a bus that filters before decoding (a CAN controller, the pty and
        # socketcand transports): python-can's software filter would only hide the count.
        if acceptance_filter and type(bus)._apply_filters is not can.BusABC._apply_filters:
            with contextlib.suppress(NotImplementedError, can.CanError):
                bus.set_filters([{"can_id": firmware.node_id, "can_mask": 0x00F,
                                  "extended": False}])
        self._rx: list[_Entry] = []  # host → drive, by arrival time
        self._tx: list[_Entry] = []  # drive → host, by release time
        self._tie = itertools.count()
        # Control time of the last boundary (the boot boundary is at t = 0).
        booted = firmware.period_index >= 0
        self._period_start_s = firmware.time_s if booted else -firmware.period_s
        self._host_now_s = self._period_start_s
        self._stop = threading.Event()
        # Set by a zero-copy LockstepHostBus: frames go straight into the host's queue.
        self._direct_sink: queue.Queue[can.Message] | None = None
        self._thread: threading.Thread | None = None
        self._closed = False

    # ------------------------------------------------------------------ construction
    @classmethod
    def on_virtual(cls, channel: str, firmware: DriveFirmware, **kwargs: object) -> Emulator:
        """An emulator on python-can's in-process ``virtual`` bus ``channel``.

        Extra keyword arguments go to :class:`Emulator`.
        """
        bus = can.Bus(interface="virtual", channel=channel)
        return cls(bus, firmware, **kwargs)  # type: ignore[arg-type]

    def host_bus(self, channel: str) -> LockstepHostBus:
        """A host-side :class:`LockstepHostBus` on the same ``virtual`` channel."""
        return LockstepHostBus(can.Bus(interface="virtual", channel=channel), self)

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        """Control time of the last boundary, s."""
        return self.firmware.time_s

    @property
    def next_boundary_s(self) -> float:
        """Control time of the next boundary, s."""
        return self._period_start_s + self.firmware.period_s

    # ------------------------------------------------------------------ frame plumbing
    def _ingest(self, frame: can.Message, now_s: float) -> None:
        self.counters.rx_frames += 1
        arb = frame.arbitration_id
        if (
            frame.is_extended_id
            or arb & 0xF != self._node
            or (arb >> 4) not in _HOST_TO_DRIVE
        ):
            self.counters.foreign_frames += 1  # what the CAN controller's filter drops
            return
        faults = self.faults
        if faults is None:
            heapq.heappush(self._rx, (now_s, arb, next(self._tie), frame))
            return
        out = faults.filter_rx(frame, now_s)
        if (arb >> 4) in _SETPOINT_FUNCTIONS and (
            not out or any(f is not frame for _, f in out)
        ):
            self.firmware.note_transport_loss()  # the injector dropped or corrupted it
        for t, f in out:
            heapq.heappush(self._rx, (t, arb, next(self._tie), f))

    def _ingest_batch(self, frames: list[can.Message], now_s: float) -> None:
        """Frames read together contend like on a bus: lowest identifier first."""
        if len(frames) > 1:
            frames.sort(key=_arbitration_id)
        for frame in frames:
            self._ingest(frame, now_s)

    def _emit(self, frame: can.Message, now_s: float) -> None:
        faults = self.faults
        arb = frame.arbitration_id
        # The drive's own transmit queue is first in, first out (a Status before the Feedback
        # that shows it): (time, tie, id, frame).
        if faults is None:
            heapq.heappush(self._tx, (now_s, next(self._tie), arb, frame))
            return
        out = faults.filter_tx(frame, now_s)
        if arb >> 4 == _FEEDBACK and (not out or any(f is not frame for _, f in out)):
            self.firmware.note_transport_loss()  # the host cannot answer what it never got
        for t, f in out:
            heapq.heappush(self._tx, (t, next(self._tie), arb, f))

    def _deliver(self, until_s: float) -> int:
        """Hand the firmware every received frame arriving before ``until_s``."""
        rx, fw = self._rx, self.firmware
        delivered = 0
        while rx and rx[0][0] < until_s:
            t, _, _, frame = heapq.heappop(rx)
            offset = t - self._period_start_s
            for reply in fw.on_frame(frame, offset if offset > 0.0 else 0.0):
                self._emit(reply, t)
            delivered += 1
        return delivered

    def _flush(self, until_s: float, *, inclusive: bool = False) -> None:
        """Write every frame released before ``until_s`` to the bus."""
        tx = self._tx
        while tx and (tx[0][0] < until_s or (inclusive and tx[0][0] <= until_s)):
            t, _, _, frame = heapq.heappop(tx)
            self._send(frame)
            if t > self._host_now_s:
                self._host_now_s = t

    def _send(self, frame: can.Message) -> None:
        sink = self._direct_sink
        if sink is not None:
            frame.timestamp = time.time()
            frame.is_rx = True
            sink.put_nowait(frame)
            self.counters.tx_frames += 1
            return
        try:
            self.bus.send(frame)
        except (can.CanError, OSError):
            self.counters.tx_errors += 1
            return
        self.counters.tx_frames += 1

    def _read_all(self, now_s: float) -> int:
        bus = self.bus
        pending = _queue_of(bus)
        frames: list[can.Message] = []
        while True:
            if pending is not None and pending.empty():
                break  # python-can virtual: skip a blocking get(timeout=0)
            frame = bus.recv(0.0)
            if frame is None:
                if pending is not None:
                    continue  # a frame the acceptance filter refused: the queue may hold more
                break
            frames.append(frame)
        self._ingest_batch(frames, now_s)
        return len(frames)

    def _boundary(self, *, drive_stalled: bool = False) -> None:
        """Process the next boundary and queue its frames."""
        fw = self.firmware
        self._deliver(self.next_boundary_s)
        frames = fw.on_period_boundary(drive_stalled=drive_stalled)
        self._period_start_s = t = fw.time_s
        if self._host_now_s < t:
            self._host_now_s = t
        self._fb_sent_wall = None
        for frame in frames:
            self._emit(frame, t)

    # ------------------------------------------------------------------ lockstep API
    def poll(self) -> int:
        """Read every frame waiting on the bus, answer commands, buffer setpoints.

        Simulated time does not advance. Returns the number of frames read from the bus.
        """
        count = self._read_all(self._host_now_s)
        nb = self.next_boundary_s
        self._deliver(nb)
        self._flush(nb)
        return count

    def service(self) -> None:
        """Lockstep: :meth:`poll`, then end the period (one boundary) and send its frames.

        The first call is the boot boundary (t = 0). Frames released before the next
        boundary (Feedback, Status, heartbeat, less any injected loss) are on the bus when it
        returns.
        """
        self.poll()
        self._boundary()
        self._flush(self.next_boundary_s)

    # ------------------------------------------------------------------ threaded runners
    def run(self, *, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Run in the configured pacing until ``stop`` is set or ``duration_s`` of control time.

        Always ends with :meth:`torque_off`.
        """
        stop_event = stop if stop is not None else self._stop
        try:
            if self.pace == "realtime":
                self._run_realtime(duration_s, stop_event)
            else:
                self._run_lockstep(duration_s, stop_event)
        finally:
            self.torque_off()

    def start(self, *, duration_s: float | None = None) -> None:
        """Run :meth:`run` in a daemon thread; :meth:`stop` ends it."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run, kwargs={"duration_s": duration_s}, name="drive-emulator", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread started by :meth:`start` (torque off) and wait for it."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)

    def _done(self, duration_s: float | None, stop: threading.Event) -> bool:
        if stop.is_set():
            return True
        return duration_s is not None and self.next_boundary_s > duration_s + 1e-12

    def _run_lockstep(self, duration_s: float | None, stop: threading.Event) -> None:
        fw, bus, clock = self.firmware, self.bus, self.clock
        while not self._done(duration_s, stop):
            expected = fw.setpoint_expected
            wait_s = self.lockstep_timeout_s if expected else self._idle_s()
            deadline = clock() + wait_s
            self.poll()
            while not fw.setpoint_ready and not stop.is_set():
                remaining = deadline - clock()
                if remaining <= 0.0:
                    if fw.setpoint_expected:
                        self.counters.lockstep_timeouts += 1
                    break
                frame = bus.recv(min(remaining, 0.05))
                if frame is not None:
                    self._ingest_batch([frame], self._host_now_s)
                    self.poll()
                    if not expected and fw.setpoint_expected:
                        # Enabled during an idle period: wait for the setpoint in full.
                        expected = True
                        deadline = clock() + self.lockstep_timeout_s
            if stop.is_set():
                break  # stopping is not a deadline: no boundary, no miss
            self._boundary()
            self._flush(self.next_boundary_s)

    def _idle_s(self) -> float:
        return self.idle_period_s if self.idle_period_s is not None else self.firmware.period_s

    def _run_realtime(self, duration_s: float | None, stop: threading.Event) -> None:
        restore = self._raise_priority()
        try:
            self._realtime_loop(duration_s, stop)
        finally:
            if restore is not None:
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(0, restore[0], os.sched_param(restore[1]))

    def _raise_priority(self) -> tuple[int, int] | None:
        """SCHED_FIFO for this thread (pid 0 is the calling thread); the old policy, or None."""
        old = raise_thread_priority(self.realtime_priority)
        if old is not None:
            self.counters.realtime_priority = self.realtime_priority or 0
        return old

    def _realtime_loop(self, duration_s: float | None, stop: threading.Event) -> None:
        fw, bus, clock = self.firmware, self.bus, self.clock
        wall0 = clock()
        sim0 = self.next_boundary_s  # control time at wall0
        c = self.counters
        spin, slip, tol = self.spin_s, self.slip_after_s, self.stall_s
        batch_max = self.max_frames_per_wakeup
        while not self._done(duration_s, stop):
            period = fw.period_s
            nb_sim = self.next_boundary_s
            guard = self.guard_s if self.guard_s is not None else 0.1 * period
            max_ext = self.max_extension_s if self.max_extension_s is not None else 0.5 * period
            deadline_sim = nb_sim - guard
            window_closed = False
            extended = budget_cut = False
            settled_at: float | None = None  # when the boundary could go (setpoint in, or closed)
            last_at: float | None = None  # read time of the last frames taken
            while True:
                nb_wall = wall0 + (nb_sim - sim0)
                nominal_close = nb_wall - guard
                close_wall = nominal_close
                sent, due = self._fb_sent_wall, self._fb_due_wall
                if sent is not None and fw.setpoint_expected:
                    # The host's budget runs from when the Feedback it answers really left.
                    budget_end = sent + (period - guard)
                    if sent - due > tol and budget_end > nominal_close:
                        # It left late by the emulator's own doing (a stall beyond the jitter
                        # the guard covers; not a wait for the host): keep the window open.
                        close_wall = min(budget_end, nominal_close + max_ext)
                        extended = True
                    # Less than the budget (by more than the jitter): a miss is not the host's.
                    budget_cut = budget_end > close_wall + tol
                now = clock()
                now_sim = sim0 + (now - wall0)
                if not window_closed:
                    if now >= close_wall:
                        self._deliver(deadline_sim)
                        fw.close_window()
                        window_closed = True
                    else:
                        self._deliver(min(now_sim, deadline_sim - 1e-9) + 1e-12)
                if window_closed:
                    self._deliver(min(now_sim + 1e-12, nb_sim))
                self._flush(now_sim, inclusive=True)
                settled = window_closed or fw.setpoint_ready or not fw.setpoint_expected
                if settled and settled_at is None:
                    settled_at = (last_at if fw.setpoint_ready and last_at is not None
                                  else close_wall if window_closed else now)
                if now >= nb_wall and settled:
                    break
                target = nb_wall if settled or window_closed else close_wall
                if self._rx:
                    target = min(target, wall0 + (self._rx[0][0] - sim0))
                if self._tx:
                    target = min(target, wall0 + (self._tx[0][0] - sim0))
                timeout = max(target - now - (spin if target == nb_wall else 0.0), 0.0)
                intended = now + timeout
                frame = bus.recv(timeout)
                back = clock()
                late = back - intended
                stalled = late > tol
                if stalled:  # this process was not running when it should have woken
                    c.stalled_wakeups += 1
                    if late > c.max_stall_s:
                        c.max_stall_s = late
                if frame is None:
                    if slip is not None and late > slip:  # cut the stall out of the schedule
                        wall0 += late
                        c.slips += 1
                        c.slipped_s += late
                    continue
                frames = [frame]
                while len(frames) < batch_max:  # what is queued now contends: one batch
                    more = bus.recv(0.0)
                    if more is None:
                        break
                    frames.append(more)
                # A stalled wake-up gives what it finds the benefit of the doubt: read at the
                # intended wake-up. While the window is open, frames count as in time.
                at = last_at = intended if stalled else back
                if not window_closed and at < close_wall:
                    at = min(at, nominal_close - 1e-9)
                self._ingest_batch(frames, sim0 + (at - wall0))
            lateness = clock() - (wall0 + (nb_sim - sim0))
            if slip is not None and lateness > slip:
                wall0 += lateness
                c.slips += 1
                c.slipped_s += lateness
            if lateness > c.max_lateness_s:
                c.max_lateness_s = lateness
            if lateness > fw.period_s:
                c.late_wakeups += 1
            if extended:
                c.extended_windows += 1
            nb_wall = wall0 + (nb_sim - sim0)
            due = nb_wall if settled_at is None else max(nb_wall, settled_at)
            self._boundary(drive_stalled=budget_cut)
            self._flush(sim0 + (clock() - wall0), inclusive=True)
            # The drive sent its Feedback now (an injected latency delays it on the transport,
            # which is not the drive's lateness).
            self._fb_sent_wall = clock()
            self._fb_due_wall = due
            sent = self._fb_sent_wall
            if sent is not None and sent - due > c.max_feedback_lateness_s:
                c.max_feedback_lateness_s = sent - due

    # ------------------------------------------------------------------ shutdown
    def torque_off(self) -> None:
        """Remove torque (DISABLED unless faulted) and tell the host with a Status frame."""
        fw = self.firmware
        if fw.state == DriveState.ENABLED:
            fw.power_down()
        status = Status(
            state=fw.state,
            fault_code=fw.fault_code,
            reply_opcode=0,
            token=0,
            result=0,
            total_misses=min(fw.counters.misses, 0xFFFF),
        )
        self._send(encode(status, fw.node_id))

    def close(self) -> None:
        """Stop any thread, remove torque and shut the bus down."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self.stop()
        else:
            self.torque_off()
        self.bus.shutdown()


def raise_thread_priority(prio: int | None) -> tuple[int, int] | None:
    """SCHED_FIFO ``prio`` for the calling thread when the system permits it; the old
    (policy, priority) to restore, or None (unchanged: None or 0 asked, or not permitted)."""
    if not prio or not hasattr(os, "sched_setscheduler"):
        return None
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError):
        return None  # not permitted: normal scheduling
    return old


def _arbitration_id(frame: can.Message) -> int:
    return frame.arbitration_id


def _queue_of(bus: can.BusABC) -> queue.Queue[can.Message] | None:
    """The receive queue of a python-can ``virtual`` bus (cheap emptiness test), else None."""
    if isinstance(bus, VirtualBus):
        return bus.queue
    return None


class LockstepHostBus(can.BusABC):
    """The host's side of an in-process lockstep emulator: ``recv`` pumps the emulator.

    ``send`` goes straight to the wrapped bus (python-can's ``virtual`` delivers
    synchronously into the emulator's queue). When the host waits in ``recv`` and no frame is
    queued, the bus first lets the emulator :meth:`~Emulator.poll` (commands are answered at
    no cost in simulated time), then :meth:`~Emulator.service` (the period ends, since a
    waiting host sends nothing more). A blocking :class:`drivers.client.DriveClient` thus
    runs the full protocol against the emulator in one thread, deterministically.

    With ``zero_copy`` (the default) and only the two of them on the ``virtual`` channel,
    frames are handed over without python-can's per-receiver ``deepcopy`` (a quarter of the
    cost of a lockstep period): host frames go straight to the emulator, the emulator's
    straight into this bus' receive queue. Neither side mutates a frame after sending it.
    Any other participant on the channel (a logger, a second host) turns this off.

    Parameters
    ----------
    bus : can.BusABC
        The host's bus on the emulator's ``virtual`` channel.
    emulator : Emulator
        The emulator to pump (not started: nothing else may call it).
    zero_copy : bool
        Allow the copy-free hand-over described above.
    """

    def __init__(self, bus: can.BusABC, emulator: Emulator, *, zero_copy: bool = True) -> None:
        self._inner = bus
        self._pending = _queue_of(bus)
        self.emulator = emulator
        self._zero_copy = zero_copy
        self.channel_info = f"lockstep host on {bus.channel_info}"
        super().__init__(channel="lockstep")

    def _direct(self) -> bool:
        """Whether the copy-free hand-over applies now (only host and emulator on the channel)."""
        inner, emu = self._inner, self.emulator
        ok = (
            self._zero_copy
            and self._pending is not None
            and isinstance(inner, VirtualBus)
            and isinstance(emu.bus, VirtualBus)
            and inner.channel is emu.bus.channel
            and len(inner.channel) == 2
        )
        emu._direct_sink = self._pending if ok else None
        return ok

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send to the emulator (delivered synchronously, as ``virtual`` does)."""
        emu = self.emulator
        if not emu._closed and self._direct():
            emu._ingest(msg, emu._host_now_s)
            return
        self._inner.send(msg, timeout)

    def _take(self) -> can.Message | None:
        pending = self._pending
        if pending is not None and pending.empty():
            return None
        return self._inner.recv(0.0)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        frame = self._take()
        if frame is not None:
            return frame, False
        emu = self.emulator
        if emu._closed:
            return self._inner.recv(timeout), False
        emu.poll()
        frame = self._take()
        if frame is not None:
            return frame, False
        emu.service()
        return self._take(), False

    def shutdown(self) -> None:
        """Shut the wrapped bus down (the emulator is closed separately)."""
        super().shutdown()
        self._inner.shutdown()
