"""Drives for the contract suite: one set of cases, two protocols, several backends each.

Its fixtures are in ``conftest.py``.

Every case runs on every (protocol, backend) pair of :data:`TARGETS`; a case that has no
meaning on a protocol is skipped by :func:`only_on` with the reason (``pytest -rs`` lists
them). Cases that mean the same on both wires are written once against :class:`Port`.

hil protocol:

- ``lockstep``: the emulator in this process on python-can's ``virtual`` bus, pumped by the
  host's :class:`~firmware_sim.emulator.LockstepHostBus` (single thread, deterministic).
- ``pty``: ``python -m firmware_sim --transport pty --pace lockstep`` in a subprocess; the host
  opens the pty with python-can's ``slcan`` interface, exactly like a USB-CAN adapter. The
  subprocess ends a period as soon as its setpoint arrives, so results do not depend on
  wall-clock timing; a deliberately missing setpoint costs ``LOCKSTEP_TIMEOUT_S`` of wall time.
- ``env``: whatever drive answers on ``HIL_CONTRACT_INTERFACE`` / ``HIL_CONTRACT_CHANNEL``
  (socketcan, a real drive, an emulator started by hand; node ``HIL_CONTRACT_NODE``, default
  1). Only the tests that need no emulator-side knob (plant choice, fault injection, firmware
  counters) run there; the others are skipped with the reason.

CiA 402 (``drivers/CIA402.md``; host :class:`~drivers.cia402.client.Cia402Client`):

- ``lockstep``: host network and emulated drive in this process on one ``virtual`` channel,
  simulated time (:class:`~firmware_sim.cia402_lockstep.Cia402Lockstep`).
- ``pty`` / ``socketcand``: ``python -m firmware_sim.cia402_emulator --pace lockstep`` in a
  subprocess, over a pty (``slcan``) or a TCP hub on 127.0.0.1; the host runs a
  :class:`~drivers.cia402.clock.SteppedClock` (SYNCs as fast as the drive answers, the drive's
  physics per SYNC), so results do not depend on wall-clock timing.
- ``env``: a real CiA 402 drive (or an emulator started by hand) on
  ``HIL_CONTRACT_CIA402_INTERFACE`` / ``_CHANNEL`` / ``_NODE`` (default 1; ``_EDS`` its EDS),
  skipped unless set.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.cia402.client import Cia402Client, open_client
from drivers.cia402.clock import SteppedClock
from drivers.client import DriveClient
from drivers.errors import DriveFault, DriveRefused, FrameError
from drivers.protocol import (
    Command,
    DriveState,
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
from drivers.units import Unwrapper
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_lockstep import Cia402Lockstep
from firmware_sim.cli import make_plant_factory, parse_endpoint
from firmware_sim.emulator import Emulator, LockstepHostBus
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware, PlantFactory

LOCKSTEP_TIMEOUT_S = 2.0
"""pty backend: wall-clock wait of the emulator for an expected setpoint before it misses."""

RECV_TIMEOUT_S = 10.0
"""Bound on every wait for a frame (far above any normal answer time)."""

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_channels = itertools.count()


@dataclass
class DriveOptions:
    """Emulator-side configuration of one drive under test."""

    node: int = 1
    period_s: float = 0.002
    n: int = 3
    torque_limit_nm: float = 30.0
    watchdog_periods: int = 5
    friction: bool = False
    current_lag: bool = False
    tf_num: Sequence[float] | None = None
    tf_den: Sequence[float] | None = None
    faults: FaultConfig = field(default_factory=FaultConfig)

    def cli(self) -> list[str]:
        f = self.faults
        args = [
            "--node", str(self.node), "--period-s", repr(self.period_s), "--n", str(self.n),
            "--torque-limit-nm", repr(self.torque_limit_nm),
            "--watchdog-periods", str(self.watchdog_periods),
            "--seed", str(f.seed), "--drop-rx", repr(f.drop_rx), "--drop-tx", repr(f.drop_tx),
            "--latency-s", repr(f.latency_s), "--jitter-s", repr(f.jitter_s),
            "--duplicate-rate", repr(f.duplicate_rate), "--corrupt-rate", repr(f.corrupt_rate),
            "--glitch-rate", repr(f.glitch_rate), "--glitch-counts", str(f.glitch_counts),
        ]
        for start, end in f.bus_off:
            args += ["--bus-off", f"{start!r}:{end!r}"]
        if f.fault_at_s is not None:
            args += ["--fault-at-s", repr(f.fault_at_s)]
        if not self.friction:
            args.append("--no-friction")
        if not self.current_lag:
            args.append("--no-current-lag")
        if self.tf_num is not None and self.tf_den is not None:
            args += ["--tf-num", ",".join(map(repr, self.tf_num)),
                     "--tf-den", ",".join(map(repr, self.tf_den))]
        return args


class Host:
    """The host side of the contract: raw protocol frames with bounded waits.

    Keeps every Status and HeartbeatDrive seen while waiting for something else.
    """

    def __init__(self, bus: can.BusABC, node: int) -> None:
        self.bus = bus
        self.node = node
        self.statuses: list[Status] = []
        self.heartbeats: list[HeartbeatDrive] = []
        self.unwrapper = Unwrapper()
        self.bad_frames = 0
        self._token = itertools.count(1)

    def _next(self, timeout_s: float = RECV_TIMEOUT_S) -> object:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                raise TimeoutError("no frame from the drive")
            frame = self.bus.recv(min(remaining, 0.5))
            if frame is None:
                continue
            try:
                node, msg = decode(frame)
            except FrameError:
                self.bad_frames += 1  # e.g. a Feedback corrupted by fault injection
                continue
            if node != self.node:
                continue
            if isinstance(msg, Status):
                self.statuses.append(msg)
            elif isinstance(msg, HeartbeatDrive):
                self.heartbeats.append(msg)
            return msg

    def feedback(self, timeout_s: float = RECV_TIMEOUT_S) -> Feedback:
        """The next Feedback (Status/heartbeats on the way are recorded)."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._next(max(deadline - time.monotonic(), 1e-3))
            if isinstance(msg, Feedback):
                self.unwrapper.update(msg.position_counts)
                return msg

    def heartbeat(self, timeout_s: float = RECV_TIMEOUT_S) -> HeartbeatDrive:
        """The next HeartbeatDrive."""
        deadline = time.monotonic() + timeout_s
        seen = len(self.heartbeats)
        while len(self.heartbeats) == seen:
            self._next(max(deadline - time.monotonic(), 1e-3))
        return self.heartbeats[seen]

    def status(self, timeout_s: float = RECV_TIMEOUT_S) -> Status:
        """The next Status."""
        deadline = time.monotonic() + timeout_s
        seen = len(self.statuses)
        while len(self.statuses) == seen:
            self._next(max(deadline - time.monotonic(), 1e-3))
        return self.statuses[seen]

    def command(self, opcode: int, **kwargs: int) -> Status:
        """Send a Command and return its Status reply (matched by opcode and token)."""
        token = next(self._token) & 0xFF
        self.bus.send(encode(Command(opcode, token, **kwargs), self.node))
        while True:
            st = self.status()
            if st.reply_opcode == opcode and st.token == token:
                return st

    def configure(self, period_s: float, n: int, torque_limit_nm: float,
                  watchdog_periods: int) -> Status:
        return self.command(Opcode.CONFIGURE, period_us=round(period_s * 1e6), n=n,
                            watchdog_periods=watchdog_periods,
                            torque_limit_mnm=round(torque_limit_nm * 1000))

    def setpoint(self, seq: int, torques_mnm: Sequence[int]) -> None:
        self.bus.send(encode_setpoint(self.node, seq, list(torques_mnm)))

    def send(self, frame: can.Message) -> None:
        self.bus.send(frame)

    def enable(self) -> Feedback:
        """ENABLE, then return the first Feedback sent ENABLED (the one to answer first)."""
        st = self.command(Opcode.ENABLE)
        assert st.state == DriveState.ENABLED, st
        return self.feedback()

    def safe(self) -> None:
        """Leave the drive torque-off and out of fault (for shared real drives)."""
        st = self.command(Opcode.TORQUE_OFF)
        if st.state == DriveState.FAULT:
            self.command(Opcode.FAULT_RESET)


