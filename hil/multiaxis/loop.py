"""The host loop for N axes on one bus, with the group safety policy (issue 19).

One period, for every axis of the group (``drivers/PROTOCOL.md``, "Group frames")::

    the period's boundary (the pacer) ─► each axis' Feedback(i), if it came ─► each law
    steps (on the measurement, or on a prediction when its Feedback was lost) ─► each
    Setpoint(i) sent

It reuses the single-axis pieces: one :class:`drivers.client.DriveClient` per node (its
sequence checks, its fault and state supervision), one :class:`hil.realtime.controller.Controller`
per
axis, the latching rule of :func:`hil.realtime.loop.latched_at_feedback` and
:func:`hil.realtime.loop.latched_in_lost_period`, the fixed-size figures of
:class:`hil.realtime.loop.RunStats`
and :class:`hil.realtime.loop.PeriodHistory`.

- **Lost Feedback** on one axis costs that axis one period and does not stall the others: its
  law runs the period on a prediction (:meth:`hil.realtime.controller.Controller.step_missing`), its
  setpoint is not sent (the drive holds and says MISSED in the next Feedback), exactly as the
  single-axis loop does for a lost Feedback. More than ``max_lost_periods`` in a row is a lost
  drive.
- **Group safety**: a fault (a FAULT Status or flag), a lost drive, a drive that left ENABLED,
  a diverging axis, or an error on one axis' link (a bus error, another sender on its
  Feedback id) → at once a GroupTorqueOff (reason = the axis' fault code, NONE for the
  others; axis = its node id; 0xFF for a stop of the host's own: Ctrl-C, a stop request, an
  error not tied to an axis) that takes every drive's torque off at receipt, then the
  per-node TORQUE_OFF Commands with their confirmations. The run's result names the axis and
  the reason, and :attr:`MultiAxisResult.exit_code` is 1. Every exit path (the end, a stop
  request, an error) sends the per-node torque-offs.
- **Pacing**: the ``pacer`` ends a period and returns when its Feedbacks are in (or their
  budget is over). :func:`lockstep_group` gives the lockstep one
  (:meth:`firmware_sim.group.GroupLockstep.service`); every Feedback is then read without
  waiting. The real-time one is :class:`hil.multiaxis.realtime.RealtimePacer` (the
  Feedbacks of the period as they arrive on the wire, within the period's budget).
- **Timing**: per period the laws' compute (all axes, :attr:`MultiAxisResult.compute`) and,
  when the pacer says when the period's last Feedback came in (``feedbacks_in``), the reply
  latency: that Feedback in -> the last Setpoint out (:attr:`MultiAxisResult.reply_latency`).

Nothing in the period allocates beyond the frames, and nothing grows with the run's length.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import can

from drivers.client import DriveClient
from drivers.errors import DriveFault, DriveStateLost, DriveTimeout, HilError, ParameterError
from drivers.protocol import (
    GROUP_TORQUE_OFF_HOST,
    HEARTBEAT_PERIOD_S,
    FaultCode,
    FeedbackFlags,
    GroupTorqueOff,
    encode,
)
from drivers.units import RAD_PER_COUNT
from firmware_sim.arm import ArmPlant
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware
from firmware_sim.group import GroupLockstep, SharedArm
from hil.config.choices import DIVERGENCE_LIMIT_RAD
from hil.config.run import RunConfig
from hil.multiaxis.config import MultiAxisConfig, build_coupled_plant
from hil.realtime.controller import Controller
from hil.realtime.loop import (
    PeriodHistory,
    RunStats,
    StopReason,
    latched_at_feedback,
    latched_in_lost_period,
)
from hil.realtime.runner import build_controller, build_firmware, prepare_drive
from hil.realtime.scheduling import StopFlag
from hil.realtime.stats import LogHistogram

__all__ = [
    "AxisResult",
    "GroupArm",
    "MultiAxisLoop",
    "MultiAxisOptions",
    "MultiAxisResult",
    "bring_up",
    "lockstep_group",
    "run_lockstep",
    "run_lockstep_file",
]


@dataclass(frozen=True)
class MultiAxisOptions:
    """Run-time options of :class:`MultiAxisLoop` (one set for the whole group).

    Parameters
    ----------
    period_s : float
        Control period T, s (every axis).
    num_periods : int
        Periods to run.
    torque_limits_nm : sequence of float
        Each drive's configured limit, N·m (what it does to a larger value).
    max_lost_periods : int
        Consecutive Feedbacks of one axis that may be lost; one more is a lost drive.
    divergence_limit_rad : float
        |y − y_m| beyond this on any axis stops the group.
    history_periods : int
        Keep the first this many periods of every axis as arrays (0: none).
    """

    period_s: float
    num_periods: int
    torque_limits_nm: tuple[float, ...]
    max_lost_periods: int = 3
    divergence_limit_rad: float = DIVERGENCE_LIMIT_RAD
    history_periods: int = 0


@dataclass
class AxisResult:
    """One axis' figures (fixed size)."""

    name: str
    node_id: int
    stats: RunStats = field(default_factory=RunStats)
    history: PeriodHistory | None = None
    fault_code: int | None = None
    torque_off_acknowledged: bool = False
    #: Feedbacks of an earlier period read after their own (passed over).
    late_feedback: int = 0
    #: The drive's misses by cause (its MissReports: host_late, emulator_stall, transport).
    misses_by_cause: dict[str, int] | None = None

    def summary(self) -> dict[str, object]:
        """The axis' end-of-run figures; tracking errors in encoder counts."""
        err = self.stats.error_rad
        return {
            "name": self.name,
            "node_id": self.node_id,
            "rms_error_counts": err.rms / RAD_PER_COUNT if err.count else None,
            "max_abs_error_counts": err.max_abs / RAD_PER_COUNT if err.count else None,
            "peak_torque_nm": self.stats.torque_nm.max_abs if self.stats.torque_nm.count else 0.0,
            "misses": self.stats.misses,
            "lost_feedback_periods": self.stats.lost_periods,
            "late_feedback": self.late_feedback,
            "misses_by_cause": self.misses_by_cause,
            "fault_code": self.fault_code,
            "torque_off_acknowledged": self.torque_off_acknowledged,
        }


