"""Run telemetry to Rerun: a non-blocking per-period recorder, sinks and the blueprint.

Typical use by the loop::

    from hil.telemetry import RrdSink, Telemetry

    telemetry = Telemetry(RrdSink("run.rrd"), recording_name="run", n=3, period_s=0.002,
                          config=resolved_config)
    try:
        for i in ...:
            ...  # send the setpoint first, then:
            telemetry.record(i, i * 0.002, {"servo/position": y, ...})
    finally:
        telemetry.close()   # the .rrd is complete on return

See docs/architecture.md#telemetry.
"""

from __future__ import annotations

from hil.telemetry import paths
from hil.telemetry.blueprint import VIEW_NAMES, servo_blueprint
from hil.telemetry.config_text import to_toml
from hil.telemetry.errors import TelemetryError
from hil.telemetry.recorder import EVENT_LEVELS, Telemetry, TelemetryStats
from hil.telemetry.sinks import (
    LOCALHOST,
    MultiSink,
    RrdSink,
    SpawnViewerSink,
    TelemetrySink,
    WebViewerSink,
    display_available,
    make_sink,
    web_viewer_url,
)

__all__ = [
    "EVENT_LEVELS",
    "LOCALHOST",
    "VIEW_NAMES",
    "MultiSink",
    "RrdSink",
    "SpawnViewerSink",
    "Telemetry",
    "TelemetryError",
    "TelemetrySink",
    "TelemetryStats",
    "WebViewerSink",
    "display_available",
    "make_sink",
    "paths",
    "servo_blueprint",
    "to_toml",
    "web_viewer_url",
]
