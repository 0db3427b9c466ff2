"""The adaptive law on a real encoder and a real load (issue 17 item 3): seeded scenarios.

Each scenario is a ``hil sim`` run of the demo's law (DMB1045 with friction and current lag,
over the wire, T = 2 ms, n = 2; by default ``examples/compare/adaptive_move.toml``, the law
started from the nominal model) with one thing made hard: encoder noise, a load torque at
rest, 0.01 rad moves, a creep, a payload change. docs/robust_law.md has the figures.

Encoder noise: until ``[sim]`` takes a noise σ of its own, the measurement the *law* sees is
the true encoder reading plus ``round(σ·N(0, 1))`` counts from a seeded generator
(:class:`NoisyMeasurement`, a wrapper around the law); the simulator's record (``y``, the
errors, the rest figures) stays on the true encoder position. Once ``[sim]`` has its own
encoder noise field, a scenario can set it in ``overrides`` instead (and read the
true-position rest error from the ``hil sim --json`` summary); the wrapper then goes. The
PID baseline
(``examples/compare/pid_nominal_move.toml``) runs through the same wrapper for the torque step
comparison.

Figures per run (over the whole run unless said):

``rms_rad``            RMS of the true error y − y_m.
``rest_counts``        max |y − y_m| in counts over the rests: periods at which y_m has not
                       moved for :data:`REST_SETTLE_S` or more (any reference kind).
``torque_step_rms_nm`` RMS of the steps between consecutive torque setpoints the drive
                       applies (u_1(i), .., u_n(i), u_1(i+1), ..: the sub-period sequence).
``inertia_ratio``      J implied by θ̂ at the end / true J (the payload included).
``recovery_s``         after a payload change: the time from the change until the inertia
                       estimate enters ±10 % of the new J and stays there (inf: never).

The law runs with :data:`hil.adaptive.options.ROBUST_OPTIONS` and P(0) =
:data:`hil.adaptive.options.ROBUST_P0` over the estimator of that file (what an
identification hands over: the nominal model) and the feedback design
:data:`hil.adaptive.options.ROBUST_FEEDBACK` in ``[control.mracs]``; ``--legacy`` runs the
file as it is (the law before issue 17), ``--estimator-only`` the robust estimator on the
file's feedback, ``--pid`` adds the nominal PID under the same noise, ``--table`` prints
the law before, the robust estimator alone, the robust law and the PID as the markdown
table of docs/robust_law.md, ``--tradeoff`` the feedback designs (A*, observer, roll-off,
Ω) against RMS, rest error and torque step RMS at σ = 0 and 1 count, ``--demo``
hil/data/demo.toml itself (as shipped, robust estimator, robust law) at σ = 0 and 1.

Usage: .venv/bin/python tools/robust_law_scenarios.py [--legacy | --estimator-only] [--pid]
       [--json] [--table | --tradeoff | --demo] [NAME ...]
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import tempfile
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.units import RAD_PER_COUNT  # noqa: E402
from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue  # noqa: E402
from hil.adaptive.friction import implied_inertia  # noqa: E402
from hil.adaptive.options import (  # noqa: E402
    ROBUST_FEEDBACK,
    ROBUST_GATE,
    ROBUST_OPTIONS,
    ROBUST_P0,
)
from hil.build.config import parse_config  # noqa: E402
from hil.build.law import build_law  # noqa: E402
from hil.config.run import RunConfig  # noqa: E402
from hil.offline.sim import SimResult, simulate  # noqa: E402

DEMO = ROOT / "hil" / "data" / "demo.toml"
COMPARE = ROOT / "examples" / "compare" / "adaptive_move.toml"
PID = ROOT / "examples" / "compare" / "pid_nominal_move.toml"
#: y_m still for this long: the period counts as rest, s.
REST_SETTLE_S = 0.2


class NoisyMeasurement:
    """A law that sees y + round(σ·N(0, 1)) counts (seeded); everything else passes through."""

    def __init__(self, law: ControlLaw, sigma_counts: float, seed: int) -> None:
        self.law = law
        self.n = law.n
        self.delay_periods = law.delay_periods
        self.sigma = float(sigma_counts)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def _noisy(self, y: float) -> float:
        if self.sigma <= 0.0:
            return y
        return y + float(np.rint(self._rng.standard_normal() * self.sigma)) * RAD_PER_COUNT

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        return np.array(self.step_list(y, y_m_ahead))

    def step_list(self, y: float, y_m_ahead: float) -> list[float]:
        return self.law.step_list(self._noisy(y), y_m_ahead)

    def record_applied(self, u_applied: Sequence[float]) -> None:
        self.law.record_applied(u_applied)

    def reset(self) -> None:
        self.law.reset()
        self._rng = np.random.default_rng(self.seed)

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return self.law.telemetry()


@dataclass(frozen=True)
class Scenario:
    """One seeded run: overrides of the demo's TOML, encoder noise σ (counts), seed."""

    name: str
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    sigma_counts: float = 0.0
    seed: int = 1
    reference_csv: tuple[tuple[float, float], ...] = ()
    """(t, y_m) knots of a piecewise-linear reference instead of the demo's moves."""
    reference: Mapping[str, Any] | None = None
    """A whole ``[reference]`` table instead of the demo's moves (e.g. the step + sine)."""


