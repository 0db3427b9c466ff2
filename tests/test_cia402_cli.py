"""The CiA 402 protocol from the command line: ``hil demo --protocol cia402 [--lockstep]``,
``hil emulate --protocol cia402`` and ``hil run CONFIG`` with ``[drive] protocol = "cia402"``
against the emulator in its own process, with a ``--log-can`` trace python-can reads back."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest

from hil.cli import main
from hil.realtime.demo import DEMO_CONFIG

ROOT = Path(__file__).resolve().parents[1]


def test_demo_lockstep_over_cia402_tracks_like_the_hil_protocol(
        capsys: pytest.CaptureFixture[str]) -> None:
    figures = {}
    for protocol in ("hil", "cia402"):
        assert main(["demo", "--lockstep", "--protocol", protocol, "--duration", "0.6",
                     "--json", "--no-telemetry"]) == 0
        figures[protocol] = json.loads(capsys.readouterr().out)
    hil, cia = figures["hil"], figures["cia402"]
    assert cia["stop_reason"] == "completed" and cia["misses"] == 0
    # the mapping costs no extra delay (d = 2 on both): the same closed loop, to the bit
    assert cia["rms_error_counts"] == hil["rms_error_counts"]
    assert cia["max_abs_error_counts"] == hil["max_abs_error_counts"]


def test_emulate_cia402_refuses_a_bad_node_id(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "--protocol", "cia402", "--node", "0"]) == 2
    assert "--node must be 1..127" in capsys.readouterr().err


def test_run_config_over_cia402_against_the_emulator_process(tmp_path: Path) -> None:
    config = tmp_path / "cia402.toml"
    text = DEMO_CONFIG.read_text().replace("[drive]\n", '[drive]\nprotocol = "cia402"\n')
    config.write_text(text)
    proc = subprocess.Popen([sys.executable, "-m", "hil", "emulate", "--protocol", "cia402",
                             "--transport", "pty", "--n", "2"],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None
        endpoint = proc.stdout.readline().split()
        assert endpoint[:2] == ["ENDPOINT", "slcan"], endpoint
        trace = tmp_path / "run.log"
        run = subprocess.run(
            [sys.executable, "-m", "hil", "run", str(config), "-i", "slcan", "-c", endpoint[2],
             "--duration", "0.3", "--log-can", str(trace), "--no-telemetry", "--json"],
            capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert run.returncode in (0, 1), run.stderr  # 1: late periods on a loaded machine
        summary = json.loads(run.stdout)
        assert summary["periods"] == 150
        assert summary["bus"]["rx"] >= 150  # TPDOs (and heartbeats)
        # A TPDO later than one period is lost (drivers/CIA402.md): the host plays the next
        # period and steps the law over both; a loaded machine may lose one.
        lost = summary["bus"]["lost_feedback"]
        assert lost <= 2
        periods = 150 + lost
        assert summary["bus"]["tx"] == 4 * periods  # n SYNC + n RPDO per period, n = 2
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    counters = json.loads(out.splitlines()[-1][len("COUNTERS "):])
    # each lost TPDO leaves its answer out: n latches hold
    assert counters["drive"]["syncs"] == 2 * periods and counters["drive"]["misses"] == 2 * lost
    frames = list(can.LogReader(str(trace)))  # candump -L format, python-can's reader
    ids = {f.arbitration_id for f in frames}
    assert {0x000, 0x080, 0x181, 0x201, 0x601, 0x581, 0x701, 0x77F} <= ids
    assert sum(f.arbitration_id == 0x080 for f in frames) == 2 * periods
