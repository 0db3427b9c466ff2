"""Real time across processes: the emulator in its own process, the controller in another.

These are the only tests that run on the wall clock. Pass/fail never depends on how fast the
machine is: the VMs stall now and then (docs/architecture.md), so misses are tolerated and
counted, and every wait is bounded. What is asserted is behaviour: no fault in a normal run,
tracking within a bound, the watchdog removing torque after a controller is killed, torque-off
sent on SIGINT before the process exits, and a complete ``.rrd``.

The watcher in the SIGKILL/SIGINT tests is a second python-can ``socketcand`` client on the
emulator's bus (the hub broadcasts every frame to every client), so it sees exactly what the
drive and the controller put on the wire.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.bus import open_bus
from drivers.errors import FrameError
from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    MissReport,
    Opcode,
    Setpoint,
    Status,
    decode,
)
from hil.config.run import RunConfig
from hil.realtime.demo import DEMO_CONFIG, EmulatorProcess, demo_config, emulator_process
from hil.realtime.loop import StopReason
from hil.realtime.runner import execute
from hil.realtime.scheduling import realtime_thread
from hil.telemetry.readback import read_rrd

pytestmark = pytest.mark.slow

# 500 ms: rides out the VMs' stalls (up to ~70 ms seen, more under load) so a normal run never
# faults; the SIGKILL test still sees the watchdog fire within a second.
WATCHDOG_PERIODS = 250


def _config(watchdog_periods: int = WATCHDOG_PERIODS) -> RunConfig:
    cfg = demo_config()
    return dataclasses.replace(
        cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=watchdog_periods)
    )


def _config_file(tmp_path: Path, watchdog_periods: int = WATCHDOG_PERIODS) -> Path:
    text = DEMO_CONFIG.read_text()
    lines = [
        f"watchdog_periods = {watchdog_periods}" if line.startswith("watchdog_periods") else line
        for line in text.splitlines()
    ]
    path = tmp_path / "run.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def socketcand_emulator() -> Iterator[EmulatorProcess]:
    with emulator_process(_config(), transport="socketcand") as emu:
        yield emu


def _as_realtime_controller() -> None:
    """In the child before exec: SCHED_FIFO 10 where permitted, as ``chrt -f 10 hil run``."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))


