"""Diophantine (Mizuno 2007 eq. 25) and Bezout (eq. 21) solvers: residuals exactly zero."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hil.design.diophantine import solve_bezout, solve_diophantine
from hil.design.limiting_zeros import limiting_zero_polys
from hil.design.poly import padd, pequal, pfrom_zeros, pmul
from hil.errors import DesignError

# Real zeros inside and outside the unit circle: stable and unstable A(z^-1).
zero_values = st.floats(-2.5, 2.5, allow_nan=False).filter(lambda x: abs(x) > 0.02)
zero_lists = st.lists(zero_values, min_size=1, max_size=5)


def _shift(p: np.ndarray, d: int) -> np.ndarray:
    return np.concatenate([np.zeros(d), p])


@settings(max_examples=80, deadline=None)
@given(zero_lists, zero_lists, st.integers(1, 4))
def test_diophantine_residual_is_zero(a_zeros: list[float], s_zeros: list[float], d: int) -> None:
    a = pfrom_zeros(a_zeros)  # monic: 1 + a_1 z^-1 + ...
    a_star = pfrom_zeros(s_zeros)
    ell, dd = solve_diophantine(a, a_star, d)
    assert ell.size == d  # deg L = d - 1 (eq. 23)
    assert ell[0] == 1.0  # monic
    lhs = padd(pmul(a, ell), _shift(dd, d))
    assert pequal(lhs, a_star, rtol=1e-9, atol=1e-9)
    # D has at most max(deg A, deg A* - d + 1) coefficients (eq. 24)
    assert dd.size == max(a.size - 1, a_star.size - d, 1)


def test_diophantine_hand_example() -> None:
    # A = 1 - 1.5 z^-1 + 0.5 z^-2, A* = 1 - 0.7 z^-1, d = 2:
    # L = 1 + 0.8 z^-1; A L = 1 - 0.7 z^-1 - 0.7 z^-2 + 0.4 z^-3 ; D = 0.7 - 0.4 z^-1
    ell, dd = solve_diophantine([1, -1.5, 0.5], [1, -0.7], 2)
    np.testing.assert_allclose(ell, [1.0, 0.8], rtol=0, atol=1e-15)
    np.testing.assert_allclose(dd, [0.7, -0.4], rtol=0, atol=1e-15)


def test_diophantine_rejects_bad_delay_and_a0() -> None:
    with pytest.raises(DesignError):
        solve_diophantine([1, -0.5], [1], 0)
    with pytest.raises(DesignError):
        solve_diophantine([0, 1], [1], 1)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.lists(zero_values, min_size=1, max_size=3), min_size=2, max_size=3),
    st.lists(zero_values, max_size=2),
)
def test_bezout_residual_is_zero(b_zero_sets: list[list[float]], s_zeros: list[float]) -> None:
    bs = [pfrom_zeros(zs, 1.0 + k) for k, zs in enumerate(b_zero_sets)]
    # skip nearly-common zeros (then the identity is ill-posed, not a solver bug)
    for z in b_zero_sets[0]:
        assume(not all(min(abs(z - w) for w in zs) < 0.05 for zs in b_zero_sets[1:]))
    b_star = pfrom_zeros(s_zeros)
    gs = solve_bezout(bs, b_star)
    assert len({g.size for g in gs}) == 1
    total = np.zeros(1)
    for g, b in zip(gs, bs, strict=True):
        total = padd(total, pmul(g, b))
    assert pequal(total, b_star, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize(("r", "n"), [(1, 1), (2, 2), (2, 3), (3, 3), (3, 4), (4, 4), (5, 6)])
def test_bezout_scalar_gains_iff_n_ge_r(r: int, n: int) -> None:
    # errata: scalar g_j exist iff n >= r (docs/papers.md, errata)
    b_l = limiting_zero_polys(r, n, 0.002)
    gs = solve_bezout(b_l, [1.0])
    assert all(g.size == 1 for g in gs)
    total = np.zeros(1)
    for g, b in zip(gs, b_l, strict=True):
        total = padd(total, pmul(g, b))
    assert pequal(total, [1.0], rtol=1e-10)


@pytest.mark.parametrize(("r", "n"), [(3, 2), (4, 2), (5, 3), (4, 3)])
def test_bezout_needs_polynomials_when_n_lt_r(r: int, n: int) -> None:
    b_l = limiting_zero_polys(r, n, 0.002)
    gs = solve_bezout(b_l, [1.0])
    assert min(g.size for g in gs) >= 2
    total = np.zeros(1)
    for g, b in zip(gs, b_l, strict=True):
        total = padd(total, pmul(g, b))
    assert pequal(total, [1.0], rtol=1e-9)


def test_bezout_dd_motor_gains() -> None:
    # DD motor, eq. (51): B_1L = c(3 + z^-1), B_2L = c(1 + 3 z^-1), c = T^2/8; B* = 1
    # -> g_1 = 3/(8c), g_2 = -1/(8c) (opposite signs: the alternating input of section 4)
    t = 0.002
    c = t**2 / 8
    gs = solve_bezout([[3 * c, c], [c, 3 * c]], [1.0])
    np.testing.assert_allclose([gs[0][0], gs[1][0]], [3 / (8 * c), -1 / (8 * c)], rtol=1e-12)


def test_bezout_single_channel_cannot_assign_zeros() -> None:
    # n = 1, r = 2: G B_1L = 1 has no polynomial solution
    with pytest.raises(DesignError):
        solve_bezout(limiting_zero_polys(2, 1, 0.01), [1.0])


def test_bezout_common_factor_is_rejected() -> None:
    f = [1.0, -0.5]
    with pytest.raises(DesignError):
        solve_bezout([pmul(f, [1, 2]), pmul(f, [1, -3])], [1.0])
