"""N axes on one bus in lockstep (firmware_sim/group.py + hil/multiaxis/loop.py) against the
offline simulation, bit for bit.

- N = 1, 2, 4 independent axes (different laws and references per axis): every axis' measured
  positions and torques equal ``hil sim`` of its own run file exactly (tolerance 0).
- A Feedback lost now and then on one axis costs that axis periods and does not touch the
  others: they still equal ``hil sim`` exactly.
- The coupled arm (two nodes, one ArmPlant): the positions and torques equal an offline
  computation of the wire timing written here (the drive's double buffer: the setpoint of
  period i plays over period i + 1; the plant advanced once per period with both joints'
  torques).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import ParameterError
from drivers.units import RAD_PER_COUNT
from firmware_sim.arm import DD_ARM2, ArmPlant
from firmware_sim.faults import FaultConfig
from hil.build.config import load_config
from hil.config.run import RunConfig
from hil.multiaxis.loop import GroupArm, run_lockstep
from hil.offline.sim import simulate
from hil.realtime.runner import build_controller

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
FILES = ("dd_motor_wire.toml", "dd_motor_robust_pid.toml", "dd_motor_robust_law.toml",
         "dd_motor_robust_mracs_fixed.toml")


def axis_config(name: str, node: int, duration_s: float, amplitude_scale: float = 1.0
                ) -> RunConfig:
    cfg = load_config(EXAMPLES / name).with_duration(duration_s)
    ref = dataclasses.replace(cfg.reference, amplitude=cfg.reference.amplitude * amplitude_scale)
    return dataclasses.replace(cfg, reference=ref, bus=dataclasses.replace(cfg.bus, node_id=node))


@pytest.mark.parametrize("count", [1, 2, 4])
def test_lockstep_group_equals_hil_sim(count: int) -> None:
    cfgs = [axis_config(FILES[k], k + 1, 1.2, 1.0 - 0.2 * k) for k in range(count)]
    periods = cfgs[0].num_periods
    res, group = run_lockstep(cfgs, history_periods=periods)
    assert res.ok and res.exit_code == 0, res.message
    assert res.periods == periods
    for cfg, axis in zip(cfgs, res.axes, strict=True):
        sim = simulate(cfg)
        hist = axis.history
        assert hist is not None
        assert np.array_equal(hist.position_rad, sim.y[:periods]), axis.name
        assert np.array_equal(hist.torque_nm, sim.u[:periods]), axis.name
        assert np.max(np.abs(hist.position_rad)) > 0.1  # it really moved
        assert axis.stats.misses == 0 and axis.stats.lost_periods == 0
        assert axis.torque_off_acknowledged
    for fw in group.firmwares:
        fw.check_counters()
        assert fw.counters.misses == 0
    # the time master sent a GroupSync at every boundary; every follower latched at each
    assert group.counters.syncs_sent == group.counters.periods == group.counters.host_syncs
    for fw in group.firmwares[1:]:
        c = group.node_counters(fw.node_id)
        assert c.syncs_rx == group.counters.periods and c.syncs_missing == 0


def test_lost_feedback_on_one_axis_does_not_stall_the_others() -> None:
    cfgs = [axis_config(FILES[k], k + 1, 1.2) for k in range(3)]
    periods = cfgs[0].num_periods
    faults = {2: FaultConfig(seed=7, drop_tx=0.03)}  # node 2's frames to the host, 3 % lost
    res, group = run_lockstep(cfgs, faults=faults, history_periods=periods)
    assert res.ok, res.message
    lossy = res.axes[1]
    assert lossy.stats.lost_periods >= 5  # it really lost Feedbacks (each costs one period)
    assert lossy.stats.misses >= 1  # ... and the setpoints not sent for them were held
    fw2 = group.firmwares[1]
    assert fw2.counters.misses == fw2.counters.misses_transport  # the transport's, not the host's
    for k in (0, 2):
        sim = simulate(cfgs[k])
        hist = res.axes[k].history
        assert hist is not None
        assert np.array_equal(hist.position_rad, sim.y[:periods])
        assert np.array_equal(hist.torque_nm, sim.u[:periods])
        assert res.axes[k].stats.lost_periods == 0


def _offline_arm(cfgs: list[RunConfig], periods: int) -> tuple[np.ndarray, np.ndarray]:
    """The wire timing computed directly: y(i) is read at boundary i, u(i) plays over
    [(i+1)T, (i+2)T), the arm advanced once per period with both joints' torques."""
    c = cfgs[0].control
    arm = ArmPlant(DD_ARM2, period_s=c.period_s, n=c.n)
    ctrls = [build_controller(cfg, periods) for cfg in cfgs]
    zeros = [0.0] * c.n
    pending, playing = [zeros, zeros], [zeros, zeros]
    ys = np.zeros((periods, 2))
    us = np.zeros((periods, 2, c.n))
    for i in range(periods):
        if i > 0:
            arm.advance(playing)
        counts = arm.encoder_counts()
        u = [ctrl.step_list(i, counts[j] * RAD_PER_COUNT) for j, ctrl in enumerate(ctrls)]
        ys[i], us[i] = [counts[0] * RAD_PER_COUNT, counts[1] * RAD_PER_COUNT], u
        playing, pending = pending, u
    return ys, us