@dataclass
class MultiAxisResult:
    """What a group run produced. ``axis`` names the axis that stopped the group."""

    stop_reason: StopReason
    message: str
    periods: int
    axes: list[AxisResult]
    axis: str | None = None
    axis_node: int | None = None
    group_torque_off_period: int | None = None
    #: The drives' boundary index of the run's period 0 (lockstep: after the bring-up).
    first_boundary: int | None = None
    #: Wall-clock and CPU (this thread) time of the periods, s (not the bring-up).
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    events: list[str] = field(default_factory=list)
    #: Per period, every axis' law step together, s.
    compute: LogHistogram = field(default_factory=LogHistogram)
    #: Per period, the last Feedback in -> the last Setpoint out, s (real time only).
    reply_latency: LogHistogram = field(default_factory=LogHistogram)
    #: Figures of the run a caller adds to the summary (the bus load, the mode...).
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether every axis ran to the end."""
        return self.stop_reason is StopReason.COMPLETED

    @property
    def exit_code(self) -> int:
        """0 when the run completed, 1 when it went wrong (its reason in :attr:`message`)."""
        return 0 if self.ok else 1

    def summary(self) -> dict[str, object]:
        """End-of-run figures, per axis."""
        return {
            "stop_reason": str(self.stop_reason),
            "message": self.message,
            "periods": self.periods,
            "axis": self.axis,
            "group_torque_off_period": self.group_torque_off_period,
            "compute": self.compute.percentiles_us(),
            "reply_latency": (self.reply_latency.percentiles_us()
                              if self.reply_latency.count else None),
            **self.extra,
            "axes": [a.summary() for a in self.axes],
        }


_MISSED = int(FeedbackFlags.MISSED)


class _GroupStop(Exception):
    """An axis stopped the group (internal)."""

    def __init__(self, index: int, reason: StopReason, text: str, fault_code: int) -> None:
        super().__init__(text)
        self.index = index
        self.reason = reason
        self.fault_code = fault_code


class MultiAxisLoop:
    """Run N controllers against N drives on one bus (see the module docstring).

    Parameters
    ----------
    clients : sequence of DriveClient
        One per axis, configured and enabled by the time :meth:`run` is called.
    controllers : sequence of Controller
        One per axis, in the order of ``clients``.
    options : MultiAxisOptions
        Period, length, limits.
    pacer : callable
        Ends a period; returns when its Feedbacks are in (see the module docstring).
    names : sequence of str, optional
        The axes' names in messages, ``axis NAME (node ID)`` (default ``1``, ``2`` ...).
    stop : StopFlag, optional
        Checked once per period; set by SIGINT/SIGTERM.
    feedbacks_in : callable, optional
        When the period's last Feedback came in (on ``clock``), or None (reply latency).
    ready : callable, optional
        ``ready(a)``: whether axis a's Feedback of the period is in (real time: the pacer
        knows; the axis is read only then, so that a later period's Feedback is not taken
        for this one's). Default: every axis is read.
    on_period : callable, optional
        Called at the end of every period with its index (telemetry reads
        :attr:`period_values`); it must not raise.
    clock : callable
        Monotonic clock, s.
    """

    def __init__(
        self,
        clients: Sequence[DriveClient],
        controllers: Sequence[Controller],
        options: MultiAxisOptions,
        *,
        pacer: Callable[[], None],
        names: Sequence[str] | None = None,
        stop: StopFlag | None = None,
        feedbacks_in: Callable[[], float | None] | None = None,
        ready: Callable[[int], bool] | None = None,
        on_period: Callable[[int], None] | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        count = len(clients)
        if count == 0 or len(controllers) != count or len(options.torque_limits_nm) != count:
            raise ParameterError("one controller and one torque limit per client, at least one")
        if options.num_periods < 0:
            raise ParameterError("num_periods must be >= 0")
        names = list(names) if names is not None else [str(k + 1) for k in range(count)]
        if len(names) != count:
            raise ParameterError("one name per axis")
        self._clients = list(clients)
        self._controllers = list(controllers)
        self._options = options
        self._pacer = pacer
        self._stop = stop if stop is not None else StopFlag()
        self._group_bus = clients[0].bus
        self._feedbacks_in = feedbacks_in
        self._ready = ready
        self._on_period = on_period
        self._clock = clock
        #: Per axis, the period just run: (reference, position, torques sent); position and
        #: torques NaN when its Feedback was not in (nothing was sent).
        self.period_values: list[tuple[float, float, list[float]]] = [
            (0.0, math.nan, [0.0] * c.n) for c in controllers]
        self._lost = [0] * count  # consecutive lost Feedbacks per axis, now
        self._result = MultiAxisResult(
            stop_reason=StopReason.COMPLETED, message="", periods=0,
            axes=[AxisResult(name, client.node_id,
                             history=(PeriodHistory(options.history_periods, ctrl.n)
                                      if options.history_periods > 0 else None))
                  for name, client, ctrl in zip(names, clients, controllers, strict=True)])

    @property
    def result(self) -> MultiAxisResult:
        """The run's result (updated as the run goes)."""
        return self._result

    def run(self) -> MultiAxisResult:
        """Run until the end, a stop request or a group stop. Torque is off on every axis
        when this returns."""
        res = self._result
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            self._periods(res)
        except _GroupStop as stop:
            self._group_torque_off(res, stop)
        except HilError as err:
            self._stop_with(res, StopReason.ERROR, str(err))
            self._send_group_torque_off(res, FaultCode.NONE, GROUP_TORQUE_OFF_HOST)
        except KeyboardInterrupt:
            self._stop_with(res, StopReason.INTERRUPTED, "interrupted")
            self._send_group_torque_off(res, FaultCode.NONE, GROUP_TORQUE_OFF_HOST)
        except Exception as err:  # a bug still ends with torque off on every axis
            self._stop_with(res, StopReason.ERROR, f"{type(err).__name__}: {err}")
            self._send_group_torque_off(res, FaultCode.NONE, GROUP_TORQUE_OFF_HOST)
            raise
        finally:
            res.wall_time_s = time.perf_counter() - t0
            res.cpu_time_s = time.thread_time() - c0
            self._torque_off(res)
        return res

    # -- internals ------------------------------------------------------------------------

    def _periods(self, res: MultiAxisResult) -> None:
        opts = self._options
        clients = self._clients
        ctrls = self._controllers
        axes = res.axes
        count = len(clients)
        limits = opts.torque_limits_nm
        max_lost = opts.max_lost_periods
        divergence = opts.divergence_limit_rad
        heartbeat_every = max(1, round(HEARTBEAT_PERIOD_S / opts.period_s))
        pacer = self._pacer
        stop = self._stop
        origin: list[int | None] = [None] * count
        seq0: int | None = None  # the group's Feedback seq of period 0
        lost = self._lost
        last_applied = [[0.0] * c.n for c in ctrls]
        prev_u = [[0.0] * c.n for c in ctrls]
        clock = self._clock
        feedbacks_in = self._feedbacks_in
        on_period = self._on_period
        values = self.period_values
        ready = self._ready
        rec_compute = res.compute.record
        rec_reply = res.reply_latency.record
        nan = math.nan
        unsent = [[nan] * c.n for c in ctrls]
        for i in range(opts.num_periods):
            if stop.is_set:
                self._stop_with(res, StopReason.INTERRUPTED,
                                f"stopped by signal {stop.signal_number}")
                self._send_group_torque_off(res, FaultCode.NONE, GROUP_TORQUE_OFF_HOST)
                return
            pacer()
            compute = 0.0
            for a in range(count):
                client, ctrl, st = clients[a], ctrls[a], axes[a].stats
                try:
                    if ready is not None and not ready(a):
                        raise DriveTimeout("not in this period")
                    fb = client.recv_feedback(0.0)
                    # One time base: every Feedback of period i carries one seq. One of an
                    # earlier period (late past its own) is passed over and counted.
                    while seq0 is not None and fb.seq != (seq0 + i) & 0xFF:
                        if (seq0 + i - fb.seq) & 0xFF >= 128:
                            raise _GroupStop(a, StopReason.ERROR,
                                             f"node {client.node_id}: Feedback {fb.seq} is ahead "
                                             f"of the group's period {i} (seq "
                                             f"{(seq0 + i) & 0xFF}): not one time base",
                                             FaultCode.NONE)
                        axes[a].late_feedback += 1
                        fb = client.recv_feedback(0.0)
                except DriveTimeout:
                    fb = None
                except DriveStateLost as err:  # a DriveFault: first
                    raise _GroupStop(a, StopReason.DRIVE_STATE, str(err),
                                     FaultCode.NONE) from err
                except DriveFault as err:
                    axes[a].fault_code = err.fault_code
                    raise _GroupStop(a, StopReason.DRIVE_FAULT, str(err),
                                     err.fault_code) from err
                except HilError as err:  # this axis' link: a bus error, a foreign sender...
                    raise _GroupStop(a, StopReason.ERROR, str(err), FaultCode.NONE) from err
                if fb is None:
                    lost[a] += 1
                    if lost[a] > max_lost:
                        raise _GroupStop(
                            a, StopReason.FEEDBACK_LOST,
                            f"node {client.node_id}: {lost[a]} consecutive Feedbacks lost "
                            f"(limit {max_lost}) at period {i}: the drive is lost",
                            FaultCode.NONE)
                    last_applied[a] = latched_in_lost_period(
                        lost[a] == 1, ctrl.last_u_list, last_applied[a], ctrl.record_applied)
                    ctrl.step_missing(i)
                    st.lost_periods += 1
                    values[a] = (ctrl.y_m(i), nan, unsent[a])  # nothing sent: the drive holds
                    continue
                lost[a] = 0
                if seq0 is None:
                    seq0 = (fb.seq - i) & 0xFF
                flags = int(fb.flags)
                counts = client.position_counts
                assert counts is not None  # set by every accepted Feedback
                base = origin[a]
                if base is None:
                    base = origin[a] = counts  # bumpless start, as the single-axis loop
                elif i > 0:
                    last_applied[a] = latched_at_feedback(
                        flags, ctrl.last_u_list, last_applied[a], limits[a],
                        ctrl.record_applied)
                y = (counts - base) * RAD_PER_COUNT
                t0 = clock()
                u = ctrl.step_list(i, y)
                compute += clock() - t0
                y_m = ctrl.y_m(i)
                values[a] = (y_m, y, u)
                if not abs(y - y_m) <= divergence:
                    raise _GroupStop(
                        a, StopReason.DIVERGED,
                        f"tracking error {y - y_m:.3g} rad exceeds the divergence limit "
                        f"{divergence:.3g} rad at period {i}", FaultCode.NONE)
                try:
                    client.send_setpoint(fb.seq, u)
                except HilError as err:
                    raise _GroupStop(a, StopReason.ERROR, str(err), FaultCode.NONE) from err
                st.error_rad.add(y - y_m)
                pu = prev_u[a]
                for j, v in enumerate(u):
                    st.torque_nm.add(v)
                    if i > 0:
                        st.torque_step_nm.add(v - pu[j])
                prev_u[a] = u
                missed = flags & _MISSED
                if missed:
                    st.misses += 1
                hist = axes[a].history
                if hist is not None and i < hist.capacity:
                    hist.reference_rad[i] = y_m
                    hist.position_rad[i] = y
                    hist.torque_nm[i] = u
                    hist.miss[i] = bool(missed)
            rec_compute(compute)
            if feedbacks_in is not None:
                t_in = feedbacks_in()
                if t_in is not None:
                    rec_reply(clock() - t_in)
            if i % heartbeat_every == 0:
                for client in clients:
                    client.send_heartbeat()
            res.periods = i + 1
            if on_period is not None:
                on_period(i)
        res.message = f"completed {res.periods} periods on {count} axes"

    def _stop_with(self, res: MultiAxisResult, reason: StopReason, message: str) -> None:
        if res.stop_reason is StopReason.COMPLETED:
            res.stop_reason = reason
            res.message = message
            res.events.append(f"{reason}: {message}")

    def _group_torque_off(self, res: MultiAxisResult, stop: _GroupStop) -> None:
        axis = res.axes[stop.index]
        res.axis, res.axis_node = axis.name, axis.node_id
        self._send_group_torque_off(res, stop.fault_code, axis.node_id)
        # Another axis going silent at the same time may be the cause (a lost time master
        # shows first as its followers' sync-loss WATCHDOG faults): say so.
        silent = "".join(
            f"; axis {other.name} (node {other.node_id}) had lost its last {count} Feedback(s)"
            for k, (other, count) in enumerate(zip(res.axes, self._lost, strict=True))
            if count and k != stop.index)
        self._stop_with(res, stop.reason, f"axis {axis.name} (node {axis.node_id}): {stop}{silent}")

    def _send_group_torque_off(self, res: MultiAxisResult, reason: int, node: int) -> None:
        """The group torque-off, at once (best effort: never raises)."""
        res.group_torque_off_period = res.periods
        try:
            self._group_bus.send(encode(GroupTorqueOff(int(reason) & 0xFF, node)))
        except (can.CanError, OSError) as err:
            res.events.append(f"GroupTorqueOff not sent: {err}")
            return
        res.events.append(f"GroupTorqueOff sent at period {res.periods} (axis node {node})")

    def _torque_off(self, res: MultiAxisResult) -> None:
        """The per-node TORQUE_OFF Commands with their confirmations (never raises)."""
        for axis, client in zip(res.axes, self._clients, strict=True):
            axis.torque_off_acknowledged = client.torque_off()
            axis.misses_by_cause = client.misses_by_cause
            res.events.append(f"axis {axis.name}: torque off"
                              + (" (acknowledged)" if axis.torque_off_acknowledged
                                 else " (no reply)"))


