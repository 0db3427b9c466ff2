"""Benchmark: the real-time loop against the emulator in another process, telemetry on and off.

Runs the demo configuration (DMB1045, n-delay MRACS, T = 2 ms) in real time over a
cross-process transport (socketcand on 127.0.0.1 by default, as ``hil demo``; or slcan on a
pty) twice, once without and once with Rerun telemetry to an .rrd file, and prints per run:

- reply latency (Feedback received -> Setpoint sent) median / p99 / p99.9 / max, µs;
- misses per 10,000 periods (setpoints the drive did not get in time) and local overruns;
- misses by cause, as the drive counted them (its MissReport): host late (no valid setpoint
  within the host's budget measured from when the Feedback really left), emulator stalled (its
  own wake-up was late), lost or corrupt on the transport; and the emulator's stall figures;
- the components: wake-up lateness (Feedback receive time minus its extrapolated boundary;
  includes the emulator's own wake-up and the transport) and the law's compute time;
- with telemetry: rows recorded vs written (no sample may be dropped).

Usage::

    .venv/bin/python tools/bench_loop.py [--duration 60] [--transport socketcand|pty] [--busy-poll]
                                         [--load K] [--watchdog-periods N] [--only-telemetry]
                                         [--host-rt-priority P] [--in-process-telemetry]

``--load K`` runs K CPU-bound processes (``while True: pass``) beside the two processes for the
whole measurement (stopped afterwards), to show what machine load does to each miss cause.
The emulator's loop asks for SCHED_FIFO 20 (``python -m firmware_sim --rt-priority``);
the controller's thread runs under SCHED_FIFO ``[timing] realtime_priority`` (10 by default;
``--host-rt-priority P`` overrides it, 0: normal scheduling). The ``.rrd`` is recorded by a
child process (hil/telemetry/process.py); ``--in-process-telemetry`` records it in the
controller's process instead, to compare.

On an idle dedicated core the reply latency is compute + codec + the transport's send
(printed as "idle-core estimate": compute p50 + the fastest 1 % of reply latencies).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hil.realtime.demo import demo_config, emulator_process
from hil.realtime.runner import RunOutcome, execute
from hil.realtime.scheduling import percentiles_us


@contextlib.contextmanager
def background_load(k: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """K CPU-bound child processes for the duration of the block (killed and reaped after)."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(k)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _run(
    args: argparse.Namespace, rrd: Path | None, busy_poll: bool
) -> tuple[RunOutcome, dict]:
    cfg = demo_config().with_duration(args.duration)
    # The demo's moves repeat; a long run keeps following them.
    timing = cfg.timing
    if args.host_rt_priority is not None:
        timing = dataclasses.replace(timing, realtime_priority=args.host_rt_priority)
    if busy_poll:  # spinning is only allowed under normal scheduling
        timing = dataclasses.replace(timing, busy_wait=True, realtime_priority=0)
    cfg = dataclasses.replace(
        cfg,
        drive=dataclasses.replace(cfg.drive, watchdog_periods=args.watchdog_periods),
        timing=timing,
        telemetry=dataclasses.replace(cfg.telemetry,
                                      separate_process=not args.in_process_telemetry),
    )
    transport = args.transport
    sink = None
    if rrd is not None:
        from hil.telemetry import RrdSink

        sink = RrdSink(rrd)
    with emulator_process(cfg, transport=transport) as emu:
        bus = emu.open_bus()
        try:
            out = execute(cfg, bus, telemetry_sink=sink, recording_name="bench_loop",
                          history_periods=cfg.num_periods)
        finally:
            bus.shutdown()
    counters = json.loads(emu.counters_line or "{}")
    return out, counters


def _fmt(stats: dict[str, float]) -> str:
    return (f"{stats['median_us']:8.1f} {stats['p99_us']:8.1f} {stats['p999_us']:8.1f} "
            f"{stats['max_us']:9.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per run")
    parser.add_argument("--transport", choices=("socketcand", "pty"), default="socketcand",
                        help="socketcand on 127.0.0.1 (default, as hil demo) or slcan on a pty")
    parser.add_argument("--busy-poll", action="store_true",
                        help="also run with the host busy-polling ([timing] busy_wait)")
    parser.add_argument("--load", type=int, default=0, metavar="K",
                        help="K background CPU-bound processes during the runs (default 0)")
    parser.add_argument("--watchdog-periods", type=int, default=250,
                        help="the drive's watchdog (default 250: measure, do not fault)")
    parser.add_argument("--only-telemetry", action="store_true",
                        help="only the run with telemetry (the issue's target configuration)")
    parser.add_argument("--host-rt-priority", type=int, default=None, metavar="P",
                        help="[timing] realtime_priority of the control thread (0: normal; "
                             "default: the config's, 10)")
    parser.add_argument("--in-process-telemetry", action="store_true",
                        help="record the .rrd in the controller's process "
                             "([telemetry] separate_process = false), for an A/B")
    args = parser.parse_args()
    if args.load < 0 or not 1 <= args.watchdog_periods <= 255:
        parser.error("--load must be >= 0 and --watchdog-periods 1..255")
    with background_load(args.load):
        _bench(args)