def test_lockstep_arm_equals_offline_wire_timing() -> None:
    cfgs = [axis_config("dd_motor_wire.toml", node, 1.0, scale)
            for node, scale in ((1, 1.0), (2, 0.5))]
    periods = cfgs[0].num_periods
    c = cfgs[0].control
    arm = GroupArm(ArmPlant(DD_ARM2, period_s=c.period_s, n=c.n), 1, 2)
    res, group = run_lockstep(cfgs, arms=[arm], history_periods=periods)
    assert res.ok, res.message
    ys, us = _offline_arm(cfgs, periods)
    for j, axis in enumerate(res.axes):
        hist = axis.history
        assert hist is not None
        assert np.array_equal(hist.position_rad, ys[:, j])
        assert np.array_equal(hist.torque_nm, us[:, j])
    assert np.max(np.abs(ys)) > 0.05
    assert all(fw.counters.misses == 0 for fw in group.firmwares)
    # the coupling is real: joint 1's motion differs from a lone motor's under the same law
    lone = simulate(cfgs[0])
    assert not np.array_equal(ys[:, 0], lone.y[:periods])


def test_group_refuses_bad_groups_before_the_wire() -> None:
    cfg = axis_config("dd_motor_wire.toml", 1, 0.2)
    with pytest.raises(ParameterError, match=r"own bus\.node_id"):
        run_lockstep([cfg, cfg])
    other = dataclasses.replace(
        axis_config("dd_motor_wire.toml", 2, 0.2),
        control=dataclasses.replace(cfg.control, period_s=0.001))
    with pytest.raises(ParameterError, match=r"same control\.period_s"):
        run_lockstep([cfg, other])
    with pytest.raises(ParameterError, match="not a free axis"):
        run_lockstep([cfg], arms=[GroupArm(ArmPlant(DD_ARM2, period_s=0.002, n=2), 1, 2)])


def test_latency_within_the_period_changes_nothing() -> None:
    """Node 2's frames take 0.3 T each way: its Feedback comes later, its setpoints still make
    the boundary, and every axis equals hil sim exactly."""
    cfgs = [axis_config(FILES[k], k + 1, 0.6) for k in range(2)]
    periods = cfgs[0].num_periods
    res, group = run_lockstep(cfgs, faults={2: FaultConfig(latency_s=0.3 * 0.002)},
                              history_periods=periods)
    assert res.ok, res.message
    for cfg, axis in zip(cfgs, res.axes, strict=True):
        hist = axis.history
        assert hist is not None
        assert np.array_equal(hist.position_rad, simulate(cfg).y[:periods])
    assert all(fw.counters.misses == 0 for fw in group.firmwares)


def test_a_feedback_a_period_late_is_passed_over_and_the_drive_is_lost() -> None:
    """Node 2's frames take 1.2 T each way: each Feedback arrives in the next period, where
    the host passes it over (late_feedback) and counts the period's own as lost."""
    cfgs = [axis_config(FILES[k], k + 1, 0.6) for k in range(2)]
    res, _ = run_lockstep(cfgs, faults={2: FaultConfig(latency_s=1.2 * 0.002)})
    assert res.stop_reason.value == "feedback_lost" and res.axis_node == 2
    assert res.axes[1].late_feedback >= 1 and res.axes[0].late_feedback == 0
    assert res.axes[1].stats.lost_periods == 3
