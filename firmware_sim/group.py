"""Several drive nodes on one bus, in lockstep: the group time base and the group torque-off.

:class:`GroupLockstep` runs N :class:`~firmware_sim.firmware.DriveFirmware` nodes (each with its
own plant, or two of them sharing one coupled :class:`~firmware_sim.arm.ArmPlant` through
:class:`SharedArm`) on one simulated bus, single thread, deterministic. The protocol is the
one of ``drivers/PROTOCOL.md``, "Group frames":

- The **time master** is the lowest node id. At each boundary iT it sends a GroupSync (seq =
  i mod 256, MASTER_FAULT when it is in FAULT), then its own frames of the boundary.
- A **follower** latches at the GroupSync: in lockstep the frame's propagation takes no
  simulated time, so its boundary iT is the master's. A follower whose GroupSync did not
  arrive (the master bus-off, the frame dropped or corrupted by the master's
  :class:`~firmware_sim.faults.FaultInjector`) runs the boundary on its own T timer; after 2
  such periods in a row it faults with WATCHDOG. A GroupSync with MASTER_FAULT takes an
  enabled follower's torque off (DISABLED). Both act from the period that starts at that
  boundary.
- **GroupTorqueOff** from the host reaches every node: torque off from the sub-interval that
  contains its arrival, DISABLED latched (:meth:`DriveFirmware.torque_off_now`).
- A **shared arm** is advanced once per period with the torques both joints' nodes latched for
  it (:meth:`DriveFirmware.torques_to_play`), before either node processes the boundary; node
  j then reads joint j's encoder.

The host's side is one :class:`GroupHostBus` per node (a python-can bus): what it sends goes
onto the group's bus; it receives the frames of its node only, as a CAN controller's
acceptance filter would (the GroupSyncs the host sees are counted on the group,
:attr:`GroupCounters.host_syncs`). Waiting on it pumps the group like
:class:`firmware_sim.emulator.LockstepHostBus` does: frames waiting for the drives are
delivered first (commands are answered at no cost in simulated time); only a wait with a
timeout > 0 that still finds nothing ends periods (:meth:`GroupLockstep.service`), as many as
the timeout covers in simulated time, so a multi-axis host reads each node with a zero
timeout after the period's boundary, and a lost Feedback does not move the others on.
Each node's fault injector filters its frames as :class:`~firmware_sim.emulator.Emulator`
does (drop, duplicate, corrupt, bus-off, the injected drive fault, a foreign TORQUE_OFF);
injected latency delays a frame within the lockstep period grid (a frame later than the next
boundary is delivered after it).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import can

from drivers.errors import FrameError, ParameterError
from drivers.protocol import (
    GROUP_FUNCTION,
    DriveState,
    FaultCode,
    Function,
    GroupKind,
    GroupSync,
    GroupSyncFlags,
    GroupTorqueOff,
    decode,
    encode_group_sync,
)
from firmware_sim.arm import ArmPlant
from firmware_sim.faults import FaultInjector
from firmware_sim.firmware import DriveFirmware

__all__ = [
    "SYNC_LOSS_PERIODS",
    "ArmJoint",
    "GroupCounters",
    "GroupHostBus",
    "GroupLockstep",
    "NodeCounters",
    "SharedArm",
]

#: Consecutive periods without a valid GroupSync after which a follower faults (WATCHDOG).
SYNC_LOSS_PERIODS = 2
#: Frames a host view holds unread (a CAN controller's receive FIFO); more are overruns.
HOST_QUEUE_FRAMES = 4096

_HOST_TO_DRIVE = frozenset(
    int(f) for f in (Function.COMMAND, Function.SETPOINT, Function.SETPOINT_FD,
                     Function.HEARTBEAT_HOST)
)
_SETPOINT_FUNCTIONS = frozenset((int(Function.SETPOINT), int(Function.SETPOINT_FD)))
_FEEDBACK = int(Function.FEEDBACK)
_MASTER_FAULT = int(GroupSyncFlags.MASTER_FAULT)
_WATCHDOG = FaultCode.WATCHDOG


class SharedArm:
    """One :class:`ArmPlant` behind two nodes (joint 1 and joint 2 of the arm).

    Build the firmware of joint j with ``shared.joint(j)`` as its plant; the group advances the
    arm once per period with both nodes' torques.
    """

    def __init__(self, arm: ArmPlant) -> None:
        self.arm = arm
        self._joints = tuple(ArmJoint(self, j) for j in range(arm.joints))

    def joint(self, j: int) -> ArmJoint:
        """The plant a node of joint ``j`` (0-based) sees."""
        return self._joints[j]


class ArmJoint:
    """One joint of a :class:`SharedArm` as a node's plant (an ``EncoderPlant``).

    ``advance`` does nothing: :class:`GroupLockstep` has advanced the shared arm with every
    joint's torques before the node processes its boundary. ``encoder_counts`` reads joint j.
    """

    def __init__(self, shared: SharedArm, joint: int) -> None:
        self.shared = shared
        self.joint = joint

    def advance(self, torques_nm: Sequence[float]) -> object:
        """Nothing to do: the group advanced the arm (see the class docstring)."""
        return None

    def encoder_counts(self) -> int:
        """Joint j's encoder (joint 2's measures the relative angle q2)."""
        return self.shared.arm.encoder_counts()[self.joint]

    def restart_noise(self) -> None:
        """Restart joint j's encoder noise (the firmware does at ENABLE, as for one motor)."""
        self.shared.arm.restart_noise(self.joint)


