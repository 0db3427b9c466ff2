"""The arm comparison (hil/multiaxis/arm.py, tools/arm_compare.py) on a short seeded run: the
figures actually reached, stated in docs/multi_axis.md#the-arm-comparison."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from drivers.units import RAD_PER_COUNT, torque_nm_to_mnm
from firmware_sim.arm import DD_ARM2, ArmPlant
from hil.config.run import read_toml
from hil.multiaxis.arm import (
    ARM_LAW_CONTROLLERS,
    controller_docs,
    dump_multi_toml,
    fixed_gain_doc,
    modal_gain_spread,
    pid_doc,
)
from hil.multiaxis.arm_law import ArmAdaptiveModel
from hil.multiaxis.config import build_coupled_plant, load_multi_config, parse_multi_config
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


def test_the_arm_comparison_with_the_host_s_decoupler_as_measured() -> None:
    def decoupled(doc: dict[str, Any]) -> dict[str, Any]:
        return {**doc, "group": {"decoupling": "dynamics"}}

    doc = read_toml(ARM)
    pid = _run(decoupled(read_toml(PID)), "pid")
    ada = _run(decoupled(doc), "adaptive")
    fixed = _run(decoupled(fixed_gain_doc(doc)), "fixed")
    assert not (pid.faulted or ada.faulted or fixed.faulted)
    # As measured over [0.5, 3) s: joint 2 (constant inertia M22) adaptive 1.9 counts RMS
    # against the PID's 5.7 (3.0x, the target is 5x), within 2 counts at rest; joint 1, whose
    # inertia falls threefold while its law is not excited, adaptive 17.2 against the PID's
    # 11.5: the adaptive law is worse there (targets NOT met).
    assert _rms_counts(ada, "joint2") < 2.3
    assert _rms_counts(pid, "joint2") / _rms_counts(ada, "joint2") > 2.5
    rest = ada.axes["joint2"].true_position_figures(ada.config.axis("joint2").run)
    assert rest["rest_max_abs_error_true_counts"] < 2.0
    assert 12.0 < _rms_counts(ada, "joint1") < 21.0
    assert _rms_counts(pid, "joint1") < 14.0 < _rms_counts(ada, "joint1")
    # adaptation helps joint 1 against the same law with fixed gains (24.7 counts)
    assert _rms_counts(fixed, "joint1") > 1.3 * _rms_counts(ada, "joint1")


# ---- the arm's adaptive law: the host learns the arm's base parameters (hil/multiaxis/arm_law.py)

def test_the_learned_model_finds_the_arm_s_base_parameters() -> None:
    # The arm carries 7 kg where its model (DD_ARM2) has 4: a damped P loop about a
    # sinusoidal path excites both joints for 3 s, one count of encoder noise, friction and
    # current lag on. The estimate must land on the true arm's (a, beta, d) and friction.
    true = dataclasses.replace(DD_ARM2, payload_kg=7.0)
    period = 0.002
    plant = ArmPlant(true, period_s=period, n=2, noise_counts_std=(1.0, 1.0), seeds=(1, 2))
    model = ArmAdaptiveModel(DD_ARM2, period)
    assert model.theta[:3] == list(DD_ARM2.inertia_terms)
    played: list[list[float]] | None = None
    for i in range(1500):
        q1, q2 = (c * RAD_PER_COUNT for c in plant.encoder_counts())
        model.observe(q1, q2, played)
        t = i * period
        w1, w2 = plant.velocity_rad_s
        u1 = 300.0 * (0.8 * math.sin(2 * math.pi * 0.7 * t) - q1) - 40.0 * w1
        u2 = 60.0 * (1.2 * math.sin(2 * math.pi * 0.9 * t) - q2) - 6.0 * w2
        played = [[max(-30.0, min(30.0, u1))] * 2, [max(-30.0, min(30.0, u2))] * 2]
        plant.advance(played)
    assert model.updates > 1000
    for est, start, want in zip(model.inertia_terms, DD_ARM2.inertia_terms, true.inertia_terms,
                                strict=True):
        assert abs(start / want - 1.0) > 0.25  # the model started far off (26-39 %)
        assert est == pytest.approx(want, rel=0.015)  # measured within 0.5 %
    (m11, m12), (_, m22) = model.mass_matrix(1.0)
    (t11, t12), (_, t22) = true.mass_matrix(1.0)
    assert (m11, m12, m22) == pytest.approx((t11, t12, t22), rel=0.015)
    # Coulomb friction per joint (0.3 N·m each): within 0.1 N·m
    assert model.theta[4] == pytest.approx(true.motor1.coulomb_nm, abs=0.1)
    assert model.theta[6] == pytest.approx(true.motor2.coulomb_nm, abs=0.1)


def test_computed_torque_sends_m_diag_m0_inverse_u_plus_the_coriolis_feedforward() -> None:
    doc = {**read_toml(ARM), "group": {"decoupling": "computed_torque"}}
    cfg = parse_multi_config(doc, source="computed torque").with_duration(0.5)
    group = simulate_group(cfg)
    assert not group.faulted
    j1, j2 = group.axes["joint1"], group.axes["joint2"]
    _, beta, _ = DD_ARM2.inertia_terms
    (d1, _), (_, d2) = DD_ARM2.mass_matrix(0.0)
    arm = build_coupled_plant(cfg)
    period = cfg.period_s
    checked = 0
    for i in range(group.periods - 2):
        assert (j1.y[i], j2.y[i]) == tuple(c * RAD_PER_COUNT for c in arm.encoder_counts())
        if i == 0:
            arm.advance([[0.0, 0.0], [0.0, 0.0]])
            continue
        k = i - 1  # the setpoint of period k plays now, computed at the pose measured at k
        (m11, m12), (_, m22) = DD_ARM2.mass_matrix(j2.y[k])
        v1, v2 = ((r.y_m[k + 2] - r.y_m[k + 1]) / period for r in (j1, j2))
        hs = beta * math.sin(j2.y[k])
        c1, c2 = -hs * (2.0 * v1 * v2 + v2 * v2), hs * v1 * v1
        t1 = [torque_nm_to_mnm(m11 / d1 * a + m12 / d2 * b + c1) / 1000.0
              for a, b in zip(j1.u[k], j2.u[k], strict=True)]
        t2 = [torque_nm_to_mnm(m12 / d1 * a + m22 / d2 * b + c2) / 1000.0
              for a, b in zip(j1.u[k], j2.u[k], strict=True)]
        arm.advance([t1, t2])
        checked += 1
    assert checked > 200 and abs(j2.y[-1]) > 1e-3


def _arm_law_runs(payload_kg: float | None, names: tuple[str, ...]) -> dict[str, MultiSimResult]:
    doc = read_toml(ARM)
    if payload_kg is not None:
        doc["plant"] = {**doc["plant"], "payload_kg": payload_kg}
    pid = load_multi_config(PID)
    gains = {a.name: {k: v for k, v in dataclasses.asdict(a.run.control.pid).items()
                      if v is not None} for a in pid.axes if a.run.control.pid is not None}
    docs = controller_docs(doc, gains, arm_law=True)
    return {name: _run(docs[name], name) for name in names}


def test_the_arm_s_adaptive_law_with_a_payload_it_was_not_commissioned_with() -> None:
    # 7 kg at the tip, every controller commissioned with the model's 4 kg. As measured over
    # [0.5, 3) s (docs/multi_axis.md, "The arm's adaptive law"): adaptive 1.08 / 1.53 counts
    # RMS, 1.58 / 1.17 at rest; the PID behind the commissioned computed torque 14.5 / 32.3;
    # the fixed-gain law there 7.75 / 17.4; the PID behind the learning decoupler 2.18 / 6.09;
    # the joints' own adaptation behind it loses the arm (group stop at 1.21 s).
    runs = _arm_law_runs(7.0, ARM_LAW_CONTROLLERS)
    for name in ("adaptive", "pid_auto", "mracs_fixed", "pid_adaptive_ct"):
        assert not runs[name].faulted and runs[name].periods == 1500, name
    for joint, bound in (("joint1", 1.3), ("joint2", 1.8)):
        ada = _rms_counts(runs["adaptive"], joint)
        assert ada < bound
        assert _rms_counts(runs["pid_auto"], joint) / ada > 5.0  # the 5x: met here
        assert _rms_counts(runs["mracs_fixed"], joint) / ada > 1.5  # the learning helps
        assert _rms_counts(runs["pid_adaptive_ct"], joint) / ada > 1.8  # and the joints' law
        rest = runs["adaptive"].axes[joint].true_position_figures(
            runs["adaptive"].config.axis(joint).run)
        # the 2 counts: met on this seed (over seeds 1-3 not on joint 2: docs)
        assert rest["rest_max_abs_error_true_counts"] <= 2.0
    bad = runs["joint_adaptive"]
    assert bad.faulted and bad.fault_axis == "joint1" and bad.periods < 1500


def test_the_arm_s_adaptive_law_at_the_commissioned_payload() -> None:
    # The arm as commissioned: the learned model stays the model, and the comparison is the
    # joints' law against the PID on a decoupled constant-inertia joint. As measured over
    # [0.5, 3) s: adaptive 0.88 / 1.37 counts RMS against the PID's 2.37 / 4.65 (2.7x and
    # 3.4x over this short run; 8 s: docs/multi_axis.md).
    runs = _arm_law_runs(None, ("adaptive", "pid_auto"))
    ada, pid = runs["adaptive"], runs["pid_auto"]
    assert not (ada.faulted or pid.faulted)
    for joint, bound in (("joint1", 1.1), ("joint2", 1.6)):
        ratio = _rms_counts(pid, joint) / _rms_counts(ada, joint)
        assert _rms_counts(ada, joint) < bound
        assert 2.0 < ratio < 5.0


def test_the_wire_refuses_a_decoupler_it_does_not_apply() -> None:
    from hil.errors import ParameterError
    from hil.multiaxis.loop import run_lockstep_file

    for mode in ("dynamics", "computed_torque", "adaptive_computed_torque"):
        doc = {**read_toml(ARM), "group": {"decoupling": mode}}
        cfg = parse_multi_config(doc, source="decoupled", base_dir=str(ARM.parent))
        with pytest.raises(ParameterError, match=f"group.decoupling = '{mode}' is applied by "
                                                 "hil sim only"):
            run_lockstep_file(cfg)
