"""The sink protocol and the one address every telemetry server listens on."""

from __future__ import annotations

from typing import Protocol, TypeAlias, runtime_checkable

import rerun as rr

__all__ = ["LOCALHOST", "RerunSink", "TelemetrySink"]

#: The only address any telemetry server listens on.
LOCALHOST = "127.0.0.1"

#: A Rerun SDK sink object accepted by ``RecordingStream.set_sinks``.
RerunSink: TypeAlias = rr.FileSink | rr.GrpcSink | rr.GrpcServerSink


@runtime_checkable
class TelemetrySink(Protocol):
    """What :class:`hil.telemetry.Telemetry` needs from a sink."""

    @property
    def description(self) -> str:
        """Where the data goes, for the run summary (a path or a URL)."""
        ...

    def open(self) -> list[RerunSink]:
        """Start whatever the sink needs (a viewer process) and return the Rerun sinks."""
        ...

    def close(self) -> None:
        """Called once after the recording has been flushed and disconnected. Idempotent."""
        ...
