"""Sweeps: many simulated cases from one file, batched, on a process pool or a Dask cluster.

``hil sweep SWEEP.toml`` (:mod:`hil.cli.sweep`). The sweep file and its cases:
:mod:`hil.sweep.spec`; the engines: :mod:`hil.sweep.engine`; the results table:
:mod:`hil.sweep.table`; the plot: :mod:`hil.sweep.plot`; the batched simulator they run:
:mod:`hil.batch.simulate`. See docs/sweeps.md.
"""

from __future__ import annotations

from hil.sweep.engine import SweepSummary, run_batch, run_sweep
from hil.sweep.spec import Axis, SweepError, SweepSpec, load_sweep, parse_sweep
from hil.sweep.table import ResultsTable, read_rows

__all__ = [
    "Axis",
    "ResultsTable",
    "SweepError",
    "SweepSpec",
    "SweepSummary",
    "load_sweep",
    "parse_sweep",
    "read_rows",
    "run_batch",
    "run_sweep",
]
