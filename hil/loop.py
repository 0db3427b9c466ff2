"""The real-time controller loop: event-driven on each Feedback frame, torque-off on every exit.

One period, as the drive (the clock master) drives it (``docs/architecture.md#timing-model``)::

    Feedback(i) arrives ─► unwrap position ─► tell the law what the drive latched for the
    period that starts now ─► law step ─► Setpoint(i) sent ─► timing recorded ─► telemetry

Nothing in the period allocates beyond the frames and one telemetry row; every figure is written
into preallocated arrays. Freezing the garbage collector (:func:`hil.rt.gc_frozen`) is the
caller's job and must happen *before* the drive is enabled: a full collection takes tens of ms,
long enough for the drive's watchdog. Timing is data: per period the loop records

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

import math
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.client import DriveClient
from drivers.errors import DriveFault, DriveTimeout, HilError
from drivers.protocol import Feedback, FeedbackFlags
from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw
from hil.errors import EstimatorError
from hil.rt import StopFlag, percentiles_us

__all__ = [
    "ControlLoop",
    "LoopOptions",
    "OverrunPolicy",
    "RunResult",
    "StopReason",
]

class OverrunPolicy(StrEnum):
    """What the loop does when a period is late (see the module docstring)."""

    WARN = "warn"
    HOLD = "hold"
    TORQUE_OFF = "torque_off"


class StopReason(StrEnum):
    """Why a run ended. Only ``COMPLETED`` is a success."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    TERMINATED = "terminated"
    DRIVE_FAULT = "drive_fault"
    FEEDBACK_LOST = "feedback_lost"
    DIVERGED = "diverged"
    OVERRUN = "overrun"
    ERROR = "error"


class _Controller(Protocol):
    """What the loop needs from :class:`hil.controller.Controller`."""

    n: int
    last_u_list: list[float]
    law: ControlLaw

    def step_list(self, i: int, y: float) -> list[float]: ...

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
    num_periods : int
        Periods to run (duration or end of the reference, whichever is first).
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
    simulated_time : bool
        The drive is a lockstep emulator: its time is simulated, so the host's wall-clock slack
        means nothing. Slack is still recorded, but no period counts as an overrun and the
        overrun policy never acts (the run stays deterministic).
    busy_poll_s : float
        0: wait for each Feedback in a blocking read. > 0: sleep until this long before the
        next expected boundary, then poll the bus without blocking (saves the kernel wake-up
        of the blocking read at the price of a spinning core). The runner never enables it
        under a real-time scheduling class, where spinning starves the kernel.
    """

    period_s: float
    num_periods: int
    torque_limit_nm: float
    overrun_policy: OverrunPolicy = OverrunPolicy.WARN
    overrun_limit: int = 5
    feedback_timeout_s: float = 0.1
    divergence_limit_rad: float = 2.0 * math.pi
    simulated_time: bool = False
    busy_poll_s: float = 0.0


@dataclass
class RunResult:
    """What a run produced. Arrays have one row per period run (``periods``)."""

    stop_reason: StopReason
    message: str
    periods: int
    fault_code: int | None
    reference_rad: NDArray[np.float64]
    position_rad: NDArray[np.float64]
    torque_nm: NDArray[np.float64]
    wake_latency_s: NDArray[np.float64]
    compute_s: NDArray[np.float64]
    reply_latency_s: NDArray[np.float64]
    slack_s: NDArray[np.float64]
    miss: NDArray[np.bool_]
    overrun: NDArray[np.bool_]
    events: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the run completed without a fault."""
        return self.stop_reason is StopReason.COMPLETED

    def summary(self) -> dict[str, object]:
        """End-of-run figures; tracking errors in encoder counts, torque in N·m, times in µs."""
        err_counts = (self.position_rad - self.reference_rad) / RAD_PER_COUNT
        finite = err_counts[np.isfinite(err_counts)]
        return {
            "stop_reason": str(self.stop_reason),
            "message": self.message,
            "fault_code": self.fault_code,
            "periods": self.periods,
            "rms_error_counts": float(np.sqrt(np.mean(finite**2))) if finite.size else None,
            "max_abs_error_counts": float(np.max(np.abs(finite))) if finite.size else None,
            "peak_torque_nm": float(np.max(np.abs(self.torque_nm))) if self.periods else 0.0,
            "misses": int(np.count_nonzero(self.miss)),
            "overruns": int(np.count_nonzero(self.overrun)),
            "reply_latency": percentiles_us(self.reply_latency_s),
            "wake_latency": percentiles_us(self.wake_latency_s),
            "compute": percentiles_us(self.compute_s),
        }


