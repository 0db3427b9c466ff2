"""Zero assignment by n-delay inputs and the input-difference improvement (Mizuno 2007).

Feedforward compensators (eqs. 20-21): B_jN u_j(i) = G_j v(i) with

.. math:: \\sum_{j=1}^{n} G_j(z^{-1}) B_{jL}(z^{-1}) = B^*(z^{-1})            \\qquad (21)

so that v -> y has the zeros of B*. The scalar solution for the DD motor (n = r = 2,
B* = 1) is g_1 = 3/(8c), g_2 = -1/(8c), c = T^2/8: gains of opposite sign, so u_1 - u_2
never settles. Section 4 (eqs. 29-34) re-defines

.. math:: G_i = G_{i0} + \\Big(\\prod_{k \\ne i} B_{kL}\\Big) T_i, \\qquad \\sum_i T_i = 0

which keeps (21) (eq. 30), and picks T_i such that every difference
G_{j-1}/B_{j-1,N} - G_j/B_{jN} has the reference model Ω(z^-1) as a factor (eq. 33):
with Ω(z^-1) y_m = 0, the inputs u_{j-1} - u_j = Ω R_j v -> 0 (eq. 34).

(The paper's eq. (31) writes B_jN where B_jL is meant; see docs/papers.md, errata.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from hil.design.diophantine import solve_bezout
from hil.design.poly import FloatArray, as_poly, padd, pdivmod, pmul, pmul_all, psub, ptrim
from hil.errors import DesignError

__all__ = ["feedforward_compensators", "input_difference_compensators"]


def _normalized(b_l: Sequence[ArrayLike]) -> tuple[list[FloatArray], float]:
    polys = [ptrim(as_poly(b, name=f"B_{j + 1}L")) for j, b in enumerate(b_l)]
    if not polys:
        raise DesignError("need at least one B_jL")
    scale = max(float(np.max(np.abs(p))) for p in polys)
    if scale == 0.0:
        raise DesignError("all B_jL are zero")
    return [p / scale for p in polys], scale


def feedforward_compensators(b_l: Sequence[ArrayLike], b_star: ArrayLike) -> list[FloatArray]:
    """Minimal-degree G_1 .. G_n of eq. (21); scalar gains whenever n >= r.

    Parameters
    ----------
    b_l : sequence of array_like
        B_1L .. B_nL (eq. 14), ascending powers of z^-1.
    b_star : array_like
        B*(z^-1), a stable polynomial (usually ``[1.0]``).

    Returns
    -------
    list of ndarray
        G_j, all with the same number of terms.
    """
    normed, scale = _normalized(b_l)
    return [g / scale for g in solve_bezout(normed, b_star)]


def _remainder(x: FloatArray, omega: FloatArray, size: int) -> FloatArray:
    _, r = pdivmod(x, omega)
    out = np.zeros(size)
    out[: min(size, r.size)] = r[:size]
    return out


def _solve_affine(
    fun: Callable[[FloatArray], FloatArray], unknowns: int
) -> tuple[FloatArray, bool]:
    """Minimum-norm x with fun(x) = 0 for an affine ``fun``; and whether it is exact."""
    r0 = fun(np.zeros(unknowns))
    mat = np.column_stack([fun(np.eye(unknowns)[k]) - r0 for k in range(unknowns)])
    sol, *_ = np.linalg.lstsq(mat, -r0, rcond=None)
    x = np.asarray(sol, dtype=np.float64)
    size = max(1.0, float(np.max(np.abs(r0))), float(np.max(np.abs(mat @ x))))
    return x, float(np.max(np.abs(fun(x)))) <= 1e-9 * size


def _difference_conditions(
    gs: Sequence[FloatArray], bn: Sequence[FloatArray], om: FloatArray
) -> FloatArray:
    """Remainders mod Ω of G_{j-1} B_jN - G_j B_{j-1,N}, j = 2..n (eq. 33 times B_{j-1,N} B_jN)."""
    w = om.size - 1
    parts = [
        _remainder(psub(pmul(gs[j - 1], bn[j]), pmul(gs[j], bn[j - 1])), om, w)
        for j in range(1, len(gs))
    ]
    return np.concatenate(parts)


def input_difference_compensators(
    b_l: Sequence[ArrayLike],
    b_star: ArrayLike,
    omega: ArrayLike = (1.0, -1.0),
    b_n: Sequence[ArrayLike] | None = None,
    *,
    minimal_degree: bool = False,
) -> list[FloatArray]:
    """Compensators of eqs. (29)-(34): eq. (21) holds and u_{j-1} - u_j -> 0.

    Parameters
    ----------
    b_l : sequence of array_like
        B_1L .. B_nL (eq. 14).
    b_star : array_like
        B*(z^-1).
    omega : array_like
        Ω(z^-1), the model of the reference (eq. 32); default 1 - z^-1 (steps).
        Its zeros must not be zeros of any B_jN or of the products of the B_kL.
    b_n : sequence of array_like, optional
        B_1N .. B_nN. ``None`` treats them as equal (then all G_j agree at the roots of Ω).
    minimal_degree : bool
        ``False`` (default): the paper's construction G_i = G_i0 + (Π_{k≠i} B_kL) T_i with
        deg T_i = deg Ω - 1, so deg G_i = (n - 1)(r - 1) + deg Ω - 1. ``True``: solve eq. (21)
        and the conditions (33) jointly for the G_j of least common degree (minimum norm);
        the same result for n = 2, much shorter G_j for large n (e.g. 2 terms instead of
        14 for n = 14, r = 2).

    Returns
    -------
    list of ndarray
        G_1 .. G_n, all of the same length, for B_jN u_j = G_j v (eq. 20).

    Raises
    ------
    DesignError
        If the conditions (33) cannot be met (Ω shares a zero with the B_jN or B_kL).
    """
    normed, scale = _normalized(b_l)
    n = len(normed)
    om = ptrim(as_poly(omega, name="omega"))
    if n == 1 or om.size == 1:
        return [g / scale for g in solve_bezout(normed, b_star)]
    if b_n is None:
        bn = [np.ones(1) for _ in range(n)]
    else:
        if len(b_n) != n:
            raise DesignError(f"expected {n} polynomials B_jN, got {len(b_n)}")
        bn = [ptrim(as_poly(p, name=f"B_{j + 1}N")) for j, p in enumerate(b_n)]
        bn_scale = max(float(np.max(np.abs(p))) for p in bn)
        if bn_scale == 0.0:
            raise DesignError("all B_jN are zero")
        bn = [p / bn_scale for p in bn]
    w = om.size - 1
    failure = DesignError(
        "input_difference_compensators: no compensators make every input difference "
        "divisible by omega (omega shares a zero with the B_jN or the B_kL)"
    )
    if minimal_degree:
        target = ptrim(as_poly(b_star, name="B*"))
        max_deg_b = max(b.size - 1 for b in normed)
        limit = (n - 1) * max_deg_b + w + target.size
        for terms in range(1, limit + 1):
            rows = max(max_deg_b + terms, target.size)
            goal = np.zeros(rows)
            goal[: target.size] = target

            def joint(x: FloatArray, terms: int = terms, goal: FloatArray = goal) -> FloatArray:
                gs = [x[i * terms : (i + 1) * terms] for i in range(n)]
                total = np.zeros(goal.size)
                for g, b in zip(gs, normed, strict=True):
                    prod = pmul(g, b)
                    total[: prod.size] += prod
                return np.concatenate([total - goal, _difference_conditions(gs, bn, om)])

            x, ok = _solve_affine(joint, n * terms)
            if ok:
                return [x[i * terms : (i + 1) * terms] / scale for i in range(n)]
        raise failure

    g0 = solve_bezout(normed, b_star)
    others = [pmul_all(normed[k] for k in range(n) if k != i) for i in range(n)]

    def compensators(t_flat: FloatArray) -> list[FloatArray]:
        ts = [t_flat[i * w : (i + 1) * w] for i in range(n - 1)]
        ts.append(-np.sum(np.array(ts), axis=0))  # Σ T_i = 0 (eq. 30)
        return [padd(g0[i], pmul(others[i], ts[i])) for i in range(n)]

    t_sol, ok = _solve_affine(
        lambda t: _difference_conditions(compensators(t), bn, om), (n - 1) * w
    )
    if not ok:
        raise failure
    gs = compensators(t_sol)
    size = max(g.size for g in gs)
    return [np.concatenate([g, np.zeros(size - g.size)]) / scale for g in gs]