# ------------------------------------------------------------------------------------------
# lockstep group from single-axis run configurations


@dataclass(frozen=True)
class GroupArm:
    """Two axes of the group are the joints of one coupled arm (``firmware_sim/arm.py``).

    ``joint1_node`` and ``joint2_node`` are the node ids of the axes driving joint 1 and 2;
    their run configurations' ``[plant]`` is not used (``plant`` is the plant). Build the plant
    with :func:`hil.multiaxis.config.build_coupled_plant` (as ``hil sim`` does) or directly.
    """

    plant: ArmPlant
    joint1_node: int
    joint2_node: int


def _group_firmwares(cfgs: Sequence[RunConfig], faults: Mapping[int, FaultConfig],
                     arms: Sequence[GroupArm]) -> list[DriveFirmware]:
    nodes = [cfg.bus.node_id for cfg in cfgs]
    if len(set(nodes)) != len(nodes):
        raise ParameterError(f"every axis needs its own bus.node_id, got {nodes}")
    periods = {cfg.control.period_s for cfg in cfgs}
    if len(periods) != 1:
        raise ParameterError(f"every axis needs the same control.period_s, got {sorted(periods)}")
    joints: dict[int, tuple[SharedArm, int]] = {}
    for arm in arms:
        for j, node in enumerate((arm.joint1_node, arm.joint2_node)):
            if node not in nodes or node in joints:
                raise ParameterError(f"arm joint {j + 1}: node {node} is not a free axis")
        shared = SharedArm(arm.plant)
        joints[arm.joint1_node] = (shared, 0)
        joints[arm.joint2_node] = (shared, 1)
    firmwares = []
    for cfg in cfgs:
        node = cfg.bus.node_id
        injector = FaultInjector(faults[node]) if node in faults else None
        if node in joints:
            shared, j = joints[node]
            c = cfg.control
            firmwares.append(DriveFirmware(
                node, shared.joint(j), period_s=c.period_s, n=c.n,
                torque_limit_nm=cfg.drive.torque_limit_nm,
                watchdog_periods=cfg.drive.watchdog_periods, faults=injector))
        else:
            firmwares.append(build_firmware(cfg, faults=injector))
    return firmwares


