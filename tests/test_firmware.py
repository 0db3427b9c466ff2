"""DriveFirmware as a pure state machine: playout timing, misses, watchdog, E2E, clamping.

No bus and no clock: frames go in through ``on_frame``, boundaries through
``on_period_boundary``. The timing contract tested is docs/architecture.md / PROTOCOL.md.
"""

from __future__ import annotations

import random
from collections.abc import Sequence

import can
import pytest

from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    HeartbeatDrive,
    Opcode,
    Result,
    Status,
    decode,
    encode,
    encode_setpoint,
)
from drivers.units import wrap_int32
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware
from firmware_sim.motor import DMB1045

NODE = 1


class RecordingPlant:
    """Records the torques of every period; the encoder reads a settable count."""

    def __init__(self) -> None:
        self.periods: list[tuple[float, ...]] = []
        self.counts = 0

    def advance(self, torques_nm: Sequence[float]) -> None:
        self.periods.append(tuple(torques_nm))

    def encoder_counts(self) -> int:
        return self.counts


def make(n: int = 3, watchdog: int = 3, limit_nm: float = 10.0, **kw: object) -> DriveFirmware:
    return DriveFirmware(
        NODE, RecordingPlant(), period_s=0.002, n=n, torque_limit_nm=limit_nm,
        watchdog_periods=watchdog, **kw,  # type: ignore[arg-type]
    )


def msgs(frames: list[can.Message]) -> list[object]:
    return [decode(f)[1] for f in frames]


def feedback(frames: list[can.Message]) -> Feedback:
    fbs = [m for m in msgs(frames) if isinstance(m, Feedback)]
    assert len(fbs) == 1
    return fbs[0]


def command(fw: DriveFirmware, op: Opcode, token: int = 7, **kw: int) -> Status:
    replies = msgs(fw.on_frame(encode(Command(op, token, **kw), NODE)))
    assert len(replies) == 1 and isinstance(replies[0], Status)
    st = replies[0]
    assert st.reply_opcode == op and st.token == token
    return st


def plant(fw: DriveFirmware) -> RecordingPlant:
    assert isinstance(fw.plant, RecordingPlant)
    return fw.plant


def boot_enable(fw: DriveFirmware) -> Feedback:
    """Boot, enable, and return the first Feedback sent ENABLED."""
    fw.on_period_boundary()
    assert command(fw, Opcode.ENABLE).result == Result.OK
    fb = feedback(fw.on_period_boundary())
    assert fb.flags & FeedbackFlags.ENABLED
    return fb


def test_boot_sends_status_heartbeat_and_refuses_commands_before_boot() -> None:
    fw = make()
    assert fw.state == DriveState.BOOT
    st = command(fw, Opcode.ENABLE)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.BOOT)
    out = msgs(fw.on_period_boundary())
    # A state change (boot done) is announced before the Feedback that shows it.
    assert isinstance(out[0], Status) and out[0].state == DriveState.DISABLED
    assert isinstance(out[1], Feedback) and out[1].seq == 0
    hb = [m for m in out if isinstance(m, HeartbeatDrive)]
    assert hb and (hb[0].period_us, hb[0].n, hb[0].torque_limit_mnm) == (2000, 3, 10_000)
    # Heartbeat every 0.1 s of control time = 50 periods of 2 ms.
    beats = [k for k in range(1, 151) if any(
        isinstance(m, HeartbeatDrive) for m in msgs(fw.on_period_boundary()))]
    assert beats == [50, 100, 150]


