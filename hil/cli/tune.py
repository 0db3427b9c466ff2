"""``hil tune pid CONFIG.toml [--plants nominal|robust | --from IDENT.json | --check] ...``.

Tunes the PID baseline (:mod:`hil.offline.tune`) for the configuration's plant, reference, period,
delay and torque limit: at the nominal plant, or for the best worst case over the robust
plant set (inertia 0.5-10x, friction 0-2x), or, with ``--from IDENT.json`` (``hil identify
--json``), the auto-tuned PID a drive ships: the best RMS on the identified plant with gain
margin >= 6 dB, phase margin >= 45° on the identified loop, integral action on and the
friction feedforward from the identification (:func:`hil.offline.tune.auto_tune_pid`). Prints the
gains, the RMS and the stability margins of the PID (:mod:`hil.offline.margins`); ``--write``
writes the configuration with ``control.law = "pid"`` and the tuned ``[control.pid]``
table. ``--check`` tunes nothing: it prints the margins of the configuration's own PID
and exits 1 if they are below ``--gain-margin-db`` / ``--phase-margin-deg``.
Exit codes: 0 ok, 1 margins not met (``--check``) or no design meets them, 2 bad input.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from hil.build.config import load_config
from hil.errors import ConfigError

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``tune`` subcommand to the ``hil`` parser."""
    p = subparsers.add_parser(
        "tune",
        help="tune a baseline controller (PID) for a plant set",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("what", choices=["pid"], help="what to tune")
    p.add_argument("config", metavar="CONFIG.toml", help="run configuration (TOML)")
    p.add_argument(
        "--plants",
        choices=["nominal", "robust"],
        default="nominal",
        help="nominal plant only, or best worst case over the robust set (default nominal)",
    )
    p.add_argument("--from", dest="from_ident", metavar="IDENT.json",
                   help="auto-tune on the plant hil identify --json found, within the margins")
    p.add_argument("--check", action="store_true",
                   help="print the margins of the configuration's own PID (nothing tuned)")
    p.add_argument("--gain-margin-db", type=float, default=6.0, metavar="DB",
                   help="--from / --check: least gain margin, dB (default 6)")
    p.add_argument("--phase-margin-deg", type=float, default=45.0, metavar="DEG",
                   help="--from / --check: least phase margin, degrees (default 45)")
    p.add_argument("--write", metavar="OUT.toml", help="write the tuned configuration here")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--duration", metavar="S", type=float, help="override sim.duration_s")
    p.add_argument(
        "--max-evaluations",
        metavar="N",
        type=int,
        default=400,
        help="Nelder-Mead evaluations per reference timing and round (default 400)",
    )
    p.set_defaults(func=run)


def _margin_lines(label: str, m: Any) -> str:
    return f"  margins {label}: {m.text()}"


def _check(args: argparse.Namespace) -> int:
    from hil.offline.autotune import config_margins

    cfg = load_config(args.config)
    m = config_margins(cfg)
    ok = m.meets(args.gain_margin_db, args.phase_margin_deg)
    if args.json:
        print(json.dumps({"margins": m.as_dict(), "meets": ok,
                          "required": {"gain_margin_db": args.gain_margin_db,
                                       "phase_margin_deg": args.phase_margin_deg}}, indent=2))
    else:
        print(f"hil tune pid {args.config} --check:")
        print(_margin_lines("on the configuration's plant", m))
        print(f"  required: gain margin >= {args.gain_margin_db:g} dB, phase margin >= "
              f"{args.phase_margin_deg:g}°: {'met' if ok else 'NOT MET'}")
    return 0 if ok else 1


def _from_ident(args: argparse.Namespace) -> int:
    from hil.offline.autotune import (
        auto_tune_pid,
        auto_tuned_config_text,
        config_margins,
        max_auto_tune_evaluations,
    )
    from hil.offline.identify import Identification

    cfg = load_config(args.config)
    try:
        doc = json.loads(Path(args.from_ident).read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ConfigError(f"--from {args.from_ident}: cannot read JSON: {err}") from err
    ident = Identification.from_summary(doc, source=args.from_ident)
    with _progress(max_auto_tune_evaluations(args.max_evaluations), "tune pid --from") as (
            progress, on_evaluation):
        res = auto_tune_pid(cfg, ident, gain_margin_db=args.gain_margin_db,
                            phase_margin_deg=args.phase_margin_deg, duration_s=args.duration,
                            max_evaluations=args.max_evaluations, progress=progress,
                            on_evaluation=on_evaluation)
    out = res.summary()
    on_cfg = config_margins(cfg, res.gains) if cfg.plant.preset is not None else None
    if on_cfg is not None:
        out["margins_on_configured_plant"] = on_cfg.as_dict()
    if args.write:
        source = tomllib.loads(Path(args.config).read_text(encoding="utf-8"))
        Path(args.write).write_text(auto_tuned_config_text(source, res, args.config,
                                                           args.from_ident), encoding="utf-8")
        out["written"] = args.write
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    g = res.gains
    print(f"hil tune pid {args.config} --from {args.from_ident}: {res.evaluations} runs, "
          f"{res.wall_time_s:.1f} s")
    _print_gains(g)
    print(f"  RMS error on the identified plant: {res.rms:.4g} rad")
    print(_margin_lines("on the identified loop", res.margins))
    print(f"  integral action: K_i/K_p = {res.integral_ratio:.3g} × the crossover (>= "
          f"{res.constraints['integral_ratio']:g})")
    if on_cfg is not None:
        print(_margin_lines("on the configuration's plant", on_cfg))
    if args.write:
        print(f"  written: {args.write}")
    return 0


def _print_gains(g: Any) -> None:
    print(f"  kp = {g.kp:.6g} N·m/rad, kd = {g.kd:.6g} N·m·s/rad, ki = {g.ki:.6g} N·m/(rad·s)")
    print(f"  derivative filter {g.derivative_filter_s * 1e3:.4g} ms, reference timing "
          f"{g.reference_timing}")
    print(f"  feedforward: inertia {g.inertia_ff_kg_m2:.5g} kg·m², Coulomb "
          f"{g.coulomb_ff_nm:.4g} N·m, viscous {g.viscous_ff:.4g} N·m·s/rad")


@contextlib.contextmanager
def _progress(total: int, desc: str) -> Iterator[tuple[Callable[[str], None],
                                                       Callable[[int], None]]]:
    """A line per stage on stderr (also in ``--json`` mode: stdout holds the JSON alone) and,
    on a terminal, a bar of the objective evaluations with an ETA (its total is an upper
    bound: the search may end early). Yields (stage, on_evaluation)."""
    from tqdm import tqdm

    bar = tqdm(total=total, unit="eval", desc=desc, file=sys.stderr,
               disable=not sys.stderr.isatty(), leave=False)

    def stage(line: str) -> None:
        bar.clear()
        print(f"  {line}", file=sys.stderr, flush=True)

    try:
        yield stage, lambda k: bar.update(k - bar.n)
    finally:
        bar.close()


def run(args: argparse.Namespace) -> int:
    """Run ``hil tune``; returns the exit code."""
    from hil.offline.autotune import config_margins
    from hil.offline.tune import (
        max_tune_evaluations,
        plant_set,
        plant_variant,
        tune_pid,
        tuned_config_text,
    )

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: must be > 0 (got {args.duration})")
    if args.check and args.from_ident:
        raise ConfigError("--check and --from: give one")
    if args.check:
        return _check(args)
    if args.from_ident:
        return _from_ident(args)
    cfg = load_config(args.config)
    with _progress(max_tune_evaluations(args.max_evaluations), "tune pid") as (
            progress, on_evaluation):
        res = tune_pid(
            cfg,
            args.plants,
            duration_s=args.duration,
            max_evaluations=args.max_evaluations,
            progress=progress,
            on_evaluation=on_evaluation,
        )
    out = res.summary()
    margins = {p.label: config_margins(plant_variant(cfg, p), res.gains)
               for p in plant_set(args.plants)}
    out["margins"] = {label: m.as_dict() for label, m in margins.items()}
    if args.write:
        source = tomllib.loads(Path(args.config).read_text(encoding="utf-8"))
        Path(args.write).write_text(tuned_config_text(source, res, args.config), encoding="utf-8")
        out["written"] = args.write
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    g = res.gains
    print(
        f"hil tune pid {args.config} --plants {args.plants}: "
        f"{res.evaluations} objective evaluations, {res.wall_time_s:.1f} s"
    )
    _print_gains(g)
    print(f"  RMS error: {res.objective:.4g} (worst, at {res.worst_plant}); "
          f"grid start {res.grid_objective:.4g}")
    for label, rms in res.per_plant.items():
        print(f"    {label:12s} {rms:.4g}   {margins[label].text()}")
    print("  at a search bound: " + (", ".join(res.at_bound) or "none (interior optimum)"))
    if args.write:
        print(f"  written: {args.write}")
    return 0
