"""``hil sim --rrd`` of a multi-axis file (hil/multiaxis/telemetry.py): the axes' series under
``axes/<name>/``, the group blueprint, the arm's 2-D view, the group stop as an event."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from hil.cli.sim import rrd_columns, rrd_row
from hil.multiaxis.config import load_multi_config, parse_multi_config
from hil.multiaxis.sim import simulate_group
from hil.multiaxis.telemetry import ARM_EVERY, write_group_rrd
from hil.telemetry import paths
from hil.telemetry.blueprint import group_view_names
from hil.telemetry.readback import read_rrd

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"


def _arm_chunks(path: Path) -> dict[str, list[list[object]]]:
    """entity -> the strips / positions of every row logged under ``arm/``."""
    out: dict[str, list[list[object]]] = {}
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        if not entity.startswith("arm/"):
            continue
        batch = chunk.to_record_batch()
        col = next(n for n in batch.schema.names if n.endswith((":strips", ":positions")))
        out.setdefault(entity, []).extend(batch.column(col).to_pylist())
    return out


def test_the_arm_recording(tmp_path: Path) -> None:
    cfg = load_multi_config(ARM).with_duration(0.3)
    result = simulate_group(cfg)
    rrd = tmp_path / "arm.rrd"
    write_group_rrd(result, str(rrd))
    back = read_rrd(rrd)
    for a in cfg.axes:
        r = result.axes[a.name]
        for j, column in enumerate(rrd_columns(r, a.run)):
            want = np.array([rrd_row(r, i)[j] for i in range(result.periods)])
            if np.all(np.isnan(want)):
                continue
            period, _, value = back.series(paths.axis_path(a.name, column))
            np.testing.assert_array_equal(period, np.arange(result.periods))
            np.testing.assert_array_equal(value, want)
    assert set(group_view_names(["joint1", "joint2"], arm=True)) <= back.blueprint_strings
    arm = _arm_chunks(rrd)
    assert result.arm is not None
    np.testing.assert_allclose(np.array(arm[paths.ARM_TIP_REFERENCE][0][0]),
                               result.arm.tip_ref, rtol=0, atol=1e-6)  # float32 in the file
    links = arm[paths.ARM_LINKS]
    assert len(links) == math.ceil(result.periods / ARM_EVERY) == len(arm[paths.ARM_TIP])
    l1 = cfg.coupling.params.link1.length_m if cfg.coupling else math.nan
    l2 = cfg.coupling.params.link2.length_m if cfg.coupling else math.nan
    assert np.array(links[0][0]) == pytest.approx(np.array([[0, 0], [l1, 0], [l1 + l2, 0]]))


def test_a_group_stop_is_an_error_event(tmp_path: Path) -> None:
    doc = tomllib.loads(ARM.read_text())
    doc = copy.deepcopy(doc)
    doc["axis"][1]["sim"] = {"max_abs_u": 0.5}
    result = simulate_group(parse_multi_config(doc, source="stop"), duration_s=1.0)
    assert result.faulted and result.fault_axis == "joint2"
    rrd = tmp_path / "stop.rrd"
    write_group_rrd(result, str(rrd))
    events = read_rrd(rrd).events
    assert [(lv, tx) for _, _, lv, tx in events] == [
        ("ERROR", f"group stop: axis joint2: {result.fault_reason}")]


def test_axis_paths() -> None:
    assert paths.axis_path("x", paths.SERVO_POSITION) == "axes/x/servo/position"
    with pytest.raises(ValueError):
        paths.axis_path("a/b", paths.SERVO_POSITION)
