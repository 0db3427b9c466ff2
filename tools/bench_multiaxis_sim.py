"""Speed of ``hil sim`` on multi-axis files, as a multiple of real time (issue 19).

Runs, ``--repeats`` times each for ``--seconds`` of simulated time:

* the coupled arm, ``examples/arm/arm_pid.toml`` (two joints of one ``ArmPlant``, the PID per
  joint, which stays bounded) and ``examples/arm/arm_adaptive.toml`` cut before its group
  stop (2 s);
* N independent axes of ``hil/data/demo.toml`` (the robust adaptive law over the wire) for
  N = 1, 2, 4, 8, each its own motor.

Prints per case the median and best periods per wall-clock second of the loop
(``MultiSimResult.wall_time_s``) over real time, and per axis. The load average is printed
before and after: on a shared machine the figures are only comparable at similar load.

Usage: .venv/bin/python tools/bench_multiaxis_sim.py [--seconds 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from hil.config.run import read_toml  # noqa: E402
from hil.multiaxis.config import MultiAxisConfig, parse_multi_config  # noqa: E402
from hil.multiaxis.sim import simulate_group  # noqa: E402


def independent(n_axes: int) -> MultiAxisConfig:
    """N axes of the demo, each its own DMB1045."""
    doc: dict[str, Any] = read_toml(ROOT / "hil" / "data" / "demo.toml")
    doc["bus"].pop("node_id", None)
    doc["telemetry"].pop("rrd", None)
    doc["axis"] = [{"name": f"a{k}", "node_id": k + 1} for k in range(n_axes)]
    return parse_multi_config(doc, source=f"demo x {n_axes}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    cases: list[tuple[str, MultiAxisConfig, float]] = [
        ("arm, PID per joint", parse_multi_config(
            read_toml(ROOT / "examples/arm/arm_pid.toml"), source="arm_pid"), args.seconds),
        ("arm, adaptive (2 s, before its group stop)", parse_multi_config(
            read_toml(ROOT / "examples/arm/arm_adaptive.toml"), source="arm_adaptive"),
         min(args.seconds, 2.0)),
    ]
    cases += [(f"{n} independent demo axes", independent(n), args.seconds) for n in (1, 2, 4, 8)]
    print("| case | axes | x real time, median | best |")
    print("|---|---:|---:|---:|")
    for name, cfg, seconds in cases:
        factors = []
        for _ in range(args.repeats):
            res = simulate_group(cfg, duration_s=seconds)
            factors.append(res.realtime_factor)
        print(f"| {name} | {len(cfg.axes)} | {statistics.median(factors):.1f} | "
              f"{max(factors):.1f} |", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
