"""``hil tune pid CONFIG.toml [--plants nominal|robust] [--write OUT.toml] [--json]``.

Tunes the PID baseline (:mod:`hil.tune`) for the configuration's plant, reference, period,
delay and torque limit: at the nominal plant, or for the best worst case over the robust
plant set (inertia 0.5-10x, friction 0-2x). Prints the gains, the RMS per plant and which
parameters ended at a search bound; ``--write`` writes the configuration with
``control.law = "pid"`` and the tuned ``[control.pid]`` table. Exit codes: 0 ok, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from hil.config import load_config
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


def run(args: argparse.Namespace) -> int:
    """Run ``hil tune``; returns the exit code."""
    from hil.tune import tune_pid, tuned_config_text

    cfg = load_config(args.config)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: must be > 0 (got {args.duration})")
    progress = None if args.json else (lambda s: print(f"  {s}", file=sys.stderr))
    res = tune_pid(
        cfg,
        args.plants,
        duration_s=args.duration,
        max_evaluations=args.max_evaluations,
        progress=progress,
    )
    out = res.summary()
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
    print(f"  kp = {g.kp:.6g} N·m/rad, kd = {g.kd:.6g} N·m·s/rad, ki = {g.ki:.6g} N·m/(rad·s)")
    print(f"  derivative filter {g.derivative_filter_s * 1e3:.4g} ms, reference timing "
          f"{g.reference_timing}")
    print(f"  feedforward: inertia {g.inertia_ff_kg_m2:.5g} kg·m², Coulomb "
          f"{g.coulomb_ff_nm:.4g} N·m, viscous {g.viscous_ff:.4g} N·m·s/rad")
    print(f"  RMS error: {res.objective:.4g} (worst, at {res.worst_plant}); "
          f"grid start {res.grid_objective:.4g}")
    for label, rms in res.per_plant.items():
        print(f"    {label:12s} {rms:.4g}")
    print("  at a search bound: " + (", ".join(res.at_bound) or "none (interior optimum)"))
    if args.write:
        print(f"  written: {args.write}")
    return 0