def test_double_buffer_setpoint_i_plays_over_i_plus_1_to_i_plus_2() -> None:
    """Timing model: the answer to Feedback i acts on [(i+1)T, (i+2)T), u_j on the j-th T/n."""
    fw = make()
    fb = boot_enable(fw)
    i0 = fb.seq
    p = plant(fw)
    start = len(p.periods)
    for k in range(20):
        i = i0 + k
        fw.on_frame(encode_setpoint(NODE, i & 0xFF, [100 * k + 1, 100 * k + 2, 100 * k + 3]))
        fb = feedback(fw.on_period_boundary())  # boundary i+1 latches setpoint i
        assert fb.seq == (i + 1) & 0xFF
        assert fb.applied_seq == i & 0xFF and not fb.flags & FeedbackFlags.MISSED
        assert fw.applied_torques_nm == pytest.approx([0.1 * k + 0.001, 0.1 * k + 0.002,
                                                       0.1 * k + 0.003])
    fw.on_period_boundary()
    played = p.periods[start:]
    # Period [i0 T, (i0+1) T) had no setpoint possible (enabled after Feedback i0-1): zero.
    assert played[0] == (0.0, 0.0, 0.0)
    for k in range(20):
        assert played[k + 1] == pytest.approx((0.1 * k + 0.001, 0.1 * k + 0.002, 0.1 * k + 0.003))
    c = fw.counters
    # The last boundary had no answer to Feedback i0+20: one miss.
    assert (c.expected, c.applied, c.misses) == (21, 20, 1)
    fw.check_counters()


def test_miss_holds_last_sub_period_value_then_watchdog_faults() -> None:
    fw = make(watchdog=3)
    fb = boot_enable(fw)
    fw.on_frame(encode_setpoint(NODE, fb.seq, [1000, 2000, 3000]))
    fb = feedback(fw.on_period_boundary())
    statuses: list[Status] = []
    for miss in (1, 2, 3):
        out = fw.on_period_boundary()
        fb = feedback(out)
        statuses += [m for m in msgs(out) if isinstance(m, Status)]
        assert fb.flags & FeedbackFlags.MISSED
        assert fb.consecutive_misses == miss
        if miss < 3:
            assert fw.applied_torques_nm == (3.0, 3.0, 3.0)  # hold u_n of the last setpoint
            assert fb.flags & FeedbackFlags.ENABLED
    assert fw.state == DriveState.FAULT and fw.fault_code == FaultCode.WATCHDOG
    assert fb.flags & FeedbackFlags.FAULT and not fb.flags & FeedbackFlags.ENABLED
    assert fw.applied_torques_nm == (0.0, 0.0, 0.0)
    assert [(s.state, s.fault_code, s.reply_opcode) for s in statuses] == [
        (DriveState.FAULT, FaultCode.WATCHDOG, 0)]
    # Latched: setpoints ignored, ENABLE refused, torque stays off until FAULT_RESET.
    fw.on_frame(encode_setpoint(NODE, fb.seq, [5000, 5000, 5000]))
    assert command(fw, Opcode.ENABLE).result == Result.WRONG_STATE
    for _ in range(5):
        fw.on_period_boundary()
        assert fw.applied_torques_nm == (0.0, 0.0, 0.0)
    assert plant(fw).periods[-5:] == [(0.0, 0.0, 0.0)] * 5
    st = command(fw, Opcode.FAULT_RESET)
    assert (st.result, st.state, st.fault_code) == (Result.OK, DriveState.DISABLED, FaultCode.NONE)
    assert command(fw, Opcode.FAULT_RESET).result == Result.WRONG_STATE
    c = fw.counters
    assert (c.expected, c.applied, c.misses, c.ignored) == (4, 1, 3, 1)
    fw.check_counters()


def test_bad_setpoints_are_never_applied_and_counted_once_each() -> None:
    fw = make(watchdog=10)
    fb = boot_enable(fw)
    good = encode_setpoint(NODE, fb.seq, [500, 500, 500])
    bad_crc = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                          data=bytes([good.data[0], good.data[1] ^ 0x01, *good.data[2:]]))
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                        data=bytes(good.data[:6]))
    stale = encode_setpoint(NODE, (fb.seq + 7) & 0xFF, [900, 900, 900])
    other_node = encode_setpoint(2, fb.seq, [900, 900, 900])
    for frame in (bad_crc, short, stale, other_node):
        assert fw.on_frame(frame) == []
    fw.on_frame(good)
    fw.on_frame(encode_setpoint(NODE, fb.seq, [800, 800, 800]))  # duplicate, other content
    fb2 = feedback(fw.on_period_boundary())
    assert fb2.applied_seq == fb.seq and fw.applied_torques_nm == (0.5, 0.5, 0.5)
    # The answer to Feedback fb arriving now is late; the one to fb2 never comes: a miss.
    fw.on_frame(encode_setpoint(NODE, fb.seq, [900, 900, 900]))
    # fb.seq was applied, so a repeat of it is a duplicate, not late.
    fb3 = feedback(fw.on_period_boundary())
    assert fb3.flags & FeedbackFlags.MISSED and fw.applied_torques_nm == (0.5, 0.5, 0.5)
    fw.on_frame(encode_setpoint(NODE, fb2.seq, [900, 900, 900]))  # late: its period missed
    fb4 = feedback(fw.on_period_boundary())
    assert fb4.flags & FeedbackFlags.MISSED and fb4.consecutive_misses == 2
    c = fw.counters
    assert (c.crc_errors, c.length_errors, c.stale, c.duplicates, c.late) == (1, 1, 1, 2, 1)
    assert (c.accepted, c.applied, c.misses, c.other_frames) == (1, 1, 2, 1)
    assert c.setpoints_rx == 7
    fw.check_counters()


