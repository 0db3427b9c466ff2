"""The batch as compiled per-case loops (numba): the MRACS and the PID, on the DD motor or a
coefficient (LTI) plant.

Every case runs the scalar ``hil sim`` code as straight compiled loops: the motor's
sub-intervals with their friction branches (:func:`_motor`) or the coefficient plant's period
map (:func:`_lti`, through the same BLAS product as the scalar plant), the law (the MRACS: the fused
RLS, the load terms and their sliding gate, the design (44)/(33), the law (42)/(43); or the
PID position law), the Controller's clamp and mN·m rounding (:func:`_clamp`), the metrics,
the error at rest after moves and the divergence checks. The operations and their order are
those of the scalar code, written out (``0.0 + c0·v0 + c1·v1`` where Python sums a map,
``a0·x0 + a1·x1`` where the generated code adds products); numba compiles without
fast-math, so LLVM neither reassociates nor contracts ``a·b + c`` into a fused multiply-add:
each case equals its scalar run bit for bit (tests/test_batch.py). Float division by zero
follows numpy's rule here (``error_model="numpy"``); a case that reaches one (Python raises)
is flagged and rerun by the scalar simulator, as are NaN torques.

Noise draws (the encoder's, or the output noise of the direct model) come from numpy's
generator with each case's seed, drawn before the loop exactly as the scalar plant draws
them (:func:`noise_table`); ``HIL_BATCH_JIT=0`` switches the compiled kernel off. Compiled
once per process (cached on disk by numba next to this file when it can write there).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT

__all__ = [
    "available", "noise_table", "prepare_common", "prepare_mracs", "prepare_pid", "run_mracs",
    "run_pid",
]

njit: Any
try:  # a dependency; its absence (an odd install) leaves every case to the scalar simulator
    from numba import njit
except ImportError:  # pragma: no cover - exercised where numba is absent
    njit = None


def available() -> bool:
    """True if the compiled kernel can run (numba importable, not disabled)."""
    return njit is not None and os.environ.get("HIL_BATCH_JIT", "1") != "0"


def _jit(fn: Callable[..., Any], inline: str = "never") -> Any:
    """``fn`` compiled lazily (on its first call) without fast-math, numpy's division rule;
    cached on disk where numba can write (else compiled in memory). Plain ``fn`` without
    numba (then never called: :func:`available` is False)."""
    if njit is None:  # pragma: no cover - exercised where numba is absent
        return fn
    try:
        return njit(cache=True, error_model="numpy", inline=inline)(fn)
    except Exception:  # no writable cache next to the module: compile in memory
        return njit(cache=False, error_model="numpy", inline=inline)(fn)


def _piece(fn: Callable[..., Any]) -> Any:
    """A piece of both kernels, inlined into them by numba (a call per period would cost
    more than the piece: reference counting of every array argument)."""
    return _jit(fn, inline="always")


# --------------------------------------------------------------------------- shared pieces
@_piece
def _measure(th: float, counts: bool, cpr: float, noisy: int, noise: Any, k: int,
             i: int) -> float:
    """y(i): the encoder's whole counts in rad, or the output; ``noisy`` 1: the encoder's
    noise draw (counts) added before the conversion, 2: output noise added to y."""
    if counts:
        c = math.floor(th * cpr)
        if noisy == 1:
            c = c + noise[k, i]
        y = c * RAD_PER_COUNT
    else:
        y = th
    if noisy == 2:
        y = y + noise[k, i]
    return y


@_piece
def _clamp(u: Any, ul: Any, w: Any, n: int, wire: bool, lm: float) -> int:
    """hil.realtime.controller.Controller._output: ``ul`` = u limited to ±lm and (wire) rounded to
    mN·m; returns 1 (clamped) + 2 (an entry changed: the law is told)."""
    hi = u[0]
    lo = u[0]
    for j in range(1, n):
        hi = max(hi, u[j])
        lo = min(lo, u[j])
    changed = False
    was_clamped = False
    if wire or hi > lm or lo < -lm:
        for j in range(n):
            wv = u[j]
            if wv > lm:
                wv = lm
                was_clamped = True
            elif wv < -lm:
                wv = -lm
                was_clamped = True
            if wire and wv - wv == 0.0:
                xm = wv * 1000.0
                if xm >= 0.0:
                    iv = 32767.0 if xm >= 32767.5 else math.floor(xm + 0.5)
                else:
                    iv = -32768.0 if xm <= -32768.5 else -math.floor(-xm + 0.5)
                wv = iv * 0.001 + 0.0
            w[j] = wv
            if wv != u[j]:
                changed = True
    for j in range(n):
        # unchanged entries keep the law's own value (its sign of zero, too)
        ul[j] = w[j] if changed and w[j] != u[j] else u[j]
    return (1 if was_clamped else 0) + (2 if changed else 0)


@_piece
def _metrics(s_e2: float, max_e: float, max_u: float, s_du2: float, e: float, ul: Any,
             n: int) -> tuple[float, float, float, float]:
    """hil.realtime.controller's metrics of one period in the window: Σe², max|e|, max|u|, Σdu²."""
    s_e2 = s_e2 + e * e
    if abs(e) > max_e:
        max_e = abs(e)
    for j in range(n):
        if ul[j] > max_u:
            max_u = ul[j]
        if -ul[j] > max_u:
            max_u = -ul[j]
    if n == 2:
        du = ul[0] - ul[1]
        s_du2 = s_du2 + du * du
    elif n > 2:
        a_ = 0.0
        for j in range(n - 1):
            du = ul[j] - ul[j + 1]
            a_ = a_ + du * du
        s_du2 = s_du2 + a_
    return s_e2, max_e, max_u, s_du2


@_piece
def _in_rest(t: float, start: float, settle: float, cycle: float) -> bool:
    """hil.offline.servo_metrics.in_rest for one case."""
    phase = t - start
    local = phase - math.floor(phase / cycle) * cycle if cycle < math.inf else phase
    return phase >= 0.0 and local >= settle


