"""Run configuration: one TOML file describes a simulation (``hil sim``) or a run (``hil run``).

How to add a field
------------------
Add ONE line to its section class below (or to the section its module owns), with the type,
the bounds and the default together::

    overrun_k: Annotated[Int, Field(ge=1)] = 3          # [timing] overrun_k, an int >= 1

and use it as ``cfg.timing.overrun_k``. That is all: validation (type, bounds, unknown keys),
the error message (``timing.overrun_k: must be >= 1 (got 0)``), :meth:`RunConfig.to_dict`
and the round trip follow from the declaration. Types come from :mod:`hil.schema`
(``Float``, ``PosFloat``, ``NonNegFloat``, ``Int``, ``Bool``, ``Str``, ``Floats``); a choice
is a ``Literal`` defined by the module that acts on it and imported here. A check that
involves several fields goes in the section's ``check()`` (yield ``(field, message)``); one
that involves several sections goes in :meth:`RunConfig.check`. A new section is a class
here plus one line in :class:`RunConfig`.

Validation
----------
The file is parsed with :mod:`tomllib` and validated *up front*: every bad field is reported
by its dotted name (``control.period_s: must be > 0 (got -0.1)``) in one
:class:`~hil.errors.ConfigError` (``source: N bad field(s):`` then one line per field);
unknown keys and sections are errors too (they are almost always typos). When the fields are
valid, :func:`hil.build.config.load_config` (what every command reads a run file with) also
builds the law, the plant and the reference once (:func:`hil.build.law.check_build`), so a
configuration that loads is one that runs: nothing reaches a drive before that. This module's
:func:`parse_fields` and :func:`load_fields` stop at the fields: the configuration imports
nothing that builds or runs it.

Sections
--------
``[plant]``
    :class:`hil.config.plant.PlantConfig`: ``preset = "DMB1045"`` (the DD motor of Mizuno Table 1)
    or
    a G(s) ``num``/``den`` (descending powers of s) with its change and relocation filter.
``[control]``
    ``period_s`` (T, within what the drive accepts), ``n`` (sub-period inputs),
    ``delay_periods`` (d, Mizuno eq. 6), ``torque_limit_nm`` (plant input units) and
    ``law`` = ``"mracs" | "amf" | "pid" | "naive_mrac"``. The law's own parameters go in its
    sub-table ``[control.<law>]`` (a sub-table of another law is an error). Polynomials in
    z^-1 are lists in *ascending* powers of z^-1 (``a_star = [1, -1.4, 0.49]``).
``[estimator]``
    :class:`hil.adaptive.options.EstimatorOptions` (RLS, Mizuno eqs. 38–41) plus the initial
    estimate ``theta0``: a list, or ``"ls_fit"`` (the least-squares limiting-zero model),
    ``"dc_matched"`` (the same fit with each B_jN·B_jL channel's DC gain equal to the plant's),
    ``"zero"``, or ``"scaled"`` (the LS fit with every B coefficient times ``theta0_scale``).
``[reference]``
    :class:`hil.reference.dispatch.ReferenceConfig`.
``[disturbance]``
    Load-inertia step (``load_inertia_factor`` at ``load_step_at_s``), output noise
    (``output_noise_std``, output units), a torque disturbance (``torque_nm`` from ``torque_at_s``).
``[sim]``
    ``duration_s``, metric window ``metric_start_s``/``metric_end_s``, ``wire`` (model the drive's
    double buffer and the int16 mN·m / encoder-count quantisation; needs ``delay_periods = 2``),
    ``quantize_encoder`` (direct simulation reads y through the drive's encoder, whole counts),
    divergence bounds, ``seed``, ``encoder_noise_counts`` (measurement noise, counts).
``[bus]``, ``[drive]``, ``[timing]``, ``[telemetry]``
    Used by ``hil run`` / ``hil demo`` only. ``[bus]`` is python-can's ``interface``, ``channel``,
    ``bitrate`` (bit/s), ``fd``, plus ``node_id`` and, for a socketcand server, ``host`` and
    ``port``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_type_hints

from pydantic import AfterValidator, Field

from drivers.cia402.client import DEFAULT_HOST_NODE_ID
from drivers.cia402.objects import eds_problem, interpolation_period
from drivers.protocol import MAX_N
from drivers.units import INT16_MAX
from firmware_sim.firmware import MAX_PERIOD_US, MAX_WATCHDOG_PERIODS, MIN_PERIOD_US
from hil.adaptive.baselines import PidConfig
from hil.adaptive.friction import LoadTerm, LoadTheta0Mode
from hil.adaptive.mracs import UnstableZeroPolicy
from hil.adaptive.options import EstimatorOptions
from hil.config.choices import DriveProtocol, OverrunPolicy, Theta0Mode
from hil.config.plant import PlantChange, PlantConfig, RelocationConfig
from hil.errors import ConfigError
from hil.reference.dispatch import ReferenceConfig
from hil.schema import (
    Bool,
    Float,
    Floats,
    Int,
    NonNegFloat,
    PosFloat,
    Str,
    check_stable,
    section,
    section_checks,
    validate,
)

__all__ = [
    "LAWS",
    "MAX_DELAY_PERIODS",
    "MAX_PERIODS",
    "AmfConfig",
    "BusConfig",
    "ControlConfig",
    "DisturbanceConfig",
    "DriveConfig",
    "EstimatorConfig",
    "LawName",
    "MracsConfig",
    "NaiveMracConfig",
    "PidConfig",
    "PlantChange",
    "PlantConfig",
    "ReferenceConfig",
    "RelocationConfig",
    "RunConfig",
    "SimConfig",
    "TelemetryConfig",
    "TimingConfig",
    "cia402_node",
    "cia402_problems",
    "config_error",
    "config_problems",
    "load_fields",
    "parse_fields",
    "protocol_of",
    "read_toml",
]

#: The control laws; each has its sub-table ``[control.<law>]`` (a field of :class:`ControlConfig`).
LawName = Literal["mracs", "amf", "pid", "naive_mrac"]
LAWS: tuple[str, ...] = get_args(LawName)

#: Largest d, and largest plant dead time in periods: the law's histories grow with them.
MAX_DELAY_PERIODS = 50
#: Largest run length in periods (about 28 h at T = 2 ms): the reference and the simulator's
#: records are arrays of this length.
MAX_PERIODS = 50_000_000


def _monic_stable(coeffs: tuple[float, ...]) -> tuple[float, ...]:
    if not coeffs:
        raise ValueError("must have at least 1 element")
    if coeffs[0] != 1.0:
        raise ValueError(f"must be monic: a_star[0] = 1 (got {coeffs[0]!r})")
    unstable = check_stable("A*", coeffs)
    if unstable:
        raise ValueError(unstable)
    return coeffs


def _drive_period(period_s: float) -> float:
    us = period_s * 1e6
    lo, hi = MIN_PERIOD_US, MAX_PERIOD_US
    if not lo - 1e-6 <= us <= hi + 1e-6:
        raise ValueError(
            f"must be within what the drive accepts, {lo * 1e-6:g} .. {hi * 1e-6:g} s "
            f"(got {period_s!r})"
        )
    if abs(us - round(us)) > 1e-6 * max(1.0, us):
        raise ValueError(f"must be a whole number of microseconds (got {period_s!r})")
    return period_s


#: A stable monic polynomial in z^-1 (ascending powers): A*.
StablePoly = Annotated[Floats, AfterValidator(_monic_stable)]
#: A control period the drive accepts (whole microseconds, firmware_sim's range).
DrivePeriod = Annotated[PosFloat, AfterValidator(_drive_period)]


# --------------------------------------------------------------------------------------------
# [control] and the laws' sub-tables
# --------------------------------------------------------------------------------------------


@section
class _ModelFollowing:
    a_star: StablePoly = (1.0,)
    """A*(z^-1): the closed-loop characteristic polynomial, monic and stable."""


@section
class _ZeroCancelling:
    on_unstable_zero: UnstableZeroPolicy = "hold"
    """What the law does with an estimate whose cancelled zeros left the unit circle
    (``"flag"`` reproduces the unguarded controllers of the papers)."""


@section
class MracsConfig(_ModelFollowing, _ZeroCancelling):
    """``[control.mracs]``: the n-delay MRACS with limiting zeros (Mizuno 2007)."""

    b_star: Floats = (1.0,)
    omega: Floats = (1.0, -1.0)
    input_difference: Bool = True
    relative_degree: Annotated[Int, Field(ge=1, le=10)] | None = None
    model_order: Annotated[Int, Field(ge=1, le=10)] | None = None
    shared_b_n: Bool = False
    """One B_N for every sub-period input (exact for 1/(J s^r); θ = (a.., b_0..b_m, ...))."""
    load_terms: tuple[LoadTerm, ...] = ()
    """Torques the regressor models (:mod:`hil.adaptive.friction`): bias, coulomb, viscous."""
    friction_velocity: PosFloat = 0.01
    """Width ε of the smooth sign of the reference velocity, output units per second."""
    friction_stop_ratio: Annotated[Float, Field(gt=0.0, le=1.0)] = 1.0
    """The smooth sign's width while the reference slows down, a fraction of
    ``friction_velocity`` (1: the same). docs/robust_law.md."""
    observer: Floats = (1.0,)
    """A_o(z^-1), monic and stable: the feedback's observer polynomial (closed loop A* A_o;
    the reference response stays A*'s). docs/robust_law.md."""
    rolloff: Annotated[Int, Field(ge=0, le=2)] = 0
    """Zeros of the feedback D̂ at z = -1 (no encoder noise at f_s/2). docs/robust_law.md."""
    integral: Bool = False
    """Integral action in the feedback (L gains 1 - z^-1). docs/robust_law.md."""
    b0_projection: Annotated[Float, Field(gt=1.0)] | None = None
    """k: the estimate b̂_0 is projected onto [b_0/k, k b_0] around the plant's nominal b_0
    (the inertia within [J/k, k J]); none: no projection. docs/robust_law.md#long-runs."""

    def check(self) -> Iterator[tuple[str, str]]:
        if self.b_star and self.b_star[0] == 0.0:
            yield "b_star", "b_star[0] must be non-zero"
        if not self.b_star:
            yield "b_star", "must have at least 1 element"


