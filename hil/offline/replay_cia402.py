"""``hil replay`` of a CiA 402 trace: the recorded conversation through the real client and loop.

A CiA 402 run (``[drive] protocol = "cia402"``, drivers/CIA402.md) is a conversation the host
leads: it sends the SDO requests of the bring-up, the NMT commands, and every SYNC; the drive
answers (SDO responses, the TPDO after every n-th SYNC, heartbeats, EMCY). The replay gives a
fresh :class:`drivers.cia402.Cia402Client` (built by :func:`hil.realtime.drives.open_client`,
brought
up by :func:`hil.realtime.runner.prepare_drive`, run by :class:`hil.realtime.loop.ControlLoop`, as
``hil run``
does) a link that stands in for the drive: each time the client sends one of those leading
frames (an *anchor*: SDO request, NMT, SYNC), the link checks it against the next recorded
anchor and hands the client the drive's frames recorded after it, up to the next anchor. So
the client sees what it saw in the run, in the same order, on simulated time (the link is its
:class:`~drivers.cia402.clock.HostClock`; no wait depends on the wall clock, a missing reply is
a timeout at once). Every RPDO the client sends (target torque 0x6071, per mille of 0x6076) is
compared byte for byte with the recorded one, in order.

Within a SYNC's window the order the client sees matters (an EMCY before or after the TPDO
it waits for): frames recorded at the SYNC's own instant are handed over with it (a lockstep
drive answers inside the send), the later ones one by one while the client waits
(:meth:`ReplayLink.run_until`), up to the next anchor; a wait that reaches it is a timeout.

SDO responses are handed over with the request they answer, paired in order: a real-time
trace (``hil run --log-can``) may hold a response just before its request, which the tracer
logs once its send has returned while canopen's notifier thread already received the answer.
(An SDO request the drive never answered, retried in the run, shifts that pairing: the replay
then leaves the recorded conversation at the retry.)

An anchor that differs from the recorded one (another SDO request, a SYNC where the run sent
an SDO) means the replay left the recorded conversation: it is the first difference, and the
link delivers nothing more (the client times out and the loop stops). The host's heartbeat
(canopen's producer) is not replayed: it carries no decision of the law.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import can
import canopen

from drivers.cia402.client import Cia402Client
from drivers.errors import HilError
from hil.config.run import RunConfig, cia402_node
from hil.errors import ConfigError
from hil.offline.replay_result import (
    PROGRESS_EVERY,
    Progress,
    ReplayResult,
    RunScan,
    check_configuration,
    truncation,
)
from hil.realtime.drives import open_client
from hil.realtime.live import LiveControl, live_parameters
from hil.realtime.loop import ControlLoop, LoopOptions
from hil.realtime.runner import build_controller, prepare_drive

__all__ = ["replay_cia402", "scan_cia402"]

_NMT, _SYNC = 0x000, 0x080
_SDO_TX, _SDO_RX = 0x600, 0x580  # host -> drive requests, drive -> host responses
_CONTROLWORD = 0x6040
_RATED_TORQUE, _MAX_TORQUE, _CYCLE_US, _WATCHDOG = 0x6076, 0x6072, 0x1006, 0x2000
_RPDO1_COMM, _TPDO1_COMM = 0x1400, 0x1800


def _sdo(data: bytes) -> tuple[int, int, int, int] | None:
    """(command specifier, index, subindex, value) of an expedited SDO frame, else None."""
    if len(data) < 8:
        return None
    cmd = data[0]
    if not cmd & 0x02:  # not expedited
        return None
    unused = (cmd >> 2) & 3 if cmd & 0x01 else 0
    value = int.from_bytes(data[4:8 - unused], "little")
    return cmd >> 5, data[1] | data[2] << 8, data[3], value


def scan_cia402(frames: Iterable[can.Message], node_id: int) -> tuple[RunScan, int]:
    """One pass: the counts, the configuration the host wrote, the run's end; and the RPDO's
    COB-ID (0x1400 sub 1 as written, default 0x200 + node)."""
    scan = RunScan()
    written: dict[tuple[int, int], int] = {}
    rated = 1000
    cycle_us = 0
    rpdo_cob, tpdo_cob = 0x200 + node_id, 0x180 + node_id
    for f in frames:
        cob = f.arbitration_id
        data = bytes(f.data)
        if cob == _SYNC:
            scan.syncs += 1
            scan.ended = False
        elif cob == tpdo_cob and scan.syncs:
            scan.periods += 1
        elif cob == rpdo_cob:
            scan.recorded += 1
        elif cob == _NMT and scan.syncs:
            scan.ended = True
        elif cob in (_SDO_TX + node_id, _SDO_RX + node_id):
            sdo = _sdo(data)
            if sdo is None:
                continue
            cs, index, sub, value = sdo
            if cob == _SDO_TX + node_id and cs == 1:  # download request (a write)
                if scan.syncs:
                    scan.ended = scan.ended or index == _CONTROLWORD
                    continue
                written[(index, sub)] = value
                if index == _CYCLE_US and value:
                    cycle_us = value
                elif (index, sub) == (_RPDO1_COMM, 1):
                    rpdo_cob = value & 0x7FF
                elif (index, sub) == (_TPDO1_COMM, 1):
                    tpdo_cob = value & 0x7FF
                elif index == _RATED_TORQUE:
                    rated = value
            elif cob == _SDO_RX + node_id and cs == 2 and index == _RATED_TORQUE:
                rated = value  # upload response: the drive's rated torque, mN·m
    n = written.get((_TPDO1_COMM, 2), 0)  # TPDO1 transmission type: every n-th SYNC
    if n and cycle_us:
        scan.configured["period_us"] = cycle_us * n
        scan.configured["n"] = n
    if (_MAX_TORQUE, 0) in written:
        scan.configured["torque_limit_mnm"] = round(written[(_MAX_TORQUE, 0)] * rated / 1000)
    if n and (_WATCHDOG, 0) in written:
        scan.configured["watchdog_periods"] = written[(_WATCHDOG, 0)] // n
    return scan, rpdo_cob


def _target(data: bytes) -> int | None:
    return int.from_bytes(data[:2], "little", signed=True) if len(data) >= 2 else None


class _NoTask:
    """canopen's periodic task interface for the host heartbeat, which is not replayed."""

    def stop(self) -> None:
        pass

    def update(self, data: bytes) -> None:
        pass


