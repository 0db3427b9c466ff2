"""The drive contract (docs/architecture.md, drivers/PROTOCOL.md), run on every backend.

Each test states the documented reaction it checks. Backends: see ``conftest.py``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest

from drivers.client import DriveClient
from drivers.errors import DriveFault, DriveRefused
from drivers.protocol import (
    DriveState,
    FaultCode,
    FeedbackFlags,
    Opcode,
    Result,
    encode_setpoint,
)
from drivers.units import COUNTS_PER_REV
from firmware_sim.faults import FaultConfig
from firmware_sim.motor import DMB1045
from hil.design.ndelay import NDelayModel, ndelay_model

Start = Callable[..., Any]  # conftest.start_drive: (**DriveOptions) -> DriveUnderTest
J_KGM2 = DMB1045.inertia_kgm2  # rotor inertia (Mizuno 2007, Table 1)


def test_state_machine_refuses_wrong_state_commands(start_drive: Start) -> None:
    """boot → disabled → enabled → disabled; every Command answered, refusals explicit."""
    dut = start_drive()
    host = dut.host
    hb = host.heartbeat()
    assert hb.state == DriveState.DISABLED
    st = host.command(Opcode.FAULT_RESET)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.DISABLED)
    st = host.configure(0.002, 3, 0.0, 5)
    assert st.result == Result.BAD_ARGUMENT  # zero torque limit
    st = host.configure(0.002, 0, 10.0, 5)
    assert st.result == Result.BAD_ARGUMENT  # n = 0
    st = host.configure(0.002, 3, 10.0, 0)
    assert st.result == Result.BAD_ARGUMENT  # watchdog 0
    st = host.configure(0.002, 3, 10.0, 5)
    assert (st.result, st.state) == (Result.OK, DriveState.DISABLED)
    fb = host.enable()
    assert fb.flags & FeedbackFlags.ENABLED and not fb.flags & FeedbackFlags.FAULT
    st = host.configure(0.002, 3, 10.0, 5)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.ENABLED)
    st = host.command(Opcode.FAULT_RESET)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.ENABLED)
    st = host.command(Opcode.TORQUE_OFF)
    assert (st.result, st.state) == (Result.OK, DriveState.DISABLED)
    fb = host.feedback()
    assert not fb.flags & FeedbackFlags.ENABLED
    assert host.command(Opcode.TORQUE_OFF).result == Result.OK  # torque-off is never refused
    hb = host.heartbeat()
    assert (hb.period_us, hb.n, hb.watchdog_periods, hb.torque_limit_mnm) == (2000, 3, 5, 10_000)


def _linear_plant(kind: str) -> tuple[dict[str, object], list[float], list[float]]:
    if kind == "tf":  # J s^2 + b s: the DMB1045 with viscous friction, as an LtiPlant
        num, den = [1.0 / J_KGM2], [1.0, 0.01 / J_KGM2, 0.0]
        return {"tf_num": num, "tf_den": den}, num, den
    # MotorPlant with friction and current lag off is exactly 1/(J s^2).
    return {}, [1.0 / J_KGM2], [1.0, 0.0, 0.0]


@pytest.mark.parametrize(("kind", "n"), [("tf", 3), ("motor", 3), ("tf", 5)])
def test_playout_equals_exact_ndelay_model_with_d_2(start_drive: Start, kind: str, n: int) -> None:
    """Encoder trajectory == Mizuno eq. (6) with the B_j of eq. (8) and d = 2, to rounding.

    The setpoint answering Feedback i acts over [(i+1)T, (i+2)T), u_j on the j-th T/n: one
    period of sampling delay plus one of transport (docs/architecture.md). Quantisation: torques are
    whole mN·m on the wire, positions whole counts (floor) — so the tolerance is one count.
    """
    opts, num, den = _linear_plant(kind)
    dut = start_drive(emulator_only=True, n=n, **opts)
    host = dut.host
    rng = np.random.default_rng(20070 + n)
    periods = 250
    fb = host.enable()
    start = host.unwrapper.counts
    sent: list[list[int]] = []
    counts = [0]
    for _ in range(periods):
        u = [int(v) for v in rng.integers(-3000, 3001, size=n)]
        host.setpoint(fb.seq, u)
        sent.append(u)
        prev = fb.seq
        fb = host.feedback()
        assert fb.applied_seq == prev and not fb.flags & FeedbackFlags.MISSED
        counts.append(host.unwrapper.counts - start)
    m1 = ndelay_model(num, den, 0.002, n)
    model = NDelayModel(m1.a, m1.b, 2, 0.002, n)
    u_nm = np.array([*sent, [0] * n], dtype=np.float64) * 1e-3
    y_rad = model.simulate(u_nm)
    expected = np.floor(y_rad * COUNTS_PER_REV / (2 * math.pi)).astype(np.int64)
    got = np.array(counts, dtype=np.int64)
    assert np.max(np.abs(got)) > 1000  # the motor really moved
    assert np.max(np.abs(got - expected)) <= 1
    assert np.mean(got == expected) > 0.95


def test_miss_holds_last_value_and_watchdog_faults_until_reset(start_drive: Start) -> None:
    """A missing setpoint: MISSED, hold; watchdog_periods in a row: FAULT(WATCHDOG), latched."""
    dut = start_drive(watchdog_periods=2)
    host = dut.host
    fb = host.enable()
    host.setpoint(fb.seq, [100, 200, 300])
    prev = fb.seq
    fb = host.feedback()
    assert fb.applied_seq == prev and fb.consecutive_misses == 0
    fb = host.feedback()  # Feedback answered by nobody → the next period misses
    assert fb.flags & FeedbackFlags.MISSED and fb.flags & FeedbackFlags.ENABLED
    assert fb.consecutive_misses == 1 and fb.applied_seq == prev
    fb = host.feedback()
    assert fb.flags & FeedbackFlags.MISSED and fb.flags & FeedbackFlags.FAULT
    assert fb.consecutive_misses == 2 and not fb.flags & FeedbackFlags.ENABLED
    st = host.statuses[-1]  # unsolicited, sent just before the Feedback that shows the fault
    assert (st.state, st.fault_code, st.reply_opcode) == (DriveState.FAULT, FaultCode.WATCHDOG, 0)
    assert st.total_misses == 2
    st = host.command(Opcode.ENABLE)
    assert (st.result, st.state) == (Result.WRONG_STATE, DriveState.FAULT)
    host.setpoint(host.feedback().seq, [1000, 1000, 1000])  # ignored while faulted
    st = host.command(Opcode.FAULT_RESET)
    assert (st.result, st.state, st.fault_code) == (Result.OK, DriveState.DISABLED, FaultCode.NONE)
    fb = host.enable()
    host.setpoint(fb.seq, [0, 0, 0])
    prev = fb.seq
    fb = host.feedback()
    assert fb.applied_seq == prev and not fb.flags & (FeedbackFlags.MISSED | FeedbackFlags.FAULT)
    host.command(Opcode.TORQUE_OFF)
    if dut.backend != "env":
        c = dut.counters()["firmware"]
        assert (c["misses"], c["faults"], c["ignored"]) == (2, 1, 1)
        assert c["expected"] == c["applied"] + c["misses"]


def test_e2e_rejection_nothing_bad_applied_counters_add_up(start_drive: Start) -> None:
    """CRC, length, stale seq, duplicates, late frames: dropped, counted, never applied."""
    dut = start_drive(emulator_only=True, tf_num=[1.0 / J_KGM2], tf_den=[1.0, 0.0, 0.0],
                      watchdog_periods=10)
    host = dut.host
    node = dut.node
    fb = host.enable()
    def good(seq: int, u: list[int]) -> can.Message:
        return encode_setpoint(node, seq, u)

    # 1. A corrupted copy (one flipped bit) then the good frame: the good one is applied.
    f = good(fb.seq, [500, 500, 500])
    bad = can.Message(arbitration_id=f.arbitration_id, is_extended_id=False,
                      data=bytes([f.data[0], f.data[1], f.data[2] ^ 0x10, *f.data[3:]]))
    host.send(bad)
    host.send(f)
    prev, fb = fb.seq, host.feedback()
    assert fb.applied_seq == prev and not fb.flags & FeedbackFlags.MISSED
    # 2. Wrong length and a stale seq, then the good frame.
    f = good(fb.seq, [-200, 0, 200])
    host.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=False,
                          data=bytes(f.data[:7])))
    host.send(good((fb.seq + 100) & 0xFF, [3000, 3000, 3000]))
    host.send(f)
    prev, fb = fb.seq, host.feedback()
    assert fb.applied_seq == prev and not fb.flags & FeedbackFlags.MISSED
    # 3. Good frame, then a duplicate with other content: the first one is kept.
    host.send(good(fb.seq, [100, 100, 100]))
    host.send(good(fb.seq, [-3000, -3000, -3000]))
    prev, fb = fb.seq, host.feedback()
    assert fb.applied_seq == prev
    # 4. Nothing for this Feedback (a miss), then its answer after the next Feedback: late.
    missed_seq = fb.seq
    fb = host.feedback()
    assert fb.flags & FeedbackFlags.MISSED and fb.applied_seq == prev
    host.send(good(missed_seq, [3000, 3000, 3000]))
    host.send(good(fb.seq, [0, 0, 0]))
    prev, fb = fb.seq, host.feedback()
    assert fb.applied_seq == prev and not fb.flags & FeedbackFlags.MISSED
    end_counts = host.unwrapper.counts
    host.command(Opcode.TORQUE_OFF)
    applied = [(0, [500] * 3), (1, [-200, 0, 200]), (2, [100] * 3), (3, [100] * 3), (4, [0] * 3)]
    report = dut.counters()
    c = report["firmware"]
    assert (c["crc_errors"], c["length_errors"], c["stale"], c["duplicates"], c["late"]) == (
        1, 1, 1, 1, 1)
    assert (c["accepted"], c["misses"]) == (4, 1)
    assert c["setpoints_rx"] == (c["accepted"] + c["crc_errors"] + c["length_errors"]
                                 + c["stale"] + c["duplicates"] + c["late"] + c["ignored"])
    # Only the good torques moved the motor: the position equals the model's with them
    # (a hold of u_3 = 100 mN·m in the missed period).
    model = ndelay_model([1.0 / J_KGM2], [1.0, 0.0, 0.0], 0.002, 3)
    u = np.array([a[1] for a in applied] + [[0, 0, 0]], dtype=np.float64) * 1e-3
    y = NDelayModel(model.a, model.b, 2, 0.002, 3).simulate(u)[-1]
    assert abs(end_counts - math.floor(y * COUNTS_PER_REV / (2 * math.pi))) <= 1


def test_torque_clamped_to_configured_limit_and_flagged(start_drive: Start) -> None:
    dut = start_drive()
    host = dut.host
    assert host.configure(0.002, 3, 2.0, 5).result == Result.OK
    fb = host.enable()
    host.setpoint(fb.seq, [2500, -2000, 0])
    fb = host.feedback()
    assert fb.flags & FeedbackFlags.TORQUE_CLAMPED
    host.setpoint(fb.seq, [2000, -2000, 0])
    fb = host.feedback()
    assert not fb.flags & FeedbackFlags.TORQUE_CLAMPED
    host.setpoint(fb.seq, [0, 0, 0])
    fb = host.feedback()
    host.command(Opcode.TORQUE_OFF)
    if dut.backend != "env":
        assert dut.counters()["firmware"]["clamped"] == 1


def test_encoder_exact_over_ten_thousand_revolutions_with_int32_wrap(start_drive: Start) -> None:
    """±10^4 rev = ±6.55e9 counts: the int32 wire value wraps; unwrapped it stays exact."""
    k = 2.0e5  # y' = k u: 30 N·m → 6e6 rad/s, ~1900 rev per 2 ms period (< 2^31 counts)
    dut = start_drive(emulator_only=True, tf_num=[k], tf_den=[1.0, 0.0])
    host = dut.host
    fb = host.enable()
    cpr = COUNTS_PER_REV / (2 * math.pi)
    y_rad = 0.0
    u_queue = [0.0]  # d = 2: the torque sent now acts over the period after the next
    start = host.unwrapper.counts
    peak_pos = peak_neg = 0
    wrapped = False
    plan = [30_000] * 6 + [-29_000] * 14 + [30_000] * 6  # partial sums never exactly 0
    for u_mnm in [*plan, 0, 0]:
        host.setpoint(fb.seq, [u_mnm] * 3)
        u_queue.append(u_mnm * 1e-3)
        fb = host.feedback()
        y_rad += k * u_queue.pop(0) * 0.002
        got = host.unwrapper.counts - start
        assert got == math.floor(y_rad * cpr)
        wrapped |= fb.position_counts != got + start
        peak_pos, peak_neg = max(peak_pos, got), min(peak_neg, got)
    assert peak_pos > 10_000 * COUNTS_PER_REV and peak_neg < -10_000 * COUNTS_PER_REV
    assert wrapped  # the wire value did wrap modulo 2^32
    host.command(Opcode.TORQUE_OFF)
    if dut.backend != "env":
        assert dut.counters()["encoder_counts"] == start + math.floor(y_rad * cpr)


def test_injected_drive_fault_and_bus_off(start_drive: Start) -> None:
    """fault_at_s → FAULT(INJECTED); bus-off while enabled → FAULT(BUS_OFF), told on recovery."""
    faults = FaultConfig(fault_at_s=0.2, bus_off=((0.4, 0.45),))
    dut = start_drive(emulator_only=True, faults=faults)
    host = dut.host
    fb = host.enable()
    while True:  # answer every Feedback until the injected fault
        host.setpoint(fb.seq, [0, 0, 0])
        fb = host.feedback()
        if fb.flags & FeedbackFlags.FAULT:
            break
        assert not fb.flags & FeedbackFlags.MISSED
    st = host.statuses[-1]  # unsolicited, sent just before the Feedback that shows the fault
    assert (st.state, st.fault_code) == (DriveState.FAULT, FaultCode.INJECTED)
    assert host.command(Opcode.FAULT_RESET).result == Result.OK
    fb = host.enable()
    seqs = []
    while True:
        host.setpoint(fb.seq, [0, 0, 0])
        fb = host.feedback()
        seqs.append(fb.seq)
        if fb.flags & FeedbackFlags.FAULT:
            break
    # The drive went silent for 25 periods (bus-off) and came back faulted with BUS_OFF.
    gaps = [(b - a) & 0xFF for a, b in itertools.pairwise(seqs)]
    assert max(gaps) >= 25
    st = host.statuses[-1]  # the BUS_OFF Status was lost on the bus; repeated on recovery
    assert (st.state, st.fault_code, st.reply_opcode) == (DriveState.FAULT, FaultCode.BUS_OFF, 0)
    report = dut.counters()
    assert report["faults"]["drive_faults"] == 1 and report["faults"]["bus_off_tx"] > 25
    assert report["firmware"]["faults"] == 2


def test_random_faults_every_bad_input_counted(start_drive: Start, backend: str) -> None:
    """Drops, duplicates and bit flips both ways, encoder glitches: all caught and counted.

    The injector is seeded, so the run is the same every time (seed 11 lets the ENABLE
    command and its Status reply through).
    """
    if backend == "pty":
        pytest.skip("rate-based loss makes the subprocess wait out its lockstep timeout per "
                    "lost setpoint; the same firmware and injector are covered in-process")
    cfg = FaultConfig(seed=11, drop_rx=0.03, drop_tx=0.03, duplicate_rate=0.05,
                      corrupt_rate=0.05, glitch_rate=0.01, glitch_counts=5000)
    dut = start_drive(emulator_only=True, faults=cfg, watchdog_periods=50)
    host = dut.host
    fb = host.enable()
    sent = 0
    for _ in range(2000):
        host.setpoint(fb.seq, [10, 10, 10])
        sent += 1
        fb = host.feedback()
    report = dut.counters()
    c, fc = report["firmware"], report["faults"]
    # Every frame the host sent (ENABLE + setpoints) reached the firmware once, twice or not.
    assert c["setpoints_rx"] + c["commands_rx"] == 1 + sent - fc["dropped_rx"] + fc["duplicated_rx"]
    assert c["crc_errors"] == fc["corrupted_rx"] > 10  # CRC-8 catches every single-bit flip
    assert 0 < host.bad_frames <= fc["corrupted_tx"]  # and the host's decoder too
    assert c["duplicates"] > 10 and c["stale"] == 0
    assert c["expected"] == c["applied"] + c["misses"] and c["misses"] > 50
    assert c["applied"] > 0.8 * c["expected"]
    assert c["faults"] == 0 and c["encoder_glitches"] == fc["glitches"] > 5


def test_drive_client_closed_loop_then_typed_watchdog_fault(start_drive: Start) -> None:
    """The host-side DriveClient: heartbeat, configure, enable, a PD loop, DriveFault(WATCHDOG).

    PD on the DMB1045 inertia (J = 23e-3 kg·m², friction off), designed for the d = 2 wire
    delay: k_p = 50 N·m/rad, k_d = 3 N·m·s/rad (ω_n ≈ 47 rad/s, ζ ≈ 1.4; 4 ms of delay is
    0.19 rad of phase at ω_n). A 0.5 rad step settles within 1e-3 rad in 1 s.
    """
    dut = start_drive(watchdog_periods=2)
    client = DriveClient(dut.host.bus, dut.node)
    client.wait_heartbeat(timeout_s=5.0)
    client.configure(0.002, 3, 30.0, 2, timeout_s=5.0)
    with pytest.raises(DriveRefused) as refused:
        client.reset_fault(timeout_s=5.0)
    assert refused.value.result_code == Result.WRONG_STATE
    client.enable(timeout_s=5.0)
    fb = client.recv_feedback(timeout_s=5.0)
    assert client.position_rad is not None
    y0 = client.position_rad
    target, prev = y0 + 0.5, y0
    for _ in range(500):
        y = client.position_rad
        u = 50.0 * (target - y) - 3.0 * (y - prev) / 0.002
        prev = y
        client.send_setpoint(fb.seq, [u, u, u])
        fb = client.recv_feedback(timeout_s=5.0)
        assert not fb.flags & FeedbackFlags.MISSED
    assert abs(client.position_rad - target) < 1e-3
    # Stop answering: after watchdog_periods misses the client raises the typed fault.
    with pytest.raises(DriveFault) as fault:
        for _ in range(10):
            client.recv_feedback(timeout_s=5.0)
    assert fault.value.fault_code == FaultCode.WATCHDOG
    assert client.torque_off(timeout_s=5.0)
    client.reset_fault(timeout_s=5.0)
    assert client.state == DriveState.DISABLED
