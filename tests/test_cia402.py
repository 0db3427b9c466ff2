"""The CiA 402 drive protocol in lockstep: canopen host driver against the emulated drive.

Golden bytes of one bring-up (NMT, SDO configuration, PDO mapping), of SYNC, RPDO and TPDO;
the power state machine; playout timing against the exact n-delay model (Mizuno 2007 eq. (6)
with the B_j of eq. (8)) with d = 2; the watchdogs (RPDO loss, SYNC loss, heartbeat consumer);
miss handling; EMCY faults; torque off on every exit. See drivers/CIA402.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402.client import Cia402Client, Cia402Fault, open_client
from drivers.cia402.objects import (
    DEFAULT_EDS,
    Controlword,
    Index,
    PowerState,
    interpolation_period,
    power_state,
    statusword_of,
)
from drivers.errors import DriveRefused, DriveStateLost, FieldRangeError
from drivers.protocol import FaultCode, FeedbackFlags
from drivers.units import COUNTS_PER_REV
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_lockstep import Cia402Lockstep
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.motor import DMB1045, MotorPlant
from hil.design.ndelay import NDelayModel, ndelay_model

J_KGM2 = DMB1045.inertia_kgm2


class Recorder(can.Listener):
    """Every frame on the lockstep channel as (time, id, bytes)."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, int, bytes]] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def text(self, start: int = 0) -> list[str]:
        return [f"{i:03X} {d.hex()}" for _, i, d in self.frames[start:]]


@dataclass
class Rig:
    link: Cia402Lockstep
    drive: Cia402Drive
    client: Cia402Client
    rec: Recorder


def make_rig(n: int = 2, period_s: float = 0.002, *, friction: bool = False,
             faults: FaultConfig | None = None) -> Rig:
    def make(clock: object) -> Cia402Drive:
        plant = MotorPlant(DMB1045, period_s=period_s, n=n, friction=friction,
                           current_lag=friction)
        inj = FaultInjector(faults) if faults is not None else None
        return Cia402Drive(1, plant, clock=clock, period_s=period_s, n=n,  # type: ignore[arg-type]
                           faults=inj)

    rec = Recorder()
    link = Cia402Lockstep(make, listeners=[rec])
    return Rig(link, link.drive, open_client(link, link.drive.node_id), rec)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.link.close()


def enabled_rig(n: int = 2, watchdog_periods: int = 5, **kw: object) -> Rig:
    r = make_rig(n, **kw)  # type: ignore[arg-type]
    r.client.prepare(0.002, n, 30.0, watchdog_periods)
    return r


# ---------------------------------------------------------------------------- golden bytes

