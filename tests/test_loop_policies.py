"""ControlLoop on a scripted drive and an injected clock: overrun policies, misses, exit paths.

Nothing here touches a bus or the wall clock: the fake drive hands out Feedback frames, the
fake clock advances only when the law "computes", so lateness is exactly what a test asks for.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pytest

from drivers.client import ClientCounters
from drivers.errors import DriveTimeout
from drivers.protocol import Feedback, FeedbackFlags
from hil.config.choices import OverrunPolicy
from hil.realtime.loop import ControlLoop, LoopOptions, StopReason

PERIOD_S = 0.002
N = 2


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@dataclass
class FakeDrive:
    """Hands out Feedback i at t = iT on the fake clock; records what the loop sends."""

    clock: Clock
    missed: set[int] = field(default_factory=set)
    positions: dict[int, int] = field(default_factory=dict)
    silent_from: int | None = None
    empty_polls: int = 0
    i: int = -1
    sent: dict[int, tuple[float, ...]] = field(default_factory=dict)
    torque_offs: int = 0
    heartbeats: int = 0
    counters: ClientCounters = field(default_factory=ClientCounters)
    state: int = 2
    position_counts: int | None = None
    periods_elapsed: int = 1
    clock_shifts: int = 0
    shift_at: int | None = None  # from this period on, everything comes 5 ms later
    announce_shift: bool = True  # ... and the client says its grid moved (clock_shifts)
    lost: dict[int, int] = field(default_factory=dict)

    def recv_feedback(self, timeout_s: float) -> Feedback:
        if self.silent_from is not None and self.i + 1 >= self.silent_from:
            raise DriveTimeout("no Feedback")
        if timeout_s == 0.0 and self.empty_polls:
            self.empty_polls -= 1
            raise DriveTimeout("nothing queued yet")
        self.i += 1
        lost = self.lost.get(self.i, 0)  # Feedbacks lost on the bus before this one
        self.i += lost
        self.periods_elapsed = lost + 1
        late = 5e-3 if self.shift_at is not None and self.i >= self.shift_at else 0.0
        if self.shift_at is not None and self.i == self.shift_at and self.announce_shift:
            self.clock_shifts += 1  # the grid moved (a CiA 402 schedule slip)
        self.clock.now = max(self.clock.now, self.i * PERIOD_S + late)
        self.position_counts = self.positions.get(self.i, 1000)
        flags = FeedbackFlags.ENABLED | (FeedbackFlags.MISSED if self.i in self.missed else 0)
        return Feedback(seq=self.i & 0xFF, position_counts=self.position_counts,
                        applied_seq=0, flags=FeedbackFlags(flags), consecutive_misses=0)

    def send_setpoint(self, seq: int, torques_nm: Sequence[float]) -> tuple[int, ...]:
        self.sent[self.i] = tuple(torques_nm)
        return tuple(round(t * 1000) for t in torques_nm)

    def send_heartbeat(self) -> None:
        self.heartbeats += 1

    def torque_off(self) -> bool:
        self.torque_offs += 1
        return True


class FakeLaw:
    n = N
    delay_periods = 2

    def telemetry(self) -> Mapping[str, float | np.ndarray]:
        return {"theta": np.array([1.0, 2.0]), "trace_p": 0.5}


@dataclass
class FakeController:
    """Outputs u = (i, -i) N·m; "computes" for compute_s[i] seconds of fake clock."""

    clock: Clock
    compute_s: dict[int, float] = field(default_factory=dict)
    fail_at: int | None = None
    n: int = N
    law: FakeLaw = field(default_factory=FakeLaw)
    last_u_list: list[float] = field(default_factory=lambda: [0.0] * N)
    applied: list[tuple[int, list[float]]] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)
    i: int = 0

    def step_list(self, i: int, y: float) -> list[float]:
        if i == self.fail_at:
            raise ZeroDivisionError("bug in a law")
        self.i = i
        self.clock.now += self.compute_s.get(i, 10e-6)
        self.last_u_list = [float(i), -float(i)]
        return self.last_u_list

    def step_missing(self, i: int) -> list[float]:
        self.missing.append(i)
        self.i = i
        self.last_u_list = [float(i), -float(i)]
        return self.last_u_list

    def record_applied(self, u_applied: Sequence[float]) -> None:
        self.applied.append((self.i, list(u_applied)))

    def y_m(self, i: int) -> float:
        return 0.0


@dataclass
class Events:
    events: list[tuple[int, str, str]] = field(default_factory=list)
    rows: int = 0
    keys: set[str] = field(default_factory=set)

    def record(self, period: int, time_s: float, values: Mapping[str, float]) -> None:
        self.rows += 1
        self.keys |= set(values)

    def log_event(self, period: int, time_s: float, text: str, level: str = "INFO") -> None:
        self.events.append((period, level, text))


def _loop(
    policy: OverrunPolicy = OverrunPolicy.WARN,
    *,
    periods: int = 20,
    late: Sequence[int] = (),
    simulated: bool = False,
    aux_every: int = 1,
    **drive_kw: object,
) -> tuple[ControlLoop, FakeDrive, FakeController, Events]:
    clock = Clock()
    drive = FakeDrive(clock, **drive_kw)  # type: ignore[arg-type]
    ctrl = FakeController(clock, compute_s={i: 3e-3 for i in late})
    tel = Events()
    opts = LoopOptions(period_s=PERIOD_S, num_periods=periods, torque_limit_nm=5.0,
                       overrun_policy=policy, overrun_limit=3, simulated_time=simulated,
                       divergence_limit_rad=0.5, history_periods=periods,
                       telemetry_aux_every=aux_every)
    loop = ControlLoop(drive, ctrl, opts, telemetry=tel, clock=clock)  # type: ignore[arg-type]
    return loop, drive, ctrl, tel


def test_warn_counts_late_periods_logs_once_per_streak_and_completes() -> None:
    """The law takes 3 ms (> T) in periods 5, 6 and 12. Two slow periods in a row leave the
    host 2 ms behind, so period 7 is late too although it computes in 10 µs: the backlog."""
    loop, drive, _, tel = _loop(OverrunPolicy.WARN, late=(5, 6, 12))
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    assert np.flatnonzero(res.overrun).tolist() == [5, 6, 7, 12]
    assert res.slack_s[5] == pytest.approx(PERIOD_S - 3e-3)
    warnings = [(p, text) for p, level, text in tel.events if level == "WARN"]
    assert [p for p, _ in warnings] == [5, 12]  # one event per streak
    assert len(drive.sent) == 20  # warn still sends every setpoint
    assert drive.torque_offs == 1


def test_hold_withholds_a_setpoint_that_is_already_late() -> None:
    loop, drive, _, _ = _loop(OverrunPolicy.HOLD, late=(7,))
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    assert 7 not in drive.sent
    assert sorted(drive.sent) == [i for i in range(20) if i != 7]


def test_torque_off_policy_stops_after_k_consecutive_late_periods() -> None:
    """Slow periods 4 (alone) and 9, 10 (whose backlog makes 11 late): 9, 10, 11 are K = 3."""
    loop, drive, _, tel = _loop(OverrunPolicy.TORQUE_OFF, late=(4, 9, 10))
    res = loop.run()
    assert res.stop_reason is StopReason.OVERRUN
    assert res.periods == 12
    assert "3 consecutive late periods" in res.message
    assert drive.torque_offs == 1
    assert any(level == "ERROR" for _, level, _ in tel.events)


def test_simulated_time_never_counts_an_overrun() -> None:
    """Against a lockstep emulator the host clock says nothing about the drive's deadline."""
    loop, drive, _, _ = _loop(OverrunPolicy.TORQUE_OFF, late=(4, 5, 6, 7), simulated=True)
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    assert not res.overrun.any()
    assert len(drive.sent) == 20


