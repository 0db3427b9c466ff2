"""``hil run`` and ``hil demo`` of a multi-axis file: N drives on one bus (docs/multi_axis.md).

- ``hil run FILE --lockstep``: the axes over the full hil protocol against
  ``firmware_sim/group.py``'s lockstep drives, in this process, deterministic and as fast as
  the host computes (:func:`hil.multiaxis.loop.run_lockstep_file`; the same trajectories as
  ``hil sim`` of the file, bit for bit).
- ``hil run FILE`` (``-i``/``-c``/``--host``/``--port`` or ``[bus]``): in real time against the
  drives on that bus (:func:`hil.multiaxis.realtime.run_realtime`), e.g. the group emulator
  ``python -m firmware_sim.group_emulator`` behind its socketcand hub.
- ``hil demo FILE`` / ``hil demo --arm``: that group emulator started as a child process for
  the file's drives (the arm: ``examples/arm/arm_pid.toml``), then the real-time run,
  telemetry on (``--rrd``, the file's ``[telemetry] rrd``, else ``NAME.rrd``).

Before anything reaches the wire the bus budget is checked: above 80 % (worst-case stuffing,
``hil/realtime/busload.py``, at ``[bus] bitrate`` or 1 Mbit/s) the file is refused with the
figure, exit 2; the figure is in the summary and in ``--json`` (``bus_load``). The summary is
one line per axis and one for the group (real time: the reply latency's p99.9 too);
``--json`` prints :meth:`hil.multiaxis.loop.MultiAxisResult.summary`. Exit 0 when every axis
ran to the end, 1 when the group safety rule stopped the run (stderr names the axis and the
reason), 130 on Ctrl-C or SIGTERM (torque off on every axis first), 2 on bad input.

The options of ``hil run`` a group does not take (``--log-can``, ``--ctl-socket``, ``--node``,
``--reset-fault``, ``--busy-wait``, ``--overrun-policy``, ``--spawn``, ``--serve-web``; with
``--lockstep`` also the bus and real-time ones and any recording) are refused with one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.errors import ParameterError
from hil.cli import EXIT_INTERRUPTED
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.multiaxis.loop import MultiAxisResult, run_lockstep_file
from hil.realtime.busload import BusLoad
from hil.realtime.loop import StopReason
from hil.realtime.scheduling import StopFlag

__all__ = ["ARM_DEMO", "demo_group_command", "is_multi_axis_file", "run_group_command",
           "run_lockstep_command", "summary_text"]

#: ``hil demo --arm``: the two-joint DD arm with the auto-tuned PID per joint (a source
#: checkout's examples; the adaptive arm file needs the host's decoupler, ``hil sim`` only).
ARM_DEMO = Path(__file__).resolve().parents[2] / "examples" / "arm" / "arm_pid.toml"

# hil run's options a real-time group run cannot honour, with their defaults.
_REFUSED_REALTIME: dict[str, object] = {
    "node": None, "log_can": None, "log_can_max_mb": None, "reset_fault": False,
    "busy_wait": False, "overrun_policy": None, "spawn": False, "serve_web": False,
    "ctl_socket": None,
}

# hil run's options that --lockstep cannot honour, with their defaults.
_REFUSED: dict[str, object] = {
    "interface": None, "channel": None, "bitrate": None, "host": None, "port": None,
    "node": None, "log_can": None, "log_can_max_mb": None, "reset_fault": False, "cpu": None,
    "no_gc_freeze": False, "busy_wait": False, "overrun_policy": None, "rrd": None,
    "spawn": False, "serve_web": False, "ctl_socket": None,
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def is_multi_axis_file(path: str) -> bool:
    """Whether ``path`` is a multi-axis file (``[[axis]]`` tables); False when it cannot be
    read (the single-axis reader then says why)."""
    from hil.config.run import read_toml
    from hil.errors import ConfigError
    from hil.multiaxis.config import is_multi_axis

    try:
        return is_multi_axis(read_toml(Path(path)))
    except (ConfigError, OSError):
        return False


def summary_text(res: MultiAxisResult, source: str, mode: str = "hil run --lockstep") -> str:
    """One line per axis, then the group's."""
    lines = [f"{mode} {source}: {len(res.axes)} axes, {res.periods} periods"]
    load = res.extra.get("bus_load")
    if isinstance(load, dict) and load.get("summary"):
        lines.append(str(load["summary"]))
    for axis in res.axes:
        s = axis.summary()
        rms, peak = s["rms_error_counts"], s["max_abs_error_counts"]
        lines.append(
            f"axis {axis.name} (node {axis.node_id}): tracking error rms "
            + (f"{rms:.4g} counts, max {peak:.4g}" if isinstance(rms, float)
               and isinstance(peak, float) else "-")
            + f"; peak torque {s['peak_torque_nm']:.4g} N·m; misses {s['misses']}"
            + (f" ({_causes(axis.misses_by_cause)})" if axis.misses_by_cause else "")
            + f", lost Feedbacks {s['lost_feedback_periods']}, late "
            f"{s['late_feedback']}; torque off "
            + ("acknowledged" if axis.torque_off_acknowledged else "NOT acknowledged"))
    if res.reply_latency.count:
        from hil.multiaxis.realtime import percentile_line

        lines.append(percentile_line(res))
    lines.append(f"group: {res.stop_reason}: {res.message}")
    return "\n".join(lines)