class DriveUnderTest:
    """One drive behind one host bus, whatever the protocol and backend."""

    def __init__(self, protocol: str, backend: str, side: Host | Cia402Side,
                 options: DriveOptions) -> None:
        self.protocol = protocol
        self.backend = backend
        self.side = side
        self.options = options
        self.port: Port = HilPort(side) if isinstance(side, Host) else Cia402Port(side.client)
        self.emulator: Emulator | None = None
        self.process: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str] = queue.Queue()
        self._final: dict[str, Any] | None = None
        self._closers: list[Callable[[], None]] = []
        self.other: Callable[[], can.BusABC] | None = (
            side.other if isinstance(side, Cia402Side) else None)
        """Opens another participant's bus (None where the transport has one client: pty)."""

    @property
    def node(self) -> int:
        return self.options.node

    @property
    def host(self) -> Host:
        """The raw hil-protocol host (hil protocol only)."""
        assert isinstance(self.side, Host), "a hil-protocol case ran on CiA 402"
        return self.side

    @property
    def cia402(self) -> Cia402Side:
        """The CiA 402 client and its link or process (CiA 402 only)."""
        assert isinstance(self.side, Cia402Side), "a CiA 402 case ran on the hil protocol"
        return self.side

    def client(self) -> DriveClient | Cia402Client:
        """The protocol's host driver (the one the loop uses) on this drive."""
        if isinstance(self.side, Host):
            return DriveClient(self.side.bus, self.node)
        return self.side.client

    def counters(self) -> dict[str, Any]:
        """The drive's own report: ``drive`` counters, ``faults`` (the injector's), ``state``,
        ``fault_code``, ``encoder_counts``.

        In-process: read live. Cross-process: stops the emulator (torque off) and parses its
        ``COUNTERS`` line, so call it last.
        """
        if self.backend == "env":
            pytest.skip("the env backend exposes no drive-side counters")
        if isinstance(self.side, Cia402Side):
            return self.side.report()
        if self.emulator is not None:
            fw = self.emulator.firmware
            fw.check_counters()
            faults = fw.faults.counters.as_dict() if isinstance(fw.faults, FaultInjector) else {}
            return {"drive": fw.counters.as_dict(), "faults": faults,
                    "state": int(fw.state), "fault_code": int(fw.fault_code),
                    "encoder_counts": int(fw.plant.encoder_counts())}
        final = dict(self._stop_process())
        final["drive"] = final.pop("firmware")
        return final

    def _stop_process(self) -> dict[str, Any]:
        if self._final is not None:
            return self._final
        proc = self.process
        assert proc is not None
        proc.terminate()
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while True:
            try:
                line = self._lines.get(timeout=max(deadline - time.monotonic(), 1e-3))
            except queue.Empty as err:
                raise TimeoutError("emulator printed no COUNTERS line") from err
            if line.startswith("COUNTERS "):
                self._final = json.loads(line[len("COUNTERS "):])
                break
        assert proc.wait(timeout=RECV_TIMEOUT_S) == 0
        return self._final

    def close(self) -> None:
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:
                pass


