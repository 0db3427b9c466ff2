"""The drive emulator's command line (``python -m firmware_sim``, ``hil emulate``).

Examples::

    python -m firmware_sim --transport pty --pace realtime          # an slcan adapter on a pty
    python -m firmware_sim --transport socketcand --pace realtime   # socketcand on 127.0.0.1
    python -m firmware_sim --transport socketcan -c vcan0           # any python-can interface

The first line on stdout names the endpoint to connect to, machine-readable, then flushed::

    ENDPOINT slcan /dev/pts/7
    ENDPOINT socketcand 127.0.0.1 40123 vcan0
    ENDPOINT socketcan vcan0

(``ENDPOINT <python-can interface> <channel...>``). With ``--monitor`` the second line names a
socketcand watch point on 127.0.0.1 that sees every frame of the drive's link (both
directions; watchers cannot inject), so python-can's tools can watch a pty run::

    MONITOR socketcand 127.0.0.1 40124 vcan0
    python -m can.logger -i socketcand -c vcan0 --bus-kwargs host=127.0.0.1 port=40124

SIGINT/SIGTERM (or ``--duration`` of control time) stop it: torque off, a final Status frame
(the pty endpoint waits, bounded, until the host has read it before closing), then one line
``COUNTERS {json}`` with the firmware, emulator and fault-injection counters, and exit code 0.
Exit code 2: bad options. ``hil emulate`` is the same command.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import math
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import can

from drivers.errors import HilError, ParameterError
from firmware_sim.emulator import Emulator
from firmware_sim.faults import FaultConfig, FaultInjector
from firmware_sim.firmware import DriveFirmware, EncoderPlant, OutputEncoder, PlantFactory
from firmware_sim.motor import PRESETS as MOTOR_PRESETS

__all__ = [
    "Endpoint", "add_arguments", "firmware_from_args", "float_list", "main",
    "make_plant_factory", "open_endpoints", "parse_endpoint", "run",
]

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_CONFIG = 2

PRESETS = tuple(MOTOR_PRESETS)  # the motor presets' names (firmware_sim.motor.PRESETS)


_SPLIT = re.compile(r"[\s,]+")


def float_list(text: str) -> list[float]:
    """``"1 0 0"``, ``"1,0,0"`` or ``"1, 0, 0"`` -> floats (argparse ``type=``).

    Spaces and commas both separate numbers, as in ``hil design --num``.
    """
    parts = [p for p in _SPLIT.split(text.strip()) if p]
    if not parts:
        raise argparse.ArgumentTypeError("empty list of numbers")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"cannot parse {text!r} as numbers separated by spaces or commas") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"numbers must be finite, got {text!r}")
    return values


def _interval(text: str) -> tuple[float, float]:
    try:
        start, end = (float(v) for v in text.split(":"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected START_S:END_S, got {text!r}") from err
    if not end > start:
        raise argparse.ArgumentTypeError(f"empty interval {text!r}")
    return start, end


@dataclass(frozen=True)
class Endpoint:
    """A bus address printed by the emulator: ``ENDPOINT ...`` or ``MONITOR ...``.

    ``interface`` and ``channel`` are python-can's; ``options`` the keyword arguments python-can
    needs to open it (``sleep_after_open=0`` for an slcan pty, ``host``/``port`` for socketcand).
    """

    interface: str
    channel: str
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def host(self) -> str | None:
        """The socketcand host, else None."""
        host = self.options.get("host")
        return None if host is None else str(host)

    @property
    def port(self) -> int | None:
        """The socketcand TCP port, else None."""
        port = self.options.get("port")
        return None if port is None else int(port)

    def text(self) -> str:
        """The ``<interface> <channel...>`` part of the line (the inverse of parsing)."""
        if self.interface == "socketcand":
            return f"socketcand {self.host} {self.port} {self.channel}"
        return f"{self.interface} {self.channel}"


def parse_endpoint(line: str, keyword: str = "ENDPOINT") -> Endpoint:
    """Parse one ``ENDPOINT``/``MONITOR`` line of the emulator's stdout.

    Forms: ``ENDPOINT slcan /dev/pts/7``, ``ENDPOINT socketcand 127.0.0.1 40123 vcan0``,
    ``ENDPOINT <interface> <channel>`` (virtual, socketcan, ...), and ``MONITOR socketcand
    HOST PORT CHANNEL`` with ``keyword="MONITOR"``.

    Raises
    ------
    ValueError
        The line is not of that form.
    """
    parts = line.split()
    if len(parts) < 3 or parts[0] != keyword:
        raise ValueError(f"not an {keyword} line: {line.strip()!r}")
    interface = parts[1]
    if interface == "socketcand":
        if len(parts) != 5 or not parts[3].isdigit():
            raise ValueError(f"expected '{keyword} socketcand HOST PORT CHANNEL', got {line!r}")
        return Endpoint("socketcand", parts[4], {"host": parts[2], "port": int(parts[3])})
    channel = " ".join(parts[2:])
    if interface == "slcan":
        return Endpoint("slcan", channel, {"sleep_after_open": 0})
    return Endpoint(interface, channel)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the emulator's options to ``parser`` (shared by ``hil emulate``)."""
    bus = parser.add_argument_group("bus")
    bus.add_argument("--transport", "-i", default="pty", metavar="KIND",
                     help="pty (slcan adapter on a pseudo-terminal), socketcand (TCP hub on "
                          "127.0.0.1), virtual, or any python-can interface name (default: pty)")
    bus.add_argument("--channel", "-c", default=None,
                     help="channel for virtual / python-can interfaces; socketcand bus name "
                          "(default vcan0)")
    bus.add_argument("--bitrate", "-b", type=int, default=None, metavar="BIT_S",
                     help="bit rate, bit/s (default: the interface's)")
    bus.add_argument("--port", type=int, default=0,
                     help="socketcand TCP port on 127.0.0.1 (default: any free port)")
    bus.add_argument("--node", type=int, default=1, help="drive node id, 0..15 (default 1)")
    bus.add_argument("--monitor", action="store_true",
                     help="also copy every frame of the link to a socketcand watch point on "
                          "127.0.0.1 (printed as 'MONITOR socketcand 127.0.0.1 PORT vcan0' "
                          "after the ENDPOINT line), for python -m can.logger / can.viewer")
    bus.add_argument("--monitor-port", type=int, default=0, metavar="PORT",
                     help="TCP port of the --monitor watch point (default: any free port)")

    drive = parser.add_argument_group("drive")
    drive.add_argument("--pace", choices=("realtime", "lockstep"), default="realtime",
                       help="realtime: boundaries on the wall clock every T; lockstep: a "
                            "period ends when its setpoint arrives (default: realtime)")
    drive.add_argument("--period-s", type=float, default=0.002, metavar="S",
                       help="control period T, s (default 0.002)")
    drive.add_argument("--n", type=int, default=3,
                       help="sub-period torque setpoints per period, 1..14 (default 3)")
    drive.add_argument("--torque-limit-nm", type=float, default=30.0, metavar="NM",
                       help="torque the drive clamps every setpoint to, N·m (default 30)")
    drive.add_argument("--watchdog-periods", type=int, default=5, metavar="PERIODS",
                       help="consecutive missed setpoints, in periods, after which the "
                            "enabled drive faults and removes torque, 1..255 (default 5)")
    drive.add_argument("--host-heartbeat-timeout-s", type=float, default=None, metavar="S",
                       help="fault HOST_HEARTBEAT_LOST when an enabled drive hears no host "
                            "heartbeat for this long, s (default: off)")
    drive.add_argument("--encoder-jump-limit-counts", type=int, default=None, metavar="COUNTS",
                       help="fault ENCODER when two consecutive latched encoder counts differ "
                            "by more than this many counts (default: off)")
    drive.add_argument("--duration", type=float, default=None, metavar="S",
                       help="stop after this much control time, s (default: until a signal)")
    drive.add_argument("--lockstep-timeout-s", type=float, default=1.0, metavar="S",
                       help="lockstep: wall-clock wait for an expected setpoint before the "
                            "period ends as a miss, s (default 1)")
    drive.add_argument("--idle-period-s", type=float, default=None, metavar="S",
                       help="lockstep: wall-clock length of a period in which no setpoint is "
                            "expected, s (default: the control period)")
    drive.add_argument("--guard-s", type=float, default=None, metavar="S",
                       help="realtime: the setpoint window closes this long before the "
                            "boundary, s (default: T/10)")
    drive.add_argument("--slip-after-s", type=float, default=None, metavar="S",
                       help="realtime: if the emulator itself stalls longer than this, s, "
                            "shift its schedule instead of bursting overdue periods "
                            "(default: strict)")
    drive.add_argument("--rt-priority", type=int, default=20, metavar="PRIO",
                       help="realtime: run the drive's loop thread under SCHED_FIFO at this "
                            "priority when the system allows it, as a drive's firmware runs "
                            "its control loop first (0: normal scheduling; default 20)")
    drive.add_argument("--no-gc-freeze", action="store_true",
                       help="keep Python's cyclic garbage collector running during the run")

    plant = parser.add_argument_group("plant")
    plant.add_argument("--preset", choices=PRESETS, default="DMB1045",
                       help="motor model (default DMB1045: J = 23e-3 kg·m², 655,360 counts/rev)")
    plant.add_argument("--no-friction", action="store_true",
                       help="switch the preset's Coulomb, stiction and viscous friction off")
    plant.add_argument("--no-current-lag", action="store_true",
                       help="switch the preset's current-loop lag off (torque acts at once)")
    plant.add_argument("--current-lag-s", type=float, default=None, metavar="S",
                       help="the preset's current-loop lag time constant T_c, s (default: the "
                            "preset's, 0.25 ms for the DMB1045)")
    plant.add_argument("--encoder-noise-counts", type=float, default=0.0, metavar="SIGMA",
                       help="Gaussian encoder noise, standard deviation in counts, rounded to "
                            "whole counts, one draw per period, seeded by --seed; the motor's "
                            "true position is not affected (default 0: none)")
    plant.add_argument("--tf-num", type=float_list, default=None, metavar="COEFFS",
                       help="instead of the motor: LTI plant G(s) numerator, descending powers "
                            "of s, output in rad, numbers separated by spaces or commas, "
                            "e.g. \"43.48\"")
    plant.add_argument("--tf-den", type=float_list, default=None, metavar="COEFFS",
                       help="G(s) denominator, descending powers of s, e.g. \"1 0 0\" or 1,0,0")

    faults = parser.add_argument_group("fault injection")
    faults.add_argument("--seed", type=int, default=0,
                        help="seed of every random stream: fault injection and encoder noise "
                             "(default 0)")
    faults.add_argument("--drop-rate", type=float, default=0.0, metavar="P",
                        help="probability of dropping a frame, both directions, 0..1 (default 0)")
    faults.add_argument("--drop-rx", type=float, default=None, metavar="P",
                        help="drop probability of host -> drive frames, 0..1 "
                             "(default: --drop-rate)")
    faults.add_argument("--drop-tx", type=float, default=None, metavar="P",
                        help="drop probability of drive -> host frames, 0..1 "
                             "(default: --drop-rate)")
    faults.add_argument("--latency-s", type=float, default=0.0, metavar="S",
                        help="extra one-way latency of every frame, s (default 0)")
    faults.add_argument("--jitter-s", type=float, default=0.0, metavar="S",
                        help="uniform [0, S) jitter added to that latency, s (default 0)")
    faults.add_argument("--duplicate-rate", type=float, default=0.0, metavar="P",
                        help="probability that a frame is delivered twice, 0..1 (default 0)")
    faults.add_argument("--corrupt-rate", type=float, default=0.0, metavar="P",
                        help="probability that a periodic frame gets one data bit flipped, "
                             "0..1 (default 0)")
    faults.add_argument("--glitch-rate", type=float, default=0.0, metavar="P",
                        help="probability per period of an encoder glitch, 0..1 (default 0)")
    faults.add_argument("--glitch-counts", type=int, default=1000, metavar="COUNTS",
                        help="size of an encoder glitch, ± counts (default 1000)")
    faults.add_argument("--bus-off", type=_interval, action="append", default=[],
                        metavar="START_S:END_S",
                        help="control-time interval in s in which the drive is bus-off (no "
                             "frame in or out); repeatable")
    faults.add_argument("--fault-at-s", type=float, default=None, metavar="S",
                        help="control time at which the drive faults (FaultCode.INJECTED), s "
                             "(default: never)")


