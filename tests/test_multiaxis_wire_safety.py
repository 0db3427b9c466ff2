"""Group safety (drivers/PROTOCOL.md, "Group frames"): one axis' fault, loss or disable takes
torque off every axis within 2 periods, and the run ends with exit code 1 naming the axis.

Each kind is injected on one axis through firmware_sim's FaultConfig, in 10 seeded runs, each
at another instant and (for the fault and the disable) on another axis. "Torque off" is read
on the drives: the last period in which each node played a non-zero torque
(``NodeCounters.last_torque_period``), against the boundary at which the fault happened.
"""

from __future__ import annotations

import dataclasses
import random
import signal
from pathlib import Path

import pytest

from drivers.protocol import Command, DriveState, FaultCode, Opcode, encode
from firmware_sim.faults import FaultConfig
from firmware_sim.firmware import DriveFirmware
from firmware_sim.group import SYNC_LOSS_PERIODS, GroupLockstep
from firmware_sim.motor import DMB1045, MotorPlant
from hil.build.config import load_config
from hil.config.run import RunConfig
from hil.multiaxis.loop import (
    MultiAxisLoop,
    MultiAxisOptions,
    MultiAxisResult,
    lockstep_group,
    run_lockstep,
)
from hil.realtime.loop import StopReason
from hil.realtime.runner import build_controller
from hil.realtime.scheduling import StopFlag

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
AXES = 3
SEEDS = range(10)
MAX_LOST = 3


def configs(duration_s: float = 0.8) -> list[RunConfig]:
    names = ("dd_motor_wire.toml", "dd_motor_robust_pid.toml", "dd_motor_robust_law.toml")
    out = []
    for node, name in enumerate(names[:AXES], start=1):
        cfg = load_config(EXAMPLES / name).with_duration(duration_s)
        out.append(dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, node_id=node)))
    return out


@pytest.fixture(scope="module")
def first_boundary() -> int:
    """The drives' boundary of the run's period 0 (the bring-up is deterministic)."""
    res, _ = run_lockstep(configs(0.1))
    assert res.ok and res.first_boundary is not None
    return res.first_boundary


def _instant(seed: int, first: int, period_s: float) -> tuple[int, float]:
    """A boundary 60..300 periods into the run (the references move from period 50), and a
    control time just before it."""
    boundary = first + random.Random(f"instant-{seed}").randrange(60, 300)
    return boundary, (boundary - 0.5) * period_s


def _check_all_off(res: MultiAxisResult, group: GroupLockstep, by_boundary: int) -> None:
    for fw in group.firmwares:
        last = group.node_counters(fw.node_id).last_torque_period
        # off within 2 periods: no torque in the period starting 2 boundaries later
        assert last <= by_boundary + 1, (fw.node_id, last, by_boundary)
        assert fw.state != DriveState.ENABLED
    assert res.exit_code == 1 and not res.ok


@pytest.mark.parametrize("seed", SEEDS)
def test_fault_on_one_axis_stops_the_group(seed: int, first_boundary: int) -> None:
    cfgs = configs()
    period_s = cfgs[0].control.period_s
    boundary, at_s = _instant(seed, first_boundary, period_s)
    node = 1 + seed % AXES
    res, group = run_lockstep(cfgs, faults={node: FaultConfig(seed=seed, fault_at_s=at_s)})
    assert res.first_boundary == first_boundary
    assert res.stop_reason is StopReason.DRIVE_FAULT
    assert res.axis_node == node and res.axis == str(node)
    assert f"axis {node} (node {node})" in res.message and "INJECTED" in res.message
    assert res.axes[node - 1].fault_code == FaultCode.INJECTED
    # the host saw it in the period it happened and sent GroupTorqueOff at once
    assert res.group_torque_off_period == boundary - first_boundary
    assert group.counters.host_group_torque_offs == 1
    for fw in group.firmwares:
        c = group.node_counters(fw.node_id)
        assert c.group_torque_offs == 1
        # every axis was running up to the fault ...
        assert c.last_torque_period >= boundary - 1 - (fw.node_id == node)
    _check_all_off(res, group, boundary)  # ... and is off within 2 periods of it
    assert group.firmwares[node - 1].state == DriveState.FAULT
    others = [fw for fw in group.firmwares if fw.node_id != node]
    assert all(fw.state == DriveState.DISABLED for fw in others)  # off, not faulted


@pytest.mark.parametrize("seed", SEEDS)
def test_disabled_axis_stops_the_group(seed: int, first_boundary: int) -> None:
    cfgs = configs()
    boundary, at_s = _instant(seed, first_boundary, cfgs[0].control.period_s)
    node = 1 + (seed + 1) % AXES
    faults = {node: FaultConfig(seed=seed, foreign_torque_off_at_s=at_s)}
    res, group = run_lockstep(cfgs, faults=faults)
    assert res.stop_reason is StopReason.DRIVE_STATE
    assert res.axis_node == node and f"axis {node} (node {node})" in res.message
    assert "TORQUE_OFF" in res.message  # the foreign command is named
    assert res.group_torque_off_period == boundary - first_boundary
    _check_all_off(res, group, boundary)
    assert all(fw.state == DriveState.DISABLED for fw in group.firmwares)


