"""Lockstep drive emulator: throughput with the full protocol, and Setpoint -> Feedback round trips.

1. Throughput: ``DriveClient`` + the in-process lockstep emulator (``LockstepHostBus`` on
   python-can's ``virtual`` bus, one thread), DMB1045 motor with friction and current lag, n = 3,
   a PD position law inline. Every period is the whole protocol: Setpoint encoded, CRC'd,
   sent, decoded and checked by the firmware, the motor advanced exactly, the Feedback encoded,
   sent, decoded and sequence-checked by the client. Reported as periods per second and as a
   multiple of real time (T = 2 ms).
2. Round trip per transport, the controller's view of one lockstep period: ``send(Setpoint i)``
   -> ``recv(Feedback i+1)``, which includes the drive's work for the period. The device side
   is the lockstep emulator (a thread on ``virtual``, a second process on ``slcan`` over a pty
   and on ``socketcand``), plugged into ``tools/bench_transport.py``'s harness (its
   ``open_transport`` and ``measure``, GC frozen while timing).

Usage::

    .venv/bin/python tools/bench_lockstep.py                     # both, 20,000 periods each
    .venv/bin/python tools/bench_lockstep.py --periods 50000 --skip-roundtrip
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import can

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from drivers.client import DriveClient  # noqa: E402
from drivers.protocol import Feedback, decode  # noqa: E402
from firmware_sim.__main__ import make_plant_factory  # noqa: E402
from firmware_sim.emulator import Emulator, LockstepHostBus  # noqa: E402
from firmware_sim.firmware import DriveFirmware  # noqa: E402

PERIOD_S = 0.002
N = 3
NODE = 1


def make_firmware(watchdog_periods: int = 50) -> DriveFirmware:
    """DMB1045 with friction and current lag, T = 2 ms, n = 3."""
    factory = make_plant_factory(preset="DMB1045")
    return DriveFirmware(NODE, factory(PERIOD_S, N), period_s=PERIOD_S, n=N,
                         torque_limit_nm=30.0, watchdog_periods=watchdog_periods,
                         plant_factory=factory)


def throughput(periods: int, *, zero_copy: bool = True) -> dict[str, float]:
    """Run ``periods`` lockstep periods with a PD law; return the figures.

    ``zero_copy=False`` sends every frame through ``VirtualBus.send`` (one ``deepcopy`` per
    frame) instead of the copy-free hand-over of :class:`LockstepHostBus`.
    """
    fw = make_firmware()
    channel = f"bench-lockstep-{os.getpid()}-{zero_copy}"
    emu = Emulator.on_virtual(channel, fw)
    bus = LockstepHostBus(can.Bus(interface="virtual", channel=channel), emu, zero_copy=zero_copy)
    client = DriveClient(bus, NODE)
    client.wait_heartbeat(timeout_s=5.0)
    client.configure(PERIOD_S, N, 30.0, 50, timeout_s=5.0)
    client.enable(timeout_s=5.0)
    fb = client.recv_feedback(timeout_s=5.0)
    kp, kd = 50.0, 3.0  # N·m/rad, N·m·s/rad (see tests/contract: d = 2 design)
    y_prev = client.position_rad or 0.0
    gc.collect()
    gc.freeze()
    gc.disable()
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    try:
        for i in range(periods):
            y = client.position_rad or 0.0
            target = 0.5 if (i // 500) % 2 else -0.5  # 1 s square wave, ±0.5 rad
            u = kp * (target - y) - kd * (y - y_prev) / PERIOD_S
            y_prev = y
            client.send_setpoint(fb.seq, (u, u, u))
            fb = client.recv_feedback(timeout_s=1.0)
    finally:
        wall_s = time.perf_counter() - t0
        cpu_s = time.process_time() - cpu0
        gc.enable()
        gc.unfreeze()
    client.torque_off()
    c = fw.counters
    bus.shutdown()
    emu.close()
    return {
        "periods": periods,
        "wall_s": wall_s,
        "periods_per_s": periods / wall_s,
        "x_real_time": periods * PERIOD_S / wall_s,
        "x_real_time_cpu": periods * PERIOD_S / cpu_s,
        "us_per_period": wall_s / periods * 1e6,
        "misses": c.misses,
        "applied": c.applied,
    }


# --------------------------------------------------------------------------- round trip
def lockstep_responder(bus: can.BusABC, stop: threading.Event) -> None:
    """Device side for ``bench_transport``: the lockstep emulator until ``stop``."""
    emu = Emulator(bus, make_firmware(watchdog_periods=255), pace="lockstep",
                   lockstep_timeout_s=1.0)
    emu.run(stop=stop)


class SetpointFeedbackProbe:
    """Controller side for ``bench_transport``: Setpoint answering Feedback i -> Feedback i+1."""

    def __init__(self) -> None:
        self.seq = 0

    def setup(self, bus: can.BusABC) -> None:
        """Find the drive, enable it, take the first Feedback."""
        client = DriveClient(bus, NODE)
        client.wait_heartbeat(timeout_s=10.0)
        client.enable(timeout_s=10.0)
        self.seq = client.recv_feedback(timeout_s=10.0).seq

    def request(self, i: int) -> can.Message:
        """Zero torque answering the last Feedback."""
        from drivers.protocol import encode_setpoint

        return encode_setpoint(NODE, self.seq, [0, 0, 0])

    def is_reply(self, i: int, msg: can.Message) -> bool:
        """The next Feedback of the node."""
        if msg.arbitration_id != (0x30 | NODE):
            return False
        fb = decode(msg)[1]
        if not isinstance(fb, Feedback) or fb.seq != (self.seq + 1) & 0xFF:
            return False
        self.seq = fb.seq
        return True


def roundtrip(count: int, transports: Sequence[str]) -> str:
    """Round-trip table through ``tools/bench_transport.py``'s harness."""
    sys.path.insert(0, str(REPO / "tools"))
    import bench_transport  # type: ignore[import-not-found]

    rows = []
    for transport in transports:
        with bench_transport.open_transport(
            transport, "tools.bench_lockstep:lockstep_responder"
        ) as bus:
            rows.append(bench_transport.measure(bus, SetpointFeedbackProbe(), count,
                                                transport=transport))
    return str(bench_transport.format_table(rows))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmarks and print the figures."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--periods", type=int, default=20_000, help="throughput periods")
    parser.add_argument("--count", type=int, default=20_000, help="round trips per transport")
    parser.add_argument("--transports", default="virtual,slcan,socketcand")
    parser.add_argument("--skip-roundtrip", action="store_true")
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args(argv)
    print(f"python-can {can.__version__}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    if not args.skip_throughput:
        print(f"lockstep throughput (DriveClient + emulator, virtual, DMB1045, PD, n={N}):")
        for zero_copy in (True, False):
            r = throughput(args.periods, zero_copy=zero_copy)
            mode = "zero-copy hand-over " if zero_copy else "VirtualBus.send copy"
            print(f"  {mode}: {r['periods']:.0f} periods in {r['wall_s']:.2f} s = "
                  f"{r['periods_per_s']:.0f} periods/s = {r['x_real_time']:.1f}x real time "
                  f"({r['us_per_period']:.1f} µs/period wall, "
                  f"{r['x_real_time_cpu']:.1f}x per CPU-second; misses {r['misses']:.0f})")
    if not args.skip_roundtrip:
        transports = [t.strip() for t in args.transports.split(",") if t.strip()]
        print("Setpoint i -> Feedback i+1 round trip through the lockstep emulator:")
        print(roundtrip(args.count, transports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
