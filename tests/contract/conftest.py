"""Backends for the drive contract suite: one set of tests, several drives.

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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import pytest

from drivers.errors import FrameError
from drivers.protocol import (
    Command,
    DriveState,
    Feedback,
    HeartbeatDrive,
    Opcode,
    Status,
    decode,
    encode,
    encode_setpoint,
)
from drivers.units import Unwrapper
from firmware_sim.cli import make_plant_factory, parse_endpoint
from firmware_sim.emulator import Emulator, LockstepHostBus
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware

LOCKSTEP_TIMEOUT_S = 2.0
"""pty backend: wall-clock wait of the emulator for an expected setpoint before it misses."""

RECV_TIMEOUT_S = 10.0
"""Bound on every wait for a frame (far above any normal answer time)."""

BACKENDS = ["lockstep", "pty", "env"]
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
    """One drive behind one host bus, whatever the backend."""

    def __init__(self, backend: str, host: Host, options: DriveOptions) -> None:
        self.backend = backend
        self.host = host
        self.options = options
        self.emulator: Emulator | None = None
        self.process: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str] = queue.Queue()
        self._final: dict[str, Any] | None = None
        self._closers: list[Callable[[], None]] = []

    @property
    def node(self) -> int:
        return self.options.node

    def counters(self) -> dict[str, Any]:
        """The drive's own report: ``firmware`` counters, ``faults`` counters, final state.

        In-process: read live. pty: stops the emulator (torque off) and parses its
        ``COUNTERS`` line, so call it last.
        """
        if self.emulator is not None:
            fw = self.emulator.firmware
            fw.check_counters()
            faults = fw.faults.counters.as_dict() if isinstance(fw.faults, FaultInjector) else {}
            return {"firmware": fw.counters.as_dict(), "faults": faults,
                    "state": int(fw.state), "fault_code": int(fw.fault_code),
                    "encoder_counts": int(fw.plant.encoder_counts())}
        if self.process is not None:
            return self._stop_process()
        pytest.skip("the env backend exposes no firmware counters")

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
    dut = DriveUnderTest("lockstep", Host(bus, options.node), options)
    dut.emulator = emu
    dut._closers += [emu.close, bus.shutdown]
    return dut


def _start_pty(options: DriveOptions) -> DriveUnderTest:
    cmd = [sys.executable, "-m", "firmware_sim", "--transport", "pty", "--pace", "lockstep",
           "--lockstep-timeout-s", repr(LOCKSTEP_TIMEOUT_S), "--idle-period-s",
           repr(options.period_s), *options.cli()]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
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
    dut = DriveUnderTest("pty", Host(bus, options.node), options)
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
    dut = DriveUnderTest("env", Host(bus, node), DriveOptions(node=node))
    dut._closers += [bus.shutdown, dut.host.safe]
    dut.host.safe()
    return dut


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def start_drive(backend: str) -> Iterator[Callable[..., DriveUnderTest]]:
    """``start_drive(emulator_only=False, **DriveOptions fields) -> DriveUnderTest``.

    With ``emulator_only=True`` (the test sets the plant, injects faults or reads firmware
    counters) the env backend is skipped.
    """
    started: list[DriveUnderTest] = []

    def start(emulator_only: bool = False, **kwargs: Any) -> DriveUnderTest:
        if backend == "env" and emulator_only:
            pytest.skip("needs an emulated drive (plant choice, fault injection or counters)")
        options = DriveOptions(**kwargs)
        dut = {"lockstep": _start_lockstep, "pty": _start_pty, "env": _start_env}[backend](
            options)
        started.append(dut)
        dut.host.feedback()  # booted and talking
        return dut

    yield start
    for dut in started:
        dut.close()
