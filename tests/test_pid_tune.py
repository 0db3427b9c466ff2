"""The PID tuner (hil.offline.tune, ``hil tune pid``) on short runs.

It never ends worse than its grid start, the gains it writes reproduce its objective through
the ``hil sim`` path, the plant set scales the motor, and the command works end to end.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hil.build.config import load_config, parse_config
from hil.cli import main
from hil.offline.sim import simulate
from hil.offline.tune import PlantCase, evaluate_pid, plant_set, plant_variant, tune_pid

T = 0.002


def _cfg(duration: float = 1.0) -> dict[str, object]:
    return {
        "plant": {"preset": "DMB1045"},
        "control": {"law": "pid", "period_s": T, "n": 2, "delay_periods": 2,
                    "torque_limit_nm": 30.0},
        "reference": {"kind": "move", "amplitude": 1.0, "move_time_s": 0.6, "dwell_s": 0.4,
                      "start_s": 0.1},
        "sim": {"duration_s": duration, "wire": True},
    }


def test_plant_variant_scales_inertia_and_friction() -> None:
    """plant_set("robust") is the 5 x 3 grid; a variant's motor has J and friction scaled
    (a constant torque accelerates a 5x inertia 5x slower, no friction at 0x)."""
    assert len(plant_set("robust")) == 15 and plant_set("nominal") == (PlantCase(),)
    from hil.build.plant import build_plant

    cfg = parse_config(_cfg())
    plant = build_plant(plant_variant(cfg, PlantCase(5.0, 0.0)))
    nominal = build_plant(plant_variant(cfg, PlantCase(1.0, 0.0)))
    for _ in range(10):
        plant.advance([1.0, 1.0])
        nominal.advance([1.0, 1.0])
    assert plant.output() == pytest.approx(nominal.output() / 5.0, rel=1e-3)


def test_tune_nominal_improves_on_grid_and_written_config_reproduces(tmp_path: Path) -> None:
    """Short runs (1 s, 20 Nelder-Mead evaluations): the tuned objective is <= the grid
    start's, and the configuration ``tuned_config_text`` writes gives the same RMS through
    load_config + simulate (the `hil sim` path) to 1e-12."""
    from hil.offline.tune import max_tune_evaluations, tuned_config_text

    cfg = parse_config(_cfg())
    counted: list[int] = []
    res = tune_pid(cfg, "nominal", max_evaluations=20, on_evaluation=counted.append)
    # the progress bar's total bounds the evaluations, which it sees one by one
    assert counted == list(range(1, res.evaluations + 1))
    assert res.evaluations <= max_tune_evaluations(20)
    assert res.objective <= res.grid_objective
    assert res.gains.reference_timing in ("current", "ahead")
    path = tmp_path / "tuned.toml"
    path.write_text(tuned_config_text(_cfg(), res, "mem"), encoding="utf-8")
    rerun = simulate(load_config(path))
    assert rerun.rms_error == pytest.approx(res.objective, rel=1e-12)
    assert evaluate_pid(cfg, res.gains, [PlantCase()]) == [pytest.approx(res.objective)]


def test_cli_tune_pid_writes_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "in.toml"
    from hil.offline.tune import dump_toml

    src.write_text(dump_toml(_cfg(0.5)), encoding="utf-8")
    out = tmp_path / "out.toml"
    code = main(["tune", "pid", str(src), "--max-evaluations", "3", "--write", str(out),
                 "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["plants"] == "nominal" and data["written"] == str(out)
    doc = tomllib.loads(out.read_text(encoding="utf-8"))
    assert doc["control"]["law"] == "pid"
    assert doc["control"]["pid"]["kp"] == pytest.approx(data["gains"]["kp"], rel=1e-15)
    assert math.isfinite(data["objective_rms"]) and data["objective_rms"] > 0
    assert np.isfinite(simulate(load_config(out)).rms_error)


def test_written_config_of_another_law_runs(tmp_path: Path) -> None:
    """Tuning the demo's (MRACS) file writes a PID file without the MRACS sub-table."""
    from hil.offline.tune import TuneResult, tuned_config_text

    demo = Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml"
    source = tomllib.loads(demo.read_text(encoding="utf-8"))
    cfg = load_config(demo)
    res = tune_pid(cfg.with_duration(0.3), "nominal", max_evaluations=1)
    assert isinstance(res, TuneResult)
    out = tmp_path / "pid.toml"
    out.write_text(tuned_config_text(source, res, str(demo)), encoding="utf-8")
    tuned = load_config(out)
    assert tuned.control.law == "pid" and tuned.control.mracs is None


def test_cli_tune_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[plant]\nnum = [1.0]\nden = [1.0, 1.0]\n[control]\nperiod_s = 0.01\n',
                   encoding="utf-8")
    assert main(["tune", "pid", str(bad)]) == 2
    assert "plant.preset" in capsys.readouterr().err


