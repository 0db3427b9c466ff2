"""N axes in real time on one bus (issue 19): the group loop paced by the Feedbacks on the wire.

:func:`run_realtime` runs a multi-axis file against N drives on one python-can bus (a real
bus, or ``firmware_sim/group_emulator.py`` behind its socketcand hub on 127.0.0.1, which
:func:`group_emulator_process` starts): the same :class:`hil.multiaxis.loop.MultiAxisLoop`
as lockstep (the same safety policy, latching rule and seq checks), with

- :class:`GroupBus`: one bus, N per-node views (each node's frames to its own
  :class:`drivers.client.DriveClient`, as a CAN controller's acceptance filter would; the
  GroupSyncs counted, their arrival the period's time base);
- :class:`RealtimePacer`: the drives are the clock (the time master's GroupSync starts each
  period, its seq the period's): a period ends when every axis' Feedback of the period is in,
  or ``budget_s`` (T/2 by default) after the period's GroupSync arrived (after its first
  Feedback when the GroupSync was lost); an axis without its Feedback then runs the period on
  a prediction (the lost-Feedback rule), and a Feedback that comes later is passed over next
  period (counted in ``late_feedback``). A bus silent for ``feedback_timeout_s`` (0.1 s) ends
  the period too, every Feedback missing: a stalled drive is waited for, not counted lost;
  a dead bus is lost after ``max_lost_periods`` such waits;
- the reply latency: the period's last Feedback read -> its last Setpoint sent, a fixed-size
  histogram (:attr:`MultiAxisResult.reply_latency`, p99.9 in the summary);
- per-axis telemetry (:class:`GroupTelemetry`): every axis's servo series under
  ``axes/<name>/`` (:func:`hil.telemetry.paths.axis_path`, the names of ``hil sim --rrd``),
  the group's timing, recorded by a child process as for one axis.

The bring-up is the lockstep one (:func:`hil.multiaxis.loop.bring_up`): every axis
configured before any is enabled. Before anything reaches the wire the bus budget is checked
(:func:`check_group_bus_load`: above 80 % is refused, exit 2).
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import can

from drivers.client import DriveClient
from drivers.errors import HilError, ParameterError
from drivers.protocol import GROUP_FUNCTION, Function, GroupKind
from drivers.units import RAD_PER_COUNT
from hil.multiaxis.config import MultiAxisConfig
from hil.multiaxis.loop import MultiAxisLoop, MultiAxisOptions, MultiAxisResult, bring_up
from hil.realtime.busload import BusLoad, bus_load, check_bus_load
from hil.realtime.demo import EmulatorProcess, emulator_options, endpoint_process
from hil.realtime.runner import build_controller
from hil.realtime.scheduling import StopFlag, current_realtime_priority, gc_frozen, realtime_thread

__all__ = [
    "DEFAULT_BITRATE_BPS",
    "GroupBus",
    "GroupTelemetry",
    "NodeBus",
    "RealtimePacer",
    "check_group_bus_load",
    "check_wire_config",
    "group_bus_load",
    "group_emulator_argv",
    "group_emulator_process",
    "open_group_recorder",
    "percentile_line",
    "run_realtime",
]

#: The bit rate a group's budget is computed at when ``[bus] bitrate`` is not given: classic
#: CAN's top rate, what a servo bus runs at (a slower bus is named in the file).
DEFAULT_BITRATE_BPS = 1_000_000
#: Frames one node's view holds unread (a CAN controller's FIFO); more are dropped, counted.
NODE_QUEUE_FRAMES = 256

_FEEDBACK = int(Function.FEEDBACK)
_SYNC = int(GroupKind.SYNC)


def group_bus_load(cfg: MultiAxisConfig) -> BusLoad:
    """The bus budget of the file's group (its axes, protocol, n, T, ``[bus] bitrate``)."""
    bitrate = cfg.axes[0].run.bus.bitrate or DEFAULT_BITRATE_BPS
    return bus_load(len(cfg.axes), cfg.protocol, cfg.n, cfg.period_s, bitrate)


