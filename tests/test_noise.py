"""Encoder noise and the current lag in the configuration and the emulator (issue 17 item 4).

``[sim] encoder_noise_counts`` is a seeded Gaussian noise on the *measured* position only;
``[plant] current_lag_s`` sets the preset's current-loop lag. Noise off changes nothing (the
bit-exact tests elsewhere keep passing); noise on is deterministic per seed, the plant's true
position is kept, and ``hil sim --json`` reports the torque step RMS and the error on the true
position.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.units import RAD_PER_COUNT
from firmware_sim.cli import make_plant_factory
from firmware_sim.motor import DMB1045, MotorPlant
from hil.build.config import load_config, parse_config
from hil.build.plant import build_plant, plant_params
from hil.cli import main
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.offline.sim import simulate
from hil.realtime.demo import DEMO_CONFIG

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
MOVE = EXAMPLES / "compare" / "adaptive_move.toml"
PID = EXAMPLES / "compare" / "pid_nominal_move.toml"


def _with(path: Path, duration_s: float = 2.0, **changes: dict[str, Any]) -> RunConfig:
    doc = load_config(path).to_dict()
    doc.pop("source")
    doc["sim"]["duration_s"] = duration_s
    for section, values in changes.items():
        doc.setdefault(section, {}).update(values)
    return parse_config(doc)


def test_noise_off_is_the_default_and_changes_nothing() -> None:
    base = load_config(MOVE).with_duration(1.0)
    zero = _with(MOVE, 1.0, sim={"encoder_noise_counts": 0.0})
    a, b = simulate(base), simulate(zero)
    assert base.sim.encoder_noise_counts == 0.0
    assert np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)
    assert a.y_true is None and a.true_position_figures(base) == {}


def test_encoder_noise_is_seeded_deterministic_and_on_the_measurement_only() -> None:
    cfg1 = _with(PID, sim={"encoder_noise_counts": 2.0, "seed": 3})
    r1, r1b = simulate(cfg1), simulate(cfg1)
    assert np.array_equal(r1.y, r1b.y)  # same seed, same run
    r2 = simulate(_with(PID, sim={"encoder_noise_counts": 2.0, "seed": 4}))
    assert not np.array_equal(r1.y, r2.y)
    assert r1.y_true is not None
    noise = r1.y / RAD_PER_COUNT - np.floor(r1.y_true / RAD_PER_COUNT)
    assert np.allclose(noise, np.round(noise), atol=1e-6)
    assert 1.85 < float(np.std(noise)) < 2.2  # round(2 N(0,1)): std 2.02
    assert abs(float(np.mean(noise))) < 0.15
    # the same noise through [disturbance] output_noise_std in rad: one mechanism
    same = simulate(_with(PID, sim={"seed": 3},
                          disturbance={"output_noise_std": 2.0 * RAD_PER_COUNT}))
    assert np.array_equal(same.y, r1.y)


def test_true_position_figures_and_torque_step() -> None:
    """The true-position error is computed on y_true; the torque step is the RMS of
    u_j(i) − u_j(i−1) over the window; noise raises the PID's torque steps."""
    cfg = _with(PID, sim={"encoder_noise_counts": 1.0, "seed": 1})
    res = simulate(cfg)
    assert res.y_true is not None
    true = res.true_position_figures(cfg)
    e = res.y_true - res.y_m
    assert true["rms_error_true"] == pytest.approx(math.sqrt(float(np.mean(e**2))), rel=1e-12)
    assert true["rest_max_abs_error_true_counts"] is not None
    assert true["rest_max_abs_error_true_counts"] < res.extra["rest_max_abs_error_counts"] + 5
    du = np.diff(res.u, axis=0)
    assert res.torque_step_rms == pytest.approx(math.sqrt(float(np.mean(du**2))), rel=1e-12)
    quiet = simulate(load_config(PID).with_duration(2.0))
    assert res.torque_step_rms > 1.5 * quiet.torque_step_rms