def _start_lockstep(options: DriveOptions) -> DriveUnderTest:
    factory = make_plant_factory(friction=options.friction, current_lag=options.current_lag,
                                 tf_num=options.tf_num, tf_den=options.tf_den)
    fw = DriveFirmware(
        options.node, factory(options.period_s, options.n), period_s=options.period_s,
        n=options.n, torque_limit_nm=options.torque_limit_nm,
        watchdog_periods=options.watchdog_periods, faults=FaultInjector(options.faults),
        plant_factory=factory,
    )
    channel = f"contract-{os.getpid()}-{next(_channels)}"
    emu = Emulator.on_virtual(channel, fw)
    bus = LockstepHostBus(can.Bus(interface="virtual", channel=channel), emu)
    dut = DriveUnderTest("hil", "lockstep", Host(bus, options.node), options)
    dut.other = lambda: VirtualBus(channel=channel)
    dut.emulator = emu
    dut._closers += [emu.close, bus.shutdown]
    return dut


def _start_pty(options: DriveOptions) -> DriveUnderTest:
    cmd = [sys.executable, "-m", "firmware_sim", "--transport", "pty", "--pace", "lockstep",
           "--lockstep-timeout-s", repr(LOCKSTEP_TIMEOUT_S), "--idle-period-s",
           repr(options.period_s), *options.cli()]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))

    threading.Thread(target=pump, daemon=True).start()
    try:
        first = lines.get(timeout=30.0)
    except queue.Empty:
        proc.kill()
        raise TimeoutError("emulator subprocess printed no ENDPOINT line") from None
    where = parse_endpoint(first)
    assert where.interface == "slcan", first
    bus = can.Bus(interface="slcan", channel=where.channel, **where.options)
    dut = DriveUnderTest("hil", "pty", Host(bus, options.node), options)
    dut.process = proc
    dut._lines = lines

    def stop() -> None:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=RECV_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    dut._closers += [stop, bus.shutdown]
    return dut