@contextlib.contextmanager
def lockstep_group(
    cfgs: Sequence[RunConfig], *, faults: Mapping[int, FaultConfig] | None = None,
    arms: Sequence[GroupArm] = (),
) -> Iterator[tuple[GroupLockstep, list[DriveClient]]]:
    """The configured axes as nodes of one lockstep group; yields (group, clients).

    The clients are configured and enabled (every axis configured before any is enabled, so
    no drive waits for setpoints while another is brought up). ``faults`` maps a node id to
    the :class:`~firmware_sim.faults.FaultConfig` of that node's drive.
    """
    group = GroupLockstep(_group_firmwares(cfgs, faults or {}, arms))
    clients = [DriveClient(group.host_bus(cfg.bus.node_id), cfg.bus.node_id) for cfg in cfgs]
    try:
        # Normally nothing is queued after the enables (they took no simulated time); with
        # latency on the way, periods passed: the run starts on the next boundary for all.
        bring_up(clients, cfgs, settle=group.poll)
        yield group, clients
    finally:
        for client in clients:
            client.torque_off()
            client.bus.shutdown()


def bring_up(clients: Sequence[DriveClient], cfgs: Sequence[RunConfig], *,
             settle: Callable[[], None]) -> None:
    """Configure every axis (heartbeat, CONFIGURE, verified), then enable them all, then
    pass over the Feedbacks already queued (``settle`` first lets a lockstep bus deliver),
    so that the run's first period is the next boundary for every axis."""
    for cfg, client in zip(cfgs, clients, strict=True):
        prepare_drive(client, cfg, enable=False)
    for client in clients:
        client.enable()
    settle()
    for client in clients:
        with contextlib.suppress(DriveTimeout):
            while True:
                client.recv_feedback(0.0)


