"""Sweep speed: the batched kernel against the scalar simulator, engines, Dask overhead.

All in one run (figures from one run compare; the machine may be shared):

1. **Scalar vs batched** (the compiled kernel, hil/batch/jit.py), the DD-motor case adapting
   every period: ``dd_motor_mracs.toml``
   (DMB1045 with friction and current lag, MRACS n = 2, d = 1) with ``estimator.dead_zone = 0``,
   ``--seconds`` of simulated time per case. Scalar: :func:`hil.offline.sim.simulate` per case, end
   to
   end (law and reference built, as the sweep's scalar fallback runs a case), median of
   ``--repeats``. Batched: :func:`hil.batch.simulate.simulate_batch` on K cases (θ(0) scaled by a
   different factor in [0.3, 2] per case: a Monte Carlo over initial estimates), end to end
   (per-case setup included), for K = 100, 1,000, 10,000. Case-periods per second and their
   ratio to the scalar figure (target: >= 50x with K >= 1,000), by wall clock and by CPU
   time (the latter robust to a machine shared with other work). BLAS runs on one thread for
   both (as in the sweep's workers: a threaded BLAS only slows the small design matrices).
2. **Local engine over 1 and 2 workers**: the same case as a sweep of ``--engine-cases`` cases
   in batches of 1,000 through :func:`hil.sweep.run_sweep` (configs built, table written).
   Then the shipped sweeps (``examples/sweeps/``) as ``hil sweep FILE --json`` runs them:
   ``scalar_fallback`` and ``case_periods_per_s`` against the scalar figure above, once as
   run (the local pool, numba's compiled kernels loaded from its cache by the worker) and
   once warm (in this process, kernels loaded: what the per-case setup and the kernel cost).
3. **Dask LocalCluster overhead per batch**: a sweep of ``--dask-batches`` one-case batches of
   0.05 s on the local engine (2 workers) and on a started, warmed-up LocalCluster of 2 worker
   processes on 127.0.0.1 (through ``--scheduler``): (wall Dask - wall local) / batches, and
   the cluster's start-up time.

Usage: .venv/bin/python tools/bench_sweep.py [--seconds 5] [--repeats 3] [--quick]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "dd_motor_mracs.toml"
#: The sweeps the repository ships (examples/sweeps/), run as ``hil sweep FILE`` runs them.
SHIPPED = ("dd_robustness.toml", "mizuno49_theta0_mc.toml")


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} ({os.cpu_count()} CPUs)"


def _cfgs(k: int, seconds: float) -> list[Any]:
    from hil.build.config import parse_config
    from hil.sweep.spec import set_dotted

    base = tomllib.loads(EXAMPLE.read_text())
    set_dotted(base, "estimator.dead_zone", 0.0)
    set_dotted(base, "sim.duration_s", seconds)
    set_dotted(base, "sim.metric_start_s", min(1.0, seconds / 2))
    out = []
    for i in range(k):
        data = copy.deepcopy(base)
        set_dotted(data, "estimator.theta0_scale", 0.3 + 1.7 * (i + 0.5) / k)
        out.append(parse_config(data, source=f"bench case {i}", base_dir=EXAMPLE.parent))
    return out


def _sweep_file(tmp: Path, cases: int, seconds: float, batch: int) -> Path:
    p = tmp / f"bench_{cases}_{batch}.toml"
    p.write_text(
        f'[sweep]\nbase = "{EXAMPLE}"\nbatch_size = {batch}\n'
        f"[base.estimator]\ndead_zone = 0.0\n"
        f"[base.sim]\nduration_s = {seconds}\nmetric_start_s = {min(1.0, seconds / 2)}\n"
        f'[[axis]]\nname = "estimator.theta0_scale"\ndistribution = "uniform"\n'
        f"low = 0.3\nhigh = 2.0\nsamples = {cases}\nseed = 1\n"
    )
    return p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per case")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--engine-cases", type=int, default=4000)
    ap.add_argument("--dask-batches", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="K up to 1,000 only, fewer repeats")
    args = ap.parse_args()
    from threadpoolctl import threadpool_limits

    from hil.batch.simulate import simulate_batch
    from hil.offline.sim import simulate

    # as in the sweep's workers, for the scalar and the batched runs alike (docs/sweeps.md)
    threadpool_limits(limits=1, user_api="blas")

    print(f"hil sweep speed, DD motor MRACS adapting every period (dead_zone = 0), "
          f"{args.seconds:g} s simulated per case")
    print(_load())
    # ---- 1. scalar vs batched
    from hil.batch import jit as batch_jit

    one = _cfgs(1, args.seconds)[0]
    periods = one.num_periods
    scalar, loop, scalar_cpu = [], [], []
    for _ in range(max(args.repeats, 3)):
        t0, c0 = time.perf_counter(), time.process_time()
        res = simulate(one, record_estimates=False)
        scalar.append(periods / (time.perf_counter() - t0))
        scalar_cpu.append(periods / (time.process_time() - c0))
        loop.append(periods / res.wall_time_s)
    s_med, s_cpu = statistics.median(scalar), statistics.median(scalar_cpu)
    print(f"scalar hil sim, end to end: median {s_med:,.0f} case-periods/s wall, "
          f"{s_cpu:,.0f}/s CPU time (loop alone {statistics.median(loop):,.0f}/s wall; "
          f"{periods} periods per case)")
    if not batch_jit.available():
        raise SystemExit("bench_sweep: the compiled batch kernel is off (HIL_BATCH_JIT=0) or "
                         "numba is missing: nothing batched to measure")
    simulate_batch(_cfgs(16, 0.05))  # compile (or load the cached compilation) first
    ks = (100, 1000) if args.quick else (100, 1000, 10000)
    for name in ("compiled",):
        for k in ks:
            cfgs = _cfgs(k, args.seconds)
            reps = 1 if k >= 10000 else max(1, args.repeats)
            rates, cpus = [], []
            for _ in range(1 if args.quick else reps):
                t0, c0 = time.perf_counter(), time.process_time()
                out = simulate_batch(cfgs)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                assert all(r.kernel == "batched" for r in out), {r.fallback for r in out}
                rates.append(k * periods / wall)
                cpus.append(k * periods / cpu)
            b_med, b_cpu = statistics.median(rates), statistics.median(cpus)
            print(f"batched ({name:8s}) K = {k:6,d}: median {b_med:12,.0f} case-periods/s "
                  f"wall ({b_med / s_med:6.1f}x), {b_cpu:12,.0f}/s CPU ({b_cpu / s_cpu:6.1f}x) "
                  f"over {len(rates)} run(s)")
    from hil.sweep import load_sweep, run_sweep

    # ---- 1b. the shipped sweeps, as `hil sweep FILE --json` runs them (issue 18's target)
    for name in SHIPPED:
        path = ROOT / "examples" / "sweeps" / name
        spec = load_sweep(path)
        with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmpdir:
            # exactly the command: a fresh process (its workers load the compiled kernels)
            proc = subprocess.run(
                [sys.executable, "-m", "hil", "sweep", str(path), "--json", "--out",
                 str(Path(tmpdir) / "cold"), "--no-plot", "--no-progress"],
                capture_output=True, text=True, check=True)
            cold = json.loads(proc.stdout)
            warm = run_sweep(spec, Path(tmpdir) / "warm", workers=1, plot=False).as_dict()
        # the scalar simulator on this sweep's own cases: one per variant, end to end
        own = []
        for case in range(0, spec.num_cases, max(1, spec.num_cases // 4)):
            cfg = spec.config(case, build=False)[1]
            t0 = time.perf_counter()
            simulate(cfg, record_estimates=False)
            own.append(cfg.num_periods / (time.perf_counter() - t0))
        o_med = statistics.median(own)
        for label, s in (("hil sweep --json (fresh process)", cold),
                         ("in-process, kernels loaded", warm)):
            r = s["case_periods_per_s"]
            print(f"{name} {label}: {s['cases']} cases, scalar_fallback "
                  f"{s['scalar_fallback']}, {r:12,.0f} case-periods/s in {s['wall_s']:.2f} s "
                  f"= {r / s_med:5.1f}x scalar "
                  f"hil sim ({r / o_med:5.1f}x the scalar run of its own cases, "
                  f"{o_med:,.0f}/s)")
    # ---- 2. local engine scaling

    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmpdir:
        tmp = Path(tmpdir)
        n = args.engine_cases if not args.quick else 1000
        secs = min(args.seconds, 2.0)
        spec = load_sweep(_sweep_file(tmp, n, secs, 1000 if not args.quick else 250))
        walls = {}
        for workers in (1, 2):
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            s = run_sweep(spec, tmp / f"local{workers}", workers=workers, plot=False)
            r1 = resource.getrusage(resource.RUSAGE_SELF)
            c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = sum(b.ru_utime + b.ru_stime - a.ru_utime - a.ru_stime
                      for a, b in ((r0, r1), (c0, c1)))
            walls[workers] = s.wall_s
            print(f"local engine, {workers} worker(s): {n} cases in {s.wall_s:6.2f} s, "
                  f"{s.case_periods_per_s:12,.0f} case-periods/s wall; CPU {cpu:6.2f} s "
                  f"({cpu / s.wall_s:.2f} cores busy on average)")
        print(f"local engine speed-up 1 -> 2 workers: {walls[1] / walls[2]:.2f}x (wall clock)")
        # ---- 3. Dask overhead per batch (a started, warmed-up cluster: the steady state)
        try:
            from distributed import LocalCluster
        except ImportError:
            print("dask: not installed (pip install -e '.[dask]' from a clone), overhead not "
                  "measured")
        else:
            nb = args.dask_batches
            tiny = load_sweep(_sweep_file(tmp, nb, 0.05, 1))
            local = run_sweep(tiny, tmp / "tiny_local", workers=2, plot=False)
            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            start = time.perf_counter() - t0
            try:
                addr = cluster.scheduler_address
                warm = load_sweep(_sweep_file(tmp, 4, 0.05, 1))
                run_sweep(warm, tmp / "warm", engine="dask", scheduler=addr, plot=False)
                dask = run_sweep(tiny, tmp / "tiny_dask", engine="dask", scheduler=addr,
                                 plot=False)
            finally:
                cluster.close()
            per = (dask.wall_s - local.wall_s) / nb
            print(f"dask LocalCluster (2 worker processes, 127.0.0.1, warmed up): {nb} one-case "
                  f"batches in {dask.wall_s:.2f} s vs the local engine (2 workers) "
                  f"{local.wall_s:.2f} s: overhead {per * 1e3:.1f} ms per batch; cluster "
                  f"start-up {start:.2f} s")
    print(_load())
    print("target (issue 12): batched >= 50x the scalar case-periods/s with K >= 1,000; "
          "issue 18: the shipped sweeps with scalar_fallback 0 and >= 50x scalar hil sim")


if __name__ == "__main__":
    main()
