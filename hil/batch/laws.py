"""Control laws over a case axis: the n-delay MRACS (with RLS) and the PID baseline.

Each kernel keeps the state of K laws of one structure in numpy arrays of shape (K,) and runs,
per case, exactly the floating-point operations of the scalar law in the same order:

* :class:`BatchMracs` follows :class:`hil.adaptive.mracs.NDelayMracs` in the structure its
  generated step covers (m = 0, no computational delay, Ω with real zeros or none), adaptive
  (RLS of :mod:`hil.adaptive.rls`: dead zone, forgetting λ1/λ2, covariance band, the
  non-finite freeze) or fixed (``adaptive = false``);
* :class:`BatchPid` follows :class:`hil.adaptive.baselines.PidPositionLaw`.

Sums are written out left to right starting from ``0.0`` as the scalar code does (``sum`` of
floats), so every case equals its scalar run bit for bit; the per-case branches (dead zone,
band, zero guard, saturation) are masks. The design constants (B_jL/s, G_j0, the Ω design,
the estimator scaling) are read from a scalar law built for the group, so both share them.
Per-case settings that are equal in the whole batch are kept as Python floats (cheaper).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.adaptive.base import FloatArray

__all__ = ["BatchMracs", "BatchPid", "MracsCase", "uniform"]

Arr = Any  # a float, or an ndarray of shape (K,)


@dataclass(frozen=True)
class MracsCase:
    """The per-case settings of one MRACS case: θ(0) (eq. 36 units), P(0) and the RLS options.

    ``p0`` is the full matrix in the estimator's (normalized) coordinates, ``trace0`` its
    trace summed as :class:`hil.adaptive.rls.Rls` sums it.
    """

    theta0: list[float]
    p0: list[list[float]]
    trace0: float
    lambda1: float
    lambda2: float
    dead_zone: float
    trace_min: float
    trace_max: float


def uniform(values: Sequence[float]) -> Arr:
    """A Python float if all values are equal (bitwise, so -0.0 != 0.0), else an array."""
    arr = np.asarray(values, dtype=float)
    if arr.size and np.all(arr.view(np.int64) == arr.view(np.int64)[0]):
        return float(arr[0])
    return arr


def _pick(mask: Any, a: Arr, b: Arr) -> Arr:
    return np.where(mask, a, b)


def _dot0(coeffs: Sequence[float], values: Sequence[Arr]) -> Arr:
    """(0.0 + c0·v0) + c1·v1 + ... with x·1.0 written as x (exact), as the generated step."""
    acc: Arr = 0.0
    for c, v in zip(coeffs, values, strict=False):
        acc = acc + (v if c == 1.0 and type(c) is float else c * v)
    return acc


def _take(x: Arr, idx: Any) -> Arr:
    return x[..., idx] if isinstance(x, np.ndarray) else x


class BatchMracs:
    """K :class:`~hil.adaptive.mracs.NDelayMracs` of one structure (see the module docstring).

    Parameters
    ----------
    proto : NDelayMracs
        A scalar law of the group's structure (design constants are read from it).
    laws : sequence of NDelayMracs
        One scalar law per case (its θ(0), P(0), RLS settings and input limit are used).
    """

    def __init__(self, proto: Any, cases: Sequence[MracsCase]) -> None:
        k = len(cases)
        self.k = k
        self.n, self.nd, self.d = proto.n, proto.nd, proto.delay_periods
        self.size = proto.nd + proto.n
        self.adaptive = proto.rls is not None
        self.bl = [list(b) for b in proto._bl_norm]
        self.fe = list(proto._from_est)
        self.to_est = list(proto._to_est)
        self._fe_col = np.array(self.fe)[:, None]
        self.a_star = list(proto.a_star)
        self.a_pad = list(proto._a_star_pad)
        self.b_star = list(proto.b_star)
        self.g0 = [list(g) for g in proto._g0]
        od = proto.omega_design  # hil.design.zero_assignment.ClosedFormInputDifference
        self.omega = bool(od.active)
        if self.omega:
            self.rx = list(od.rx)
            self.rinvp = [list(r) for r in od.rinvp]
            self.rg0 = [list(r) for r in od.rg0]
            self.rnum = list(od.rnum)
            self.g0_pad = [list(g) for g in od.g0_pad]
            self.rq_pad = [[list(q) for q in qj] for qj in od.rq_pad]
        self.lb_fixed = list(proto._lb)
        self.len_u, self.len_w, self.len_y = proto._len_u, proto._len_w, proto._len_y
        self.len_ym, self.len_v, self.len_d = proto._len_ym, proto._len_v, proto._len_d
        self.len_g = proto._len_g
        z = np.zeros(k)
        self.U = [[z.copy() for _ in range(self.len_u)] for _ in range(self.n)]
        self.W = [[z.copy() for _ in range(self.len_w)] for _ in range(self.n)]
        self.Y: list[Arr] = [z.copy() for _ in range(self.len_y)]
        self.YM: list[Arr] = [0.0] * self.len_ym
        self.V: list[Arr] = [z.copy() for _ in range(self.len_v)]
        self.pending: list[Arr] | None = None
        self.started = False
        theta0 = np.array([c.theta0 for c in cases], dtype=float).T  # (size, K), eq. 36
        self.theta0 = theta0
        self.input_limit = float(proto.input_limit)
        self.flag = 1.0 if proto.on_unstable_zero == "flag" else 0.0
        if self.adaptive:
            to_est = np.array(proto._to_est)[:, None]
            self.theta = theta0 * to_est  # the estimator's coordinates
            self.p0 = np.array([c.p0 for c in cases], dtype=float).transpose(1, 2, 0)
            self.p = self.p0.copy()
            self._p_next = np.empty_like(self.p)  # the next P is written here, then swapped
            self.trace0 = np.array([c.trace0 for c in cases], dtype=float)
            self.trace = self.trace0.copy()
            self.frozen = np.zeros(k, dtype=bool)
            self.any_frozen = False
            self.lam1 = uniform([c.lambda1 for c in cases])
            self.lam2 = uniform([c.lambda2 for c in cases])
            self.inv1 = uniform([1.0 / c.lambda1 for c in cases])
            self.p_moves = uniform(
                [1.0 if (c.lambda2 != 0.0 or c.lambda1 != 1.0) else 0.0 for c in cases]
            )
            self.dz = uniform([c.dead_zone for c in cases])
            self.tmin = uniform([c.trace_min for c in cases])
            self.tmax = uniform([c.trace_max for c in cases])
            self.reset_band = 1.0 if proto.rls.band_policy == "reset" else 0.0
            self.theta_cur = theta0.copy()
        self.ctrl = theta0.copy()
        self.unsafe = np.zeros(k, dtype=bool)  # a division the scalar law would raise on
        self._design()

    # ------------------------------------------------------------------ bookkeeping
    def keep(self, idx: Any) -> None:
        """Keep only the cases ``idx``."""
        self.k = len(idx)
        self.U = [[a[idx] for a in row] for row in self.U]
        self.W = [[a[idx] for a in row] for row in self.W]
        self.Y = [_take(a, idx) for a in self.Y]
        self.YM = [_take(a, idx) for a in self.YM]
        self.V = [_take(a, idx) for a in self.V]
        if self.pending is not None:
            self.pending = [_take(a, idx) for a in self.pending]
        names = ["theta0", "ctrl", "unsafe"]
        if self.adaptive:
            names += ["theta", "p", "p0", "trace0", "trace", "frozen", "lam1", "lam2", "inv1"]
            names += ["p_moves", "dz", "tmin", "tmax", "theta_cur"]
            self.any_frozen = bool(self.frozen[idx].any())
        if self.adaptive:
            self._p_next = np.empty_like(self.p[..., idx])
        for name in names:
            val = getattr(self, name)
            if isinstance(val, list):
                setattr(self, name, [_take(v, idx) for v in val])
            else:
                setattr(self, name, _take(val, idx))
        self._design()  # a function of ctrl alone

    def theta_initial(self, pos: int) -> list[float]:
        """θ(0) of the case at position ``pos`` in eq. (36) units."""
        return [float(x) for x in self.theta0[:, pos]]

    def theta_final(self, pos: int) -> list[float]:
        """θ̂ of the case at position ``pos`` in eq. (36) units (the law's telemetry θ)."""
        if not self.adaptive:
            return [float(x) for x in self.theta0[:, pos]]
        return [float(t) * f for t, f in zip(self.theta[:, pos], self.fe, strict=True)]

    # ------------------------------------------------------------------ design (44), (33)
    def _design(self) -> None:
        with np.errstate(all="ignore"):
            self._design_now()

    def _design_now(self) -> None:
        nd, d, n = self.nd, self.d, self.n
        ct = self.ctrl
        a = [ct[k] for k in range(nd)]
        self.bn = [ct[nd + j] for j in range(n)]
        if d == 1:
            self.D = [
                self.a_pad[k + 1] - a[k] if k < nd else self.a_pad[k + 1] - 0.0
                for k in range(self.len_d)
            ]
            self.LB: list[Arr] = list(self.lb_fixed)
        else:
            size_r = d + self.len_d
            rem: list[Arr] = list(self.a_pad[:size_r])
            ell: list[Arr] = []
            for k in range(d):
                lk = rem[k]
                ell.append(lk)
                nz = lk != 0.0
                for j in range(min(nd, size_r - k - 1)):
                    upd = rem[k + 1 + j] - lk * a[j]
                    rem[k + 1 + j] = upd if nz is True else _pick(nz, upd, rem[k + 1 + j])
            self.D = [rem[d + k] for k in range(self.len_d)]
            lb: list[Arr] = [0.0] * (d + len(self.b_star) - 1)
            for i in range(d):
                for k2, bc in enumerate(self.b_star):
                    lb[i + k2] = lb[i + k2] + ell[i] * bc
            self.LB = lb
        self.gbad = np.zeros(self.k, dtype=bool)
        if not self.omega:
            return
        taus: list[list[Arr]] = []
        gbad = np.zeros(self.k, dtype=bool)
        for k, x in enumerate(self.rx):
            bat = [0.0 + bn if x == 1.0 else 0.0 * x + bn for bn in self.bn]
            ip = self.rinvp[k]
            den = _dot0([1.0] * n, [bat[j] * ip[j] for j in range(n)])
            bad = (den == 0.0) | ~np.isfinite(den)
            gbad |= bad
            with np.errstate(all="ignore"):
                cc = self.rnum[k] / den
            taus.append([(cc * bat[j] - self.rg0[k][j]) * ip[j] for j in range(n)])
        self.gbad = gbad
        self.G = [
            [
                self._g_entry(j, i, taus)
                for i in range(self.len_g)
            ]
            for j in range(n)
        ]

    def _g_entry(self, j: int, i: int, taus: list[list[Arr]]) -> Arr:
        expr: Arr = self.g0_pad[j][i]
        for k in range(len(self.rx)):
            expr = expr + self.rq_pad[j][k][i] * taus[k][j]
        return expr

    # ------------------------------------------------------------------ RLS (38)-(41)
    def _rls(self, y: FloatArray, xi: list[Arr]) -> Any:
        """One fused RLS update for every case; returns the cases whose estimate moved
        (``True``: all of them)."""
        size = self.size
        th, p = self.theta, self.p
        x = np.array(xi, dtype=float)  # (size, K)
        q = p[:, 0] * x[0]
        for c in range(1, size):
            q = q + p[:, c] * x[c]
        tx = th * x
        yhat = tx[0]
        for k in range(1, size):
            yhat = yhat + tx[k]
        eps = y - yhat
        qx = x * q
        xpx = qx[0]
        for k in range(1, size):
            xpx = xpx + qx[k]
        pm = self.p_moves
        if not self.any_frozen and isinstance(pm, float) and pm != 0.0:
            # the common case: every case updates (no freeze, outside the dead zone, all
            # finite, no division by zero); anything else takes the general path below
            # (reductions: NaN makes every comparison below False, so it takes the slow path)
            ae = np.abs(eps)
            den_g = 1.0 + xpx
            dz = self.dz
            if (
                (ae.min() > dz if isinstance(dz, float) else bool((ae > dz).all()))
                and ae.max() < math.inf and xpx.min() > -1.0 and xpx.max() < math.inf
            ):
                t_new = th + q * (eps / den_g)
                s = t_new[0]
                for k in range(1, size):
                    s = s + t_new[k]
                den_c = self.lam1 + self.lam2 * xpx
                cq = (self.lam2 / den_c) * q
                new_p = self._p_next
                for r in range(size):  # row r of P − c (Pξ)(Pξ)ᵀ: row_r − (c q_r) q
                    np.multiply(q, cq[r], out=new_p[r])
                np.subtract(p, new_p, out=new_p)
                if not (isinstance(self.inv1, float) and self.inv1 == 1.0):
                    new_p *= self.inv1
                trace = new_p[0, 0]
                for k in range(1, size):
                    trace = trace + new_p[k, k]
                chk = s + trace
                if (abs(chk.max()) < math.inf and abs(chk.min()) < math.inf
                        and bool((den_c != 0.0).all())):
                    tmax, tmin = self.tmax, self.tmin
                    if (not (isinstance(tmax, float) and isinstance(tmin, float))
                            or trace.max() > tmax or trace.min() < tmin):
                        out = (trace > tmax) | (trace < tmin)
                        if out.any():
                            new_p, trace = self._band(out, new_p, trace)
                    self._p_next = p if new_p is self._p_next else self._p_next
                    self.theta, self.p, self.trace = t_new, new_p, trace
                    return True
        return self._rls_general(y, th, p, q, eps, xpx)

    def _band(self, out: Any, new_p: Any, trace: Any) -> tuple[Any, Any]:
        """Rls._band for the cases ``out``: rescale onto the band edge, or reset to P(0)."""
        reset = out & ((self.reset_band != 0.0) | (trace <= 0.0))
        scaled = out & ~reset
        edge = np.where(trace > self.tmax, self.tmax, self.tmin)
        scale = edge / trace
        new_p = np.where(scaled, new_p * scale, new_p)
        if reset.any():
            new_p = np.where(reset, self.p0, new_p)
        trace = np.where(scaled, edge, np.where(reset, self.trace0, trace))
        return new_p, trace

    def _rls_general(
        self, y: FloatArray, th: FloatArray, p: FloatArray, q: FloatArray, eps: FloatArray,
        xpx: FloatArray,
    ) -> Any:
        size = self.size
        live = ~self.frozen
        bad = ~np.isfinite(eps) | ~np.isfinite(xpx)
        in_dz = np.abs(eps) <= self.dz
        den_g = 1.0 + xpx
        # Python raises on a float division by zero: such a case goes to the scalar simulator
        self.unsafe |= live & ~bad & ~in_dz & (den_g == 0.0)
        g = eps / den_g
        t_new = th + q * g
        s = t_new[0]
        for k in range(1, size):
            s = s + t_new[k]
        bad |= ~in_dz & ~np.isfinite(s)
        pm = self.p_moves
        if not (isinstance(pm, float) and pm == 0.0):
            lam1, lam2 = self.lam1, self.lam2
            den_c = lam1 + lam2 * xpx
            pmask = live & ~bad & (pm != 0.0)
            self.unsafe |= pmask & (den_c == 0.0)
            c = lam2 / den_c
            cq = c * q
            new_p = p - cq[:, None, :] * q[None, :, :]
            if not (isinstance(self.inv1, float) and self.inv1 == 1.0):
                new_p = new_p * self.inv1
            trace = new_p[0, 0]
            for k in range(1, size):
                trace = trace + new_p[k, k]
            bad |= pmask & ~np.isfinite(trace)
            out = (trace > self.tmax) | (trace < self.tmin)
            if out.any():
                new_p, trace = self._band(out, new_p, trace)
            if not isinstance(pm, float):
                still = pm == 0.0
                new_p = np.where(still, p, new_p)
                trace = np.where(still, self.trace, trace)
        else:
            new_p, trace = p, self.trace
        commit = live & ~bad
        self.frozen = self.frozen | (live & bad)
        self.any_frozen = bool(self.frozen.any())
        moved = commit & ~in_dz
        self.theta = np.where(moved, t_new, th)
        self.p = np.where(commit, new_p, p)
        self.trace = np.where(commit, trace, self.trace)
        return moved

    # ------------------------------------------------------------------ one period
    def step(self, y: FloatArray, ym: Arr) -> list[Arr]:
        """One period for every case: u_1..u_n, each of shape (K,)."""
        n, nd, d = self.n, self.nd, self.d
        with np.errstate(all="ignore"):
            if self.adaptive and self.started and self.pending is not None:
                pend = self.pending
                for j in range(n):
                    uh = self.U[j]
                    new_u = [pend[j], *uh[: self.len_u - 1]]
                    self.U[j] = new_u
                    wn = _dot0(self.bl[j], new_u)
                    self.W[j] = [wn, *self.W[j][: self.len_w - 1]]
            redesign = False
            if self.adaptive and self.started:
                xi = [-self.Y[k] for k in range(nd)] + [self.W[j][d - 1] for j in range(n)]
                moved = self._rls(y, xi)
                if moved is True or moved.any():
                    est = self.theta * self._fe_col
                    tc = est if moved is True else np.where(moved, est, self.theta_cur)
                    self.theta_cur = tc
                    bs = [tc[k] for k in range(nd, self.size)]
                    ok = np.isfinite(_dot0([1.0] * len(bs), bs))
                    for b in bs:
                        ok &= b != 0.0
                    accept = ok if self.flag == 0.0 else np.ones(self.k, dtype=bool)
                    if moved is not True:
                        accept &= moved
                    if accept.all():
                        self.ctrl = tc
                        redesign = True
                    elif accept.any():
                        self.ctrl = np.where(accept, tc, self.ctrl)
                        redesign = True
            self.started = True
            self.Y = [y, *self.Y[: self.len_y - 1]]
            self.YM = [ym, *self.YM[: self.len_ym - 1]]
            if redesign:
                self._design()
            # (43): L B* v(i) = A* y_m(i+d) - D y(i)
            acc = _dot0(self.a_star, self.YM) - _dot0_arr(self.D, self.Y)
            lb = self.LB
            if len(lb) > 1:
                acc = acc - _dot0_arr(lb[1:], self.V)
            v = acc if (type(lb[0]) is float and lb[0] == 1.0) else acc / lb[0]
            self.V = [v, *self.V[: self.len_v - 1]]
            # (42): u_j = (G_j v) / b_j0, limited
            lim = self.input_limit
            out: list[Arr] = []
            gbad_any = bool(self.gbad.any()) if self.omega else True
            for j in range(n):
                s0 = _dot0(self.g0[j], self.V) if gbad_any else None
                if self.omega:
                    sg = _dot0_arr(self.G[j], self.V)
                    s = sg if s0 is None else np.where(self.gbad, s0, sg)
                else:
                    s = s0
                bn = self.bn[j]
                zero = bn == 0.0
                if zero.any():
                    self.unsafe |= zero
                u = s / bn
                if isinstance(u, np.ndarray):
                    np.maximum(u, -lim, out=u)
                    np.minimum(u, lim, out=u)
                else:
                    u = np.minimum(np.maximum(u, -lim), lim)
                if not u.max() <= lim:  # a NaN (max propagates it): apply nothing there
                    u = np.where(u != u, 0.0, u)
                out.append(u)
        self.pending = out
        return out

    def record_applied(self, out: list[Arr]) -> None:
        """The inputs the plant got (after the Controller's clamp/rounding)."""
        self.pending = out


def _dot0_arr(coeffs: Sequence[Arr], values: Sequence[Arr]) -> Arr:
    """(0.0 + c0·v0) + c1·v1 + ... with array coefficients (no 1.0 shortcut)."""
    acc: Arr = 0.0
    for c, v in zip(coeffs, values, strict=False):
        acc = acc + c * v
    return acc


class BatchPid:
    """K :class:`~hil.adaptive.baselines.PidPositionLaw` (per-case gains, limits, feedforward)."""

    def __init__(self, laws: Sequence[Any]) -> None:
        self.k = len(laws)
        proto = laws[0]
        self.n = proto.n
        self.d = proto.delay_periods
        self.t = proto.period_s
        self.vff = proto.velocity_feedforward
        self.anti_windup = proto.anti_windup
        self.ahead = proto.reference_timing == "ahead"
        self.kp = uniform([law.kp for law in laws])
        self.kd = uniform([law.kd for law in laws])
        self.ki = uniform([law.ki for law in laws])
        lims = [law.torque_limit_nm for law in laws]
        self.limited = lims[0] is not None
        self.lim = uniform([x if x is not None else math.inf for x in lims])
        self.tt = uniform([law.tracking_time_s for law in laws])
        self.alpha = uniform([law._alpha for law in laws])
        self.j_ff = uniform([law.inertia_ff_kg_m2 for law in laws])
        self.b_ff = uniform([law.viscous_ff for law in laws])
        self.f_ff = uniform([law.coulomb_ff_nm for law in laws])
        self.eps_ff = uniform([law.friction_velocity for law in laws])
        self.has_ff = np.array([bool(law.inertia_ff_kg_m2 or law.viscous_ff or law.coulomb_ff_nm)
                                for law in laws])
        z = np.zeros(self.k)
        self.ym: list[Arr] = []
        self.y_prev: Arr = z.copy()
        self.r_prev: Arr = z.copy()
        self.dfilt: Arr = z.copy()
        self.integral: Arr = z.copy()
        self.u: Arr = z.copy()
        self.started = False
        self.unsafe = np.zeros(self.k, dtype=bool)

    def keep(self, idx: Any) -> None:
        """Keep only the cases ``idx``."""
        self.k = len(idx)
        for name in ("kp", "kd", "ki", "lim", "tt", "alpha", "j_ff", "b_ff", "f_ff", "eps_ff",
                     "has_ff", "y_prev", "r_prev", "dfilt", "integral", "u", "unsafe"):
            setattr(self, name, _take(getattr(self, name), idx))
        self.ym = [_take(v, idx) for v in self.ym]

    def theta_initial(self, pos: int) -> list[float]:
        """A PID has no estimates."""
        return []

    def theta_final(self, pos: int) -> list[float]:
        """A PID has no estimates."""
        return []

    def step(self, y: FloatArray, ym_ahead: Arr) -> list[Arr]:
        """One period: n equal torques."""
        t = self.t
        d = self.d
        if not self.started:
            self.ym = [ym_ahead] * (max(d, 2) + 1)
        else:
            self.ym = [ym_ahead, *self.ym[:-1]]
        ym = self.ym
        r = ym[0] if self.ahead else ym[d]
        if not self.started:
            self.y_prev = y
            self.r_prev = r
        e = r - y
        raw = ((r - self.r_prev) if self.vff else 0.0) - (y - self.y_prev)
        raw = raw / t
        alpha = self.alpha
        self.dfilt = alpha * self.dfilt + (1.0 - alpha) * raw
        self.y_prev = y
        self.r_prev = r
        ki = self.ki
        u_unsat = self.kp * e + self.kd * self.dfilt + ki * self.integral
        if self.has_ff.any():
            y0, y1, y2 = ym[0], ym[1], ym[2]
            v_ff = (y0 - y1) / t
            a_ff = (y0 - 2.0 * y1 + y2) / (t * t)
            eps = self.eps_ff
            with np.errstate(all="ignore"):
                s = v_ff / eps
            ss = np.where(s > 1.0, 1.0, np.where(s < -1.0, -1.0, s))
            sgn = np.where(v_ff > 0.0, 1.0, np.where(v_ff < 0.0, -1.0, 0.0))
            ss = np.where(np.asarray(eps) <= 0.0, sgn, ss)
            ff = self.j_ff * a_ff + self.b_ff * v_ff + self.f_ff * ss
            u_unsat = np.where(self.has_ff, u_unsat + ff, u_unsat)
        self.started = True
        u = u_unsat
        sat = np.zeros(np.shape(e), dtype=bool)
        if self.limited:
            lim = self.lim
            sat = (u > lim) | (u < -lim)
            u = np.minimum(np.maximum(u, -lim), lim)
        has_i = np.asarray(ki) > 0.0
        if has_i.any():
            if self.anti_windup == "clamp":
                inc = ~(sat & (e * u_unsat > 0.0))
                new_i = np.where(inc, self.integral + e * t, self.integral)
            elif self.anti_windup == "back_calculation":
                with np.errstate(all="ignore"):
                    new_i = self.integral + t * (e + (u - u_unsat) / (ki * self.tt))
            else:
                new_i = self.integral + e * t
            self.integral = np.where(has_i, new_i, self.integral)
        self.u = u
        return [u] * self.n

    def record_applied(self, out: list[Arr], changed: Any) -> None:
        """Back-calculation with the applied torque (only for cases whose output changed)."""
        applied = out[-1]
        if self.anti_windup == "back_calculation":
            ki = self.ki
            with np.errstate(all="ignore"):
                new_i = self.integral + self.t * (applied - self.u) / (ki * self.tt)
            self.integral = np.where(changed & (np.asarray(ki) > 0.0), new_i, self.integral)
        self.u = np.where(changed, applied, self.u)