def check_group_bus_load(cfg: MultiAxisConfig) -> BusLoad:
    """:func:`group_bus_load`, refused above 80 % (a
    :class:`hil.realtime.busload.BusLoadError`, naming the figure); returns it."""
    load = group_bus_load(cfg)
    try:
        check_bus_load(load)
    except ParameterError as err:
        raise type(err)(f"{cfg.source}: {err}") from None
    return load


def check_wire_config(cfg: MultiAxisConfig) -> None:
    """What a group run over the wire (lockstep or real time) cannot do yet, refused before
    anything is started: the CiA 402 group, the host's decoupler (``hil sim``'s)."""
    if cfg.protocol != "hil":
        raise ParameterError(f"{cfg.source}: a multi-axis run over the wire takes the hil "
                             f"protocol only (drive.protocol = {cfg.protocol!r}: the CiA 402 "
                             "group is not built, drivers/CIA402.md)")
    if cfg.group.decoupling != "none":
        raise ParameterError(f"{cfg.source}: group.decoupling = {cfg.group.decoupling!r} is "
                             "applied by `hil sim` only, not over the wire yet")


class NodeBus(can.BusABC):
    """One node's view of a :class:`GroupBus` (what its :class:`DriveClient` reads)."""

    def __init__(self, group: GroupBus, node_id: int) -> None:
        self._group = group
        self._queue = group._queues[node_id]
        self.node_id = node_id
        self.channel_info = f"group bus, node {node_id}"
        super().__init__(channel="group")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Onto the shared bus."""
        self._group.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """This node's next frame, reading the shared bus for it at most ``timeout``."""
        group, queue = self._group, self._queue
        if not queue:
            deadline = None if timeout is None else group.clock() + timeout
            while not queue:
                remaining = None if deadline is None else deadline - group.clock()
                if remaining is not None and remaining <= 0.0:
                    if not group.pump(0.0):
                        return None
                    continue
                group.pump(remaining)
        frame, at = queue.popleft()
        if frame.arbitration_id >> 4 == _FEEDBACK:
            group.taken(at)
        return frame

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """The view only (the shared bus is its opener's to close)."""
        super().shutdown()


class GroupBus:
    """One python-can bus, N per-node views (module docstring).

    Parameters
    ----------
    bus : can.BusABC
        The shared bus (its opener closes it).
    node_ids : sequence of int
        The group's nodes.
    clock : callable
        Monotonic clock, s: the arrival times of the frames.
    """

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int], *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.bus = bus
        self.clock = clock
        self._queues: dict[int, deque[tuple[can.Message, float]]] = {
            n: deque() for n in node_ids}
        self._views = {n: NodeBus(self, n) for n in node_ids}
        self.syncs = 0
        #: (seq, arrival) of the GroupSyncs not yet taken by the pacer (bounded).
        self.sync_queue: deque[tuple[int, float]] = deque(maxlen=NODE_QUEUE_FRAMES)
        self.foreign_frames = 0
        self.overruns = 0
        self._taken_max: float | None = None

    def view(self, node_id: int) -> NodeBus:
        """The bus of one node's client."""
        return self._views[node_id]

    def close(self) -> None:
        """Shut the views down (the shared bus is its opener's)."""
        for view in self._views.values():
            view.shutdown()

    def pump(self, timeout: float | None) -> bool:
        """Read one frame from the shared bus (waiting at most ``timeout``) and file it;
        whether one came."""
        try:
            frame = self.bus.recv(timeout)
        except (can.CanError, OSError) as err:
            raise HilError(f"group bus: receive failed: {err}") from err
        if frame is None:
            return False
        now = self.clock()
        arb = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame:
            self.foreign_frames += 1
        elif arb >> 4 == GROUP_FUNCTION:
            if arb == _SYNC and len(frame.data) >= 1:
                self.syncs += 1
                self.sync_queue.append((frame.data[0], now))
            else:
                self.foreign_frames += 1  # a GroupTorqueOff of another host
        else:
            queue = self._queues.get(arb & 0xF)
            if queue is None:
                self.foreign_frames += 1
            elif len(queue) >= NODE_QUEUE_FRAMES:
                self.overruns += 1
            else:
                queue.append((frame, now))
        return True

    def feedback_of(self, node_id: int, seq: int | None) -> int:
        """Whether the node's Feedback of period ``seq`` (None: any) is waiting: 1; only
        later ones (this one was lost): 2; neither: 0."""
        later = False
        for f, _ in self._queues[node_id]:
            if f.arbitration_id >> 4 == _FEEDBACK and f.data:
                if seq is None or f.data[0] == seq:
                    return 1
                later = later or 0 < (f.data[0] - seq) & 0xFF < 128
        return 2 if later else 0

    def earliest_feedback(self, seq: int | None = None) -> tuple[float, int] | None:
        """(arrival, seq) of the earliest Feedback of period ``seq`` (None: any) waiting on
        any node, or None."""
        best: tuple[float, int] | None = None
        for q in self._queues.values():
            for f, at in q:
                if (f.arbitration_id >> 4 == _FEEDBACK and f.data
                        and (seq is None or f.data[0] == seq)
                        and (best is None or at < best[0])):
                    best = (at, f.data[0])
        return best

    def taken(self, at: float) -> None:
        """A node's client read a Feedback that arrived at ``at``."""
        if self._taken_max is None or at > self._taken_max:
            self._taken_max = at

    def feedbacks_in(self) -> float | None:
        """The arrival of the last Feedback read since the last call (then reset)."""
        t, self._taken_max = self._taken_max, None
        return t


