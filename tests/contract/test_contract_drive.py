"""The drive contract (docs/architecture.md, drivers/PROTOCOL.md, drivers/CIA402.md), run on
both protocols and every backend of each (``conftest.py``).

Each case states the documented reaction it checks. A case that means the same on both wires
is written once against the protocol-neutral :class:`~tests.contract.conftest.Port`; where the
mechanism differs (the state machine: Commands vs controlword and SDO) the case checks each
protocol's own; a case that has no meaning on a protocol is skipped there with the reason
(``pytest -rs tests/contract`` lists them).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest
from contract_drives import DriveUnderTest, only_on

from drivers.cia402.client import Cia402Client, Cia402Fault
from drivers.cia402.objects import Index, PowerState
from drivers.client import DriveClient
from drivers.errors import DriveFault, DriveRefused, DriveStateLost
from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    FeedbackFlags,
    Opcode,
    Result,
    encode,
    encode_setpoint,
)
from drivers.units import COUNTS_PER_REV
from firmware_sim.faults import FaultConfig
from firmware_sim.motor import DMB1045
from hil.design.ndelay import NDelayModel, ndelay_model

Start = Callable[..., DriveUnderTest]  # conftest.start_drive: (**DriveOptions) -> DriveUnderTest
J_KGM2 = DMB1045.inertia_kgm2  # rotor inertia (Mizuno 2007, Table 1)

NO_CRC_NO_SEQ = ("CiA 402 process data carries no CRC and no sequence number of its own "
                 "(CAN's CRC drops a corrupted frame before the drive sees it), so there is "
                 "nothing to reject or count a bit flip, stale or late frame by; what CANopen "
                 "checks instead: drivers/CIA402.md, 'Supervision'")


def period_for(n: int, nominal_s: float = 0.002) -> float:
    """The period nearest ``nominal_s`` whose T/n is whole 10 µs (T/n of 256..2550 µs:
    CiA 402's interpolation period 0x60C2 is value × 10^index s with value 1..255; the hil
    protocol takes any whole µs), so one case runs with the same T on both."""
    return round(nominal_s * 1e5 / n) * n * 1e-5


# ---------------------------------------------------------------------------- state machine
def test_state_machine_refuses_wrong_state_commands(start_drive: Start, protocol: str) -> None:
    """Bring-up, enabled, back out; every request answered, refusals explicit, torque-off never
    refused. Each protocol's own state machine: the hil protocol's Commands and their Result
    codes; CiA 402's power states by controlword, SDO aborts at the write."""
    dut = start_drive()
    if protocol == "hil":
        _hil_state_machine(dut)
    else:
        _cia402_state_machine(dut)


def _hil_state_machine(dut: DriveUnderTest) -> None:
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


def _cia402_state_machine(dut: DriveUnderTest) -> None:
    cl = dut.cia402.client
    cl.prepare(0.002, 2, 20.0, 5)
    assert cl.read_statusword() == PowerState.OPERATION_ENABLED
    with pytest.raises(DriveRefused, match="0x1006") as err:
        cl._sdo_write(Index.CYCLE_PERIOD_US, None, 500)  # comm parameters: not while enabled
    assert err.value.result_code == 0x08000022
    assert cl.quick_stop() == PowerState.QUICK_STOP_ACTIVE
    assert cl._controlword(0x000F) == PowerState.QUICK_STOP_ACTIVE
    assert cl._controlword(0x0000) == PowerState.SWITCH_ON_DISABLED
    assert cl._controlword(0x0080) == PowerState.SWITCH_ON_DISABLED  # reset outside FAULT
    assert cl._sdo_read(Index.MAX_TORQUE) == round(20e6 / cl._rated_mnm)
    assert cl.torque_off()  # never refused, whatever the state
    assert cl.read_statusword() == PowerState.READY_TO_SWITCH_ON  # shutdown: no torque


