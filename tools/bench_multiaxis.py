"""N axes in lockstep over the full protocol (issue 19): periods per second and real-time factor.

Every period of every axis is the whole protocol, as in ``tools/bench_lockstep.py`` for one:
the time master's GroupSync, each drive firmware's boundary (its motor advanced exactly, the
Feedback encoded with its CRC), each host ``DriveClient`` decoding and sequence-checking it,
each axis' law stepped by its ``Controller``, each Setpoint encoded, sent and checked by its
drive (``firmware_sim/group.py`` + ``hil/multiaxis/loop.py``). The axes are the demo's
(``hil/data/demo.toml``: DMB1045 with friction, current lag and one count of encoder noise,
T = 2 ms, n = 2) on nodes 1..N, with the demo's robust adaptive law or a PID (``--law pid``,
the protocol's and the emulator's own cost with a cheap law). Only the periods are timed (not
the bring-up), with the garbage collector frozen; the figures are wall clock and this thread's
CPU time (the CPU figure is what the machine's load does not take away), with the load
average at the end.

Usage::

    .venv/bin/python tools/bench_multiaxis.py                    # 8 axes, both laws, 4 s each
    .venv/bin/python tools/bench_multiaxis.py --axes 4 --law pid --duration-s 10
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.multiaxis.config import MultiAxisConfig, parse_multi_config  # noqa: E402
from hil.multiaxis.loop import run_lockstep_file  # noqa: E402
from hil.realtime.scheduling import gc_frozen  # noqa: E402

DEMO = REPO / "hil" / "data" / "demo.toml"


def group_config(axes: int, law: str, duration_s: float) -> MultiAxisConfig:
    """The demo's sections shared by ``axes`` axes on nodes 1..axes."""
    doc: dict[str, Any] = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = duration_s
    doc["sim"]["metric_start_s"] = min(doc["sim"]["metric_start_s"], duration_s / 2)
    del doc["bus"]["node_id"]
    doc["telemetry"].pop("rrd", None)
    if law == "pid":
        doc["control"]["law"] = "pid"
        doc["control"].pop("mracs", None)
    doc["axis"] = [{"name": f"x{k + 1}", "node_id": k + 1} for k in range(axes)]
    return parse_multi_config(doc, source=f"bench: {axes} axes, {law}")


def measure(axes: int, law: str, duration_s: float) -> dict[str, float]:
    """One lockstep group run; its figures."""
    cfg = group_config(axes, law, duration_s)
    with gc_frozen():
        res, _ = run_lockstep_file(cfg)
    if not res.ok:
        raise SystemExit(f"bench run failed: {res.message}")
    simulated_s = res.periods * cfg.period_s
    return {
        "axes": axes,
        "periods": res.periods,
        "wall_s": res.wall_time_s,
        "cpu_s": res.cpu_time_s,
        "realtime_wall": simulated_s / res.wall_time_s,
        "realtime_cpu": simulated_s / res.cpu_time_s,
        "us_per_axis_period_cpu": res.cpu_time_s / (res.periods * axes) * 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--axes", type=int, default=8)
    p.add_argument("--law", choices=("demo", "pid", "both"), default="both")
    p.add_argument("--duration-s", type=float, default=4.0)
    args = p.parse_args(argv)
    laws = ("demo", "pid") if args.law == "both" else (args.law,)
    print(f"{args.axes} axes in lockstep, T = 2 ms, n = 2, {args.duration_s:g} s simulated")
    for law in laws:
        m = measure(args.axes, law, args.duration_s)
        print(f"  law {law:4s}: {m['periods'] / m['wall_s']:8.0f} periods/s, "
              f"{m['realtime_wall']:5.1f}x real time (wall), {m['realtime_cpu']:5.1f}x (CPU), "
              f"{m['us_per_axis_period_cpu']:5.1f} us CPU per axis-period")
    load1, load5, _ = os.getloadavg()
    print(f"load average {load1:.2f} (1 min), {load5:.2f} (5 min) on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
