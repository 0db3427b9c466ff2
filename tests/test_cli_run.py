"""``hil run`` and ``hil demo`` from the command line: exit codes, JSON, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

from drivers.protocol import Command, Feedback, Setpoint, decode
from firmware_sim.emulator import Emulator
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.runner import build_firmware
from hil.telemetry.readback import read_rrd


def test_demo_lockstep_saves_telemetry_and_prints_json(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's demo, in lockstep: completes, tracks, and the .rrd has every period of the
    servo signals, the auxiliary ones every 50 periods plus the run's last window."""
    monkeypatch.chdir(tmp_path)
    code = main(["demo", "--lockstep", "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK
    assert out["stop_reason"] == "completed"
    assert out["periods"] == 500
    assert out["misses"] == 0
    assert out["rms_error_counts"] < 200  # counts; 1 rad move, see hil/data/demo.toml
    assert out["telemetry"] == "demo.rrd"
    counts = read_rrd(tmp_path / "demo.rrd").row_counts()
    assert counts["servo/position"] == 500
    assert counts["servo/torque/u2"] == 500
    assert counts["adaptive/theta/a/a1"] == counts["timing/reply_latency_us"] == 500 // 50 + 1
    assert counts["adaptive/theta/b/b0"] == counts["adaptive/theta/load/coulomb"] == 11
    assert counts["servo/error_counts"] == 500


def test_run_with_a_bad_config_names_the_field_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(DEMO_CONFIG.read_text().replace("period_s = 0.002", "period_s = -1"))
    code = main(["run", str(bad), "-i", "virtual", "-c", "nobody"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "control.period_s" in err
    assert "Traceback" not in err
    assert err.startswith("hil run: error:")


def test_run_without_a_drive_is_a_fault_exit_with_torque_off(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No drive on the bus: no heartbeat within the timeout -> exit 1, a clear message."""
    cfg = tmp_path / "run.toml"
    cfg.write_text(DEMO_CONFIG.read_text().replace("heartbeat_timeout_s = 1.0",
                                                   "heartbeat_timeout_s = 0.2"))
    code = main(["run", str(cfg), "-i", "virtual", "-c", "empty-bus", "--no-telemetry"])
    err = capsys.readouterr().err
    assert code == EXIT_FAULT
    assert "heartbeat" in err
    assert "Traceback" not in err


def test_run_with_an_unknown_trace_format_is_refused_before_the_bus_opens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", "x", "--no-telemetry",
                 "--log-can", str(tmp_path / "trace.bad")])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "unknown format '.bad'" in err


def test_run_with_an_unknown_interface_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["run", str(DEMO_CONFIG), "-i", "no-such-interface", "-c", "x",
                 "--no-telemetry"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "no-such-interface" in err
    assert "Traceback" not in err


def test_run_writes_a_replayable_can_trace(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``hil run --log-can trace.asc`` against a threaded lockstep emulator on ``virtual``:
    every Setpoint the controller sent and every Feedback it got is in the trace, and
    python-can reads the file back (what ``python -m can.player`` replays)."""
    channel = "cli-trace-test"
    emulator = Emulator.on_virtual(channel, build_firmware(load_config(DEMO_CONFIG)))
    emulator.start()
    trace = tmp_path / "trace.asc"
    try:
        code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", channel, "--duration",
                     "0.4", "--no-telemetry", "--json", "--log-can", str(trace)])
    finally:
        emulator.stop()
        emulator.close()
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK, out
    assert out["periods"] == 200
    kinds: dict[type, int] = {}
    for frame in can.LogReader(str(trace)):
        _, msg = decode(frame)
        kinds[type(msg)] = kinds.get(type(msg), 0) + 1
    assert kinds[Setpoint] == 200
    assert kinds[Feedback] >= 200
    assert kinds[Command] >= 3  # configure, enable, torque-off


def test_run_refuses_a_cpu_that_does_not_exist(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", "cpu-test", "--cpu", "4096",
                 "--no-telemetry"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert "timing.cpu" in err
