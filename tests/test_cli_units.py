"""The unit rule of docs/units.md in what the commands print: every figure with its unit,
counts beside rad where an encoder exists, and the window every error metric is taken over."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from drivers.units import RAD_PER_COUNT
from hil.cli import main

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def test_sim_json_motor_gives_rad_counts_and_window(capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(_run(["sim", str(EXAMPLES / "dd_motor_wire.toml"), "--duration", "3",
                           "--json"], capsys))
    assert doc["error_units"] == "rad" and doc["input_units"] == "N·m"
    assert doc["window_s"] == [1.0, 3.0]
    assert doc["rms_error_counts"] == pytest.approx(doc["rms_error"] / RAD_PER_COUNT)
    assert doc["max_abs_error_counts"] == pytest.approx(doc["max_abs_error"] / RAD_PER_COUNT)


def test_sim_without_an_encoder_gives_no_counts(capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(_run(["sim", str(EXAMPLES / "sogo_with_filter.toml"), "--duration", "3",
                           "--json"], capsys))
    assert doc["error_units"] == "rad"
    assert "rms_error_counts" not in doc  # Sogo's DC motor has no encoder


def test_sim_text_states_window_unit_and_counts(capsys: pytest.CaptureFixture[str]) -> None:
    out = _run(["sim", str(EXAMPLES / "dd_motor_wire.toml"), "--duration", "3"], capsys)
    m = re.search(r"tracking error e = y - y_m over \[1, 3\) s \(rad\): rms ([\d.e-]+), "
                  r"max ([\d.e-]+) \(([\d.]+) and ([\d.]+) encoder counts\)", out)
    assert m, out
    assert float(m.group(3)) == pytest.approx(float(m.group(1)) / RAD_PER_COUNT, rel=2e-3)


def test_demo_summary_gives_counts_rad_and_window(capsys: pytest.CaptureFixture[str]) -> None:
    doc = json.loads(_run(["demo", "--lockstep", "--duration", "0.4", "--no-telemetry",
                           "--json"], capsys))
    assert doc["error_window_s"] == pytest.approx([0.0, doc["periods"] * 0.002])
    assert doc["rms_error_rad"] == pytest.approx(doc["rms_error_counts"] * RAD_PER_COUNT)
    assert doc["max_abs_error_rad"] == pytest.approx(doc["max_abs_error_counts"] * RAD_PER_COUNT)
    assert doc["units"]["torque"] == "N·m" and "rad" in doc["units"]["error"]
    out = _run(["demo", "--lockstep", "--duration", "0.4", "--no-telemetry"], capsys)
    line = next(ln for ln in out.splitlines() if ln.startswith("tracking error"))
    assert re.fullmatch(r"tracking error over \[0, 0\.4\) s: RMS [\d.]+ counts \([\d.e-]+ rad\), "
                        r"max [\d.]+ counts \([\d.e-]+ rad\)", line), line
