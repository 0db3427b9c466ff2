"""The results table of a sweep: one row per case, written batch by batch.

Layout under ``--out DIR`` (``out/NAME`` by default)::

    out/NAME/sweep.json         what sweep this is (its digest, checked on resume)
    out/NAME/parts/cases-F-L-H.parquet one file per finished batch (F, L: first and last case;
                                H: the first 16 hex digits of the SHA-256 of the file's bytes)
    out/NAME/results.parquet    all parts merged, in case order within each part
    out/NAME/plot.png           the sweep's plot

Parquet through pyarrow; where pyarrow is absent, the same files as ``.csv``. Every file is
written atomically (:func:`atomic_write`): to a temporary name, fsync'd, renamed, and the
directory fsync'd, so a crash or a power cut leaves either the whole part or none. A part's
name carries the checksum of its bytes, so one rename commits the data and its checksum
together. On restart every part is verified (:meth:`ResultsTable.scan`): its bytes against the
checksum in its name, then parsed, its cases checked against the range in its name. A part
that fails (0 bytes, a flipped bit, unreadable, cases outside its range) is named, moved aside
to ``PART.bad`` and its cases run again; the cases of the good parts are skipped. Rows stream:
a part holds one batch, and merging reads one part at a time.

Columns (docs/sweeps.md, "Columns"): ``case``; one per axis (its dotted name; variant axes:
the variant label; lists as JSON); then the ``hil sim --json`` summary under its names
(:data:`hil.results.RESULT_FIELDS`): ``rms_error``, ``max_abs_error``, ``max_abs_u``,
``du_rms``, ``diverged``, ``divergence``, ``window_start_s``, ``window_end_s``, ``periods``,
``clamped_periods``, ``law``, ``n``, ``delay_periods``, ``wire``; the named estimates, one
float column each: ``theta_initial_NAME`` and ``theta_final_NAME`` for every entry of the
law's ``parameter_names`` (``theta_final_b0``), ``load_final_TERM`` for the load terms in
physical units (``load_final_bias_nm``); the summary's other scalar figures of the
vocabulary (``inertia_implied_kg_m2``, ``rest_max_abs_error_counts``, ...) as float columns;
any further summary key as JSON in ``extra``; ``kernel`` (``batched``/``scalar``) and
``error`` (empty, or what the case raised; its summary columns are then null).

Units are written once, in the Arrow schema: each field's metadata holds ``unit`` (``rad``,
``N·m``, ``rad/(N·m)``, ``s``...; the plant's own units resolved) and ``description``. A part's
columns are those its rows have (a PID case has no θ); the merged table has the union, in
order of first appearance, null where a case has no such entry. ``realtime_factor`` is left
out: it is a wall-clock figure, and the table is the same whichever engine or machine ran it.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.adaptive.base import estimate_names, unit_label
from hil.results import NAMED_FIELDS, RESULT_FIELDS, named_column, unit_from_name
from hil.sweep.columns import SUMMARY_COLUMNS
from hil.sweep.spec import Axis, SweepError, SweepSpec

__all__ = ["SUMMARY_COLUMNS", "BadPart", "ResultsTable", "atomic_write", "column_units",
           "file_columns", "have_pyarrow", "make_row", "read_rows"]

#: Summary keys a row holds otherwise than by their own name (the units go to the schema).
_SUMMARY_KEYS = ({name for name, _ in SUMMARY_COLUMNS} | {"window_s", "error_units",
                                                           "input_units", *NAMED_FIELDS})
#: Where make_row leaves what write_part turns into named columns and units (not a column).
_NAMED_KEY = "__named__"
#: Distinct laws whose estimate names are kept (the cases of one grid cell share theirs).
_NAMES_CACHE = 256


def have_pyarrow() -> bool:
    """True if pyarrow can be imported (Parquet output)."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def columns(axes: Sequence[Axis]) -> list[tuple[str, str]]:
    """(name, kind) of every fixed column, in order; the named columns
    (``theta_final_b0``...) follow them, as the rows have them."""
    return [("case", "int"), *((ax.name, ax.column_kind) for ax in axes), *SUMMARY_COLUMNS]