# ---------------------------------------------------------------------------- playout timing
def _linear_plant(kind: str) -> tuple[dict[str, object], list[float], list[float]]:
    if kind == "tf":  # J s^2 + b s: the DMB1045 with viscous friction, as an LtiPlant
        num, den = [1.0 / J_KGM2], [1.0, 0.01 / J_KGM2, 0.0]
        return {"tf_num": num, "tf_den": den}, num, den
    # MotorPlant with friction and current lag off is exactly 1/(J s^2).
    return {}, [1.0 / J_KGM2], [1.0, 0.0, 0.0]


@pytest.mark.parametrize(("kind", "n", "latency_s"),
                         [("tf", 3, 0.0), ("motor", 3, 0.0), ("tf", 5, 0.0), ("motor", 2, 2e-4)])
def test_playout_equals_exact_ndelay_model_with_d_2(start_drive: Start, kind: str, n: int,
                                                    latency_s: float) -> None:
    """Encoder trajectory == Mizuno eq. (6) with the B_j of eq. (8) and d = 2, to rounding,
    also with injected latency + jitter (0.2 + 0.2 ms, every frame, both ways).

    The setpoint answering Feedback i acts over [(i+1)T, (i+2)T), u_j on the j-th T/n: one
    period of sampling delay plus one of transport (docs/architecture.md; on CiA 402 the RPDO
    before SYNC c is latched at c, drivers/CIA402.md). Quantisation: torques are whole mN·m
    on the wire, positions whole counts (floor) — so the tolerance is one count.
    """
    opts, num, den = _linear_plant(kind)
    period_s = period_for(n)
    faults = FaultConfig(seed=1, latency_s=latency_s, jitter_s=latency_s)
    dut = start_drive(emulator_only=True, n=n, period_s=period_s, faults=faults, **opts)
    port = dut.port
    rng = np.random.default_rng(20070 + n)
    periods = 150
    fb = port.start(period_s, n, 30.0, 5)
    start = port.counts
    sent: list[list[int]] = []
    counts = [0]
    for _ in range(periods):
        u = [int(v) for v in rng.integers(-3000, 3001, size=n)]
        port.setpoint(fb.seq, u)
        sent.append(u)
        fb = port.feedback()
        assert not fb.flags & FeedbackFlags.MISSED
        counts.append(port.counts - start)
    m1 = ndelay_model(num, den, period_s, n)
    model = NDelayModel(m1.a, m1.b, 2, period_s, n)
    u_nm = np.array([*sent, [0] * n], dtype=np.float64) * 1e-3
    y_rad = model.simulate(u_nm)
    expected = np.floor(y_rad * COUNTS_PER_REV / (2 * math.pi)).astype(np.int64)
    got = np.array(counts, dtype=np.int64)
    assert np.max(np.abs(got)) > 1000  # the motor really moved
    assert np.max(np.abs(got - expected)) <= 1
    assert np.mean(got == expected) > 0.95
    port.torque_off()
    report = dut.counters()
    drive = report["drive"]
    per_period = n if dut.protocol == "cia402" else 1  # CiA 402 counts latches (SYNCs)
    assert drive["misses"] == 0 and drive["applied"] == drive["expected"] >= periods * per_period
    if latency_s and dut.backend != "lockstep":
        if dut.protocol == "cia402":  # (its emulator process counts what it delayed)
            assert report["delayed_frames"] > periods * n
        assert report["faults"]["dropped_rx"] == report["faults"]["dropped_tx"] == 0


FLOOD_PER_PERIOD = 16
"""Foreign frames between two periods: 8,000 frames/s at T = 2 ms, what a 1 Mbit/s bus
carries at most with 8-byte frames (the flood of issue 16 was 6,800/s)."""


def _foreign_frames(protocol: str, k: int) -> list[can.Message]:
    """Node 2's periodic traffic: a drive beside ours on the same bus."""
    if protocol == "hil":  # its setpoints (valid, CRC and all) and a Feedback-sized frame
        return [encode_setpoint(2, k & 0xFF, [3000, -3000, 3000]),
                can.Message(arbitration_id=0x032, data=bytes(8), is_extended_id=False)]
    return [can.Message(arbitration_id=0x202, data=b"\x88\x13", is_extended_id=False),
            can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False)]