# ------------------------------------------------------------------- margins (issue 17)
EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
SHIPPED_PIDS = sorted((EXAMPLES / "compare").glob("pid_*.toml")) + sorted(
    EXAMPLES.glob("*pid*.toml"))


def _loop_checks(model: object, kp: float, kd: float, ki: float, tf: float) -> None:
    """The printed margins are what they claim: the loop gain × 10^(GM/20) puts a closed-loop
    pole on the unit circle (stable just below, unstable just above), and an extra dead time
    of PM / ω_c does the same (the phase margin is the phase a delay can eat at crossover)."""
    import dataclasses as dc

    from hil.offline.margins import LoopModel, closed_loop_poles, pid_margins

    assert isinstance(model, LoopModel)
    m = pid_margins(model, kp, kd, ki, tf)
    assert m.stable
    g = 10.0 ** (m.gain_margin_db / 20.0)
    below = np.max(np.abs(closed_loop_poles(model, kp, kd, ki, tf, gain=g / 1.01)))
    above = np.max(np.abs(closed_loop_poles(model, kp, kd, ki, tf, gain=g * 1.01)))
    assert below <= 1.0 + 1e-9 < above
    extra = math.radians(m.phase_margin_deg) / (2.0 * math.pi * m.crossover_hz)
    for factor, stable in ((0.97, True), (1.03, False)):
        late = dc.replace(model, dead_time_s=model.dead_time_s + factor * extra)
        assert pid_margins(late, kp, kd, ki, tf).stable is stable, factor


@pytest.mark.parametrize("path", SHIPPED_PIDS, ids=lambda p: p.name)
def test_shipped_pid_margins_are_printed_and_true(
    path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`hil tune pid X --check` prints the shipped PID's margins on its plant (the issue:
    a gain margin of about 1.3, i.e. 2-2.5 dB, for the nominal ones) and says the 6 dB / 45°
    requirement is not met (exit 1); the figures survive the pole and delay checks."""
    from hil.build.law import build_law
    from hil.offline.margins import loop_model

    code = main(["tune", "pid", str(path), "--check", "--json"])
    doc = json.loads(capsys.readouterr().out)
    m = doc["margins"]
    assert m["stable"] and m["gain_margin_db"] > 0.0 and m["phase_margin_deg"] > 0.0
    assert code == (0 if doc["meets"] else 1)
    assert doc["meets"] is (m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 45.0)
    cfg = load_config(path)
    law = build_law(cfg)
    _loop_checks(loop_model(cfg), law.kp, law.kd, law.ki, law.derivative_filter_s)  # type: ignore[attr-defined]
    if "nominal" in path.name:
        assert 1.5 < m["gain_margin_db"] < 3.0  # 1.19-1.41x: what the issue measured
    if "auto" in path.name:  # hil tune pid --from: the auto-tuned PIDs keep their margins
        assert doc["meets"] and code == 0
    assert main(["tune", "pid", str(path), "--check"]) == code
    text = capsys.readouterr().out
    assert "gain margin" in text and "phase margin" in text
    assert ("NOT MET" in text) is (code == 1)


def test_margins_with_dead_time_and_lag_are_consistent() -> None:
    """A fractional dead time and a 1 ms lag: the same pole and delay checks hold."""
    from hil.offline.margins import LoopModel

    model = LoopModel(period_s=T, inertia_kg_m2=0.05, viscous_nm_s_per_rad=0.02,
                      current_lag_s=1e-3, dead_time_s=0.7e-3, transport_periods=1)
    _loop_checks(model, 60.0, 2.5, 600.0, 2e-4)


@pytest.fixture(scope="module")
def ident_json(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`hil identify --excite --json` of the nominal plant at σ = 1 count (the adaptive law
    commissions)."""
    import contextlib
    import io

    d = tmp_path_factory.mktemp("ident")
    cfg = d / "noisy.toml"
    cfg.write_text((EXAMPLES / "compare" / "adaptive_move.toml").read_text(encoding="utf-8")
                   .replace("wire = true", "wire = true\nencoder_noise_counts = 1.0", 1),
                   encoding="utf-8")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["identify", str(cfg), "--excite", "--json"]) == 0
    path = d / "ident.json"
    path.write_text(buf.getvalue(), encoding="utf-8")
    return path


