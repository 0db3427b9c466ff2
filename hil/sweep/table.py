"""The results table of a sweep: one row per case, written batch by batch.

Layout under ``--out DIR`` (``out/NAME`` by default)::

    out/NAME/sweep.json         what sweep this is (its digest, checked on resume)
    out/NAME/parts/cases-F-L.parquet one file per finished batch (F, L: first and last case)
    out/NAME/results.parquet    all parts merged, in case order within each part
    out/NAME/plot.png           the sweep's plot

Parquet through pyarrow; where pyarrow is absent, the same files as ``.csv``. A part is
written to a temporary name and renamed, so a crash never leaves half a part: on restart the
cases of the finished parts are skipped (:meth:`ResultsTable.done_cases`). Rows stream: a part
holds one batch, and merging reads one part at a time.

Columns: ``case``; one per axis (its dotted name; variant axes: the variant label; lists as
JSON); then the ``hil sim --json`` summary (``rms_error``, ``max_abs_error``, ``max_abs_u``,
``du_rms``, ``diverged``, ``divergence``, ``theta_final`` (JSON list), ``error_units``,
``input_units``, ``window_start_s``, ``window_end_s``, ``periods``, ``clamped_periods``,
``law``, ``n``, ``delay_periods``, ``wire``), any further summary keys as JSON in ``extra``,
``kernel`` (``batched``/``scalar``) and ``error`` (empty, or what the case raised; its summary
columns are then null). ``realtime_factor`` is left out: it is a wall-clock figure, and the
table is the same whichever engine or machine ran it.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.sweep.spec import Axis, SweepError, SweepSpec

__all__ = ["SUMMARY_COLUMNS", "ResultsTable", "have_pyarrow", "make_row", "read_rows"]

SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rms_error", "float"),
    ("max_abs_error", "float"),
    ("max_abs_u", "float"),
    ("du_rms", "float"),
    ("diverged", "bool"),
    ("divergence", "str"),
    ("theta_final", "str"),
    ("error_units", "str"),
    ("input_units", "str"),
    ("window_start_s", "float"),
    ("window_end_s", "float"),
    ("periods", "int"),
    ("clamped_periods", "int"),
    ("law", "str"),
    ("n", "int"),
    ("delay_periods", "int"),
    ("wire", "bool"),
    ("extra", "str"),
    ("kernel", "str"),
    ("error", "str"),
)
_SUMMARY_KEYS = {name for name, _ in SUMMARY_COLUMNS} | {"window_s"}


def have_pyarrow() -> bool:
    """True if pyarrow can be imported (Parquet output)."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def columns(axes: Sequence[Axis]) -> list[tuple[str, str]]:
    """(name, kind) of every column, in order."""
    return [("case", "int"), *((ax.name, ax.column_kind) for ax in axes), *SUMMARY_COLUMNS]


def _param(value: Any, kind: str) -> Any:
    if kind == "str" and not isinstance(value, str):
        return json.dumps(value)
    if kind == "float":
        return float(value)
    return value


def _finite(x: Any) -> Any:
    return x if not isinstance(x, float) or math.isfinite(x) else None


def make_row(case: int, params: Mapping[str, Any], axes: Sequence[Axis],
             summary: Mapping[str, Any] | None, kernel: str, error: str) -> dict[str, Any]:
    """One table row (see the module docstring); ``summary`` None for a case that raised."""
    row: dict[str, Any] = {"case": case}
    for ax in axes:
        row[ax.name] = _param(params[ax.name], ax.column_kind)
    if summary is None:
        for name, _ in SUMMARY_COLUMNS:
            row[name] = None
        row["divergence"] = ""
    else:
        for name, _ in SUMMARY_COLUMNS:
            row[name] = summary.get(name)
        w = summary.get("window_s") or [None, None]
        row["window_start_s"], row["window_end_s"] = w[0], w[1]
        row["theta_final"] = json.dumps([float(x) for x in summary.get("theta_final", [])])
        extra = {k: v for k, v in summary.items() if k not in _SUMMARY_KEYS}
        row["extra"] = json.dumps(extra, sort_keys=True, default=repr) if extra else ""
        for name in ("rms_error", "max_abs_error", "max_abs_u", "du_rms"):
            row[name] = _finite(float(row[name])) if row[name] is not None else None
    row["kernel"] = kernel
    row["error"] = error
    return row