def test_a_flood_of_foreign_frames_between_periods_changes_nothing(start_drive: Start,
                                                                   protocol: str) -> None:
    """Another node's traffic at a saturated bus' rate, injected between periods: the drive
    ignores it (its acceptance filter, or not its COB-IDs), no miss, and the trajectory is
    the exact n-delay model's, as without it."""
    n = 3 if protocol == "hil" else 2
    _, num, den = _linear_plant("motor")  # the MotorPlant, friction and current lag off
    dut = start_drive(emulator_only=True, n=n)
    if dut.other is None:
        pytest.skip("needs a second participant on the bus (pty has one client)")
    port = dut.port
    fb = port.start(0.002, n, 30.0, 5)
    start = port.counts
    other = dut.other()
    rng = np.random.default_rng(6800)
    periods = 100
    sent: list[list[int]] = []
    counts = [0]
    try:
        for k in range(periods):
            frames = _foreign_frames(protocol, k)
            for j in range(FLOOD_PER_PERIOD):
                other.send(frames[j % len(frames)])
            u = [int(v) for v in rng.integers(-3000, 3001, size=n)]
            port.setpoint(fb.seq, u)
            sent.append(u)
            fb = port.feedback()
            assert not fb.flags & FeedbackFlags.MISSED
            counts.append(port.counts - start)
    finally:
        other.shutdown()
    m1 = ndelay_model(num, den, 0.002, n)
    y = NDelayModel(m1.a, m1.b, 2, 0.002, n).simulate(
        np.array([*sent, [0] * n], dtype=np.float64) * 1e-3)
    expected = np.floor(y * COUNTS_PER_REV / (2 * math.pi)).astype(np.int64)
    got = np.array(counts, dtype=np.int64)
    assert np.max(np.abs(got)) > 1000 and np.max(np.abs(got - expected)) <= 1
    port.torque_off()
    report = dut.counters()
    assert report["drive"]["misses"] == 0
    if dut.emulator is not None:  # the hil emulator counts what its filter let through
        assert dut.emulator.counters.foreign_frames == FLOOD_PER_PERIOD * periods
    if dut.backend == "socketcand":  # the CiA 402 drive's acceptance filter (its COB-IDs):
        # the hub refused the flood before the drive's loop saw it (n SYNCs + n RPDOs a
        # period, the bring-up's SDO and the heartbeats; the flood alone would be 1,600)
        assert report["frames_rx"] < periods * 2 * n + 200


# ---------------------------------------------------------------------------- misses, watchdog
def test_miss_holds_last_value_and_watchdog_faults_until_reset(start_drive: Start,
                                                               protocol: str) -> None:
    """A missing answer: MISSED, the drive holds; watchdog_periods in a row: FAULT(WATCHDOG),
    latched: no enable until a fault reset, then the drive runs again."""
    n = 3 if protocol == "hil" else 2
    dut = start_drive(watchdog_periods=2, n=n)
    port = dut.port
    fb = port.start(0.002, n, 30.0, 2)
    port.setpoint(fb.seq, [100, 200, 300][:n])
    prev = fb.seq
    fb = port.feedback()
    assert fb.applied_seq == prev and fb.consecutive_misses == 0
    fb = port.feedback()  # Feedback answered by nobody → the next period misses
    assert fb.flags & FeedbackFlags.MISSED and fb.flags & FeedbackFlags.ENABLED
    assert fb.consecutive_misses == 1 and fb.applied_seq == prev
    with pytest.raises(DriveFault) as err:
        for _ in range(3):
            port.feedback()
    assert err.value.fault_code == FaultCode.WATCHDOG
    if protocol == "hil":  # the faulting Feedback carries the second miss; Status the total
        st = dut.host.statuses[-1]
        assert (st.state, st.fault_code, st.reply_opcode) == (
            DriveState.FAULT, FaultCode.WATCHDOG, 0)
        assert st.total_misses == 2
    else:  # the drive's own report of the held latches: the miss mask, and EMCY 0x8250
        assert isinstance(err.value, Cia402Fault) and err.value.emcy_code == 0x8250
        assert dut.cia402.client.read_statusword() == PowerState.FAULT
    with pytest.raises((DriveRefused, DriveFault)):
        port.start(0.002, n, 30.0, 2)  # latched: no enable without a fault reset
    port.reset_fault()
    fb = port.start(0.002, n, 30.0, 2)
    port.setpoint(fb.seq, [0] * n)
    prev = fb.seq
    fb = port.feedback()
    assert fb.applied_seq == prev and not fb.flags & (FeedbackFlags.MISSED | FeedbackFlags.FAULT)
    port.torque_off()
    if dut.backend != "env":
        c = dut.counters()["drive"]
        assert c["faults"] == 1 and c["expected"] == c["applied"] + c["misses"]
        if protocol == "hil":
            assert c["misses"] == 2  # a hil miss is a period
        else:
            assert c["max_consecutive_misses"] == 2 * n  # a CiA 402 miss is a latch