@section
class AmfConfig(_ZeroCancelling):
    """``[control.amf]``: Sogo's adaptive model following with zero relocation."""

    poles: Floats = ()
    """Feedback poles π_k (Sogo eq. 27), each inside the unit circle."""

    def check(self) -> Iterator[tuple[str, str]]:
        if not self.poles:
            yield "poles", "required for law = amf (feedback poles π_k, Sogo eq. 27)"
        for k, pole in enumerate(self.poles):
            if not abs(pole) < 1.0:
                yield "poles", f"pole {k} = {pole!r} must lie inside the unit circle"


@section
class NaiveMracConfig(_ModelFollowing):
    """``[control.naive_mrac]``: the single-rate MRAC that cancels every zero (the baseline)."""


@section
class ControlConfig:
    """``[control]``: period, sub-period inputs, delay, the law and its sub-table."""

    period_s: DrivePeriod
    n: Annotated[Int, Field(ge=1, le=MAX_N)] = 1
    delay_periods: Annotated[Int, Field(ge=1, le=MAX_DELAY_PERIODS)] = 1
    law: LawName = "mracs"
    torque_limit_nm: PosFloat | None = None
    mracs: MracsConfig | None = None
    amf: AmfConfig | None = None
    pid: PidConfig | None = None
    naive_mrac: NaiveMracConfig | None = None

    def __post_init__(self) -> None:
        # The law's own sub-table, with its defaults when the file has none.
        if getattr(self, self.law) is None:
            object.__setattr__(self, self.law, law_table(self.law)())

    def check(self) -> Iterator[tuple[str, str]]:
        for name in LAWS:
            if name != self.law and getattr(self, name) is not None:
                yield name, f"is for law = {name}, but control.law = {self.law}"
        if self.law in ("naive_mrac", "amf") and self.n != 1:
            yield "n", f"law = {self.law} is single-rate, n must be 1"


