"""n-delay limiting-zero MRACS (Mizuno 2007, sections 3-7) in closed loop with exact plants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from firmware_sim.motor import DMB1045
from firmware_sim.plant import LtiPlant
from hil.adaptive import ControlLaw, NDelayMracs
from hil.adaptive.options import EstimatorOptions
from hil.build.presets import (
    DD_MOTOR_ESTIMATOR,
    PLANT49_DEN,
    PLANT49_NUM,
    dd_motor,
    mizuno_section6,
)
from hil.design.diophantine import solve_diophantine
from hil.design.limiting_zeros import limiting_zero_design, limiting_zero_polys
from hil.design.poly import pmul
from hil.errors import ConfigError, EstimatorError

A_STAR_DD = [1.0, -1.4, 0.49]  # (1 - 0.7 z^-1)^2, section 7
A_STAR_49 = [float(x) for x in np.polynomial.polynomial.polypow([1.0, -0.85], 4)]  # section 6

FIXED = EstimatorOptions(adaptive=False)  # fixed gains: θ stays θ(0)


def closed_loop(
    law: NDelayMracs,
    plant: LtiPlant,
    y_m: np.ndarray,
    periods: int,
    *,
    miss_every: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the law against an exact n-delay plant; d = 2 adds one period of transport delay.

    ``miss_every`` > 0 emulates a drive that misses every k-th setpoint and holds the last
    sub-period value instead; the law is told through record_applied (docs/architecture.md).
    """
    d = law.delay_periods
    n = law.n
    ys = np.zeros(periods)
    us = np.zeros((periods, n))
    queue = [np.zeros(n) for _ in range(d - 1)]
    last = np.zeros(n)
    for i in range(periods):
        y = plant.output()
        ys[i] = y
        u = law.step(y, float(y_m[i + d]))
        if miss_every and i % miss_every == miss_every - 1:
            u = np.full(n, last[-1])
            law.record_applied(u)
        us[i] = u
        last = u
        queue.append(u)
        plant.advance(queue.pop(0).tolist())
    return ys, us


def smooth_reference(periods: int, period_s: float, a_star: list[float], freq: float) -> np.ndarray:
    """Step + sine (section 6) through the model A*(1)/A*, zero for the first 5 periods."""
    t = np.arange(periods + 5) * period_s
    r = (t >= 5 * period_s) * (1.0 + 0.5 * np.sin(2 * np.pi * freq * t))
    return np.asarray(lfilter([sum(a_star)], a_star, r))


def integrator_theta(r: int, n: int) -> list[float]:
    """θ of 1/s^r: A = (1 - z^-1)^r, B_jN = 1 (the limiting-zero model is exact, eq. 14)."""
    a = np.polynomial.polynomial.polypow([1.0, -1.0], r)
    return [float(x) for x in a[1:]] + [1.0] * n


CASES = [(r, n) for n in (1, 2, 3, 4) for r in (1, 2, 3) if not (n == 1 and r > 1)]


@pytest.mark.parametrize("delay", [1, 2])
@pytest.mark.parametrize(("r", "n"), CASES)
def test_exact_model_following_on_integrators(r: int, n: int, delay: int) -> None:
    # Eqs. (20)-(25) with the true parameters of 1/s^r: A* (y - y_m) = 0 from rest, so the
    # sampled error is at rounding level. Tolerance: 1e-9 relative to max|y_m| (observed ~1e-15).
    period_s = 0.01
    law = NDelayMracs(
        n=n,
        delay_periods=delay,
        nd=r,
        b_l=limiting_zero_polys(r, n, period_s),
        a_star=A_STAR_DD,
        theta0=integrator_theta(r, n),
        estimator=FIXED,
    )
    assert isinstance(law, ControlLaw)
    plant = LtiPlant([1.0], [1.0] + [0.0] * r, period_s=period_s, n=n)
    y_m = smooth_reference(300, period_s, A_STAR_DD, 2.0)
    ys, _ = closed_loop(law, plant, y_m, 300)
    assert np.max(np.abs(ys - y_m[:300])) < 1e-9 * np.max(np.abs(y_m))


