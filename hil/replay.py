"""Replay a recorded CAN trace through the controller offline, as a regression test of the law.

``hil run --log-can FILE`` records every frame the host received and sent, in the order the
host consumed and sent them (:class:`drivers.trace.TracingBus` queues a frame when the client
receives it). Given the same configuration, :func:`replay` feeds the drive's frames of that
trace, from the acknowledgement of ENABLE on, to a fresh :class:`drivers.client.DriveClient`
and the real :class:`hil.loop.ControlLoop` (simulated time: no clock decides anything), and
compares every Setpoint the loop sends with the recorded one, byte for byte (torques in whole
mN·m, sequence number and CRC). The control law is deterministic given its measurements, so
a field run or a real-time run over any transport replays identically, whatever its timing
was; a change of the law, its design or its numerics shows as the first period that differs.

The reference must be the one the run used: replay with the run's own ``--duration`` (none:
the configured ``sim.duration_s``, held after its end, as ``hil run`` without ``--duration``).
Setpoints a ``hold`` overrun policy withheld are not in the trace; such a run does not replay.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from drivers.client import DriveClient
from drivers.errors import FrameError
from drivers.protocol import Function, Opcode, Setpoint, Status, decode, split_id
from hil.config import RunConfig
from hil.errors import ConfigError
from hil.loop import ControlLoop, LoopOptions
from hil.runner import build_controller

__all__ = ["ReplayResult", "read_trace", "replay"]

#: Functions the drive sends (the host receives); the others the host sends.
_FROM_DRIVE = frozenset({Function.FEEDBACK, Function.STATUS, Function.HEARTBEAT_DRIVE,
                         Function.MISS_REPORT})
_SETPOINTS = frozenset({Function.SETPOINT, Function.SETPOINT_FD})


@dataclass
class ReplayResult:
    """The comparison of the computed Setpoints with the recorded ones."""

    identical: bool
    #: Setpoints compared (the shorter of the recorded and the computed sequences).
    periods: int
    recorded_setpoints: int
    computed_setpoints: int
    #: The first period whose Setpoint differs: its index and both Setpoints (torques in mN·m,
    #: frame bytes in hex), or None.
    first_difference: dict[str, Any] | None = None
    stop_reason: str = ""
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "identical": self.identical,
            "periods": self.periods,
            "recorded_setpoints": self.recorded_setpoints,
            "computed_setpoints": self.computed_setpoints,
            "first_difference": self.first_difference,
            "stop_reason": self.stop_reason,
            "notes": self.notes,
        }


def read_trace(path: str | Path) -> list[can.Message]:
    """Every frame of a python-can trace (``.blf``, ``.asc``, ``.log``...), in file order.

    Raises
    ------
    ConfigError
        The file is missing or not a trace python-can reads.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"trace: {p} does not exist")
    try:
        return list(can.LogReader(str(p)))
    except (ValueError, OSError, can.CanError) as err:
        raise ConfigError(f"trace: cannot read {p}: {err}") from err


class _ReplayBus(can.BusABC):
    """Hands out the recorded drive frames in order; keeps what the host sends."""

    def __init__(self, frames: Iterable[can.Message]) -> None:
        self._frames = iter(frames)
        self.sent: list[can.Message] = []
        super().__init__(channel="replay")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return next(self._frames, None), False


def _split(frames: Sequence[can.Message], node_id: int
           ) -> tuple[list[can.Message], list[can.Message]]:
    """(drive frames from the loop's start on, recorded Setpoints) of ``node_id``."""
    first_setpoint = next((k for k, f in enumerate(frames)
                           if split_id(f.arbitration_id) in {(s, node_id) for s in _SETPOINTS}),
                          None)
    if first_setpoint is None:
        return [], []
    start = 0
    for k in range(first_setpoint):  # the loop starts after the drive acknowledged ENABLE
        function, node = split_id(frames[k].arbitration_id)
        if function == Function.STATUS and node == node_id:
            try:
                msg = decode(frames[k])[1]
            except FrameError:
                continue
            if isinstance(msg, Status) and msg.reply_opcode == Opcode.ENABLE:
                start = k + 1
    drive: list[can.Message] = []
    setpoints: list[can.Message] = []
    for f in frames[start:]:
        function, node = split_id(f.arbitration_id)
        if function in _FROM_DRIVE:
            drive.append(f)
        elif function in _SETPOINTS and node == node_id:
            setpoints.append(f)
    return drive, setpoints


def _describe(frame: can.Message) -> dict[str, Any]:
    try:
        msg = decode(frame)[1]
        torques = list(msg.torques_mnm) if isinstance(msg, Setpoint) else None
        seq = msg.seq if isinstance(msg, Setpoint) else None
    except FrameError:
        torques, seq = None, None
    return {"seq": seq, "torques_mnm": torques, "data": bytes(frame.data).hex()}


def replay(frames: Sequence[can.Message], cfg: RunConfig) -> ReplayResult:
    """Feed the drive's frames of a trace through the controller of ``cfg`` and compare.

    Parameters
    ----------
    frames : sequence of can.Message
        The trace (:func:`read_trace`), host and drive frames in recorded order.
    cfg : RunConfig
        The run's configuration, with the run's duration (see the module docstring).
    """
    node_id = cfg.bus.node_id
    drive, recorded = _split(frames, node_id)
    notes: list[str] = []
    if not recorded:
        raise ConfigError(f"trace: no Setpoint of node {node_id} (is it a `hil run --log-can` "
                          "trace of this node?)")
    bus = _ReplayBus(drive)
    client = DriveClient(bus, node_id=node_id, reject_limit=None)
    ctrl = build_controller(cfg, cfg.num_periods)
    options = LoopOptions(
        period_s=cfg.control.period_s,
        num_periods=len(recorded),
        torque_limit_nm=cfg.drive.torque_limit_nm,
        simulated_time=True,
        feedback_timeout_s=0.0,
    )
    try:
        result = ControlLoop(client, ctrl, options).run()
    finally:
        bus.shutdown()
    computed = [f for f in bus.sent if split_id(f.arbitration_id)[0] in _SETPOINTS]
    periods = min(len(computed), len(recorded))
    first: dict[str, Any] | None = None
    for k in range(periods):
        a, b = recorded[k], computed[k]
        if a.arbitration_id != b.arbitration_id or bytes(a.data) != bytes(b.data):
            first = {"period": k, "recorded": _describe(a), "computed": _describe(b)}
            break
    if first is None and len(computed) != len(recorded):
        notes.append(f"the replay sent {len(computed)} Setpoints, the trace has "
                     f"{len(recorded)} ({result.stop_reason}: {result.message})")
        first = {"period": periods,
                 "recorded": _describe(recorded[periods]) if periods < len(recorded) else None,
                 "computed": _describe(computed[periods]) if periods < len(computed) else None}
    return ReplayResult(
        identical=first is None,
        periods=periods,
        recorded_setpoints=len(recorded),
        computed_setpoints=len(computed),
        first_difference=first,
        stop_reason=str(result.stop_reason),
        notes=notes,
    )