@dataclass
class NodeCounters:
    """What the group counted for one node (the firmware counts the rest)."""

    syncs_rx: int = 0
    """Valid GroupSyncs latched (followers)."""
    syncs_missing: int = 0
    """Boundaries a follower ran on its own timer (no valid GroupSync)."""
    sync_losses: int = 0
    """Faults for :data:`SYNC_LOSS_PERIODS` periods without GroupSync."""
    master_fault_offs: int = 0
    """Torque taken off by a GroupSync with MASTER_FAULT."""
    group_torque_offs: int = 0
    """GroupTorqueOff frames received."""
    host_frames: int = 0
    """Per-node frames from the host addressed to this node (its acceptance filter passed
    them); the host's other per-node frames (``GroupCounters.host_node_frames`` minus these)
    are dropped by its filter."""
    foreign_frames: int = 0
    """Group-function frames this node could not use (a bad one, another master's GroupSync)."""
    host_overruns: int = 0
    """Frames for the host dropped because its view held :data:`HOST_QUEUE_FRAMES` unread."""
    last_torque_period: int = -1
    """Index of the last period this node played any non-zero torque (-1: never)."""

    def as_dict(self) -> dict[str, int]:
        """All counters by name."""
        return asdict(self)


@dataclass
class GroupCounters:
    """What the group's bus counted."""

    periods: int = 0
    syncs_sent: int = 0
    """GroupSyncs the time master put on the bus (before its fault injector)."""
    host_syncs: int = 0
    """GroupSyncs that reached the host."""
    host_group_torque_offs: int = 0
    """GroupTorqueOff frames the host sent."""
    host_node_frames: int = 0
    """Per-node (and non-protocol) frames the host sent."""

    def as_dict(self) -> dict[str, int]:
        """All counters by name."""
        return asdict(self)


# (time, arbitration id, tie, frame): same time, lowest identifier first (a bus' arbitration).
_Rx = tuple[float, int, int, can.Message]
# (time, tie, node index, frame): first in, first out.
_Tx = tuple[float, int, int, can.Message]


class _Node:
    __slots__ = ("counters", "faults", "firmware", "host_queue", "rx", "shared", "sync_missing")

    def __init__(self, firmware: DriveFirmware) -> None:
        self.firmware = firmware
        self.faults = firmware.faults if isinstance(firmware.faults, FaultInjector) else None
        self.counters = NodeCounters()
        self.rx: list[_Rx] = []
        self.host_queue: deque[can.Message] = deque()
        self.sync_missing = 0  # consecutive boundaries without a valid GroupSync
        plant = firmware.plant
        self.shared = plant.shared if isinstance(plant, ArmJoint) else None