def make_plant_factory(
    *,
    preset: str = "DMB1045",
    friction: bool = True,
    current_lag: bool = True,
    tf_num: Sequence[float] | None = None,
    tf_den: Sequence[float] | None = None,
    seed: int = 0,
    current_lag_s: float | None = None,
    encoder_noise_counts: float = 0.0,
) -> PlantFactory:
    """A :data:`PlantFactory` for a motor preset or, with ``tf_num``/``tf_den``, an LTI plant.

    The LTI plant's output is read as an angle in rad by a 655,360 counts/rev encoder
    (:class:`~firmware_sim.firmware.OutputEncoder`). ``current_lag_s`` replaces the preset's
    current-loop lag time constant; ``encoder_noise_counts`` is the motor encoder's noise
    (:class:`~firmware_sim.motor.MotorPlant` ``noise_counts_std``, seeded by ``seed``).
    """
    if (tf_num is None) != (tf_den is None):
        raise ParameterError("give both tf_num and tf_den, or neither")
    if not (math.isfinite(encoder_noise_counts) and encoder_noise_counts >= 0.0):
        raise ParameterError(f"encoder noise: must be finite and >= 0 counts, got "
                             f"{encoder_noise_counts!r}")
    if current_lag_s is not None and not (math.isfinite(current_lag_s) and current_lag_s > 0.0):
        raise ParameterError(f"current lag: must be finite and > 0 s, got {current_lag_s!r}")
    if tf_num is not None and (encoder_noise_counts > 0.0 or current_lag_s is not None):
        raise ParameterError("encoder noise and current lag are the motor preset's, not a "
                             "transfer function's")
    if current_lag_s is not None and not current_lag:
        raise ParameterError("a current lag time constant with the current lag switched off")
    if tf_num is not None and tf_den is not None:
        from firmware_sim.plant import LtiPlant

        num, den = list(tf_num), list(tf_den)

        def lti(period_s: float, n: int) -> EncoderPlant:
            return OutputEncoder(LtiPlant(num, den, period_s=period_s, n=n))

        return lti
    if preset not in PRESETS:
        raise ParameterError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    from firmware_sim.motor import MotorPlant

    params = MOTOR_PRESETS[preset]
    if current_lag_s is not None:
        params = dataclasses.replace(params, current_lag_s=float(current_lag_s))

    def motor(period_s: float, n: int) -> EncoderPlant:
        return MotorPlant(params, period_s=period_s, n=n, seed=seed, friction=friction,
                          current_lag=current_lag, noise_counts_std=encoder_noise_counts)

    return motor


