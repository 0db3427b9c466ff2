"""``hil sim --rrd`` of a multi-axis file: every axis's series under its own path, the arm.

Each axis's series are the single-axis recording's (:func:`hil.cli.sim.rrd_columns`, the
same values) under ``axes/<name>/`` (:func:`hil.telemetry.paths.axis_path`), in one
recording with :func:`hil.telemetry.blueprint.group_blueprint` (a row per axis). On the
coupled arm also its 2-D view under ``arm/`` (metres, base at the origin, the horizontal
plane): the reference path of the tip and the path it took (static line strips), and, every
:data:`ARM_EVERY` periods on the time timelines, the links base - elbow - tip and the tip.
A group stop is logged as an error event naming the axis and the reason.
"""

from __future__ import annotations

import math

import numpy as np

from hil.multiaxis.sim import MultiSimResult

__all__ = ["ARM_EVERY", "write_group_rrd"]

#: The arm's links are logged every this many periods (50 Hz at T = 2 ms: the viewer's
#: animation, not a measurement; the joint series have every period).
ARM_EVERY = 10


def write_group_rrd(result: MultiSimResult, path: str) -> str:
    """Log a simulated group to a Rerun ``.rrd`` file; returns where the data went.

    Raises :class:`ImportError` if hil.telemetry (rerun) is missing, and
    :class:`hil.telemetry.TelemetryError` if the file could not be written.
    """
    import rerun as rr

    from hil.cli.sim import rrd_columns, rrd_row
    from hil.telemetry import RrdSink, Telemetry, paths
    from hil.telemetry.blueprint import group_blueprint

    cfg = result.config
    columns: list[str] = []
    for a in cfg.axes:
        columns.extend(paths.axis_path(a.name, c) for c in rrd_columns(result.axes[a.name], a.run))
    tel = Telemetry(
        RrdSink(path),
        recording_name=f"hil sim {cfg.source}",
        n=cfg.n,
        period_s=cfg.period_s,
        config=cfg.to_dict(),
        columns=columns,
        blueprint=False,  # the group's own layout, below
        wait_when_full=True,
    )
    try:
        rec = tel.recording
        rec.send_blueprint(group_blueprint(list(cfg.names), result.arm is not None),
                           make_active=True, make_default=True)
        runs = [result.axes[a.name] for a in cfg.axes]
        for i in range(result.periods):
            row: list[float] = []
            for r in runs:
                row.extend(rrd_row(r, i))
            tel.record_row(i, i * cfg.period_s, row)
        if result.faulted:
            last = max(result.periods - 1, 0)
            tel.log_event(last, last * cfg.period_s,
                          f"group stop: axis {result.fault_axis}: {result.fault_reason}",
                          "ERROR")
        arm = result.arm
        if arm is not None:
            rec.log(paths.ARM_TIP_REFERENCE,
                    rr.LineStrips2D([arm.tip_ref], colors=[(214, 90, 0)], radii=0.002),
                    static=True)
            rec.log(paths.ARM_TIP_PATH,
                    rr.LineStrips2D([arm.tip], colors=[(120, 175, 225)], radii=0.004),
                    static=True)
            l1 = arm.params.link1.length_m
            q1 = runs[0].y_true if runs[0].y_true is not None else runs[0].y
            for i in range(0, result.periods, ARM_EVERY):
                rec.set_time(paths.TIME_TIMELINE, duration=i * cfg.period_s)
                rec.set_time(paths.PERIOD_TIMELINE, sequence=i)
                elbow = (l1 * math.cos(float(q1[i])), l1 * math.sin(float(q1[i])))
                tip = (float(arm.tip[i, 0]), float(arm.tip[i, 1]))
                rec.log(paths.ARM_LINKS, rr.LineStrips2D([np.array([(0.0, 0.0), elbow, tip])],
                                                         colors=[(60, 60, 60)], radii=0.01))
                rec.log(paths.ARM_TIP, rr.Points2D([tip], colors=[(31, 119, 180)], radii=0.015))
    finally:
        tel.close()
    tel.raise_if_failed()
    return tel.description
