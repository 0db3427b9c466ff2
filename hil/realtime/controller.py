"""The per-period controller wrapper shared by the offline simulator and the real-time loop.

:class:`Controller` turns a clock-free :class:`~hil.adaptive.base.ControlLaw` and a
reference (an array, or a :class:`hil.reference.dispatch.ReferenceStream` computed a chunk at a time
so that a long run holds a fixed-size window) into "measurement in, torques out" for period i:

1. look up y_m(i + d) (d = the law's ``delay_periods``; the reference holds its last value
   past its end) and call ``law.step_list(y, y_m(i + d))``;
2. clamp to ``torque_limit_nm`` and, with ``quantize_mnm=True``, round to the wire's int16
   mN·m grid (exactly what :func:`drivers.units.torque_nm_to_mnm` sends), so the law's
   regressor sees the input the drive will really apply (``record_applied``);
3. update cheap running metrics of the tracking error e(i) = y(i) − y_m(i) and the inputs.

No I/O, no clocks, no allocation beyond the law's own output. A law that has
``step_list(y, y_m_ahead) -> list[float]`` (e.g. :class:`hil.adaptive.mracs.NDelayMracs`) is
called through it and :meth:`Controller.step_list` never builds a numpy array; :meth:`step`
and :attr:`Controller.last_u` give the same values as arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drivers.units import torque_nm_to_mnm_sat
from hil.adaptive.base import ControlLaw, FloatArray
from hil.errors import ConfigError
from hil.reference.dispatch import ArrayReference, ReferenceSource

__all__ = ["Controller", "ControllerMetrics"]

def _round_mnm(torque_nm: float) -> float:
    """The torque as the drive receives it: whole mN·m, saturated to int16, back in N·m.

    The wire's own rule (:func:`drivers.units.torque_nm_to_mnm_sat`), so the law's regressor
    and the drive cannot disagree by a rounding. Only called with finite values.
    """
    return torque_nm_to_mnm_sat(torque_nm)[0] * 0.001


@dataclass(frozen=True)
class ControllerMetrics:
    """Summary of a run over the metric window.

    Attributes
    ----------
    rms_error, max_abs_error : float
        RMS and max of e(i) = y(i) − y_m(i) over the window, output units.
    max_abs_u : float
        Peak |u_j(i)| over the window, input units.
    du_rms : float
        RMS of the sub-period input differences u_j(i) − u_{j+1}(i), j = 1..n−1 (Mizuno
        section 4, eq. 28), over the window; 0 for n = 1.
    periods : int
        Number of periods in the window.
    clamped_periods : int
        Periods in which the output was clamped to the torque limit (whole run).
    """

    rms_error: float
    max_abs_error: float
    max_abs_u: float
    du_rms: float
    periods: int
    clamped_periods: int


class Controller:
    """Per-period wrapper around a control law.

    Parameters
    ----------
    law : ControlLaw
        The law (its ``n`` and ``delay_periods`` are used).
    reference : array_like, shape (N,), or ReferenceSource
        y_m(0..N−1), output units. Past the end the last value is held. A
        :class:`hil.reference.dispatch.ReferenceStream` is read through its window (the real-time
        loop: memory independent of N).
    torque_limit_nm : float or None
        Symmetric clamp on every sub-period input (input units; N·m for the motor).
    quantize_mnm : bool
        Round the outputs to whole mN·m (the int16 wire unit) and tell the law.
    metric_start : int
        First period of the metric window.
    metric_end : int or None
        One past the last period of the window (None: open-ended).
    """

    # The running metrics, set by reset_metrics (from the constructor too).
    _sum_e2: float
    _max_e: float
    _max_u: float
    _sum_du2: float
    _count: int
    clamped_periods: int

    def __init__(
        self,
        law: ControlLaw,
        reference: Sequence[float] | FloatArray | ReferenceSource,
        *,
        torque_limit_nm: float | None = None,
        quantize_mnm: bool = False,
        metric_start: int = 0,
        metric_end: int | None = None,
    ) -> None:
        src = reference if isinstance(reference, ReferenceSource) else ArrayReference(reference)
        if torque_limit_nm is not None and not torque_limit_nm > 0:
            raise ConfigError("torque_limit_nm: must be > 0")
        self.law = law
        self.n = int(law.n)
        self.delay_periods = int(law.delay_periods)
        # Period i reads y_m(i + d) and (metrics, the loop) y_m(i): the window keeps d + 1.
        src.retain(self.delay_periods + 1)
        self._src = src
        # The source's window, cached: buf[k - lo] is y_m(k) for 0 <= k - lo < size.
        self._lo = src.lo
        self._size = src.size
        self._buf: memoryview = src.buf
        self.torque_limit_nm = torque_limit_nm
        self.quantize_mnm = quantize_mnm
        self.metric_start = metric_start
        self.metric_end = metric_end
        self._offset = 0.0  # = _base_offset + _shift, what every y_m lookup adds
        self._base_offset = 0.0  # the bumpless start's (rebase)
        self._shift = 0.0  # a live shift of the reference (hil.realtime.live), included in _offset
        self.reset_metrics()
        #: The last output as a list of floats (what the loop sends; no numpy conversion).
        #: Do not mutate it (it may be the law's own list).
        self.last_u_list: list[float] = [0.0] * self.n
        self._law_step_list: Callable[[float, float], list[float]] = law.step_list
        # The last two measurements (or predictions), for step_missing's extrapolation.
        self._y1 = 0.0
        self._y2 = 0.0
        self.missing_periods = 0

    @property
    def last_u(self) -> FloatArray:
        """The last output as an array, shape (n,) (a new array from :attr:`last_u_list`)."""
        return np.array(self.last_u_list, dtype=float)

    # ---------------------------------------------------------------- reference
    def rebase(self, y0: float) -> None:
        """Shift the reference so it starts at the measured ``y0`` (bumpless start)."""
        self._base_offset = y0 - self._src.first_value
        self._offset = self._base_offset + self._shift

    def shift_reference(self, shift: float) -> None:
        """Shift the reference by ``shift`` (output units) from now on: a live change of the
        target (:mod:`hil.realtime.live`); the tracking error is taken against the shifted one."""
        self._shift = float(shift)
        self._offset = self._base_offset + self._shift

    def reference_shift(self) -> float:
        """The live shift of the reference in force (0 unless :meth:`shift_reference`)."""
        return self._shift

    def _fetch(self, k: int) -> float:
        """y_m(k) outside the cached window (the source may move it: re-cache)."""
        src = self._src
        v = src.value(k)
        self._lo, self._size, self._buf = src.lo, src.size, src.buf
        return v

    def y_m(self, i: int) -> float:
        """y_m(i) (held at the last sample past the end; y_m(i < 0) = y_m(0))."""
        j = i - self._lo
        if 0 <= j < self._size:
            return self._buf[j] + self._offset
        return self._fetch(i) + self._offset

    # ---------------------------------------------------------------- the step
    def step(self, i: int, y: float) -> FloatArray:
        """Run period ``i`` on the measured output ``y`` (output units).

        Returns
        -------
        ndarray, shape (n,)
            The n sub-period inputs to send (input units), clamped and, with
            ``quantize_mnm``, on the mN·m grid.
        """
        return np.array(self.step_list(i, y))

    def step_list(self, i: int, y: float) -> list[float]:
        """:meth:`step` returning the inputs as a list of floats (also :attr:`last_u_list`).

        Do not mutate the returned list.
        """
        k = i + self.delay_periods
        offset = self._offset
        j = k - self._lo
        y_m_ahead = (self._buf[j] if 0 <= j < self._size else self._fetch(k)) + offset
        ul = self._output(self._law_step_list(y, y_m_ahead))
        self._y2 = self._y1
        self._y1 = y
        # ------------------------------------------------------------ metrics
        if i >= self.metric_start and (self.metric_end is None or i < self.metric_end):
            j = i - self._lo
            e = y - ((self._buf[j] if 0 <= j < self._size else self._fetch(i)) + offset)
            self._sum_e2 += e * e
            if abs(e) > self._max_e:
                self._max_e = abs(e)
            self._count += 1
            mu = max(self._max_u, max(ul), -min(ul))
            n = self.n
            if n == 2:
                du = ul[0] - ul[1]
                self._sum_du2 += du * du  # = 0.0 + du * du of the loop below (du * du >= 0)
            elif n > 1:
                prev = ul[0]
                acc = 0.0
                for cur in ul[1:]:
                    du = prev - cur
                    acc += du * du
                    prev = cur
                self._sum_du2 += acc
            self._max_u = mu
        return ul

    def warm_up(self, periods: int = 32) -> None:
        """Run the law ``periods`` times on a resting plant, then reset it (before enable).

        CPython 3.11+ specialises a function's bytecode after its first few calls, and the
        first steps of a law take its rare paths (the first period, the first redesign): a
        run whose first periods after ENABLE cost what the rest cost must take them before
        the drive is enabled. The law is reset afterwards (:meth:`ControlLaw.reset`: initial
        estimates, no history), so the run is bit for bit the one without a warm-up; the
        reference and the metrics are not touched.
        """
        law = self.law
        for _ in range(periods):
            law.step_list(0.0, 0.0)
        law.reset()

    def _output(self, ul: list[float]) -> list[float]:
        """The law's output as sent: limited and rounded where needed; :attr:`last_u_list`."""
        lim = self.torque_limit_nm
        # Fast path: nothing to clamp or round (checked with two C-level calls).
        if self.quantize_mnm or (lim is not None and (max(ul) > lim or min(ul) < -lim)):
            ul = self._limit(ul)
        self.last_u_list = ul
        return ul

    def _limit(self, ul: list[float]) -> list[float]:
        """Clamp to the torque limit and round to the wire's grid; tell the law if changed."""
        lim = self.torque_limit_nm
        quant = self.quantize_mnm
        out = list(ul)
        changed = False
        clamped = False
        for j, v in enumerate(out):
            w = v
            if lim is not None:
                if w > lim:
                    w, clamped = lim, True
                elif w < -lim:
                    w, clamped = -lim, True
            if quant and w - w == 0.0:  # finite
                w = _round_mnm(w)
            if w != v:
                out[j] = w
                changed = True
        if changed:
            ul = out
            self.law.record_applied(out)
        if clamped:
            self.clamped_periods += 1
        return ul

    def step_missing(self, i: int) -> list[float]:
        """Run period ``i`` whose measurement was lost on the bus (the drive's Feedback
        sequence jumped): the law gets y(i) extrapolated at constant velocity from the last
        two periods and y_m(i + d), and predicts or holds as it implements
        :meth:`hil.adaptive.base.ControlLaw.step_missing` (the MRACS predicts y from its
        model and skips the estimator updates that would use the prediction). The result
        is limited like :meth:`step_list` and becomes :attr:`last_u_list`; the metrics skip
        the period (there is no measurement to score)."""
        y_ex = self._y1 + (self._y1 - self._y2)
        ul = self._output(self.law.step_missing(y_ex, self.y_m(i + self.delay_periods)))
        self._y2 = self._y1
        self._y1 = y_ex
        self.missing_periods += 1
        return ul

    def record_applied(self, u_applied: Sequence[float]) -> None:
        """Tell the law the plant got ``u_applied`` instead of the last output (miss or clamp)."""
        self.law.record_applied(u_applied)

    # ---------------------------------------------------------------- metrics
    def reset_metrics(self) -> None:
        """Zero the running metrics (also what the constructor starts from)."""
        self._sum_e2 = 0.0
        self._max_e = 0.0
        self._max_u = 0.0
        self._sum_du2 = 0.0
        self._count = 0
        self.clamped_periods = 0

    def metrics(self) -> ControllerMetrics:
        """The metrics accumulated so far (see :class:`ControllerMetrics`)."""
        c = self._count
        ndu = c * (self.n - 1)
        return ControllerMetrics(
            rms_error=math.sqrt(self._sum_e2 / c) if c else 0.0,
            max_abs_error=self._max_e,
            max_abs_u=self._max_u,
            du_rms=math.sqrt(self._sum_du2 / ndu) if ndu else 0.0,
            periods=c,
            clamped_periods=self.clamped_periods,
        )
