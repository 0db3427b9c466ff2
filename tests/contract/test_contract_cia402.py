"""The drive contract over CiA 402 (``drivers/CIA402.md``), in lockstep and cross-process.

Backends: ``lockstep`` (host and emulated drive in this process, one ``virtual`` channel,
simulated time), ``pty`` (``python -m firmware_sim.cia402_emulator --transport pty --pace
lockstep`` in a subprocess, opened with python-can's ``slcan`` like a USB-CAN adapter) and
``socketcand`` (the same on a TCP hub on 127.0.0.1), and ``env``: a real CiA 402 drive (or an
emulator started by hand) on ``HIL_CONTRACT_CIA402_INTERFACE`` / ``_CHANNEL`` / ``_NODE``
(default node 1; ``_EDS`` its EDS), skipped unless set, where only the tests that need no
emulator knob run (no fault injection, no linear plant, no drive-side counters). Cross-process
the host runs a
:class:`~drivers.cia402.clock.SteppedClock`: SYNCs as fast as the drive answers, so results
do not depend on wall-clock timing (the drive's physics is per SYNC).

Each test states the contract item it checks: state machine, playout timing (the exact
n-delay model), miss handling and watchdog, faults with EMCY, torque off on exit.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.cia402.client import Cia402Client, Cia402Fault, open_client
from drivers.cia402.clock import SteppedClock
from drivers.cia402.objects import Index, PowerState
from drivers.errors import DriveRefused, DriveStateLost
from drivers.protocol import FaultCode, FeedbackFlags
from drivers.units import COUNTS_PER_REV
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_lockstep import Cia402Lockstep
from firmware_sim.cli import parse_endpoint
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.motor import DMB1045, MotorPlant
from hil.design.ndelay import NDelayModel, ndelay_model

BACKENDS = ["lockstep", "pty", "socketcand", "env"]
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@dataclass
class Cia402Dut:
    backend: str
    client: Cia402Client
    bus: Any = None
    link: Cia402Lockstep | None = None
    process: subprocess.Popen[str] | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)
    other: Callable[[], can.BusABC] | None = None
    """Opens another participant's bus (lockstep, socketcand; None: pty and env have one)."""

    def report(self) -> dict[str, Any] | None:
        """The drive's counters: live in-process; cross-process stops the emulator first;
        None for a real drive (env)."""
        if self.backend == "env":
            return None
        if self.link is not None:
            d = self.link.drive
            d.check_counters()
            return {"drive": d.counters.as_dict(), "state": int(d.state)}
        proc = self.process
        assert proc is not None and proc.stdout is not None
        self.client.close()  # canopen's notifier first: the emulator's end goes away now
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        line = [x for x in out.splitlines() if x.startswith("COUNTERS ")][-1]
        return dict(json.loads(line[len("COUNTERS "):]))

    def close(self) -> None:
        for closer in reversed(self.closers):
            try:
                closer()
            except Exception:
                pass


