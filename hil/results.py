"""One vocabulary for the figures every command reports (issue 20).

``hil sim --json``, ``hil run`` / ``hil demo --json`` and the sweep table name the same
quantity the same way, with its unit in the key where it is fixed (docs/units.md). This table
is the one place those names and their units are written; :func:`shared_keys` is what
tests/test_results_vocabulary.py holds every output to.

A unit is a symbol (``rad``, ``N·m``, ``s``...) or, for a figure in the plant's own units, one
of the law's unit symbols: ``y`` (the plant's output unit, ``error_units``: rad on a motor
preset), ``u`` (its input unit, ``input_units``: N·m on a motor preset), ``y/u``, ``1``
(a pure number). The sweep table resolves them per case (:mod:`hil.sweep.table`).

A list or mapping of estimates is flattened into one column per entry by
:func:`named_column`: ``theta_final`` and the law's parameter name ``b0`` give
``theta_final_b0``; ``load_final`` and ``bias_nm`` give ``load_final_bias_nm``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["NAMED_FIELDS", "RESULT_FIELDS", "ResultField", "named_column", "shared_keys",
           "tracking_figures", "unit_from_name"]


@dataclass(frozen=True)
class ResultField:
    """A reported figure: its unit and what it is."""

    unit: str
    doc: str


RESULT_FIELDS: dict[str, ResultField] = {
    "periods": ResultField("periods", "control periods run"),
    "error_window_s": ResultField("s", "[t0, t1) of control time the error figures cover"),
    "rms_error_rad": ResultField("rad", "RMS tracking error y - y_m over error_window_s"),
    "max_abs_error_rad": ResultField("rad", "largest |y - y_m| over error_window_s"),
    "rms_error_counts": ResultField("counts", "rms_error_rad in encoder counts (655,360/rev)"),
    "max_abs_error_counts": ResultField("counts", "max_abs_error_rad in encoder counts"),
    "peak_torque_nm": ResultField("N·m", "largest |u_j| commanded"),
    "torque_step_rms_nm": ResultField("N·m", "RMS of u_j(i) - u_j(i-1): the torque's chatter"),
    "theta_initial": ResultField("eq. 36 units", "the estimates at the start, in the order of "
                                                 "the law's parameter_names"),
    "theta_final": ResultField("eq. 36 units", "the estimates at the end, same order"),
    "estimates": ResultField("per entry", "name -> initial, final, unit (the law's names)"),
    "inertia_initial_kg_m2": ResultField("kg·m²", "the inertia the initial estimate implies"),
    "inertia_implied_kg_m2": ResultField("kg·m²", "the inertia the final estimate implies"),
    "inertia_true_kg_m2": ResultField("kg·m²", "the plant's inertia at the end"),
    "load_final": ResultField("N·m, N·m·s/rad", "the load terms' physical values at the end"),
    # the hil sim --json summary (hil.offline.sim.SimResult.summary), in the plant's own units
    "rms_error": ResultField("y", "RMS tracking error y - y_m over window_s, output unit"),
    "max_abs_error": ResultField("y", "largest |y - y_m| over window_s, output unit"),
    "max_abs_u": ResultField("u", "largest |u_j| commanded, input unit"),
    "du_rms": ResultField("u", "RMS of the differences between successive sub-period inputs"),
    "torque_step_rms": ResultField("u", "torque_step_rms_nm of a plant not in N·m"),
    "diverged": ResultField("", "the run was stopped as diverged"),
    "divergence": ResultField("", "why it diverged (empty if it did not)"),
    "error_units": ResultField("", "the unit of the output and error figures (y)"),
    "input_units": ResultField("", "the unit of the input figures (u)"),
    "window_s": ResultField("s", "[t0, t1) of control time the metrics cover"),
    "clamped_periods": ResultField("periods", "periods with an input at the torque limit"),
    "law": ResultField("", "the control law (control.law)"),
    "n": ResultField("", "sub-periods per control period (control.n)"),
    "delay_periods": ResultField("periods", "the loop's delay d (control.delay_periods)"),
    "wire": ResultField("", "the run simulated the drive's double buffer"),
    "rest_max_abs_error_counts": ResultField("counts", "largest |e| at rest after the moves"),
    "realtime_factor": ResultField("", "simulated time / wall-clock time (not in the sweep "
                                       "table: a figure of the machine, not of the case)"),
    # with measurement noise on: the error of the plant's true position (hil sim --json)
    "rms_error_true": ResultField("y", "RMS of y_true - y_m over window_s"),
    "max_abs_error_true": ResultField("y", "largest |y_true - y_m| over window_s"),
    "rms_error_true_counts": ResultField("counts", "rms_error_true in encoder counts"),
    "rest_max_abs_error_true_counts": ResultField("counts", "rest_max_abs_error_counts of "
                                                            "the true position"),
    # the sweep table's own columns (hil.sweep.table)
    "case": ResultField("", "the case's index in the sweep"),
    "window_start_s": ResultField("s", "window_s[0]"),
    "window_end_s": ResultField("s", "window_s[1]"),
    "extra": ResultField("", "further summary keys, as JSON"),
    "kernel": ResultField("", "batched or scalar: which simulator ran the case"),
    "error": ResultField("", "what the case raised (empty if it ran)"),
}

#: Summary entries that hold one value per named estimate (lists in the law's
#: ``parameter_names`` order, or name -> value mappings), written as one column per name.
NAMED_FIELDS: tuple[str, ...] = ("theta_initial", "theta_final", "load_final")

#: Unit suffixes of docs/units.md, longest first: a key ending in one is in that unit.
_SUFFIX_UNITS: tuple[tuple[str, str], ...] = (
    ("_nm_s_per_rad", "N·m·s/rad"),
    ("_kg_m2", "kg·m²"),
    ("_counts", "counts"),
    ("_nm", "N·m"),
    ("_rad", "rad"),
    ("_s", "s"),
)


def named_column(field: str, name: str) -> str:
    """The column of the entry ``name`` of the :data:`NAMED_FIELDS` entry ``field``."""
    return f"{field}_{name}"


def unit_from_name(key: str) -> str:
    """The unit a key names by its suffix (``bias_nm``: N·m), or "" if it names none."""
    for suffix, unit in _SUFFIX_UNITS:
        if key.endswith(suffix):
            return unit
    return ""


def shared_keys(summary: Mapping[str, Any]) -> set[str]:
    """The keys of ``summary`` that are shared figures (in :data:`RESULT_FIELDS`)."""
    return set(summary) & set(RESULT_FIELDS)


def tracking_figures(rms_rad: float, max_rad: float, window_s: tuple[float, float],
                     *, counts_per_rad: float | None) -> dict[str, Any]:
    """The tracking-error figures under their shared names (counts where an encoder is)."""
    out: dict[str, Any] = {"rms_error_rad": rms_rad, "max_abs_error_rad": max_rad,
                           "error_window_s": [float(window_s[0]), float(window_s[1])]}
    if counts_per_rad is not None:
        out["rms_error_counts"] = rms_rad * counts_per_rad
        out["max_abs_error_counts"] = max_rad * counts_per_rad
    return out