# The whole bring-up of `prepare(0.002, 2, 30.0, 5)` on node 1 (heartbeats 0x701/0x77F left
# out: they come on their own schedule), one "request response" pair per line, id:data hex.
# CiA 301 SDO: 0x2F/0x2B/0x23 = expedited download of 1/2/4 bytes, 0x60 its response;
# 0x40 = upload request, 0x4F/0x4B/0x43 = upload response of 1/2/4 bytes. In order: device type
# (is it there, is it CiA 402?), statusword read (a latched fault?), NMT enter
# pre-operational (80 01), 0x6060 = 10 (CST), 0x1006 = 0 then 0x1019 = 240 (the SYNC counter
# overflow, a multiple of n; CiA 301 changes it only while 0x1006 is 0), 0x1006 =
# 1000 µs (T/n), 0x60C2 = 100 × 10^-5 s, 0x6076 read (1000 mN·m: kept), 0x6072 = 30000 per
# mille (30 N·m), 0x2000 = 10 cycles (5 periods × n), 0x1017 = 100 ms, 0x1016.1 = host 0x7F
# 350 ms; canopen's PdoMap.read of RPDO1/TPDO1/TPDO2, then PdoMap.save (invalidate COB-ID with
# bit 31, transmission type 1 / n = 2, clear the count, map 0x60710010 / 0x60410010 0x60640020
# 0x20010010 / 0x60770010 0x60610008 0x606C0020, set the count, validate); the read-back of
# every value and the mappings, 0x6080 (the bound of TPDO position steps); NMT start (01 01),
# the heartbeat 0x05 awaited (left out here), the statusword, 0x6061 again; controlword 0x06,
# 0x07, 0x0F each followed by a statusword read (0x0240 switch on disabled, 0x0221 ready,
# 0x0233 switched on, 0x1237 operation enabled). 0x6061 is read right after 0x6060 is written.
GOLDEN_BRING_UP = [
    "601:4000100000000000 581:4300100092010200",  # device type 0x00020192: CiA 402, servo
    "601:4041600000000000 581:4b41600040020000",
    "000:8001",
    "601:2f6060000a000000 581:6060600000000000",
    "601:2306100000000000 581:6006100000000000",
    "601:2f191000f0000000 581:6019100000000000",
    "601:23061000e8030000 581:6006100000000000",
    "601:2fc2600164000000 581:60c2600100000000",
    "601:2fc26002fb000000 581:60c2600200000000",
    "601:4061600000000000 581:4f6160000a000000",  # 0x6061 shows CST (10)
    "601:4076600000000000 581:43766000e8030000",
    "601:2b72600030750000 581:6072600000000000",
    "601:2b0020000a000000 581:6000200000000000",
    "601:2b17100064000000 581:6017100000000000",
    "601:231610015e017f00 581:6016100100000000",
    "601:4000140100000000 581:4300140101020000",
    "601:4000140200000000 581:4f00140201000000",
    "601:4000160000000000 581:4f00160001000000",
    "601:4000160100000000 581:4300160110007160",
    "601:4000180100000000 581:4300180181010000",
    "601:4000180200000000 581:4f00180201000000",
    "601:40001a0000000000 581:4f001a0003000000",
    "601:40001a0100000000 581:43001a0110004160",
    "601:40001a0200000000 581:43001a0220006460",
    "601:40001a0300000000 581:43001a0310000120",
    "601:4001180100000000 581:4301180181020080",  # TPDO2 (supervision) read: invalid
    "601:4001180200000000 581:4f01180201000000",
    "601:40011a0000000000 581:4f011a0000000000",
    "601:2300140101020080 581:6000140100000000",
    "601:2f00140201000000 581:6000140200000000",
    "601:2f00160000000000 581:6000160000000000",
    "601:2300160110007160 581:6000160100000000",
    "601:2f00160001000000 581:6000160000000000",
    "601:2300140101020000 581:6000140100000000",
    "601:2300180181010080 581:6000180100000000",
    "601:2f00180202000000 581:6000180200000000",
    "601:2f001a0000000000 581:60001a0000000000",
    "601:23001a0110004160 581:60001a0100000000",
    "601:23001a0220006460 581:60001a0200000000",
    "601:23001a0310000120 581:60001a0300000000",
    "601:2f001a0003000000 581:60001a0000000000",
    "601:2300180181010000 581:6000180100000000",
    "601:2301180181020080 581:6001180100000000",  # TPDO2 = 0x6077, 0x6061, 0x606C, type n
    "601:2f01180202000000 581:6001180200000000",
    "601:2f011a0000000000 581:60011a0000000000",
    "601:23011a0110007760 581:60011a0100000000",
    "601:23011a0208006160 581:60011a0200000000",
    "601:23011a0320006c60 581:60011a0300000000",
    "601:2f011a0003000000 581:60011a0000000000",
    "601:2301180181020000 581:6001180100000000",
    "601:4060600000000000 581:4f6060000a000000",
    "601:4006100000000000 581:43061000e8030000",
    "601:4019100000000000 581:4f191000f0000000",
    "601:40c2600100000000 581:4fc2600164000000",
    "601:40c2600200000000 581:4fc26002fb000000",
    "601:4072600000000000 581:4b72600030750000",
    "601:4000200000000000 581:4b0020000a000000",
    "601:4017100000000000 581:4b17100064000000",
    "601:4016100100000000 581:431610015e017f00",
    "601:4000140100000000 581:4300140101020000",
    "601:4000140200000000 581:4f00140201000000",
    "601:4000160000000000 581:4f00160001000000",
    "601:4000160100000000 581:4300160110007160",
    "601:4000180100000000 581:4300180181010000",
    "601:4000180200000000 581:4f00180202000000",
    "601:40001a0000000000 581:4f001a0003000000",
    "601:40001a0100000000 581:43001a0110004160",
    "601:40001a0200000000 581:43001a0220006460",
    "601:40001a0300000000 581:43001a0310000120",
    "601:4001180100000000 581:4301180181020000",
    "601:4001180200000000 581:4f01180202000000",
    "601:40011a0000000000 581:4f011a0003000000",
    "601:40011a0100000000 581:43011a0110007760",
    "601:40011a0200000000 581:43011a0208006160",
    "601:40011a0300000000 581:43011a0320006c60",
    "601:4080600000000000 581:4380600058020000",  # 0x6080 max motor speed 600 rpm
    "000:0101",
    "601:4041600000000000 581:4b41600040020000",
    "601:4061600000000000 581:4f6160000a000000",
    "601:2b40600006000000 581:6040600000000000",
    "601:4041600000000000 581:4b41600021020000",
    "601:2b40600007000000 581:6040600000000000",
    "601:4041600000000000 581:4b41600033020000",
    "601:2b4060000f000000 581:6040600000000000",
    "601:4041600000000000 581:4b41600037120000",
]


