"""The bus as a budget before the wire (hil/cli/multiaxis.py, hil/multiaxis/realtime.py): a
multi-axis file above 80 % bus load is refused at load time with the figure (exit 2), in
lockstep and in real time, before any bus is opened or emulator started; the figure is in the
summary and in --json."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.multiaxis.realtime import check_group_bus_load, group_bus_load
from hil.realtime.busload import BusLoadError
from tests.test_multiaxis_wire_cli import _toml

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "hil" / "data" / "demo.toml"


def _group(tmp_path: Path, axes: int, **bus: Any) -> Path:
    doc: dict[str, Any] = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = 0.2
    doc["sim"]["metric_start_s"] = 0.05
    del doc["bus"]["node_id"]
    doc["bus"].update(bus)
    doc["telemetry"].pop("rrd", None)
    doc["axis"] = [{"name": f"a{k}", "node_id": k + 1} for k in range(axes)]
    path = tmp_path / f"group{axes}.toml"
    path.write_text(_toml(doc))
    return path


def test_the_figure_of_a_group(tmp_path: Path) -> None:
    cfg = load_any_config(_group(tmp_path, 5))
    assert isinstance(cfg, MultiAxisConfig)
    load = check_group_bus_load(cfg)  # 5 axes at n = 2 fit: 73.5 % (docs/multi_axis.md)
    assert load.axes == 5 and load.bitrate_bps == 1_000_000
    assert f"{float(load.load) * 100:.1f}" == "73.5"
    cfg6 = load_any_config(_group(tmp_path, 6))
    assert isinstance(cfg6, MultiAxisConfig)
    with pytest.raises(BusLoadError, match=r"bus load 87\.\d % .*> 80 %: 6 axes"):
        check_group_bus_load(cfg6)
    # the file's bit rate is the budget's: at 500 kbit/s 2 axes are already too many
    slow = load_any_config(_group(tmp_path, 3, bitrate=500_000))
    assert isinstance(slow, MultiAxisConfig)
    assert group_bus_load(slow).bitrate_bps == 500_000
    with pytest.raises(BusLoadError, match="500 kbit/s"):
        check_group_bus_load(slow)


@pytest.mark.parametrize("mode", [
    ["run", "--lockstep"],
    # a port nothing listens on: refused before the bus is opened (else exit 1, no server)
    ["run", "-i", "socketcand", "-c", "vcan0", "--host", "127.0.0.1", "--port", "9",
     "--no-telemetry"],
    ["demo", "--no-telemetry"],
])
def test_above_80_percent_is_refused_before_the_wire(
        mode: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _group(tmp_path, 6)
    code = main([mode[0], str(path), *mode[1:]])
    out, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "bus load 87." in lines[0] and "> 80 %" in lines[0]
    assert "at most 5 axes fit" in lines[0]
    assert "group emulator" not in out  # nothing was started


def test_the_figure_is_in_the_summary_and_the_json(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _group(tmp_path, 2)
    assert main(["run", str(path), "--lockstep"]) == 0
    out = capsys.readouterr().out
    assert "bus: 2 axes, hil, n=2, T=2 ms, 1000 kbit/s" in out and "load 31.9 %" in out
    assert main(["run", str(path), "--lockstep", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["bus_load"]["axes"] == 2 and doc["bus_load"]["load"] == pytest.approx(
        0.319, abs=5e-4)


@pytest.mark.parametrize("mode", [["run", "--lockstep"], ["demo", "--no-telemetry"]])
def test_what_the_wire_cannot_do_is_refused_before_anything_starts(
        mode: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    arm = ROOT / "examples" / "arm" / "arm_pid.toml"
    path = tmp_path / "decoupled.toml"
    path.write_text(arm.read_text() + '\n[group]\ndecoupling = "inertia"\n')
    assert main([mode[0], str(path), *mode[1:]]) == 2
    out, err = capsys.readouterr()
    assert "group.decoupling = 'inertia' is applied by `hil sim` only" in err
    assert "group emulator" not in out


@pytest.mark.parametrize(("extra", "match"), [
    (["--serve-web"], "--serve-web: not for a multi-axis file"),
    (["--transport", "pty"], "--transport: the group emulator serves socketcand only"),
    (["--lockstep"], "--lockstep: `hil run FILE --lockstep`"),
])
def test_hil_demo_of_a_group_refuses_what_it_cannot_do(
        extra: list[str], match: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--arm", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]
