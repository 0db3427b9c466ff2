"""Multi-axis run files (issue 19): N axes on one bus, one period, in one TOML file.

A multi-axis file is a single-axis file (the sections of :mod:`hil.config.run`) plus one
``[[axis]]`` table per axis::

    [control]                  # shared: every axis inherits what it does not set
    period_s = 0.002
    n = 2
    law = "mracs"
    [control.mracs]
    a_star = [1.0, -1.2, 0.36]

    [[axis]]
    name = "x"                 # required, unique: [A-Za-z0-9_-], the axis in every message
    node_id = 1                # required, unique: the drive's node id on the bus
    [axis.plant]
    preset = "DMB1045"
    inertia_factor = 2.0

    [[axis]]
    name = "y"
    node_id = 2
    [axis.control.mracs]
    a_star = [1.0, -1.4, 0.49]

How an axis's table is built (then validated by the ordinary single-axis parser,
:func:`hil.build.config.config_problems`: one set of rules for every axis):

- Tables are merged key by key: the shared section, then what the axis sets.
- ``[plant]`` and ``[reference]`` are replaced whole when the axis gives one (a preset and a
  ``num``/``den``, or a ``move`` and a ``csv``, do not mix).
- An axis that sets another ``control.law`` does not inherit the shared law's sub-table.
- ``node_id`` is the axis's ``bus.node_id`` (hil protocol, 0..15) or ``drive.node_id``
  (CiA 402, 1..127); the shared file gives neither.
- ``sim.seed`` is the shared seed plus the axis's index (0, 1, ...) unless the axis sets its
  own: the axes' encoder noises are independent, as separate encoders' are.

Group settings (one value for every axis, an axis may not set them): ``control.period_s``,
``control.n``, ``control.delay_periods`` (one period, one timing contract), ``sim.duration_s``,
``sim.wire``, the metric window ``sim.metric_start_s``/``metric_end_s`` (the group's figures
cover one window), ``drive.protocol`` (a bus carries one protocol), and the whole of
``[bus]``, ``[timing]`` and ``[telemetry]`` (one bus, one loop, one recording).

A coupled plant: ``[plant] preset = "DD_ARM2"`` (:data:`firmware_sim.arm.ARM_PRESETS`) at the
top level, with exactly one ``[[axis]]`` per joint, **in joint order** (the first is joint 1,
the base; the second joint 2, the elbow). The top-level ``[plant]`` then takes ``friction``,
``current_lag`` (booleans, both joints), ``substeps`` (RK4 steps per T/n, default 4) and
``payload_kg`` (the payload the simulated arm carries, default the preset's: the joints'
configurations and the host's decoupler keep the preset's model, so this is a payload the
machine was not commissioned with) and nothing else; an axis gives no ``[plant]`` of its
own. Each joint's own configuration holds the joint as a single-axis plant for everything
that is per axis (the law's design model, the figures): its motor preset with
``inertia_factor`` = M_jj at the start pose (q = 0, the arm stretched, the other joint held)
over the rotor inertia. The joints' measurement noise is
``sim.encoder_noise_counts`` per axis, each with its axis's seed; ``[disturbance]`` is not
modelled on the coupled plant (refused).

Decoupling (a coupled plant only, ``hil sim``; not built on the wire): ``[group] decoupling =
"inertia"`` has the host map the joints' law outputs u through W(q̂) = M(q̂) diag(M(q̂))^-1 (q̂
the measured joint angles of the period, M the preset's mass matrix) before they go to the
drives, so that joint j moves as a single DD motor of inertia M_jj(q) under its own u_j (the
cross-coupling of the accelerations cancelled, each joint's inertia still pose-dependent:
joint 1's threefold change stays for its law); ``"dynamics"`` adds the Coriolis and
centrifugal torques c(q̂, q̇_m) at the references' velocities (a feedforward);
``"computed_torque"`` is ``"dynamics"`` with W(q̂) = M(q̂) diag(M(0))^-1: joint j then moves as
the single DD motor of constant inertia M_jj(0) that its own configuration holds, at every
pose (joint 1's threefold change is the model's, from the measured q̂2, no longer its law's).
``"adaptive_computed_torque"`` is ``"computed_torque"`` with M and the Coriolis terms from the
arm's base parameters estimated while it runs, plus the learned joint friction at the
references' velocities (:mod:`hil.multiaxis.arm_law`), started from the preset's.
``"none"`` (the default): each law's torque goes to its drive as it is.

Every problem is one line, an axis's prefixed with its name
(``axis joint2: control.mracs.a_star: A* must be stable ...``); a problem every axis has
alike (a bad shared field that no axis overrides) is reported once, unprefixed.
"""

