"""The simulated plant a run's ``[plant]`` section (:mod:`hil.config.plant`) describes.

:func:`build_plant` gives the :class:`SimPlant` that ``hil sim`` and the emulated drive both
run; :func:`plant_params` the motor preset's parameters with the section's overrides. Units:
for a motor preset the output is the shaft angle in rad and the input the torque in N·m; for
coefficient plants both are the plant's own units.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from drivers.units import RAD_PER_COUNT
from firmware_sim.firmware import OutputEncoder
from firmware_sim.motor import PRESETS, MotorParams, MotorPlant
from firmware_sim.plant import LtiPlant
from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.config.run import RunConfig

__all__ = [
    "PlantModel",
    "SimPlant",
    "build_plant",
    "measurement_noise_std",
    "motor_params",
    "plant_params",
    "plant_tf",
]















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