def test_e2e_rejection_nothing_bad_applied_counters_add_up(start_drive: Start,
                                                           protocol: str) -> None:
    """CRC, length, stale seq, duplicates, late frames: dropped, counted, never applied."""
    only_on(protocol, "hil", NO_CRC_NO_SEQ)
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
    c = report["drive"]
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


# ---------------------------------------------------------------------------- limits, encoder
def test_torque_clamped_to_configured_limit_and_flagged(start_drive: Start) -> None:
    """Torques beyond the configured limit play at the limit; the Feedback answering them
    says TORQUE_CLAMPED (CiA 402: 0x6072 max torque); the drive counts each clamp."""
    dut = start_drive(n=2)
    port = dut.port
    fb = port.start(0.002, 2, 2.0, 5)
    port.setpoint(fb.seq, [2500, -2000])
    fb = port.feedback()
    assert fb.flags & FeedbackFlags.TORQUE_CLAMPED
    port.setpoint(fb.seq, [2000, -2000])
    fb = port.feedback()
    port.setpoint(fb.seq, [0, 0])
    fb = port.feedback()
    assert not fb.flags & FeedbackFlags.TORQUE_CLAMPED  # the limit itself is not clamped
    port.torque_off()
    if dut.backend != "env":
        assert dut.counters()["drive"]["clamped"] == 1


def test_encoder_exact_over_ten_thousand_revolutions_with_int32_wrap(start_drive: Start,
                                                                     protocol: str) -> None:
    """±10^4 rev = ±6.55e9 counts: the int32 wire value (CiA 402: 0x6064) wraps; unwrapped
    it stays exact."""
    k = 2.0e5  # y' = k u: 30 N·m → 6e6 rad/s, ~1900 rev per 2 ms period (< 2^31 counts)
    dut = start_drive(emulator_only=True, n=2, tf_num=[k], tf_den=[1.0, 0.0])
    if protocol == "cia402":
        # This plant's speed (~5.7e7 rpm) is far above the emulated drive's 0x6080: the
        # position-step check (tests/test_cia402_supervision.py) gets this plant's bound.
        dut.cia402.client.max_speed_rpm = 1e9
    port = dut.port
    fb = port.start(0.002, 2, 30.0, 5)
    cpr = COUNTS_PER_REV / (2 * math.pi)
    y_rad = 0.0
    u_queue = [0.0]  # d = 2: the torque sent now acts over the period after the next
    start = port.counts
    peak_pos = peak_neg = 0
    wrapped = False
    plan = [30_000] * 6 + [-29_000] * 14 + [30_000] * 6  # partial sums never exactly 0
    for u_mnm in [*plan, 0, 0]:
        port.setpoint(fb.seq, [u_mnm] * 2)
        u_queue.append(u_mnm * 1e-3)
        fb = port.feedback()
        y_rad += k * u_queue.pop(0) * 0.002
        got = port.counts - start
        assert got == math.floor(y_rad * cpr)
        wrapped |= fb.position_counts != got + start
        peak_pos, peak_neg = max(peak_pos, got), min(peak_neg, got)
    assert peak_pos > 10_000 * COUNTS_PER_REV and peak_neg < -10_000 * COUNTS_PER_REV
    assert wrapped  # the wire value did wrap modulo 2^32
    port.torque_off()
    assert dut.counters()["encoder_counts"] == start + math.floor(y_rad * cpr)