from __future__ import annotations

import copy
import dataclasses
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field

from firmware_sim.arm import ARM_PRESETS, JOINTS, ArmParams, ArmPlant
from firmware_sim.motor import PRESETS, MotorParams
from hil.build.config import config_problems
from hil.config.run import RunConfig, config_error, read_toml
from hil.errors import ConfigError
from hil.schema import Bool, Float, Int, Str, section, validate

__all__ = [
    "GROUP_FIELDS",
    "AxisConfig",
    "CoupledPlantConfig",
    "GroupConfig",
    "MultiAxisConfig",
    "build_coupled_plant",
    "is_multi_axis",
    "load_any_config",
    "load_multi_config",
    "parse_multi_config",
]

#: Settings one value of which holds for every axis: (section, key), key None for the whole
#: section. An ``[[axis]]`` table that sets one is refused.
GROUP_FIELDS: tuple[tuple[str, str | None], ...] = (
    ("control", "period_s"),
    ("control", "n"),
    ("control", "delay_periods"),
    ("sim", "duration_s"),
    ("sim", "wire"),
    ("sim", "metric_start_s"),
    ("sim", "metric_end_s"),
    ("drive", "protocol"),
    ("bus", None),
    ("timing", None),
    ("telemetry", None),
)

#: Sections an axis replaces whole rather than key by key.
_REPLACED = ("plant", "reference")
#: Keys of an ``[[axis]]`` table that are not sections.
_AXIS_KEYS = ("name", "node_id")
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
#: The sections of a run file (the fields of :class:`RunConfig` that are tables).
_SECTION_NAMES = frozenset(f.name for f in dataclasses.fields(RunConfig)
                           if f.name not in ("source", "base_dir"))


def _known_arm(name: str) -> str:
    if name not in ARM_PRESETS:
        raise ValueError(f"must be one of {', '.join(map(repr, ARM_PRESETS))} (got {name!r})")
    return name


@section
class CoupledPlantConfig:
    """The top-level ``[plant]`` of a coupled plant (module docstring)."""

    preset: Annotated[Str, AfterValidator(_known_arm)]
    friction: Bool = True
    current_lag: Bool = True
    substeps: Annotated[Int, Field(ge=1, le=64)] = 4
    """RK4 steps per T/n sub-interval (:class:`firmware_sim.arm.ArmPlant`)."""
    payload_kg: Annotated[Float, Field(ge=0.0, le=100.0)] | None = None
    """The payload the simulated arm carries at the tip, kg (None: the preset's). The model
    (:attr:`params`: the joints' configurations, the host's decoupler) stays the preset's: a
    payload the machine was not commissioned with."""

    @property
    def params(self) -> ArmParams:
        """The arm's parameters as the preset gives them: the machine's model."""
        return ARM_PRESETS[self.preset]

    @property
    def plant_params(self) -> ArmParams:
        """The simulated arm's parameters: :attr:`params` with :attr:`payload_kg`."""
        if self.payload_kg is None:
            return self.params
        return dataclasses.replace(self.params, payload_kg=self.payload_kg)


@section
class GroupConfig:
    """``[group]``: settings of the group's host side (module docstring)."""

    decoupling: Literal["none", "inertia", "dynamics", "computed_torque",
                        "adaptive_computed_torque"] = "none"


@dataclass(frozen=True)
class AxisConfig:
    """One axis: its name, node id, place in the file and its ordinary configuration.

    ``run`` is a complete single-axis :class:`~hil.config.run.RunConfig` (shared sections merged
    with the axis's own): everything that works on one axis works on it. ``joint`` is the
    axis's joint of the coupled plant (0, 1, ...), None for an axis with its own plant.
    """

    name: str
    node_id: int
    index: int
    run: RunConfig
    joint: int | None = None


