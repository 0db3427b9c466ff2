"""``hil identify`` on synthetic runs with known parameters (issue 17 item 1).

The plant is firmware_sim's DMB1045 model (friction, current lag, encoder), so every true
value is known; the targets: from a 5 s commissioning run at σ = 1 count of encoder noise the
inertia within 3 % and the Coulomb friction within 10 %, with 95 % intervals that cover the
true values (and, over seeds, about 95 % of the time: the intervals are neither too narrow
nor padded).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.trace import TracingBus
from hil.build.config import load_config, parse_config
from hil.build.plant import plant_params
from hil.cli import main
from hil.config.run import RunConfig
from hil.errors import HilError
from hil.offline.identify import (
    IdentData,
    Identification,
    commission,
    commissioning_config,
    data_from_rrd,
    data_from_sim,
    data_from_trace,
    identified_config,
    identify,
)
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ADAPTIVE = EXAMPLES / "compare" / "adaptive_move.toml"
PID = EXAMPLES / "compare" / "pid_nominal_move.toml"


def _cfg(path: Path, **changes: dict[str, Any]) -> RunConfig:
    doc = load_config(path).to_dict()
    doc.pop("source")
    for section, values in changes.items():
        doc.setdefault(section, {}).update(values)
    return parse_config(doc, source=path.name)


def _run(cfg: RunConfig, tmp_path: Path, duration_s: float = 5.0) -> Identification:
    data, _ = commission(cfg, tmp_path / "exc.csv", duration_s=duration_s)
    return identify(data)


def _truth(cfg: RunConfig) -> dict[str, float]:
    p = plant_params(cfg)
    return {"J": p.inertia_kgm2, "Fc": p.coulomb_nm, "b": p.viscous_nm_s_per_rad,
            "tl": cfg.disturbance.torque_nm, "lag": p.current_lag_s}


def _estimates(r: Identification) -> dict[str, Any]:
    tau = r.current_lag_s if r.current_lag_s is not None else r.dead_time_s
    return {"J": r.inertia_kg_m2, "Fc": r.coulomb_nm, "b": r.viscous_nm_s_per_rad,
            "tl": r.load_torque_nm, "lag": tau}


def test_exact_plant_is_recovered_exactly(tmp_path: Path) -> None:
    """Direct model, unquantised y, no noise: the model is the plant (load torque 0.2 N·m,
    lag 0.5 ms, J × 3, friction × 1.5). J, friction and load torque to 1e-5; the lag to
    1e-3 (the torque is integrated on 32 steps per sub-interval)."""
    cfg = _cfg(PID, sim={"wire": False}, control={"delay_periods": 1},
               plant={"inertia_factor": 3.0, "friction_factor": 1.5, "current_lag_s": 5e-4},
               disturbance={"torque_nm": 0.2})
    r = _run(cfg, tmp_path, 3.0)
    truth = _truth(cfg)
    assert r.delay_model == "lag"
    for key, est in _estimates(r).items():
        rel = 1e-3 if key == "lag" else 1e-5
        assert est.value == pytest.approx(truth[key], rel=rel, abs=1e-9), key


@pytest.mark.parametrize("law", [ADAPTIVE, PID])
def test_five_second_commissioning_at_one_count_of_noise(law: Path, tmp_path: Path) -> None:
    """The issue's target, over the wire with the drive's quantisation and σ = 1 count."""
    cfg = _cfg(law, sim={"encoder_noise_counts": 1.0, "seed": 11})
    r = _run(cfg, tmp_path)
    truth = _truth(cfg)
    est = _estimates(r)
    assert abs(est["J"].value / truth["J"] - 1.0) < 0.03
    assert abs(est["Fc"].value / truth["Fc"] - 1.0) < 0.10
    # the target's intervals; every parameter's, over seeds: test_intervals_are_calibrated
    for key in ("J", "Fc"):
        assert est[key].covers(truth[key]), (key, est[key], truth[key])
    assert 0.9 < r.noise_counts_estimate < 1.3  # round(N(0,1)) + the encoder's floor
    assert r.periods_used > 0.8 * r.periods_total


def test_intervals_are_calibrated_over_seeds(tmp_path: Path) -> None:
    """10 seeds at σ = 1: each parameter's 95 % interval covers the truth at least 8 times
    (P(fewer) is 1 % for honest intervals) and the standardised errors have a spread near
    1 (not padded: below 1.5; not too narrow: above 0.5)."""
    covered = dict.fromkeys(("J", "Fc", "b", "tl", "lag"), 0)
    z: dict[str, list[float]] = {k: [] for k in covered}
    for seed in range(10):
        cfg = _cfg(PID, sim={"encoder_noise_counts": 1.0, "seed": seed})
        truth = _truth(cfg)
        est = _estimates(_run(cfg, tmp_path))
        for k in covered:
            covered[k] += est[k].covers(truth[k])
            z[k].append((est[k].value - truth[k]) / est[k].std)
    assert all(c >= 8 for c in covered.values()), covered
    for k, zs in z.items():
        assert 0.5 < float(np.std(zs)) < 1.5, (k, zs)


def test_heavy_load_with_load_torque_and_a_slow_current_loop(tmp_path: Path) -> None:
    """J × 5, 0.5 N·m of load torque, a 1 ms current lag, σ = 2 counts: accurate, and the
    targets' intervals cover (every interval over seeds: the calibration test)."""
    cfg = _cfg(PID, sim={"encoder_noise_counts": 2.0, "seed": 3},
               plant={"inertia_factor": 5.0, "current_lag_s": 1e-3},
               disturbance={"torque_nm": 0.5})
    r = _run(cfg, tmp_path)
    truth = _truth(cfg)
    est = _estimates(r)
    for key in ("J", "Fc"):
        assert est[key].covers(truth[key]), (key, est[key], truth[key])
    assert abs(est["J"].value / truth["J"] - 1.0) < 0.005
    assert abs(est["Fc"].value / truth["Fc"] - 1.0) < 0.02
    assert abs(est["tl"].value - 0.5) < 0.01 and abs(est["lag"].value - 1e-3) < 2e-5


