"""Polynomial identities of model reference control: Diophantine (eq. 25) and Bezout (eq. 21).

Mizuno et al. (2007): the control law (22) needs L, D with

.. math:: A(z^{-1}) L(z^{-1}) + z^{-d} D(z^{-1}) = A^*(z^{-1})            \\qquad (25)

and the zero assignment (20) needs compensators G_j with

.. math:: \\sum_{j=1}^{n} G_j(z^{-1}) B_{jL}(z^{-1}) = B^*(z^{-1})       \\qquad (21)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from hil.design.poly import FloatArray, as_poly, ptrim
from hil.errors import DesignError

__all__ = ["convolution_matrix", "solve_bezout", "solve_diophantine"]


def solve_diophantine(a: ArrayLike, a_star: ArrayLike, d: int) -> tuple[FloatArray, FloatArray]:
    """Minimal-degree solution of A L + z^-d D = A* (Mizuno 2007, eq. 25).

    L is the first ``d`` terms of the power series A*/A in z^-1 (deg L = d - 1, eq. 23),
    and D = z^d (A* - A L) is what remains (eq. 24).

    Parameters
    ----------
    a : array_like
        A(z^-1) = 1 + a_1 z^-1 + ... (a_0 must be non-zero; with a_0 = a*_0 = 1, L is monic).
    a_star : array_like
        The design polynomial A*(z^-1) (eq. 26).
    d : int
        Delay in periods, ``d >= 1``.

    Returns
    -------
    L : ndarray, shape (d,)
        Coefficients l_0 .. l_{d-1}.
    D : ndarray, shape (max(deg A, deg A* - d + 1),)
        Coefficients d_0, d_1, ... (at least one entry).

    Raises
    ------
    DesignError
        If ``d < 1`` or a_0 = 0.
    """
    if int(d) != d or d < 1:
        raise DesignError(f"solve_diophantine: delay d must be an integer >= 1, got {d}")
    d = int(d)
    pa = ptrim(as_poly(a, name="A"))
    ps = ptrim(as_poly(a_star, name="A*"))
    if pa[0] == 0.0:
        raise DesignError("solve_diophantine: A(z^-1) must have a non-zero constant term")
    # Power-series division A*/A, first d terms.
    num = np.zeros(d + max(pa.size, ps.size))
    num[: ps.size] = ps
    ell = np.zeros(d)
    for k in range(d):
        ell[k] = num[k] / pa[0]
        num[k : k + pa.size] -= ell[k] * pa
    # num now holds A* - A L, whose first d coefficients are zero by construction.
    size_d = max(pa.size - 1, ps.size - d, 1)
    dd = num[d : d + size_d].copy()
    return ell, dd


def convolution_matrix(b: ArrayLike, columns: int, rows: int) -> FloatArray:
    """Matrix M with ``M @ g == (b * g)[:rows]`` for a polynomial g with ``columns`` terms."""
    pb = as_poly(b)
    m = np.zeros((rows, columns))
    for c in range(columns):
        stop = min(rows, c + pb.size)
        if stop > c:
            m[c:stop, c] = pb[: stop - c]
    return m


def solve_bezout(
    b_list: Sequence[ArrayLike], b_star: ArrayLike, *, max_terms: int | None = None
) -> list[FloatArray]:
    """Minimal-degree solution of sum_j G_j B_j = B* (Mizuno 2007, eq. 21).

    All G_j get the same number of terms n_g, the smallest for which the identity is
    solvable; among the solutions of that degree the minimum-norm one is returned. With
    the n-delay limiting zeros B_jL (degree r - 1) and deg B* <= r - 1, n_g = 1 (scalar
    gains) exactly when n >= r.

    Parameters
    ----------
    b_list : sequence of array_like
        B_1 .. B_n, polynomials in z^-1.
    b_star : array_like
        B*(z^-1).
    max_terms : int, optional
        Largest n_g tried; default max deg B_j + deg B* + 1 (always enough for coprime B_j).

    Returns
    -------
    list of ndarray, each shape (n_g,)
        G_1 .. G_n.

    Raises
    ------
    DesignError
        If no solution exists up to ``max_terms`` terms (the B_j share a factor that does
        not divide B*), or ``b_list`` is empty.
    """
    bs = [ptrim(as_poly(b, name=f"B_{j + 1}")) for j, b in enumerate(b_list)]
    if not bs:
        raise DesignError("solve_bezout: need at least one B_j")
    target = ptrim(as_poly(b_star, name="B*"))
    # Normalize each B_j for conditioning: G_j = gamma_j / s_j.
    scales = [float(np.max(np.abs(b))) for b in bs]
    if min(scales) == 0.0:
        raise DesignError("solve_bezout: a B_j is the zero polynomial")
    t_scale = float(np.max(np.abs(target)))
    if t_scale == 0.0:
        return [np.zeros(1) for _ in bs]
    normed = [b / s for b, s in zip(bs, scales, strict=True)]
    goal = target / t_scale
    max_deg_b = max(b.size - 1 for b in bs)
    limit = max_terms if max_terms is not None else max_deg_b + target.size
    for terms in range(1, limit + 1):
        rows = max(max_deg_b + terms, target.size)
        m = np.hstack([convolution_matrix(b, terms, rows) for b in normed])
        rhs = np.zeros(rows)
        rhs[: goal.size] = goal
        sol, *_ = np.linalg.lstsq(m, rhs, rcond=None)
        if np.max(np.abs(m @ sol - rhs)) <= 1e-9 * max(1.0, float(np.max(np.abs(sol)))):
            gs = sol.reshape(len(bs), terms)
            return [gs[j] * (t_scale / scales[j]) for j in range(len(bs))]
    if len(bs) == 1:
        raise DesignError(
            "solve_bezout: with a single B_1 (n = 1) no polynomial G_1 gives G_1 B_1 = B* "
            "unless B_1 divides B*; zero assignment needs n >= 2 when r >= 2"
        )
    raise DesignError(
        f"solve_bezout: no solution with up to {limit} terms per G_j "
        "(the B_j have a common factor that does not divide B*)"
    )