def _start_env(options: DriveOptions) -> DriveUnderTest:
    interface = os.environ.get("HIL_CONTRACT_INTERFACE")
    if not interface:
        pytest.skip("set HIL_CONTRACT_INTERFACE (and HIL_CONTRACT_CHANNEL) to run the contract "
                    "suite against socketcan or a real drive")
    from drivers.bus import open_bus

    node = int(os.environ.get("HIL_CONTRACT_NODE", "1"))
    bus = open_bus(interface, os.environ.get("HIL_CONTRACT_CHANNEL"))
    dut = DriveUnderTest("hil", "env", Host(bus, node), DriveOptions(node=node))
    dut._closers += [bus.shutdown, dut.host.safe]
    dut.host.safe()
    return dut


# ---------------------------------------------------------------------------- CiA 402
class Cia402Side:
    """What a CiA 402 drive under test has besides its client (see ``_start_cia402``)."""

    def __init__(self, client: Cia402Client) -> None:
        self.client = client
        self.link: Cia402Lockstep | None = None
        self.process: subprocess.Popen[str] | None = None
        self.other: Callable[[], can.BusABC] | None = None
        """Opens another participant's bus (lockstep, socketcand; None: pty and env have one)."""
        self._final: dict[str, Any] | None = None

    def report(self) -> dict[str, Any]:
        """Live in-process; cross-process stops the emulator and parses its COUNTERS line."""
        if self.link is not None:
            d = self.link.drive
            d.check_counters()
            faults = self.link.faults
            return {"drive": d.counters.as_dict(), "state": int(d.state),
                    "fault_code": int(d.fault_code),
                    "encoder_counts": int(d.plant.encoder_counts()),
                    "faults": faults.counters.as_dict() if faults is not None else {}}
        if self._final is not None:
            return self._final
        proc = self.process
        assert proc is not None and proc.stdout is not None
        self.client.close()  # canopen's notifier first: the emulator's end goes away now
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        line = [x for x in out.splitlines() if x.startswith("COUNTERS ")][-1]
        self._final = dict(json.loads(line[len("COUNTERS "):]))
        return self._final


def _cia402_plant(options: DriveOptions) -> PlantFactory:
    return make_plant_factory(friction=options.friction, current_lag=options.current_lag,
                              tf_num=options.tf_num, tf_den=options.tf_den,
                              seed=options.faults.seed)


