"""``hil replay TRACE CONFIG``: replay a ``--log-can`` trace through the controller, bit for bit.

Feeds the drive's frames of the trace (``.blf``, ``.asc``, ``.log``...) through the law of
CONFIG offline and compares every Setpoint it computes with the one recorded. Pass the run's
own ``--duration`` (and ``--node``) so the reference is the one the run followed. Exit 0 if
every Setpoint is identical, 1 at the first difference (printed with both values), 2 for bad
input. See :mod:`hil.replay`.

A trace rotated by ``hil run --log-can FILE --log-can-max-mb MB`` replays as one run: give
its first part, FILE; the parts that follow it (``<stem>.001<suffix>``, ``<stem>.002<suffix>``
..., consecutive up to the first missing number) are read after it, in order, as one stream.
The files read are listed (``trace_files`` in ``--json``). A part missing while later ones
exist is bad input (exit 2, naming it). A later part given alone is replayed alone: without
the periods before it the controller's state differs, so it does not match.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from hil.cli import EXIT_FAULT, EXIT_OK
from hil.config import load_config

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``hil replay``."""
    p = subparsers.add_parser(
        "replay",
        help="replay a --log-can trace through the controller and compare the Setpoints",
        description=__doc__,
    )
    p.add_argument("trace", help="CAN trace written by `hil run --log-can`; if it rotated "
                   "(--log-can-max-mb), its first part, e.g. run.blf (run.001.blf, "
                   "run.002.blf... follow)")
    p.add_argument("config", help="the run configuration (TOML)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="the run's --duration, if it had one (the reference depends on it)")
    p.add_argument("--node", type=int, help="drive node id (overrides [bus] node_id)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from hil.replay import replay_trace

    cfg = load_config(args.config)
    if args.duration is not None:
        cfg = cfg.with_duration(args.duration)
    if args.node is not None:
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, node_id=args.node))
    result = replay_trace(args.trace, cfg)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    else:
        verdict = "identical" if result.identical else "DIFFERENT"
        print(f"replay: {verdict} over {result.periods} periods "
              f"({result.recorded_setpoints} recorded Setpoints, {result.computed_setpoints} "
              f"computed; replay stopped: {result.stop_reason})")
        files = result.trace_files
        print(f"trace: {files[0]}" if len(files) == 1 else
              f"trace: {len(files)} parts, {files[0]} .. {Path(files[-1]).name}")
        diff = result.first_difference
        if diff is not None:
            print(f"first difference at period {diff['period']}:")
            print(f"  recorded: {diff['recorded']}")
            print(f"  computed: {diff['computed']}")
        for note in result.notes:
            print(f"note: {note}")
    return EXIT_OK if result.identical else EXIT_FAULT
