"""The PID tuner (hil.tune, ``hil tune pid``) on short runs.

It never ends worse than its grid start, the gains it writes reproduce its objective through
the ``hil sim`` path, the plant set scales the motor, and the command works end to end.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.config import load_config, parse_config
from hil.sim import simulate
from hil.tune import PlantCase, evaluate_pid, plant_set, plant_variant, tune_pid

T = 0.002


def _cfg(duration: float = 1.0) -> dict[str, object]:
    return {
        "plant": {"preset": "DMB1045"},
        "control": {"law": "pid", "period_s": T, "n": 2, "delay_periods": 2,
                    "torque_limit_nm": 30.0},
        "reference": {"kind": "move", "amplitude": 1.0, "move_time_s": 0.6, "dwell_s": 0.4,
                      "start_s": 0.1},
        "sim": {"duration_s": duration, "wire": True},
    }


def test_plant_variant_scales_inertia_and_friction() -> None:
    """plant_set("robust") is the 5 x 3 grid; a variant's motor has J and friction scaled
    (a constant torque accelerates a 5x inertia 5x slower, no friction at 0x)."""
    assert len(plant_set("robust")) == 15 and plant_set("nominal") == (PlantCase(),)
    from hil.factory import build_plant

    cfg = parse_config(_cfg())
    plant = build_plant(plant_variant(cfg, PlantCase(5.0, 0.0)))
    nominal = build_plant(plant_variant(cfg, PlantCase(1.0, 0.0)))
    for _ in range(10):
        plant.advance([1.0, 1.0])
        nominal.advance([1.0, 1.0])
    assert plant.output() == pytest.approx(nominal.output() / 5.0, rel=1e-3)


def test_tune_nominal_improves_on_grid_and_written_config_reproduces(tmp_path: Path) -> None:
    """Short runs (1 s, 20 Nelder-Mead evaluations): the tuned objective is <= the grid
    start's, and the configuration ``tuned_config_text`` writes gives the same RMS through
    load_config + simulate (the `hil sim` path) to 1e-12."""
    from hil.tune import tuned_config_text

    cfg = parse_config(_cfg())
    res = tune_pid(cfg, "nominal", max_evaluations=20)
    assert res.objective <= res.grid_objective
    assert res.gains.reference_timing in ("current", "ahead")
    path = tmp_path / "tuned.toml"
    path.write_text(tuned_config_text(_cfg(), res, "mem"), encoding="utf-8")
    rerun = simulate(load_config(path))
    assert rerun.rms_error == pytest.approx(res.objective, rel=1e-12)
    assert evaluate_pid(cfg, res.gains, [PlantCase()]) == [pytest.approx(res.objective)]


def test_cli_tune_pid_writes_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in.toml"
    from hil.tune import dump_toml

    src.write_text(dump_toml(_cfg(0.5)), encoding="utf-8")
    out = tmp_path / "out.toml"
    code = main(["tune", "pid", str(src), "--max-evaluations", "3", "--write", str(out),
                 "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["plants"] == "nominal" and data["written"] == str(out)
    doc = tomllib.loads(out.read_text(encoding="utf-8"))
    assert doc["control"]["law"] == "pid"
    assert doc["control"]["pid"]["kp"] == pytest.approx(data["gains"]["kp"], rel=1e-15)
    assert math.isfinite(data["objective_rms"]) and data["objective_rms"] > 0
    assert np.isfinite(simulate(load_config(out)).rms_error)


def test_written_config_of_another_law_runs(tmp_path: Path) -> None:
    """Tuning the demo's (MRACS) file writes a PID file without the MRACS sub-table."""
    from hil.tune import TuneResult, tuned_config_text

    demo = Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml"
    source = tomllib.loads(demo.read_text(encoding="utf-8"))
    cfg = load_config(demo)
    res = tune_pid(cfg.with_duration(0.3), "nominal", max_evaluations=1)
    assert isinstance(res, TuneResult)
    out = tmp_path / "pid.toml"
    out.write_text(tuned_config_text(source, res, str(demo)), encoding="utf-8")
    tuned = load_config(out)
    assert tuned.control.law == "pid" and tuned.control.mracs is None


def test_cli_tune_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[plant]\nnum = [1.0]\nden = [1.0, 1.0]\n[control]\nperiod_s = 0.01\n',
                   encoding="utf-8")
    assert main(["tune", "pid", str(bad)]) == 2
    assert "plant.preset" in capsys.readouterr().err