def _fault_config(args: argparse.Namespace) -> FaultConfig:
    drop_rx = args.drop_rx if args.drop_rx is not None else args.drop_rate
    drop_tx = args.drop_tx if args.drop_tx is not None else args.drop_rate
    return FaultConfig(
        seed=args.seed, drop_rx=drop_rx, drop_tx=drop_tx, latency_s=args.latency_s,
        jitter_s=args.jitter_s, duplicate_rate=args.duplicate_rate,
        corrupt_rate=args.corrupt_rate, glitch_rate=args.glitch_rate,
        glitch_counts=args.glitch_counts, bus_off=tuple(args.bus_off),
        fault_at_s=args.fault_at_s,
    )


def _open_transport(args: argparse.Namespace) -> tuple[can.BusABC, Endpoint, list[Any]]:
    """Open the drive's bus; return it, its endpoint and objects to close after it."""
    transport = args.transport
    if transport == "pty":
        from drivers.transports import SlcanPtyEndpoint

        kwargs = {"bitrate": args.bitrate} if args.bitrate else {}
        endpoint = SlcanPtyEndpoint(**kwargs)
        return endpoint, Endpoint("slcan", endpoint.channel), []
    if transport == "socketcand":
        from drivers.transports.socketcand_hub import SocketcandHub

        channel = args.channel or "vcan0"
        # The hub's thread carries the host's setpoints: real-time too, one below the drive's
        # loop so the drive's periodic work comes first (its CPU budget bounds it).
        prio = getattr(args, "rt_priority", 0)
        hub = SocketcandHub(host="127.0.0.1", port=args.port, channel=channel,
                            thread_priority=prio - 1 if prio > 1 else None)
        port = hub.address[1]
        where = Endpoint("socketcand", channel, {"host": "127.0.0.1", "port": port})
        return hub.local_bus(), where, [hub]
    if transport == "virtual":
        channel = args.channel or "drive"
        return can.Bus(interface="virtual", channel=channel), Endpoint("virtual", channel), []
    from drivers.bus import open_bus

    bus = open_bus(transport, args.channel, args.bitrate)
    channel = bus.channel_info if args.channel is None else args.channel
    return bus, Endpoint(transport, str(channel)), []