@pytest.mark.parametrize("seed", SEEDS)
def test_lost_axis_stops_the_group(seed: int, first_boundary: int) -> None:
    """A follower goes bus-off (it faults itself, but nothing it sends arrives): the host
    counts its lost Feedbacks and stops the group after MAX_LOST + 1 of them."""
    cfgs = configs()
    period_s = cfgs[0].control.period_s
    boundary, at_s = _instant(seed, first_boundary, period_s)
    node = 2 + seed % (AXES - 1)  # a follower (the time master's loss: the test below)
    faults = {node: FaultConfig(seed=seed, bus_off=((at_s, at_s + 10.0),))}
    res, group = run_lockstep(cfgs, faults=faults, max_lost_periods=MAX_LOST)
    assert res.stop_reason is StopReason.FEEDBACK_LOST
    assert res.axis_node == node and f"axis {node} (node {node})" in res.message
    assert f"{MAX_LOST + 1} consecutive Feedbacks lost" in res.message
    detected = boundary + MAX_LOST
    assert res.group_torque_off_period == detected - first_boundary
    assert res.axes[node - 1].stats.lost_periods == MAX_LOST
    _check_all_off(res, group, detected)
    lost = group.firmwares[node - 1]
    assert lost.fault_code == FaultCode.BUS_OFF
    assert group.node_counters(node).last_torque_period <= boundary - 1  # off at bus-off
    for fw in group.firmwares:
        if fw.node_id != node:
            assert group.node_counters(fw.node_id).last_torque_period >= detected - 1


@pytest.mark.parametrize("seed", range(3))
def test_lost_time_master_stops_its_followers(seed: int, first_boundary: int) -> None:
    """The time master goes bus-off: its followers see no GroupSync and fault (WATCHDOG)
    after SYNC_LOSS_PERIODS periods by themselves; the host names the silent master too."""
    cfgs = configs()
    boundary, at_s = _instant(seed, first_boundary, cfgs[0].control.period_s)
    faults = {1: FaultConfig(seed=seed, bus_off=((at_s, at_s + 10.0),))}
    res, group = run_lockstep(cfgs, faults=faults, max_lost_periods=MAX_LOST)
    assert not res.ok and res.exit_code == 1
    for fw in group.firmwares[1:]:
        c = group.node_counters(fw.node_id)
        assert c.sync_losses == 1 and c.syncs_missing >= SYNC_LOSS_PERIODS
        assert fw.fault_code == FaultCode.WATCHDOG
        # without the host: no torque from the boundary that saw the second missing sync
        assert c.last_torque_period <= boundary + SYNC_LOSS_PERIODS - 2
    assert res.stop_reason is StopReason.DRIVE_FAULT and "WATCHDOG" in res.message
    assert "axis 1 (node 1) had lost its last" in res.message
    _check_all_off(res, group, boundary)


def test_master_fault_flag_takes_the_followers_off_without_the_host() -> None:
    """A faulted time master sets MASTER_FAULT in its GroupSync: the followers go torque-off
    at that boundary by themselves (here the host never sends GroupTorqueOff: one period)."""
    def node(node_id: int) -> DriveFirmware:
        return DriveFirmware(node_id, MotorPlant(DMB1045, period_s=0.002, n=1), period_s=0.002,
                             n=1, torque_limit_nm=30.0, watchdog_periods=50)

    group = GroupLockstep([node(3), node(1), node(2)])
    assert group.master_node == 1
    group.service()
    for k in (1, 2, 3):
        group.host_send(encode(Command(Opcode.ENABLE, 1), k))
    group.service()
    assert all(fw.state == DriveState.ENABLED for fw in group.firmwares)
    group.firmwares[0].inject_fault()
    group.service()  # the master's GroupSync of this boundary carries MASTER_FAULT
    assert [fw.state for fw in group.firmwares] == [
        DriveState.FAULT, DriveState.DISABLED, DriveState.DISABLED]
    assert [group.node_counters(k).master_fault_offs for k in (2, 3)] == [1, 1]


def test_a_stop_request_takes_every_axis_off() -> None:
    """SIGINT/SIGTERM (the StopFlag) mid-run: the host's own stop, GroupTorqueOff with axis
    0xFF, then every node's TORQUE_OFF acknowledged; not a success."""
    cfgs = configs()
    stop = StopFlag()
    with lockstep_group(cfgs) as (group, clients):
        first = group.firmwares[0].period_index + 1
        periods = 0

        def pacer() -> None:
            nonlocal periods
            group.service()
            periods += 1
            if periods == 120:
                stop.request(signal.SIGTERM)

        options = MultiAxisOptions(period_s=cfgs[0].control.period_s,
                                   num_periods=cfgs[0].num_periods,
                                   torque_limits_nm=(30.0,) * AXES)
        loop = MultiAxisLoop(clients, [build_controller(c, cfgs[0].num_periods) for c in cfgs],
                             options, pacer=pacer, stop=stop)
        res = loop.run()
        assert res.stop_reason is StopReason.INTERRUPTED and res.exit_code == 1
        assert res.periods == 120 and res.axis is None
        assert any("axis node 255" in e for e in res.events)
        assert all(a.torque_off_acknowledged for a in res.axes)
        for fw in group.firmwares:
            assert group.node_counters(fw.node_id).group_torque_offs == 1
            assert group.node_counters(fw.node_id).last_torque_period <= first + 120
            assert fw.state == DriveState.DISABLED
