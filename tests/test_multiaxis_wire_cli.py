"""``hil run FILE --lockstep`` of a multi-axis file (hil/cli/multiaxis.py): exit 0 with every
axis' figures, exit 1 naming the axis and the reason when the group stops, one-line refusals."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"
DEMO = ROOT / "hil" / "data" / "demo.toml"


def _toml(doc: dict[str, Any]) -> str:
    """A small TOML writer for the documents here (tables of scalars and lists)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    def table(prefix: str, t: dict[str, Any], header: str) -> None:
        lines.append(header)
        for k, v in t.items():
            if not isinstance(v, dict):
                lines.append(f"{k} = {value(v)}")
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{prefix}{k}.", v, f"[{prefix}{k}]")

    for k, v in doc.items():
        if k == "axis":
            for ax in v:
                table("axis.", ax, "[[axis]]")
        elif isinstance(v, dict):
            table(f"{k}.", v, f"[{k}]")
    return "\n".join(lines) + "\n"


def test_arm_file_runs_in_lockstep(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(ARM), "--lockstep", "--duration", "0.4", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["stop_reason"] == "completed" and out["periods"] == 200
    assert [a["name"] for a in out["axes"]] == ["joint1", "joint2"]
    assert all(a["torque_off_acknowledged"] and a["misses"] == 0 for a in out["axes"])


def test_a_diverging_axis_stops_the_group_with_exit_1(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc: dict[str, Any] = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = 1.0
    doc["sim"]["metric_start_s"] = 0.1
    del doc["bus"]["node_id"]
    doc["telemetry"].pop("rrd", None)
    doc["axis"] = [
        {"name": "a", "node_id": 1},
        # 30 rad in 0.2 s with 1 N·m: the axis falls behind by more than 2π rad
        {"name": "b", "node_id": 2, "control": {"torque_limit_nm": 1.0},
         "reference": {"kind": "move", "amplitude": 30.0, "move_time_s": 0.2,
                       "start_s": 0.05}},
    ]
    path = tmp_path / "group.toml"
    path.write_text(_toml(doc))
    code = main(["run", str(path), "--lockstep"])
    out, err = capsys.readouterr()
    assert code == 1
    assert "hil run: diverged: axis b (node 2)" in err and "divergence limit" in err
    assert "axis a (node 1)" in out and "torque off acknowledged" in out


@pytest.mark.parametrize(("extra", "match"), [
    (["--rrd", "x.rrd"], "--rrd: not with --lockstep"),
    (["-i", "virtual"], "--interface: not with --lockstep"),
])
def test_refused_options(extra: list[str], match: str,
                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(ARM), "--lockstep", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


def test_a_recording_it_cannot_make_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "arm.toml"
    path.write_text(ARM.read_text() + '\n[telemetry]\nrrd = "arm.rrd"\n')
    assert main(["run", str(path), "--lockstep", "--duration", "0.1"]) == 2
    assert "lockstep run records no telemetry" in capsys.readouterr().err
    assert main(["run", str(path), "--lockstep", "--duration", "0.1", "--no-telemetry"]) == 0
    assert not (tmp_path / "arm.rrd").exists()


def test_a_single_axis_file_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(ROOT / "examples" / "dd_motor_wire.toml"), "--lockstep"]) == 2
    assert "for multi-axis files" in capsys.readouterr().err
