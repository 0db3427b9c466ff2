"""Build the plant, the law and the reference of a run from its :class:`~hil.config.RunConfig`.

Used by the offline simulator (:mod:`hil.sim`) and the real-time loop (``hil run``), so both
run the very same law built from the very same file.

Units: for the DD-motor preset the plant output is the shaft angle in rad and the input the
torque in N·m; for coefficient plants both are the plant's own units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import lfilter

from drivers.units import RAD_PER_COUNT
from firmware_sim.motor import DMB1045, MotorParams, MotorPlant
from firmware_sim.plant import LtiPlant
from hil.adaptive.base import ControlLaw, FloatArray
from hil.adaptive.baselines import NaiveMrac, PidPositionLaw, pid_gains
from hil.config import RunConfig
from hil.design.ndelay import NDelayModel, ndelay_model
from hil.errors import ConfigError, DesignError

__all__ = [
    "PlantModel",
    "build_law",
    "build_plant",
    "build_reference",
    "effective_torque_limit",
    "motor_params",
    "nominal_model",
    "plant_tf",
]

_PRESETS: dict[str, MotorParams] = {"DMB1045": DMB1045}


@dataclass(frozen=True)
class PlantModel:
    """Continuous model G(s) = num/den (descending powers of s) the law is designed from."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    dead_time_s: float = 0.0


def motor_params(cfg: RunConfig) -> MotorParams:
    """The preset's :class:`~firmware_sim.motor.MotorParams` (ConfigError without a preset)."""
    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: this needs a motor preset")
    return _PRESETS[cfg.plant.preset]


def _relocation_qp(num: tuple[float, ...], den: tuple[float, ...], cfg: RunConfig) -> tuple[
    float, float
]:
    """(q, p) of Sogo's post-filter C(s) = (s − q)/(s − p): eq. (22) from ``tau_s`` or given."""
    rel = cfg.plant.relocation
    assert rel is not None
    if rel.tau_s is None:
        assert rel.q is not None and rel.p is not None
        return rel.q, rel.p
    poles = np.roots(np.asarray(den, dtype=float))
    if len(poles) != 2:
        raise ConfigError("plant.relocation.tau_s: eq. (22) needs a second-order plant")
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
        q, p = _relocation_qp(pc.num, pc.den, cfg)
        num = tuple(float(x) for x in np.polymul([1.0, -q], num))
        den = tuple(float(x) for x in np.polymul([1.0, -p], den))
    return PlantModel(num, den, pc.dead_time_s)


def nominal_model(cfg: RunConfig) -> NDelayModel:
    """Exact n-delay model (Mizuno eqs. 5–8) of the initial plant, the law's "true" θ source.

    For a motor preset this is the rigid-body model 1/(J s²) (relative degree 2, as Mizuno
    section 7 assumes); the law's delay is ``control.delay_periods``.
    """
    c = cfg.control
    tf = plant_tf(cfg)
    model = ndelay_model(tf.num, tf.den, c.period_s, c.n, tf.dead_time_s)
    if model.delay_periods != c.delay_periods:
        model = NDelayModel(
            a=model.a,
            b=model.b,
            delay_periods=c.delay_periods,
            period_s=model.period_s,
            n=model.n,
            relative_degree=model.relative_degree,
        )
    return model


def effective_torque_limit(cfg: RunConfig) -> float | None:
    """The limit the law and the Controller clamp to (input units).

    ``control.torque_limit_nm``, else with the wire model the drive's limit, else for a motor
    preset its amplifier limit, else none.
    """
    if cfg.control.torque_limit_nm is not None:
        return cfg.control.torque_limit_nm
    if cfg.sim.wire:
        return cfg.drive.torque_limit_nm
    if cfg.plant.preset is not None:
        return motor_params(cfg).torque_limit_nm
    return None


def build_plant(cfg: RunConfig) -> LtiPlant | MotorPlant:
    """The simulated plant: :class:`MotorPlant` for a preset, :class:`LtiPlant` otherwise.

    Motor: friction/current lag as configured, the load-inertia step of ``[disturbance]``
    and encoder noise ``output_noise_std`` (rad, converted to counts). Coefficient plant:
    G(s) with the relocation filter in series (the change is applied by the simulator).
    """
    c = cfg.control
    if cfg.plant.preset is not None:
        d = cfg.disturbance
        steps: tuple[tuple[float, float], ...] = ()
        if d.load_step_at_s is not None:
            steps = ((d.load_step_at_s, d.load_inertia_factor),)
        return MotorPlant(
            motor_params(cfg),
            period_s=c.period_s,
            n=c.n,
            seed=cfg.sim.seed,
            friction=cfg.plant.friction,
            current_lag=cfg.plant.current_lag,
            load_steps=steps,
            noise_counts_std=d.output_noise_std / RAD_PER_COUNT,
        )
    tf = plant_tf(cfg)
    return LtiPlant(tf.num, tf.den, period_s=c.period_s, n=c.n, dead_time_s=tf.dead_time_s)


