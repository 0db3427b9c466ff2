"""Every shipped example loads and runs; ``hil sim`` output contract and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
CONFIGS = sorted(EXAMPLES.glob("*.toml"))

JSON_KEYS = {
    "rms_error",
    "max_abs_error",
    "max_abs_u",
    "du_rms",
    "diverged",
    "theta_final",
    "error_units",
    "window_s",
    "periods",
    "law",
    "n",
    "delay_periods",
    "wire",
}


def test_examples_present() -> None:
    names = {p.name for p in CONFIGS}
    assert {
        "mizuno_sec6_n2.toml",
        "mizuno_sec6_n3.toml",
        "dd_motor_mracs.toml",
        "dd_motor_wire.toml",
        "dd_motor_robust_adaptive.toml",
        "dd_motor_robust_pid.toml",
        "dd_motor_robust_mracs_fixed.toml",
        "naive_mrac_plant49.toml",
        "sogo_with_filter.toml",
        "sogo_without_filter.toml",
    } <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_example_loads_and_runs_briefly(path: Path) -> None:
    """Short run (0.6 s): bounded, finite, the stated number of periods."""
    cfg = load_config(path)
    res = simulate(cfg, duration_s=0.6)
    if cfg.control.law == "naive_mrac":
        # The naive MRAC's input blows up by design (see test_sim.py): it must be caught.
        assert res.diverged and "max_abs_u" in res.divergence
        return
    assert not res.diverged, res.divergence
    assert res.periods == round(0.6 / cfg.control.period_s)
    assert res.u.shape == (res.periods, cfg.control.n)
    assert res.rms_error == res.rms_error  # not NaN


def test_hil_sim_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", str(EXAMPLES / "dd_motor_wire.toml"), "--json", "--duration", "0.4"])
    assert code == EXIT_OK
    doc = json.loads(capsys.readouterr().out)
    assert JSON_KEYS <= set(doc)
    assert doc["error_units"] == "rad"
    assert doc["wire"] is True and doc["delay_periods"] == 2
    assert doc["periods"] == 200
    assert len(doc["theta_final"]) == 4


def test_hil_sim_text_summary(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", str(EXAMPLES / "dd_motor_mracs.toml"), "--duration", "0.4"])
    out = capsys.readouterr().out
    assert code == EXIT_OK
    assert "tracking error e = y - y_m over [" in out and "(rad)" in out


def test_hil_sim_bad_config_names_every_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[plant]\npreset = 'DMB1046'\n[control]\nperiod_s = 0\nn = 2\nlwa = 'pid'\n"
        "[sim]\nduration_s = -1\n"
    )
    code = main(["sim", str(bad)])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    for name in ("plant.preset", "control.period_s", "control.lwa", "sim.duration_s"):
        assert name in err


def test_hil_sim_divergence_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "naive.toml"
    cfg.write_text(
        "[plant]\nnum = [1.0, 5.0]\nden = [1.0, 10.0, 35.0, 50.0, 24.0]\n"
        "[control]\nperiod_s = 0.03\nlaw = 'naive_mrac'\n"
        "[control.naive_mrac]\na_star = [1.0, -3.4, 4.335, -2.4565, 0.52200625]\n"
        "[estimator]\ntheta0 = 'ls_fit'\nadaptive = false\n[sim]\nduration_s = 3.0\n"
    )
    code = main(["sim", str(cfg), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == EXIT_FAULT
    assert doc["diverged"] is True


def test_hil_sim_rrd_has_every_period(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--rrd writes one sample per period on each servo path (0.2 s = 100 periods)."""
    from hil.telemetry.readback import read_rrd

    rrd = tmp_path / "sim.rrd"
    code = main(["sim", str(EXAMPLES / "dd_motor_mracs.toml"), "--duration", "0.2",
                 "--rrd", str(rrd), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK and doc["rrd"] == str(rrd)
    back = read_rrd(rrd)
    for path in ("servo/reference", "servo/position", "servo/error", "servo/torque/u1",
                 "servo/torque/u2", "servo/error_counts", "adaptive/theta/a/a1",
                 "adaptive/theta/b/b1_0"):
        assert len(back.scalars[path]) == 100, path