def law_table(law: str) -> type:
    """The sub-table class of ``law``: the type of the :class:`ControlConfig` field of that name."""
    hint = get_type_hints(ControlConfig)[law]
    return next(t for t in get_args(hint) if t is not type(None))


# --------------------------------------------------------------------------------------------
# The other sections
# --------------------------------------------------------------------------------------------


@section
class EstimatorConfig(EstimatorOptions):
    """``[estimator]``: the estimator's options plus the initial estimate (module docstring)."""

    theta0: Floats | Theta0Mode = "scaled"
    theta0_scale: PosFloat = 0.5
    load_theta0: Floats | LoadTheta0Mode = "nominal"
    """Initial load torques (control.mracs.load_terms, in their order; N·m, N·m·s/rad), or
    ``"nominal"`` (the preset's friction, no bias) or ``"zero"``."""

    @property
    def options(self) -> EstimatorOptions:
        """The :class:`EstimatorOptions` the laws take (without the initial estimate)."""
        return EstimatorOptions(
            **{f.name: getattr(self, f.name) for f in fields(EstimatorOptions)}
        )


@section
class DisturbanceConfig:
    """``[disturbance]``; ``output_noise_std`` in output units, torques in plant input units."""

    load_inertia_factor: PosFloat = 1.0
    load_step_at_s: NonNegFloat | None = None
    output_noise_std: NonNegFloat = 0.0
    torque_nm: Float = 0.0
    torque_at_s: NonNegFloat = 0.0


