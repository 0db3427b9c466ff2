"""Tune the PID baseline for the best RMS tracking error on a set of plants (``hil tune pid``).

A comparison against a PID is only worth something if the PID is as good as its family
allows. This module tunes every continuous parameter of
:class:`hil.adaptive.baselines.PidPositionLaw` for the configured reference, wire model and
torque limit, on either

* the **nominal** plant only (the preset as given), or
* the **robust** set: inertia 0.5, 1, 2, 5, 10 × the rotor inertia times friction 0, 1, 2 ×
  the preset's (viscous, Coulomb and static scaled together), minimising the *worst* RMS
  over the set (minimax).

Tuned parameters (all on a log scale): K_p, K_d, K_i, the derivative filter time constant,
the inertia of the acceleration feedforward and the Coulomb-friction feedforward. The
reference timing (y_m(i) or y_m(i + d)) is a discrete choice: both are tuned and the better
kept. The viscous feedforward is the preset's nominal b (it is 0.4 % of the rated torque).

Method
------
1. **Grid start** (documented, deterministic): pole placement on the nominal rigid body
   (:func:`hil.adaptive.baselines.pid_gains`) at bandwidths 5, 7, 10, 14, 20 and 28 Hz,
   ζ = 0.7 and 1.0, K_i = 0 and 0.1 K_p ω, derivative filter T/2, feedforward of the nominal
   inertia and the nominal Coulomb friction; each timing keeps its best grid point (a
   timing whose best grid point is more than 3x worse than the other's is not searched
   further).
2. **Nelder–Mead** (:func:`scipy.optimize.minimize`, bounded, adaptive) on log10 of the
   objective from that point, restarted with a fresh simplex around its optimum until a
   restart gains less than 1 % (at most three restarts, each a quarter of the budget).
3. Robust only, **active set**: the minimax is tuned on the corner plants plus the nominal;
   then every plant of the set is run, and while the worst one is not in the active set it is
   added and the search restarts from the current optimum (at most three rounds).

A parameter whose optimum lies within 2 % (in log10) of a search bound is reported in
``at_bound``: then the optimum is not interior and the bound, not the PID, decides.

Divergent runs count as an RMS of 1e3 output units (the search steps away from them).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize

from hil.adaptive.baselines import PidPositionLaw, ReferenceTiming, pid_gains
from hil.build.law import pid_law as factory_pid_law
from hil.build.plant import motor_params
from hil.config.run import LAWS, PidConfig, RunConfig
from hil.errors import ConfigError
from hil.offline.sim import SimResult, simulate

__all__ = [
    "FRICTION_FACTORS",
    "INERTIA_FACTORS",
    "PidGains",
    "PlantCase",
    "TuneResult",
    "evaluate_pid",
    "pid_law",
    "plant_set",
    "plant_variant",
    "restarted_nelder_mead",
    "tune_pid",
    "with_pid",
]

#: The robust plant set: load inertia (× rotor inertia) and friction (× the preset's).
INERTIA_FACTORS: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 10.0)
FRICTION_FACTORS: tuple[float, ...] = (0.0, 1.0, 2.0)
_DIVERGED_RMS = 1e3
_GRID_BANDWIDTHS_HZ = (5.0, 7.0, 10.0, 14.0, 20.0, 28.0)
_GRID_ZETAS = (0.7, 1.0)
_GRID_KI_RATIOS = (0.0, 0.1)
TUNED_TIMINGS: tuple[ReferenceTiming, ...] = ("current", "ahead")
_NAMES = ("kp", "kd", "ki", "derivative_filter_s", "inertia_ff_kg_m2", "coulomb_ff_nm")


@dataclass(frozen=True)
class PlantCase:
    """One plant of a set: inertia and friction factors relative to the preset."""

    inertia_factor: float = 1.0
    friction_factor: float = 1.0

    @property
    def label(self) -> str:
        """``J×5 f×2`` style label."""
        return f"J×{self.inertia_factor:g} f×{self.friction_factor:g}"


def plant_set(kind: str) -> tuple[PlantCase, ...]:
    """``"nominal"``: the preset alone; ``"robust"``: the 5 × 3 grid of the module docstring."""
    if kind == "nominal":
        return (PlantCase(),)
    if kind == "robust":
        return tuple(PlantCase(j, f) for j in INERTIA_FACTORS for f in FRICTION_FACTORS)
    raise ConfigError(f"--plants: 'nominal' or 'robust', got {kind!r}")


def plant_variant(cfg: RunConfig, case: PlantCase) -> RunConfig:
    """``cfg`` with the plant's inertia and friction scaled (``plant.inertia_factor`` ...)."""
    plant = dataclasses.replace(
        cfg.plant,
        inertia_factor=cfg.plant.inertia_factor * case.inertia_factor,
        friction_factor=cfg.plant.friction_factor * case.friction_factor,
    )
    return dataclasses.replace(cfg, plant=plant)


