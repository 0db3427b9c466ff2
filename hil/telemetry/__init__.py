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

import importlib
from typing import TYPE_CHECKING, Any

from hil.telemetry import paths  # pure names: no rerun import

if TYPE_CHECKING:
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

#: Where each public name lives. Importing :mod:`hil.telemetry` (or its entity ``paths``) does
#: not import rerun: the loop and the batch simulator use the paths without paying for the SDK;
#: the first use of a name below imports its module (PEP 562).
_LAZY = {
    "VIEW_NAMES": "blueprint",
    "servo_blueprint": "blueprint",
    "to_toml": "config_text",
    "TelemetryError": "errors",
    "EVENT_LEVELS": "recorder",
    "Telemetry": "recorder",
    "TelemetryStats": "recorder",
    "LOCALHOST": "sinks",
    "MultiSink": "sinks",
    "RrdSink": "sinks",
    "SpawnViewerSink": "sinks",
    "TelemetrySink": "sinks",
    "WebViewerSink": "sinks",
    "display_available": "sinks",
    "make_sink": "sinks",
    "web_viewer_url": "sinks",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'hil.telemetry' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"hil.telemetry.{module}"), name)
    globals()[name] = value
    return value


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
