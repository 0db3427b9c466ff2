"""Polynomials in the backward shift operator z^-1.

A polynomial is a 1-D float array of coefficients in *ascending* powers of z^-1:
``a = [a_0, a_1, ..., a_k]`` stands for

.. math:: a(z^{-1}) = a_0 + a_1 z^{-1} + \\dots + a_k z^{-k}

which is the convention of Mizuno et al. (2007), eqs. (6)-(8) and (25). Every function
here returns a new array and never modifies its arguments.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.errors import DesignError

__all__ = [
    "ComplexArray",
    "FloatArray",
    "as_poly",
    "max_zero_radius",
    "padd",
    "pdeg",
    "pdivmod",
    "pequal",
    "peval",
    "pfrom_zeros",
    "pmul",
    "pmul_all",
    "pmul_floats",
    "pscale",
    "psub",
    "ptrim",
    "pzeros",
]

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]


def as_poly(coefficients: ArrayLike, *, name: str = "polynomial") -> FloatArray:
    """Normalize coefficients to a polynomial in z^-1.

    Parameters
    ----------
    coefficients : array_like
        A scalar or a 1-D sequence of real numbers, ascending powers of z^-1.
    name : str
        Used in the error message.

    Returns
    -------
    ndarray of float64, shape (k + 1,)
        A fresh copy; an empty input becomes the zero polynomial ``[0.0]``.

    Raises
    ------
    DesignError
        If the input is not 1-D, not real or not finite.
    """
    try:
        arr = np.array(coefficients, dtype=np.float64, ndmin=1)
    except (TypeError, ValueError) as err:
        raise DesignError(f"{name}: not a list of real numbers") from err
    if arr.ndim != 1:
        raise DesignError(f"{name}: expected a 1-D coefficient list, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(1)
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"{name}: coefficients must be finite")
    return arr


def ptrim(a: ArrayLike, tol: float = 0.0) -> FloatArray:
    """Drop highest-power coefficients whose magnitude is ``<= tol`` (keeps at least one).

    Parameters
    ----------
    a : array_like
        Polynomial in z^-1.
    tol : float
        Absolute threshold; ``0.0`` drops exact zeros only.
    """
    p = as_poly(a)
    nonzero = np.flatnonzero(np.abs(p) > tol)
    if nonzero.size == 0:
        return np.zeros(1)
    return p[: nonzero[-1] + 1].copy()


def pdeg(a: ArrayLike) -> int:
    """Degree in z^-1 after dropping exact trailing zeros (the zero polynomial has degree 0)."""
    return int(ptrim(a).size - 1)


def _pad(a: FloatArray, size: int) -> FloatArray:
    out = np.zeros(size)
    out[: a.size] = a
    return out


def padd(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Sum a(z^-1) + b(z^-1); the result has the length of the longer operand."""
    pa, pb = as_poly(a), as_poly(b)
    size = max(pa.size, pb.size)
    return _pad(pa, size) + _pad(pb, size)


