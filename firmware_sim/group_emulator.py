"""N drive nodes on one bus in real time: the group emulator as its own process (issue 19).

``python -m firmware_sim.group_emulator`` serves the nodes of a :class:`~firmware_sim.group.
GroupLockstep` (the group's logic: the time master's GroupSync, the followers latching at it,
GroupTorqueOff, a shared arm advanced once per period) on a python-can bus, with the period
boundaries on the wall clock instead of the host's calls (:class:`GroupRealtime`)::

    python -m firmware_sim.group_emulator --transport socketcand \\
        --node-args "--node 1 --period-s 0.002 --n 2 --preset DMB1045" \\
        --node-args "--node 2 --period-s 0.002 --n 2 --preset DMB1045"
    ENDPOINT socketcand 127.0.0.1 40123 vcan0

Each ``--node-args`` takes the options of ``python -m firmware_sim`` for one node
(:func:`firmware_sim.cli.add_arguments`: node id, T, n, limits, plant, noise, fault injection);
its bus, pacing and process options are the group's (``--transport``, ``--port``...). With
``--arm PRESET --arm-nodes A,B`` the nodes A and B are joints 1 and 2 of one coupled arm
(``firmware_sim/arm.py``; joint j's encoder noise and seed are its node's). The lowest node id
is the time master. As for one node: the first line names the endpoint; SIGINT/SIGTERM or
``--duration`` stop it with torque off on every node and a last Status each, then ``COUNTERS
{json}`` with every node's counters, exit 0; exit 2 on bad options.

Real-time pacing (:meth:`GroupRealtime.run`): the boundaries at ``t0 + iT`` on
``time.perf_counter`` (frames read in between are stamped with their read time mapped to
control time), the setpoint window closing ``guard_s`` before each boundary on every node. A
miss at a boundary whose previous Feedbacks left so late that the host's budget (T - guard from
their departure) was cut by more than ``stall_s`` is the emulator's (``drive_stalled``), as in
:class:`firmware_sim.emulator.Emulator`; unlike it, the window is never held open for the host.
With ``slip_after_s`` a stall of this process longer than that shifts the schedule instead of
processing the overdue boundaries back to back.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import NoReturn

import can

from drivers.errors import HilError, ParameterError
from drivers.protocol import DriveState, Status, encode
from firmware_sim.arm import ARM_PRESETS, ArmPlant
from firmware_sim.cli import add_arguments, firmware_from_args, open_endpoints, serve_drive
from firmware_sim.emulator import realtime_thread
from firmware_sim.faults import FaultInjector
from firmware_sim.firmware import DriveFirmware
from firmware_sim.group import GroupLockstep, SharedArm

__all__ = ["GroupRealtime", "GroupRealtimeCounters", "build_group", "main"]

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_CONFIG = 2


@dataclass
class GroupRealtimeCounters:
    """What the real-time pacing counted (the group and the firmware count the rest)."""

    rx_frames: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    late_wakeups: int = 0
    """Boundaries processed more than one period after their nominal instant."""
    max_lateness_s: float = 0.0
    stalled_boundaries: int = 0
    """Boundaries whose miss (if any) was the emulator's: the host's budget was cut."""
    slips: int = 0
    slipped_s: float = 0.0
    realtime_priority: int = 0
    """The SCHED_FIFO priority the pacing thread got (0: normal scheduling)."""

    def as_dict(self) -> dict[str, float]:
        """All counters by name."""
        return asdict(self)


class GroupRealtime:
    """A :class:`GroupLockstep`'s nodes on ``bus``, paced by the wall clock (module docstring).

    Parameters
    ----------
    bus : can.BusABC
        The drives' side of the bus (a socketcand hub's local bus, a real interface).
    firmwares : sequence of DriveFirmware
        The nodes, as for :class:`GroupLockstep`.
    guard_s : float, optional
        The setpoint window closes this long before each boundary (default T/10).
    stall_s : float
        A Feedback that left this much later than its boundary cut the host's budget.
    spin_s : float
        Sleep (in the bus' receive) until this long before each boundary, then poll: a
        drive's timer interrupt is on time, a sleeping process wakes late by the scheduler's
        latency (as :class:`firmware_sim.emulator.Emulator`'s ``spin_s``).
    slip_after_s : float, optional
        Shift the schedule past a stall of this process longer than this (default: strict).
    realtime_priority : int, optional
        Run the pacing thread under SCHED_FIFO at this priority when the system permits it,
        as a drive's control loop comes first (``counters.realtime_priority`` says).
    clock : callable
        Wall clock, s (injectable).
    """

    def __init__(self, bus: can.BusABC, firmwares: Sequence[DriveFirmware], *,
                 guard_s: float | None = None, stall_s: float = 200e-6,
                 spin_s: float = 200e-6, slip_after_s: float | None = None,
                 realtime_priority: int | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.bus = bus
        self.counters = GroupRealtimeCounters()
        self.group = GroupLockstep(firmwares, sink=self._send)
        period = self.group.period_s
        self.guard_s = 0.1 * period if guard_s is None else float(guard_s)
        if not 0.0 <= self.guard_s < period:
            raise ParameterError(f"guard_s must be in [0, T), got {guard_s}")
        self.stall_s = float(stall_s)
        self.spin_s = float(spin_s)
        self.slip_after_s = slip_after_s
        self.realtime_priority = realtime_priority
        self.clock = clock

    def _send(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame)
        except (can.CanError, OSError):
            self.counters.tx_errors += 1
            return
        self.counters.tx_frames += 1

    def run(self, *, duration_s: float | None = None,
            stop: threading.Event | None = None) -> None:
        """Serve the nodes until ``stop`` or ``duration_s`` of control time; always ends with
        :meth:`torque_off`."""
        stop = stop if stop is not None else threading.Event()
        with realtime_thread(self.realtime_priority or None) as granted:
            if granted:
                self.counters.realtime_priority = granted
            try:
                self._loop(duration_s, stop)
            finally:
                self.torque_off()

    def _loop(self, duration_s: float | None, stop: threading.Event) -> None:
        group, bus, clock, c = self.group, self.bus, self.clock, self.counters
        period, guard, tol = group.period_s, self.guard_s, self.stall_s
        wall0 = clock()
        sim0 = group.next_boundary_s
        budget = period - guard
        fb_sent: float | None = None  # when the last boundary's frames left (wall clock)
        while not stop.is_set():
            nb_sim = group.next_boundary_s
            if duration_s is not None and nb_sim > duration_s + 1e-12:
                return
            nb_wall = wall0 + (nb_sim - sim0)
            close_wall = nb_wall - guard
            closed = False
            while True:
                now = clock()
                if not closed and now >= close_wall:
                    group.advance_to(nb_sim - guard)
                    group.close_windows()
                    closed = True
                group.advance_to(sim0 + (now - wall0))
                if now >= nb_wall or stop.is_set():
                    break
                target = nb_wall if closed else close_wall
                pending = group.next_event_s()
                if pending is not None:
                    target = min(target, wall0 + (pending - sim0))
                wait = target - now - (self.spin_s if target == nb_wall else 0.0)
                frame = bus.recv(wait if wait > 0.0 else 0.0)
                if frame is None:
                    continue
                at = clock()
                frames = [frame]
                while len(frames) < 32:  # what is queued now contends: lowest id first
                    more = bus.recv(0.0)
                    if more is None:
                        break
                    frames.append(more)
                frames.sort(key=lambda f: f.arbitration_id)
                c.rx_frames += len(frames)
                # Read before the window closed: in time, whatever this process' lateness.
                at_sim = sim0 + (at - wall0)
                if not closed:
                    at_sim = min(at_sim, nb_sim - guard - 1e-9)
                for f in frames:
                    group.host_send(f, at_sim)
            if stop.is_set():
                return  # stopping is not a deadline: no boundary, no miss
            lateness = clock() - nb_wall
            if lateness > c.max_lateness_s:
                c.max_lateness_s = lateness
            if lateness > period:
                c.late_wakeups += 1
            # The host's budget ran from when the Feedbacks it answers left.
            stalled = fb_sent is not None and fb_sent + budget > close_wall + tol
            if stalled:
                c.stalled_boundaries += 1
            group.end_period(drive_stalled=stalled)
            fb_sent = clock()
            if self.slip_after_s is not None and lateness > self.slip_after_s:
                wall0 += lateness
                c.slips += 1
                c.slipped_s += lateness

    def torque_off(self) -> None:
        """Remove torque on every node (DISABLED unless faulted), a Status frame each."""
        for fw in self.group.firmwares:
            if fw.state == DriveState.ENABLED:
                fw.power_down()
            self._send(encode(Status(
                state=fw.state, fault_code=fw.fault_code, reply_opcode=0, token=0, result=0,
                total_misses=min(fw.counters.misses, 0xFFFF)), fw.node_id))

    def report(self) -> dict[str, object]:
        """Every node's counters and end state, the group's and the pacing's counters."""
        group = self.group
        nodes = {}
        for fw in group.firmwares:
            faults = fw.faults
            nodes[str(fw.node_id)] = {
                "firmware": fw.counters.as_dict(),
                "group": group.node_counters(fw.node_id).as_dict(),
                "faults": faults.counters.as_dict() if isinstance(faults, FaultInjector) else {},
                "state": int(fw.state),
                "fault_code": int(fw.fault_code),
                "periods": fw.period_index + 1,
                "encoder_counts": int(fw.plant.encoder_counts()),
            }
        return {"nodes": nodes, "group": group.counters.as_dict(),
                "emulator": self.counters.as_dict(), "master_node": group.master_node}


class _NodeParser(argparse.ArgumentParser):
    """One node's options: an error is a one-line :class:`ParameterError`, not an exit."""

    def error(self, message: str) -> NoReturn:
        raise ParameterError(message)


def _node_parser() -> argparse.ArgumentParser:
    parser = _NodeParser(prog="--node-args", add_help=False, exit_on_error=False)
    add_arguments(parser)
    return parser


def build_group(node_args: Sequence[str], *, arm: str | None = None,
                arm_nodes: tuple[int, int] | None = None, arm_friction: bool = True,
                arm_current_lag: bool = True, arm_substeps: int = 4) -> list[DriveFirmware]:
    """The nodes' firmware from one ``python -m firmware_sim`` option string per node.

    Raises
    ------
    ParameterError
        Bad options (one line naming the node).
    """
    parser = _node_parser()
    parsed: list[argparse.Namespace] = []
    for text in node_args:
        try:
            parsed.append(parser.parse_args(shlex.split(text)))
        except (argparse.ArgumentError, ValueError) as err:
            raise ParameterError(f"--node-args {text!r}: {err}") from None
    ids = [a.node for a in parsed]
    if not parsed or len(set(ids)) != len(ids):
        raise ParameterError(f"one --node-args per node, distinct node ids, got {ids}")
    joints: dict[int, tuple[SharedArm, int]] = {}
    if arm is not None:
        if arm not in ARM_PRESETS:
            raise ParameterError(f"--arm: unknown preset {arm!r} (known: "
                                 f"{', '.join(ARM_PRESETS)})")
        if arm_nodes is None or len(set(arm_nodes)) != 2 or not set(arm_nodes) <= set(ids):
            raise ParameterError(f"--arm-nodes: two distinct nodes of the group, got {arm_nodes}")
        a1, a2 = (parsed[ids.index(n)] for n in arm_nodes)
        shared = SharedArm(ArmPlant(
            ARM_PRESETS[arm], period_s=a1.period_s, n=a1.n, substeps=arm_substeps,
            friction=arm_friction, current_lag=arm_current_lag,
            noise_counts_std=(a1.encoder_noise_counts, a2.encoder_noise_counts),
            seeds=(a1.seed, a2.seed)))
        joints = {arm_nodes[0]: (shared, 0), arm_nodes[1]: (shared, 1)}
    firmwares = []
    for args in parsed:
        joint = joints.get(args.node)
        try:
            fw = firmware_from_args(
                args, plant=None if joint is None else joint[0].joint(joint[1]))
        except (ValueError, HilError) as err:
            raise ParameterError(f"node {args.node}: {err}") from None
        fw.plant_factory = None  # one period grid for the group: another T is refused
        firmwares.append(fw)
    return firmwares


def _nodes_list(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NODE1,NODE2, got {text!r}") from None
    return a, b


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m firmware_sim.group_emulator",
                                     description=(__doc__ or "").splitlines()[0])
    bus = parser.add_argument_group("bus")
    bus.add_argument("--transport", "-i", default="socketcand", metavar="KIND",
                     help="socketcand (TCP hub on 127.0.0.1, default), virtual, pty, or any "
                          "python-can interface name")
    bus.add_argument("--channel", "-c", default=None, help="channel (socketcand: vcan0)")
    bus.add_argument("--bitrate", "-b", type=int, default=None, metavar="BIT_S")
    bus.add_argument("--port", type=int, default=0, help="socketcand TCP port (default: any)")
    g = parser.add_argument_group("group")
    g.add_argument("--node-args", action="append", default=[], metavar="OPTIONS",
                   help="one node's `python -m firmware_sim` options (repeat per node)")
    g.add_argument("--arm", default=None, metavar="PRESET",
                   help=f"two nodes are the joints of one coupled arm ({', '.join(ARM_PRESETS)})")
    g.add_argument("--arm-nodes", type=_nodes_list, default=None, metavar="NODE1,NODE2",
                   help="the nodes of joint 1 and joint 2")
    g.add_argument("--arm-no-friction", action="store_true")
    g.add_argument("--arm-no-current-lag", action="store_true")
    g.add_argument("--arm-substeps", type=int, default=4, help="RK4 steps per T/n")
    g.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this much control time, s (default: until a signal)")
    g.add_argument("--guard-s", type=float, default=None, metavar="S",
                   help="the setpoint window closes this long before the boundary (T/10)")
    g.add_argument("--slip-after-s", type=float, default=None, metavar="S",
                   help="shift the schedule past a stall of this process longer than this")
    g.add_argument("--rt-priority", type=int, default=20, metavar="PRIO",
                   help="SCHED_FIFO priority of the drives' loop when the system allows it "
                        "(the hub's thread one below; 0: normal scheduling; default 20)")
    g.add_argument("--no-gc-freeze", action="store_true")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_CONFIG
    try:
        firmwares = build_group(
            args.node_args, arm=args.arm, arm_nodes=args.arm_nodes,
            arm_friction=not args.arm_no_friction, arm_current_lag=not args.arm_no_current_lag,
            arm_substeps=args.arm_substeps)
    except ParameterError as err:
        print(f"group_emulator: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    args.monitor = False
    opened = open_endpoints(args, "group_emulator")
    if opened is None:
        return EXIT_FAULT
    can_bus, endpoint, _, extra = opened
    try:
        emulator = GroupRealtime(can_bus, firmwares, guard_s=args.guard_s,
                                 slip_after_s=args.slip_after_s,
                                 realtime_priority=args.rt_priority or None)
    except ParameterError as err:
        print(f"group_emulator: error: {err}", file=sys.stderr)
        can_bus.shutdown()
        for obj in extra:
            obj.close()
        return EXIT_CONFIG
    print(f"ENDPOINT {endpoint.text()}", flush=True)
    try:
        code = serve_drive("group_emulator", emulator.run, duration_s=args.duration,
                           gc_freeze=not args.no_gc_freeze)
    finally:
        try:
            can_bus.shutdown()
        finally:
            for obj in extra:
                with contextlib.suppress(OSError):
                    obj.close()
        print(f"COUNTERS {json.dumps(emulator.report(), sort_keys=True)}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
