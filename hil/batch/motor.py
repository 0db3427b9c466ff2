"""The DD-motor cases of a batch as per-case arrays for the compiled kernel (hil.batch.jit).

The kernel runs :class:`firmware_sim.motor.MotorPlant`'s floating-point operations case by
case; what it needs of each case's plant comes from a :class:`MotorPlant` of the same
structure (the sub-interval coefficients, the exact exponential of the linear part, from its
``_coeffs``), so the two cannot drift apart: the coefficients before and after the case's
load-inertia step and the sub-interval at which the step applies (the scalar's boundary
test), friction and current-lag flags, Coulomb and static friction, the torque limit and the
encoder's resolution.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.motor import MotorParams, MotorPlant

__all__ = ["MotorArrays", "motor_arrays"]

_PLANTS: dict[tuple[MotorParams, float, int, bool, bool], MotorPlant] = {}


@dataclass(frozen=True)
class MotorArrays:
    """Per case (last axis) what the kernel reads of the motor; see :func:`motor_arrays`."""

    c_init: Any  # (10, K) sub-interval coefficients, inertia factor 1
    c_step: Any  # (10, K) after the load-inertia step (= c_init without one)
    step_sub: Any  # (K,) sub-interval index of the step, -1: none
    inv_j0: Any  # (K,) 1/J before and after the step
    inv_j1: Any
    friction: Any  # (K,) bool
    lag: Any  # (K,) bool
    coulomb: Any  # (K,) N·m
    stiction: Any  # (K,) N·m
    limit: float  # the motor's own torque limit, N·m
    sub_s: float  # T / n, s
    counts_per_rad: float


def _plant(prm: MotorParams, period_s: float, n: int, fr: bool, lg: bool) -> MotorPlant:
    key = (prm, float(period_s), int(n), bool(fr), bool(lg))
    ref = _PLANTS.get(key)
    if ref is None:  # kept per process: its coefficient cache outlives one batch
        ref = MotorPlant(prm, period_s=period_s, n=n, friction=fr, current_lag=lg)
        if len(_PLANTS) > 4096:
            _PLANTS.clear()
        _PLANTS[key] = ref
    return ref


def motor_arrays(
    params: Sequence[MotorParams],
    *,
    period_s: float,
    n: int,
    friction: Sequence[bool],
    current_lag: Sequence[bool],
    load_steps: Sequence[tuple[float | None, float]],
) -> MotorArrays:
    """The arrays of K motors of one preset, n and T: per case its parameters (scaled as the
    case's plant is), friction and current lag, and its load-inertia step (time or None,
    factor)."""
    refs = [_plant(p, period_s, n, fr, lg)
            for p, fr, lg in zip(params, friction, current_lag, strict=True)]
    k = len(refs)
    r0 = refs[0]
    h = r0._sub_s
    inertia = np.array([p.inertia_kgm2 for p in params], dtype=float)
    c_init = np.array([r._coeffs(1.0) for r in refs], dtype=float).T.copy()
    c_step = c_init.copy()
    inv_j0 = 1.0 / (inertia * 1.0)
    inv_j1 = inv_j0.copy()
    step_sub = np.full(k, -1, dtype=np.int64)
    for case, (t_s, factor) in enumerate(load_steps):
        if t_s is None:
            continue
        s = max(0, math.floor((t_s - 1e-12) / h) - 1)
        while not s * h >= t_s - 1e-12:
            s += 1
        step_sub[case] = s
        c_step[:, case] = refs[case]._coeffs(factor)
        inv_j1[case] = 1.0 / (inertia[case] * factor)
    return MotorArrays(
        c_init=c_init, c_step=c_step, step_sub=step_sub, inv_j0=inv_j0, inv_j1=inv_j1,
        friction=np.array([r._friction for r in refs], dtype=np.bool_),
        lag=np.array([r._lag for r in refs], dtype=np.bool_),
        coulomb=np.array([r._coulomb for r in refs], dtype=float),
        stiction=np.array([r._stiction for r in refs], dtype=float),
        limit=float(r0._limit), sub_s=float(h), counts_per_rad=float(r0._counts_per_rad),
    )
