"""hil.offline.sim closed loops: naive MRAC failure, robustness adaptive vs PID, metrics,
divergence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_sim.motor import DMB1045
from hil.build.config import load_config, parse_config
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

PLANT_49 = {"num": [1.0, 5.0], "den": [1.0, 10.0, 35.0, 50.0, 24.0]}
A_STAR_49 = [1.0, -3.4, 4.335, -2.4565, 0.52200625]  # (1 - 0.85 z^-1)^4


def test_naive_mrac_diverges_in_input_with_small_sampled_error() -> None:
    """Plant (49), T = 0.03, single-rate MRAC cancelling all ZOH zeros (one at ≈ −3.59):
    the run is stopped by |u| > 1e9 within 1 s, while the sampled error until then stays
    below 1e-6 (model following on the samples; Mizuno section 1)."""
    cfg = parse_config(
        {
            "plant": PLANT_49,
            "control": {
                "period_s": 0.03, "law": "naive_mrac", "naive_mrac": {"a_star": A_STAR_49}
            },
            "estimator": {"theta0": "ls_fit", "adaptive": False},
            "reference": {"kind": "step", "amplitude": 1.0, "start_s": 0.03},
            "sim": {"duration_s": 5.0, "max_abs_u": 1e9},
        }
    )
    res = simulate(cfg)
    assert res.diverged and "max_abs_u" in res.divergence
    assert res.periods * 0.03 < 1.0
    assert res.max_abs_error < 1e-6
    # The input alternates in sign and grows by ≈ 3.59 per period (the unstable sampled zero).
    ratio = res.u[-1, 0] / res.u[-2, 0]
    assert ratio == pytest.approx(-3.59, abs=0.05)


def test_mracs_on_same_plant_stays_bounded() -> None:
    """Same plant and A*, n = 3 limiting-zero MRACS (examples/mizuno_sec6_n3.toml), 20 s:
    bounded input (< 20) and tracking error < 0.05 after 10 s (Fig. 2 shows errors of this
    order)."""
    res = simulate(load_config(EXAMPLES / "mizuno_sec6_n3.toml"), duration_s=20.0)
    assert not res.diverged
    assert res.max_abs_u < 20.0
    assert res.max_abs_error < 0.05


def test_robustness_after_inertia_step_against_fixed_mracs_and_tuned_pid() -> None:
    """DD motor over the wire, load inertia 5x at t = 5 s (examples/dd_motor_robust_*.toml).
    All three loops stay bounded (|e| < 0.05 rad, |u| < 30 N·m). After the step the adaptive
    MRACS's RMS error is below half the same MRACS with adaptive = false from the same
    (rotor-only) estimates: adaptation, not the MRACS structure alone, is what helps. The PID
    is the one tuned for its best worst case over inertia 0.5-10x and friction 0-2x (the gains
    of examples/compare/pid_robust_step_sine.toml); it too is below half the fixed MRACS, and
    this older adaptive setup (no load terms, forgetting) is only level with it: measured
    3.0e-4 adaptive, 1.33e-3 fixed MRACS, 2.5e-4 rad tuned PID. The load-term law of the demo
    is what beats the tuned PID (tests/test_robustness.py). The identifiable gain b̂_10 + b̂_20
    (the section-4 design makes u_1 ≈ u_2, so only the sum is excited) moves from 2/J to within
    30 % of 2/(5J) (measured 19.8 vs 17.4; friction biases it, see
    tests/test_fidelity_dd_motor.py)."""
    ada = simulate(load_config(EXAMPLES / "dd_motor_robust_adaptive.toml"))
    fixed = simulate(load_config(EXAMPLES / "dd_motor_robust_mracs_fixed.toml"))
    pid = simulate(load_config(EXAMPLES / "dd_motor_robust_pid.toml"))
    for res in (ada, fixed, pid):
        assert not res.diverged
        assert res.window_s == (5.0, 12.0)
        assert res.max_abs_error < 0.05
        assert res.max_abs_u < 30.0
    assert fixed.theta_final == list(fixed.theta[0])  # really not adapting
    assert ada.rms_error < 0.5 * fixed.rms_error
    assert pid.rms_error < 0.5 * fixed.rms_error
    assert ada.rms_error < 1.5 * pid.rms_error  # level with the tuned PID, not better
    inv_j = 1.0 / DMB1045.inertia_kgm2
    b_sum_0 = sum(ada.theta[0][2:])
    b_sum = sum(ada.theta_final[2:])
    assert b_sum_0 == pytest.approx(2.0 * inv_j, rel=1e-9)
    assert b_sum == pytest.approx(2.0 * inv_j / 5.0, rel=0.3)


def test_metrics_match_arrays_over_window() -> None:
    """rms/max error, max |u| and du_rms from the Controller's running sums equal the same
    quantities computed from the recorded arrays (identity, rel. 1e-12)."""
    cfg = load_config(EXAMPLES / "dd_motor_mracs.toml")
    res = simulate(cfg, duration_s=2.0)
    t = res.t
    w = (t >= res.window_s[0] - 1e-12) & (t < res.window_s[1] - 1e-12)
    e = res.error[w]
    assert res.rms_error == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    assert res.max_abs_error == pytest.approx(np.max(np.abs(e)), rel=1e-12)
    assert res.max_abs_u == pytest.approx(np.max(np.abs(res.u[w])), rel=1e-12)
    du = res.u[w, 0] - res.u[w, 1]
    assert res.du_rms == pytest.approx(np.sqrt(np.mean(du**2)), rel=1e-12)
    assert res.theta.shape == (res.periods, 4)
    assert np.all(np.isfinite(res.trace_p))


def test_output_divergence_is_detected() -> None:
    """An unstable loop (PD with a negative-stiffness plant and tiny gains) leaves
    |y| <= 10 and is stopped and flagged there."""
    cfg = parse_config(
        {
            "plant": {"num": [1.0], "den": [1.0, 0.0, -100.0]},
            "control": {"period_s": 0.01, "law": "pid", "pid": {"inertia_kg_m2": 1e-4,
                                                                "bandwidth_hz": 0.01}},
            "reference": {"kind": "step", "amplitude": 1.0},
            "sim": {"duration_s": 10.0, "max_abs_y": 10.0},
        }
    )
    res = simulate(cfg)
    assert res.diverged and "max_abs_y" in res.divergence
    assert res.periods < 1000
    assert np.all(np.abs(res.y) <= 10.0)


def test_transport_delay_shifts_response_by_one_period() -> None:
    """d = 2 without the wire model: the same input sequence reaches the plant one period
    later, so y_d2(i + 1) = y_d1(i) for an open-loop-equivalent law (PID with a fixed
    reference and the same first outputs): checked on the first 3 periods of motion."""
    base = {
        "plant": {"num": [1.0], "den": [1.0, 1.0, 0.0]},
        "control": {"period_s": 0.01, "law": "pid", "pid": {"inertia_kg_m2": 1.0}},
        "reference": {"kind": "step", "amplitude": 1.0},
        "sim": {"duration_s": 0.05},
    }
    r1 = simulate(parse_config(base))
    base2 = {**base, "control": {**base["control"], "delay_periods": 2}}  # type: ignore[dict-item]
    r2 = simulate(parse_config(base2))
    assert r1.y[0] == r2.y[0] == r2.y[1] == 0.0
    assert r1.y[1] > 0.0
    assert r2.y[2] == pytest.approx(r1.y[1], rel=1e-12)



def test_direct_simulation_can_read_the_output_through_the_encoder() -> None:
    """``[sim] quantize_encoder``: y(i) in whole encoder counts without the wire model (Mizuno's
    DD setup measures the output in counts); off, y is the exact plant output."""
    import dataclasses

    from drivers.units import RAD_PER_COUNT

    base = load_config(EXAMPLES / "dd_motor_mracs.toml")
    assert not base.sim.wire
    counts = dataclasses.replace(base, sim=dataclasses.replace(base.sim, quantize_encoder=True))
    exact = simulate(base, duration_s=0.4)
    quant = simulate(counts, duration_s=0.4)
    k = quant.y / RAD_PER_COUNT
    assert np.max(np.abs(k - np.round(k))) < 1e-6 and np.max(np.abs(k)) > 1e4
    k_exact = exact.y / RAD_PER_COUNT
    assert np.max(np.abs(k_exact - np.round(k_exact))) > 0.1
    assert quant.delay_periods == exact.delay_periods == 1  # still the direct timing model
