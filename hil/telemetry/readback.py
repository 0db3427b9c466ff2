"""Read a saved run recording back (``rerun.chunk.RrdReader``): for tests and benchmarks.

Gathers, in one pass, the temporal scalars per entity path with both timelines, the
event log, the static text documents (the configuration) and the strings of the
blueprint store, so a test can check paths, sample counts and values against what the
loop recorded.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rerun.chunk import RrdReader

__all__ = ["Readback", "read_rrd"]


@dataclass
class Readback:
    """Everything the tests look at, gathered in one pass over the file."""

    #: entity path (no leading slash) -> list of (period, time_ns, value), temporal scalars
    scalars: dict[str, list[tuple[int, int, float]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    #: (period, time_ns, level, text) of every TextLog row at ``events``
    events: list[tuple[int, int, str, str]] = field(default_factory=list)
    #: static TextDocument texts by entity path
    documents: dict[str, str] = field(default_factory=dict)
    #: every string found in the blueprint store (view names, queries...)
    blueprint_strings: set[str] = field(default_factory=set)
    num_recordings: int = 0

    def series(
        self, path: str
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """``(period, time_ns, value)`` arrays of one path, sorted by period."""
        rows = sorted(self.scalars.get(path, []))
        return (
            np.array([r[0] for r in rows], dtype=np.int64),
            np.array([r[1] for r in rows], dtype=np.int64),
            np.array([r[2] for r in rows], dtype=np.float64),
        )

    def row_counts(self) -> dict[str, int]:
        """Number of temporal scalar rows per entity path."""
        return {path: len(rows) for path, rows in self.scalars.items()}


def _strings(obj: Any, out: set[str]) -> None:
    if isinstance(obj, str):
        out.add(obj)
    elif isinstance(obj, dict):
        for v in obj.values():
            _strings(v, out)
    elif isinstance(obj, list | tuple):
        for v in obj:
            _strings(v, out)


def read_rrd(path: str | Path) -> Readback:
    """Read the first recording (and every blueprint) of an ``.rrd`` file.

    Raises
    ------
    ValueError, OSError
        From the reader, if the file is missing, truncated or holds no recording.
    """
    reader = RrdReader(path)
    out = Readback(num_recordings=len(reader.recordings()))
    for chunk in reader.stream():
        entity = chunk.entity_path.lstrip("/")
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" in names and not chunk.is_static:
            periods = batch.column("period").to_pylist()
            times = batch.column("time").cast("int64").to_pylist()
            values = batch.column("Scalars:scalars").to_pylist()
            for p, t, v in zip(periods, times, values, strict=True):
                assert v is not None and len(v) == 1, f"{entity}: row with {v!r}"
                out.scalars[entity].append((int(p), int(t), float(v[0])))
        if "TextLog:text" in names:
            periods = batch.column("period").to_pylist()
            times = batch.column("time").cast("int64").to_pylist()
            levels = batch.column("TextLog:level").to_pylist()
            texts = batch.column("TextLog:text").to_pylist()
            for p, t, lv, tx in zip(periods, times, levels, texts, strict=True):
                out.events.append((int(p), int(t), lv[0], tx[0]))
        if "TextDocument:text" in names:
            out.documents[entity] = batch.column("TextDocument:text").to_pylist()[-1][0]
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for column in batch.columns:
                if "string" not in str(column.type) and "utf8" not in str(column.type):
                    continue  # view names and queries are strings; skip time columns
                _strings(column.to_pylist(), out.blueprint_strings)
    return out