@dataclass(frozen=True)
class MultiAxisConfig:
    """A validated multi-axis run file: its axes and the coupled plant, if any."""

    axes: tuple[AxisConfig, ...]
    coupling: CoupledPlantConfig | None = None
    group: GroupConfig = dataclasses.field(default_factory=GroupConfig)
    source: str = "<mapping>"
    base_dir: str = "."

    @property
    def names(self) -> tuple[str, ...]:
        """The axes' names, in file order."""
        return tuple(a.name for a in self.axes)

    @property
    def period_s(self) -> float:
        """The group's control period T, s."""
        return self.axes[0].run.control.period_s

    @property
    def n(self) -> int:
        """Torque setpoints per period, every axis."""
        return self.axes[0].run.control.n

    @property
    def num_periods(self) -> int:
        """Periods in ``sim.duration_s`` (the same for every axis)."""
        return self.axes[0].run.num_periods

    @property
    def protocol(self) -> str:
        """The bus's drive protocol (``"hil"`` or ``"cia402"``)."""
        return self.axes[0].run.drive.protocol

    def axis(self, name: str) -> AxisConfig:
        """The axis called ``name`` (KeyError if none)."""
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    def with_duration(self, duration_s: float) -> MultiAxisConfig:
        """A copy with another ``sim.duration_s`` for every axis
        (:meth:`hil.config.run.RunConfig.with_duration`)."""
        axes = tuple(dataclasses.replace(a, run=a.run.with_duration(duration_s))
                     for a in self.axes)
        return dataclasses.replace(self, axes=axes)

    def bus_load(self, bitrate_bps: int | None = None) -> Any:
        """The bus budget of these axes (:func:`hil.realtime.busload.bus_load`) at ``bitrate_bps``
        (None: ``bus.bitrate``, else 1 Mbit/s)."""
        from hil.realtime.busload import bus_load

        rate = bitrate_bps or self.axes[0].run.bus.bitrate or 1_000_000
        return bus_load(len(self.axes), self.protocol, self.n, self.period_s, rate)

    def to_dict(self) -> dict[str, Any]:
        """Plain data: every axis's resolved configuration and the coupled plant."""
        out: dict[str, Any] = {
            "axes": [{"name": a.name, "node_id": a.node_id, "config": a.run.to_dict()}
                     for a in self.axes],
            "source": self.source,
        }
        if self.coupling is not None:
            out["coupling"] = dataclasses.asdict(self.coupling)
        out["group"] = dataclasses.asdict(self.group)
        return out


def is_multi_axis(mapping: Mapping[str, Any]) -> bool:
    """Whether a parsed TOML document is a multi-axis file (it has ``[[axis]]`` tables)."""
    return "axis" in mapping


def build_coupled_plant(cfg: MultiAxisConfig) -> ArmPlant:
    """The coupled plant of ``cfg`` (``hil sim`` and the emulated drives build the same one).

    Joint j's encoder noise is its axis's ``sim.encoder_noise_counts`` with its ``sim.seed``.
    """
    cp = cfg.coupling
    if cp is None:
        raise ConfigError(f"{cfg.source}: no coupled plant ([plant] preset = one of "
                          f"{', '.join(map(repr, ARM_PRESETS))})")
    by_joint = sorted(cfg.axes, key=lambda a: a.joint if a.joint is not None else -1)
    sims = [a.run.sim for a in by_joint]
    return ArmPlant(
        cp.plant_params,
        period_s=cfg.period_s,
        n=cfg.n,
        substeps=cp.substeps,
        friction=cp.friction,
        current_lag=cp.current_lag,
        noise_counts_std=(sims[0].encoder_noise_counts, sims[1].encoder_noise_counts),
        seeds=(sims[0].seed, sims[1].seed),
    )


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in key by key (tables recursively)."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _preset_name(motor: MotorParams) -> str:
    for name, params in PRESETS.items():
        if params == motor:
            return name
    raise ConfigError(f"a coupled plant's motor is not a motor preset: {motor!r}")


def _joint_plant(cp: CoupledPlantConfig, joint: int) -> dict[str, Any]:
    """The ``[plant]`` of joint ``joint`` as a single axis (module docstring)."""
    params = cp.params
    motor = (params.motor1, params.motor2)[joint]
    mass = params.mass_matrix(0.0)
    return {"preset": _preset_name(motor), "friction": cp.friction,
            "current_lag": cp.current_lag,
            "inertia_factor": mass[joint][joint] / motor.inertia_kgm2}


