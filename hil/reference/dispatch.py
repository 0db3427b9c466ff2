"""The reference y_m of a run: its ``[reference]`` section and the one dispatch by kind.

The generators themselves are in :mod:`hil.reference.trajectories`. The kinds
(:data:`ReferenceKind`; :func:`from_config` builds one from a ``[reference]`` section):

- ``step``, ``sine``, ``step_sine`` (Mizuno section 6 uses a step plus a sinusoid);
- ``pulse_train``: Sogo section 5: unit pulses of period 4 s, duty 50 %, through
  :math:`H_m(z) = (z-0.01)^2/(z-0.9)^3` (Sogo eq. (28)), whose DC gain as printed is
  :math:`0.99^2/0.1^3 = 980.1`; it is normalised to 1 (docs/papers.md, errata);
- ``csv``: a (time, value) table linearly interpolated;
- ``move``: a smooth point-to-point move for the DD motor demo.

Two ways to get the values: :func:`from_config` returns one array (``hil sim``, sweeps:
offline, bounded by validation); :class:`ReferenceStream` computes them a chunk at a time,
holding a fixed-size window whatever the run's length (``hil run``, ``hil demo``: a day at
2 ms would be a 350 MB array), with the same floating-point operations, so the same bits.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple, Protocol, get_args, runtime_checkable

import numpy as np
import scipy.signal
from pydantic import Field

from hil.errors import ConfigError
from hil.reference.trajectories import (
    FloatArray,
    check_grid,
    dc_gain,
    from_csv,
    min_jerk_move,
    pulse_train,
    pulse_train_through_model,
    read_table,
    reference_model,
    sine,
    step,
    step_sine,
    time_grid,
)
from hil.schema import Float, Floats, NonNegFloat, PosFloat, Str, check_stable, section

__all__ = [
    "DEFAULT_CHUNK",
    "REFERENCE_KINDS",
    "ArrayReference",
    "ReferenceConfig",
    "ReferenceKind",
    "ReferenceSource",
    "ReferenceStream",
    "build_reference",
    "config_field",
    "from_config",
]

#: The kinds of reference (``[reference] kind``); :data:`_KINDS` gives each its generator.
ReferenceKind = Literal["step", "sine", "step_sine", "pulse_train", "csv", "move"]

class _Kind(NamedTuple):
    """A reference kind: its generator and, per generator argument, the config field."""

    generator: Callable[..., FloatArray]
    fields: Mapping[str, str]


#: Every kind, once: the generator and where its arguments come from in ``[reference]``.
_KINDS: dict[ReferenceKind, _Kind] = {
    "step": _Kind(step, {"amplitude": "amplitude", "start_s": "start_s", "offset": "offset"}),
    "sine": _Kind(
        sine,
        {"amplitude": "amplitude", "freq_hz": "frequency_hz", "start_s": "start_s",
         "offset": "offset"},
    ),
    "step_sine": _Kind(
        step_sine,
        {"step_amplitude": "amplitude", "sine_amplitude": "sine_amplitude",
         "freq_hz": "frequency_hz", "start_s": "start_s", "offset": "offset"},
    ),
    "pulse_train": _Kind(
        pulse_train_through_model,
        {"amplitude": "amplitude", "pulse_period_s": "pulse_period_s", "duty": "duty",
         "start_s": "start_s", "offset": "offset", "model_num": "model_num",
         "model_den": "model_den"},
    ),
    "csv": _Kind(from_csv, {"path": "path", "offset": "offset"}),
    "move": _Kind(
        min_jerk_move,
        {"amplitude": "amplitude", "move_time_s": "move_time_s", "start_s": "start_s",
         "dwell_s": "dwell_s", "offset": "offset"},
    ),
}

#: Kind names accepted by :func:`build_reference` (the values of :data:`ReferenceKind`).
REFERENCE_KINDS: tuple[str, ...] = get_args(ReferenceKind)

#: ``[reference]`` fields every kind uses.
_COMMON_FIELDS = frozenset({"kind", "units", "model_num", "model_den"})


@section
class ReferenceConfig:
    """``[reference]``: the trajectory y_m, in ``units`` (output units; rad for the DD motor).

    step: ``amplitude`` from ``start_s``; sine: ``amplitude``·sin(2π ``frequency_hz`` t);
    step_sine: their sum (``sine_amplitude``); pulse_train: ``amplitude`` pulses of
    ``pulse_period_s`` with ``duty``; csv: ``path`` (``time_s``,``value`` columns); move:
    minimum-jerk moves of ``amplitude`` lasting ``move_time_s`` from ``start_s``, back and
    forth with ``dwell_s`` rests. ``model_num``/``model_den`` (ascending z^-1, DC gain
    normalised to 1): y_m is the chosen kind through that discrete model H_m, starting at
    rest. A field the kind does not use is an error.
    """

    kind: ReferenceKind = "step"
    units: Str = "rad"
    amplitude: Float = 1.0
    offset: Float = 0.0
    start_s: NonNegFloat = 0.0
    frequency_hz: PosFloat = 1.0
    sine_amplitude: Float = 0.0
    pulse_period_s: PosFloat = 4.0
    duty: Annotated[Float, Field(gt=0.0, lt=1.0)] = 0.5
    model_num: Floats = ()
    model_den: Floats = ()
    path: Str | None = None
    move_time_s: PosFloat = 1.0
    dwell_s: NonNegFloat = 0.0

    def check(self) -> Iterator[tuple[str, str]]:
        if self.model_den and self.model_den[0] != 1.0:
            yield "model_den", "must be monic (model_den[0] = 1, ascending powers of z^-1)"
        if bool(self.model_num) != bool(self.model_den):
            yield "model_num", "give both model_num and model_den"
        if self.model_den:
            unstable = check_stable("the reference model H_m", self.model_den)
            if unstable:
                yield "model_den", unstable
            num, den = np.asarray(self.model_num), np.asarray(self.model_den)
            if abs(float(np.sum(den))) > 1e-12 and float(np.sum(num)) == 0.0:
                yield "model_num", "H_m needs a non-zero DC gain"
        if self.kind == "csv" and self.path is None:
            yield "path", "required for kind = csv"
        used = _COMMON_FIELDS | set(_KINDS[self.kind].fields.values())
        defaults = type(self)()
        for f in dataclasses.fields(self):
            if f.name not in used and getattr(self, f.name) != getattr(defaults, f.name):
                yield f.name, f"not used by reference.kind = {self.kind}"


def config_field(kind: str, argument: str) -> str | None:
    """The ``[reference]`` field that gives ``argument`` of kind ``kind``'s generator."""
    entry = _KINDS.get(kind)  # type: ignore[call-overload]
    return None if entry is None else entry.fields.get(argument)


