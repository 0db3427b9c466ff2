"""The real-time group emulator's pacing (firmware_sim/group_emulator.py) on a bus with an
injected clock: deterministic, no wall-clock wait. The boundaries on the clock's grid, one
GroupSync per boundary from the time master with the period's seq, the emulator's own stalls
attributed to it, a slip past a long stall, torque off with a Status per node at the end; the
command line's node options."""

from __future__ import annotations

import itertools

import can
import pytest

from drivers.errors import ParameterError
from drivers.protocol import GroupKind, GroupSync, Status, decode
from firmware_sim.arm import ArmPlant
from firmware_sim.group import ArmJoint
from firmware_sim.group_emulator import GroupRealtime, build_group, main

T = 0.002


class ClockedBus(can.BusABC):
    """Nothing arrives; a wait advances the clock by its timeout (a poll by 1 µs); a send is
    recorded with the clock's time and may stall the clock (``stall_at``: send index -> s)."""

    def __init__(self, stall_at: dict[int, float] | None = None) -> None:
        self.now = 0.0
        self.sent: list[tuple[float, can.Message]] = []
        self.stall_at = stall_at or {}
        super().__init__(channel="clocked")

    def clock(self) -> float:
        return self.now

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.now, msg))
        self.now += self.stall_at.pop(len(self.sent) - 1, 0.0)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.now += timeout if timeout else 1e-6
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True


def _nodes() -> list[str]:
    return [f"--node {k} --period-s {T} --n 2 --preset DMB1045" for k in (1, 2, 3)]


def _syncs(bus: ClockedBus) -> list[tuple[float, GroupSync]]:
    out = []
    for t, frame in bus.sent:
        if frame.arbitration_id == GroupKind.SYNC:
            msg = decode(frame)[1]
            assert isinstance(msg, GroupSync)
            out.append((t, msg))
    return out


def test_one_group_sync_per_boundary_on_the_clock_grid() -> None:
    bus = ClockedBus()
    emu = GroupRealtime(bus, build_group(_nodes()), clock=bus.clock, spin_s=0.0)
    emu.run(duration_s=10 * T)
    bus.shutdown()
    syncs = _syncs(bus)
    assert [s.seq for _, s in syncs] == list(range(11))  # boot boundary 0, then 1..10
    assert all(s.master_node == 1 and int(s.flags) == 0 for _, s in syncs)
    for k, (t, _) in enumerate(syncs):
        assert t == pytest.approx(k * T, abs=2e-6)  # at the boundary, within the poll's 1 µs
    assert emu.counters.stalled_boundaries == 0 and emu.counters.late_wakeups == 0
    # torque off at the end: a Status per node, every node DISABLED-or-BOOT (never enabled)
    statuses = [decode(f) for _, f in bus.sent[-3:]]
    assert [node for node, _ in statuses] == [1, 2, 3]
    assert all(isinstance(m, Status) for _, m in statuses)
    report = emu.report()
    assert report["master_node"] == 1
    assert all(report["nodes"][str(k)]["periods"] == 11 for k in (1, 2, 3))


def test_a_late_boundary_is_the_emulators_and_a_long_stall_slips() -> None:
    # the 4th frame sent (boundary 1's first) stalls the clock 0.5 ms: boundary 2's budget
    # was cut; frame 20 stalls 7 ms: the next boundary 5 ms late, beyond slip_after_s = 4 ms,
    # so the schedule moves by it instead of bursting the overdue boundaries
    bus = ClockedBus(stall_at={4: 0.0005, 20: 0.007})
    emu = GroupRealtime(bus, build_group(_nodes()), clock=bus.clock, spin_s=0.0,
                        slip_after_s=0.004)
    emu.run(duration_s=12 * T)
    bus.shutdown()
    c = emu.counters
    assert c.stalled_boundaries >= 1
    assert c.slips == 1 and c.slipped_s == pytest.approx(0.007 - T, abs=1e-5)
    syncs = _syncs(bus)
    assert [s.seq for _, s in syncs] == list(range(13))  # no boundary skipped or doubled
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(syncs)]
    assert max(gaps) == pytest.approx(0.007, abs=2e-5)  # the stall, then on the grid again
    assert sum(g > 1.5 * T for g in gaps) == 1  # one gap, no burst of overdue boundaries
    assert min(gaps) > 0.5 * T


def test_the_arm_nodes_share_one_plant_and_bad_node_options_are_one_line() -> None:
    fws = build_group(_nodes()[:2], arm="DD_ARM2", arm_nodes=(1, 2))
    plants = [fw.plant for fw in fws]
    assert all(isinstance(p, ArmJoint) for p in plants)
    assert isinstance(plants[0], ArmJoint) and isinstance(plants[1], ArmJoint)
    assert plants[0].shared is plants[1].shared
    assert isinstance(plants[0].shared.arm, ArmPlant)
    assert all(fw.plant_factory is None for fw in fws)  # one period grid for the group
    with pytest.raises(ParameterError, match="distinct node ids"):
        build_group([_nodes()[0], _nodes()[0]])
    with pytest.raises(ParameterError, match=r"node 1: --n must be 1\.\.14"):
        build_group([f"--node 1 --period-s {T} --n 0"])
    with pytest.raises(ParameterError, match="--arm-nodes"):
        build_group(_nodes()[:2], arm="DD_ARM2", arm_nodes=(1, 5))


def test_the_command_line_refuses_bad_options_with_exit_2(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--transport", "virtual", "--node-args", "--node 1 --bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("group_emulator: error: --node-args")
    assert main(["--transport", "virtual", "--node-args", "--node 1",
                 "--arm", "NOPE", "--arm-nodes", "1,2"]) == 2
    assert "unknown preset 'NOPE'" in capsys.readouterr().err
