"""Exact n-delay input model of a continuous-time plant (Mizuno et al. 2007, eqs. 5-8).

The output is sampled every period T; within period i the input is held at n values,
u_j(i) on [iT + (j-1)T/n, iT + jT/n). Then, exactly,

.. math::

    A(z^{-1}) y(i) = z^{-d} \\sum_{j=1}^{n} B_j(z^{-1}) u_j(i)              \\qquad (6)

    A(z^{-1}) = z^{-n_c} \\det(zI - \\Phi^n)                              \\qquad (7)

    B_j(z^{-1}) = z^{-(n_c-1)} C \\operatorname{adj}(zI - \\Phi^n) \\Phi^{n-j} \\Gamma  \\qquad (8)

with Φ = exp(A_c T/n), Γ = ∫_0^{T/n} exp(A_c t) dt B_c. Following the erratum in
docs/papers.md, d counts periods of T: d = 1 without dead time.

Dead time τ ≥ 0 of any size is handled exactly: with τ = D T + θ (0 ≤ θ < T) the delay is
d = 1 + D, and when θ > 0 a sub-interval may straddle a period boundary, so each B_j gets
one more coefficient (degree n_c instead of n_c - 1); B_j may then start with a zero.

Numerics: time is scaled by h = T/n (s = σ/h) so that the matrices exponentiated are O(1)
whatever T is, and B_j is formed from the exactly computed pulse response (Markov
parameters) times A, never as a difference of characteristic polynomials. This keeps the
B_j accurate to rounding even when they are of order (T/n)^r, e.g. T = 1e-4.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm
from scipy.signal import lfilter

from hil.design.poly import ComplexArray, FloatArray, as_poly, padd, pzeros
from hil.errors import DesignError

__all__ = ["NDelayModel", "continuous_tf", "ndelay_model"]

#: Relative slack when splitting a dead time into whole sub-periods and a fraction.
_SNAP = 1e-9


def _readonly(a: FloatArray) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class NDelayModel:
    """A(z^-1) y(i) = z^-d Σ_j B_j(z^-1) u_j(i) (eq. 6), polynomials ascending in z^-1.

    Attributes
    ----------
    a : ndarray
        A(z^-1) = 1 + a_1 z^-1 + ... + a_nc z^-nc (eq. 7). Read-only.
    b : tuple of ndarray
        B_1 .. B_n (eq. 8), each with n_c coefficients (n_c + 1 with a fractional dead time).
    delay_periods : int
        d, in periods of T (>= 1).
    period_s : float
        Output sampling period T, seconds.
    n : int
        Number of sub-period inputs per period.
    relative_degree : int or None
        r = deg A_c - deg B_c of the continuous plant, when known.
    """

    a: FloatArray
    b: tuple[FloatArray, ...]
    delay_periods: int
    period_s: float
    n: int
    relative_degree: int | None = field(default=None)

    def __post_init__(self) -> None:
        a = as_poly(self.a, name="A")
        if a[0] == 0.0:
            raise DesignError("NDelayModel: A(z^-1) must have a non-zero constant term")
        if int(self.n) != self.n or self.n < 1:
            raise DesignError(f"NDelayModel: n must be an integer >= 1, got {self.n}")
        if len(self.b) != self.n:
            raise DesignError(f"NDelayModel: expected {self.n} polynomials B_j, got {len(self.b)}")
        if int(self.delay_periods) != self.delay_periods or self.delay_periods < 0:
            raise DesignError("NDelayModel: delay_periods must be an integer >= 0")
        if not (np.isfinite(self.period_s) and self.period_s > 0.0):
            raise DesignError(f"NDelayModel: period_s must be > 0, got {self.period_s}")
        object.__setattr__(self, "a", _readonly(a))
        object.__setattr__(
            self,
            "b",
            tuple(_readonly(as_poly(bj, name=f"B_{j + 1}")) for j, bj in enumerate(self.b)),
        )
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "delay_periods", int(self.delay_periods))
        object.__setattr__(self, "period_s", float(self.period_s))

    @property
    def order(self) -> int:
        """n_c, the degree of A(z^-1)."""
        return int(self.a.size - 1)

    @property
    def sub_period_s(self) -> float:
        """T / n, seconds."""
        return self.period_s / self.n

    def b_sum(self) -> FloatArray:
        """Σ_j B_j: the single-rate ZOH numerator (all u_j equal), times z^-d."""
        total = np.zeros(1)
        for bj in self.b:
            total = padd(total, bj)
        return total

    def zeros(self) -> list[ComplexArray]:
        """The z-plane zeros of each B_j."""
        return [pzeros(bj) for bj in self.b]

    def simulate(self, u: ArrayLike) -> FloatArray:
        """Output y(0..N-1) of eq. (6) from rest for inputs ``u`` of shape (N, n).

        Row i of ``u`` holds u_1(i) .. u_n(i).
        """
        uu = np.asarray(u, dtype=np.float64)
        if uu.ndim != 2 or uu.shape[1] != self.n:
            raise DesignError(f"simulate: u must have shape (N, {self.n}), got {uu.shape}")
        y = np.zeros(uu.shape[0])
        for j, bj in enumerate(self.b):
            num = np.concatenate([np.zeros(self.delay_periods), bj])
            y += np.asarray(lfilter(num, self.a, uu[:, j]), dtype=np.float64)
        return y


def continuous_tf(num: ArrayLike, den: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Validate G(s) = num/den (descending powers of s) and make den monic.

    Returns
    -------
    num, den : ndarray
        Leading zeros removed, den[0] == 1, ``num.size < den.size``.

    Raises
    ------
    DesignError
        If a list is malformed, den is constant or zero, num is zero, or G is not
        strictly proper.
    """
    pn = as_poly(num, name="numerator")
    pd = as_poly(den, name="denominator")
    nzn, nzd = np.flatnonzero(pn), np.flatnonzero(pd)
    if nzd.size == 0:
        raise DesignError("denominator is the zero polynomial")
    if nzn.size == 0:
        raise DesignError("numerator is the zero polynomial")
    pn, pd = pn[nzn[0] :], pd[nzd[0] :]
    if pd.size < 2:
        raise DesignError("denominator must have degree >= 1")
    if pn.size >= pd.size:
        raise DesignError(
            f"plant is not strictly proper: deg num = {pn.size - 1} >= deg den = {pd.size - 1}"
        )
    lead = pd[0]
    return pn / lead, pd / lead


