"""Generated straight-line code for :meth:`hil.adaptive.rls.Rls.update`.

:func:`update_source` writes the whole update of eqs. (38)-(41) (dead zone, covariance band,
projection, the non-finite checks) for one parameter count as scalar code, and
:func:`generated_update` compiles it with :func:`exec`. ``Rls(..., unroll=False)`` runs the
generic list code instead, and ``rls.generated`` says which one runs; both give identical
floats (tests/test_perf_equivalence.py), and tests/test_codegen_snapshots.py keeps the
emitted source under review.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, cast

if TYPE_CHECKING:
    from hil.adaptive.rls import Rls

__all__ = ["UNROLL_MAX", "GeneratedUpdate", "generated_update", "update_source"]

#: Largest parameter count for which the update runs as unrolled scalar code.
UNROLL_MAX = 12

#: The generated update: ``update(rls, y, xi) -> ε``.
GeneratedUpdate = Callable[["Rls", float, Sequence[float]], float]


def update_source(size: int, bounded: tuple[int, ...]) -> str:
    """Source of straight-line scalar code for the whole :meth:`Rls.update`, ``size`` parameters.

    The interpreter overhead per arithmetic operation is what a 4-6 parameter RLS costs in
    Python; one generated function (built once per size and set of projected entries, like
    :func:`collections.namedtuple` does) with every entry of θ, P and Pξ in a local roughly
    halves it. It performs exactly the operations of the generic list code in
    :meth:`Rls.update`, in the same order (eqs. 38-41, dead zone, band, projection), so both
    give identical floats; a test checks they agree. ``x - x != 0.0`` is the finiteness test
    (true exactly for inf and NaN).
    """
    ks = range(size)
    xs = "".join(f"x{k}, " for k in ks)
    ts = "".join(f"t{k}, " for k in ks)
    rows = "".join(f"r{k}, " for k in ks)
    ln = [
        "def update(self, y, xi):",
        f"    {xs}= xi",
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
        "    self.p = new_p",
        "    self.trace_p = trace",
        "    self.updates += 1",
        "    return eps",
    ]
    return "\n".join(ln)


@functools.cache
def generated_update(size: int, bounded: tuple[int, ...]) -> GeneratedUpdate:
    """Compile :func:`update_source` (once per size and set of projected entries)."""
    namespace: dict[str, object] = {}
    exec(update_source(size, bounded), namespace)  # the source is built from integers only
    return cast(GeneratedUpdate, namespace["update"])