def test_golden_bytes_of_bring_up_sync_rpdo_tpdo(rig: Rig) -> None:
    rec = rig.rec
    assert rec.text() == ["701 00"]  # boot-up (the heartbeat follows on simulated time)
    start = len(rec.frames)
    rig.client.prepare(0.002, 2, 30.0, 5)
    got = [f.replace(" ", ":") for f in rec.text(start) if not f.startswith(("701", "77F"))]
    assert got == " ".join(GOLDEN_BRING_UP).split()
    # One period: RPDO (u_2 of the last answer), SYNC, RPDO (u_1 of this answer), SYNC, TPDO.
    cl = rig.client
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [0.5, -0.25])
    fb = cl.recv_feedback(0.1)
    prev = rig.drive.position_counts
    mark = len(rec.frames)
    cl.send_setpoint(fb.seq, [1.0, -32.768])
    fb = cl.recv_feedback(0.1)
    period = [f for f in rec.text(mark) if not f.startswith(("701", "77F"))]
    pos = rig.drive.position_counts
    vel = round(rig.drive.velocity_counts_s)
    assert pos > 0 and vel == (pos - prev) * 500  # counts per period of 2 ms
    assert period == [
        "201 06ff",  # RPDO1: 0x6071 = -250 per mille = -0.25 N·m (u_2 of the last answer)
        "080 05",  # SYNC 5: counter byte (0x1019 = 240)
        "201 e803",  # u_1 = 1.0 N·m of this answer
        "080 06",
        "181 3712" + pos.to_bytes(4, "little", signed=True).hex() + "0000",  # TPDO1
        # TPDO2: torque actual 1000 ‰ (u_1 playing), mode display 10, velocity counts/s
        "281 e8030a" + vel.to_bytes(4, "little", signed=True).hex(),
    ]
    # the next period starts with u_2 = -32.768 N·m: int16 min, which the drive clamps
    mark = len(rec.frames)
    cl.send_setpoint(fb.seq, [0.0, 0.0])
    cl.recv_feedback(0.1)
    assert rec.text(mark)[0] == "201 0080"
    assert rig.drive.counters.clamped == 1
    assert cl.counters.torque_saturations == 0  # -32.768 N·m is exactly int16 min


def test_statusword_coding_round_trips() -> None:
    for state in PowerState:
        for limit in (False, True):
            assert power_state(statusword_of(state, internal_limit=limit)) == state
    assert statusword_of(PowerState.OPERATION_ENABLED) == 0x1237
    assert interpolation_period(1000) == (100, -5)
    assert interpolation_period(700) == (70, -5)
    with pytest.raises(ValueError):
        interpolation_period(667)


# ---------------------------------------------------------------------------- state machine


def test_state_machine_transitions_and_refusals(rig: Rig) -> None:
    cl, drive = rig.client, rig.drive
    assert cl.read_statusword() == PowerState.SWITCH_ON_DISABLED
    cl.configure(0.002, 2, 10.0, 5)
    # enable operation needs NMT OPERATIONAL: in PRE-OPERATIONAL it stays SWITCHED ON
    for word, want in ((Controlword.SHUTDOWN, PowerState.READY_TO_SWITCH_ON),
                       (Controlword.SWITCH_ON, PowerState.SWITCHED_ON),
                       (Controlword.ENABLE_OPERATION, PowerState.SWITCHED_ON)):
        assert cl._controlword(word) == want
    assert cl._controlword(Controlword.DISABLE_VOLTAGE) == PowerState.SWITCH_ON_DISABLED
    cl.enable()
    assert drive.state == PowerState.OPERATION_ENABLED
    # communication parameters change only in PRE-OPERATIONAL; mode not while enabled
    with pytest.raises(DriveRefused, match="0x1006") as err:
        cl._sdo_write(Index.CYCLE_PERIOD_US, None, 500)
    assert err.value.result_code == 0x08000022
    with pytest.raises(DriveRefused, match="0x6060"):
        cl._sdo_write(Index.MODES_OF_OPERATION, None, 8)
    assert cl.quick_stop() == PowerState.QUICK_STOP_ACTIVE
    assert drive.torque_nm_now == 0.0
    assert cl._controlword(Controlword.ENABLE_OPERATION) == PowerState.QUICK_STOP_ACTIVE
    assert cl._controlword(Controlword.DISABLE_VOLTAGE) == PowerState.SWITCH_ON_DISABLED
    # fault reset outside FAULT changes nothing
    assert cl._controlword(Controlword.FAULT_RESET) == PowerState.SWITCH_ON_DISABLED


def test_bad_configuration_is_refused_before_anything_is_sent(rig: Rig) -> None:
    start = len(rig.rec.frames)
    with pytest.raises(FieldRangeError, match="period_s"):
        rig.client.configure(0.002, 3, 30.0, 5)  # 666.67 µs is no whole µs
    with pytest.raises(FieldRangeError, match="n"):
        rig.client.configure(0.0034, 17, 30.0, 5)
    with pytest.raises(FieldRangeError, match="torque_limit_nm"):
        rig.client.configure(0.002, 2, 0.0, 5)
    assert [f for f in rig.rec.text(start) if not f.startswith("701")] == []


# ---------------------------------------------------------------------------- playout timing


