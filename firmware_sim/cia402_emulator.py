"""The emulated CiA 402 drive on a real bus, in its own process (``hil emulate --protocol cia402``).

Examples::

    python -m firmware_sim.cia402_emulator --transport pty          # slcan adapter on a pty
    python -m firmware_sim.cia402_emulator --transport socketcand   # TCP hub on 127.0.0.1
    python -m firmware_sim.cia402_emulator --transport socketcan -c vcan0

The first stdout line names the endpoint, as ``python -m firmware_sim`` does
(``ENDPOINT slcan /dev/pts/7``, ``ENDPOINT socketcand 127.0.0.1 40123 vcan0``); SIGINT/SIGTERM
or ``--duration`` (wall seconds) stop it: torque off, then ``COUNTERS {json}`` and exit 0.

One thread, no notifier: the loop reads the bus with a timeout that ends at the next timer (the
heartbeat producer canopen starts, the drive's watchdog deadlines), hands each frame to the
drive's ``canopen.Network.notify`` and fires what is due. The host is the SYNC producer, so
both paces are the host's: ``--pace realtime`` checks SYNC loss on the wall clock
(``watchdog cycles × 0x1006``); ``--pace lockstep`` expects SYNCs as fast as the host sends them
and only faults on SYNC loss after ``--lockstep-timeout-s`` of wall time without one (physics is
per SYNC in both, so a lockstep run is deterministic).
"""

from __future__ import annotations

import argparse
import gc
import heapq
import itertools
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import can

from drivers.errors import HilError, ParameterError
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.cia402_timers import TimedNetwork, TimerHeap, earliest
from firmware_sim.cli import (
    drive_loop_first,
    float_list,
    make_plant_factory,
    open_endpoints,
)
from firmware_sim.emulator import realtime_thread
from firmware_sim.faults import FaultConfig, FaultInjector

__all__ = ["DriveProcess", "add_arguments", "main", "run"]

EXIT_OK, EXIT_FAULT, EXIT_CONFIG = 0, 1, 2


