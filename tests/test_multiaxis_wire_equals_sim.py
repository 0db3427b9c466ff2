"""Lockstep multi-axis over the full protocol = ``hil sim`` of the same multi-axis file, bit
for bit (issue 19): N = 1, 2, 4 independent axes (the demo's robust law with one count of
encoder noise, different motors, laws and references per axis) and the coupled two-joint arm
of examples/arm/arm_adaptive.toml.

The lockstep side is firmware_sim/group.py (N drive firmwares, the time master's GroupSync,
the shared ArmPlant) driven by hil/multiaxis/loop.py (a DriveClient and a Controller per
axis); the offline side is hil/multiaxis/sim.py. Positions and torques must be equal (0
tolerance), and the runs must really move.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.multiaxis.config import MultiAxisConfig, load_multi_config, parse_multi_config
from hil.multiaxis.loop import run_lockstep_file
from hil.multiaxis.sim import simulate_group

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "hil" / "data" / "demo.toml"
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"


def _group(count: int, duration_s: float = 1.0) -> MultiAxisConfig:
    doc: dict[str, Any] = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = duration_s
    doc["sim"]["metric_start_s"] = 0.1
    del doc["bus"]["node_id"]
    del doc["telemetry"]["rrd"]
    axes: list[dict[str, Any]] = [
        {"name": "a", "node_id": 1},
        {"name": "b", "node_id": 2, "plant": {"preset": "DMB1045", "inertia_factor": 2.0},
         "estimator": {"theta0_scale": 0.4}},
        {"name": "c", "node_id": 3, "plant": {"preset": "DMB1045", "inertia_factor": 0.7},
         "control": {"law": "pid"}, "reference": {"kind": "move", "amplitude": 0.3,
                                                  "move_time_s": 0.3, "start_s": 0.05}},
        {"name": "d", "node_id": 5, "reference": {"kind": "move", "amplitude": -0.5,
                                                  "move_time_s": 0.4, "start_s": 0.1}},
    ]
    doc["axis"] = axes[:count]
    return parse_multi_config(doc, source=f"group of {count}")


def _assert_equal(cfg: MultiAxisConfig) -> None:
    sim = simulate_group(cfg)
    assert not sim.faulted, sim.fault_reason
    periods = cfg.num_periods
    res, group = run_lockstep_file(cfg, history_periods=periods)
    assert res.ok, res.message
    assert res.periods == sim.periods == periods
    for name, axis in zip(cfg.names, res.axes, strict=True):
        assert axis.name == name
        hist = axis.history
        assert hist is not None
        expected = sim.axes[name]
        assert np.array_equal(hist.position_rad, expected.y[:periods]), name
        assert np.array_equal(hist.torque_nm, expected.u[:periods]), name
        assert np.max(np.abs(hist.position_rad)) > 0.1, name  # it really moved
    assert all(fw.counters.misses == 0 for fw in group.firmwares)


@pytest.mark.parametrize("count", [1, 2, 4])
def test_lockstep_equals_hil_sim(count: int) -> None:
    _assert_equal(_group(count))


def test_lockstep_arm_equals_hil_sim() -> None:
    cfg = load_multi_config(ARM).with_duration(1.5)
    assert cfg.coupling is not None
    _assert_equal(cfg)