def _creep() -> tuple[tuple[float, float], ...]:
    # 1 mrad at 0.5 mrad/s (below friction_velocity = 3 mrad/s), a rest, then a 1 rad move
    # shaped like the demo's (sampled minimum-jerk, 0.6 s) and a rest.
    knots: list[tuple[float, float]] = [(0.0, 0.0), (0.5, 0.0), (2.5, 1e-3), (3.0, 1e-3)]
    for k in range(1, 301):  # every period: the sampled reference is the move itself
        s = k / 300
        knots.append((3.0 + 0.6 * s, 1e-3 + (10 * s**3 - 15 * s**4 + 6 * s**5)))
    knots.append((5.0, 1.001))
    return tuple(knots)


#: The scenarios of issue 17 item 3 (σ = 0 and 1 count each where noise matters).
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("moves"),
    Scenario("moves_s1", sigma_counts=1.0),
    Scenario("moves_s2", sigma_counts=2.0),
    Scenario("load_0.5nm", {"disturbance": {"torque_nm": 0.5, "torque_at_s": 0.75}}),
    Scenario("load_0.5nm_s1", {"disturbance": {"torque_nm": 0.5, "torque_at_s": 0.75}}, 1.0),
    Scenario("small_moves", {"reference": {"amplitude": 0.01}}),
    Scenario("small_moves_s1", {"reference": {"amplitude": 0.01}}, 1.0),
    Scenario("creep", reference_csv=_creep()),
    Scenario("creep_s1", sigma_counts=1.0, reference_csv=_creep()),
    Scenario("payload_0.3x", {"disturbance": {"load_inertia_factor": 0.3,
                                              "load_step_at_s": 2.05},
                              "sim": {"duration_s": 6.0}}),
    Scenario("payload_5x", {"disturbance": {"load_inertia_factor": 5.0,
                                            "load_step_at_s": 2.05},
                            "sim": {"duration_s": 6.0}}),
    Scenario("payload_0.3x_s1", {"disturbance": {"load_inertia_factor": 0.3,
                                                 "load_step_at_s": 2.05},
                                 "sim": {"duration_s": 6.0}}, 1.0),
    Scenario("payload_5x_s1", {"disturbance": {"load_inertia_factor": 5.0,
                                               "load_step_at_s": 2.05},
                               "sim": {"duration_s": 6.0}}, 1.0),
)
BY_NAME = {s.name: s for s in SCENARIOS}


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with the tables of ``over`` merged in, recursively (a copy)."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def scenario_config(
    sc: Scenario, *, base: Path = COMPARE, estimator: Mapping[str, Any] | None = None,
    workdir: Path | None = None, feedback: Mapping[str, Any] | None = None,
) -> RunConfig:
    """The run configuration of ``sc`` on the configuration file ``base`` (the demo's), with
    ``estimator`` merged into ``[estimator]`` and ``feedback`` into ``[control.mracs]``."""
    doc = tomllib.loads(base.read_text())
    doc = _merge(doc, sc.overrides)
    if sc.reference is not None:
        doc["reference"] = dict(sc.reference)
    if estimator:
        doc = _merge(doc, {"estimator": estimator})
    if feedback:
        doc = _merge(doc, {"control": {"mracs": feedback}})
    if sc.reference_csv:
        if workdir is None:
            raise ValueError("a csv reference needs a workdir")
        path = workdir / f"{sc.name}.csv"
        t = np.arange(0.0, doc["sim"]["duration_s"] + 0.1, doc["control"]["period_s"])
        kt, ky = zip(*sc.reference_csv, strict=True)
        ym = np.interp(t, kt, ky)
        rows = "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, ym, strict=True))
        path.write_text("time_s,value\n" + rows)
        doc["reference"] = {"kind": "csv", "units": "rad", "path": str(path)}
    return parse_config(doc, source=f"scenario {sc.name}", base_dir=base.parent)