def test_diophantine_and_zero_assignment_identities() -> None:
    # Eq. (44): Â L + z^-d D̂ = A*; eq. (21)/(30): Σ G_j B_jL = B* also with the Ω design, and
    # G_j(1)/B̂_jN(1) is the same for every j (eq. 33 at the zero z = 1 of Ω = 1 - z^-1).
    # Tolerance 1e-12 (relative to the coefficient size).
    rng = np.random.default_rng(0)
    period_s = 0.03
    for d in (1, 2, 3):
        n, r, nd, m = 3, 3, 4, 1
        b_l = limiting_zero_polys(r, n, period_s)
        theta = list(rng.normal(size=nd)) + list(1.0 + 0.2 * rng.normal(size=n * (m + 1)))
        law = NDelayMracs(
            n=n, delay_periods=d, nd=nd, m=m, b_l=b_l, a_star=A_STAR_49, theta0=theta,
            estimator=FIXED, zero_radius_max=math.inf,
        )
        ell, dd = law.diophantine
        l_ref, d_ref = solve_diophantine([1.0, *theta[:nd]], A_STAR_49, d)
        np.testing.assert_allclose(ell, l_ref, atol=1e-12)
        np.testing.assert_allclose(dd, d_ref[: len(dd)], atol=1e-12)
        lhs: np.ndarray = np.zeros(1)
        for g, bl in zip(law.compensators, b_l, strict=True):
            lhs = np.polynomial.polynomial.polyadd(lhs, pmul(g, bl))
        lhs = np.trim_zeros(lhs, "b") if np.any(lhs) else lhs
        scale = max(abs(x) for x in lhs)
        np.testing.assert_allclose(lhs[0], 1.0, rtol=1e-12)
        assert np.all(np.abs(lhs[1:]) < 1e-12 * scale)
        b_n = [theta[nd + j * (m + 1) : nd + (j + 1) * (m + 1)] for j in range(n)]
        ratios = [sum(g) / sum(b) for g, b in zip(law.compensators, b_n, strict=True)]
        np.testing.assert_allclose(ratios, ratios[0], rtol=1e-12)


@pytest.mark.parametrize("n", [2, 3])
def test_near_exact_following_on_plant_49(n: int) -> None:
    # Section 6 design with the limiting-zero fit of (49) as fixed parameters: B_je (eq. 18)
    # is ignored, so following is near-exact. Tolerance: max|e| < 1 % of max|y_m|.
    law = mizuno_section6(n, estimator=FIXED)
    plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=0.03, n=n)
    y_m = smooth_reference(2000, 0.03, A_STAR_49, 0.08)
    ys, _ = closed_loop(law, plant, y_m, 2000)
    assert np.max(np.abs(ys - y_m[:2000])) < 0.01 * np.max(np.abs(y_m))


@pytest.mark.parametrize("n", [2, 3])
def test_input_difference_improvement_for_a_step(n: int) -> None:
    # Section 4, eqs. (29)-(34), Ω = 1 - z^-1: with the improvement the sub-period input
    # differences u_j - u_{j+1} go to zero for a step (below 1e-9 of |u|); without it they
    # settle at a non-zero value (above 1 % of |u|). Plant (49), fixed parameters.
    results = {}
    for omega in ((1.0, -1.0), None):
        law = mizuno_section6(n, estimator=FIXED, omega=omega)
        plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=0.03, n=n)
        y_m = smooth_reference(1500, 0.03, A_STAR_49, 0.0)  # pure step through the model
        _, us = closed_loop(law, plant, y_m, 1500)
        results[omega is not None] = (np.max(np.abs(np.diff(us[-1]))), np.max(np.abs(us[-1])))
    du_on, u_on = results[True]
    du_off, u_off = results[False]
    assert du_on < 1e-9 * u_on
    assert du_off > 1e-2 * u_off


