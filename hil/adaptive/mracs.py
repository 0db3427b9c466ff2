"""n-delay limiting-zero MRACS (Mizuno, Minamihama and Asai 2007, sections 3-5).

Plant model (19), with d the delay in periods of T (erratum: not in T/n steps)::

    A(z^-1) y(i) = z^-d sum_j B_jN(z^-1) B_jL(z^-1) u_j(i)

B_jL (degree r - 1, eq. 14) are known; A (order nd) and B_jN (degree m) are estimated by
:class:`hil.adaptive.rls.Rls` with the regressor of eq. (37), written with -y (erratum: with
A = 1 + a_1 z^-1 + ... the regression y(i) = θᵀξ(i-1) needs -y(i-k)):

    θ = (a_1..a_nd, b_10..b_1m, ..., b_n0..b_nm)                         (36)
    ξ(i-1) = (-y(i-1)..-y(i-nd), w_1(i-d)..w_1(i-d-m), ..., w_n(i-d)..)  (37)
    w_j(i) = B_jL(z^-1) u_j(i)   (with the input actually applied)

Control law, every period, from the current estimates:

    B̂_jN(z^-1) u_j(i) = G_j(z^-1) v(i)                                 (20), (42)
    L B* v(i) = A* y_m(i+d) - D̂ y(i)                                  (22), (43)
    Â L + z^-d D̂ = A*                                                 (25), (44)

G_j0 solve sum_j G_j0 B_jL = B* (eq. 21, :func:`hil.design.diophantine.solve_bezout`).
With the section-4 input-difference improvement (``omega`` given, default Ω = 1 - z^-1) the
compensators become G_j = G_j0 + (prod_{k≠j} B_kL) T_j with sum_j T_j = 0 (eqs. 29, 30), the
T_j chosen so that G_j/B̂_jN - G_{j+1}/B̂_{j+1,N} vanishes at every zero of Ω (eq. 33): the
sub-period input differences then converge to zero for references modelled by Ω (eq. 34).
Because B̂_jN is estimated, the T_j are re-solved every period, in closed form: at each zero
ζ of Ω (written x = ζ^-1) every G_j(x)/B̂_jN(x) must equal one common value c, and
sum_j T_j(x) = 0 fixes c = [sum_j G_j0(x)/P_j(x)] / [sum_j B̂_jN(x)/P_j(x)]; the T_j are
then the Lagrange interpolants of their values at the zeros (Ω must have simple zeros).

The Diophantine (44) is re-solved every period by power-series division (deg L = d - 1,
a handful of flops for d = 1, 2). All of the hot path uses plain Python floats.

Units: the law works in the plant's output and input units (DD motor factories: y in rad,
u in N·m). The dead zone δ is in output units; P(0) applies to the *normalized* parameters
when ``normalize_regressor`` is True: the regressor uses B_jL / s with s the largest
|coefficient| of the B_jL (so the b-entries of ξ are of the size of u), and the estimator
holds s·b_jk; θ in telemetry is always in the units of eq. (36).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from itertools import repeat
from operator import add, mul
from typing import Literal, cast

import numpy as np

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.adaptive.rls import BandPolicy, NonFinitePolicy, P0Like, Rls
from hil.design.diophantine import solve_bezout
from hil.design.limiting_zeros import limiting_zero_model
from hil.design.ndelay import ndelay_model
from hil.errors import ConfigError, DesignError, EstimatorError

__all__ = [
    "DD_MOTOR_INERTIA_KG_M2",
    "PLANT49_DEN",
    "PLANT49_NUM",
    "Coeffs",
    "NDelayMracs",
    "UnstableZeroPolicy",
    "limiting_zero_design",
    "max_zero_radius",
    "theta_from_polynomials",
]

#: Mizuno eq. (49): G(s) = (s + 5) / ((s + 1)(s + 2)(s + 3)(s + 4)), descending powers of s.
PLANT49_NUM: tuple[float, ...] = (1.0, 5.0)
PLANT49_DEN: tuple[float, ...] = (1.0, 10.0, 35.0, 50.0, 24.0)
#: Rotor inertia of the Yokogawa DMB1045 (Mizuno Table 1), kg·m².
DD_MOTOR_INERTIA_KG_M2 = 23e-3

UnstableZeroPolicy = Literal["flag", "hold"]
#: A polynomial or vector: a sequence of floats or a 1-D float array.
Coeffs = Sequence[float] | FloatArray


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
        :func:`hil.design.limiting_zeros.limiting_zero_model` (B_jN by least squares).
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


def _poly_mul(a: Sequence[float], b: Sequence[float]) -> list[float]:
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for k, y in enumerate(b):
            out[i + k] += x * y
    return out


def max_zero_radius(b: Sequence[float]) -> float:
    """Largest |zero| (z-plane) of b_0 + b_1 z^-1 + ... ; inf if b_0 = 0."""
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


def _lit(x: float) -> str:
    """A float as an exact Python literal (repr round-trips), parenthesized."""
    return f"({float(x)!r})"


def _dot0(coeffs: Sequence[str], values: Sequence[str]) -> str:
    """``sum(map(mul, coeffs, values))`` as straight-line code: same operations, same order.

    ``sum`` of floats starts from the int 0, i.e. computes ((0.0 + c0 v0) + c1 v1) + ...
    """
    terms = [f"{c} * {v}" for c, v in zip(coeffs, values, strict=False)]
    return "(0.0 + " + " + ".join(terms) + ")" if terms else "0"


_FastStep = Callable[["NDelayMracs", float, float], list[float]]


def _fast_step(law: NDelayMracs) -> _FastStep | None:
    """Straight-line code for :meth:`NDelayMracs.step_list` of this law's structure, or None.

    Built for the common configurations (adaptive with the fused RLS update, m = 0, no
    computational delay, no Ω or Ω with real zeros); everything fixed at construction
    (B_jL/s, A*, B*, the Ω-design constants, the normalization) is a literal, every signal
    a local. It performs exactly the floating-point operations of the generic code
    (:meth:`NDelayMracs._step_generic`, :meth:`NDelayMracs._update_controller`,
    :meth:`NDelayMracs._compensators_real`) in the same order, so both give identical
    floats (``sum`` of a map becomes ``0.0 + a + b ...``); tests/test_perf_equivalence.py
    checks them against each other. Rare paths (first period, non-finite data, a frozen
    estimator) run the generic code. The controller design (44), (33) is cached keyed on the
    identity of ``_ctrl_theta`` and written back to the generic attributes only when they are
    read (``_design_stale``).
    """
    rls = law.rls
    if rls is None or rls._fused is None or law.m != 0 or law.d_c != 0:
        return None
    if law._omega_roots and not law._real_omega:
        return None
    n, nd, d = law.n, law.nd, law.delay_periods
    shared = law.shared_b_n
    n_b = 1 if shared else n
    size = nd + n_b
    len_u, len_w, len_y = law._len_u, law._len_w, law._len_y
    len_ym, len_v, len_d, len_g = law._len_ym, law._len_v, law._len_d, law._len_g
    a_st = law.a_star
    a_pad = law._a_star_pad
    b_st = law.b_star
    g0 = law._g0
    L: list[str] = ["def fast(self, y, y_m_ahead):"]

    def emit(line: str, ind: int = 1) -> None:
        L.append("    " * ind + line)

    emit("y = float(y)")
    emit("y_m_ahead = float(y_m_ahead)")
    emit("rls = self.rls")
    emit("if y - y != 0.0 or y_m_ahead - y_m_ahead != 0.0 or rls.frozen or not self._started:")
    emit("return self._step_generic(y, y_m_ahead)", 2)
    # 1. commit the applied inputs, filter by B_jL / s
    emit("pend = self._pending")
    emit("W = self._w")
    emit("if pend is not None:")
    emit("".join(f"p{j}, " for j in range(n)) + "= pend", 2)
    emit("U = self._u", 2)
    for j in range(n):
        emit(f"uh = U[{j}]", 2)
        olds = [f"o{k}" for k in range(len_u)]
        emit("".join(f"{o}, " for o in olds) + "= uh", 2)
        new_u = [f"p{j}", *olds[: len_u - 1]]
        for k in range(len_u - 1, -1, -1):
            emit(f"uh[{k}] = {new_u[k]}", 2)
        bl = [_lit(x) for x in law._bl_norm[j]]
        emit(f"wn = {_dot0(bl, new_u)}", 2)
        emit(f"wh = W[{j}]", 2)
        for k in range(len_w - 1, 0, -1):
            emit(f"wh[{k}] = wh[{k - 1}]", 2)
        emit("wh[0] = wn", 2)
    # 2. regressor (37) and the estimator
    emit("yh = self._y")
    ys = [f"y{k}" for k in range(len_y)]
    emit("".join(f"{v}, " for v in ys) + "= yh")
    xi = [f"-y{k}" for k in range(nd)]
    if shared:
        xi.append("(0.0 + " + " + ".join(f"W[{j}][{d - 1}]" for j in range(n)) + ")")
    else:
        xi += [f"W[{j}][{d - 1}]" for j in range(n)]
    emit("self.prediction_error = rls._fused(rls, y, [" + ", ".join(xi) + "])")
    emit("est = rls.theta")
    emit("redesign = est is not self._est_seen")
    emit("if redesign:")
    emit("self._est_seen = est", 2)
    emit("".join(f"e{k}, " for k in range(size)) + "= est", 2)
    fe = law._from_est
    for k in range(size):
        emit(f"th{k} = e{k} * {_lit(fe[k])}", 2)
    emit("theta = [" + ", ".join(f"th{k}" for k in range(size)) + "]", 2)
    emit("self._theta_cur = theta", 2)
    # histories of y and y_m
    new_y = ["y", *ys[: len_y - 1]]
    for k in range(len_y - 1, -1, -1):
        emit(f"yh[{k}] = {new_y[k]}")
    emit("ymh = self._ym")
    yms = [f"m{k}" for k in range(len_ym)]
    emit("".join(f"{v}, " for v in yms) + "= ymh")
    new_ym = ["y_m_ahead", *yms[: len_ym - 1]]
    for k in range(len_ym - 1, -1, -1):
        emit(f"ymh[{k}] = {new_ym[k]}")
    emit(f"self.mr_error = y - {new_ym[d]}")
    # 3. guard (m = 0: b_j0 != 0 and finite) and redesign
    emit("if redesign:")
    bs = [f"th{k}" for k in range(nd, size)]
    emit("bsum = (0.0 + " + " + ".join(bs) + ")", 2)
    emit("ok = " + " and ".join(f"{b} != 0.0" for b in bs) + " and bsum - bsum == 0.0", 2)
    emit("self.unstable_zero = not ok", 2)
    emit("if not ok:", 2)
    emit("self.unstable_zero_events += 1", 3)
    emit("if ok or self.on_unstable_zero == 'flag':", 2)
    emit("self._ctrl_theta = theta", 3)
    emit("self._design_stale = True", 3)
    # controller design from _ctrl_theta, cached on its identity
    ds = [f"D{k}" for k in range(len_d)]
    lbs = [f"lb{k}" for k in range(d + len(b_st) - 1)] if d >= 2 else []
    gs = [f"g{j}_{i}" for j in range(n) for i in range(len_g)] if law._omega_roots else []
    bns = [f"bn{j}" for j in range(n)]
    fd = ds + lbs + gs + bns + ["gbad"]
    emit("ct = self._ctrl_theta")
    emit("if ct is self._fd_src:")
    emit("".join(f"{v}, " for v in fd) + "= self._fd", 2)
    emit("else:")
    emit("".join(f"c{k}, " for k in range(size)) + "= ct", 2)
    a_names = [f"c{k}" for k in range(nd)]
    for j in range(n):
        emit(f"bn{j} = c{nd if shared else nd + j}", 2)
    if d == 1:
        for k in range(len_d):
            emit(
                f"D{k} = {_lit(a_pad[k + 1])} - {a_names[k]}"
                if k < nd
                else f"D{k} = {_lit(a_pad[k + 1] - 0.0)}",
                2,
            )
    else:
        size_r = d + len_d
        for k in range(size_r):
            emit(f"rem{k} = {_lit(a_pad[k])}", 2)
        for k in range(d):
            emit(f"l{k} = rem{k}", 2)
            js = range(min(nd, size_r - k - 1))
            if js:
                emit(f"if l{k} != 0.0:", 2)
                for j in js:
                    emit(f"rem{k + 1 + j} = rem{k + 1 + j} - l{k} * {a_names[j]}", 3)
        for k in range(len_d):
            emit(f"D{k} = rem{d + k}", 2)
        for t in range(len(lbs)):
            emit(f"lb{t} = 0.0", 2)
        for i in range(d):
            for k2, bc in enumerate(b_st):
                emit(f"lb{i + k2} = lb{i + k2} + l{i} * {_lit(bc)}", 2)
    emit("gbad = False", 2)
    if law._omega_roots:
        # eq. (33) closed form at each real zero x_k of Ω (see _compensators_real)
        ind = 2
        q = len(law._rx)
        for k, x in enumerate(law._rx):
            for j in range(n):
                if x == 1.0:
                    emit(f"bat{k}_{j} = 0.0 + bn{j}", ind)
                else:
                    emit(f"bat{k}_{j} = 0.0 * {_lit(x)} + bn{j}", ind)
            ip = law._rinvp[k]
            emit(
                f"den{k} = " + _dot0([f"bat{k}_{j}" for j in range(n)], [_lit(v) for v in ip]), ind
            )
            emit(f"if den{k} == 0.0 or den{k} - den{k} != 0.0:", ind)
            emit("gbad = True", ind + 1)
            emit("else:", ind)
            ind += 1
            emit(f"cc{k} = {_lit(law._rnum[k])} / den{k}", ind)
            for j in range(n):
                emit(
                    f"tau{k}_{j} = (cc{k} * bat{k}_{j} - {_lit(law._rg0[k][j])}) * {_lit(ip[j])}",
                    ind,
                )
        for j in range(n):
            for i in range(len_g):
                expr = _lit(law._g0_pad[j][i])
                for k in range(q):
                    expr = f"({expr} + {_lit(law._rq_pad[j][k][i])} * tau{k}_{j})"
                emit(f"g{j}_{i} = {expr}", ind)
        # values for the unpacking when gbad (never used then)
        emit("if gbad:", 2)
        emit("".join(f"{v}, " for v in gs) + f"= {(0.0,) * len(gs)!r}", 3)
    emit("self._fd = (" + ", ".join(fd) + ",)", 2)
    emit("self._fd_src = ct", 2)
    # 4. model reference law (43)
    emit("vh = self._v")
    vs = [f"v{k}" for k in range(len_v)]
    emit("".join(f"{v}, " for v in vs) + "= vh")
    acc = _dot0([_lit(x) for x in a_st], new_ym) + " - " + _dot0(ds, new_y)
    emit(f"acc = {acc}")
    if d >= 2:
        emit(f"acc -= {_dot0(lbs[1:], vs)}")
        emit("v = acc / lb0")
    else:
        lb_c = law._lb
        if law._lb_tail:
            emit(f"acc -= {_dot0([_lit(x) for x in lb_c[1:]], vs)}")
        emit(f"v = acc / {_lit(lb_c[0])}")
    new_v = ["v", *vs[: len_v - 1]]
    for k in range(len_v - 1, -1, -1):
        emit(f"vh[{k}] = {new_v[k]}")
    emit("self.v = v")
    # 5. feedforward zero assignment (42), m = 0: u_j = (G_j v) / b_j0
    for j in range(n):
        g0s = _dot0([_lit(x) for x in g0[j]], new_v)
        if law._omega_roots:
            emit("if gbad:")
            emit(f"s{j} = {g0s}", 2)
            emit("else:")
            emit(f"s{j} = {_dot0([f'g{j}_{i}' for i in range(len_g)], new_v)}", 2)
        else:
            emit(f"s{j} = {g0s}")
    emit("lim = self.input_limit")
    emit("sat = False")
    for j in range(n):
        emit(f"u{j} = s{j} / bn{j}")
        emit(f"if u{j} > lim:")
        emit(f"u{j} = lim", 2)
        emit("sat = True", 2)
        emit(f"elif u{j} < -lim:")
        emit(f"u{j} = -lim", 2)
        emit("sat = True", 2)
        emit(f"elif u{j} != u{j}:")
        emit(f"u{j} = 0.0", 2)
        emit("sat = True", 2)
    emit("self.saturated = sat")
    emit("u = [" + ", ".join(f"u{j}" for j in range(n)) + "]")
    emit("self.u = u")
    emit("self._pending = u")
    emit("self.periods += 1")
    emit("return u")
    # x * 1.0 == x / 1.0 == x exactly (IEEE 754): drop the unit factors (B_jL/s, B*, ...)
    src = "\n".join(L).replace("(1.0) * ", "").replace(" * (1.0)", "").replace(" / (1.0)", "")
    namespace: dict[str, object] = {}
    exec(src, namespace)  # built from integers and float literals only
    fn = cast(_FastStep, namespace["fast"])
    fn.__doc__ = src  # the generated source, for inspection
    return fn


class NDelayMracs:
    """n-delay limiting-zero model reference adaptive control system.

    Parameters
    ----------
    n : int
        Sub-period inputs per period (n >= 1).
    delay_periods : int
        Plant delay d in periods of T (1 without dead time and bus; 2 over the drive's double
        buffer).
    nd : int
        Order of A(z^-1) (number of estimated a_k).
    b_l : sequence of n sequences
        Known limiting-zero polynomials B_1L..B_nL (eq. 14), ascending powers of z^-1, all of
        degree r - 1 (r = relative degree). From
        :func:`hil.design.limiting_zeros.limiting_zero_polys` or given.
    a_star : sequence of float
        A*(z^-1), monic Hurwitz (eq. 26).
    theta0 : sequence of float
        Initial estimate in the layout of eq. (36), length nd + n (m + 1). In ``adaptive=False``
        mode these are the (fixed, e.g. true) parameters.
    m : int
        Degree of B_jN (default 0).
    b_star : sequence of float
        B*(z^-1), Hurwitz (eq. 12); default 1.
    omega : sequence of float or None
        Ω(z^-1) of eq. (32) for the section-4 input-difference improvement (default
        1 - z^-1, step references); ``None`` turns the improvement off (plain eq. 21 G_j).
    adaptive : bool
        False: no estimation, θ = ``theta0`` throughout (for tests and fixed-gain runs).
    p0, lambda1, lambda2, dead_zone, trace_min, trace_max, band_policy, on_nonfinite
        Passed to :class:`hil.adaptive.rls.Rls` (dead zone in output units; P(0) in
        normalized parameter units, see module docstring).
    b0_min : float or None
        Projection: keep every b̂_j0 >= ``b0_min`` (> 0, eq. 36 units) so (42) never divides by
        ~0. Default: none.
    input_limit : float
        Symmetric limit |u_j| <= input_limit applied inside the law (input units, N·m for the
        DD motor); the regressor uses the limited value. Default: no limit.
    normalize_regressor : bool
        Scale the B_jL-filtered inputs by 1/s in the regressor (default True).
    computational_delay_periods : int
        d_c of eqs. (42)-(43): the law uses the estimate θ̂(i - d_c) (default 0).
    zero_radius_max : float
        B̂_jN (m >= 1) is cancelled by (42): estimates whose zeros have |z| >= this radius are
        unsafe to cancel (default 1.0).
    on_unstable_zero : {"hold", "flag"}
        "hold": keep controlling with the last estimate whose B̂_jN zeros were inside
        ``zero_radius_max`` (and count the event); "flag": use it anyway, only report it.
    shared_b_n : bool
        Estimate one B_N common to all j (θ = (a_1..a_nd, b_0..b_m), regressor entries
        sum_j w_j). Exact for 1/(J s^r) plants; it keeps b̂ identifiable when the section-4
        improvement makes u_1 ≈ ... ≈ u_n (then the separate b_j0 of eq. 36 are nearly
        collinear in the regressor). Default False (eq. 36 as printed).

    Notes
    -----
    Call :meth:`step` once per period with y(i) and y_m(i + d); it returns u_1(i)..u_n(i).
    Reference values before the first call are taken as zero (y_m(j) = 0 for j < d).
    """

    def __init__(
        self,
        *,
        n: int,
        delay_periods: int,
        nd: int,
        b_l: Sequence[Coeffs],
        a_star: Coeffs,
        theta0: Coeffs,
        m: int = 0,
        b_star: Coeffs = (1.0,),
        omega: Coeffs | None = (1.0, -1.0),
        adaptive: bool = True,
        p0: P0Like = 1.0,
        lambda1: float = 1.0,
        lambda2: float = 1.0,
        dead_zone: float = 0.0,
        trace_min: float = 0.0,
        trace_max: float = math.inf,
        band_policy: BandPolicy = "clamp",
        on_nonfinite: NonFinitePolicy = "freeze",
        b0_min: float | None = None,
        input_limit: float = math.inf,
        normalize_regressor: bool = True,
        computational_delay_periods: int = 0,
        zero_radius_max: float = 1.0,
        on_unstable_zero: UnstableZeroPolicy = "hold",
        shared_b_n: bool = False,
    ) -> None:
        if int(n) != n or n < 1:
            raise ConfigError(f"n: must be an integer >= 1, got {n}")
        if int(delay_periods) != delay_periods or delay_periods < 1:
            raise ConfigError(f"delay_periods: must be an integer >= 1, got {delay_periods}")
        if int(nd) != nd or nd < 1:
            raise ConfigError(f"nd: must be an integer >= 1, got {nd}")
        if int(m) != m or m < 0:
            raise ConfigError(f"m: must be an integer >= 0, got {m}")
        if len(b_l) != n:
            raise ConfigError(f"b_l: need n = {n} polynomials, got {len(b_l)}")
        bl = [[float(x) for x in b] for b in b_l]
        r = len(bl[0])
        if r < 1 or any(len(b) != r for b in bl):
            raise ConfigError("b_l: all B_jL must have the same number (r >= 1) of coefficients")
        if not all(math.isfinite(x) for b in bl for x in b):
            raise ConfigError("b_l: coefficients must be finite")
        a_st = [float(x) for x in a_star]
        if abs(a_st[0] - 1.0) > 1e-12:
            raise ConfigError(f"a_star: must be monic, got a*_0 = {a_st[0]}")
        b_st = [float(x) for x in b_star]
        if not b_st or b_st[0] == 0.0:
            raise ConfigError("b_star: b*_0 must be non-zero")
        self.shared_b_n = bool(shared_b_n)
        n_b = 1 if self.shared_b_n else n  # number of estimated B_jN polynomials
        n_theta = nd + n_b * (m + 1)
        if len(theta0) != n_theta:
            raise ConfigError(
                f"theta0: need nd + {n_b}(m+1) = {n_theta} entries, got {len(theta0)}"
            )
        if not (input_limit > 0.0):
            raise ConfigError(f"input_limit: must be > 0, got {input_limit}")
        if int(computational_delay_periods) != computational_delay_periods or (
            computational_delay_periods < 0
        ):
            raise ConfigError("computational_delay_periods: must be an integer >= 0")
        if on_unstable_zero not in ("hold", "flag"):
            raise ConfigError(f"on_unstable_zero: 'hold' or 'flag', got {on_unstable_zero!r}")

        self.n = int(n)
        self.delay_periods = int(delay_periods)
        self.nd = int(nd)
        self.m = int(m)
        self.r = r
        self.adaptive = bool(adaptive)
        self.input_limit = float(input_limit)
        self.zero_radius_max = float(zero_radius_max)
        self.on_unstable_zero: UnstableZeroPolicy = on_unstable_zero
        self.d_c = int(computational_delay_periods)
        self.b_l = bl
        self.a_star = a_st
        self.b_star = b_st
        scale = max(abs(x) for b in bl for x in b) if normalize_regressor else 1.0
        if scale == 0.0:
            raise ConfigError("b_l: all coefficients are zero")
        self.regressor_scale = scale
        # θ in the estimator's (normalized) coordinates: b-entries multiplied by s.
        self._to_est = [1.0] * nd + [scale] * (n_b * (m + 1))
        self._theta0 = [float(x) for x in theta0]
        if not all(math.isfinite(x) for x in self._theta0):
            raise ConfigError("theta0: must be finite")
        theta0_est = [t * c for t, c in zip(self._theta0, self._to_est, strict=True)]
        lo: list[float] | None = None
        if b0_min is not None:
            if not b0_min > 0.0:
                raise ConfigError(f"b0_min: must be > 0, got {b0_min}")
            lo = [-math.inf] * n_theta
            for j in range(n_b):
                lo[nd + j * (m + 1)] = b0_min * scale
            for j in range(n_b):
                if self._theta0[nd + j * (m + 1)] < b0_min:
                    raise ConfigError("theta0: an initial b_j0 is below b0_min")
        self.rls: Rls | None = None
        self._raise_nonfinite = on_nonfinite == "raise"
        if self.adaptive:
            self.rls = Rls(
                theta0_est,
                p0,
                lambda1=lambda1,
                lambda2=lambda2,
                dead_zone=dead_zone,
                trace_min=trace_min,
                trace_max=trace_max,
                band_policy=band_policy,
                theta_min=lo,
                on_nonfinite=on_nonfinite,
            )
        self._bl_norm = [[x / scale for x in b] for b in bl]

        # Eq. (21): a fixed particular solution G_j0.
        try:
            g0 = solve_bezout([np.asarray(b) for b in bl], np.asarray(b_st))
        except DesignError as err:
            raise ConfigError(f"b_l/b_star: no compensators solve eq. (21): {err}") from err
        self._g0 = [[float(x) for x in g] for g in g0]
        self._setup_input_difference(omega)

        # History lengths.
        len_g = max(len(g) for g in self._g0)
        if self._omega_roots:
            len_g = max(len_g, len(self._q_basis[0][0]))
        self._len_g = len_g
        self._len_d = max(nd, len(a_st) - self.delay_periods, 1)
        self._len_lb = self.delay_periods + len(b_st) - 1
        self._len_y = max(nd, self._len_d)
        self._len_v = max(len_g, self._len_lb)
        self._len_u = max(r, m, 1)
        self._len_w = self.delay_periods + m
        self._len_ym = max(len(a_st), self.delay_periods + 1)
        self._a_star_pad = a_st + [0.0] * (self.delay_periods + self._len_d - len(a_st))
        self._zeros_d = [0.0] * self._len_d
        self._lb = _poly_mul([1.0] + [0.0] * (self.delay_periods - 1), b_st)
        self._lb_tail = self._lb[1:]
        self._from_est = [1.0 / c for c in self._to_est]
        self._fd_src: list[float] | None = None
        self._fd: tuple[float | bool, ...] = ()
        self._design_stale = False
        self.reset()
        self._fast = _fast_step(self)

    # ------------------------------------------------------------------ factories
    @classmethod
    def from_transfer_function(
        cls,
        num: Coeffs,
        den: Coeffs,
        *,
        period_s: float,
        n: int,
        a_star: Coeffs,
        relative_degree: int | None = None,
        delay_periods: int | None = None,
        theta0: Coeffs | None = None,
        b_star: Coeffs = (1.0,),
        omega: Coeffs | None = (1.0, -1.0),
        adaptive: bool = True,
        p0: P0Like = 1.0,
        lambda1: float = 1.0,
        lambda2: float = 1.0,
        dead_zone: float = 0.0,
        trace_max: float = math.inf,
        b0_min: float | None = None,
        input_limit: float = math.inf,
        shared_b_n: bool = False,
    ) -> NDelayMracs:
        """Design for a nominal G(s): B_jL, nd, m from its limiting-zero model.

        ``theta0`` defaults to the nominal model's θ (eq. 36; with ``shared_b_n`` the mean of
        the B_jN); ``delay_periods`` to the model's d (pass 2 over the drive's double buffer).
        Other parameters as in the class.
        """
        theta_nom, b_l, nd, d_model = limiting_zero_design(
            num, den, period_s=period_s, n=n, relative_degree=relative_degree
        )
        m = (len(theta_nom) - nd) // n - 1
        if shared_b_n:
            b_all = np.asarray(theta_nom[nd:]).reshape(n, m + 1)
            theta_nom = theta_nom[:nd] + [float(x) for x in b_all.mean(axis=0)]
        return cls(
            n=n,
            delay_periods=d_model if delay_periods is None else delay_periods,
            nd=nd,
            m=m,
            b_l=b_l,
            a_star=a_star,
            theta0=theta_nom if theta0 is None else theta0,
            b_star=b_star,
            omega=omega,
            adaptive=adaptive,
            p0=p0,
            lambda1=lambda1,
            lambda2=lambda2,
            dead_zone=dead_zone,
            trace_max=trace_max,
            b0_min=b0_min,
            input_limit=input_limit,
            shared_b_n=shared_b_n,
        )

    @classmethod
    def mizuno_section6(
        cls,
        n: int = 3,
        *,
        theta0: Coeffs | None = None,
        adaptive: bool = True,
        p0: P0Like | None = None,
        omega: Coeffs | None = (1.0, -1.0),
        dead_zone: float = 0.0,
    ) -> NDelayMracs:
        """The simulation design of Mizuno section 6 for plant (49).

        T = 0.03 s, d = 1, n = 2 or 3, A* = (1 - 0.85 z^-1)^4, B* = 1, Ω = 1 - z^-1,
        λ1 = 1, λ2 = 0 (P constant: normalized-gradient adaptation). P(0) is not given in
        the paper; the default diag(1e4 for the four a_k, 0.1 for the b_jk, normalized
        regressor) is our choice (tuned on the section-6 reference). ``theta0`` defaults to
        the limiting-zero fit of (49) (B_je ignored).
        """
        a_star = [float(x) for x in np.polynomial.polynomial.polypow([1.0, -0.85], 4)]
        if p0 is None:
            p0 = [1e4] * 4 + [0.1] * (2 * n)
        return cls.from_transfer_function(
            PLANT49_NUM,
            PLANT49_DEN,
            period_s=0.03,
            n=n,
            a_star=a_star,
            relative_degree=3,
            theta0=theta0,
            omega=omega,
            adaptive=adaptive,
            p0=p0,
            lambda1=1.0,
            lambda2=0.0,
            dead_zone=dead_zone,
        )

    @classmethod
    def dd_motor(
        cls,
        *,
        period_s: float = 0.002,
        n: int = 2,
        delay_periods: int = 1,
        inertia_kg_m2: float = DD_MOTOR_INERTIA_KG_M2,
        torque_limit_nm: float = 30.0,
        p0: P0Like = 0.1,
        lambda1: float = 1.0,
        lambda2: float = 1.0,
        dead_zone_rad: float = 0.001,
        omega: Coeffs | None = (1.0, -1.0),
        adaptive: bool = True,
        trace_max: float = 1e3,
        shared_b_n: bool = False,
    ) -> NDelayMracs:
        """The DD-motor design of Mizuno section 7 (model 1/(J s^2), eq. 51).

        T = 2 ms, n = 2, r = 2, A* = (1 - 0.7 z^-1)^2, B* = 1, P(0) = 0.1 (normalized
        regressor), λ1 = λ2 = 1, δ = 0.001 rad. Units: y in rad, u in N·m. θ0 from the
        nominal inertia (``inertia_kg_m2``; pass a wrong value to start from wrong
        estimates); the estimate of b_j0 = 1/J is projected onto b_j0 >= 1e-3 / J_nominal.
        ``delay_periods`` = 2 over the drive's double buffer.
        """
        if not inertia_kg_m2 > 0.0:
            raise ConfigError(f"inertia_kg_m2: must be > 0, got {inertia_kg_m2}")
        return cls.from_transfer_function(
            [1.0 / inertia_kg_m2],
            [1.0, 0.0, 0.0],
            period_s=period_s,
            n=n,
            a_star=[1.0, -1.4, 0.49],
            relative_degree=2,
            delay_periods=delay_periods,
            omega=omega,
            adaptive=adaptive,
            p0=p0,
            lambda1=lambda1,
            lambda2=lambda2,
            dead_zone=dead_zone_rad,
            trace_max=trace_max,
            b0_min=1e-3 / inertia_kg_m2,
            input_limit=torque_limit_nm,
            shared_b_n=shared_b_n,
        )

    # ------------------------------------------------------------------ design helpers
    def _setup_input_difference(self, omega: Coeffs | None) -> None:
        """Precompute the Ω-zero data of the section-4 improvement (eqs. 29-34)."""
        self._omega_roots: list[complex] = []
        self._q_basis: list[list[list[complex]]] = []
        self._g0_at: list[list[complex]] = []
        self._p_at: list[list[complex]] = []
        self.omega = None if omega is None else [float(x) for x in omega]
        if omega is None or self.n == 1:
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
        n = self.n
        prods: list[list[float]] = []
        for j in range(n):
            p = [1.0]
            for k in range(n):
                if k != j:
                    p = _poly_mul(p, self.b_l[k])
            prods.append(p)

        def ev(poly: Sequence[float], x: complex) -> complex:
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
        self._omega_roots = [complex(z) for z in zeros]
        self._omega_x = xs
        for j in range(n):
            pj_at = [ev(prods[j], x) for x in xs]
            if any(abs(v) < 1e-300 for v in pj_at):
                raise ConfigError("omega: a zero of Ω is a zero of prod_{k!=j} B_kL")
            self._p_at.append(pj_at)
            self._g0_at.append([ev(self._g0[j], x) for x in xs])
            qj = []
            for k in range(q):
                qjk = [0j] * (len(prods[j]) + q - 1)
                for i, pc in enumerate(prods[j]):
                    for t, bc in enumerate(basis[k]):
                        qjk[i + t] += pc * bc
                qj.append(qjk)
            self._q_basis.append(qj)
        # Real zeros of Ω (steps, ramps of distinct poles...): a float-only fast path with
        # the constant parts precomputed: num_k = sum_j G_j0(x_k)/P_j(x_k), 1/P_j(x_k), G_j0 padded.
        self._real_omega = all(abs(x.imag) <= 1e-12 * max(1.0, abs(x)) for x in xs)
        if self._real_omega:
            self._rx = [x.real for x in xs]
            self._rinvp = [[1.0 / self._p_at[j][k].real for j in range(n)] for k in range(q)]
            self._rg0 = [[self._g0_at[j][k].real for j in range(n)] for k in range(q)]
            self._rnum = [
                sum(self._rg0[k][j] * self._rinvp[k][j] for j in range(n)) for k in range(q)
            ]
            len_g = max(max(len(g) for g in self._g0), len(self._q_basis[0][0]))
            self._g0_pad = [g + [0.0] * (len_g - len(g)) for g in self._g0]
            self._rq_pad = [
                [
                    [c.real for c in self._q_basis[j][k]]
                    + [0.0] * (len_g - len(self._q_basis[j][k]))
                    for k in range(q)
                ]
                for j in range(n)
            ]

    def _compensators(self, b_n: list[list[float]]) -> list[list[float]]:
        """G_1..G_n for the current B̂_jN: eq. (21) alone, or with the Ω design (eq. 33)."""
        if not self._omega_roots:
            return self._g0
        if self._real_omega:
            return self._compensators_real(b_n)
        n = self.n
        xs = self._omega_x
        out: list[list[float]] = []
        taus: list[list[complex]] = [[0j] * len(xs) for _ in range(n)]
        for k, x in enumerate(xs):
            bn_at = []
            for j in range(n):
                acc = 0j
                for coef in reversed(b_n[j]):
                    acc = acc * x + coef
                bn_at.append(acc)
            num = sum(self._g0_at[j][k] / self._p_at[j][k] for j in range(n))
            den = sum(bn_at[j] / self._p_at[j][k] for j in range(n))
            if den == 0:
                return self._g0
            c = num / den
            for j in range(n):
                taus[j][k] = (c * bn_at[j] - self._g0_at[j][k]) / self._p_at[j][k]
        len_g = self._len_g
        for j in range(n):
            g = [0.0] * len_g
            for i, x0 in enumerate(self._g0[j]):
                g[i] = x0
            for k in range(len(xs)):
                tau = taus[j][k]
                for i, qc in enumerate(self._q_basis[j][k]):
                    g[i] += (tau * qc).real
            out.append(g)
        return out

    def _compensators_real(self, b_n: list[list[float]]) -> list[list[float]]:
        """Float-only :meth:`_compensators` for an Ω with real, simple zeros."""
        n = self.n
        taus_by_k = []
        for k, x in enumerate(self._rx):
            if x == 1.0:
                bn_at = [sum(b) for b in b_n]
            else:
                bn_at = []
                for b in b_n:
                    acc = 0.0
                    for coef in reversed(b):
                        acc = acc * x + coef
                    bn_at.append(acc)
            invp = self._rinvp[k]
            den = sum(map(mul, bn_at, invp))
            if den == 0.0 or not math.isfinite(den):
                return self._g0
            c = self._rnum[k] / den
            g0k = self._rg0[k]
            taus_by_k.append([(c * bn_at[j] - g0k[j]) * invp[j] for j in range(n)])
        out = []
        for j in range(n):
            g = self._g0_pad[j]
            for k, taus in enumerate(taus_by_k):
                g = list(map(add, g, map(mul, self._rq_pad[j][k], repeat(taus[j]))))
            out.append(g)
        return out

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Initial estimates, zero signal history."""
        n = self.n
        if self.rls is not None:
            self.rls.reset()
        self._y = [0.0] * self._len_y
        self._ym = [0.0] * self._len_ym
        self._v = [0.0] * self._len_v
        self._u = [[0.0] * self._len_u for _ in range(n)]
        self._w = [[0.0] * self._len_w for _ in range(n)]
        self._pending: list[float] | None = None
        self._started = False
        self._ctrl_theta = list(self._theta0)
        self._est_seen: list[float] | None = self.rls.theta if self.rls is not None else None
        self._theta_cur = list(self._theta0)
        self._theta_lag = [list(self._theta0) for _ in range(self.d_c)]
        self.v = 0.0
        self.u = [0.0] * n
        self.mr_error = 0.0
        self.prediction_error = 0.0
        self.saturated = False
        self.unstable_zero = False
        self.unstable_zero_events = 0
        self.nonfinite_inputs = 0
        self.periods = 0
        self._fd_src = None
        self._update_controller(list(self._theta0))

    def _update_controller(self, theta: list[float]) -> None:
        """L, D̂ (eq. 44), L B*, G_j and B̂_jN from the parameters the law uses."""
        nd = self.nd
        a = theta[:nd]
        b_n = self._split_b(theta)
        d = self.delay_periods
        a_st = self._a_star_pad
        if d == 1:  # L = 1, D = z (A* - Â): d_k = a*_{k+1} - â_{k+1}
            ell = [1.0]
            dd = [x - y for x, y in zip(a_st[1:], a + self._zeros_d, strict=False)]
        else:
            # power-series division A*/Â: l_0 = 1, l_k = a*_k - sum_j â_j l_{k-j}
            size = d + self._len_d
            rem = list(a_st)
            ell = [0.0] * d
            for k in range(d):
                lk = rem[k]
                ell[k] = lk
                if lk != 0.0:
                    for j in range(min(nd, size - k - 1)):
                        rem[k + 1 + j] -= lk * a[j]
            dd = rem[d:size]
            self._lb = _poly_mul(ell, self.b_star)
            self._lb_tail = self._lb[1:]
        self._L = ell
        self._D = dd
        self._bn = b_n
        self._g = self._compensators(b_n)
        self._design_stale = False

    def _sync_design(self) -> None:
        """Bring L, D̂, G_j, B̂_jN up to date after fast steps (they follow ``_ctrl_theta``)."""
        if self._design_stale:
            self._update_controller(self._ctrl_theta)

    def _split_b(self, theta: list[float]) -> list[list[float]]:
        """B̂_1N..B̂_nN from θ (the same list n times with ``shared_b_n``)."""
        nd = self.nd
        m1 = self.m + 1
        if self.shared_b_n:
            return [theta[nd : nd + m1]] * self.n
        return [theta[nd + j * m1 : nd + (j + 1) * m1] for j in range(self.n)]

    def _guard(self, theta: list[float]) -> bool:
        """True if the B̂_jN of θ are safe to cancel (zeros inside zero_radius_max, b_j0 != 0)."""
        nd = self.nd
        m1 = self.m + 1
        if m1 == 1:
            bs = theta[nd:]
            return 0.0 not in bs and math.isfinite(sum(bs))
        for bn in self._split_b(theta):
            if bn[0] == 0.0 or not math.isfinite(bn[0]):
                return False
            if m1 > 1 and max_zero_radius(bn) >= self.zero_radius_max:
                return False
        return True

    # ------------------------------------------------------------------ one period
    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        """One period: estimate (38)-(41), redesign (44), then (43) and (42).

        Parameters
        ----------
        y : float
            y(i), output units.
        y_m_ahead : float
            y_m(i + d), output units.

        Returns
        -------
        ndarray, shape (n,)
            u_1(i)..u_n(i), limited to ``input_limit``.
        """
        return np.array(self.step_list(y, y_m_ahead))

    def step_list(self, y: float, y_m_ahead: float) -> list[float]:
        """:meth:`step` returning a list of floats (no numpy conversion; do not mutate it).

        Runs the generated straight-line step when this law's structure has one (see
        :func:`_fast_step`), otherwise the generic code; both give identical floats.
        """
        fast = self._fast
        if fast is not None:
            return fast(self, y, y_m_ahead)
        return self._step_generic(y, y_m_ahead)

    def _step_generic(self, y: float, y_m_ahead: float) -> list[float]:
        """The reference implementation of :meth:`step_list` (any structure)."""
        if self._design_stale:
            self._update_controller(self._ctrl_theta)
        n = self.n
        nd = self.nd
        m1 = self.m + 1
        d = self.delay_periods
        y = float(y)  # numpy scalars would make every later operation several times slower
        y_m_ahead = float(y_m_ahead)
        if not (math.isfinite(y) and math.isfinite(y_m_ahead)):
            return self._nonfinite_input()
        # 1. commit the inputs applied in the previous period and filter them by B_jL
        pend = self._pending
        if pend is not None:
            for j in range(n):
                uh = self._u[j]
                uh.insert(0, pend[j])
                uh.pop()
                wh = self._w[j]
                wh.insert(0, sum(map(mul, self._bl_norm[j], uh)))
                wh.pop()
        # 2. regressor ξ(i-1) (eq. 37 with -y) and prediction error
        yh = self._y
        xi = [-x for x in yh[:nd]]
        if self.shared_b_n:  # one B_N for all j: the regressor sums the filtered inputs
            for k in range(d - 1, d - 1 + m1):
                xi.append(sum(wh[k] for wh in self._w))
        else:
            for wh in self._w:
                xi += wh[d - 1 : d - 1 + m1]
        rls = self.rls
        redesign = False
        if rls is not None:
            if self._started:
                self.prediction_error = rls.update(y, xi)
            est = rls.theta
            if est is not self._est_seen:  # a new estimate (none inside the dead zone)
                self._est_seen = est
                self._theta_cur = list(map(mul, est, self._from_est))
                redesign = True
            theta = self._theta_cur
        else:
            theta = self._theta0
            xi_raw = [x * c for x, c in zip(xi, self._to_est, strict=True)]
            self.prediction_error = y - sum(map(mul, theta, xi_raw))
        self._started = True
        yh.insert(0, y)
        yh.pop()
        ymh = self._ym
        ymh.insert(0, y_m_ahead)
        ymh.pop()
        self.mr_error = y - ymh[d]
        # 3. controller parameters: lag by d_c, guard the cancelled zeros, re-solve (44)
        if rls is not None and (redesign or self.d_c > 0):
            if self.d_c > 0:
                lag = self._theta_lag
                lag.insert(0, theta)
                theta_c = lag.pop()
            else:
                theta_c = theta
            ok = self._guard(theta_c)
            self.unstable_zero = not ok
            if not ok:
                self.unstable_zero_events += 1
            if ok or self.on_unstable_zero == "flag":
                self._ctrl_theta = theta_c
                self._update_controller(theta_c)
        # 4. model reference law (43): L B* v(i) = A* y_m(i+d) - D̂ y(i)
        vh = self._v
        acc = sum(map(mul, self.a_star, ymh)) - sum(map(mul, self._D, yh))
        if self._lb_tail:
            acc -= sum(map(mul, self._lb_tail, vh))
        v = acc / self._lb[0]
        vh.insert(0, v)
        vh.pop()
        self.v = v
        # 5. feedforward zero assignment (42): B̂_jN u_j(i) = G_j v(i)
        lim = self.input_limit
        u = [0.0] * n
        sat = False
        for j in range(n):
            s = sum(map(mul, self._g[j], vh))
            bn = self._bn[j]
            if m1 > 1:
                s -= sum(map(mul, bn[1:], self._u[j]))
            uj = s / bn[0]
            if uj > lim:
                uj = lim
                sat = True
            elif uj < -lim:
                uj = -lim
                sat = True
            elif uj != uj:  # NaN from a degenerate estimate: apply nothing
                uj = 0.0
                sat = True
            u[j] = uj
        self.saturated = sat
        self.u = u
        self._pending = u
        self.periods += 1
        return u

    def _nonfinite_input(self) -> list[float]:
        """A NaN/inf measurement or reference: zero input, histories untouched, estimator frozen.

        With ``on_nonfinite="raise"`` raises :class:`hil.errors.EstimatorError` instead so the
        loop turns the torque off.
        """
        self.nonfinite_inputs += 1
        if self.rls is not None:
            self.rls.frozen = True
            if self.rls.on_nonfinite == "raise":
                raise EstimatorError("non-finite measurement or reference given to the law")
        elif self._raise_nonfinite:
            raise EstimatorError("non-finite measurement or reference given to the law")
        u = [0.0] * self.n
        self.u = u
        self._pending = u
        self.saturated = True
        return list(u)

    def record_applied(self, u_applied: Sequence[float] | FloatArray) -> None:
        """Replace the inputs last returned by :meth:`step` with what the plant really got.

        Call it before the next :meth:`step` (the inputs of period i enter the regressor and
        the B̂_jN recursion at the start of period i + 1), e.g. with the drive's clamped
        values or, after a missed setpoint, the held last sub-period value.
        """
        if len(u_applied) != self.n:
            raise ConfigError(f"record_applied: need {self.n} values, got {len(u_applied)}")
        vals = list(map(float, u_applied))
        self._pending = vals
        self.u = vals

    # ------------------------------------------------------------------ observation
    @property
    def theta(self) -> list[float]:
        """Current estimate θ̂ in the units of eq. (36) (a copy)."""
        if self.rls is None:
            return list(self._theta0)
        return list(map(mul, self.rls.theta, self._from_est))

    @property
    def estimate_scale(self) -> list[float]:
        """Factors from the estimator's coordinates to eq. (36): θ = rls.theta ⊙ scale, a copy.

        ``rls.theta`` is replaced (never mutated) on every update, so a recorder may keep a
        reference per period and scale after the run (what :func:`hil.sim.simulate` does).
        """
        return list(self._from_est)

    @property
    def controller_theta(self) -> list[float]:
        """The parameters the control law is currently designed from (eq. 36 units), a copy.

        Differs from :attr:`theta` while the zero guard holds a safe design, or with d_c > 0.
        """
        return list(self._ctrl_theta)

    @property
    def compensators(self) -> list[list[float]]:
        """The G_j in use (ascending powers of z^-1), a copy."""
        self._sync_design()
        return [list(g) for g in self._g]

    @property
    def diophantine(self) -> tuple[list[float], list[float]]:
        """(L, D̂) in use (eq. 44), copies."""
        self._sync_design()
        return list(self._L), list(self._D)

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """theta, trace_p, v, u, mr_error (y - y_m), prediction_error, flags.

        Vectors are new arrays; the scalars are Python floats (the law only ever stores
        floats in them).
        """
        rls = self.rls
        if rls is None:
            theta = np.array(self._theta0)
            trace_p = 0.0
            frozen = 0.0
        else:
            theta = np.array(list(map(mul, rls.theta, self._from_est)))
            trace_p = rls.trace_p
            frozen = 1.0 if rls.frozen else 0.0
        return {
            "theta": theta,
            "trace_p": trace_p,
            "v": self.v,
            "u": np.array(self.u),
            "mr_error": self.mr_error,
            "prediction_error": self.prediction_error,
            "frozen": frozen,
            "saturated": 1.0 if self.saturated else 0.0,
            "unstable_zero": 1.0 if self.unstable_zero else 0.0,
        }
