"""Simulation speed of ``hil sim`` for the DD-motor case, as a multiple of real time.

Runs examples/dd_motor_mracs.toml (DMB1045 with friction and current lag, n-delay MRACS,
T = 2 ms, n = 2, d = 1, no bus) and examples/dd_motor_wire.toml (d = 2 wire model) for
``--seconds`` of simulated time, ``--repeats`` times each, and prints periods simulated per
second of wall time and the real-time factor (median and best), plus a breakdown of the
per-period cost into law step, plant advance and the simulator's own overhead.

Usage: .venv/bin/python tools/bench_sim.py [--seconds 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.config import RunConfig, load_config
from hil.sim import simulate

ROOT = Path(__file__).resolve().parent.parent


class _NullLaw:
    """A law that costs nothing: measures the simulator + Controller + plant harness."""

    def __init__(self, n: int, delay_periods: int) -> None:
        self.n = n
        self.delay_periods = delay_periods
        self._u = np.zeros(n)

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        return self._u

    def record_applied(self, u_applied: Sequence[float]) -> None:
        return None

    def reset(self) -> None:
        return None

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return {}


def _harness_us(cfg: RunConfig, seconds: float, repeats: int) -> float:
    """Median µs per period of the simulator with a zero-cost law."""
    costs = []
    for _ in range(repeats):
        law = _NullLaw(cfg.control.n, cfg.control.delay_periods)
        res = simulate(cfg, duration_s=seconds, law=law)
        costs.append(res.wall_time_s / res.periods * 1e6)
    return statistics.median(costs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    for name in ("dd_motor_mracs.toml", "dd_motor_wire.toml"):
        path = ROOT / "examples" / name
        cfg = load_config(path)
        for record in (True, False):
            rates = []
            for _ in range(args.repeats):
                res = simulate(cfg, duration_s=args.seconds, record_estimates=record)
                rates.append(res.periods / res.wall_time_s)
            med = statistics.median(rates)
            best = max(rates)
            rt = 1.0 / cfg.control.period_s
            print(
                f"{name:24s} record_estimates={record!s:5s}: {med:9.0f} periods/s median "
                f"({med / rt:6.1f}x real time), best {best:9.0f} ({best / rt:6.1f}x)"
            )
        harness = _harness_us(cfg, args.seconds, args.repeats)
        total_us = 1e6 / med
        print(
            f"{'':24s} per period: total {total_us:5.1f} us = law (estimator + control) "
            f"{total_us - harness:5.1f} us + simulator/Controller/plant {harness:4.1f} us "
            f"(harness alone: {1e6 / harness / rt:5.0f}x real time)"
        )


if __name__ == "__main__":
    main()
