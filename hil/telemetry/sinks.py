"""Where a run's telemetry goes: an ``.rrd`` file, a spawned native viewer, a web viewer.

Every server is bound to 127.0.0.1 (docs/architecture.md#safety). The SDK's own ``rr.spawn()``
and ``rr.serve_web_viewer()`` listen on 0.0.0.0 and cannot be told otherwise, so the
viewer and web-viewer sinks start the ``rerun`` CLI themselves with ``--bind 127.0.0.1``
and stream to it with a gRPC client sink (docs/architecture.md#telemetry).

A sink is opened once by :class:`hil.telemetry.Telemetry`, which attaches the Rerun sinks
it returns to its own :class:`rerun.RecordingStream`; after the last data has been
flushed, ``close()`` finalises it (the ``.rrd`` footer is written by the recording's
disconnect). Combine sinks with :class:`MultiSink`; :func:`make_sink` builds one from
the CLI options ``--rrd FILE | --spawn | --serve-web``.
"""

from __future__ import annotations

import os
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import rerun as rr

from hil.telemetry.errors import TelemetryConfigError, TelemetryError
from hil.telemetry.sinks_base import LOCALHOST, RerunSink, TelemetrySink
from hil.telemetry.viewers import (
    SpawnViewerSink,
    WebViewerSink,
    display_available,
    free_local_port,
    rerun_executable,
)

__all__ = [
    "LOCALHOST",
    "MultiSink",
    "RerunSink",
    "RrdSink",
    "SpawnViewerSink",
    "TelemetrySink",
    "WebViewerSink",
    "display_available",
    "free_local_port",
    "make_sink",
    "rerun_executable",
    "web_viewer_url",
]


class RrdFrames:
    """Walks the message frames of an ``.rrd`` file as it grows, to the last complete one.

    The file is a 12-byte stream header, then messages of a 16-byte header (kind, length:
    two little-endian u64) and their payload; an ``End`` message (kind 0) and a 32-byte tail
    close a finalised file. Reading only the headers, incrementally, costs a few µs per
    message. :attr:`boundary` is the end of the last complete message: cutting the file there
    always leaves a readable recording.
    """

    STREAM_HEADER = 12
    FRAME_HEADER = 16
    TAIL = 32

    def __init__(self, path: Path) -> None:
        self.path = path
        self.boundary = 0
        self.ended = False

    def advance(self) -> int:
        """Follow the frames written so far; returns :attr:`boundary`."""
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if self.boundary == 0:
                if size < self.STREAM_HEADER:
                    return 0
                self.boundary = self.STREAM_HEADER
            while not self.ended and self.boundary + self.FRAME_HEADER <= size:
                f.seek(self.boundary)
                kind, length = struct.unpack("<QQ", f.read(self.FRAME_HEADER))
                end = self.boundary + self.FRAME_HEADER + length
                if end > size:
                    break
                self.boundary = end
                self.ended = kind == 0
            if self.ended and size >= self.boundary + self.TAIL:
                self.boundary = size
        return self.boundary

    def complete(self) -> bool:
        """Whether the file is finalised: every frame whole, the ``End`` frame and its tail."""
        self.advance()
        return self.ended and self.boundary == self.path.stat().st_size


class RrdSink:
    """Write the recording to an ``.rrd`` file (complete, with footer, after ``close``).

    Parameters
    ----------
    path : str or Path
        File to write; parent directories are created; an existing file is replaced.
    max_bytes : int or None
        Rotate at about this size: the file is finalised and the recording goes on in
        ``<stem>.001<suffix>``, ``<stem>.002<suffix>``... (each readable on its own; a file
        can pass the limit by one batch). ``None``: one file.
    reserve_bytes : int
        Free space the file's filesystem must keep: opening needs twice this much, and the
        recording stops cleanly (file finalised, a telemetry fault reported) when less is left.
    free_bytes : callable, optional
        ``free_bytes(directory) -> int``, the free space (injectable for tests;
        ``shutil.disk_usage`` by default).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        max_bytes: int | None = None,
        reserve_bytes: int = 1 << 20,
        free_bytes: Callable[[Path], int] | None = None,
    ) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise TelemetryConfigError(f"rrd max size must be > 0 bytes, got {max_bytes}")
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.reserve_bytes = reserve_bytes
        self._free_bytes = free_bytes or (lambda d: shutil.disk_usage(d).free)
        #: Whether ``free_bytes`` was given (a test's filesystem: only this process sees it).
        self.free_bytes_injected = free_bytes is not None
        self.files: list[Path] = []
        self._good_bytes = 0
        self._frames: RrdFrames | None = None

    @property
    def description(self) -> str:
        extra = len(self.files) - 1
        return str(self.path) + (f" (+{extra} rotated file{'s' * (extra > 1)})" if extra > 0
                                 else "")

    @property
    def current(self) -> Path:
        """The file being written."""
        return self.files[-1] if self.files else self.path

    def open(self) -> list[RerunSink]:
        """Check the free space and start the first file.

        Raises
        ------
        TelemetryError
            The directory cannot be created or its filesystem has less than twice the reserve.
        """
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            free = self._free_bytes(self.path.parent)
        except OSError as err:
            raise TelemetryError(f"cannot write {self.path}: {err.strerror or err}") from err
        if free < 2 * self.reserve_bytes:
            raise TelemetryError(
                f"cannot write {self.path}: {free / 1e3:.0f} kB free on its filesystem, "
                f"telemetry needs at least {2 * self.reserve_bytes / 1e6:.1f} MB")
        self.files = [self.path]
        self._good_bytes = 0
        self._frames = RrdFrames(self.path)
        return [rr.FileSink(self.path)]

    def written(self) -> str | None:
        """After a flush: follow the complete frames; a problem message if space runs out."""
        assert self._frames is not None
        self._good_bytes = self._frames.advance()
        free = self._free_bytes(self.path.parent)
        if free < self.reserve_bytes:
            return (f"filesystem nearly full ({free / 1e3:.0f} kB free, reserve "
                    f"{self.reserve_bytes / 1e3:.0f} kB)")
        return None

    def should_rotate(self) -> bool:
        return self.max_bytes is not None and self._good_bytes >= self.max_bytes

    def part(self, k: int) -> Path:
        """The path of file ``k`` of the recording (0: ``path``; then ``stem.001.rrd``...)."""
        return self.path if k == 0 else self.path.with_name(
            f"{self.path.stem}.{k:03d}{self.path.suffix}")

    def rotate(self) -> list[RerunSink]:
        """The Rerun sink of the next file (setting it finalises the current one)."""
        nxt = self.part(len(self.files))
        self.files.append(nxt)
        self._good_bytes = 0
        self._frames = RrdFrames(nxt)
        return [rr.FileSink(nxt)]

    def recover(self) -> str:
        """After a failed write: cut the file back to its last complete frame (readable)."""
        try:
            good = self._frames.advance() if self._frames is not None else 0
            os.truncate(self.current, good)
        except OSError as err:
            return f"could not cut {self.current} back: {err.strerror or err}"
        return f"{self.current} cut back to {good} bytes of whole frames, readable"

    def verify(self, path: Path | None = None) -> str | None:
        """After finalising: ``None`` if the file (the current one) is complete; otherwise it
        is cut back to its last complete frame and the problem is returned."""
        target = self.current if path is None else path
        try:
            frames = self._frames if path is None and self._frames else RrdFrames(target)
            if frames.complete():
                return None
        except OSError as err:
            return f"cannot check {target}: {err.strerror or err}"
        return f"{target} was not completely written; {self.recover()}"

    def close(self) -> None:
        """Nothing to do: the recording's disconnect writes the footer and closes the file."""


