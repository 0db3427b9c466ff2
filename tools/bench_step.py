"""Cost of one control step (estimator + law): median and p99 over many steps.

Usage::

    .venv/bin/python tools/bench_step.py [--steps 100000]
        [--case dd|dd2|p49n3|amf|demo|demo_run|demo_generic|fixed_load|fixed_load_generic|all]

Cases: ``dd`` the DD-motor design of Mizuno section 7 (n = 2, nd = 2, m = 0, d = 1, dead
zone 0 so the estimator updates and the law is redesigned every period), ``dd2`` the same
with d = 2 (over the drive's double buffer), ``p49n3`` the section-6 design for plant (49)
with n = 3 (nd = 4, m = 1, d = 1), ``amf`` Sogo's relocated-zero model following,
``demo`` the law of ``hil demo`` (hil/data/demo.toml: the robust MRACS with load terms, its
feedback design and estimator options; d = 2, its generated step) on the synthetic signal
(it adapts nearly every period: the worst case), ``demo_run`` the same law replaying a
``hil sim`` of the demo (its moves and rests), and ``demo_generic`` the law on the generic
code (the reference the generated step equals bit for bit); ``fixed_load`` and
``fixed_load_generic`` the fixed-gain MRACS with load terms of
examples/compare/mracs_fixed_move.toml, generated and generic. Target (issue 18): ``demo``
median <= 6 us where ``dd`` takes ~2-4 us.

Each step is timed around ``law.step`` (the public call, returning an ndarray) and, where the
law has it, around ``law.step_list`` (what :class:`hil.realtime.controller.Controller` calls); the
"plant" is a cheap precomputed output sequence with noise so the estimator keeps adapting.
Two passes per case on fresh laws: one timed with ``perf_counter_ns`` (wall clock: includes
being descheduled on a loaded machine), one with ``thread_time_ns`` (this thread's CPU time).
Garbage collection is disabled during the timing, as in the real-time loop. The load average
is printed before and after: the figures are only comparable at similar load.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from firmware_sim.motor import DMB1045
from hil.adaptive.base import ControlLaw
from hil.build.presets import DD_MOTOR_ESTIMATOR, dd_motor, mizuno_section6

_NO_DEAD_ZONE = dataclasses.replace(DD_MOTOR_ESTIMATOR, dead_zone=0.0)


def _law(case: str) -> tuple[ControlLaw, float]:
    if case == "dd":
        law = dd_motor(inertia_kg_m2=2 * DMB1045.inertia_kgm2, estimator=_NO_DEAD_ZONE)
        return law, 0.002
    if case == "dd2":
        law = dd_motor(
            inertia_kg_m2=2 * DMB1045.inertia_kgm2, estimator=_NO_DEAD_ZONE, delay_periods=2
        )
        return law, 0.002
    if case == "p49n3":
        return mizuno_section6(3), 0.03
    if case in _FILES:
        from pathlib import Path

        from hil.adaptive.mracs import NDelayMracs
        from hil.build.law import build_law
        from hil.config.run import load_config

        cfg = load_config(Path(__file__).resolve().parent.parent / _FILES[case])
        demo = build_law(cfg)
        assert isinstance(demo, NDelayMracs)
        if case.endswith("_generic"):
            demo.use_generated(False)
        elif not demo.generated:
            raise SystemExit(f"{case}: no generated step ({demo.generated_refusal})")
        return demo, cfg.control.period_s
    if case == "amf":
        from hil.adaptive.amf import RelocatedZeroAmf

        return RelocatedZeroAmf.sogo_design(), 0.01
    raise SystemExit(f"unknown case {case!r}")


#: the cases that build a shipped configuration's law
_FILES = {
    "demo": "hil/data/demo.toml",
    "demo_run": "hil/data/demo.toml",
    "demo_generic": "hil/data/demo.toml",
    "fixed_load": "examples/compare/mracs_fixed_move.toml",
    "fixed_load_generic": "examples/compare/mracs_fixed_move.toml",
}
_CASES = ("dd", "dd2", "p49n3", "amf", *_FILES)


def bench(
    case: str, steps: int, clock_name: str = "wall", call: str = "step"
) -> tuple[float, float, float, float] | None:
    """Return (median, p99, max) of one step in microseconds and the fraction of steps that
    updated the estimate; None if the law has no ``call`` method.

    ``clock_name="wall"`` times with ``perf_counter_ns``; ``"cpu"`` with ``thread_time_ns``.
    ``call`` is ``"step"`` or ``"step_list"``.
    """
    law, period_s = _law(case)
    fn: Callable[[float, float], object] | None = getattr(law, call, None)
    if fn is None:
        return None
    d = law.delay_periods
    ys, yms, period = _signals(case, steps, period_s, d)
    times = [0] * steps
    clock = time.perf_counter_ns if clock_name == "wall" else time.thread_time_ns
    rls = getattr(law, "rls", None)
    moved_n = 0
    seen = rls.theta if rls is not None else None
    reset = getattr(law, "reset", None)
    gc.collect()
    gc.disable()
    try:
        for i in range(steps):
            if period and i % period == 0 and reset is not None:
                reset()  # a fresh run of the recorded trajectory (outside the timing)
                seen = rls.theta if rls is not None else None
            y = ys[i]
            ym = yms[i]
            t0 = clock()
            fn(y, ym)
            times[i] = clock() - t0
            if rls is not None and rls.theta is not seen:
                seen = rls.theta
                moved_n += 1
    finally:
        gc.enable()
    moved = moved_n / steps
    us = sorted(x / 1000.0 for x in times)
    return statistics.median(us), us[int(0.99 * (len(us) - 1))], us[-1], moved


def _signals(
    case: str, steps: int, period_s: float, d: int
) -> tuple[list[float], list[float], int]:
    """y(i) and y_m(i + d) for every step, and the length of one recorded run (0: none).

    ``demo_run`` replays the measured output and the reference of a ``hil sim`` of
    hil/data/demo.toml (the demo's moves, rests, 1 count of encoder noise, the wire),
    restarting the law (``reset``) at the start of each replay; every other case the
    cheap synthetic sequence: two sines and 1e-4 of noise (the estimator updates nearly
    every period)."""
    if case == "demo_run":
        from pathlib import Path

        from hil.config.run import load_config
        from hil.offline.sim import simulate

        cfg = load_config(Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml")
        res = simulate(cfg)
        y_rec = res.y.tolist()
        ym_rec = res.y_m.tolist()
        run = len(y_rec)
        ahead = [ym_rec[i + d] if i + d < run else ym_rec[-1] for i in range(run)]
        reps = steps // run + 1
        return (y_rec * reps)[:steps], (ahead * reps)[:steps], run
    t = np.arange(steps + 2) * period_s
    y_m = (np.sin(2 * math.pi * 1.0 * t) + 0.3 * np.sin(2 * math.pi * 7.3 * t)).tolist()
    rng = np.random.default_rng(0)
    noise = (1e-4 * rng.standard_normal(steps + 2)).tolist()
    ys = [y_m[i] + noise[i] for i in range(steps)]
    yms = [y_m[i + d] if i + d < len(y_m) else 0.0 for i in range(steps)]
    return ys, yms, 0


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} ({os.cpu_count()} CPUs)"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--case", default="all", choices=[*_CASES, "all"])
    args = parser.parse_args()
    cases = list(_CASES) if args.case == "all" else [args.case]
    print(f"one control step (estimator + law), {args.steps} steps per pass, microseconds")
    print(_load())
    print(
        f"{'case':6s} {'call':9s} {'clock':5s} {'median':>8s} {'p99':>8s} {'max':>9s}"
        f" {'adapted':>8s}"
    )
    for case in cases:
        for call in ("step", "step_list"):
            for clock in ("wall", "cpu"):
                try:
                    res = bench(case, args.steps, clock, call)
                except ImportError as err:
                    print(f"{case:6s} unavailable: {err}")
                    break
                if res is None:
                    break
                med, p99, worst, moved = res
                print(
                    f"{case:6s} {call:9s} {clock:5s} {med:8.2f} {p99:8.2f} {worst:9.1f}"
                    f" {moved:8.1%}"
                )
    print(_load())
    print("targets (issue 3, dd): median <= 15 us, p99 <= 40 us; (issue 18, demo): median")
    print("<= 6 us where dd takes ~2-4 us; 'adapted' = share of steps")
    print("in which the estimate moved (outside the dead zone), i.e. the law was redesigned")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
