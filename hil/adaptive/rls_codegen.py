"""Generated straight-line code for :meth:`hil.adaptive.rls.Rls.update`.

:func:`update_source` writes the whole update of eqs. (38)-(41) (dead zone, covariance band,
projection, the non-finite checks, and the robust options: regressor filter, random walk,
covariance resetting) for one parameter count as scalar code, and :func:`generated_update`
compiles it with :func:`exec`. :func:`update_for` does so from the estimator's public
:class:`hil.adaptive.structure.RlsStructure` (and :func:`refusal` names why it does not).
``Rls(..., unroll=False)`` runs the generic list code instead, and ``rls.generated`` says
which one runs; both give identical floats (tests/test_perf_equivalence.py), and
tests/test_codegen_snapshots.py keeps the emitted source under review.

Bit for bit: the generic code's ``sum`` of floats is the plain left-to-right sum of
CPython 3.11 (the project's Python; 3.12 made ``sum`` of floats compensated), written here
as ``a + b + c``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, cast

from hil.adaptive.structure import RlsStructure

__all__ = [
    "UNROLL_MAX",
    "FilterAdvance",
    "GeneratedUpdate",
    "filter_source",
    "generated_filter",
    "generated_update",
    "refusal",
    "source_for",
    "update_for",
    "update_source",
]

#: Largest parameter count for which the update runs as unrolled scalar code.
UNROLL_MAX = 12

#: The generated update: ``update(rls, y, xi) -> ε`` (``rls`` a :class:`hil.adaptive.rls.Rls`).
GeneratedUpdate = Callable[[Any, float, Sequence[float]], float]
#: The generated regressor filter step: ``advance(rls, y, xi) -> None``.
FilterAdvance = Callable[[Any, float, Sequence[float]], None]


def _lit(x: float) -> str:
    """A float as an exact Python literal (repr round-trips), parenthesized."""
    return f"({float(x)!r})"


def _filter_lines(size: int, pole: float, ind: str) -> list[str]:
    """:meth:`Rls.filtered` as scalar code on the locals ``y``, ``x0``.. (replaced by the
    filtered values): F1 = c F1 + (1 - c) v, F2 = c F2 + (1 - c) F1, entry by entry, in the
    generic code's order; nothing moves when ``sum([y, *xi])`` is not finite."""
    c, g = _lit(pole), _lit(1.0 - pole)
    vals = ["y", *(f"x{k}" for k in range(size))]
    fa = [f"fa{k}" for k in range(size + 1)]
    fb = [f"fb{k}" for k in range(size + 1)]
    ln = [
        f"{ind}fs = " + " + ".join(vals),
        f"{ind}if fs - fs == 0.0:",
        f"{ind}    " + "".join(f"{v}, " for v in fa) + "= self._f1",
        f"{ind}    " + "".join(f"{v}, " for v in fb) + "= self._f2",
    ]
    for k, v in enumerate(vals):
        ln.append(f"{ind}    {fa[k]} = {c} * {fa[k]} + {g} * {v}")
    for k in range(size + 1):
        ln.append(f"{ind}    {fb[k]} = {c} * {fb[k]} + {g} * {fa[k]}")
    ln += [
        f"{ind}    self._f1 = [" + ", ".join(fa) + "]",
        f"{ind}    self._f2 = [" + ", ".join(fb) + "]",
        f"{ind}    " + ", ".join(vals) + " = " + ", ".join(fb),
    ]
    return ln


def filter_source(size: int, pole: float) -> str:
    """Source of the regressor filter's step alone (:meth:`Rls.advance_filter`)."""
    xs = "".join(f"x{k}, " for k in range(size))
    return "\n".join(["def advance(self, y, xi):", f"    {xs}= xi",
                      *_filter_lines(size, pole, "    ")])


@functools.cache
def generated_filter(size: int, pole: float) -> FilterAdvance:
    """Compile :func:`filter_source` (once per size and pole)."""
    namespace: dict[str, object] = {}
    exec(filter_source(size, pole), namespace)  # built from integers and float literals only
    return cast(FilterAdvance, namespace["advance"])