def test_window_closed_by_pacing_makes_in_seq_setpoint_late() -> None:
    fw = make()
    fb = boot_enable(fw)
    fw.close_window()
    fw.on_frame(encode_setpoint(NODE, fb.seq, [100, 100, 100]))
    fb2 = feedback(fw.on_period_boundary())
    assert fb2.flags & FeedbackFlags.MISSED and fw.counters.late == 1
    fw.check_counters()


def test_torque_clamped_to_configured_limit_and_flagged() -> None:
    fw = make(limit_nm=10.0)
    fw.on_period_boundary()
    st = command(fw, Opcode.CONFIGURE, period_us=2000, n=3, watchdog_periods=5,
                 torque_limit_mnm=2500)
    assert st.result == Result.OK
    command(fw, Opcode.ENABLE)
    fb = feedback(fw.on_period_boundary())
    fw.on_frame(encode_setpoint(NODE, fb.seq, [3000, -32768, 2500]))
    fb = feedback(fw.on_period_boundary())
    assert fb.flags & FeedbackFlags.TORQUE_CLAMPED
    assert fw.applied_torques_nm == (2.5, -2.5, 2.5)
    fw.on_frame(encode_setpoint(NODE, fb.seq, [2500, -2500, 0]))
    fb = feedback(fw.on_period_boundary())
    assert not fb.flags & FeedbackFlags.TORQUE_CLAMPED
    assert fw.counters.clamped == 1


def test_configure_only_when_disabled_and_arguments_checked() -> None:
    fw = make()
    fw.on_period_boundary()
    ok = {"period_us": 2000, "n": 3, "watchdog_periods": 4, "torque_limit_mnm": 5000}
    for bad in ({"n": 0}, {"n": 15}, {"watchdog_periods": 0}, {"torque_limit_mnm": 0},
                {"torque_limit_mnm": 40_000}, {"period_us": 50}, {"n": 2}):
        st = command(fw, Opcode.CONFIGURE, **{**ok, **bad})
        assert st.result == Result.BAD_ARGUMENT, bad  # n=2: no plant_factory to rebuild with
    assert (fw.n, fw.watchdog_periods, fw.torque_limit_mnm) == (3, 3, 10_000)
    assert command(fw, Opcode.CONFIGURE, **ok).result == Result.OK
    assert (fw.watchdog_periods, fw.torque_limit_mnm) == (4, 5000)
    command(fw, Opcode.ENABLE)
    st = command(fw, Opcode.CONFIGURE, **ok)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.ENABLED)
    st = command(fw, Opcode.ENABLE)  # idempotent while enabled
    assert st.result == Result.OK
    replies = msgs(fw.on_frame(encode(Command(99, 3), NODE)))
    assert isinstance(replies[0], Status) and replies[0].result == Result.BAD_ARGUMENT
    assert command(fw, Opcode.TORQUE_OFF).state == DriveState.DISABLED
    assert command(fw, Opcode.TORQUE_OFF).result == Result.OK  # never refused