def rest_mask(t: FloatArray, y_m: FloatArray, period_s: float) -> Any:
    """Periods at which y_m has not moved for :data:`REST_SETTLE_S` or more."""
    moved = np.concatenate(([False], np.diff(y_m) != 0.0))
    still = np.zeros(len(t), dtype=bool)
    last = -math.inf
    need = REST_SETTLE_S - 1e-9
    for i in range(len(t)):
        if moved[i]:
            last = t[i]
        still[i] = t[i] - last >= need and t[i] >= need
    return still


def figures(cfg: RunConfig, res: SimResult) -> dict[str, Any]:
    """The figures of the module docstring from one run."""
    T = cfg.control.period_s
    err = res.y - res.y_m
    rest = rest_mask(res.t, res.y_m, T)
    flat = res.u.reshape(-1)
    steps = np.diff(flat)
    out: dict[str, Any] = {
        "rms_rad": float(np.sqrt(np.mean(err**2))),
        "rest_counts": float(np.max(np.abs(err[rest]))) / RAD_PER_COUNT if rest.any() else None,
        "torque_step_rms_nm": float(np.sqrt(np.mean(steps**2))),
        "peak_torque_nm": float(np.max(np.abs(flat))),
        "diverged": res.diverged,
    }
    x = res.extra
    if "inertia_implied_kg_m2" in x:
        out["inertia_ratio"] = x["inertia_implied_kg_m2"] / x["inertia_true_kg_m2"]
        dist = cfg.disturbance
        if dist.load_step_at_s is not None and res.theta.size:
            mc = cfg.control.mracs
            assert mc is not None
            nd = len(res.theta[0]) - (1 if mc.shared_b_n else cfg.control.n) - len(mc.load_terms)
            n_b = 1 if mc.shared_b_n else cfg.control.n
            j_true = x["inertia_true_kg_m2"]
            ratio = np.array([implied_inertia(th, nd, n_b) for th in res.theta]) / j_true
            after = res.t >= dist.load_step_at_s
            bad = after & ~(np.abs(ratio - 1.0) <= 0.1)
            idx = np.nonzero(bad)[0]
            if not after.any() or (idx.size and idx[-1] == len(res.t) - 1):
                out["recovery_s"] = math.inf
            else:
                last = res.t[idx[-1]] + T if idx.size else dist.load_step_at_s
                out["recovery_s"] = float(last - dist.load_step_at_s)
    return out


def run(
    sc: Scenario, *, base: Path = COMPARE, estimator: Mapping[str, Any] | None = None,
    feedback: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Simulate ``sc`` (deterministic: the plant, the noise and the law are seeded)."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = scenario_config(sc, base=base, estimator=estimator, workdir=Path(tmp),
                              feedback=feedback)
        law = NoisyMeasurement(build_law(cfg), sc.sigma_counts, sc.seed)
        res = simulate(cfg, law=law)
    return figures(cfg, res)


