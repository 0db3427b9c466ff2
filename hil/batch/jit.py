"""The MRACS-on-the-DD-motor batch as compiled per-case loops (numba), when numba is installed.

The numpy kernel (:mod:`hil.batch.laws`, :mod:`hil.batch.motor`) pays ~200 numpy calls per
period and a pass over memory per operation; here every case runs the scalar ``hil sim`` code
as straight compiled loops: the motor's sub-intervals with their friction branches, the fused
RLS, the design (44)/(33), the law (42)/(43), the Controller's clamp and mN·m rounding, the
metrics and the divergence checks. The operations and their order are those of the scalar
code, written out (``0.0 + c0·v0 + c1·v1`` where Python sums a map, ``a0·x0 + a1·x1`` where
the generated code adds products); numba compiles without fast-math, so LLVM neither
reassociates nor contracts ``a·b + c`` into a fused multiply-add: each case equals its scalar
run bit for bit, as the numpy kernel does (tests/test_batch.py runs both). Float division by
zero follows numpy's rule here (``error_model="numpy"``); a case that reaches one (Python
raises) is flagged and rerun by the scalar simulator, as are NaN torques.

Used for MRACS groups without encoder/output noise (noise draws stay with numpy's generator
in the numpy kernel) and without a ``move`` reference (its error-at-rest figure,
:mod:`hil.offline.servo_metrics`, is the numpy kernel's); ``HIL_BATCH_JIT=0`` switches it off.
Compiled once per process (cached on disk by numba next to this file when it can write there).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT

__all__ = ["available", "run_mracs"]

njit: Any
try:  # optional: hil[fast]
    from numba import njit
except ImportError:  # pragma: no cover - exercised where numba is absent
    njit = None


def available() -> bool:
    """True if the compiled kernel can run (numba importable, not disabled)."""
    return njit is not None and os.environ.get("HIL_BATCH_JIT", "1") != "0"


def _kernel(
    num: Any, start: Any, end: Any, max_y: Any, max_u: Any, ref: Any, ref_idx: Any,
    c_init: Any, c_step: Any, step_sub: Any, inv_j0: Any, inv_j1: Any, friction: Any,
    lag: Any, coulomb: Any, stiction: Any, limit: float, sub_s: float, cpr: float,
    counts: bool, wire: bool, transport: int, drive_lim: Any, lim: Any, torque_i: Any,
    torque_v: Any, n: int, nd: int, d: int, adaptive: bool, bl: Any, fe: Any, to_est: Any,
    a_star: Any, a_pad: Any, b_star: Any, lb_fixed: Any, g0: Any, glen: Any, omega: bool,
    rx: Any, rinvp: Any, rg0: Any, rnum: Any, g0_pad: Any, rq_pad: Any, len_u: int,
    len_w: int, len_y: int, len_ym: int, len_v: int, len_d: int, len_g: int,
    theta0: Any, p0: Any, trace0: Any, lam1: Any, lam2: Any, dz: Any, tmin: Any, tmax: Any,
    reset_band: bool, input_limit: float, flag: bool,
    o_sum_e2: Any, o_max_e: Any, o_max_u: Any, o_sum_du2: Any, o_clamped: Any,
    o_periods: Any, o_status: Any, o_div: Any, o_theta: Any,
) -> None:
    size = nd + n
    n_rx = rx.shape[0]
    len_lb = lb_fixed.shape[0] if d == 1 else d + b_star.shape[0] - 1
    width = ref.shape[1]
    for k in range(num.shape[0]):
        # ---------------------------------------------------------------- state
        U = np.zeros((n, len_u))
        W = np.zeros((n, len_w))
        Y = np.zeros(len_y)
        YM = np.zeros(len_ym)
        V = np.zeros(len_v)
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
        bn = np.zeros(n)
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
        th = 0.0
        om = 0.0
        tm = 0.0
        load = 0.0
        sub_index = 0
        c = c_init[:, k].copy()
        inv_j = inv_j0[k]
        fr = friction[k]
        lg = lag[k]
        cou = coulomb[k]
        sti = stiction[k]
        sum_e2 = 0.0
        max_e = 0.0
        mu = 0.0
        sum_du2 = 0.0
        clamped = 0
        periods = num[k]
        status = 0
        div = 0.0
        ri = ref_idx[k]
        dl = drive_lim[k]
        lm = lim[k]
        for i in range(num[k]):
            # ------------------------------------------------------------ y(i)
            if counts:
                y = math.floor(th * cpr) * RAD_PER_COUNT
            else:
                y = th
            if not (-max_y[k] <= y <= max_y[k]):
                status = 1
                div = abs(y)
                periods = i
                break
            ia = i + d
            if ia > width - 1:
                ia = width - 1
            ym_a = ref[ri, ia] + 0.0
            r_now = ref[ri, i] + 0.0
            # ------------------------------------------------------------ the law
            moved = False
            if adaptive and started:
                if has_pend:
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
                for j in range(nd):
                    x[j] = -Y[j]
                for j in range(n):
                    x[nd + j] = W[j, d - 1]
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
            if moved:
                bsum = 0.0
                good = True
                for j in range(size):
                    theta_cur[j] = theta[j] * fe[j]
                for j in range(nd, size):
                    bsum = bsum + theta_cur[j]
                    if theta_cur[j] == 0.0:
                        good = False
                if bsum - bsum != 0.0:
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
                    bn[j] = ctrl[nd + j]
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
                        for j in range(n):
                            bat[j] = 0.0 + bn[j] if rx[kk] == 1.0 else 0.0 * rx[kk] + bn[j]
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
            for j in range(n):
                s = 0.0
                if omega and not gbad:
                    for m in range(len_g):
                        s = s + G[j, m] * V[m]
                else:
                    for m in range(glen[j]):
                        s = s + g0[j, m] * V[m]
                if bn[j] == 0.0:
                    unsafe = True
                uj = s / bn[j]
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
            hi = u[0]
            lo = u[0]
            for j in range(1, n):
                hi = max(hi, u[j])
                lo = min(lo, u[j])
            changed = False
            if wire or hi > lm or lo < -lm:
                was_clamped = False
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
                if was_clamped:
                    clamped += 1
            for j in range(n):
                # unchanged entries keep the law's own value (its sign of zero, too)
                ul[j] = w[j] if changed and w[j] != u[j] else u[j]
                pend[j] = ul[j]
            has_pend = True
            # ------------------------------------------------------------ metrics
            if start[k] <= i < end[k]:
                e = y - r_now
                sum_e2 = sum_e2 + e * e
                if abs(e) > max_e:
                    max_e = abs(e)
                for j in range(n):
                    if ul[j] > mu:
                        mu = ul[j]
                    if -ul[j] > mu:
                        mu = -ul[j]
                if n == 2:
                    du = ul[0] - ul[1]
                    sum_du2 = sum_du2 + du * du
                elif n > 2:
                    a_ = 0.0
                    for j in range(n - 1):
                        du = ul[j] - ul[j + 1]
                        a_ = a_ + du * du
                    sum_du2 = sum_du2 + a_
            big = 0.0
            for j in range(n):
                big = big + abs(ul[j])
            if not big <= max_u[k]:
                big = -1.0
                for j in range(n):
                    a_ = abs(ul[j]) if ul[j] == ul[j] else math.inf
                    if a_ > big:
                        big = a_
                if not big <= max_u[k]:
                    status = 2
                    div = big
                    periods = i + 1
                    break
            # ------------------------------------------------------------ the plant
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
            if i == torque_i[k]:
                load = torque_v[k]
            for j in range(n):
                if sub_index == step_sub[k]:
                    for m in range(10):
                        c[m] = c_step[m, k]
                    inv_j = inv_j1[k]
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
            if unsafe:
                break
        if unsafe:
            status = 3
        o_sum_e2[k] = sum_e2
        o_max_e[k] = max_e
        o_max_u[k] = mu
        o_sum_du2[k] = sum_du2
        o_clamped[k] = clamped
        o_periods[k] = periods
        o_status[k] = status
        o_div[k] = div
        for j in range(size):
            o_theta[j, k] = theta[j] * fe[j] if adaptive else theta0[j, k]


_compiled: Any = None


def run_mracs(args: dict[str, Any], k: int, size: int) -> dict[str, Any]:
    """Run the compiled kernel on prepared arrays (see
    :meth:`hil.batch.simulate._Group.run_jit`)."""
    global _compiled
    if _compiled is None:
        assert njit is not None
        try:
            _compiled = njit(cache=True, error_model="numpy")(_kernel)
        except Exception:  # no writable cache next to the module: compile in memory
            _compiled = njit(cache=False, error_model="numpy")(_kernel)
    out = {
        "o_sum_e2": np.zeros(k), "o_max_e": np.zeros(k), "o_max_u": np.zeros(k),
        "o_sum_du2": np.zeros(k), "o_clamped": np.zeros(k, dtype=np.int64),
        "o_periods": np.zeros(k, dtype=np.int64), "o_status": np.zeros(k, dtype=np.int64),
        "o_div": np.zeros(k), "o_theta": np.zeros((size, k)),
    }
    _compiled(**args, **out)
    return out


def _arr(v: Any, k: int, dtype: Any = float) -> Any:
    """A per-case array from a Python scalar (the whole batch) or an array."""
    if isinstance(v, np.ndarray):
        return np.ascontiguousarray(v, dtype=dtype)
    return np.full(k, v, dtype=dtype)


def prepare(group: Any) -> dict[str, Any] | None:
    """The kernel's arguments from a :class:`hil.batch.simulate._Group` of MRACS cases, or None when
    the group has noise draws (those stay in the numpy kernel)."""
    law, plant = group.law, group.plant
    k = group.k
    if plant._has_noise or group.sim_noise is not None or group.rest_on.any():
        return None  # noise draws and the error at rest after moves: the numpy kernel
    torque_i = np.full(k, -1, dtype=np.int64)
    torque_v = np.zeros(k)
    for i, ev in group.torque_events.items():
        for case, t in ev:
            torque_i[case] = i
            torque_v[case] = t
    step_sub = np.full(k, -1, dtype=np.int64)
    c_init = np.array(plant.c, dtype=float)
    c_step = c_init.copy()
    inv_j1 = plant.inv_j.copy()
    for s, ev in plant._events.items():
        for case, factor in ev:
            step_sub[case] = s
            c_step[:, case] = plant._refs[case]._coeffs(factor)
            inv_j1[case] = 1.0 / (plant.inertia[case] * factor)
    n, size = law.n, law.size
    glen = np.array([len(g) for g in law.g0], dtype=np.int64)
    g0 = np.zeros((n, int(glen.max())))
    for j, g in enumerate(law.g0):
        g0[j, : len(g)] = g
    if law.omega:
        rx = np.array(law.rx, dtype=float)
        rinvp = np.array(law.rinvp, dtype=float)
        rg0 = np.array(law.rg0, dtype=float)
        rnum = np.array(law.rnum, dtype=float)
        g0_pad = np.array(law.g0_pad, dtype=float)
        rq_pad = np.array(law.rq_pad, dtype=float)
    else:
        rx, rinvp, rg0, rnum = np.zeros(0), np.zeros((0, n)), np.zeros((0, n)), np.zeros(0)
        g0_pad, rq_pad = np.zeros((n, law.len_g)), np.zeros((n, 0, law.len_g))
    if law.adaptive:
        p0, trace0 = law.p0, law.trace0
        lam1, lam2, dz = _arr(law.lam1, k), _arr(law.lam2, k), _arr(law.dz, k)
        tmin, tmax = _arr(law.tmin, k), _arr(law.tmax, k)
        reset_band = bool(law.reset_band)
    else:
        p0, trace0 = np.zeros((size, size, k)), np.zeros(k)
        lam1 = lam2 = dz = tmin = np.zeros(k)
        tmax = np.full(k, math.inf)
        reset_band = False
    return {
        "num": _arr(group.num, k, np.int64), "start": _arr(group.start, k, np.int64),
        "end": _arr(group.end, k, np.int64), "max_y": _arr(group.max_y, k),
        "max_u": _arr(group.max_u, k), "ref": np.ascontiguousarray(group.ref),
        "ref_idx": _arr(group.ref_idx, k, np.int64), "c_init": c_init, "c_step": c_step,
        "step_sub": step_sub, "inv_j0": plant.inv_j.copy(), "inv_j1": inv_j1,
        "friction": _arr(plant.friction, k, np.bool_), "lag": _arr(plant.lag, k, np.bool_),
        "coulomb": _arr(plant.coulomb, k), "stiction": _arr(plant.stiction, k),
        "limit": float(plant.limit), "sub_s": float(plant.sub_s),
        "cpr": float(plant.counts_per_rad), "counts": bool(group.counts),
        "wire": bool(group.wire), "transport": int(group.transport),
        "drive_lim": _arr(group.drive_lim, k), "lim": _arr(group.lim, k),
        "torque_i": torque_i, "torque_v": torque_v, "n": n, "nd": law.nd, "d": law.d,
        "adaptive": bool(law.adaptive), "bl": np.array(law.bl, dtype=float),
        "fe": np.array(law.fe, dtype=float), "to_est": np.array(law.to_est, dtype=float),
        "a_star": np.array(law.a_star, dtype=float), "a_pad": np.array(law.a_pad, dtype=float),
        "b_star": np.array(law.b_star, dtype=float),
        "lb_fixed": np.array(law.lb_fixed, dtype=float), "g0": g0, "glen": glen,
        "omega": bool(law.omega), "rx": rx, "rinvp": rinvp, "rg0": rg0, "rnum": rnum,
        "g0_pad": g0_pad, "rq_pad": rq_pad, "len_u": law.len_u, "len_w": law.len_w,
        "len_y": law.len_y, "len_ym": law.len_ym, "len_v": law.len_v, "len_d": law.len_d,
        "len_g": law.len_g, "theta0": np.ascontiguousarray(law.theta0),
        "p0": np.ascontiguousarray(p0), "trace0": _arr(trace0, k), "lam1": lam1,
        "lam2": lam2, "dz": dz, "tmin": tmin, "tmax": tmax, "reset_band": reset_band,
        "input_limit": float(law.input_limit), "flag": bool(law.flag),
    }