def test_configure_with_plant_factory_changes_period_and_n() -> None:
    built: list[tuple[float, int]] = []

    def factory(period_s: float, n: int) -> RecordingPlant:
        built.append((period_s, n))
        return RecordingPlant()

    fw = make(plant_factory=factory)
    fw.on_period_boundary()
    st = command(fw, Opcode.CONFIGURE, period_us=1000, n=5, watchdog_periods=2,
                 torque_limit_mnm=1000)
    assert st.result == Result.OK and built == [(0.001, 5)]
    command(fw, Opcode.ENABLE)
    fb = feedback(fw.on_period_boundary())
    fw.on_frame(encode_setpoint(NODE, fb.seq, [1, 2, 3]))  # classic frame, n = 5: wrong length
    fw.on_frame(encode_setpoint(NODE, fb.seq, [1, 2, 3, 4, 5]))
    feedback(fw.on_period_boundary())
    assert fw.applied_torques_nm == pytest.approx((0.001, 0.002, 0.003, 0.004, 0.005))
    assert fw.counters.length_errors == 1
    fw.check_counters()


def test_torque_off_mid_period_cuts_from_that_sub_interval() -> None:
    fw = make()
    fb = boot_enable(fw)
    fw.on_frame(encode_setpoint(NODE, fb.seq, [1000, 1000, 1000]))
    feedback(fw.on_period_boundary())
    # TORQUE_OFF arrives 1.5 ms into the 2 ms period: sub-intervals 0 and 1 keep their torque.
    fw.on_frame(encode(Command(Opcode.TORQUE_OFF, 1), NODE), offset_s=0.0015)
    fb = feedback(fw.on_period_boundary())
    assert plant(fw).periods[-1] == (1.0, 1.0, 0.0)
    assert not fb.flags & FeedbackFlags.ENABLED and not fb.flags & FeedbackFlags.MISSED
    fw.on_period_boundary()
    assert plant(fw).periods[-1] == (0.0, 0.0, 0.0)


def test_encoder_wraps_int32_on_the_wire() -> None:
    fw = make()
    fw.on_period_boundary()
    for counts in (2**31 - 1, 2**31, -(2**31) - 5, 10_000 * 655_360, -10_000 * 655_360):
        plant(fw).counts = counts
        fb = feedback(fw.on_period_boundary())
        assert fb.position_counts == wrap_int32(counts)
        assert fb.position_counts % 2**32 == counts % 2**32


def test_injected_faults_bus_off_and_glitches() -> None:
    cfg = FaultConfig(seed=3, bus_off=((0.010, 0.020),), fault_at_s=0.050,
                      glitch_rate=0.5, glitch_counts=77)
    fw = make(watchdog=100, faults=FaultInjector(cfg))
    fb = boot_enable(fw)
    seen: list[tuple[DriveState, FaultCode]] = []
    glitches = 0
    for _ in range(40):
        fw.on_frame(encode_setpoint(NODE, fb.seq, [0, 0, 0]))
        out = fw.on_period_boundary()
        fb = feedback(out)
        glitches += fb.position_counts != 0
        assert fb.position_counts in (0, 77, -77)
        seen += [(m.state, m.fault_code) for m in msgs(out) if isinstance(m, Status)]
        if fw.state == DriveState.FAULT and fw.fault_code == FaultCode.BUS_OFF and not fw.bus_off:
            assert command(fw, Opcode.FAULT_RESET).result == Result.OK
            command(fw, Opcode.ENABLE)
    # Bus-off at 10 ms faults (BUS_OFF) and the Status is repeated on recovery at 20 ms;
    # the injected fault fires at 50 ms and stays latched.
    assert seen.count((DriveState.FAULT, FaultCode.BUS_OFF)) == 2
    assert (DriveState.FAULT, FaultCode.INJECTED) in seen
    assert glitches == fw.counters.encoder_glitches > 5
    assert (fw.state, fw.fault_code) == (DriveState.FAULT, FaultCode.INJECTED)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_counters_add_up_under_random_traffic(seed: int) -> None:
    """Random mix of good, bad, late, duplicate, stale frames and commands: identities hold."""
    rng = random.Random(seed)
    fw = make(watchdog=4)
    fw.on_period_boundary()
    fb: Feedback | None = None
    for _ in range(3000):
        r = rng.random()
        seq = fb.seq if fb is not None else 0
        if r < 0.6:
            s = seq if rng.random() < 0.8 else rng.randrange(256)
            frame = encode_setpoint(NODE, s, [rng.randrange(-20000, 20000) for _ in range(3)])
            if rng.random() < 0.05:
                frame.data[rng.randrange(8)] ^= 1 << rng.randrange(8)
            fw.on_frame(frame)
            if rng.random() < 0.1:
                fw.on_frame(frame)
        elif r < 0.65:
            op = rng.choice(list(Opcode))
            fw.on_frame(encode(Command(op, 0, 2000, 3, 4, 10_000), NODE))
        fw.check_counters()
        if rng.random() < 0.7:
            fb = feedback(fw.on_period_boundary())
            assert fb.consecutive_misses == min(fw.counters.consecutive_misses, 15) or not (
                fb.flags & FeedbackFlags.MISSED)
            fw.check_counters()
        if fw.state == DriveState.DISABLED:
            command(fw, Opcode.ENABLE)
        elif fw.state == DriveState.FAULT:
            command(fw, Opcode.FAULT_RESET)
    c = fw.counters
    assert c.applied > 100 and c.misses > 10 and c.crc_errors > 5 and c.duplicates > 10
    assert c.faults > 0