@pytest.mark.parametrize(("n", "period_s"), [(2, 0.002), (3, 0.0021), (1, 0.001)])
def test_playout_equals_exact_ndelay_model_with_d_2(n: int, period_s: float) -> None:
    """Encoder trajectory == Mizuno eq. (6), d = 2, to one count (mN·m and count quantisation).

    SYNC c = q·n + r latches u_{r+1} of the answer to TPDO q-1, so the answer to Feedback i
    plays over [(i+1)T, (i+2)T) with u_j on the j-th T/n: exactly the hil protocol's timing.
    """
    r = make_rig(n, period_s)
    cl = r.client
    cl.prepare(period_s, n, 30.0, 5)
    rng = np.random.default_rng(402 + n)
    fb = cl.recv_feedback(0.1)
    start = cl.position_counts
    assert start is not None
    sent: list[list[int]] = []
    counts = [0]
    for _ in range(200):
        u = [int(v) for v in rng.integers(-3000, 3001, size=n)]
        assert cl.send_setpoint(fb.seq, [v * 1e-3 for v in u]) == tuple(u)
        sent.append(u)
        fb = cl.recv_feedback(0.1)
        assert not fb.flags & FeedbackFlags.MISSED
        counts.append(cl.position_counts - start)  # type: ignore[operator]
    m1 = ndelay_model([1.0 / J_KGM2], [1.0, 0.0, 0.0], period_s, n)
    model = NDelayModel(m1.a, m1.b, 2, period_s, n)
    y = model.simulate(np.array([*sent, [0] * n], dtype=np.float64) * 1e-3)
    expected = np.floor(y * COUNTS_PER_REV / (2 * math.pi)).astype(np.int64)
    got = np.array(counts, dtype=np.int64)
    assert np.max(np.abs(got)) > 1000
    assert np.max(np.abs(got - expected)) <= 1
    assert np.mean(got == expected) > 0.95
    d = r.drive.counters
    assert (d.misses, d.expected) == (0, d.applied)
    r.link.close()


def test_each_sync_latches_the_rpdo_sent_before_it() -> None:
    """The drive's latched torque per sub-interval is the RPDO of the window before its SYNC."""
    r = enabled_rig(2)
    cl, drive = r.client, r.drive
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [1.0, 2.0])
    fb = cl.recv_feedback(0.1)
    played: list[float] = []
    cl.send_setpoint(fb.seq, [3.0, 4.0])
    # slot by slot: u_2 = 2.0 of the previous answer, then u_1 = 3.0 of this one
    for _ in range(2):
        c = cl._syncs + 1
        cl._send_rpdo(cl._slot(c))  # type: ignore[arg-type]
        r.link.sleep_until(cl._t0 + c * cl._cycle_s)
        cl._syncs = c
        cl._send_sync()
        played.append(drive.torque_nm_now)
    assert played == [2.0, 3.0]
    r.link.close()


# ---------------------------------------------------------------------------- misses, watchdog


def test_withheld_answer_is_a_miss_the_drive_holds_and_reports() -> None:
    r = enabled_rig(2, watchdog_periods=3)
    cl, drive = r.client, r.drive
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [0.5, 0.75])
    fb = cl.recv_feedback(0.1)
    assert not fb.flags & FeedbackFlags.MISSED
    fb = cl.recv_feedback(0.1)  # nothing answered the last Feedback: nothing sent for it
    assert fb.flags & FeedbackFlags.MISSED and fb.consecutive_misses == 1
    assert cl.last_miss_mask == 0b1  # the latch at this boundary held u_2 = 0.75
    assert drive.torque_nm_now == 0.75
    fb = cl.recv_feedback(0.1)
    assert fb.flags & FeedbackFlags.MISSED and fb.consecutive_misses == 2
    assert cl.last_miss_mask == 0b11
    assert drive.counters.misses == 3 and drive.counters.consecutive_misses == 3
    with pytest.raises(Cia402Fault) as err:  # 3 periods × n = 6 cycles: watchdog
        for _ in range(3):
            cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.WATCHDOG and err.value.emcy_code == 0x8250
    assert drive.state == PowerState.FAULT and drive.torque_nm_now == 0.0
    drive.check_counters()
    r.link.close()


def test_lost_rpdos_trip_the_watchdog_with_emcy() -> None:
    r = enabled_rig(2, watchdog_periods=2)
    cl = r.client
    r.link.drop = lambda msg, t: msg.arbitration_id == 0x201
    fb = cl.recv_feedback(0.1)
    with pytest.raises(Cia402Fault) as err:
        for _ in range(4):
            cl.send_setpoint(fb.seq, [1.0, 1.0])
            fb = cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.WATCHDOG
    assert r.drive.counters.max_consecutive_misses == 4  # 2 periods × n = 2
    emcy = [d for _, i, d in r.rec.frames if i == 0x81]
    assert emcy[-1] == bytes([0x50, 0x82, 0x11, int(FaultCode.WATCHDOG), 0, 0, 0, 0])
    r.link.close()


def test_sync_loss_removes_torque() -> None:
    r = enabled_rig(2, watchdog_periods=2)
    cl, drive = r.client, r.drive
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [1.0, 1.0])
    cl.recv_feedback(0.1)
    assert drive.state == PowerState.OPERATION_ENABLED
    r.link.advance(4 * 0.001)  # 4 cycles: exactly the limit, still fine
    assert drive.state == PowerState.OPERATION_ENABLED
    r.link.advance(1e-4)
    assert drive.state == PowerState.FAULT and drive.fault_code == FaultCode.WATCHDOG
    assert drive.torque_nm_now == 0.0
    emcy = [d for _, i, d in r.rec.frames if i == 0x81]
    assert emcy[-1][:5] == bytes([0x00, 0x81, 0x11, int(FaultCode.WATCHDOG), 1])
    r.link.close()