def _validate(args: argparse.Namespace) -> str | None:
    if not 0 <= args.node <= 15:
        return f"--node must be 0..15, got {args.node}"
    if not (math.isfinite(args.period_s) and args.period_s > 0.0):
        return f"--period-s must be > 0, got {args.period_s}"
    if not 1 <= args.n <= 14:
        return f"--n must be 1..14, got {args.n}"
    if not 1 <= args.watchdog_periods <= 255:
        return f"--watchdog-periods must be 1..255, got {args.watchdog_periods}"
    if not args.torque_limit_nm > 0.0:
        return f"--torque-limit-nm must be > 0, got {args.torque_limit_nm}"
    if args.duration is not None and not args.duration > 0.0:
        return f"--duration must be > 0, got {args.duration}"
    limit = args.encoder_jump_limit_counts
    if limit is not None and limit < 1:
        return f"--encoder-jump-limit-counts must be >= 1, got {limit}"
    if not 0 <= args.monitor_port <= 65_535:
        return f"--monitor-port must be 0..65535, got {args.monitor_port}"
    return None


MONITOR_CHANNEL = "vcan0"


def _add_monitor(
    bus: can.BusABC, port: int, extra: list[Any]
) -> tuple[can.BusABC, Endpoint]:
    """Wrap ``bus`` so every frame is copied to a socketcand hub; return it and its address.

    The hub is appended to ``extra`` (closed after the bus).
    """
    from drivers.transports import SocketcandHub, TappedBus

    hub = SocketcandHub(host="127.0.0.1", port=port, channel=MONITOR_CHANNEL)
    extra.append(hub)
    tapped = TappedBus(bus, hub.local_bus(listen=False))
    host, bound = hub.address
    return tapped, Endpoint("socketcand", MONITOR_CHANNEL, {"host": host, "port": bound})