class GroupLockstep:
    """N drive nodes on one simulated bus, lockstep (see the module docstring).

    Parameters
    ----------
    firmwares : sequence of DriveFirmware
        One per node, distinct node ids, the same period. The lowest node id is the time
        master. Nodes sharing an arm have :class:`ArmJoint` plants of one :class:`SharedArm`
        (both its joints must be in the group).
    sink : callable, optional
        Where the drives' frames go, GroupSyncs included, instead of the host views' queues
        (the real-time group, ``firmware_sim/group_emulator.py``, puts them on a bus).
    """

    def __init__(self, firmwares: Sequence[DriveFirmware], *,
                 sink: Callable[[can.Message], None] | None = None) -> None:
        if not firmwares:
            raise ParameterError("a group needs at least one node")
        ordered = sorted(firmwares, key=lambda fw: fw.node_id)
        ids = [fw.node_id for fw in ordered]
        if len(set(ids)) != len(ids):
            raise ParameterError(f"node ids must be distinct, got {ids}")
        periods = {fw.period_s for fw in ordered}
        if len(periods) != 1:
            raise ParameterError(f"every node needs the same period, got {sorted(periods)}")
        if len({fw.period_index for fw in ordered}) != 1:
            raise ParameterError("every node must start at the same boundary (one period grid)")
        self._nodes = [_Node(fw) for fw in ordered]
        self._by_id = {fw.node_id: index for index, fw in enumerate(ordered)}
        arms: dict[int, tuple[SharedArm, list[DriveFirmware | None]]] = {}
        for node in self._nodes:
            if node.shared is not None:
                plant = node.firmware.plant
                assert isinstance(plant, ArmJoint)
                entry = arms.setdefault(id(node.shared),
                                        (node.shared, [None] * node.shared.arm.joints))
                if entry[1][plant.joint] is not None:
                    raise ParameterError(f"two nodes drive joint {plant.joint + 1} of one arm")
                entry[1][plant.joint] = node.firmware
        self._arms: list[tuple[ArmPlant, tuple[DriveFirmware, ...]]] = []
        for shared, joints in arms.values():
            present = tuple(fw for fw in joints if fw is not None)
            if len(present) != len(joints):
                raise ParameterError("every joint of a shared arm needs its node in the group")
            if len({(fw.n, fw.period_s) for fw in present}) != 1:
                raise ParameterError("the nodes of one arm need the same n")
            self._arms.append((shared.arm, present))
        self.counters = GroupCounters()
        self._sink = sink
        self.period_s = ordered[0].period_s
        self._tie = itertools.count()
        self._tx: list[_Tx] = []
        master = ordered[0]
        self._period_start_s = master.time_s if master.period_index >= 0 else -self.period_s
        self._host_now_s = self._period_start_s

    # ------------------------------------------------------------------ inspection
    @property
    def firmwares(self) -> tuple[DriveFirmware, ...]:
        """The nodes' firmware, by node id (the first is the time master)."""
        return tuple(node.firmware for node in self._nodes)

    @property
    def master_node(self) -> int:
        """The time master's node id (the lowest)."""
        return self._nodes[0].firmware.node_id

    def node_counters(self, node_id: int) -> NodeCounters:
        """The group's counters of one node."""
        return self._nodes[self._by_id[node_id]].counters

    @property
    def next_boundary_s(self) -> float:
        """Control time of the next boundary, s."""
        return self._period_start_s + self.period_s

    def host_bus(self, node_id: int) -> GroupHostBus:
        """The host's view of one node (see the module docstring)."""
        if node_id not in self._by_id:
            raise ParameterError(f"no node {node_id} in the group (nodes {sorted(self._by_id)})")
        return GroupHostBus(self, node_id)

    # ------------------------------------------------------------------ frames
    def host_send(self, frame: can.Message, at_s: float | None = None) -> None:
        """A frame the host puts on the bus: every node's acceptance filter sees it.

        ``at_s``: its arrival in control time (real time: when it was read); default, lockstep,
        the time the host last heard from the drives.
        """
        arb = frame.arbitration_id
        now = self._host_now_s if at_s is None else at_s
        if frame.is_extended_id:
            self.counters.host_node_frames += 1  # no node's filter takes it
            return
        function = arb >> 4
        if function == GROUP_FUNCTION:
            if arb == GroupKind.TORQUE_OFF:
                self.counters.host_group_torque_offs += 1
            for node in self._nodes:
                self._ingest(node, frame, now)
            return
        self.counters.host_node_frames += 1  # every other node's filter drops it
        target = self._by_id.get(arb & 0xF) if function in _HOST_TO_DRIVE else None
        if target is not None:
            node = self._nodes[target]
            node.counters.host_frames += 1
            self._ingest(node, frame, now)

    def _ingest(self, node: _Node, frame: can.Message, now_s: float) -> None:
        arb = frame.arbitration_id
        faults = node.faults
        if faults is None:
            heapq.heappush(node.rx, (now_s, arb, next(self._tie), frame))
            return
        out = faults.filter_rx(frame, now_s)
        if (arb >> 4) in _SETPOINT_FUNCTIONS and (not out or any(f is not frame for _, f in out)):
            node.firmware.note_transport_loss()
        for t, f in out:
            heapq.heappush(node.rx, (t, arb, next(self._tie), f))

    def _emit(self, index: int, frame: can.Message, now_s: float) -> None:
        node = self._nodes[index]
        faults = node.faults
        if faults is None:
            heapq.heappush(self._tx, (now_s, next(self._tie), index, frame))
            return
        out = faults.filter_tx(frame, now_s)
        if frame.arbitration_id >> 4 == _FEEDBACK and (
            not out or any(f is not frame for _, f in out)
        ):
            node.firmware.note_transport_loss()
        for t, f in out:
            heapq.heappush(self._tx, (t, next(self._tie), index, f))

    def _deliver(self, until_s: float) -> None:
        start = self._period_start_s
        for index, node in enumerate(self._nodes):
            rx, fw = node.rx, node.firmware
            while rx and rx[0][0] < until_s:
                t, arb, _, frame = heapq.heappop(rx)
                offset = t - start
                offset = offset if offset > 0.0 else 0.0
                if arb >> 4 == GROUP_FUNCTION:
                    self._on_group_frame(node, frame, offset)
                    continue
                for reply in fw.on_frame(frame, offset):
                    self._emit(index, reply, t)

    def _on_group_frame(self, node: _Node, frame: can.Message, offset_s: float) -> None:
        try:
            _, msg = decode(frame)
        except FrameError:
            node.counters.foreign_frames += 1
            return
        if isinstance(msg, GroupTorqueOff):
            node.counters.group_torque_offs += 1
            node.firmware.torque_off_now(offset_s)
        else:  # a GroupSync from another master: not this group's time base
            node.counters.foreign_frames += 1

    def _flush(self, until_s: float) -> None:
        tx, nodes = self._tx, self._nodes
        while tx and tx[0][0] < until_s:
            t, _, index, frame = heapq.heappop(tx)
            if t > self._host_now_s:
                self._host_now_s = t
            if frame.arbitration_id == GroupKind.SYNC:
                self.counters.host_syncs += 1
                if self._sink is not None:
                    self._sink(frame)
                continue
            if self._sink is not None:
                self._sink(frame)
                continue
            node = nodes[index]
            queue = node.host_queue
            if len(queue) >= HOST_QUEUE_FRAMES:
                node.counters.host_overruns += 1
                continue
            queue.append(frame)

    # ------------------------------------------------------------------ boundary
    def _boundary(self, drive_stalled: bool = False) -> None:
        nodes = self._nodes
        nb = self.next_boundary_s
        self._deliver(nb)
        for node in nodes:
            fw = node.firmware
            if fw.period_index >= 0:
                for torque in fw.torques_to_play():
                    if torque != 0.0:
                        node.counters.last_torque_period = fw.period_index
                        break
        for arm, joints in self._arms:
            if joints[0].period_index >= 0:
                arm.advance([fw.torques_to_play() for fw in joints])
        master = nodes[0]
        fw = master.firmware
        frames = fw.on_period_boundary(drive_stalled=drive_stalled)
        t = self._period_start_s = fw.time_s
        if self._host_now_s < t:
            self._host_now_s = t
        flags = _MASTER_FAULT if fw.state == DriveState.FAULT else 0
        sync = encode_group_sync(fw.period_index & 0xFF, fw.node_id, flags)
        self.counters.syncs_sent += 1
        self.counters.periods += 1
        # What the followers got: the master's injector may drop or corrupt it (bus-off).
        arrived = [sync] if master.faults is None else [
            f for _, f in master.faults.filter_tx(sync, t)]
        valid: GroupSync | None = None
        for frame in arrived:  # one decode for every follower (one frame on one bus)
            heapq.heappush(self._tx, (t, next(self._tie), 0, frame))
            try:
                msg = decode(frame)[1]
            except FrameError:
                continue
            if valid is None and isinstance(msg, GroupSync):
                valid = msg
        for frame in frames:
            self._emit(0, frame, t)
        for index in range(1, len(nodes)):
            self._follower_boundary(index, valid, t, drive_stalled)

    def _follower_boundary(self, index: int, valid: GroupSync | None, t: float,
                           drive_stalled: bool = False) -> None:
        node = self._nodes[index]
        c = node.counters
        faults = node.faults
        sync = valid if faults is None or not faults.bus_off_at(t) else None
        fw = node.firmware
        frames = fw.on_period_boundary(drive_stalled=drive_stalled)
        for frame in frames:
            self._emit(index, frame, t)
        # The decisions of this boundary act from the period that starts now.
        if sync is None:
            c.syncs_missing += 1
            node.sync_missing += 1
            if node.sync_missing >= SYNC_LOSS_PERIODS and fw.state != DriveState.FAULT:
                c.sync_losses += 1
                fw.inject_fault(_WATCHDOG)
        else:
            c.syncs_rx += 1
            node.sync_missing = 0
            if int(sync.flags) & _MASTER_FAULT and fw.state == DriveState.ENABLED:
                c.master_fault_offs += 1
                fw.torque_off_now(0.0)

    # ------------------------------------------------------------------ real-time API
    # (firmware_sim/group_emulator.py paces these on the wall clock; frames go to the sink)
    def advance_to(self, now_s: float) -> None:
        """Deliver the frames that arrived before ``now_s`` (control time, within the current
        period), send what the drives released by then."""
        nb = self.next_boundary_s
        self._deliver(min(now_s, nb))
        self._flush(min(now_s, nb) + 1e-12)

    def close_windows(self) -> None:
        """The setpoint window of the period closes on every node (a later one is late)."""
        for node in self._nodes:
            node.firmware.close_window()

    def end_period(self, *, drive_stalled: bool = False) -> None:
        """Process the next boundary on every node and send its frames (the GroupSync first).

        ``drive_stalled``: the emulator itself was late (the host's budget was cut), so a
        miss at this boundary is not the host's (``drivers/PROTOCOL.md``, "Miss attribution").
        """
        self._boundary(drive_stalled)
        self._flush(self._period_start_s + 1e-12)

    def next_event_s(self) -> float | None:
        """Control time of the earliest frame still waiting (an injected latency), or None."""
        times = [node.rx[0][0] for node in self._nodes if node.rx]
        if self._tx:
            times.append(self._tx[0][0])
        return min(times) if times else None

    # ------------------------------------------------------------------ lockstep API
    def poll(self) -> None:
        """Deliver every frame waiting for the drives, answer commands; no time passes."""
        nb = self.next_boundary_s
        self._deliver(nb)
        self._flush(nb)

    def service(self) -> None:
        """:meth:`poll`, then end the period: one boundary for every node, its frames sent."""
        self.poll()
        self._boundary()
        self._flush(self.next_boundary_s)


class GroupHostBus(can.BusABC):
    """The host's view of one node of a :class:`GroupLockstep` (see the module docstring)."""

    def __init__(self, group: GroupLockstep, node_id: int) -> None:
        self._group = group
        self._queue = group._nodes[group._by_id[node_id]].host_queue
        self.node_id = node_id
        self.channel_info = f"group lockstep, node {node_id}"
        super().__init__(channel="group-lockstep")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put a frame on the group's bus (every node's acceptance filter sees it)."""
        self._group.host_send(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame of this node: queued, or after the group delivered what waits for
        the drives (no time passes), or, with a timeout > 0, after as many more periods
        (:meth:`GroupLockstep.service`) as the timeout covers in simulated time (None: until
        a frame comes). No wall-clock wait."""
        queue = self._queue
        if queue:
            return queue.popleft()
        group = self._group
        group.poll()
        if queue:
            return queue.popleft()
        if timeout is not None and not timeout > 0.0:
            return None
        periods = -1 if timeout is None else max(1, math.ceil(timeout / group.period_s))
        while periods != 0:
            group.service()
            if queue:
                return queue.popleft()
            periods -= 1
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True