def _start(backend: str, *, n: int, period_s: float, fault_at_s: float | None,
           latency_s: float = 0.0) -> Cia402Dut:
    if backend == "env":
        interface = os.environ.get("HIL_CONTRACT_CIA402_INTERFACE")
        if not interface:
            pytest.skip("set HIL_CONTRACT_CIA402_INTERFACE (and _CHANNEL, _NODE, _EDS) to run "
                        "the CiA 402 contract against a real drive")
        from drivers.bus import open_bus

        bus = open_bus(interface, os.environ.get("HIL_CONTRACT_CIA402_CHANNEL"))
        client = open_client(bus, int(os.environ.get("HIL_CONTRACT_CIA402_NODE", "1")),
                             eds=os.environ.get("HIL_CONTRACT_CIA402_EDS"))
        dut = Cia402Dut(backend, client, bus=bus)
        dut.closers += [bus.shutdown, client.close, client.torque_off]
        return dut
    if backend == "lockstep":
        def make(clock: Any) -> Cia402Drive:
            plant = MotorPlant(DMB1045, period_s=period_s, n=n, friction=False,
                               current_lag=False)
            config = FaultConfig(seed=1, fault_at_s=fault_at_s, latency_s=latency_s,
                                 jitter_s=latency_s)
            return Cia402Drive(1, plant, clock=clock, period_s=period_s, n=n,
                               faults=FaultInjector(config))

        link = Cia402Lockstep(make)
        dut = Cia402Dut(backend, open_client(link, link.drive.node_id), link=link,
                        other=lambda: VirtualBus(channel=link.channel))
        dut.closers.append(link.close)
        return dut
    cmd = [sys.executable, "-m", "firmware_sim.cia402_emulator", "--transport", backend,
           "--pace", "lockstep", "--period-s", repr(period_s), "--n", str(n),
           "--no-friction", "--no-current-lag"]
    if fault_at_s is not None:
        cmd += ["--fault-at-s", repr(fault_at_s)]
    if latency_s:
        cmd += ["--seed", "1", "--latency-s", repr(latency_s), "--jitter-s", repr(latency_s)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    where = parse_endpoint(proc.stdout.readline())
    extra = {"tcp_tune": True} if where.interface == "socketcand" else {}
    bus = can.Bus(interface=where.interface, channel=where.channel, **where.options, **extra)
    client = open_client(bus, 1, clock=SteppedClock())
    dut = Cia402Dut(backend, client, bus=bus, process=proc)
    if where.interface == "socketcand":
        dut.other = lambda: can.Bus(interface="socketcand", channel=where.channel,
                                    **where.options)

    def stop() -> None:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)

    dut.closers += [stop, bus.shutdown, client.close]
    return dut


@pytest.fixture(params=BACKENDS)
def start(request: pytest.FixtureRequest) -> Iterator[Callable[..., Cia402Dut]]:
    """``start(n=2, period_s=0.002, fault_at_s=None, latency_s=0) -> Cia402Dut``."""
    started: list[Cia402Dut] = []

    def go(n: int = 2, period_s: float = 0.002, fault_at_s: float | None = None,
           latency_s: float = 0.0, emulator_only: bool = False) -> Cia402Dut:
        if emulator_only and request.param == "env":
            pytest.skip("needs the emulated drive (linear plant or fault injection)")
        dut = _start(str(request.param), n=n, period_s=period_s, fault_at_s=fault_at_s,
                     latency_s=latency_s)
        started.append(dut)
        return dut

    yield go
    for dut in started:
        dut.close()


def test_state_machine_and_refusals(start: Callable[..., Cia402Dut]) -> None:
    """Bring-up to OPERATION ENABLED; comm parameters refused while operational; quick stop
    removes torque and holds; disable voltage leaves it; fault reset outside FAULT is a no-op."""
    dut = start()
    cl = dut.client
    cl.prepare(0.002, 2, 20.0, 5)
    assert cl.read_statusword() == PowerState.OPERATION_ENABLED
    with pytest.raises(DriveRefused, match="0x1006") as err:
        cl._sdo_write(Index.CYCLE_PERIOD_US, None, 500)
    assert err.value.result_code == 0x08000022
    assert cl.quick_stop() == PowerState.QUICK_STOP_ACTIVE
    assert cl._controlword(0x000F) == PowerState.QUICK_STOP_ACTIVE
    assert cl._controlword(0x0000) == PowerState.SWITCH_ON_DISABLED
    assert cl._controlword(0x0080) == PowerState.SWITCH_ON_DISABLED
    assert cl._sdo_read(Index.MAX_TORQUE) == round(20e6 / cl._rated_mnm)
    report = dut.report()
    if report is not None:
        assert report["state"] == int(PowerState.SWITCH_ON_DISABLED)