@section
class SimConfig:
    """``[sim]``: simulation length, metric window, the wire model and encoder quantisation."""

    duration_s: PosFloat = 10.0
    metric_start_s: NonNegFloat = 0.0
    metric_end_s: PosFloat | None = None
    wire: Bool = False
    quantize_encoder: Bool = False
    max_abs_y: PosFloat = 1e6
    max_abs_u: PosFloat = 1e12
    seed: Annotated[Int, Field(ge=0)] = 0
    encoder_noise_counts: NonNegFloat = 0.0
    """Noise on the measured position, σ in encoder counts, seeded (docs/units.md)."""

    def check(self) -> Iterator[tuple[str, str]]:
        end = self.metric_end_s if self.metric_end_s is not None else self.duration_s
        if self.metric_start_s >= end:
            yield "metric_start_s", f"must be < the window end ({end:g} s)"
        if self.metric_end_s is not None and self.metric_end_s > self.duration_s:
            yield "metric_end_s", f"must be <= sim.duration_s ({self.duration_s:g} s)"


@section
class BusConfig:
    """``[bus]``: CAN bus, python-can conventions (None: ``~/.canrc`` / ``CAN_INTERFACE``)."""

    interface: Str | None = None
    channel: Str | None = None
    bitrate: Annotated[Int, Field(ge=1)] | None = None
    node_id: Annotated[Int, Field(ge=0, le=15)] = 1
    fd: Bool = False
    host: Str | None = None  # socketcand server host (interface = "socketcand")
    port: Annotated[Int, Field(ge=1, le=65_535)] | None = None  # socketcand server TCP port

    def check(self) -> Iterator[tuple[str, str]]:
        if (self.host is not None or self.port is not None) and self.interface not in (
            None, "socketcand"):
            yield "host", f"host/port name a socketcand server, not interface {self.interface!r}"


@section
class DriveConfig:
    """``[drive]``: drive configuration sent with CONFIGURE."""

    watchdog_periods: Annotated[Int, Field(ge=1, le=MAX_WATCHDOG_PERIODS)] = 5
    torque_limit_nm: Annotated[Float, Field(gt=0.0, le=INT16_MAX / 1000.0)] = 30.0  # int16 mN·m
    heartbeat_timeout_s: PosFloat = 1.0
    #: "hil" (drivers/PROTOCOL.md) or "cia402" (a CiA 402 drive over CANopen, drivers/CIA402.md)
    protocol: DriveProtocol = "hil"
    #: CiA 402: the drive's CANopen node id, 1..127 (None: bus.node_id)
    node_id: Annotated[Int, Field(ge=1, le=127)] | None = None
    #: CiA 402: the drive's own EDS file (None: the emulated drive's, drivers/cia402_drive.eds)
    eds: Str | None = None

    def check(self) -> Iterator[tuple[str, str]]:
        if self.protocol != "cia402":
            if self.node_id is not None:
                yield "node_id", 'only for protocol = "cia402" (the hil protocol uses bus.node_id)'
            if self.eds is not None:
                yield "eds", 'only for protocol = "cia402"'