@_piece
def _u_big(ul: Any, n: int, max_u: float) -> float:
    """hil.offline.sim's divergence test of the input: -1 if within ``max_u``, else max |u_j|."""
    big = 0.0
    for j in range(n):
        big = big + abs(ul[j])
    if big <= max_u:
        return -1.0
    big = -1.0
    for j in range(n):
        a_ = abs(ul[j]) if ul[j] == ul[j] else math.inf
        if a_ > big:
            big = a_
    return -1.0 if big <= max_u else big


@_piece
def _to_plant(ul: Any, w: Any, queue: Any, transport: int, n: int, wire: bool,
              dl: float) -> None:
    """The inputs the motor gets this period (transport delay, the drive's clamp) into w."""
    if transport:
        for j in range(n):
            w[j] = queue[0, j]
        for m in range(transport - 1):
            for j in range(n):
                queue[m, j] = queue[m + 1, j]
        for j in range(n):
            queue[transport - 1, j] = ul[j]
    else:
        for j in range(n):
            w[j] = ul[j]
    if wire and dl < math.inf:
        hi = w[0]
        lo = w[0]
        for j in range(1, n):
            hi = max(hi, w[j])
            lo = min(lo, w[j])
        if hi > dl or lo < -dl:
            for j in range(n):
                w[j] = min(max(w[j], -dl), dl)


@_piece
def _motor(w: Any, n: int, th: float, om: float, tm: float, load: float, inv_j: float,
           sub_index: int, c: Any, c_step: Any, step_sub: int, inv_j1: float, fr: bool,
           lg: bool, cou: float, sti: float, limit: float,
           sub_s: float) -> tuple[float, float, float, float, int, bool]:
    """firmware_sim.motor.MotorPlant.advance over the n sub-periods from θ, ω, τ_m (load
    torque, 1/J, the sub-interval index; c its coefficients, replaced by c_step at the load
    step); returns the new θ, ω, τ_m, 1/J, index, and True where the scalar plant raises (a
    NaN torque)."""
    unsafe = False
    for j in range(n):
        if sub_index == step_sub:
            for m in range(10):
                c[m] = c_step[m]
            inv_j = inv_j1
        ut = w[j]
        if ut > limit:
            ut = limit
        elif ut < -limit:
            ut = -limit
        elif ut != ut:
            unsafe = True
            break
        drive = (tm if lg else ut) + load
        stuck = False
        if not fr:
            f = load
        elif om > 0.0:
            f = load - cou
        elif om < 0.0:
            f = load + cou
        elif drive > sti:
            f = load - cou
        elif drive < -sti:
            f = load + cou
        else:
            stuck = True
            f = 0.0
        if stuck:
            tm = c[4] * tm + c[7] * ut if lg else ut
            sub_index += 1
            continue
        th1 = th + c[0] * om + c[1] * tm + c[5] * ut + c[8] * f
        om1 = c[2] * om + c[3] * tm + c[6] * ut + c[9] * f
        tm = c[4] * tm + c[7] * ut if lg else ut
        if fr and (om1 <= 0.0 < om or om1 >= 0.0 > om):
            t_cross = sub_s * om / (om - om1)
            drive_end = (tm if lg else ut) + load
            if -sti <= drive_end <= sti:
                th1 = th + 0.5 * om * t_cross
                om1 = 0.0
            else:
                rest = sub_s - t_cross
                sgn = 1.0 if om > 0.0 else -1.0
                om1 = om1 + sgn * 2.0 * cou * rest * inv_j
                th1 = th1 + sgn * cou * rest * rest * inv_j
                if sgn * om1 > 0.0:
                    om1 = 0.0
        th = th1
        om = om1
        sub_index += 1
    return th, om, tm, inv_j, sub_index, unsafe


@_piece
def _lti(w: Any, n: int, off: float, hist: Any, z: Any, big: Any, order: int,
         dead_sub: int) -> float:
    """firmware_sim.plant.LtiPlant.advance (no hook) behind hil.build.plant's scheduled torque
    offset ``off``: the delayed sub-interval inputs, then x <- big [x, window] through the
    same BLAS product (np.dot) as the scalar plant; returns y."""
    for j in range(n):
        hist[dead_sub + 1 + j] = w[j] + off if off != 0.0 else w[j]
    for m in range(n + 1):
        z[order + m] = hist[m]
    for m in range(dead_sub + 1):
        hist[m] = hist[m + n]
    x = np.dot(big, z)
    for m in range(order):
        z[m] = x[m]
    return x[0]


@_piece
def _zero_radius(b: Any) -> float:
    """hil.design.poly.max_zero_radius for degree <= 2 (batch_support admits m <= 2)."""
    deg = b.shape[0] - 1
    while deg > 0 and b[deg] == 0.0:
        deg -= 1
    if deg == 0:
        return 0.0
    b0 = b[0]
    if b0 == 0.0 or b0 - b0 != 0.0:
        return math.inf
    if deg == 1:
        return abs(b[1] / b0)
    disc = b[1] * b[1] - 4.0 * b0 * b[2]
    if disc >= 0.0:
        sq = math.sqrt(disc)
        return max(abs((-b[1] + sq) / (2 * b0)), abs((-b[1] - sq) / (2 * b0)))
    return math.sqrt(abs(b[2] / b0))


@_piece
def _smooth_sign(v: float, width: float) -> float:
    """hil.adaptive.friction.smooth_sign."""
    if width <= 0.0:
        return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    s = v / width
    return 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)


