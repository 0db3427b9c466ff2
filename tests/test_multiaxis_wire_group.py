"""The multi-node lockstep emulator alone (firmware_sim/group.py), frame by frame."""

from __future__ import annotations

import pytest

from drivers.errors import ParameterError
from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    Feedback,
    GroupSync,
    GroupTorqueOff,
    Opcode,
    Status,
    decode,
    encode,
    encode_setpoint,
)
from firmware_sim.arm import DD_ARM2, ArmPlant
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware
from firmware_sim.group import GroupLockstep, SharedArm
from firmware_sim.motor import DMB1045, MotorPlant

T = 0.002


def _node(node_id: int, n: int = 2, faults: FaultConfig | None = None) -> DriveFirmware:
    return DriveFirmware(node_id, MotorPlant(DMB1045, period_s=T, n=n), period_s=T, n=n,
                         torque_limit_nm=30.0, watchdog_periods=50,
                         faults=FaultInjector(faults) if faults is not None else None)


def _host_frames(group: GroupLockstep, node_id: int) -> list[object]:
    bus = group.host_bus(node_id)
    out = []
    while (frame := bus.recv(0.0)) is not None:
        out.append(decode(frame)[1])
    bus.shutdown()
    return out


def _enabled(group: GroupLockstep) -> None:
    group.service()  # boot
    for fw in group.firmwares:
        group.host_send(encode(Command(Opcode.ENABLE, 1), fw.node_id))
    group.service()
    for fw in group.firmwares:
        _host_frames(group, fw.node_id)
    assert all(fw.state == DriveState.ENABLED for fw in group.firmwares)


def test_group_torque_off_cuts_from_the_sub_interval_it_arrives_in() -> None:
    """Node 2's frames take 0.3 T each way: the GroupTorqueOff the host sends when it has
    heard from every node (0.3 T into the period) reaches node 1 then, in the first of n = 2
    sub-intervals, and node 2 at 0.6 T, in the second: node 1 plays nothing of the period,
    node 2 its first half. Both latch DISABLED and say so in an unsolicited Status."""
    group = GroupLockstep([_node(1), _node(2, faults=FaultConfig(latency_s=0.3 * T))])
    _enabled(group)
    seq = group.firmwares[0].period_index & 0xFF
    for node in (1, 2):
        group.host_send(encode_setpoint(node, seq, [1000, 2000]))
    group.service()  # the setpoints are latched for the period that starts now
    assert [fw.torques_to_play() for fw in group.firmwares] == [[1.0, 2.0], [1.0, 2.0]]
    for node in (1, 2):
        _host_frames(group, node)
    group.host_send(encode(GroupTorqueOff(FaultCode.INJECTED, 3)))
    group.poll()
    assert [fw.torques_to_play() for fw in group.firmwares] == [[0.0, 0.0], [1.0, 0.0]]
    assert all(fw.state == DriveState.DISABLED for fw in group.firmwares)
    group.service()
    for node in (1, 2):
        msgs = _host_frames(group, node)
        status = [m for m in msgs if isinstance(m, Status)]
        assert status and status[0].state == DriveState.DISABLED and status[0].reply_opcode == 0
        fb = [m for m in msgs if isinstance(m, Feedback)]
        assert fb and not fb[0].flags & 1  # ENABLED bit off
        assert group.node_counters(node).group_torque_offs == 1
    assert group.counters.host_group_torque_offs == 1


def test_a_faulted_drive_stays_faulted_at_group_torque_off() -> None:
    group = GroupLockstep([_node(1), _node(4)])
    _enabled(group)
    group.firmwares[1].inject_fault()
    group.host_send(encode(GroupTorqueOff(FaultCode.INJECTED, 4)))
    group.poll()
    assert [fw.state for fw in group.firmwares] == [DriveState.DISABLED, DriveState.FAULT]


def test_followers_latch_at_the_masters_sync_and_free_run_without_it() -> None:
    bus_off = ((10.5 * T, 11.5 * T),)  # the master misses the boundary at 11 T only
    group = GroupLockstep([_node(2), _node(1, faults=FaultConfig(bus_off=bus_off)), _node(3)])
    assert group.master_node == 1
    for _ in range(20):
        group.service()
    indices = {fw.period_index for fw in group.firmwares}
    assert indices == {19}  # one grid: every node processed every boundary
    for node in (2, 3):
        c = group.node_counters(node)
        assert (c.syncs_rx, c.syncs_missing, c.sync_losses) == (19, 1, 0)  # one loss: no fault
    assert group.counters.syncs_sent == 20 and group.counters.host_syncs == 19
    # the GroupSync reaches the host as a group frame, never in a node's queue
    seen = [m for node in (1, 2, 3) for m in _host_frames(group, node)]
    assert sum(isinstance(m, Feedback) for m in seen) == 3 * 20 - 1  # the master's at 11 T lost
    assert not any(isinstance(m, GroupSync) for m in seen)


def test_two_missing_syncs_fault_an_enabled_follower() -> None:
    bus_off = ((3.5 * T, 5.5 * T),)  # boundaries 4 and 5
    group = GroupLockstep([_node(1, faults=FaultConfig(bus_off=bus_off)), _node(2)])
    _enabled(group)  # boundaries 0, 1
    for _ in range(3):
        group.service()  # 2, 3, 4: one missing sync, still enabled (no setpoints: misses)
    follower = group.firmwares[1]
    assert follower.state == DriveState.ENABLED
    group.service()  # 5: the second missing sync
    assert follower.state == DriveState.FAULT and follower.fault_code == FaultCode.WATCHDOG
    assert group.node_counters(2).sync_losses == 1


def test_group_construction_is_checked() -> None:
    with pytest.raises(ParameterError, match="distinct"):
        GroupLockstep([_node(1), _node(1)])
    with pytest.raises(ParameterError, match="same period"):
        GroupLockstep([_node(1), DriveFirmware(2, MotorPlant(DMB1045, period_s=0.001, n=2),
                                               period_s=0.001, n=2, torque_limit_nm=30.0,
                                               watchdog_periods=5)])
    shared = SharedArm(ArmPlant(DD_ARM2, period_s=T, n=2))
    lone = DriveFirmware(1, shared.joint(0), period_s=T, n=2, torque_limit_nm=30.0,
                         watchdog_periods=5)
    with pytest.raises(ParameterError, match="every joint"):
        GroupLockstep([lone])
    with pytest.raises(ParameterError, match="no node 7"):
        GroupLockstep([_node(1)]).host_bus(7)
