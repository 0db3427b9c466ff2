"""N axes in lockstep over the full protocol (issue 19): periods per second and real-time factor.

Every period of every axis is the whole protocol, as in ``tools/bench_lockstep.py`` for one:
the time master's GroupSync, each drive firmware's boundary (its motor advanced exactly, the
Feedback encoded with its CRC), each host ``DriveClient`` decoding and sequence-checking it,
each axis' law stepped by its ``Controller``, each Setpoint encoded, sent and checked by its
drive (``firmware_sim/group.py`` + ``hil/multiaxis/loop.py``). The axes are the demo's
(``hil/data/demo.toml``: DMB1045 with friction, current lag and one count of encoder noise,
T = 2 ms, n = 2) on nodes 1..N, with the demo's robust adaptive law or a PID (``--law pid``,
the protocol's and the emulator's own cost with a cheap law). Only the periods are timed (not
the bring-up), with the garbage collector frozen; the figures are wall clock and this thread's
CPU time (the CPU figure is what the machine's load does not take away), with the load
average at the end.

``--realtime``: the same axes (or ``--arm``, examples/arm/arm_pid.toml) in real time against
the group emulator process behind its socketcand hub on 127.0.0.1
(``hil/multiaxis/realtime.py``), T = 2 ms, telemetry on (an .rrd in a temporary directory,
recorded by its child process): per axis the drive's host-late misses per 10,000 periods (its
MissReports: the setpoint came after the window, the host's fault; the emulator's own stalls
and the transport's are apart), the compute per period (every law of the group, median and
p99.9) and the reply latency (the period's last Feedback in -> its last Setpoint out, p99.9),
with the load average before and after each run (the machine is shared: the figures are
this machine's at that load).

Usage::

    .venv/bin/python tools/bench_multiaxis.py                    # 8 axes, both laws, 4 s each
    .venv/bin/python tools/bench_multiaxis.py --axes 4 --law pid --duration-s 10
    .venv/bin/python tools/bench_multiaxis.py --realtime --arm --duration-s 20
    .venv/bin/python tools/bench_multiaxis.py --realtime --axes 4 --law demo --duration-s 20
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hil.multiaxis.config import MultiAxisConfig, parse_multi_config  # noqa: E402
from hil.multiaxis.loop import run_lockstep_file  # noqa: E402
from hil.realtime.scheduling import gc_frozen  # noqa: E402

DEMO = REPO / "hil" / "data" / "demo.toml"


def group_config(axes: int, law: str, duration_s: float) -> MultiAxisConfig:
    """The demo's sections shared by ``axes`` axes on nodes 1..axes."""
    doc: dict[str, Any] = tomllib.loads(DEMO.read_text())
    doc["sim"]["duration_s"] = duration_s
    doc["sim"]["metric_start_s"] = min(doc["sim"]["metric_start_s"], duration_s / 2)
    del doc["bus"]["node_id"]
    doc["telemetry"].pop("rrd", None)
    if law == "pid":
        doc["control"]["law"] = "pid"
        doc["control"].pop("mracs", None)
    doc["axis"] = [{"name": f"x{k + 1}", "node_id": k + 1} for k in range(axes)]
    return parse_multi_config(doc, source=f"bench: {axes} axes, {law}")


def measure(axes: int, law: str, duration_s: float) -> dict[str, float]:
    """One lockstep group run; its figures."""
    cfg = group_config(axes, law, duration_s)
    with gc_frozen():
        res, _ = run_lockstep_file(cfg)
    if not res.ok:
        raise SystemExit(f"bench run failed: {res.message}")
    simulated_s = res.periods * cfg.period_s
    return {
        "axes": axes,
        "periods": res.periods,
        "wall_s": res.wall_time_s,
        "cpu_s": res.cpu_time_s,
        "realtime_wall": simulated_s / res.wall_time_s,
        "realtime_cpu": simulated_s / res.cpu_time_s,
        "us_per_axis_period_cpu": res.cpu_time_s / (res.periods * axes) * 1e6,
    }


