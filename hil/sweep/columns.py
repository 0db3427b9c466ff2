"""The summary columns of a sweep's results table: what every case reports by its own name.

Read by the table (:mod:`hil.sweep.table`) and by the specification (:mod:`hil.sweep.spec`,
which refuses an axis named like one of them); the estimates' named columns and the units
are the table's (docs/sweeps.md, "Columns").
"""

from __future__ import annotations

__all__ = ["SUMMARY_COLUMNS"]


SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rms_error", "float"),
    ("max_abs_error", "float"),
    ("max_abs_u", "float"),
    ("du_rms", "float"),
    ("diverged", "bool"),
    ("divergence", "str"),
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
