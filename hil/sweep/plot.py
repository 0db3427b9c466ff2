"""The plot of a sweep: the metric (default ``rms_error``) over its axes.

* ``x`` (``[sweep.plot] x``, default the first numeric axis) is the horizontal axis.
* If ``[sweep.plot] y`` names a second numeric grid axis: a heat map of the median metric over
  (x, y), one panel per combination of the remaining grid/variant axes.
* Otherwise one line per combination of the other grid and variant axes (e.g. one line per
  law), the median over the Monte Carlo draws at each x; a random x axis gives a scatter and,
  beside it, the empirical distribution (CDF) of the metric per line: the answer as a
  distribution rather than one run.

Every axis and the colour bar name the metric's unit, read from the table's schema (the
field metadata of :mod:`hil.sweep.table`). Diverged cases keep the metric of their truncated
run and are counted in the legend. Needs matplotlib (``pip install matplotlib``); without it
no plot is written and the summary says so.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from hil.results import RESULT_FIELDS
from hil.sweep.spec import Axis, SweepSpec
from hil.sweep.table import column_units, columns, file_columns, read_rows

__all__ = ["plot_sweep"]

_MAX_PANELS = 6


def _median(xs: list[float]) -> float:
    v = sorted(x for x in xs if x is not None and math.isfinite(x))
    if not v:
        return math.nan
    m = len(v) // 2
    return v[m] if len(v) % 2 else 0.5 * (v[m - 1] + v[m])


def _choose(spec: SweepSpec) -> tuple[Axis | None, Axis | None, str]:
    numeric = [a for a in spec.axes if a.column_kind in ("float", "int")]
    by_name = {a.name: a for a in spec.axes}
    x = by_name.get(str(spec.plot.get("x", ""))) or (numeric[0] if numeric else None)
    y = by_name.get(str(spec.plot.get("y", "")))
    metric = str(spec.plot.get("metric", "rms_error"))
    return x, y, metric


def metric_unit(table_path: str | Path, metric: str) -> str:
    """The unit of the column ``metric``: its field metadata in the table's schema, else
    (a CSV table) the unit symbol of :data:`hil.results.RESULT_FIELDS`, else ""."""
    unit = column_units(table_path).get(metric)
    if unit is None and metric in RESULT_FIELDS:
        unit = RESULT_FIELDS[metric].unit
    return unit or ""


def plot_sweep(spec: SweepSpec, table_path: str | Path, out: str | Path) -> str:
    """Draw the sweep's plot into ``out`` (PNG); returns its path or why there is none."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "none (matplotlib is not installed)"
    x_ax, y_ax, metric = _choose(spec)
    others = [a for a in spec.axes
              if a.kind != "random" and a is not x_ax and a is not y_ax]
    want = {"case", metric, "diverged", "error"} | {a.name for a in spec.axes}
    cols = columns(spec.axes)
    groups: dict[tuple[Any, ...], list[tuple[Any, Any, float, bool]]] = defaultdict(list)
    present = [c for c in file_columns(table_path) if c in want]
    for row in read_rows(table_path, cols, columns_only=present):
        if row.get("error"):
            continue
        key = tuple(row[a.name] for a in others)
        xv = row[x_ax.name] if x_ax is not None else 0
        yv = row[y_ax.name] if y_ax is not None else None
        val = row.get(metric)
        groups[key].append((xv, yv, math.nan if val is None else float(val),
                            bool(row.get("diverged"))))
    if not groups:
        return "none (no finished case)"

    # the metric with its unit, as every axis and colour bar of the plot names it
    unit = metric_unit(table_path, metric)
    metric_label = metric + (f" [{unit}]" if unit else "")

    def label(key: tuple[Any, ...]) -> str:
        return ", ".join(f"{a.name}={v}" for a, v in zip(others, key, strict=True)) or "all"

    title = spec.name or Path(spec.source).stem
    if y_ax is not None and x_ax is not None:
        from matplotlib.colors import LogNorm, Normalize

        keys = sorted(groups, key=repr)[:_MAX_PANELS]
        panels = []
        for key in keys:
            xs = sorted({p[0] for p in groups[key]})
            ys = sorted({p[1] for p in groups[key]})
            cells: dict[tuple[Any, Any], list[float]] = defaultdict(list)
            for xv, yv, val, _ in groups[key]:
                cells[(xv, yv)].append(val)
            panels.append((key, xs, ys, [[_median(cells[(xv, yv)]) for xv in xs] for yv in ys]))
        # one colour scale for every panel (log when the values allow), so panels compare
        vals = [v for *_, g in panels for row in g for v in row if math.isfinite(v)]
        lo, hi = (min(vals), max(vals)) if vals else (0.0, 1.0)
        norm = LogNorm(lo, hi) if vals and lo > 0.0 and hi > lo else Normalize(lo, hi)
        fig, axs = plt.subplots(1, len(keys), figsize=(4.5 * len(keys) + 1.5, 4),
                                squeeze=False, constrained_layout=True)
        im = None
        for ax, (key, xs, ys, grid) in zip(axs[0], panels, strict=False):
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], rotation=45)
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
            ax.set_xlabel(x_ax.name)
            ax.set_ylabel(y_ax.name)
            ax.set_title(label(key), fontsize=9)
        if im is not None:
            fig.colorbar(im, ax=list(axs[0]), label=f"median {metric_label}")
    else:
        random_x = x_ax is not None and x_ax.kind == "random"
        ncols = 2 if random_x else 1
        fig, axs = plt.subplots(1, ncols, figsize=(6 * ncols, 4.5), squeeze=False)
        ax = axs[0][0]
        for key in sorted(groups, key=repr):
            pts = groups[key]
            ndiv = sum(p[3] for p in pts)
            lab = label(key) + (f" ({ndiv} diverged)" if ndiv else "")
            if random_x:
                ax.scatter([p[0] for p in pts], [p[2] for p in pts], s=8, label=lab)
                vals = sorted(p[2] for p in pts if math.isfinite(p[2]))
                if vals:
                    axs[0][1].step(vals, [(k + 1) / len(vals) for k in range(len(vals))],
                                   where="post", label=lab)
            else:
                by_x: dict[Any, list[float]] = defaultdict(list)
                for xv, _, val, _ in pts:
                    by_x[xv].append(val)
                xs = sorted(by_x)
                ax.plot(xs, [_median(by_x[v]) for v in xs], marker="o", label=lab)
        ax.set_xlabel(x_ax.name if x_ax is not None else "")
        ax.set_ylabel(metric_label + ("" if random_x else " (median over draws)"))
        if x_ax is not None and x_ax.distribution == "loguniform":
            ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        if random_x:
            cdf = axs[0][1]
            cdf.set_xscale("log")
            cdf.set_xlabel(metric_label)
            cdf.set_ylabel("fraction of cases ≤")
            cdf.grid(True, which="both", alpha=0.3)
            cdf.legend(fontsize=8)
    fig.suptitle(title)
    if not fig.get_constrained_layout():
        fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return str(out)