@dataclass(frozen=True)
class PidGains:
    """Every setting of the PID baseline that tuning decides (units: rad, N·m, s)."""

    kp: float
    kd: float
    ki: float
    derivative_filter_s: float
    inertia_ff_kg_m2: float
    coulomb_ff_nm: float
    viscous_ff: float
    reference_timing: ReferenceTiming

    def vector(self) -> list[float]:
        """log10 of the tuned parameters, in the order of ``_NAMES``."""
        return [math.log10(getattr(self, k)) for k in _NAMES]

    def with_vector(self, x: Sequence[float]) -> PidGains:
        """A copy with the tuned parameters 10**x."""
        kp, kd, ki, tf, jff, cff = (float(10.0 ** float(v)) for v in x)
        return dataclasses.replace(
            self,
            kp=kp,
            kd=kd,
            ki=ki,
            derivative_filter_s=tf,
            inertia_ff_kg_m2=jff,
            coulomb_ff_nm=cff,
        )

    def as_config(self) -> dict[str, Any]:
        """The ``[control.pid]`` table that reproduces these gains."""
        return {
            "kp": self.kp,
            "kd": self.kd,
            "ki": self.ki,
            "derivative_filter_s": self.derivative_filter_s,
            "inertia_ff_kg_m2": self.inertia_ff_kg_m2,
            "coulomb_ff_nm": self.coulomb_ff_nm,
            "viscous_ff": self.viscous_ff,
            "reference_timing": self.reference_timing,
        }


def pid_law(cfg: RunConfig, gains: PidGains) -> PidPositionLaw:
    """The PID of ``gains`` for the period, n, d and torque limit of ``cfg``
    (:func:`hil.build.law.pid_law`, with the velocity feedforward the tuner always uses)."""
    return factory_pid_law(
        cfg, kp=gains.kp, kd=gains.kd, ki=gains.ki, velocity_feedforward=True,
        reference_timing=gains.reference_timing, derivative_filter_s=gains.derivative_filter_s,
        inertia_ff_kg_m2=gains.inertia_ff_kg_m2, viscous_ff=gains.viscous_ff,
        coulomb_ff_nm=gains.coulomb_ff_nm)


def _rms(res: SimResult) -> float:
    if res.diverged or not math.isfinite(res.rms_error):
        return _DIVERGED_RMS
    return res.rms_error


def evaluate_pid(
    cfg: RunConfig,
    gains: PidGains,
    plants: Sequence[PlantCase],
    *,
    duration_s: float | None = None,
) -> list[float]:
    """RMS tracking error of the PID on each plant (``_DIVERGED_RMS`` for a divergent run)."""
    out = []
    for case in plants:
        c = plant_variant(cfg, case)
        res = simulate(c, law=pid_law(c, gains), duration_s=duration_s, record_estimates=False)
        out.append(_rms(res))
    return out