def test_host_heartbeat_loss_faults_the_enabled_drive() -> None:
    r = enabled_rig(2, watchdog_periods=50)
    cl, drive = r.client, r.drive
    fb = cl.recv_feedback(0.1)
    for _ in range(200):  # 0.4 s with the host heartbeat on: no fault
        cl.send_setpoint(fb.seq, [0.0, 0.0])
        fb = cl.recv_feedback(0.1)
    assert drive.counters.host_heartbeats >= 4
    cl.close()  # stops the host's heartbeat producer
    with pytest.raises(Cia402Fault) as err:
        for _ in range(400):
            cl.send_setpoint(fb.seq, [0.0, 0.0])
            fb = cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.HOST_HEARTBEAT_LOST
    assert err.value.emcy_code == 0x8130
    assert drive.torque_nm_now == 0.0
    r.link.close()


# ---------------------------------------------------------------------------- faults, EMCY


def test_injected_fault_emcy_reset_and_reenable() -> None:
    r = enabled_rig(2, faults=FaultConfig(fault_at_s=0.05))
    cl, drive = r.client, r.drive
    fb = cl.recv_feedback(0.1)
    with pytest.raises(Cia402Fault) as err:
        for _ in range(100):
            cl.send_setpoint(fb.seq, [0.2, 0.2])
            fb = cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.INJECTED and err.value.emcy_code == 0xFF00
    assert err.value.error_register == 0x81
    assert drive.state == PowerState.FAULT and drive.torque_nm_now == 0.0
    with pytest.raises(Cia402Fault, match="latched FAULT"):
        cl.prepare(0.002, 2, 30.0, 5)
    cl.prepare(0.002, 2, 30.0, 5, reset_fault=True)
    emcy = [d for _, i, d in r.rec.frames if i == 0x81]
    assert emcy[-1][:3] == b"\0\0\0"  # error reset
    assert drive.state == PowerState.OPERATION_ENABLED
    fb = cl.recv_feedback(0.1)
    assert fb.flags & FeedbackFlags.ENABLED
    r.link.close()


# ---------------------------------------------------------------------------- torque off


def test_torque_off_on_exit_and_on_a_dead_bus() -> None:
    r = enabled_rig(2)
    cl, drive = r.client, r.drive
    with pytest.raises(RuntimeError), cl:
        fb = cl.recv_feedback(0.1)
        cl.send_setpoint(fb.seq, [1.0, 1.0])
        cl.recv_feedback(0.1)
        raise RuntimeError("the law blew up")
    assert drive.state == PowerState.READY_TO_SWITCH_ON and drive.torque_nm_now == 0.0
    # a drive that no longer answers SDO: torque_off returns False, never raises, and falls
    # back to NMT pre-operational
    r.link.drop = lambda msg, t: msg.arbitration_id == 0x601
    assert cl.torque_off(timeout_s=0.01, attempts=1) is False
    assert rig_frames_end_with_nmt(r)
    r.link.close()


def rig_frames_end_with_nmt(r: Rig) -> bool:
    ids = [i for _, i, _ in r.rec.frames if i not in (0x701, 0x77F)]
    return ids[-1] == 0x000


# ---------------------------------------------------------------------------- another EDS


def _plain_eds(tmp: Path) -> Path:
    """Our EDS without the vendor objects, 0x60C2 and 0x1019, with the RPDO1 event timer (sub 5):
    what a drive from another maker may offer."""
    text = DEFAULT_EDS.read_text()
    sections = re.split(r"(?m)^(?=\[)", text)
    keep = [s for s in sections if not re.match(r"\[(1019|2000|2001|60C2)", s)]
    out = "".join(keep)
    out = out.replace("[1400]\nParameterName=RPDO1 communication parameter\nObjectType=0x9\n"
                      "SubNumber=3", "[1400]\nParameterName=RPDO1 communication parameter\n"
                      "ObjectType=0x9\nSubNumber=4")
    out = out.replace("[1400sub2]", "[1400sub5]\nParameterName=Event timer\nObjectType=0x7\n"
                      "DataType=0x0006\nAccessType=rw\nDefaultValue=0\nPDOMapping=0\n\n[1400sub2]")
    out = out.replace("0x20010010", "0x00000000").replace("Number of mapped objects\n"
                      "ObjectType=0x7\nDataType=0x0005\nAccessType=rw\nDefaultValue=3",
                      "Number of mapped objects\nObjectType=0x7\nDataType=0x0005\n"
                      "AccessType=rw\nDefaultValue=2")
    path = tmp / "plain_drive.eds"
    path.write_text(out)
    return path