# --------------------------------------------------------------------------- the MRACS
def _kernel_mracs(
    num: Any, start: Any, end: Any, max_y: Any, div_lim: Any, max_u: Any, ref: Any,
    ref_idx: Any,
    c_init: Any, c_step: Any, step_sub: Any, inv_j0: Any, inv_j1: Any, friction: Any,
    lag: Any, coulomb: Any, stiction: Any, limit: float, sub_s: float, cpr: float,
    counts: bool, wire: bool, transport: int, drive_lim: Any, lim: Any, torque_i: Any,
    torque_v: Any, n: int, noisy: int, noise: Any, rest_on: Any, rest_start: Any,
    rest_settle: Any, rest_cycle: Any, period: float, lti: bool, big: Any, order: int,
    dead_sub: int,
    nd: int, d: int, adaptive: bool, bl: Any, fe: Any, to_est: Any,
    a_star: Any, a_pad: Any, b_star: Any, lb_fixed: Any, g0: Any, glen: Any, omega: bool,
    rx: Any, rinvp: Any, rg0: Any, rnum: Any, g0_pad: Any, rq_pad: Any, len_u: int,
    len_w: int, len_y: int, len_ym: int, len_v: int, len_d: int, len_g: int,
    theta0: Any, p0: Any, trace0: Any, lam1: Any, lam2: Any, dz: Any, tmin: Any, tmax: Any,
    reset_band: bool, input_limit: float, flag: bool, shared: bool, load_kind: Any,
    fvel: float, slide_step: float, coul_idx: int, wts: Any, kappa: float, m1: int,
    zrm: float,
    o_sum_e2: Any, o_max_e: Any, o_max_u: Any, o_sum_du2: Any, o_clamped: Any,
    o_periods: Any, o_status: Any, o_div: Any, o_rest: Any, o_theta: Any,
) -> None:
    n_b = 1 if shared else n  # estimated B_N polynomials, m + 1 entries each
    n_load = load_kind.shape[0]
    n_base = nd + n_b * m1
    size = n_base + n_load
    n_rx = rx.shape[0]
    len_lb = lb_fixed.shape[0] if d == 1 else d + b_star.shape[0] - 1
    len_phi = bl.shape[1]
    width = ref.shape[1]
    for k in range(num.shape[0]):
        # ---------------------------------------------------------------- state
        U = np.zeros((n, len_u))
        W = np.zeros((n, len_w))
        Y = np.zeros(len_y)
        YM = np.zeros(len_ym)
        V = np.zeros(len_v)
        PHI = np.zeros((n_load, len_phi))  # φ_k(i-1), φ_k(i-2), ...
        REG = np.zeros((n_load, d))  # Σ_j (B_jL/s) φ_k, (i-1) .. (i-d)
        phi = np.zeros(n_load)  # φ(i), entered at the next period
        pend = np.zeros(n)
        has_pend = False
        started = False
        theta = np.empty(size)
        for j in range(size):
            theta[j] = theta0[j, k] * to_est[j]
        P = p0[:, :, k].copy()
        Pn = np.empty((size, size))
        frozen = False
        theta_cur = theta0[:, k].copy()
        ctrl = theta0[:, k].copy()
        D = np.zeros(len_d)
        LB = np.zeros(len_lb)
        G = np.zeros((n, len_g))
        BN = np.zeros((n, m1))  # B̂_jN in use
        tau = np.zeros((n_rx, n))
        bat = np.zeros(n)
        rem = np.zeros(d + len_d)
        ell = np.zeros(d)
        x = np.zeros(size)
        q = np.zeros(size)
        tn = np.zeros(size)
        cq = np.zeros(size)
        u = np.zeros(n)
        ul = np.zeros(n)
        w = np.zeros(n)
        queue = np.zeros((max(transport, 1), n))
        gbad = False
        redesign = True
        unsafe = False
        th = 0.0  # the plant: θ (or the coefficient plant's y), ω, τ_m, load torque
        om = 0.0
        tm = 0.0
        load = 0.0
        inv_j = inv_j0[k]
        sub_index = 0
        hist = np.zeros(dead_sub + 1 + n)  # the coefficient plant's delayed inputs
        z = np.zeros(order + n + 1)  # its state and this period's input window
        bk = big[k]  # its period map
        c = c_init[:, k].copy()
        cs = c_step[:, k].copy()
        s_e2 = max_e = max_u_ = s_du2 = 0.0  # the metrics (hil.realtime.controller)
        rest_max = -1.0
        clamped = 0
        periods = num[k]
        status = 0
        div = 0.0
        ri = ref_idx[k]
        for i in range(num[k]):
            # ------------------------------------------------------------ y(i)
            y = _measure(th, counts, cpr, noisy, noise, k, i)
            if not (-max_y[k] <= y <= max_y[k]):
                status = 1
                div = abs(y)
                periods = i
                break
            if not abs(y - ref[ri, i]) <= div_lim[k]:  # hil.offline.sim: the loop's limit
                status = 4
                div = y - ref[ri, i]
                periods = i
                break
            ia = i + d
            if ia > width - 1:
                ia = width - 1
            ym_a = ref[ri, ia] + 0.0
            r_now = ref[ri, i] + 0.0
            # ------------------------------------------------------------ the law
            moved = False
            if has_pend:  # commit the inputs applied last period (the law reads them, m > 0)
                for j in range(n):
                    for m in range(len_u - 1, 0, -1):
                        U[j, m] = U[j, m - 1]
                    U[j, 0] = pend[j]
                    wn = 0.0
                    for m in range(min(len_u, bl.shape[1])):
                        wn = wn + bl[j, m] * U[j, m]
                    for m in range(len_w - 1, 0, -1):
                        W[j, m] = W[j, m - 1]
                    W[j, 0] = wn
                # LoadTerms.commit: φ of the period just applied, filtered by every B_jL/s
                for kk in range(n_load):
                    for m in range(len_phi - 1, 0, -1):
                        PHI[kk, m] = PHI[kk, m - 1]
                    PHI[kk, 0] = phi[kk]
                    filt = 0.0
                    for j in range(n):
                        inner = 0.0
                        for m in range(len_phi):
                            inner = inner + bl[j, m] * PHI[kk, m]
                        filt = filt + inner
                    for m in range(d - 1, 0, -1):
                        REG[kk, m] = REG[kk, m - 1]
                    REG[kk, 0] = filt
            if adaptive and started:
                # LoadTerms.sliding (y(i-1), y(i-2) are Y[0], Y[1] before this period's y)
                sliding = True
                if coul_idx >= 0 and not (
                    abs(y - Y[0]) >= slide_step and abs(Y[0] - Y[1]) >= slide_step
                ):
                    sliding = REG[coul_idx, d - 1] == 0.0
                for j in range(nd):
                    x[j] = -Y[j]
                for kk in range(m1):
                    if shared:  # one B_N: the regressor sums the filtered inputs
                        sw = 0.0
                        for j in range(n):
                            sw = sw + W[j, d - 1 + kk]
                        x[nd + kk] = sw
                    else:
                        for j in range(n):
                            x[nd + j * m1 + kk] = W[j, d - 1 + kk]
                for kk in range(n_load):
                    x[n_base + kk] = REG[kk, d - 1]
                if sliding:
                    for r in range(size):
                        acc = P[r, 0] * x[0]
                        for cc in range(1, size):
                            acc = acc + P[r, cc] * x[cc]
                        q[r] = acc
                    yhat = theta[0] * x[0]
                    xpx = x[0] * q[0]
                    for j in range(1, size):
                        yhat = yhat + theta[j] * x[j]
                        xpx = xpx + x[j] * q[j]
                    eps = y - yhat
                    if not frozen:
                        if eps - eps != 0.0 or xpx - xpx != 0.0:
                            frozen = True
                        else:
                            in_dz = abs(eps) <= dz[k]
                            ok = True
                            if not in_dz:
                                den = 1.0 + xpx
                                if den == 0.0:
                                    unsafe = True
                                    break
                                g = eps / den
                                s = 0.0
                                for j in range(size):
                                    tn[j] = theta[j] + q[j] * g
                                    s = tn[j] if j == 0 else s + tn[j]
                                if s - s != 0.0:
                                    frozen = True
                                    ok = False
                            if ok:
                                p_moves = lam2[k] != 0.0 or lam1[k] != 1.0
                                if p_moves:
                                    den_c = lam1[k] + lam2[k] * xpx
                                    if den_c == 0.0:
                                        unsafe = True
                                        break
                                    cf = lam2[k] / den_c
                                    inv = 1.0 / lam1[k]
                                    for r in range(size):
                                        cq[r] = cf * q[r]
                                    for r in range(size):
                                        for cc in range(size):
                                            v_ = P[r, cc] - cq[r] * q[cc]
                                            Pn[r, cc] = v_ if inv == 1.0 else v_ * inv
                                    tr = Pn[0, 0]
                                    for r in range(1, size):
                                        tr = tr + Pn[r, r]
                                    if tr - tr != 0.0:
                                        frozen = True
                                        ok = False
                                    elif tr > tmax[k] or tr < tmin[k]:
                                        if reset_band or tr <= 0.0:
                                            for r in range(size):
                                                for cc in range(size):
                                                    Pn[r, cc] = p0[r, cc, k]
                                            tr = trace0[k]
                                        else:
                                            edge = tmax[k] if tr > tmax[k] else tmin[k]
                                            scale = edge / tr
                                            for r in range(size):
                                                for cc in range(size):
                                                    Pn[r, cc] = Pn[r, cc] * scale
                                            tr = edge
                                    if ok:
                                        for r in range(size):
                                            for cc in range(size):
                                                P[r, cc] = Pn[r, cc]
                                if ok and not in_dz:
                                    for j in range(size):
                                        theta[j] = tn[j]
                                    moved = True
            if moved:  # NDelayMracs._guard
                bsum = 0.0
                good = True
                for j in range(size):
                    theta_cur[j] = theta[j] * fe[j]
                if m1 == 1:
                    for j in range(nd, n_base):
                        bsum = bsum + theta_cur[j]
                        if theta_cur[j] == 0.0:
                            good = False
                    if bsum - bsum != 0.0:
                        good = False
                else:
                    for j in range(n_b):
                        b0 = theta_cur[nd + j * m1]
                        if b0 == 0.0 or b0 - b0 != 0.0:
                            good = False
                        elif _zero_radius(theta_cur[nd + j * m1: nd + (j + 1) * m1]) >= zrm:
                            good = False
                if good or flag:
                    for j in range(size):
                        ctrl[j] = theta_cur[j]
                    redesign = True
            started = True
            for m in range(len_y - 1, 0, -1):
                Y[m] = Y[m - 1]
            Y[0] = y
            for m in range(len_ym - 1, 0, -1):
                YM[m] = YM[m - 1]
            YM[0] = ym_a
            if redesign:
                redesign = False
                for j in range(n):
                    for kk in range(m1):
                        BN[j, kk] = ctrl[nd + kk] if shared else ctrl[nd + j * m1 + kk]
                if d == 1:
                    for m in range(len_d):
                        D[m] = a_pad[m + 1] - (ctrl[m] if m < nd else 0.0)
                    for m in range(len_lb):
                        LB[m] = lb_fixed[m]
                else:
                    for m in range(d + len_d):
                        rem[m] = a_pad[m]
                    for m in range(d):
                        lk = rem[m]
                        ell[m] = lk
                        if lk != 0.0:
                            for j in range(min(nd, d + len_d - m - 1)):
                                rem[m + 1 + j] = rem[m + 1 + j] - lk * ctrl[j]
                    for m in range(len_d):
                        D[m] = rem[d + m]
                    for m in range(len_lb):
                        LB[m] = 0.0
                    for m in range(d):
                        for k2 in range(b_star.shape[0]):
                            LB[m + k2] = LB[m + k2] + ell[m] * b_star[k2]
                gbad = False
                if omega:
                    for kk in range(n_rx):
                        den = 0.0
                        for j in range(n):  # B̂_jN(x): a sum at x = 1, else Horner
                            if rx[kk] == 1.0:
                                b_ = 0.0
                                for mm in range(m1):
                                    b_ = b_ + BN[j, mm]
                            else:
                                b_ = 0.0
                                for mm in range(m1 - 1, -1, -1):
                                    b_ = b_ * rx[kk] + BN[j, mm]
                            bat[j] = b_
                            den = den + bat[j] * rinvp[kk, j]
                        if den == 0.0 or den - den != 0.0:
                            gbad = True
                            break
                        cc_ = rnum[kk] / den
                        for j in range(n):
                            tau[kk, j] = (cc_ * bat[j] - rg0[kk, j]) * rinvp[kk, j]
                    if not gbad:
                        for j in range(n):
                            for m in range(len_g):
                                e_ = g0_pad[j, m]
                                for kk in range(n_rx):
                                    e_ = e_ + rq_pad[j, kk, m] * tau[kk, j]
                                G[j, m] = e_
            acc = 0.0
            for m in range(min(a_star.shape[0], len_ym)):
                acc = acc + a_star[m] * YM[m]
            acc2 = 0.0
            for m in range(min(len_d, len_y)):
                acc2 = acc2 + D[m] * Y[m]
            acc = acc - acc2
            if len_lb > 1:
                acc3 = 0.0
                for m in range(min(len_lb - 1, len_v)):
                    acc3 = acc3 + LB[m + 1] * V[m]
                acc = acc - acc3
            v = acc / LB[0]
            for m in range(len_v - 1, 0, -1):
                V[m] = V[m - 1]
            V[0] = v
            # LoadTerms.torque: the cancelling torque from the current estimate and φ(i)
            comp = 0.0
            if n_load:
                v_ref = (YM[0] - YM[1]) / period
                for kk in range(n_load):
                    lk_ = load_kind[kk]
                    phi[kk] = 1.0 if lk_ == 0 else (
                        _smooth_sign(v_ref, fvel) if lk_ == 1 else v_ref)
                if shared:
                    beta = theta_cur[nd]
                else:
                    beta = 0.0
                    for j in range(n):
                        beta = beta + theta_cur[nd + j] * wts[j]
                    beta = beta / kappa
                if beta != 0.0 and beta - beta == 0.0:
                    sc = 0.0
                    for kk in range(n_load):
                        sc = sc + theta_cur[n_base + kk] * phi[kk]
                    comp = -sc / beta
            for j in range(n):
                s = 0.0
                if omega and not gbad:
                    for m in range(len_g):
                        s = s + G[j, m] * V[m]
                else:
                    for m in range(glen[j]):
                        s = s + g0[j, m] * V[m]
                if m1 > 1:
                    s2 = 0.0
                    for mm in range(min(m1 - 1, len_u)):
                        s2 = s2 + BN[j, mm + 1] * U[j, mm]
                    s = s - s2
                if BN[j, 0] == 0.0:
                    unsafe = True
                uj = s / BN[j, 0] + comp if n_load else s / BN[j, 0]
                if uj > input_limit:
                    uj = input_limit
                elif uj < -input_limit:
                    uj = -input_limit
                elif uj != uj:
                    uj = 0.0
                u[j] = uj
            if unsafe:
                break
            # ------------------------------------------------------------ the Controller
            if _clamp(u, ul, w, n, wire, lim[k]) & 1:
                clamped += 1
            for j in range(n):
                pend[j] = ul[j]
            has_pend = True
            # ------------------------------------------------------------ metrics
            if start[k] <= i < end[k]:
                e = y - r_now
                s_e2, max_e, max_u_, s_du2 = _metrics(s_e2, max_e, max_u_, s_du2, e, ul, n)
                if rest_on[k] and abs(e) > rest_max and _in_rest(
                    i * period, rest_start[k], rest_settle[k], rest_cycle[k]
                ):
                    rest_max = abs(e)
            u_over = _u_big(ul, n, max_u[k])
            if u_over >= 0.0:
                status = 2
                div = u_over
                periods = i + 1
                break
            # ------------------------------------------------------------ the plant
            _to_plant(ul, w, queue, transport, n, wire, drive_lim[k])
            if i == torque_i[k]:
                load = torque_v[k]
            if lti:
                th = _lti(w, n, load, hist, z, bk, order, dead_sub)
            else:
                th, om, tm, inv_j, sub_index, unsafe = _motor(
                    w, n, th, om, tm, load, inv_j, sub_index, c, cs, step_sub[k], inv_j1[k],
                    friction[k], lag[k], coulomb[k], stiction[k], limit, sub_s)
                if unsafe:
                    break
        if unsafe:
            status = 3
        o_sum_e2[k], o_max_e[k], o_max_u[k], o_sum_du2[k] = s_e2, max_e, max_u_, s_du2
        o_clamped[k] = clamped
        o_periods[k] = periods
        o_status[k] = status
        o_div[k] = div
        o_rest[k] = rest_max
        for j in range(size):
            o_theta[j, k] = theta[j] * fe[j] if adaptive else theta0[j, k]


