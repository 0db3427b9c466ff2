"""The sweep file: a base run configuration plus axes, and the cases it defines.

A sweep file (TOML)::

    [sweep]
    base = "examples/dd_motor_mracs.toml"  # optional: a run config, relative to this file
    batch_size = 1024                 # optional: cases per batch (the unit of work and output)
    max_case_periods = 1e10           # optional: refuse a bigger sweep up front (see check_size)
    max_memory_mb = 2048              # optional: refuse a sweep that needs more memory

    [base.estimator]                  # optional: overrides merged over the base file
    dead_zone = 0.0

    [[axis]]                          # a grid over any config field, by its dotted name
    name = "disturbance.load_inertia_factor"
    values = [0.5, 1.0, 2.0, 5.0, 10.0]

    [[axis]]                          # random draws: uniform | loguniform | normal
    name = "estimator.theta0_scale"
    distribution = "loguniform"
    low = 0.2
    high = 5.0
    samples = 100
    seed = 1

    [[axis]]                          # variants: each a set of overrides (and its own base)
    name = "controller"
    [axis.variants.adaptive]
    base = "examples/dd_motor_robust_adaptive.toml"
    [axis.variants.pid]
    base = "examples/dd_motor_robust_pid.toml"
    "control.pid.kp" = 300.0

Cases. Grid and variant axes are dimensions of a product; all random axes together are *one*
dimension of ``samples`` Monte Carlo draws (every random axis must give the same ``samples``;
each draws from its own ``numpy.random.default_rng(seed)``, default seed: the axis's index),
placed where the first random axis stands. The case index runs over the product in file order,
the last dimension fastest, so every case is a function of the sweep file alone.

A case's configuration is the base mapping (the variant's base file if it names one, else
``[sweep] base``, else empty) with ``[base]`` merged over it, then the variant's overrides,
then each axis's value set by dotted name (``control.pid.bandwidth_hz``), and is validated by
:func:`hil.build.config.parse_config`. A sweep file is checked up front: every problem (an unknown
field, an empty axis, a bad distribution, a value the configuration rejects) is named in one
:class:`SweepError` (exit 2). Values drawn at random are checked at the support's ends (uniform
and loguniform: ``low`` and ``high``; normal: ``mean``); a draw the configuration rejects
(e.g. a normal draw below a bound) makes that case's error, not the sweep's.

Size. Before anything starts, :func:`check_size` refuses (:class:`SweepError`, exit 2) a sweep
of more than ``max_case_periods`` case-periods (cases × the longest case's periods among the
values checked up front) or one whose memory (the random draws, 8 bytes per sample and random
axis, and the set of finished cases resume keeps, :data:`BYTES_PER_DONE_CASE` per case)
exceeds ``max_memory_mb``; the message gives both figures and both bounds.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.build.config import parse_config
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.sweep.columns import SUMMARY_COLUMNS

__all__ = ["DEFAULT_MAX_CASE_PERIODS", "DEFAULT_MAX_MEMORY_MB", "Axis", "SweepError",
           "SweepSpec", "check_size", "load_sweep", "parse_sweep"]

DISTRIBUTIONS = ("uniform", "loguniform", "normal")
#: Default bound of a sweep's case-periods: ~1 h of the compiled kernel on one core, ~3 days of
#: the scalar simulator; a bigger sweep must say so (``[sweep] max_case_periods``).
DEFAULT_MAX_CASE_PERIODS = 1e10
#: Default bound of the memory a sweep needs (``[sweep] max_memory_mb``).
DEFAULT_MAX_MEMORY_MB = 2048.0
#: Memory per finished case of the resume bookkeeping (a Python ``set`` of ints), bytes.
BYTES_PER_DONE_CASE = 72
_SWEEP_KEYS = {"base", "batch_size", "name", "plot", "max_case_periods", "max_memory_mb"}
_AXIS_KEYS = {"name", "values", "variants", "distribution", "low", "high", "mean", "std",
              "samples", "seed"}
_PLOT_KEYS = {"x", "y", "by", "metric"}


class SweepError(ConfigError):
    """A sweep file is unreadable or names bad axes/values; the message lists every problem."""


@dataclass(frozen=True)
class Axis:
    """One axis: ``kind`` is ``"grid"``, ``"random"`` or ``"variants"``."""

    name: str
    kind: str
    values: tuple[Any, ...] = ()
    variants: tuple[tuple[str, Mapping[str, Any]], ...] = ()
    distribution: str = ""
    low: float = math.nan
    high: float = math.nan
    mean: float = math.nan
    std: float = math.nan
    samples: int = 0
    seed: int = 0

    def draws(self) -> np.ndarray:
        """The ``samples`` random values of a random axis (deterministic from ``seed``)."""
        rng = np.random.default_rng(self.seed)
        if self.distribution == "uniform":
            return rng.uniform(self.low, self.high, self.samples)
        if self.distribution == "loguniform":
            return np.exp(rng.uniform(math.log(self.low), math.log(self.high), self.samples))
        return rng.normal(self.mean, self.std, self.samples)

    @property
    def column_kind(self) -> str:
        """``"float"``, ``"int"``, ``"bool"`` or ``"str"`` (lists/tables as JSON strings)."""
        if self.kind == "random":
            return "float"
        if self.kind == "variants":
            return "str"
        vals = self.values
        if all(isinstance(v, bool) for v in vals):
            return "bool"
        if all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            return "int"
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            return "float"
        return "str"


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep (picklable: it travels to the engines' workers)."""

    source: str
    base: Mapping[str, Any]
    base_dir: str
    axes: tuple[Axis, ...]
    batch_size: int = 1024
    name: str = ""
    plot: Mapping[str, Any] = field(default_factory=dict)
    #: Variant label -> (base mapping, base_dir) for variants that name their own base file.
    variant_bases: Mapping[str, tuple[Mapping[str, Any], str]] = field(default_factory=dict)
    #: Bounds of :func:`check_size` (``[sweep] max_case_periods``, ``max_memory_mb``).
    max_case_periods: float = DEFAULT_MAX_CASE_PERIODS
    max_memory_mb: float = DEFAULT_MAX_MEMORY_MB
    #: Periods of the longest case among the values checked up front (0: not known).
    periods_per_case: int = 0

    # ------------------------------------------------------------------ size
    @property
    def memory_bytes(self) -> int:
        """What the sweep holds in memory whatever its batches: the random draws and the
        resume bookkeeping (see the module docstring)."""
        randoms = sum(1 for ax in self.axes if ax.kind == "random")
        return 8 * self.samples * randoms + BYTES_PER_DONE_CASE * self.num_cases

    # ------------------------------------------------------------------ the case grid
    @property
    def dims(self) -> list[tuple[str, int]]:
        """The product's dimensions: ("axis", index) for grid/variants, ("random", -1)."""
        out: list[tuple[str, int]] = []
        seen_random = False
        for i, ax in enumerate(self.axes):
            if ax.kind == "random":
                if not seen_random:
                    out.append(("random", -1))
                    seen_random = True
            else:
                out.append(("axis", i))
        return out

    def _dim_sizes(self) -> list[int]:
        sizes = []
        for kind, i in self.dims:
            if kind == "random":
                sizes.append(self.samples)
            else:
                ax = self.axes[i]
                sizes.append(len(ax.variants) if ax.kind == "variants" else len(ax.values))
        return sizes

    @property
    def samples(self) -> int:
        """Monte Carlo draws (0 without random axes)."""
        return next((ax.samples for ax in self.axes if ax.kind == "random"), 0)

    @property
    def num_cases(self) -> int:
        """Number of cases (the product of the dimensions; 1 without axes)."""
        return math.prod(self._dim_sizes())

    @functools.cached_property
    def digest(self) -> str:
        """A short hash of the sweep's content (stored with the results, checked on resume)."""
        blob = json.dumps(
            [self.base, [repr(a) for a in self.axes], sorted(self.variant_bases.items())],
            sort_keys=True, default=repr,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def _draws(self) -> dict[int, np.ndarray]:
        cache = _DRAWS.get(self.digest)
        if cache is None:
            cache = {i: ax.draws() for i, ax in enumerate(self.axes) if ax.kind == "random"}
            _DRAWS.clear()  # one sweep per process at a time
            _DRAWS[self.digest] = cache
        return cache

    def params(self, case: int) -> dict[str, Any]:
        """Axis name -> value of case ``case`` (variants: the label)."""
        if not 0 <= case < self.num_cases:
            raise IndexError(f"case {case} out of range 0..{self.num_cases - 1}")
        sizes = self._dim_sizes()
        idx = []
        rem = case
        for size in reversed(sizes):
            idx.append(rem % size)
            rem //= size
        idx.reverse()
        draws = self._draws()
        out: dict[str, Any] = {}
        for (kind, i), j in zip(self.dims, idx, strict=True):
            if kind == "random":
                for a, ax in enumerate(self.axes):
                    if ax.kind == "random":
                        out[ax.name] = float(draws[a][j])
            else:
                ax = self.axes[i]
                out[ax.name] = ax.variants[j][0] if ax.kind == "variants" else ax.values[j]
        return {ax.name: out[ax.name] for ax in self.axes}

    def mapping(self, params: Mapping[str, Any]) -> tuple[dict[str, Any], str]:
        """The raw configuration mapping of a case with these parameters, and its base_dir."""
        base, base_dir = self.base, self.base_dir
        overrides: list[tuple[str, Any]] = []
        for ax in self.axes:
            if ax.kind == "variants":
                label = params[ax.name]
                if label in self.variant_bases:
                    base, base_dir = self.variant_bases[label]
                overrides += [(k, v) for k, v in dict(ax.variants)[label].items() if k != "base"]
        data = dict(base)  # copy-on-write: only the tables on an override's path are copied
        copied: set[int] = {id(data)}
        for key, value in overrides:
            set_dotted(data, key, value, copied)
        for ax in self.axes:
            if ax.kind != "variants":
                set_dotted(data, ax.name, params[ax.name], copied)
        return data, base_dir

    def config(self, case: int, *, build: bool = True) -> tuple[dict[str, Any], RunConfig]:
        """(parameters, validated configuration) of case ``case`` (ConfigError if bad).

        ``build=False`` skips building the law, plant and reference in the validation (the
        engines' workers: the simulation builds them right after, and a case that does not
        build becomes that case's error there).
        """
        params = self.params(case)
        data, base_dir = self.mapping(params)
        cfg = parse_config(data, source=f"{self.source}#case{case}", base_dir=base_dir,
                           build=build)
        return params, cfg

    def batches(self, done: set[int] | None = None) -> Iterator[list[int]]:
        """The cases to run, in batches of ``batch_size`` (cases in ``done`` left out)."""
        total = self.num_cases
        for start in range(0, total, self.batch_size):
            ids = [c for c in range(start, min(start + self.batch_size, total))
                   if done is None or c not in done]
            if ids:
                yield ids


_DRAWS: dict[str, dict[int, np.ndarray]] = {}


def set_dotted(data: dict[str, Any], name: str, value: Any,
               copied: set[int] | None = None) -> None:
    """``data[a][b][c] = value`` for ``name = "a.b.c"`` (tables created as needed).

    With ``copied`` (ids of the tables this mapping owns), every table on the path that is
    not in it is copied first (copy-on-write), so a shared base mapping is never modified.
    """
    parts = name.split(".")
    node = data
    for k, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = {}
            node[part] = nxt
        elif not isinstance(nxt, dict):
            raise SweepError(f"{'.'.join(parts[: k + 1])} is not a table (setting {name})")
        elif copied is not None and id(nxt) not in copied:
            nxt = dict(nxt)
            node[part] = nxt
        if copied is not None:
            copied.add(id(nxt))
        node = nxt
    node[parts[-1]] = copy.deepcopy(value)


def _merge(into: dict[str, Any], over: Mapping[str, Any]) -> None:
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = copy.deepcopy(v)


def _read_toml(path: Path, what: str, errors: list[str]) -> dict[str, Any] | None:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        errors.append(f"{what}: cannot read {path}: {err.strerror or err}")
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        errors.append(f"{what}: {path} is not valid TOML: {err}")
    return None


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _parse_axis(i: int, raw: Any, errors: list[str], here: Path,
                variant_bases: dict[str, tuple[Mapping[str, Any], str]]) -> Axis | None:
    where = f"axis[{i}]"
    if not isinstance(raw, Mapping):
        errors.append(f"{where}: must be a table ([[axis]])")
        return None
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        errors.append(f"{where}: name: required (a dotted config field, e.g. estimator.p0)")
        return None
    where = f"axis[{i}] {name}"
    for key in raw:
        if key not in _AXIS_KEYS:
            errors.append(f"{where}: unknown key {key!r}")
    kinds = [k for k in ("values", "distribution", "variants") if k in raw]
    if len(kinds) != 1:
        errors.append(f"{where}: give exactly one of values, distribution, variants")
        return None
    if "values" in raw:
        vals = raw["values"]
        if not isinstance(vals, list):
            errors.append(f"{where}: values: must be a list")
            return None
        if not vals:
            errors.append(f"{where}: values: empty axis (give at least one value)")
            return None
        return Axis(name=name, kind="grid", values=tuple(vals))
    if "variants" in raw:
        var = raw["variants"]
        if not isinstance(var, Mapping) or not var:
            errors.append(f"{where}: variants: empty axis (give at least one [axis.variants.X])")
            return None
        items = []
        for label, over in var.items():
            if not isinstance(over, Mapping):
                errors.append(f"{where}: variants.{label}: must be a table of dotted overrides")
                continue
            if "base" in over:
                bpath = over["base"]
                if not isinstance(bpath, str):
                    errors.append(f"{where}: variants.{label}.base: must be a path")
                else:
                    p = (here / bpath) if not Path(bpath).is_absolute() else Path(bpath)
                    data = _read_toml(p, f"{where}: variants.{label}.base", errors)
                    if data is not None:
                        variant_bases[label] = (data, str(p.parent))
            items.append((str(label), dict(over)))
        return Axis(name=name, kind="variants", variants=tuple(items))
    dist = raw["distribution"]
    if dist not in DISTRIBUTIONS:
        errors.append(f"{where}: distribution: {dist!r} is not one of {', '.join(DISTRIBUTIONS)}")
        return None
    samples = raw.get("samples")
    if isinstance(samples, float) and math.isfinite(samples) and samples.is_integer():
        samples = int(samples)  # samples = 1e9: TOML has no integer exponent notation
    ok = True
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        errors.append(f"{where}: samples: required, an integer >= 1 (got {samples!r})")
        ok = False
    seed = raw.get("seed", i)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        errors.append(f"{where}: seed: must be an integer >= 0 (got {seed!r})")
        ok = False
    fields: dict[str, float] = {}
    need = ("mean", "std") if dist == "normal" else ("low", "high")
    for key in ("low", "high", "mean", "std"):
        if key in raw and key not in need:
            errors.append(f"{where}: {key}: not a parameter of distribution {dist!r}")
            ok = False
    for key in need:
        v = raw.get(key)
        if not _num(v):
            errors.append(f"{where}: {key}: required for distribution {dist!r}, a number")
            ok = False
        else:
            fields[key] = float(v)  # type: ignore[arg-type]
    if ok and dist != "normal" and not fields["low"] < fields["high"]:
        errors.append(f"{where}: low must be < high (got {fields['low']:g}, {fields['high']:g})")
        ok = False
    if ok and dist == "loguniform" and not fields["low"] > 0.0:
        errors.append(f"{where}: loguniform needs low > 0 (got {fields['low']:g})")
        ok = False
    if ok and dist == "normal" and not fields["std"] > 0.0:
        errors.append(f"{where}: std must be > 0 (got {fields['std']:g})")
        ok = False
    if not ok:
        return None
    return Axis(name=name, kind="random", distribution=dist, samples=int(samples),  # type: ignore[arg-type]
                seed=int(seed), low=fields.get("low", math.nan),
                high=fields.get("high", math.nan), mean=fields.get("mean", math.nan),
                std=fields.get("std", math.nan))


def parse_sweep(data: Mapping[str, Any], *, source: str = "<sweep>",
                base_dir: str | Path = ".") -> SweepSpec:
    """Validate a parsed sweep file; raises :class:`SweepError` naming every problem."""
    errors: list[str] = []
    here = Path(base_dir)
    for key in data:
        if key not in ("sweep", "base", "axis"):
            errors.append(f"{key}: unknown table (sweep, base, axis)")
    sw = data.get("sweep", {})
    if not isinstance(sw, Mapping):
        errors.append("sweep: must be a table")
        sw = {}
    for key in sw:
        if key not in _SWEEP_KEYS:
            errors.append(f"sweep.{key}: unknown key")
    base: dict[str, Any] = {}
    cfg_dir = here
    bpath = sw.get("base")
    if bpath is not None:
        if not isinstance(bpath, str):
            errors.append("sweep.base: must be a path to a run configuration")
        else:
            p = (here / bpath) if not Path(bpath).is_absolute() else Path(bpath)
            loaded = _read_toml(p, "sweep.base", errors)
            if loaded is not None:
                base, cfg_dir = loaded, p.parent
    inline = data.get("base", {})
    if not isinstance(inline, Mapping):
        errors.append("base: must be a table of run-configuration sections")
        inline = {}
    bounds: dict[str, float] = {}
    for key, default in (("max_case_periods", DEFAULT_MAX_CASE_PERIODS),
                         ("max_memory_mb", DEFAULT_MAX_MEMORY_MB)):
        v = sw.get(key, default)
        if not _num(v) or not v > 0:
            errors.append(f"sweep.{key}: must be a number > 0 (got {v!r})")
            v = default
        bounds[key] = float(v)
    batch_size = sw.get("batch_size", 1024)
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        errors.append(f"sweep.batch_size: must be an integer >= 1 (got {batch_size!r})")
        batch_size = 1024
    plot = sw.get("plot", {})
    if not isinstance(plot, Mapping):
        errors.append("sweep.plot: must be a table")
        plot = {}
    for key in plot:
        if key not in _PLOT_KEYS:
            errors.append(f"sweep.plot.{key}: unknown key ({', '.join(sorted(_PLOT_KEYS))})")
    raw_axes = data.get("axis", [])
    if not isinstance(raw_axes, list):
        errors.append("axis: must be an array of tables ([[axis]])")
        raw_axes = []
    variant_bases: dict[str, tuple[Mapping[str, Any], str]] = {}
    axes = []
    for i, raw in enumerate(raw_axes):
        ax = _parse_axis(i, raw, errors, here, variant_bases)
        if ax is not None:
            axes.append(ax)
    names = [a.name for a in axes]
    for name in sorted({n for n in names if names.count(n) > 1}):
        errors.append(f"axis {name}: given more than once")
    reserved = {"case"} | {c for c, _ in SUMMARY_COLUMNS}
    for name in sorted(set(names) & reserved):
        errors.append(f"axis {name}: is a column of the results table; name the axis otherwise")
    samples = {a.samples for a in axes if a.kind == "random"}
    if len(samples) > 1:
        errors.append(
            "axis: random axes form one Monte Carlo dimension; give them the same samples "
            f"(got {', '.join(str(s) for s in sorted(samples))})"
        )
    merged = copy.deepcopy(base)
    _merge(merged, inline)
    spec = SweepSpec(
        source=source, base=merged, base_dir=str(cfg_dir), axes=tuple(axes),
        batch_size=batch_size, name=str(sw.get("name", "")), plot=dict(plot),
        variant_bases={k: (_merged(v[0], inline), v[1]) for k, v in variant_bases.items()},
        max_case_periods=bounds["max_case_periods"], max_memory_mb=bounds["max_memory_mb"],
    )
    if not any(e.startswith(("sweep.base", "axis: random")) for e in errors):
        periods = _check_values(spec, errors)
        spec = dataclasses.replace(spec, periods_per_case=periods)
    if errors:
        raise SweepError(f"{source}: {len(errors)} problem(s):\n  " + "\n  ".join(errors))
    return spec


def _merged(base: Mapping[str, Any], inline: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    _merge(out, inline)
    return out


def _probe_values(ax: Axis) -> list[tuple[str, Any]]:
    if ax.kind == "grid":
        return [(f"values[{k}] = {v!r}", v) for k, v in enumerate(ax.values[:1000])]
    if ax.kind == "random":
        if ax.distribution == "normal":
            return [(f"mean = {ax.mean:g}", ax.mean)]
        return [(f"low = {ax.low:g}", ax.low), (f"high = {ax.high:g}", ax.high)]
    return [(f"variant {label!r}", label) for label, _ in ax.variants]


def _check_values(spec: SweepSpec, errors: list[str]) -> int:
    """Every axis value (random: the support's ends) applied to the base must validate.

    The other axes stay at their first value. A problem naming the axis's field is reported
    once per axis (with the first value that shows it); any other problem once, as the base's.
    Returns the most periods of a configuration checked (for :func:`check_size`).
    """
    periods = 0
    probes = [_probe_values(ax) for ax in spec.axes]
    first = {ax.name: pr[0][1] for ax, pr in zip(spec.axes, probes, strict=True)}
    plan: list[tuple[Axis | None, str, dict[str, Any]]] = [(None, "", dict(first))]
    for axis, pr in zip(spec.axes, probes, strict=True):
        for what, value in pr:
            params = dict(first)
            params[axis.name] = value
            plan.append((axis, what, params))
    seen: set[str] = set()
    for ax, what, params in plan:
        try:
            data, base_dir = spec.mapping(params)
            cfg = parse_config(data, source="case", base_dir=base_dir)
            periods = max(periods, cfg.num_periods)
        except ConfigError as err:
            lines = str(err).splitlines()
            for line in lines[1:] if len(lines) > 1 else [str(err)]:
                msg = line.strip()
                owner = next((a for a in spec.axes
                              if a.kind != "variants" and msg.startswith((a.name + ":",
                                                                          a.name + "."))), None)
                if owner is None and ax is not None and ax.kind == "variants":
                    owner = ax
                key = f"{owner.name if owner else ''}|{msg}"
                if key in seen or f"|{msg}" in seen:
                    continue
                seen.add(key)
                if owner is None:
                    errors.append(f"base configuration: {msg}")
                else:
                    shown = what if owner is ax else f"{params[owner.name]!r}"
                    errors.append(f"axis {owner.name} ({shown}): {msg}")
    return periods


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.2f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.1f} MiB"


def check_size(spec: SweepSpec, *, max_case_periods: float | None = None,
               max_memory_mb: float | None = None) -> None:
    """Refuse, before anything starts, a sweep above its bounds (:class:`SweepError`).

    The bounds are the arguments (``--max-case-periods``, ``--max-memory-mb``), else the sweep
    file's (``[sweep] max_case_periods``, ``max_memory_mb``), else the defaults
    (:data:`DEFAULT_MAX_CASE_PERIODS`, :data:`DEFAULT_MAX_MEMORY_MB`). The message gives the
    sweep's figures and the bounds it exceeds.
    """
    cp_bound = spec.max_case_periods if max_case_periods is None else max_case_periods
    mem_bound = spec.max_memory_mb if max_memory_mb is None else max_memory_mb
    for name, v in (("--max-case-periods", cp_bound), ("--max-memory-mb", mem_bound)):
        if not (math.isfinite(v) and v > 0):
            raise SweepError(f"{name}: must be a number > 0 (got {v!r})")
    cases, periods = spec.num_cases, spec.periods_per_case
    case_periods = cases * periods
    memory = spec.memory_bytes
    problems = []
    if case_periods > cp_bound:
        problems.append(
            f"{cases:,} cases × {periods:,} periods = {case_periods:.3g} case-periods, above "
            f"the bound {cp_bound:.3g} ([sweep] max_case_periods or --max-case-periods)")
    if memory > mem_bound * 2**20:
        draws = memory - BYTES_PER_DONE_CASE * cases
        problems.append(
            f"it needs {_gib(memory)} of memory ({_gib(draws)} for {spec.samples:,} random "
            f"draws, {_gib(memory - draws)} for the resume bookkeeping of {cases:,} cases), "
            f"above the bound {_gib(mem_bound * 2**20)} ([sweep] max_memory_mb or "
            "--max-memory-mb)")
    if problems:
        raise SweepError(f"{spec.source}: sweep too large, nothing started: "
                         + "; and ".join(problems))


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (:class:`SweepError` naming every problem)."""
    p = Path(path)
    errors: list[str] = []
    data = _read_toml(p, "sweep file", errors)
    if data is None:
        raise SweepError(errors[0])
    return parse_sweep(data, source=str(p), base_dir=p.parent)