def _arrow_schema(cols: Sequence[tuple[str, str]]) -> Any:
    import pyarrow as pa

    types = {"float": pa.float64(), "int": pa.int64(), "bool": pa.bool_(), "str": pa.string()}
    return pa.schema([(name, types[kind]) for name, kind in cols])


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _from_csv(text: str, kind: str) -> Any:
    if text == "" and kind != "str":
        return None
    if kind == "float":
        return float(text)
    if kind == "int":
        return int(text)
    if kind == "bool":
        return text == "True"
    return text


class ResultsTable:
    """The part files of one sweep under ``out_dir`` (see the module docstring)."""

    def __init__(self, out_dir: str | Path, spec: SweepSpec, *, fmt: str | None = None) -> None:
        self.out = Path(out_dir)
        self.spec = spec
        self.cols = columns(spec.axes)
        self.fmt = fmt or ("parquet" if have_pyarrow() else "csv")
        self.parts = self.out / "parts"
        self.parts.mkdir(parents=True, exist_ok=True)
        meta = self.out / "sweep.json"
        info = {"source": spec.source, "digest": spec.digest, "cases": spec.num_cases}
        if meta.exists():
            try:
                old = json.loads(meta.read_text())
            except (OSError, ValueError) as err:
                raise SweepError(f"{meta}: unreadable ({err})") from err
            if old.get("digest") != spec.digest:
                raise SweepError(
                    f"{self.out}: holds the results of another sweep ({old.get('source')}); "
                    "give another --out (or remove the directory)"
                )
        else:
            meta.write_text(json.dumps(info, indent=2) + "\n")

    # ------------------------------------------------------------------ parts
    def part_files(self) -> list[Path]:
        """Finished parts, ordered by their first case."""
        files = [p for p in self.parts.iterdir()
                 if p.name.startswith("cases-") and p.suffix in (".parquet", ".csv")]
        return sorted(files, key=lambda p: (int(p.name.split("-")[1]), p.name))

    def write_part(self, rows: Sequence[Mapping[str, Any]]) -> Path:
        """Write one finished batch atomically; returns the part's path."""
        rows = sorted(rows, key=lambda r: r["case"])
        first, last = rows[0]["case"], rows[-1]["case"]
        path = self.parts / f"cases-{first:09d}-{last:09d}.{self.fmt}"
        tmp = path.with_name(path.name + ".tmp")
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = _arrow_schema(self.cols)
            table = pa.Table.from_pylist([dict(r) for r in rows], schema=schema)
            pq.write_table(table, tmp)
        else:
            with tmp.open("w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow([name for name, _ in self.cols])
                for r in rows:
                    w.writerow([_csv_value(r.get(name)) for name, _ in self.cols])
        os.replace(tmp, path)
        return path

    def done_cases(self) -> set[int]:
        """Cases already in a finished part (skipped on resume)."""
        done: set[int] = set()
        for p in self.part_files():
            for row in read_rows(p, self.cols, columns_only=("case",)):
                done.add(int(row["case"]))
        return done

    def iter_rows(self) -> Iterator[dict[str, Any]]:
        """Every row of every finished part (one part in memory at a time)."""
        for p in self.part_files():
            yield from read_rows(p, self.cols)

    def merge(self) -> Path:
        """Write ``results.parquet`` (or ``.csv``) from the parts; returns its path."""
        target = self.out / f"results.{self.fmt}"
        tmp = target.with_name(target.name + ".tmp")
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = _arrow_schema(self.cols)
            with pq.ParquetWriter(tmp, schema) as writer:
                for p in self.part_files():
                    rows = list(read_rows(p, self.cols))
                    writer.write_table(pa.Table.from_pylist(rows, schema=schema))
        else:
            with tmp.open("w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow([name for name, _ in self.cols])
                for row in self.iter_rows():
                    w.writerow([_csv_value(row.get(name)) for name, _ in self.cols])
        os.replace(tmp, target)
        return target


def read_rows(path: str | Path, cols: Sequence[tuple[str, str]] | None = None, *,
              columns_only: Sequence[str] | None = None) -> Iterator[dict[str, Any]]:
    """Rows of a part or results file (Parquet or CSV) as dicts."""
    p = Path(path)
    if p.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(p, columns=list(columns_only) if columns_only else None)
        yield from table.to_pylist()
        return
    kinds = dict(cols or ())
    with p.open(newline="", encoding="utf-8") as fh:
        for raw in csv.DictReader(fh):
            names = columns_only or list(raw)
            yield {k: _from_csv(raw[k], kinds.get(k, "str")) for k in names}
