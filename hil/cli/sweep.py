"""Run a sweep of simulated cases (grids, Monte Carlo, variants), batched, locally or on Dask.

``hil sweep SWEEP.toml [--out DIR] [--engine local|dask] [--scheduler URL] [--workers N]
[--dashboard] [--max-case-periods N] [--max-memory-mb MB] [--json]`` (see docs/sweeps.md).

Every case's ``hil sim --json`` summary and parameters become one row of
``DIR/results.parquet`` (``.csv`` without pyarrow), written batch by batch; rerunning the same
command resumes (finished cases are skipped). A progress bar (cases, rate, ETA) goes to stderr
when it is a terminal; a line per stage goes there in any case (the sweep starts, the table is
written), so a log or ``--json`` mode shows it too. ``--json`` prints the summary
(``cases``, ``failures``, ``wall_s``, ``case_periods_per_s``, ...) on stdout. On resume every
part is verified; a bad one (0 bytes, a flipped bit, unreadable) is named on stderr, moved
aside to ``PART.bad`` and its cases run again. Exit codes: 0 done (cases
that raised or diverged are rows of the table, not failures of the sweep; bad parts that were
run again leave the table complete), 2 a bad sweep file (every problem named), bad options, or
a sweep above its size bounds (cases × periods, memory; refused before anything starts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``sweep`` subcommand to the ``hil`` parser."""
    p = subparsers.add_parser(
        "sweep",
        help="run a sweep of simulations (grids, Monte Carlo) batched, locally or on Dask",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("sweep", metavar="SWEEP.toml", help="sweep file (TOML)")
    p.add_argument("--out", metavar="DIR", help="results directory (default: out/<sweep name>)")
    p.add_argument("--engine", choices=("local", "dask"), default="local",
                   help="local: a process pool on this machine (default); dask: a Dask cluster")
    p.add_argument("--scheduler", metavar="tcp://host:port",
                   help="Dask scheduler to use (default: a LocalCluster on 127.0.0.1)")
    p.add_argument("--workers", metavar="N", type=int,
                   help="worker processes (default: the machine's cores)")
    p.add_argument("--dashboard", action="store_true",
                   help="with --engine dask: serve Dask's dashboard on 127.0.0.1:8787 (default: "
                        "no dashboard, no HTTP listener)")
    p.add_argument("--max-case-periods", metavar="N", type=float,
                   help="refuse a sweep of more case-periods (cases × periods; default: "
                        "[sweep] max_case_periods, else 1e10)")
    p.add_argument("--max-memory-mb", metavar="MB", type=float,
                   help="refuse a sweep that needs more memory (default: [sweep] "
                        "max_memory_mb, else 2048)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="do not draw plot.png")
    p.add_argument("--min-group", metavar="K", type=int,
                   help="smallest number of cases of one structure run batched (default 8; "
                        "fewer run on the scalar simulator, which is then faster)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``hil sweep``; returns the exit code."""
    from hil.sweep import load_sweep, run_sweep
    from hil.sweep.spec import SweepError, check_size
    from hil.sweep.table import BadPart

    if args.scheduler is not None and args.engine != "dask":
        raise SweepError("--scheduler: only with --engine dask")
    spec = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("out") / Path(args.sweep).stem

    def bad_part(bad: BadPart) -> None:
        print(f"hil sweep: part {bad.part} is bad: {bad.reason}; moved to {bad.moved_to}, "
              f"its cases ({bad.first_case}..{bad.last_case}) run again", file=sys.stderr,
              flush=True)

    t0 = time.monotonic()

    def stage(text: str) -> None:  # a line per stage on stderr (also in --json mode)
        print(f"[{time.monotonic() - t0:5.1f} s] hil sweep: {text}", file=sys.stderr,
              flush=True)

    # the size bounds first (run_sweep checks them again): a refused sweep says only why
    check_size(spec, max_case_periods=args.max_case_periods, max_memory_mb=args.max_memory_mb)
    stage(f"{spec.num_cases:,} cases in batches of {spec.batch_size:,} on the {args.engine} "
          f"engine, into {out}")
    summary = run_sweep(
        spec, out, engine=args.engine, workers=args.workers, scheduler=args.scheduler,
        progress=not args.no_progress and sys.stderr.isatty(), plot=not args.no_plot,
        min_group=args.min_group, dashboard=args.dashboard,
        max_case_periods=args.max_case_periods, max_memory_mb=args.max_memory_mb,
        on_bad_part=bad_part,
    )
    stage(f"done: {summary.ran:,} cases run, {summary.skipped:,} already done; table "
          f"{summary.table}")
    doc = summary.as_dict()
    if args.json:
        print(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                          for k, v in doc.items()}, indent=2))
    else:
        print(
            f"hil sweep {args.sweep}: {summary.cases} cases ({summary.ran} run, "
            f"{summary.skipped} already done), {summary.failures} failed, "
            f"{summary.diverged} diverged, {summary.scalar_fallback} on the scalar simulator"
            + (f", {len(summary.bad_parts)} bad part(s) moved aside and run again"
               if summary.bad_parts else "") + "\n"
            f"  {summary.wall_s:.1f} s wall, {summary.case_periods_per_s:.3g} case-periods/s "
            f"({summary.engine}, {summary.workers} workers)\n"
            f"  table: {summary.table}\n  plot: {summary.plot or 'none (--no-plot)'}"
        )
    return 0