def test_a_missed_setpoint_tells_the_law_the_drive_held_its_last_value() -> None:
    """Feedback 6 says MISSED: the drive held u_n of period 4's setpoint over period 6."""
    loop, _, ctrl, _ = _loop(missed={6})
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    assert res.miss.tolist() == [i == 6 for i in range(20)]
    # The setpoint answering Feedback 4 was (4, -4) and was applied over period 5; on the miss
    # at boundary 6 the drive holds its last sub-period value, -4, for both sub-periods.
    assert ctrl.applied == [(5, [-4.0, -4.0])]


def test_divergence_stops_with_torque_off() -> None:
    loop, drive, _, _ = _loop(positions={8: 1000 + 100_000})  # 0.96 rad > 0.5 rad limit
    res = loop.run()
    assert res.stop_reason is StopReason.DIVERGED
    assert res.periods == 8
    assert drive.torque_offs == 1


def test_lost_feedback_stops_with_torque_off() -> None:
    loop, drive, _, _ = _loop(silent_from=10)
    res = loop.run()
    assert res.stop_reason is StopReason.FEEDBACK_LOST
    assert res.periods == 10
    assert drive.torque_offs == 1


def test_a_bug_in_the_law_still_turns_torque_off_and_keeps_the_data() -> None:
    clock = Clock()
    drive = FakeDrive(clock)
    ctrl = FakeController(clock, fail_at=5)
    opts = LoopOptions(period_s=PERIOD_S, num_periods=20, torque_limit_nm=5.0)
    loop = ControlLoop(drive, ctrl, opts, clock=clock)  # type: ignore[arg-type]
    with pytest.raises(ZeroDivisionError):
        loop.run()
    assert drive.torque_offs == 1
    assert sorted(drive.sent) == [0, 1, 2, 3, 4]