def _param(value: Any, kind: str) -> Any:
    if kind == "str" and not isinstance(value, str):
        return json.dumps(value)
    if kind == "float":
        return float(value)
    return value


def _finite(x: Any) -> Any:
    return x if not isinstance(x, float) or math.isfinite(x) else None


def _scalar_figure(key: str, value: Any) -> bool:
    """A further summary figure of the vocabulary that gets a float column of its own."""
    return key in RESULT_FIELDS and (value is None or (
        isinstance(value, int | float) and not isinstance(value, bool)))


def make_row(case: int, params: Mapping[str, Any], axes: Sequence[Axis],
             summary: Mapping[str, Any] | None, kernel: str, error: str) -> dict[str, Any]:
    """One table row (see the module docstring); ``summary`` None for a case that raised.

    The estimates and the units stay under a private key until
    :meth:`ResultsTable.write_part` names them (it knows the sweep's laws)."""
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
        extra = {k: v for k, v in summary.items() if k not in _SUMMARY_KEYS}
        for k in [k for k, v in extra.items() if _scalar_figure(k, v)]:
            v = extra.pop(k)
            row[k] = None if v is None else _finite(float(v))
        row["extra"] = json.dumps(extra, sort_keys=True, default=repr) if extra else ""
        for name in ("rms_error", "max_abs_error", "max_abs_u", "du_rms"):
            row[name] = _finite(float(row[name])) if row[name] is not None else None
        row[_NAMED_KEY] = {
            "error_units": str(summary.get("error_units") or "y"),
            "input_units": str(summary.get("input_units") or "u"),
            **{f: summary[f] for f in NAMED_FIELDS if summary.get(f)},
        }
    row["kernel"] = kernel
    row["error"] = error
    return row


def _resolve(symbol: str, y_unit: str, u_unit: str) -> str:
    """A unit symbol of :mod:`hil.results` written in the case's plant units."""
    return symbol if symbol in ("", "1") else unit_label(symbol, y_unit, u_unit)


_UNIT_SEP = " | "


def _join_units(units: Iterable[str]) -> str:
    """One unit, or where the cases of a sweep differ (a motor and a coefficient plant) each
    of them, sorted, separated by `` | ``."""
    return _UNIT_SEP.join(sorted({u for us in units for u in us.split(_UNIT_SEP) if u}))


def _arrow_schema(cols: Sequence[tuple[str, str]],
                  units: Mapping[str, str] | None = None) -> Any:
    import pyarrow as pa

    types = {"float": pa.float64(), "int": pa.int64(), "bool": pa.bool_(), "str": pa.string()}
    fields = []
    for name, kind in cols:
        meta: dict[str, str] = {}
        unit = (units or {}).get(name, "")
        if unit:
            meta["unit"] = unit
        if name in RESULT_FIELDS:
            meta["description"] = RESULT_FIELDS[name].doc
        fields.append(pa.field(name, types[kind], metadata=meta or None))
    return pa.schema(fields)


def file_columns(path: str | Path) -> list[str]:
    """The column names of a Parquet or CSV part or results file, in order."""
    p = Path(path)
    if p.suffix == ".parquet":
        import pyarrow.parquet as pq

        return list(pq.read_schema(p).names)
    with p.open(newline="", encoding="utf-8") as fh:
        return next(csv.reader(fh), [])


def column_units(path: str | Path) -> dict[str, str]:
    """Column -> unit of a Parquet part or results file (its schema's field metadata);
    empty for a CSV file (it has no schema: docs/sweeps.md)."""
    p = Path(path)
    if p.suffix != ".parquet":
        return {}
    import pyarrow.parquet as pq

    out: dict[str, str] = {}
    for f in pq.read_schema(p):
        unit = (f.metadata or {}).get(b"unit")
        if unit:
            out[f.name] = unit.decode()
    return out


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


_DIGEST_CHARS = 16
_PART_RE = re.compile(r"^cases-(\d+)-(\d+)(?:-([0-9a-f]{16}))?\.(parquet|csv)$")