def from_config(
    ref: ReferenceConfig, *, period_s: float, num_periods: int, base_dir: str | Path = "."
) -> FloatArray:
    """y_m(i) at t_i = i·T, i = 0..num_periods−1, for a ``[reference]`` section.

    ``path`` resolves against ``base_dir``. pulse_train: Sogo section 5 pulses through H_m
    (erratum: eq. 28 as printed has DC gain 980; it is normalised to 1), without a model the
    raw pulses. Any other kind with a model is filtered through H_m (unit DC gain, at rest at
    y_m(0)): a smooth y_m the plant can follow (the MRACS makes y follow y_m itself, eq. 22,
    not A*'s response).
    """
    kind = _KINDS[ref.kind]
    params = {arg: getattr(ref, name) for arg, name in kind.fields.items()}
    if ref.kind == "csv":
        path = Path(str(ref.path))
        params["path"] = path if path.is_absolute() else Path(base_dir) / path
    model = bool(ref.model_den)
    if ref.kind == "pulse_train" and not model:
        params.update(model_num=(1.0,), model_den=(1.0,))  # H_m = 1: the raw pulses
    y = build_reference(ref.kind, period_s=period_s, num_periods=num_periods, **params)
    if model and ref.kind != "pulse_train":
        gain = dc_gain(ref.model_num, ref.model_den)
        if not math.isfinite(gain) or gain == 0.0:
            raise ConfigError("reference.model_num: H_m needs a finite, non-zero DC gain")
        num = np.asarray(ref.model_num, dtype=float) / gain
        den = np.asarray(ref.model_den, dtype=float)
        y0 = float(y[0])
        y = y0 + scipy.signal.lfilter(num, den, np.asarray(y, dtype=float) - y0)
    return np.ascontiguousarray(y, dtype=float)


