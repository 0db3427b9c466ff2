"""``hil sim CONFIG.toml [--json] [--rrd FILE] [--duration S]``: offline closed-loop simulation.

Prints a summary of the run (tracking error in the reference's units over the stated metric
window, peak input, RMS of the sub-period input differences, divergence, final estimates);
``--json`` prints the same as one JSON object. ``--rrd FILE`` also writes the trajectories to
a Rerun recording (with the resolved configuration). Exit codes: 0 ok, 1 the run diverged,
2 bad configuration (every bad field named).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import estimate_names, format_estimates
from hil.build.law import build_law
from hil.cli import command_help
from hil.config.run import RunConfig
from hil.multiaxis.config import MultiAxisConfig, load_any_config
from hil.offline.sim import SimResult, simulate
from hil.results import tracking_figures

__all__ = [
    "jsonable",
    "register",
    "rrd_columns",
    "rrd_row",
    "run",
    "sim_figures",
    "sim_summary",
    "sim_text",
    "write_rrd",
]


def register(subparsers: Any) -> None:
    """Add the ``sim`` subcommand to the ``hil`` parser."""
    p = subparsers.add_parser(
        "sim",
        help=command_help("sim"),
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("config", metavar="CONFIG.toml", help="run configuration (TOML)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--rrd", metavar="FILE", help="also write the run to a Rerun .rrd file")
    p.add_argument(
        "--duration", metavar="S", type=float, help="override sim.duration_s (seconds)"
    )
    p.set_defaults(func=run)


def jsonable(value: Any) -> Any:
    """``value`` as JSON-ready data: numpy numbers as floats, non-finite floats as None."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) or hasattr(value, "dtype"):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def write_rrd(result: SimResult, cfg: RunConfig, path: str) -> str:
    """Log a simulated run to a Rerun ``.rrd`` file through :mod:`hil.telemetry`.

    Returns where the data went. Raises :class:`ImportError` if hil.telemetry is missing.
    """
    from hil.telemetry import RrdSink, Telemetry

    tel = Telemetry(
        RrdSink(path),
        recording_name=f"hil sim {cfg.source}",
        n=result.n,
        period_s=cfg.control.period_s,
        config=cfg.to_dict(),
        columns=rrd_columns(result, cfg),
        wait_when_full=True,  # offline: wait for the writer rather than drop rows
    )
    try:
        for i in range(result.periods):
            tel.record_row(i, float(result.t[i]), rrd_row(result, i))
    finally:
        tel.close()
    tel.raise_if_failed()  # a write failure (disk full, I/O error) is a failure: exit 1
    return tel.description


def rrd_columns(result: SimResult, cfg: RunConfig) -> list[str]:
    """The entity paths of a simulated run's recording, in the order of :func:`rrd_row`."""
    from hil.telemetry import paths

    p = result.theta.shape[1] if result.theta.size else 0
    names, _ = estimate_names(build_law(cfg), p)  # the same paths as a run's (one vocabulary)
    return [
        paths.SERVO_REFERENCE,
        paths.SERVO_POSITION,
        paths.SERVO_ERROR,
        paths.SERVO_ERROR_COUNTS,
        *(paths.torque_path(j) for j in range(1, result.n + 1)),
        *(paths.estimate_path(name) if not name.startswith("theta") else paths.theta_path(k)
          for k, name in enumerate(names)),
        paths.ADAPTIVE_TRACE_P,
    ]


def rrd_row(result: SimResult, i: int) -> list[float]:
    """Period ``i`` of a simulated run, the values of :func:`rrd_columns`."""
    row = [float(result.y_m[i]), float(result.y[i]), float(result.error[i]),
           float(result.error[i]) / RAD_PER_COUNT]
    row.extend(float(v) for v in result.u[i])
    if result.theta.size:
        row.extend(float(v) for v in result.theta[i])
    row.append(float(result.trace_p[i]) if result.trace_p.size else math.nan)
    return row


def _has_encoder(result: SimResult, cfg: RunConfig) -> bool:
    """The plant is a motor preset read in rad by the 655,360 counts/rev encoder."""
    return cfg.plant.preset is not None and result.error_units == "rad"


def sim_figures(result: SimResult, cfg: RunConfig) -> dict[str, Any]:
    """What ``hil sim --json`` adds to :meth:`SimResult.summary`: the torque step RMS and,
    with measurement noise, the error on the plant's true position (docs/units.md)."""
    key = "torque_step_rms_nm" if result.input_units == "N·m" else "torque_step_rms"
    out: dict[str, Any] = {key: result.torque_step_rms}
    true = result.true_position_figures(cfg)
    out.update(true)
    if _has_encoder(result, cfg) and "rms_error_true" in true:
        out["rms_error_true_counts"] = true["rms_error_true"] / RAD_PER_COUNT
    return out


