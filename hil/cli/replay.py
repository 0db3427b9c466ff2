"""``hil replay TRACE CONFIG``: replay a ``--log-can`` trace through the controller, bit for bit.

Feeds the drive's frames of the trace (``.blf``, ``.asc``, ``.log``...) through the law of
CONFIG offline and compares everything it sends with what was recorded: every Setpoint over
the hil protocol, every RPDO (target torque) over CiA 402 (``[drive] protocol = "cia402"``).
Pass the run's own ``--duration`` (and ``--node``) so the reference is the one the run
followed. See :mod:`hil.offline.replay` and docs/replay.md.

Before any comparison the trace's configuration (CONFIGURE; CiA 402: its SDO writes) is checked
against CONFIG: a T, n, torque limit or watchdog that differs is bad input, every mismatch
named. A trace that is cut short (a ``.blf`` shorter than its header, a partial last record, a
run without its final torque-off) is named as truncated and exits 1, even if the periods it
holds agree, unless ``--partial``: then those periods are compared and the verdict is theirs
(``complete`` false in ``--json``).

Exit codes: 0 identical and complete (or, with ``--partial``, identical over what the trace
holds), 1 a difference (the first one printed with both values) or a truncated trace, 2 bad
input (a missing or unreadable file, a trace of another node or protocol, a configuration
that does not match the trace's), 130 interrupted (Ctrl-C: one line saying how far it got
and whether the periods replayed so far agree; the periods not reached are no difference).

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
import sys
from pathlib import Path
from typing import Any

from hil.build.config import load_config
from hil.cli import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK
from hil.cli.progress import period_bar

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
    p.add_argument("--partial", action="store_true",
                   help="accept a truncated trace: compare the periods it holds")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from hil.offline.replay import replay_trace

    cfg = load_config(args.config)
    if args.duration is not None:
        cfg = cfg.with_duration(args.duration)
    if args.node is not None:
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, node_id=args.node))
        if cfg.drive.node_id is not None:
            cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive,
                                                                     node_id=args.node))
    with period_bar("hil replay") as progress:
        result = replay_trace(args.trace, cfg, progress)
    if result.stop_reason == "interrupted":  # Ctrl-C: the loop stopped cleanly, say so
        return _interrupted(result, args.json)
    ok = result.identical and (result.complete or (args.partial and bool(result.truncated)))
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    else:
        verdict = "identical" if result.identical else "DIFFERENT"
        whole = " (TRUNCATED trace)" if result.truncated else ""
        print(f"replay: {verdict} over {result.periods} periods{whole} "
              f"({result.recorded_setpoints} recorded Setpoints, {result.computed_setpoints} "
              f"computed; {result.protocol}; replay stopped: {result.stop_reason})")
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
    if result.truncated:
        how = ("--partial: the periods it holds were compared" if args.partial else
               "the rest of the run was not compared; --partial accepts what it holds")
        print(f"hil replay: trace truncated: {result.truncated} ({how})", file=sys.stderr)
    return EXIT_OK if ok else EXIT_FAULT


def _interrupted(result: Any, as_json: bool) -> int:
    """Ctrl-C during the replay: exit 130 with one line saying how far it got and whether the
    periods replayed so far agree (``--json``: the partial result too, ``stop_reason``
    ``interrupted``). The Setpoints it did not reach are not a difference."""
    diff = result.first_difference
    cut_short = diff is not None and diff["computed"] is None and (
        diff["period"] == result.computed_setpoints)
    if as_json:
        print(json.dumps(result.to_dict(), indent=2, sort_keys=True))
    so_far = ("identical so far" if diff is None or cut_short else
              f"they differ from period {diff['period']} on")
    print(f"hil replay: interrupted after {result.computed_setpoints:,} periods of the trace "
          f"({so_far})", file=sys.stderr)
    return EXIT_INTERRUPTED
