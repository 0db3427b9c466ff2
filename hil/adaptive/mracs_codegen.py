"""Generated straight-line code for :meth:`hil.adaptive.mracs.NDelayMracs.step_list`.

The interpreter overhead per arithmetic operation is what a small MRACS costs in Python. For
the common structures (adaptive with the generated RLS update of
:mod:`hil.adaptive.rls_codegen`, m = 0, no computational delay, no Ω or an Ω with real zeros)
:func:`generate_step` writes one function in which everything fixed at construction is a
float literal and every signal a local, and compiles it with :func:`exec` (the source is
built from integers and float literals only). It performs exactly the floating-point
operations of the generic code, in the same order, so both give identical floats;
tests/test_perf_equivalence.py checks them against each other and
tests/test_codegen_snapshots.py keeps the emitted source under review.

The law chooses: ``NDelayMracs(..., generated=False)`` runs the generic code only, and
``law.generated`` says whether the generated step is in use.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

from hil.adaptive.structure import MracsStructure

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
    if rls is None:
        return "fixed gains (adaptive = false)"
    if rls.unroll is False or rls.size > 12:
        return "the estimator has no generated update"
    if st.m != 0:
        return f"m = {st.m}: B̂_jN is cancelled by a recursion"
    if st.computational_delay_periods != 0:
        return "computational_delay_periods > 0"
    if st.load is not None:
        return "load terms"
    if st.feedback is not None:
        return "observer / rolloff / integral (the generalised eq. 44)"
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
    a_st = st.a_star
    a_pad = st.a_star_pad
    b_st = st.b_star
    g0 = st.g0
    L: list[str] = ["def fast(self, y, y_m_ahead):"]

    def emit(line: str, ind: int = 1) -> None:
        L.append("    " * ind + line)

    emit("y = float(y)")
    emit("y_m_ahead = float(y_m_ahead)")
    emit("rls = self.rls")
    emit("if (y - y != 0.0 or y_m_ahead - y_m_ahead != 0.0 or rls.frozen or not self._started"
         " or self._skip_updates or self.hold_adaptation):")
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
        bl = [_lit(x) for x in st.b_l_norm[j]]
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
    fe = st.from_est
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
    gs = [f"g{j}_{i}" for j in range(n) for i in range(len_g)] if od.active else []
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
    acc = _dot0([_lit(x) for x in a_st], new_ym) + " - " + _dot0(ds, new_y)
    emit(f"acc = {acc}")
    if d >= 2:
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
    return "\n".join(L).replace("(1.0) * ", "").replace(" * (1.0)", "").replace(" / (1.0)", "")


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