def test_host_heartbeat_loss_faults_when_enabled() -> None:
    """Opt-in: no HeartbeatHost for > timeout while ENABLED -> FAULT(HOST_HEARTBEAT_LOST)."""
    from drivers.protocol import HeartbeatHost

    fw = make(watchdog=100, host_heartbeat_timeout_s=0.02)
    fb = boot_enable(fw)
    for k in range(30):  # heartbeats every 5 periods (10 ms): fine
        if k % 5 == 0:
            fw.on_frame(encode(HeartbeatHost(k & 0xFF), NODE))
        fw.on_frame(encode_setpoint(NODE, fb.seq, [0, 0, 0]))
        fb = feedback(fw.on_period_boundary())
    assert fw.state == DriveState.ENABLED and fw.counters.host_heartbeats == 6
    # The last heartbeat came 5 periods (10 ms) ago; silence of exactly 20 ms is tolerated,
    # the boundary after it (22 ms) faults.
    silent = 5
    while fw.state == DriveState.ENABLED:
        fw.on_frame(encode_setpoint(NODE, fb.seq, [0, 0, 0]))
        fb = feedback(fw.on_period_boundary())
        silent += 1
    assert silent == 11
    assert (fw.state, fw.fault_code) == (DriveState.FAULT, FaultCode.HOST_HEARTBEAT_LOST)


@pytest.mark.parametrize("kind", ["motor", "tf"])
def test_configure_new_period_keeps_the_plant_state(kind: str) -> None:
    """Rebuilding the plant for a new T, n keeps angle and velocity: no encoder jump."""
    from firmware_sim.__main__ import make_plant_factory

    tf = {"tf_num": [1 / DMB1045.inertia_kgm2], "tf_den": [1.0, 0.0, 0.0]} if kind == "tf" else {}
    factory = make_plant_factory(friction=False, current_lag=False, **tf)  # type: ignore[arg-type]
    fw = DriveFirmware(NODE, factory(0.002, 3), period_s=0.002, n=3, torque_limit_nm=30.0,
                       watchdog_periods=5, plant_factory=factory)
    fb = boot_enable(fw)
    for _ in range(20):
        fw.on_frame(encode_setpoint(NODE, fb.seq, [2000, 2000, 2000]))
        fb = feedback(fw.on_period_boundary())
    command(fw, Opcode.TORQUE_OFF)
    before = [feedback(fw.on_period_boundary()).position_counts for _ in range(3)]
    step = before[2] - before[1]  # coasting (no friction): constant counts per 2 ms
    st = command(fw, Opcode.CONFIGURE, period_us=1000, n=2, watchdog_periods=5,
                 torque_limit_mnm=10_000)
    assert st.result == Result.OK and fw.n == 2
    after = feedback(fw.on_period_boundary()).position_counts
    assert abs(after - before[2] - step / 2) <= 1  # half a 2 ms step in 1 ms
    assert fw.time_s == pytest.approx(0.002 * (fb.seq + 3) + 0.001)