class RealtimePacer:
    """Ends a period when every axis' Feedback is in or at its budget (module docstring).

    Parameters
    ----------
    group : GroupBus
        The shared bus.
    period_s : float
        T.
    budget_s : float, optional
        How long after the period's GroupSync the host waits for the last Feedback (T/2).
    feedback_timeout_s : float
        A bus silent this long ends the period with every Feedback missing.
    """

    def __init__(self, group: GroupBus, period_s: float, *, budget_s: float | None = None,
                 feedback_timeout_s: float = 0.1) -> None:
        self._group = group
        self._period = float(period_s)
        self._budget = 0.5 * period_s if budget_s is None else float(budget_s)
        if not 0.0 < self._budget < period_s:
            raise ParameterError(f"budget_s must be in (0, T), got {budget_s}")
        self._timeout = float(feedback_timeout_s)
        self._nodes = list(group._queues)
        self._seq: int | None = None  # the seq of the period being paced
        self._last: int | None = None  # the seq of the period just paced

    def _start(self) -> float | None:
        """Arrival of this period's GroupSync (older ones passed over), else of its earliest
        Feedback, else None; learns the period's seq at the first period."""
        g = self._group
        syncs = g.sync_queue
        while syncs:
            seq, at = syncs[0]
            if self._seq is None:
                self._seq = seq
            if seq == self._seq:
                return at
            if (seq - self._seq) & 0xFF >= 128:  # an older period's: passed over
                syncs.popleft()
                continue
            break  # a later period's: this one's was lost
        first = g.earliest_feedback(self._seq)
        if first is None:
            return None
        if self._seq is None:
            self._seq = first[1]
        return first[0]

    def ready(self, axis: int) -> bool:
        """Whether axis ``axis``'s Feedback of the period just paced is waiting (the loop
        reads only those: a later one stays for its own period)."""
        return self._group.feedback_of(self._nodes[axis], self._last) == 1

    def __call__(self) -> None:
        g, clock = self._group, self._group.clock
        deadline = clock() + self._timeout
        nodes = self._nodes
        while True:
            start = self._start()
            if start is not None:
                deadline = min(deadline, start + self._budget)
                if all(g.feedback_of(n, self._seq) for n in nodes):
                    break
            remaining = deadline - clock()
            if remaining <= 0.0:
                while g.pump(0.0):  # what is queued now is in time
                    pass
                self._start()
                break
            g.pump(remaining)
        self._last = self._seq
        if self._seq is not None:
            syncs = g.sync_queue
            if syncs and syncs[0][0] == self._seq:
                syncs.popleft()
            self._seq = (self._seq + 1) & 0xFF