def _theta0(cfg: RunConfig, true_theta: list[float], na: int) -> list[float]:
    """Initial estimates: an explicit list, the nominal ("true") θ, zeros, or "scaled":
    the nominal A (a_1..a_na) with every B coefficient multiplied by ``theta0_scale``
    (a wrong gain, e.g. a wrong inertia estimate J/scale for the motor)."""
    est = cfg.estimator
    if isinstance(est.theta0, tuple):
        if len(est.theta0) != len(true_theta):
            raise ConfigError(
                f"estimator.theta0: needs {len(true_theta)} entries for this law/plant "
                f"(got {len(est.theta0)})"
            )
        return list(est.theta0)
    if est.theta0 == "true":
        return list(true_theta)
    if est.theta0 == "zero":
        return [0.0] * len(true_theta)
    return true_theta[:na] + [est.theta0_scale * t for t in true_theta[na:]]


def build_law(cfg: RunConfig) -> ControlLaw:
    """The configured control law, designed from the nominal model of the plant.

    Raises
    ------
    ConfigError
        If the law cannot be built from this configuration (names the field).
    """
    c = cfg.control
    est = cfg.estimator
    limit = effective_torque_limit(cfg)
    if c.law == "pid":
        pid = c.pid
        inertia = pid.inertia_kg_m2
        if inertia is None:
            inertia = motor_params(cfg).inertia_kgm2
        kp, kd, ki = pid_gains(inertia, pid.bandwidth_hz, pid.zeta, pid.ki_ratio)
        return PidPositionLaw(
            period_s=c.period_s,
            n=c.n,
            kp=kp,
            kd=kd,
            ki=ki,
            torque_limit_nm=limit,
            delay_periods=c.delay_periods,
            velocity_feedforward=pid.velocity_feedforward,
            anti_windup=pid.anti_windup,
        )
    model = nominal_model(cfg)
    if c.law == "naive_mrac":
        a = [float(x) for x in model.a]
        b = [float(x) for x in np.trim_zeros(np.asarray(model.b[0]), "b")]
        true_theta = a[1:] + b
        na = len(a) - 1
        th = _theta0(cfg, true_theta, na)
        try:
            return NaiveMrac(
                [1.0, *th[:na]],
                th[na:],
                delay_periods=c.delay_periods,
                a_star=c.a_star,
                adaptive=est.adaptive,
                p0=est.p0,
                lambda1=est.lambda1,
                lambda2=est.lambda2,
                dead_zone=est.dead_zone,
                torque_limit_nm=limit,
            )
        except DesignError as err:
            raise ConfigError(f"estimator.theta0: {err}") from err
    if c.law == "mracs":
        return _build_mracs(cfg, model, limit)
    return _build_amf(cfg, model, limit)


def _build_mracs(cfg: RunConfig, model: NDelayModel, limit: float | None) -> ControlLaw:
    from hil.adaptive.mracs import NDelayMracs
    from hil.design.limiting_zeros import (
        limiting_zero_model,
        limiting_zero_polys,
        theta_from_polynomials,
    )

    c = cfg.control
    est = cfg.estimator
    r = cfg.relative_degree
    tf = plant_tf(cfg)
    m = max(len(np.trim_zeros(np.asarray(tf.num), "f")) - 1, 0)
    nd = len(model.a) - 1
    if c.model_order is not None:
        nd = c.model_order
    b_l = [list(map(float, p)) for p in limiting_zero_polys(r, c.n, c.period_s)]
    if c.model_order is None and cfg.control.relative_degree in (None, cfg.plant.relative_degree):
        lzm = limiting_zero_model(model, r)
        b_n = [[float(x) for x in bj][: m + 1] for bj in lzm.b_n]
        b_n = [bj + [0.0] * (m + 1 - len(bj)) for bj in b_n]
        true_theta = theta_from_polynomials([float(x) for x in model.a], b_n)
    elif isinstance(est.theta0, tuple):
        true_theta = list(est.theta0)
    else:
        raise ConfigError(
            "estimator.theta0: give an explicit list when control.model_order or "
            "control.relative_degree differ from the plant's"
        )
    th = _theta0(cfg, true_theta, nd)
    return NDelayMracs(
        n=c.n,
        delay_periods=c.delay_periods,
        nd=nd,
        b_l=b_l,
        a_star=c.a_star,
        theta0=th,
        m=m,
        b_star=c.b_star,
        omega=c.omega if c.input_difference else None,
        adaptive=est.adaptive,
        p0=est.p0,
        lambda1=est.lambda1,
        lambda2=est.lambda2,
        dead_zone=est.dead_zone,
        trace_min=est.trace_min if est.trace_min is not None else 0.0,
        trace_max=est.trace_max if est.trace_max is not None else math.inf,
        input_limit=limit if limit is not None else math.inf,
        on_unstable_zero="flag" if c.on_unstable_zero == "flag" else "hold",
    )