@dataclass
class TuneResult:
    """Outcome of :func:`tune_pid`."""

    gains: PidGains
    objective: float
    per_plant: dict[str, float]
    worst_plant: str
    grid_start: PidGains
    grid_objective: float
    at_bound: list[str]
    evaluations: int
    wall_time_s: float
    plants: str
    bounds: dict[str, tuple[float, float]] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (``hil tune pid --json``)."""
        return {
            "plants": self.plants,
            "gains": self.gains.as_config(),
            "objective_rms": self.objective,
            "worst_plant": self.worst_plant,
            "per_plant_rms": self.per_plant,
            "grid_start": self.grid_start.as_config(),
            "grid_objective_rms": self.grid_objective,
            "at_bound": self.at_bound,
            "bounds": {k: list(v) for k, v in self.bounds.items()},
            "evaluations": self.evaluations,
            "wall_time_s": self.wall_time_s,
        }


def _bounds(cfg: RunConfig) -> dict[str, tuple[float, float]]:
    j = (cfg.control.pid or PidConfig()).inertia_kg_m2
    if j is None:
        j = motor_params(cfg).inertia_kgm2
    f = motor_params(cfg).coulomb_nm
    t = cfg.control.period_s
    return {
        "kp": (1e-1, 1e6),
        "kd": (1e-3, 1e4),
        "ki": (1e-3, 1e8),
        "derivative_filter_s": (t / 100.0, 0.05),
        "inertia_ff_kg_m2": (j / 100.0, j * 100.0),
        "coulomb_ff_nm": (max(f, 1e-3) / 100.0, max(f, 1e-3) * 20.0),
    }


def _grid(cfg: RunConfig, timing: ReferenceTiming) -> list[PidGains]:
    j = (cfg.control.pid or PidConfig()).inertia_kg_m2
    prm = motor_params(cfg)
    if j is None:
        j = prm.inertia_kgm2
    out = []
    for bw in _GRID_BANDWIDTHS_HZ:
        for zeta in _GRID_ZETAS:
            for ki_ratio in _GRID_KI_RATIOS:
                kp, kd, ki = pid_gains(j, bw, zeta, ki_ratio)
                out.append(
                    PidGains(
                        kp=kp,
                        kd=kd,
                        ki=max(ki, 1e-3),  # log scale: K_i = 1e-3 is PD for every purpose
                        derivative_filter_s=cfg.control.period_s / 2.0,
                        inertia_ff_kg_m2=j,
                        coulomb_ff_nm=max(prm.coulomb_nm, 1e-3),
                        viscous_ff=prm.viscous_nm_s_per_rad,
                        reference_timing=timing,
                    )
                )
    return out


def tune_pid(
    cfg: RunConfig,
    plants: str = "nominal",
    *,
    duration_s: float | None = None,
    max_evaluations: int = 400,
    progress: Callable[[str], None] | None = None,
    on_evaluation: Callable[[int], None] | None = None,
) -> TuneResult:
    """Tune the PID of ``cfg`` (any law; its period, n, d, limits and reference are used).

    Parameters
    ----------
    cfg : RunConfig
        A DD-motor configuration (``plant.preset``).
    plants : {"nominal", "robust"}
        Plant set (see the module docstring); "robust" minimises the worst RMS.
    duration_s : float, optional
        Override ``sim.duration_s`` for every run.
    max_evaluations : int
        Nelder–Mead objective evaluations per timing and round.
    progress : callable, optional
        Called with one line of progress text now and then.
    on_evaluation : callable, optional
        Called with the count after every objective evaluation (a progress bar; at most
        :func:`max_tune_evaluations` of them).
    """
    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: tuning needs a motor preset (the plant set scales it)")
    if max_evaluations < 1:
        raise ConfigError("max_evaluations: must be >= 1")
    t0 = time.perf_counter()
    everything = plant_set(plants)
    if plants == "robust":
        corners = {
            PlantCase(min(INERTIA_FACTORS), min(FRICTION_FACTORS)),
            PlantCase(min(INERTIA_FACTORS), max(FRICTION_FACTORS)),
            PlantCase(max(INERTIA_FACTORS), min(FRICTION_FACTORS)),
            PlantCase(max(INERTIA_FACTORS), max(FRICTION_FACTORS)),
            PlantCase(),
        }
        active = [p for p in everything if p in corners]
    else:
        active = list(everything)
    bounds = _bounds(cfg)
    lo = np.log10([bounds[k][0] for k in _NAMES])
    hi = np.log10([bounds[k][1] for k in _NAMES])
    evaluations = 0

    def objective(g: PidGains, set_: Sequence[PlantCase]) -> float:
        nonlocal evaluations
        evaluations += 1
        value = max(evaluate_pid(cfg, g, set_, duration_s=duration_s))
        if on_evaluation is not None:
            on_evaluation(evaluations)
        return value

    say = progress or (lambda _s: None)
    starts: list[tuple[float, PidGains]] = []
    for timing in TUNED_TIMINGS:
        scored = [(objective(g, active), g) for g in _grid(cfg, timing)]
        starts.append(min(scored, key=lambda s: s[0]))
        say(f"grid ({timing}): best RMS {starts[-1][0]:.3g}")
    grid_obj, grid_best = min(starts, key=lambda s: s[0])

    def search(start: PidGains, set_: Sequence[PlantCase]) -> tuple[float, PidGains]:
        x0 = np.clip(np.asarray(start.vector()), lo, hi)

        def fun(x: np.ndarray) -> float:
            return math.log10(objective(start.with_vector(np.clip(x, lo, hi)), set_))

        best_f, x = restarted_nelder_mead(fun, x0, lo, hi, max_evaluations)
        return 10.0**best_f, start.with_vector([float(v) for v in x])

    results = []
    for obj, start in starts:
        if obj > 3.0 * grid_obj:
            say(f"Nelder-Mead ({start.reference_timing}): skipped, grid > 3x the other timing")
            continue
        results.append(search(start, active))
        say(f"Nelder-Mead ({start.reference_timing}): RMS {results[-1][0]:.3g} on {len(active)}")
    _obj, best = min(results, key=lambda s: s[0])
    per = evaluate_pid(cfg, best, everything, duration_s=duration_s)
    for _round in range(3):
        worst = everything[int(np.argmax(per))]
        if worst in active:
            break
        active.append(worst)
        say(f"adding {worst.label} (RMS {max(per):.3g}) to the active set")
        _obj, best = search(best, active)
        per = evaluate_pid(cfg, best, everything, duration_s=duration_s)
    x = np.asarray(best.vector())
    span = hi - lo
    at_bound = [
        k
        for k, v, a, b, s in zip(_NAMES, x, lo, hi, span, strict=True)
        if v - a < 0.02 * s or b - v < 0.02 * s
    ]
    k_worst = int(np.argmax(per))
    return TuneResult(
        gains=best,
        objective=max(per),
        per_plant={p.label: r for p, r in zip(everything, per, strict=True)},
        worst_plant=everything[k_worst].label,
        grid_start=grid_best,
        grid_objective=grid_obj,
        at_bound=at_bound,
        evaluations=evaluations,
        wall_time_s=time.perf_counter() - t0,
        plants=plants,
        bounds=bounds,
    )


def max_tune_evaluations(max_evaluations: int) -> int:
    """An upper bound on :func:`tune_pid`'s objective evaluations (for a progress bar's ETA):
    the grid of both timings, two searches and three active-set rounds, each a Nelder-Mead
    of ``max_evaluations`` with up to three restarts of a quarter of it."""
    grid = len(TUNED_TIMINGS) * len(_GRID_BANDWIDTHS_HZ) * len(_GRID_ZETAS) * len(
        _GRID_KI_RATIOS)
    return grid + (len(TUNED_TIMINGS) + 3) * restarted_budget(max_evaluations)


def restarted_budget(max_evaluations: int) -> int:
    """The most objective evaluations :func:`restarted_nelder_mead` makes: ``max_evaluations``
    and up to three restarts of a quarter of it."""
    return max_evaluations + 3 * max(max_evaluations // 4, 1)


def restarted_nelder_mead(
    fun: Callable[[np.ndarray], float], x0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    max_evaluations: int,
) -> tuple[float, np.ndarray]:
    """Bounded Nelder-Mead from ``x0``, restarted with a fresh simplex around the last optimum
    until a restart gains less than 1 % (log10 objective: 0.0043; a collapsed simplex is the
    usual way it stalls), at most three restarts of a quarter of the budget each."""
    best_f = math.inf
    x = x0
    budget = max_evaluations
    for _restart in range(4):
        res = minimize(
            fun,
            x,
            method="Nelder-Mead",
            bounds=list(zip(lo, hi, strict=True)),
            options={"maxfev": budget, "xatol": 1e-3, "fatol": 1e-4, "adaptive": True},
        )
        budget = max(max_evaluations // 4, 1)
        gain = best_f - float(res.fun)
        if float(res.fun) < best_f:
            best_f, x = float(res.fun), np.clip(res.x, lo, hi)
        if gain < math.log10(1.01):
            break
    return best_f, x


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(doc: dict[str, Any], header: Sequence[str] = ()) -> str:
    """Plain TOML text of ``doc`` (tables of scalars/lists, nested tables as [a.b])."""
    lines = [f"# {h}" for h in header]

    def table(name: str, tab: dict[str, Any]) -> None:
        scalars = {k: v for k, v in tab.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in tab.items() if isinstance(v, dict)}
        if name and (scalars or not subs):
            lines.append("")
            lines.append(f"[{name}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in subs.items():
            table(f"{name}.{k}" if name else k, v)

    table("", doc)
    return "\n".join(lines).lstrip("\n") + "\n"


def with_pid(source: dict[str, Any], gains: PidGains) -> dict[str, Any]:
    """``source`` (a TOML document) with ``control.law = "pid"`` and these gains."""
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in source.items()}
    control = dict(doc.get("control", {}))
    pid = dict(control.get("pid", {}))
    for key in ("bandwidth_hz", "zeta", "ki_ratio"):
        pid.pop(key, None)
    pid.update(gains.as_config())
    for law in LAWS:  # another law's sub-table would be an error with law = "pid"
        control.pop(law, None)
    control["law"] = "pid"
    control["pid"] = pid
    doc["control"] = control
    return doc


def tuned_config_text(source: dict[str, Any], result: TuneResult, source_name: str) -> str:
    """The TOML document ``source`` with ``control.law = "pid"`` and the tuned gains."""
    doc = with_pid(source, result.gains)
    header = [
        f"PID tuned by `hil tune pid {source_name} --plants {result.plants}` "
        "(hil.offline.tune: grid start, then Nelder-Mead on log10 of the RMS error).",
        f"Objective (worst RMS over the {result.plants} plant set): "
        f"{result.objective:.4g} rad at {result.worst_plant}; "
        f"grid start {result.grid_objective:.4g}.",
        "Parameters at a search bound: " + (", ".join(result.at_bound) or "none") + ".",
    ]
    return dump_toml(doc, header)