def refusal(structure: RlsStructure) -> str | None:
    """Why this estimator has no generated update (None: it has one)."""
    if not structure.unroll:
        return "unroll=False"
    if structure.size > UNROLL_MAX:
        return f"{structure.size} parameters, more than UNROLL_MAX = {UNROLL_MAX}"
    return None


def _arguments(
    structure: RlsStructure,
) -> tuple[int, tuple[int, ...], float, tuple[tuple[int, float], ...], bool, int,
           tuple[tuple[float, ...], ...] | None]:
    """The arguments of :func:`update_source` / :func:`generated_update` for a structure."""
    walk = tuple((k, structure.random_walk[k]) for k in structure.walk)
    resetting = structure.reset_error > 0.0
    return (structure.size, structure.bounded, structure.filter_pole, walk, resetting,
            structure.reset_periods, structure.p0 if resetting else None)


def source_for(structure: RlsStructure) -> str | None:
    """:func:`update_source` of this estimator's structure, None where :func:`refusal` says."""
    return None if refusal(structure) is not None else update_source(*_arguments(structure))


def update_for(structure: RlsStructure) -> GeneratedUpdate | None:
    """The generated update of this estimator's structure, None where :func:`refusal` says."""
    if refusal(structure) is not None:
        return None
    return generated_update(*_arguments(structure))