def open_endpoints(
    args: argparse.Namespace, prog: str
) -> tuple[can.BusABC, Endpoint, Endpoint | None, list[Any]] | None:
    """Open the drive's bus (and, with ``--monitor``, its watch point) from the options.

    Returns the bus, its endpoint, the monitor's endpoint (or None) and the objects to close
    after the bus; None after printing one ``prog: error: ...`` line when either fails.
    Shared by every emulator command line (this one, :mod:`firmware_sim.cia402_emulator`).
    """
    try:
        bus, endpoint, extra = _open_transport(args)
    except (OSError, can.CanError, HilError, ImportError, ValueError) as err:
        print(f"{prog}: error: cannot open transport {args.transport!r}: {err}", file=sys.stderr)
        return None
    monitor: Endpoint | None = None
    if getattr(args, "monitor", False):
        try:
            bus, monitor = _add_monitor(bus, args.monitor_port, extra)
        except (OSError, can.CanError, HilError) as err:
            print(f"{prog}: error: cannot serve the monitor: {err}", file=sys.stderr)
            bus.shutdown()
            for obj in extra:
                obj.close()
            return None
    return bus, endpoint, monitor, extra


DRIVE_SWITCH_INTERVAL_S = 2e-4
"""The drive process' GIL switch interval, s. CPython's default (5 ms, 2.5 periods of the
demo) is how long another thread of this process that does not block (the socketcand hub's
thread forwarding a flood of foreign frames, a pty reader) may hold the GIL while the drive's
loop thread waits for it at a period boundary; 0.2 ms bounds that wait to a tenth of T."""


