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

import math
from collections.abc import Callable, Sequence
from itertools import repeat
from operator import add, mul

import numpy as np
from numpy.typing import ArrayLike

from hil.design.diophantine import solve_bezout
from hil.design.poly import (
    FloatArray,
    as_poly,
    padd,
    pdivmod,
    pmul,
    pmul_all,
    pmul_floats,
    psub,
    ptrim,
)
from hil.errors import ConfigError, DesignError

__all__ = [
    "ClosedFormInputDifference",
    "feedforward_compensators",
    "input_difference_compensators",
]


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


class ClosedFormInputDifference:
    """The T_j of eq. (33) in closed form, for re-solving every period from the current B̂_jN.

    :func:`input_difference_compensators` solves eqs. (29)-(34) by least squares on
    polynomials; a law whose B̂_jN change every period needs something cheaper. At each zero
    ζ of Ω (written x = ζ^-1) every G_j(x)/B̂_jN(x) must equal one common value c, and
    sum_j T_j(x) = 0 fixes c = [sum_j G_j0(x)/P_j(x)] / [sum_j B̂_jN(x)/P_j(x)] with
    P_j = prod_{k≠j} B_kL; the T_j are then the Lagrange interpolants of their values at the
    zeros (Ω must have simple zeros). Everything that does not depend on B̂_jN is computed
    here once; for an Ω with real zeros (steps, ramps of distinct poles) also a float-only
    set of constants (``rx``, ``rinvp``, ``rg0``, ``rnum``, ``g0_pad``, ``rq_pad``) that
    :meth:`compensators` and the generated step of :mod:`hil.adaptive.mracs_codegen` use.

    Parameters
    ----------
    b_l : sequence of n lists of float
        B_1L..B_nL (eq. 14).
    g0 : sequence of n lists of float
        A particular solution G_j0 of eq. (21).
    omega : sequence of float or None
        Ω(z^-1) (eq. 32); ``None`` (or n = 1) turns the improvement off: then
        :attr:`active` is False and :meth:`compensators` returns ``g0``.
    """

    def __init__(
        self,
        b_l: Sequence[Sequence[float]],
        g0: list[list[float]],
        omega: Sequence[float] | FloatArray | None,
    ) -> None:
        n = len(b_l)
        self.n = n
        self.g0 = g0
        self.omega = None if omega is None else [float(x) for x in omega]
        self.roots: list[complex] = []
        self.x: list[complex] = []
        self.q_basis: list[list[list[complex]]] = []
        self.g0_at: list[list[complex]] = []
        self.p_at: list[list[complex]] = []
        self.real = False
        self.rx: list[float] = []
        self.rinvp: list[list[float]] = []
        self.rg0: list[list[float]] = []
        self.rnum: list[float] = []
        self.g0_pad: list[list[float]] = []
        self.rq_pad: list[list[list[float]]] = []
        #: Common length of the compensators :meth:`compensators` returns (when active).
        self.len_g = max(len(g) for g in g0)
        if omega is None or n == 1:
            return
        om = np.trim_zeros(np.asarray(omega, dtype=float), "b")
        if om.size < 2 or om[0] == 0.0:
            raise ConfigError("omega: need ω_0 + ω_1 z^-1 + ... with ω_0 != 0 and degree >= 1")
        zeros = np.roots(om)  # zeros ζ in the z-plane of z^q Ω(z^-1)
        xs = [complex(1.0 / z) for z in zeros]  # evaluation points x = ζ^-1 (powers of z^-1)
        for a in range(len(xs)):
            for b in range(a + 1, len(xs)):
                if abs(xs[a] - xs[b]) < 1e-9 * max(1.0, abs(xs[a])):
                    raise ConfigError("omega: Ω must have simple zeros for the closed-form design")
        prods: list[list[float]] = []
        for j in range(n):
            p = [1.0]
            for k in range(n):
                if k != j:
                    p = pmul_floats(p, b_l[k])
            prods.append(p)

        def ev(poly: Sequence[float] | Sequence[complex], x: complex) -> complex:
            acc = 0j
            for c in reversed(poly):
                acc = acc * x + c
            return acc

        q = len(xs)
        basis: list[list[complex]] = []  # Lagrange basis ℓ_k(x), ascending powers of x = z^-1
        for k in range(q):
            poly: list[complex] = [1.0 + 0j]
            den = 1.0 + 0j
            for l_ in range(q):
                if l_ != k:
                    poly = [
                        (poly[i] if i < len(poly) else 0j) * (-xs[l_])
                        + (poly[i - 1] if i >= 1 else 0j)
                        for i in range(len(poly) + 1)
                    ]
                    den *= xs[k] - xs[l_]
            basis.append([c / den for c in poly])
        self.roots = [complex(z) for z in zeros]
        self.x = xs
        for j in range(n):
            pj_at = [ev(prods[j], x) for x in xs]
            if any(abs(v) < 1e-300 for v in pj_at):
                raise ConfigError("omega: a zero of Ω is a zero of prod_{k!=j} B_kL")
            self.p_at.append(pj_at)
            self.g0_at.append([ev(g0[j], x) for x in xs])
            qj = []
            for k in range(q):
                qjk = [0j] * (len(prods[j]) + q - 1)
                for i, pc in enumerate(prods[j]):
                    for t, bc in enumerate(basis[k]):
                        qjk[i + t] += pc * bc
                qj.append(qjk)
            self.q_basis.append(qj)
        self.len_g = max(self.len_g, len(self.q_basis[0][0]))
        # Real zeros of Ω: the constant parts precomputed, num_k = sum_j G_j0(x_k)/P_j(x_k),
        # 1/P_j(x_k), G_j0 padded.
        self.real = all(abs(x.imag) <= 1e-12 * max(1.0, abs(x)) for x in xs)
        if self.real:
            len_g = self.len_g
            self.rx = [x.real for x in xs]
            self.rinvp = [[1.0 / self.p_at[j][k].real for j in range(n)] for k in range(q)]
            self.rg0 = [[self.g0_at[j][k].real for j in range(n)] for k in range(q)]
            self.rnum = [
                sum(self.rg0[k][j] * self.rinvp[k][j] for j in range(n)) for k in range(q)
            ]
            self.g0_pad = [g + [0.0] * (len_g - len(g)) for g in g0]
            self.rq_pad = [
                [
                    [c.real for c in self.q_basis[j][k]]
                    + [0.0] * (len_g - len(self.q_basis[j][k]))
                    for k in range(q)
                ]
                for j in range(n)
            ]

    @property
    def active(self) -> bool:
        """True when the improvement is on (an Ω of degree >= 1 and n >= 2)."""
        return bool(self.roots)

    def compensators(self, b_n: list[list[float]]) -> list[list[float]]:
        """G_1..G_n for B̂_1N..B̂_nN: eq. (21) alone (``g0``), or with eq. (33).

        Returns ``g0`` itself when inactive or when the design is singular at a zero of Ω
        (sum_j B̂_jN(x)/P_j(x) = 0 or not finite).
        """
        if not self.roots:
            return self.g0
        if self.real:
            return self._compensators_real(b_n)
        n = self.n
        xs = self.x
        out: list[list[float]] = []
        taus: list[list[complex]] = [[0j] * len(xs) for _ in range(n)]
        for k, x in enumerate(xs):
            bn_at = []
            for j in range(n):
                acc = 0j
                for coef in reversed(b_n[j]):
                    acc = acc * x + coef
                bn_at.append(acc)
            num = sum(self.g0_at[j][k] / self.p_at[j][k] for j in range(n))
            den = sum(bn_at[j] / self.p_at[j][k] for j in range(n))
            if den == 0:
                return self.g0
            c = num / den
            for j in range(n):
                taus[j][k] = (c * bn_at[j] - self.g0_at[j][k]) / self.p_at[j][k]
        len_g = self.len_g
        for j in range(n):
            g = [0.0] * len_g
            for i, x0 in enumerate(self.g0[j]):
                g[i] = x0
            for k in range(len(xs)):
                tau = taus[j][k]
                for i, qc in enumerate(self.q_basis[j][k]):
                    g[i] += (tau * qc).real
            out.append(g)
        return out

    def _compensators_real(self, b_n: list[list[float]]) -> list[list[float]]:
        """Float-only :meth:`compensators` for an Ω with real, simple zeros."""
        n = self.n
        taus_by_k = []
        for k, x in enumerate(self.rx):
            if x == 1.0:
                bn_at = [sum(b) for b in b_n]
            else:
                bn_at = []
                for b in b_n:
                    acc = 0.0
                    for coef in reversed(b):
                        acc = acc * x + coef
                    bn_at.append(acc)
            invp = self.rinvp[k]
            den = sum(map(mul, bn_at, invp))
            if den == 0.0 or not math.isfinite(den):
                return self.g0
            c = self.rnum[k] / den
            g0k = self.rg0[k]
            taus_by_k.append([(c * bn_at[j] - g0k[j]) * invp[j] for j in range(n)])
        out = []
        for j in range(n):
            g = self.g0_pad[j]
            for k, taus in enumerate(taus_by_k):
                g = list(map(add, g, map(mul, self.rq_pad[j][k], repeat(taus[j]))))
            out.append(g)
        return out
