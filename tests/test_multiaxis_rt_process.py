"""N axes in real time against the group emulator process behind its socketcand hub
(firmware_sim/group_emulator.py, hil/multiaxis/realtime.py, hil/cli/multiaxis.py).

Behaviour only, never timing figures (the machine is shared): the run completes, exit codes,
torque off on every axis (the emulator's own end states and counters), the axis and the
reason named. Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drivers.protocol import DriveState, FaultCode, Function
from hil.cli import main
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.multiaxis.realtime import group_emulator_process, run_realtime
from hil.realtime.loop import StopReason
from hil.telemetry import paths
from hil.telemetry.blueprint import group_view_names
from hil.telemetry.readback import read_rrd

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "examples" / "arm" / "arm_pid.toml"


@pytest.fixture(scope="module")
def arm_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The arm with a 100 ms drive watchdog (50 periods): a stall of this shared machine's
    host process must not fault a drive in a test of behaviour."""
    text = ARM.read_text()
    assert "[drive]\n" in text
    path = tmp_path_factory.mktemp("arm") / "arm_pid.toml"
    path.write_text(text.replace("[drive]\n", "[drive]\nwatchdog_periods = 50\n"))
    return path


def _arm(path: Path, duration_s: float) -> MultiAxisConfig:
    cfg = load_any_config(path)
    assert isinstance(cfg, MultiAxisConfig)
    assert all(a.run.drive.watchdog_periods == 50 for a in cfg.axes)
    return cfg.with_duration(duration_s)


def _counters(line: str | None) -> dict[str, Any]:
    assert line is not None, "the group emulator printed no COUNTERS line"
    out: dict[str, Any] = json.loads(line)
    return out


def test_the_arm_runs_in_real_time_and_every_node_ends_torque_off(arm_file: Path) -> None:
    cfg = _arm(arm_file, 0.6)
    with group_emulator_process(cfg) as emu:
        bus = emu.open_bus()
        try:
            res = run_realtime(cfg, bus)
        finally:
            bus.shutdown()
    assert res.stop_reason is StopReason.COMPLETED, res.message
    assert res.exit_code == 0 and res.periods == 300
    assert all(a.torque_off_acknowledged for a in res.axes)
    # the group's time base reached the host: one GroupSync per period at least
    assert isinstance(res.extra["group_syncs"], int) and res.extra["group_syncs"] >= 300
    assert res.reply_latency.count > 0
    report = _counters(emu.counters_line)
    assert report["master_node"] == 1
    for node in ("1", "2"):
        n = report["nodes"][node]
        assert n["state"] == DriveState.DISABLED
        assert n["firmware"]["applied"] > 0  # the host's setpoints reached both drives
    assert report["nodes"]["2"]["group"]["syncs_rx"] > 0  # the follower latched at them


def test_a_fault_on_one_axis_takes_torque_off_every_axis_and_names_it(arm_file: Path) -> None:
    # control time of the emulator since it started: after the bring-up (bounded by the
    # heartbeat and reply timeouts, well under 2 s), before the run's end
    cfg = _arm(arm_file, 8.0)
    with group_emulator_process(cfg, node_extra={2: ["--fault-at-s", "2.5"]}) as emu:
        bus = emu.open_bus()
        try:
            res = run_realtime(cfg, bus)
        finally:
            bus.shutdown()
    assert res.stop_reason is StopReason.DRIVE_FAULT
    assert res.exit_code == 1
    assert res.axis == "joint2" and res.axis_node == 2
    assert "axis joint2 (node 2)" in res.message
    assert res.axes[1].fault_code == FaultCode.INJECTED
    assert res.periods < 4000
    report = _counters(emu.counters_line)
    assert report["group"]["host_group_torque_offs"] == 1
    n1, n2 = report["nodes"]["1"], report["nodes"]["2"]
    assert n1["group"]["group_torque_offs"] == 1 and n2["group"]["group_torque_offs"] == 1
    assert n1["state"] == DriveState.DISABLED  # off by the GroupTorqueOff, not faulted
    assert n2["state"] == DriveState.FAULT and n2["fault_code"] == FaultCode.INJECTED


