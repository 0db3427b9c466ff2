"""``hil sweep``: the sweep file, its cases, the table, resume and per-case failures."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from hil.sweep import load_sweep, read_rows, run_sweep
from hil.sweep.spec import SweepError
from hil.sweep.table import ResultsTable

EX = Path(__file__).resolve().parent.parent / "examples"

SMALL = f"""
[sweep]
base = "{EX / 'dd_motor_mracs.toml'}"
batch_size = 3

[base.sim]
duration_s = 0.6
metric_start_s = 0.2

[[axis]]
name = "disturbance.load_inertia_factor"
values = [1.0, 2.5]

[[axis]]
name = "estimator.theta0_scale"
distribution = "loguniform"
low = 0.3
high = 3.0
samples = 2
seed = 5

[[axis]]
name = "controller"
[axis.variants.mracs]
"disturbance.load_step_at_s" = 0.0
[axis.variants.pid]
base = "{EX / 'dd_motor_robust_pid.toml'}"
"sim.duration_s" = 0.6
"sim.metric_start_s" = 0.2
"disturbance.load_step_at_s" = 0.0
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_cases_are_the_product_of_the_axes_and_deterministic(tmp_path: Path) -> None:
    spec = load_sweep(_write(tmp_path, SMALL))
    assert spec.num_cases == 2 * 2 * 2
    again = load_sweep(_write(tmp_path, SMALL, "t.toml"))
    draws = np.exp(np.random.default_rng(5).uniform(math.log(0.3), math.log(3.0), 2))
    seen = set()
    for case in range(spec.num_cases):
        p = spec.params(case)
        assert p == again.params(case)
        i, rest = divmod(case, 4)
        j, k = divmod(rest, 2)
        assert p["disturbance.load_inertia_factor"] == [1.0, 2.5][i]
        assert p["estimator.theta0_scale"] == float(draws[j])
        assert p["controller"] == ["mracs", "pid"][k]
        params, cfg = spec.config(case)
        assert params == p
        assert cfg.control.law == ("mracs" if k == 0 else "pid")
        assert cfg.disturbance.load_inertia_factor == [1.0, 2.5][i]
        assert cfg.estimator.theta0_scale == float(draws[j])
        seen.add((i, j, k))
    assert len(seen) == 8
    assert [len(b) for b in spec.batches()] == [3, 3, 2]
    assert list(spec.batches({0, 1, 2, 4})) == [[3, 5], [6, 7]]


BAD = f"""
[sweep]
base = "{EX / 'dd_motor_mracs.toml'}"
[[axis]]
name = "estimator.no_such_field"
values = [1.0, 2.0]
[[axis]]
name = "estimator.p0"
values = []
[[axis]]
name = "estimator.lambda1"
distribution = "gaussian"
samples = 10
[[axis]]
name = "estimator.theta0_scale"
distribution = "uniform"
low = 2.0
high = 1.0
samples = 10
[[axis]]
name = "estimator.lambda2"
values = [0.5, 3.0]
[[axis]]
name = "law"
[axis.variants.a]
"estimator.p0" = 1.0
"""


def test_a_bad_sweep_file_names_every_problem_in_one_error(tmp_path: Path) -> None:
    with pytest.raises(SweepError) as err:
        load_sweep(_write(tmp_path, BAD))
    text = str(err.value)
    assert "6 problem(s)" in text
    assert "axis law: is a column of the results table" in text
    assert "estimator.no_such_field" in text and "unknown" in text
    assert "estimator.p0: values: empty axis" in text
    assert "'gaussian' is not one of uniform, loguniform, normal" in text
    assert "low must be < high" in text
    assert "estimator.lambda2 (values[1] = 3.0)" in text


