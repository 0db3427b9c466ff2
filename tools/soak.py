"""Soak benchmark: a long real-time run against the emulator process, sampled over time.

Runs the demo configuration (DMB1045, n-delay MRACS, T = 2 ms) in real time over slcan on a
pty (or socketcand) to the emulator in its own process, with telemetry to an ``.rrd`` (as
``hil run`` records it by default), until ``--minutes`` have passed (a stop request, like a
Ctrl-C: the run ends with torque off and the data flushed). Every ``--every`` seconds it
prints, and at the end it summarises:

- RSS of the controller (this process) and of the emulator process, MB;
- open file descriptors of both;
- periods run, misses reported by the drive, and the drive's misses by cause (host late,
  emulator stalled, transport) where the client has them;
- the ``.rrd`` size on disk (all rotated files) and its bytes per period.

A run with bounded memory shows flat RSS and descriptor columns after the first minute.

Usage::

    .venv/bin/python tools/soak.py --minutes 30 [--every 60] [--transport pty|socketcand]
        [--rrd out/soak.rrd] [--rrd-max-mb 100] [--watchdog-periods N] [--json]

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

from hil.demo import demo_config, emulator_process
from hil.loop import ControlLoop
from hil.rt import StopFlag
from hil.runner import execute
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


class Sampler(threading.Thread):
    """Samples the run every ``every_s`` and requests the stop after ``duration_s``."""

    def __init__(self, loop_box: list[ControlLoop], emulator_pid: int, sink: RrdSink,
                 stop: StopFlag, duration_s: float, every_s: float, quiet: bool) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.loop_box = loop_box
        self.emulator_pid = emulator_pid
        self.sink = sink
        self.stop = stop
        self.duration_s = duration_s
        self.every_s = every_s
        self.quiet = quiet
        self.samples: list[dict[str, Any]] = []
        self.done = threading.Event()

    def sample(self, t0: float) -> dict[str, Any]:
        loop = self.loop_box[0] if self.loop_box else None
        res = loop.result if loop is not None else None
        periods = res.periods if res is not None else 0
        rrd = _rrd_bytes(self.sink)
        row = {
            "t_s": round(time.monotonic() - t0, 1),
            "periods": periods,
            "rss_host_mb": round(_rss_mb(os.getpid()), 1),
            "rss_emulator_mb": round(_rss_mb(self.emulator_pid), 1),
            "fds_host": _fds(os.getpid()),
            "fds_emulator": _fds(self.emulator_pid),
            "misses": res.stats.misses if res is not None else 0,
            "misses_by_cause": (getattr(loop.client, "misses_by_cause", None)
                                if loop is not None else None),
            "rrd_mb": round(rrd / 1e6, 2),
            "rrd_bytes_per_period": round(rrd / periods, 1) if periods else None,
        }
        self.samples.append(row)
        if not self.quiet:
            cause = row["misses_by_cause"]
            print(f"{row['t_s']:8.0f} {periods:9d} {row['rss_host_mb']:8.1f} "
                  f"{row['rss_emulator_mb']:8.1f} {row['fds_host']:5d} {row['fds_emulator']:5d} "
                  f"{row['misses']:7d} {json.dumps(cause) if cause else '-':>40} "
                  f"{row['rrd_mb']:8.2f} {row['rrd_bytes_per_period'] or 0:7.1f}", flush=True)
        return row

    def run(self) -> None:
        while not self.loop_box:
            time.sleep(0.05)
        t0 = time.monotonic()
        next_at = t0
        try:
            while not self.done.is_set():
                now = time.monotonic()
                if now >= next_at:
                    self.sample(t0)
                    next_at += self.every_s
                if now - t0 >= self.duration_s:
                    self.sample(t0)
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
    parser.add_argument("--transport", choices=("pty", "socketcand"), default="pty")
    parser.add_argument("--rrd", type=Path, help="recording (default: a temporary file)")
    parser.add_argument("--rrd-max-mb", type=float, help="rotate the recording at MB")
    parser.add_argument("--watchdog-periods", type=int,
                        help="the drive's watchdog (default: the demo's)")
    parser.add_argument("--host-rt-priority", type=int, default=0, metavar="PRIO",
                        help="run the control thread under SCHED_FIFO at PRIO (1..99; needs the "
                             "privilege), as a controller on a real-time target runs; set once the "
                             "loop is built, so the telemetry and Rerun threads stay normal")
    parser.add_argument("--json", action="store_true", help="print the samples as JSON at the end")
    args = parser.parse_args()
    if not args.minutes > 0 or not args.every > 0:
        parser.error("--minutes and --every must be > 0")

    # The reference covers the whole soak (the demo's moves go back and forth all along); the
    # run ends by a stop request after --minutes, like a Ctrl-C.
    cfg = demo_config().with_duration(args.minutes * 60.0 + 60.0)
    if args.watchdog_periods is not None:
        cfg = dataclasses.replace(
            cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=args.watchdog_periods))
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd or Path(tmp) / "soak.rrd"
        max_bytes = None if args.rrd_max_mb is None else int(args.rrd_max_mb * 1e6)
        sink = RrdSink(rrd, max_bytes=max_bytes)
        print(f"soak: {args.minutes:g} min real time, transport {args.transport}, T = "
              f"{cfg.control.period_s * 1e3:g} ms, watchdog {cfg.drive.watchdog_periods} periods, "
              f"rrd {rrd}, pid {os.getpid()}, load average {os.getloadavg()[0]:.2f}", flush=True)
        print(f"{'t (s)':>8} {'periods':>9} {'RSS host':>8} {'RSS emu':>8} {'fd h':>5} "
              f"{'fd e':>5} {'misses':>7} {'misses by cause':>40} {'rrd MB':>8} {'B/per':>7}",
              flush=True)
        stop = StopFlag()
        box: list[ControlLoop] = []

        def observe(loop: ControlLoop) -> None:
            box.append(loop)
            if args.host_rt_priority:
                try:  # this thread only: pid 0 is the calling thread on Linux
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.host_rt_priority))
                    print(f"soak: control thread under SCHED_FIFO {args.host_rt_priority}",
                          flush=True)
                except OSError as err:
                    print(f"soak: SCHED_FIFO refused ({err}); normal scheduling", flush=True)

        with emulator_process(cfg, transport=args.transport) as emu:
            sampler = Sampler(box, emu.process.pid, sink, stop, args.minutes * 60.0, args.every,
                              quiet=False)
            sampler.start()
            bus = emu.open_bus()
            try:
                out = execute(cfg, bus, telemetry_sink=sink, until_stopped=True, stop=stop,
                              recording_name="soak", observe=observe)
            finally:
                sampler.done.set()
                bus.shutdown()
        res = out.result
        summary = res.summary()
        first = next((s for s in sampler.samples if s["t_s"] >= 60.0), sampler.samples[0])
        last = sampler.samples[-1]
        print(f"soak: {res.stop_reason} after {res.periods} periods ({res.message})")
        print(f"  misses {summary['misses']} ({1e4 * summary['misses'] / max(res.periods, 1):.2f}"
              f" per 10,000), by cause {out.misses_by_cause}, local overruns "
              f"{summary['overruns']}")
        print(f"  reply latency p50/p99/p99.9/max {summary['reply_latency']['median_us']:.0f}/"
              f"{summary['reply_latency']['p99_us']:.0f}/{summary['reply_latency']['p999_us']:.0f}/"
              f"{summary['reply_latency']['max_us']:.0f} µs; tracking RMS "
              f"{summary['rms_error_counts']:.1f} counts")
        print(f"  RSS host {first['rss_host_mb']} -> {last['rss_host_mb']} MB, emulator "
              f"{first['rss_emulator_mb']} -> {last['rss_emulator_mb']} MB (from t = "
              f"{first['t_s']:.0f} s to the end); fds host {first['fds_host']} -> "
              f"{last['fds_host']}, emulator {first['fds_emulator']} -> {last['fds_emulator']}")
        size = sum(Path(f).stat().st_size for f in out.telemetry_files)
        print(f"  rrd {size / 1e6:.1f} MB in {len(out.telemetry_files)} file(s), "
              f"{size / max(res.periods, 1):.1f} B per period "
              f"({size / max(res.periods, 1) * 3600 / cfg.control.period_s / 1e6:.0f} MB per hour)"
              f"; telemetry rows {out.telemetry_rows}, dropped {out.telemetry_rows_dropped}, "
              f"error {out.telemetry_error}")
        if args.json:
            print(json.dumps({"summary": summary, "samples": sampler.samples,
                              "misses_by_cause": out.misses_by_cause,
                              "telemetry_files": list(out.telemetry_files)}, default=str))
    ok = res.stop_reason.value in ("completed", "interrupted") and not out.telemetry_error
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