def _build_amf(cfg: RunConfig, model: NDelayModel, limit: float | None) -> ControlLaw:
    """Sogo section 4: RLS model following with full zero cancellation on the ZOH model of
    C(s)G(s) (the relocation filter is part of the plant); feedback poles ``control.poles``."""
    from hil.adaptive.amf import RelocatedZeroAmf

    c = cfg.control
    est = cfg.estimator
    a = [float(x) for x in model.a]
    b = [float(x) for x in np.trim_zeros(np.asarray(model.b[0]), "b")]
    na = len(a) - 1
    nb = max(len(b), na)
    b = b + [0.0] * (nb - len(b))
    th = _theta0(cfg, a[1:] + b, na)
    law: ControlLaw = RelocatedZeroAmf(
        na=na,
        nb=nb,
        feedback_poles=c.poles,
        theta0=th,
        delay_periods=c.delay_periods,
        adaptive=est.adaptive,
        p0=est.p0,
        lambda1=est.lambda1,
        lambda2=est.lambda2,
        dead_zone=est.dead_zone,
        trace_min=est.trace_min if est.trace_min is not None else 0.0,
        trace_max=est.trace_max if est.trace_max is not None else 1e4,
        input_limit=limit if limit is not None else math.inf,
        on_unstable_zero="flag" if c.on_unstable_zero == "flag" else "hold",
    )
    return law


def build_reference(cfg: RunConfig, num_periods: int) -> FloatArray:
    """y_m(i) at t_i = i·T, i = 0..num_periods−1, output units (``reference.units``).

    Delegates to :mod:`hil.reference`: step, sine, step_sine (step ``amplitude`` plus
    ``sine_amplitude``·sin(2π f (t − start))), pulse_train (Sogo section 5 pulses through the
    discrete model ``model_num``/``model_den``, ascending z^-1, normalised to DC gain 1 —
    erratum: eq. 28 as printed has DC gain 980; without a model: the raw pulses), csv
    (``time_s``,``value`` table, linear interpolation) and move (minimum-jerk moves of
    ``move_time_s``, back and forth with ``dwell_s`` rests). With ``model_num``/``model_den``
    every other kind is also filtered through H_m (unit DC gain, starting at rest at y_m(0)).
    """
    from hil import reference as refmod

    r = cfg.reference
    grid: dict[str, Any] = {"period_s": cfg.control.period_s, "num_periods": num_periods}
    if r.kind == "step":
        y = refmod.step(amplitude=r.amplitude, start_s=r.start_s, offset=r.offset, **grid)
    elif r.kind == "sine":
        y = refmod.sine(
            amplitude=r.amplitude, freq_hz=r.frequency_hz, start_s=r.start_s, offset=r.offset,
            **grid,
        )
    elif r.kind == "step_sine":
        y = refmod.step_sine(
            step_amplitude=r.amplitude,
            sine_amplitude=r.sine_amplitude,
            freq_hz=r.frequency_hz,
            start_s=r.start_s,
            offset=r.offset,
            **grid,
        )
    elif r.kind == "pulse_train":
        if r.model_den:
            y = refmod.pulse_train_through_model(
                amplitude=r.amplitude,
                pulse_period_s=r.pulse_period_s,
                duty=r.duty,
                start_s=r.start_s,
                model_num=r.model_num,
                model_den=r.model_den,
                offset=r.offset,
                **grid,
            )
        else:
            y = refmod.pulse_train(
                amplitude=r.amplitude,
                pulse_period_s=r.pulse_period_s,
                duty=r.duty,
                start_s=r.start_s,
                offset=r.offset,
                **grid,
            )
    elif r.kind == "csv":
        assert r.path is not None
        y = refmod.from_csv(cfg.resolve_path(r.path), offset=r.offset, **grid)
    else:
        y = refmod.min_jerk_move(
            amplitude=r.amplitude,
            move_time_s=r.move_time_s,
            start_s=r.start_s,
            dwell_s=r.dwell_s,
            offset=r.offset,
            **grid,
        )
    if r.model_den and r.kind != "pulse_train":
        # Any other kind through the reference model H_m (unit DC gain): a smooth y_m the
        # plant can follow (the MRACS makes y follow y_m itself, eq. 22, not A*'s response).
        gain = refmod.dc_gain(r.model_num, r.model_den)
        if not math.isfinite(gain) or gain == 0.0:
            raise ConfigError("reference.model_num: H_m needs a finite, non-zero DC gain")
        num = np.asarray(r.model_num, dtype=float) / gain
        den = np.asarray(r.model_den, dtype=float)
        y0 = float(y[0])
        y = y0 + lfilter(num, den, np.asarray(y, dtype=float) - y0)
    return np.ascontiguousarray(y, dtype=float)
