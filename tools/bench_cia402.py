"""CiA 402 next to the hil protocol, in the same run: throughput, reply latency, bus load.

1. Lockstep throughput, both protocols on the same machine in the same run: DMB1045 with
   friction and current lag, T = 2 ms, n = 2, a PD position law inline (1 s square wave).
   hil: ``DriveClient`` + the lockstep emulator (``LockstepHostBus``); CiA 402:
   ``Cia402Client`` + the emulated drive on the lockstep link (canopen on both sides).
2. Cross-process reply latency in real time, the emulator in its own process on a pty (slcan)
   and on socketcand: hil = Feedback received -> Setpoint sent; CiA 402 = TPDO received (in
   canopen's notifier thread) -> first RPDO out (u_2 of the answer playing: the frame with the
   tightest deadline, T/n) and -> last RPDO of the period (u_1 of the new answer, sent
   (n-1)·T/n later by design, see drivers/CIA402.md). Median and p99 over the run.
3. Frames per period and bus load at 1 Mbit/s from the lockstep trace (classic CAN, 11-bit ids:
   47 + 8·DLC bits per frame without stuffing, plus the worst-case stuff bits).

Usage::

    .venv/bin/python tools/bench_cia402.py                  # 10,000 lockstep periods, 3 s real time
    .venv/bin/python tools/bench_cia402.py --periods 20000 --realtime-s 5 --transports pty
"""

from __future__ import annotations

import argparse
import gc
import os
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from drivers.bus import open_bus  # noqa: E402
from drivers.cia402.client import Cia402Client, open_client  # noqa: E402
from drivers.client import DriveClient  # noqa: E402
from drivers.errors import HilError  # noqa: E402
from firmware_sim.cia402 import Cia402Drive  # noqa: E402
from firmware_sim.cia402_lockstep import Cia402Lockstep  # noqa: E402
from firmware_sim.cli import make_plant_factory  # noqa: E402
from firmware_sim.emulator import Emulator, LockstepHostBus  # noqa: E402
from firmware_sim.firmware import DriveFirmware  # noqa: E402
from hil.realtime import busload  # noqa: E402
from hil.realtime.busload import classic_frame_bits  # noqa: E402

PERIOD_S = 0.002
N = 2
KP, KD = 50.0, 3.0  # N·m/rad, N·m·s/rad