# ---------------------------------------------------------------------------- faults
def test_injected_drive_fault_latched_until_reset(start_drive: Start, protocol: str) -> None:
    """fault_at_s → FAULT(INJECTED) (CiA 402: EMCY 0xFF00) ends the stream as a typed
    DriveFault; after a fault reset the drive enables and runs again."""
    n = 3 if protocol == "hil" else 2
    dut = start_drive(emulator_only=True, n=n, faults=FaultConfig(fault_at_s=0.2))
    port = dut.port
    fb = port.start(0.002, n, 30.0, 5)
    periods = 0
    with pytest.raises(DriveFault) as err:
        while periods < 200:  # answer every Feedback until the injected fault
            port.setpoint(fb.seq, [10] * n)
            fb = port.feedback()
            periods += 1
            assert not fb.flags & FeedbackFlags.MISSED
    assert err.value.fault_code == FaultCode.INJECTED
    assert 95 <= periods <= 101  # 0.2 s of 2 ms periods (the first ones after enable)
    if protocol == "hil":
        assert dut.host.statuses[-1].state == DriveState.FAULT
    else:
        assert isinstance(err.value, Cia402Fault) and err.value.emcy_code == 0xFF00
    port.reset_fault()
    fb = port.start(0.002, n, 30.0, 5)
    for _ in range(10):
        port.setpoint(fb.seq, [0] * n)
        fb = port.feedback()
        assert not fb.flags & (FeedbackFlags.MISSED | FeedbackFlags.FAULT)
    port.torque_off()
    report = dut.counters()
    assert report["drive"]["faults"] == 1 and report["faults"]["drive_faults"] == 1


def test_bus_off_faults_the_drive_and_is_told_on_recovery(start_drive: Start,
                                                          protocol: str) -> None:
    """Bus-off while enabled → FAULT(BUS_OFF), told by the Status repeated on recovery."""
    only_on(protocol, "hil", "a CiA 402 drive has no bus-off fault to tell on recovery: "
            "while it is off the bus it sees no SYNC, and the SYNC-loss watchdog faults it "
            "(EMCY 0x8100, tests/test_cia402.py::test_sync_loss_removes_torque)")
    dut = start_drive(emulator_only=True, faults=FaultConfig(bus_off=((0.2, 0.25),)))
    host = dut.host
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
    assert report["faults"]["bus_off_tx"] > 25 and report["drive"]["faults"] == 1


def test_random_faults_every_bad_input_counted(start_drive: Start, target: tuple[str, str]
                                               ) -> None:
    """Drops, duplicates and bit flips both ways, encoder glitches: all caught and counted.

    The injector is seeded, so the run is the same every time (seed 11 lets the ENABLE
    command and its Status reply through).
    """
    protocol, backend = target
    only_on(protocol, "hil", NO_CRC_NO_SEQ + "; CiA 402's lost and duplicated frames are "
            "counted one for one in tests/test_cia402.py::"
            "test_fault_injection_latency_keeps_the_playout_exact_lost_rpdos_are_reported")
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
    c, fc = report["drive"], report["faults"]
    # Every frame the host sent (ENABLE + setpoints) reached the firmware once, twice or not.
    assert c["setpoints_rx"] + c["commands_rx"] == 1 + sent - fc["dropped_rx"] + fc["duplicated_rx"]
    assert c["crc_errors"] == fc["corrupted_rx"] > 10  # CRC-8 catches every single-bit flip
    assert 0 < host.bad_frames <= fc["corrupted_tx"]  # and the host's decoder too
    assert c["duplicates"] > 10 and c["stale"] == 0
    assert c["expected"] == c["applied"] + c["misses"] and c["misses"] > 50
    assert c["applied"] > 0.8 * c["expected"]
    assert c["faults"] == 0 and c["encoder_glitches"] == fc["glitches"] > 5


