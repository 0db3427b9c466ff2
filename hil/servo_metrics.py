"""Servo figures of a run beyond RMS: error at rest after moves, and what θ says about the plant.

``rest_max_abs_error_counts`` (``move`` references only)
    The largest |e| = |y − y_m| in encoder counts (2π/655,360 rad, the DMB1045 encoder and
    the wire's unit) over the *rests*: each rest runs from 0.2 s after its move's end to the
    start of the next move (or the end of the run), clipped to the metric window. A servo
    that settles within 0.2 s to the encoder's resolution scores ≤ 1-2 counts. ``None`` when
    no rest is long enough (dwell ≤ 0.2 s) or the reference is not a ``move``.
``theta_initial`` / ``theta_final``
    The estimates at the start and end of the run (eq. 36 units, then the load terms).
``inertia_implied_kg_m2`` / ``inertia_true_kg_m2``
    For the MRACS on a motor preset: J = 1 / mean(b̂_j0) (rigid-body model 1/(J s²)) at the
    end, next to the plant's inertia (preset × ``plant.inertia_factor`` ×
    ``disturbance.load_inertia_factor`` once its step has happened).
``load_final``
    The load terms' estimates at the end in physical units (bias and Coulomb friction N·m,
    viscous N·m·s/rad).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw, FloatArray
from hil.adaptive.friction import implied_inertia
from hil.config import RunConfig

__all__ = ["REST_SETTLE_S", "rest_max_abs_error_counts", "servo_summary"]

#: Settling allowance after a move's end before the rest counts, s.
REST_SETTLE_S = 0.2


def rest_windows(cfg: RunConfig, end_s: float) -> list[tuple[float, float]]:
    """[from, to) of each rest of a ``move`` reference up to ``end_s`` (see the module doc)."""
    r = cfg.reference
    if r.kind != "move":
        return []
    out = []
    k = 0
    cycle = r.move_time_s + r.dwell_s if r.dwell_s is not None else math.inf
    while True:
        move_end = r.start_s + k * cycle + r.move_time_s
        nxt = r.start_s + (k + 1) * cycle
        if move_end >= end_s:
            break
        lo, hi = move_end + REST_SETTLE_S, min(nxt, end_s)
        if hi > lo:
            out.append((lo, hi))
        if not math.isfinite(cycle):
            break
        k += 1
    return out


def rest_max_abs_error_counts(
    cfg: RunConfig, t: FloatArray, error: FloatArray, window_s: tuple[float, float]
) -> float | None:
    """Max |e| in counts over the rests inside ``window_s`` (None if there is none)."""
    worst: float | None = None
    for lo, hi in rest_windows(cfg, window_s[1]):
        lo = max(lo, window_s[0])
        sel = (t >= lo - 1e-12) & (t < hi - 1e-12)
        if not np.any(sel):
            continue
        m = float(np.max(np.abs(error[sel]))) / RAD_PER_COUNT
        worst = m if worst is None else max(worst, m)
    return worst


def servo_summary(
    cfg: RunConfig,
    law: ControlLaw,
    theta_initial: list[float],
    t: FloatArray,
    error: FloatArray,
    window_s: tuple[float, float],
) -> dict[str, Any]:
    """The fields of the module docstring for ``hil sim --json`` (``SimResult.extra``)."""
    from hil.adaptive.mracs import NDelayMracs
    from hil.factory import motor_params

    out: dict[str, Any] = {"theta_initial": theta_initial}
    if cfg.reference.kind == "move":
        out["rest_max_abs_error_counts"] = rest_max_abs_error_counts(cfg, t, error, window_s)
    if isinstance(law, NDelayMracs):
        theta = law.theta
        n_b = 1 if law.shared_b_n else law.n
        if law.load is not None:
            out["load_final"] = law.load.physical(theta, law.nd, law._n_base, law.shared_b_n)
        if cfg.plant.preset is not None and law.m == 0:
            j = motor_params(cfg).inertia_kgm2 * cfg.plant.inertia_factor
            dist = cfg.disturbance
            end = float(t[-1]) if len(t) else 0.0
            if dist.load_step_at_s is not None and dist.load_step_at_s <= end:
                j *= dist.load_inertia_factor
            out["inertia_initial_kg_m2"] = implied_inertia(theta_initial, law.nd, n_b)
            out["inertia_implied_kg_m2"] = implied_inertia(theta, law.nd, n_b)
            out["inertia_true_kg_m2"] = j
    return out
