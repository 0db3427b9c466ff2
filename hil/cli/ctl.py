"""``hil ctl``: talk to a running ``hil run`` / ``hil demo`` (live operation, docs/live.md).

``hil ctl state`` prints the run's figures and every live parameter; ``hil ctl list`` the
parameters with their units; ``hil ctl set NAME VALUE`` changes one (validated by the run,
applied at its next period boundary; the reply names that period); ``hil ctl stop`` ends the
run cleanly (torque off, the run exits 0); ``hil ctl torque-off`` is an operator's
emergency stop (torque off, the run exits 1). Without ``--socket`` the newest control
socket of this user whose run is still alive is used.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from hil.cli import EXIT_CONFIG, EXIT_OK, command_help

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``hil ctl``."""
    p = subparsers.add_parser("ctl", help=command_help("ctl"), description=__doc__)
    p.add_argument("--socket", metavar="PATH", help="the run's control socket (as it printed)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    sub = p.add_subparsers(dest="op", metavar="OP", required=True)
    sub.add_parser("state", help="the run's figures and live parameters")
    sub.add_parser("list", help="the live parameters, their units and meaning")
    s = sub.add_parser("set", help="change a live parameter at the next period boundary")
    s.add_argument("name", help="e.g. pid.kp, estimator.dead_zone, reference.offset_rad")
    s.add_argument("value", type=float, help="the new value (in the parameter's unit)")
    sub.add_parser("stop", help="end the run cleanly (torque off, exit 0)")
    sub.add_parser("torque-off", help="emergency stop: torque off now (the run exits 1)")
    p.set_defaults(func=_main)


def _find_socket() -> Path | None:
    from hil.realtime.live import default_socket_path

    root = default_socket_path(0).parent
    best: tuple[float, Path] | None = None
    for path in root.glob("run-*.sock") if root.is_dir() else ():
        try:
            pid = int(path.stem.split("-", 1)[1])
            os.kill(pid, 0)
        except (ValueError, ProcessLookupError):
            continue
        except PermissionError:
            pass
        mtime = path.stat().st_mtime
        if best is None or mtime > best[0]:
            best = (mtime, path)
    return None if best is None else best[1]


def _main(args: argparse.Namespace) -> int:
    from hil.realtime.live import request

    path = Path(args.socket) if args.socket else _find_socket()
    if path is None:
        print("hil ctl: error: no running hil run / hil demo of this user found (give "
              "--socket PATH, as the run printed it)", file=sys.stderr)
        return EXIT_CONFIG
    op = {"torque-off": "torque_off"}.get(args.op, args.op)
    req: dict[str, Any] = {"op": op}
    if op == "set":
        req.update(name=args.name, value=args.value)
    reply = request(path, req)
    if args.json:
        print(json.dumps(reply, indent=2, sort_keys=True))
    elif not reply.get("ok"):
        pass
    elif op == "state":
        for key, value in (reply.get("run") or {}).items():
            print(f"{key:24s} {value}")
        for name, value in reply["parameters"].items():
            print(f"{name:24s} {value:.6g}")
    elif op == "list":
        for name, info in reply["parameters"].items():
            print(f"{name:28s} [{info['unit']}] {info['doc']}")
        print("actions: " + ", ".join(reply["actions"]))
    elif reply.get("queued"):
        print(f"{op}: queued ({reply.get('note')})")
    elif op == "set":
        print(f"{args.name}: {reply['old']:.6g} -> {reply['new']:.6g} at period "
              f"{reply['applied_at_period']}")
    else:
        print(f"{op}: applied at period {reply['applied_at_period']}")
    if not reply.get("ok"):
        print(f"hil ctl: refused: {reply.get('error')}", file=sys.stderr)
        return EXIT_CONFIG
    return EXIT_OK