def _controller(emu: EmulatorProcess, config: Path, *args: str) -> subprocess.Popen[str]:
    """``hil run`` in its own process, finding the bus the python-can way (environment).

    It runs at real-time priority where the system permits it, as a controller is deployed:
    CPU-bound processes beside the test must not decide whether it keeps its periods.
    """
    env = dict(
        os.environ,
        CAN_INTERFACE="socketcand",
        CAN_CHANNEL=emu.channel,
        CAN_CONFIG=json.dumps({"host": emu.options["host"], "port": emu.options["port"]}),
    )
    return subprocess.Popen(
        [sys.executable, "-m", "hil", "run", str(config), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_as_realtime_controller,
    )


def _frames(watcher: can.BusABC, deadline: float) -> Iterator[object]:
    """Decoded frames seen by the watcher until the deadline (undecodable ones skipped)."""
    while time.monotonic() < deadline:
        frame = watcher.recv(timeout=0.2)
        if frame is None:
            continue
        try:
            yield decode(frame)[1]
        except FrameError:
            continue


def _wait_for_setpoints(
    watcher: can.BusABC, ctrl: subprocess.Popen[str], count: int, timeout_s: float
) -> None:
    seen = 0
    for msg in _frames(watcher, time.monotonic() + timeout_s):
        if isinstance(msg, Setpoint):
            seen += 1
            if seen >= count:
                return
        if ctrl.poll() is not None:
            break
    out, err = ctrl.communicate(timeout=10.0) if ctrl.poll() is not None else ("", "")
    pytest.fail(f"saw only {seen} setpoints within {timeout_s} s; controller: {out} {err}")


@pytest.mark.parametrize("transport", ["pty", "socketcand"])
def test_realtime_run_across_processes_has_no_fault_and_tracks(transport: str) -> None:
    """2 s in real time to the emulator process, over slcan on a pty and over socketcand
    (issues 5 and 9).

    What is asserted is what the host causes, so machine load does not decide the verdict:

    - zero faults; every miss has exactly one cause, and the host heard the drive's split
      (MissReport); the emulator's own stalls never count toward the watchdog nor as the
      host's; nothing is lost on the transport;
    - at most 25 % of the periods miss, and while at most 15 % do, tracking RMS stays below
      400 counts (the lockstep run has 79; 400 counts = 3.8 mrad);
    - where the system grants real-time scheduling (the emulator's loop asks for SCHED_FIFO 20,
      its socketcand thread 19, and this controller thread runs at 10, as a deployment with
      ``chrt`` would), CPU-bound processes beside the test cannot delay the host: over
      socketcand at most 1 % of the periods are host-caused misses. (Over the pty, the kernel
      worker that moves the bytes runs at normal priority: its delays under load count as
      the host's, host plus transport latency, and are only bounded by the 25 %.)
    ``tools/bench_loop.py --load K`` measures the miss rates by cause.
    """
    cfg = _config().with_duration(2.0)
    with emulator_process(cfg, transport=transport) as emu:
        bus = emu.open_bus()
        try:
            with realtime_thread(10) as realtime:
                out = execute(cfg, bus)
        finally:
            bus.shutdown()
    res = out.result
    assert res.stop_reason is StopReason.COMPLETED, res.message
    assert res.periods == 1000
    summary = res.summary()
    assert out.client_counters["crc_errors"] == 0
    counters = json.loads(emu.counters_line or "{}")
    fw = counters["firmware"]
    # The drive counted at least the misses the controller was told about, each with one
    # cause, and the host's summary carries the drive's split.
    assert fw["misses"] >= summary["misses"]
    assert fw["misses"] == (fw["misses_host_late"] + fw["misses_drive_stalled"]
                            + fw["misses_transport"])
    causes = out.misses_by_cause
    assert causes is not None and sum(causes.values()) >= summary["misses"]
    assert causes["transport"] == 0
    assert summary["misses"] <= 250, (causes, summary)
    granted = realtime and counters["emulator"]["realtime_priority"]
    if transport == "socketcand" and granted:
        assert causes["host_late"] <= 10, (causes, summary)
    # Tracking is the law's business only while the link keeps its periods: up to 15 % misses
    # it stays within 400 counts (measured: load average 4). Beyond, the pty's delays under
    # load were the cause (counted above), and the adaptive law is not meant to ride them.
    if summary["misses"] <= 150:
        assert summary["rms_error_counts"] < 400, (causes, summary)


def test_sigkill_controller_watchdog_removes_torque(
    socketcand_emulator: EmulatorProcess, tmp_path: Path
) -> None:
    """Kill -9 the controller mid-run: the drive faults (WATCHDOG) after watchdog_periods
    periods without a setpoint, torque off, latched (docs/architecture.md#timing-model)."""
    emu = socketcand_emulator
    watcher = open_bus("socketcand", emu.channel, **emu.options)  # type: ignore[arg-type]
    ctrl = _controller(emu, _config_file(tmp_path), "--duration", "60", "--no-telemetry")
    try:
        _wait_for_setpoints(watcher, ctrl, 200, timeout_s=30.0)
        ctrl.kill()
        ctrl.wait(timeout=10.0)
        feedback_after = 0
        fault: Status | None = None
        reports: list[MissReport] = []
        for msg in _frames(watcher, time.monotonic() + 10.0):
            if isinstance(msg, Setpoint):
                feedback_after = 0  # frames already on the wire when the kill landed
                reports.clear()
            elif isinstance(msg, Feedback):
                feedback_after += 1
            elif isinstance(msg, MissReport):
                reports.append(msg)
            elif isinstance(msg, Status) and msg.state == DriveState.FAULT:
                fault = msg
                break
        assert fault is not None, "the drive never faulted after the controller died"
        assert fault.fault_code == FaultCode.WATCHDOG
        # The fault comes with the Feedback of the watchdog_periods-th missed period that
        # counts: the emulator's own stalls meanwhile (its MissReports say how many) do not.
        stalls = reports[-1].drive_stalled - reports[0].drive_stalled if reports else 0
        assert reports and reports[-1].watchdog_count == WATCHDOG_PERIODS - 1
        assert feedback_after <= WATCHDOG_PERIODS + 1 + stalls
        # From then on the drive reports FAULT and not ENABLED: no torque.
        for msg in _frames(watcher, time.monotonic() + 5.0):
            if isinstance(msg, Feedback):
                assert msg.flags & FeedbackFlags.FAULT
                assert not msg.flags & FeedbackFlags.ENABLED
                break
        else:
            pytest.fail("no Feedback after the fault")
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
            ctrl.wait(timeout=10.0)
        watcher.shutdown()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stop_signal_sends_torque_off_and_keeps_a_complete_rrd(
    socketcand_emulator: EmulatorProcess, tmp_path: Path, signum: int
) -> None:
    """Ctrl-C (or SIGTERM) the controller: torque-off goes on the wire before it exits, exit
    code 130, and the ``.rrd`` holds one row per period run on every servo path."""
    emu = socketcand_emulator
    rrd = tmp_path / "run.rrd"
    watcher = open_bus("socketcand", emu.channel, **emu.options)  # type: ignore[arg-type]
    ctrl = _controller(emu, _config_file(tmp_path), "--duration", "60", "--rrd", str(rrd),
                       "--json")
    try:
        _wait_for_setpoints(watcher, ctrl, 200, timeout_s=30.0)
        ctrl.send_signal(signum)
        torque_off = False
        for msg in _frames(watcher, time.monotonic() + 10.0):
            if isinstance(msg, Command) and msg.opcode == Opcode.TORQUE_OFF:
                torque_off = True
                break
        assert torque_off, f"no TORQUE_OFF command on the bus after {signal.Signals(signum).name}"
        out, err = ctrl.communicate(timeout=30.0)
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
            ctrl.communicate(timeout=10.0)
        watcher.shutdown()
    assert ctrl.returncode == 130, err
    summary = json.loads(out)
    assert summary["stop_reason"] == ("interrupted" if signum == signal.SIGINT else "terminated")
    periods = summary["periods"]
    assert periods >= 200
    assert summary["telemetry_process"] is True  # real time: no Rerun call in the controller
    counts = read_rrd(rrd).row_counts()
    for path in ("servo/position", "servo/reference", "servo/error_counts", "servo/torque/u1",
                 "servo/torque/u2"):
        assert counts.get(path) == periods, (path, counts.get(path), periods)
    # timing every 50 periods (the worst of each window) and the last, partial window
    windows = len(range(0, periods, 50)) + ((periods - 1) % 50 != 0)
    assert counts.get("timing/reply_latency_us") == windows, (counts, periods)