def test_implausible_encoder_jump_faults_encoder_and_reports_the_count() -> None:
    """encoder_jump_limit_counts: motion up to the limit per period passes, a larger jump faults.

    PROTOCOL.md "Encoder glitches": the Status (FAULT, ENCODER) goes out before the Feedback,
    which carries the jumped count and the FAULT flag; torque is off from that boundary on.
    """
    fw = make(watchdog=100, encoder_jump_limit_counts=500)
    fb = boot_enable(fw)
    enc = plant(fw)
    for _ in range(20):  # 500 counts per period is still plausible motion (|Δ| <= limit)
        fw.on_frame(encode_setpoint(NODE, fb.seq, [1000, 1000, 1000]))
        enc.counts += 500
        fb = feedback(fw.on_period_boundary())
        assert fw.state == DriveState.ENABLED and not fb.flags & FeedbackFlags.FAULT
    fw.on_frame(encode_setpoint(NODE, fb.seq, [1000, 1000, 1000]))
    enc.counts += 501
    out = msgs(fw.on_period_boundary())
    kinds = [type(m).__name__ for m in out]
    assert kinds[:2] == ["Status", "Feedback"]
    status, fb = out[0], out[1]
    assert isinstance(status, Status) and isinstance(fb, Feedback)
    assert (status.state, status.fault_code) == (DriveState.FAULT, FaultCode.ENCODER)
    assert fb.flags & FeedbackFlags.FAULT and fb.position_counts == 20 * 500 + 501
    assert fw.applied_torques_nm == (0.0, 0.0, 0.0)
    assert fw.counters.encoder_jumps == fw.counters.faults == 1
    feedback(fw.on_period_boundary())
    assert plant(fw).periods[-1] == (0.0, 0.0, 0.0)  # the faulting period played no torque
    # Latched until reset; the check keeps tracking the count meanwhile (no second fault).
    enc.counts += 100
    feedback(fw.on_period_boundary())
    assert command(fw, Opcode.FAULT_RESET).result == Result.OK
    assert command(fw, Opcode.ENABLE).result == Result.OK
    fb = feedback(fw.on_period_boundary())
    assert fw.state == DriveState.ENABLED and fw.counters.encoder_jumps == 1
    fw.check_counters()


def test_encoder_glitches_fault_only_beyond_the_jump_limit() -> None:
    """Injected glitches of ±1000 counts: a 2000-count limit lets them through (a glitch and
    the return from it differ by at most 2000); a 999-count limit faults at the first one."""
    cfg = FaultConfig(seed=5, glitch_rate=0.3, glitch_counts=1000)
    tolerant = make(watchdog=100, faults=FaultInjector(cfg), encoder_jump_limit_counts=2000)
    fb = boot_enable(tolerant)
    for _ in range(100):
        tolerant.on_frame(encode_setpoint(NODE, fb.seq, [0, 0, 0]))
        fb = feedback(tolerant.on_period_boundary())
    assert tolerant.state == DriveState.ENABLED and tolerant.counters.encoder_glitches > 10
    assert tolerant.counters.encoder_jumps == 0

    strict = make(watchdog=100, faults=FaultInjector(cfg), encoder_jump_limit_counts=999)
    positions = [feedback(strict.on_period_boundary()).position_counts]  # boot
    command(strict, Opcode.ENABLE)
    states = [strict.state]
    while strict.state == DriveState.ENABLED and len(positions) < 100:
        fb = feedback(strict.on_period_boundary())
        positions.append(fb.position_counts)
        states.append(strict.state)
        strict.on_frame(encode_setpoint(NODE, fb.seq, [0, 0, 0]))
    # the fault comes at the first latch more than 999 counts from the previous one
    first_jump = next(k for k in range(1, len(positions))
                      if abs(positions[k] - positions[k - 1]) > 999)
    assert first_jump == len(positions) - 1 and DriveState.FAULT not in states[:-1]
    assert (strict.state, strict.fault_code) == (DriveState.FAULT, FaultCode.ENCODER)
    assert strict.counters.encoder_jumps == 1 and strict.counters.encoder_glitches >= 1