def test_auto_tuned_pid_meets_its_margins_and_they_bind(ident_json: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """`hil tune pid --from IDENT.json`: stable, gain margin >= 6 dB, phase margin >= 45° on
    the identified loop, integral action on (K_i/K_p >= 0.1 ω_c), feedforward = the
    identification; at least one margin is active (the search went to the edge of what the
    margins allow, it did not stop at a timid design); the written configuration loads, its
    PID has the printed margins, and its RMS on the identified plant is the one reported."""
    from hil.offline.autotune import auto_tune_pid, config_margins, identified_loop
    from hil.offline.identify import Identification, identified_config
    from hil.offline.tune import pid_law

    src = EXAMPLES / "compare" / "pid_nominal_move.toml"
    out = tmp_path / "auto.toml"
    code = main(["tune", "pid", str(src), "--from", str(ident_json), "--duration", "2",
                 "--max-evaluations", "40", "--json", "--write", str(out)])
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    m = doc["margins"]
    assert m["stable"] and m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 45.0
    assert doc["integral_ratio"] >= 0.1
    assert abs(m["phase_margin_deg"] - 45.0) < 1.0 or abs(m["gain_margin_db"] - 6.0) < 0.3
    ident = Identification.from_summary(json.loads(ident_json.read_text(encoding="utf-8")))
    g = doc["gains"]
    assert g["inertia_ff_kg_m2"] == pytest.approx(ident.inertia_kg_m2.value)
    assert g["coulomb_ff_nm"] == pytest.approx(ident.coulomb_nm.value)
    tuned = load_config(out)
    assert tuned.control.pid is not None and tuned.control.pid.ki == pytest.approx(g["ki"])
    assert config_margins(tuned).phase_margin_deg == pytest.approx(
        doc["margins_on_configured_plant"]["phase_margin_deg"])
    cfg = load_config(src).with_duration(2.0)
    res = auto_tune_pid(cfg, ident, max_evaluations=40)
    assert res.rms == pytest.approx(doc["objective_rms"], rel=1e-12)
    _loop_checks(identified_loop(cfg, ident), res.gains.kp, res.gains.kd, res.gains.ki,
                 res.gains.derivative_filter_s)
    id_cfg = parse_config(identified_config(cfg, ident))
    again = simulate(id_cfg, law=pid_law(id_cfg, res.gains))
    assert again.rms_error == pytest.approx(res.rms, rel=1e-12)


def test_tune_prints_margins_of_what_it_writes(capsys: pytest.CaptureFixture[str],
                                               tmp_path: Path) -> None:
    from hil.offline.tune import dump_toml

    src = tmp_path / "in.toml"
    src.write_text(dump_toml(_cfg(0.5)), encoding="utf-8")
    assert main(["tune", "pid", str(src), "--max-evaluations", "3"]) == 0
    text = capsys.readouterr().out
    assert "gain margin" in text and "phase margin" in text
    assert main(["tune", "pid", str(src), "--max-evaluations", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["margins"]) == {"J×1 f×1"}
    assert doc["margins"]["J×1 f×1"]["phase_margin_deg"] is not None


def test_tune_from_bad_identification_exits_2(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    src = EXAMPLES / "compare" / "pid_nominal_move.toml"
    assert main(["tune", "pid", str(src), "--from", str(tmp_path / "none.json")]) == 2
    assert "cannot read JSON" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"inertia_kg_m2": {"value": -1.0, "std": 0.0}}), encoding="utf-8")
    assert main(["tune", "pid", str(src), "--from", str(bad)]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert main(["tune", "pid", str(src), "--from", str(bad), "--check"]) == 2


def test_auto_tuned_pid_is_a_local_optimum_within_its_margins(ident_json: Path) -> None:
    """As good as the family gets under the margins, not a weak PID: from the auto-tuned
    design (2 s runs, the search's default budget), changing any of K_p, K_d, K_i and the
    derivative filter by ±3 % or ±10 % either breaks a constraint or does not lower the RMS on
    the identified plant by more than 1 % (measured: every feasible change raised it by 2 % or
    more)."""
    import dataclasses as dc

    from hil.offline.autotune import _violation, auto_tune_pid, identified_loop
    from hil.offline.identify import Identification, identified_config
    from hil.offline.margins import pid_margins

    ident = Identification.from_summary(json.loads(ident_json.read_text(encoding="utf-8")))
    cfg = load_config(EXAMPLES / "compare" / "pid_nominal_move.toml").with_duration(2.0)
    res = auto_tune_pid(cfg, ident)
    model = identified_loop(cfg, ident)
    id_cfg = parse_config(identified_config(cfg, ident))
    feasible = 0
    for name in ("kp", "kd", "ki", "derivative_filter_s"):
        for factor in (0.9, 0.97, 1.03, 1.1):
            g = dc.replace(res.gains, **{name: getattr(res.gains, name) * factor})
            m = pid_margins(model, g.kp, g.kd, g.ki, g.derivative_filter_s)
            if _violation(m, g, 6.0, 45.0, 0.1) > 0.0:
                continue
            feasible += 1
            rms = evaluate_pid(id_cfg, g, [PlantCase()])[0]
            assert rms >= 0.99 * res.rms, (name, factor, rms, res.rms)
    assert feasible >= 8  # most changes stay feasible: the check is not vacuous