def _start_cia402(backend: str, options: DriveOptions) -> DriveUnderTest:
    if options.node != 1:
        raise ValueError("the CiA 402 contract drives node 1")
    if backend == "env":
        interface = os.environ.get("HIL_CONTRACT_CIA402_INTERFACE")
        if not interface:
            pytest.skip("set HIL_CONTRACT_CIA402_INTERFACE (and _CHANNEL, _NODE, _EDS) to run "
                        "the CiA 402 contract against a real drive")
        from drivers.bus import open_bus

        bus = open_bus(interface, os.environ.get("HIL_CONTRACT_CIA402_CHANNEL"))
        client = open_client(bus, int(os.environ.get("HIL_CONTRACT_CIA402_NODE", "1")),
                             eds=os.environ.get("HIL_CONTRACT_CIA402_EDS"))
        dut = DriveUnderTest("cia402", backend, Cia402Side(client), options)
        dut._closers += [bus.shutdown, client.close, client.torque_off]
        return dut
    factory = _cia402_plant(options)
    if backend == "lockstep":
        def make(clock: Callable[[], float]) -> Cia402Drive:
            return Cia402Drive(options.node, factory(options.period_s, options.n), clock=clock,
                               plant_factory=factory, period_s=options.period_s, n=options.n,
                               faults=FaultInjector(options.faults))

        link = Cia402Lockstep(make)
        side = Cia402Side(open_client(link, link.drive.node_id))
        side.link = link
        side.other = lambda: VirtualBus(channel=link.channel)
        dut = DriveUnderTest("cia402", backend, side, options)
        dut._closers.append(link.close)
        return dut
    cmd = [sys.executable, "-m", "firmware_sim.cia402_emulator", "--transport", backend,
           "--pace", "lockstep", *_cia402_cli(options)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    where = parse_endpoint(proc.stdout.readline())
    extra = {"tcp_tune": True} if where.interface == "socketcand" else {}
    bus = can.Bus(interface=where.interface, channel=where.channel, **where.options, **extra)
    side = Cia402Side(open_client(bus, options.node, clock=SteppedClock()))
    side.process = proc
    if where.interface == "socketcand":
        side.other = lambda: can.Bus(interface="socketcand", channel=where.channel,
                                     **where.options)
    dut = DriveUnderTest("cia402", backend, side, options)

    def stop() -> None:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)

    dut._closers += [stop, bus.shutdown, side.client.close]
    return dut


def _cia402_cli(options: DriveOptions) -> list[str]:
    """The CiA 402 emulator's options for ``options`` (the subset it has; checked)."""
    f = options.faults
    if f.corrupt_rate or f.glitch_rate or f.bus_off:
        raise ValueError("the CiA 402 emulator process has no corrupt/glitch/bus-off options")
    args = ["--node", str(options.node), "--period-s", repr(options.period_s),
            "--n", str(options.n), "--seed", str(f.seed), "--drop-rx", repr(f.drop_rx),
            "--drop-tx", repr(f.drop_tx), "--latency-s", repr(f.latency_s),
            "--jitter-s", repr(f.jitter_s), "--duplicate-rate", repr(f.duplicate_rate)]
    if f.fault_at_s is not None:
        args += ["--fault-at-s", repr(f.fault_at_s)]
    if not options.friction:
        args.append("--no-friction")
    if not options.current_lag:
        args.append("--no-current-lag")
    if options.tf_num is not None and options.tf_den is not None:
        args += ["--tf-num", ",".join(map(repr, options.tf_num)),
                 "--tf-den", ",".join(map(repr, options.tf_den))]
    return args


# ---------------------------------------------------------------------------- both protocols
class Port:
    """The contract's host side, protocol-neutral: what every case that means the same on
    both wires does. ``start`` configures and enables and returns the first Feedback to
    answer; ``feedback`` raises :class:`~drivers.errors.DriveFault` when the drive reports a
    fault (the hil protocol's FAULT flag + Status, CiA 402's statusword/EMCY); torques are mN·m
    (CiA 402: per mille of 0x6076 = 1 N·m, the same integers)."""

    def start(self, period_s: float, n: int, torque_limit_nm: float,
              watchdog_periods: int) -> Feedback:
        raise NotImplementedError

    def setpoint(self, seq: int, torques_mnm: Sequence[int]) -> None:
        raise NotImplementedError

    def feedback(self) -> Feedback:
        raise NotImplementedError

    @property
    def counts(self) -> int:
        """Unwrapped encoder position of the last Feedback, counts."""
        raise NotImplementedError

    def torque_off(self) -> None:
        raise NotImplementedError

    def reset_fault(self) -> None:
        raise NotImplementedError