def test_current_lag_from_the_toml() -> None:
    cfg = _with(PID, plant={"current_lag_s": 2e-3})
    assert plant_params(cfg).current_lag_s == 2e-3
    assert plant_params(load_config(PID)).current_lag_s == DMB1045.current_lag_s
    slow = simulate(cfg)
    fast = simulate(load_config(PID).with_duration(2.0))
    assert slow.rms_error > 1.2 * fast.rms_error  # a 2 ms lag costs the PID its phase margin


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"sim": {"encoder_noise_counts": 1.0}, "disturbance": {"output_noise_std": 1e-5}},
         "sim.encoder_noise_counts: give the measurement noise once"),
        ({"sim": {"encoder_noise_counts": -1.0}}, "sim.encoder_noise_counts: must be >= 0"),
        ({"plant": {"current_lag_s": 0.0}}, "plant.current_lag_s: must be > 0"),
        ({"plant": {"current_lag_s": 1e-3, "current_lag": False}},
         "plant.current_lag_s: plant.current_lag = false"),
    ],
)
def test_bad_noise_and_lag_fields_are_named(changes: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.").replace("(", r"\(")):
        _with(PID, **changes)


def test_lag_needs_a_preset() -> None:
    with pytest.raises(ConfigError, match=r"plant\.current_lag_s: sets a motor preset"):
        parse_config({
            "plant": {"num": [1.0], "den": [1.0, 0.0, 0.0], "current_lag_s": 1e-3},
            "control": {"period_s": 0.002, "law": "pid", "pid": {"inertia_kg_m2": 1.0}},
        })


def test_emulator_plant_reads_what_the_simulator_reads() -> None:
    """``python -m firmware_sim --encoder-noise-counts 1 --current-lag-s 1e-3 --seed 9``
    builds the motor hil.build.plant builds from the same TOML values: same readings."""
    cfg = _with(PID, sim={"encoder_noise_counts": 1.0, "seed": 9},
                plant={"current_lag_s": 1e-3})
    emu = make_plant_factory(seed=9, encoder_noise_counts=1.0, current_lag_s=1e-3)(0.002, 2)
    sim = build_plant(cfg)
    assert isinstance(emu, MotorPlant) and emu.params.current_lag_s == 1e-3
    rng = np.random.default_rng(0)
    for _ in range(300):
        u = rng.uniform(-2.0, 2.0, 2).tolist()
        emu.advance(u)
        sim.advance(u)
        assert emu.encoder_counts() == sim.encoder_counts()


def test_emulator_rejects_bad_noise_and_lag(capsys: pytest.CaptureFixture[str]) -> None:
    from firmware_sim.cli import main as emulator_main

    assert emulator_main(["--encoder-noise-counts", "-1", "--duration", "0.01"]) == 2
    assert "encoder noise" in capsys.readouterr().err
    assert emulator_main(["--current-lag-s", "1e-3", "--no-current-lag"]) == 2
    assert "current lag" in capsys.readouterr().err


def test_hil_sim_json_reports_torque_step_and_true_rest_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = MOVE.read_text(encoding="utf-8").replace(
        "wire = true", "wire = true\nencoder_noise_counts = 1.0\nduration_s = 2.0", 1
    ).replace("duration_s = 4.0\n", "", 1)
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(text, encoding="utf-8")
    assert main(["sim", str(noisy), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["torque_step_rms_nm"] > 0.0
    assert doc["rest_max_abs_error_true_counts"] > 0.0
    assert doc["rms_error_true_counts"] == pytest.approx(doc["rms_error_true"] / RAD_PER_COUNT)
    assert main(["sim", str(MOVE), "--json", "--duration", "2"]) == 0
    quiet = json.loads(capsys.readouterr().out)
    assert "torque_step_rms_nm" in quiet and "rest_max_abs_error_true_counts" not in quiet
    assert doc["torque_step_rms_nm"] > quiet["torque_step_rms_nm"]


@pytest.mark.parametrize("seed", [2, 4])
def test_lockstep_run_with_encoder_noise_matches_hil_sim_bit_for_bit(seed: int) -> None:
    """The demo with σ = 1 count over the full protocol equals ``hil sim`` exactly: the
    emulated encoder restarts its seeded noise stream at enable with an exact first reading
    (the host's origin), so the host's relative positions are the simulator's."""
    from hil.realtime.runner import execute, lockstep_drive

    cfg = _with(DEMO_CONFIG, 1.0, sim={"encoder_noise_counts": 1.0, "seed": seed})
    with lockstep_drive(cfg) as (bus, _emulator):
        out = execute(cfg, bus, history_periods=cfg.num_periods)
    sim = simulate(cfg)
    np.testing.assert_array_equal(out.result.position_rad, sim.y)
    np.testing.assert_array_equal(out.result.torque_nm, sim.u)
    assert sim.y_true is not None and sim.y[0] == 0.0
    measured = np.round(sim.y / RAD_PER_COUNT)
    assert np.count_nonzero(measured != np.floor(sim.y_true / RAD_PER_COUNT)) > 100


def test_cia402_lockstep_with_noise_equals_hil_sim_bit_for_bit() -> None:
    """The emulated CiA 402 drive restarts the encoder's noise at OPERATION ENABLED, as our
    protocol's drive does at ENABLE: its lockstep run sees the noise hil sim gives."""
    import dataclasses

    from hil.realtime.runner import execute, lockstep_drive

    cfg = _with(DEMO_CONFIG, 1.0, sim={"encoder_noise_counts": 1.0, "seed": 3})
    cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, protocol="cia402"))
    with lockstep_drive(cfg) as (bus, _emulator):
        out = execute(cfg, bus, history_periods=cfg.num_periods)
    assert out.result.ok, out.result.message
    sim = simulate(cfg)
    np.testing.assert_array_equal(out.result.position_rad, sim.y)
    np.testing.assert_array_equal(out.result.torque_nm, sim.u)


def test_the_cia402_emulator_process_takes_the_noise_and_the_lag() -> None:
    from hil.realtime.drives import cia402_emulator_argv

    cfg = _with(DEMO_CONFIG, 1.0, sim={"encoder_noise_counts": 1.5, "seed": 7})
    argv = cia402_emulator_argv(cfg, transport="pty", pace="realtime", monitor=False)
    assert argv[argv.index("--encoder-noise-counts") + 1] == "1.5"
    assert argv[argv.index("--seed") + 1] == "7"
