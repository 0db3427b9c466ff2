"""Generated straight-line code for :meth:`hil.adaptive.mracs.NDelayMracs.step_list`.

The interpreter overhead per arithmetic operation is what a small MRACS costs in Python. For
the structures that ship (m = 0, no computational delay, no Ω or an Ω with real zeros;
adaptive with the generated RLS update of :mod:`hil.adaptive.rls_codegen` or fixed gains;
with or without load terms, the excitation and sliding gates, the generalised feedback
design and the bumpless bias transfer) :func:`generate_step` writes one function in which
everything fixed at construction is a float literal and every signal a local, and compiles
it with :func:`exec` (the source is built from integers and float literals only). It reads
the law only through its public :class:`hil.adaptive.structure.MracsStructure`; what it does
not cover, :func:`refusal` names, and the law then runs the generic code
(``law.generated_refusal``). The step performs exactly the floating-point operations of the
generic code, in the same order, so both give identical floats (the generic ``sum`` of a map
is written ``(0.0 + a * b + ...)``: CPython 3.11's plain left-to-right float sum);
tests/test_perf_equivalence.py checks them against each other for every shipped law and
tests/test_codegen_snapshots.py keeps the emitted source under review.

The law chooses: ``NDelayMracs(..., generated=False)`` (or ``law.use_generated(False)``)
runs the generic code only, and ``law.generated`` says whether the generated step is in use.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

from hil.adaptive.rls_codegen import refusal as rls_refusal
from hil.adaptive.structure import FeedbackStructure, MracsStructure

__all__ = ["GeneratedStep", "generate_step", "refusal", "step_source"]

def _lit(x: float) -> str:
    """A float as an exact Python literal (repr round-trips), parenthesized."""
    return f"({float(x)!r})"


def _dot0(coeffs: Sequence[str], values: Sequence[str]) -> str:
    """``sum(map(mul, coeffs, values))`` as straight-line code: same operations, same order.

    ``sum`` of floats starts from the int 0, i.e. computes ((0.0 + c0 v0) + c1 v1) + ...
    """
    terms = [f"{c} * {v}" for c, v in zip(coeffs, values, strict=False)]
    return "(0.0 + " + " + ".join(terms) + ")" if terms else "0"


#: The generated step: ``fast(law, y, y_m_ahead) -> [u_1..u_n]`` (``law`` the
#: :class:`hil.adaptive.mracs.NDelayMracs` whose structure it was generated from).
GeneratedStep = Callable[[Any, float, float], list[float]]


def refusal(st: MracsStructure) -> str | None:
    """Why this structure has no generated step (None: :func:`step_source` covers it).

    A law whose structure is refused runs the generic code (``law.generated`` is False and
    ``law.generated_refusal`` holds this reason): the generator never writes a step that
    would compute a different law.
    """
    rls = st.rls
    if rls is not None and rls_refusal(rls) is not None:
        return f"the estimator has no generated update ({rls_refusal(rls)})"
    if st.m != 0:
        return f"m = {st.m}: B̂_jN is cancelled by a recursion"
    if st.computational_delay_periods != 0:
        return "computational_delay_periods > 0"
    if st.load is not None and st.load.sliding_gate and st.len_y < 2:
        return "the sliding gate needs two past outputs"
    od = st.omega_design
    if od.active and not od.real:
        return "an omega with complex zeros"
    return None


def step_source(st: MracsStructure) -> str | None:
    """Source of the straight-line :meth:`NDelayMracs.step_list` for this structure, or None
    (:func:`refusal` says why).

    Built for the common configurations (adaptive with the generated RLS update, m = 0, no
    computational delay, no Ω or Ω with real zeros, eq. (44) as printed: no observer,
    roll-off or integral action); everything fixed at construction
    (B_jL/s, A*, B*, the Ω-design constants, the normalization) is a literal, every signal
    a local. It performs exactly the floating-point operations of the generic code
    (:meth:`NDelayMracs._step_generic`, :meth:`NDelayMracs._update_controller`,
    :meth:`hil.design.zero_assignment.ClosedFormInputDifference.compensators`) in the same
    order, so both give identical floats (``sum`` of a map becomes ``0.0 + a + b ...``);
    tests/test_perf_equivalence.py checks them against each other. Rare paths (first period,
    non-finite data, a frozen or held estimator, the updates skipped after a lost measurement)
    run the generic code. The controller design (44),
    (33) is cached keyed on the identity of ``_ctrl_theta`` and written back to the generic
    attributes only when they are read (``_design_stale``).
    """
    if refusal(st) is not None:
        return None
    od = st.omega_design
    n, nd, d = st.n, st.nd, st.delay_periods
    shared = st.shared_b_n
    n_b = st.n_b
    size = nd + n_b
    len_u, len_w, len_y = st.len_u, st.len_w, st.len_y
    len_ym, len_v, len_d, len_g = st.len_ym, st.len_v, st.len_d, st.len_g
    a_pad = st.a_star_pad
    b_st = st.b_star
    g0 = st.g0
    adaptive = st.rls is not None
    load = st.load
    fb = st.feedback
    n_base = st.n_base
    nth = st.n_theta
    L: list[str] = ["def fast(self, y, y_m_ahead):"]

    def emit(line: str, ind: int = 1) -> None:
        L.append("    " * ind + line)

    emit("y = float(y)")
    emit("y_m_ahead = float(y_m_ahead)")
    if adaptive:
        emit("rls = self.rls")
        emit("if (y - y != 0.0 or y_m_ahead - y_m_ahead != 0.0 or rls.frozen"
             " or not self._started or self._skip_updates or self.hold_adaptation):")
    else:
        emit("if (y - y != 0.0 or y_m_ahead - y_m_ahead != 0.0 or not self._started"
             " or self._skip_updates):")
    emit("return self._step_generic(y, y_m_ahead)", 2)
    # 1. commit the applied inputs, filter by B_jL / s
    emit("pend = self._pending")
    emit("W = self._w")
    if load is not None:
        emit("LT = self.load")
        emit("REG = LT._reg")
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
        bl = [_lit(x) for x in st.b_l_norm[j]]
        emit(f"wn = {_dot0(bl, new_u)}", 2)
        emit(f"wh = W[{j}]", 2)
        for k in range(len_w - 1, 0, -1):
            emit(f"wh[{k}] = wh[{k - 1}]", 2)
        emit("wh[0] = wn", 2)
    if load is not None:
        # LoadTerms.commit: φ_k history, then filt = (0.0 + Σ_1) + Σ_2 ... (its += order)
        emit("PHI = LT._phi", 2)
        emit("LP = LT._pending", 2)
        for k in range(len(load.terms)):
            emit(f"ph = PHI[{k}]", 2)
            olds = [f"f{i}" for i in range(load.len_phi)]
            emit("".join(f"{o}, " for o in olds) + "= ph", 2)
            emit(f"fn = LP[{k}]", 2)
            new_ph = ["fn", *olds[: load.len_phi - 1]]
            for i in range(load.len_phi - 1, -1, -1):
                emit(f"ph[{i}] = {new_ph[i]}", 2)
            filt = "0.0"
            for blk in load.bl_norm:
                filt = f"({filt} + {_dot0([_lit(x) for x in blk], new_ph)})"
            emit(f"reg = REG[{k}]", 2)
            for i in range(d - 1, 0, -1):
                emit(f"reg[{i}] = reg[{i - 1}]", 2)
            emit(f"reg[0] = {filt}", 2)
    # 2. regressor (37) and the estimator
    emit("yh = self._y")
    ys = [f"y{k}" for k in range(len_y)]
    emit("".join(f"{v}, " for v in ys) + "= yh")
    xi = [f"-y{k}" for k in range(nd)]
    if shared:
        xi.append("(0.0 + " + " + ".join(f"W[{j}][{d - 1}]" for j in range(n)) + ")")
    else:
        xi += [f"W[{j}][{d - 1}]" for j in range(n)]
    if load is not None:
        xi += [f"REG[{k}][{d - 1}]" for k in range(len(load.terms))]
    fe = st.from_est
    if not adaptive:
        # fixed gains: θ = θ(0); the error of the regression in eq. (36) units
        for k in range(nth):
            emit(f"x{k} = {xi[k]}")
        th0 = st.theta0
        raw = [f"x{k} * {_lit(st.to_est[k])}" for k in range(nth)]
        emit(f"self.prediction_error = y - {_dot0([_lit(t) for t in th0], raw)}")
        for k in range(nth):
            emit(f"th{k} = {_lit(th0[k])}")
    elif load is None:
        emit("self.prediction_error = rls._fused(rls, y, [" + ", ".join(xi) + "])")
    else:
        for k in range(nth):
            emit(f"x{k} = {xi[k]}")
        emit("xi = [" + ", ".join(f"x{k}" for k in range(nth)) + "]")
        rst = st.rls
        assert rst is not None
        # the filter-only period of the generic code: the filter sees it, ε = y − θ̂ᵀξ
        # (Rls.advance_filter's generated function, called directly)
        skip_lines = (["rls._advance(rls, y, xi)"] if rst.filtered else []) + [
            "E = rls.theta",
            "self.prediction_error = y - "
            + _dot0([f"E[{k}]" for k in range(nth)], [f"x{k}" for k in range(nth)]),
        ]
        ind = 1
        if load.sliding_gate:  # LoadTerms.sliding (the history before this period's y)
            step = load.friction_velocity * load.period_s
            ci = load.terms.index("coulomb")
            emit(f"if (abs(y - y0) >= {_lit(step)} and abs(y0 - y1) >= {_lit(step)})"
                 f" or REG[{ci}][{d - 1}] == 0.0:")
            ind = 2
        gate_v = load.excitation_velocity > 0.0
        if load.excitation_acc > 0.0:  # LoadTerms.free_entries: the load terms only
            emit(f"if max(LT._acc) < {_lit(load.excitation_acc)}:", ind)
            if st.bumpless:
                for line in skip_lines:
                    emit(line, ind + 1)
            else:
                free = [n_base + k for k in range(len(load.terms))]
                emit(f"self.prediction_error = rls.update(y, xi, {free!r}, "
                     f"{_lit(load.load_gain)})", ind + 1)
            if gate_v:  # free_entries == []: the velocity gate, no update at all
                emit("elif LT._slow > 0:", ind)
                for line in skip_lines:
                    emit(line, ind + 1)
            emit("else:", ind)
            emit("self.prediction_error = rls._fused(rls, y, xi)", ind + 1)
        elif gate_v:
            emit("if LT._slow > 0:", ind)
            for line in skip_lines:
                emit(line, ind + 1)
            emit("else:", ind)
            emit("self.prediction_error = rls._fused(rls, y, xi)", ind + 1)
        else:
            emit("self.prediction_error = rls._fused(rls, y, xi)", ind)
        if load.sliding_gate:
            emit("else:")
            for line in skip_lines:
                emit(line, 2)
    if adaptive:
        emit("est = rls.theta")
        emit("redesign = est is not self._est_seen")
        emit("if redesign:")
        emit("self._est_seen = est", 2)
        emit("".join(f"e{k}, " for k in range(nth)) + "= est", 2)
        for k in range(nth):
            emit(f"th{k} = e{k} * {_lit(fe[k])}", 2)
        emit("theta = [" + ", ".join(f"th{k}" for k in range(nth)) + "]", 2)
        emit("self._theta_cur = theta", 2)
        if load is not None:  # the load torque and the bias transfer read θ every period
            emit("else:")
            emit("theta = self._theta_cur", 2)
            emit("".join(f"th{k}, " for k in range(nth)) + "= theta", 2)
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
    bs = [f"th{k}" for k in range(nd, size)]
    if adaptive:
        emit("if redesign:")
        emit("bsum = (0.0 + " + " + ".join(bs) + ")", 2)
        emit("ok = " + " and ".join(f"{b} != 0.0" for b in bs) + " and bsum - bsum == 0.0", 2)
        emit("self.unstable_zero = not ok", 2)
        emit("if not ok:", 2)
        emit("self.unstable_zero_events += 1", 3)
        emit("if ok or self.on_unstable_zero == 'flag':", 2)
        emit("self._ctrl_theta = theta", 3)
        emit("self._design_stale = True", 3)
    # controller design from _ctrl_theta, cached on its identity
    if fb is not None:
        len_l = fb.n_l + len(fb.h_r) - 1
        n_dd = fb.n_d + len(fb.h_s) - 1
        ds = [f"D{k}" for k in range(n_dd)]
        lbs = [f"lb{k}" for k in range(len_l + len(b_st) - 1)]
    else:
        ds = [f"D{k}" for k in range(len_d)]
        lbs = [f"lb{k}" for k in range(d + len(b_st) - 1)] if d >= 2 else []
    gs = [f"g{j}_{i}" for j in range(n) for i in range(len_g)] if od.active else []
    bns = [f"bn{j}" for j in range(n)]
    fd = ds + lbs + gs + bns + ["gbad"]
    emit("ct = self._ctrl_theta")
    emit("if ct is self._fd_src:")
    emit("".join(f"{v}, " for v in fd) + "= self._fd", 2)
    emit("else:")
    emit("".join(f"c{k}, " for k in range(nth)) + "= ct", 2)
    a_names = [f"c{k}" for k in range(nd)]
    for j in range(n):
        emit(f"bn{j} = c{nd if shared else nd + j}", 2)
    if fb is not None:
        _emit_feedback_solve(emit, fb, d, a_names, ds, lbs, b_st)
    elif d == 1:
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
    if od.active:
        # eq. (33) closed form at each real zero x_k of Ω (see ClosedFormInputDifference)
        ind = 2
        q = len(od.rx)
        for k, x in enumerate(od.rx):
            for j in range(n):
                if x == 1.0:
                    emit(f"bat{k}_{j} = 0.0 + bn{j}", ind)
                else:
                    emit(f"bat{k}_{j} = 0.0 * {_lit(x)} + bn{j}", ind)
            ip = od.rinvp[k]
            emit(
                f"den{k} = " + _dot0([f"bat{k}_{j}" for j in range(n)], [_lit(v) for v in ip]), ind
            )
            emit(f"if den{k} == 0.0 or den{k} - den{k} != 0.0:", ind)
            emit("gbad = True", ind + 1)
            emit("else:", ind)
            ind += 1
            emit(f"cc{k} = {_lit(od.rnum[k])} / den{k}", ind)
            for j in range(n):
                emit(
                    f"tau{k}_{j} = (cc{k} * bat{k}_{j} - {_lit(od.rg0[k][j])}) * {_lit(ip[j])}",
                    ind,
                )
        for j in range(n):
            for i in range(len_g):
                expr = _lit(od.g0_pad[j][i])
                for k in range(q):
                    expr = f"({expr} + {_lit(od.rq_pad[j][k][i])} * tau{k}_{j})"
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
    if load is not None:
        if st.shared_b_n:
            beta = f"th{nd}"
        else:
            beta = (_dot0([f"th{nd + j}" for j in range(n)], [_lit(w) for w in load.weights])
                    + f" / {_lit(load.kappa)}")
        emit(f"beta = {beta}")
    if st.bumpless:
        # NDelayMracs._transfer_bias: τ̂_b moved by Δ: the integrator's state moves by Δ
        emit(f"tau = th{st.bias_index} / beta if beta != 0.0 else 0.0")
        emit("if tau - tau != 0.0:")
        emit("tau = 0.0", 2)
        emit("delta = tau - self._tau_b")
        emit("if delta != 0.0:")
        emit("self._tau_b = tau", 2)
        terms = []
        for j in range(n):
            sum_g0 = _lit(sum(g0[j]))  # Python's own sum of the same floats: the same float
            if od.active:
                emit("if gbad:", 2)
                emit(f"sg{j} = {sum_g0}", 3)
                emit("else:", 2)
                emit(f"sg{j} = (0.0 + " + " + ".join(f"g{j}_{i}" for i in range(len_g)) + ")", 3)
            else:
                emit(f"sg{j} = {sum_g0}", 2)
            terms.append(f"sg{j} / bn{j}")
        emit(f"gain = (0.0 + {' + '.join(terms)}) / {n}", 2)
        emit("if gain != 0.0:", 2)
        emit("shift = delta / gain", 3)
        emit("if shift - shift == 0.0:", 3)
        for v in vs:
            emit(f"{v} = {v} + shift", 4)
    acc = _dot0([_lit(x) for x in st.ref_poly], new_ym) + " - " + _dot0(ds, new_y)
    emit(f"acc = {acc}")
    if d >= 2 or fb is not None:
        if len(lbs) > 1:
            emit(f"acc -= {_dot0(lbs[1:], vs)}")
        emit("v = acc / lb0")
    else:
        lb_c = st.lb
        if len(lb_c) > 1:
            emit(f"acc -= {_dot0([_lit(x) for x in lb_c[1:]], vs)}")
        emit(f"v = acc / {_lit(lb_c[0])}")
    new_v = ["v", *vs[: len_v - 1]]
    for k in range(len_v - 1, -1, -1):
        emit(f"vh[{k}] = {new_v[k]}")
    emit("self.v = v")
    if load is not None:
        # LoadTerms.torque: φ(i) from the reference velocity, −Σ ĉ_k φ_k / β
        per = _lit(load.period_s)
        emit(f"vr = ({new_ym[0]} - {new_ym[1]}) / {per}")
        if load.excitation_velocity > 0.0:  # LoadTerms._velocity_gate
            emit(f"if abs(vr) < {_lit(load.excitation_velocity)}:")
            emit(f"LT._slow = {int(load.excitation_hold)}", 2)
            emit("elif LT._slow > 0:")
            emit("LT._slow -= 1", 2)
        if load.excitation_acc > 0.0:
            emit("LA = LT._acc")
            emit("LA.pop()")
            emit(f"LA.insert(0, abs(vr - LT._v_prev) / {per})")
            emit("LT._v_prev = vr")
        emit("LP = LT._pending")
        for k, term in enumerate(load.terms):
            if term == "bias":
                emit(f"LP[{k}] = 1.0")
            elif term == "coulomb":  # LoadTerms.coulomb_width, then smooth_sign
                fv = load.friction_velocity
                if load.friction_stop_ratio != 1.0:
                    emit("prev = LT._v_stop_prev")
                emit("LT._v_stop_prev = vr")  # the generic code's state, kept equal
                if load.friction_stop_ratio != 1.0:
                    # the generic code's floats: SLOWING × ε and ε × ratio (the structure's)
                    emit(f"if abs(vr) < abs(prev) - {_lit(load.stop_threshold)}:")
                    emit(f"sv = vr / {_lit(load.stop_width)}", 2)
                    emit("else:")
                    emit(f"sv = vr / {_lit(fv)}", 2)
                else:
                    emit(f"sv = vr / {_lit(fv)}")
                emit(f"LP[{k}] = 1.0 if sv > 1.0 else (-1.0 if sv < -1.0 else sv)")
            else:
                emit(f"LP[{k}] = vr")
        dot = _dot0([f"th{n_base + k}" for k in range(len(load.terms))],
                    [f"LP[{k}]" for k in range(len(load.terms))])
        emit(f"comp = 0.0 if beta == 0.0 or beta - beta != 0.0 else -{dot} / beta")
    # 5. feedforward zero assignment (42), m = 0: u_j = (G_j v) / b_j0
    for j in range(n):
        g0s = _dot0([_lit(x) for x in g0[j]], new_v)
        if od.active:
            emit("if gbad:")
            emit(f"s{j} = {g0s}", 2)
            emit("else:")
            emit(f"s{j} = {_dot0([f'g{j}_{i}' for i in range(len_g)], new_v)}", 2)
        else:
            emit(f"s{j} = {g0s}")
    emit("lim = self.input_limit")
    emit("sat = False")
    for j in range(n):
        emit(f"u{j} = s{j} / bn{j}" + (" + comp" if load is not None else ""))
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
    return "\n".join(L).replace("(1.0) * ", "").replace(" * (1.0)", "").replace(" / (1.0)", "")


def _pmul_src(xs: Sequence[str], hs: Sequence[str]) -> list[str]:
    """:func:`hil.design.poly.pmul_floats` of two coefficient lists as expressions: each
    output coefficient ``(0.0 + x_i h_k) + ...`` in ascending i, its order."""
    out = ["0.0"] * (len(xs) + len(hs) - 1)
    for i, x in enumerate(xs):
        for k, h in enumerate(hs):
            out[i + k] = f"({out[i + k]} + {x} * {h})"
    return out


def _emit_feedback_solve(
    emit: Callable[[str, int], None],
    fb: FeedbackStructure,
    d: int,
    a_names: Sequence[str],
    ds: Sequence[str],
    lbs: Sequence[str],
    b_st: Sequence[float],
) -> None:
    """:meth:`NDelayMracs._solve_feedback` and the L B* of ``_update_controller`` as
    scalar code, the same operations in the same order (see there); ``self._fb_good``
    keeps the last solved design for the singular case, as the generic code does."""
    h_r = [_lit(x) for x in fb.h_r]
    h_s = list(fb.h_s)
    k_s = len(h_s) - 1
    n_l, n_d = fb.n_l, fb.n_d
    size = n_l + n_d
    ar = _pmul_src(["1.0", *a_names], h_r)
    na = len(ar)
    for j, e in enumerate(ar):
        emit(f"ar{j} = {e}", 2)
    poly = list(fb.poly) + [0.0] * (size - len(fb.poly))
    for i in range(size):
        emit(f"rm{i} = {_lit(poly[i])}", 2)
    ell = [f"el{k}" for k in range(n_l)]
    for k in range(d):  # 1. power-series division
        emit(f"el{k} = rm{k}", 2)
        for j in range(1, na):
            if k + j < size:
                emit(f"rm{k + j} = rm{k + j} - el{k} * ar{j}", 2)
    q = [f"rm{d + i}" for i in range(size - d)]
    len_l = n_l + len(fb.h_r) - 1
    ind = 2
    if k_s:  # 2. the conditions at z^-1 = -1 (_at_minus_one, _slope_at_minus_one)
        def at_m1(p: Sequence[str]) -> str:
            expr = "0.0"
            for i, c in enumerate(p):
                expr = f"({expr} {'-' if i % 2 else '+'} {c})"
            return expr

        def slope_m1(p: Sequence[str]) -> str:
            expr = "0.0"
            for i in range(1, len(p)):
                expr = f"({expr} {'-' if i % 2 == 0 else '+'} {i} * {p[i]})"
            return expr

        emit(f"am1 = {at_m1([f'ar{j}' for j in range(na)])}", 2)
        emit("if am1 == 0.0 or am1 - am1 != 0.0:", 2)  # no solution: the last design
        emit("FL, FD = self._fb_good", 3)
        emit("".join(f"L{k}, " for k in range(len_l)) + "= FL", 3)
        emit("".join(f"{v}, " for v in ds) + "= FD", 3)
        emit("else:", 2)
        ind = 3
        emit(f"sq = {at_m1(q)} / am1", ind)
        if k_s == 1:
            hi = ["sq"]
        else:
            emit(f"sl1 = ({slope_m1(q)} - {slope_m1([f'ar{j}' for j in range(na)])} * sq)"
                 " / am1", ind)
            emit("sl0 = sq + sl1", ind)
            hi = ["sl0", "sl1"]
        for t, lt in enumerate(hi):
            emit(f"el{d + t} = {lt}", ind)
            for j in range(na):
                emit(f"{q[t + j]} = {q[t + j]} - el{d + t} * ar{j}", ind)
    for i in range(n_d):  # 3. D' = Q / H_S from the lowest power
        expr = q[i]
        for t in range(1, k_s + 1):
            if i - t >= 0:
                expr = f"({expr} - {_lit(h_s[t])} * dp{i - t})"
        emit(f"dp{i} = {expr}", ind)
    for k, e in enumerate(_pmul_src(ell, h_r)):
        emit(f"L{k} = {e}", ind)
    for k, e in enumerate(_pmul_src([f"dp{i}" for i in range(n_d)], [_lit(x) for x in h_s])):
        emit(f"{ds[k]} = {e}", ind)
    emit("self._fb_good = ([" + ", ".join(f"L{k}" for k in range(len_l)) + "], ["
         + ", ".join(ds) + "])", ind)
    for k, e in enumerate(_pmul_src([f"L{k}" for k in range(len_l)],
                                    [_lit(x) for x in b_st])):
        emit(f"{lbs[k]} = {e}", 2)


def generate_step(st: MracsStructure) -> GeneratedStep | None:
    """Compile :func:`step_source` for this structure; None where :func:`refusal` says."""
    src = step_source(st)
    if src is None:
        return None
    namespace: dict[str, object] = {}
    exec(src, namespace)  # built from integers and float literals only
    fn = cast(GeneratedStep, namespace["fast"])
    fn.__doc__ = src  # the generated source, for inspection
    return fn