def sim_text(result: SimResult, cfg: RunConfig) -> str:
    """The text summary of ``hil sim`` (one axis)."""
    w0, w1 = result.window_s
    lines = [
        f"hil sim {cfg.source}: law {result.law}, n = {result.n}, d = {result.delay_periods}"
        f"{', wire model' if result.wire else ''}, {result.periods} periods of "
        f"{cfg.control.period_s * 1e3:g} ms ({result.periods * cfg.control.period_s:g} s)",
        f"  tracking error e = y - y_m over [{w0:g}, {w1:g}) s ({result.error_units}): "
        f"rms {result.rms_error:.4g}, max {result.max_abs_error:.4g}" + (
            f" ({result.rms_error / RAD_PER_COUNT:.1f} and "
            f"{result.max_abs_error / RAD_PER_COUNT:.1f} encoder counts)"
            if _has_encoder(result, cfg) else ""),
        f"  input ({result.input_units}): max |u| {result.max_abs_u:.4g}, "
        f"rms sub-period difference {result.du_rms:.4g}, rms period-to-period step "
        f"{result.torque_step_rms:.4g}, clamped periods {result.clamped_periods}",
    ]
    extra = result.extra
    if result.theta_final:
        names, units = estimate_names(build_law(cfg), len(result.theta_final))
        y_unit = result.error_units if result.error_units == "rad" else "y"
        u_unit = result.input_units if result.input_units == "N·m" else "u"
        start = extra.get("theta_initial")
        lines.append("  estimates (name, " + ("at the start, " if start else "")
                     + "at the end, unit):")
        ends = format_estimates(names, result.theta_final, units, indent="    ",
                                y_unit=y_unit, u_unit=u_unit)
        if start and len(start) == len(names):
            width = max(len(n) for n in names)
            ends = [f"    {n:<{width}}  {a:>12.6g}  {line[6 + width:]}"
                    for n, a, line in zip(names, start, ends, strict=True)]
        lines.extend(ends)
    if "inertia_implied_kg_m2" in extra:
        lines.append(
            f"  inertia implied by theta: {extra['inertia_initial_kg_m2']:.5g} at the start, "
            f"{extra['inertia_implied_kg_m2']:.5g} at the end; the plant's "
            f"{extra['inertia_true_kg_m2']:.5g} kg·m²"
        )
    if extra.get("load_final"):
        lines.append("  load terms at the end: " + ", ".join(
            f"{k} {v:.4g}" for k, v in extra["load_final"].items()))
    if extra.get("rest_max_abs_error_counts") is not None:
        lines.append(
            f"  error at rest (from 0.2 s after each move's end): max "
            f"{extra['rest_max_abs_error_counts']:.2f} encoder counts"
        )
    true = result.true_position_figures(cfg)
    if true:
        counts = _has_encoder(result, cfg)
        lines.append(
            f"  measurement noise on: error of the true position rms "
            f"{true['rms_error_true']:.4g}" + (
                f" ({true['rms_error_true'] / RAD_PER_COUNT:.1f} counts)" if counts else "")
            + (f", at rest max {true['rest_max_abs_error_true_counts']:.2f} encoder counts"
               if true.get("rest_max_abs_error_true_counts") is not None else "")
        )
    lines.append(
        "  DIVERGED: " + result.divergence if result.diverged else "  bounded (no divergence)"
    )
    lines.append(f"  simulated {result.realtime_factor:.0f}x real time")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``hil sim``; returns the exit code."""
    cfg = load_any_config(args.config)
    if isinstance(cfg, MultiAxisConfig):  # [[axis]] tables: several axes (docs/multi_axis.md)
        from hil.multiaxis.sim import run_group

        return run_group(cfg, args)
    result = simulate(cfg, duration_s=args.duration)
    summary = sim_summary(result, cfg)
    rrd_note = None
    if args.rrd:
        try:
            rrd_note = write_rrd(result, cfg, args.rrd)
        except ImportError as err:
            rrd_note = f"unavailable (hil.telemetry cannot be imported: {err})"
            print(f"hil sim: --rrd {rrd_note}", file=sys.stderr)
        summary["rrd"] = rrd_note
    if args.json:
        print(json.dumps(jsonable(summary), indent=2))
    else:
        print(sim_text(result, cfg))
        if rrd_note is not None:
            print(f"  recording: {rrd_note}")
    return 1 if result.diverged else 0


def sim_summary(result: SimResult, cfg: RunConfig) -> dict[str, Any]:
    """The ``hil sim --json`` document of one axis (the names of :mod:`hil.results`)."""
    summary = result.summary()
    if _has_encoder(result, cfg):  # docs/units.md: counts beside rad where an encoder exists
        # the shared names of hil.results, as hil run / hil demo report them
        summary.update(tracking_figures(result.rms_error, result.max_abs_error,
                                        result.window_s, counts_per_rad=1.0 / RAD_PER_COUNT))
        summary["peak_torque_nm"] = result.max_abs_u
    if result.theta_final and summary.get("theta_initial"):
        names, units = estimate_names(build_law(cfg), len(result.theta_final))
        if len(summary["theta_initial"]) == len(names):
            summary["estimates"] = {
                n: {"initial": a, "final": b, "unit": u} for n, a, b, u in zip(
                    names, summary["theta_initial"], result.theta_final, units, strict=True)}
    summary.update(sim_figures(result, cfg))
    return summary
