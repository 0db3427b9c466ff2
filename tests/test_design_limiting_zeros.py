"""n-delay limiting zeros (Mizuno 2007, eqs. 14-15) and the limiting-zero model (eqs. 16-19)."""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest

from hil.design.limiting_zeros import (
    limiting_zero_coefficients,
    limiting_zero_model,
    limiting_zero_polys,
    limiting_zero_scale,
)
from hil.design.ndelay import ndelay_model
from hil.design.poly import pequal, pmul, pzeros
from hil.errors import DesignError

NUM49 = [1.0, 5.0]
DEN49 = [1.0, 10.0, 35.0, 50.0, 24.0]


def test_eq51_three_delay_third_order() -> None:
    # eq. (51), n = 3, r = 3: T^3/162 (19 + 34 z^-1 + z^-2), (7 + 40 z^-1 + 7 z^-2),
    # (1 + 34 z^-1 + 19 z^-2) -- exact integers
    assert limiting_zero_coefficients(3, 3) == [[19, 34, 1], [7, 40, 7], [1, 34, 19]]
    t = 0.03
    assert limiting_zero_scale(3, 3, t) == pytest.approx(t**3 / 162, rel=1e-15)


def test_eq51_dd_motor_two_delay() -> None:
    # second eq. (51), DD motor, n = 2, r = 2: T^2/8 (3 + z^-1), (1 + 3 z^-1)
    assert limiting_zero_coefficients(2, 2) == [[3, 1], [1, 3]]
    t = 0.002
    assert limiting_zero_scale(2, 2, t) == pytest.approx(t**2 / 8, rel=1e-15)
    b1, b2 = limiting_zero_polys(2, 2, t)
    np.testing.assert_allclose(b1, [3 * t**2 / 8, t**2 / 8], rtol=1e-15)
    np.testing.assert_allclose(b2, [t**2 / 8, 3 * t**2 / 8], rtol=1e-15)
    # zeros: z = -1/3 (stable) for u_1, z = -3 (unstable) for u_2
    np.testing.assert_allclose(pzeros(b1), [-1 / 3], rtol=1e-14)
    np.testing.assert_allclose(pzeros(b2), [-3.0], rtol=1e-14)


def test_single_rate_gives_euler_frobenius() -> None:
    # n = 1: the classical limiting zeros (Astrom et al. 1984): 1, (1 1), (1 4 1), (1 11 11 1)
    assert limiting_zero_coefficients(1, 1) == [[1]]
    assert limiting_zero_coefficients(2, 1) == [[1, 1]]
    assert limiting_zero_coefficients(3, 1) == [[1, 4, 1]]
    assert limiting_zero_coefficients(4, 1) == [[1, 11, 11, 1]]


@pytest.mark.parametrize("r", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
def test_row_identities(r: int, n: int) -> None:
    rows = limiting_zero_coefficients(r, n)
    assert len(rows) == n and all(len(row) == r for row in rows)
    for i, row in enumerate(rows):
        assert all(isinstance(b, int) for b in row)
        assert sum(row) == n ** (r - 1) * factorial(r)  # each sub-interval has area T/n
        assert row[::-1] == rows[n - 1 - i]  # channel i reversed is channel n + 1 - i


@pytest.mark.parametrize("r", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("period_s", [1e-4, 0.03, 1.0])
def test_equal_to_exact_model_of_integrator_chain(r: int, n: int, period_s: float) -> None:
    # For G(s) = 1/s^r, eq. (14) is not a limit: B_i = B_iL exactly (to rounding), A = (1 - z^-1)^r
    model = ndelay_model([1.0], [1.0] + [0.0] * r, period_s, n)
    np.testing.assert_allclose(model.a, np.poly(np.ones(r)), rtol=0, atol=1e-13)
    for b_exact, b_lim in zip(model.b, limiting_zero_polys(r, n, period_s), strict=True):
        assert pequal(b_exact, b_lim, rtol=1e-12)


def test_residual_shrinks_linearly_with_period() -> None:
    # eq. (18): B_je = B_j - B_jN B_jL -> 0 as O(T); plant (49), n = 3, r = 3, T = 0.1 ... 1e-4
    periods = np.logspace(-1, -4, 7)
    residuals = []
    for t in periods:
        lz = limiting_zero_model(ndelay_model(NUM49, DEN49, float(t), 3), 3)
        residuals.append(lz.relative_residual)
        for bj, bjn, bjl, bje in zip(
            ndelay_model(NUM49, DEN49, float(t), 3).b, lz.b_n, lz.b_l, lz.b_e, strict=True
        ):
            assert bjn.size == 2  # m = 1
            assert pequal(bje, bj - pmul(bjn, bjl), rtol=1e-12)
    slope = np.polyfit(np.log(periods), np.log(residuals), 1)[0]
    assert slope == pytest.approx(1.0, abs=0.05)
    assert residuals[-1] < 1e-3


def test_fitted_b_n_carries_the_continuous_zero() -> None:
    # B_jN has one zero near e^{-5 T'} with T' a fraction of T (eq. 13)
    t = 1e-3
    lz = limiting_zero_model(ndelay_model(NUM49, DEN49, t, 3), 3)
    for bjn in lz.b_n:
        (zero,) = pzeros(bjn)
        assert abs(zero.imag) < 1e-12 and 0 < zero.real < 1
        t_prime = -np.log(zero.real) / 5.0
        assert 0.2 * t < t_prime < 1.5 * t


def test_bad_arguments() -> None:
    with pytest.raises(DesignError):
        limiting_zero_coefficients(0, 2)
    with pytest.raises(DesignError):
        limiting_zero_coefficients(2, 0)
    with pytest.raises(DesignError):
        limiting_zero_scale(2, 2, 0.0)
    with pytest.raises(DesignError):
        limiting_zero_model(ndelay_model([1.0], [1.0, 1.0], 0.01, 2), 2)