def _bench(args: argparse.Namespace) -> None:
    print(f"bench_loop: {args.duration:g} s per run, transport {args.transport}, "
          f"T = 2 ms, n = 2, pid {os.getpid()}, background CPU-bound processes {args.load}, "
          f"host priority {'config' if args.host_rt_priority is None else args.host_rt_priority}, "
          f"watchdog {args.watchdog_periods} periods, load average {os.getloadavg()[0]:.2f}")
    print(f"{'run':<14} {'figure':<16} {'median':>8} {'p99':>8} {'p99.9':>8} {'max':>9}  (µs)")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs: list[tuple[str, Path | None, bool]] = [
            ("no telemetry", None, False), ("telemetry", Path(tmp) / "bench.rrd", False)]
        if args.only_telemetry:
            runs = runs[1:]
        if args.busy_poll:
            runs.append(("busy poll", None, True))
        for name, rrd, busy in runs:
            out, drive = _run(args, rrd, busy)
            res = out.result
            k = res.periods
            results[name] = res
            for label, arr in (("reply latency", res.reply_latency_s[:k]),
                               ("wake lateness", res.wake_latency_s[:k]),
                               ("compute", res.compute_s[:k])):
                print(f"{name:<14} {label:<16} {_fmt(percentiles_us(arr))}")
            misses = int(np.count_nonzero(res.miss[:k]))
            overruns = int(np.count_nonzero(res.overrun[:k]))
            print(f"{name:<14} periods {k}, stop {res.stop_reason}, misses {misses} "
                  f"({1e4 * misses / max(k, 1):.1f} per 10,000), local overruns {overruns}, "
                  f"drive late wake-ups {drive.get('emulator', {}).get('late_wakeups')}")
            _print_causes(name, k, out, drive)
            print(f"{name:<14} control thread "
                  + (f"SCHED_FIFO {out.realtime_priority}" if out.realtime_priority
                     else "normal scheduling")
                  + (", telemetry in a child process" if out.telemetry_process else
                     ", telemetry in this process" if rrd is not None else ""))
            if rrd is not None:
                print(f"{name:<14} telemetry rows written {out.telemetry_rows} of {k} periods")
            fast = np.sort(res.reply_latency_s[:k])[: max(1, k // 100)]
            est = np.median(res.compute_s[:k]) + np.median(fast)
            print(f"{name:<14} idle-core estimate of reply latency: {est * 1e6:.1f} µs")
    if "no telemetry" in results:
        a = percentiles_us(results["no telemetry"].reply_latency_s)
        b = percentiles_us(results["telemetry"].reply_latency_s)
        print(f"reply latency p99 with/without telemetry: {b['p99_us']:.1f} / "
              f"{a['p99_us']:.1f} µs = {b['p99_us'] / a['p99_us']:.3f}")


def _print_causes(name: str, k: int, out: RunOutcome, drive: dict) -> None:
    """Misses by cause as the host heard them (MissReport) and as the drive counted them."""
    per = 1e4 / max(k, 1)
    host_view = out.misses_by_cause or {}
    fw = drive.get("firmware", {})
    emu = drive.get("emulator", {})
    drive_view = {"host_late": fw.get("misses_host_late"),
                  "emulator_stall": fw.get("misses_drive_stalled"),
                  "transport": fw.get("misses_transport")}
    parts = ", ".join(f"{key} {host_view.get(key)} ({per * host_view.get(key, 0):.1f}/10k)"
                      for key in ("host_late", "emulator_stall", "transport"))
    print(f"{name:<14} misses by cause (host's summary): {parts}")
    print(f"{name:<14} misses by cause (drive's counters): {drive_view}; "
          f"emulator stalled wake-ups {emu.get('stalled_wakeups')}, longest "
          f"{1e3 * emu.get('max_stall_s', 0.0):.1f} ms, windows kept open for a late Feedback "
          f"{emu.get('extended_windows')}, worst Feedback send lateness "
          f"{1e6 * emu.get('max_feedback_lateness_s', 0.0):.0f} µs")


if __name__ == "__main__":
    main()
