"""The local process pool and a Dask LocalCluster give the same table for the same sweep."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.sweep import load_sweep, read_rows, run_sweep

EX = Path(__file__).resolve().parent.parent / "examples"

SWEEP = f"""
[sweep]
base = "{EX / 'dd_motor_mracs.toml'}"
batch_size = 4

[base.sim]
duration_s = 0.5
metric_start_s = 0.1

[[axis]]
name = "disturbance.load_inertia_factor"
values = [1.0, 4.0]

[[axis]]
name = "estimator.theta0_scale"
distribution = "uniform"
low = 0.4
high = 2.0
samples = 3
seed = 11

[[axis]]
name = "sim.wire"
values = [false, true]
"""


@pytest.mark.timeout(180)
def test_local_pool_and_dask_localcluster_tables_are_equal(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    sweep = tmp_path / "s.toml"
    # the wire model needs d = 2; the direct one keeps the file's d = 1
    sweep.write_text(SWEEP +
                     '\n[base.control]\ndelay_periods = 2\n')
    spec = load_sweep(sweep)
    assert spec.num_cases == 12
    local = run_sweep(spec, tmp_path / "local", engine="local", workers=2, plot=False,
                      min_group=1)
    dask = run_sweep(spec, tmp_path / "dask", engine="dask", workers=2, plot=False,
                     dask_processes=False, min_group=1)
    a = list(read_rows(local.table))
    b = list(read_rows(dask.table))
    assert [r["case"] for r in a] == list(range(12))
    assert a == b
    assert local.failures == dask.failures == 0
    assert {r["kernel"] for r in a} == {"batched"}
    assert {r["wire"] for r in a} == {False, True}
