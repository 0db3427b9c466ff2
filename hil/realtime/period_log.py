"""The loop's telemetry row per period: servo signals at full rate, the rest decimated.

A run of hours at T = 2 ms is 1.8 million periods an hour. Every signal at full rate costs
about 740 bytes per period in a ``.rrd`` (1.3 GB an hour: each entity path stores its own
row id and both timelines next to every float64 value). So, by default:

- the **servo signals** (``servo/reference``, ``servo/position``, ``servo/error``,
  ``servo/torque/u1..un``) are logged every period (``servo_every = 1``);
- the **auxiliary signals** (``timing/*``, ``bus/*``, ``drive/*``, ``adaptive/*``) are logged
  every ``aux_every`` periods (default :data:`DEFAULT_AUX_EVERY`), reduced so that nothing a
  servo engineer looks for is lost: latencies and compute time are the *maximum* over the
  window, slack its *minimum*, miss / overrun / clamped / consecutive misses the maximum (a
  1 if any period of the window had one), the drive state, the bus counters (cumulative) and
  the adaptive signals (slow) and the drive's misses by cause (cumulative) the value at the
  window's last period.

A row holds only the keys logged in that period; :class:`hil.telemetry.Telemetry` writes no
sample for an absent key. ``aux_every = servo_every = 1`` logs everything at full rate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np

from drivers.errors import ParameterError
from drivers.link import DriveLink
from drivers.protocol import Feedback, FeedbackFlags
from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw
from hil.telemetry import paths as P

__all__ = ["AUX_KEYS", "DEFAULT_AUX_EVERY", "SERVO_KEYS", "PeriodLogger"]

COUNTS_PER_RAD = 1.0 / RAD_PER_COUNT

#: Auxiliary signals every 50 periods by default (10 Hz at T = 2 ms).
DEFAULT_AUX_EVERY = 50

SERVO_KEYS = (P.SERVO_REFERENCE, P.SERVO_POSITION, P.SERVO_ERROR_COUNTS)
#: The loop's own auxiliary keys (the law's ``adaptive/*`` keys come on top).
AUX_KEYS = (
    P.TIMING_WAKE_LATENCY_US, P.TIMING_COMPUTE_US, P.TIMING_REPLY_LATENCY_US, P.TIMING_SLACK_US,
    P.TIMING_MISS, P.TIMING_OVERRUN,
    P.BUS_TX, P.BUS_RX, P.BUS_CRC_ERRORS, P.BUS_DROPPED, P.BUS_LOST_FEEDBACK,
    P.DRIVE_STATE, P.DRIVE_CONSECUTIVE_MISSES, P.DRIVE_CLAMPED,
    P.TIMING_MISSES_HOST_LATE, P.TIMING_MISSES_EMULATOR_STALL, P.TIMING_MISSES_TRANSPORT,
)


class _Recorder(Protocol):
    def record(self, period: int, time_s: float, values: Mapping[str, float]) -> None: ...


class PeriodLogger:
    """Builds the per-period rows; one per loop (it keeps the window's reductions).

    Parameters
    ----------
    law : ControlLaw
        Its ``telemetry()`` gives the ``adaptive/*`` signals.
    client : drivers.link.DriveLink
        Its counters and state give ``bus/*`` and ``drive/state``.
    n : int
        Sub-period inputs (``servo/torque/u1..un``).
    period_s : float
        T, s (the ``time`` timeline is ``i T``).
    servo_every, aux_every : int
        Decimation of the servo and auxiliary signals (>= 1).
    """

    def __init__(self, law: ControlLaw, client: DriveLink, n: int, period_s: float, *,
                 servo_every: int = 1, aux_every: int = DEFAULT_AUX_EVERY) -> None:
        if servo_every < 1 or aux_every < 1:
            raise ParameterError("telemetry decimation must be >= 1")
        self._law = law
        self._client = client
        self._period_s = period_s
        self.servo_every = servo_every
        self.aux_every = aux_every
        self._torque_keys = [P.torque_path(j + 1) for j in range(n)]
        self._vector_keys: dict[str, list[str]] = {}
        self._scalar_keys: dict[str, str] = {}
        self._reset_window()
        self._pending = -1  # last period folded into the open window, -1: none

    def columns(self) -> tuple[str, ...]:
        """Every key a row can hold (fixed before the run: the law's shapes are fixed)."""
        row: dict[str, float] = dict.fromkeys(SERVO_KEYS, 0.0)
        row.update(dict.fromkeys(self._torque_keys, 0.0))
        row.update(dict.fromkeys(AUX_KEYS, 0.0))
        self._law_values(row)
        return tuple(row)

    def _reset_window(self) -> None:
        self._wake = self._compute = self._reply = -math.inf
        self._slack = math.inf
        self._miss = self._overrun = self._clamped = False
        self._consecutive = 0

    def log(self, tel: _Recorder, i: int, y_m: float, y: float, u: Sequence[float],
            wake: float, compute: float, reply: float, slack: float, missed: bool,
            overrun: bool, fb: Feedback) -> None:
        """Fold period ``i`` in and record what is due (after the setpoint was sent)."""
        if wake > self._wake:
            self._wake = wake
        if compute > self._compute:
            self._compute = compute
        if reply > self._reply:
            self._reply = reply
        if slack < self._slack:
            self._slack = slack
        self._miss = self._miss or missed
        self._overrun = self._overrun or overrun
        self._clamped = self._clamped or bool(fb.flags & FeedbackFlags.TORQUE_CLAMPED)
        if fb.consecutive_misses > self._consecutive:
            self._consecutive = fb.consecutive_misses
        self._pending = i
        row: dict[str, float] = {}
        if i % self.servo_every == 0:
            row[P.SERVO_REFERENCE] = y_m
            row[P.SERVO_POSITION] = y
            # The tracking error in counts, what every summary leads with (to 1/100 count, far
            # below the encoder's resolution: it compresses). Not also in rad: a second error
            # column at the full rate would take the recording past its budget of 166 bytes a
            # period with encoder noise on (tests/test_telemetry_longrun.py); position and
            # reference are in rad.
            row[P.SERVO_ERROR_COUNTS] = round((y - y_m) * COUNTS_PER_RAD, 2)
            for key, value in zip(self._torque_keys, u, strict=True):
                row[key] = value
        if i % self.aux_every == 0:
            self._aux(row)
        if row:
            tel.record(i, i * self._period_s, row)

    def finish(self, tel: _Recorder) -> None:
        """Record the last, partly filled window of the auxiliary signals (end of a run)."""
        i = self._pending
        if i >= 0:
            row: dict[str, float] = {}
            self._aux(row)
            tel.record(i, i * self._period_s, row)

    def _aux(self, row: dict[str, float]) -> None:
        counters = self._client.counters
        row[P.TIMING_WAKE_LATENCY_US] = self._wake * 1e6
        row[P.TIMING_COMPUTE_US] = self._compute * 1e6
        row[P.TIMING_REPLY_LATENCY_US] = self._reply * 1e6
        row[P.TIMING_SLACK_US] = self._slack * 1e6
        row[P.TIMING_MISS] = float(self._miss)
        row[P.TIMING_OVERRUN] = float(self._overrun)
        row[P.BUS_TX] = float(counters.tx)
        row[P.BUS_RX] = float(counters.rx)
        row[P.BUS_CRC_ERRORS] = float(counters.crc_errors)
        row[P.BUS_DROPPED] = float(counters.bad_frames + counters.stale_feedback)
        row[P.BUS_LOST_FEEDBACK] = float(counters.lost_feedback)
        row[P.DRIVE_STATE] = float(self._client.state or 0)
        row[P.DRIVE_CONSECUTIVE_MISSES] = float(self._consecutive)
        row[P.DRIVE_CLAMPED] = float(self._clamped)
        report = getattr(self._client, "last_miss_report", None)
        if report is not None:  # the drive's misses since boot by cause (MissReport)
            row[P.TIMING_MISSES_HOST_LATE] = float(report.host_late)
            row[P.TIMING_MISSES_EMULATOR_STALL] = float(report.drive_stalled)
            row[P.TIMING_MISSES_TRANSPORT] = float(report.transport)
        else:
            row[P.TIMING_MISSES_HOST_LATE] = row[P.TIMING_MISSES_EMULATOR_STALL] = 0.0
            row[P.TIMING_MISSES_TRANSPORT] = 0.0
        self._law_values(row)
        self._reset_window()
        self._pending = -1

    def _law_values(self, row: dict[str, float]) -> None:
        """Add the law's own telemetry (scalars and vectors) to ``row``."""
        for key, value in self._law.telemetry().items():
            if isinstance(value, np.ndarray):
                keys = self._vector_keys.get(key)
                if keys is None or len(keys) != value.size:
                    names = getattr(self._law, "parameter_names", None) if key == "theta" else None
                    if names is not None and len(names) == value.size:
                        keys = [P.estimate_path(name) for name in names]
                    else:
                        keys = [f"adaptive/{key}/{k}" for k in range(value.size)]
                    self._vector_keys[key] = keys
                for name, v in zip(keys, value.tolist(), strict=True):
                    row[name] = v
            else:
                scalar = self._scalar_keys.get(key)
                if scalar is None:
                    scalar = self._scalar_keys[key] = f"adaptive/{key}"
                row[scalar] = float(value)
