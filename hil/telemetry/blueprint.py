"""The viewer layout a servo engineer opens a run on (sent with every recording).

Top to bottom: position against reference and the tracking error; the n sub-period
torques, the parameter estimates θ̂ and trace P; the timing figures (reply latency,
slack, wake-up and compute time) next to misses and torque clamping; and a tab row with
the event log, the adaptive error signals, bus counters, drive state and the run's
configuration. The time panel starts on the control-time timeline.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from hil.telemetry import paths

__all__ = ["VIEW_NAMES", "servo_blueprint"]

#: Names of the views of :func:`servo_blueprint`, in layout order.
VIEW_NAMES: tuple[str, ...] = (
    "Position vs reference",
    "Tracking error",
    "Torques u1..un",
    "Estimates θ̂",
    "Covariance trace P, Lyapunov V",
    "Timing (µs)",
    "Misses and clamping",
    "Events",
    "Adaptive errors",
    "Bus counters",
    "Drive state",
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
                rrb.TimeSeriesView(name=next(names), origin="/", contents=[paths.SERVO_ERROR]),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name=next(names), origin="/", contents=["servo/torque/**"]),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=["adaptive/theta/**"]),
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[paths.ADAPTIVE_TRACE_P, paths.ADAPTIVE_V],
                ),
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
                rrb.TimeSeriesView(
                    name=next(names),
                    origin="/",
                    contents=[paths.ADAPTIVE_MR_ERROR, paths.ADAPTIVE_PREDICTION_ERROR],
                ),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=["bus/**"]),
                rrb.TimeSeriesView(name=next(names), origin="/", contents=[paths.DRIVE_STATE]),
                rrb.TextDocumentView(name=next(names), origin=paths.CONFIG),
            ),
            row_shares=[3, 3, 3, 2],
        ),
        rrb.TimePanel(timeline=paths.TIME_TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