def test_a_drive_without_the_vendor_objects(tmp_path: Path) -> None:
    """The driver maps what the EDS has: no miss mask, no 0x60C2, and the RPDO deadline
    monitoring of CiA 301 (0x1400 sub 5) as the watchdog instead of vendor 0x2000."""
    eds = _plain_eds(tmp_path)

    def make(clock: object) -> Cia402Drive:
        plant = MotorPlant(DMB1045, period_s=0.002, n=2, friction=False, current_lag=False)
        return Cia402Drive(1, plant, clock=clock, eds=eds)  # type: ignore[arg-type]

    rec = Recorder()
    link = Cia402Lockstep(make, listeners=[rec])
    cl = open_client(link, link.drive.node_id, eds=eds)
    cl.prepare(0.002, 2, 30.0, 3)
    assert cl._sdo_read(Index.RPDO1_COMM, 5) == 6  # 3 periods of 2 ms
    fb = cl.recv_feedback(0.1)
    tpdo = [d for _, i, d in rec.frames if i == 0x181]
    assert len(tpdo[-1]) == 6  # statusword + position only
    cl.send_setpoint(fb.seq, [0.5, 0.5])
    cl.recv_feedback(0.1)
    with pytest.raises(Cia402Fault) as err:  # answers withheld: 6 ms = 6 cycles of 1 ms
        for _ in range(4):
            cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.WATCHDOG
    assert link.drive.counters.max_consecutive_misses == 6
    link.close()


def _every_7th_rpdo() -> Callable[[can.Message, float], bool]:
    count = iter(range(10**6))
    return lambda msg, t: msg.arbitration_id == 0x201 and next(count) % 7 == 3


def test_fault_injection_latency_keeps_the_playout_exact_lost_rpdos_are_reported() -> None:
    """Latency + jitter on every frame, both ways, on simulated time (the link keeps each
    sender's frames in order, as one CAN bus does): the host orders RPDO before SYNC, so
    nothing misses and the trajectory is the fault-free one (late SYNCs only delay the
    emulated motor, which moves on SYNC time). Lost RPDOs are held by the drive, reported in
    the TPDO miss mask and counted by the host, one for one."""
    trajectories = []
    cases = [(FaultConfig(), False), (FaultConfig(seed=3, latency_s=3e-4, jitter_s=5e-4), False),
             (FaultConfig(), True)]
    for faults, lose in cases:
        r = make_rig(2, faults=faults)
        if lose:
            r.link.drop = _every_7th_rpdo()
        cl = r.client
        cl.prepare(0.002, 2, 30.0, 5)
        fb = cl.recv_feedback(0.1)
        counts = []
        for i in range(100):
            cl.send_setpoint(fb.seq, [0.8 * math.sin(i / 9.0), -0.3])
            fb = cl.recv_feedback(0.1)
            counts.append(cl.position_counts)
        assert (r.drive.counters.misses > 0) == lose
        assert cl.counters.drive_misses == r.drive.counters.misses
        trajectories.append(counts)
        r.link.close()
    assert trajectories[0] == trajectories[1] != trajectories[2]
    assert max(abs(c) for c in trajectories[0]) > 100  # type: ignore[arg-type]


def test_a_lost_sync_keeps_the_phase_with_the_counter_and_is_caught_without(
        tmp_path: Path) -> None:
    """SYNC carries a counter 1..0x1019 (240 for n = 2): the drive sees the gap, holds the
    lost slot at the last torque (a miss, in the TPDO's mask) and stays on the grid. A drive
    without 0x1019 counts the lost SYNC out: its TPDO comes after another SYNC, which the
    host refuses (DriveStateLost, reason tpdo_count: the loop ends with torque off)."""
    misses: list[int] = []

    def run(drop_sync: int | None, eds: Path = DEFAULT_EDS) -> list[int | None]:
        def make(clock: object) -> Cia402Drive:
            plant = MotorPlant(DMB1045, period_s=0.002, n=2, friction=False, current_lag=False)
            return Cia402Drive(1, plant, clock=clock, eds=eds)  # type: ignore[arg-type]

        link = Cia402Lockstep(make)
        syncs = iter(range(1, 10**6))
        if drop_sync is not None:
            link.drop = lambda msg, t: msg.arbitration_id == 0x080 and next(syncs) == drop_sync
        cl = open_client(link, link.drive.node_id, eds=eds)
        cl.prepare(0.002, 2, 30.0, 5)
        fb = cl.recv_feedback(0.1)
        out = []
        try:
            for i in range(60):
                cl.send_setpoint(fb.seq, [0.5 * math.cos(i / 5.0), 0.2])
                fb = cl.recv_feedback(0.1)
                out.append(cl.position_counts)
        finally:
            assert link.drive.counters.lost_syncs == (drop_sync is not None and eds == DEFAULT_EDS)
            misses.append(cl.counters.drive_misses)
            link.close()
        return out

    clean, lossy = run(None), run(41)
    assert misses == [0, 1]  # the held slot, reported by the drive
    diff = [abs(a - b) for a, b in zip(clean, lossy, strict=True)]  # type: ignore[operator]
    first = next(i for i, d in enumerate(diff) if d)  # one slot (SYNC 41, period 20) differs
    assert 18 <= first <= 21 and diff[-1] > 0
    with pytest.raises(DriveStateLost, match="lost or duplicated") as err:
        run(41, _plain_eds(tmp_path))
    assert err.value.reason == "tpdo_count"


