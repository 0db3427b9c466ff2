"""Run configuration: one TOML file describes a simulation (``hil sim``) or a run (``hil run``).

The file is parsed with :mod:`tomllib` and validated *up front*: every bad field is reported by
its dotted name (``control.period_s: must be > 0``) in one :class:`~hil.errors.ConfigError`, and
unknown keys are errors too (they are almost always typos). The result is a tree of frozen
dataclasses; :meth:`RunConfig.to_dict` gives the resolved configuration (defaults filled in) for
storing with a run's telemetry.

Sections
--------
``[plant]``
    Either ``preset = "DMB1045"`` (the DD motor of Mizuno Table 1; options ``friction``,
    ``current_lag``) or ``num``/``den``: continuous G(s) coefficients in *descending* powers of s
    (as scipy takes them) plus ``dead_time_s``. Optional ``[plant.change]`` ``{at_s, num, den}``
    switches G(s) at a time (state-continuous), optional ``[plant.relocation]`` ``{tau_s}`` or
    ``{q, p}`` puts Sogo's zero-relocation post-filter C(s) = (s − q)/(s − p) (Sogo eqs. 21–22)
    between the hold and the plant.
``[control]``
    ``period_s`` (T), ``n`` (sub-period inputs), ``delay_periods`` (d, Mizuno eq. 6),
    ``law`` = ``"mracs" | "amf" | "pid" | "naive_mrac"`` and the law's design parameters.
    Polynomials in z^-1 are lists in *ascending* powers of z^-1 (``a_star = [1, -1.4, 0.49]``).
    ``torque_limit_nm`` is in plant input units (N·m for the DD motor). ``on_unstable_zero``
    (``"hold"``/``"flag"``): what the MRACS/AMF do with an estimate whose cancelled zeros left
    the unit circle (``"flag"`` reproduces the unguarded controllers of the papers).
``[estimator]``
    RLS (Mizuno eqs. 38–41): ``lambda1``, ``lambda2``, ``p0`` (P(0) = p0·I), ``dead_zone``
    (δ, in output units: rad for the DD motor), initial estimates ``theta0`` (a list, or the
    strings ``"true"`` / ``"scaled"`` with ``theta0_scale``), covariance band
    ``trace_min``/``trace_max``.
``[reference]``
    ``kind`` = ``step | sine | step_sine | pulse_train | csv | move`` with its parameters, in output
    units (``units`` states them; rad for the DD motor).
``[disturbance]``
    Load-inertia step (``load_inertia_factor`` at ``load_step_at_s``), output noise
    (``output_noise_std``, output units), a torque disturbance (``torque_nm`` from ``torque_at_s``).
``[sim]``
    ``duration_s``, metric window ``metric_start_s``/``metric_end_s``, ``wire`` (model the drive's
    double buffer and the int16 mN·m / encoder-count quantisation; needs ``delay_periods = 2``),
    divergence bounds, ``seed``.
``[bus]``, ``[drive]``, ``[timing]``, ``[telemetry]``
    Used by ``hil run`` / ``hil demo`` only.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

__all__ = [
    "LAWS",
    "PRESETS",
    "REFERENCE_KINDS",
    "BusConfig",
    "ControlConfig",
    "DisturbanceConfig",
    "DriveConfig",
    "EstimatorConfig",
    "PidConfig",
    "PlantChange",
    "PlantConfig",
    "ReferenceConfig",
    "RelocationConfig",
    "RunConfig",
    "SimConfig",
    "TelemetryConfig",
    "TimingConfig",
    "load_config",
    "parse_config",
]

LAWS = ("mracs", "amf", "pid", "naive_mrac")
PRESETS = ("DMB1045",)
REFERENCE_KINDS = ("step", "sine", "step_sine", "pulse_train", "csv", "move")
OVERRUN_POLICIES = ("warn", "hold", "torque_off")
ANTI_WINDUP = ("clamp", "back_calculation", "none")
UNSTABLE_ZERO_POLICIES = ("hold", "flag")
THETA0_MODES = ("true", "scaled", "zero")
#: Relative degree of each preset's rigid-body model (torque -> angle: 1/(J s^2)).
_PRESET_RELATIVE_DEGREE = {"DMB1045": 2}


# --------------------------------------------------------------------------------------------
# Dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlantChange:
    """A switch of G(s) at ``at_s`` (state-continuous), e.g. Sogo section 5 (T: 0.123 -> 1.23 s)."""

    at_s: float
    num: tuple[float, ...]
    den: tuple[float, ...]


@dataclass(frozen=True)
class RelocationConfig:
    """Sogo's zero-relocation post-filter C(s) = (s − q)/(s − p) (eq. 21).

    Either ``tau_s`` (q = −1/τ, p = −4/τ − (p1 + p2), eq. 22) or explicit ``q``, ``p`` (1/s).
    """

    tau_s: float | None = None
    q: float | None = None
    p: float | None = None


@dataclass(frozen=True)
class PlantConfig:
    """The controlled plant; see the module docstring for the two forms."""

    preset: str | None = None
    num: tuple[float, ...] = ()
    den: tuple[float, ...] = ()
    dead_time_s: float = 0.0
    friction: bool = True
    current_lag: bool = True
    change: PlantChange | None = None
    relocation: RelocationConfig | None = None

    @property
    def relative_degree(self) -> int:
        """Relative degree of G(s) (the preset's rigid-body model for presets)."""
        if self.preset is not None:
            return _PRESET_RELATIVE_DEGREE[self.preset]
        return _degree(self.den) - _degree(self.num)


@dataclass(frozen=True)
class PidConfig:
    """Fixed-gain PD/PID baseline tuning (see :class:`hil.adaptive.baselines.PidPositionLaw`).

    ``bandwidth_hz`` is the closed-loop natural frequency ω_c/2π; ``inertia_kg_m2`` defaults to
    the preset's rotor inertia. ``ki_ratio`` = K_i / (K_p ω_c) (0 gives PD).
    """

    bandwidth_hz: float = 20.0
    zeta: float = 1.0
    ki_ratio: float = 0.0
    inertia_kg_m2: float | None = None
    velocity_feedforward: bool = True
    anti_windup: str = "clamp"


@dataclass(frozen=True)
class ControlConfig:
    """Period, sub-period inputs, delay and the law with its design parameters."""

    period_s: float
    n: int = 1
    delay_periods: int = 1
    law: str = "mracs"
    a_star: tuple[float, ...] = (1.0,)
    b_star: tuple[float, ...] = (1.0,)
    omega: tuple[float, ...] = (1.0, -1.0)
    relative_degree: int | None = None
    input_difference: bool = True
    poles: tuple[float, ...] = ()
    model_order: int | None = None
    torque_limit_nm: float | None = None
    on_unstable_zero: str = "hold"
    pid: PidConfig = field(default_factory=PidConfig)


@dataclass(frozen=True)
class EstimatorConfig:
    """RLS settings (Mizuno eqs. 38–41); ``dead_zone`` in output units."""

    lambda1: float = 1.0
    lambda2: float = 1.0
    p0: float = 100.0
    dead_zone: float = 0.0
    theta0: tuple[float, ...] | str = "scaled"
    theta0_scale: float = 0.5
    trace_min: float | None = None
    trace_max: float | None = None
    adaptive: bool = True


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference trajectory y_m, in ``units`` (output units).

    step: ``amplitude`` from ``start_s``; sine: ``amplitude``·sin(2π ``frequency_hz`` t);
    step_sine: their sum (``sine_amplitude``); pulse_train: ``amplitude`` pulses of
    ``pulse_period_s`` with ``duty`` through the discrete model ``model_num``/``model_den``
    (ascending z^-1, DC gain normalised to 1); csv: ``path`` (``time_s``,``value`` columns);
    move: smooth point-to-point move of ``amplitude`` lasting ``move_time_s`` from ``start_s``.
    """

    kind: str = "step"
    units: str = "rad"
    amplitude: float = 1.0
    offset: float = 0.0
    start_s: float = 0.0
    frequency_hz: float = 1.0
    sine_amplitude: float = 0.0
    pulse_period_s: float = 4.0
    duty: float = 0.5
    model_num: tuple[float, ...] = ()
    model_den: tuple[float, ...] = ()
    path: str | None = None
    move_time_s: float = 1.0
    dwell_s: float = 0.0


@dataclass(frozen=True)
class DisturbanceConfig:
    """Disturbances; ``output_noise_std`` in output units, torques in plant input units."""

    load_inertia_factor: float = 1.0
    load_step_at_s: float | None = None
    output_noise_std: float = 0.0
    torque_nm: float = 0.0
    torque_at_s: float = 0.0


@dataclass(frozen=True)
class SimConfig:
    """Simulation length, metric window and the wire model (docs/architecture.md#timing-model)."""

    duration_s: float = 10.0
    metric_start_s: float = 0.0
    metric_end_s: float | None = None
    wire: bool = False
    max_abs_y: float = 1e6
    max_abs_u: float = 1e12
    seed: int = 0


@dataclass(frozen=True)
class BusConfig:
    """CAN bus, python-can conventions (None: ``~/.canrc`` / ``CAN_INTERFACE``)."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    node_id: int = 1
    fd: bool = False


@dataclass(frozen=True)
class DriveConfig:
    """Drive configuration sent with CONFIGURE."""

    watchdog_periods: int = 5
    torque_limit_nm: float = 30.0
    heartbeat_timeout_s: float = 1.0


@dataclass(frozen=True)
class TimingConfig:
    """Real-time loop options; ``overrun_k`` consecutive misses trigger the policy."""

    overrun_policy: str = "warn"
    overrun_k: int = 3
    cpu: int | None = None
    gc_freeze: bool = True
    busy_wait: bool = False


@dataclass(frozen=True)
class TelemetryConfig:
    """Rerun telemetry: ``rrd`` path (None: no file)."""

    enabled: bool = True
    rrd: str | None = None


@dataclass(frozen=True)
class RunConfig:
    """A validated run configuration.

    ``source`` is the file it came from (or a label); relative paths in it resolve against
    ``base_dir``.
    """

    plant: PlantConfig
    control: ControlConfig
    estimator: EstimatorConfig
    reference: ReferenceConfig
    disturbance: DisturbanceConfig
    sim: SimConfig
    bus: BusConfig
    drive: DriveConfig
    timing: TimingConfig
    telemetry: TelemetryConfig
    source: str = "<mapping>"
    base_dir: str = "."

    @property
    def num_periods(self) -> int:
        """Number of control periods in ``sim.duration_s``."""
        return round(self.sim.duration_s / self.control.period_s)

    @property
    def relative_degree(self) -> int:
        """Relative degree the law is designed for (``control.relative_degree`` or the plant's)."""
        if self.control.relative_degree is not None:
            return self.control.relative_degree
        return self.plant.relative_degree

    def resolve_path(self, path: str) -> Path:
        """Resolve a path from the file against :attr:`base_dir`."""
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p

    def with_duration(self, duration_s: float) -> RunConfig:
        """A copy with another ``sim.duration_s`` (validated > 0).

        The metric window is kept where it fits: its start is capped at half the new
        duration and an end beyond the new duration becomes open (the run's end).
        """
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise ConfigError(f"sim.duration_s: must be > 0 (got {duration_s!r})")
        import dataclasses

        end = self.sim.metric_end_s
        if end is not None and end > duration_s:
            end = None
        start = min(self.sim.metric_start_s, duration_s * 0.5)
        sim = dataclasses.replace(
            self.sim, duration_s=duration_s, metric_start_s=start, metric_end_s=end
        )
        return dataclasses.replace(self, sim=sim)

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain TOML-compatible data (None values left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name in ("source", "base_dir"):
                continue
            out[f.name] = _plain(getattr(self, f.name))
        out["source"] = self.source
        return out


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        d: dict[str, Any] = {}
        for f in fields(value):
            v = getattr(value, f.name)
            if v is None:
                continue
            d[f.name] = _plain(v)
        return d
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def _degree(coeffs: Sequence[float]) -> int:
    """Degree of a polynomial in descending powers (leading zeros ignored)."""
    c = list(coeffs)
    while c and c[0] == 0.0:
        c.pop(0)
    return len(c) - 1


# --------------------------------------------------------------------------------------------
# Field readers: every problem is appended to one error list
# --------------------------------------------------------------------------------------------

_MISSING = object()


class _Section:
    """Reads typed fields from one table, collecting errors and flagging unknown keys."""

    def __init__(self, data: Any, name: str, errors: list[str]) -> None:
        self.name = name
        self.errors = errors
        self.used: set[str] = set()
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            errors.append(f"{name}: must be a table")
            data = {}
        self.data: Mapping[str, Any] = data

    def key(self, key: str) -> str:
        return f"{self.name}.{key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def err(self, key: str, message: str) -> None:
        self.errors.append(f"{self.key(key)}: {message}")

    def raw(self, key: str) -> Any:
        self.used.add(key)
        return self.data.get(key, _MISSING)

    def _check(
        self,
        key: str,
        value: float | int,
        gt: float | None,
        ge: float | None,
        lt: float | None,
        le: float | None,
    ) -> bool:
        for bound, ok, text in (
            (gt, lambda b: value > b, "> "),
            (ge, lambda b: value >= b, ">= "),
            (lt, lambda b: value < b, "< "),
            (le, lambda b: value <= b, "<= "),
        ):
            if bound is not None and not ok(bound):
                self.err(key, f"must be {text}{bound:g} (got {value!r})")
                return False
        return True

    def float_(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> Any:
        v = self.raw(key)
        if v is _MISSING:
            if default is _MISSING:
                self.err(key, "required")
                return math.nan
            return default
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.err(key, f"must be a number (got {v!r})")
            return default if default is not _MISSING else math.nan
        fv = float(v)
        if not math.isfinite(fv):
            self.err(key, f"must be finite (got {v!r})")
            return fv
        self._check(key, fv, gt, ge, lt, le)
        return fv

    def int_(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        ge: int | None = None,
        le: int | None = None,
    ) -> Any:
        v = self.raw(key)
        if v is _MISSING:
            if default is _MISSING:
                self.err(key, "required")
                return 0
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            self.err(key, f"must be an integer (got {v!r})")
            return default if default is not _MISSING else 0
        self._check(key, v, None, ge, None, le)
        return v

    def bool_(self, key: str, default: bool) -> bool:
        v = self.raw(key)
        if v is _MISSING:
            return default
        if not isinstance(v, bool):
            self.err(key, f"must be true or false (got {v!r})")
            return default
        return v

    def str_(self, key: str, default: Any = _MISSING, choices: Sequence[str] = ()) -> Any:
        v = self.raw(key)
        if v is _MISSING:
            if default is _MISSING:
                self.err(key, "required")
            return None if default is _MISSING else default
        if not isinstance(v, str):
            self.err(key, f"must be a string (got {v!r})")
            return None if default is _MISSING else default
        if choices and v not in choices:
            self.err(key, f"must be one of {', '.join(choices)} (got {v!r})")
            return None if default is _MISSING else default
        return v

    def floats(
        self, key: str, default: Any = _MISSING, *, min_len: int = 1
    ) -> Any:
        v = self.raw(key)
        if v is _MISSING:
            if default is _MISSING:
                self.err(key, "required")
                return ()
            return default
        if not isinstance(v, list) or not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in v
        ):
            self.err(key, f"must be a list of numbers (got {v!r})")
            return default if default is not _MISSING else ()
        out = tuple(float(x) for x in v)
        if len(out) < min_len:
            self.err(key, f"must have at least {min_len} element(s)")
        elif not all(math.isfinite(x) for x in out):
            self.err(key, "must contain finite numbers only")
        return out

    def table(self, key: str) -> _Section | None:
        v = self.raw(key)
        if v is _MISSING:
            return None
        return _Section(v, self.key(key), self.errors)

    def finish(self) -> None:
        for k in self.data:
            if k not in self.used:
                self.err(k, "unknown key")


# --------------------------------------------------------------------------------------------
# Section parsers
# --------------------------------------------------------------------------------------------


def _check_tf(s: _Section, num: tuple[float, ...], den: tuple[float, ...], prefix: str) -> None:
    """Strictly proper, non-degenerate G(s) = num/den (descending powers)."""
    if not num or not den:
        return
    if all(x == 0.0 for x in num):
        s.err(f"{prefix}num", "must not be all zeros")
    if all(x == 0.0 for x in den):
        s.err(f"{prefix}den", "must not be all zeros")
        return
    if _degree(den) < 1:
        s.err(f"{prefix}den", "degree must be >= 1")
    elif _degree(num) >= _degree(den):
        s.err(f"{prefix}num", "G(s) must be strictly proper: deg num < deg den")


def _parse_plant(data: Any, errors: list[str]) -> PlantConfig:
    s = _Section(data, "plant", errors)
    preset = s.str_("preset", None, PRESETS)
    has_tf = s.has("num") or s.has("den")
    num: tuple[float, ...] = ()
    den: tuple[float, ...] = ()
    if preset is not None and has_tf:
        s.err("preset", "give either preset or num/den, not both")
    if preset is None and not has_tf and not s.has("preset"):
        s.err("num", "required (or give plant.preset)")
    if has_tf:
        num = s.floats("num")
        den = s.floats("den")
        _check_tf(s, num, den, "")
    dead_time_s = s.float_("dead_time_s", 0.0, ge=0.0)
    if preset is not None and dead_time_s != 0.0:
        s.err("dead_time_s", "not supported with a preset")
    friction = s.bool_("friction", True)
    current_lag = s.bool_("current_lag", True)
    change = None
    ct = s.table("change")
    if ct is not None:
        if preset is not None:
            ct.err("at_s", "a transfer-function change needs plant.num/den, not a preset")
        at_s = ct.float_("at_s", gt=0.0)
        cnum = ct.floats("num")
        cden = ct.floats("den")
        _check_tf(ct, cnum, cden, "")
        if cden and den and _degree(cden) != _degree(den):
            ct.err("den", "must have the same degree as plant.den (state-continuous switch)")
        ct.finish()
        change = PlantChange(at_s=at_s, num=cnum, den=cden)
    relocation = None
    rt = s.table("relocation")
    if rt is not None:
        if preset is not None:
            rt.err("tau_s", "the relocation filter needs plant.num/den, not a preset")
        tau = rt.float_("tau_s", None, gt=0.0)
        q = rt.float_("q", None)
        p = rt.float_("p", None, lt=0.0)
        if tau is None and (q is None or p is None):
            rt.err("tau_s", "give tau_s, or both q and p")
        if tau is not None and (q is not None or p is not None):
            rt.err("tau_s", "give tau_s or q/p, not both")
        if tau is not None and den and _degree(den) != 2:
            rt.err("tau_s", "eq. (22) needs a second-order plant (deg plant.den = 2)")
        rt.finish()
        relocation = RelocationConfig(tau_s=tau, q=q, p=p)
    s.finish()
    return PlantConfig(
        preset=preset,
        num=num,
        den=den,
        dead_time_s=dead_time_s,
        friction=friction,
        current_lag=current_lag,
        change=change,
        relocation=relocation,
    )


def _parse_pid(s: _Section | None) -> PidConfig:
    if s is None:
        return PidConfig()
    cfg = PidConfig(
        bandwidth_hz=s.float_("bandwidth_hz", 20.0, gt=0.0),
        zeta=s.float_("zeta", 1.0, gt=0.0),
        ki_ratio=s.float_("ki_ratio", 0.0, ge=0.0),
        inertia_kg_m2=s.float_("inertia_kg_m2", None, gt=0.0),
        velocity_feedforward=s.bool_("velocity_feedforward", True),
        anti_windup=s.str_("anti_windup", "clamp", ANTI_WINDUP),
    )
    s.finish()
    return cfg


def _parse_control(data: Any, errors: list[str]) -> ControlConfig:
    s = _Section(data, "control", errors)
    period_s = s.float_("period_s", gt=0.0)
    n = s.int_("n", 1, ge=1, le=14)
    delay = s.int_("delay_periods", 1, ge=1, le=50)
    law = s.str_("law", "mracs", LAWS)
    a_star = s.floats("a_star", (1.0,))
    if a_star and a_star[0] != 1.0:
        s.err("a_star", f"must be monic: a_star[0] = 1 (got {a_star[0]!r})")
    b_star = s.floats("b_star", (1.0,))
    if b_star and b_star[0] == 0.0:
        s.err("b_star", "b_star[0] must be non-zero")
    omega = s.floats("omega", (1.0, -1.0))
    rd = s.int_("relative_degree", None, ge=1, le=10)
    input_difference = s.bool_("input_difference", True)
    poles = s.floats("poles", (), min_len=0)
    for k, pole in enumerate(poles):
        if not abs(pole) < 1.0:
            s.err("poles", f"pole {k} = {pole!r} must lie inside the unit circle")
    model_order = s.int_("model_order", None, ge=1, le=10)
    limit = s.float_("torque_limit_nm", None, gt=0.0)
    on_unstable_zero = s.str_("on_unstable_zero", "hold", UNSTABLE_ZERO_POLICIES)
    pid = _parse_pid(s.table("pid"))
    if law == "amf" and not poles:
        s.err("poles", "required for law = amf (feedback poles π_k, Sogo eq. 27)")
    s.finish()
    return ControlConfig(
        period_s=period_s,
        n=n,
        delay_periods=delay,
        law=law,
        a_star=a_star,
        b_star=b_star,
        omega=omega,
        relative_degree=rd,
        input_difference=input_difference,
        poles=poles,
        model_order=model_order,
        torque_limit_nm=limit,
        on_unstable_zero=on_unstable_zero,
        pid=pid,
    )


def _parse_estimator(data: Any, errors: list[str]) -> EstimatorConfig:
    s = _Section(data, "estimator", errors)
    lambda1 = s.float_("lambda1", 1.0, gt=0.0, le=1.0)
    lambda2 = s.float_("lambda2", 1.0, ge=0.0, lt=2.0)
    p0 = s.float_("p0", 100.0, gt=0.0)
    dead_zone = s.float_("dead_zone", 0.0, ge=0.0)
    raw = s.raw("theta0")
    theta0: tuple[float, ...] | str = "scaled"
    if raw is not _MISSING:
        if isinstance(raw, str):
            if raw not in THETA0_MODES:
                s.err("theta0", f"must be a list of numbers or one of {', '.join(THETA0_MODES)}")
            else:
                theta0 = raw
        else:
            s.used.discard("theta0")
            theta0 = s.floats("theta0")
    scale = s.float_("theta0_scale", 0.5)
    tmin = s.float_("trace_min", None, gt=0.0)
    tmax = s.float_("trace_max", None, gt=0.0)
    if tmin is not None and tmax is not None and tmin >= tmax:
        s.err("trace_min", "must be < estimator.trace_max")
    adaptive = s.bool_("adaptive", True)
    s.finish()
    return EstimatorConfig(
        lambda1=lambda1,
        lambda2=lambda2,
        p0=p0,
        dead_zone=dead_zone,
        theta0=theta0,
        theta0_scale=scale,
        trace_min=tmin,
        trace_max=tmax,
        adaptive=adaptive,
    )


def _parse_reference(data: Any, errors: list[str], base_dir: Path) -> ReferenceConfig:
    s = _Section(data, "reference", errors)
    kind = s.str_("kind", "step", REFERENCE_KINDS)
    units = s.str_("units", "rad")
    amplitude = s.float_("amplitude", 1.0)
    offset = s.float_("offset", 0.0)
    start_s = s.float_("start_s", 0.0, ge=0.0)
    frequency_hz = s.float_("frequency_hz", 1.0, gt=0.0)
    sine_amplitude = s.float_("sine_amplitude", 0.0)
    pulse_period_s = s.float_("pulse_period_s", 4.0, gt=0.0)
    duty = s.float_("duty", 0.5, gt=0.0, lt=1.0)
    model_num = s.floats("model_num", (), min_len=0)
    model_den = s.floats("model_den", (), min_len=0)
    if model_den and model_den[0] != 1.0:
        s.err("model_den", "must be monic (model_den[0] = 1, ascending powers of z^-1)")
    if bool(model_num) != bool(model_den):
        s.err("model_num", "give both model_num and model_den")
    path = s.str_("path", None)
    move_time_s = s.float_("move_time_s", 1.0, gt=0.0)
    dwell_s = s.float_("dwell_s", 0.0, ge=0.0)
    if kind == "csv":
        if path is None:
            s.err("path", "required for kind = csv")
        else:
            p = Path(path)
            if not p.is_absolute():
                p = base_dir / p
            if not p.is_file():
                s.err("path", f"file not found: {p}")
    s.finish()
    return ReferenceConfig(
        kind=kind,
        units=units,
        amplitude=amplitude,
        offset=offset,
        start_s=start_s,
        frequency_hz=frequency_hz,
        sine_amplitude=sine_amplitude,
        pulse_period_s=pulse_period_s,
        duty=duty,
        model_num=model_num,
        model_den=model_den,
        path=path,
        move_time_s=move_time_s,
        dwell_s=dwell_s,
    )


def _parse_disturbance(data: Any, errors: list[str]) -> DisturbanceConfig:
    s = _Section(data, "disturbance", errors)
    cfg = DisturbanceConfig(
        load_inertia_factor=s.float_("load_inertia_factor", 1.0, gt=0.0),
        load_step_at_s=s.float_("load_step_at_s", None, ge=0.0),
        output_noise_std=s.float_("output_noise_std", 0.0, ge=0.0),
        torque_nm=s.float_("torque_nm", 0.0),
        torque_at_s=s.float_("torque_at_s", 0.0, ge=0.0),
    )
    s.finish()
    return cfg


def _parse_sim(data: Any, errors: list[str]) -> SimConfig:
    s = _Section(data, "sim", errors)
    cfg = SimConfig(
        duration_s=s.float_("duration_s", 10.0, gt=0.0),
        metric_start_s=s.float_("metric_start_s", 0.0, ge=0.0),
        metric_end_s=s.float_("metric_end_s", None, gt=0.0),
        wire=s.bool_("wire", False),
        max_abs_y=s.float_("max_abs_y", 1e6, gt=0.0),
        max_abs_u=s.float_("max_abs_u", 1e12, gt=0.0),
        seed=s.int_("seed", 0, ge=0),
    )
    end = cfg.metric_end_s if cfg.metric_end_s is not None else cfg.duration_s
    if cfg.metric_start_s >= end:
        s.err("metric_start_s", f"must be < the window end ({end:g} s)")
    if cfg.metric_end_s is not None and cfg.metric_end_s > cfg.duration_s:
        s.err("metric_end_s", f"must be <= sim.duration_s ({cfg.duration_s:g} s)")
    s.finish()
    return cfg


def _parse_bus(data: Any, errors: list[str]) -> BusConfig:
    s = _Section(data, "bus", errors)
    cfg = BusConfig(
        interface=s.str_("interface", None),
        channel=s.str_("channel", None),
        bitrate=s.int_("bitrate", None, ge=1),
        node_id=s.int_("node_id", 1, ge=0, le=15),
        fd=s.bool_("fd", False),
    )
    s.finish()
    return cfg


def _parse_drive(data: Any, errors: list[str]) -> DriveConfig:
    s = _Section(data, "drive", errors)
    cfg = DriveConfig(
        watchdog_periods=s.int_("watchdog_periods", 5, ge=1, le=255),
        torque_limit_nm=s.float_("torque_limit_nm", 30.0, gt=0.0, le=32.767),
        heartbeat_timeout_s=s.float_("heartbeat_timeout_s", 1.0, gt=0.0),
    )
    s.finish()
    return cfg


def _parse_timing(data: Any, errors: list[str]) -> TimingConfig:
    s = _Section(data, "timing", errors)
    cfg = TimingConfig(
        overrun_policy=s.str_("overrun_policy", "warn", OVERRUN_POLICIES),
        overrun_k=s.int_("overrun_k", 3, ge=1),
        cpu=s.int_("cpu", None, ge=0),
        gc_freeze=s.bool_("gc_freeze", True),
        busy_wait=s.bool_("busy_wait", False),
    )
    s.finish()
    return cfg


def _parse_telemetry(data: Any, errors: list[str]) -> TelemetryConfig:
    s = _Section(data, "telemetry", errors)
    cfg = TelemetryConfig(enabled=s.bool_("enabled", True), rrd=s.str_("rrd", None))
    s.finish()
    return cfg


_SECTIONS = (
    "plant",
    "control",
    "estimator",
    "reference",
    "disturbance",
    "sim",
    "bus",
    "drive",
    "timing",
    "telemetry",
)


def _cross_checks(cfg: RunConfig, errors: list[str]) -> None:
    """Checks that involve more than one section."""
    c = cfg.control
    if c.law == "pid":
        if cfg.plant.preset is None and c.pid.inertia_kg_m2 is None:
            errors.append("control.pid.inertia_kg_m2: required for law = pid without a preset")
    if c.law in ("naive_mrac", "amf") and c.n != 1:
        errors.append(f"control.n: law = {c.law} is single-rate, n must be 1")
    if cfg.sim.wire:
        if c.delay_periods != 2:
            errors.append(
                "control.delay_periods: sim.wire = true models the drive's double buffer, "
                "which is a delay of d = 2 periods (docs/architecture.md#timing-model)"
            )
        if c.torque_limit_nm is not None and c.torque_limit_nm > cfg.drive.torque_limit_nm:
            errors.append(
                f"control.torque_limit_nm: must be <= drive.torque_limit_nm "
                f"({cfg.drive.torque_limit_nm:g})"
            )
    if cfg.plant.preset is None and cfg.disturbance.load_step_at_s is not None:
        errors.append("disturbance.load_step_at_s: a load-inertia step needs a motor preset")
    if cfg.plant.change is not None and not math.isnan(cfg.sim.duration_s):
        if cfg.plant.change.at_s >= cfg.sim.duration_s:
            errors.append("plant.change.at_s: must be < sim.duration_s")
    if cfg.reference.kind == "pulse_train" and not cfg.reference.model_den:
        pass  # a raw pulse train (no model) is allowed


def parse_config(
    mapping: Mapping[str, Any], *, source: str = "<mapping>", base_dir: str | Path = "."
) -> RunConfig:
    """Validate a parsed TOML mapping into a :class:`RunConfig`.

    Parameters
    ----------
    mapping : Mapping
        The TOML document as a mapping of section tables.
    source : str
        Where it came from (used in messages and stored in :meth:`RunConfig.to_dict`).
    base_dir : str or Path
        Directory that relative paths (``reference.path``) resolve against.

    Raises
    ------
    ConfigError
        Naming every bad field, one per line (``section.key: problem``).
    """
    errors: list[str] = []
    base = Path(base_dir)
    for key in mapping:
        if key not in _SECTIONS:
            errors.append(f"{key}: unknown section")
    if "control" not in mapping:
        errors.append("control: required section (control.period_s at least)")
    plant = _parse_plant(mapping.get("plant"), errors)
    control = _parse_control(mapping.get("control", {}), errors)
    cfg = RunConfig(
        plant=plant,
        control=control,
        estimator=_parse_estimator(mapping.get("estimator"), errors),
        reference=_parse_reference(mapping.get("reference"), errors, base),
        disturbance=_parse_disturbance(mapping.get("disturbance"), errors),
        sim=_parse_sim(mapping.get("sim"), errors),
        bus=_parse_bus(mapping.get("bus"), errors),
        drive=_parse_drive(mapping.get("drive"), errors),
        timing=_parse_timing(mapping.get("timing"), errors),
        telemetry=_parse_telemetry(mapping.get("telemetry"), errors),
        source=source,
        base_dir=str(base),
    )
    if not any(e.startswith(("control.period_s", "control: required")) for e in errors):
        _cross_checks(cfg, errors)
    if errors:
        raise ConfigError(f"{source}: {len(errors)} bad field(s):\n  " + "\n  ".join(errors))
    return cfg


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a TOML run configuration.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or any field is bad (all of them named).
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read: {err.strerror or err}") from err
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    return parse_config(data, source=str(p), base_dir=p.parent)
