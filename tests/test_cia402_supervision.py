"""Drive-state supervision and plausibility over CiA 402, injected in lockstep.

Each case disturbs a lockstep run of the demo over the emulated CiA 402 drive from a third
participant on the bus (another tool: an SDO client, a second SYNC producer, a foreign RPDO or
NMT master) or from the drive itself, and checks that the host ends the run with the named
reason (``drivers.errors.STATE_REASONS``), DRIVE_STATE and torque off, within 2 periods and
before the tracking error exceeds 10x the clean run's maximum (drivers/CIA402.md,
"Supervision"). The drive side: SYNCs of the wrong length (EMCY 0x8240) and counter jumps
(EMCY 0x8200) are refused; one lost SYNC or TPDO costs one period.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from typing import Any, cast

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.cia402.client import Cia402Client, Cia402Fault, open_client
from drivers.cia402.objects import PowerState
from drivers.errors import DriveStateLost
from drivers.units import RAD_PER_COUNT
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_lockstep import Cia402Lockstep
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.motor import DMB1045, MotorPlant
from hil.build.config import load_config
from hil.config.run import RunConfig
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.loop import ControlLoop, StopReason
from hil.realtime.runner import execute, lockstep_drive

INJECT_S = 0.5  # into the demo's first move


@pytest.fixture(scope="module")
def cfg() -> RunConfig:
    demo = load_config(DEMO_CONFIG).with_duration(1.0)
    return dataclasses.replace(demo, drive=dataclasses.replace(demo.drive, protocol="cia402"))


class Intruder:
    """Another participant on the lockstep channel: sends frames at simulated times.

    ``schedule`` maps a simulated time to the frames sent when the bus first carries a frame
    to the drive at or after it (the lockstep link's ``drop`` hook is the clock); a period
    ``every_s`` repeats the last entry (a foreign producer).
    """

    def __init__(self, link: Cia402Lockstep, at_s: float, frames: list[can.Message],
                 every_s: float | None = None) -> None:
        self.bus = VirtualBus(channel=link.channel)
        self.next_s: float | None = at_s
        self.frames = frames
        self.every_s = every_s
        self.sent = 0
        self.first_sent_s: float | None = None
        link.drop = self.hook

    def hook(self, msg: can.Message, t: float) -> bool:
        due = self.next_s
        if due is not None and t >= due - 1e-12:
            self.next_s = None if self.every_s is None else due + self.every_s
            if self.first_sent_s is None:
                self.first_sent_s = t
            for frame in self.frames:
                self.bus.send(frame)
                self.sent += 1
        return False

    def close(self) -> None:
        self.bus.shutdown()


@dataclasses.dataclass
class Outcome:
    reason: str | None
    stop: StopReason
    message: str
    periods: int
    max_error_counts: float
    inject_period: int | None
    drive_state: PowerState
    drive_torque_nm: float
    lost: DriveStateLost | None


def run_demo(cfg: RunConfig, frames: list[can.Message] | None = None, *,
             at_s: float = INJECT_S, every_s: float | None = None,
             faults: FaultInjector | None = None,
             hook: Callable[[Cia402Lockstep], None] | None = None) -> Outcome:
    with lockstep_drive(cfg, faults=faults) as (link, drive):
        lk = cast(Cia402Lockstep, link)
        intruder = Intruder(lk, at_s, frames, every_s) if frames is not None else None
        if hook is not None:
            hook(lk)
        clients: list[Cia402Client] = []

        def observe(loop: ControlLoop) -> None:
            clients.append(cast(Cia402Client, loop.client))

        try:
            out = execute(cfg, link, observe=observe)
        finally:
            if intruder is not None:
                intruder.close()
        res = out.result
        st = res.stats.error_rad
        sent = intruder.first_sent_s if intruder is not None else None
        period = cfg.control.period_s
        lost = clients[0].state_lost
        # the loop names the client's reason in the run's result (--json fault_reason)
        assert res.fault_reason == (lost.reason if lost else None)
        return Outcome(
            reason=res.fault_reason,
            stop=res.stop_reason, message=res.message, periods=res.periods,
            max_error_counts=st.max_abs / RAD_PER_COUNT if st.count else 0.0,
            inject_period=None if sent is None else math.floor(sent / period + 1e-9),
            drive_state=cast(Cia402Drive, drive).state,
            drive_torque_nm=cast(Cia402Drive, drive).torque_nm_now,
            lost=clients[0].state_lost)


@pytest.fixture(scope="module")
def clean(cfg: RunConfig) -> Outcome:
    out = run_demo(cfg)
    assert out.stop is StopReason.COMPLETED, out.message
    assert out.reason is None and out.max_error_counts > 0
    return out


def sdo_write(index: int, sub: int, value: int, size: int, node: int = 1) -> can.Message:
    """An expedited SDO download request from another SDO client (CiA 301)."""
    cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    data = bytes([cmd, index & 0xFF, index >> 8, sub]) + value.to_bytes(4, "little",
                                                                       signed=value < 0)
    return can.Message(arbitration_id=0x600 + node, data=data, is_extended_id=False)


def frame(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def assert_ended(out: Outcome, reason: str, clean: Outcome, *, within: int = 2) -> None:
    """Named reason, DRIVE_STATE, torque off, within ``within`` periods, error bounded."""
    assert out.reason == reason, (out.reason, out.message)
    assert out.stop is StopReason.DRIVE_STATE, out.message
    assert out.drive_state != PowerState.OPERATION_ENABLED and out.drive_torque_nm == 0.0
    assert out.inject_period is not None
    assert out.periods - out.inject_period <= within, (out.periods, out.inject_period)
    assert out.max_error_counts < 10 * clean.max_error_counts


# ---------------------------------------------------------------- drive state
OFFSETS = [k * 0.00037 for k in range(10)]  # 10 runs: every phase of the SYNC grid


@pytest.mark.parametrize("offset_s", OFFSETS)
@pytest.mark.parametrize(("word", "reason"), [(0x0000, "drive_disabled"),
                                              (0x0002, "quick_stop")])
def test_drive_disabled_by_another_sdo_client_ends_within_2_periods(
        cfg: RunConfig, clean: Outcome, word: int, reason: str, offset_s: float) -> None:
    """Controlword 0 (disable voltage) or 2 (quick stop) written by another tool mid-run:
    the next TPDO's statusword shows it, the run ends with the reason, torque off."""
    out = run_demo(cfg, [sdo_write(0x6040, 0, word, 2)], at_s=INJECT_S + offset_s)
    assert_ended(out, reason, clean)
    assert "drive left OPERATION ENABLED" in out.message


@pytest.mark.parametrize(("cmd", "name"), [(0x02, "stop"), (0x80, "enter pre-operational"),
                                           (0x82, "reset communication")])
def test_nmt_from_another_node_is_drive_left_operational(
        cfg: RunConfig, clean: Outcome, cmd: int, name: str) -> None:
    out = run_demo(cfg, [frame(0x000, bytes([cmd, 1]))])
    assert_ended(out, "nmt_state", clean, within=1)
    assert f"drive left OPERATIONAL: NMT {name} from another node" in out.message
    assert "no TPDO" not in out.message


def test_mode_change_by_another_client_is_mode_changed(cfg: RunConfig, clean: Outcome) -> None:
    """0x6060 = 0 mid-run: the drive accepts it (CiA 402 allows a mode change in OPERATION
    ENABLED), shows 0 in 0x6061 (TPDO2) and stops following: the host names it."""
    out = run_demo(cfg, [sdo_write(0x6060, 0, 0, 1)])
    assert_ended(out, "mode_changed", clean)


# ---------------------------------------------------------------- plausibility
def test_second_sync_master_is_named(cfg: RunConfig, clean: Outcome) -> None:
    """0-byte SYNCs at 500/s from another node (the host set 0x1019): the drive refuses them
    (wrong length, EMCY 0x8240), the host sees a SYNC it did not send."""
    out = run_demo(cfg, [frame(0x080, b"")], every_s=0.002)
    assert_ended(out, "second_sync_master", clean, within=1)


def test_foreign_rpdo_is_named(cfg: RunConfig, clean: Outcome) -> None:
    out = run_demo(cfg, [frame(0x201, (5000).to_bytes(2, "little", signed=True))],
                   every_s=0.001)
    assert_ended(out, "foreign_rpdo", clean, within=1)


def test_foreign_sdo_write_of_the_target_torque_is_named(cfg: RunConfig,
                                                        clean: Outcome) -> None:
    out = run_demo(cfg, [sdo_write(0x6071, 0, 3000, 2)])
    assert_ended(out, "foreign_rpdo", clean, within=1)
    assert "0x6071" in out.message


def test_spoofed_tpdo_is_two_tpdos_in_a_period(cfg: RunConfig, clean: Outcome) -> None:
    """A TPDO from another sender with a position 100,000 counts away, between two SYNCs."""
    spoof = frame(0x181, (0x1237).to_bytes(2, "little") + (100_000).to_bytes(4, "little")
                  + b"\0\0")
    out = run_demo(cfg, [spoof], at_s=INJECT_S + 0.0005)
    assert_ended(out, "tpdo_count", clean)


def test_position_jump_beyond_the_max_motor_speed_is_named(cfg: RunConfig,
                                                           clean: Outcome) -> None:
    """The drive's own TPDO jumps 100,000 counts (an encoder glitch): more than 0x6080
    (600 rpm = 13,107 counts per 2 ms period) allows."""
    faults = FaultInjector(FaultConfig(seed=2, glitch_rate=0.01, glitch_counts=100_000))
    out = run_demo(cfg, faults=faults)
    assert out.reason == "tpdo_jump", out.message
    assert out.stop is StopReason.DRIVE_STATE and out.drive_torque_nm == 0.0
    assert out.max_error_counts < 10 * clean.max_error_counts


def test_torque_limited_behind_the_hosts_back_is_torque_mismatch(cfg: RunConfig,
                                                                 clean: Outcome) -> None:
    """Another tool writes 0x6072 = 20 ‰ (0.02 N·m): the drive clamps every command and its
    torque actual 0x6077 is far from what the host commanded, two periods in a row."""
    out = run_demo(cfg, [sdo_write(0x6072, 0, 20, 2)])
    assert out.reason == "torque_mismatch", out.message
    assert out.stop is StopReason.DRIVE_STATE and out.drive_torque_nm == 0.0
    assert out.max_error_counts < 10 * clean.max_error_counts


# ---------------------------------------------------------------- the drive's SYNC checks
def _rig(eds_sync_counter: bool = True) -> tuple[Cia402Lockstep, Cia402Client]:
    def make(clock: Any) -> Cia402Drive:
        plant = MotorPlant(DMB1045, period_s=0.002, n=2, friction=False, current_lag=False)
        return Cia402Drive(1, plant, clock=clock, period_s=0.002, n=2)

    link = Cia402Lockstep(make)
    cl = open_client(link, link.drive.node_id)
    cl.prepare(0.002, 2, 30.0, 5)
    return link, cl


@pytest.fixture
def rig() -> Iterator[tuple[Cia402Lockstep, Cia402Client]]:
    link, cl = _rig()
    yield link, cl
    link.close()


def test_drive_refuses_a_sync_of_the_wrong_length_with_emcy_8240(
        rig: tuple[Cia402Lockstep, Cia402Client]) -> None:
    link, cl = rig
    drive = link.drive
    fb = cl.recv_feedback(0.1)
    other = VirtualBus(channel=link.channel)
    try:
        emcys: list[bytes] = []
        link.add_listener(cast(can.Listener, type("L", (), {
            "on_message_received": lambda self, m: emcys.append(bytes(m.data))
            if m.arbitration_id == 0x81 else None, "stop": lambda self: None})()))
        syncs = drive.sync_count
        other.send(frame(0x080, b""))  # no counter although 0x1019 = 240
        other.send(frame(0x080, b"\x05\x00"))  # two bytes
        link.pump()
        assert drive.sync_count == syncs and drive.counters.bad_syncs == 2
        assert [e[:2] for e in emcys] == [b"\x40\x82"]  # 0x8240, once per run of bad SYNCs
        with pytest.raises(DriveStateLost) as err:
            cl.send_setpoint(fb.seq, [0.1, 0.1])
            cl.recv_feedback(0.1)
        assert err.value.reason == "second_sync_master"
    finally:
        other.shutdown()


def test_drive_refuses_a_counter_jump_with_emcy_8200(
        rig: tuple[Cia402Lockstep, Cia402Client]) -> None:
    link, cl = rig
    drive = link.drive
    cl.recv_feedback(0.1)
    other = VirtualBus(channel=link.channel)
    try:
        syncs = drive.sync_count
        last = (syncs - 1) % 240 + 1
        other.send(frame(0x080, bytes([(last + 7 - 1) % 240 + 1])))  # a jump of 7
        other.send(frame(0x080, bytes([0])))  # out of 1..0x1019
        link.pump()
        assert drive.sync_count == syncs and drive.counters.refused_syncs == 2
        assert drive.counters.emcy >= 1 and drive.state == PowerState.OPERATION_ENABLED
    finally:
        other.shutdown()


def _sync_dropper(link: Cia402Lockstep, drop: set[int]) -> None:
    count = iter(range(1, 10**6))
    link.drop = lambda msg, t: msg.arbitration_id == 0x080 and next(count) in drop


def test_one_lost_boundary_sync_costs_one_period(
        rig: tuple[Cia402Lockstep, Cia402Client]) -> None:
    """SYNC 40 (a period boundary, n = 2) lost: the drive learns of it at SYNC 41 (counter
    gap), sends the late TPDO then; the host has given that period up and returns the next
    TPDO with periods_elapsed = 2. No fault, the grid holds."""
    link, cl = rig
    sent = cl.counters.syncs
    _sync_dropper(link, {40 - sent})
    fb = cl.recv_feedback(0.1)
    elapsed = []
    for i in range(40):
        cl.send_setpoint(fb.seq, [0.3 * math.sin(i / 4), 0.1])
        fb = cl.recv_feedback(0.1)
        elapsed.append(cl.periods_elapsed)
    assert sorted(elapsed) == [1] * 39 + [2]
    assert cl.counters.lost_feedback == 1 and link.drive.counters.lost_syncs == 1
    assert link.drive.state == PowerState.OPERATION_ENABLED


def test_two_lost_tpdos_in_a_row_end_the_run(
        rig: tuple[Cia402Lockstep, Cia402Client]) -> None:
    """Three SYNCs lost in a row (two boundaries): the host gives the first TPDO up after
    half the watchdog (5 ms) and goes on, but the second is missing too, and while the host
    waits for it the drive, 10 cycles without SYNC, faults on SYNC loss (EMCY 0x8100): the
    run ends with that fault, named (a SYNC after the gap would be a counter jump of 4,
    refused with EMCY 0x8200)."""
    link, cl = rig
    sent = cl.counters.syncs
    _sync_dropper(link, {40 - sent, 41 - sent, 42 - sent})
    fb = cl.recv_feedback(0.1)
    with pytest.raises(Cia402Fault) as err:
        for _ in range(40):
            cl.send_setpoint(fb.seq, [0.0, 0.0])
            fb = cl.recv_feedback(0.1)
    assert err.value.emcy_code == 0x8100 and "WATCHDOG" in str(err.value)
    assert cl.counters.lost_feedback == 1 and link.drive.torque_nm_now == 0.0