def _pd(i: int, y: float, y_prev: float) -> float:
    target = 0.5 if (i // 500) % 2 else -0.5
    return KP * (target - y) - KD * (y - y_prev) / PERIOD_S


def _timed(periods: int, step: Callable[[int], None]) -> dict[str, float]:
    gc.collect()
    gc.freeze()
    gc.disable()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        for i in range(periods):
            step(i)
    finally:
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        gc.enable()
        gc.unfreeze()
    return {"periods": periods, "us_per_period": wall / periods * 1e6,
            "x_real_time": periods * PERIOD_S / wall, "x_real_time_cpu": periods * PERIOD_S / cpu}


def throughput_hil(periods: int) -> dict[str, float]:
    """hil protocol in lockstep (zero-copy LockstepHostBus)."""
    factory = make_plant_factory(preset="DMB1045")
    fw = DriveFirmware(1, factory(PERIOD_S, N), period_s=PERIOD_S, n=N, torque_limit_nm=30.0,
                       watchdog_periods=50, plant_factory=factory)
    channel = f"bench-cia402-hil-{os.getpid()}"
    emu = Emulator.on_virtual(channel, fw)
    bus = LockstepHostBus(can.Bus(interface="virtual", channel=channel), emu)
    client = DriveClient(bus, 1)
    client.wait_heartbeat(5.0)
    client.configure(PERIOD_S, N, 30.0, 50, timeout_s=5.0)
    client.enable(timeout_s=5.0)
    state = {"fb": client.recv_feedback(5.0), "y": client.position_rad or 0.0}

    def step(i: int) -> None:
        y = client.position_rad or 0.0
        u = _pd(i, y, state["y"])
        state["y"] = y
        client.send_setpoint(state["fb"].seq, (u, u))
        state["fb"] = client.recv_feedback(1.0)

    out = _timed(periods, step)
    out["misses"] = fw.counters.misses
    client.torque_off()
    bus.shutdown()
    emu.close()
    return out


def _cia402_link(listeners: Sequence[can.Listener] = ()) -> Cia402Lockstep:
    factory = make_plant_factory(preset="DMB1045")

    def make(clock: Any) -> Cia402Drive:
        return Cia402Drive(1, factory(PERIOD_S, N), clock=clock, period_s=PERIOD_S, n=N)

    return Cia402Lockstep(make, listeners=listeners)


def _run_cia402(client: Cia402Client, periods: int,
                per_period: Callable[[], None] | None = None,
                watchdog_periods: int = 50) -> dict[str, float]:
    client.prepare(PERIOD_S, N, 30.0, watchdog_periods)
    state = {"fb": client.recv_feedback(1.0), "y": client.position_rad or 0.0}

    def step(i: int) -> None:
        y = client.position_rad or 0.0
        u = _pd(i, y, state["y"])
        state["y"] = y
        client.send_setpoint(state["fb"].seq, (u, u))
        state["fb"] = client.recv_feedback(1.0)
        if per_period is not None:
            per_period()

    out = _timed(periods, step)
    out["held"] = client.counters.held_periods
    out["slips"] = client.counters.sync_slips
    out["drive_misses"] = client.counters.drive_misses
    client.torque_off()
    return out


def throughput_cia402(periods: int) -> dict[str, float]:
    """CiA 402 in lockstep (canopen host and drive on the lockstep link)."""
    link = _cia402_link()
    try:
        return _run_cia402(open_client(link, link.drive.node_id), periods)
    finally:
        link.close()


class _Count(can.Listener):
    def __init__(self) -> None:
        self.frames: Counter[tuple[int, int]] = Counter()
        self.on = False

    def on_message_received(self, msg: can.Message) -> None:
        if self.on:
            self.frames[(msg.arbitration_id, msg.dlc)] += 1


def bus_load(periods: int = 5000) -> tuple[list[str], float, float]:
    """CiA 402 frames per period by kind, and bus load at 1 Mbit/s (nominal, worst case)."""
    counter = _Count()
    link = _cia402_link([counter])
    try:
        client = open_client(link, link.drive.node_id)
        client.prepare(PERIOD_S, N, 30.0, 50)
        fb = client.recv_feedback(1.0)
        counter.on = True
        for _ in range(periods):
            client.send_setpoint(fb.seq, (0.0, 0.0))
            fb = client.recv_feedback(1.0)
        counter.on = False
    finally:
        link.close()
    names = {0x080: "SYNC", 0x201: "RPDO1", 0x181: "TPDO1", 0x281: "TPDO2",
             0x701: "drive heartbeat",
             0x77F: "host heartbeat"}
    rows, bits, stuffed = [], 0.0, 0.0
    for (cob, dlc), count in sorted(counter.frames.items()):
        per = count / periods
        b, s = classic_frame_bits(dlc)  # the one formula (hil.realtime.busload)
        bits += per * b
        stuffed += per * (b + s)
        rows.append(f"    0x{cob:03X} {names.get(cob, '?'):16s} DLC {dlc}: {per:6.3f} per period")
    seconds = PERIOD_S
    return rows, bits / seconds / 1e6, stuffed / seconds / 1e6


def hil_bus_load() -> tuple[float, float, float]:
    """hil protocol frames per period and load at 1 Mbit/s (hil.realtime.busload,
    drivers/PROTOCOL.md)."""
    b = busload.bus_load(1, "hil", N, PERIOD_S, 1_000_000)
    return float(b.frames_per_period), float(b.nominal_load), float(b.load)


# ----------------------------------------------------------------------------- real time
def _spawn(cmd: list[str]) -> tuple[subprocess.Popen[str], list[str]]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert proc.stdout is not None
    return proc, proc.stdout.readline().split()


def _open(endpoint: list[str]) -> can.BusABC:
    if endpoint[1] == "slcan":
        return open_bus("slcan", endpoint[2])
    return open_bus("socketcand", endpoint[4], host=endpoint[2], port=int(endpoint[3]))


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def _pct(x: list[float]) -> str:
    a = np.asarray(x) * 1e6
    return f"median {np.median(a):7.1f} µs, p99 {np.percentile(a, 99):7.1f} µs"


def realtime_cia402(transport: str, seconds: float) -> tuple[str, str, int, int]:
    """Real-time run against the CiA 402 emulator process; latency figures."""
    proc, ep = _spawn([sys.executable, "-m", "firmware_sim.cia402_emulator", "--transport",
                       transport, "--pace", "realtime", "--n", str(N)])
    bus = _open(ep)
    client = open_client(bus, 1)
    first: list[float] = []
    last: list[float] = []
    marks = {"rx": 0.0}

    def per_period() -> None:
        # the RPDOs sent during the last recv_feedback answered the TPDO before it
        if marks["rx"]:
            first.append(client.first_rpdo_tx_s - marks["rx"])
            last.append(client.last_rpdo_tx_s - marks["rx"])
        marks["rx"] = client.tpdo_rx_s

    out = {"held": 0.0, "drive_misses": 0.0, "slips": 0.0}
    try:
        out = _run_cia402(client, int(seconds / PERIOD_S), per_period, watchdog_periods=255)
    except HilError as err:
        print(f"    (CiA 402 run stopped after {len(first)} periods: {err})")
    finally:
        client.close()
        bus.shutdown()
        _stop(proc)
    held = int(out["held"]) + int(out["drive_misses"])
    return _pct(first[10:]), _pct(last[10:]), held, int(out["slips"])


def realtime_hil(transport: str, seconds: float) -> tuple[str, int]:
    """Real-time run against the hil emulator process: Feedback in -> Setpoint out."""
    proc, ep = _spawn([sys.executable, "-m", "firmware_sim", "--transport", transport,
                       "--pace", "realtime", "--n", str(N), "--watchdog-periods", "255"])
    bus = _open(ep)
    client = DriveClient(bus, 1)
    lat: list[float] = []
    try:
        client.wait_heartbeat(5.0)
        client.configure(PERIOD_S, N, 30.0, 255, timeout_s=2.0)
        client.enable(timeout_s=2.0)
        fb = client.recv_feedback(1.0)
        y_prev = client.position_rad or 0.0
        misses = 0
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            for i in range(int(seconds / PERIOD_S)):  # (a stall over 0.5 s faults the drive)
                t_rx = time.perf_counter()
                y = client.position_rad or 0.0
                u = _pd(i, y, y_prev)
                y_prev = y
                client.send_setpoint(fb.seq, (u, u))
                lat.append(time.perf_counter() - t_rx)
                fb = client.recv_feedback(1.0)
                misses += bool(fb.flags & 0x8)
                if i % 50 == 0:
                    client.send_heartbeat()
        except HilError as err:  # an overloaded machine: the drive's watchdog ends the run
            print(f"    (hil run stopped after {len(lat)} periods: {err})")
        gc.enable()
        gc.unfreeze()
        client.torque_off()
    finally:
        bus.shutdown()
        _stop(proc)
    return _pct(lat[10:]), misses


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmarks and print the figures."""
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--periods", type=int, default=10_000, help="lockstep periods per protocol")
    p.add_argument("--realtime-s", type=float, default=3.0, help="real-time run length, s")
    p.add_argument("--transports", default="pty,socketcand")
    p.add_argument("--skip-realtime", action="store_true")
    args = p.parse_args(argv)
    print(f"python-can {can.__version__}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f}; T = {PERIOD_S * 1e3:g} ms, n = {N}, DMB1045, PD law")
    print("lockstep throughput:")
    for name, fn in (("hil    ", throughput_hil), ("CiA 402", throughput_cia402)):
        r = fn(args.periods)
        print(f"  {name}: {r['us_per_period']:6.1f} µs/period = {r['x_real_time']:5.1f}x real "
              f"time ({r['x_real_time_cpu']:5.1f}x per CPU-second)")
    rows, load, worst = bus_load()
    frames, hload, hworst = hil_bus_load()
    print("frames per period and bus load at 1 Mbit/s:")
    print(f"  hil    : {frames:.2f} frames/period, {hload * 100:4.1f} % "
          f"({hworst * 100:4.1f} % with worst-case stuffing)")
    print(f"  CiA 402: {load * 100:4.1f} % ({worst * 100:4.1f} % with worst-case stuffing)")
    for row in rows:
        print(row)
    if not args.skip_realtime:
        print(f"cross-process real time, {args.realtime_s:g} s per run:")
        for transport in [t.strip() for t in args.transports.split(",") if t.strip()]:
            lat, misses = realtime_hil(transport, args.realtime_s)
            print(f"  hil     {transport:10s} Feedback in -> Setpoint out: {lat}; misses {misses}")
            first, last, held, slips = realtime_cia402(transport, args.realtime_s)
            print(f"  CiA 402 {transport:10s} TPDO in -> first RPDO out: {first}")
            print(f"  CiA 402 {transport:10s} TPDO in -> last RPDO out:  {last}; "
                  f"held/missed latches {held}, SYNC schedule slips {slips}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
