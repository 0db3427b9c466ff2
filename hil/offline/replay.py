"""Replay a recorded CAN trace through the controller offline, as a regression test of the law.

``hil run --log-can FILE`` records every frame the host received and sent, in the order the
host consumed and sent them (:class:`drivers.trace.TracingBus` queues a frame when the client
receives it). Given the same configuration, :func:`replay` feeds the drive's frames of that
trace to a fresh client of the configured protocol and the real
:class:`hil.realtime.loop.ControlLoop`
(simulated time: no clock decides anything), and compares what the loop sends with what was
recorded, byte for byte. The control law is deterministic given its measurements, so a field
run or a real-time run over any transport replays identically, whatever its timing was; a
change of the law, its design or its numerics shows as the first period that differs.

- The hil protocol (drivers/PROTOCOL.md): from the drive's acknowledgement of ENABLE on, a
  :class:`drivers.client.DriveClient` gets the recorded Feedback; every Setpoint the loop
  sends is compared with the recorded one (torques in whole mN·m, sequence number and CRC).
- CiA 402 (``[drive] protocol = "cia402"``, drivers/CIA402.md): the whole conversation, the
  bring-up included, through a :class:`drivers.cia402.Cia402Client`
  (:mod:`hil.offline.replay_cia402`);
  every RPDO (target torque 0x6071) it sends is compared with the recorded one; a "Setpoint"
  is then the n RPDOs that play one period.

Before any comparison the trace's configuration (the hil protocol's CONFIGURE Command; CiA
402's SDO writes of 0x1006, the TPDO type, 0x6072 and 0x2000) is checked against CONFIG's:
T, n, torque limit and watchdog must agree, else :class:`~hil.errors.ConfigError` names every
mismatch (``hil replay`` exit 2). ``complete`` in the result says every period of the recorded
run was compared: the trace's files are whole (:mod:`hil.offline.replay_trace`: a ``.blf`` cut
short,
a partial last record) and the run in it ends with the host's torque-off after its last period
(every exit path of ``hil run`` sends one); otherwise ``truncated`` says what is missing and
``hil replay`` exits 1 unless ``--partial``.

The reference must be the one the run used: replay with the run's own ``--duration`` (none:
the configured ``sim.duration_s``, held after its end, as ``hil run`` without ``--duration``).
Setpoints a ``hold`` overrun policy withheld are not in the trace; such a run does not replay.

A trace rotated by ``--log-can-max-mb`` is one run in several files
(:mod:`hil.offline.replay_trace`):
:func:`replay_trace` takes the first part and reads the numbered parts that follow it in order
as one stream of frames. Give the first part: a later part alone replays alone, from a
controller that has not seen the periods before it, so it differs from its first period on.

Memory does not grow with the trace: the frames are read lazily, part by part, and compared
as the loop sends them; only the scan of the trace (counts, configuration, its end) costs a
first pass over the files.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Generator, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import can

from drivers.client import DriveClient
from drivers.errors import FrameError
from drivers.protocol import Command, Function, Opcode, Setpoint, Status, decode, split_id
from hil.config.run import RunConfig, protocol_of
from hil.errors import ConfigError
from hil.offline.replay_result import (
    PROGRESS_EVERY,
    Progress,
    ReplayResult,
    RunScan,
    check_configuration,
    truncation,
)
from hil.offline.replay_trace import TraceFrames, iter_trace, part_of, read_trace, trace_parts
from hil.realtime.live import LiveControl, live_parameters, read_changes
from hil.realtime.loop import ControlLoop, LoopOptions
from hil.realtime.runner import build_controller

__all__ = ["iter_trace", "read_trace",
           "replay", "replay_trace", "trace_parts"]

#: Functions the drive sends (the host receives); the others the host sends.
_FROM_DRIVE = frozenset({Function.FEEDBACK, Function.STATUS, Function.HEARTBEAT_DRIVE,
                         Function.MISS_REPORT})
_SETPOINTS = frozenset({Function.SETPOINT, Function.SETPOINT_FD})
_SYNC = 0x080  # CANopen SYNC: a CiA 402 trace








# ---------------------------------------------------------------------- the hil protocol
def _scan_hil(frames: Iterable[can.Message], node_id: int) -> RunScan:
    scan = RunScan()
    span = 0
    last: int | None = None
    for f in frames:
        if f.arbitration_id == _SYNC:
            scan.syncs += 1
        function, node = split_id(f.arbitration_id)
        if node != node_id:
            continue
        if function in _SETPOINTS:
            scan.recorded += 1
            scan.ended = False
            if len(f.data):  # byte 0: the u8 seq of the Feedback it answers
                seq = f.data[0]
                span += 1 if last is None else max(1, (seq - last) % 256)
                last = seq
        elif function == Function.COMMAND:
            try:
                msg = decode(f)[1]
            except FrameError:
                continue
            if not isinstance(msg, Command):
                continue
            if msg.opcode == Opcode.CONFIGURE and not scan.recorded:
                scan.configured = {"period_us": msg.period_us, "n": msg.n,
                                   "torque_limit_mnm": msg.torque_limit_mnm,
                                   "watchdog_periods": msg.watchdog_periods}
            elif msg.opcode == Opcode.TORQUE_OFF and scan.recorded:
                scan.ended = True
    # the drive periods the Setpoints span, by their seq numbers: the recorded Setpoints and
    # the periods whose Feedback the run lost (its loop ran those without a measurement and
    # sent nothing); the replayed loop runs as many
    scan.periods = span
    return scan


def _is_own_setpoint(frame: can.Message, node_id: int) -> bool:
    function, node = split_id(frame.arbitration_id)
    return function in _SETPOINTS and node == node_id


def _from_start(frames: Iterable[can.Message], node_id: int
                ) -> Generator[can.Message, None, None]:
    """The frames from the loop's start on: after the drive's last acknowledgement of ENABLE
    before the first Setpoint of ``node_id`` (the frames before that Setpoint are held)."""
    it = iter(frames)
    prelude: list[can.Message] = []
    for f in it:
        if _is_own_setpoint(f, node_id):
            prelude.append(f)
            break
        prelude.append(f)
    else:
        return
    start = 0
    for k, f in enumerate(prelude):  # the loop starts after the drive acknowledged ENABLE
        function, node = split_id(f.arbitration_id)
        if function == Function.STATUS and node == node_id:
            try:
                msg = decode(f)[1]
            except FrameError:
                continue
            if isinstance(msg, Status) and msg.reply_opcode == Opcode.ENABLE:
                start = k + 1
    yield from prelude[start:]
    yield from it


def _describe(frame: can.Message) -> dict[str, Any]:
    try:
        msg = decode(frame)[1]
        torques = list(msg.torques_mnm) if isinstance(msg, Setpoint) else None
        seq = msg.seq if isinstance(msg, Setpoint) else None
    except FrameError:
        torques, seq = None, None
    return {"seq": seq, "torques_mnm": torques, "data": bytes(frame.data).hex()}


class _ReplayBus(can.BusABC):
    """Hands out the recorded drive frames in order, read ahead only as far as needed, and
    compares each Setpoint the host sends with the next recorded one as it is sent."""

    def __init__(self, frames: Iterable[can.Message], node_id: int,
                 progress: Progress | None = None, total: int = 0) -> None:
        self._frames = _from_start(frames, node_id)
        self._progress = progress
        self._total = total
        self._node_id = node_id
        self._drive: deque[can.Message] = deque()  # read, not yet received by the host
        self._recorded: deque[can.Message] = deque()  # recorded Setpoints not yet compared
        self._last_seq: int | None = None
        self.computed = 0
        self.first_difference: dict[str, Any] | None = None
        #: Jumps in the recorded Setpoints' sequence numbers: (period, from, to) of the first.
        self.seq_jumps = 0
        self.first_jump: tuple[int, int, int] | None = None
        self._recorded_seen = 0
        #: What the host sent past the last recorded Setpoint (the first one), if anything.
        self.first_extra: dict[str, Any] | None = None
        super().__init__(channel="replay")

    def shutdown(self) -> None:
        self._frames.close()  # closes the open trace file if the loop stopped early
        super().shutdown()

    def _pull(self) -> bool:
        """Read one more frame of the trace; False at its end."""
        f = next(self._frames, None)
        if f is None:
            return False
        function, node = split_id(f.arbitration_id)
        if function in _FROM_DRIVE:
            self._drive.append(f)
        elif function in _SETPOINTS and node == self._node_id:
            self._recorded.append(f)
            self._check_seq(f)
        return True

    def _check_seq(self, f: can.Message) -> None:
        seq = f.data[0] if len(f.data) else None  # byte 0 of a Setpoint: its u8 sequence
        if seq is not None and self._last_seq is not None and (seq - self._last_seq) % 256 != 1:
            self.seq_jumps += 1
            if self.first_jump is None:
                self.first_jump = (self._recorded_seen, self._last_seq, seq)
        self._last_seq = seq
        self._recorded_seen += 1

    def next_recorded(self) -> can.Message | None:
        """The next recorded Setpoint not compared yet (read ahead to it), or None."""
        while not self._recorded:
            if not self._pull():
                return None
        return self._recorded[0]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if split_id(msg.arbitration_id)[0] not in _SETPOINTS:
            return
        k = self.computed
        self.computed += 1
        if self._progress is not None and not self.computed % PROGRESS_EVERY:
            self._progress(self.computed, self._total)
        recorded = self.next_recorded()
        if recorded is None:  # more computed than recorded: the caller reports the counts
            if self.first_extra is None:
                self.first_extra = _describe(msg)
            return
        self._recorded.popleft()
        if self.first_difference is None and (
                recorded.arbitration_id != msg.arbitration_id
                or bytes(recorded.data) != bytes(msg.data)):
            self.first_difference = {"period": k, "recorded": _describe(recorded),
                                     "computed": _describe(msg)}

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while not self._drive:
            if not self._pull():
                return None, False
        return self._drive.popleft(), False




def replay(frames: Iterable[can.Message], cfg: RunConfig,
           changes: Sequence[Mapping[str, Any]] = (),
           progress: Progress | None = None) -> ReplayResult:
    """Feed the drive's frames of a trace through the controller of ``cfg`` and compare.

    Parameters
    ----------
    frames : iterable of can.Message
        The trace (:func:`read_trace`), host and drive frames in recorded order; iterated
        twice (a list, or a :class:`~hil.offline.replay_trace.TraceFrames`).
    cfg : RunConfig
        The run's configuration, with the run's duration (see the module docstring).
    changes : sequence of mappings
        The run's live changes (:func:`hil.realtime.live.read_changes`), applied at their periods.
    progress : callable, optional
        ``progress(periods_done, periods)`` every few thousand periods compared.

    Raises
    ------
    ConfigError
        The trace has nothing of the configured node, or its configuration is not CONFIG's.
    """
    if protocol_of(cfg) == "cia402":
        from hil.offline.replay_cia402 import replay_cia402

        result = replay_cia402(frames, cfg, changes, progress)
    else:
        result = _replay_hil(frames, cfg, changes, progress)
    if not result.identical and result.recorded_periods != cfg.num_periods:
        result.notes.append(
            f"the recorded run went through {result.recorded_periods} periods, CONFIG's "
            f"duration gives {cfg.num_periods}: the reference depends on it; if the run had a "
            "--duration, replay with the same one")
    result.complete = (not result.truncated and result.first_difference is None
                       and result.periods == result.recorded_setpoints
                       == result.computed_setpoints)
    return result


def replay_trace(path: str | Path, cfg: RunConfig,
                 progress: Progress | None = None) -> ReplayResult:
    """:func:`replay` of the trace file ``path`` and the parts it rotated into, streamed.

    Raises
    ------
    ConfigError
        A file is missing or unreadable (:func:`trace_parts`), the trace has nothing of the
        configured node, or its configuration is not CONFIG's.
    """
    parts = trace_parts(path)
    result = replay(TraceFrames(parts), cfg, read_changes(path), progress)
    result.trace_files = [str(p) for p in parts]
    note = part_of(parts[0])
    if note is not None:
        result.notes.insert(0, note)
    return result




def _replay_hil(frames: Iterable[can.Message], cfg: RunConfig,
                changes: Sequence[Mapping[str, Any]] = (),
                progress: Progress | None = None) -> ReplayResult:
    node_id = cfg.bus.node_id
    scan = _scan_hil(frames, node_id)  # reads every file: errors first
    cut = truncation(frames, scan)
    if not scan.recorded:
        hint = (" It holds CANopen SYNCs: a CiA 402 trace? Give a CONFIG with [drive] protocol "
                '= "cia402".' if scan.syncs else "")
        raise ConfigError(f"trace: no Setpoint of node {node_id} (is it a `hil run --log-can` "
                          "trace of this node?)" + hint)
    notes = check_configuration(scan, cfg, "CONFIGURE")
    n_recorded = scan.recorded
    bus = _ReplayBus(frames, node_id, progress, n_recorded)
    client = DriveClient(bus, node_id=node_id, reject_limit=None)
    ctrl = build_controller(cfg, cfg.num_periods)
    options = LoopOptions(
        period_s=cfg.control.period_s,
        num_periods=scan.periods,
        torque_limit_nm=cfg.drive.torque_limit_nm,
        simulated_time=True,
        feedback_timeout_s=0.0,
    )
    try:
        live = LiveControl({})
        loop = ControlLoop(client, ctrl, options, live=live)
        live.parameters.update(live_parameters(ctrl, loop))
        live.replay_from([dict(c) for c in changes])  # the run's live changes, same periods
        result = loop.run()
        n_computed = bus.computed
        periods = min(n_computed, n_recorded)
        first = bus.first_difference
        if first is None and n_computed != n_recorded:
            notes.append(f"the replay sent {n_computed} Setpoints, the trace has "
                         f"{n_recorded} ({result.stop_reason}: {result.message})")
            nxt = bus.next_recorded() if periods < n_recorded else None
            first = {"period": periods,
                     "recorded": _describe(nxt) if nxt is not None else None,
                     "computed": bus.first_extra if periods < n_computed else None}
    finally:
        bus.shutdown()
    if bus.first_jump is not None:
        k, a, b = bus.first_jump
        notes.append(f"the recorded Setpoints' sequence jumps {bus.seq_jumps} time(s), first "
                     f"from {a} to {b} at period {k} (Feedback lost in the run, or frames "
                     "missing from the trace)")
    return ReplayResult(
        identical=first is None,
        periods=periods,
        recorded_setpoints=n_recorded,
        computed_setpoints=n_computed,
        first_difference=first,
        stop_reason=str(result.stop_reason),
        notes=notes,
        truncated=cut,
        protocol="hil",
        recorded_periods=scan.periods,
    )
