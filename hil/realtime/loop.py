"""The real-time controller loop: event-driven on each Feedback frame, torque-off on every exit.

One period, as the drive (the clock master) drives it (``docs/architecture.md#timing-model``)::

    Feedback(i) arrives ─► unwrap position ─► tell the law what the drive latched for the
    period that starts now ─► law step ─► Setpoint(i) sent ─► timing recorded ─► telemetry

Nothing in the period allocates beyond the frames and one telemetry row, and nothing grows with
the run's length: every figure streams into fixed-size accumulators (:mod:`hil.realtime.stats`:
running RMS / extremes and log-bucket latency histograms), built with the loop, that is *before*
the drive is enabled; :meth:`ControlLoop.run` allocates nothing sized by the run, so a run of a
day starts exactly like a run of a second. An optional :class:`PeriodHistory` keeps the first
``history_periods`` periods as arrays (for tests and benchmarks), also allocated up front.
Freezing the garbage collector (:func:`hil.realtime.scheduling.gc_frozen`) is the caller's job and
must happen
*before* the drive is enabled: a full collection takes tens of ms, long enough for the drive's
watchdog. Timing is data: per period the loop records

- ``wake_latency``: Feedback(i) received, minus the period boundary it belongs to, extrapolated
  on the host clock from the earliest Feedback arrival so far (drive jitter + transport + host
  wake-up);
- ``compute``: the law step alone;
- ``reply_latency``: Feedback(i) received -> Setpoint(i) sent;
- ``slack``: the deadline (the next boundary, when the drive latches the setpoint) minus the send
  time; negative slack is a local overrun;
- ``miss``: the drive reported that the previous setpoint did not make it (``MISSED`` flag).

Overrun policy (``warn`` / ``hold`` / ``torque_off``, like the real-time targets): ``warn`` counts
and logs a warning event when a streak of late periods starts; ``hold`` also withholds a
setpoint that is already late (the drive holds its last value, which the law is told);
``torque_off`` stops the run with torque off after K consecutive late or missed periods. Against
a lockstep emulator (simulated time) no period is late and the policy never acts.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.errors import DriveFault, DriveStateLost, DriveTimeout, HilError, ParameterError
from drivers.link import DriveLink
from drivers.protocol import HEARTBEAT_PERIOD_S, Feedback, FeedbackFlags
from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw
from hil.config.choices import DIVERGENCE_LIMIT_RAD, OverrunPolicy
from hil.errors import EstimatorError
from hil.realtime.period_log import DEFAULT_AUX_EVERY, PeriodLogger
from hil.realtime.scheduling import StopFlag
from hil.realtime.stats import LogHistogram, RunningStats

__all__ = [
    "ControlLoop",
    "LoopOptions",
    "PeriodHistory",
    "RunResult",
    "RunStats",
    "StopReason",
    "latched_at_feedback",
    "latched_in_lost_period",
]

_MISSED = int(FeedbackFlags.MISSED)
_CLAMPED = int(FeedbackFlags.TORQUE_CLAMPED)


def latched_at_feedback(flags: int, sent: list[float], last_applied: list[float],
                        limit: float, record_applied: Callable[[Sequence[float]], None]
                        ) -> list[float]:
    """What the drive latched for the period that starts at a Feedback (PROTOCOL.md): the
    last setpoint ``sent``, or on a miss the held last sub-period value, or the setpoint
    clamped to ``limit``; the law is told (``record_applied``) when it is not ``sent``."""
    if flags & _MISSED:
        applied = [last_applied[-1]] * len(sent)
        record_applied(applied)
    elif flags & _CLAMPED:
        applied = [min(max(v, -limit), limit) for v in sent]
        record_applied(applied)
    else:
        applied = sent
    return applied


def latched_in_lost_period(first: bool, sent: list[float], last_applied: list[float],
                           record_applied: Callable[[Sequence[float]], None]) -> list[float]:
    """What the drive latched for a period whose Feedback was lost: for the first of a run
    of lost periods the last setpoint as ``sent`` (its flags were lost with it); for a later
    one the held last value, since the previous lost period's setpoint was never sent."""
    if first:
        return sent
    applied = [last_applied[-1]] * len(sent)
    record_applied(applied)
    return applied


