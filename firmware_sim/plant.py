"""Exact simulation of a continuous-time LTI plant under the n-delay input.

The plant is any strictly proper :math:`G(s) = N(s)/D(s)` (coefficients in descending
powers of s). Each period T is split into n sub-intervals of length h = T/n; the input
u_j(i) is held constant on :math:`[iT + (j-1)h,\\; iT + jh)` (Mizuno 2007, eq. (3) and the
delay convention of eq. (6)). Across one sub-interval the state moves exactly as

.. math::

    x(t + h) = \\Phi x(t) + \\Gamma u, \\qquad
    \\Phi = e^{A h}, \\qquad \\Gamma = \\int_0^h e^{A s}\\,ds\\,B,

computed once with the augmented-matrix exponential
:math:`\\exp\\left(\\begin{bmatrix} A & B \\\\ 0 & 0 \\end{bmatrix} h\\right)
= \\begin{bmatrix} \\Phi & \\Gamma \\\\ 0 & 1 \\end{bmatrix}`. There is no ODE
integration error: the sampled output equals the exact n-delay discrete model (Mizuno
eqs. (5)-(8)) to rounding.

Realization. The state is the *observability canonical form*
:math:`x_k = y^{(k-1)} - \\sum_{i=1}^{k-1} h_i u^{(k-1-i)}` with Markov parameters
:math:`h_k = C A^{k-1} B`. For a plant of relative degree r the first r entries are exactly
:math:`y, \\dot y, \\dots, y^{(r-1)}`; for an all-pole numerator (r = order) the whole state is
the output and its derivatives. :meth:`LtiPlant.set_transfer_function` keeps this state
vector, so a parameter change (Sogo section 5: time constant 0.123 s -> 1.23 s at t = 10 s)
leaves the output and its first r-1 derivatives continuous, which is what a physical
parameter change of a motor (position and velocity continuous) does.

Dead time. A dead time :math:`\\tau = k h + \\delta` (0 <= δ < h) is exact: on sub-interval m
the delayed input is w[m-k-1] for the first δ and w[m-k] for the rest (w: the sequence of
sub-interval inputs), and both pieces use their own exact exponentials.

Input filter. An optional proper filter C(s) between the hold and G(s) (Sogo's zero-relocation
post-filter, eqs. (21)-(23)) has its own state, appended after G's; a change of G keeps it,
so across Sogo's time-constant change the filter state and the motor's (y, y') are all
continuous (multiplying C into G instead would keep (y, y', y'' - h_2 u) and make the
filter's physical state jump).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from drivers.errors import ParameterError

__all__ = [
    "FloatArray",
    "InputHook",
    "LtiPlant",
    "PlantError",
    "discretize",
    "filter_realization",
    "observability_realization",
]

FloatArray = NDArray[np.float64]

#: ``hook(state, time_s, u) -> u_applied``: called at the start of every sub-interval
#: (and of each piece of a split sub-interval) with a read-only view of the state, the
#: time at the start of the piece and the input about to be applied; returns the input
#: actually applied over the piece (e.g. saturated, or with a friction torque added).
InputHook = Callable[[FloatArray, float, float], float]

_REL_TOL_TIME = 1e-9


class PlantError(ParameterError):
    """A plant was given coefficients, periods or inputs it cannot simulate."""


def _as_coeffs(values: ArrayLike, name: str) -> FloatArray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise PlantError(f"{name}: must be a non-empty 1-D sequence of coefficients")
    if not np.all(np.isfinite(arr)):
        raise PlantError(f"{name}: coefficients must be finite, got {arr.tolist()}")
    nz = np.flatnonzero(arr)
    if nz.size == 0:
        raise PlantError(f"{name}: all coefficients are zero")
    return np.array(arr[nz[0] :], dtype=float)


def _markov_companion(b: FloatArray, a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Companion A and Markov parameters for monic D (coefficients a_1..a_N) and a
    numerator b_1..b_N of degree < N (may be all zero)."""
    order = a.size
    h = np.zeros(order)
    for k in range(order):
        h[k] = b[k] - sum(a[i] * h[k - 1 - i] for i in range(k))
    a_mat = np.zeros((order, order))
    a_mat[np.arange(order - 1), np.arange(1, order)] = 1.0
    a_mat[order - 1, :] = -a[::-1]
    return a_mat, h