@section
class TimingConfig:
    """``[timing]``: real-time loop options; ``overrun_k`` consecutive misses trigger the policy."""

    overrun_policy: OverrunPolicy = OverrunPolicy.WARN
    overrun_k: Annotated[Int, Field(ge=1)] = 3
    cpu: Annotated[Int, Field(ge=0)] | None = None
    gc_freeze: Bool = True
    busy_wait: Bool = False
    realtime_priority: Annotated[Int, Field(ge=0, le=99)] = 10
    """SCHED_FIFO priority of the control thread in real time when allowed (0: normal)."""

    def check(self) -> Iterator[tuple[str, str]]:
        if self.busy_wait and self.realtime_priority:
            yield "busy_wait", "spinning under SCHED_FIFO starves the kernel: needs priority 0"


@section
class TelemetryConfig:
    """``[telemetry]``: Rerun telemetry: ``rrd`` path (None: no file)."""

    enabled: Bool = True
    rrd: Str | None = None
    separate_process: Bool = True
    """Real time: record an ``.rrd`` in a child process (hil/telemetry/process.py)."""


# --------------------------------------------------------------------------------------------
# The whole file
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunConfig:
    """A validated run configuration.

    ``source`` is the file it came from (or a label); relative paths in it resolve against
    ``base_dir``.
    """

    control: ControlConfig
    plant: PlantConfig = dataclasses.field(default_factory=PlantConfig)
    estimator: EstimatorConfig = dataclasses.field(default_factory=EstimatorConfig)
    reference: ReferenceConfig = dataclasses.field(default_factory=ReferenceConfig)
    disturbance: DisturbanceConfig = dataclasses.field(default_factory=DisturbanceConfig)
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    bus: BusConfig = dataclasses.field(default_factory=BusConfig)
    drive: DriveConfig = dataclasses.field(default_factory=DriveConfig)
    timing: TimingConfig = dataclasses.field(default_factory=TimingConfig)
    telemetry: TelemetryConfig = dataclasses.field(default_factory=TelemetryConfig)
    source: str = "<mapping>"
    base_dir: str = "."

    @property
    def num_periods(self) -> int:
        """Number of control periods in ``sim.duration_s``."""
        return round(self.sim.duration_s / self.control.period_s)

    @property
    def relative_degree(self) -> int:
        """Relative degree the law is designed for (``control.mracs.relative_degree`` or the
        plant's)."""
        mracs = self.control.mracs
        if self.control.law == "mracs" and mracs is not None and mracs.relative_degree:
            return mracs.relative_degree
        return self.plant.relative_degree

    def resolve_path(self, path: str) -> Path:
        """Resolve a path from the file against :attr:`base_dir`."""
        p = Path(path)
        return p if p.is_absolute() else Path(self.base_dir) / p

    def with_duration(self, duration_s: float) -> RunConfig:
        """A copy with another ``sim.duration_s`` (validated > 0 and at most MAX_PERIODS).

        The metric window is kept where it fits: its start is capped at half the new
        duration and an end beyond the new duration becomes open (the run's end).
        """
        problem = _duration_problem(duration_s, self.control.period_s)
        if problem:
            raise ConfigError(f"sim.duration_s: {problem}")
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

    def check(self) -> Iterator[tuple[str, str]]:
        """Checks that involve more than one section."""
        c = self.control
        if self.drive.protocol == "cia402":
            yield from cia402_problems(self)
        if c.law == "pid":
            pid = c.pid
            if self.plant.preset is None and pid is not None and pid.inertia_kg_m2 is None:
                yield "control.pid.inertia_kg_m2", "required for law = pid without a preset"
        if self.sim.wire:
            if c.delay_periods != 2:
                yield (
                    "control.delay_periods",
                    "sim.wire = true models the drive's double buffer, which is a delay of "
                    "d = 2 periods (docs/architecture.md#timing-model)",
                )
            if c.torque_limit_nm is not None and c.torque_limit_nm > self.drive.torque_limit_nm:
                yield (
                    "control.torque_limit_nm",
                    f"must be <= drive.torque_limit_nm ({self.drive.torque_limit_nm:g})",
                )
        mracs = c.mracs
        if (c.law == "mracs" and mracs is not None and c.n == 1
                and len(mracs.b_star) < self.relative_degree):  # B_1L cannot divide B*
            yield (
                "control.n",
                f"law = mracs needs n >= 2 for relative degree {self.relative_degree}: with one "
                "input per period the limiting zeros cannot be assigned (Mizuno eq. 21; or a "
                "control.mracs.b_star that B_1L divides)",
            )
        if self.sim.encoder_noise_counts > 0.0 and self.disturbance.output_noise_std > 0.0:
            yield ("sim.encoder_noise_counts", "give the measurement noise once: "
                   "sim.encoder_noise_counts (counts) or disturbance.output_noise_std, not both")
        if self.plant.preset is None and self.disturbance.load_step_at_s is not None:
            yield "disturbance.load_step_at_s", "a load-inertia step needs a motor preset"
        if self.plant.change is not None and self.plant.change.at_s >= self.sim.duration_s:
            yield "plant.change.at_s", "must be < sim.duration_s"
        dead_periods = self.plant.dead_time_s / c.period_s
        if dead_periods > MAX_DELAY_PERIODS:
            yield (
                "plant.dead_time_s",
                f"at most {MAX_DELAY_PERIODS} periods of control.period_s "
                f"({MAX_DELAY_PERIODS * c.period_s:g} s; got {dead_periods:.3g} periods)",
            )
        problem = _duration_problem(self.sim.duration_s, c.period_s)
        if problem:
            yield "sim.duration_s", problem
        r = self.reference
        if r.kind == "csv" and r.path is not None:
            p = self.resolve_path(r.path)
            if not p.is_file():
                yield "reference.path", f"file not found: {p}"