class _Network(canopen.Network):
    def send_periodic(self, can_id: int, data: bytes, period: float,  # type: ignore[override]
                      remote: bool = False) -> _NoTask:
        return _NoTask()


class _Bus(can.BusABC):
    def __init__(self, send: Callable[[can.Message], None]) -> None:
        self._on_send = send
        super().__init__(channel="replay-cia402")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._on_send(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


class ReplayLink:
    """The recorded drive behind a :class:`Cia402Client` (see the module docstring)."""

    simulated = True

    def __init__(self, frames: Iterable[can.Message], node_id: int, rpdo_cob: int, n: int,
                 progress: Progress | None = None, total: int = 0) -> None:
        self._frames: Iterator[can.Message] = iter(frames)
        self._progress = progress
        self._total = total
        self._ahead: deque[can.Message] = deque()
        self._anchors = frozenset({_NMT, _SYNC, _SDO_TX + node_id})
        self._sdo_request = _SDO_TX + node_id
        self._sdo_reply = _SDO_RX + node_id
        self._replies: deque[can.Message] = deque()  # recorded SDO responses not handed over
        self._rpdo_cob = rpdo_cob
        self._n = max(1, n)
        self._now = 0.0
        self._recorded: deque[bytes] = deque()
        self._computed: deque[bytes] = deque()
        self.recorded = 0
        self.computed = 0
        self.compared = 0
        self.first_difference: dict[str, Any] | None = None
        self.left = False  # the replay left the recorded conversation
        self.host_network = _Network(_Bus(self._sent))

    # ------------------------------------------------------------------ HostClock
    def now(self) -> float:
        """Simulated time, s."""
        return self._now

    def sleep_until(self, t_s: float) -> None:
        """Jump to ``t_s``."""
        self._now = max(self._now, t_s)

    def run_until(self, predicate: Callable[[], bool], timeout_s: float,
                  cond: Any = None) -> bool:
        """Hand over the recorded frames one by one until ``predicate()``, at most up to the
        next anchor (the host acts next: nothing more can come). False: a timeout."""
        while not predicate():
            if self.left or not self._deliver_one():
                return predicate()
        return True

    # ------------------------------------------------------------------ the trace
    def _peek(self) -> can.Message | None:
        if not self._ahead:
            f = next(self._frames, None)
            if f is None:
                return None
            self._ahead.append(f)
        return self._ahead[0]

    def _deliver_one(self, until_s: float | None = None) -> bool:
        """Hand over the next recorded frame if it comes before the next anchor (and, with
        ``until_s``, at or before that time); recorded RPDOs are queued. False if none."""
        f = self._peek()
        if f is None or f.arbitration_id in self._anchors or (
                until_s is not None and f.timestamp > until_s):
            return False
        self._ahead.popleft()
        cob = f.arbitration_id
        if cob == self._rpdo_cob:
            self._recorded.append(bytes(f.data))
            self.recorded += 1
            self._compare()
        elif cob == self._sdo_reply:
            self._replies.append(f)  # handed over with the request it answers (_sent)
        elif not (f.is_error_frame or f.is_remote_frame):
            self._notify(f)
        return True

    def _notify(self, f: can.Message) -> None:
        self.host_network.notify(f.arbitration_id, bytearray(f.data), self._now)

    def _deliver_until_anchor(self) -> None:
        while self._deliver_one():
            pass

    def _sent(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        data = bytes(msg.data)
        if cob == self._rpdo_cob:
            self._computed.append(data)
            self.computed += 1
            self._compare()
            return
        if cob not in self._anchors or self.left:
            return  # the host's heartbeat; or nothing more to hand over
        self._deliver_until_anchor()
        recorded = self._peek()
        if recorded is None:
            return  # past the trace's end (its torque-off, when the trace lacks it)
        self._ahead.popleft()
        if recorded.arbitration_id != cob or bytes(recorded.data) != data:
            self.left = True
            if self.first_difference is None:
                self.first_difference = {
                    "period": self.computed // self._n,
                    "recorded": {"frame": f"0x{recorded.arbitration_id:03X}",
                                 "data": bytes(recorded.data).hex()},
                    "computed": {"frame": f"0x{cob:03X}", "data": data.hex()},
                    "what": "the replay left the recorded conversation (another frame than "
                            "the run sent at this point)"}
            return
        if cob == _SYNC:
            # What came at the same instant (a lockstep drive answers inside the send); the
            # rest as the client waits for it (run_until), in the recorded order: a frame the
            # run got only while waiting (an EMCY after a lost TPDO) comes in that wait too.
            while self._deliver_one(recorded.timestamp):
                pass
        else:
            # Everything up to the host's next anchor, now (the reply to an SDO request is read
            # from canopen's queue, not awaited through run_until)
            self._deliver_until_anchor()
            if cob == self._sdo_request and self._replies:
                # SDO responses pair with the requests in order: a trace recorded by
                # drivers.trace.TracingBus while canopen's notifier thread received may hold a
                # response just before its request (the request is logged after its send)
                self._notify(self._replies.popleft())

    def _compare(self) -> None:
        while self._recorded and self._computed:
            rec, com = self._recorded.popleft(), self._computed.popleft()
            k = self.compared
            self.compared += 1
            if self._progress is not None and not self.compared % (PROGRESS_EVERY * self._n):
                self._progress(self.compared // self._n, self._total)
            if rec != com and self.first_difference is None:
                self.first_difference = {
                    "period": k // self._n,
                    "recorded": {"slot": k % self._n, "target_torque": _target(rec),
                                 "data": rec.hex()},
                    "computed": {"slot": k % self._n, "target_torque": _target(com),
                                 "data": com.hex()}}

    def close(self) -> None:
        """Shut the link's bus down (the host network's)."""
        bus = self.host_network.bus
        if bus is not None:
            bus.shutdown()

    def drain(self) -> None:
        """Read the rest of the trace (the recorded RPDOs are counted, nothing delivered)."""
        while (f := self._peek()) is not None:
            self._ahead.popleft()
            if f.arbitration_id == self._rpdo_cob:
                self._recorded.append(bytes(f.data))
                self.recorded += 1


def replay_cia402(frames: Iterable[can.Message], cfg: RunConfig,
                  changes: Sequence[Mapping[str, Any]] = (),
                  progress: Progress | None = None) -> ReplayResult:
    """:func:`hil.offline.replay.replay` of a CiA 402 trace (see the module docstring)."""
    node_id = cia402_node(cfg)
    scan, rpdo_cob = scan_cia402(frames, node_id)  # reads every file: errors first
    cut = truncation(frames, scan)
    if not scan.recorded or not scan.periods:
        raise ConfigError(f"trace: no RPDO or TPDO of CiA 402 node {node_id} (is it a `hil run "
                          "--log-can` trace of a CiA 402 run of this node?)")
    notes = check_configuration(scan, cfg, "SDO configuration")
    n = cfg.control.n
    link = ReplayLink(frames, node_id, rpdo_cob, n, progress, scan.periods)
    options = LoopOptions(
        period_s=cfg.control.period_s,
        # the periods whose SYNCs the run sent: one more than its TPDOs when the last TPDO
        # never came (the run stopped waiting for it, and so does the replay)
        num_periods=max(scan.periods, -(-scan.syncs // n)),
        torque_limit_nm=cfg.drive.torque_limit_nm,
        simulated_time=True,  # the link's waits are simulated: the timeout is only reported
    )
    stop_reason = ""
    client = open_client(cfg, link)
    assert isinstance(client, Cia402Client)  # [drive] protocol = "cia402"
    try:
        ctrl = build_controller(cfg, cfg.num_periods)
        live = LiveControl({})
        loop = ControlLoop(client, ctrl, options, live=live)
        live.parameters.update(live_parameters(ctrl, loop))
        live.replay_from([dict(c) for c in changes])  # the run's live changes, same periods
        try:
            prepare_drive(client, cfg)
        except HilError as err:
            stop_reason = f"bring-up failed: {err}"
            client.torque_off()
        else:
            result = loop.run()
            stop_reason = str(result.stop_reason)
            if result.message and result.stop_reason.value != "completed":
                notes.append(f"the replayed loop stopped: {result.stop_reason}: "
                             f"{result.message}")
    finally:
        client.close()
        link.close()
    link.drain()
    first = link.first_difference
    # a trace cut short: the replay goes on where the trace ends, or the cut falls inside a
    # period (some of its n RPDOs recorded, the TPDO that makes the replay answer them lost);
    # only what both hold counts
    overshoot = bool(cut) and (link.computed > link.recorded
                               or link.recorded - link.computed < n)
    if first is None and link.computed != link.recorded and not overshoot:
        notes.append(f"the replay sent {link.computed} RPDOs, the trace has {link.recorded}")
        first = {"period": link.compared // n, "recorded": None, "computed": None,
                 "what": f"{link.recorded} RPDOs recorded, {link.computed} computed"}
    return ReplayResult(
        identical=first is None,
        periods=link.compared // n,
        recorded_setpoints=link.recorded // n,
        computed_setpoints=link.computed // n,
        first_difference=first,
        stop_reason=stop_reason,
        notes=notes,
        truncated=cut,
        protocol="cia402",
        recorded_periods=-(-scan.syncs // n),
    )