def build_reference(
    kind: str, *, period_s: float, num_periods: int, first: int = 0, **params: Any
) -> FloatArray:
    """Build a reference array by kind name with the kind's keyword arguments.

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCE_KINDS`.
    period_s, num_periods : float, int
        Sampling grid.
    first : int
        Period of the first sample (the generators are elementwise in t).
    **params
        The generator's own keyword arguments (``csv`` takes ``path``).

    Raises
    ------
    ConfigError
        Unknown kind (``kind: ...``), unknown or missing parameters (named), bad values.
    """
    entry = _KINDS.get(kind)  # type: ignore[call-overload]
    if entry is None:
        raise ConfigError(f"kind: must be one of {list(REFERENCE_KINDS)}, got {kind!r}")
    builder = entry.generator
    sig = inspect.signature(builder)
    grid = ("period_s", "num_periods", "first")
    accepted = {k for k in sig.parameters if k not in grid}
    unknown = sorted(set(params) - accepted)
    if unknown:
        raise ConfigError(
            f"{unknown[0]}: not a parameter of reference kind {kind!r} "
            f"(accepted: {sorted(accepted)})"
        )
    missing = [
        k
        for k, prm in sig.parameters.items()
        if prm.default is inspect.Parameter.empty
        and k not in grid
        and k not in params
    ]
    if missing:
        raise ConfigError(f"{missing[0]}: required for reference kind {kind!r}")
    if "first" in sig.parameters:
        params["first"] = first
    elif first:
        raise ValueError(f"reference kind {kind!r} has a state: generate it from period 0")
    return builder(period_s=period_s, num_periods=num_periods, **params)


# --------------------------------------------------------------------------------------------
# The reference of a real-time run: a fixed-size window, computed a chunk at a time
# --------------------------------------------------------------------------------------------

#: Periods computed at a time by :class:`ReferenceStream`: 0.5 s of run at 2 ms, 2 KB, and
#: 10–45 µs of numpy per chunk on a 2-core VM (mostly fixed cost: larger chunks cost more per
#: call, smaller ones more often), a small share of one period on the real-time path.
DEFAULT_CHUNK = 256


@runtime_checkable
class ReferenceSource(Protocol):
    """y_m as :class:`hil.realtime.controller.Controller` reads it: a window, and a slow path.

    ``buf[k - lo]`` is y_m(k) for ``lo <= k < lo + size``; :meth:`value` gives any y_m(k)
    (held at ``first_value`` before 0 and at the last sample after the end) and may move the
    window forward. :meth:`retain` asks that the window keep that many samples behind the
    newest one.
    """

    lo: int
    size: int
    buf: memoryview
    first_value: float

    def value(self, k: int) -> float: ...

    def retain(self, periods: int) -> None: ...


class ArrayReference:
    """A precomputed reference as a :class:`ReferenceSource` (one window: the array)."""

    def __init__(self, values: Sequence[float] | FloatArray) -> None:
        arr = np.ascontiguousarray(np.asarray(values, dtype=float).ravel())
        if arr.size == 0:
            raise ConfigError("reference: must have at least one sample")
        self.array = arr
        self.lo = 0
        self.size = int(arr.size)
        # A memoryview gives Python floats like a list, at 8 bytes per sample instead of 32.
        self.buf: memoryview = arr.data
        self.first_value = float(arr[0])

    def value(self, k: int) -> float:
        return float(self.buf[min(max(k, 0), self.size - 1)])

    def retain(self, periods: int) -> None:
        """Nothing to do: the whole array is the window."""


