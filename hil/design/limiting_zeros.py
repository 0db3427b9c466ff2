"""n-delay limiting zeros and the n-delay limiting-zero model (Mizuno et al. 2007, eqs. 13-19).

As T -> 0 the zeros of B_i(z^-1) split into m zeros near e^{z_k T'} (B_iN, from the
continuous zeros) and r - 1 *limiting zeros* that depend only on the relative degree r
and on n:

.. math::

    B_{iL}(z^{-1}) = \\frac{1}{r!} \\left(\\frac{T}{n}\\right)^r
                     \\sum_{k=0}^{r-1} b_{ik} z^{-k}                     \\qquad (14)

    b_{ik} = \\sum_{l=0}^{k} \\{(nl+n+1-i)^r - (nl+n-i)^r\\}
             \\frac{(-1)^{k-l} r!}{(k-l)!(r+l-k)!}                  \\qquad (15)

For G(s) = 1/s^r these are not limits but the exact B_i of the n-delay model (eq. 8).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb, factorial

import numpy as np

from hil.design.diophantine import convolution_matrix
from hil.design.ndelay import NDelayModel, ndelay_model
from hil.design.poly import FloatArray, pmul, psub
from hil.errors import ConfigError, DesignError

__all__ = [
    "Coeffs",
    "LimitingZeroModel",
    "limiting_zero_coefficients",
    "limiting_zero_design",
    "limiting_zero_model",
    "limiting_zero_polys",
    "limiting_zero_scale",
    "theta_from_polynomials",
]

#: A polynomial or vector: a sequence of floats or a 1-D float array.
Coeffs = Sequence[float] | FloatArray


#: Largest relative degree and sub-period count accepted. Far beyond any servo (the wire
#: carries n <= 14), and it keeps the exact-integer work bounded (r = n = 400 takes minutes).
MAX_RELATIVE_DEGREE = 30
MAX_SUB_PERIODS = 64


def _check_rn(r: int, n: int) -> tuple[int, int]:
    if isinstance(r, bool) or int(r) != r or not 1 <= r <= MAX_RELATIVE_DEGREE:
        raise DesignError(
            f"relative degree r must be an integer in 1..{MAX_RELATIVE_DEGREE}, got {r}")
    if isinstance(n, bool) or int(n) != n or not 1 <= n <= MAX_SUB_PERIODS:
        raise DesignError(f"n must be an integer in 1..{MAX_SUB_PERIODS}, got {n}")
    return int(r), int(n)


def limiting_zero_coefficients(r: int, n: int) -> list[list[int]]:
    """The integers b_ik of eq. (15), exactly.

    Parameters
    ----------
    r : int
        Relative degree of the continuous plant, >= 1.
    n : int
        Number of sub-period inputs, >= 1.

    Returns
    -------
    list of n lists of r ints
        Row i - 1 holds b_i0 .. b_i(r-1) (ascending powers of z^-1). Every row sums to
        n^(r-1) r! (each sub-interval contributes T/n of input area), and row i reversed
        is row n + 1 - i.
    """
    r, n = _check_rn(r, n)
    rows: list[list[int]] = []
    for i in range(1, n + 1):
        row = []
        for k in range(r):
            total = 0
            for ell in range(k + 1):
                diff = (n * ell + n + 1 - i) ** r - (n * ell + n - i) ** r
                total += diff * (-1) ** (k - ell) * comb(r, k - ell)
            row.append(total)
        rows.append(row)
    return rows


def limiting_zero_scale(r: int, n: int, period_s: float) -> float:
    """The factor (T/n)^r / r! of eq. (14)."""
    r, n = _check_rn(r, n)
    if not (np.isfinite(period_s) and period_s > 0.0):
        raise DesignError(f"period must be > 0 s, got {period_s}")
    return float((period_s / n) ** r / factorial(r))


def limiting_zero_polys(r: int, n: int, period_s: float) -> list[FloatArray]:
    """B_1L .. B_nL of eq. (14), ascending powers of z^-1 (r coefficients each)."""
    scale = limiting_zero_scale(r, n, period_s)
    return [np.array(row, dtype=np.float64) * scale for row in limiting_zero_coefficients(r, n)]


@dataclass(frozen=True)
class LimitingZeroModel:
    """B_j ≈ B_jN B_jL with residual B_je (eqs. 16-19).

    Attributes
    ----------
    b_n : tuple of ndarray
        Fitted B_jN (m + 1 coefficients, m = n_c - r), least squares on eq. (18).
    b_l : tuple of ndarray
        B_jL of eq. (14).
    b_e : tuple of ndarray
        B_je = B_j - B_jN B_jL (eq. 18).
    relative_residual : float
        ||(B_1e, ..., B_ne)||_2 / ||(B_1, ..., B_n)||_2, all coefficients stacked; O(T).
    """

    b_n: tuple[FloatArray, ...]
    b_l: tuple[FloatArray, ...]
    b_e: tuple[FloatArray, ...]
    relative_residual: float


def limiting_zero_model(model: NDelayModel, relative_degree: int) -> LimitingZeroModel:
    """Fit the n-delay limiting-zero model (eq. 19) to an exact n-delay model.

    Parameters
    ----------
    model : NDelayModel
        From :func:`hil.design.ndelay.ndelay_model` (or estimated).
    relative_degree : int
        r, 1 <= r <= n_c; deg B_jN = m = n_c - r.

    Returns
    -------
    LimitingZeroModel
        Each B_jN minimizes ||B_j - B_jN B_jL||_2 over polynomials of degree m.
    """
    r, n = _check_rn(relative_degree, model.n)
    nc = model.order
    if r > nc:
        raise DesignError(f"relative degree {r} exceeds the plant order {nc}")
    m = nc - r
    ints = [np.array(row, dtype=np.float64) for row in limiting_zero_coefficients(r, n)]
    scale = limiting_zero_scale(r, n, model.period_s)
    b_n: list[FloatArray] = []
    b_l: list[FloatArray] = []
    b_e: list[FloatArray] = []
    for bj, beta in zip(model.b, ints, strict=True):
        rows = max(bj.size, m + r)
        mat = convolution_matrix(beta, m + 1, rows)
        rhs = np.zeros(rows)
        rhs[: bj.size] = bj
        coef, *_ = np.linalg.lstsq(mat, rhs, rcond=None)
        bjl = beta * scale
        bjn = np.asarray(coef, dtype=np.float64) / scale
        b_n.append(bjn)
        b_l.append(bjl)
        b_e.append(psub(bj, pmul(bjn, bjl)))
    num = float(np.linalg.norm(np.concatenate(b_e)))
    den = float(np.linalg.norm(np.concatenate(model.b)))
    if den == 0.0:
        raise DesignError("limiting_zero_model: all B_j are zero")
    return LimitingZeroModel(tuple(b_n), tuple(b_l), tuple(b_e), num / den)


def theta_from_polynomials(a: Coeffs, b_n: Sequence[Coeffs]) -> list[float]:
    """Pack A(z^-1) = 1 + a_1 z^-1 + ... and B_1N..B_nN into θ of eq. (36).

    Parameters
    ----------
    a : sequence of float
        A's coefficients including the leading 1 (ascending powers of z^-1).
    b_n : sequence of sequences
        B_jN coefficients b_j0..b_jm for j = 1..n (all the same length m + 1).

    Returns
    -------
    list of float
        (a_1..a_nd, b_10..b_1m, ..., b_n0..b_nm).
    """
    if abs(float(a[0]) - 1.0) > 1e-12:
        raise ConfigError(f"A must be monic (a_0 = 1), got a_0 = {a[0]}")
    lengths = {len(b) for b in b_n}
    if len(lengths) != 1:
        raise ConfigError("all B_jN must have the same number of coefficients (m + 1)")
    theta = [float(x) for x in a[1:]]
    for b in b_n:
        theta.extend(float(x) for x in b)
    return theta


def limiting_zero_design(
    num: Coeffs,
    den: Coeffs,
    *,
    period_s: float,
    n: int,
    relative_degree: int | None = None,
    dead_time_s: float = 0.0,
) -> tuple[list[float], list[list[float]], int, int]:
    """θ of the n-delay limiting-zero model (19) fitted to G(s), plus B_jL, nd and d.

    Parameters
    ----------
    num, den : sequence of float
        G(s) numerator and denominator, descending powers of s.
    period_s : float
        T, seconds.
    n : int
        Sub-period inputs.
    relative_degree : int, optional
        r (default deg den - deg num).
    dead_time_s : float
        Plant dead time, seconds.

    Returns
    -------
    theta : list of float
        (a_1..a_nd, b_10..b_nm), eq. (36), from :func:`hil.design.ndelay.ndelay_model` and
        :func:`limiting_zero_model` (B_jN by least squares).
    b_l : list of list of float
        B_1L..B_nL (eq. 14).
    nd : int
        Order of A.
    delay_periods : int
        d of the exact model (1 without dead time).
    """
    numt = np.trim_zeros(np.asarray(num, dtype=float), "f")
    dent = np.trim_zeros(np.asarray(den, dtype=float), "f")
    r = int(dent.size - numt.size) if relative_degree is None else int(relative_degree)
    model = ndelay_model(numt, dent, period_s, n, dead_time_s)
    lz = limiting_zero_model(model, r)
    theta = theta_from_polynomials(
        [float(x) for x in model.a], [[float(x) for x in b] for b in lz.b_n]
    )
    return theta, [[float(x) for x in b] for b in lz.b_l], model.order, model.delay_periods
