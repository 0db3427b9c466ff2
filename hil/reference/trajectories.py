"""Reference trajectories y_m as float64 arrays over a range of periods.

Every generator returns a float64 array of length ``num_periods`` whose entry i is the
reference at :math:`t_{first+i} = (first + i)\\,T` (``T = period_s``, ``first`` = 0 unless
given), in the plant's output units (rad for the DD motor). The values are elementwise in t,
so a run's reference can be generated a chunk at a time
(:class:`hil.reference.dispatch.ReferenceStream`)
with the same bits as one array; only the reference model H_m (:func:`reference_model`, a
filter with state) is not, and the stream carries its state across chunks.

Arguments are keyword-only and carry their units in the name; a bad value raises
:class:`hil.errors.ConfigError` whose message starts with the argument's name.

Boundaries (``start_s``, pulse edges) are compared with a tolerance of 1e-9·T so that a
time given as a multiple of T lands on that sample despite rounding.

:mod:`hil.reference.dispatch` picks one by kind for a ``[reference]`` section.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.signal
from numpy.typing import NDArray

from hil.errors import ConfigError

__all__ = [
    "SOGO_HM_DEN",
    "SOGO_HM_NUM",
    "FloatArray",
    "check_grid",
    "dc_gain",
    "from_csv",
    "min_jerk_move",
    "pulse_train",
    "pulse_train_through_model",
    "read_table",
    "reference_model",
    "sine",
    "step",
    "step_sine",
    "time_grid",
]

FloatArray = NDArray[np.float64]

#: Sogo eq. (28), :math:`H_m(z) = (z-0.01)^2/(z-0.9)^3`, in ascending powers of z^-1:
#: :math:`z^{-1}(1 - 0.01 z^{-1})^2 / (1 - 0.9 z^{-1})^3` (one period of delay).
SOGO_HM_NUM: tuple[float, ...] = (0.0, 1.0, -0.02, 0.0001)
SOGO_HM_DEN: tuple[float, ...] = (1.0, -2.7, 2.43, -0.729)

_EPS = 1e-9  # boundary tolerance, in periods


# --------------------------------------------------------------- validation
def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{name}: must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name}: must be a number, got {value!r}") from err
    if not math.isfinite(v):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    return v


def _positive(name: str, value: Any) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ConfigError(f"{name}: must be > 0, got {value!r}")
    return v


def _nonneg(name: str, value: Any) -> float:
    v = _finite(name, value)
    if v < 0.0:
        raise ConfigError(f"{name}: must be >= 0, got {value!r}")
    return v


def _count(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"{name}: must be an integer, got {value!r}")
    if value < low:
        raise ConfigError(f"{name}: must be >= {low}, got {value!r}")
    return int(value)


def time_grid(*, period_s: float, num_periods: int, first: int = 0) -> FloatArray:
    """Sample instants :math:`t_i = i T`, i = first .. first+num_periods-1, s.

    ``np.arange`` of whole numbers is exact, so a grid from ``first`` holds the same bits as
    the tail of the grid from 0.

    Raises
    ------
    ConfigError
        If ``period_s`` is not finite and > 0, ``num_periods`` is not an int >= 1 or
        ``first`` not an int >= 0.
    """
    t_s, count, start = check_grid(period_s=period_s, num_periods=num_periods, first=first)
    return np.arange(start, start + count, dtype=float) * t_s


def check_grid(*, period_s: float, num_periods: int, first: int = 0) -> tuple[float, int, int]:
    """(T, num_periods, first) of :func:`time_grid`, checked, without building the grid."""
    return (_positive("period_s", period_s), _count("num_periods", num_periods, 1),
            _count("first", first, 0))


def _active(t: FloatArray, start_s: float, period_s: float) -> NDArray[np.bool_]:
    return t >= start_s - _EPS * period_s


# --------------------------------------------------------------- generators
def step(
    *,
    amplitude: float,
    period_s: float,
    num_periods: int,
    start_s: float = 0.0,
    offset: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Step: ``offset`` before ``start_s``, ``offset + amplitude`` from it on.

    Parameters
    ----------
    amplitude : float
        Step height, output units.
    period_s : float
        Control period T, s.
    num_periods : int
        Array length.
    start_s : float, optional
        Step time, s (>= 0).
    offset : float, optional
        Value before the step, output units.
    first : int, optional
        Period of the first sample (every generator takes it).

    Returns
    -------
    ndarray, shape (num_periods,)
    """
    t = time_grid(period_s=period_s, num_periods=num_periods, first=first)
    a = _finite("amplitude", amplitude)
    t0 = _nonneg("start_s", start_s)
    off = _finite("offset", offset)
    return off + np.where(_active(t, t0, period_s), a, 0.0)


