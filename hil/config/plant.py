"""``[plant]``: the controlled plant as a run file describes it.

``[plant]`` is either ``preset = "DMB1045"`` (a motor of :data:`firmware_sim.motor.PRESETS`;
options ``friction``, ``current_lag``, and the plant's own ``current_lag_s``, ``coulomb_nm``,
``viscous_nm_s_per_rad``, ``inertia_factor``, ``friction_factor``) or ``num``/``den``:
continuous G(s) coefficients in *descending* powers of s (as scipy takes them) plus
``dead_time_s``. Optional ``[plant.change]`` ``{at_s, num, den}`` switches G(s) at a time
(state-continuous), optional ``[plant.relocation]`` ``{tau_s}`` or ``{q, p}`` puts Sogo's
zero-relocation post-filter C(s) = (s − q)/(s − p) (Sogo eqs. 21–22) between the hold and the
plant. :mod:`hil.build.plant` builds the simulated plant from it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Annotated

from pydantic import AfterValidator, Field

from firmware_sim.motor import PRESETS
from hil.schema import Bool, Float, Floats, NonNegFloat, PosFloat, Str, section

__all__ = [
    "MOTOR_RELATIVE_DEGREE",
    "PlantChange",
    "PlantConfig",
    "PlantPreset",
    "RelocationConfig",
]


def _known_preset(name: str) -> str:
    if name not in PRESETS:
        raise ValueError(f"must be one of {', '.join(map(repr, PRESETS))} (got {name!r})")
    return name


#: A motor preset of ``[plant] preset``: a name in :data:`firmware_sim.motor.PRESETS`.
PlantPreset = Annotated[Str, AfterValidator(_known_preset)]


#: Relative degree of a motor preset's rigid-body model (torque -> angle: 1/(J s²)).
MOTOR_RELATIVE_DEGREE = 2


def _degree(coeffs: Sequence[float]) -> int:
    """Degree of a polynomial in descending powers (leading zeros ignored)."""
    c = list(coeffs)
    while c and c[0] == 0.0:
        c.pop(0)
    return len(c) - 1


def _tf_problems(num: Sequence[float], den: Sequence[float]) -> Iterator[tuple[str, str]]:
    """Strictly proper, non-degenerate G(s) = num/den (descending powers)."""
    if not num or not den:
        return
    if all(x == 0.0 for x in num):
        yield "num", "must not be all zeros"
    if all(x == 0.0 for x in den):
        yield "den", "must not be all zeros"
    elif _degree(den) < 1:
        yield "den", "degree must be >= 1"
    elif _degree(num) >= _degree(den):
        yield "num", "G(s) must be strictly proper: deg num < deg den"


@section
class PlantChange:
    """A switch of G(s) at ``at_s`` (state-continuous), e.g. Sogo section 5 (T: 0.123 -> 1.23 s)."""

    at_s: PosFloat
    num: Annotated[Floats, Field(min_length=1)]
    den: Annotated[Floats, Field(min_length=1)]

    def check(self) -> Iterator[tuple[str, str]]:
        yield from _tf_problems(self.num, self.den)


@section
class RelocationConfig:
    """Sogo's zero-relocation post-filter C(s) = (s − q)/(s − p) (eq. 21).

    Either ``tau_s`` (q = −1/τ, p = −4/τ − (p1 + p2), eq. 22) or explicit ``q``, ``p`` (1/s).
    """

    tau_s: PosFloat | None = None
    q: Float | None = None
    p: Annotated[Float, Field(lt=0.0)] | None = None

    def check(self) -> Iterator[tuple[str, str]]:
        if self.tau_s is None and (self.q is None or self.p is None):
            yield "tau_s", "give tau_s, or both q and p"
        if self.tau_s is not None and (self.q is not None or self.p is not None):
            yield "tau_s", "give tau_s or q/p, not both"


@section
class PlantConfig:
    """``[plant]``: the controlled plant; see the module docstring for the two forms."""

    preset: PlantPreset | None = None
    num: Floats = ()
    den: Floats = ()
    dead_time_s: NonNegFloat = 0.0
    friction: Bool = True
    current_lag: Bool = True
    inertia_factor: PosFloat = 1.0
    """Motor preset: the plant's inertia is the preset's times this (the law is designed
    from the preset's: a plant-set member, see :mod:`hil.offline.tune`)."""
    friction_factor: NonNegFloat = 1.0
    """Motor preset: viscous, Coulomb and static friction are the preset's times this."""
    current_lag_s: PosFloat | None = None
    """Motor preset: the current-loop (torque) lag time constant T_c, s (None: the preset's;
    ``current_lag = false`` switches the lag off)."""
    coulomb_nm: NonNegFloat | None = None
    """Motor preset: the Coulomb friction, N·m (None: the preset's); static friction keeps
    the preset's ratio to it. ``friction_factor`` scales it (a plant-set member)."""
    viscous_nm_s_per_rad: NonNegFloat | None = None
    """Motor preset: the viscous friction b, N·m·s/rad (None: the preset's), times
    ``friction_factor``."""
    change: PlantChange | None = None
    relocation: RelocationConfig | None = None

    @property
    def relative_degree(self) -> int:
        """Relative degree of G(s) (the rigid-body model 1/(J s²) for a motor preset)."""
        if self.preset is not None:
            return MOTOR_RELATIVE_DEGREE
        return _degree(self.den) - _degree(self.num)

    def check(self) -> Iterator[tuple[str, str]]:
        has_tf = bool(self.num or self.den)
        if self.preset is None:
            for name in ("inertia_factor", "friction_factor"):
                if getattr(self, name) != 1.0:
                    yield name, "scales a motor preset (give plant.preset)"
            for name in ("current_lag_s", "coulomb_nm", "viscous_nm_s_per_rad"):
                if getattr(self, name) is not None:
                    yield name, "sets a motor preset's parameter (give plant.preset)"
        if self.current_lag_s is not None and not self.current_lag:
            yield "current_lag_s", "plant.current_lag = false switches the lag off: give one"
        if self.preset is not None:
            if has_tf:
                yield "preset", "give either preset or num/den, not both"
            if self.dead_time_s != 0.0:
                yield "dead_time_s", "not supported with a preset"
            if self.change is not None:
                yield "change", "a transfer-function change needs plant.num/den, not a preset"
            if self.relocation is not None:
                yield "relocation", "the relocation filter needs plant.num/den, not a preset"
            return
        if not self.num:
            yield "num", "required (or give plant.preset)"
        if not self.den:
            yield "den", "required (or give plant.preset)"
        yield from _tf_problems(self.num, self.den)
        if self.change is not None and self.den and _degree(self.change.den) != _degree(self.den):
            yield "change.den", "must have the same degree as plant.den (state-continuous switch)"
        rel = self.relocation
        if rel is not None and rel.tau_s is not None and self.den and _degree(self.den) != 2:
            yield "relocation.tau_s", "eq. (22) needs a second-order plant (deg plant.den = 2)"