class DriveProcess:
    """Run a :class:`Cia402Drive` on ``bus`` in the calling thread (see the module docstring).

    Parameters
    ----------
    bus : can.BusABC
        The drive's side of the bus.
    make_drive : callable
        ``make_drive(clock) -> Cia402Drive``.
    pace : {"realtime", "lockstep"}
    lockstep_timeout_s : float
        Lockstep: wall time without SYNC before the SYNC-loss watchdog may act.
    clock : callable
        Wall clock, s.
    plant_clock : {"drive", "sync"}
        Real-time pace: the motor runs on the drive's own clock (default: a host that stalls
        does not pause it, as a real motor's) or on SYNC time (each SYNC advances it by
        0x1006 however late: figures without the host's and the emulator's own lateness).
        Lockstep pace is always SYNC time.
    realtime_priority : int or None
        Real-time pace: SCHED_FIFO priority of the loop thread when permitted (None: normal).
    """

    def __init__(self, bus: can.BusABC, make_drive: Callable[[Callable[[], float]], Cia402Drive],
                 *, pace: str = "realtime", lockstep_timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.perf_counter,
                 plant_clock: str = "drive", realtime_priority: int | None = None) -> None:
        if pace not in ("realtime", "lockstep"):
            raise ParameterError(f"pace must be 'realtime' or 'lockstep', got {pace!r}")
        if plant_clock not in ("drive", "sync"):
            raise ParameterError(f"plant_clock must be 'drive' or 'sync', got {plant_clock!r}")
        self.bus = bus
        self.clock = clock
        self.pace = pace
        self.realtime_priority = realtime_priority
        self.granted_priority = 0
        """SCHED_FIFO priority the loop got (0: normal scheduling)."""
        self.lockstep_timeout_s = lockstep_timeout_s
        self._timers = TimerHeap(clock)
        self._delayed: list[tuple[float, int, can.Message, bool]] = []  # (t, tie, frame, rx)
        self._tie = itertools.count()
        self._last = {True: 0.0, False: 0.0}
        self.faults: FaultInjector | None = None
        self.network = TimedNetwork(_FaultyBus(bus, self), self._timers)
        self.drive = make_drive(clock)
        if isinstance(self.drive.faults, FaultInjector) and self.drive.faults.config.active:
            self.faults = self.drive.faults
        if pace == "lockstep":
            self.drive.sync_loss_floor_s = lockstep_timeout_s
        else:  # a real drive's motor does not wait for a late SYNC (drivers/CIA402.md)
            self.drive.own_clock = plant_clock == "drive"
        self.frames_rx = 0
        self.tx_errors = 0
        self.delayed_frames = 0
        # The acceptance filter of a CAN controller: the COB-IDs the drive listens to (NMT,
        # SYNC, its SDO and RPDO, the host heartbeat it consumes), kept up to date as they
        # change; the socketcand hub refuses other nodes' frames before it builds them.
        self.network.on_subscriptions = self._set_filters
        self.drive.attach(self.network)
        self._set_filters()

    def _set_filters(self) -> None:
        ids = sorted(self.network.subscribers)
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])

    def _filtered(self, msg: can.Message, rx: bool) -> list[can.Message]:
        """Fault injection: the frames to hand over now; delayed ones go to the heap (FIFO
        per direction, as on one CAN bus)."""
        faults = self.faults
        if faults is None:
            return [msg]
        now = self.clock()
        out = []
        for t, frame in (faults.filter_rx(msg, now) if rx else faults.filter_tx(msg, now)):
            if t <= now and not self._delayed:
                out.append(frame)
            else:
                t = max(t, self._last[rx])
                self._last[rx] = t
                heapq.heappush(self._delayed, (t, next(self._tie), frame, rx))
                self.delayed_frames += 1
        return out

    def _release(self, now: float) -> None:
        delayed = self._delayed
        while delayed and delayed[0][0] <= now:
            _, _, frame, rx = heapq.heappop(delayed)
            if rx:
                self._notify(frame)
            else:
                self.send_now(frame)

    def send_now(self, frame: can.Message) -> None:
        """Write a frame; a bus that refuses it (a host not reading) costs the frame only."""
        try:
            self.bus.send(frame)
        except (can.CanError, OSError):
            self.tx_errors += 1

    def _notify(self, msg: can.Message) -> None:
        if not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _next_event(self) -> float | None:
        delayed = self._delayed[0][0] if self._delayed else None
        return earliest(self._timers.next_due(), delayed, self.drive.next_deadline())

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Serve until ``stop`` is set or ``duration_s`` wall seconds passed; torque off after.

        Real-time pace: under SCHED_FIFO ``realtime_priority`` when permitted. On its own
        clock the motor plays every period the drive finds a SYNC late, and this process
        finding it late is what counts: at normal priority on a loaded machine its own
        wake-ups were late by whole periods (held-torque periods the host never caused, the
        CiA 402 instability of issue 16 item 4, drivers/CIA402.md).
        """
        prio = self.realtime_priority if self.pace == "realtime" else None
        with realtime_thread(prio) as granted:
            self.granted_priority = granted
            self._serve(stop, duration_s)

    def _serve(self, stop: threading.Event, duration_s: float | None) -> None:
        clock, bus, drive = self.clock, self.bus, self.drive
        end = None if duration_s is None else clock() + duration_s
        try:
            while not stop.is_set() and (end is None or clock() < end):
                now = clock()
                nxt = self._next_event()
                timeout = 0.05 if nxt is None else min(max(nxt - now, 0.0), 0.05)
                msg = bus.recv(timeout)
                if msg is not None:
                    self.frames_rx += 1
                    for frame in self._filtered(msg, rx=True):
                        self._notify(frame)
                now = clock()
                self._release(now)
                self._timers.fire_due(now)
                drive.tick(now)
        finally:
            drive.power_down()
            self._timers.stop_all()

    def report(self) -> dict[str, Any]:
        """The drive's counters and state."""
        d = self.drive
        return {"drive": d.counters.as_dict(), "state": int(d.state),
                "fault_code": int(d.fault_code), "nmt": d.nmt_state,
                "encoder_counts": int(d.plant.encoder_counts()), "frames_rx": self.frames_rx,
                "tx_errors": self.tx_errors, "delayed_frames": self.delayed_frames,
                "realtime_priority": self.granted_priority,
                "faults": self.faults.counters.as_dict() if self.faults is not None else {}}


