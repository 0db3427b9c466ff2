"""Tests for firmware_sim.motor: the DD motor (Mizuno 2007 Table 1, DMB1045) simulation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.units import Unwrapper, wrap_int32
from firmware_sim.motor import DMB1045, MotorParams, MotorPlant
from firmware_sim.plant import LtiPlant, PlantError

J = DMB1045.inertia_kgm2
CPR = DMB1045.counts_per_rev
T_S = 0.002  # Mizuno section 7: T = 2 ms, n = 2


def _ideal(n: int = 2, **kw: object) -> MotorPlant:
    return MotorPlant(DMB1045, period_s=T_S, n=n, friction=False, current_lag=False, **kw)  # type: ignore[arg-type]


def test_preset_matches_table_1() -> None:
    # Mizuno 2007 Table 1.
    assert DMB1045.inertia_kgm2 == 23e-3
    assert DMB1045.rated_torque_nm == 30.0
    assert DMB1045.rated_speed_rps == 2.0
    assert DMB1045.rated_output_w == 380.0
    assert DMB1045.counts_per_rev == 655_360
    assert DMB1045.coulomb_nm <= DMB1045.stiction_nm
    with pytest.raises(dataclasses.FrozenInstanceError):
        DMB1045.inertia_kgm2 = 1.0  # type: ignore[misc]


def test_free_fall_under_constant_torque() -> None:
    # No friction, no lag: theta = tau t^2 / (2 J), omega = tau t / J (tolerance 1e-12 rel).
    m = _ideal()
    tau = 2.5
    for _ in range(1000):
        m.advance([tau, tau])
    t = 1000 * T_S
    assert m.time_s == pytest.approx(t, rel=1e-15)
    assert m.position_rad == pytest.approx(tau * t * t / (2 * J), rel=1e-12)
    assert m.velocity_rad_s == pytest.approx(tau * t / J, rel=1e-12)
    assert m.output() == m.position_rad
    assert not m.clamped


@pytest.mark.parametrize("n", [1, 2, 3])
def test_ideal_motor_equals_lti_double_integrator(n: int) -> None:
    # friction=False, current_lag=False is exactly LtiPlant(1/(J s^2)) (1e-12 rel).
    m = _ideal(n)
    p = LtiPlant([1.0 / J], [1.0, 0.0, 0.0], period_s=T_S, n=n)
    rng = np.random.default_rng(n)
    u = rng.uniform(-25.0, 25.0, (3000, n))
    a = np.array([m.advance(list(row)) for row in u])
    b = np.array([p.advance(list(row)) for row in u])
    assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(b))
    # velocity: accumulated rounding of ~1 rad/s increments
    assert m.velocity_rad_s == pytest.approx(p.state[1], rel=1e-12, abs=1e-11)


def test_current_lag_step_response() -> None:
    # T_c tau_m' = u - tau_m from rest: tau_m = u (1 - e^{-t/T_c}),
    # theta = (u/J)(t^2/2 - T_c t + T_c^2 (1 - e^{-t/T_c})). Tolerance 1e-10 rel.
    m = MotorPlant(DMB1045, period_s=T_S, n=2, friction=False, current_lag=True)
    u, tc = 10.0, DMB1045.current_lag_s
    m.advance([u, u])
    t = T_S
    assert m.motor_torque_nm == pytest.approx(u * (1 - math.exp(-t / tc)), rel=1e-12)
    for _ in range(99):
        m.advance([u, u])
    t = 100 * T_S
    expected = (u / J) * (t * t / 2 - tc * t + tc * tc * (1 - math.exp(-t / tc)))
    assert m.position_rad == pytest.approx(expected, rel=1e-10)


def test_coulomb_friction_stops_coasting_motor_exactly() -> None:
    # Constant Coulomb deceleration, no viscous/lag: stops after J w0 / tau_c at
    # theta = J w0^2 / (2 tau_c) (the crossing is interpolated exactly: 1e-9 rel), then
    # stays stuck (omega == 0) under zero torque.
    prm = dataclasses.replace(DMB1045, viscous_nm_s_per_rad=0.0)
    m = MotorPlant(prm, period_s=T_S, n=2, current_lag=False)
    w0 = 2.0
    m.set_state(velocity_rad_s=w0)
    t_stop = J * w0 / prm.coulomb_nm
    stopped_at = None
    for i in range(200):
        m.advance([0.0, 0.0])
        if stopped_at is None and m.velocity_rad_s == 0.0:
            stopped_at = i + 1
        if stopped_at is None:
            assert m.velocity_rad_s > 0.0  # never reverses
    assert stopped_at is not None
    assert (stopped_at - 1) * T_S <= t_stop <= stopped_at * T_S
    assert m.position_rad == pytest.approx(J * w0 * w0 / (2 * prm.coulomb_nm), rel=1e-9)
    assert m.velocity_rad_s == 0.0


def test_coulomb_friction_stops_preset_motor_and_holds() -> None:
    # Full preset (viscous + lag): coasting stops in under J w0 / tau_c and then holds still.
    m = MotorPlant(DMB1045, period_s=T_S, n=2)
    m.set_state(velocity_rad_s=-3.0)
    for _ in range(int(J * 3.0 / DMB1045.coulomb_nm / T_S) + 2):
        m.advance([0.0, 0.0])
    assert m.velocity_rad_s == 0.0
    held = m.position_rad
    for _ in range(50):
        m.advance([0.2, 0.2])  # below stiction
    assert m.position_rad == held and m.velocity_rad_s == 0.0


def test_reversal_flips_friction_at_the_crossing() -> None:
    # w0 = +1 rad/s, u = -1 N·m (> stiction): decelerate at (u - tau_c)/J until
    # t_1 = J w0 / (tau_c - u), then accelerate at (u + tau_c)/J. Closed form, 1e-9 rel
    # (no lag, no viscous friction: the crossing correction is exact).
    prm = dataclasses.replace(DMB1045, viscous_nm_s_per_rad=0.0)
    m = MotorPlant(prm, period_s=T_S, n=2, current_lag=False)
    w0, u, tc = 1.0, -1.0, prm.coulomb_nm
    m.set_state(velocity_rad_s=w0)
    for _ in range(50):
        m.advance([u, u])
    t = 50 * T_S
    a1, a2 = (u - tc) / J, (u + tc) / J
    t1 = -w0 / a1
    assert 0.0 < t1 < t and (t1 / (T_S / 2)) % 1.0 > 0.1  # crossing inside a sub-interval
    theta = w0 * t1 + 0.5 * a1 * t1 * t1 + 0.5 * a2 * (t - t1) ** 2
    assert m.velocity_rad_s == pytest.approx(a2 * (t - t1), rel=1e-9)
    assert m.position_rad == pytest.approx(theta, rel=1e-9)


def test_stiction_and_breakaway() -> None:
    # |u| <= tau_s from rest: no motion at all. u > tau_s: theta = (u - tau_c) t^2 / (2J).
    prm = dataclasses.replace(DMB1045, viscous_nm_s_per_rad=0.0)
    m = MotorPlant(prm, period_s=T_S, n=2, current_lag=False)
    for _ in range(100):
        m.advance([0.99 * prm.stiction_nm, -0.99 * prm.stiction_nm])
    assert m.position_rad == 0.0 and m.velocity_rad_s == 0.0
    m.reset()
    u = 1.0
    for _ in range(100):
        m.advance([-u, -u])
    t = 100 * T_S
    assert m.position_rad == pytest.approx(-(u - prm.coulomb_nm) * t * t / (2 * J), rel=1e-12)


def test_torque_clamp_and_flag() -> None:
    # Commands beyond ±torque_limit_nm are clamped (acceleration = limit / J) and flagged.
    m = _ideal()
    m.advance([45.0, 10.0])
    assert m.clamped
    h = T_S / 2
    assert m.velocity_rad_s == pytest.approx((30.0 * h + 10.0 * h) / J, rel=1e-12)
    m.advance([10.0, -10.0])
    assert not m.clamped
    m.advance([0.0, -1e9])
    assert m.clamped
    t_before, th_before = m.time_s, m.position_rad
    with pytest.raises(PlantError, match="NaN"):
        m.advance([0.0, math.nan])
    assert (m.time_s, m.position_rad) == (t_before, th_before)  # nothing applied


def test_ndarray_input_same_as_list() -> None:
    a = MotorPlant(DMB1045, period_s=T_S, n=2)
    b = MotorPlant(DMB1045, period_s=T_S, n=2)
    rng = np.random.default_rng(5)
    for row in rng.uniform(-2.0, 2.0, (200, 2)):
        assert a.advance(row) == b.advance(row.tolist())
    assert type(a.position_rad) is float


def test_load_inertia_step_changes_acceleration_5x() -> None:
    # Load step to 5 J at t = 1 s (a period boundary): acceleration drops 5x; omega is
    # continuous. Tolerance 1e-9 rel.
    m = _ideal(load_steps=((1.0, 5.0),))
    tau = 3.0
    velocities = []
    for _ in range(500):
        m.advance([tau, tau])
        velocities.append(m.velocity_rad_s)
    assert m.load_inertia_factor == 1.0
    for _ in range(500):
        m.advance([tau, tau])
        velocities.append(m.velocity_rad_s)
    assert m.load_inertia_factor == 5.0
    acc = np.diff(velocities) / T_S
    assert acc[100] == pytest.approx(tau / J, rel=1e-9)
    assert acc[800] == pytest.approx(tau / (5 * J), rel=1e-9)
    assert acc[100] / acc[800] == pytest.approx(5.0, rel=1e-9)
    assert m.inertia_kgm2 == pytest.approx(5 * J)
    # manual factor, and reset undoes the step
    m.set_load_inertia_factor(2.0)
    assert m.inertia_kgm2 == pytest.approx(2 * J)
    m.reset()
    assert m.load_inertia_factor == 1.0


def test_load_step_mid_period_applies_at_next_subinterval() -> None:
    m = _ideal(load_steps=((0.0105, 4.0),))  # between sub-interval boundaries 10 ms, 11 ms
    for _ in range(5):
        m.advance([1.0, 1.0])
    assert m.load_inertia_factor == 1.0
    v0 = m.velocity_rad_s
    m.advance([1.0, 1.0])  # sub-intervals [10, 11) ms at J, [11, 12) ms at 4 J
    h = T_S / 2
    assert m.velocity_rad_s - v0 == pytest.approx(h / J + h / (4 * J), rel=1e-12)


@pytest.mark.parametrize("revs", [10_000, -10_000])
def test_encoder_counts_multi_turn(revs: int) -> None:
    # Exact integer floor(theta cpr / 2pi) over ±10^4 revolutions: at count centres the
    # reading is exactly N*cpr + c; through the int32 wire wrap and drivers' Unwrapper the
    # multi-turn count is recovered.
    m = _ideal()
    for c in (0, 1, 12345, CPR - 1):
        m.set_state(position_rad=2 * math.pi * (revs + (c + 0.5) / CPR))
        assert m.encoder_counts() == revs * CPR + c
    m.set_state(position_rad=-1e-9)
    assert m.encoder_counts() == -1
    # Drive to beyond 10^4 revolutions with the torque limit (about 9.9 s).
    m.reset()
    unwrap = Unwrapper(start_counts=0)
    sign = 1.0 if revs > 0 else -1.0
    k = 0
    while abs(m.encoder_counts()) < abs(revs) * CPR:
        m.advance([sign * 30.0, sign * 30.0])
        k += 1
        counts = m.encoder_counts()
        assert unwrap.update(wrap_int32(counts)) == counts
        t = k * T_S
        # floor of the analytic angle in counts, allowing 1e-3 count of rounding
        x = sign * 30.0 * t * t / (2 * J) * CPR / (2 * math.pi)
        assert -1.0 - 1e-3 < counts - x <= 1e-3
    assert abs(m.encoder_counts()) > 2**32  # wrapped on the wire more than once
    assert isinstance(m.encoder_counts(), int)


def test_noise_is_deterministic_by_seed() -> None:
    # Same seed -> same counts; different seed -> different; std close to the requested one
    # (4096-sample estimate, 10 %); noise never touches the physical angle.
    def run(seed: int) -> tuple[list[int], float]:
        m = MotorPlant(DMB1045, period_s=T_S, n=2, seed=seed, noise_counts_std=3.0)
        out = []
        for _ in range(4096):
            m.advance([0.0, 0.0])
            out.append(m.encoder_counts())
            assert m.encoder_counts() == out[-1]  # one draw per period
        return out, m.position_rad

    a, pos_a = run(1)
    b, _ = run(1)
    c, _ = run(2)
    assert a == b
    assert a != c
    assert pos_a == 0.0
    assert np.std(a) == pytest.approx(3.0, rel=0.1)


def test_encoder_glitch_hook() -> None:
    m = _ideal()
    m.set_state(position_rad=1.0)
    clean = m.encoder_counts()
    m.encoder_hook = lambda counts: counts + 1000
    assert m.encoder_counts() == clean + 1000
    m.encoder_hook = None
    assert m.encoder_counts() == clean


def test_load_torque_disturbance() -> None:
    m = _ideal()
    m.set_load_torque(-1.0)
    for _ in range(100):
        m.advance([3.0, 3.0])
    t = 100 * T_S
    assert m.position_rad == pytest.approx(2.0 * t * t / (2 * J), rel=1e-12)


def test_bad_arguments() -> None:
    with pytest.raises(PlantError, match="inertia_kgm2"):
        dataclasses.replace(DMB1045, inertia_kgm2=-1.0)
    with pytest.raises(PlantError, match="stiction"):
        dataclasses.replace(DMB1045, stiction_nm=0.1)
    with pytest.raises(PlantError, match="period_s"):
        MotorPlant(DMB1045, period_s=0.0, n=2)
    with pytest.raises(PlantError, match="load_steps"):
        MotorPlant(DMB1045, period_s=T_S, n=2, load_steps=((1.0, 0.0),))
    m = MotorPlant(DMB1045, period_s=T_S, n=2)
    with pytest.raises(PlantError, match="2 values"):
        m.advance([1.0])
    assert isinstance(DMB1045, MotorParams)