# ---------------------------------------------------------------------------- the host driver
def _bring_up(dut: DriveUnderTest, client: DriveClient | Cia402Client, n: int,
              watchdog_periods: int) -> None:
    """The protocol's driver brings the drive up as ``hil run`` does."""
    if isinstance(client, DriveClient):
        client.wait_heartbeat(timeout_s=5.0)
        client.configure(0.002, n, 30.0, watchdog_periods, timeout_s=5.0)
        with pytest.raises(DriveRefused) as refused:
            client.reset_fault(timeout_s=5.0)  # not in FAULT
        assert refused.value.result_code == Result.WRONG_STATE
        client.enable(timeout_s=5.0)
    else:
        client.prepare(0.002, n, 30.0, watchdog_periods)


def _reset(client: DriveClient | Cia402Client) -> None:
    if isinstance(client, DriveClient):
        client.reset_fault(timeout_s=5.0)
    else:
        client.reset_fault()


def test_drive_client_closed_loop_then_typed_watchdog_fault(start_drive: Start,
                                                            protocol: str) -> None:
    """The protocol's host driver: bring-up, a PD loop, DriveFault(WATCHDOG) when it stops
    answering, torque off and fault reset.

    PD on the DMB1045 inertia (J = 23e-3 kg·m², friction off), designed for the d = 2 wire
    delay: k_p = 50 N·m/rad, k_d = 3 N·m·s/rad (ω_n ≈ 47 rad/s, ζ ≈ 1.4; 4 ms of delay is
    0.19 rad of phase at ω_n). A 0.5 rad step settles within 1e-3 rad in 1 s.
    """
    n = 3 if protocol == "hil" else 2
    dut = start_drive(watchdog_periods=2, n=n)
    client = dut.client()
    _bring_up(dut, client, n, 2)
    fb = client.recv_feedback(timeout_s=5.0)
    assert client.position_rad is not None
    y0 = client.position_rad
    target, prev = y0 + 0.5, y0
    for _ in range(500):
        y = client.position_rad
        u = 50.0 * (target - y) - 3.0 * (y - prev) / 0.002
        prev = y
        client.send_setpoint(fb.seq, [u] * n)
        fb = client.recv_feedback(timeout_s=5.0)
        assert not fb.flags & FeedbackFlags.MISSED
    assert abs(client.position_rad - target) < 1e-3
    # Stop answering: after watchdog_periods misses the client raises the typed fault.
    with pytest.raises(DriveFault) as fault:
        for _ in range(10):
            client.recv_feedback(timeout_s=5.0)
    assert fault.value.fault_code == FaultCode.WATCHDOG
    client.torque_off(timeout_s=5.0)
    _reset(client)
    assert client.state == DriveState.DISABLED


def test_torque_off_on_every_exit_path(start_drive: Start, protocol: str) -> None:
    """An exception inside the driver's context (the law blew up) leaves the drive without
    torque (CiA 402: shutdown by SDO, or NMT pre-operational if SDO fails, which faults the
    drive with 0x6007 = 1: torque is off either way)."""
    n = 3 if protocol == "hil" else 2
    dut = start_drive(n=n)
    client = dut.client()
    _bring_up(dut, client, n, 5)
    with pytest.raises(RuntimeError, match="the law blew up"), client:
        fb = client.recv_feedback(timeout_s=5.0)
        client.send_setpoint(fb.seq, [1.0] * n)
        client.recv_feedback(timeout_s=5.0)
        raise RuntimeError("the law blew up")
    assert client.state in (DriveState.DISABLED, DriveState.FAULT)
    if dut.backend != "env":
        report = dut.counters()
        if protocol == "hil":
            assert report["state"] == int(DriveState.DISABLED)
        else:
            assert report["state"] in (PowerState.READY_TO_SWITCH_ON,
                                       PowerState.SWITCH_ON_DISABLED, PowerState.FAULT)


