"""``hil sim`` of multi-axis files (hil/multiaxis/sim.py): each axis as it runs alone, the
coupled arm's plumbing against an open-loop replay, the group stop, the --json document."""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw
from hil.build.law import build_law
from hil.cli import main
from hil.multiaxis.config import build_coupled_plant, load_multi_config, parse_multi_config
from hil.multiaxis.sim import simulate_group
from hil.offline.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "hil" / "data" / "demo.toml"
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"


def _demo_group(duration_s: float = 0.6, **axis_b: Any) -> dict[str, Any]:
    """demo.toml's sections shared by three axes: a the demo, b heavier with its own law
    options, c a PD-type law (pid) on a lighter motor."""
    doc = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = duration_s
    doc["sim"]["metric_start_s"] = 0.1
    del doc["bus"]["node_id"]
    del doc["telemetry"]["rrd"]
    b = {"name": "b", "node_id": 2, "plant": {"preset": "DMB1045", "inertia_factor": 2.0},
         "estimator": {"theta0_scale": 0.4}}
    b.update(axis_b)
    doc["axis"] = [
        {"name": "a", "node_id": 1},
        b,
        {"name": "c", "node_id": 3, "plant": {"preset": "DMB1045", "inertia_factor": 0.7},
         "control": {"law": "pid"}, "reference": {"kind": "move", "amplitude": 0.3,
                                                  "move_time_s": 0.3, "start_s": 0.05}},
    ]
    return doc


def test_each_independent_axis_runs_as_it_does_alone() -> None:
    cfg = parse_multi_config(_demo_group(), source="group")
    group = simulate_group(cfg)
    assert not group.faulted and group.periods == 300
    for a in cfg.axes:
        alone = simulate(a.run)
        got = group.axes[a.name]
        assert np.array_equal(got.y, alone.y) and np.array_equal(got.u, alone.u)
        assert np.array_equal(got.theta, alone.theta, equal_nan=True)
        assert got.y_true is not None and alone.y_true is not None
        assert np.array_equal(got.y_true, alone.y_true)
        want = {k: v for k, v in alone.summary().items() if k != "realtime_factor"}
        assert {k: v for k, v in got.summary().items() if k != "realtime_factor"} == want
    # the axes differ from one another (b's heavier plant, c's other law)
    assert not np.array_equal(group.axes["a"].u, group.axes["b"].u)
    assert group.axes["c"].law == "pid"


def test_the_coupled_arm_is_one_plant_fed_every_joint_s_torques() -> None:
    cfg = load_multi_config(ARM).with_duration(0.4)
    group = simulate_group(cfg)
    assert group.periods == 200
    j1, j2 = group.axes["joint1"], group.axes["joint2"]
    # Replay open loop: over the wire the setpoint of period i - 1 (whole mN·m) plays over
    # period i, zero torque first; each joint's measurement is its own encoder of the arm.
    for r in (j1, j2):
        assert np.allclose(np.round(r.u * 1000.0), r.u * 1000.0, rtol=0.0, atol=1e-9)
    arm = build_coupled_plant(cfg)
    for i in range(group.periods):
        counts = arm.encoder_counts()
        assert (j1.y[i], j2.y[i]) == (counts[0] * RAD_PER_COUNT, counts[1] * RAD_PER_COUNT)
        assert j1.y_true is not None and j2.y_true is not None
        assert (j1.y_true[i], j2.y_true[i]) == arm.output()
        prev = [[0.0, 0.0], [0.0, 0.0]] if i == 0 else [r.u[i - 1].tolist() for r in (j1, j2)]
        arm.advance(prev)
    # both joints moved, joint 2's encoder reads the relative angle
    assert abs(j1.y_true[-1]) > 1e-3 and abs(j2.y_true[-1]) > 1e-4
    again = simulate_group(cfg)
    assert all(np.array_equal(again.axes[k].u, group.axes[k].u) for k in cfg.names)
    assert group.arm is not None and group.arm.tip.shape == (200, 2)
    assert group.arm.tip_ref[0] == pytest.approx((0.55, 0.0))  # stretched along x


