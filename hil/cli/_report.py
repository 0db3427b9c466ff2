"""End-of-run summary for ``hil run`` and ``hil demo`` (text for people, JSON for machines)."""

from __future__ import annotations

import json
from typing import Any

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import unit_label
from hil.cli import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK
from hil.realtime.loop import StopReason
from hil.realtime.runner import RunOutcome

__all__ = ["exit_code", "print_outcome", "summary_dict"]


def summary_dict(outcome: RunOutcome, *, period_s: float | None = None,
                 **extra: Any) -> dict[str, Any]:
    """The run's figures; errors in encoder counts and rad, torque in N·m, latencies in µs.

    The tracking error covers every period of the run: ``error_window_s`` is [0, periods·T)
    when the period ``period_s`` is given (docs/units.md).
    """
    out: dict[str, Any] = dict(outcome.result.summary())
    for key in ("rms_error", "max_abs_error"):  # the shared names of hil.results
        counts = out.get(f"{key}_counts")
        out[f"{key}_rad"] = None if counts is None else counts * RAD_PER_COUNT
    if period_s is not None:
        out["error_window_s"] = [0.0, outcome.result.periods * period_s]
    out["telemetry"] = outcome.telemetry
    out["telemetry_rows"] = outcome.telemetry_rows
    out["telemetry_error"] = outcome.telemetry_error
    out["telemetry_rows_dropped"] = outcome.telemetry_rows_dropped
    out["telemetry_files"] = list(outcome.telemetry_files)
    out["bus"] = outcome.client_counters
    out["misses_by_cause"] = outcome.misses_by_cause
    out["feedback_rejected"] = outcome.feedback_rejected
    out["realtime_priority"] = outcome.realtime_priority
    out["telemetry_process"] = outcome.telemetry_process
    out["events"] = outcome.result.events
    out["live_changes"] = list(outcome.live_changes)
    out["control_socket"] = outcome.control_socket
    out["units"] = {"error": "counts (655,360 per rev) and rad", "torque": "N·m",
                    "latency": "µs", "window": "s"}
    out.update(extra)
    return out


def exit_code(outcome: RunOutcome) -> int:
    """0 completed, 130 stopped by a signal, 1 any fault (a telemetry write failure too)."""
    if outcome.telemetry_error:
        return EXIT_FAULT
    reason = outcome.result.stop_reason
    if reason in (StopReason.COMPLETED, StopReason.STOPPED):
        return EXIT_OK
    if reason in (StopReason.INTERRUPTED, StopReason.TERMINATED):
        return EXIT_INTERRUPTED
    return EXIT_FAULT


def _fmt(stats: dict[str, float]) -> str:
    return (f"median {stats['median_us']:.0f} / p99 {stats['p99_us']:.0f} / "
            f"p99.9 {stats['p999_us']:.0f} / max {stats['max_us']:.0f} µs")