_CIA402_MAX_N = 16  # the RPDO miss mask (0x2001) is 16 bits


def protocol_of(cfg: RunConfig) -> str:
    """The configured drive protocol."""
    return str(cfg.drive.protocol)


def cia402_problems(cfg: RunConfig,
                    bad: frozenset[str] = frozenset()) -> Iterator[tuple[str, str]]:
    """What a CiA 402 drive cannot do with ``cfg`` (``(field, message)``, for RunConfig.check).

    ``bad``: fields already reported as bad (their value is a default here): checks that read
    them are skipped, the others still run, so every bad CiA 402 field is named at once.
    """
    c = cfg.control
    if not bad & {"control.period_s", "control.n"}:
        cycle_us = c.period_s * 1e6 / c.n
        if abs(cycle_us - round(cycle_us)) > 1e-6:
            yield ("control.period_s",
                   f"protocol cia402: T/n = {cycle_us:.6g} µs must be a whole number of µs "
                   "(the SYNC cycle 0x1006), e.g. T = 2.1 ms for n = 3 (drivers/CIA402.md)")
        else:
            try:
                interpolation_period(round(cycle_us))
            except ValueError as err:
                yield "control.period_s", f"protocol cia402: T/n for 0x60C2: {err}"
    if "control.n" not in bad and c.n > _CIA402_MAX_N:
        yield "control.n", f"protocol cia402: at most {_CIA402_MAX_N} (RPDO miss mask)"
    if not bad & {"drive.node_id", "bus.node_id"}:
        field = "drive.node_id" if cfg.drive.node_id is not None else "bus.node_id"
        node = cia402_node(cfg)
        if node == 0:
            yield "drive.node_id", "protocol cia402: CANopen node ids are 1..127 (bus.node_id is 0)"
        elif node == DEFAULT_HOST_NODE_ID:
            yield (field, f"protocol cia402: {node} is the host's own node id (its heartbeat "
                          f"0x{0x700 + node:03X}, which the drive's consumer 0x1016 watches): "
                          "use 1..126 for the drive")
    if cfg.drive.eds is not None and "drive.eds" not in bad:
        problem = eds_problem(cfg.resolve_path(cfg.drive.eds))
        if problem is not None:
            yield "drive.eds", problem