def sine(
    *,
    amplitude: float,
    freq_hz: float,
    period_s: float,
    num_periods: int,
    phase_rad: float = 0.0,
    offset: float = 0.0,
    start_s: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Sinusoid :math:`offset + A \\sin(2\\pi f (t - t_0) + \\varphi)` for t >= t_0, else offset.

    Parameters
    ----------
    amplitude : float
        A, output units.
    freq_hz : float
        f, Hz (> 0; must be below the Nyquist frequency 1/(2T)).
    period_s, num_periods : float, int
        Sampling grid.
    phase_rad : float, optional
        φ, rad.
    offset : float, optional
        Output units.
    start_s : float, optional
        t_0, s.
    """
    t = time_grid(period_s=period_s, num_periods=num_periods, first=first)
    a = _finite("amplitude", amplitude)
    f = _positive("freq_hz", freq_hz)
    if f >= 0.5 / float(period_s):
        raise ConfigError(f"freq_hz: must be below the Nyquist frequency {0.5 / period_s} Hz")
    ph = _finite("phase_rad", phase_rad)
    off = _finite("offset", offset)
    t0 = _nonneg("start_s", start_s)
    y = a * np.sin(2.0 * math.pi * f * (t - t0) + ph)
    return off + np.where(_active(t, t0, period_s), y, 0.0)


def step_sine(
    *,
    step_amplitude: float,
    sine_amplitude: float,
    freq_hz: float,
    period_s: float,
    num_periods: int,
    start_s: float = 0.0,
    sine_start_s: float | None = None,
    phase_rad: float = 0.0,
    offset: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Step plus sinusoid (Mizuno section 6): :func:`step` + :func:`sine`.

    Parameters
    ----------
    step_amplitude, sine_amplitude : float
        Output units.
    freq_hz : float
        Sine frequency, Hz.
    start_s : float, optional
        Step time, s.
    sine_start_s : float, optional
        Sine start, s (default: ``start_s``).
    phase_rad, offset : float, optional
        As in :func:`sine` / :func:`step`.
    """
    s0 = start_s if sine_start_s is None else sine_start_s
    return step(
        amplitude=step_amplitude,
        period_s=period_s,
        num_periods=num_periods,
        start_s=start_s,
        offset=offset,
        first=first,
    ) + sine(
        amplitude=sine_amplitude,
        freq_hz=freq_hz,
        period_s=period_s,
        num_periods=num_periods,
        phase_rad=phase_rad,
        start_s=_nonneg("sine_start_s", s0),
        first=first,
    )


def pulse_train(
    *,
    amplitude: float,
    pulse_period_s: float,
    duty: float,
    period_s: float,
    num_periods: int,
    start_s: float = 0.0,
    offset: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Rectangular pulses: ``amplitude`` for the first ``duty`` fraction of each pulse period.

    Sogo section 5: r = 1 for :math:`4(k-1) \\le t < 4k-2`, r = 0 for :math:`4k-2 \\le t < 4k`
    (``pulse_period_s = 4``, ``duty = 0.5``).
    """
    t = time_grid(period_s=period_s, num_periods=num_periods, first=first)
    a = _finite("amplitude", amplitude)
    pp = _positive("pulse_period_s", pulse_period_s)
    d = _finite("duty", duty)
    if not 0.0 < d < 1.0:
        raise ConfigError(f"duty: must be in (0, 1), got {duty!r}")
    t0 = _nonneg("start_s", start_s)
    off = _finite("offset", offset)
    tol = _EPS * float(period_s)
    phase = np.mod(t - t0 + tol, pp)
    high = (phase < d * pp) & _active(t, t0, period_s)
    return off + np.where(high, a, 0.0)


def _poly(name: str, values: Sequence[float] | FloatArray) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name}: must be a sequence of numbers") from err
    if arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}: must be a non-empty sequence of finite numbers")
    return arr


def dc_gain(num: Sequence[float] | FloatArray, den: Sequence[float] | FloatArray) -> float:
    """DC gain :math:`H(1) = \\sum b_k / \\sum a_k` of a z^-1 polynomial ratio.

    Raises
    ------
    ConfigError
        If the denominator vanishes at z = 1 (integrator: no DC gain).
    """
    b = _poly("model_num", num)
    a = _poly("model_den", den)
    sa = float(np.sum(a))
    if abs(sa) <= 1e-12 * float(np.sum(np.abs(a))):
        raise ConfigError("model_den: has a pole at z = 1, the DC gain is undefined")
    return float(np.sum(b)) / sa


def pulse_train_through_model(
    *,
    period_s: float,
    num_periods: int,
    amplitude: float = 1.0,
    pulse_period_s: float = 4.0,
    duty: float = 0.5,
    start_s: float = 0.0,
    model_num: Sequence[float] = SOGO_HM_NUM,
    model_den: Sequence[float] = SOGO_HM_DEN,
    normalize_dc_gain: bool = True,
    offset: float = 0.0,
) -> FloatArray:
    """Pulse train filtered by a discrete reference model H_m(z^-1) (Sogo section 5, eq. (28)).

    :math:`y_m(i) = offset + g\\,H_m(z^{-1})\\,r(i)`, with r from :func:`pulse_train` and
    :math:`g = 1/H_m(1)` when ``normalize_dc_gain`` (so a long pulse settles at
    ``amplitude``), else 1. The filter starts at rest.

    Parameters
    ----------
    model_num, model_den : sequence of float
        H_m in ascending powers of z^-1, ``model_den[0] != 0`` (default: Sogo eq. (28),
        :data:`SOGO_HM_NUM` / :data:`SOGO_HM_DEN`). The model must be stable.
    normalize_dc_gain : bool, optional
        Scale H_m to unit DC gain (eq. (28) as printed has DC gain 980.1).
    """
    b, a = reference_model(model_num, model_den, normalize_dc_gain=normalize_dc_gain)
    r = pulse_train(
        amplitude=amplitude,
        pulse_period_s=pulse_period_s,
        duty=duty,
        period_s=period_s,
        num_periods=num_periods,
        start_s=start_s,
    )
    off = _finite("offset", offset)
    y = np.asarray(scipy.signal.lfilter(b, a, r), dtype=float)
    return off + y


def reference_model(
    model_num: Sequence[float] | FloatArray,
    model_den: Sequence[float] | FloatArray,
    *,
    normalize_dc_gain: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """(g·b, a) of a stable reference model H_m = b/a (ascending z^-1), g = 1/H_m(1) or 1.

    Raises
    ------
    ConfigError
        A zero leading denominator coefficient, an unstable model, or (normalising) a zero DC
        gain.
    """
    b = _poly("model_num", model_num)
    a = _poly("model_den", model_den)
    if a[0] == 0.0:
        raise ConfigError("model_den: the leading coefficient (z^0) must be nonzero")
    poles = np.roots(a) if a.size > 1 else np.zeros(0)
    if poles.size and float(np.max(np.abs(poles))) >= 1.0:
        raise ConfigError(
            f"model_den: the reference model must be stable, poles {np.round(poles, 6).tolist()}"
        )
    gain = 1.0
    if normalize_dc_gain:
        g = dc_gain(b, a)
        if g == 0.0:
            raise ConfigError("model_num: the DC gain is zero and cannot be normalised")
        gain = 1.0 / g
    return b * gain, a


def from_csv(
    path: str | Path,
    *,
    period_s: float,
    num_periods: int,
    time_column: str = "time_s",
    value_column: str = "value",
    offset: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Reference from a CSV table of (time, value), linearly interpolated onto i·T.

    The file has either a header row naming ``time_column`` and ``value_column`` (other
    columns ignored) or no header and exactly the two columns time, value. Times in s,
    strictly increasing; values in output units. Before the first time the first value is
    held, after the last time the last value.

    Raises
    ------
    ConfigError
        ``path: ...`` naming the file and line when the file is missing or unreadable, a
        column is missing, a field is not a finite number, there are fewer than two rows, or
        the times are not strictly increasing.
    """
    t = time_grid(period_s=period_s, num_periods=num_periods, first=first)
    off = _finite("offset", offset)
    times, values = read_table(path, time_column=time_column, value_column=value_column)
    return off + np.interp(t, times, values)


def read_table(
    path: str | Path, *, time_column: str = "time_s", value_column: str = "value"
) -> tuple[FloatArray, FloatArray]:
    """The (times, values) of a reference CSV (the format and the errors of :func:`from_csv`)."""
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = [
                (k + 1, row)
                for k, row in enumerate(csv.reader(fh))
                if row and not (len(row) == 1 and not row[0].strip())
            ]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ConfigError(f"path: cannot read {p}: {err}") from err
    if not rows:
        raise ConfigError(f"path: {p} is empty")

    def _is_number(field: str) -> bool:
        try:
            float(field)
        except ValueError:
            return False
        return True

    first_line, first = rows[0]
    if not all(_is_number(f) for f in first):
        header = [f.strip() for f in first]
        for col in (time_column, value_column):
            if col not in header:
                raise ConfigError(f"path: {p} line {first_line}: no column {col!r} in {header}")
        it, iv = header.index(time_column), header.index(value_column)
        data_rows = rows[1:]
    else:
        if len(first) != 2:
            raise ConfigError(
                f"path: {p} line {first_line}: without a header the file needs exactly two "
                f"columns (time_s, value), got {len(first)}"
            )
        it, iv = 0, 1
        data_rows = rows
    times: list[float] = []
    values: list[float] = []
    for line, row in data_rows:
        try:
            tv = float(row[it])
            vv = float(row[iv])
        except (IndexError, ValueError) as err:
            raise ConfigError(f"path: {p} line {line}: not a (time, value) number pair") from err
        if not (math.isfinite(tv) and math.isfinite(vv)):
            raise ConfigError(f"path: {p} line {line}: values must be finite")
        if times and tv <= times[-1]:
            raise ConfigError(f"path: {p} line {line}: times must be strictly increasing")
        times.append(tv)
        values.append(vv)
    if len(times) < 2:
        raise ConfigError(f"path: {p} needs at least two data rows, got {len(times)}")
    return np.asarray(times), np.asarray(values)


def min_jerk_move(
    *,
    amplitude: float,
    move_time_s: float,
    period_s: float,
    num_periods: int,
    start_s: float = 0.0,
    dwell_s: float | None = None,
    offset: float = 0.0,
    first: int = 0,
) -> FloatArray:
    """Minimum-jerk point-to-point move :math:`\\Delta (10 s^3 - 15 s^4 + 6 s^5)`, s = (t-t_0)/t_m.

    Position, velocity and acceleration are continuous (zero at both ends); the peak velocity
    is :math:`1.875\\,\\Delta/t_m`, the peak acceleration :math:`5.77\\,\\Delta/t_m^2`.

    Parameters
    ----------
    amplitude : float
        Move distance Δ, output units (rad for the DD motor).
    move_time_s : float
        t_m, s (> 0).
    start_s : float, optional
        t_0, s.
    dwell_s : float or None, optional
        None (default): one move, then hold. A number >= 0: back and forth forever: move
        out, rest ``dwell_s``, move back, rest, ... (as ``hil.config.run``'s ``move`` kind).
    offset : float, optional
        Starting position, output units.
    """
    t = time_grid(period_s=period_s, num_periods=num_periods, first=first)
    a = _finite("amplitude", amplitude)
    tm = _positive("move_time_s", move_time_s)
    t0 = _nonneg("start_s", start_s)
    dw = None if dwell_s is None else _nonneg("dwell_s", dwell_s)
    off = _finite("offset", offset)

    def shape(tau: FloatArray) -> FloatArray:
        s = np.clip(tau / tm, 0.0, 1.0)
        return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))

    rel = np.maximum(t - t0, 0.0)
    if dw is None:
        return off + a * shape(rel)
    cycle = 2.0 * (tm + dw)
    phase = np.mod(rel, cycle)
    out = shape(phase)
    back = phase >= tm + dw
    out[back] = 1.0 - shape(phase[back] - (tm + dw))
    return off + a * out