def measure_realtime(cfg: MultiAxisConfig) -> dict[str, Any]:
    """One real-time group run against the emulator process, telemetry on; its figures."""
    import json
    import tempfile

    from hil.multiaxis.realtime import (
        check_group_bus_load,
        group_emulator_process,
        open_group_recorder,
        run_realtime,
    )
    from hil.telemetry import make_sink

    check_group_bus_load(cfg)
    before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        sink = make_sink(str(Path(tmp) / "bench.rrd"))
        recorder = open_group_recorder(sink, cfg, "bench_multiaxis --realtime")
        try:
            with group_emulator_process(
                    cfg, extra_args=("--slip-after-s", repr(2 * cfg.period_s))) as emu:
                bus = emu.open_bus()
                try:
                    res = run_realtime(cfg, bus, telemetry=recorder)
                finally:
                    bus.shutdown()
        finally:
            stats = recorder.close()
    if not res.ok:
        raise SystemExit(f"bench run failed: {res.message}")
    emulator = json.loads(emu.counters_line or "{}").get("emulator", {})
    return {
        "periods": res.periods,
        "axes": [(a.name, a.misses_by_cause or {}, a.stats.lost_periods, a.late_feedback)
                 for a in res.axes],
        "compute": res.compute.percentiles_us(),
        "reply": res.reply_latency.percentiles_us(),
        "rows": int(stats.rows_written),
        "emulator": emulator,
        "load_before": before,
        "load_after": os.getloadavg()[0],
        "priority": res.extra.get("realtime_priority"),
    }


def print_realtime(label: str, m: dict[str, Any]) -> None:
    per = 1e4 / m["periods"]
    c, r, e = m["compute"], m["reply"], m["emulator"]
    print(f"{label}: {m['periods']} periods, telemetry {m['rows']} rows; load average "
          f"{m['load_before']:.1f} before, {m['load_after']:.1f} after; host thread "
          f"SCHED_FIFO {m['priority']}")
    for name, causes, lost, late in m["axes"]:
        print(f"  axis {name}: host-late misses {causes.get('host_late', 0) * per:.1f} per "
              f"10,000 periods (emulator stall {causes.get('emulator_stall', 0) * per:.1f}, "
              f"transport {causes.get('transport', 0) * per:.1f}); lost Feedbacks {lost}, "
              f"late {late}")
    print(f"  compute per period (every law): median {c['median_us']:.1f} us, p99.9 "
          f"{c['p999_us']:.1f} us; reply latency median {r['median_us']:.0f} us, p99.9 "
          f"{r['p999_us']:.0f} us, max {r['max_us']:.0f} us")
    print(f"  emulator: {e.get('late_wakeups', 0)} late wake-ups, {e.get('slips', 0)} slips "
          f"({e.get('slipped_s', 0.0) * 1e3:.0f} ms cut out), SCHED_FIFO "
          f"{e.get('realtime_priority', 0)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--axes", type=int, default=8)
    p.add_argument("--law", choices=("demo", "pid", "both"), default="both")
    p.add_argument("--duration-s", type=float, default=4.0)
    p.add_argument("--realtime", action="store_true",
                   help="in real time against the group emulator process (module docstring)")
    p.add_argument("--arm", action="store_true", help="--realtime: the arm (arm_pid.toml)")
    args = p.parse_args(argv)
    if args.realtime:
        if args.arm:
            from hil.multiaxis.config import load_any_config

            arm = load_any_config(REPO / "examples" / "arm" / "arm_pid.toml")
            assert isinstance(arm, MultiAxisConfig)
            runs = [("arm (2 joints, PID)", arm.with_duration(args.duration_s))]
        else:
            laws = ("demo", "pid") if args.law == "both" else (args.law,)
            runs = [(f"{args.axes} independent axes, law {law}",
                     group_config(args.axes, law, args.duration_s)) for law in laws]
        print(f"real time over socketcand on 127.0.0.1, T = 2 ms, n = 2, "
              f"{args.duration_s:g} s per run, {os.cpu_count()} CPUs")
        for label, cfg in runs:
            print_realtime(label, measure_realtime(cfg))
        return 0
    laws = ("demo", "pid") if args.law == "both" else (args.law,)
    print(f"{args.axes} axes in lockstep, T = 2 ms, n = 2, {args.duration_s:g} s simulated")
    for law in laws:
        m = measure(args.axes, law, args.duration_s)
        print(f"  law {law:4s}: {m['periods'] / m['wall_s']:8.0f} periods/s, "
              f"{m['realtime_wall']:5.1f}x real time (wall), {m['realtime_cpu']:5.1f}x (CPU), "
              f"{m['us_per_axis_period_cpu']:5.1f} us CPU per axis-period")
    load1, load5, _ = os.getloadavg()
    print(f"load average {load1:.2f} (1 min), {load5:.2f} (5 min) on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
