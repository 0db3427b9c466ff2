"""``hil demo``: the adaptive controller against the DMB1045 emulator, telemetry saved."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from drivers.bus import close_bus
from hil.adaptive.base import estimate_names
from hil.cli import EXIT_INTERRUPTED, EXIT_OK, command_help
from hil.cli._report import exit_code, print_outcome
from hil.cli._status import StatusLine
from hil.cli._view import view_hint
from hil.cli.run import (
    add_control_options,
    add_telemetry_options,
    control_socket,
    serve_until_interrupted,
    telemetry_rates,
    telemetry_sink,
)
from hil.config.choices import PROTOCOLS
from hil.errors import ConfigError
from hil.realtime.demo import demo_config, emulator_process
from hil.realtime.runner import RunOutcome, execute, lockstep_drive
from hil.realtime.scheduling import StopFlag

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add ``hil demo``."""
    p = subparsers.add_parser(
        "demo",
        help=command_help("demo"),
        description=__doc__,
    )
    p.add_argument("config", nargs="?", default=None,
                   help="a multi-axis file ([[axis]] tables): its drives in the group emulator "
                        "process, run in real time (docs/multi_axis.md); default: the "
                        "single-axis demo")
    p.add_argument("--arm", action="store_true",
                   help="the two-joint DD arm (examples/arm/arm_pid.toml) in the group emulator")
    p.add_argument("--lockstep", action="store_true",
                   help="in-process lockstep emulator: deterministic, faster than real time")
    p.add_argument("--transport", choices=("socketcand", "pty"), default="socketcand",
                   help="real-time demo: socketcand on 127.0.0.1 (default) or slcan on a "
                        "pseudo-terminal, as a USB-CAN adapter (its kernel delivery adds ms "
                        "delays: docs/architecture.md#transports-and-latency)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="hil",
                   help="drive protocol: hil (drivers/PROTOCOL.md, default) or cia402 (an "
                        "emulated CiA 402 drive over CANopen, drivers/CIA402.md)")
    p.add_argument("--duration", type=float, metavar="S", help="run length, s (default 5)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_telemetry_options(p)
    add_control_options(p)
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.arm or args.config is not None:  # several axes (hil/cli/multiaxis.py)
        from hil.cli.multiaxis import ARM_DEMO, demo_group_command

        if args.arm and args.config is not None:
            raise ConfigError("--arm: not with a CONFIG file (it is the arm's file)")
        return demo_group_command(args, str(ARM_DEMO) if args.arm else args.config,
                                  telemetry_sink=telemetry_sink)
    cfg = demo_config()
    if args.protocol != cfg.drive.protocol:
        cfg = dataclasses.replace(
            cfg, drive=dataclasses.replace(cfg.drive, protocol=args.protocol))
    if args.duration is not None:
        cfg = cfg.with_duration(args.duration)
    sink = telemetry_sink(args, cfg)
    outcome: RunOutcome
    extra: dict[str, Any] = {}
    laws: list[Any] = []
    theta0: list[float] = []

    status = StatusLine(cfg.control.period_s, cfg.num_periods)

    def observe(loop: Any) -> None:  # before enable: the law with its initial estimates
        law = loop.controller.law
        laws.append(law)
        theta0.extend(getattr(law, "theta", []))
        status.stage("controller built; bringing up the drive (heartbeat, configure, "
                     "enable)")
        status.watch(loop)

    with StopFlag() as stop, status:
        if args.lockstep:
            with lockstep_drive(cfg) as (bus, _emulator):
                outcome = execute(cfg, bus, telemetry_sink=sink, stop=stop, observe=observe,
                                  recording_name="hil demo (lockstep)", **telemetry_rates(args))
            extra["mode"] = "lockstep, in-process virtual bus"
        else:
            status.stage(f"starting the drive emulator ({args.transport}, "
                         f"{cfg.drive.protocol} protocol)")
            with emulator_process(cfg, transport=args.transport,
                                  monitor=args.transport == "pty") as emu:
                status.stage(f"emulator ready on {emu.interface} {emu.channel}"
                             + ("; starting the telemetry recorder" if sink is not None
                                else ""))
                watch = emu.watch_command()
                if watch and not args.json:
                    print(f"emulator on {emu.interface} {emu.channel}; watch the bus live with:\n"
                          f"  {watch}", flush=True)
                bus = emu.open_bus()
                try:
                    outcome = execute(cfg, bus, telemetry_sink=sink, stop=stop,
                                      observe=observe, recording_name="hil demo (real time)",
                                      control_socket=control_socket(args),
                                      **telemetry_rates(args))
                finally:
                    close_bus(bus)
                extra["mode"] = f"real time, emulator process on {emu.interface} {emu.channel}"
    if laws and theta0:  # what the estimates did (hil.offline.servo_metrics)
        from hil.offline.servo_metrics import theta_extras

        periods = outcome.result.periods
        extra.update(theta_extras(cfg, theta0, list(getattr(laws[0], "theta", [])),
                                  max(periods - 1, 0) * cfg.control.period_s))
        final = list(getattr(laws[0], "theta", []))
        extra["theta_final"] = final
        names, units = estimate_names(laws[0], len(final))
        if len(theta0) == len(final):  # the same names in the summary, --json and the viewer
            extra["estimates"] = {
                name: {"initial": a, "final": b, "unit": unit}
                for name, a, b, unit in zip(names, theta0, final, units, strict=True)}
    print_outcome(outcome, as_json=args.json, period_s=cfg.control.period_s, **extra)
    if outcome.telemetry and not args.json and str(outcome.telemetry).endswith(".rrd"):
        print(view_hint(str(outcome.telemetry)))
    code = exit_code(outcome)
    if code != EXIT_INTERRUPTED:
        if serve_until_interrupted(args, sink) is not None and code == EXIT_OK:
            code = EXIT_INTERRUPTED  # Ctrl-C / SIGTERM ended the serving: 130 (README)
    return code