def test_the_cli_exits_2_on_a_bad_sweep_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                             ) -> None:
    code = main(["sweep", str(_write(tmp_path, BAD)), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("hil sweep: error:") and "Traceback" not in err
    assert "empty axis" in err and "gaussian" in err and "no_such_field" in err
    assert not (tmp_path / "o").exists()


def test_sweep_writes_one_row_per_case_and_resumes(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    sweep = _write(tmp_path, SMALL)
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out), "--json", "--workers", "1",
                 "--no-plot", "--min-group", "1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["cases"] == 8 and doc["ran"] == 8 and doc["failures"] == 0
    assert doc["case_periods"] == 8 * 300 and doc["case_periods_per_s"] > 0
    assert doc["wall_s"] > 0 and doc["scalar_fallback"] == 0
    rows = list(read_rows(doc["table"]))
    assert [r["case"] for r in rows] == list(range(8))
    spec = load_sweep(sweep)
    for r in rows:
        assert r["controller"] == spec.params(r["case"])["controller"]
        assert r["law"] == ("pid" if r["controller"] == "pid" else "mracs")
        assert r["kernel"] == "batched" and r["error"] == "" and r["periods"] == 300
        assert r["rms_error"] > 0
        # θ one named column each (the law's parameter_names); null for the PID, which has none
        theta = [r[f"theta_final_{k}"] for k in ("a1", "a2", "b1_0", "b2_0")]
        assert all((v is None) == (r["law"] == "pid") for v in theta), r
    # resume: drop the middle part; only its cases run again, the others are left alone
    table = ResultsTable(out, spec)
    parts = table.part_files()
    assert len(parts) == 3
    stamps = {p.name: p.stat().st_mtime_ns for p in parts}
    parts[1].unlink()
    del stamps[parts[1].name]
    summary = run_sweep(spec, out, workers=1, plot=False, min_group=1)
    assert summary.ran == 3 and summary.skipped == 5 and summary.cases == 8
    for p in table.part_files():
        if p.name in stamps:
            assert p.stat().st_mtime_ns == stamps[p.name]
    assert list(read_rows(summary.table)) == rows
    # a finished sweep runs nothing
    assert run_sweep(spec, out, workers=1, plot=False, min_group=1).ran == 0


def test_a_case_that_raises_is_a_row_not_the_end_of_the_sweep(tmp_path: Path) -> None:
    text = f"""
[sweep]
base = "{EX / 'dd_motor_mracs.toml'}"
[base.sim]
duration_s = 0.4
metric_start_s = 0.1
[[axis]]
name = "estimator.p0"
distribution = "normal"
mean = 0.05
std = 0.1
samples = 12
seed = 2
"""
    spec = load_sweep(_write(tmp_path, text))
    summary = run_sweep(spec, tmp_path / "out", workers=1, plot=False, min_group=1)
    rows = list(read_rows(summary.table))
    bad = [r for r in rows if r["error"]]
    good = [r for r in rows if not r["error"]]
    draws = np.random.default_rng(2).normal(0.05, 0.1, 12)
    assert {r["case"] for r in bad} == {i for i, d in enumerate(draws) if d <= 0}
    assert bad and good and summary.failures == len(bad)
    for r in bad:
        assert "estimator.p0" in r["error"] and r["rms_error"] is None
    for r in good:
        assert r["rms_error"] is not None and r["periods"] == 200


def test_csv_output_holds_the_same_rows_as_parquet(tmp_path: Path) -> None:
    spec = load_sweep(_write(tmp_path, SMALL))
    a = run_sweep(spec, tmp_path / "pq", workers=1, plot=False, fmt="parquet", min_group=1)
    b = run_sweep(spec, tmp_path / "csv", workers=1, plot=False, fmt="csv", min_group=1)
    assert a.table.endswith(".parquet") and b.table.endswith(".csv")
    assert list(read_rows(a.table)) == list(read_rows(b.table, ResultsTable(tmp_path / "csv",
                                                                            spec).cols))


def test_an_out_dir_of_another_sweep_is_refused(tmp_path: Path) -> None:
    spec = load_sweep(_write(tmp_path, SMALL))
    run_sweep(spec, tmp_path / "out", workers=1, plot=False, min_group=1)
    other = load_sweep(_write(tmp_path, SMALL.replace("values = [1.0, 2.5]", "values = [1.0]"),
                              "o.toml"))
    with pytest.raises(SweepError, match="another sweep"):
        run_sweep(other, tmp_path / "out", workers=1, plot=False, min_group=1)


def test_the_plot_is_drawn(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    spec = load_sweep(_write(tmp_path, SMALL))
    summary = run_sweep(spec, tmp_path / "out", workers=1, min_group=1)
    assert summary.plot.endswith("plot.png")
    assert Path(summary.plot).stat().st_size > 5000


HEAT = f"""
[sweep]
base = "{EX / 'dd_motor_mracs.toml'}"
batch_size = 2
plot = {{ x = "plant.inertia_factor", y = "plant.friction_factor", metric = "METRIC" }}
[base.sim]
duration_s = 0.4
metric_start_s = 0.1
[[axis]]
name = "plant.inertia_factor"
values = [1.0, 2.0]
[[axis]]
name = "plant.friction_factor"
values = [0.0, 1.0]
"""


@pytest.mark.parametrize("metric, unit", [("rms_error", "rad"), ("max_abs_u", "N·m"),
                                          ("theta_final_b1_0", "rad/(N·m)")])
def test_the_heat_maps_colour_bar_names_the_metrics_unit(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, metric: str, unit: str) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    labels: list[str] = []
    colorbar = Figure.colorbar

    def spy(self: Figure, *args: object, **kwargs: object) -> object:
        labels.append(str(kwargs.get("label")))
        return colorbar(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Figure, "colorbar", spy)
    spec = load_sweep(_write(tmp_path, HEAT.replace("METRIC", metric)))
    summary = run_sweep(spec, tmp_path / "out", workers=1, min_group=1)
    assert summary.plot.endswith("plot.png")
    assert labels == [f"median {metric} [{unit}]"]


def test_the_csv_table_names_the_estimates_too(tmp_path: Path) -> None:
    spec = load_sweep(_write(tmp_path, SMALL))
    b = run_sweep(spec, tmp_path / "csv", workers=1, plot=False, fmt="csv", min_group=1)
    header = Path(b.table).read_text().splitlines()[0].split(",")
    assert "theta_final_b1_0" in header and "theta_initial_a1" in header
    assert "error_units" not in header and "theta_final" not in header


@pytest.mark.parametrize("path", sorted((EX / "sweeps").glob("*.toml")), ids=lambda p: p.name)
def test_the_example_sweeps_are_valid(path: Path) -> None:
    spec = load_sweep(path)
    assert spec.num_cases >= 40
    for case in (0, spec.num_cases - 1):
        params, cfg = spec.config(case)
        assert set(params) == {a.name for a in spec.axes}
        assert cfg.num_periods > 0


def test_a_part_of_the_earlier_layout_still_merges(tmp_path: Path) -> None:
    """A sweep resumed over a part written before the estimates had named columns (θ as a
    JSON string, the units per row): the merge keeps that part's columns with their types
    beside the new ones, nothing lost, nothing run again."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    spec = load_sweep(_write(tmp_path, SMALL))
    out = tmp_path / "out"
    run_sweep(spec, out, workers=1, plot=False, min_group=1)
    table = ResultsTable(out, spec)
    first = table.part_files()[0]
    old = pq.read_table(first)
    keep = [c for c in old.column_names if not c.startswith(("theta_", "load_", "inertia_"))]
    rows = old.select(keep).to_pylist()
    legacy = pa.Table.from_pylist([{**r, "theta_final": "[-2.0, 1.0]", "error_units": "rad"}
                                   for r in rows])
    m = re.match(r"(cases-\d+-\d+)-", first.name)
    assert m is not None
    first.unlink()
    pq.write_table(legacy, first.with_name(m.group(1) + ".parquet"))  # no checksum: old
    summary = run_sweep(spec, out, workers=1, plot=False, min_group=1)
    assert summary.ran == 0 and not summary.bad_parts
    merged = list(read_rows(summary.table))
    assert [r["case"] for r in merged] == list(range(8))
    assert merged[0]["theta_final"] == "[-2.0, 1.0]" and merged[0]["theta_final_a1"] is None
    assert merged[6]["law"] == "mracs"  # a case of a part in the new layout
    assert merged[6]["theta_final"] is None and merged[6]["theta_final_a1"] is not None