@dataclass
class _Cursor:
    """Where a generation is: the next period, and the state of the reference model."""

    next: int = 0
    zi: FloatArray | None = None  # IIR: lfilter's state
    hist: FloatArray | None = None  # FIR: the last len(b) - 1 inputs


@dataclass(frozen=True)
class _Plan:
    """y_m over [first, first + count) as :func:`from_config` computes it over [0, N).

    ``segment`` gives the kind's own samples (elementwise in t). With a model (b, a), the
    output is ``post + lfilter(b, a, x - pre)`` (``pre`` None: x itself), its state carried
    from chunk to chunk: lfilter's ``zi`` runs the very recursion of one call, and an FIR
    model (a of length 1, computed by ``np.convolve``) is given its len(b) - 1 previous
    inputs, so that each output is the same full dot product.
    """

    segment: Callable[[int, int], FloatArray]
    b: FloatArray | None = None
    a: FloatArray | None = None
    pre: float | None = None
    post: float = 0.0

    @property
    def stateless(self) -> bool:
        return self.b is None

    def generate(self, cur: _Cursor, count: int) -> FloatArray:
        x = self.segment(cur.next, count)
        cur.next += count
        b, a = self.b, self.a
        if b is None or a is None:
            return x
        if self.pre is not None:
            x = np.asarray(x, dtype=float) - self.pre
        if a.size > 1:
            if cur.zi is None:
                cur.zi = np.zeros(max(a.size, b.size) - 1)
            y, cur.zi = scipy.signal.lfilter(b, a, x, zi=cur.zi)
        else:
            lag = b.size - 1
            xe = x if cur.hist is None else np.concatenate((cur.hist, x))
            y = scipy.signal.lfilter(b, a, xe)[xe.size - x.size :]
            cur.hist = xe[xe.size - lag :] if lag else xe[:0]
        return self.post + np.asarray(y, dtype=float)


def _plan(ref: ReferenceConfig, *, period_s: float, base_dir: str | Path) -> _Plan:
    """The :class:`_Plan` of a ``[reference]`` section (the branches of :func:`from_config`)."""
    kind = _KINDS[ref.kind]
    params = {arg: getattr(ref, name) for arg, name in kind.fields.items()}
    model = bool(ref.model_den)
    if ref.kind == "pulse_train":
        # pulse_train_through_model: offset + lfilter(g·b, a, raw pulses); without a model
        # H_m = 1 (the raw pulses, through the same FIR path).
        num = ref.model_num if model else (1.0,)
        den = ref.model_den if model else (1.0,)
        b, a = reference_model(num, den, normalize_dc_gain=True)
        pulses = {k: v for k, v in params.items() if k not in ("model_num", "model_den",
                                                                "offset")}

        def raw(first: int, count: int) -> FloatArray:
            return pulse_train(period_s=period_s, num_periods=count, first=first, **pulses)

        return _Plan(raw, b=b, a=a, post=float(ref.offset))
    if ref.kind == "csv":
        path = Path(str(ref.path))
        times, values = read_table(path if path.is_absolute() else Path(base_dir) / path)
        off = float(ref.offset)

        def segment(first: int, count: int) -> FloatArray:
            t = time_grid(period_s=period_s, num_periods=count, first=first)
            return off + np.interp(t, times, values)
    else:
        build_reference(ref.kind, period_s=period_s, num_periods=1, **params)  # names checked
        generator = kind.generator

        def segment(first: int, count: int) -> FloatArray:
            return generator(period_s=period_s, num_periods=count, first=first, **params)

    if not model:
        return _Plan(segment)
    gain = dc_gain(ref.model_num, ref.model_den)
    if not math.isfinite(gain) or gain == 0.0:
        raise ConfigError("reference.model_num: H_m needs a finite, non-zero DC gain")
    y0 = float(segment(0, 1)[0])
    return _Plan(segment, b=np.asarray(ref.model_num, dtype=float) / gain,
                 a=np.asarray(ref.model_den, dtype=float), pre=y0, post=y0)


