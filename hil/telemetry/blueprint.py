"""The viewer layout a servo engineer opens a run on (sent with every recording).

Top to bottom: position against reference (measured wide and pale, reference thin on top)
and the tracking error in counts; the n sub-period torques, the parameter estimates in three
groups (A-part, B-part, one plot per load term: no series flattens another) and trace P; the timing
figures (reply latency, slack, wake-up and compute time) next to misses and torque
clamping; and a tab row with the event log, the error in rad, the adaptive error signals,
the model-reference input v, bus counters, drive state and the run's configuration. The
time panel starts on the control-time timeline.

Every plot's name carries the unit of its series (docs/telemetry.md, "The viewer"): the
viewer has no axis label of its own, so the view's title is where a unit is read. One unit
per plot, and series of one magnitude: trace P (estimator coordinates) and v (rad) have
plots of their own, so neither flattens the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import rerun as rr
import rerun.blueprint as rrb

from drivers.protocol import DriveState
from hil.telemetry import paths

__all__ = [
    "ARM_VIEW_NAME",
    "GROUP_AXIS_VIEWS",
    "LOAD_TERM_NAMES",
    "SERIES_STYLES",
    "VIEW_NAMES",
    "SeriesStyle",
    "group_blueprint",
    "group_view_names",
    "series_lines",
    "servo_blueprint",
]


@dataclass(frozen=True, slots=True)
class SeriesStyle:
    """How one scalar path is drawn: RGB(A) colour, line width (ui points), zoomed-out summary.

    ``aggregation`` is what the viewer shows when several samples fall on one pixel:
    ``"Max"`` keeps latency spikes and misses visible, ``"Min"`` the worst slack,
    ``"MinMax"`` the envelope of fast signals (the default here; the viewer's own
    default is ``"Average"``, which hides spikes). ``step`` draws held values (misses,
    state) as steps.
    """

    color: tuple[int, int, int] | tuple[int, int, int, int]  # RGB or RGBA
    width: float = 1.5
    aggregation: Literal["Average", "Max", "Min", "MinMax"] = "MinMax"
    step: bool = False


#: Fixed colours for the standard paths (the rest get the viewer's own palette).
SERIES_STYLES: dict[str, SeriesStyle] = {
    # The measured position wide and pale under a thin, dark reference (the viewer draws
    # the series of a view in path order, reference last): both stay visible where they
    # coincide, the usual case of a servo that tracks.
    paths.SERVO_REFERENCE: SeriesStyle((214, 90, 0), 1.5),
    paths.SERVO_POSITION: SeriesStyle((120, 175, 225), 6.0),
    paths.SERVO_ERROR: SeriesStyle((214, 39, 40)),
    paths.SERVO_ERROR_COUNTS: SeriesStyle((214, 39, 40)),
    paths.ADAPTIVE_TRACE_P: SeriesStyle((23, 190, 207)),
    paths.ADAPTIVE_V: SeriesStyle((188, 189, 34)),
    paths.ADAPTIVE_MR_ERROR: SeriesStyle((227, 119, 194)),
    paths.ADAPTIVE_PREDICTION_ERROR: SeriesStyle((140, 86, 75)),
    paths.TIMING_REPLY_LATENCY_US: SeriesStyle((148, 103, 189), 2.0, "Max"),
    paths.TIMING_SLACK_US: SeriesStyle((44, 160, 44), 1.5, "Min"),
    paths.TIMING_WAKE_LATENCY_US: SeriesStyle((140, 86, 75), 1.0, "Max"),
    paths.TIMING_COMPUTE_US: SeriesStyle((127, 127, 127), 1.0, "Max"),
    paths.TIMING_MISS: SeriesStyle((230, 0, 120), 1.5, "Max", step=True),
    paths.DRIVE_CONSECUTIVE_MISSES: SeriesStyle((255, 127, 14), 1.5, "Max", step=True),
    paths.DRIVE_CLAMPED: SeriesStyle((188, 189, 34), 1.5, "Max", step=True),
    paths.DRIVE_STATE: SeriesStyle((31, 119, 180), 1.5, "Max", step=True),
}


def series_lines(path: str) -> rr.SeriesLines:
    """The static ``SeriesLines`` logged once at ``path``: legend name and style.

    The legend name is the last path component; standard paths get
    :data:`SERIES_STYLES`, others only the name (viewer palette, min/max envelope).
    """
    name = path.rstrip("/").rsplit("/", 1)[-1]
    style = SERIES_STYLES.get(path)
    if style is None:
        return rr.SeriesLines(names=name, aggregation_policy="MinMax")
    return rr.SeriesLines(
        names=name,
        colors=style.color,
        widths=style.width,
        aggregation_policy=style.aggregation,
        interpolation_mode="StepAfter" if style.step else "Linear",
    )

#: The load terms a law may estimate, one plot each (Coulomb ~ 10 would flatten a bias ~ 0.01):
#: :data:`hil.adaptive.friction.LOAD_TERMS`, written here because importing hil.adaptive
#: costs the recorder's process seconds (scipy); tests/test_telemetry.py holds them equal.
LOAD_TERM_NAMES: tuple[str, ...] = ("bias", "coulomb", "viscous")

#: Names of the views of :func:`servo_blueprint`, in layout order.
VIEW_NAMES: tuple[str, ...] = (
    "Position (rad): measured wide, reference thin on top",
    "Tracking error (counts)",
    "Torques u1..un (N·m)",
    "Estimates Â: a_k (pure numbers)",
    "Estimates B̂: b (rad/(N·m))",
    *(f"Load term {term} (rad)" for term in LOAD_TERM_NAMES),
    "Trace P (pure number)",
    "Timing (µs)",
    "Misses and clamping (0/1, count)",
    "Events",
    "Tracking error (rad)",
    "Adaptive errors (rad)",
    "Model-reference input v (rad)",
    "Bus counters (frames)",
    # the codes of drivers.protocol.DriveState (a CiA 402 drive's state is mapped to them)
    "Drive state (" + ", ".join(f"{s.value} {s.name.lower()}" for s in DriveState) + ")",
    "Configuration",
)


def servo_blueprint() -> rrb.Blueprint:
    """Build the run blueprint.

    Returns
    -------
    rerun.blueprint.Blueprint
        Views named as in :data:`VIEW_NAMES`; the torque and estimate views take every
        ``servo/torque/*`` and ``adaptive/theta/*`` path, so any ``n`` and any number of
        parameters fit.
    """
    names = iter(VIEW_NAMES)
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[paths.SERVO_REFERENCE, paths.SERVO_POSITION],
                ),
                rrb.TimeSeriesView(name=next(names), origin="/",
                                   contents=[paths.SERVO_ERROR_COUNTS]),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name=next(names), origin="/", contents=["servo/torque/**"]),
                # One view per group, so b0 ~ 40 does not flatten a_k ~ 1 or a load term ~ 0.01
                # (laws without named estimates log adaptive/theta/0.. and land in the first).
                rrb.TimeSeriesView(name=next(names), origin="/",
                                   contents=["+ adaptive/theta/**", "- adaptive/theta/b/**",
                                             "- adaptive/theta/load/**"]),
                rrb.TimeSeriesView(name=next(names), origin="/",
                                   contents=["adaptive/theta/b/**"]),
                rrb.Vertical(*(
                    rrb.TimeSeriesView(name=next(names), origin="/",
                                       contents=[paths.estimate_path(term)])
                    for term in LOAD_TERM_NAMES)),
                rrb.TimeSeriesView(name=next(names), origin="/",
                                   contents=[paths.ADAPTIVE_TRACE_P]),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[
                        paths.TIMING_REPLY_LATENCY_US,
                        paths.TIMING_SLACK_US,
                        paths.TIMING_WAKE_LATENCY_US,
                        paths.TIMING_COMPUTE_US,
                    ],
                ),
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[
                        paths.TIMING_MISS,
                        paths.DRIVE_CONSECUTIVE_MISSES,
                        paths.DRIVE_CLAMPED,
                    ],
                ),
                column_shares=[3, 2],
            ),
            rrb.Tabs(
                rrb.TextLogView(name=next(names), origin=paths.EVENTS),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=[paths.SERVO_ERROR]),
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[paths.ADAPTIVE_MR_ERROR, paths.ADAPTIVE_PREDICTION_ERROR],
                ),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=[paths.ADAPTIVE_V]),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=["bus/**"]),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=[paths.DRIVE_STATE]),
                rrb.TextDocumentView(name=next(names), origin=paths.CONFIG),
            ),
            row_shares=[3, 3, 3, 2],
        ),
        rrb.TimePanel(timeline=paths.TIME_TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# --------------------------------------------------------------------------------------------
# Several axes (issue 19, docs/multi_axis.md)
# --------------------------------------------------------------------------------------------

#: The views of each axis's row in :func:`group_blueprint` ("{axis}" is its name).
GROUP_AXIS_VIEWS: tuple[str, ...] = (
    "{axis}: position (rad), measured and reference",
    "{axis}: tracking error (counts)",
    "{axis}: torques u1..un (N·m)",
)
#: The coupled arm's 2-D view in :func:`group_blueprint`.
ARM_VIEW_NAME = "Arm (m): links, tip path against the reference path"


def group_view_names(axes: tuple[str, ...] | list[str], arm: bool) -> tuple[str, ...]:
    """Names of the views of :func:`group_blueprint`, in layout order."""
    names = [v.format(axis=a) for a in axes for v in GROUP_AXIS_VIEWS]
    if arm:
        names.append(ARM_VIEW_NAME)
    return (*names, "Events", "Configuration")


def group_blueprint(axes: tuple[str, ...] | list[str], arm: bool) -> rrb.Blueprint:
    """The layout of a multi-axis run: one row per axis (position against reference, error in
    counts, torques, under ``axes/<name>/``), the arm's 2-D view beside them when the plant
    is the coupled arm, then the event log and the configuration."""
    names = iter(group_view_names(axes, arm))
    rows: list[rrb.Container] = []
    for a in axes:
        def at(path: str, axis: str = a) -> str:
            return paths.axis_path(axis, path)

        rows.append(rrb.Horizontal(
            rrb.TimeSeriesView(name=next(names), origin="/",
                               contents=[at(paths.SERVO_REFERENCE), at(paths.SERVO_POSITION)]),
            rrb.TimeSeriesView(name=next(names), origin="/",
                               contents=[at(paths.SERVO_ERROR_COUNTS)]),
            rrb.TimeSeriesView(name=next(names), origin="/", contents=[at("servo/torque/**")]),
            column_shares=[3, 2, 2],
        ))
    column: rrb.Container = rrb.Vertical(*rows)
    if arm:
        column = rrb.Horizontal(column, rrb.Spatial2DView(name=next(names), origin="arm"),
                                column_shares=[3, 2])
    return rrb.Blueprint(
        rrb.Vertical(
            column,
            rrb.Tabs(rrb.TextLogView(name=next(names), origin=paths.EVENTS),
                     rrb.TextDocumentView(name=next(names), origin=paths.CONFIG)),
            row_shares=[4, 1],
        ),
        rrb.TimePanel(timeline=paths.TIME_TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