def _causes(causes: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in causes.items())


def _load_group(args: argparse.Namespace, path: str,
                not_multi: str | None = None) -> tuple[MultiAxisConfig, BusLoad]:
    """The file, its duration, its bus budget checked (exit 2 above 80 %)."""
    from hil.multiaxis.realtime import check_group_bus_load, check_wire_config

    cfg = load_any_config(path)
    if not isinstance(cfg, MultiAxisConfig):
        raise ParameterError(not_multi or f"{path}: not a multi-axis file ([[axis]] tables)")
    check_wire_config(cfg)
    if args.duration is not None:
        cfg = cfg.with_duration(args.duration)
    return cfg, check_group_bus_load(cfg)


def _finish(res: MultiAxisResult, load: BusLoad, cfg: MultiAxisConfig, mode: str,
            as_json: bool, command: str) -> int:
    res.extra["bus_load"] = {**load.as_dict(), "summary": load.summary()}
    if as_json:
        print(json.dumps({"mode": mode, **res.summary()}, indent=2, default=str))
    else:
        print(summary_text(res, cfg.source, command))
    who = command.split(" --")[0]
    if res.stop_reason in (StopReason.INTERRUPTED, StopReason.TERMINATED):
        print(f"{who}: interrupted (torque off on every axis)", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not res.ok:
        print(f"{who}: {res.stop_reason}: {res.message}", file=sys.stderr)
    return res.exit_code


def run_lockstep_command(args: argparse.Namespace) -> int:
    """``hil run FILE --lockstep`` (module docstring)."""
    for name, default in _REFUSED.items():
        if getattr(args, name, default) != default:
            raise ParameterError(f"{_flag(name)}: not with --lockstep (a multi-axis lockstep run "
                                 "has no real bus, real-time options or recording yet)")
    cfg, load = _load_group(
        args, args.config, "--lockstep: for multi-axis files ([[axis]] tables); one axis runs "
        "in lockstep with `hil demo --lockstep` or offline with `hil sim`")
    tel = cfg.axes[0].run.telemetry
    if tel.enabled and tel.rrd and not getattr(args, "no_telemetry", False):
        raise ParameterError(f"telemetry.rrd = {tel.rrd!r}: a multi-axis lockstep run "
                             "records no telemetry (--no-telemetry runs it without; "
                             "`hil sim --rrd` records the simulation, `hil run` without "
                             "--lockstep the run over the wire)")
    with StopFlag() as stop:
        res, _ = run_lockstep_file(cfg, stop=stop)
    return _finish(res, load, cfg, "lockstep, in-process group bus", args.json,
                   "hil run --lockstep")


def _refuse(args: argparse.Namespace, refused: dict[str, object], why: str) -> None:
    for name, default in refused.items():
        if getattr(args, name, default) != default:
            raise ParameterError(f"{_flag(name)}: {why}")


def _group_sink(args: argparse.Namespace, cfg: MultiAxisConfig, default_rrd: str | None,
                telemetry_sink: Callable[[argparse.Namespace, Any], Any]) -> Any:
    """The recording the options ask for (``hil.cli.run.telemetry_sink``), or None."""
    import dataclasses

    run = cfg.axes[0].run
    if default_rrd is not None and not run.telemetry.rrd:
        run = dataclasses.replace(run, telemetry=dataclasses.replace(run.telemetry,
                                                                     rrd=default_rrd))
    return telemetry_sink(args, run)


def _run_on_bus(cfg: MultiAxisConfig, load: BusLoad, bus: Any, sink: Any, as_json: bool,
                mode: str, command: str) -> int:
    from hil.multiaxis.realtime import open_group_recorder, run_realtime

    recorder = (open_group_recorder(sink, cfg, f"{command} {cfg.source}")
                if sink is not None else None)
    try:
        with StopFlag() as stop:
            res = run_realtime(cfg, bus, stop=stop, telemetry=recorder)
    finally:
        stats = recorder.close() if recorder is not None else None
    if sink is not None:
        res.extra["telemetry"] = sink.description
        res.extra["telemetry_rows"] = int(getattr(stats, "rows_written", 0))
        error = getattr(stats, "write_error", "") if stats is not None else ""
        if error and res.ok:
            print(f"hil: telemetry: {error}", file=sys.stderr)
            _finish(res, load, cfg, mode, as_json, command)
            return 1
    code = _finish(res, load, cfg, mode, as_json, command)
    if sink is not None and not as_json and str(sink.description).endswith(".rrd"):
        from hil.cli._view import view_hint

        print(view_hint(str(sink.description)))
    return code


def run_group_command(args: argparse.Namespace, *,
                      telemetry_sink: Callable[[argparse.Namespace, Any], Any],
                      server_address: Callable[..., dict[str, Any]]) -> int:
    """``hil run FILE`` of a multi-axis file in real time on a bus (module docstring);
    ``hil run``'s own helpers are passed in (the sink of its options, the socketcand
    server's address: ``hil.cli.run`` imports this module, not the reverse)."""
    from drivers.bus import close_bus, open_bus

    _refuse(args, _REFUSED_REALTIME, "not for a multi-axis file (docs/multi_axis.md)")
    cfg, load = _load_group(args, args.config)
    b = cfg.axes[0].run.bus
    interface = args.interface or b.interface
    address = server_address(args, b, interface)
    sink = _group_sink(args, cfg, None, telemetry_sink)
    bus = open_bus(interface, args.channel or b.channel, args.bitrate or b.bitrate, fd=b.fd,
                   **address)
    try:
        return _run_on_bus(cfg, load, bus, sink, args.json,
                           f"real time on {interface} {args.channel or b.channel}", "hil run")
    finally:
        close_bus(bus)


def demo_group_command(args: argparse.Namespace, path: str, *,
                       telemetry_sink: Callable[[argparse.Namespace, Any], Any]) -> int:
    """``hil demo FILE`` / ``hil demo --arm`` (module docstring); ``telemetry_sink`` is
    ``hil.cli.run``'s."""
    from drivers.bus import close_bus
    from hil.multiaxis.realtime import group_emulator_process

    if getattr(args, "lockstep", False):
        raise ParameterError("--lockstep: `hil run FILE --lockstep` runs a multi-axis file in "
                             "lockstep")
    if getattr(args, "transport", "socketcand") != "socketcand":
        raise ParameterError("--transport: the group emulator serves socketcand only")
    _refuse(args, {"spawn": False, "serve_web": False, "ctl_socket": None},
            "not for a multi-axis file (a group run records an .rrd: --rrd FILE)")
    if not Path(path).is_file():
        raise ParameterError(f"{path}: no such file (--arm needs a source checkout's "
                             "examples/arm/)")
    cfg, load = _load_group(args, path)
    sink = _group_sink(args, cfg, f"{Path(path).stem}.rrd", telemetry_sink)
    period = cfg.period_s
    with group_emulator_process(cfg, extra_args=("--slip-after-s", repr(2 * period))) as emu:
        if not args.json:
            print(f"group emulator ({len(cfg.axes)} nodes) on {emu.interface} {emu.channel}; "
                  f"watch the bus live with:\n  {emu.watch_command()}", flush=True)
        bus = emu.open_bus()
        try:
            code = _run_on_bus(cfg, load, bus, sink, args.json,
                               f"real time, group emulator process on {emu.interface} "
                               f"{emu.channel}", "hil demo")
        finally:
            close_bus(bus)
    return code