def _axis_problems(index: int, table: Any, shared: Mapping[str, Any],
                   coupled: bool) -> Iterator[str]:
    """Problems of an ``[[axis]]`` table itself (before its configuration is validated)."""
    if not isinstance(table, Mapping):
        yield f"axis[{index}]: must be a table ([[axis]])"
        return
    for key, value in table.items():
        if key in _AXIS_KEYS:
            continue
        if key not in _SECTION_NAMES:
            yield f"{key}: unknown key" if key != "group" else (
                "group: one [group] for every axis: give it at the top level, not per axis")
        elif not isinstance(value, Mapping):
            yield f"{key}: must be a table"
    for sec, key in GROUP_FIELDS:
        value = table.get(sec)
        if key is None and value is not None:
            yield f"{sec}: one [{sec}] for every axis: give it at the top level, not per axis"
        elif key is not None and isinstance(value, Mapping) and key in value:
            yield (f"{sec}.{key}: the same for every axis (one period, one bus): "
                   "give it at the top level, not per axis")
    if coupled and "plant" in table:
        yield ("plant: the joints of a coupled plant share the top-level [plant] "
               "(docs/multi_axis.md)")
    if coupled and "disturbance" in table:
        yield "disturbance: not modelled on the coupled plant"
    name = table.get("name")
    if name is None:
        yield "name: required"
    elif not isinstance(name, str) or not _NAME.match(name):
        yield f"name: must be 1-32 letters, digits, '_' or '-' (got {name!r})"
    node = table.get("node_id")
    if node is None:
        yield "node_id: required"
    elif isinstance(node, bool) or not isinstance(node, int):
        yield f"node_id: must be an integer (got {node!r})"


def _shared_problems(shared: Mapping[str, Any]) -> Iterator[str]:
    for sec in ("bus", "drive"):
        table = shared.get(sec)
        if isinstance(table, Mapping) and "node_id" in table:
            yield f"{sec}.node_id: each axis has its own: [[axis]] node_id"
    axes = shared.get("axis")
    if not isinstance(axes, list) or not axes:
        yield "axis: must be one or more [[axis]] tables"


def _axis_mapping(shared: Mapping[str, Any], table: Mapping[str, Any], index: int,
                  coupled: CoupledPlantConfig | None) -> dict[str, Any]:
    """The single-axis document of one axis: shared sections merged with its own."""
    base = {k: v for k, v in shared.items() if k not in ("axis", "group")}
    own = {k: v for k, v in table.items() if k not in _AXIS_KEYS}
    if coupled is not None:
        base["plant"] = _joint_plant(coupled, index)
    for sec in _REPLACED:
        if sec in own:
            base.pop(sec, None)
    control = _table(base, "control")
    shared_law = control.get("law", "mracs")
    own_law = _table(own, "control").get("law", shared_law)
    if own_law != shared_law and "control" in base:
        base["control"] = {k: v for k, v in control.items() if k != shared_law}
    merged = _merge(base, own)
    sim = _table(merged, "sim")
    seed = sim.get("seed", 0)
    if "seed" not in _table(own, "sim") and isinstance(seed, int) and not isinstance(seed, bool):
        merged["sim"] = {**sim, "seed": seed + index}
    node = _node_section(merged)
    merged[node] = {**_table(merged, node), "node_id": table["node_id"]}
    return merged


