"""``hil run CONFIG.toml``: run the configured law against a drive on a CAN bus.

Without ``--duration`` the run goes on until Ctrl-C or SIGTERM (exit 130, after torque-off
and with the data flushed) or a fault; the reference follows its configured
``sim.duration_s`` and then holds its last value.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Any, TypedDict

from drivers.bus import close_bus, open_bus
from drivers.trace import TracingBus, check_trace_path
from hil.build.config import load_config
from hil.cli import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, command_help
from hil.cli._report import exit_code, print_outcome
from hil.cli._view import view_hint
from hil.config.choices import OverrunPolicy
from hil.config.run import BusConfig, RunConfig
from hil.errors import ConfigError
from hil.realtime.period_log import DEFAULT_AUX_EVERY
from hil.realtime.runner import RunOutcome, execute
from hil.realtime.scheduling import StopFlag

__all__ = [
    "add_telemetry_options",
    "register",
    "serve_until_interrupted",
    "telemetry_rates",
    "telemetry_sink",
]

#: Default ``--rrd-max-mb``: Rerun keeps about 13 B of memory per period for the file being
#: written (its footer index), so an unrotated recording's memory grows with the run.
DEFAULT_RRD_MAX_MB = 256.0


def add_telemetry_options(parser: argparse.ArgumentParser) -> None:
    """``--rrd FILE`` / ``--spawn`` / ``--serve-web`` (web viewer on 127.0.0.1 only)."""
    group = parser.add_argument_group("telemetry (Rerun)")
    group.add_argument("--rrd", metavar="FILE", help="save the recording to FILE (.rrd)")
    group.add_argument("--spawn", action="store_true", help="stream to a native Rerun viewer")
    group.add_argument("--serve-web", action="store_true",
                       help="serve a web viewer on 127.0.0.1 and print its URL")
    group.add_argument("--no-telemetry", action="store_true", help="record nothing")
    group.add_argument("--rrd-max-mb", type=float, metavar="MB", default=DEFAULT_RRD_MAX_MB,
                       help="rotate the .rrd at about MB megabytes (FILE, FILE.001.rrd, ...; "
                            f"each file readable on its own; default {DEFAULT_RRD_MAX_MB:g}, "
                            "about an hour at T = 2 ms; 0: one file). Rerun holds memory for "
                            "every chunk of the open file until it is finished "
                            "(docs/telemetry.md#rotation)")
    group.add_argument("--telemetry-every", type=int, default=1, metavar="K",
                       help="log the servo signals (reference, position, error, torques) every "
                            "K periods (default 1)")
    group.add_argument("--telemetry-aux-every", type=int, default=DEFAULT_AUX_EVERY,
                       metavar="K",
                       help="log timing, bus, drive and adaptive signals every K periods, "
                            "worst case over the window (default %(default)s; 1: all)")


def telemetry_sink(args: argparse.Namespace, cfg: RunConfig) -> Any:
    """The sink the options and the ``[telemetry]`` section ask for (``None``: none)."""
    from hil.telemetry import TelemetryError, make_sink

    if args.no_telemetry:
        return None
    rrd = args.rrd
    if rrd is None and cfg.telemetry.enabled and not (args.spawn or args.serve_web):
        rrd = cfg.telemetry.rrd
    max_mb = getattr(args, "rrd_max_mb", None)
    if max_mb is not None and not max_mb >= 0:
        raise ConfigError(f"--rrd-max-mb: must be >= 0 (0: one file), got {max_mb:g}")
    max_mb = max_mb or None
    for name in ("telemetry_every", "telemetry_aux_every"):
        if getattr(args, name, 1) < 1:
            raise ConfigError(f"--{name.replace('_', '-')}: must be >= 1")
    try:
        sink = make_sink(rrd, spawn=args.spawn, serve_web=args.serve_web, rrd_max_mb=max_mb)
    except TelemetryError as err:  # e.g. --spawn without a display: a usage problem
        raise ConfigError(f"telemetry: {err}") from err
    if sink is not None and args.serve_web:
        print(f"telemetry: {sink.description}", flush=True)
    return sink


class TelemetryRates(TypedDict):
    telemetry_every: int
    telemetry_aux_every: int


def add_control_options(parser: argparse.ArgumentParser) -> None:
    """``--ctl-socket`` / ``--no-ctl``: live operation with ``hil ctl`` (docs/live.md)."""
    g = parser.add_argument_group("live operation (hil ctl; docs/live.md)")
    g.add_argument("--ctl-socket", metavar="PATH",
                   help="serve hil ctl on this Unix socket (default: "
                        "$XDG_RUNTIME_DIR/hil/run-PID.sock, else /tmp/hil-UID/run-PID.sock; "
                        "mode 0600)")
    g.add_argument("--no-ctl", action="store_true", help="no control socket for this run")


def control_socket(args: argparse.Namespace) -> str | None:
    """The run's control socket path (None with ``--no-ctl``); the runner announces it on
    stderr once it listens."""
    if getattr(args, "no_ctl", False):
        return None
    from hil.realtime.live import default_socket_path

    return args.ctl_socket if getattr(args, "ctl_socket", None) else str(default_socket_path())


def telemetry_rates(args: argparse.Namespace) -> TelemetryRates:
    """``execute`` keywords for ``--telemetry-every`` / ``--telemetry-aux-every``."""
    return {"telemetry_every": getattr(args, "telemetry_every", 1),
            "telemetry_aux_every": getattr(args, "telemetry_aux_every", DEFAULT_AUX_EVERY)}


def serve_until_interrupted(args: argparse.Namespace, sink: Any) -> int | None:
    """With ``--serve-web``, keep the web viewer up after the run until Ctrl-C / SIGTERM.

    The viewer server lives in a child ``rerun`` process that ends with this one, so leaving
    at once would take the finished run away from the browser. Returns the signal that ended
    the serving (None when there was nothing to serve).
    """
    from hil.telemetry import web_viewer_url

    url = web_viewer_url(sink) if args.serve_web else None
    if url is None:
        return None
    with StopFlag() as stop:  # handlers first: a Ctrl-C right after the line is ours
        print(f"web viewer still serving the run at {url}; press Ctrl-C to stop", flush=True)
        while not stop.is_set:
            time.sleep(0.2)
    return stop.signal_number


def register(subparsers: Any) -> None:
    """Add ``hil run``."""
    p = subparsers.add_parser(
        "run",
        help=command_help("run"),
        description=__doc__,
    )
    p.add_argument("config", help="run configuration (TOML, as for `hil sim` plus [bus], [drive])")
    p.add_argument("-i", "--interface", help="python-can interface (socketcan, slcan, ...)")
    p.add_argument("-c", "--channel", help="channel (can0, /dev/ttyACM0, ...)")
    p.add_argument("-b", "--bitrate", type=int, help="bit rate, bit/s")
    p.add_argument("--host", help="socketcand server host (-i socketcand; overrides [bus] host)")
    p.add_argument("--port", type=int, help="socketcand server TCP port (overrides [bus] port)")
    p.add_argument("--node", type=int, help="drive node id 0..15 (overrides [bus] node_id)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="run length, s (default: until Ctrl-C / SIGTERM)")
    p.add_argument("--log-can", metavar="FILE",
                   help="write the CAN trace (.blf, .asc, .log candump) with python-can's writers")
    p.add_argument("--log-can-max-mb", type=float, metavar="MB",
                   help="rotate the CAN trace at about MB megabytes (FILE, FILE.001.blf, ...; "
                        "each file readable on its own)")
    p.add_argument("--reset-fault", action="store_true",
                   help="clear a latched drive fault before configuring")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--lockstep", action="store_true",
                   help="a multi-axis file ([[axis]] tables): its drives emulated in-process on "
                        "one simulated bus, deterministic (docs/multi_axis.md)")
    rt = p.add_argument_group("real time (override [timing])")
    rt.add_argument("--cpu", type=int, metavar="N", help="pin the process to CPU N")
    rt.add_argument("--no-gc-freeze", action="store_true",
                    help="leave the garbage collector running during the run")
    rt.add_argument("--busy-wait", action="store_true",
                    help="poll for Feedback instead of blocking; runs the control thread under "
                         "normal scheduling (realtime_priority 0: spinning under FIFO starves "
                         "the kernel)")
    rt.add_argument("--overrun-policy", choices=[p.value for p in OverrunPolicy],
                    help="what a late period does")
    add_telemetry_options(p)
    add_control_options(p)
    p.set_defaults(func=_main)


def _server_address(args: argparse.Namespace, b: BusConfig,
                    interface: str | None) -> dict[str, Any]:
    """``host``/``port`` of a socketcand server: the flags, else ``[bus] host``/``port``."""
    host = args.host if args.host is not None else b.host
    port = args.port if args.port is not None else b.port
    if port is not None and not 1 <= int(port) <= 65_535:
        raise ConfigError(f"bus.port: must be 1..65535, got {port}")
    if interface == "socketcand" and (host is None or port is None):
        raise ConfigError("bus: socketcand needs the server's host and port "
                          "(--host/--port or [bus] host/port)")
    return {k: v for k, v in (("host", host), ("port", port)) if v is not None}


def _main(args: argparse.Namespace) -> int:
    if args.lockstep:
        from hil.cli.multiaxis import run_lockstep_command

        return run_lockstep_command(args)
    from hil.cli.multiaxis import is_multi_axis_file

    if is_multi_axis_file(args.config):  # N axes on one bus (docs/multi_axis.md)
        from hil.cli.multiaxis import run_group_command

        return run_group_command(args, telemetry_sink=telemetry_sink,
                                 server_address=_server_address)
    cfg = load_config(args.config)
    if args.node is not None:
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, node_id=args.node))
    timing = cfg.timing
    if args.cpu is not None:
        timing = dataclasses.replace(timing, cpu=args.cpu)
    if args.no_gc_freeze:
        timing = dataclasses.replace(timing, gc_freeze=False)
    if args.busy_wait:  # spinning needs normal scheduling (TimingConfig.check)
        timing = dataclasses.replace(timing, busy_wait=True, realtime_priority=0)
    if args.overrun_policy:
        timing = dataclasses.replace(timing, overrun_policy=args.overrun_policy)
    cfg = dataclasses.replace(cfg, timing=timing)
    b = cfg.bus
    interface = args.interface or b.interface
    channel = args.channel or b.channel
    bitrate = args.bitrate or b.bitrate
    trace_max = getattr(args, "log_can_max_mb", None)
    if trace_max is not None:
        if not trace_max > 0:
            raise ConfigError(f"--log-can-max-mb: must be > 0, got {trace_max:g}")
        if not args.log_can:
            raise ConfigError("--log-can-max-mb: needs --log-can FILE")
        trace_max = int(trace_max * 1e6)
    if args.log_can:
        check_trace_path(args.log_can, max_bytes=trace_max)
    sink = telemetry_sink(args, cfg)
    bus = open_bus(interface, channel, bitrate, fd=b.fd, **_server_address(args, b, interface))
    outcome: RunOutcome | None = None
    tracer: TracingBus | None = None
    try:
        if args.log_can:
            # A lockstep drive has no deadline: the trace waits for its writer, loses nothing.
            bus = tracer = TracingBus(bus, args.log_can, max_bytes=trace_max,
                                      wait_when_full=bool(getattr(bus, "simulated", False)))
        with StopFlag() as stop:
            outcome = execute(cfg, bus, telemetry_sink=sink, duration_s=args.duration,
                              until_stopped=args.duration is None, stop=stop,
                              reset_fault=args.reset_fault,
                              recording_name=f"hil run {args.config}",
                              control_socket=control_socket(args),
                              **telemetry_rates(args))
    finally:
        close_bus(bus)
    if args.log_can and outcome is not None:
        from hil.realtime.live import write_changes

        write_changes(args.log_can, outcome.live_changes)  # hil replay applies them again
    extra = {"can_trace": args.log_can, **tracer.report()} if tracer is not None else {}
    print_outcome(outcome, as_json=args.json, period_s=cfg.control.period_s, **extra)
    if outcome.telemetry and not args.json and str(outcome.telemetry).endswith(".rrd"):
        print(view_hint(str(outcome.telemetry)))  # the native viewer, or the headless way
    if outcome.result.stop_reason.value != "completed":
        print(f"hil run: {outcome.result.stop_reason}: {outcome.result.message}", file=sys.stderr)
    code = exit_code(outcome)
    if tracer is not None and (tracer.error or tracer.frames_dropped):
        print(f"hil run: CAN trace: {tracer.frames_dropped} frames not written"
              + (f" ({tracer.error})" if tracer.error else " (the writer fell behind)"),
              file=sys.stderr)
        if tracer.error and code == EXIT_OK:
            code = EXIT_FAULT  # a write failure is loud, as for the telemetry
    if code != EXIT_INTERRUPTED:  # a Ctrl-C during the run means the user wants out
        if serve_until_interrupted(args, sink) is not None and code == EXIT_OK:
            code = EXIT_INTERRUPTED  # stopped by Ctrl-C / SIGTERM: 130, as the README says
    return code