def print_outcome(outcome: RunOutcome, *, as_json: bool, period_s: float | None = None,
                  **extra: Any) -> None:
    """Print the summary to stdout."""
    s = summary_dict(outcome, period_s=period_s, **extra)
    if as_json:
        print(json.dumps(s, indent=2, sort_keys=True, default=str))
        return
    res = outcome.result
    head = f"run: {s['stop_reason']} after {s['periods']} periods"
    lines = [head if res.ok else f"{head} ({s['message']})"]
    if s["fault_reason"] is not None:
        lines.append(f"drive supervision: {s['fault_reason']} (docs/supervision.md)")
    if s["fault_code"] is not None:
        lines.append(f"drive fault code: {s['fault_code']}")
    if s["rms_error_counts"] is not None and not res.ok and res.periods < 10:
        # a figure over a handful of periods of a failed run reads as "RMS 0.0 counts": no
        lines.append(f"tracking error: the run stopped after {res.periods} periods, too few "
                     "to judge (see --json for the figures)")
    elif s["rms_error_counts"] is not None:
        window = s.get("error_window_s")
        over = f" over [{window[0]:g}, {window[1]:g}) s" if window else " over the whole run"
        lines.append(f"tracking error{over}: RMS {s['rms_error_counts']:.1f} counts "
                     f"({s['rms_error_rad']:.3g} rad), max {s['max_abs_error_counts']:.1f} "
                     f"counts ({s['max_abs_error_rad']:.3g} rad)")
    lines.append(f"peak torque: {s['peak_torque_nm']:.3f} N·m"
                 + (f", torque step RMS {s['torque_step_rms_nm']:.4g} N·m (period to period)"
                    if s.get("torque_step_rms_nm") is not None else ""))
    lines.append(f"misses: {s['misses']} reported by the drive, {s['overruns']} local overruns")
    if s["lost_feedback_periods"]:
        lines.append(f"lost Feedback: {s['lost_feedback_periods']} periods run on the law's "
                     "prediction (one period each, no estimator update)")
    causes = s["misses_by_cause"]
    if causes is not None:
        lines.append(f"misses by cause: {causes['host_late']} host late, "
                     f"{causes['emulator_stall']} drive/emulator stalled, "
                     f"{causes['transport']} lost or corrupt on the transport")
    rejected = s["feedback_rejected"]
    if rejected and any(rejected.values()):
        lines.append(f"feedback rejected (never applied): {rejected['duplicate']} duplicate, "
                     f"{rejected['older']} older, {rejected['jump']} unconfirmed jump")
    if res.periods:
        lines.append(f"reply latency: {_fmt(s['reply_latency'])}")
        lines.append(f"compute: {_fmt(s['compute'])}")
        lines.append("control thread: " + (f"SCHED_FIFO {outcome.realtime_priority}"
                                           if outcome.realtime_priority else
                                           "normal scheduling (timing.realtime_priority)"))
    bus = s["bus"]
    lines.append(f"bus: {bus['tx']} frames sent, {bus['rx']} received, "
                 f"{bus['crc_errors']} CRC errors, {bus['lost_feedback']} feedback lost")
    if outcome.live_changes:
        lines.append(f"live changes: {len(outcome.live_changes)} applied ("
                     + ", ".join(f"{c['name']} at period {c['period']}"
                                 for c in outcome.live_changes[:5])
                     + (", ..." if len(outcome.live_changes) > 5 else "") + ")")
    for key, value in extra.items():
        if key in ("theta_initial", "theta_final") and "estimates" in extra:
            continue  # printed by name below
        if key == "estimates":
            est = value
            names = list(est)
            lines.append("estimates (name, at the start, at the end, unit):")
            width = max((len(n) for n in names), default=0)
            for name in names:
                e = est[name]
                unit = unit_label(e["unit"], "rad", "N·m")
                lines.append(f"  {name:<{width}}  {e['initial']:>12.6g}  {e['final']:>12.6g}"
                             f"  {unit}")
            continue
        if key == "load_final" and isinstance(value, dict):
            lines.append("load terms at the end: " + ", ".join(
                f"{k} {v:.6g}" for k, v in value.items()))
            continue
        if isinstance(value, float):
            lines.append(f"{key}: {value:.6g}")
            continue
        lines.append(f"{key}: {value}")
    if outcome.telemetry:
        # Rows are periods plus the run's last auxiliary window (hil.realtime.period_log): say
        # what the user asks, whether every period is in the file.
        if not outcome.telemetry_rows_dropped and outcome.telemetry_rows >= res.periods:
            recorded = f"all {res.periods} periods"
        else:
            recorded = (f"{outcome.telemetry_rows} rows written, "
                        f"{outcome.telemetry_rows_dropped} dropped")
        lines.append(f"telemetry: {outcome.telemetry} ({recorded})")
    if outcome.telemetry_error:
        lines.append(f"TELEMETRY FAULT: {outcome.telemetry_error} "
                     f"({outcome.telemetry_rows_dropped} periods not written)")
    print("\n".join(lines))