class StopReason(StrEnum):
    """Why a run ended. ``COMPLETED`` and ``STOPPED`` (a clean live stop) are successes."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    TERMINATED = "terminated"
    DRIVE_FAULT = "drive_fault"
    DRIVE_STATE = "drive_state"
    STOPPED = "stopped"  # a clean stop asked for live (hil ctl stop): a success
    TORQUE_OFF_REQUESTED = "torque_off_requested"  # an operator's emergency stop (hil ctl)
    FEEDBACK_LOST = "feedback_lost"
    DIVERGED = "diverged"
    OVERRUN = "overrun"
    ERROR = "error"


class _Controller(Protocol):
    """What the loop needs from :class:`hil.realtime.controller.Controller`."""

    n: int
    last_u_list: list[float]
    law: ControlLaw

    def step_list(self, i: int, y: float) -> list[float]: ...

    def step_missing(self, i: int) -> list[float]: ...

    def record_applied(self, u_applied: Sequence[float]) -> None: ...

    def y_m(self, i: int) -> float: ...


class _Telemetry(Protocol):
    def record(self, period: int, time_s: float, values: Mapping[str, float]) -> None: ...

    def log_event(self, period: int, time_s: float, text: str, level: str = "INFO") -> None: ...


@dataclass(frozen=True)
class LoopOptions:
    """Run-time options of :class:`ControlLoop`.

    Parameters
    ----------
    period_s : float
        Control period T, s.
    num_periods : int or None
        Periods to run; ``None``: until a stop request (Ctrl-C, SIGTERM) or a fault.
    torque_limit_nm : float
        The drive's configured limit, N·m; what the drive does to a larger value.
    overrun_policy : OverrunPolicy
        See the module docstring.
    overrun_limit : int
        K: consecutive misses/overruns that stop the run under ``torque_off``.
    feedback_timeout_s : float
        No Feedback for this long ends the run (``FEEDBACK_LOST``) with torque off.
    divergence_limit_rad : float
        |y − y_m| beyond this ends the run (``DIVERGED``) with torque off.
    max_lost_periods : int
        Consecutive Feedbacks that may be lost on the bus: each costs one period (the law
        runs it on a prediction, :meth:`hil.realtime.controller.Controller.step_missing`); a longer
        gap ends the run (``FEEDBACK_LOST``) with torque off.
    simulated_time : bool
        The drive is a lockstep emulator: its time is simulated, so the host's wall-clock slack
        means nothing. Slack is still recorded, but no period counts as an overrun and the
        overrun policy never acts (the run stays deterministic).
    busy_poll_s : float
        0: wait for each Feedback in a blocking read. > 0: sleep until this long before the
        next expected boundary, then poll the bus without blocking (saves the kernel wake-up
        of the blocking read at the price of a spinning core). The runner never enables it
        under a real-time scheduling class, where spinning starves the kernel.
    history_periods : int
        Keep the first this many periods as arrays in :attr:`RunResult.history` (0: none).
        Allocated when the loop is built; periods beyond it are in the statistics only.
    telemetry_every, telemetry_aux_every : int
        Log the servo signals every this many periods, the timing, bus, drive and adaptive
        signals every that many (reduced over the window; see :mod:`hil.realtime.period_log`).
    """

    period_s: float
    num_periods: int | None
    torque_limit_nm: float
    overrun_policy: OverrunPolicy = OverrunPolicy.WARN
    overrun_limit: int = 5
    feedback_timeout_s: float = 0.1
    divergence_limit_rad: float = DIVERGENCE_LIMIT_RAD
    max_lost_periods: int = 3
    simulated_time: bool = False
    busy_poll_s: float = 0.0
    history_periods: int = 0
    telemetry_every: int = 1
    telemetry_aux_every: int = DEFAULT_AUX_EVERY


@dataclass
class PeriodHistory:
    """The first ``capacity`` periods of a run, one array row per period (preallocated)."""

    capacity: int
    n: int
    reference_rad: NDArray[np.float64] = field(init=False)
    position_rad: NDArray[np.float64] = field(init=False)
    torque_nm: NDArray[np.float64] = field(init=False)
    wake_latency_s: NDArray[np.float64] = field(init=False)
    compute_s: NDArray[np.float64] = field(init=False)
    reply_latency_s: NDArray[np.float64] = field(init=False)
    slack_s: NDArray[np.float64] = field(init=False)
    miss: NDArray[np.bool_] = field(init=False)
    overrun: NDArray[np.bool_] = field(init=False)

    def __post_init__(self) -> None:
        c = self.capacity
        for name in ("reference_rad", "position_rad", "wake_latency_s", "compute_s",
                     "reply_latency_s", "slack_s"):
            setattr(self, name, np.full(c, np.nan))
        self.torque_nm = np.zeros((c, self.n))
        self.miss = np.zeros(c, dtype=bool)
        self.overrun = np.zeros(c, dtype=bool)


@dataclass
class RunStats:
    """Fixed-size accumulators of every figure of the summary (see :mod:`hil.realtime.stats`)."""

    error_rad: RunningStats = field(default_factory=RunningStats)
    torque_nm: RunningStats = field(default_factory=RunningStats)
    #: u_j(i) − u_j(i−1), every j: the period-to-period torque step (the chatter on the shaft)
    torque_step_nm: RunningStats = field(default_factory=RunningStats)
    slack_s: RunningStats = field(default_factory=RunningStats)
    wake_latency: LogHistogram = field(default_factory=LogHistogram)
    compute: LogHistogram = field(default_factory=LogHistogram)
    reply_latency: LogHistogram = field(default_factory=LogHistogram)
    misses: int = 0
    overruns: int = 0
    lost_periods: int = 0


@dataclass
class RunResult:
    """What a run produced: the figures of every period in :attr:`stats` (fixed size).

    The array attributes (``position_rad``, ``reply_latency_s``...) are those of
    :attr:`history`, cut to the periods it holds: empty unless the loop was built with
    ``history_periods``.
    """

    stop_reason: StopReason
    message: str
    periods: int
    fault_code: int | None
    fault_reason: str | None = None
    stats: RunStats = field(default_factory=RunStats)
    #: Simulated (lockstep) time: the wall-clock slack means nothing and is not reported.
    simulated_time: bool = False
    history: PeriodHistory | None = None
    events: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the run completed (or was stopped cleanly, live) without a fault."""
        return self.stop_reason in (StopReason.COMPLETED, StopReason.STOPPED)

    def _hist(self, name: str) -> NDArray[Any]:
        h = self.history
        if h is None:
            return np.empty((0, 0) if name == "torque_nm" else 0)
        arr: NDArray[Any] = getattr(h, name)
        return arr[: min(self.periods, h.capacity)]

    reference_rad = property(lambda self: self._hist("reference_rad"))
    position_rad = property(lambda self: self._hist("position_rad"))
    torque_nm = property(lambda self: self._hist("torque_nm"))
    wake_latency_s = property(lambda self: self._hist("wake_latency_s"))
    compute_s = property(lambda self: self._hist("compute_s"))
    reply_latency_s = property(lambda self: self._hist("reply_latency_s"))
    slack_s = property(lambda self: self._hist("slack_s"))
    miss = property(lambda self: self._hist("miss"))
    overrun = property(lambda self: self._hist("overrun"))

    def summary_brief(self) -> dict[str, object]:
        """The live figures a monitor polls (``hil ctl state``): cheap, no percentiles."""
        err = self.stats.error_rad
        return {
            "stop_reason": str(self.stop_reason),
            "message": self.message,
            "periods": self.periods,
            "rms_error_counts": err.rms / RAD_PER_COUNT if err.count else None,
            "max_abs_error_counts": err.max_abs / RAD_PER_COUNT if err.count else None,
            "misses": self.stats.misses,
            "lost_feedback_periods": self.stats.lost_periods,
        }

    def summary(self) -> dict[str, object]:
        """End-of-run figures; tracking errors in encoder counts, torque in N·m, times in µs.

        Latency percentiles come from the log-bucket histograms: within ±0.5 % of the exact
        order statistic; the maxima are exact.
        """
        st = self.stats
        err = st.error_rad
        return {
            "stop_reason": str(self.stop_reason),
            "message": self.message,
            "fault_code": self.fault_code,
            "fault_reason": self.fault_reason,
            "periods": self.periods,
            "rms_error_counts": err.rms / RAD_PER_COUNT if err.count else None,
            "max_abs_error_counts": err.max_abs / RAD_PER_COUNT if err.count else None,
            "peak_torque_nm": st.torque_nm.max_abs if st.torque_nm.count else 0.0,
            "torque_step_rms_nm": st.torque_step_nm.rms if st.torque_step_nm.count else None,
            "misses": st.misses,
            "overruns": st.overruns,
            "lost_feedback_periods": st.lost_periods,
            "min_slack_us": (st.slack_s.min * 1e6 if st.slack_s.count and not self.simulated_time
                             else None),
            "reply_latency": st.reply_latency.percentiles_us(),
            "wake_latency": st.wake_latency.percentiles_us(),
            "compute": st.compute.percentiles_us(),
        }


