"""Benchmark: a real-time demo run while another participant floods the bus with foreign frames.

Runs the demo configuration (DMB1045, n-delay MRACS, T = 2 ms) in real time against the
emulator process over its socketcand hub on 127.0.0.1, while a third process joins the hub and
sends frames of another node (node 2: its setpoints and Feedback on our protocol, its RPDO and
TPDO on CiA 402) at ``--rate`` frames/s — traffic a shared 1 Mbit/s bus carries (about 8,000
frames/s of 8 bytes at most). Prints, per run: how it ended, misses, what the drive and the
host counted of the foreign frames, the reply latency, the CPU time of the drive process and
of this (host) process, the flood rate reached, and the machine's load average.

Usage::

    .venv/bin/python tools/bench_flood.py [--rate 6800] [--duration 20] [--runs 2]
                                          [--protocol hil|cia402] [--load K] [--telemetry RRD]

``--load K`` runs K CPU-bound processes beside them for the whole measurement. ``--rate 0``
is the same run without the flood, to compare.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from bench_loop import background_load  # tools/ is this script's directory

from hil.realtime.demo import demo_config, emulator_process
from hil.realtime.runner import execute
from hil.realtime.scheduling import percentiles_us

FLOODER = r"""
import sys, time, can
host, port, channel = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rate, ids = float(sys.argv[4]), [int(x, 16) for x in sys.argv[5].split(",")]
bus = can.Bus(interface="socketcand", host=host, port=port, channel=channel)
frames = [can.Message(arbitration_id=i, data=bytes(range(8)), is_extended_id=False) for i in ids]
print("READY", flush=True)
sent, t0 = 0, time.perf_counter()
try:
    while True:
        due = int((time.perf_counter() - t0) * rate)
        while sent < due:
            bus.send(frames[sent % len(frames)])
            sent += 1
        time.sleep(0.0005)
except KeyboardInterrupt:
    pass
finally:
    print(f"SENT {sent} {time.perf_counter() - t0:.3f}", flush=True)
    bus.shutdown()
"""

FOREIGN_IDS = {"hil": "022,032", "cia402": "202,182"}  # node 2: setpoint/Feedback; RPDO/TPDO


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _one(args: argparse.Namespace) -> None:
    cfg = demo_config().with_duration(args.duration)
    cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, protocol=args.protocol))
    sink = None
    if args.telemetry:  # the demo's default: Rerun recorded by a child process
        from hil.telemetry import RrdSink

        sink = RrdSink(Path(args.telemetry))
    with emulator_process(cfg, transport="socketcand") as emu:
        flood = None
        if args.rate > 0:
            flood = subprocess.Popen(
                [sys.executable, "-c", FLOODER, str(emu.options["host"]),
                 str(emu.options["port"]), emu.channel, repr(args.rate),
                 FOREIGN_IDS[args.protocol]],
                stdout=subprocess.PIPE, text=True)
            assert flood.stdout is not None
            if flood.stdout.readline().strip() != "READY":
                raise SystemExit("bench_flood: the flooder did not connect")
        bus = emu.open_bus()
        drive0 = _cpu_s(emu.process.pid)
        host0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        try:
            out = execute(cfg, bus, telemetry_sink=sink, recording_name="bench_flood",
                          history_periods=cfg.num_periods)
        finally:
            wall = time.perf_counter() - t0
            host1 = resource.getrusage(resource.RUSAGE_SELF)
            drive_cpu = _cpu_s(emu.process.pid) - drive0
            bus.shutdown()
            reached = ""
            if flood is not None:
                flood.send_signal(2)
                tail = flood.communicate(timeout=10)[0].split()
                sent, secs = int(tail[-2]), float(tail[-1])
                reached = f"{sent} foreign frames in {secs:.1f} s = {sent / secs:.0f}/s"
    drive = json.loads(emu.counters_line or "{}")
    res = out.result
    k = res.periods
    misses = int(np.count_nonzero(res.miss[:k]))
    lat = percentiles_us(res.reply_latency_s[:k])
    host_cpu = (host1.ru_utime - host0.ru_utime) + (host1.ru_stime - host0.ru_stime)
    emu_counts = drive.get("emulator", {})
    foreign_drive = emu_counts.get("foreign_frames",
                                   f"n/a (CiA 402: {drive.get('frames_rx')} frames in all)")
    print(f"  stop {res.stop_reason} ({res.message}); periods {k}, misses {misses} (by cause: "
          f"{out.misses_by_cause}), RMS error {res.summary().get('rms_error_counts')}")
    seen = {key: v for key, v in out.client_counters.items() if "foreign" in key or "other" in key}
    print(f"  flood: {reached or 'none'}; drive saw foreign {foreign_drive}; host counters "
          f"{seen}")
    print(f"  reply latency median {lat['median_us']:.0f} µs, p99 {lat['p99_us']:.0f} µs, "
          f"max {lat['max_us']:.0f} µs; CPU: host {100 * host_cpu / wall:.0f} %, drive process "
          f"{100 * drive_cpu / wall:.0f} % of a core; control thread "
          + (f"SCHED_FIFO {out.realtime_priority}" if out.realtime_priority else "normal")
          + "; "
          f"load average {os.getloadavg()[0]:.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=6800.0, help="foreign frames/s (0: none)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--protocol", choices=("hil", "cia402"), default="hil")
    p.add_argument("--load", type=int, default=0, metavar="K")
    p.add_argument("--telemetry", metavar="RRD", default=None,
                   help="record Rerun telemetry to this .rrd (as hil demo does); default: none")
    args = p.parse_args()
    if args.rate < 0 or args.runs < 1 or args.load < 0:
        p.error("--rate must be >= 0, --runs >= 1, --load >= 0")
    with background_load(args.load):
        print(f"bench_flood: protocol {args.protocol}, socketcand, {args.rate:g} foreign "
              f"frames/s, {args.duration:g} s per run, {args.load} CPU-bound processes beside, "
              f"load average {os.getloadavg()[0]:.2f}")
        for i in range(args.runs):
            print(f"run {i + 1}:")
            _one(args)


if __name__ == "__main__":
    main()
