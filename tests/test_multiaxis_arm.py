"""The arm comparison (hil/multiaxis/arm.py, tools/arm_compare.py) on a short seeded run: the
figures actually reached, stated in docs/multi_axis.md#the-arm-comparison."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from drivers.units import RAD_PER_COUNT
from firmware_sim.arm import DD_ARM2
from hil.config.run import read_toml
from hil.multiaxis.arm import dump_multi_toml, fixed_gain_doc, modal_gain_spread, pid_doc
from hil.multiaxis.config import load_multi_config, parse_multi_config
from hil.multiaxis.sim import MultiSimResult, simulate_group

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"
PID = ROOT / "examples" / "arm" / "arm_pid.toml"
DURATION_S = 3.0


def test_modal_gain_spread_is_the_coupling_index_s() -> None:
    # det(D - λM) = M11 M22 (1 - λ)² - λ² M12² = 0: λ = 1 / (1 ± k), k = |M12| / √(M11 M22)
    for deg in (0.0, 45.0, 90.0, 149.0):
        (m11, m12), (_, m22) = DD_ARM2.mass_matrix(math.radians(deg))
        k = abs(m12) / math.sqrt(m11 * m22)
        lo, hi = modal_gain_spread(DD_ARM2, math.radians(deg))
        assert (lo, hi) == pytest.approx((1.0 / (1.0 + k), 1.0 / (1.0 - k)), rel=1e-12)
    lo, hi = modal_gain_spread(DD_ARM2, 0.0)
    assert hi / lo == pytest.approx(12.05, abs=0.01)  # stretched: the worst pose


def test_the_pid_file_is_the_adaptive_file_with_pids() -> None:
    pid = load_multi_config(PID)
    ada = load_multi_config(ARM)
    gains = {a.name: {k: v for k, v in dataclasses.asdict(a.run.control.pid).items()
                      if v is not None} for a in pid.axes if a.run.control.pid is not None}
    doc = pid_doc(read_toml(ARM), gains)
    again = parse_multi_config(tomllib.loads(dump_multi_toml(doc)), source="round trip")
    for a, b, c in zip(pid.axes, again.axes, ada.axes, strict=True):
        assert a.run.control.law == "pid"
        assert a.run.control.pid == b.run.control.pid
        assert a.run.reference == c.run.reference and a.run.plant == c.run.plant
        assert a.run.sim == c.run.sim
        assert a.run.control.pid is not None
        # the feedforward is the identification at the pose: M_jj(0) within 0.1 %
        assert a.run.control.pid.inertia_ff_kg_m2 == pytest.approx(
            c.run.plant.inertia_factor * 0.023, rel=1e-3)


def _run(doc: dict[str, Any], name: str) -> MultiSimResult:
    cfg = parse_multi_config(doc, source=name, base_dir=str(ARM.parent))
    return simulate_group(cfg, duration_s=DURATION_S)


def _rms_counts(res: MultiSimResult, axis: str) -> float:
    r = res.axes[axis]
    fig = r.true_position_figures(res.config.axis(axis).run)
    return float(fig["rms_error_true"]) / RAD_PER_COUNT


def test_the_arm_comparison_as_measured() -> None:
    doc = read_toml(ARM)
    pid = _run(read_toml(PID), "pid")
    ada = _run(doc, "adaptive")
    fixed = _run(fixed_gain_doc(doc), "fixed")
    # The identified-and-tuned PID per joint holds the coupled arm: 168 and 217 counts RMS
    # over [0.5, 3) s as measured; joint 2 at rest within a count.
    assert not pid.faulted and pid.periods == 1500
    assert _rms_counts(pid, "joint1") < 200.0 and _rms_counts(pid, "joint2") < 260.0
    rest2 = pid.axes["joint2"].true_position_figures(pid.config.axis("joint2").run)
    assert rest2["rest_max_abs_error_true_counts"] < 2.0
    # The decentralized MRACS, adaptive or fixed, loses the arm: the group stop ends the run
    # (joint 1 beyond sim.max_abs_y = 4 rad near 2.1 s) - the targets are NOT met.
    for res in (ada, fixed):
        assert res.faulted and res.fault_axis == "joint1"
        assert "exceeds sim.max_abs_y = 4" in res.fault_reason
        assert 1000 < res.periods < 1200
        assert all(r.diverged for r in res.axes.values())