def observability_realization(
    num: ArrayLike, den: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """State-space realization whose state is (y, y', ...) up to input terms.

    Parameters
    ----------
    num, den : array_like
        Coefficients of N(s) and D(s) in descending powers of s; deg N < deg D.

    Returns
    -------
    A : ndarray, shape (N, N)
        Companion matrix: :math:`\\dot x_k = x_{k+1} + h_k u` (k < N),
        :math:`\\dot x_N = -\\sum_i a_i x_{N+1-i} + h_N u`.
    B : ndarray, shape (N,)
        Markov parameters :math:`h_1..h_N` from
        :math:`h_k = b_k - \\sum_{i=1}^{k-1} a_i h_{k-i}` (monic D).
    C : ndarray, shape (N,)
        (1, 0, ..., 0): y = x_1.

    Raises
    ------
    PlantError
        If G(s) is not strictly proper or the coefficients are not finite.
    """
    n_arr = _as_coeffs(num, "num")
    d_arr = _as_coeffs(den, "den")
    order = d_arr.size - 1
    if order < 1 or n_arr.size - 1 >= order:
        raise PlantError(
            f"G(s) must be strictly proper: deg num = {n_arr.size - 1}, deg den = {order}"
        )
    b = np.zeros(order)
    b[order - n_arr.size :] = n_arr / d_arr[0]
    a_mat, h = _markov_companion(b, d_arr[1:] / d_arr[0])
    c = np.zeros(order)
    c[0] = 1.0
    return a_mat, h, c


def filter_realization(
    num: ArrayLike, den: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Realization (A, B, C, D) of a proper filter C(s) = num/den (deg num <= deg den).

    Used for an input filter in series between the hold and the plant, e.g. Sogo's
    zero-relocation post-filter (s - q)/(s - p) (Sogo eqs. (21)-(22)).

    Returns
    -------
    A : ndarray, shape (M, M)
    B : ndarray, shape (M,)
    C : ndarray, shape (M,)
    D : float
        Direct feedthrough num/den at s -> infinity.
    """
    n_arr = _as_coeffs(num, "input_filter num")
    d_arr = _as_coeffs(den, "input_filter den")
    order = d_arr.size - 1
    if n_arr.size - 1 > order:
        raise PlantError(
            f"input_filter must be proper: deg num = {n_arr.size - 1}, deg den = {order}"
        )
    padded = np.zeros(order + 1)
    padded[order + 1 - n_arr.size :] = n_arr
    d_ff = float(padded[0] / d_arr[0])
    if order == 0:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), d_ff
    rem = (padded - d_ff * d_arr)[1:] / d_arr[0]
    a_mat, h = _markov_companion(rem, d_arr[1:] / d_arr[0])
    c = np.zeros(order)
    c[0] = 1.0
    return a_mat, h, c, d_ff


def discretize(a_mat: FloatArray, b_mat: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretization over ``dt_s`` via the augmented exponential.

    Parameters
    ----------
    a_mat : ndarray, shape (N, N)
    b_mat : ndarray, shape (N,) or (N, m)
    dt_s : float
        Hold length, s (may be 0).

    Returns
    -------
    Phi : ndarray, shape (N, N)
        :math:`e^{A\\,dt}`.
    Gamma : ndarray, same shape as ``b_mat``
        :math:`\\int_0^{dt} e^{As} ds\\, B`.
    """
    b2 = b_mat.reshape(a_mat.shape[0], -1)
    nx, nu = b2.shape
    aug = np.zeros((nx + nu, nx + nu))
    aug[:nx, :nx] = a_mat
    aug[:nx, nx:] = b2
    e = scipy.linalg.expm(aug * dt_s)
    phi = np.array(e[:nx, :nx])
    gam = np.array(e[:nx, nx:])
    return phi, gam.reshape(b_mat.shape)


def _check_positive(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise PlantError(f"{name}: must be finite and > 0, got {value!r}")
    return v


class LtiPlant:
    """Exact n-delay simulation of a strictly proper LTI plant G(s).

    Parameters
    ----------
    num, den : array_like
        G(s) coefficients, descending powers of s (``num=[1, 5], den=np.poly([-1,-2,-3,-4])``
        is Mizuno's plant (49)).
    period_s : float
        Control period T, s.
    n : int
        Sub-period inputs per period; each is held for T/n.
    dead_time_s : float, optional
        Input dead time, s (>= 0). Exact for any value: multiples of T/n shift the input
        sequence, a fractional remainder splits each sub-interval in two exactly.
    input_hook : InputHook, optional
        Per-sub-interval input map (see :data:`InputHook`); when set, the plant is stepped
        one sub-interval at a time instead of one whole period.
    input_filter : (num, den), optional
        A proper filter C(s) in series between the hold (after the dead time and hook) and
        G(s), with its own state (e.g. Sogo's relocation post-filter (s - q)/(s - p)).
        :meth:`set_transfer_function` changes G only, so the filter state and G's
        (y, y', ...) are all continuous across a plant change. The state vector is
        [G's observability-form state, filter state].

    Notes
    -----
    Without a hook, :meth:`advance` applies the period map
    :math:`x \\leftarrow \\Phi^n x + \\sum_j \\Phi^{n-j}(\\Gamma_1 w_{j-1} + \\Gamma_2 w_j)`
    as one precomputed matrix product (w: the delayed sub-interval inputs); with a hook, the
    same map one sub-interval at a time. Both are the exact solution for piecewise-constant
    inputs.
    """

    def __init__(
        self,
        num: ArrayLike,
        den: ArrayLike,
        *,
        period_s: float,
        n: int,
        dead_time_s: float = 0.0,
        input_hook: InputHook | None = None,
        input_filter: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        self._period_s = _check_positive(period_s, "period_s")
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise PlantError(f"n: must be an integer >= 1, got {n!r}")
        self._n = int(n)
        self._sub_s = self._period_s / self._n
        dt = float(dead_time_s)
        if not math.isfinite(dt) or dt < 0.0:
            raise PlantError(f"dead_time_s: must be finite and >= 0, got {dead_time_s!r}")
        k = math.floor(dt / self._sub_s + _REL_TOL_TIME)
        frac = dt - k * self._sub_s
        if frac < _REL_TOL_TIME * self._sub_s:
            frac = 0.0
        self._dead_time_s = dt
        self._dead_sub = k
        self._dead_frac_s = frac
        self.input_hook = input_hook
        if input_filter is None:
            self._filt = filter_realization([1.0], [1.0])
        else:
            try:
                fnum, fden = input_filter
            except (TypeError, ValueError) as err:
                raise PlantError("input_filter: must be a (num, den) pair") from err
            self._filt = filter_realization(fnum, fden)
        self._num0 = np.array(_as_coeffs(num, "num"))
        self._den0 = np.array(_as_coeffs(den, "den"))
        self._order = 0
        self._plant_order = 0
        self._configure(self._num0, self._den0)
        self._cur_num, self._cur_den = self._num0, self._den0
        # z = [x, delayed inputs]; x is a view so the period map is one product.
        self._z = np.zeros(self._order + self._n + 1)
        self._x = self._z[: self._order]
        self._tmp = np.zeros(self._order)
        self.reset()

    # ------------------------------------------------------------------ setup
    def _configure(self, num: FloatArray, den: FloatArray) -> None:
        a_p, b_p, _ = observability_realization(num, den)
        n_p = a_p.shape[0]
        if self._plant_order and n_p != self._plant_order:
            raise PlantError(
                f"set_transfer_function: order changes from {self._plant_order} to {n_p}; "
                "the state cannot be carried over"
            )
        a_f, b_f, c_f, d_f = self._filt
        n_f = a_f.shape[0]
        order = n_p + n_f
        # series connection: v = C_f x_f + D_f u drives G
        a_mat = np.zeros((order, order))
        a_mat[:n_p, :n_p] = a_p
        a_mat[:n_p, n_p:] = np.outer(b_p, c_f)
        a_mat[n_p:, n_p:] = a_f
        b_vec = np.concatenate([b_p * d_f, b_f])
        self._plant_order = n_p
        self._order = order
        self._a, self._b = a_mat, b_vec
        h, delta, n = self._sub_s, self._dead_frac_s, self._n
        phi, gam = discretize(a_mat, b_vec, h)
        # Sub-interval with the delayed input switching at delta into the interval:
        # first delta holds w[m-k-1] (Gamma_1), the rest holds w[m-k] (Gamma_2).
        phi_rest, gam2 = discretize(a_mat, b_vec, h - delta)
        if delta > 0.0:
            gam1 = phi_rest @ discretize(a_mat, b_vec, delta)[1]
        else:
            gam1 = np.zeros(order)
            gam2 = gam
        self._phi, self._gam1, self._gam2 = phi, gam1, gam2
        if delta > 0.0:
            self._phi_delta, self._gam_delta = discretize(a_mat, b_vec, delta)
        else:
            self._phi_delta, self._gam_delta = np.eye(order), np.zeros(order)
        self._phi_rest = phi_rest
        # Whole-period map: x_end = Phi^n x + M w, w = n+1 delayed sub-inputs.
        big = np.zeros((order, order + n + 1))
        powers = [np.eye(order)]
        for _ in range(n):
            powers.append(powers[-1] @ phi)
        big[:, :order] = powers[n]
        for j in range(n):
            p = powers[n - 1 - j]
            big[:, order + j] += p @ gam1
            big[:, order + j + 1] += p @ gam2
        self._big = big

    def set_transfer_function(self, num: ArrayLike, den: ArrayLike) -> None:
        """Change G(s) from now on, keeping the state (time-varying plant).

        Parameters
        ----------
        num, den : array_like
            New coefficients of G(s) (descending powers of s); the order must not change.
            An ``input_filter`` is kept as it is.

        Notes
        -----
        The observability-form state is kept, so y, y', ..., y^(r-1) (r: relative degree)
        are continuous across the change; for an all-pole G(s) every derivative up to
        order N-1 is. Call between periods (it applies from the next sub-interval).
        """
        num_a, den_a = _as_coeffs(num, "num"), _as_coeffs(den, "den")
        self._configure(num_a, den_a)
        self._cur_num, self._cur_den = num_a, den_a

    def reset(self) -> None:
        """Zero state, time and dead-time history; restore the construction-time G(s)."""
        if self._cur_num is not self._num0 or self._cur_den is not self._den0:
            self._configure(self._num0, self._den0)
            self._cur_num, self._cur_den = self._num0, self._den0
        self._x[:] = 0.0
        self._periods = 0
        # delayed-input history: w[pn-k-1 .. pn-1] before period p
        self._hist: list[float] = [0.0] * (self._dead_sub + 1)

    # ------------------------------------------------------------ properties
    @property
    def period_s(self) -> float:
        """Control period T, s."""
        return self._period_s

    @property
    def n(self) -> int:
        """Sub-period inputs per period."""
        return self._n

    @property
    def order(self) -> int:
        """State dimension: degree of D(s) plus the input filter's order."""
        return self._order

    @property
    def plant_order(self) -> int:
        """Degree of D(s)."""
        return self._plant_order

    @property
    def dead_time_s(self) -> float:
        """Input dead time, s."""
        return self._dead_time_s

    @property
    def time_s(self) -> float:
        """Simulated time at the end of the last advanced period, s."""
        return self._periods * self._period_s

    @property
    def periods(self) -> int:
        """Number of periods advanced since construction or :meth:`reset`."""
        return self._periods

    @property
    def state(self) -> FloatArray:
        """Copy of the state: G's observability form (x[0] = y), then the filter's."""
        return np.array(self._x)

    def set_state(self, x: ArrayLike) -> None:
        """Overwrite the state (observability form, x[0] = y).

        Raises
        ------
        PlantError
            On wrong length or non-finite values.
        """
        arr = np.asarray(x, dtype=float).reshape(-1)
        if arr.size != self._order or not np.all(np.isfinite(arr)):
            raise PlantError(f"state: need {self._order} finite values, got {arr.tolist()}")
        self._x[:] = arr

    def output(self) -> float:
        """Current output y = x_1, plant output units."""
        return float(self._x[0])

    # ------------------------------------------------------------- stepping
    def advance(self, u: Sequence[float]) -> float:
        """Apply u_1..u_n over the next period and return y at its end.

        Parameters
        ----------
        u : sequence of float, length n
            Sub-period inputs, plant input units; u_j is held on the j-th T/n.

        Returns
        -------
        float
            y((i+1)T), plant output units.
        """
        n = self._n
        if len(u) != n:
            raise PlantError(f"u: need {n} sub-period inputs, got {len(u)}")
        hist = self._hist
        hist.extend(u.tolist() if type(u) is np.ndarray else u)
        window = hist[: n + 1]
        del hist[:n]
        if self.input_hook is None:
            z = self._z
            z[self._order :] = window
            np.dot(self._big, z, out=self._tmp)
            self._x[:] = self._tmp
        else:
            self._advance_hooked(window)
        self._periods += 1
        return float(self._x[0])

    def _advance_hooked(self, window: list[float]) -> None:
        hook = self.input_hook
        assert hook is not None
        x = self._x
        h = self._sub_s
        delta = self._dead_frac_s
        t0 = self._periods * self._period_s
        view = x.view()
        view.flags.writeable = False
        for j in range(self._n):
            t = t0 + j * h
            if delta > 0.0:
                u_a = hook(view, t, window[j])
                x[:] = self._phi_delta @ x + self._gam_delta * u_a
                u_b = hook(view, t + delta, window[j + 1])
                x[:] = self._phi_rest @ x + self._gam2 * u_b
            else:
                u_b = hook(view, t, window[j + 1])
                x[:] = self._phi @ x + self._gam2 * u_b

    def __repr__(self) -> str:
        return (
            f"LtiPlant(order={self._order}, period_s={self._period_s}, n={self._n}, "
            f"dead_time_s={self._dead_time_s})"
        )