def psub(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Difference a(z^-1) - b(z^-1); the result has the length of the longer operand."""
    pa, pb = as_poly(a), as_poly(b)
    size = max(pa.size, pb.size)
    return _pad(pa, size) - _pad(pb, size)


def pscale(a: ArrayLike, factor: float) -> FloatArray:
    """Product of a polynomial and a scalar."""
    return as_poly(a) * float(factor)


def pmul(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Product a(z^-1) b(z^-1) (a convolution of the coefficient arrays)."""
    return np.convolve(as_poly(a), as_poly(b))


def pmul_floats(a: Sequence[float], b: Sequence[float]) -> list[float]:
    """:func:`pmul` on lists of floats, for the per-period code of the laws.

    No array conversion, and a fixed order of the additions (ascending index of ``a``), so
    the laws' generated and generic code paths can reproduce it exactly.
    """
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for k, y in enumerate(b):
            out[i + k] += x * y
    return out


def pmul_all(polys: Iterable[ArrayLike]) -> FloatArray:
    """Product of any number of polynomials; the empty product is ``[1.0]``."""
    out = np.ones(1)
    for p in polys:
        out = np.convolve(out, as_poly(p))
    return out


def pdivmod(a: ArrayLike, b: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Euclidean division in the variable w = z^-1: ``a = q b + r`` with deg r < deg b.

    ``r`` is the zero polynomial exactly when b(z^-1) is a factor of a(z^-1).

    Raises
    ------
    DesignError
        If ``b`` is the zero polynomial.
    """
    pa, pb = ptrim(a), ptrim(b)
    if pb.size == 1 and pb[0] == 0.0:
        raise DesignError("pdivmod: division by the zero polynomial")
    if pa.size < pb.size:
        return np.zeros(1), pa
    # Long division on descending powers of w (the reversed arrays). Not numpy.polydiv: it
    # drops remainder terms below an *absolute* 1e-8, which is the size of every coefficient
    # of a limiting-zero polynomial at T = 2 ms ((T/n)^r / r!).
    rem = pa[::-1].copy()
    bd = pb[::-1]
    nq = pa.size - pb.size + 1
    q_desc = np.zeros(nq)
    lead = bd[0]
    for k in range(nq):
        coef = rem[k] / lead
        q_desc[k] = coef
        rem[k : k + bd.size] -= coef * bd
    q = q_desc[::-1].copy()
    r = np.zeros(max(pb.size - 1, 1))
    tail = rem[nq:][::-1]
    r[: tail.size] = tail
    return q, r


def peval(a: ArrayLike, z: complex | ArrayLike) -> complex | ComplexArray:
    """Evaluate a(z^-1) at the z-plane point(s) ``z``.

    Parameters
    ----------
    a : array_like
        Polynomial in z^-1.
    z : complex or array_like of complex
        Points in the z-plane (``z = 0`` gives ``inf`` unless ``a`` is constant).

    Returns
    -------
    complex or ndarray of complex128
        a(1/z), same shape as ``z``.
    """
    p = as_poly(a)
    zz = np.asarray(z, dtype=np.complex128)
    # a(z^-1) = z^-k (a_0 z^k + ... + a_k): Horner in z, then one division.
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.polyval(p, zz) / zz ** (p.size - 1)
    if np.ndim(value) == 0:
        return complex(value)
    return np.asarray(value, dtype=np.complex128)


def pzeros(a: ArrayLike) -> ComplexArray:
    """Finite z-plane zeros of a(z^-1), i.e. the roots of z^k a(z^-1).

    Leading zero coefficients (pure delays z^-1) have no finite zero and are ignored;
    trailing exact zeros are dropped first, so ``[1, 0]`` has no zeros.
    """
    p = ptrim(a)
    nz = np.flatnonzero(p != 0.0)
    if nz.size == 0:
        return np.zeros(0, dtype=np.complex128)
    return np.asarray(np.roots(p[nz[0] :]), dtype=np.complex128)


def pfrom_zeros(zeros: Sequence[complex] | ArrayLike, gain: float = 1.0) -> FloatArray:
    """The real polynomial ``gain * prod_k (1 - zeros_k z^-1)``.

    Complex zeros must come in conjugate pairs (the imaginary residue is dropped).
    """
    zs = np.asarray(zeros, dtype=np.complex128).ravel()
    if zs.size == 0:
        return np.array([float(gain)])
    coeffs = np.poly(zs)
    if np.max(np.abs(np.imag(coeffs))) > 1e-9 * max(1.0, float(np.max(np.abs(coeffs)))):
        raise DesignError("pfrom_zeros: complex zeros must come in conjugate pairs")
    return np.real(coeffs).astype(np.float64) * float(gain)


def pequal(a: ArrayLike, b: ArrayLike, *, rtol: float = 1e-9, atol: float = 0.0) -> bool:
    """Whether two polynomials agree coefficient-wise.

    Trailing zeros do not matter (``[1, 2] == [1, 2, 0]``). The test is
    ``max|a_k - b_k| <= atol + rtol * max(max|a_k|, max|b_k|)``, i.e. relative to the
    larger polynomial's size, so that tiny-scaled polynomials (T^r / r!) compare sensibly.
    """
    pa, pb = as_poly(a), as_poly(b)
    size = max(pa.size, pb.size)
    xa, xb = _pad(pa, size), _pad(pb, size)
    ref = max(float(np.max(np.abs(xa))), float(np.max(np.abs(xb))))
    return bool(np.max(np.abs(xa - xb)) <= atol + rtol * ref)


def max_zero_radius(b: Sequence[float]) -> float:
    """Largest |zero| (z-plane) of b_0 + b_1 z^-1 + ... ; inf if b_0 = 0.

    Closed form for degree 1 and 2 (it runs every period in the zero guard of
    :class:`hil.adaptive.mracs.NDelayMracs`), :func:`numpy.roots` beyond.
    """
    deg = len(b) - 1
    while deg > 0 and b[deg] == 0.0:
        deg -= 1
    if deg == 0:
        return 0.0
    b0 = b[0]
    if b0 == 0.0 or not math.isfinite(b0):
        return math.inf
    if deg == 1:
        return abs(b[1] / b0)
    if deg == 2:
        disc = b[1] * b[1] - 4.0 * b0 * b[2]
        if disc >= 0.0:
            sq = math.sqrt(disc)
            return max(abs((-b[1] + sq) / (2 * b0)), abs((-b[1] - sq) / (2 * b0)))
        return math.sqrt(abs(b[2] / b0))
    if not all(math.isfinite(x) for x in b[: deg + 1]):
        return math.inf
    return float(np.max(np.abs(np.roots(np.asarray(b[: deg + 1], dtype=float)))))