class _NanOnce:
    """A law that gets one NaN measurement at period ``at`` (an encoder read gone wrong)."""

    def __init__(self, law: ControlLaw, at: int) -> None:
        self._law = law
        self._at = at
        self._calls = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._law, name)

    def step_list(self, y: float, y_m: float) -> list[float]:
        k = self._calls
        self._calls += 1
        return self._law.step_list(math.nan if k == self._at else y, y_m)


def test_a_nan_estimate_on_one_axis_stops_every_axis() -> None:
    cfg = parse_multi_config(_demo_group(), source="group")
    bad = _NanOnce(build_law(cfg.axis("b").run), at=120)
    group = simulate_group(cfg, laws={"b": bad})  # type: ignore[dict-item]
    assert group.faulted and group.fault_axis == "b"
    assert group.fault_reason.startswith("non-finite estimate")
    assert group.periods == 121
    for name, r in group.axes.items():
        assert r.periods == 121 and r.diverged
        assert r.divergence == (group.fault_reason if name == "b"
                                else f"group stop: axis b: {group.fault_reason}")
    summary = group.group_summary()
    assert (summary["faulted"], summary["fault_axis"]) == (True, "b")


def _write(tmp_path: Path, name: str, doc: dict[str, Any]) -> Path:
    def value(v: Any) -> str:
        return json.dumps(v)

    lines: list[str] = []

    def table(prefix: str, t: dict[str, Any]) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {value(v)}" for k, v in scalars.items())
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for key, t in doc.items():
        if key == "axis":
            continue
        table(key, t)
    for ax in doc.get("axis", []):
        lines.append("[[axis]]")
        lines.extend(f"{k} = {value(v)}" for k, v in ax.items() if not isinstance(v, dict))
        for k, v in ax.items():
            if isinstance(v, dict):
                table(f"axis.{k}", v)
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    assert tomllib.loads(path.read_text()) == doc
    return path


def test_json_per_axis_uses_the_single_axis_names(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    doc = _demo_group(0.3)
    group_file = _write(tmp_path, "group.toml", doc)
    single = copy.deepcopy(doc)
    del single["axis"]
    single["bus"]["node_id"] = 1
    single_file = _write(tmp_path, "single.toml", single)
    assert main(["sim", str(single_file), "--json"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert main(["sim", str(group_file), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    a = out["axes"]["a"]
    assert a.pop("node_id") == 1
    assert set(a) == set(alone)
    for key in ("rms_error_counts", "rest_max_abs_error_true_counts", "torque_step_rms_nm",
                "estimates", "periods"):
        assert a[key] == alone[key]
    g = out["group"]
    assert g["axes"] == ["a", "b", "c"] and g["node_ids"] == [1, 2, 3]
    assert g["faulted"] is False and g["periods"] == 150
    assert g["worst_rms_error_counts"] == max(out["axes"][k]["rms_error_counts"] for k in "abc")
    assert main(["sim", str(group_file)]) == 0
    text = capsys.readouterr().out
    assert "3 axes (a node 1, b node 2, c node 3)" in text and "axis c:" in text


def test_a_fault_exits_1_naming_the_axis(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    doc = _demo_group(0.6, sim={"max_abs_u": 0.05})  # b cannot move with 50 mN·m
    path = _write(tmp_path, "group.toml", doc)
    assert main(["sim", str(path), "--json"]) == 1
    g = json.loads(capsys.readouterr().out)["group"]
    assert g["faulted"] is True and g["fault_axis"] == "b"
    assert g["fault_reason"].startswith("|u| = ") and "sim.max_abs_u = 0.05" in g["fault_reason"]
    assert main(["sim", str(path)]) == 1
    assert "GROUP STOP: axis b: |u| = " in capsys.readouterr().out
