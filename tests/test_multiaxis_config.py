"""Multi-axis run files (hil/multiaxis/config.py): merging, group fields, per-axis errors."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from firmware_sim.arm import DD_ARM2, ArmPlant
from firmware_sim.motor import DMB1045, EncoderNoise, MotorPlant
from hil.build.config import load_config, parse_config
from hil.errors import ConfigError
from hil.multiaxis.config import (
    build_coupled_plant,
    load_any_config,
    load_multi_config,
    parse_multi_config,
)

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"

SHARED: dict[str, Any] = {
    "plant": {"preset": "DMB1045"},
    "control": {"law": "mracs", "period_s": 0.002, "n": 2, "delay_periods": 2,
                "mracs": {"a_star": [1.0, -1.4, 0.49], "shared_b_n": True}},
    "reference": {"kind": "move", "amplitude": 1.0, "move_time_s": 0.6},
    "sim": {"duration_s": 0.2, "wire": True, "seed": 7},
}


def _doc(*axes: dict[str, Any], **shared: Any) -> dict[str, Any]:
    doc = copy.deepcopy(SHARED)
    doc.update(copy.deepcopy(shared))
    doc["axis"] = [copy.deepcopy(a) for a in axes]
    return doc


def _problems(doc: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as err:
        parse_multi_config(doc, source="f.toml", build=False)
    head, *lines = str(err.value).split("\n")
    assert head == f"f.toml: {len(lines)} bad field(s):"
    return [line.strip() for line in lines]


def test_each_axis_is_the_single_axis_file_it_merges_to() -> None:
    doc = _doc(
        {"name": "x", "node_id": 1},
        {"name": "y", "node_id": 2, "plant": {"preset": "DMB1045", "inertia_factor": 3.0},
         "control": {"mracs": {"a_star": [1.0, -1.2, 0.36]}},
         "reference": {"kind": "step", "amplitude": 0.5}},
        {"name": "z", "node_id": 3, "control": {"law": "pid"}, "sim": {"seed": 100}},
    )
    cfg = parse_multi_config(doc, source="f.toml")
    assert cfg.names == ("x", "y", "z")
    x, y, z = (a.run for a in cfg.axes)
    # x: the shared file, its node id, the seed + index 0
    single = copy.deepcopy(SHARED)
    single["bus"] = {"node_id": 1}
    assert x.to_dict() == parse_config(single, source="f.toml axis x").to_dict()
    # y: its plant replaced whole, the law's sub-table merged key by key, the reference whole
    assert y.plant.inertia_factor == 3.0
    assert y.control.mracs is not None
    assert y.control.mracs.a_star == (1.0, -1.2, 0.36)
    assert y.control.mracs.shared_b_n is True            # inherited
    assert y.reference.kind == "step" and y.reference.move_time_s == 1.0  # not inherited
    # z: another law does not inherit the shared law's sub-table; its own seed
    assert z.control.law == "pid" and z.control.mracs is None
    assert (x.sim.seed, y.sim.seed, z.sim.seed) == (7, 8, 100)
    assert [a.run.bus.node_id for a in cfg.axes] == [1, 2, 3]
    assert cfg.period_s == 0.002 and cfg.n == 2 and cfg.num_periods == 100
    assert cfg.coupling is None and all(a.joint is None for a in cfg.axes)
    assert cfg.axis("y").run is y
    assert cfg.with_duration(0.1).num_periods == 50


def test_problems_are_named_by_axis() -> None:
    doc = _doc(
        {"name": "joint1", "node_id": 1},
        {"name": "joint2", "node_id": 2, "control": {"mracs": {"a_star": [1.0, -2.5, 1.5]}}},
    )
    lines = _problems(doc)
    assert len(lines) == 1
    assert lines[0].startswith("axis joint2: control.mracs.a_star: A* must be stable")


def test_a_shared_problem_is_reported_once() -> None:
    doc = _doc({"name": "a", "node_id": 1}, {"name": "b", "node_id": 2},
               estimator={"lambda1": 2.0})
    lines = _problems(doc)
    assert len(lines) == 1 and lines[0].startswith("estimator.lambda1: must be <= 1")


def test_group_fields_and_axis_keys() -> None:
    doc = _doc(
        {"name": "a", "node_id": 1, "control": {"period_s": 0.001}, "timing": {"cpu": 1}},
        {"name": "a", "node_id": 1, "colour": "red"},
        {"node_id": 16},
        {"name": "bad name", "node_id": True},
    )
    lines = _problems(doc)
    assert "axis a: control.period_s: the same for every axis (one period, one bus): give it "\
        "at the top level, not per axis" in lines
    assert any(x.startswith("axis a: timing: one [timing] for every axis") for x in lines)
    assert "axis a: colour: unknown key" in lines
    assert "axis a: name: 'a' is also axis a's" in lines
    assert "axis a: node_id: 1 is also axis a's" in lines
    assert "axis [2]: name: required" in lines
    assert "axis [3]: name: must be 1-32 letters, digits, '_' or '-' (got 'bad name')" in lines
    assert "axis [3]: node_id: must be an integer (got True)" in lines


def test_node_id_range_is_the_protocol_s() -> None:
    lines = _problems(_doc({"name": "a", "node_id": 16}, {"name": "b", "node_id": 2}))
    assert lines == ["axis a: node_id: must be <= 15 (got 16)"]
    lines = _problems(_doc({"name": "a", "node_id": 1}, {"name": "b", "node_id": 2},
                           bus={"node_id": 1}))
    assert lines == ["bus.node_id: each axis has its own: [[axis]] node_id"]


def test_no_axes() -> None:
    assert _problems({"control": {"period_s": 0.002}, "axis": []}) == [
        "axis: must be one or more [[axis]] tables"]


def test_the_arm_example() -> None:
    cfg = load_multi_config(ARM)
    assert cfg.coupling is not None and cfg.coupling.preset == "DD_ARM2"
    assert cfg.names == ("joint1", "joint2")
    (m11, _), (_, m22) = DD_ARM2.mass_matrix(0.0)
    j1, j2 = cfg.axes
    assert (j1.joint, j2.joint) == (0, 1)
    # each joint as a single axis: its motor with the inertia it sees at the start pose
    assert j1.run.plant.preset == "DMB1045"
    assert j1.run.plant.inertia_factor * DMB1045.inertia_kgm2 == pytest.approx(m11, rel=1e-12)
    assert j2.run.plant.inertia_factor * DMB1045.inertia_kgm2 == pytest.approx(m22, rel=1e-12)
    assert (j1.run.sim.seed, j2.run.sim.seed) == (0, 1)
    plant = build_coupled_plant(cfg)
    assert isinstance(plant, ArmPlant) and plant.n == 2 and plant.period_s == 0.002
    assert isinstance(load_any_config(ARM), type(cfg))


def test_coupled_plant_rules() -> None:
    data = tomllib.loads(ARM.read_text())
    three = copy.deepcopy(data)
    three["axis"].append({"name": "joint3", "node_id": 3})
    assert ("axis: the coupled plant DD_ARM2 has 2 joints: give 2 [[axis]] tables in joint "
            "order (got 3)") in _problems(three)
    own = copy.deepcopy(data)
    own["axis"][1]["plant"] = {"preset": "DMB1045"}
    own["axis"][0]["disturbance"] = {"torque_nm": 1.0}
    own["plant"]["substeps"] = 0
    lines = _problems(own)
    assert any(x.startswith("axis joint2: plant: the joints of a coupled plant share")
               for x in lines)
    assert "axis joint1: disturbance: not modelled on the coupled plant" in lines
    assert "plant.substeps: must be >= 1 (got 0)" in lines


def test_the_arm_noise_is_the_motor_s() -> None:
    arm = ArmPlant(DD_ARM2, period_s=0.002, n=2, friction=False, current_lag=False,
                   noise_counts_std=(1.0, 2.5), seeds=(3, 4))
    motor = MotorPlant(DMB1045, period_s=0.002, n=2, seed=4, friction=False,
                       current_lag=False, noise_counts_std=2.5)
    got, want = [], []
    for _ in range(5000):  # more than one block of draws
        got.append(arm.encoder_counts()[1])
        want.append(motor.encoder_counts())
        arm.advance([[0.0, 0.0], [0.0, 0.0]])
        motor.advance([0.0, 0.0])
    assert got == want and got[0] == 0 and len(set(got)) > 5
    noise = EncoderNoise(1.0, 3)
    first = [noise.draw() or noise.counts for _ in range(10)]
    arm.restart_noise(0)
    assert arm.encoder_counts()[0] == 0
    arm.advance([[0.0, 0.0], [0.0, 0.0]])
    assert arm.encoder_counts()[0] == first[0]


def test_single_axis_files_are_unchanged() -> None:
    demo = ROOT / "hil" / "data" / "demo.toml"
    assert load_any_config(demo).to_dict() == load_config(demo).to_dict()
    with pytest.raises(ConfigError, match="axis: a multi-axis file"):
        load_config(ARM)


def test_hil_sim_refuses_a_bad_multi_axis_file_naming_the_axis(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from hil.cli import EXIT_CONFIG, main

    text = ARM.read_text().replace("theta0_scale = 0.0756", "theta0_scale = -1.0")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert main(["sim", str(bad)]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert f"{bad}: 1 bad field(s):" in err
    assert "axis joint2: estimator.theta0_scale: must be > 0 (got -1.0)" in err
    assert "Traceback" not in err


def test_decoupling_needs_the_coupled_plant_and_is_the_group_s() -> None:
    lines = _problems(_doc({"name": "a", "node_id": 1}, {"name": "b", "node_id": 2},
                           group={"decoupling": "inertia"}))
    assert lines == ["group.decoupling: needs a coupled plant ([plant] preset = one of "
                     "'DD_ARM2')"]
    data = tomllib.loads(ARM.read_text())
    data["group"] = {"decoupling": "fast"}
    data["axis"][0]["group"] = {"decoupling": "inertia"}
    lines = _problems(data)
    assert ("group.decoupling: must be one of 'none', 'inertia', 'dynamics', "
            "'computed_torque' or 'adaptive_computed_torque' (got 'fast')") in lines
    assert ("axis joint1: group: one [group] for every axis: give it at the top level, not "
            "per axis") in lines
    data["group"] = {"decoupling": "dynamics"}
    del data["axis"][0]["group"]
    cfg = parse_multi_config(data, source="ok", build=False)
    assert cfg.group.decoupling == "dynamics" and cfg.to_dict()["group"] == {
        "decoupling": "dynamics"}
