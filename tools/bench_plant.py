"""Benchmark: plant simulation speed, periods per second and multiple of real time.

Usage::

    .venv/bin/python tools/bench_plant.py [--periods 100000] [--runs 7]

Times ``MotorPlant.advance`` (DMB1045 preset, T = 2 ms, n = 2: friction, current lag) and,
for comparison, the frictionless motor and ``LtiPlant`` on Mizuno's plant (49) (T = 0.03 s,
n = 3), with a varying torque sequence. Prints the median over the runs (and the min/max).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np

from firmware_sim.motor import DMB1045, MotorPlant
from firmware_sim.plant import LtiPlant


def _rate(step: Callable[[Sequence[float]], object], inputs: list[list[float]]) -> float:
    t0 = time.perf_counter()
    for u in inputs:
        step(u)
    return len(inputs) / (time.perf_counter() - t0)


def _bench(
    name: str,
    make: Callable[[], Callable[[Sequence[float]], object]],
    n: int,
    period_s: float,
    periods: int,
    runs: int,
) -> None:
    rng = np.random.default_rng(0)
    inputs = [list(map(float, row)) for row in rng.uniform(-5.0, 5.0, (periods, n))]
    rates = [_rate(make(), inputs) for _ in range(runs)]
    med = statistics.median(rates)
    print(
        f"{name:44s} {med:12,.0f} periods/s  {med * period_s:8.0f}x real time  "
        f"({1e6 / med:.2f} us/period; min {min(rates):,.0f}, max {max(rates):,.0f})"
    )


def main() -> int:
    """Run the benchmarks and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=100_000)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    print(f"median of {args.runs} runs x {args.periods} periods")
    t_s = 0.002
    _bench(
        "MotorPlant DMB1045 T=2ms n=2 (full model)",
        lambda: MotorPlant(DMB1045, period_s=t_s, n=2).advance,
        2,
        t_s,
        args.periods,
        args.runs,
    )
    _bench(
        "MotorPlant DMB1045 T=2ms n=2 (ideal 1/Js^2)",
        lambda: MotorPlant(DMB1045, period_s=t_s, n=2, friction=False, current_lag=False).advance,
        2,
        t_s,
        args.periods,
        args.runs,
    )
    num, den = [1.0, 5.0], np.poly([-1.0, -2.0, -3.0, -4.0])
    _bench(
        "LtiPlant plant (49) T=30ms n=3",
        lambda: LtiPlant(num, den, period_s=0.03, n=3).advance,
        3,
        0.03,
        args.periods,
        args.runs,
    )
    _bench(
        "LtiPlant 1/(J s^2) T=2ms n=2",
        lambda: LtiPlant([1.0 / DMB1045.inertia_kgm2], [1.0, 0.0, 0.0], period_s=t_s, n=2).advance,
        2,
        t_s,
        args.periods,
        args.runs,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