@pytest.mark.parametrize(("n", "latency_s"), [(2, 0.0), (3, 0.0), (2, 2e-4)])
def test_playout_equals_exact_ndelay_model(start: Callable[..., Cia402Dut], n: int,
                                           latency_s: float) -> None:
    """Encoder trajectory == Mizuno 2007 eq. (6) with d = 2, to one count, on every backend,
    also with injected latency + jitter (0.2 + 0.2 ms, every frame, both ways)."""
    period_s = 0.002 if n == 2 else 0.0021
    dut = start(n=n, period_s=period_s, latency_s=latency_s, emulator_only=True)
    cl = dut.client
    cl.prepare(period_s, n, 30.0, 5)
    rng = np.random.default_rng(11 + n)
    fb = cl.recv_feedback(0.1)
    origin = cl.position_counts
    assert origin is not None
    sent: list[list[int]] = []
    counts = [0]
    for _ in range(60):
        u = [int(v) for v in rng.integers(-3000, 3001, size=n)]
        cl.send_setpoint(fb.seq, [v * 1e-3 for v in u])
        sent.append(u)
        fb = cl.recv_feedback(0.1)
        assert not fb.flags & FeedbackFlags.MISSED
        counts.append(cl.position_counts - origin)  # type: ignore[operator]
    m1 = ndelay_model([1.0 / DMB1045.inertia_kgm2], [1.0, 0.0, 0.0], period_s, n)
    y = NDelayModel(m1.a, m1.b, 2, period_s, n).simulate(
        np.array([*sent, [0] * n], dtype=np.float64) * 1e-3)
    expected = np.floor(y * COUNTS_PER_REV / (2 * math.pi)).astype(np.int64)
    got = np.array(counts, dtype=np.int64)
    assert np.max(np.abs(got)) > 1000
    assert np.max(np.abs(got - expected)) <= 1
    cl.torque_off()
    report = dut.report()
    assert report is not None
    drive = report["drive"]
    assert drive["misses"] == 0 and drive["applied"] == drive["expected"] > 60 * n
    if latency_s and dut.link is None:
        assert report["delayed_frames"] > 60 * n  # the injector delayed (and only delayed)
        assert report["faults"]["dropped_rx"] == report["faults"]["dropped_tx"] == 0


def test_missed_answers_hold_then_watchdog_faults_with_emcy(
        start: Callable[..., Cia402Dut]) -> None:
    """A withheld answer: MISSED, the drive holds u_n and reports it in the miss mask;
    watchdog_periods × n held latches: FAULT, EMCY 0x8250, torque off."""
    dut = start()
    cl = dut.client
    cl.prepare(0.002, 2, 30.0, 2)
    fb = cl.recv_feedback(0.1)
    cl.send_setpoint(fb.seq, [0.5, 0.75])
    fb = cl.recv_feedback(0.1)
    fb = cl.recv_feedback(0.1)  # not answered
    assert fb.flags & FeedbackFlags.MISSED and fb.consecutive_misses == 1
    assert cl.last_miss_mask == 0b1
    with pytest.raises(Cia402Fault) as err:
        for _ in range(3):
            cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.WATCHDOG and err.value.emcy_code == 0x8250
    assert cl.read_statusword() == PowerState.FAULT
    cl.reset_fault()
    report = dut.report()
    if report is not None:
        assert report["drive"]["faults"] == 1 and report["drive"]["max_consecutive_misses"] == 4


