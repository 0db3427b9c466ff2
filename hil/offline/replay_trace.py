"""The files of a recorded CAN trace for ``hil replay``: its rotated parts, read lazily, and
where it ends early.

A trace rotated by ``--log-can-max-mb`` is one run in several files: ``FILE``, then
``<stem>.001<suffix>``, ``<stem>.002<suffix>``... (:func:`trace_parts`). :class:`TraceFrames`
reads them in order as one stream of frames, one file open at a time, and notes in
:attr:`TraceFrames.truncated` how the trace was cut short when the files say so:

- a ``.blf`` part shorter than its header says (python-can's reader stops silently at the
  cut: half a file would otherwise replay as a shorter run);
- the last part ends in a partial record: its reader fails after some frames (a candump
  ``.log`` cut mid-line), or its last frame has fewer data bytes than its DLC (an ``.asc`` cut
  mid-line); the frames before it are kept.

A reader failing in an earlier part, or before any frame, is an unreadable trace
(:class:`~hil.errors.ConfigError`). That the recorded *run* is whole (it ends with the host's
torque-off) is the replay's check (:mod:`hil.offline.replay`), whatever the format.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import can

from hil.errors import ConfigError

__all__ = ["TraceFrames", "iter_trace", "read_trace", "trace_parts"]


def _part_name(first: Path, k: int) -> Path:
    """The name of part ``k`` (``k`` >= 1) of the trace ``first``, as drivers.trace writes it."""
    return first.with_name(f"{first.stem}.{k:03d}{first.suffix}")


def _numbered(first: Path) -> dict[int, Path]:
    """The files next to ``first`` named as its rotated parts, by number."""
    pattern = re.compile(re.escape(first.stem) + r"\.(\d{3,})" + re.escape(first.suffix) + "$")
    found: dict[int, Path] = {}
    for q in first.parent.iterdir():
        m = pattern.match(q.name)
        if m is not None and q.is_file():
            found[int(m.group(1))] = q
    return found


def trace_parts(path: str | Path) -> list[Path]:
    """The files of the trace whose first part is ``path``, in order.

    ``path`` and the parts ``--log-can-max-mb`` rotated it into: ``<stem>.001<suffix>``,
    ``<stem>.002<suffix>``..., consecutive, up to the first missing number (a trace that
    did not rotate is ``[path]``).

    Raises
    ------
    ConfigError
        ``path`` does not exist, or a part is missing while later ones exist.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"trace: {p} does not exist")
    parts = [p]
    while (nxt := _part_name(p, len(parts))).is_file():
        parts.append(nxt)
    numbered = _numbered(p)
    later = sorted(k for k in numbered if k > len(parts))
    if later:
        missing = _part_name(p, len(parts))
        raise ConfigError(
            f"trace: part {missing} is missing, but {numbered[later[0]].name} exists: the run "
            f"after the gap cannot be replayed from the state before it (restore "
            f"{missing.name}, or move the later parts away to replay {p.name} .. "
            f"{parts[-1].name})")
    return parts


def part_of(p: Path) -> str | None:
    """If ``p`` is named as a later part of an existing first part, a note saying so."""
    m = re.match(r"(.+)\.(\d{3,})$", p.stem)
    if m is None:
        return None
    first = p.with_name(m.group(1) + p.suffix)
    if not first.is_file():
        return None
    return (f"{p.name} is part {int(m.group(2))} of the trace {first.name}: replayed alone, "
            f"without the periods before it, it cannot match; give {first.name} to replay the "
            "whole run")


def _blf_cut(p: Path) -> str:
    """Why the ``.blf`` file ``p`` is shorter than its header says, or ""."""
    if p.suffix.lower() != ".blf":
        return ""
    try:
        reader = can.BLFReader(str(p))
    except Exception:  # not even a header: the reader says so when the frames are read
        return ""
    try:
        declared = int(reader.file_size)
    finally:
        reader.stop()
    actual = p.stat().st_size
    if 0 < actual < declared:
        return (f"{p.name} is {actual:,} bytes, its BLF header says {declared:,}: the file was "
                "cut short")
    return ""


def _partial(frame: can.Message) -> bool:
    """A classic frame with fewer data bytes than its DLC: a record cut mid-line."""
    return not frame.is_fd and not frame.is_remote_frame and len(frame.data) < frame.dlc


class TraceFrames:
    """The frames of a trace's files, in order; iterable again and again (each pass reads the
    files anew, lazily). :attr:`truncated` says, after a pass, how the files end early."""

    def __init__(self, paths: Iterable[str | Path]) -> None:
        self.paths = [Path(p) for p in paths]
        #: How the trace is cut short ("" if the files look whole); set by each pass.
        self.truncated = ""

    def __iter__(self) -> Iterator[can.Message]:
        self.truncated = ""
        last = len(self.paths) - 1
        for k, p in enumerate(self.paths):
            if not p.is_file():
                raise ConfigError(f"trace: {p} does not exist")
            cut = _blf_cut(p)
            count = 0
            held: can.Message | None = None  # one frame behind: the last may be partial
            try:
                with can.LogReader(str(p)) as reader:
                    for frame in reader:
                        if held is not None:
                            yield held
                        held = frame
                        count += 1
            except Exception as err:  # each reader has its own errors (BLFParseError, ...)
                if k != last or count == 0:
                    raise ConfigError(
                        f"trace: cannot read {p}: {type(err).__name__}: {err}") from err
                cut = cut or (f"{p.name} ends in a partial record after {count:,} frames "
                              f"({type(err).__name__}: {err})")
            if held is not None:
                if k == last and _partial(held):
                    cut = cut or (f"{p.name} ends in a partial record (its last frame has "
                                  f"{len(held.data)} of {held.dlc} data bytes)")
                else:
                    yield held
            if cut:
                self.truncated = cut
                if k != last:  # a rotated part cut short: what follows it is not this run's
                    return


def iter_trace(paths: Iterable[str | Path]) -> Iterator[can.Message]:
    """The frames of the files ``paths``, in order, read lazily (one file open at a time).

    Raises
    ------
    ConfigError
        A file is missing or not a trace python-can reads.
    """
    return iter(TraceFrames(paths))


def read_trace(path: str | Path) -> list[can.Message]:
    """Every frame of a python-can trace (``.blf``, ``.asc``, ``.log``...), in file order:
    all its parts if it rotated (:func:`trace_parts`). In memory: ``replay_trace`` streams.

    Raises
    ------
    ConfigError
        The file is missing, a part is missing, or a file is not a trace python-can reads.
    """
    return list(iter_trace(trace_parts(path)))