class _FaultyBus(can.BusABC):
    """The drive's sends through the fault injection (drop, duplicate, latency, bus-off)."""

    def __init__(self, inner: can.BusABC, owner: DriveProcess) -> None:
        self.inner, self.owner = inner, owner
        self.channel_info = getattr(inner, "channel_info", "?")
        super().__init__(channel="faulty")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        for frame in self.owner._filtered(msg, rx=False):
            self.owner.send_now(frame)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options (names and meanings as ``python -m firmware_sim``'s, where they exist)."""
    p.add_argument("--transport", "-i", default="pty",
                   help="pty, socketcand, virtual or a python-can interface (default pty)")
    p.add_argument("--channel", "-c", default=None)
    p.add_argument("--bitrate", "-b", type=int, default=None)
    p.add_argument("--port", type=int, default=0, help="socketcand TCP port (default: free)")
    p.add_argument("--node", type=int, default=1, help="CANopen node id, 1..127 (default 1)")
    p.add_argument("--monitor", action="store_true",
                   help="copy every frame to a socketcand watch point on 127.0.0.1 (MONITOR line)")
    p.add_argument("--monitor-port", type=int, default=0, metavar="PORT")
    p.add_argument("--pace", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: SYNC loss judged on the wall clock; lockstep: the host "
                        "sends SYNCs as fast as it likes (default realtime)")
    p.add_argument("--lockstep-timeout-s", type=float, default=1.0, metavar="S")
    p.add_argument("--rt-priority", type=int, default=20, metavar="PRIO",
                   help="realtime: run the drive's loop thread under SCHED_FIFO at this "
                        "priority when the system allows it (0: normal scheduling; default 20, "
                        "as python -m firmware_sim); the socketcand hub's thread one below")
    p.add_argument("--plant-clock", choices=("drive", "sync"), default="drive",
                   help="realtime pace: the motor runs on the drive's clock (default: a host "
                        "that stalls does not pause it) or on SYNC time (figures without the "
                        "host's and the emulator's lateness; drivers/CIA402.md)")
    p.add_argument("--period-s", type=float, default=0.002,
                   help="period T the plant is built for (the host configures it), s")
    p.add_argument("--n", type=int, default=2, help="setpoints per period the plant is built for")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="wall seconds")
    p.add_argument("--preset", default="DMB1045")
    p.add_argument("--no-friction", action="store_true")
    p.add_argument("--no-current-lag", action="store_true")
    p.add_argument("--current-lag-s", type=float, default=None, metavar="S",
                   help="the preset's current-loop lag time constant, s")
    p.add_argument("--encoder-noise-counts", type=float, default=0.0, metavar="SIGMA",
                   help="encoder noise, sigma in counts, seeded by --seed (restarts at "
                        "OPERATION ENABLED, as on our protocol's drive)")
    p.add_argument("--tf-num", type=float_list, default=None)
    p.add_argument("--tf-den", type=float_list, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fault-at-s", type=float, default=None, metavar="S",
                   help="plant time at which the drive faults (EMCY 0xFF00)")
    p.add_argument("--glitch-rate", type=float, default=0.0)
    p.add_argument("--glitch-counts", type=int, default=1000)
    p.add_argument("--drop-rx", type=float, default=0.0, metavar="P",
                   help="drop probability of host -> drive frames (a lost SYNC shifts the "
                        "TPDO: see drivers/CIA402.md)")
    p.add_argument("--drop-tx", type=float, default=0.0, metavar="P")
    p.add_argument("--latency-s", type=float, default=0.0, metavar="S")
    p.add_argument("--jitter-s", type=float, default=0.0, metavar="S")
    p.add_argument("--duplicate-rate", type=float, default=0.0, metavar="P")


def run(args: argparse.Namespace) -> int:
    """Run from parsed options (ours, or ``hil emulate``'s superset); returns the exit code."""
    if not 1 <= args.node <= 127:
        print(f"cia402_emulator: error: --node must be 1..127, got {args.node}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        factory = make_plant_factory(preset=args.preset, friction=not args.no_friction,
                                     current_lag=not args.no_current_lag, tf_num=args.tf_num,
                                     tf_den=args.tf_den, seed=args.seed,
                                     current_lag_s=getattr(args, "current_lag_s", None),
                                     encoder_noise_counts=getattr(
                                         args, "encoder_noise_counts", 0.0) or 0.0)
        plant = factory(args.period_s, args.n)
        drop = getattr(args, "drop_rate", 0.0) or 0.0  # hil emulate's --drop-rate
        faults = FaultInjector(FaultConfig(
            seed=args.seed, fault_at_s=args.fault_at_s, glitch_rate=args.glitch_rate,
            glitch_counts=args.glitch_counts,
            drop_rx=args.drop_rx if args.drop_rx is not None else drop,
            drop_tx=args.drop_tx if args.drop_tx is not None else drop,
            latency_s=args.latency_s, jitter_s=args.jitter_s,
            duplicate_rate=args.duplicate_rate,
            bus_off=tuple(getattr(args, "bus_off", ()) or ())))
    except (ValueError, HilError) as err:
        print(f"cia402_emulator: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    opened = open_endpoints(args, "cia402_emulator")
    if opened is None:
        return EXIT_FAULT
    bus, endpoint, monitor, extra = opened

    def make(clock: Callable[[], float]) -> Cia402Drive:
        return Cia402Drive(args.node, plant, clock=clock, plant_factory=factory,
                           period_s=args.period_s, n=args.n, faults=faults)

    proc = DriveProcess(bus, make, pace=args.pace, lockstep_timeout_s=args.lockstep_timeout_s,
                        plant_clock=getattr(args, "plant_clock", "drive"),
                        realtime_priority=getattr(args, "rt_priority", 20) or None)
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    print(f"ENDPOINT {endpoint.text()}", flush=True)
    if monitor is not None:
        print(f"MONITOR {monitor.text()}", flush=True)
    gc.collect()
    gc.freeze()
    gc.disable()
    code = EXIT_OK
    try:
        with drive_loop_first():
            proc.run(stop, args.duration)
    except (OSError, can.CanError, HilError) as err:
        print(f"cia402_emulator: error: {err}", file=sys.stderr)
        code = EXIT_FAULT
    finally:
        gc.enable()
        gc.unfreeze()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        report = proc.report()
        try:
            proc.network.bus.shutdown()  # type: ignore[union-attr]  # the fault-injection wrapper
            bus.shutdown()
        finally:
            for obj in extra:
                obj.close()
        print(f"COUNTERS {json.dumps(report, sort_keys=True)}", flush=True)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run; returns the exit code (2: bad options)."""
    parser = argparse.ArgumentParser(prog="python -m firmware_sim.cia402_emulator",
                                     description=(__doc__ or "").splitlines()[0])
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_CONFIG
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