def test_fault_emcy_reset_and_torque_off_on_exit(start: Callable[..., Cia402Dut]) -> None:
    """A drive fault (EMCY 0xFF00) ends the stream as Cia402Fault; a latched fault is reported
    by the next bring-up, cleared only on request; leaving the context removes torque."""
    dut = start(fault_at_s=0.04, emulator_only=True)
    cl = dut.client
    cl.prepare(0.002, 2, 30.0, 5)
    fb = cl.recv_feedback(0.1)
    with pytest.raises(Cia402Fault) as err:
        for _ in range(50):
            cl.send_setpoint(fb.seq, [0.1, 0.1])
            fb = cl.recv_feedback(0.1)
    assert err.value.fault_code == FaultCode.INJECTED and err.value.emcy_code == 0xFF00
    with pytest.raises(Cia402Fault, match="latched FAULT"):
        cl.prepare(0.002, 2, 30.0, 5)
    cl.prepare(0.002, 2, 30.0, 5, reset_fault=True)
    with pytest.raises(RuntimeError), cl:
        fb = cl.recv_feedback(0.1)
        cl.send_setpoint(fb.seq, [1.0, 1.0])
        cl.recv_feedback(0.1)
        raise RuntimeError("the law blew up")
    # shutdown by SDO; on a loaded machine a slow SDO answer makes torque_off fall back to
    # NMT pre-operational, which faults the drive (0x6007 = 1): torque is off either way
    assert cl.read_statusword() in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCH_ON_DISABLED,
                                    PowerState.FAULT)
    # (an emulator process, stopped, then disables voltage on its own way out)
    report = dut.report()
    assert report is not None
    assert report["state"] in (PowerState.READY_TO_SWITCH_ON, PowerState.SWITCH_ON_DISABLED,
                               PowerState.FAULT)


@pytest.mark.parametrize(("word", "reason"), [(0x0000, "drive_disabled"),
                                              (0x0002, "quick_stop")])
def test_supervision_names_a_drive_that_left_operation_enabled(
        start: Callable[..., Cia402Dut], word: int, reason: str) -> None:
    """Supervision (drivers/CIA402.md): a controlword written by SDO mid-stream (here by the
    host's own node, as another tool would; the host does not know who wrote it) shows in
    the next TPDO's statusword: recv_feedback raises DriveStateLost with the reason within
    2 periods."""
    dut = start()
    cl = dut.client
    if word == 0x0002:
        # stay in QUICK STOP ACTIVE (0x605A = 6): with 1/2 a drive at rest is in SWITCH ON
        # DISABLED by the next TPDO, which is drive_disabled
        cl._sdo_write(Index.QUICK_STOP_OPTION, None, 6)
    cl.prepare(0.002, 2, 30.0, 5)
    fb = cl.recv_feedback(0.1)
    for _ in range(5):
        cl.send_setpoint(fb.seq, [0.05, 0.05])
        fb = cl.recv_feedback(0.1)
    cl._sdo_write(Index.CONTROLWORD, None, word)
    periods = 0
    with pytest.raises(DriveStateLost) as err:
        while periods < 3:
            cl.send_setpoint(fb.seq, [0.05, 0.05])
            periods += 1
            fb = cl.recv_feedback(0.1)
    assert err.value.reason == reason and periods <= 2
    assert cl.state_lost is err.value
    cl.torque_off()
    assert cl.read_statusword() in (PowerState.SWITCH_ON_DISABLED, PowerState.READY_TO_SWITCH_ON)


@pytest.mark.parametrize(("cob", "data", "reason"), [
    (0x080, b"", "second_sync_master"),  # 0-byte SYNCs although 0x1019 is set
    (0x201, b"\x88\x13", "foreign_rpdo"),  # 5 N·m on the drive's RPDO COB-ID
])
def test_supervision_names_a_foreign_producer(start: Callable[..., Cia402Dut], cob: int,
                                              data: bytes, reason: str) -> None:
    """Another participant sends SYNCs or the drive's RPDO: the host, which never hears its
    own frames, names it at the next SYNC it sends."""
    dut = start(emulator_only=True)
    if dut.other is None:
        pytest.skip("needs a second participant on the bus (pty has one client)")
    cl = dut.client
    cl.prepare(0.002, 2, 30.0, 5)
    fb = cl.recv_feedback(0.1)
    other = dut.other()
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
    report = dut.report()
    assert report is not None and report["state"] != int(PowerState.OPERATION_ENABLED)