class ReferenceStream:
    """y_m(i), i = 0..num_periods−1, then held: :func:`from_config`'s values, chunk by chunk.

    Memory is a window of about two chunks (:data:`DEFAULT_CHUNK`), whatever ``num_periods``:
    a day's run costs what a second's does. Reading forward (as the control loop does) only
    ever computes the next chunk; reading behind the window (never in the loop) recomputes
    from period 0 without moving it.

    Parameters
    ----------
    ref : ReferenceConfig
        The ``[reference]`` section.
    period_s : float
        Control period T, s.
    num_periods : int
        Samples before the hold (as :func:`from_config`'s ``num_periods``).
    base_dir : str or Path
        Where a relative csv ``path`` resolves.
    chunk : int
        Periods computed at a time.

    Raises
    ------
    ConfigError
        As :func:`from_config` (the first chunk is computed here).
    """

    def __init__(
        self,
        ref: ReferenceConfig,
        *,
        period_s: float,
        num_periods: int,
        base_dir: str | Path = ".",
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        _, self.num_periods, _ = check_grid(period_s=period_s, num_periods=num_periods)
        self._plan = _plan(ref, period_s=period_s, base_dir=base_dir)
        fir = self._plan.a is not None and self._plan.a.size == 1
        lag = self._plan.b.size if fir and self._plan.b is not None else 0
        self.chunk = max(int(chunk), lag, 1)  # an FIR chunk holds its whole history
        self._keep = 1
        self._cursor = _Cursor()
        self._array: FloatArray = np.zeros(0)
        self.lo = 0
        self.size = 0
        self.buf: memoryview = self._array.data
        #: y_m(num_periods − 1), held after the end; None until the stream gets there.
        self.last_value: float | None = None
        self._advance()
        self.first_value = float(self._array[0])

    def retain(self, periods: int) -> None:
        """Keep at least ``periods`` samples behind the newest in the window (the law's
        delay d reads y_m(i + d) and the metrics y_m(i))."""
        self._keep = max(self._keep, int(periods))

    def value(self, k: int) -> float:
        """y_m(k), moving the window forward if k is past it."""
        if k < 0:
            return self.first_value
        if k >= self.num_periods:
            while self.last_value is None:
                self._advance()
            return self.last_value
        if k < self.lo:
            return self._replay(k)
        end = self.lo + self.size
        if k >= end + self.chunk and self._plan.stateless:
            self._cursor.next = k  # nothing carries over: start the window at k
            self.size = 0
        while k >= self.lo + self.size:
            self._advance()
        return float(self.buf[k - self.lo])

    def values(self, first: int, count: int) -> FloatArray:
        """y_m(first .. first+count−1) as an array (a slow path: tests, tools)."""
        return np.array([self.value(k) for k in range(first, first + count)])

    def _advance(self) -> None:
        cur = self._cursor
        start = cur.next
        new = self._plan.generate(cur, min(self.chunk, self.num_periods - start))
        keep = min(self._keep, self.size)
        if keep:
            arr = np.concatenate((self._array[self.size - keep : self.size], new))
        else:
            arr = new
        self._array = np.ascontiguousarray(arr, dtype=float)
        self.buf = self._array.data
        self.lo = start - keep
        self.size = int(self._array.size)
        if cur.next >= self.num_periods:
            self.last_value = float(self._array[-1])

    def _replay(self, k: int) -> float:
        cur = _Cursor()
        step = self.chunk
        if self._plan.stateless:
            cur.next, step = k, 1
        while True:
            start = cur.next
            chunk = self._plan.generate(cur, min(step, self.num_periods - start))
            if k < cur.next:
                return float(chunk[k - start])
