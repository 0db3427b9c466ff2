"""Baselines: the naive single-rate MRAC fails on relative degree >= 2; the PID tracks.

The naive MRAC cancels every zero of the ZOH model (Mizuno section 1; Åström et al. 1984):
on plant (49) at T = 0.03 the ZOH numerator has a zero near −3.59, so the input is a growing
mode ~(−3.59)^i while the sampled error stays at rounding level.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.motor import DMB1045, MotorPlant
from firmware_sim.plant import LtiPlant
from hil.adaptive.base import ControlLaw
from hil.adaptive.baselines import NaiveMrac, PidPositionLaw, pid_gains
from hil.adaptive.options import EstimatorOptions
from hil.design.ndelay import ndelay_model
from hil.errors import DesignError

NUM_49 = [1.0, 5.0]
DEN_49 = list(np.poly([-1.0, -2.0, -3.0, -4.0]))
T_49 = 0.03
A_STAR_49 = list(np.poly([0.85] * 4))  # (1 - 0.85 z^-1)^4, Mizuno section 6


def _run_naive(adaptive: bool, periods: int) -> tuple[np.ndarray, np.ndarray, float]:
    model = ndelay_model(NUM_49, DEN_49, T_49, 1)
    law = NaiveMrac(
        model.a, model.b[0], delay_periods=1, a_star=A_STAR_49,
        estimator=EstimatorOptions(adaptive=adaptive),
    )
    plant = LtiPlant(NUM_49, DEN_49, period_s=T_49, n=1)
    ym = 1.0 + 0.5 * np.sin(2 * np.pi * 0.2 * T_49 * np.arange(periods + 2))
    y = 0.0
    u = np.zeros(periods)
    err = np.zeros(periods)
    for i in range(periods):
        u[i] = law.step(y, float(ym[i + 1]))[0]
        y = plant.advance([u[i]])
        # Model following: A* y = A* y_m (eq. 25 with B* = B): e(i+1) = y(i+1) - y_m(i+1)
        # once the A* transient of the initial conditions has passed (zero initial state).
        err[i] = y - ym[i + 1]
    zeros = np.roots(model.b[0])
    return u, err, float(zeros[np.argmax(np.abs(zeros))].real)


@pytest.mark.parametrize("adaptive", [False, True])
def test_naive_mrac_input_grows_while_sampled_error_small(adaptive: bool) -> None:
    """Plant (49), T = 0.03, A* = (1 − 0.85 z^-1)^4: |u| grows by > 1e6 in 15 periods
    (rate → the unstable ZOH zero, to 1 %), while |e| stays below 1e-6 of the reference."""
    u, err, zero = _run_naive(adaptive, 15)
    assert zero < -3.0  # the ZOH zero outside the unit circle (≈ −3.59)
    assert abs(u[-1]) > 1e6 * abs(u[0])
    ratio = u[-1] / u[-2]
    assert ratio == pytest.approx(zero, rel=0.01)
    assert np.max(np.abs(err)) < 1e-6


def test_naive_mrac_is_a_control_law() -> None:
    model = ndelay_model(NUM_49, DEN_49, T_49, 1)
    law = NaiveMrac(model.a, model.b[0], a_star=A_STAR_49)
    assert isinstance(law, ControlLaw)
    law.step(0.0, 1.0)
    tel = law.telemetry()
    assert set(tel) >= {"theta", "trace_p", "u", "mr_error"}
    law.reset()
    assert law.telemetry()["u"] == 0.0
    with pytest.raises(DesignError):
        NaiveMrac([2.0, 1.0], [1.0])


def test_pid_gains_pole_placement() -> None:
    """Kp = J ω², Kd = 2ζJω (closed loop s² + 2ζωs + ω²), exact."""
    j = DMB1045.inertia_kgm2
    kp, kd, ki = pid_gains(j, 10.0, 0.8, 0.1)
    w = 2 * np.pi * 10.0
    assert kp == pytest.approx(j * w * w, rel=1e-12)
    assert kd == pytest.approx(2 * 0.8 * j * w, rel=1e-12)
    assert ki == pytest.approx(0.1 * kp * w, rel=1e-12)


def _pid_run(anti_windup: str, limit: float, periods: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    t_s, n = 0.002, 2
    kp, kd, ki = pid_gains(DMB1045.inertia_kgm2, 10.0, 1.0, 0.2)
    law = PidPositionLaw(
        period_s=t_s, n=n, kp=kp, kd=kd, ki=ki, torque_limit_nm=limit, delay_periods=2,
        anti_windup=anti_windup,
    )
    plant = MotorPlant(DMB1045, period_s=t_s, n=n)
    time = np.arange(periods + 3) * t_s
    ref = 0.5 * np.sin(2 * np.pi * 1.0 * time)
    pending = np.zeros(n)
    err = np.zeros(periods)
    us = np.zeros((periods, n))
    for i in range(periods):
        y = plant.encoder_counts() * 2 * np.pi / DMB1045.counts_per_rev
        err[i] = y - ref[i]
        u = law.step(y, float(ref[i + 2]))
        us[i] = u
        plant.advance(list(pending))  # double buffer: d = 2
        pending = u
    return err, us


def test_pid_tracks_dd_motor_within_bound() -> None:
    """DMB1045 with friction and lag, T = 2 ms, d = 2, 10 Hz pole placement, 0.5 rad 1 Hz sine:
    after 1 s the tracking error stays below 0.02 rad (≈ 4 % of the amplitude)."""
    err, us = _pid_run("clamp", 30.0)
    assert np.all(np.isfinite(err))
    assert np.max(np.abs(err[500:])) < 0.02
    assert np.all(us[:, 0] == us[:, 1])  # n identical sub-period outputs


@pytest.mark.parametrize("anti_windup", ["clamp", "back_calculation"])
def test_pid_anti_windup_limits_overshoot(anti_windup: str) -> None:
    """With a 1 N·m limit the torque saturates; both anti-windup schemes keep the output
    within the limit and the loop bounded (error < 0.6 rad)."""
    err, us = _pid_run(anti_windup, 1.0)
    assert np.max(np.abs(us)) <= 1.0
    assert np.all(np.abs(err) < 0.6)
