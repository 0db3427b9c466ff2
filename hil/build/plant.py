"""The controlled plant: its ``[plant]`` section and the simulated plant built from it.

``[plant]`` is either ``preset = "DMB1045"`` (a motor of :data:`firmware_sim.motor.PRESETS`;
options ``friction``, ``current_lag``, and the plant's own ``current_lag_s``, ``coulomb_nm``,
``viscous_nm_s_per_rad``, ``inertia_factor``, ``friction_factor``: :func:`plant_params`) or
``num``/``den``: continuous G(s) coefficients in
*descending* powers of s (as scipy takes them) plus ``dead_time_s``. Optional
``[plant.change]`` ``{at_s, num, den}`` switches G(s) at a time (state-continuous), optional
``[plant.relocation]`` ``{tau_s}`` or ``{q, p}`` puts Sogo's zero-relocation post-filter
C(s) = (s − q)/(s − p) (Sogo eqs. 21–22) between the hold and the plant.

:func:`build_plant` gives the :class:`SimPlant` that ``hil sim`` and the emulated drive both
run. Units: for a motor preset the output is the shaft angle in rad and the input the torque
in N·m; for coefficient plants both are the plant's own units.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Protocol

import numpy as np
from pydantic import AfterValidator, Field

from drivers.units import RAD_PER_COUNT
from firmware_sim.firmware import OutputEncoder
from firmware_sim.motor import PRESETS, MotorParams, MotorPlant
from firmware_sim.plant import LtiPlant
from hil.errors import ConfigError
from hil.schema import Bool, Float, Floats, NonNegFloat, PosFloat, Str, section

if TYPE_CHECKING:
    from hil.config.run import RunConfig

__all__ = [
    "MOTOR_RELATIVE_DEGREE",
    "PlantChange",
    "PlantConfig",
    "PlantModel",
    "PlantPreset",
    "RelocationConfig",
    "SimPlant",
    "build_plant",
    "measurement_noise_std",
    "motor_params",
    "plant_params",
    "plant_tf",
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


@dataclass(frozen=True)
class PlantModel:
    """Continuous model G(s) = num/den (descending powers of s) the law is designed from."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    dead_time_s: float = 0.0


class SimPlant(Protocol):
    """What the simulator and the emulated drive need from a plant.

    ``advance`` holds ``u[j]`` over the j-th of the n sub-intervals of one period;
    ``output`` is the exact output now; ``encoder_counts`` the drive's encoder reading of it
    (floor to whole counts, plus the motor's encoder noise).
    """

    def advance(self, u: Sequence[float]) -> object: ...

    def output(self) -> float: ...

    def encoder_counts(self) -> int: ...


def motor_params(cfg: RunConfig) -> MotorParams:
    """The preset's :class:`~firmware_sim.motor.MotorParams` (ConfigError without a preset).

    The preset as shipped: what the laws are designed from. The simulated motor is
    :func:`plant_params`.
    """
    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: this needs a motor preset")
    return PRESETS[cfg.plant.preset]


def plant_params(cfg: RunConfig) -> MotorParams:
    """The simulated motor's parameters: the preset with ``[plant]``'s own values applied.

    Inertia × ``inertia_factor``; Coulomb (``coulomb_nm`` or the preset's) and viscous
    (``viscous_nm_s_per_rad`` or the preset's) friction × ``friction_factor``, static friction
    in the preset's ratio to Coulomb; the current lag ``current_lag_s`` or the preset's.
    """
    prm = motor_params(cfg)
    pc = cfg.plant
    f = pc.friction_factor
    coulomb = prm.coulomb_nm if pc.coulomb_nm is None else pc.coulomb_nm
    stiction = prm.stiction_nm if pc.coulomb_nm is None or prm.coulomb_nm == 0.0 else (
        pc.coulomb_nm * prm.stiction_nm / prm.coulomb_nm)
    viscous = prm.viscous_nm_s_per_rad if pc.viscous_nm_s_per_rad is None else (
        pc.viscous_nm_s_per_rad)
    lag = prm.current_lag_s if pc.current_lag_s is None else pc.current_lag_s
    changed = (pc.inertia_factor, f, coulomb, viscous, lag) != (
        1.0, 1.0, prm.coulomb_nm, prm.viscous_nm_s_per_rad, prm.current_lag_s)
    if not changed:
        return prm
    return dataclasses.replace(
        prm,
        inertia_kgm2=prm.inertia_kgm2 * pc.inertia_factor,
        viscous_nm_s_per_rad=viscous * f,
        coulomb_nm=coulomb * f,
        stiction_nm=stiction * f,
        current_lag_s=lag,
    )


def measurement_noise_std(cfg: RunConfig) -> float:
    """Standard deviation of the measurement noise, output units (rad for a motor preset).

    ``[sim] encoder_noise_counts`` (counts, 2π/655,360 rad each) or ``[disturbance]
    output_noise_std`` (output units): one of them (validation refuses both). The noise is
    on the measured position only; the plant's true position is unaffected.
    """
    counts = cfg.sim.encoder_noise_counts
    if counts > 0.0:
        return counts * RAD_PER_COUNT
    return cfg.disturbance.output_noise_std