def _scaled_realization(
    num: FloatArray, den: FloatArray, h: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Controllable canonical form of G(σ/h), σ = h s: time measured in units of h."""
    nc = den.size - 1
    powers = h ** np.arange(nc + 1)
    den_s = den * powers  # σ^nc + d_1 h σ^(nc-1) + ... + d_nc h^nc
    # num(s) = Σ c_k s^k  ->  h^nc num(σ/h) = Σ c_k h^(nc-k) σ^k
    num_asc = num[::-1]
    c = np.zeros(nc)
    for k, ck in enumerate(num_asc):
        c[k] = ck * h ** (nc - k)
    a = np.zeros((nc, nc))
    a[np.arange(nc - 1), np.arange(1, nc)] = 1.0
    a[-1, :] = -den_s[::-1][:nc]
    b = np.zeros(nc)
    b[-1] = 1.0
    return a, b, c


def _hold_response(a: FloatArray, b: FloatArray, duration: float) -> tuple[FloatArray, FloatArray]:
    """(exp(a t), ∫_0^t exp(a s) ds b) for t = ``duration``."""
    nc = a.shape[0]
    m = np.zeros((nc + 1, nc + 1))
    m[:nc, :nc] = a
    m[:nc, nc] = b
    e = expm(m * duration)
    return e[:nc, :nc], e[:nc, nc]


def ndelay_model(
    num: ArrayLike,
    den: ArrayLike,
    period_s: float,
    n: int,
    dead_time_s: float = 0.0,
) -> NDelayModel:
    """Exact n-delay input model of G(s) e^{-s τ} (Mizuno 2007, eqs. 5-8).

    Parameters
    ----------
    num, den : array_like
        B_c(s), A_c(s) in descending powers of s (as scipy and python-control take them);
        G must be strictly proper.
    period_s : float
        Output period T, seconds, > 0.
    n : int
        Sub-period inputs per period, >= 1 (n = 1 is the ordinary ZOH model).
    dead_time_s : float
        Input dead time τ >= 0, seconds; any value, exactly (see module docstring).

    Returns
    -------
    NDelayModel
        With d = 1 + floor(τ / T).

    Raises
    ------
    DesignError
        On a non-proper or malformed plant, ``n < 1``, ``period_s <= 0`` or ``dead_time_s < 0``.
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise DesignError(f"n must be an integer >= 1, got {n}")
    n = int(n)
    if not (np.isfinite(period_s) and period_s > 0.0):
        raise DesignError(f"period must be > 0 s, got {period_s}")
    if not (np.isfinite(dead_time_s) and dead_time_s >= 0.0):
        raise DesignError(f"dead time must be >= 0 s, got {dead_time_s}")
    bn, an = continuous_tf(num, den)
    nc = an.size - 1
    h = period_s / n

    # Dead time in sub-periods: q whole ones plus a fraction phi in [0, 1).
    steps = dead_time_s / h
    q = int(np.floor(steps + _SNAP))
    phi = steps - q
    if abs(phi) <= _SNAP * max(1.0, steps):
        phi = 0.0
    big_d = q // n  # whole periods of dead time
    straddles = phi > 0.0 or (q % n) != 0  # some sub-interval crosses a period boundary
    d = 1 + big_d

    a_s, b_s, c_s = _scaled_realization(bn, an, h)
    phi_m, gamma_late = _hold_response(a_s, b_s, 1.0 - phi)
    if phi > 0.0:
        _, g_early = _hold_response(a_s, b_s, phi)
        gamma_early = phi_m @ g_early
    else:
        gamma_early = np.zeros(nc)
    full_phi, _ = _hold_response(a_s, b_s, 1.0)

    # Sub-step pulse response g(k) of y(kh) to a unit pulse on the sub-input w_0.
    n_periods = d + nc + 1
    k_max = n_periods * n + 1
    g = np.zeros(k_max + 1)
    if q + 1 <= k_max:
        g[q + 1] = c_s @ gamma_late
        v = full_phi @ gamma_late + gamma_early
        for k in range(q + 2, k_max + 1):
            g[k] = c_s @ v
            v = full_phi @ v

    # A(z^-1) = prod_k (1 - e^{p_k T} z^-1), p_k the poles of G (eq. 7).
    poles = np.roots(an)
    a_poly = np.real(np.poly(np.exp(poles * period_s))).astype(np.float64)

    size_b = nc + 1 if straddles else nc
    b_list: list[FloatArray] = []
    for j in range(1, n + 1):
        hj = np.array([g[i * n - j + 1] if i * n - j + 1 >= 0 else 0.0 for i in range(n_periods)])
        nj = np.convolve(a_poly, hj)[: d + size_b]
        bj = nj[d : d + size_b].copy()
        # The delayed window of u_j, in sub-periods from the start of its period, is
        # [j - 1 + offset, j + offset). If it ends within the period, u_j has no effect on
        # the next one and the extra coefficient is exactly zero (not rounding noise).
        if straddles and j + (q % n) + phi <= n + _SNAP:
            bj[-1] = 0.0
        b_list.append(bj)
    return NDelayModel(
        a=a_poly,
        b=tuple(b_list),
        delay_periods=d,
        period_s=float(period_s),
        n=n,
        relative_degree=int(an.size - bn.size),
    )
