"""The reference y_m of a run: its ``[reference]`` section and the one dispatch by kind.

The generators themselves are in :mod:`hil.trajectories`. The kinds
(:data:`ReferenceKind`; :func:`from_config` builds one from a ``[reference]`` section):

- ``step``, ``sine``, ``step_sine`` (Mizuno section 6 uses a step plus a sinusoid);
- ``pulse_train``: Sogo section 5: unit pulses of period 4 s, duty 50 %, through
  :math:`H_m(z) = (z-0.01)^2/(z-0.9)^3` (Sogo eq. (28)), whose DC gain as printed is
  :math:`0.99^2/0.1^3 = 980.1`; it is normalised to 1 (docs/papers.md, errata);
- ``csv``: a (time, value) table linearly interpolated;
- ``move``: a smooth point-to-point move for the DD motor demo.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple, get_args

import numpy as np
import scipy.signal
from pydantic import Field

from hil.errors import ConfigError
from hil.schema import Float, Floats, NonNegFloat, PosFloat, Str, check_stable, section
from hil.trajectories import (
    FloatArray,
    dc_gain,
    from_csv,
    min_jerk_move,
    pulse_train_through_model,
    sine,
    step,
    step_sine,
)

__all__ = [
    "REFERENCE_KINDS",
    "ReferenceConfig",
    "ReferenceKind",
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


def build_reference(kind: str, *, period_s: float, num_periods: int, **params: Any) -> FloatArray:
    """Build a reference array by kind name with the kind's keyword arguments.

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCE_KINDS`.
    period_s, num_periods : float, int
        Sampling grid.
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
    accepted = {k for k in sig.parameters if k not in ("period_s", "num_periods")}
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
        and k not in ("period_s", "num_periods")
        and k not in params
    ]
    if missing:
        raise ConfigError(f"{missing[0]}: required for reference kind {kind!r}")
    return builder(period_s=period_s, num_periods=num_periods, **params)