# --------------------------------------------------------------------------- the PID
def _kernel_pid(
    num: Any, start: Any, end: Any, max_y: Any, div_lim: Any, max_u: Any, ref: Any,
    ref_idx: Any,
    c_init: Any, c_step: Any, step_sub: Any, inv_j0: Any, inv_j1: Any, friction: Any,
    lag: Any, coulomb: Any, stiction: Any, limit: float, sub_s: float, cpr: float,
    counts: bool, wire: bool, transport: int, drive_lim: Any, lim: Any, torque_i: Any,
    torque_v: Any, n: int, noisy: int, noise: Any, rest_on: Any, rest_start: Any,
    rest_settle: Any, rest_cycle: Any, period: float, lti: bool, big: Any, order: int,
    dead_sub: int,
    d: int, vff: bool, anti_windup: int, ahead: bool, limited: bool, kp: Any, kd: Any,
    ki: Any, pid_lim: Any, tt: Any, alpha: Any, j_ff: Any, b_ff: Any, f_ff: Any,
    eps_ff: Any, has_ff: Any,
    o_sum_e2: Any, o_max_e: Any, o_max_u: Any, o_sum_du2: Any, o_clamped: Any,
    o_periods: Any, o_status: Any, o_div: Any, o_rest: Any,
) -> None:
    t = period
    len_ym = max(d, 2) + 1
    width = ref.shape[1]
    for k in range(num.shape[0]):
        ymh = np.zeros(len_ym)  # y_m(i + d), y_m(i + d - 1), ...
        y_prev = 0.0
        r_prev = 0.0
        dfilt = 0.0
        integral = 0.0
        u_last = 0.0
        started = False
        u = np.zeros(n)
        ul = np.zeros(n)
        w = np.zeros(n)
        queue = np.zeros((max(transport, 1), n))
        unsafe = False
        th = 0.0  # the plant: θ (or the coefficient plant's y), ω, τ_m, load torque
        om = 0.0
        tm = 0.0
        load = 0.0
        inv_j = inv_j0[k]
        sub_index = 0
        hist = np.zeros(dead_sub + 1 + n)  # the coefficient plant's delayed inputs
        z = np.zeros(order + n + 1)  # its state and this period's input window
        bk = big[k]  # its period map
        c = c_init[:, k].copy()
        cs = c_step[:, k].copy()
        s_e2 = max_e = max_u_ = s_du2 = 0.0  # the metrics (hil.realtime.controller)
        rest_max = -1.0
        clamped = 0
        periods = num[k]
        status = 0
        div = 0.0
        ri = ref_idx[k]
        kp_, kd_, ki_, al = kp[k], kd[k], ki[k], alpha[k]
        for i in range(num[k]):
            y = _measure(th, counts, cpr, noisy, noise, k, i)
            if not (-max_y[k] <= y <= max_y[k]):
                status = 1
                div = abs(y)
                periods = i
                break
            if not abs(y - ref[ri, i]) <= div_lim[k]:  # hil.offline.sim: the loop's limit
                status = 4
                div = y - ref[ri, i]
                periods = i
                break
            ia = i + d
            if ia > width - 1:
                ia = width - 1
            ym_a = ref[ri, ia] + 0.0
            r_now = ref[ri, i] + 0.0
            # ------------------------------------------------------------ PidPositionLaw.step
            if not started:
                for m in range(len_ym):
                    ymh[m] = ym_a
            else:
                for m in range(len_ym - 1, 0, -1):
                    ymh[m] = ymh[m - 1]
                ymh[0] = ym_a
            r = ymh[0] if ahead else ymh[d]
            if not started:
                y_prev = y
                r_prev = r
            e = r - y
            raw = ((r - r_prev) if vff else 0.0) - (y - y_prev)
            raw = raw / t
            dfilt = al * dfilt + (1.0 - al) * raw
            y_prev = y
            r_prev = r
            u_unsat = kp_ * e + kd_ * dfilt + ki_ * integral
            if has_ff[k]:
                y0, y1, y2 = ymh[0], ymh[1], ymh[2]
                v_ff = (y0 - y1) / t
                a_ff = (y0 - 2.0 * y1 + y2) / (t * t)
                u_unsat = u_unsat + (
                    j_ff[k] * a_ff + b_ff[k] * v_ff + f_ff[k] * _smooth_sign(v_ff, eps_ff[k])
                )
            started = True
            uo = u_unsat
            sat = False
            if limited:
                if uo > pid_lim[k]:
                    uo = pid_lim[k]
                    sat = True
                elif uo < -pid_lim[k]:
                    uo = -pid_lim[k]
                    sat = True
            if ki_ > 0.0:
                if anti_windup == 1:
                    if not (sat and e * u_unsat > 0.0):
                        integral = integral + e * t
                elif anti_windup == 2:
                    integral = integral + t * (e + (uo - u_unsat) / (ki_ * tt[k]))
                else:
                    integral = integral + e * t
            u_last = uo
            for j in range(n):
                u[j] = uo
            # ------------------------------------------------------------ the Controller
            flags = _clamp(u, ul, w, n, wire, lim[k])
            if flags & 1:
                clamped += 1
            if flags & 2:  # PidPositionLaw.record_applied
                applied = ul[n - 1]
                if anti_windup == 2 and ki_ > 0.0:
                    integral = integral + t * (applied - u_last) / (ki_ * tt[k])
                u_last = applied
            # ------------------------------------------------------------ metrics
            if start[k] <= i < end[k]:
                e = y - r_now
                s_e2, max_e, max_u_, s_du2 = _metrics(s_e2, max_e, max_u_, s_du2, e, ul, n)
                if rest_on[k] and abs(e) > rest_max and _in_rest(
                    i * period, rest_start[k], rest_settle[k], rest_cycle[k]
                ):
                    rest_max = abs(e)
            u_over = _u_big(ul, n, max_u[k])
            if u_over >= 0.0:
                status = 2
                div = u_over
                periods = i + 1
                break
            # ------------------------------------------------------------ the plant
            _to_plant(ul, w, queue, transport, n, wire, drive_lim[k])
            if i == torque_i[k]:
                load = torque_v[k]
            if lti:
                th = _lti(w, n, load, hist, z, bk, order, dead_sub)
            else:
                th, om, tm, inv_j, sub_index, unsafe = _motor(
                    w, n, th, om, tm, load, inv_j, sub_index, c, cs, step_sub[k], inv_j1[k],
                    friction[k], lag[k], coulomb[k], stiction[k], limit, sub_s)
                if unsafe:
                    break
        if unsafe:
            status = 3
        o_sum_e2[k], o_max_e[k], o_max_u[k], o_sum_du2[k] = s_e2, max_e, max_u_, s_du2
        o_clamped[k] = clamped
        o_periods[k] = periods
        o_status[k] = status
        o_div[k] = div
        o_rest[k] = rest_max