def _cell(v: Any, fmt: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return format(v, fmt)


def table(rows: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """A markdown table: one line per scenario and controller (``rows[scenario][ctrl]``)."""
    head = ("| scenario | controller | RMS (rad) | rest max (counts) | torque step RMS (N·m) "
            "| peak torque (N·m) | Ĵ / J at the end | recovery to ±10 % (s) |")
    out = [head, "|" + "---|" * 8]
    for name, ctrls in rows.items():
        for ctrl, f in ctrls.items():
            out.append(
                f"| {name} | {ctrl} | {_cell(f['rms_rad'], '.3g')} "
                f"| {_cell(f['rest_counts'], '.1f')} | {_cell(f['torque_step_rms_nm'], '.3f')} "
                f"| {_cell(f['peak_torque_nm'], '.2f')} | {_cell(f.get('inertia_ratio'), '.3f')} "
                f"| {_cell(f.get('recovery_s'), '.2f')} |"
            )
    return "\n".join(out)


#: The robust law's ``[estimator]``: ROBUST_OPTIONS and ROBUST_GATE with P(0) = ROBUST_P0.
ROBUST_LAW_ESTIMATOR: dict[str, Any] = {**ROBUST_OPTIONS, **ROBUST_GATE, "p0": list(ROBUST_P0)}


def robust(sc: Scenario, **kw: Any) -> dict[str, Any]:
    """:func:`run` with the robust law: ROBUST_LAW_ESTIMATOR and ROBUST_FEEDBACK."""
    return run(sc, estimator=ROBUST_LAW_ESTIMATOR, feedback=ROBUST_FEEDBACK, **kw)


def _poly(*roots: float) -> list[float]:
    """prod (1 - r z^-1), ascending powers of z^-1."""
    p = [1.0]
    for r in roots:
        p = [a - r * b for a, b in zip([*p, 0.0], [0.0, *p], strict=True)]
    return p


#: The feedback designs of ``--tradeoff`` (name, ``[control.mracs]`` fields).
DESIGNS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("A* (1-0.6)² (shipped)", {}),
    ("A* (1-0.6)², no Ω", {"input_difference": False}),
    ("A* (1-0.8)²", {"a_star": _poly(0.8, 0.8)}),
    ("A* (1-0.9)²", {"a_star": _poly(0.9, 0.9)}),
    ("roll-off 1", {"rolloff": 1}),
    ("roll-off 2", {"rolloff": 2}),
    ("observer (1-0.7)", {"observer": _poly(0.7)}),
    ("roll-off 1, observer (1-0.5)", {"rolloff": 1, "observer": _poly(0.5)}),
    ("roll-off 1, observer (1-0.7)", {"rolloff": 1, "observer": _poly(0.7)}),
    ("roll-off 1, observer (1-0.6)²", {"rolloff": 1, "observer": _poly(0.6, 0.6)}),
    ("roll-off 2, observer (1-0.6)²", {"rolloff": 2, "observer": _poly(0.6, 0.6)}),
    ("A* (1-0.5)², roll-off 1, observer (1-0.6)²",
     {"a_star": _poly(0.5, 0.5), "rolloff": 1, "observer": _poly(0.6, 0.6)}),
    ("roll-off 1, observer (1-0.6)³, integral",
     {"rolloff": 1, "observer": _poly(0.6, 0.6, 0.6), "integral": True}),
    ("roll-off 1, observer (1-0.7)²(1-0.5), integral",
     {"rolloff": 1, "observer": _poly(0.7, 0.7, 0.5), "integral": True}),
    ("roll-off 1, observer (1-0.7)³, integral (robust)", dict(ROBUST_FEEDBACK)),
    ("roll-off 1, observer (1-0.75)³, integral",
     {"rolloff": 1, "observer": _poly(0.75, 0.75, 0.75), "integral": True}),
)


def tradeoff() -> str:
    """The ``--tradeoff`` table: each design with the true parameters fixed and with the
    robust estimator, moves at σ = 0 and 1 count, the load torque's rest error (noise-free)
    and the 0.3× payload's recovery at σ = 1."""
    head = ("| feedback | law | RMS σ=0 (rad) | torque step σ=0 (N·m) | RMS σ=1 (rad) "
            "| rest σ=1 (counts) | torque step σ=1 (N·m) | rest, 0.5 N·m load (counts) "
            "| 0.3× payload σ=1: recovery (s) |")
    out = [head, "|" + "---|" * 9]
    moves, noisy = BY_NAME["moves"], BY_NAME["moves_s1"]
    for name, fb in DESIGNS:
        laws: list[tuple[str, Mapping[str, Any]]] = [("fixed, true θ", {"adaptive": False}),
                                                     ("robust estimator", ROBUST_OPTIONS)]
        if fb.get("integral"):
            laws.append(("robust estimator, P(0) = ROBUST_P0", ROBUST_LAW_ESTIMATOR))
        for law, est in laws:
            a, b = run(moves, estimator=est, feedback=fb), run(noisy, estimator=est, feedback=fb)
            load = run(BY_NAME["load_0.5nm"], estimator=est, feedback=fb)
            pay = (run(BY_NAME["payload_0.3x_s1"], estimator=est, feedback=fb)
                   if law != "fixed, true θ" else {})
            out.append(
                f"| {name} | {law} | {_cell(a['rms_rad'], '.3g')} "
                f"| {_cell(a['torque_step_rms_nm'], '.3f')} | {_cell(b['rms_rad'], '.3g')} "
                f"| {_cell(b['rest_counts'], '.1f')} | {_cell(b['torque_step_rms_nm'], '.3f')} "
                f"| {_cell(load['rest_counts'], '.1f')} | {_cell(pay.get('recovery_s'), '.2f')} |"
            )
        print(f"{name} done", file=sys.stderr, flush=True)
    return "\n".join(out)


def demo_table() -> str:
    """``--demo``: hil/data/demo.toml itself (25 % off, no friction known) as shipped, with
    the robust estimator, and with the robust law, at σ = 0 and 1 count: the figures the
    demo must keep (rest <= 2 counts, inertia within 20 %)."""
    head = ("| law | σ (counts) | RMS (rad) | rest max (counts) | torque step RMS (N·m) "
            "| peak torque (N·m) | Ĵ / J at the end |")
    out = [head, "|" + "---|" * 7]
    for name, est, fb in (("demo as shipped", None, None),
                          ("robust estimator", ROBUST_OPTIONS, None),
                          ("robust", ROBUST_LAW_ESTIMATOR, ROBUST_FEEDBACK)):
        for sigma in (0.0, 1.0):
            f = run(Scenario("demo", sigma_counts=sigma), base=DEMO, estimator=est, feedback=fb)
            out.append(
                f"| {name} | {sigma:g} | {_cell(f['rms_rad'], '.3g')} "
                f"| {_cell(f['rest_counts'], '.1f')} | {_cell(f['torque_step_rms_nm'], '.3f')} "
                f"| {_cell(f['peak_torque_nm'], '.2f')} | {_cell(f.get('inertia_ratio'), '.3f')} |"
            )
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="scenarios (default: all)")
    ap.add_argument("--legacy", action="store_true",
                    help="the estimator of the configuration file as it is (the law before "
                         "issue 17), not hil.adaptive.options.ROBUST_OPTIONS")
    ap.add_argument("--estimator-only", action="store_true",
                    help="ROBUST_OPTIONS on the file's own feedback (no ROBUST_FEEDBACK)")
    ap.add_argument("--pid", action="store_true", help="also the nominal PID, same noise")
    ap.add_argument("--demo", action="store_true",
                    help="hil/data/demo.toml as shipped / robust estimator / robust law, σ = 0, 1")
    ap.add_argument("--tradeoff", action="store_true",
                    help="the feedback designs against RMS, rest and torque step (markdown)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--table", action="store_true",
                    help="a markdown table: the law before issue 17, the robust set, the PID")
    args = ap.parse_args(argv)
    unknown = [n for n in args.names if n not in BY_NAME]
    if unknown:
        print(f"unknown scenario(s) {unknown}; known: {list(BY_NAME)}", file=sys.stderr)
        return 2
    chosen = [BY_NAME[n] for n in args.names] or list(SCENARIOS)
    if args.tradeoff:
        print(tradeoff())
        return 0
    if args.demo:
        print(demo_table())
        return 0
    if args.table:
        grid: dict[str, dict[str, Any]] = {}
        for sc in chosen:
            grid[sc.name] = {"before": run(sc),
                             "robust estimator": run(sc, estimator=ROBUST_OPTIONS),
                             "robust": robust(sc), "PID": run(sc, base=PID)}
            print(f"{sc.name} done", file=sys.stderr, flush=True)
        print(table(grid))
        return 1 if any(f["diverged"] for c in grid.values() for f in c.values()) else 0
    est = None if args.legacy else dict(
        ROBUST_OPTIONS if args.estimator_only else ROBUST_LAW_ESTIMATOR)
    fb = None if args.legacy or args.estimator_only else dict(ROBUST_FEEDBACK)
    rows: dict[str, Any] = {}
    for sc in chosen:
        rows[sc.name] = run(sc, estimator=est, feedback=fb)
        if args.pid:
            rows[sc.name + "/pid"] = run(sc, base=PID)
        if not args.json:
            for k in (sc.name, sc.name + "/pid"):
                if k in rows:
                    print(k, {a: (round(b, 8) if isinstance(b, float) else b)
                              for a, b in rows[k].items()}, flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 1 if any(r["diverged"] for r in rows.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
