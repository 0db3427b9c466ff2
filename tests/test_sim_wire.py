"""The simulator's wire model (sim.wire = true, d = 2) against the drive firmware itself.

docs/architecture.md: the setpoint answering Feedback i is applied over [(i+1)T, (i+2)T),
torques are int16 mN·m clamped to the drive limit, position is floor(θ·655,360/2π) counts.
Here the real :class:`firmware_sim.firmware.DriveFirmware` (the emulator's state machine and
playout) is driven frame by frame through the real codec with the same law and reference;
the measured positions must equal ``hil.offline.sim.simulate`` exactly (tolerance: 0 counts), which
is what the lead's lockstep end-to-end test relies on ("matches hil sim to rounding").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.protocol import Command, Feedback, Opcode, decode, encode, encode_setpoint
from drivers.units import RAD_PER_COUNT, Unwrapper, torque_nm_to_mnm
from firmware_sim.firmware import DriveFirmware, OutputEncoder
from firmware_sim.motor import DMB1045
from firmware_sim.plant import LtiPlant
from hil.build.config import load_config, parse_config
from hil.build.law import build_law, build_reference, effective_torque_limit
from hil.build.plant import build_plant
from hil.config.run import RunConfig
from hil.offline.sim import simulate
from hil.realtime.controller import Controller
from hil.realtime.demo import DEMO_CONFIG

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _lockstep(cfg: RunConfig, periods: int) -> tuple[list[float], list[list[float]]]:
    plant = build_plant(cfg)
    if isinstance(plant, LtiPlant):
        plant = OutputEncoder(plant)  # type: ignore[assignment]
    fw = DriveFirmware(
        1,
        plant,  # type: ignore[arg-type]
        period_s=cfg.control.period_s,
        n=cfg.control.n,
        torque_limit_nm=cfg.drive.torque_limit_nm,
        watchdog_periods=cfg.drive.watchdog_periods,
    )
    law = build_law(cfg)
    ctrl = Controller(
        law,
        build_reference(cfg, periods + 4),
        torque_limit_nm=effective_torque_limit(cfg),
        quantize_mnm=True,
    )
    fw.on_period_boundary()  # boot -> disabled, plant at rest
    fw.on_frame(encode(Command(opcode=Opcode.ENABLE, token=1), 1))
    unwrap = Unwrapper()
    ys: list[float] = []
    us: list[list[float]] = []
    for i in range(periods):
        fb = None
        for frame in fw.on_period_boundary():
            _, msg = decode(frame)
            if isinstance(msg, Feedback):
                fb = msg
        assert fb is not None
        y = unwrap.update(fb.position_counts) * RAD_PER_COUNT
        ys.append(y)
        u = ctrl.step(i, y)
        us.append([float(v) for v in u])
        fw.on_frame(encode_setpoint(1, fb.seq, [torque_nm_to_mnm(float(v)) for v in u]))
    assert fw.counters.misses == 0
    return ys, us


@pytest.mark.parametrize("name", ["dd_motor_wire.toml", "dd_motor_robust_pid.toml"])
def test_wire_sim_equals_drive_firmware_playout(name: str) -> None:
    """DD motor with friction and lag, 1.5 s: identical positions and torques (exact)."""
    cfg = load_config(EXAMPLES / name)
    cfg = cfg.with_duration(1.5)
    res = simulate(cfg)
    ys, us = _lockstep(cfg, res.periods)
    assert np.array_equal(res.y, np.asarray(ys))
    assert np.array_equal(res.u, np.asarray(us))
    assert np.max(np.abs(res.y)) > 0.1  # it really moved


def test_wire_sim_lti_plant_equals_firmware() -> None:
    """A coefficient plant behind the emulator's OutputEncoder: identical to the wire model."""
    J = DMB1045.inertia_kgm2  # a DD-motor-like plant (1/J) / (s^2 + 0.5 s)
    cfg = parse_config(
        {
            "plant": {"num": [1.0 / J], "den": [1.0, 0.5, 0.0]},
            "control": {"period_s": 0.002, "n": 2, "delay_periods": 2, "law": "pid",
                        "pid": {"inertia_kg_m2": J, "bandwidth_hz": 8.0}},
            "reference": {"kind": "sine", "amplitude": 0.3, "frequency_hz": 1.0},
            "sim": {"duration_s": 1.0, "wire": True},
        }
    )
    res = simulate(cfg)
    ys, us = _lockstep(cfg, res.periods)
    assert np.array_equal(res.y, np.asarray(ys))
    assert np.array_equal(res.u, np.asarray(us))


def test_wire_torques_are_whole_mnm_and_first_period_is_zero() -> None:
    """Sent torques lie on the 1 mN·m grid; y(0) = y(1) = 0 (nothing applied before T)."""
    cfg = load_config(EXAMPLES / "dd_motor_wire.toml").with_duration(0.5)
    res = simulate(cfg)
    k = res.u * 1000.0
    assert np.max(np.abs(k - np.round(k))) < 1e-9
    assert res.y[0] == 0.0 and res.y[1] == 0.0
    assert np.any(res.y[2:] != 0.0)


def test_wire_sim_with_encoder_noise_and_current_lag_equals_drive_firmware() -> None:
    """σ = 1 count of encoder noise and a 1 ms current lag from the TOML: the drive's firmware
    reads the very same noisy counts as the wire model (exact), and the true position differs
    from the measured one by the noise alone."""
    cfg = load_config(EXAMPLES / "compare" / "adaptive_move.toml").with_duration(1.5)
    doc = cfg.to_dict()
    doc.pop("source")
    doc["sim"]["encoder_noise_counts"] = 1.0
    doc["sim"]["seed"] = 5
    doc["plant"]["current_lag_s"] = 1e-3
    cfg = parse_config(doc)
    res = simulate(cfg)
    ys, us = _lockstep(cfg, res.periods)
    assert np.array_equal(res.y, np.asarray(ys))
    assert np.array_equal(res.u, np.asarray(us))
    assert res.y_true is not None
    dev = res.y / RAD_PER_COUNT - np.floor(res.y_true / RAD_PER_COUNT)
    assert np.allclose(dev, np.round(dev), atol=1e-6)  # whole counts of noise
    assert 0.9 < float(np.std(dev)) < 1.2  # round(N(0, 1)): std sqrt(1 + 1/12) = 1.04


def test_sim_stops_where_the_lockstep_run_stops_a_diverging_law(tmp_path: Path) -> None:
    """One divergence limit: a law that loses the axis (its inertia estimate 5x off and not
    adapting) ends ``hil sim`` at the very period the real-time loop stops with torque off,
    and the simulation reports it as diverged (before, only |y| > sim.max_abs_y = 1e6 did,
    and a run 8,870 rad off its reference was 'bounded')."""
    from hil.realtime.loop import StopReason
    from hil.realtime.runner import execute, lockstep_drive

    text = DEMO_CONFIG.read_text(encoding="utf-8")
    text = text.replace("theta0_scale = 0.8", "theta0_scale = 5.0", 1)
    text = text.replace("p0 = [1e-6, 1e-6, 10.0,", "p0 = [1e-6, 1e-6, 1e-6,", 1)
    path = tmp_path / "diverging.toml"
    path.write_text(text, encoding="utf-8")
    cfg = load_config(path).with_duration(2.0)
    res = simulate(cfg)
    assert res.diverged and "divergence limit" in res.divergence, res.divergence
    assert 100 < res.periods < cfg.num_periods
    with lockstep_drive(cfg) as (bus, _emu):
        out = execute(cfg, bus)
    assert out.result.stop_reason is StopReason.DIVERGED
    assert out.result.periods == res.periods
