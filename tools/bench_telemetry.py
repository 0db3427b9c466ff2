"""Benchmark: cost of ``Telemetry.record`` on the control thread, and that nothing is dropped.

A loop paced at 1/T (500 Hz by default, sleeping to each deadline like the control loop
waits for Feedback) builds the period's telemetry row (the standard paths for n
sub-period torques and a few estimates, as ``hil.realtime.loop`` does) and times only the
``record()`` call, while the background flusher sends batches to an ``.rrd`` file.
After ``close()`` the file is read back and the rows per entity path are counted.

Also reports the loop's wake-up latency (time past each deadline) with telemetry, and
with ``--baseline`` the same loop without telemetry, as a first look at GIL interference
of the flusher (the reply-latency comparison over the real transport is
``tools/bench_loop.py``).

Usage::

    .venv/bin/python tools/bench_telemetry.py                 # 60,000 periods at 500 Hz
    .venv/bin/python tools/bench_telemetry.py --baseline      # + the same loop without telemetry
    .venv/bin/python tools/bench_telemetry.py --periods 120000 --ab 1000   # interleaved A/B
    .venv/bin/python tools/bench_telemetry.py --unpaced       # as fast as possible (stress)
    .venv/bin/python tools/bench_telemetry.py --row           # time record_row() instead
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt

from hil.telemetry import RrdSink, Telemetry, paths
from hil.telemetry.readback import read_rrd


def _percentiles_us(samples_ns: npt.NDArray[np.int64]) -> dict[str, float]:
    us = samples_ns.astype(np.float64) / 1e3
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "p99.9_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
    }


def _row(i: int, columns: tuple[str, ...]) -> dict[str, float]:
    x = i * 1e-3
    return {c: x + j for j, c in enumerate(columns)}


def _paced_loop(
    num_periods: int,
    period_s: float,
    columns: tuple[str, ...],
    tel: Telemetry | None,
    *,
    paced: bool,
    use_row: bool,
    record_mask: npt.NDArray[np.bool_] | None = None,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Run the loop; return (record() cost ns, wake latency ns) per period.

    Wake latency is the time past the period's deadline. A period woken more than one
    period late re-anchors the schedule (as the event-driven loop restarts on the next
    Feedback), so one stall counts once instead of delaying every following period.
    ``record_mask[i]`` False skips ``record()`` in period i (cost 0).
    """
    cost = np.zeros(num_periods, dtype=np.int64)
    wake = np.zeros(num_periods, dtype=np.int64)
    period_ns = round(period_s * 1e9)
    clock = time.perf_counter_ns
    next_ns = clock() + period_ns
    for i in range(num_periods):
        if paced:
            delay = next_ns - clock()
            if delay > 0:
                time.sleep(delay / 1e9)
            now = clock()
            wake[i] = now - next_ns
            next_ns = now + period_ns if wake[i] > period_ns else next_ns + period_ns
        values = _row(i, columns)
        if tel is not None and (record_mask is None or record_mask[i]):
            if use_row:
                row = list(values.values())
                t0 = clock()
                tel.record_row(i, i * period_s, row)
            else:
                t0 = clock()
                tel.record(i, i * period_s, values)
            cost[i] = clock() - t0
    return cost, wake


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=60_000)
    parser.add_argument("--period-s", type=float, default=0.002)
    parser.add_argument("-n", type=int, default=3, help="sub-period torques per period")
    parser.add_argument("--theta", type=int, default=6, help="number of estimates θ̂")
    parser.add_argument("--batch-size", type=int, default=500)
    parser.add_argument("--unpaced", action="store_true", help="no pacing: stress the flusher")
    parser.add_argument("--row", action="store_true", help="time record_row() instead")
    parser.add_argument("--baseline", action="store_true", help="also run without telemetry")
    parser.add_argument(
        "--ab",
        type=int,
        default=0,
        metavar="BLOCK",
        help="alternate blocks of BLOCK periods with and without record() in one run, "
        "so machine load hits both alike; wake latency reported per group",
    )
    parser.add_argument("--rrd", type=Path, default=None, help="keep the file here")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--switch-interval-s",
        type=float,
        default=None,
        help="sys.setswitchinterval for the run (CPython default 0.005)",
    )
    args = parser.parse_args(argv)
    if args.switch_interval_s is not None:
        sys.setswitchinterval(args.switch_interval_s)

    columns = paths.standard_paths(args.n, num_theta=args.theta)
    out_dir = Path(tempfile.mkdtemp(prefix="bench_telemetry_"))
    rrd = args.rrd if args.rrd is not None else out_dir / "bench.rrd"
    paced = not args.unpaced

    tel = Telemetry(
        RrdSink(rrd),
        recording_name="bench_telemetry",
        n=args.n,
        period_s=args.period_s,
        batch_size=args.batch_size,
        columns=columns,
        config={"bench": {"periods": args.periods, "period_s": args.period_s}},
    )
    mask = None
    if args.ab > 0:
        mask = (np.arange(args.periods) // args.ab) % 2 == 0
    start = time.perf_counter()
    cost, wake = _paced_loop(
        args.periods, args.period_s, columns, tel, paced=paced, use_row=args.row,
        record_mask=mask,
    )
    loop_s = time.perf_counter() - start
    t0 = time.perf_counter()
    stats = tel.close()
    close_s = time.perf_counter() - t0

    back = read_rrd(rrd)
    counts = back.row_counts()
    rows_in_file = {p: counts.get(p, 0) for p in columns}
    expected_rows = args.periods if mask is None else int(mask.sum())
    file_ok = all(v == expected_rows for v in rows_in_file.values()) and set(counts) == set(
        columns
    )

    result: dict[str, object] = {
        "periods": args.periods,
        "period_s": args.period_s,
        "paced": paced,
        "columns": len(columns),
        "switch_interval_s": sys.getswitchinterval(),
        "call": "record_row" if args.row else "record",
        "record_cost": _percentiles_us(cost if mask is None else cost[mask]),
        "loop_s": loop_s,
        "close_s": close_s,
        "rows_recorded": stats.rows_recorded,
        "rows_written": stats.rows_written,
        "samples_recorded": stats.samples_recorded,
        "samples_written": stats.samples_written,
        "samples_in_file": int(sum(rows_in_file.values())),
        "every_path_has_every_period": file_ok,
        "buffers_allocated": stats.buffers_allocated,
        "max_pending_batches": stats.max_pending_batches,
        "send_errors": stats.send_errors,
        "rrd_bytes": rrd.stat().st_size,
    }
    if paced and mask is None:
        result["wake_latency_with_telemetry"] = _percentiles_us(wake)
    elif paced and mask is not None:
        result["wake_latency_with_telemetry"] = _percentiles_us(wake[mask])
        result["wake_latency_without_telemetry"] = _percentiles_us(wake[~mask])
    if args.baseline and paced and mask is None:
        _, wake0 = _paced_loop(
            args.periods, args.period_s, columns, None, paced=True, use_row=False
        )
        result["wake_latency_without_telemetry"] = _percentiles_us(wake0)

    if args.json:
        print(json.dumps(result, indent=2))
    else:
        rc = result["record_cost"]
        assert isinstance(rc, dict)
        print(f"Telemetry.{result['call']}() on the control thread, {args.periods} periods, "
              f"{len(columns)} columns, T = {args.period_s * 1e3:g} ms, "
              f"{'paced' if paced else 'unpaced'}, GIL switch interval "
              f"{sys.getswitchinterval() * 1e3:g} ms:")
        print(f"  cost      median {rc['median_us']:.2f} µs  p99 {rc['p99_us']:.2f} µs  "
              f"p99.9 {rc['p99.9_us']:.2f} µs  max {rc['max_us']:.1f} µs")
        for key in ("wake_latency_with_telemetry", "wake_latency_without_telemetry"):
            if key in result:
                w = result[key]
                assert isinstance(w, dict)
                print(f"  {key.replace('_', ' '):34s} median {w['median_us']:.0f} µs  "
                      f"p99 {w['p99_us']:.0f} µs  p99.9 {w['p99.9_us']:.0f} µs  "
                      f"max {w['max_us']:.0f} µs")
        print(f"  samples recorded {stats.samples_recorded}  written {stats.samples_written}  "
              f"in file {result['samples_in_file']}  (every path has every period: {file_ok})")
        print(f"  buffers grown {stats.buffers_allocated}  max pending batches "
              f"{stats.max_pending_batches}  send errors {stats.send_errors}  "
              f"close() {close_s * 1e3:.0f} ms  file {result['rrd_bytes']} bytes")
    ok = (
        stats.samples_written == stats.samples_recorded
        and int(sum(rows_in_file.values())) == stats.samples_recorded
        and file_ok
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