class ControlLoop:
    """Run a controller against a drive, one law step per Feedback frame.

    Build it before the drive is enabled: the constructor allocates everything the run
    needs (statistics, the optional history, the telemetry columns); :meth:`run` allocates
    nothing whose size depends on the run's length.

    Parameters
    ----------
    client : drivers.link.DriveLink
        A connected drive client (configured and enabled by the time :meth:`run` is called).
    controller : hil.realtime.controller.Controller
        The law with its reference and torque limits.
    options : LoopOptions
        Period, length, policies.
    telemetry : hil.telemetry.Telemetry, optional
        Receives one row per period (non-blocking).
    stop : StopFlag, optional
        Checked once per period; set by SIGINT/SIGTERM.
    live : hil.realtime.live.LiveControl, optional
        Live changes, applied at period boundaries (checked with one attribute read).
    clock : callable
        Monotonic clock in seconds (injectable for tests).
    """

    def __init__(
        self,
        client: DriveLink,
        controller: _Controller,
        options: LoopOptions,
        *,
        telemetry: _Telemetry | None = None,
        stop: StopFlag | None = None,
        live: Any = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if options.num_periods is not None and options.num_periods < 0:
            raise ParameterError("num_periods must be >= 0 or None")
        self._client = client
        self._controller = controller
        self._options = options
        self._telemetry = telemetry
        self._stop = stop if stop is not None else StopFlag()
        self._live = live
        self._overrun_policy = options.overrun_policy
        self._clock = clock
        self._logger = PeriodLogger(controller.law, client, controller.n, options.period_s,
                                    servo_every=options.telemetry_every,
                                    aux_every=options.telemetry_aux_every)
        history = (PeriodHistory(options.history_periods, controller.n)
                   if options.history_periods > 0 else None)
        self._result = RunResult(stop_reason=StopReason.COMPLETED, message="", periods=0,
                                 fault_code=None, history=history,
                                 simulated_time=options.simulated_time)
        if telemetry is not None:
            self._fix_telemetry_columns(telemetry)

    @property
    def result(self) -> RunResult:
        """The run's result, updated every period (read it from another thread for a live
        view: plain attribute reads, never torn beyond one period)."""
        return self._result

    @property
    def overrun_policy(self) -> OverrunPolicy:
        """The overrun policy in force (a live change may replace it)."""
        return self._overrun_policy

    def set_overrun_policy(self, policy: str) -> None:
        """Replace the overrun policy from the next period on (:mod:`hil.realtime.live`)."""
        self._overrun_policy = OverrunPolicy(policy)
        self._policy_changed = True

    @property
    def live(self) -> Any:
        """The run's :class:`hil.realtime.live.LiveControl`, or None."""
        return self._live

    @property
    def controller(self) -> _Controller:
        """The run's controller (its law with the initial estimates before the run)."""
        return self._controller

    @property
    def client(self) -> DriveLink:
        return self._client

    @property
    def telemetry(self) -> _Telemetry | None:
        """The run's recorder (monitors read its child's pid, for instance), or None."""
        return self._telemetry

    def _fix_telemetry_columns(self, tel: _Telemetry) -> None:
        """Give the recorder its columns now, so its buffers exist before the drive is enabled."""
        fix = getattr(tel, "fix_columns", None)
        if fix is not None:
            fix(self._logger.columns())

    def run(self) -> RunResult:
        """Run until the end, a stop request or a fault. Torque is off when this returns.

        Call it once per loop; the result (the same object each call) is returned.
        """
        res = self._result
        try:
            self._periods(res)
        except DriveStateLost as err:
            self._stop_with(res, StopReason.DRIVE_STATE, str(err))
            res.fault_code = err.fault_code
            res.fault_reason = err.reason
        except DriveFault as err:
            self._stop_with(res, StopReason.DRIVE_FAULT, str(err))
            res.fault_code = err.fault_code
            if err.missed:  # the faulting Feedback's own miss (a watchdog's last): counted
                res.stats.misses += 1
        except DriveTimeout as err:
            self._stop_with(res, StopReason.FEEDBACK_LOST, str(err))
        except EstimatorError as err:
            self._stop_with(res, StopReason.DIVERGED, str(err))
        except KeyboardInterrupt:
            self._stop_with(res, StopReason.INTERRUPTED, "interrupted")
        except HilError as err:
            self._stop_with(res, StopReason.ERROR, str(err))
        except Exception as err:  # any bug still ends with torque off and the data kept
            self._stop_with(res, StopReason.ERROR, f"{type(err).__name__}: {err}")
            raise
        finally:
            self._torque_off(res)
            if self._live is not None:
                self._live.end(str(res.stop_reason))
            if self._telemetry is not None:
                self._logger.finish(self._telemetry)
        return res

    # -- internals ------------------------------------------------------------------------

    def _periods(self, res: RunResult) -> None:
        opts = self._options
        client = self._client
        ctrl = self._controller
        tel = self._telemetry
        clock = self._clock
        stop = self._stop
        period_s = opts.period_s
        limit = opts.torque_limit_nm
        n = ctrl.n
        wall_clock = not opts.simulated_time
        hold_late = wall_clock and self._overrun_policy is OverrunPolicy.HOLD
        stop_on_overrun = wall_clock and self._overrun_policy is OverrunPolicy.TORQUE_OFF
        self._policy_changed = False
        live = self._live
        live_log = None if tel is None else (
            lambda k, text: tel.log_event(k, k * period_s, text, "INFO"))
        recv = client.recv_feedback
        send = client.send_setpoint
        heartbeat = client.send_heartbeat
        heartbeat_every = max(1, round(HEARTBEAT_PERIOD_S / period_s))  # after the setpoint
        busy_poll_s = opts.busy_poll_s
        missed_flag = FeedbackFlags.MISSED
        st = res.stats
        add_error = st.error_rad.add
        add_torque = st.torque_nm.add
        add_step = st.torque_step_nm.add
        add_slack = st.slack_s.add
        rec_wake = st.wake_latency.record
        rec_compute = st.compute.record
        rec_reply = st.reply_latency.record
        hist = res.history
        hist_cap = hist.capacity if hist is not None else 0
        log_period = self._logger.log
        num_periods = opts.num_periods
        max_lost = opts.max_lost_periods
        step_missing = ctrl.step_missing
        record_applied = ctrl.record_applied

        origin_counts = 0
        phase = 0.0
        consecutive = 0
        last_heartbeat = -heartbeat_every
        prev_u: Sequence[float] = [0.0] * n
        prev_ym = 0.0
        moving = False
        last_shifts = client.clock_shifts
        # What the drive holds after a miss: the last sub-period value it applied.
        last_applied: list[float] = [0.0] * n
        i = 0  # the drive's period index (Feedback seq), not a count of frames received
        while num_periods is None or i < num_periods:
            if stop.is_set:
                reason = (StopReason.TERMINATED if stop.signal_number == signal.SIGTERM
                          else StopReason.INTERRUPTED)
                self._stop_with(res, reason, f"stopped by signal {stop.signal_number}")
                return
            if busy_poll_s > 0.0 and i > 0:
                fb = self._poll(recv, phase + i * period_s - busy_poll_s)
            else:
                fb = recv(opts.feedback_timeout_s)
            t_rx = clock()
            counts = client.position_counts
            assert counts is not None  # set by every accepted Feedback
            if i == 0:
                # Bumpless start: positions are relative to where the motor was at enable.
                origin_counts = counts
                phase = t_rx
                if tel is not None:
                    tel.log_event(0, 0.0, "drive enabled: first Feedback, the law runs")
            else:
                lost = client.periods_elapsed - 1
                if lost > 0:
                    # Feedback(s) lost on the bus: the drive moved on by lost + 1 periods. Each
                    # missing period costs one period, never a kick: the law runs it on a
                    # prediction (no estimator update on it), its setpoint was never sent (the
                    # drive held, and says MISSED in this Feedback), and the reference stays
                    # on the drive's grid.
                    if lost > max_lost:
                        res.periods = i
                        raise DriveTimeout(
                            f"{lost} consecutive Feedbacks lost before period {i + lost} "
                            f"(limit {max_lost}): the link to the drive is failing")
                    if num_periods is not None and i + lost >= num_periods:
                        break  # the run's last periods are gone: no measurement to end on
                    for k in range(lost):
                        last_applied = latched_in_lost_period(
                            k == 0, ctrl.last_u_list, last_applied, record_applied)
                        step_missing(i + k)
                        st.lost_periods += 1
                        if tel is not None:
                            tel.log_event(i + k, (i + k) * period_s,
                                          f"Feedback of period {i + k} lost: the law ran it on "
                                          "a prediction", "WARN")
                    i += lost
            if live is not None and live.pending:
                # Live changes due now, at the boundary, before this period's step.
                live.apply_due(i, live_log)
                if self._policy_changed:
                    self._policy_changed = False
                    hold_late = wall_clock and self._overrun_policy is OverrunPolicy.HOLD
                    stop_on_overrun = (wall_clock
                                       and self._overrun_policy is OverrunPolicy.TORQUE_OFF)
                if live.action == "stop":
                    res.periods = i
                    self._stop_with(res, StopReason.STOPPED,
                                    f"stopped live (hil ctl) at period {i}")
                    return
                if live.action == "torque_off":
                    res.periods = i
                    self._stop_with(res, StopReason.TORQUE_OFF_REQUESTED,
                                    f"torque off requested live (hil ctl) at period {i}")
                    return
            # The boundary phase on the host clock: the earliest arrival seen so far (a late
            # first Feedback must not make every later one look early), re-learnt when the
            # client moved the period grid (a CiA 402 SYNC schedule that slipped after a host
            # stall: otherwise every later period would count as late, with no miss).
            shifts = client.clock_shifts
            if shifts != last_shifts:
                last_shifts = shifts
                phase = t_rx - i * period_s
            phase = min(phase, t_rx - i * period_s)
            boundary = phase + i * period_s
            y = (counts - origin_counts) * RAD_PER_COUNT

            # What the drive latched for the period that starts now (PROTOCOL.md, Feedback):
            # the last setpoint, or on a miss the held last sub-period value.
            flags = fb.flags
            missed = bool(flags & missed_flag)
            if i > 0:
                last_applied = latched_at_feedback(
                    flags, ctrl.last_u_list, last_applied, limit, record_applied)

            t0 = clock()
            u = ctrl.step_list(i, y)
            t1 = clock()
            y_m = ctrl.y_m(i)
            if tel is not None and (y_m != prev_ym) != moving and i > 0:
                # the reference starts or ends a move: an event the viewer lists with the run
                moving = not moving
                tel.log_event(i, i * period_s,
                              f"move {'starts' if moving else 'ends'} at y_m = {y_m:.6g}")
            prev_ym = y_m
            if not abs(y - y_m) <= opts.divergence_limit_rad:
                res.periods = i  # this period's setpoint is not sent
                raise EstimatorError(
                    f"tracking error {y - y_m:.3g} rad exceeds the divergence limit "
                    f"{opts.divergence_limit_rad:.3g} rad at period {i}")
            if hold_late and (t1 - boundary) > period_s:
                # Too late to matter: send nothing, the drive holds (and says so next period).
                pass
            else:
                send(fb.seq, u)
            t_tx = clock()
            if i - last_heartbeat >= heartbeat_every:
                heartbeat()
                last_heartbeat = i

            slack = boundary + period_s - t_tx
            overrun = wall_clock and slack < 0.0
            if overrun or missed:
                if consecutive == 0 and tel is not None:
                    tel.log_event(i, i * period_s,
                                  f"late period {i}: slack {slack * 1e6:.0f} µs"
                                  + (", drive missed the setpoint" if missed else ""), "WARN")
                consecutive += 1
            else:
                consecutive = 0
            # Figures into the fixed-size accumulators.
            wake = t_rx - boundary
            compute = t1 - t0
            reply = t_tx - t_rx
            add_error(y - y_m)
            for v in u:
                add_torque(v)
            if i > 0:  # the step from the previous period's setpoint (as hil sim computes it)
                for v, w in zip(u, prev_u, strict=True):
                    add_step(v - w)
            prev_u = u
            add_slack(slack)
            rec_wake(wake)
            rec_compute(compute)
            rec_reply(reply)
            if missed:
                st.misses += 1
            if overrun:
                st.overruns += 1
            if i < hist_cap:
                assert hist is not None
                hist.reference_rad[i] = y_m
                hist.position_rad[i] = y
                hist.torque_nm[i] = u
                hist.wake_latency_s[i] = wake
                hist.compute_s[i] = compute
                hist.reply_latency_s[i] = reply
                hist.slack_s[i] = slack
                hist.miss[i] = missed
                hist.overrun[i] = overrun
            res.periods = i + 1
            if tel is not None:
                log_period(tel, i, y_m, y, u, wake, compute, reply, slack, missed, overrun, fb)
            if stop_on_overrun and consecutive >= opts.overrun_limit:
                self._stop_with(res, StopReason.OVERRUN,
                                f"{consecutive} consecutive late periods (limit "
                                f"{opts.overrun_limit}) at period {i}")
                return
            i += 1
        res.message = f"completed {res.periods} periods"
        if tel is not None:
            tel.log_event(res.periods, res.periods * period_s, res.message)

    def _poll(self, recv: Callable[[float], Feedback], spin_from_s: float) -> Feedback:
        """Sleep until ``spin_from_s``, then poll without blocking until a Feedback arrives."""
        clock = self._clock
        deadline = clock() + self._options.feedback_timeout_s
        wait_s = spin_from_s - clock()
        if wait_s > 0.0:
            time.sleep(wait_s)
        while True:
            try:
                return recv(0.0)
            except DriveTimeout:
                if clock() > deadline:
                    raise

    def _stop_with(self, res: RunResult, reason: StopReason, message: str) -> None:
        if res.stop_reason is StopReason.COMPLETED:
            res.stop_reason = reason
            res.message = message
            res.events.append(f"{reason}: {message}")
            if self._telemetry is not None:
                self._telemetry.log_event(res.periods, res.periods * self._options.period_s,
                                          f"{reason}: {message}", "ERROR")

    def _torque_off(self, res: RunResult) -> None:
        """Best effort on a possibly dead bus: never raises."""
        try:
            acked = self._client.torque_off()
        except Exception as err:  # pragma: no cover - defensive, the client never raises here
            acked = False
            res.events.append(f"torque-off failed: {err}")
        res.events.append("torque off" + (" (acknowledged)" if acked else " (no reply)"))