class GroupTelemetry:
    """Every axis' servo series under ``axes/<name>/`` and the group's timing, one row per
    period (module docstring); its columns are fixed when it is built."""

    def __init__(self, tel: Any, names: Sequence[str], ns: Sequence[int],
                 loop_values: Callable[[], list[tuple[float, float, list[float]]]],
                 period_s: float) -> None:
        from hil.telemetry import paths

        self.tel = tel
        self._values = loop_values
        self._period_s = period_s
        cols: list[str] = []
        for name, n in zip(names, ns, strict=True):
            cols.extend(paths.axis_path(name, c) for c in (
                paths.SERVO_REFERENCE, paths.SERVO_POSITION, paths.SERVO_ERROR,
                paths.SERVO_ERROR_COUNTS, *(paths.torque_path(j) for j in range(1, n + 1))))
        self.columns = tuple(cols)
        fix = getattr(tel, "fix_columns", None)
        if fix is not None:
            fix(self.columns)
        self._row = dict.fromkeys(self.columns, 0.0)
        self._keys = list(self.columns)

    def record(self, i: int) -> None:
        """Period ``i``'s row (a Feedback not in: position, error and torques NaN)."""
        row, keys = self._row, self._keys
        k = 0
        for y_m, y, u in self._values():
            row[keys[k]] = y_m
            row[keys[k + 1]] = y
            row[keys[k + 2]] = y - y_m
            row[keys[k + 3]] = (y - y_m) / RAD_PER_COUNT
            k += 4
            for v in u:
                row[keys[k]] = v
                k += 1
        self.tel.record(i, i * self._period_s, row)

    def event(self, i: int, text: str, level: str = "INFO") -> None:
        """An event of the run."""
        self.tel.log_event(i, i * self._period_s, text, level)


def open_group_recorder(sink: Any, cfg: MultiAxisConfig, name: str) -> Any:
    """The run's recorder for ``sink``: an ``.rrd`` in a child process (as for one axis in
    real time, ``telemetry.separate_process``), else in this process without waiting (it
    drops rather than stall the loop); with the group's layout, a row per axis
    (:func:`hil.telemetry.blueprint.group_blueprint`; the arm's 2-D view is ``hil sim``'s
    only)."""
    from hil.telemetry import Telemetry
    from hil.telemetry.blueprint import group_blueprint
    from hil.telemetry.process import ProcessTelemetry, supports

    common: dict[str, Any] = {
        "recording_name": name, "n": cfg.n, "period_s": cfg.period_s,
        "config": cfg.to_dict(), "batch_size": max(1, round(5.0 / cfg.period_s)),
        "flush_interval_s": 5.0, "blueprint": False}
    if cfg.axes[0].run.telemetry.separate_process and supports(sink):
        return ProcessTelemetry(sink, group_axes=list(cfg.names), **common)
    tel = Telemetry(sink, wait_when_full=False, **common)
    tel.recording.send_blueprint(group_blueprint(list(cfg.names), False), make_active=True,
                                 make_default=True)
    return tel