@contextlib.contextmanager
def drive_loop_first() -> Iterator[None]:
    """Run the block with :data:`DRIVE_SWITCH_INTERVAL_S` (the previous interval restored)."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(DRIVE_SWITCH_INTERVAL_S)
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


def firmware_from_args(args: argparse.Namespace,
                       plant: EncoderPlant | None = None) -> DriveFirmware:
    """The drive firmware the options describe, with its fault injector (shared by
    :mod:`firmware_sim.group_emulator`, whose nodes take these options each).

    ``plant`` replaces the options' plant (a joint of a shared arm).

    Raises
    ------
    ValueError, HilError
        Bad options (a one-line message).
    """
    problem = _validate(args)
    if problem is not None:
        raise ParameterError(problem)
    faults = FaultInjector(_fault_config(args))
    factory = make_plant_factory(
        preset=args.preset, friction=not args.no_friction,
        current_lag=not args.no_current_lag, tf_num=args.tf_num, tf_den=args.tf_den,
        seed=args.seed, current_lag_s=args.current_lag_s,
        encoder_noise_counts=args.encoder_noise_counts,
    )
    return DriveFirmware(
        args.node, factory(args.period_s, args.n) if plant is None else plant,
        period_s=args.period_s, n=args.n,
        torque_limit_nm=args.torque_limit_nm, watchdog_periods=args.watchdog_periods,
        faults=faults, plant_factory=factory if plant is None else None,
        host_heartbeat_timeout_s=args.host_heartbeat_timeout_s,
        encoder_jump_limit_counts=args.encoder_jump_limit_counts,
    )


def run(args: argparse.Namespace) -> int:
    """Run the emulator from parsed options; returns the exit code."""
    try:
        firmware = firmware_from_args(args)
    except (ValueError, HilError) as err:
        print(f"firmware_sim: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    faults = firmware.faults
    assert isinstance(faults, FaultInjector)
    opened = open_endpoints(args, "firmware_sim")
    if opened is None:
        return EXIT_FAULT
    bus, endpoint, monitor, extra = opened
    emulator = Emulator(
        bus, firmware, pace=args.pace, guard_s=args.guard_s,
        lockstep_timeout_s=args.lockstep_timeout_s, idle_period_s=args.idle_period_s,
        slip_after_s=args.slip_after_s,
        realtime_priority=args.rt_priority or None,
    )
    print(f"ENDPOINT {endpoint.text()}", flush=True)
    if monitor is not None:
        print(f"MONITOR {monitor.text()}", flush=True)
    try:
        code = serve_drive("firmware_sim", emulator.run, duration_s=args.duration,
                           gc_freeze=not args.no_gc_freeze)
    finally:
        report = {
            "firmware": firmware.counters.as_dict(),
            "emulator": emulator.counters.as_dict(),
            "faults": faults.counters.as_dict(),
            "state": int(firmware.state),
            "fault_code": int(firmware.fault_code),
            "periods": firmware.period_index + 1,
            "encoder_counts": int(firmware.plant.encoder_counts()),
        }
        try:
            bus.shutdown()  # a pty endpoint drains (bounded) what the host has not read yet
        finally:
            for obj in extra:
                obj.close()
        print(f"COUNTERS {json.dumps(report, sort_keys=True)}", flush=True)
    return code


def serve_drive(name: str, run: Callable[..., None], *, duration_s: float | None,
                gc_freeze: bool) -> int:
    """Serve an emulator's ``run(duration_s=..., stop=...)`` as this process' one job: SIGINT
    and SIGTERM set its stop, the collector is frozen (this process is the drive: no collector
    pauses mid-run, frames hold no cycles) and the drive loop first for the GIL
    (:func:`drive_loop_first`); all restored after. Exit code: 0, or 1 naming the error."""
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    code = EXIT_OK
    if gc_freeze:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        with drive_loop_first():
            run(duration_s=duration_s, stop=stop)
    except (OSError, can.CanError, HilError) as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        code = EXIT_FAULT
    finally:
        if gc_freeze:
            gc.enable()
            gc.unfreeze()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run; returns the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m firmware_sim", description=(__doc__ or "").splitlines()[0]
    )
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: usage errors exit 2
        return int(exc.code) if isinstance(exc.code, int) else EXIT_CONFIG
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