def _fsync_dir(directory: Path) -> None:
    """fsync a directory, so a rename in it survives a power cut (POSIX; no-op elsewhere)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # a file system that cannot fsync a directory (Windows, some FUSE)
    finally:
        os.close(fd)


def _commit(tmp: Path, target: Path) -> None:
    """fsync ``tmp``, rename it to ``target``, fsync the directory."""
    with tmp.open("rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, target)
    _fsync_dir(target.parent)


def atomic_write(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically: temporary file, fsync, rename, fsync dir."""
    tmp = target.with_name(target.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)
    _fsync_dir(target.parent)


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:_DIGEST_CHARS]


@dataclass(frozen=True)
class BadPart:
    """A part that failed verification on resume, and where it was moved."""

    part: str
    reason: str
    moved_to: str
    first_case: int
    last_case: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``bad_parts`` of the ``--json`` summary)."""
        return {"part": self.part, "reason": self.reason, "moved_to": self.moved_to,
                "first_case": self.first_case, "last_case": self.last_case}


class ResultsTable:
    """The part files of one sweep under ``out_dir`` (see the module docstring)."""

    def __init__(self, out_dir: str | Path, spec: SweepSpec, *, fmt: str | None = None) -> None:
        self.out = Path(out_dir)
        self.spec = spec
        self.cols = columns(spec.axes)
        self._fixed = {name for name, _ in self.cols}
        self.fmt = fmt or ("parquet" if have_pyarrow() else "csv")
        self.parts = self.out / "parts"
        #: Parts :meth:`scan` found bad and moved aside (in this process).
        self.bad_parts: list[BadPart] = []
        self._random = {ax.name for ax in spec.axes if ax.kind == "random"}
        self._names: OrderedDict[tuple[Any, ...], tuple[list[str], list[str]]] = OrderedDict()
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
            atomic_write(meta, (json.dumps(info, indent=2) + "\n").encode())
        for stale in self.parts.glob("*.tmp"):  # a write a crash interrupted: never committed
            stale.unlink(missing_ok=True)

    # ------------------------------------------------------------------ parts
    def part_files(self) -> list[Path]:
        """Committed parts, ordered by their first case."""
        files = [(m, p) for p in self.parts.iterdir() if (m := _PART_RE.match(p.name))]
        return [p for m, p in sorted(files, key=lambda mp: (int(mp[0].group(1)), mp[1].name))]

    def estimate_names(self, case: int, size: int) -> tuple[list[str], list[str]]:
        """The names and unit symbols of the ``size`` estimates of ``case``'s law (its
        ``parameter_names``; ``theta0..`` for a law without). The law is built once per
        combination of the grid and variant values (random draws change values, never a
        law's structure), the last :data:`_NAMES_CACHE` kept."""
        params = self.spec.params(case)
        key = (size, *(json.dumps(params[a.name], sort_keys=True) for a in self.spec.axes
                       if a.name not in self._random))
        hit = self._names.get(key)
        if hit is not None:
            self._names.move_to_end(key)
            return hit
        from hil.build.law import build_law

        try:
            _, cfg = self.spec.config(case)
            law: object = build_law(cfg)
        except Exception:  # the case ran, so its law builds; if not, its entries are numbered
            law = None
        names = estimate_names(law, size)
        self._names[key] = names
        if len(self._names) > _NAMES_CACHE:
            self._names.popitem(last=False)
        return names

    def _named(self, rows: Sequence[Mapping[str, Any]]) -> tuple[
            list[dict[str, Any]], list[tuple[str, str]], dict[str, str]]:
        """The rows with their estimates as named columns; the columns and their units."""
        out: list[dict[str, Any]] = []
        extra_cols: dict[str, None] = {}  # in order of first appearance
        units: dict[str, set[str]] = {}
        for r in rows:
            row = dict(r)
            info = row.pop(_NAMED_KEY, None)
            if info is not None:
                y, u = info["error_units"], info["input_units"]
                for name, _ in SUMMARY_COLUMNS:
                    if name in RESULT_FIELDS and RESULT_FIELDS[name].unit:
                        units.setdefault(name, set()).add(
                            _resolve(RESULT_FIELDS[name].unit, y, u))
                for key in row:
                    if key in RESULT_FIELDS and key not in self._fixed:
                        extra_cols[key] = None
                        units.setdefault(key, set()).add(_resolve(RESULT_FIELDS[key].unit, y, u))
                for field in ("theta_initial", "theta_final"):
                    values = info.get(field) or []
                    names, syms = self.estimate_names(int(row["case"]), len(values))
                    for name, sym, v in zip(names, syms, values, strict=True):
                        col = named_column(field, name)
                        row[col] = _finite(float(v))
                        extra_cols[col] = None
                        units.setdefault(col, set()).add(_resolve(sym, y, u))
                for term, v in (info.get("load_final") or {}).items():
                    col = named_column("load_final", term)
                    row[col] = None if v is None else _finite(float(v))
                    extra_cols[col] = None
                    units.setdefault(col, set()).add(unit_from_name(term))
            out.append(row)
        for name, _ in self.cols:
            if name not in units and name in RESULT_FIELDS and RESULT_FIELDS[name].unit:
                units[name] = {RESULT_FIELDS[name].unit}  # no row to resolve it (all raised)
        cols = [*self.cols, *((c, "float") for c in extra_cols)]
        return out, cols, {k: _join_units(v) for k, v in units.items()}

    def _encode(self, rows: Sequence[Mapping[str, Any]], cols: Sequence[tuple[str, str]],
                units: Mapping[str, str]) -> bytes:
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pylist([dict(r) for r in rows],
                                         schema=_arrow_schema(cols, units))
            sink = pa.BufferOutputStream()
            pq.write_table(table, sink)
            return bytes(sink.getvalue().to_pybytes())
        buf = io.StringIO(newline="")
        w = csv.writer(buf)
        w.writerow([name for name, _ in cols])
        for r in rows:
            w.writerow([_csv_value(r.get(name)) for name, _ in cols])
        return buf.getvalue().encode("utf-8")

    def write_part(self, rows: Sequence[Mapping[str, Any]]) -> Path:
        """Write one finished batch atomically, its checksum in its name; returns its path."""
        rows = sorted(rows, key=lambda r: r["case"])
        first, last = rows[0]["case"], rows[-1]["case"]
        named, cols, units = self._named(rows)
        data = self._encode(named, cols, units)
        path = self.parts / f"cases-{first:09d}-{last:09d}-{_digest(data)}.{self.fmt}"
        atomic_write(path, data)
        return path

    def _check(self, path: Path, first: int, last: int, digest: str | None) -> tuple[
            list[int], str]:
        """The cases of one part, or ([], what is wrong with it)."""
        try:
            data = path.read_bytes()
        except OSError as err:
            return [], f"unreadable ({err.strerror or err})"
        if not data:
            return [], "empty (0 bytes)"
        if digest is not None and _digest(data) != digest:
            return [], (f"checksum mismatch (SHA-256 of its {len(data):,} bytes starts "
                        f"{_digest(data)}, its name says {digest}): the file changed after it "
                        "was written")
        try:
            cases = [int(r["case"]) for r in _rows_of(data, path.suffix, self.cols, ("case",))]
        except Exception as err:  # pyarrow's and csv's own errors: the part is unreadable
            return [], f"unreadable ({type(err).__name__}: {err})"
        if not cases or min(cases) != first or max(cases) != last or len(set(cases)) != len(
                cases):
            return [], (f"holds cases {min(cases, default='-')}..{max(cases, default='-')} "
                        f"({len(cases)} rows), its name says {first}..{last}")
        return cases, ""

    def _move_aside(self, path: Path) -> Path:
        dest = path.with_name(path.name + ".bad")
        k = 1
        while dest.exists():
            k += 1
            dest = path.with_name(f"{path.name}.bad{k}")
        os.replace(path, dest)
        _fsync_dir(path.parent)
        return dest

    def scan(self) -> set[int]:
        """Verify every part; move the bad ones aside (:attr:`bad_parts`); return the cases of
        the good ones (skipped on resume)."""
        done: set[int] = set()
        for p in self.part_files():
            m = _PART_RE.match(p.name)
            assert m is not None
            first, last = int(m.group(1)), int(m.group(2))
            cases, problem = self._check(p, first, last, m.group(3))
            if problem:
                moved = self._move_aside(p)
                self.bad_parts.append(BadPart(p.name, problem, moved.name, first, last))
                continue
            done.update(cases)
        return done

    def done_cases(self) -> set[int]:
        """Cases already in a verified part (skipped on resume); bad parts are moved aside."""
        return self.scan()

    def iter_rows(self) -> Iterator[dict[str, Any]]:
        """Every row of every finished part (one part in memory at a time)."""
        for p in self.part_files():
            yield from read_rows(p, self.cols)

    def _merged_columns(self) -> tuple[list[tuple[str, str]], dict[str, str]]:
        """The union of the parts' columns (fixed ones first, then in order of first
        appearance) and their units (each part's schema; a CSV part has no units)."""
        cols = list(self.cols)
        seen = set(self._fixed)
        units: dict[str, list[str]] = {}
        for p in self.part_files():
            for name, unit in column_units(p).items():
                units.setdefault(name, []).append(unit)
            for name, kind in file_kinds(p):
                if name not in seen:
                    seen.add(name)
                    cols.append((name, kind))
        return cols, {k: _join_units(v) for k, v in units.items()}

    def merge(self) -> Path:
        """Write ``results.parquet`` (or ``.csv``) from the parts atomically; its path."""
        target = self.out / f"results.{self.fmt}"
        tmp = target.with_name(target.name + ".tmp")
        cols, units = self._merged_columns()
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = _arrow_schema(cols, units)
            with pq.ParquetWriter(tmp, schema) as writer:
                for p in self.part_files():
                    rows = list(read_rows(p, cols))
                    writer.write_table(pa.Table.from_pylist(rows, schema=schema))
        else:
            with tmp.open("w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow([name for name, _ in cols])
                for p in self.part_files():
                    for row in read_rows(p, cols):
                        w.writerow([_csv_value(row.get(name)) for name, _ in cols])
        _commit(tmp, target)
        return target


def _added_kind(name: str) -> str:
    """The kind of a column beyond the fixed ones (:func:`columns`) in a CSV file, which has
    no schema: a named estimate or a figure of the vocabulary is a float; anything else
    (a column of an earlier version of the table, e.g. ``theta_final`` as JSON) a string."""
    named = any(name.startswith(f + "_") for f in NAMED_FIELDS)
    return "float" if named or (name in RESULT_FIELDS and name not in _SUMMARY_KEYS) else "str"


def file_kinds(path: str | Path) -> list[tuple[str, str]]:
    """(name, kind) of every column of a part or results file: a Parquet file's from its
    schema, a CSV file's from its header (:func:`_added_kind` beyond the fixed columns)."""
    p = Path(path)
    if p.suffix != ".parquet":
        return [(name, _added_kind(name)) for name in file_columns(p)]
    import pyarrow as pa
    import pyarrow.parquet as pq

    def kind(t: Any) -> str:
        if pa.types.is_boolean(t):
            return "bool"
        if pa.types.is_integer(t):
            return "int"
        return "float" if pa.types.is_floating(t) else "str"

    return [(f.name, kind(f.type)) for f in pq.read_schema(p)]


def _kind(kinds: Mapping[str, str], name: str) -> str:
    """A CSV column's kind: given, else that of a column beyond the fixed ones if kinds were
    given at all, else a string."""
    return kinds.get(name) or (_added_kind(name) if kinds else "str")


def _rows_of(data: bytes, suffix: str, cols: Sequence[tuple[str, str]] | None,
             columns_only: Sequence[str] | None) -> Iterator[dict[str, Any]]:
    if suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pq.read_table(pa.BufferReader(data),
                              columns=list(columns_only) if columns_only else None)
        yield from table.to_pylist()
        return
    kinds = dict(cols or ())
    for raw in csv.DictReader(io.StringIO(data.decode("utf-8"), newline="")):
        names = columns_only or list(raw)
        yield {k: _from_csv(raw[k], _kind(kinds, k)) for k in names}


def read_rows(path: str | Path, cols: Sequence[tuple[str, str]] | None = None, *,
              columns_only: Sequence[str] | None = None) -> Iterator[dict[str, Any]]:
    """Rows of a part or results file (Parquet or CSV) as dicts. For CSV, ``cols`` gives the
    kinds of the fixed columns (:func:`columns`); any other column is then a named float
    column. Without it every CSV value is a string."""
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
            yield {k: _from_csv(raw[k], _kind(kinds, k)) for k in names}