def cia402_node(cfg: RunConfig) -> int:
    """The CANopen node id of the drive: ``drive.node_id``, else ``bus.node_id``."""
    node = cfg.drive.node_id
    return int(node if node is not None else cfg.bus.node_id)


def _duration_problem(duration_s: float, period_s: float) -> str | None:
    if not (duration_s > 0 and math.isfinite(duration_s)):
        return f"must be > 0 (got {duration_s!r})"
    periods = duration_s / period_s
    if round(periods) < 1:
        return (f"{duration_s:g} s is less than one control period (T = {period_s:g} s): "
                "a run needs at least one")
    if periods > MAX_PERIODS:
        return (
            f"at most {MAX_PERIODS:,} periods ({MAX_PERIODS * period_s:g} s at "
            f"T = {period_s:g} s; got {periods:.3g} periods)"
        )
    return None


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
    if isinstance(value, OverrunPolicy):
        return value.value
    return value


_SECTIONS: dict[str, type] = {
    name: hint for name, hint in get_type_hints(RunConfig).items()
    if name not in ("source", "base_dir")
}


def parse_fields(
    mapping: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path = ".",
) -> RunConfig:
    """Validate a parsed TOML mapping into a :class:`RunConfig`, field by field.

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
    cfg, errors = config_problems(mapping, source=source, base_dir=base_dir)
    if errors:
        raise config_error(source, errors)
    assert cfg is not None
    return cfg


def config_problems(
    mapping: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path = ".",
) -> tuple[RunConfig | None, list[str]]:
    """:func:`parse_fields` without the raise: (the configuration or None, the problems).

    One ``section.key: problem`` line per problem; the configuration is None when there is
    any. For a caller that reports problems of several configurations together (a
    multi-axis file, :mod:`hil.multiaxis.config`).
    """
    if "axis" in mapping:
        return None, ["axis: a multi-axis file ([[axis]] tables): this command takes one axis "
                      "(hil sim takes several, docs/multi_axis.md)"]
    errors = [f"{key}: unknown section" for key in mapping if key not in _SECTIONS]
    sections: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        obj, errs, bad = validate(cls, mapping.get(name, {}), name)
        errors.extend(errs)
        if obj is not None:
            skip = [f"{name}.{key}" for key in bad]
            errors.extend(
                e for e in section_checks(obj, name) if not any(s in e for s in skip)
            )  # a check naming a bad field judged its default
            sections[name] = obj
    if errors:
        drive = sections.get("drive")
        if drive is not None and drive.protocol == "cia402" and len(sections) == len(_SECTIONS):
            # Every bad CiA 402 field at once: its checks skip the fields already reported.
            reported = frozenset(e.split(":", 1)[0] for e in errors)
            partial = RunConfig(**sections, source=source, base_dir=str(base_dir))
            errors.extend(f"{key}: {msg}" for key, msg in cia402_problems(partial, reported))
        return None, errors
    cfg = RunConfig(**sections, source=source, base_dir=str(base_dir))
    errors.extend(f"{key}: {msg}" for key, msg in cfg.check())
    return (None, errors) if errors else (cfg, [])


def config_error(source: str, errors: list[str]) -> ConfigError:
    """The one ConfigError of a run file: ``source: N bad field(s):`` then one per line."""
    return ConfigError(f"{source}: {len(errors)} bad field(s):\n  " + "\n  ".join(errors))


def read_toml(path: str | Path) -> dict[str, Any]:
    """The TOML document at ``path`` (ConfigError naming the file if unreadable or invalid)."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"{p}: cannot read: {err.strerror or err}") from err
    try:
        return tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err


def load_fields(path: str | Path) -> RunConfig:
    """Read a TOML run configuration and validate its fields (no law is built).

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or any field is bad (all of them named).
    """
    p = Path(path)
    return parse_fields(read_toml(p), source=str(p), base_dir=p.parent)