class HilPort(Port):
    """Raw hil-protocol frames (:class:`Host`)."""

    def __init__(self, host: Host) -> None:
        self.host = host

    def start(self, period_s: float, n: int, torque_limit_nm: float,
              watchdog_periods: int) -> Feedback:
        st = self.host.configure(period_s, n, torque_limit_nm, watchdog_periods)
        if st.result != Result.OK:
            raise DriveRefused(f"CONFIGURE: result {st.result}", result_code=st.result)
        st = self.host.command(Opcode.ENABLE)
        if st.result != Result.OK:
            raise DriveRefused(f"ENABLE: result {st.result} in state {st.state}",
                               result_code=st.result)
        return self.host.feedback()

    def setpoint(self, seq: int, torques_mnm: Sequence[int]) -> None:
        self.host.setpoint(seq, torques_mnm)

    def feedback(self) -> Feedback:
        fb = self.host.feedback()
        if fb.flags & FeedbackFlags.FAULT:
            st = self.host.statuses[-1]  # unsolicited, sent just before this Feedback
            raise DriveFault(f"Feedback {fb.seq}: FAULT {st.fault_code}",
                             fault_code=st.fault_code, missed=bool(fb.flags & FeedbackFlags.MISSED))
        return fb

    @property
    def counts(self) -> int:
        return self.host.unwrapper.counts

    def torque_off(self) -> None:
        assert self.host.command(Opcode.TORQUE_OFF).result == Result.OK

    def reset_fault(self) -> None:
        st = self.host.command(Opcode.FAULT_RESET)
        if st.result != Result.OK:
            raise DriveRefused(f"FAULT_RESET: result {st.result}", result_code=st.result)


class Cia402Port(Port):
    """:class:`Cia402Client`: SYNC/RPDO/TPDO and SDO (the CiA 402 host has no raw level: the
    timing is the client's, ``drivers/CIA402.md``)."""

    def __init__(self, client: Cia402Client) -> None:
        self.client = client

    def start(self, period_s: float, n: int, torque_limit_nm: float,
              watchdog_periods: int) -> Feedback:
        self.client.prepare(period_s, n, torque_limit_nm, watchdog_periods)
        return self.client.recv_feedback(CIA402_FEEDBACK_S)

    def setpoint(self, seq: int, torques_mnm: Sequence[int]) -> None:
        self.client.send_setpoint(seq, [v * 1e-3 for v in torques_mnm])

    def feedback(self) -> Feedback:
        return self.client.recv_feedback(CIA402_FEEDBACK_S)

    @property
    def counts(self) -> int:
        counts = self.client.position_counts
        assert counts is not None
        return counts

    def torque_off(self) -> None:
        assert self.client.torque_off()

    def reset_fault(self) -> None:
        self.client.reset_fault()


CIA402_FEEDBACK_S = 0.1
"""CiA 402 Feedback wait (simulated time in lockstep; cross-process the stepped clock's
wall-clock floor applies)."""

TARGETS = [("hil", "lockstep"), ("hil", "pty"), ("hil", "env"),
           ("cia402", "lockstep"), ("cia402", "pty"), ("cia402", "socketcand"),
           ("cia402", "env")]
"""(protocol, backend) pairs every contract case runs on."""


def only_on(protocol: str, wanted: str, why: str) -> None:
    """Skip a case that has no meaning on ``protocol``, naming why (``why`` says it)."""
    if protocol != wanted:
        pytest.skip(f"no meaning on {protocol}: {why}")