def test_a_refused_start_names_its_cause() -> None:
    """The drive's motor is built for T = 4 ms and it cannot rebuild it: NMT start still makes
    it OPERATIONAL (CiA 301) but it sends EMCY 0x6320 and refuses enable operation; the host
    waits for the heartbeat after NMT start and names the EMCY (hil run: exit 1)."""
    def make(clock: object) -> Cia402Drive:
        plant = MotorPlant(DMB1045, period_s=0.004, n=2, friction=False, current_lag=False)
        return Cia402Drive(1, plant, clock=clock, period_s=0.004, n=2)  # type: ignore[arg-type]

    link = Cia402Lockstep(make)
    try:
        cl = open_client(link, link.drive.node_id)
        with pytest.raises(DriveRefused, match=r"EMCY 0x6320 .* at NMT start"):
            cl.prepare(0.002, 2, 30.0, 5)
        assert link.drive.nmt_state == "OPERATIONAL" and link.drive.config_error is not None
        assert link.drive.state != PowerState.OPERATION_ENABLED
    finally:
        link.close()


def test_bring_up_recovers_from_quick_stop_by_the_standard_path() -> None:
    """A drive left in QUICK STOP ACTIVE (0x605A = 6 holds it there): the host's bring-up
    takes transition 12 (disable voltage) to SWITCH ON DISABLED, then enables as usual."""
    r = enabled_rig()
    try:
        cl = r.client
        cl._sdo_write(Index.QUICK_STOP_OPTION, None, 6)
        assert cl.quick_stop() == PowerState.QUICK_STOP_ACTIVE
        cl.play_idle(40)  # the drive brakes to standstill and stays there (option 6)
        assert r.drive.state == PowerState.QUICK_STOP_ACTIVE
        cl.prepare(0.002, 2, 30.0, 5)
        assert r.drive.state == PowerState.OPERATION_ENABLED
        fb = cl.recv_feedback(0.1)
        assert fb.flags & FeedbackFlags.ENABLED
    finally:
        r.link.close()


@pytest.mark.parametrize("own_clock", [False, True])
def test_own_clock_the_motor_runs_on_through_a_host_stall(own_clock: bool) -> None:
    """A host that stops sending SYNCs for 20 ms (10 periods) while the drive holds 0.5 N·m:
    on its own clock (real-time pace) the motor runs on those 10 periods, exactly as if the
    SYNCs had come without RPDOs, and when the host catches up with SYNCs back to back those
    are not played again (plant time stays drive time); on SYNC time (lockstep, the default)
    the motor waits for the SYNCs."""
    def run(mode: str) -> tuple[int, float, Cia402Drive]:
        r = make_rig(2)
        r.drive.own_clock = own_clock
        cl = r.client
        cl.prepare(0.002, 2, 30.0, 50)  # a 100 ms watchdog: the stall is no SYNC loss
        fb = cl.recv_feedback(0.1)
        for _ in range(20):
            cl.send_setpoint(fb.seq, [0.5, 0.5])
            fb = cl.recv_feedback(0.1)
        cl.play_idle(1)  # the last answer's u_2 latched: 0.5 N·m held from here
        if mode == "ran":
            cl.play_idle(20)  # 10 periods with SYNCs (no RPDO: the drive holds)
        else:
            r.link.advance(0.020)  # nothing on the bus for 10 periods
            if mode == "stall":
                cl._t0 += 0.020  # the host resumes its schedule where it stopped
            else:
                cl.play_idle(20)  # "burst": the 20 SYNCs it owes, back to back
        cl.play_idle(3)  # through the next period boundary
        pos, plant_s = r.drive.position_counts, r.drive.plant_time_s
        r.link.close()
        return pos, plant_s, r.drive

    ran, ran_s, _ = run("ran")
    stalled, _, drive = run("stall")
    if own_clock:
        assert drive.counters.free_periods == 10
        assert stalled == ran
        burst, burst_s, drive = run("burst")
        assert drive.counters.free_periods >= 9 and drive.counters.skipped_periods >= 9
        assert abs(burst_s - ran_s) <= 0.002 + 1e-9  # plant time is drive time (± T)
        assert abs(burst - ran) < 0.05 * abs(ran)
    else:
        assert drive.counters.free_periods == 0
        assert stalled < ran  # the motor waited for the SYNCs


@pytest.mark.parametrize(("pace", "plant_clock", "own"), [
    ("realtime", "drive", True), ("realtime", "sync", False), ("lockstep", "drive", False)])