class ControlLoop:
    """Run a controller against a drive, one law step per Feedback frame.

    Parameters
    ----------
    client : drivers.client.DriveClient
        A connected, configured and enabled drive client.
    controller : hil.controller.Controller
        The law with its reference and torque limits.
    options : LoopOptions
        Period, length, policies.
    telemetry : hil.telemetry.Telemetry, optional
        Receives one row per period (non-blocking).
    stop : StopFlag, optional
        Checked once per period; set by SIGINT/SIGTERM.
    clock : callable
        Monotonic clock in seconds (injectable for tests).
    """

    def __init__(
        self,
        client: DriveClient,
        controller: _Controller,
        options: LoopOptions,
        *,
        telemetry: _Telemetry | None = None,
        stop: StopFlag | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._client = client
        self._controller = controller
        self._options = options
        self._telemetry = telemetry
        self._stop = stop if stop is not None else StopFlag()
        self._clock = clock
        # Telemetry key names, built once (no string formatting per period).
        self._torque_keys = [f"servo/torque/u{j + 1}" for j in range(controller.n)]
        self._vector_keys: dict[str, list[str]] = {}
        self._scalar_keys: dict[str, str] = {}

    def run(self) -> RunResult:
        """Run until the end, a stop request or a fault. Torque is off when this returns."""
        opts = self._options
        n = self._controller.n
        num = opts.num_periods
        res = RunResult(
            stop_reason=StopReason.COMPLETED,
            message="",
            periods=0,
            fault_code=None,
            reference_rad=np.full(num, np.nan),
            position_rad=np.full(num, np.nan),
            torque_nm=np.zeros((num, n)),
            wake_latency_s=np.full(num, np.nan),
            compute_s=np.full(num, np.nan),
            reply_latency_s=np.full(num, np.nan),
            slack_s=np.full(num, np.nan),
            miss=np.zeros(num, dtype=bool),
            overrun=np.zeros(num, dtype=bool),
        )
        try:
            self._periods(res)
        except DriveFault as err:
            self._stop_with(res, StopReason.DRIVE_FAULT, str(err))
            res.fault_code = err.fault_code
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
        hold_late = wall_clock and opts.overrun_policy is OverrunPolicy.HOLD
        stop_on_overrun = wall_clock and opts.overrun_policy is OverrunPolicy.TORQUE_OFF
        recv = client.recv_feedback
        send = client.send_setpoint
        heartbeat = client.send_heartbeat
        heartbeat_every = max(1, round(0.1 / period_s))  # 10 Hz, after the setpoint
        busy_poll_s = opts.busy_poll_s
        missed_flag = FeedbackFlags.MISSED
        clamped_flag = FeedbackFlags.TORQUE_CLAMPED

        origin_counts = 0
        phase = 0.0
        consecutive = 0
        # What the drive holds after a miss: the last sub-period value it applied.
        last_applied: list[float] = [0.0] * n
        for i in range(opts.num_periods):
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
            # The boundary phase on the host clock: the earliest arrival seen so far (a late
            # first Feedback must not make every later one look early).
            phase = min(phase, t_rx - i * period_s)
            boundary = phase + i * period_s
            y = (counts - origin_counts) * RAD_PER_COUNT

            # What the drive latched for the period that starts now (PROTOCOL.md, Feedback):
            # the last setpoint, or on a miss the held last sub-period value.
            flags = fb.flags
            missed = bool(flags & missed_flag)
            if i > 0:
                sent = ctrl.last_u_list
                if missed:
                    applied = [last_applied[-1]] * n
                    ctrl.record_applied(applied)
                elif flags & clamped_flag:
                    applied = [min(max(v, -limit), limit) for v in sent]
                    ctrl.record_applied(applied)
                else:
                    applied = sent
                last_applied = applied
            res.miss[i] = missed

            t0 = clock()
            u = ctrl.step_list(i, y)
            t1 = clock()
            y_m = ctrl.y_m(i)
            if not abs(y - y_m) <= opts.divergence_limit_rad:
                raise EstimatorError(
                    f"tracking error {y - y_m:.3g} rad exceeds the divergence limit "
                    f"{opts.divergence_limit_rad:.3g} rad at period {i}")
            if hold_late and (t1 - boundary) > period_s:
                # Too late to matter: send nothing, the drive holds (and says so next period).
                pass
            else:
                send(fb.seq, u)
            t_tx = clock()
            if i % heartbeat_every == 0:
                heartbeat()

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
            res.reference_rad[i] = y_m
            res.position_rad[i] = y
            res.torque_nm[i] = u
            res.wake_latency_s[i] = t_rx - boundary
            res.compute_s[i] = t1 - t0
            res.reply_latency_s[i] = t_tx - t_rx
            res.slack_s[i] = slack
            res.overrun[i] = overrun
            res.periods = i + 1
            if tel is not None:
                self._log_period(tel, i, res, missed, fb)
            if stop_on_overrun and consecutive >= opts.overrun_limit:
                self._stop_with(res, StopReason.OVERRUN,
                                f"{consecutive} consecutive late periods (limit "
                                f"{opts.overrun_limit}) at period {i}")
                return
        res.message = f"completed {res.periods} periods"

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

    def _log_period(self, tel: _Telemetry, i: int, res: RunResult, missed: bool,
                    fb: Feedback) -> None:
        """One telemetry row; after the setpoint is sent, so it never delays the reply."""
        counters = self._client.counters
        row: dict[str, float] = {
            "servo/reference": res.reference_rad[i],
            "servo/position": res.position_rad[i],
            "servo/error": res.position_rad[i] - res.reference_rad[i],
            "timing/wake_latency_us": res.wake_latency_s[i] * 1e6,
            "timing/compute_us": res.compute_s[i] * 1e6,
            "timing/reply_latency_us": res.reply_latency_s[i] * 1e6,
            "timing/slack_us": res.slack_s[i] * 1e6,
            "timing/miss": float(missed),
            "timing/overrun": float(res.overrun[i]),
            "bus/tx": float(counters.tx),
            "bus/rx": float(counters.rx),
            "bus/crc_errors": float(counters.crc_errors),
            "bus/dropped": float(counters.bad_frames + counters.stale_feedback),
            "bus/lost_feedback": float(counters.lost_feedback),
            "drive/state": float(self._client.state or 0),
            "drive/consecutive_misses": float(fb.consecutive_misses),
            "drive/clamped": float(bool(fb.flags & FeedbackFlags.TORQUE_CLAMPED)),
        }
        for key, value in zip(self._torque_keys, res.torque_nm[i], strict=True):
            row[key] = value
        for key, value in self._controller.law.telemetry().items():
            if isinstance(value, np.ndarray):
                keys = self._vector_keys.get(key)
                if keys is None or len(keys) != value.size:
                    keys = self._vector_keys[key] = [f"adaptive/{key}/{k}"
                                                     for k in range(value.size)]
                for name, v in zip(keys, value.tolist(), strict=True):
                    row[name] = v
            else:
                row[self._scalar_keys.get(key) or self._scalar_key(key)] = float(value)
        tel.record(i, i * self._options.period_s, row)

    def _scalar_key(self, key: str) -> str:
        name = self._scalar_keys[key] = f"adaptive/{key}"
        return name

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
