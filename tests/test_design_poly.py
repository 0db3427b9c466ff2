"""Polynomials in z^-1 (hil.design.poly): identities, property-based on random polynomials."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hil.design.poly import (
    as_poly,
    padd,
    pdeg,
    pdivmod,
    pequal,
    peval,
    pfrom_zeros,
    pmul,
    pmul_all,
    pscale,
    psub,
    ptrim,
    pzeros,
)
from hil.errors import DesignError

coef = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
polys = st.lists(coef, min_size=1, max_size=6).map(np.array)
# Points away from z = 0 where a(z^-1) is evaluated.
points = st.complex_numbers(min_magnitude=0.3, max_magnitude=3.0, allow_nan=False)


@st.composite
def real_zero_sets(draw: st.DrawFn) -> np.ndarray:
    """Zeros of a real polynomial: real ones and conjugate pairs, inside and outside |z| = 1."""
    # |z| >= 0.05: a zero at z = 0 is a trailing zero coefficient, which ptrim drops by design.
    reals = draw(st.lists(st.floats(-3.0, 3.0).filter(lambda x: abs(x) >= 0.05), max_size=3))
    pairs = draw(
        st.lists(
            st.tuples(st.floats(0.1, 3.0), st.floats(0.2, 3.0)),
            max_size=2,
        )
    )
    zs: list[complex] = [complex(x) for x in reals]
    for rho, theta in pairs:
        zc = rho * np.exp(1j * theta)
        zs += [zc, np.conj(zc)]
    return np.array(zs, dtype=complex)


def test_ascending_convention() -> None:
    # (1 + 2 z^-1)(3 - z^-1) = 3 + 5 z^-1 - 2 z^-2
    np.testing.assert_array_equal(pmul([1, 2], [3, -1]), [3, 5, -2])
    assert peval([1, 2], 2.0) == pytest.approx(2.0)  # 1 + 2/2
    np.testing.assert_allclose(pzeros([1, -0.5]), [0.5])  # 1 - 0.5 z^-1 -> z = 0.5
    np.testing.assert_array_equal(padd([1], [0, 0, 3]), [1, 0, 3])
    np.testing.assert_array_equal(psub([1, 2], [1]), [0, 2])
    np.testing.assert_array_equal(pscale([1, 2], -2.0), [-2, -4])
    np.testing.assert_array_equal(ptrim([1, 2, 0, 0]), [1, 2])
    np.testing.assert_array_equal(ptrim([0.0, 0.0]), [0.0])
    assert pdeg([1, 2, 0]) == 1
    np.testing.assert_array_equal(pmul_all([]), [1.0])


def test_delays_and_trailing_zeros_have_no_finite_zeros() -> None:
    assert pzeros([0, 1]).size == 0  # z^-1: pure delay
    assert pzeros([1, 0, 0]).size == 0
    np.testing.assert_allclose(pzeros([0, 1, -2]), [2.0])  # z^-1 (1 - 2 z^-1)


def test_pequal_is_scale_relative() -> None:
    tiny = np.array([3.0, 1.0]) * 1e-9
    assert pequal(tiny, tiny * (1 + 1e-12))
    assert not pequal(tiny, tiny * 1.001)
    assert pequal([1, 2], [1, 2, 0])
    assert not pequal([1, 2], [1, 2, 1e-3])


def test_as_poly_rejects_bad_input() -> None:
    with pytest.raises(DesignError):
        as_poly([[1, 2], [3, 4]])
    with pytest.raises(DesignError):
        as_poly([1, float("nan")])
    with pytest.raises(DesignError):
        as_poly(["a"])
    with pytest.raises(DesignError):
        pdivmod([1, 2], [0])


@settings(deadline=None)  # no wall-clock deadline on a shared 2-core machine
@given(polys, polys, points)
def test_product_evaluates_to_product_of_values(a: np.ndarray, b: np.ndarray, z: complex) -> None:
    lhs = complex(peval(pmul(a, b), z))
    rhs = complex(peval(a, z)) * complex(peval(b, z))
    assert abs(lhs - rhs) <= 1e-9 * (1 + abs(rhs)) * 100


@settings(deadline=None)  # no wall-clock deadline on a shared 2-core machine
@given(polys, polys, polys)
def test_ring_identities(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    assert pequal(pmul(a, b), pmul(b, a))
    assert pequal(pmul(pmul(a, b), c), pmul(a, pmul(b, c)), atol=1e-9)
    assert pequal(pmul(a, padd(b, c)), padd(pmul(a, b), pmul(a, c)), atol=1e-9)
    assert pequal(psub(padd(a, b), b), a, atol=1e-12)


@settings(deadline=None)  # no wall-clock deadline on a shared 2-core machine
@given(polys, polys)
def test_division_identity(a: np.ndarray, b: np.ndarray) -> None:
    # a near-zero leading coefficient makes the division ill-posed: not a case tested here
    assume(abs(ptrim(b)[-1]) >= 1e-3)
    q, r = pdivmod(a, b)
    assert r.size <= max(pdeg(b), 1)
    # Backward-error bound: rounding in q*b + r scales with |q||b|, which a small trailing
    # coefficient of b (a big quotient, e.g. b = [2.1875, 0.002]) makes large next to |a|.
    scale = np.abs(q).sum() * np.abs(b).sum() + np.abs(r).sum() + np.abs(a).sum()
    # (+ 1e-300: subnormal inputs such as 5e-324 / 2 underflow to 0)
    assert np.max(np.abs(psub(padd(pmul(q, b), r), a))) <= 1e-12 * scale + 1e-300


@settings(max_examples=60, deadline=None)
@given(real_zero_sets(), st.floats(0.5, 5.0))
def test_zeros_round_trip_stable_and_unstable(zs: np.ndarray, gain: float) -> None:
    p = pfrom_zeros(zs, gain)
    assert p[0] == pytest.approx(gain)
    # every zero of the built polynomial makes it vanish, relative to its size
    for z in zs:
        assert abs(complex(peval(p, z))) <= 1e-8 * np.sum(np.abs(p)) / min(1.0, abs(z)) ** p.size
    got = np.sort_complex(pzeros(p))
    assert got.size == zs.size
    # re-building from the computed zeros gives the same polynomial
    assert pequal(pfrom_zeros(got, gain), p, rtol=1e-6)


def test_division_keeps_remainders_at_limiting_zero_scale() -> None:
    """At T = 2 ms the limiting-zero polynomials are ~1e-9 ((T/3)^3/3! (19 + 34 z^-1 + z^-2),
    eq. 51): a remainder of that size must survive (numpy.polydiv drops leading remainder
    terms below 1e-8 absolute)."""
    scale = (0.002 / 3) ** 3 / 6
    b = scale * np.array([19.0, 34.0, 1.0])
    q0 = np.array([1.0, -0.5])
    r0 = np.array([3e-10, 2e-9])
    a = padd(pmul(q0, b), r0)
    q, r = pdivmod(a, b)
    np.testing.assert_allclose(r, r0, rtol=1e-6)
    np.testing.assert_allclose(q, q0, rtol=1e-6)