def _table(doc: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """``doc[key]`` if it is a table, else an empty one (its own validation reports it)."""
    value = doc.get(key)
    return value if isinstance(value, Mapping) else {}


def _node_section(doc: Mapping[str, Any]) -> str:
    """Where an axis's node id goes: ``drive`` for CiA 402, ``bus`` for the hil protocol."""
    return "drive" if _table(doc, "drive").get("protocol") == "cia402" else "bus"


def _rename_node(line: str, protocol_section: str) -> str:
    prefix = f"{protocol_section}.node_id:"
    return "node_id:" + line[len(prefix):] if line.startswith(prefix) else line


def parse_multi_config(
    mapping: Mapping[str, Any],
    *,
    source: str = "<mapping>",
    base_dir: str | Path = ".",
    build: bool = True,
) -> MultiAxisConfig:
    """Validate a multi-axis document into a :class:`MultiAxisConfig`.

    Raises
    ------
    ConfigError
        Naming every bad field, one per line, an axis's problems prefixed ``axis NAME:``.
    """
    errors = list(_shared_problems(mapping))
    coupling: CoupledPlantConfig | None = None
    plant = mapping.get("plant")
    if isinstance(plant, Mapping) and plant.get("preset") in ARM_PRESETS:
        obj, errs, _ = validate(CoupledPlantConfig, plant, "plant")
        errors.extend(errs)
        coupling = obj
        dist = mapping.get("disturbance")
        if dist:
            errors.append("disturbance: not modelled on the coupled plant "
                          f"{plant['preset']} (give no [disturbance])")
    group, errs, _ = validate(GroupConfig, mapping.get("group", {}), "group")
    errors.extend(errs)
    if group is not None and group.decoupling != "none" and coupling is None:
        errors.append("group.decoupling: needs a coupled plant ([plant] preset = one of "
                      f"{', '.join(map(repr, ARM_PRESETS))})")
    tables = mapping.get("axis")
    tables = tables if isinstance(tables, list) else []
    if coupling is not None and len(tables) != JOINTS:
        errors.append(f"axis: the coupled plant {coupling.preset} has {JOINTS} joints: give "
                      f"{JOINTS} [[axis]] tables in joint order (got {len(tables)})")
    labels: list[str] = []
    for k, table in enumerate(tables):
        name = table.get("name") if isinstance(table, Mapping) else None
        label = name if isinstance(name, str) and _NAME.match(name) else f"[{k}]"
        labels.append(label)
        errors.extend(f"axis {label}: {p}"
                      for p in _axis_problems(k, table, mapping, coupling is not None))
    for what in ("name", "node_id"):
        seen: dict[Any, int] = {}
        for k, table in enumerate(tables):
            value = table.get(what) if isinstance(table, Mapping) else None
            if value is None:
                continue
            if value in seen:
                errors.append(f"axis {labels[k]}: {what}: {value!r} is also axis "
                              f"{labels[seen[value]]}'s")
            else:
                seen[value] = k
    if errors:
        raise config_error(source, errors)
    results: list[tuple[RunConfig | None, list[str]]] = []
    for k, table in enumerate(tables):
        doc = _axis_mapping(mapping, table, k, coupling)
        cfg, problems = config_problems(doc, source=f"{source} axis {labels[k]}",
                                        base_dir=base_dir, build=build)
        results.append((cfg, [_rename_node(p, _node_section(doc)) for p in problems]))
    common = set(results[0][1]).intersection(*(set(p) for _, p in results[1:])) if (
        len(results) > 1) else set()
    for line in results[0][1]:
        if line in common:
            errors.append(line)
    for label, (_, problems) in zip(labels, results, strict=True):
        errors.extend(f"axis {label}: {p}" for p in problems if p not in common)
    if errors:
        raise config_error(source, errors)
    axes = tuple(
        AxisConfig(name=str(table["name"]), node_id=int(table["node_id"]), index=k,
                   run=cfg, joint=k if coupling is not None else None)
        for k, (table, (cfg, _)) in enumerate(zip(tables, results, strict=True))
        if cfg is not None
    )
    return MultiAxisConfig(axes=axes, coupling=coupling, group=group or GroupConfig(),
                           source=source, base_dir=str(base_dir))


def load_multi_config(path: str | Path) -> MultiAxisConfig:
    """Read and validate a multi-axis run file (ConfigError naming every problem)."""
    p = Path(path)
    return parse_multi_config(read_toml(p), source=str(p), base_dir=p.parent)


def load_any_config(path: str | Path) -> RunConfig | MultiAxisConfig:
    """A single-axis file as :class:`RunConfig`, a multi-axis one as :class:`MultiAxisConfig`."""
    p = Path(path)
    data = read_toml(p)
    if is_multi_axis(data):
        return parse_multi_config(data, source=str(p), base_dir=p.parent)
    from hil.build.config import parse_config

    return parse_config(data, source=str(p), base_dir=p.parent)