class MultiSink:
    """Send the same recording to several sinks (e.g. an ``.rrd`` file and a web viewer).

    The file checks of :class:`RrdSink` (``written``, rotation, ``recover``) apply to its
    file sinks; on rotation the other sinks are reopened (a viewer keeps its process).
    """

    def __init__(self, *sinks: TelemetrySink) -> None:
        if not sinks:
            raise TelemetryConfigError("MultiSink needs at least one sink")
        self.sinks: tuple[TelemetrySink, ...] = sinks
        self._files = [s for s in sinks if isinstance(s, RrdSink)]
        if self._files:  # the recorder looks these up with getattr: only when they apply
            self.written = self._written
            self.should_rotate = self._should_rotate
            self.rotate = self._rotate
            self.recover = self._recover
            self.verify = self._verify

    @property
    def description(self) -> str:
        return ", ".join(sink.description for sink in self.sinks)

    @property
    def files(self) -> list[Path]:
        return [f for s in self._files for f in s.files]

    def open(self) -> list[RerunSink]:
        opened: list[RerunSink] = []
        for sink in self.sinks:
            opened.extend(sink.open())
        return opened

    def _written(self) -> str | None:
        problems = [p for p in (s.written() for s in self._files) if p]
        return "; ".join(problems) or None

    def _should_rotate(self) -> bool:
        return any(s.should_rotate() for s in self._files)

    def _rotate(self) -> list[RerunSink]:
        out: list[RerunSink] = []
        for sink in self.sinks:
            out.extend(sink.rotate() if isinstance(sink, RrdSink) else sink.open())
        return out

    def _recover(self) -> str:
        return "; ".join(s.recover() for s in self._files)

    @property
    def current(self) -> Path | None:
        return self._files[0].current if self._files else None

    def _verify(self, path: Path | None = None) -> str | None:
        problems = [s.verify(path) for s in self._files if path is None or path in s.files]
        return "; ".join(p for p in problems if p) or None

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()


def make_sink(
    rrd: str | os.PathLike[str] | None = None,
    *,
    spawn: bool = False,
    serve_web: bool = False,
    rrd_max_mb: float | None = None,
) -> TelemetrySink | None:
    """Build the sink for the CLI options ``--rrd FILE [--rrd-max-mb MB]``, ``--spawn``,
    ``--serve-web``.

    Any combination is allowed; returns ``None`` when nothing was asked for.

    Raises
    ------
    TelemetryError
        ``spawn`` without a display.
    """
    sinks: list[TelemetrySink] = []
    if rrd is not None:
        max_bytes = None if rrd_max_mb is None else int(rrd_max_mb * 1e6)
        sinks.append(RrdSink(rrd, max_bytes=max_bytes))
    if spawn:
        sinks.append(SpawnViewerSink())
    if serve_web:
        sinks.append(WebViewerSink())
    if not sinks:
        return None
    return sinks[0] if len(sinks) == 1 else MultiSink(*sinks)


def web_viewer_url(sink: TelemetrySink | None) -> str | None:
    """The browser URL of the web viewer in ``sink`` (alone or in a :class:`MultiSink`)."""
    if isinstance(sink, WebViewerSink):
        return sink.url
    if isinstance(sink, MultiSink):
        for child in sink.sinks:
            url = web_viewer_url(child)
            if url is not None:
                return url
    return None
