"""Simulation speed of ``hil sim`` for the DD-motor case, as a multiple of real time.

Runs, ``--repeats`` times each for ``--seconds`` of simulated time:

* ``dd_motor_mracs.toml`` (DMB1045 with friction and current lag, n-delay MRACS, T = 2 ms,
  n = 2, d = 1, no bus) with ``estimator.dead_zone = 0``: the estimator updates and the law
  is redesigned in every period (the issue-3 benchmark case, target >= 200x real time);
* the same file as shipped (its own dead zone: few periods update, so this is cheaper);
* ``dd_motor_wire.toml`` (the d = 2 wire model: encoder counts, mN·m rounding) with dead
  zone 0 and as shipped.

For each it prints the median and best over the repeats of periods simulated per wall-clock
second of the simulation loop (``SimResult.wall_time_s``: setup and the final conversion to
arrays excluded) and their ratio to real time, the median from the loop's CPU time
(``SimResult.cpu_time_s``, robust to being descheduled, not to sharing a core), and the share
of periods in which the estimate moved. Then a breakdown of the per-period cost: the
simulator, Controller and plant alone with a zero-cost law. The load average is printed before
and after: on a shared machine the wall-clock figures are only comparable at similar load.

Usage: .venv/bin/python tools/bench_sim.py [--seconds 20] [--repeats 5] [--no-record]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.build.config import load_config
from hil.build.law import build_law
from hil.config.run import RunConfig
from hil.offline.sim import simulate

ROOT = Path(__file__).resolve().parent.parent


class _NullLaw:
    """A law that costs nothing: measures the simulator + Controller + plant harness."""

    def __init__(self, n: int, delay_periods: int) -> None:
        self.n = n
        self.delay_periods = delay_periods
        self._u = np.zeros(n)
        self._ul = [0.0] * n

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        return self._u

    def step_list(self, y: float, y_m_ahead: float) -> list[float]:
        return self._ul

    def record_applied(self, u_applied: Sequence[float]) -> None:
        return None

    def reset(self) -> None:
        return None

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return {}


def _no_dead_zone(cfg: RunConfig) -> RunConfig:
    return dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, dead_zone=0.0))


def _run(cfg: RunConfig, seconds: float, record: bool) -> tuple[float, float, float]:
    """(periods/s wall, periods/s CPU, share of periods that moved the estimate)."""
    law = build_law(cfg)
    rls = getattr(law, "rls", None)
    gc.collect()
    res = simulate(cfg, duration_s=seconds, law=law, record_estimates=record)
    cpu_s = getattr(res, "cpu_time_s", math.nan)  # absent before the perf work
    moved = 0.0
    if rls is not None:
        moved = (rls.updates - rls.dead_zone_hits) / res.periods
    return res.periods / res.wall_time_s, res.periods / cpu_s, moved


def _harness_us(cfg: RunConfig, seconds: float, repeats: int) -> float:
    """Median µs per period of the simulator with a zero-cost law."""
    costs = []
    for _ in range(repeats):
        law = _NullLaw(cfg.control.n, cfg.control.delay_periods)
        res = simulate(cfg, duration_s=seconds, law=law)
        costs.append(res.wall_time_s / res.periods * 1e6)
    return statistics.median(costs)


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} ({os.cpu_count()} CPUs)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--no-record", action="store_true", help="record_estimates=False (default: True)"
    )
    args = ap.parse_args()
    record = not args.no_record
    print(
        f"hil sim speed, {args.seconds:g} s simulated per run, {args.repeats} repeats, "
        f"record_estimates={record}"
    )
    print(_load())
    print(
        f"{'configuration':34s} {'wall median':>20s} {'wall best':>10s} "
        f"{'CPU median':>20s} {'adapted':>8s}"
    )
    for name in ("dd_motor_mracs.toml", "dd_motor_wire.toml"):
        base = load_config(ROOT / "examples" / name)
        rt = 1.0 / base.control.period_s
        for label, cfg in (
            ("dead_zone=0", _no_dead_zone(base)),
            (f"dead_zone={base.estimator.dead_zone:g}", base),
        ):
            runs = [_run(cfg, args.seconds, record) for _ in range(args.repeats)]
            wall = statistics.median(r[0] for r in runs)
            best = max(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            moved = statistics.median(r[2] for r in runs)
            if label == "dead_zone=0":
                wall0 = wall
            print(
                f"{name[:-5] + ' ' + label:34s} {wall:7.0f}/s {wall / rt:6.1f}x "
                f"{best / rt:9.1f}x {cpu:7.0f}/s {cpu / rt:6.1f}x {moved:8.1%}"
            )
        cfg = _no_dead_zone(base)
        harness = _harness_us(cfg, args.seconds, args.repeats)
        total_us = 1e6 / wall0
        print(
            f"{'':34s} per period (dead_zone=0 median): {total_us:5.1f} us = law "
            f"{total_us - harness:5.1f} us + simulator/Controller/plant {harness:4.1f} us "
            f"(harness alone {1e6 / harness / rt:5.0f}x real time)"
        )
    print(_load())
    print("target (issue 3): DD case without a bus, adapting every period, >= 200x real time")


if __name__ == "__main__":
    main()