def test_a_run_that_does_not_move_is_refused() -> None:
    cfg = load_config(PID).with_duration(1.0)
    res = simulate(_cfg(PID, reference={"amplitude": 0.0}))
    with pytest.raises(HilError, match="usable periods"):
        identify(data_from_sim(res, cfg))
    with pytest.raises(ValueError, match="need y"):
        IdentData(0.002, 2, np.zeros(5), np.zeros((4, 2)))


def test_trace_of_a_lockstep_commissioning_run(tmp_path: Path) -> None:
    """The commissioning run over the full protocol (hil run's loop against the lockstep
    emulator) traced with --log-can: the trace gives the very samples ``hil sim`` gives."""
    from hil.realtime.runner import execute, lockstep_drive

    cfg = _cfg(ADAPTIVE, sim={"encoder_noise_counts": 1.0, "seed": 4})
    run_cfg = commissioning_config(cfg, tmp_path / "exc.csv", duration_s=3.0)
    trace = tmp_path / "run.blf"
    with lockstep_drive(run_cfg) as (bus, _):
        traced = TracingBus(bus, trace)
        try:
            out = execute(run_cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.ok
    from_trace = data_from_trace(trace, run_cfg)
    from_sim = data_from_sim(simulate(run_cfg), run_cfg)
    np.testing.assert_array_equal(from_trace.y, from_sim.y)
    np.testing.assert_array_equal(from_trace.u, from_sim.u)
    r = identify(from_trace)
    truth = _truth(cfg)
    assert r.inertia_kg_m2.covers(truth["J"]) and r.coulomb_nm.covers(truth["Fc"])


def test_rrd_of_a_commissioning_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``hil identify --write-excitation``, ``hil sim --rrd``, ``hil identify --rrd``: the
    recording gives the samples of the run."""
    cfg_path = tmp_path / "plant.toml"
    cfg_path.write_text(ADAPTIVE.read_text(encoding="utf-8"), encoding="utf-8")
    exc = tmp_path / "exc.toml"
    assert main(["identify", str(cfg_path), "--write-excitation", str(exc),
                 "--duration", "2"]) == 0
    assert (tmp_path / "exc.csv").is_file()
    rrd = tmp_path / "exc.rrd"
    assert main(["sim", str(exc), "--rrd", str(rrd)]) == 0
    capsys.readouterr()
    run_cfg = load_config(exc)
    from_rrd = data_from_rrd(rrd, run_cfg)
    from_sim = data_from_sim(simulate(run_cfg), run_cfg)
    np.testing.assert_allclose(from_rrd.y, from_sim.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(from_rrd.u, from_sim.u, rtol=0, atol=1e-12)
    assert main(["identify", str(cfg_path), "--rrd", str(rrd), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["inertia_kg_m2"]["value"] == pytest.approx(0.023, rel=0.01)


def test_cli_excite_json_and_write(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--excite --json reports every parameter with its interval and the simulated plant;
    --write gives a configuration that loads, with the identified plant and the MRACS
    starting from the identified inertia and friction."""
    noisy = tmp_path / "noisy.toml"
    noisy.write_text(ADAPTIVE.read_text(encoding="utf-8").replace(
        "wire = true", "wire = true\nencoder_noise_counts = 1.0", 1), encoding="utf-8")
    out = tmp_path / "identified.toml"
    assert main(["identify", str(noisy), "--excite", "--json", "--write", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    j = doc["inertia_kg_m2"]
    assert j["ci95"][0] <= doc["simulated_plant"]["inertia_kg_m2"] <= j["ci95"][1]
    assert doc["delay_model"] in ("lag", "dead_time")
    cfg = load_config(out)
    assert cfg.plant.inertia_factor * 0.023 == pytest.approx(j["value"], rel=1e-12)
    assert cfg.plant.coulomb_nm == pytest.approx(doc["coulomb_nm"]["value"])
    res = simulate(cfg.with_duration(0.5))
    assert res.extra["inertia_initial_kg_m2"] == pytest.approx(j["value"], rel=1e-6)
    assert cfg.estimator.load_theta0[1] == pytest.approx(doc["coulomb_nm"]["value"])
    # the PID takes the identified inertia and friction feedforward
    pid = identified_config(load_config(PID), _identification_from(doc))
    assert pid["control"]["pid"]["inertia_kg_m2"] == pytest.approx(j["value"])


def _identification_from(doc: dict[str, Any]) -> Identification:
    from hil.offline.identify import Estimate

    def est(key: str) -> Estimate:
        d = doc[key]
        return Estimate(d["value"], d["std"], d["unit"])

    return Identification(
        inertia_kg_m2=est("inertia_kg_m2"), viscous_nm_s_per_rad=est("viscous_nm_s_per_rad"),
        coulomb_nm=est("coulomb_nm"), load_torque_nm=est("load_torque_nm"),
        delay_model="none", current_lag_s=None, dead_time_s=None, residual_rms_rad=0.0,
        noise_counts_estimate=0.0, periods_used=0, periods_total=0, period_s=0.002, n=2,
        source="json",
    )


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["identify", str(PID), "--rrd", str(tmp_path / "missing.rrd")]) == 2
    assert "file not found" in capsys.readouterr().err
    still = tmp_path / "still.toml"
    still.write_text(PID.read_text(encoding="utf-8").replace("amplitude = 1.0", "amplitude = 0.0"),
                     encoding="utf-8")
    assert main(["identify", str(still), "--excite", "--excite-amplitude", "1e-9"]) == 1
    assert "usable periods" in capsys.readouterr().err


def test_trace_with_dropped_setpoints_gives_the_applied_torques(tmp_path: Path) -> None:
    """5 % of the host's frames lost on the way to the drive: the trace still holds the
    Setpoints the host sent, but Feedback's MISSED flag says the drive held its last
    sub-period torque instead; the torques read from the trace are the ones the motor got."""
    from firmware_sim.faults import FaultConfig, FaultInjector
    from hil.realtime.runner import execute, lockstep_drive

    cfg = _cfg(ADAPTIVE)
    run_cfg = commissioning_config(cfg, tmp_path / "exc.csv", duration_s=2.0)
    trace = tmp_path / "run.blf"
    applied: list[tuple[float, ...]] = []
    with lockstep_drive(run_cfg, faults=FaultInjector(FaultConfig(seed=5, drop_rx=0.05))) as (
            bus, emulator):
        plant = emulator.firmware.plant
        advance = plant.advance

        def record(torques: Any) -> object:
            applied.append(tuple(float(v) for v in torques))
            return advance(torques)

        plant.advance = record  # type: ignore[method-assign]
        traced = TracingBus(bus, trace)
        try:
            out = execute(run_cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.stats.misses > 20
    data = data_from_trace(trace, run_cfg)
    # periods 1 .. N-2 (the last one's torque is never played: the run ended with torque off)
    rows = [tuple(float(v) for v in r) for r in data.u[1:-1]]
    starts = [k for k in range(len(applied) - len(rows) + 1)
              if applied[k : k + len(rows)] == rows]
    assert len(starts) == 1  # the trace's torques are the motor's, period for period
    r = identify(data)
    assert r.inertia_kg_m2.covers(_truth(cfg)["J"])