def test_drive_process_plant_clock(pace: str, plant_clock: str, own: bool) -> None:
    """``--plant-clock``: real time runs the motor on the drive's clock unless asked for SYNC
    time; lockstep pace is always SYNC time (deterministic)."""
    from firmware_sim.cia402_emulator import DriveProcess

    bus = can.Bus(interface="virtual", channel=f"plant-clock-{pace}-{plant_clock}")

    def make(clock: object) -> Cia402Drive:
        return Cia402Drive(1, MotorPlant(DMB1045, period_s=0.002, n=2), clock=clock,  # type: ignore[arg-type]
                           period_s=0.002, n=2)

    try:
        proc = DriveProcess(bus, make, pace=pace, plant_clock=plant_clock)
        assert proc.drive.own_clock is own
        proc.network.bus.shutdown()  # type: ignore[union-attr]
    finally:
        bus.shutdown()
    with pytest.raises(ValueError, match="plant_clock"):
        DriveProcess(bus, make, plant_clock="wall")


def test_a_host_stall_is_named_by_the_fault_that_latched() -> None:
    """The host stops for 0.5 s: the drive faults on SYNC loss after 0x2000 = 10 cycles
    (EMCY 0x8100, WATCHDOG) and, 350 ms later, reports the lost host heartbeat (0x8130) as
    well; the host names the first, the one that latched (0x603F says the same)."""
    r = enabled_rig(2)
    cl = r.client
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [0.0, 0.0])
    cl.close()  # the heartbeat producer stops with the host
    r.link.advance(0.5)
    with pytest.raises(Cia402Fault) as err:
        cl.recv_feedback(0.1)
    assert err.value.emcy_code == 0x8100 and err.value.fault_code == FaultCode.WATCHDOG
    assert r.drive.counters.emcy >= 2  # 0x8100, then 0x8130
    msg = str(err.value)  # what latched, and the host's stall (on its clock) as the cause
    assert "EMCY 0x8100" in msg and "the drive latched WATCHDOG" in msg
    assert ("the cause is this host, which stalled 500.0 ms without sending a SYNC, longer "
            "than the drive's watchdog of 5 periods (10 ms); its later EMCY 0x8130 follows "
            "from the same stall") in msg
    assert cl._sdo_read(Index.ERROR_CODE) == 0x8100
    r.link.close()


def test_sync_loss_on_the_bus_is_not_blamed_on_the_host() -> None:
    """The host sends every SYNC on time but the bus loses them (dropped on the way to the
    drive): the drive latches WATCHDOG on SYNC loss, and the message does not name a host
    stall (the host's gaps between SYNCs were one cycle)."""
    r = enabled_rig(2)
    cl = r.client
    fb = cl.recv_feedback(0.1)
    for _ in range(5):
        cl.send_setpoint(fb.seq, [0.0, 0.0])
        fb = cl.recv_feedback(0.1)
    r.link.drop = lambda frame, _t: frame.arbitration_id == 0x080
    with pytest.raises(Cia402Fault) as err:
        for _ in range(20):
            cl.send_setpoint(fb.seq, [0.0, 0.0])
            fb = cl.recv_feedback(0.1)
    assert err.value.emcy_code == 0x8100 and err.value.fault_code == FaultCode.WATCHDOG
    assert "the drive latched WATCHDOG" in str(err.value)
    assert "the cause is this host" not in str(err.value)
    r.link.close()


def test_drive_process_loop_asks_for_real_time_priority() -> None:
    """The emulated CiA 402 drive's loop runs under SCHED_FIFO (``--rt-priority``, default 20
    as ``python -m firmware_sim``) in real time, none in lockstep: at normal priority on a
    loaded machine its own late wake-ups played held-torque periods on its own clock
    (drivers/CIA402.md, "Real time under load"). Whether the system grants it is reported."""
    import argparse
    import os
    import threading

    from firmware_sim.cia402_emulator import DriveProcess, add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args([]).rt_priority == 20
    assert parser.parse_args(["--rt-priority", "0"]).rt_priority == 0

    def make(clock: object) -> Cia402Drive:
        return Cia402Drive(1, MotorPlant(DMB1045, period_s=0.002, n=2), clock=clock,  # type: ignore[arg-type]
                           period_s=0.002, n=2)

    class Stop(threading.Event):
        def __init__(self) -> None:
            super().__init__()
            self.seen: list[int] = []

        def is_set(self) -> bool:  # the loop's first check: see the policy, then stop
            self.seen.append(os.sched_getscheduler(0))
            return True

    for pace in ("realtime", "lockstep"):
        bus = can.Bus(interface="virtual", channel=f"rt-priority-{pace}")
        stop = Stop()
        try:
            proc = DriveProcess(bus, make, pace=pace, realtime_priority=20)
            proc.run(stop)
            seen = stop.seen
            granted = proc.report()["realtime_priority"]
            assert granted == proc.granted_priority
            if pace == "lockstep":
                assert granted == 0 and seen == [os.SCHED_OTHER]
            else:  # SCHED_FIFO 20 where permitted, normal scheduling (reported 0) where not
                assert (granted, seen) in ((20, [os.SCHED_FIFO]), (0, [os.SCHED_OTHER]))
            assert os.sched_getscheduler(0) == os.SCHED_OTHER  # restored after the loop
            proc.network.bus.shutdown()  # type: ignore[union-attr]
        finally:
            bus.shutdown()
