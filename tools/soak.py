"""Soak benchmark: a long real-time run against the emulator process, sampled over time.

Runs the demo configuration (DMB1045, n-delay MRACS, T = 2 ms) in real time over socketcand
on 127.0.0.1 (or slcan on a pty) to the emulator in its own process, with telemetry to an
``.rrd`` (as ``hil run`` records it by default), until ``--minutes`` have passed (a stop
request, like a Ctrl-C: the run ends with torque off and the data flushed). Every ``--every``
seconds it prints, and at the end it summarises:

- RSS of the controller (this process), of the emulator process and of the telemetry
  recorder's child process (hil/telemetry/process.py), MB;
- open file descriptors of both;
- periods run, misses reported by the drive, and the drive's misses by cause (host late,
  emulator stalled, transport) where the client has them;
- the ``.rrd`` size on disk (all rotated files) and its bytes per period.

With ``--restart``, a run that ends early (a drive fault or a divergence after a long stall of
a loaded machine) is followed by the next one on the same emulator (fault reset), in the same
process, until the time is up: the RSS and descriptor columns then also show whether anything
leaks from one run to the next. The summary gives every run's end and the longest run.

A run with bounded memory shows flat RSS and descriptor columns after the first minute.

Usage::

    .venv/bin/python tools/soak.py --minutes 30 [--every 60] [--transport socketcand|pty]
        [--rrd out/soak.rrd] [--rrd-max-mb 100] [--watchdog-periods N] [--host-rt-priority P]
        [--restart] [--json]

Linux only (reads ``/proc``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from hil.realtime.demo import demo_config, emulator_process
from hil.realtime.loop import ControlLoop
from hil.realtime.runner import execute
from hil.realtime.scheduling import StopFlag
from hil.telemetry import RrdSink


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _rrd_bytes(sink: RrdSink) -> int:
    return sum(f.stat().st_size for f in (sink.files or [sink.path]) if f.exists())


class SoakState:
    """What the sampler reads: the loop running now and the totals of the runs before it."""

    def __init__(self) -> None:
        self.loop: ControlLoop | None = None
        self.sinks: list[RrdSink] = []
        self.done_periods = 0
        self.done_misses = 0

    def totals(self) -> tuple[int, int, Any, int]:
        loop = self.loop
        res = loop.result if loop is not None else None
        periods = self.done_periods + (res.periods if res is not None else 0)
        misses = self.done_misses + (res.stats.misses if res is not None else 0)
        cause = getattr(loop.client, "misses_by_cause", None) if loop is not None else None
        return periods, misses, cause, sum(_rrd_bytes(s) for s in self.sinks)


class Sampler(threading.Thread):
    """Samples the soak every ``every_s`` and requests the stop after ``duration_s``."""

    def __init__(self, state: SoakState, emulator_pid: int, stop: StopFlag, duration_s: float,
                 every_s: float) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.state = state
        self.emulator_pid = emulator_pid
        self.stop = stop
        self.duration_s = duration_s
        self.every_s = every_s
        self.samples: list[dict[str, Any]] = []
        self.done = threading.Event()
        self.t0 = time.monotonic()

    def sample(self) -> dict[str, Any]:
        periods, misses, cause, rrd = self.state.totals()
        # The recorder's child process (hil/telemetry/process.py), where Rerun runs.
        loop = self.state.loop
        rec = getattr(loop.telemetry if loop is not None else None, "pid", None)
        row = {
            "t_s": round(time.monotonic() - self.t0, 1),
            "periods": periods,
            "rss_host_mb": round(_rss_mb(os.getpid()), 1),
            "rss_emulator_mb": round(_rss_mb(self.emulator_pid), 1),
            "rss_recorder_mb": round(_rss_mb(rec), 1) if rec else None,
            "fds_host": _fds(os.getpid()),
            "fds_emulator": _fds(self.emulator_pid),
            "misses": misses,
            "misses_by_cause": cause,
            "rrd_mb": round(rrd / 1e6, 2),
            "rrd_bytes_per_period": round(rrd / periods, 1) if periods else None,
        }
        self.samples.append(row)
        print(f"{row['t_s']:8.0f} {periods:9d} {row['rss_host_mb']:8.1f} "
              f"{row['rss_emulator_mb']:8.1f} {row['rss_recorder_mb'] or 0:8.1f} "
              f"{row['fds_host']:5d} {row['fds_emulator']:5d} "
              f"{misses:7d} {json.dumps(cause) if cause else '-':>40} "
              f"{row['rrd_mb']:8.2f} {row['rrd_bytes_per_period'] or 0:7.1f}", flush=True)
        return row

    def run(self) -> None:
        next_at = self.t0
        try:
            while not self.done.is_set():
                now = time.monotonic()
                if now >= next_at:
                    self.sample()
                    next_at += self.every_s
                if now - self.t0 >= self.duration_s:
                    self.sample()
                    self.stop.request()
                    return
                self.done.wait(min(1.0, max(0.0, next_at - now)))
        except Exception as err:  # a sampler bug must not leave the run going forever
            print(f"soak: sampler failed: {err!r}; stopping the run", file=sys.stderr)
            self.stop.request()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--every", type=float, default=60.0, metavar="S",
                        help="sampling interval, s (default 60)")
    parser.add_argument("--transport", choices=("socketcand", "pty"), default="socketcand")
    parser.add_argument("--rrd", type=Path, help="recording (default: a temporary file)")
    parser.add_argument("--rrd-max-mb", type=float, help="rotate the recording at MB")
    parser.add_argument("--watchdog-periods", type=int,
                        help="the drive's watchdog (default: the demo's)")
    parser.add_argument("--host-rt-priority", type=int, default=None, metavar="PRIO",
                        help="[timing] realtime_priority of the control thread (0: normal; "
                             "default: the config's, 10)")
    parser.add_argument("--restart", action="store_true",
                        help="when a run ends early (a fault on a loaded machine), reset the "
                             "drive and start the next run, until --minutes are up (each run "
                             "its own .rrd; the samples cover the whole soak)")
    parser.add_argument("--json", action="store_true", help="print the samples as JSON at the end")
    args = parser.parse_args()
    if not args.minutes > 0 or not args.every > 0:
        parser.error("--minutes and --every must be > 0")

    # The reference covers the whole soak (the demo's moves go back and forth all along); the
    # run ends by a stop request after --minutes, like a Ctrl-C.
    cfg = demo_config().with_duration(args.minutes * 60.0 + 60.0)
    if args.host_rt_priority is not None:
        cfg = dataclasses.replace(cfg, timing=dataclasses.replace(
            cfg.timing, realtime_priority=args.host_rt_priority))
    if args.watchdog_periods is not None:
        cfg = dataclasses.replace(
            cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=args.watchdog_periods))
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd or Path(tmp) / "soak.rrd"
        max_bytes = None if args.rrd_max_mb is None else int(args.rrd_max_mb * 1e6)
        print(f"soak: {args.minutes:g} min real time, transport {args.transport}, T = "
              f"{cfg.control.period_s * 1e3:g} ms, watchdog {cfg.drive.watchdog_periods} periods, "
              f"rrd {rrd}, pid {os.getpid()}, load average {os.getloadavg()[0]:.2f}", flush=True)
        print(f"{'t (s)':>8} {'periods':>9} {'RSS host':>8} {'RSS emu':>8} {'RSS rec':>8} "
              f"{'fd h':>5} "
              f"{'fd e':>5} {'misses':>7} {'misses by cause':>40} {'rrd MB':>8} {'B/per':>7}",
              flush=True)
        stop = StopFlag()
        state = SoakState()

        def observe(loop: ControlLoop) -> None:
            state.loop = loop

        runs: list[Any] = []
        with emulator_process(cfg, transport=args.transport) as emu:
            sampler = Sampler(state, emu.process.pid, stop, args.minutes * 60.0, args.every)
            bus = emu.open_bus()
            sampler.start()
            try:
                while True:
                    k = len(runs)
                    path = rrd if k == 0 else rrd.with_name(f"{rrd.stem}.run{k + 1}{rrd.suffix}")
                    sink = RrdSink(path, max_bytes=max_bytes)
                    state.sinks.append(sink)
                    out = execute(cfg, bus, telemetry_sink=sink, until_stopped=True, stop=stop,
                                  recording_name=f"soak run {k + 1}", observe=observe,
                                  reset_fault=True)
                    runs.append(out)
                    res = out.result
                    state.loop = None
                    state.done_periods += res.periods
                    state.done_misses += res.stats.misses
                    print(f"soak: run {k + 1} ended: {res.stop_reason} after {res.periods} "
                          f"periods ({res.message})", flush=True)
                    if stop.is_set or not args.restart:
                        break
            finally:
                sampler.done.set()
                bus.shutdown()
        first = next((s for s in sampler.samples if s["t_s"] >= 60.0), sampler.samples[0])
        last = sampler.samples[-1]
        total = sum(o.result.periods for o in runs)
        misses = sum(o.result.stats.misses for o in runs)
        longest = max(runs, key=lambda o: o.result.periods)
        summary = longest.result.summary()
        print(f"soak: {len(runs)} run(s), {total} periods ({total * cfg.control.period_s / 60:.1f}"
              f" min); longest run {longest.result.periods} periods "
              f"({longest.result.periods * cfg.control.period_s / 60:.1f} min), ended "
              f"{longest.result.stop_reason}")
        print(f"  misses {misses} ({1e4 * misses / max(total, 1):.2f} per 10,000), by cause "
              f"{runs[-1].misses_by_cause} (the last run)")
        print(f"  longest run: reply latency p50/p99/p99.9/max "
              f"{summary['reply_latency']['median_us']:.0f}/"
              f"{summary['reply_latency']['p99_us']:.0f}/{summary['reply_latency']['p999_us']:.0f}/"
              f"{summary['reply_latency']['max_us']:.0f} µs; tracking RMS "
              f"{summary['rms_error_counts']:.1f} counts")
        print(f"  RSS host {first['rss_host_mb']} -> {last['rss_host_mb']} MB, emulator "
              f"{first['rss_emulator_mb']} -> {last['rss_emulator_mb']} MB, recorder "
              f"{first['rss_recorder_mb']} -> {last['rss_recorder_mb']} MB (from t = "
              f"{first['t_s']:.0f} s to the end); fds host {first['fds_host']} -> "
              f"{last['fds_host']}, emulator {first['fds_emulator']} -> {last['fds_emulator']}")
        files = [Path(f) for o in runs for f in o.telemetry_files]
        size = sum(f.stat().st_size for f in files)
        print(f"  rrd {size / 1e6:.1f} MB in {len(files)} file(s), "
              f"{size / max(total, 1):.1f} B per period "
              f"({size / max(total, 1) * 3600 / cfg.control.period_s / 1e6:.0f} MB per hour); "
              f"telemetry rows {sum(o.telemetry_rows for o in runs)}, dropped "
              f"{sum(o.telemetry_rows_dropped for o in runs)}, errors "
              f"{[o.telemetry_error for o in runs if o.telemetry_error]}")
        if args.json:
            print(json.dumps({"runs": [{"stop": str(o.result.stop_reason),
                                        "message": o.result.message,
                                        "periods": o.result.periods} for o in runs],
                              "longest_summary": summary, "samples": sampler.samples,
                              "misses_by_cause": runs[-1].misses_by_cause,
                              "telemetry_files": [str(f) for f in files]}, default=str))
    ok = len(runs) == 1 and runs[0].result.stop_reason.value == "interrupted"
    return 0 if ok and not any(o.telemetry_error for o in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