_COMPILED: dict[str, Any] = {}


def _run(name: str, kernel: Callable[..., None], args: dict[str, Any], k: int,
         extra: dict[str, Any]) -> dict[str, Any]:
    fn = _COMPILED.get(name)
    if fn is None:
        fn = _COMPILED[name] = _jit(kernel)
    out = {
        "o_sum_e2": np.zeros(k), "o_max_e": np.zeros(k), "o_max_u": np.zeros(k),
        "o_sum_du2": np.zeros(k), "o_clamped": np.zeros(k, dtype=np.int64),
        "o_periods": np.zeros(k, dtype=np.int64), "o_status": np.zeros(k, dtype=np.int64),
        "o_div": np.zeros(k), "o_rest": np.zeros(k), **extra,
    }
    fn(**args, **out)
    return out


def run_mracs(args: dict[str, Any], k: int, size: int) -> dict[str, Any]:
    """Run the compiled MRACS kernel on prepared arrays (:func:`prepare_mracs`)."""
    return _run("mracs", _kernel_mracs, args, k, {"o_theta": np.zeros((size, k))})


def run_pid(args: dict[str, Any], k: int) -> dict[str, Any]:
    """Run the compiled PID kernel on prepared arrays (:func:`prepare_pid`)."""
    return _run("pid", _kernel_pid, args, k, {})