def test_busy_poll_keeps_polling_until_the_feedback_is_there() -> None:
    clock = Clock()
    drive = FakeDrive(clock, empty_polls=50)
    ctrl = FakeController(clock)
    opts = LoopOptions(period_s=PERIOD_S, num_periods=10, torque_limit_nm=5.0,
                       busy_poll_s=1e-3)
    res = ControlLoop(drive, ctrl, opts, clock=clock).run()  # type: ignore[arg-type]
    assert res.stop_reason is StopReason.COMPLETED
    assert drive.empty_polls == 0
    assert len(drive.sent) == 10


def test_every_period_logs_servo_timing_bus_drive_and_adaptive_signals() -> None:
    loop, drive, _, tel = _loop(periods=7)
    loop.run()
    assert tel.rows == 7
    assert {"servo/position", "servo/reference", "servo/error_counts", "servo/torque/u1",
            "servo/torque/u2", "timing/reply_latency_us", "timing/slack_us", "timing/miss",
            "bus/tx", "bus/rx", "bus/crc_errors", "bus/dropped", "drive/state",
            "drive/consecutive_misses", "adaptive/theta/0", "adaptive/theta/1",
            "adaptive/trace_p"} <= tel.keys
    assert drive.heartbeats == 1  # 10 Hz: once in the first 50 periods


def test_a_lost_feedback_is_one_period_run_on_a_prediction() -> None:
    """Feedbacks of periods 8 and 13, 14 lost: the law runs those periods without a
    measurement (step_missing), nothing is sent for them, the Feedback after the gap is
    stepped at its own period index, and the drive's held value is what the law is told."""
    loop, drive, ctrl, tel = _loop(lost={8: 1, 13: 2}, missed={9, 15})
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED, res.message
    assert ctrl.missing == [8, 13, 14]
    assert sorted(drive.sent) == [i for i in range(20) if i not in (8, 13, 14)]
    assert res.stats.lost_periods == 3
    assert res.summary()["lost_feedback_periods"] == 3
    # What the law is told for each never-sent output (labelled with the period that made it):
    # the drive held the last sub-period value actually applied (u(7) = (7, -7), u(12)).
    assert ctrl.applied == [(8, [-7.0, -7.0]), (13, [-12.0, -12.0]), (14, [-12.0, -12.0])]
    assert any("lost" in text for _, _, text in tel.events)


def test_more_consecutive_lost_feedbacks_than_the_limit_end_the_run() -> None:
    loop, drive, _, _ = _loop(lost={6: 4})
    res = loop.run()
    assert res.stop_reason is StopReason.FEEDBACK_LOST
    assert "4 consecutive Feedbacks lost" in res.message
    assert drive.torque_offs == 1


def test_the_faulting_feedbacks_own_miss_is_counted() -> None:
    """A watchdog fault: the Feedback that says FAULT also says MISSED (the drive's last
    miss); the loop counts it, so its miss figure is the drive's (was one short)."""
    from drivers.errors import DriveFault

    loop, drive, _, _ = _loop(missed={3, 4})
    recv = drive.recv_feedback

    def faulting(timeout_s: float) -> Feedback:
        if drive.i + 1 == 5:
            raise DriveFault("watchdog", fault_code=1, missed=True)
        return recv(timeout_s)

    drive.recv_feedback = faulting  # type: ignore[method-assign]
    res = loop.run()
    assert res.stop_reason is StopReason.DRIVE_FAULT
    assert res.stats.misses == 3  # periods 3, 4 and the faulting one


def test_moves_are_events() -> None:
    """The reference leaving rest and coming back to it are events of the run (the viewer's
    Events panel lists them with enable, misses, faults and live changes)."""
    loop, _, ctrl, tel = _loop(periods=20)
    refs = {i: (0.0 if i < 5 or i >= 12 else 0.01 * (i - 4)) for i in range(20)}
    ctrl.y_m = lambda i: refs[i]  # type: ignore[method-assign]
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    moves = [(p, text) for p, _, text in tel.events if text.startswith("move")]
    assert [p for p, _ in moves] == [5, 13]  # 13: the first period the reference holds
    assert moves[0][1].startswith("move starts") and moves[1][1].startswith("move ends")


def test_a_moved_period_grid_is_relearnt_not_counted_late() -> None:
    """A CiA 402 client moves its SYNC schedule after a host stall (clock_shifts): from then
    on every Feedback comes 5 ms later on the host clock. The loop re-learns the phase, so
    only the stall's period is late (it was: every later period, 'overruns with 0 misses')."""
    loop, _, _, _ = _loop(periods=30, shift_at=10)
    res = loop.run()
    assert res.stop_reason is StopReason.COMPLETED
    assert res.stats.overruns <= 1
    late_after = [k for k in range(11, 30) if res.overrun[k]]
    assert late_after == []
    # vacuity: the same shift unannounced (a drive whose grid moved without saying so) makes
    # every later period late, which is what the re-learning removes
    loop, _, _, _ = _loop(periods=30, shift_at=10, announce_shift=False)
    res = loop.run()
    assert res.stats.overruns >= 19