def _relocation_qp(den: tuple[float, ...], cfg: RunConfig) -> tuple[float, float]:
    """(q, p) of Sogo's post-filter C(s) = (s − q)/(s − p): eq. (22) from ``tau_s`` or given."""
    rel = cfg.plant.relocation
    assert rel is not None
    if rel.tau_s is None:
        assert rel.q is not None and rel.p is not None
        return rel.q, rel.p
    poles = np.roots(np.asarray(den, dtype=float))
    tau = rel.tau_s
    return -1.0 / tau, -4.0 / tau - float(np.real(poles.sum()))


def plant_tf(cfg: RunConfig, *, changed: bool = False) -> PlantModel:
    """The simulated plant's G(s) including the relocation filter (before/after the change).

    The filter is designed once from the *initial* G(s) and kept fixed across the change, as
    in Sogo section 3 ("we still apply the same filter (23) to the varied one").
    """
    pc = cfg.plant
    if pc.preset is not None:
        j = motor_params(cfg).inertia_kgm2
        return PlantModel((1.0,), (j, 0.0, 0.0))
    num, den = pc.num, pc.den
    if changed and pc.change is not None:
        num, den = pc.change.num, pc.change.den
    if pc.relocation is not None:
        q, p = _relocation_qp(pc.den, cfg)
        num = tuple(float(x) for x in np.polymul([1.0, -q], num))
        den = tuple(float(x) for x in np.polymul([1.0, -p], den))
    return PlantModel(num, den, pc.dead_time_s)


class _ScheduledPlant:
    """A plant with the run's scheduled events, applied before the period they start in.

    ``change``: (period, num, den) switches G(s) (state-continuous); ``torque``: (period,
    value) adds a torque disturbance to the input from that period on (the motor takes it as
    its load torque, after its own current loop).
    """

    def __init__(
        self,
        plant: LtiPlant | MotorPlant,
        *,
        change: tuple[int, tuple[float, ...], tuple[float, ...]] | None,
        torque: tuple[int, float] | None,
    ) -> None:
        self.plant = plant
        self._k = 0
        self._change = change
        self._torque = torque
        self._offset = 0.0
        self._encoder = (
            plant.encoder_counts if isinstance(plant, MotorPlant)
            else OutputEncoder(plant).encoder_counts
        )

    def output(self) -> float:
        return self.plant.output()

    def encoder_counts(self) -> int:
        return self._encoder()

    def restart_noise(self) -> None:
        if isinstance(self.plant, MotorPlant):
            self.plant.restart_noise()

    def advance(self, u: Sequence[float]) -> object:
        k = self._k
        self._k = k + 1
        if self._change is not None and k == self._change[0]:
            assert isinstance(self.plant, LtiPlant)
            self.plant.set_transfer_function(self._change[1], self._change[2])
        if self._torque is not None and k == self._torque[0]:
            if isinstance(self.plant, MotorPlant):
                self.plant.set_load_torque(self._torque[1])
            else:
                self._offset = self._torque[1]
        if self._offset:
            u = [v + self._offset for v in u]
        return self.plant.advance(u)


def _period_index(time_s: float, period_s: float) -> int:
    return math.ceil(time_s / period_s - 1e-9)


def build_plant(cfg: RunConfig) -> SimPlant:
    """The simulated plant with the run's disturbances (the same for ``hil sim`` and the drive).

    Motor preset: :class:`~firmware_sim.motor.MotorPlant` with friction/current lag as
    configured (:func:`plant_params`), the load-inertia step of ``[disturbance]`` and the
    encoder noise of :func:`measurement_noise_std` (converted to counts, rounded per period).
    Coefficient plant: G(s) with the relocation filter in series and an encoder of 655,360
    counts per unit. Both: the plant change and the torque disturbance at their periods.
    """
    c = cfg.control
    d = cfg.disturbance
    torque = (_period_index(d.torque_at_s, c.period_s), d.torque_nm) if d.torque_nm else None
    plant: LtiPlant | MotorPlant
    change = None
    if cfg.plant.preset is not None:
        steps: tuple[tuple[float, float], ...] = ()
        if d.load_step_at_s is not None:
            steps = ((d.load_step_at_s, d.load_inertia_factor),)
        plant = MotorPlant(
            plant_params(cfg),
            period_s=c.period_s,
            n=c.n,
            seed=cfg.sim.seed,
            friction=cfg.plant.friction,
            current_lag=cfg.plant.current_lag,
            load_steps=steps,
            noise_counts_std=measurement_noise_std(cfg) / RAD_PER_COUNT,
        )
        if torque is None:
            return plant
    else:
        tf = plant_tf(cfg)
        plant = LtiPlant(tf.num, tf.den, period_s=c.period_s, n=c.n, dead_time_s=tf.dead_time_s)
        if cfg.plant.change is not None:
            after = plant_tf(cfg, changed=True)
            change = (_period_index(cfg.plant.change.at_s, c.period_s), after.num, after.den)
    return _ScheduledPlant(plant, change=change, torque=torque)

