"""Emulator pacing: lockstep latency model, real-time deadlines on an injected clock, threads.

No test here waits on the wall clock for its verdict: real-time pacing runs on a fake clock
that only the fake bus advances, lockstep is deterministic by construction.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Sequence

import can
import pytest

from drivers.client import DriveClient
from drivers.protocol import Command as Cmd
from drivers.protocol import (
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    Opcode,
    Setpoint,
    Status,
    decode,
    encode,
    encode_setpoint,
)
from firmware_sim.__main__ import make_plant_factory
from firmware_sim.emulator import Emulator, LockstepHostBus
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware, EncoderPlant

T = 0.002
_names = itertools.count()


def firmware(watchdog: int = 5, faults: FaultConfig | None = None) -> DriveFirmware:
    factory = make_plant_factory(friction=False, current_lag=False)
    return DriveFirmware(1, factory(T, 3), period_s=T, n=3, torque_limit_nm=30.0,
                         watchdog_periods=watchdog,
                         faults=FaultInjector(faults) if faults else None)


def lockstep_pair(fw: DriveFirmware) -> tuple[Emulator, LockstepHostBus]:
    channel = f"emu-test-{next(_names)}"
    emu = Emulator.on_virtual(channel, fw)
    return emu, emu.host_bus(channel)


def test_service_api_one_period_per_call() -> None:
    """The documented single-thread calls: service(), host recv, host send, service()..."""
    fw = firmware()
    channel = f"emu-test-{next(_names)}"
    emu = Emulator.on_virtual(channel, fw)
    host = can.Bus(interface="virtual", channel=channel)
    try:
        emu.service()  # boot boundary
        first = [decode(f)[1] for f in iter(lambda: host.recv(0), None)]
        assert [type(m).__name__ for m in first] == ["Status", "Feedback", "MissReport",
                                                  "HeartbeatDrive"]
        host.send(encode(Cmd(Opcode.ENABLE, 9), 1))
        emu.poll()  # command answered, no time passes
        reply = decode(host.recv(0))[1]
        assert isinstance(reply, Status) and reply.state == DriveState.ENABLED
        assert emu.time_s == 0.0
        emu.service()
        fb = decode(host.recv(0))[1]
        assert isinstance(fb, Feedback) and fb.flags & FeedbackFlags.ENABLED
        for _k in range(10):
            host.send(encode_setpoint(1, fb.seq, [1000, 1000, 1000]))
            emu.service()
            prev, fb = fb.seq, decode(host.recv(0))[1]
            assert isinstance(fb, Feedback) and fb.applied_seq == prev
        assert emu.time_s == pytest.approx(11 * T)
        assert fw.counters.misses == 0 and fw.counters.applied == 10
    finally:
        host.shutdown()
        emu.close()


@pytest.mark.parametrize(("latency_periods", "applied"), [(0.4, True), (0.6, False)])
def test_lockstep_latency_is_simulated_time(latency_periods: float, applied: bool) -> None:
    """Latency L each way: the answer to Feedback i arrives at iT + 2L; in time iff 2L < T."""
    fw = firmware(watchdog=100, faults=FaultConfig(latency_s=latency_periods * T))
    emu, bus = lockstep_pair(fw)
    client = DriveClient(bus, 1)
    try:
        client.wait_heartbeat(timeout_s=5.0)
        client.enable(timeout_s=5.0)
        fb = client.recv_feedback(timeout_s=5.0)
        for _ in range(50):
            client.send_setpoint(fb.seq, [0.5, 0.5, 0.5])
            fb = client.recv_feedback(timeout_s=5.0)
        c = fw.counters
        if applied:
            assert (c.applied, c.misses, c.late) == (50, 0, 0)
        else:
            assert c.applied == 0 and c.misses >= 50 and c.late >= 49
        fw.check_counters()
    finally:
        bus.shutdown()
        emu.close()


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class ReactiveBus(can.BusABC):
    """The drive's bus with a scripted host: each Feedback is answered after ``delay(seq)``.

    ``recv(timeout)`` advances the fake clock to the next host frame or by the timeout (at
    least 1 µs, so the emulator's final spin makes progress).
    """

    def __init__(self, clock: FakeClock, delay_s: Callable[[int], float | None],
                 stall: tuple[float, float] | None = None) -> None:
        self.clock = clock
        self.delay_s = delay_s
        self.stall = stall  # (at_s, length_s): the emulator process is not scheduled
        self.queue: list[tuple[float, int, can.Message]] = []
        self.feedback_times: list[tuple[float, Feedback]] = []
        self._tie = itertools.count()
        super().__init__(channel="reactive")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        m = decode(msg)[1]
        if isinstance(m, Feedback):
            self.feedback_times.append((self.clock.t, m))
            d = self.delay_s(m.seq) if m.flags & FeedbackFlags.ENABLED else None
            if d is not None:
                frame = encode_setpoint(1, m.seq, [1000, 1000, 1000])
                heapq.heappush(self.queue, (self.clock.t + d, next(self._tie), frame))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # One attempt: BusABC.recv would retry on the real clock until the timeout passed.
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        step = max(timeout or 0.0, 1e-6)
        if self.stall is not None and self.clock.t >= self.stall[0]:
            self.clock.t += step + self.stall[1]
            self.stall = None
            return None, False
        if self.queue and self.queue[0][0] <= self.clock.t + step:
            t, _, frame = heapq.heappop(self.queue)
            self.clock.t = max(self.clock.t, t)
            return frame, False
        self.clock.t += step
        return None, False


def run_realtime(delay_s: Callable[[int], float | None], periods: int, watchdog: int = 100,
                 stall: tuple[float, float] | None = None, slip_after_s: float | None = None,
                 ) -> tuple[DriveFirmware, ReactiveBus, Emulator]:
    clock = FakeClock()
    bus = ReactiveBus(clock, delay_s, stall)
    fw = firmware(watchdog=watchdog)
    fw.on_period_boundary()  # boot, then enable before pacing starts
    fw.on_frame(encode(Cmd(Opcode.ENABLE, 1), 1))
    emu = Emulator(bus, fw, pace="realtime", guard_s=0.1 * T, spin_s=50e-6, clock=clock,
                   slip_after_s=slip_after_s)
    emu.run(duration_s=periods * T)
    bus.shutdown()
    return fw, bus, emu


def test_realtime_boundaries_at_nominal_instants_and_in_time_setpoints_applied() -> None:
    fw, bus, emu = run_realtime(lambda seq: 0.3 * T, periods=100)
    times = [t for t, _ in bus.feedback_times]
    assert len(times) == 100
    for k, t in enumerate(times):  # sent at the boundary (fake clock: no lateness)
        assert t == pytest.approx(k * T, abs=2e-6)
    c = fw.counters
    assert c.misses == 0 and c.applied == 99 and emu.counters.late_wakeups == 0
    assert fw.state == DriveState.DISABLED  # run() ends with torque off


def test_realtime_setpoint_after_guard_is_late_and_watchdog_faults() -> None:
    """Deadline = boundary - guard (0.9 T after the Feedback): 0.95 T is late, a miss."""
    late = {10, 11, 30}
    fw, _, _ = run_realtime(lambda seq: 0.95 * T if seq in late else 0.5 * T, periods=60)
    c = fw.counters
    assert (c.misses, c.late) == (3, 3) and c.max_consecutive_misses == 2
    fw2, _, _ = run_realtime(lambda seq: 0.95 * T if seq >= 20 else 0.2 * T, periods=60,
                             watchdog=4)
    assert fw2.state == DriveState.FAULT and fw2.fault_code == FaultCode.WATCHDOG
    assert fw2.counters.misses == 4


def test_realtime_physics_equals_lockstep_physics() -> None:
    """Same setpoints, same plant state: pacing does not change the physics."""
    _fw_rt, bus, _ = run_realtime(lambda seq: 0.3 * T, periods=40)
    fw_ls = firmware()
    fw_ls.on_period_boundary()
    fw_ls.on_frame(encode(Cmd(Opcode.ENABLE, 1), 1))
    positions = []
    fb = None
    for _ in range(40):
        out = [decode(f)[1] for f in fw_ls.on_period_boundary()]
        fb = next(m for m in out if isinstance(m, Feedback))
        positions.append(fb.position_counts)
        fw_ls.on_frame(encode_setpoint(1, fb.seq, [1000, 1000, 1000]))
    assert [f.position_counts for _, f in bus.feedback_times] == positions
    assert positions[-1] > 1000


def test_threaded_lockstep_runner_with_drive_client() -> None:
    """start(): the emulator thread ends each period as soon as its setpoint arrives."""
    fw = firmware(watchdog=2)
    channel = f"emu-test-{next(_names)}"
    emu = Emulator.on_virtual(channel, fw, lockstep_timeout_s=5.0, idle_period_s=0.001)
    host = can.Bus(interface="virtual", channel=channel)
    emu.start()
    try:
        client = DriveClient(host, 1)
        client.wait_heartbeat(timeout_s=5.0)
        client.enable(timeout_s=5.0)
        fb = client.recv_feedback(timeout_s=5.0)
        for _ in range(200):
            client.send_setpoint(fb.seq, [0.1, 0.1, 0.1])
            fb = client.recv_feedback(timeout_s=5.0)
            assert not fb.flags & FeedbackFlags.MISSED
        assert emu.counters.lockstep_timeouts == 0
    finally:
        emu.stop()
        host.shutdown()
        emu.close()
    assert fw.state == DriveState.DISABLED and fw.counters.applied == 200


def _run_pd(zero_copy: bool, listener: bool) -> tuple[list[int], int]:
    fw = firmware()
    channel = f"emu-test-{next(_names)}"
    emu = Emulator.on_virtual(channel, fw)
    bus = LockstepHostBus(can.Bus(interface="virtual", channel=channel), emu, zero_copy=zero_copy)
    spy = can.Bus(interface="virtual", channel=channel) if listener else None
    client = DriveClient(bus, 1)
    try:
        client.wait_heartbeat(timeout_s=5.0)
        client.enable(timeout_s=5.0)
        fb = client.recv_feedback(timeout_s=5.0)
        positions = []
        for _ in range(100):
            y = client.position_rad or 0.0
            client.send_setpoint(fb.seq, [-20.0 * (y - 0.1)] * 3)
            fb = client.recv_feedback(timeout_s=5.0)
            positions.append(fb.position_counts)
        seen = 0
        if spy is not None:
            while spy.recv(0) is not None:
                seen += 1
        return positions, seen
    finally:
        if spy is not None:
            spy.shutdown()
        bus.shutdown()
        emu.close()


def test_zero_copy_hand_over_changes_nothing_but_the_cost() -> None:
    """Copy-free and copying paths give the same run; a third participant sees every frame."""
    fast, _ = _run_pd(zero_copy=True, listener=False)
    slow, _ = _run_pd(zero_copy=False, listener=False)
    spied, seen = _run_pd(zero_copy=True, listener=True)
    assert fast == slow == spied and max(fast) > 1000
    assert seen >= 2 * 100  # 100 setpoints + 100 feedbacks (+ status, heartbeats)


def test_realtime_stall_of_the_emulator_strict_bursts_or_slips() -> None:
    """A 50 ms stall of the emulator process at t = 41 ms (inside the setpoint window).

    Strict pacing processes the ~25 overdue boundaries back to back: the host cannot answer
    them in time, so they miss. With ``slip_after_s`` the stall is cut out of the schedule:
    no miss, one slip of 50 ms, and the physics is the same as without the stall.
    """
    stall = (0.041, 0.050)
    fw, _, emu = run_realtime(lambda seq: 0.3 * T, periods=60, stall=stall)
    assert fw.counters.misses >= 20 and emu.counters.late_wakeups >= 1
    fw2, bus2, emu2 = run_realtime(lambda seq: 0.3 * T, periods=60, stall=stall,
                                   slip_after_s=0.5e-3)
    assert fw2.counters.misses == 0 and emu2.counters.slips == 1
    assert emu2.counters.slipped_s == pytest.approx(0.050, abs=1e-3)
    _, bus3, _ = run_realtime(lambda seq: 0.3 * T, periods=60)
    assert [f for _, f in bus2.feedback_times] == [f for _, f in bus3.feedback_times]


class RecordingInjector(FaultInjector):
    """A FaultInjector that records when each Setpoint reaches the firmware (simulated s)."""

    def __init__(self, config: FaultConfig) -> None:
        super().__init__(config)
        self.setpoint_arrivals: dict[int, list[float]] = {}

    def filter_rx(self, frame: can.Message, now_s: float) -> list[tuple[float, can.Message]]:
        out = super().filter_rx(frame, now_s)
        msg = decode(frame)[1]
        if isinstance(msg, Setpoint):
            self.setpoint_arrivals.setdefault(msg.seq, []).extend(t for t, _ in out)
        return out


class RecordingPlant:
    """Wraps the firmware's plant and records the torques played in every period."""

    def __init__(self, plant: EncoderPlant) -> None:
        self.plant = plant
        self.played: list[tuple[float, ...]] = []

    def advance(self, torques_nm: Sequence[float]) -> object:
        self.played.append(tuple(torques_nm))
        return self.plant.advance(torques_nm)

    def encoder_counts(self) -> int:
        return self.plant.encoder_counts()


def test_lockstep_latency_plus_jitter_late_setpoints_are_misses_not_applied() -> None:
    """Latency L = 0.2 T each way plus uniform jitter [0, 0.5 T) each way.

    The answer to Feedback i reaches the drive at iT + 2L + j1 + j2, in [iT + 0.4 T,
    iT + 1.4 T): in time (applied over [(i+1)T, (i+2)T)) iff it arrives before (i+1)T. The
    arrival instants the injector drew are recorded and the firmware's verdict is checked
    against them period by period: a late setpoint is a miss (MISSED flag, applied_seq and the
    torque held at the last applied value), counted ``late``, never played; the counter
    identities hold (``check_counters``).
    """
    injector = RecordingInjector(FaultConfig(seed=3, latency_s=0.2 * T, jitter_s=0.5 * T))
    factory = make_plant_factory(friction=False, current_lag=False)
    plant = RecordingPlant(factory(T, 3))
    fw = DriveFirmware(1, plant, period_s=T, n=3, torque_limit_nm=30.0, watchdog_periods=100,
                       faults=injector)
    emu, bus = lockstep_pair(fw)
    client = DriveClient(bus, 1)
    periods = 150  # < 256: a seq names one period
    try:
        client.wait_heartbeat(timeout_s=5.0)
        client.enable(timeout_s=5.0)
        fb = client.recv_feedback(timeout_s=5.0)
        feedbacks = [fb]
        for _ in range(periods):
            s = fb.seq
            client.send_setpoint(s, [0.001 * s, 0.002 * s, 0.003 * s])
            fb = client.recv_feedback(timeout_s=5.0)
            feedbacks.append(fb)
    finally:
        bus.shutdown()
        emu.close()
    c = fw.counters
    assert c.misses + c.applied == c.expected == periods
    assert c.stale == c.duplicates == c.crc_errors == 0
    fw.check_counters()
    held_seq, hold_nm = feedbacks[0].applied_seq, 0.0
    late_seen = 0
    for prev, fb in itertools.pairwise(feedbacks):
        k = fb.seq  # boundary index (no wrap below 256)
        (arrival_s,) = injector.setpoint_arrivals[prev.seq]
        in_time = arrival_s < k * T
        # latched at boundary k, played over [kT, (k+1)T) (the last period is not played yet)
        played = plant.played[k] if k < len(plant.played) else None
        assert played is not None or fb is feedbacks[-1]
        if in_time:
            assert not fb.flags & FeedbackFlags.MISSED and fb.applied_seq == prev.seq
            s = prev.seq
            expect_nm = (0.001 * s, 0.002 * s, 0.003 * s)
            assert played is None or played == pytest.approx(expect_nm, abs=1e-12)
            held_seq, hold_nm = prev.seq, expect_nm[-1]
        else:
            late_seen += 1
            assert fb.flags & FeedbackFlags.MISSED and fb.applied_seq == held_seq
            assert played is None or played == pytest.approx((hold_nm,) * 3, abs=1e-12)
    assert late_seen == c.misses
    # Every late setpoint reached the firmware and was counted late, except the last one if
    # it was late: it arrives after the last boundary processed, still in flight at the end.
    assert c.late == c.misses - (1 if feedbacks[-1].flags & FeedbackFlags.MISSED else 0)
    assert 0.2 * periods < c.misses < 0.6 * periods  # P(late) = 0.32 for these L, J


# ---------------------------------------------------------------- miss attribution (issue 9)
class LaggingBus(ReactiveBus):
    """A ReactiveBus on which the emulator's Feedback send costs ``lag_s(seq)`` of the clock
    (the emulator was late sending it) and foreign traffic arrives every ``flood_every_s``.

    Reading a frame costs ``read_cost_s``; a frame the acceptance filter refuses (set with
    ``set_filters``, as a CAN controller's hardware filter) costs ``filter_cost_s``.
    """

    def __init__(self, clock: FakeClock, delay_s: Callable[[int], float | None],
                 lag_s: Callable[[int], float] = lambda seq: 0.0,
                 flood_every_s: float | None = None, read_cost_s: float = 0.0,
                 filter_cost_s: float = 2e-6) -> None:
        super().__init__(clock, delay_s)
        self.lag_s = lag_s
        self.flood_every_s = flood_every_s
        self.read_cost_s = read_cost_s
        self.filter_cost_s = filter_cost_s
        self.next_flood_s = 0.0
        self.hw_filter: int | None = None
        self.flood_frames = 0

    def _apply_filters(self, filters: object) -> None:
        if filters:
            self.hw_filter = filters[0]["can_id"]  # type: ignore[index]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        m = decode(msg)[1]
        if isinstance(m, Feedback):
            self.clock.t += self.lag_s(m.seq)
        super().send(msg, timeout)

    def _next(self, until: float) -> tuple[float, can.Message] | None:
        flood = self.next_flood_s if self.flood_every_s is not None else None
        host = self.queue[0][0] if self.queue else None
        if flood is not None and flood <= until and (host is None or flood < host):
            self.next_flood_s += self.flood_every_s  # type: ignore[operator]
            self.flood_frames += 1
            node = 2 + self.flood_frames % 14
            return flood, can.Message(arbitration_id=0x100 | node, is_extended_id=False,
                                      data=bytes(8))
        if host is not None and host <= until:
            t, _, frame = heapq.heappop(self.queue)
            return t, frame
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        step = max(timeout or 0.0, 1e-6)
        end = self.clock.t + step
        while (item := self._next(end)) is not None:
            t, frame = item
            self.clock.t = max(self.clock.t, t)
            if self.hw_filter is not None and frame.arbitration_id & 0xF != self.hw_filter:
                self.clock.t += self.filter_cost_s
                continue
            self.clock.t += self.read_cost_s
            return frame, True
        self.clock.t = max(self.clock.t, end)
        return None, False


def run_lagging(delay_s: Callable[[int], float | None], periods: int, watchdog: int = 100,
                **bus_kwargs: object) -> tuple[DriveFirmware, LaggingBus, Emulator]:
    clock = FakeClock()
    bus = LaggingBus(clock, delay_s, **bus_kwargs)  # type: ignore[arg-type]
    fw = firmware(watchdog=watchdog)
    fw.on_period_boundary()
    fw.on_frame(encode(Cmd(Opcode.ENABLE, 1), 1))
    emu = Emulator(bus, fw, pace="realtime", guard_s=0.1 * T, spin_s=50e-6, clock=clock)
    emu.run(duration_s=periods * T)
    bus.shutdown()
    return fw, bus, emu


def test_emulator_stall_misses_are_the_emulators_and_never_fault_the_watchdog() -> None:
    """Issue 9, item 8: a 50 ms stall of the emulator process (strict pacing) leaves ~25
    overdue boundaries the host could not answer. They are counted as the emulator's misses,
    not the host's, and do not count toward the watchdog (10 periods here: the old firmware
    faulted WATCHDOG)."""
    clock = FakeClock()
    bus = ReactiveBus(clock, lambda seq: 0.3 * T, stall=(0.041, 0.050))
    fw = firmware(watchdog=10)
    fw.on_period_boundary()
    fw.on_frame(encode(Cmd(Opcode.ENABLE, 1), 1))
    emu = Emulator(bus, fw, pace="realtime", guard_s=0.1 * T, spin_s=50e-6, clock=clock)
    emu.run(duration_s=60 * T)
    c = fw.counters
    assert fw.faults is None and c.faults == 0, "an emulator stall faulted the drive"
    assert c.misses >= 20
    assert fw.counters.misses_by_cause() == {"host_late": 0, "emulator_stall": c.misses,
                                             "transport": 0}
    assert emu.counters.stalled_wakeups >= 1 and emu.counters.max_stall_s >= 0.049
    fw.check_counters()


def test_late_feedback_leaves_the_host_its_full_budget() -> None:
    """The host's deadline runs from when the Feedback really left: sent 0.4 T late and
    answered 0.8 T after that (inside the 0.9 T budget, after the nominal deadline), the
    setpoint is applied. Beyond the extension (T/2) the miss is the emulator's."""
    lagged = {10, 20, 30}
    fw, bus, emu = run_lagging(lambda seq: 0.8 * T, periods=50,
                               lag_s=lambda seq: 0.4 * T if seq in lagged else 0.0)
    missed = {f.seq for _, f in bus.feedback_times if f.flags & FeedbackFlags.MISSED}
    # the answers to the late Feedbacks are applied; the boundary after each waited for them
    # (0.2 T late), so the next Feedback left the host 0.2 T short: not the host's miss
    assert missed == {12, 22, 32}
    assert fw.counters.misses_by_cause() == {"host_late": 0, "emulator_stall": 3,
                                             "transport": 0}
    assert emu.counters.extended_windows == 3  # waiting for the host is not a stall itself
    assert emu.counters.max_feedback_lateness_s == pytest.approx(0.4 * T, abs=1e-5)
    # 0.7 T late: the window may stay open 0.5 T longer, the host needs 0.8 T: 0.1 T short.
    # That boundary goes 0.4 T late, so the next Feedback leaves the host 0.5 T: short again.
    fw2, _, _ = run_lagging(lambda seq: 0.8 * T, periods=50,
                            lag_s=lambda seq: 0.7 * T if seq in lagged else 0.0)
    assert fw2.counters.misses_by_cause() == {"host_late": 0, "emulator_stall": 6,
                                              "transport": 0}
    # a host slower than its budget measured from the real send is late, lag or not
    fw3, _, _ = run_lagging(lambda seq: 0.95 * T if seq in {5, 15} else 0.3 * T, periods=50,
                            lag_s=lambda seq: 0.2 * T if seq == 15 else 0.0)
    assert fw3.counters.misses_by_cause() == {"host_late": 2, "emulator_stall": 0,
                                              "transport": 0}


def test_saturated_bus_of_foreign_traffic_costs_the_drive_nothing() -> None:
    """Issue 9, item 5: a saturated 1 Mbit/s bus of foreign frames (one every 125 µs, 8,000/s)
    on a transport that costs 150 µs per frame read: more than the emulator can read. The
    acceptance filter (the emulator sets it; 2 µs per refused frame) keeps the drive's own
    setpoints flowing: no miss. Without a filter the backlog starves the drive."""
    fw, bus, _ = run_lagging(lambda seq: 0.3 * T, periods=300, watchdog=10,
                               flood_every_s=125e-6, read_cost_s=150e-6)
    assert bus.flood_frames >= 4700
    assert fw.counters.misses == 0 and fw.state == DriveState.DISABLED
    assert fw.counters.applied == 299


def test_frames_read_together_go_lowest_identifier_first() -> None:
    """Arbitration: a Command (0x011) queued behind a HeartbeatHost (0x061) and a Setpoint
    (0x021) reaches the firmware first, then the Setpoint; foreign frames never reach it."""
    fw = firmware()
    seen: list[int] = []
    original = fw.on_frame

    def spy(frame: can.Message, offset_s: float = 0.0) -> list[can.Message]:
        seen.append(frame.arbitration_id)
        return original(frame, offset_s)

    fw.on_frame = spy  # type: ignore[method-assign]
    channel = f"emu-test-{next(_names)}"
    emu = Emulator.on_virtual(channel, fw)
    host = can.Bus(interface="virtual", channel=channel)
    try:
        emu.service()
        host.send(encode(Cmd(Opcode.ENABLE, 1), 1))
        emu.poll()
        emu.service()
        fb = [m for m in (decode(f)[1] for f in iter(lambda: host.recv(0), None))
              if isinstance(m, Feedback)][-1]
        seen.clear()
        from drivers.protocol import HeartbeatHost
        host.send(encode(HeartbeatHost(1), 1))
        host.send(can.Message(arbitration_id=0x012, is_extended_id=False, data=bytes(8)))
        host.send(encode_setpoint(1, fb.seq, [100, 100, 100]))
        host.send(encode(Cmd(Opcode.ENABLE, 2), 1))
        emu.poll()
        assert seen == [0x011, 0x021, 0x061]
        assert emu.counters.foreign_frames == 1
    finally:
        host.shutdown()
        emu.close()


def test_transport_losses_are_the_transports_misses_and_reach_the_host() -> None:
    """Injected drops of setpoints and of Feedback: every miss is the transport's, and the
    drive's MissReport tells the host the same split."""
    fw = firmware(watchdog=100, faults=FaultConfig(seed=4, drop_rx=0.1, drop_tx=0.1))
    emu, bus = lockstep_pair(fw)
    client = DriveClient(bus, 1)
    try:
        client.wait_heartbeat(timeout_s=5.0)
        client.enable(timeout_s=5.0)
        fb = client.recv_feedback(timeout_s=5.0)
        for _ in range(400):
            client.send_setpoint(fb.seq, [0.0, 0.0, 0.0])
            fb = client.recv_feedback(timeout_s=5.0)
    finally:
        bus.shutdown()
        emu.close()
    c = fw.counters
    assert c.misses >= 40
    assert c.misses_by_cause() == {"host_late": 0, "emulator_stall": 0, "transport": c.misses}
    # the report of the last miss went out before its Feedback, which the host has read
    assert client.misses_by_cause == c.misses_by_cause()


def test_realtime_priority_for_the_drive_loop_and_back() -> None:
    """realtime_priority: the pacing thread runs SCHED_FIFO while it paces (where permitted:
    the counter says which), and gets its old policy back afterwards."""
    import os

    before = os.sched_getscheduler(0)
    clock = FakeClock()
    bus = ReactiveBus(clock, lambda seq: 0.3 * T)
    fw = firmware()
    seen: list[int] = []
    original = fw.on_period_boundary

    def spy(**kw: bool) -> list[can.Message]:
        seen.append(os.sched_getscheduler(0))
        return original(**kw)

    fw.on_period_boundary = spy  # type: ignore[method-assign]
    emu = Emulator(bus, fw, pace="realtime", spin_s=50e-6, clock=clock, realtime_priority=5)
    emu.run(duration_s=5 * T)
    granted = emu.counters.realtime_priority
    assert granted in (0, 5)
    assert set(seen) == ({os.SCHED_FIFO} if granted else {before})
    assert os.sched_getscheduler(0) == before
    with pytest.raises(ValueError, match="realtime_priority"):
        Emulator(bus, fw, realtime_priority=100)