def run_lockstep_file(
    cfg: MultiAxisConfig, *, faults: Mapping[int, FaultConfig] | None = None,
    history_periods: int = 0, max_lost_periods: int = 3, stop: StopFlag | None = None,
) -> tuple[MultiAxisResult, GroupLockstep]:
    """:func:`run_lockstep` of a multi-axis run file (its axes, its coupled plant if any,
    the axes named as in the file)."""
    if cfg.protocol != "hil":
        raise ParameterError(f"{cfg.source}: the multi-axis lockstep runs the hil protocol only "
                             f"(drive.protocol = {cfg.protocol!r}: CiA 402 is not built yet)")
    if cfg.group.decoupling != "none":
        raise ParameterError(f"{cfg.source}: group.decoupling = {cfg.group.decoupling!r} is "
                             "applied by hil sim only, not on the wire yet")
    arms: list[GroupArm] = []
    if cfg.coupling is not None:
        by_joint = sorted((a for a in cfg.axes if a.joint is not None), key=lambda a: a.joint or 0)
        arms.append(GroupArm(build_coupled_plant(cfg), by_joint[0].node_id, by_joint[1].node_id))
    return run_lockstep([a.run for a in cfg.axes], faults=faults, arms=arms,
                        history_periods=history_periods, max_lost_periods=max_lost_periods,
                        names=list(cfg.names), stop=stop)


def run_lockstep(
    cfgs: Sequence[RunConfig], *, faults: Mapping[int, FaultConfig] | None = None,
    arms: Sequence[GroupArm] = (), history_periods: int = 0,
    max_lost_periods: int = 3, names: Sequence[str] | None = None,
    stop: StopFlag | None = None,
) -> tuple[MultiAxisResult, GroupLockstep]:
    """Run the axes of ``cfgs`` together in lockstep for the first one's duration.

    Returns the result and the group (its firmware and counters, for inspection).
    """
    num_periods = cfgs[0].num_periods
    with lockstep_group(cfgs, faults=faults, arms=arms) as (group, clients):
        controllers = [build_controller(cfg, num_periods) for cfg in cfgs]
        options = MultiAxisOptions(
            period_s=cfgs[0].control.period_s, num_periods=num_periods,
            torque_limits_nm=tuple(cfg.drive.torque_limit_nm for cfg in cfgs),
            max_lost_periods=max_lost_periods, history_periods=history_periods)
        loop = MultiAxisLoop(clients, controllers, options, pacer=group.service,
                             names=names, stop=stop)
        loop.result.first_boundary = group.firmwares[0].period_index + 1
        result = loop.run()
    return result, group