def update_source(
    size: int,
    bounded: tuple[int, ...],
    filter_pole: float = 0.0,
    walk: tuple[tuple[int, float], ...] = (),
    resetting: bool = False,
    reset_periods: int = 1,
    p0: tuple[tuple[float, ...], ...] | None = None,
) -> str:
    """Source of straight-line scalar code for the whole :meth:`Rls.update`, ``size`` parameters.

    The interpreter overhead per arithmetic operation is what a 4-6 parameter RLS costs in
    Python; one generated function (built once per size and set of projected entries, like
    :func:`collections.namedtuple` does) with every entry of θ, P and Pξ in a local roughly
    halves it. It performs exactly the operations of the generic list code in
    :meth:`Rls.update`, in the same order (eqs. 38-41, dead zone, band, projection), so both
    give identical floats; a test checks they agree. ``x - x != 0.0`` is the finiteness test
    (true exactly for inf and NaN).

    The robust options, each only when on (off, the source is the plain update's):
    ``filter_pole`` runs the regressor filter on y and ξ first (:meth:`Rls.filtered`),
    ``walk`` adds Q_k to the diagonal of the new P after the forgetting (before its
    trace), ``resetting`` runs covariance resetting after the projection, as the generic
    code does (window ``reset_periods``); with ``p0`` given, the reset P is built from its
    literals and its trace is the literal Python's own ``sum`` gives (the same floats as
    the generic copy of P(0) and its ``sum``), else copied from ``self._p0`` at run time.
    """
    ks = range(size)
    xs = "".join(f"x{k}, " for k in ks)
    ts = "".join(f"t{k}, " for k in ks)
    rows = "".join(f"r{k}, " for k in ks)
    ln = [
        "def update(self, y, xi):",
        f"    {xs}= xi",
    ]
    if filter_pole > 0.0:
        ln += _filter_lines(size, filter_pole, "    ")
    ln += [
        "    theta = self.theta",
        f"    {ts}= theta",
        "    p = self.p",
        f"    {rows}= p",
    ]
    for r in ks:
        ln.append("    " + "".join(f"a{r}_{c}, " for c in ks) + f"= r{r}")
    for r in ks:
        ln.append(f"    q{r} = " + " + ".join(f"a{r}_{c} * x{c}" for c in ks))
    ln += [
        "    eps = y - (" + " + ".join(f"t{k} * x{k}" for k in ks) + ")",
        "    xpx = " + " + ".join(f"x{k} * q{k}" for k in ks),
        "    self.epsilon = eps",
        "    if self.frozen:",
        "        return eps",
        "    if eps - eps != 0.0:",
        "        self._nonfinite('non-finite measurement or regressor')",
        "        return eps",
        "    if xpx - xpx != 0.0:",
        "        self._nonfinite('regressor too large: xi^T P xi overflows')",
        "        return eps",
        "    in_dead_zone = abs(eps) <= self.dead_zone",
        "    moved = not in_dead_zone",
        "    if in_dead_zone:",
        "        self.dead_zone_hits += 1",
        "    else:",
        "        g = eps / (1.0 + xpx)",
    ]
    for k in ks:
        ln.append(f"        t{k} = t{k} + q{k} * g")
    ln += [
        "        s = " + " + ".join(f"t{k}" for k in ks),
        "        if s - s != 0.0:",
        "            self._nonfinite('non-finite parameter estimate')",
        "            return eps",
        "    if self._p_moves and not (in_dead_zone and self.dead_zone_freezes_covariance):",
        "        lam1 = self.lambda1",
        "        lam2 = self.lambda2",
        "        c = lam2 / (lam1 + lam2 * xpx)",
        "        inv = 1.0 / lam1",
    ]
    for r in ks:
        ln.append(f"        cq{r} = c * q{r}")
    # x * 1.0 == x exactly: without forgetting (λ1 = 1) the scaling is skipped, as in the
    # generic code
    for scaled in (False, True):
        sc = " * inv" if scaled else ""
        ln.append("        else:" if scaled else "        if inv == 1.0:")
        for r in ks:
            ln.append(f"            d{r} = (a{r}_{r} - cq{r} * q{r}){sc}")
        for k, q_k in walk:  # P += diag(Q) after the forgetting, before the trace
            ln.append(f"            d{k} = d{k} + {_lit(q_k)}")
        out_rows = []
        for r in ks:
            out_rows.append(
                "["
                + ", ".join(f"d{r}" if c == r else f"(a{r}_{c} - cq{r} * q{c}){sc}" for c in ks)
                + "]"
            )
        ln.append("            new_p = [" + ", ".join(out_rows) + "]")
    ln += [
        "        trace = " + " + ".join(f"d{k}" for k in ks),
        "        if trace - trace != 0.0:",
        "            self._nonfinite('non-finite covariance')",
        "            return eps",
        "        if trace > self.trace_max or trace < self.trace_min:",
        "            new_p, trace = self._band(new_p, trace)",
        "    else:",
        "        new_p = p",
        "        trace = self.trace_p",
        "    if moved:",
    ]
    if bounded:
        ln += ["        lo = self._lo", "        hi = self._hi"]
        for k in bounded:
            ln += [
                f"        if t{k} < lo[{k}]:",
                f"            t{k} = lo[{k}]",
                "            self.projection_events += 1",
                f"        elif t{k} > hi[{k}]:",
                f"            t{k} = hi[{k}]",
                "            self.projection_events += 1",
            ]
    ln += [
        "        self.theta = [" + ", ".join(f"t{k}" for k in ks) + "]",
    ]
    if resetting:  # after the projection (the order of the attribute writes is free)
        ln += [
            "    e2 = self._err2",
            f"    e2 = e2 + {_lit(1.0 / int(reset_periods))} * (eps * eps - e2)",
            "    self._err2 = e2",
            "    rerr = self.reset_error",
            "    if e2 > rerr * rerr:",
            "        self._err2 = 0.0",
            "        self.covariance_resets += 1",
        ]
        if p0 is None:
            ln += [
                "        new_p = [list(row) for row in self._p0]",
                f"        trace = sum(new_p[k][k] for k in range({size}))",
            ]
        else:
            rows_src = ", ".join("[" + ", ".join(_lit(x) for x in row) + "]" for row in p0)
            ln += [
                f"        new_p = [{rows_src}]",
                f"        trace = {_lit(sum(p0[k][k] for k in range(size)))}",
            ]
    ln += [
        "    self.p = new_p",
        "    self.trace_p = trace",
        "    self.updates += 1",
        "    return eps",
    ]
    return "\n".join(ln)


@functools.cache
def generated_update(
    size: int,
    bounded: tuple[int, ...],
    filter_pole: float = 0.0,
    walk: tuple[tuple[int, float], ...] = (),
    resetting: bool = False,
    reset_periods: int = 1,
    p0: tuple[tuple[float, ...], ...] | None = None,
) -> GeneratedUpdate:
    """Compile :func:`update_source` (once per size, set of projected entries and options)."""
    namespace: dict[str, object] = {}
    src = update_source(size, bounded, filter_pole, walk, resetting, reset_periods, p0)
    exec(src, namespace)  # built from integers and float literals only
    return cast(GeneratedUpdate, namespace["update"])
