"""Cost of one control step (estimator + law): median and p99 over many steps.

Usage::

    .venv/bin/python tools/bench_step.py [--steps 100000] [--case dd|dd2|p49n3|all]

Cases: ``dd`` the DD-motor design of Mizuno section 7 (n = 2, nd = 2, m = 0, d = 1),
``dd2`` the same with d = 2 (over the drive's double buffer), ``p49n3`` the section-6
design for plant (49) with n = 3 (nd = 4, m = 1, d = 1), ``amf`` Sogo's relocated-zero
model following. Each step is timed with ``time.perf_counter_ns`` around ``law.step``
only (the plant is a cheap precomputed output sequence so the estimator keeps adapting);
garbage collection is disabled during the timing as in the real-time loop.
"""

from __future__ import annotations

import argparse
import gc
import math
import statistics
import time

import numpy as np

from hil.adaptive.base import ControlLaw
from hil.adaptive.mracs import DD_MOTOR_INERTIA_KG_M2, NDelayMracs


def _law(case: str) -> tuple[ControlLaw, float]:
    if case == "dd":
        law = NDelayMracs.dd_motor(inertia_kg_m2=2 * DD_MOTOR_INERTIA_KG_M2, dead_zone_rad=0.0)
        return law, 0.002
    if case == "dd2":
        law = NDelayMracs.dd_motor(
            inertia_kg_m2=2 * DD_MOTOR_INERTIA_KG_M2, dead_zone_rad=0.0, delay_periods=2
        )
        return law, 0.002
    if case == "p49n3":
        return NDelayMracs.mizuno_section6(3), 0.03
    if case == "amf":
        from hil.adaptive.amf import RelocatedZeroAmf

        return RelocatedZeroAmf.sogo_design(), 0.01
    raise SystemExit(f"unknown case {case!r}")


def bench(case: str, steps: int, clock_name: str = "wall") -> tuple[float, float, float]:
    """Return (median, p99, max) of one ``step`` in microseconds.

    ``clock_name="wall"`` times with ``perf_counter_ns`` (includes being descheduled on a
    loaded machine); ``"cpu"`` with ``thread_time_ns`` (this thread's CPU time only).
    """
    law, period_s = _law(case)
    t = np.arange(steps + 2) * period_s
    y_m = (np.sin(2 * math.pi * 1.0 * t) + 0.3 * np.sin(2 * math.pi * 7.3 * t)).tolist()
    rng = np.random.default_rng(0)
    noise = (1e-4 * rng.standard_normal(steps + 2)).tolist()
    times = [0] * steps
    clock = time.perf_counter_ns if clock_name == "wall" else time.thread_time_ns
    d = law.delay_periods
    gc.collect()
    gc.disable()
    try:
        for i in range(steps):
            y = y_m[i] + noise[i]
            t0 = clock()
            law.step(y, y_m[i + d] if i + d < len(y_m) else 0.0)
            times[i] = clock() - t0
    finally:
        gc.enable()
    us = sorted(x / 1000.0 for x in times)
    return statistics.median(us), us[int(0.99 * (len(us) - 1))], us[-1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--case", default="all", choices=["dd", "dd2", "p49n3", "amf", "all"])
    parser.add_argument("--clock", default="wall", choices=["wall", "cpu"])
    args = parser.parse_args()
    cases = ["dd", "dd2", "p49n3", "amf"] if args.case == "all" else [args.case]
    print(
        f"one control step (estimator + law), {args.steps} steps, microseconds "
        f"({args.clock} clock)"
    )
    print(f"{'case':8s} {'median':>8s} {'p99':>8s} {'max':>9s}")
    for case in cases:
        try:
            med, p99, worst = bench(case, args.steps, args.clock)
        except ImportError as err:
            print(f"{case:8s} unavailable: {err}")
            continue
        print(f"{case:8s} {med:8.2f} {p99:8.2f} {worst:9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