@pytest.mark.parametrize("n", [2, 3])
def test_adaptive_convergence_on_plant_49(n: int) -> None:
    # Section 6 adaptive design (λ1 = 1, λ2 = 0), started from the limiting-zero fit of a
    # different plant 2(s+4)/((s+1.5)(s+2.5)(s+3.5)(s+5)). Tolerance: over the second half of
    # 90 s the error is < 1e-3 (the reference is ~1.5), and 10x smaller than in the first half.
    theta_wrong, _, _, _ = limiting_zero_design(
        [2.0, 8.0], np.poly([-1.5, -2.5, -3.5, -5.0]).tolist(), period_s=0.03, n=n
    )
    law = mizuno_section6(n, theta0=theta_wrong)
    plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=0.03, n=n)
    periods = 3000
    y_m = smooth_reference(periods, 0.03, A_STAR_49, 0.08)
    ys, us = closed_loop(law, plant, y_m, periods)
    e = ys - y_m[:periods]
    late = np.max(np.abs(e[periods // 2 :]))
    assert late < 1e-3
    assert late < 0.1 * np.max(np.abs(e[: periods // 2]))
    assert np.all(np.isfinite(us))


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("delay", [1, 2])
@pytest.mark.parametrize("j_factor", [0.5, 5.0])
def test_adaptive_convergence_on_dd_motor(delay: int, j_factor: float, shared: bool) -> None:
    # Section 7 design on 1/(J s^2), J of the DMB1045, torque limit 30 N·m, started from a wrong
    # inertia. δ = 1e-6 rad (about one encoder count; the paper's 0.001 rad leaves b̂ inside
    # the dead zone once tracking is good). Tolerance: the b̂_j0 converge to 1/J within 1 %,
    # and the error over the last 5 s is < 1e-5 rad. ``shared``: one B_N for both inputs.
    j_true = DMB1045.inertia_kgm2
    law = dd_motor(
        delay_periods=delay, inertia_kg_m2=j_factor * j_true,
        estimator=dataclasses.replace(DD_MOTOR_ESTIMATOR, dead_zone=1e-6),
        shared_b_n=shared,
    )
    plant = LtiPlant([1.0 / j_true], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    periods = 5000
    y_m = smooth_reference(periods, 0.002, A_STAR_DD, 1.0)
    ys, us = closed_loop(law, plant, y_m, periods)
    assert np.max(np.abs(us)) <= 30.0
    assert np.max(np.abs(ys[periods // 2 :] - y_m[periods // 2 : periods])) < 1e-5
    np.testing.assert_allclose(law.theta[2:], 1.0 / j_true, rtol=1e-2)


def test_regressor_uses_the_applied_input() -> None:
    # Saturation/miss awareness (docs/architecture.md): a drive that misses every 7th setpoint
    # and holds the last sub-period value. With the true parameters and record_applied the
    # prediction error (eq. 40) stays at rounding level (< 1e-12 rad) and the torque never
    # exceeds the limit.
    law = dd_motor(estimator=FIXED, torque_limit_nm=5.0)
    plant = LtiPlant([1.0 / DMB1045.inertia_kgm2], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    y_m = smooth_reference(1000, 0.002, A_STAR_DD, 2.0)
    worst = 0.0
    clamped = 0
    d = law.delay_periods
    last = np.zeros(2)
    for i in range(1000):
        u = law.step(plant.output(), float(y_m[i + d]))
        worst = max(worst, abs(law.prediction_error))
        clamped += int(law.saturated)
        assert np.max(np.abs(u)) <= 5.0
        if i % 7 == 6:
            u = np.full(2, last[-1])
            law.record_applied(u)
        last = u
        plant.advance(u.tolist())
    assert clamped > 10  # the limit was really active
    assert worst < 1e-12


def test_nonfinite_measurement_policies() -> None:
    # A NaN measurement never reaches the histories: the law outputs zero torque, freezes the
    # estimator and keeps producing finite inputs afterwards ("freeze"); with "raise" it raises
    # EstimatorError (an ArithmeticError) so the loop can go torque-off.
    law = dd_motor()
    for i in range(10):
        law.step(0.001 * i, 0.001 * i)
    theta = law.theta
    u = law.step(math.nan, 0.0)
    assert law.telemetry()["frozen"] == 1.0 and law.nonfinite_inputs == 1
    np.testing.assert_array_equal(u, [0.0, 0.0])
    for i in range(10, 20):
        assert np.all(np.isfinite(law.step(0.001 * i, 0.001 * i)))
    assert law.theta == theta  # frozen until reset()
    assert np.isfinite(law.v) and np.all(np.isfinite(law.telemetry()["u"]))
    strict = NDelayMracs(
        n=2, delay_periods=1, nd=2, b_l=limiting_zero_polys(2, 2, 0.002), a_star=A_STAR_DD,
        theta0=[-2.0, 1.0, 40.0, 40.0], estimator=EstimatorOptions(on_nonfinite="raise"),
    )
    strict.step(0.0, 0.0)
    with pytest.raises(EstimatorError):
        strict.step(math.inf, 0.0)
    fixed = NDelayMracs(
        n=2, delay_periods=1, nd=2, b_l=limiting_zero_polys(2, 2, 0.002), a_star=A_STAR_DD,
        theta0=[-2.0, 1.0, 40.0, 40.0],
        estimator=EstimatorOptions(adaptive=False, on_nonfinite="raise"),
    )
    with pytest.raises(ArithmeticError):
        fixed.step(0.0, math.nan)


def test_reset_telemetry_and_factories() -> None:
    law = dd_motor()
    # eq. (51): B_1L = T^2/8 (3 + z^-1), B_2L = T^2/8 (1 + 3 z^-1); tolerance 1e-15 relative
    t2 = 0.002**2 / 8
    np.testing.assert_allclose(law.b_l, [[3 * t2, t2], [t2, 3 * t2]], rtol=1e-12)
    y_m = smooth_reference(200, 0.002, A_STAR_DD, 1.0)
    plant = LtiPlant([1.0 / 0.03], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    first, _ = closed_loop(law, plant, y_m, 200)
    theta_end = law.theta
    law.reset()
    plant.reset()
    second, _ = closed_loop(law, plant, y_m, 200)
    np.testing.assert_array_equal(first, second)
    assert law.theta == theta_end
    tel = law.telemetry()
    for key in ("theta", "trace_p", "v", "u", "mr_error", "prediction_error", "frozen"):
        assert key in tel
    assert np.asarray(tel["u"]).shape == (2,)
    assert tel["mr_error"] == pytest.approx(second[-1] - y_m[199], abs=1e-15)
    with pytest.raises(ConfigError):
        NDelayMracs(n=2, delay_periods=0, nd=2, b_l=law.b_l, a_star=A_STAR_DD, theta0=[0.0] * 4)
    with pytest.raises(ConfigError):
        NDelayMracs(n=2, delay_periods=1, nd=2, b_l=law.b_l, a_star=A_STAR_DD, theta0=[0.0] * 3)


def test_computational_delay_uses_the_previous_estimate() -> None:
    # Eqs. (42)-(43) with d_c = 1: the law is designed from θ̂(i - 1), not θ̂(i) (exact equality).
    kwargs = dict(
        n=2, delay_periods=1, nd=2, b_l=limiting_zero_polys(2, 2, 0.002), a_star=A_STAR_DD,
        theta0=[-2.0, 1.0, 30.0, 30.0], estimator=EstimatorOptions(p0=0.1),
    )
    law = NDelayMracs(computational_delay_periods=1, **kwargs)  # type: ignore[arg-type]
    y_m = smooth_reference(60, 0.002, A_STAR_DD, 1.0)
    plant = LtiPlant([1.0 / DMB1045.inertia_kgm2], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    previous = law.theta
    for i in range(50):
        u = law.step(plant.output(), float(y_m[i + 1]))
        assert law.controller_theta == previous
        previous = law.theta
        plant.advance(u.tolist())
    assert law.theta != [-2.0, 1.0, 30.0, 30.0]


@pytest.mark.parametrize("n", [2, 3])
def test_per_period_omega_design_equals_hil_design(n: int) -> None:
    # The law's closed-form per-period solution of eq. (33) (at the zero of Ω = 1 - z^-1) and
    # the polynomial construction of eqs. (29)-(34) in hil.design give the same G_j for the
    # same B_jN (plant (49) fit). Tolerance 1e-12 relative to the largest coefficient.
    from hil.design.zero_assignment import input_difference_compensators

    law = mizuno_section6(n, estimator=FIXED)
    m1 = law.m + 1
    b_n = [law.theta[law.nd + j * m1 : law.nd + (j + 1) * m1] for j in range(n)]
    reference = input_difference_compensators(law.b_l, law.b_star, (1.0, -1.0), b_n)
    for mine, theirs in zip(law.compensators, reference, strict=True):
        scale = float(np.max(np.abs(theirs)))
        np.testing.assert_allclose(mine, theirs, rtol=0.0, atol=1e-12 * scale)


@pytest.mark.parametrize("delay", [1, 2])
def test_error_obeys_the_design_polynomial_from_an_offset_start(delay: int) -> None:
    # Eqs. (22)-(25): with true parameters, A*(z^-1) e(i) = 0 once the regressor history is
    # real (i >= nd + d + deg A*), so an initial offset decays exactly with the poles of A*
    # (0.7, 0.7 for the DD design). Plant 1/s^2 starting at y = 0.1 rad, ẏ = 0.5 rad/s, y_m = 0.
    # Tolerance: |A* e| < 1e-12 rad while |e| is still > 1e-4 rad at the start of the window.
    law = NDelayMracs(
        n=2, delay_periods=delay, nd=2, b_l=limiting_zero_polys(2, 2, 0.002), a_star=A_STAR_DD,
        theta0=integrator_theta(2, 2), estimator=FIXED,
    )
    plant = LtiPlant([1.0], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    plant.set_state([0.1, 0.5])
    ys, _ = closed_loop(law, plant, np.zeros(80), 60)
    start = 2 + delay + 2
    residual = np.convolve(ys, A_STAR_DD)[start:60]
    assert np.max(np.abs(residual)) < 1e-12
    assert abs(ys[start]) > 1e-4
