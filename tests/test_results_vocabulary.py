"""One vocabulary (issue 20): hil sim --json, hil demo --json and the sweep's Parquet report
the shared figures under the same names (hil.results), with consistent values for the same
law, and the Parquet carries each column's unit once, in its schema."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hil.cli import EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG
from hil.results import NAMED_FIELDS, RESULT_FIELDS, named_column, shared_keys
from hil.sweep import load_sweep, read_rows, run_sweep
from hil.sweep.table import column_units

EXPECTED = {"periods", "error_window_s", "rms_error_rad", "max_abs_error_rad",
            "rms_error_counts", "max_abs_error_counts", "peak_torque_nm", "torque_step_rms_nm",
            "theta_initial",
            "theta_final", "estimates", "inertia_initial_kg_m2", "inertia_implied_kg_m2",
            "inertia_true_kg_m2", "load_final"}


def _json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    assert main(argv) == EXIT_OK
    doc: dict[str, object] = json.loads(capsys.readouterr().out)
    return doc


def test_sim_and_demo_share_their_names(capsys: pytest.CaptureFixture[str]) -> None:
    sim = _json(["sim", str(DEMO_CONFIG), "--duration", "0.6", "--json"], capsys)
    demo = _json(["demo", "--lockstep", "--duration", "0.6", "--no-telemetry", "--json"],
                 capsys)
    assert EXPECTED <= set(RESULT_FIELDS)
    assert shared_keys(sim) & shared_keys(demo) == EXPECTED
    assert set(sim) <= set(RESULT_FIELDS), set(sim) - set(RESULT_FIELDS)  # every key named
    # the same quantity in the same unit: counts and rad agree within each output
    for doc in (sim, demo):
        rms_rad = float(doc["rms_error_rad"])  # type: ignore[arg-type]
        rms_counts = float(doc["rms_error_counts"])  # type: ignore[arg-type]
        assert rms_counts == pytest.approx(rms_rad * 655360 / (2 * 3.141592653589793))
    est_sim = sim["estimates"]
    est_demo = demo["estimates"]
    assert isinstance(est_sim, dict) and isinstance(est_demo, dict)
    assert list(est_sim) == list(est_demo)


def test_the_sweep_table_uses_the_same_names_and_units_once(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The demo's law swept over two inertias: each estimate is one float column named
    like ``hil sim --json``'s ``estimates`` and ``load_final`` (theta_final_b0,
    load_final_bias_nm), with the values hil sim prints for the same case, and every unit in
    the Arrow schema, none in a row."""
    sweep = tmp_path / "s.toml"
    sweep.write_text(f"""
[sweep]
base = "{DEMO_CONFIG}"
batch_size = 1
[base.sim]
duration_s = 0.6
metric_start_s = 0.3  # what hil sim --duration 0.6 makes of the demo's window
[[axis]]
name = "plant.inertia_factor"
values = [1.0, 2.0]
""")
    spec = load_sweep(sweep)
    summary = run_sweep(spec, tmp_path / "out", workers=1, plot=False, min_group=1)
    schema = pq.read_schema(summary.table)
    units = column_units(summary.table)
    rows = list(read_rows(summary.table))
    assert [r["case"] for r in rows] == [0, 1] and not any(r["error"] for r in rows)
    # no per-row unit strings and no JSON-encoded estimates
    assert not {"error_units", "input_units"} & set(schema.names)
    assert all(not isinstance(v, str) or not v.startswith("[") for r in rows for v in r.values())
    sim = _json(["sim", str(DEMO_CONFIG), "--duration", "0.6", "--json"], capsys)
    est = sim["estimates"]
    load = sim["load_final"]
    assert isinstance(est, dict) and isinstance(load, dict)
    named = {named_column("theta_final", n) for n in est} | {
        named_column("theta_initial", n) for n in est} | {
        named_column("load_final", k) for k in load}
    axes = {a.name for a in spec.axes}
    for name in schema.names:  # every column is an axis, a vocabulary name or a named entry
        assert name in axes or name in RESULT_FIELDS or name in named, name
    assert named <= set(schema.names)
    assert schema.field("theta_final_b0").type == "double"
    # units: resolved to the motor's, once per column, in the field metadata
    assert units["rms_error"] == units["max_abs_error"] == "rad"
    assert units["max_abs_u"] == units["du_rms"] == "N·m"
    assert units["theta_final_a1"] == "1" and units["theta_final_b0"] == "rad/(N·m)"
    assert units["theta_final_bias"] == "rad"  # a load entry of θ: output units (eq. 36)
    assert units["load_final_bias_nm"] == units["load_final_coulomb_nm"] == "N·m"
    assert units["load_final_viscous_nm_s_per_rad"] == "N·m·s/rad"
    assert units["inertia_true_kg_m2"] == "kg·m²" and units["window_start_s"] == "s"
    # case 0 is the demo's own configuration: its row holds what hil sim printed
    row = rows[0]
    for n, e in est.items():
        assert row[named_column("theta_final", n)] == pytest.approx(e["final"], rel=1e-9)
        assert row[named_column("theta_initial", n)] == pytest.approx(e["initial"], rel=1e-9)
    for k, v in load.items():
        assert row[named_column("load_final", k)] == pytest.approx(v, rel=1e-9)
    assert row["rms_error"] == pytest.approx(sim["rms_error_rad"], rel=1e-9)
    assert rows[1]["inertia_true_kg_m2"] == pytest.approx(2.0 * float(
        sim["inertia_true_kg_m2"]))  # type: ignore[arg-type]
    assert set(NAMED_FIELDS) <= set(RESULT_FIELDS)
