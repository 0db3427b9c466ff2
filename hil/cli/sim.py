"""``hil sim CONFIG.toml [--json] [--rrd FILE] [--duration S]``: offline closed-loop simulation.

Prints a summary of the run (tracking error in the reference's units over the stated metric
window, peak input, RMS of the sub-period input differences, divergence, final estimates);
``--json`` prints the same as one JSON object. ``--rrd FILE`` also writes the trajectories to
a Rerun recording (with the resolved configuration). Exit codes: 0 ok, 1 the run diverged,
2 bad configuration (every bad field named).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from hil.cli import command_help
from hil.cli.progress import period_bar
from hil.config.run import RunConfig
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.offline.sim import SimResult, simulate
from hil.offline.sim_report import jsonable, sim_summary, sim_text, write_rrd

__all__ = [
    "register",
    "run",
]


def register(subparsers: Any) -> None:
    """Add the ``sim`` subcommand to the ``hil`` parser."""
    p = subparsers.add_parser(
        "sim",
        help=command_help("sim"),
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("config", metavar="CONFIG.toml", help="run configuration (TOML)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--rrd", metavar="FILE", help="also write the run to a Rerun .rrd file")
    p.add_argument(
        "--duration", metavar="S", type=float, help="override sim.duration_s (seconds)"
    )
    p.set_defaults(func=run)
















def run(args: argparse.Namespace) -> int:
    """Run ``hil sim``; returns the exit code."""
    cfg = load_any_config(args.config)
    if isinstance(cfg, MultiAxisConfig):  # [[axis]] tables: several axes (docs/multi_axis.md)
        return run_group(cfg, args)
    result = _simulate_with_progress(cfg, args.duration)
    summary = sim_summary(result, cfg)
    rrd_note = None
    if args.rrd:
        try:
            rrd_note = write_rrd(result, cfg, args.rrd)
        except ImportError as err:
            rrd_note = f"unavailable (hil.telemetry cannot be imported: {err})"
            print(f"hil sim: --rrd {rrd_note}", file=sys.stderr)
        summary["rrd"] = rrd_note
    if args.json:
        print(json.dumps(jsonable(summary), indent=2))
    else:
        print(sim_text(result, cfg))
        if rrd_note is not None:
            print(f"  recording: {rrd_note}")
    return 1 if result.diverged else 0


def run_group(cfg: MultiAxisConfig, args: Any) -> int:
    """``hil sim`` of a multi-axis file: 0, or 1 when the group safety rule stopped it."""
    from hil.multiaxis.sim import group_json, group_text, simulate_group

    result = simulate_group(cfg, duration_s=args.duration)
    doc = group_json(result)
    rrd_note = None
    if getattr(args, "rrd", None):
        try:
            from hil.multiaxis.telemetry import write_group_rrd

            rrd_note = write_group_rrd(result, args.rrd)
        except ImportError as err:
            rrd_note = f"unavailable (hil.telemetry cannot be imported: {err})"
            print(f"hil sim: --rrd {rrd_note}", file=sys.stderr)
        doc["rrd"] = rrd_note
    if args.json:
        print(json.dumps(jsonable(doc), indent=2))
    else:
        print(group_text(result))
        if rrd_note is not None:
            print(f"recording: {rrd_note}")
    return 1 if result.faulted else 0


def _simulate_with_progress(cfg: RunConfig, duration_s: float | None) -> SimResult:
    """:func:`~hil.offline.sim.simulate`, with a bar of the periods on a terminal."""
    with period_bar("hil sim") as progress:
        return simulate(cfg, duration_s=duration_s, progress=progress)
