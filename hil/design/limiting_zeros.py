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

from dataclasses import dataclass
from math import comb, factorial

import numpy as np

from hil.design.diophantine import convolution_matrix
from hil.design.ndelay import NDelayModel
from hil.design.poly import FloatArray, pmul, psub
from hil.errors import DesignError

__all__ = [
    "LimitingZeroModel",
    "limiting_zero_coefficients",
    "limiting_zero_model",
    "limiting_zero_polys",
    "limiting_zero_scale",
]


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