def run_realtime(
    cfg: MultiAxisConfig, bus: can.BusABC, *, stop: StopFlag | None = None,
    telemetry: Any = None, max_lost_periods: int = 3, budget_s: float | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> MultiAxisResult:
    """Run the file's axes against the drives on ``bus`` in real time; torque is off on every
    axis when this returns or raises (the caller closes the bus and ``telemetry``).

    ``telemetry``: a recorder (:class:`hil.telemetry.Telemetry` or its process twin) or None.
    """
    check_wire_config(cfg)
    cfgs = [a.run for a in cfg.axes]
    nodes = [c.bus.node_id for c in cfgs]
    group = GroupBus(bus, nodes, clock=clock)
    clients = [DriveClient(group.view(n), n) for n in nodes]
    num_periods = cfg.axes[0].run.num_periods
    ctrls = [build_controller(c, num_periods) for c in cfgs]
    options = MultiAxisOptions(
        period_s=cfg.period_s, num_periods=num_periods,
        torque_limits_nm=tuple(c.drive.torque_limit_nm for c in cfgs),
        max_lost_periods=max_lost_periods)
    pacer = RealtimePacer(group, cfg.period_s, budget_s=budget_s)
    recorder = None
    if telemetry is not None:
        recorder = GroupTelemetry(telemetry, list(cfg.names), [c.n for c in ctrls],
                                  lambda: loop.period_values, cfg.period_s)
    loop = MultiAxisLoop(clients, ctrls, options, pacer=pacer, names=list(cfg.names),
                         stop=stop, feedbacks_in=group.feedbacks_in, ready=pacer.ready,
                         on_period=recorder.record if recorder is not None else None,
                         clock=clock)
    for ctrl in ctrls:
        ctrl.warm_up()
    ran = False
    try:
        with gc_frozen(cfgs[0].timing.gc_freeze):
            bring_up(clients, cfgs, settle=lambda: None)
            group.feedbacks_in()
            group.sync_queue.clear()  # the periods passed over: the next GroupSync starts
            ran = True
            with realtime_thread(cfgs[0].timing.realtime_priority):
                priority = current_realtime_priority()
                result = loop.run()
    finally:
        if not ran:
            for client in clients:
                client.torque_off()
        group.close()
    result.extra["group_syncs"] = group.syncs
    result.extra["bus_frames_not_ours"] = group.foreign_frames
    result.extra["bus_queue_overruns"] = group.overruns  # frames a node's view had no room for
    result.extra["realtime_priority"] = priority
    if recorder is not None:
        if result.ok:
            recorder.event(result.periods, result.message)
        for k, text in enumerate(result.events):  # the stop's reason first, then torque-offs
            recorder.event(result.periods, text, "ERROR" if k == 0 and not result.ok
                           else "INFO")
    return result


def group_emulator_argv(cfg: MultiAxisConfig, *, transport: str = "socketcand",
                        node_extra: dict[int, Sequence[str]] | None = None,
                        extra_args: Sequence[str] = ()) -> list[str]:
    """``python -m firmware_sim.group_emulator`` for the file's drives (one ``--node-args``
    per axis, :func:`hil.realtime.demo.emulator_options`; the coupled arm's ``--arm``).

    ``node_extra`` adds options to a node's (fault injection: ``{2: ["--fault-at-s", "1"]}``).
    """
    import shlex

    extra = node_extra or {}
    argv = [sys.executable, "-m", "firmware_sim.group_emulator", "--transport", transport]
    for axis in cfg.axes:
        opts = emulator_options(axis.run) + list(extra.get(axis.node_id, ()))
        argv += ["--node-args", shlex.join(opts)]
    cp = cfg.coupling
    if cp is not None:
        joints = sorted(cfg.axes, key=lambda a: a.joint if a.joint is not None else -1)
        argv += ["--arm", cp.preset, "--arm-nodes", f"{joints[0].node_id},{joints[1].node_id}",
                 "--arm-substeps", str(cp.substeps),
                 *(() if cp.friction else ("--arm-no-friction",)),
                 *(() if cp.current_lag else ("--arm-no-current-lag",))]
    return argv + list(extra_args)


@contextlib.contextmanager
def group_emulator_process(
    cfg: MultiAxisConfig, *, transport: str = "socketcand",
    node_extra: dict[int, Sequence[str]] | None = None, extra_args: Sequence[str] = (),
    start_timeout_s: float = 20.0,
) -> Iterator[EmulatorProcess]:
    """The file's drives in a ``firmware_sim.group_emulator`` child process (its endpoint
    printed, SIGTERM on exit: torque off on every node, its ``COUNTERS`` line read)."""
    argv = group_emulator_argv(cfg, transport=transport, node_extra=node_extra,
                               extra_args=extra_args)
    with endpoint_process(argv, start_timeout_s=start_timeout_s) as handle:
        yield handle


def percentile_line(result: MultiAxisResult) -> str:
    """The reply latency and compute figures of a real-time run, one line."""
    rep = result.reply_latency.percentiles_us()
    comp = result.compute.percentiles_us()
    if not result.reply_latency.count:
        return "timing: -"
    return (f"timing: reply latency (last Feedback in -> last Setpoint out) median "
            f"{rep['median_us']:.0f} µs, p99.9 {rep['p999_us']:.0f} µs, max {rep['max_us']:.0f} "
            f"µs; compute per period (every law) median {comp['median_us']:.0f} µs, p99.9 "
            f"{comp['p999_us']:.0f} µs")
