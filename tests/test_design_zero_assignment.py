"""Zero assignment (Mizuno 2007 eqs. 20-21) and the input-difference compensators (eqs. 29-34)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from hil.design.diophantine import solve_bezout
from hil.design.limiting_zeros import limiting_zero_model, limiting_zero_polys
from hil.design.ndelay import ndelay_model
from hil.design.poly import (
    FloatArray,
    max_zero_radius,
    padd,
    pdivmod,
    pequal,
    pmul,
    pmul_floats,
    psub,
)
from hil.design.zero_assignment import (
    ClosedFormInputDifference,
    feedforward_compensators,
    input_difference_compensators,
)
from hil.errors import ConfigError, DesignError

NUM49 = [1.0, 5.0]
DEN49 = [1.0, 10.0, 35.0, 50.0, 24.0]


def _sum_gb(gs: list[FloatArray], bs: list[FloatArray]) -> FloatArray:
    total = np.zeros(1)
    for g, b in zip(gs, bs, strict=True):
        total = padd(total, pmul(g, b))
    return total


def _divisible(x: FloatArray, omega: FloatArray, size: float) -> bool:
    _, rem = pdivmod(x, omega)
    return float(np.max(np.abs(rem))) <= 1e-9 * size


def _sinusoid_model(omega_rad_s: float, period_s: float) -> FloatArray:
    return np.array([1.0, -2.0 * np.cos(omega_rad_s * period_s), 1.0])


def test_dd_motor_gains_have_opposite_signs_and_the_fix_equalizes_them() -> None:
    # n = r = 2, B* = 1, c = T^2/8 (eq. 51): eq. (21) gives g_1 = 3/(8c), g_2 = -1/(8c).
    # Eqs. (29)-(34) with Omega = 1 - z^-1: G_1 = (5 - 3 z^-1)/(16c), G_2 = (1 + z^-1)/(16c)
    # (worked by hand: T_1 = -T_2 = -1/(16 c^2)); both equal 1/(8c) at z = 1.
    t = 0.002
    c = t**2 / 8
    b_l = limiting_zero_polys(2, 2, t)
    g1, g2 = feedforward_compensators(b_l, [1.0])
    np.testing.assert_allclose([g1[0] * c, g2[0] * c], [3 / 8, -1 / 8], rtol=1e-12)
    h1, h2 = input_difference_compensators(b_l, [1.0])
    np.testing.assert_allclose(h1 * 16 * c, [5.0, -3.0], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(h2 * 16 * c, [1.0, 1.0], rtol=1e-10, atol=1e-10)
    assert pequal(_sum_gb([h1, h2], b_l), [1.0], rtol=1e-10)


@pytest.mark.parametrize(("r", "n"), [(1, 1), (2, 2), (2, 3), (3, 3), (3, 4), (4, 2), (4, 4)])
def test_feedforward_identity(r: int, n: int) -> None:
    b_l = limiting_zero_polys(r, n, 0.03)
    b_star = [1.0, -0.4][:r]  # deg B* <= r - 1
    gs = feedforward_compensators(b_l, b_star)
    assert pequal(_sum_gb(gs, b_l), b_star, rtol=1e-10)
    assert all(g.size == 1 for g in gs) == (n >= r)  # errata: scalar gains iff n >= r


@pytest.mark.parametrize(("r", "n"), [(2, 2), (2, 3), (3, 3), (3, 2), (4, 4), (2, 8)])
@pytest.mark.parametrize("omega_kind", ["step", "sine"])
@pytest.mark.parametrize("minimal", [False, True])
def test_identity_kept_and_differences_divisible_by_omega(
    r: int, n: int, omega_kind: str, minimal: bool
) -> None:
    t = 0.03
    omega = np.array([1.0, -1.0]) if omega_kind == "step" else _sinusoid_model(2.0, t)
    b_l = limiting_zero_polys(r, n, t)
    b_star = [1.0]
    gs = input_difference_compensators(b_l, b_star, omega=omega, minimal_degree=minimal)
    w = omega.size - 1
    if not minimal:  # eq. (29): deg G_i = deg(prod_{k != i} B_kL) + deg T_i
        assert all(g.size == (n - 1) * (r - 1) + w for g in gs)
    # eq. (30): the assigned zeros are unchanged
    assert pequal(_sum_gb(gs, b_l), b_star, rtol=1e-9)
    size = max(float(np.max(np.abs(g))) for g in gs)
    for j in range(1, n):
        # eq. (33) with equal B_jN: G_{j-1} - G_j has Omega as a factor
        assert _divisible(psub(gs[j - 1], gs[j]), omega, size)
    if n >= 2:
        g0 = feedforward_compensators(b_l, b_star)
        # without the fix the differences are not divisible (the problem section 4 solves)
        assert not all(
            _divisible(psub(g0[j - 1], g0[j]), omega, max(float(np.max(np.abs(g))) for g in g0))
            for j in range(1, n)
        )


def test_with_fitted_b_n_the_inputs_settle_to_equal_values() -> None:
    # plant (49), n = 3, r = 3, T = 0.03: B_jN differ per channel; step v(i) = 1.
    t = 0.03
    lz = limiting_zero_model(ndelay_model(NUM49, DEN49, t, 3), 3)
    b_l, b_n = list(lz.b_l), list(lz.b_n)
    gs = input_difference_compensators(b_l, [1.0], b_n=b_n)
    assert pequal(_sum_gb(gs, b_l), [1.0], rtol=1e-9)
    size = max(float(np.max(np.abs(pmul(g, b)))) for g in gs for b in b_n)
    for j in range(1, 3):
        cross = psub(pmul(gs[j - 1], b_n[j]), pmul(gs[j], b_n[j - 1]))
        assert _divisible(cross, np.array([1.0, -1.0]), size)
    v = np.ones(400)
    u = np.array([lfilter(g, bn, v) for g, bn in zip(gs, b_n, strict=True)])  # eq. (20)
    spread = np.ptp(u[:, -1]) / np.max(np.abs(u[:, -1]))
    assert spread < 1e-9
    g0 = feedforward_compensators(b_l, [1.0])
    u0 = np.array([lfilter(g, bn, v) for g, bn in zip(g0, b_n, strict=True)])
    assert np.ptp(u0[:, -1]) / np.max(np.abs(u0[:, -1])) > 0.1  # the unfixed inputs alternate


def test_minimal_degree_variant() -> None:
    # n = r = 2: the joint minimal-degree solution is unique and equals the paper's
    t = 0.002
    c = t**2 / 8
    b_l = limiting_zero_polys(2, 2, t)
    h1, h2 = input_difference_compensators(b_l, [1.0], minimal_degree=True)
    np.testing.assert_allclose(h1 * 16 * c, [5.0, -3.0], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(h2 * 16 * c, [1.0, 1.0], rtol=1e-10, atol=1e-10)
    # n = 14 (a CAN FD setpoint), r = 2: 2 terms instead of 14
    b_l14 = limiting_zero_polys(2, 14, t)
    gs = input_difference_compensators(b_l14, [1.0], minimal_degree=True)
    assert all(g.size == 2 for g in gs)
    assert pequal(_sum_gb(gs, b_l14), [1.0], rtol=1e-9)
    values = [float(np.sum(g)) for g in gs]  # G_j(1): equal for the step model
    np.testing.assert_allclose(values, values[0], rtol=1e-9)
    paper = input_difference_compensators(b_l14, [1.0])
    assert all(g.size == 14 for g in paper)
    # with fitted B_jN (plant 49, n = 3, r = 3)
    lz = limiting_zero_model(ndelay_model(NUM49, DEN49, 0.03, 3), 3)
    gm = input_difference_compensators(list(lz.b_l), [1.0], b_n=list(lz.b_n), minimal_degree=True)
    assert pequal(_sum_gb(gm, list(lz.b_l)), [1.0], rtol=1e-9)
    steady = [float(np.sum(g) / np.sum(bn)) for g, bn in zip(gm, lz.b_n, strict=True)]
    np.testing.assert_allclose(steady, steady[0], rtol=1e-9)  # u_j(inf) equal for a step


def test_sine_reference_differences_vanish() -> None:
    # Omega = 1 - 2 cos(wT) z^-1 + z^-2: for v a sinusoid of w, u_j - u_{j+1} -> 0
    t, w = 0.03, 2.0
    omega = _sinusoid_model(w, t)
    b_l = limiting_zero_polys(3, 3, t)
    gs = input_difference_compensators(b_l, [1.0], omega=omega)
    v = np.sin(w * t * np.arange(300))
    u = np.array([lfilter(g, [1.0], v) for g in gs])
    diff = np.abs(u[0, 50:] - u[1, 50:]) + np.abs(u[1, 50:] - u[2, 50:])
    assert np.max(diff) <= 1e-8 * np.max(np.abs(u))


def test_omega_sharing_a_limiting_zero_is_rejected() -> None:
    # n = 3, r = 2: Omega = B_1L / c has the zero of B_1L, where P_2 and P_3 vanish.
    b_l = limiting_zero_polys(2, 3, 0.01)
    omega = b_l[0] / b_l[0][0]
    with pytest.raises(DesignError):
        input_difference_compensators(b_l, [1.0], omega=omega)


def test_single_channel_and_constant_omega_return_the_plain_solution() -> None:
    b_l = limiting_zero_polys(1, 1, 0.01)
    (g,) = input_difference_compensators(b_l, [1.0])
    np.testing.assert_allclose(g, [1.0 / 0.01], rtol=1e-12)
    b_l2 = limiting_zero_polys(2, 2, 0.01)
    same = input_difference_compensators(b_l2, [1.0], omega=[1.0])
    for g1, g2 in zip(same, feedforward_compensators(b_l2, [1.0]), strict=True):
        assert pequal(g1, g2)
    with pytest.raises(DesignError):
        input_difference_compensators(b_l2, [1.0], b_n=[[1.0]])


@pytest.mark.parametrize(
    "omega",
    [
        (1.0, -1.0),  # steps: the real-zero float path
        (1.0, -1.5, 0.5),  # two real zeros
        tuple(_sinusoid_model(2.0 * np.pi * 2.0, 0.03)),  # a 2 Hz sinusoid: complex zeros
    ],
)
@pytest.mark.parametrize("n", [2, 3])
def test_closed_form_input_difference_equals_the_polynomial_construction(
    n: int, omega: tuple[float, ...]
) -> None:
    # The closed form the laws re-solve every period (values at the zeros of Ω, Lagrange
    # interpolation) and the least-squares construction of eqs. (29)-(34) are the same G_j for
    # the same B_jN (plant (49) fit, m = 1). Tolerance 1e-9 of the largest coefficient.
    lz = limiting_zero_model(ndelay_model(NUM49, DEN49, 0.03, n), 3)
    b_l = [[float(x) for x in b] for b in lz.b_l]
    b_n = [[float(x) for x in b] for b in lz.b_n]
    g0 = [[float(x) for x in g] for g in solve_bezout([np.asarray(b) for b in b_l], [1.0])]
    design = ClosedFormInputDifference(b_l, g0, omega)
    assert design.active and design.real == (len(omega) == 2 or omega[1] == -1.5)
    mine = design.compensators(b_n)
    theirs = input_difference_compensators(b_l, [1.0], omega, b_n)
    for gm, gt in zip(mine, theirs, strict=True):
        scale = float(np.max(np.abs(gt)))
        np.testing.assert_allclose(gm[: gt.size], gt, rtol=0.0, atol=1e-9 * scale)
        assert np.all(np.abs(gm[gt.size :]) <= 1e-9 * scale)


def test_closed_form_input_difference_off_and_refused_cases() -> None:
    b_l = [[1.0, 3.0], [3.0, 1.0]]
    g0 = [[0.375], [-0.125]]
    off = ClosedFormInputDifference(b_l, g0, None)
    assert not off.active and off.compensators([[1.0], [1.0]]) is g0
    assert not ClosedFormInputDifference([[1.0]], [[1.0]], (1.0, -1.0)).active  # n = 1
    with pytest.raises(ConfigError, match="simple zeros"):
        ClosedFormInputDifference(b_l, g0, (1.0, -2.0, 1.0))  # (1 - z^-1)^2
    with pytest.raises(ConfigError, match="omega"):
        ClosedFormInputDifference(b_l, g0, (0.0, 1.0))
    # Ω = 1 + 3 z^-1 vanishes where B_1L = 1 + 3 z^-1 does: P_2 = B_1L is zero there
    with pytest.raises(ConfigError, match="zero of Ω"):
        ClosedFormInputDifference(b_l, g0, (1.0, 3.0))


def test_max_zero_radius_and_pmul_floats_agree_with_the_array_functions() -> None:
    rng = np.random.default_rng(1)
    for deg in (1, 2, 3):
        for _ in range(20):
            b = [float(x) for x in rng.normal(size=deg + 1)]
            expected = float(np.max(np.abs(np.roots(b))))
            assert max_zero_radius(b) == pytest.approx(expected, rel=1e-9)
            other = [float(x) for x in rng.normal(size=3)]
            np.testing.assert_allclose(pmul_floats(b, other), pmul(b, other), rtol=1e-12)
    assert max_zero_radius([0.0, 1.0]) == np.inf
    assert max_zero_radius([2.0, 0.0, 0.0]) == 0.0