def _wait_for_setpoints(host: str, port: int, channel: str, timeout_s: float) -> bool:
    """Watch the hub until the host's Setpoints flow (the run is in its loop)."""
    deadline = time.monotonic() + timeout_s
    with can.Bus(interface="socketcand", host=host, port=port, channel=channel,
                 tcp_tune=True) as watch:
        seen = 0
        while time.monotonic() < deadline:
            frame = watch.recv(0.5)
            if frame is not None and frame.arbitration_id >> 4 == Function.SETPOINT:
                seen += 1
                if seen >= 10:
                    return True
    return False


def test_ctrl_c_takes_torque_off_every_axis_and_exits_130(arm_file: Path) -> None:
    cfg = _arm(arm_file, 60.0)
    with group_emulator_process(cfg) as emu:
        host, port = str(emu.options["host"]), int(str(emu.options["port"]))
        cmd = [sys.executable, "-m", "hil", "run", str(arm_file), "-i", "socketcand", "-c",
               emu.channel, "--host", host, "--port", str(port), "--duration", "60",
               "--no-telemetry", "--json"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            assert _wait_for_setpoints(host, port, emu.channel, 60.0)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 130, err.decode()
    assert b"interrupted (torque off on every axis)" in err
    doc = json.loads(out)
    assert doc["stop_reason"] == "interrupted"
    assert all(a["torque_off_acknowledged"] for a in doc["axes"])
    assert doc["bus_load"]["axes"] == 2
    report = _counters(emu.counters_line)
    assert report["group"]["host_group_torque_offs"] == 1
    for node in ("1", "2"):
        assert report["nodes"][node]["state"] == DriveState.DISABLED
        assert report["nodes"][node]["group"]["group_torque_offs"] == 1


def test_hil_demo_of_the_arm_records_every_axis(
        arm_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rrd = tmp_path / "arm.rrd"
    code = main(["demo", str(arm_file), "--duration", "0.4", "--rrd", str(rrd), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0, doc["message"]
    assert doc["stop_reason"] == "completed" and doc["periods"] == 200
    assert doc["telemetry_rows"] == 200 and rrd.stat().st_size > 0
    assert doc["reply_latency"]["p999_us"] > 0.0
    assert [a["name"] for a in doc["axes"]] == ["joint1", "joint2"]
    assert 0.0 < doc["bus_load"]["load"] < 0.8
    # every axis's series under axes/<name>/, every period, the values the loop's figures
    # were computed from
    back = read_rrd(rrd)
    for axis in doc["axes"]:
        name = axis["name"]
        period, _, err = back.series(paths.axis_path(name, paths.SERVO_ERROR_COUNTS))
        np.testing.assert_array_equal(period, np.arange(200))
        assert np.sqrt(np.nanmean(err ** 2)) == pytest.approx(axis["rms_error_counts"],
                                                              rel=1e-9)
        peak = max(float(np.nanmax(np.abs(back.series(
            paths.axis_path(name, paths.torque_path(j)))[2]))) for j in (1, 2))
        assert peak == pytest.approx(axis["peak_torque_nm"], rel=1e-12)
    assert any("completed 200 periods on 2 axes" in text for _, _, _, text in back.events)
    # the group's layout (a row per axis), sent by the recording's child process
    assert set(group_view_names(["joint1", "joint2"], arm=False)) <= back.blueprint_strings


def test_hil_run_of_a_group_exits_1_naming_the_faulting_axis(
        arm_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _arm(arm_file, 8.0)
    with group_emulator_process(cfg, node_extra={1: ["--fault-at-s", "2.5"]}) as emu:
        code = main(["run", str(arm_file), "-i", "socketcand", "-c", emu.channel, "--host",
                     str(emu.options["host"]), "--port", str(emu.options["port"]),
                     "--duration", "8", "--no-telemetry"])
    out, err = capsys.readouterr()
    assert code == 1
    assert "hil run: drive_fault: axis joint1 (node 1)" in err
    assert "bus: 2 axes, hil, n=2" in out and "group: drive_fault" in out
    report = _counters(emu.counters_line)
    assert report["nodes"]["1"]["state"] == DriveState.FAULT
    assert report["nodes"]["2"]["state"] == DriveState.DISABLED
    assert report["nodes"]["2"]["group"]["group_torque_offs"] == 1


def test_hil_demo_arm_is_the_arm_file() -> None:
    from hil.cli.multiaxis import ARM_DEMO

    assert ARM_DEMO == ARM and ARM.is_file()