# --------------------------------------------------------------------------- arguments
_NOISE_BLOCK = 4096  # firmware_sim.motor draws its encoder noise in blocks of this size


def noise_table(seeds: Sequence[int], stds: Sequence[float], nums: Sequence[int],
                width: int, encoder: bool) -> Any:
    """Per case (rows) and period (columns) the noise added to y(i), as the scalar run draws
    it from ``numpy.random.default_rng(seed)``: the encoder's whole counts (``encoder``:
    round(σ·N(0, 1)) counts drawn in blocks of 4,096, the first reading exact, see
    :class:`firmware_sim.motor.MotorPlant`) or the output noise of the direct model (σ·N(0, 1)
    per period, :func:`hil.offline.sim.simulate`)."""
    out = np.zeros((len(seeds), width))
    for case, (seed, std, num) in enumerate(zip(seeds, stds, nums, strict=True)):
        if not std > 0.0:
            continue
        rng = np.random.default_rng(seed)
        if encoder:
            need = max(num - 1, 0)
            blocks = [np.rint(rng.standard_normal(_NOISE_BLOCK) * std)
                      for _ in range(-(-need // _NOISE_BLOCK))]
            if need:
                out[case, 1:num] = np.concatenate(blocks)[:need]
        else:
            out[case, :num] = rng.standard_normal(num) * std
    return out


def _arr(v: Any, k: int, dtype: Any = float) -> Any:
    """A per-case array from a Python scalar (the whole batch) or an array."""
    if isinstance(v, np.ndarray):
        return np.ascontiguousarray(v, dtype=dtype)
    return np.full(k, v, dtype=dtype)


def prepare_common(group: Any) -> dict[str, Any]:
    """The plant's, the reference's, the Controller's and the run's arguments of a
    :class:`hil.batch.simulate._Group` (both kernels take them)."""
    k = group.k
    torque_i = np.full(k, -1, dtype=np.int64)
    torque_v = np.zeros(k)
    for i, ev in group.torque_events.items():
        for case, t in ev:
            torque_i[case] = i
            torque_v[case] = t
    noisy = 0
    noise = np.zeros((1, 1))
    step_sub = np.full(k, -1, dtype=np.int64)
    out: dict[str, Any] = {}
    if group.lti is not None:  # coefficient plants: the motor's arguments are unused
        big, order, dead_sub, cpu = group.lti
        z = np.zeros(k)
        out = {
            "c_init": np.zeros((10, k)), "c_step": np.zeros((10, k)), "inv_j0": z,
            "inv_j1": z, "friction": np.zeros(k, dtype=np.bool_),
            "lag": np.zeros(k, dtype=np.bool_), "coulomb": z, "stiction": z,
            "limit": math.inf, "sub_s": 0.0, "cpr": cpu, "lti": True,
            "big": np.ascontiguousarray(big), "order": order, "dead_sub": dead_sub,
        }
    else:
        m = group.plant
        out = {
            "c_init": m.c_init, "c_step": m.c_step, "inv_j0": m.inv_j0, "inv_j1": m.inv_j1,
            "friction": m.friction, "lag": m.lag, "coulomb": m.coulomb,
            "stiction": m.stiction, "limit": m.limit, "sub_s": m.sub_s,
            "cpr": m.counts_per_rad, "lti": False, "big": np.zeros((k, 1, 1)), "order": 0,
            "dead_sub": 0,
        }
        step_sub = m.step_sub
    if group.noise is not None:
        noisy, noise = group.noise_mode, group.noise
    rs = group.rest_sched
    return {
        **out,
        "num": _arr(group.num, k, np.int64), "start": _arr(group.start, k, np.int64),
        "end": _arr(group.end, k, np.int64), "max_y": _arr(group.max_y, k),
        "div_lim": _arr(group.max_e, k),
        "max_u": _arr(group.max_u, k), "ref": np.ascontiguousarray(group.ref),
        "ref_idx": _arr(group.ref_idx, k, np.int64), "step_sub": step_sub,
        "counts": bool(group.counts), "wire": bool(group.wire),
        "transport": int(group.transport), "drive_lim": _arr(group.drive_lim, k),
        "lim": _arr(group.lim, k), "torque_i": torque_i, "torque_v": torque_v,
        "n": int(group.n), "noisy": noisy, "noise": noise,
        "rest_on": _arr(group.rest_on, k, np.bool_), "rest_start": _arr(rs[0], k),
        "rest_settle": _arr(rs[1], k), "rest_cycle": _arr(rs[2], k),
        "period": float(group.T),
    }


_LOAD_KIND = {"bias": 0, "coulomb": 1, "viscous": 2}


def prepare_mracs(group: Any, law: Any, cases: Sequence[Any]) -> dict[str, Any]:
    """The MRACS kernel's arguments: :func:`prepare_common`, the structure of the group's
    scalar law ``law`` (:meth:`hil.adaptive.mracs.NDelayMracs.structure`, one that
    :func:`hil.batch.support.batch_support` admits) and the per-case settings ``cases``
    (:class:`hil.batch.laws.MracsCase`)."""
    st = law.structure()
    k = len(cases)
    n = st.n
    glen = np.array([len(g) for g in st.g0], dtype=np.int64)
    g0 = np.zeros((n, int(glen.max())))
    for j, g in enumerate(st.g0):
        g0[j, : len(g)] = g
    od = st.omega_design
    if od.active:
        rx = np.array(od.rx, dtype=float)
        rinvp = np.array(od.rinvp, dtype=float)
        rg0 = np.array(od.rg0, dtype=float)
        rnum = np.array(od.rnum, dtype=float)
        g0_pad = np.array(od.g0_pad, dtype=float)
        rq_pad = np.array(od.rq_pad, dtype=float)
    else:
        rx, rinvp, rg0, rnum = np.zeros(0), np.zeros((0, n)), np.zeros((0, n)), np.zeros(0)
        g0_pad, rq_pad = np.zeros((n, st.len_g)), np.zeros((n, 0, st.len_g))
    theta0 = np.array([c.theta0 for c in cases], dtype=float).T  # (size, K), eq. 36
    size = theta0.shape[0]
    adaptive = st.rls is not None
    if adaptive:
        p0 = np.array([c.p0 for c in cases], dtype=float).transpose(1, 2, 0)
        trace0 = np.array([c.trace0 for c in cases], dtype=float)
        lam1 = np.array([c.lambda1 for c in cases], dtype=float)
        lam2 = np.array([c.lambda2 for c in cases], dtype=float)
        dz = np.array([c.dead_zone for c in cases], dtype=float)
        tmin = np.array([c.trace_min for c in cases], dtype=float)
        tmax = np.array([c.trace_max for c in cases], dtype=float)
        reset_band = st.estimator.band_policy == "reset"
    else:
        p0, trace0 = np.zeros((size, size, k)), np.zeros(k)
        lam1 = lam2 = dz = tmin = np.zeros(k)
        tmax = np.full(k, math.inf)
        reset_band = False
    load = st.load
    terms = () if load is None else load.terms
    return {
        **prepare_common(group),
        "nd": st.nd, "d": st.delay_periods, "adaptive": adaptive,
        "bl": np.array(st.b_l_norm, dtype=float), "fe": np.array(st.from_est, dtype=float),
        "to_est": np.array(st.to_est, dtype=float),
        "a_star": np.array(st.a_star, dtype=float),
        "a_pad": np.array(st.a_star_pad, dtype=float),
        "b_star": np.array(st.b_star, dtype=float),
        "lb_fixed": np.array(st.lb, dtype=float), "g0": g0, "glen": glen,
        "omega": bool(od.active), "rx": rx, "rinvp": rinvp, "rg0": rg0, "rnum": rnum,
        "g0_pad": g0_pad, "rq_pad": rq_pad, "len_u": st.len_u, "len_w": st.len_w,
        "len_y": st.len_y, "len_ym": st.len_ym, "len_v": st.len_v,
        "len_d": st.len_d, "len_g": st.len_g, "theta0": np.ascontiguousarray(theta0),
        "p0": np.ascontiguousarray(p0), "trace0": trace0, "lam1": lam1, "lam2": lam2,
        "dz": dz, "tmin": tmin, "tmax": tmax, "reset_band": bool(reset_band),
        "input_limit": float(law.input_limit), "flag": law.on_unstable_zero == "flag",
        "shared": bool(st.shared_b_n),
        "load_kind": np.array([_LOAD_KIND[t] for t in terms], dtype=np.int64),
        "fvel": float(load.friction_velocity) if load is not None else 1.0,
        "slide_step": float(load.friction_velocity * load.period_s) if load is not None
        else 0.0,
        "coul_idx": terms.index("coulomb") if "coulomb" in terms else -1,
        "wts": np.array(load.weights if load is not None else [0.0] * n, dtype=float),
        "kappa": float(load.kappa) if load is not None else 1.0,
        "m1": st.m + 1, "zrm": float(st.zero_radius_max),
    }


def prepare_pid(group: Any, laws: Sequence[Any]) -> dict[str, Any]:
    """The PID kernel's arguments: :func:`prepare_common` and the per-case gains, limits and
    feedforward of the scalar laws ``laws`` (:class:`hil.adaptive.baselines.PidPositionLaw`,
    one per case; the group shares timing, feedforward switch, anti-windup, limit or none)."""
    p = laws[0]
    aw = {"clamp": 1, "back_calculation": 2}.get(p.anti_windup, 0)

    def col(name: str) -> Any:
        return np.array([float(getattr(law, name)) for law in laws], dtype=float)

    return {
        **prepare_common(group),
        "d": int(p.delay_periods), "vff": bool(p.velocity_feedforward), "anti_windup": aw,
        "ahead": p.reference_timing == "ahead", "limited": p.torque_limit_nm is not None,
        "kp": col("kp"), "kd": col("kd"), "ki": col("ki"),
        "pid_lim": np.array([law.torque_limit_nm if law.torque_limit_nm is not None
                             else math.inf for law in laws], dtype=float),
        "tt": col("tracking_time_s"), "alpha": col("_alpha"), "j_ff": col("inertia_ff_kg_m2"),
        "b_ff": col("viscous_ff"), "f_ff": col("coulomb_ff_nm"),
        "eps_ff": col("friction_velocity"),
        "has_ff": np.array([bool(law.inertia_ff_kg_m2 or law.viscous_ff or law.coulomb_ff_nm)
                            for law in laws], dtype=np.bool_),
    }
