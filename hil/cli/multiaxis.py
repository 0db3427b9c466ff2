"""``hil run FILE --lockstep`` of a multi-axis file: N emulated drives on one simulated bus.

The axes of the file run over the full hil protocol against ``firmware_sim/group.py``'s
lockstep drives, in this process, deterministic and as fast as the host computes
(:func:`hil.multiaxis.loop.run_lockstep_file`; the same trajectories as ``hil sim`` of the
file, bit for bit). The summary is one line per axis and one for the group; ``--json`` prints
:meth:`hil.multiaxis.loop.MultiAxisResult.summary`. Exit 0 when every axis ran to the end, 1
when the group safety rule stopped the run (stderr names the axis and the reason), 130 on
Ctrl-C (torque off on every axis first), 2 on bad input.

The options of ``hil run`` that need a real bus or a recording (``-i``/``-c``, ``--log-can``,
``--rrd``, ``--ctl-socket``, the real-time ones...) are refused with ``--lockstep``: a
multi-axis run has no real-time path and no per-axis telemetry yet (docs/multi_axis.md).
"""

from __future__ import annotations

import argparse
import json
import sys

from drivers.errors import ParameterError
from hil.cli import EXIT_INTERRUPTED
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.multiaxis.loop import MultiAxisResult, run_lockstep_file
from hil.realtime.loop import StopReason
from hil.realtime.scheduling import StopFlag

__all__ = ["run_lockstep_command", "summary_text"]

# hil run's options that --lockstep cannot honour, with their defaults.
_REFUSED: dict[str, object] = {
    "interface": None, "channel": None, "bitrate": None, "host": None, "port": None,
    "node": None, "log_can": None, "log_can_max_mb": None, "reset_fault": False, "cpu": None,
    "no_gc_freeze": False, "busy_wait": False, "overrun_policy": None, "rrd": None,
    "spawn": False, "serve_web": False, "ctl_socket": None,
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def summary_text(res: MultiAxisResult, source: str) -> str:
    """One line per axis, then the group's."""
    lines = [f"hil run --lockstep {source}: {len(res.axes)} axes, {res.periods} periods"]
    for axis in res.axes:
        s = axis.summary()
        rms, peak = s["rms_error_counts"], s["max_abs_error_counts"]
        lines.append(
            f"axis {axis.name} (node {axis.node_id}): tracking error rms "
            + (f"{rms:.4g} counts, max {peak:.4g}" if isinstance(rms, float)
               and isinstance(peak, float) else "-")
            + f"; peak torque {s['peak_torque_nm']:.4g} N·m; misses {s['misses']}, lost "
            f"Feedbacks {s['lost_feedback_periods']}; torque off "
            + ("acknowledged" if axis.torque_off_acknowledged else "NOT acknowledged"))
    lines.append(f"group: {res.stop_reason}: {res.message}")
    return "\n".join(lines)


def run_lockstep_command(args: argparse.Namespace) -> int:
    """``hil run FILE --lockstep`` (module docstring)."""
    for name, default in _REFUSED.items():
        if getattr(args, name, default) != default:
            raise ParameterError(f"{_flag(name)}: not with --lockstep (a multi-axis lockstep run "
                                 "has no real bus, real-time options or recording yet)")
    cfg = load_any_config(args.config)
    if not isinstance(cfg, MultiAxisConfig):
        raise ParameterError("--lockstep: for multi-axis files ([[axis]] tables); one axis runs "
                             "in lockstep with `hil demo --lockstep` or offline with `hil sim`")
    tel = cfg.axes[0].run.telemetry
    if tel.enabled and tel.rrd and not getattr(args, "no_telemetry", False):
        raise ParameterError(f"telemetry.rrd = {tel.rrd!r}: a multi-axis run over the wire "
                             "records no telemetry yet (--no-telemetry runs it without; "
                             "`hil sim --rrd` records the simulation)")
    if args.duration is not None:
        cfg = cfg.with_duration(args.duration)
    with StopFlag() as stop:
        res, _ = run_lockstep_file(cfg, stop=stop)
    if args.json:
        print(json.dumps({"mode": "lockstep, in-process group bus", **res.summary()}, indent=2))
    else:
        print(summary_text(res, cfg.source))
    if res.stop_reason is StopReason.INTERRUPTED:
        print("hil run: interrupted (torque off on every axis)", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not res.ok:
        print(f"hil run: {res.stop_reason}: {res.message}", file=sys.stderr)
    return res.exit_code