# ---------------------------------------------------------------------------- supervision
@pytest.mark.parametrize("how", ["disable", "quick_stop"])
def test_supervision_names_a_drive_that_left_enabled(start_drive: Start, protocol: str,
                                                     how: str) -> None:
    """Supervision (docs/supervision.md): the drive is disabled mid-stream by someone else
    (hil: a TORQUE_OFF Command with another client's token; CiA 402: a controlword written
    by SDO, here from the host's own node as another tool would, the host does not know who
    wrote it): recv_feedback raises DriveStateLost with the reason within 2 periods."""
    if how == "quick_stop":
        only_on(protocol, "cia402", "the hil protocol has no quick stop state: TORQUE_OFF is "
                "its one way out of ENABLED (the 'disable' case)")
    n = 3 if protocol == "hil" else 2
    dut = start_drive(n=n)
    client = dut.client()
    if how == "quick_stop":
        # stay in QUICK STOP ACTIVE (0x605A = 6): with 1/2 a drive at rest is in SWITCH ON
        # DISABLED by the next TPDO, which is drive_disabled
        dut.cia402.client._sdo_write(Index.QUICK_STOP_OPTION, None, 6)
    _bring_up(dut, client, n, 5)
    fb = client.recv_feedback(timeout_s=5.0)
    for _ in range(5):
        client.send_setpoint(fb.seq, [0.05] * n)
        fb = client.recv_feedback(timeout_s=5.0)
    if protocol == "hil":
        dut.host.bus.send(encode(Command(Opcode.TORQUE_OFF, 0xEE), dut.node))
        reason = "foreign_command"  # its Status reply is seen first, then Feedback w/o ENABLED
    else:
        word, reason = (0x0000, "drive_disabled") if how == "disable" else (0x0002, "quick_stop")
        dut.cia402.client._sdo_write(Index.CONTROLWORD, None, word)
    periods = 0
    with pytest.raises(DriveStateLost) as err:
        while periods < 3:
            client.send_setpoint(fb.seq, [0.05] * n)
            periods += 1
            fb = client.recv_feedback(timeout_s=5.0)
    assert err.value.reason == reason and periods <= 2
    assert client.torque_off(timeout_s=5.0)
    assert client.state == DriveState.DISABLED


@pytest.mark.parametrize(("cob", "data", "reason"), [
    (0x080, b"", "second_sync_master"),  # 0-byte SYNCs although 0x1019 is set
    (0x201, b"\x88\x13", "foreign_rpdo"),  # 5 N·m on the drive's RPDO COB-ID
])
def test_supervision_names_a_foreign_producer(start_drive: Start, protocol: str, cob: int,
                                              data: bytes, reason: str) -> None:
    """Another participant sends SYNCs or the drive's RPDO: the host, which never hears its
    own frames, names it at the next SYNC it sends."""
    only_on(protocol, "cia402", "the hil drive is the clock master (there is no SYNC to "
            "duplicate) and a second sender of setpoints must pass the drive's seq and CRC "
            "checks: the E2E case (test_e2e_rejection_nothing_bad_applied_counters_add_up)")
    dut = start_drive(emulator_only=True, n=2)
    side = dut.cia402
    if side.other is None:
        pytest.skip("needs a second participant on the bus (pty has one client)")
    cl = side.client
    cl.prepare(0.002, 2, 30.0, 5)
    fb = cl.recv_feedback(0.1)
    other = side.other()
    try:
        other.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        with pytest.raises(DriveStateLost) as err:
            for _ in range(200):  # cross-process: the frame takes its time (bounded)
                cl.send_setpoint(fb.seq, [0.0, 0.0])
                fb = cl.recv_feedback(0.1)
        assert err.value.reason == reason
    finally:
        other.shutdown()
    cl.torque_off()
    report: dict[str, Any] = dut.counters()
    assert report["state"] != int(PowerState.OPERATION_ENABLED)
