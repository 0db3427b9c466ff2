"""Build the law of a run (and its plant and reference) from its :class:`~hil.config.run.RunConfig`.

The builders only translate: the configuration says what, the law classes,
:mod:`hil.build.plant` and :mod:`hil.reference.dispatch` know how. They are used by the
offline simulator (:mod:`hil.offline.sim`), the real-time loop (``hil run``) and the
configuration's own check (:func:`check_build`), so all of them run the very same law built
from the very same file. What a build knows of the plant (the motor's parameters, the G(s)
the law is designed from, its n-delay model, the torque limit) is computed once per build, as
one frozen :class:`NominalPlant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, assert_never

import numpy as np

from hil.adaptive.base import ControlLaw, FloatArray
from hil.build.plant import PlantModel, build_plant, motor_params, plant_tf
from hil.design.ndelay import NDelayModel, ndelay_model
from hil.errors import ConfigError, ConfigProblems, DesignError, HilError

if TYPE_CHECKING:
    from firmware_sim.motor import MotorParams
    from hil.adaptive.baselines import PidPositionLaw, ReferenceTiming
    from hil.config.run import RunConfig
    from hil.reference.dispatch import ReferenceStream

__all__ = [
    "NominalPlant",
    "build_law",
    "build_reference",
    "build_reference_stream",
    "check_build",
    "effective_torque_limit",
    "fit_b_n",
    "initial_theta",
    "nominal_model",
    "nominal_plant",
    "pid_law",
]


@dataclass(frozen=True)
class NominalPlant:
    """What one build knows of the plant, computed once (:func:`nominal_plant`).

    ``motor`` is the preset's parameters as shipped, what a law is designed from (None for a
    G(s) plant; the simulated motor is :func:`hil.build.plant.plant_params`), ``tf`` the G(s)
    the law is designed from, ``model`` its exact n-delay model with
    the law's delay, ``torque_limit`` what the law and the Controller clamp to.
    """

    motor: MotorParams | None
    tf: PlantModel
    model: NDelayModel
    torque_limit: float | None


def nominal_plant(cfg: RunConfig) -> NominalPlant:
    """The :class:`NominalPlant` of ``cfg``: each question about the plant asked once."""
    motor = motor_params(cfg) if cfg.plant.preset is not None else None
    tf = plant_tf(cfg)
    return NominalPlant(motor=motor, tf=tf, model=_ndelay(cfg, tf),
                        torque_limit=_torque_limit(cfg, motor))


def nominal_model(cfg: RunConfig) -> NDelayModel:
    """Exact n-delay model (Mizuno eqs. 5–8) of the initial plant, the source of θ(0).

    For a motor preset this is the rigid-body model 1/(J s²) (relative degree 2, as Mizuno
    section 7 assumes); the law's delay is ``control.delay_periods``.
    """
    return _ndelay(cfg, plant_tf(cfg))


def _ndelay(cfg: RunConfig, tf: PlantModel) -> NDelayModel:
    c = cfg.control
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
    return _torque_limit(cfg, motor_params(cfg) if cfg.plant.preset is not None else None)


def _torque_limit(cfg: RunConfig, motor: MotorParams | None) -> float | None:
    if cfg.control.torque_limit_nm is not None:
        return cfg.control.torque_limit_nm
    if cfg.sim.wire:
        return cfg.drive.torque_limit_nm
    if motor is not None:
        return motor.torque_limit_nm
    return None


# --------------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------------


def fit_b_n(model: NDelayModel, relative_degree: int, *, dc_matched: bool) -> list[list[float]]:
    """B_1N..B_nN of the limiting-zero model B_j ≈ B_jN·B_jL (Mizuno eqs. 16-19).

    Least squares ||B_j − B_jN B_jL||_2 over polynomials of degree m = n_c − r; with
    ``dc_matched`` subject to B_jN(1)·B_jL(1) = B_j(1), so that each channel's DC gain
    (the plant's B_j(1)/A(1)) is exact.
    """
    from hil.design.limiting_zeros import limiting_zero_coefficients, limiting_zero_scale

    r, n = relative_degree, model.n
    m = model.order - r
    if m < 0:
        raise DesignError(f"relative degree {r} exceeds the plant order {model.order}")
    scale = limiting_zero_scale(r, n, model.period_s)
    out: list[list[float]] = []
    for bj, beta in zip(model.b, limiting_zero_coefficients(r, n), strict=True):
        b = np.asarray(bj, dtype=float)
        rows = max(b.size, m + r)
        mat = np.zeros((rows, m + 1))
        for k in range(m + 1):
            mat[k : k + r, k] = beta
        rhs = np.zeros(rows)
        rhs[: b.size] = b
        norm = float(np.max(np.abs(rhs))) or 1.0
        rhs = rhs / norm
        if dc_matched:
            g = np.full((1, m + 1), float(sum(beta)))
            kkt = np.block([[mat.T @ mat, g.T], [g, np.zeros((1, 1))]])
            sol = np.linalg.solve(kkt, np.concatenate([mat.T @ rhs, [float(b.sum()) / norm]]))
            coef = sol[: m + 1]
        else:
            coef, *_ = np.linalg.lstsq(mat, rhs, rcond=None)
        out.append([float(x) * norm / scale for x in coef])
    return out


def initial_theta(cfg: RunConfig, fitted: list[float], na: int) -> list[float]:
    """θ(0) from ``[estimator] theta0``: an explicit list, or built from the fitted θ."""
    est = cfg.estimator
    if isinstance(est.theta0, tuple):
        if len(est.theta0) != len(fitted):
            raise ConfigError(
                f"estimator.theta0: needs {len(fitted)} entries for this law/plant "
                f"(got {len(est.theta0)})"
            )
        return list(est.theta0)
    if est.theta0 == "zero":
        return [0.0] * len(fitted)
    if est.theta0 == "scaled":
        return fitted[:na] + [est.theta0_scale * t for t in fitted[na:]]
    return list(fitted)


def build_law(cfg: RunConfig, nominal: NominalPlant | None = None) -> ControlLaw:
    """The configured control law, designed from the nominal model of the plant.

    ``nominal``: the build's :class:`NominalPlant` if the caller has it already.

    Raises
    ------
    ConfigError
        If the law cannot be built from this configuration (names the field).
    """
    law = cfg.control.law
    if law == "pid":  # a PID needs no model of the plant beyond the inertia
        return _build_pid(cfg, nominal)
    nom = nominal if nominal is not None else nominal_plant(cfg)
    if law == "naive_mrac":
        return _build_naive(cfg, nom)
    if law == "mracs":
        return _build_mracs(cfg, nom)
    if law == "amf":
        return _build_amf(cfg, nom)
    assert_never(law)


def _build_pid(cfg: RunConfig, nominal: NominalPlant | None) -> ControlLaw:
    from hil.adaptive.baselines import pid_gains

    c = cfg.control
    pid = c.pid
    assert pid is not None
    inertia = pid.inertia_kg_m2
    if inertia is None:
        motor = nominal.motor if nominal is not None else None
        inertia = (motor if motor is not None else motor_params(cfg)).inertia_kgm2
    kp, kd, ki = pid_gains(inertia, pid.bandwidth_hz, pid.zeta, pid.ki_ratio)
    if pid.kp is not None and pid.kd is not None:  # explicit gains (hil tune pid)
        kp, kd, ki = pid.kp, pid.kd, pid.ki if pid.ki is not None else 0.0
    return pid_law(
        cfg, kp=kp, kd=kd, ki=ki, velocity_feedforward=pid.velocity_feedforward,
        reference_timing=pid.reference_timing, derivative_filter_s=pid.derivative_filter_s,
        inertia_ff_kg_m2=pid.inertia_ff_kg_m2, viscous_ff=pid.viscous_ff,
        coulomb_ff_nm=pid.coulomb_ff_nm)


def pid_law(
    cfg: RunConfig, *, kp: float, kd: float, ki: float, velocity_feedforward: bool,
    reference_timing: ReferenceTiming, derivative_filter_s: float, inertia_ff_kg_m2: float,
    viscous_ff: float, coulomb_ff_nm: float,
) -> PidPositionLaw:
    """The PID of these gains and feedforwards for the period, n, d and torque limit of
    ``cfg`` (its ``[control.pid]`` anti-windup and friction velocity, or the defaults): the
    one place a PID is built, for a run file (``law = "pid"``) and for the tuner alike."""
    from hil.adaptive.baselines import PidConfig, PidPositionLaw

    c = cfg.control
    pid = c.pid or PidConfig()
    return PidPositionLaw(
        period_s=c.period_s,
        n=c.n,
        kp=kp,
        kd=kd,
        ki=ki,
        torque_limit_nm=effective_torque_limit(cfg),
        delay_periods=c.delay_periods,
        velocity_feedforward=velocity_feedforward,
        anti_windup=pid.anti_windup,
        reference_timing=reference_timing,
        derivative_filter_s=derivative_filter_s,
        inertia_ff_kg_m2=inertia_ff_kg_m2,
        viscous_ff=viscous_ff,
        coulomb_ff_nm=coulomb_ff_nm,
        friction_velocity=pid.friction_velocity,
    )


def _exact_theta(model: NDelayModel) -> tuple[list[float], int]:
    """(a_1..a_na, b_0..b_nb) of a single-rate exact model, and na."""
    a = [float(x) for x in model.a]
    b = [float(x) for x in np.trim_zeros(np.asarray(model.b[0]), "b")]
    return a[1:] + b, len(a) - 1


def _build_naive(cfg: RunConfig, nom: NominalPlant) -> ControlLaw:
    from hil.adaptive.baselines import NaiveMrac

    c = cfg.control
    assert c.naive_mrac is not None
    fitted, na = _exact_theta(nom.model)
    th = initial_theta(cfg, fitted, na)
    try:
        return NaiveMrac(
            [1.0, *th[:na]],
            th[na:],
            delay_periods=c.delay_periods,
            a_star=c.naive_mrac.a_star,
            estimator=cfg.estimator.options,
            torque_limit_nm=nom.torque_limit,
        )
    except DesignError as err:
        raise ConfigError(f"estimator.theta0: {err}") from err


def _build_mracs(cfg: RunConfig, nom: NominalPlant) -> ControlLaw:
    from hil.adaptive.mracs import NDelayMracs
    from hil.design.limiting_zeros import limiting_zero_polys, theta_from_polynomials

    c = cfg.control
    p = c.mracs
    assert p is not None
    est = cfg.estimator
    r = cfg.relative_degree
    model, tf, limit = nom.model, nom.tf, nom.torque_limit
    m = max(len(np.trim_zeros(np.asarray(tf.num), "f")) - 1, 0)
    nd = len(model.a) - 1 if p.model_order is None else p.model_order
    b_l = [list(map(float, poly)) for poly in limiting_zero_polys(r, c.n, c.period_s)]
    if p.model_order is None and p.relative_degree in (None, cfg.plant.relative_degree):
        b_n = fit_b_n(model, r, dc_matched=est.theta0 == "dc_matched")
        b_n = [bj[: m + 1] + [0.0] * (m + 1 - len(bj)) for bj in b_n]
        fitted = theta_from_polynomials([float(x) for x in model.a], b_n)
    elif isinstance(est.theta0, tuple):
        fitted = list(est.theta0)
    else:
        raise ConfigError(
            "estimator.theta0: give an explicit list when control.mracs.model_order or "
            "control.mracs.relative_degree differ from the plant's"
        )
    if p.shared_b_n:  # one B_N: the mean of the fitted B_jN
        fitted = fitted[:nd] + [
            sum(fitted[nd + k :: m + 1][: c.n]) / c.n for k in range(m + 1)
        ]
    theta0 = initial_theta(cfg, fitted, nd)
    b0_bounds: tuple[float | None, float | None] = (None, None)
    if p.b0_projection is not None:  # the inertia within [J/k, k J] (docs/robust_law.md)
        n_b = 1 if p.shared_b_n else c.n
        b0_nominal = fitted[nd :: m + 1][:n_b]
        if min(b0_nominal) <= 0.0:
            raise ConfigError("control.mracs.b0_projection: the nominal b_0 is not > 0")
        k = p.b0_projection
        b0_bounds = (min(b0_nominal) / k, max(b0_nominal) * k)
        b0_start = theta0[nd :: m + 1][:n_b]
        if min(b0_start) < b0_bounds[0] or max(b0_start) > b0_bounds[1]:
            raise ConfigError(
                f"control.mracs.b0_projection: the initial b_0 ({min(b0_start):g}) is outside "
                f"[b_0/{k:g}, {k:g} b_0] = [{b0_bounds[0]:g}, {b0_bounds[1]:g}] "
                "(estimator.theta0 / theta0_scale start further off than the projection allows)"
            )
    return NDelayMracs(
        n=c.n,
        delay_periods=c.delay_periods,
        nd=nd,
        b0_min=b0_bounds[0],
        b0_max=b0_bounds[1],
        b_l=b_l,
        a_star=p.a_star,
        theta0=theta0,
        shared_b_n=p.shared_b_n,
        load_terms=p.load_terms,
        load_theta0=_load_theta0(cfg, p.load_terms, nom.motor),
        period_s=c.period_s,
        friction_velocity=p.friction_velocity,
        friction_stop_ratio=p.friction_stop_ratio,
        m=m,
        b_star=p.b_star,
        omega=p.omega if p.input_difference else None,
        input_limit=limit if limit is not None else math.inf,
        on_unstable_zero=p.on_unstable_zero,
        estimator=cfg.estimator.options,
        observer=p.observer,
        rolloff=p.rolloff,
        integral=p.integral,
    )


def _load_theta0(cfg: RunConfig, terms: tuple[str, ...],
                 motor: MotorParams | None) -> tuple[float, ...]:
    """``[estimator] load_theta0``: a list, or the preset's nominal friction / zeros."""
    given = cfg.estimator.load_theta0
    if isinstance(given, tuple):
        if len(given) != len(terms):
            raise ConfigError(
                f"estimator.load_theta0: needs {len(terms)} entries "
                f"({', '.join(terms) or 'no control.mracs.load_terms'}), got {len(given)}"
            )
        return given
    nominal = {"bias": 0.0, "coulomb": 0.0, "viscous": 0.0}
    if given == "nominal" and motor is not None and cfg.plant.friction:
        nominal.update(coulomb=motor.coulomb_nm, viscous=motor.viscous_nm_s_per_rad)
    return tuple(nominal[t] for t in terms)


def _build_amf(cfg: RunConfig, nom: NominalPlant) -> ControlLaw:
    """Sogo section 4: RLS model following with full zero cancellation on the ZOH model of
    C(s)G(s) (the relocation filter is part of the plant); feedback poles ``control.amf.poles``."""
    from hil.adaptive.amf import RelocatedZeroAmf

    c = cfg.control
    p = c.amf
    assert p is not None
    fitted, na = _exact_theta(nom.model)
    nb = max(len(fitted) - na, na)
    fitted = fitted + [0.0] * (na + nb - len(fitted))
    return RelocatedZeroAmf(
        na=na,
        nb=nb,
        feedback_poles=p.poles,
        theta0=initial_theta(cfg, fitted, na),
        delay_periods=c.delay_periods,
        input_limit=nom.torque_limit if nom.torque_limit is not None else math.inf,
        on_unstable_zero=p.on_unstable_zero,
        estimator=cfg.estimator.options,
    )


# --------------------------------------------------------------------------------------------
# The reference, and the check that everything builds
# --------------------------------------------------------------------------------------------


def build_reference(cfg: RunConfig, num_periods: int) -> FloatArray:
    """y_m(i) at t_i = i·T, i = 0..num_periods−1 (:func:`hil.reference.dispatch.from_config`)."""
    from hil.reference.dispatch import from_config

    return from_config(
        cfg.reference,
        period_s=cfg.control.period_s,
        num_periods=num_periods,
        base_dir=cfg.base_dir,
    )


def build_reference_stream(cfg: RunConfig, num_periods: int) -> ReferenceStream:
    """:func:`build_reference`'s values a chunk at a time
    (:class:`hil.reference.dispatch.ReferenceStream`).

    What a real-time run reads: its memory does not depend on ``num_periods``.
    """
    from hil.reference.dispatch import ReferenceStream

    return ReferenceStream(
        cfg.reference,
        period_s=cfg.control.period_s,
        num_periods=num_periods,
        base_dir=cfg.base_dir,
    )


def check_build(cfg: RunConfig) -> list[str]:
    """Build the law, the plant and (a few periods of) the reference; what went wrong.

    Each problem is one ``dotted.name: message`` line. A message that names a bare argument
    (``a_star: ...``, ``freq_hz: ...``) is renamed to the configuration field it came from.
    """
    errors: list[str] = []
    for section, build in (
        ("control", lambda: build_law(cfg)),
        ("plant", lambda: build_plant(cfg)),
        ("reference", lambda: build_reference(cfg, 2)),
    ):
        try:
            build()
        except ConfigProblems as err:  # a builder that reports all its problems at once
            errors.extend(_dotted_error(cfg, section, p) for p in err.problems)
        except (HilError, ValueError, ArithmeticError) as err:
            errors.append(_dotted_error(cfg, section, str(err)))
    return errors


def _dotted_error(cfg: RunConfig, section: str, text: str) -> str:
    """``text`` with its leading argument name replaced by the dotted configuration field."""
    from dataclasses import fields

    from hil.reference.dispatch import config_field

    head, sep, rest = text.partition(":")
    head = head.strip()
    if sep and head.split(".")[0] in ("control", "estimator", "plant", "reference", "sim"):
        return text  # already dotted
    if sep and head.isidentifier():
        if section == "reference":
            name = config_field(cfg.reference.kind, head)
            if name:
                return f"reference.{name}:{rest}"
        law = cfg.control.law
        for prefix, obj in (
            (f"control.{law}", getattr(cfg.control, law)),
            ("estimator", cfg.estimator),
            ("control", cfg.control),
        ):
            if head in {f.name for f in fields(obj)}:
                return f"{prefix}.{head}:{rest}"
    return f"{section}: {text}"
