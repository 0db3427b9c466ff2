"""Servo figures of a run beyond RMS: error at rest after moves, and what θ says about the plant.

``rest_max_abs_error_counts`` (``move`` references only)
    The largest |e| = |y − y_m| in encoder counts (2π/655,360 rad, the DMB1045 encoder and
    the wire's unit) over the *rests*: each rest runs from 0.2 s after its move's end to the
    start of the next move (or the end of the run), inside the metric window. A servo that
    settles within 0.2 s to the encoder's resolution scores ≤ 1-2 counts. ``None`` when no
    period of the window is in a rest.
``theta_initial``
    The estimates at the start of the run (eq. 36 units, then the load terms), beside
    ``theta_final``.
``inertia_initial_kg_m2`` / ``inertia_implied_kg_m2`` / ``inertia_true_kg_m2``
    For the MRACS on a motor preset (m = 0): J = 1 / mean(b̂_j0) (rigid-body model
    1/(J s²)) at the start and the end, next to the plant's inertia (preset ×
    ``plant.inertia_factor`` × ``disturbance.load_inertia_factor`` once its step happened).
``load_final``
    With ``control.mracs.load_terms``: the terms' estimates at the end in physical units
    (bias and Coulomb friction N·m, viscous N·m·s/rad).

The scalar simulator (:mod:`hil.offline.sim`) and the batched one (:mod:`hil.batch.simulate`)
compute these
with the same functions, so their summaries agree.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.friction import LoadTerms, implied_inertia
from hil.config.run import RunConfig

__all__ = [
    "REST_SETTLE_S",
    "in_rest",
    "rest_max_abs_error_counts",
    "rest_schedule",
    "servo_summary",
    "theta_extras",
]

#: Settling allowance after a move's end before the rest counts, s.
REST_SETTLE_S = 0.2


def rest_schedule(cfg: RunConfig) -> tuple[float, float, float] | None:
    """(first move's start, move time + settling, cycle) of a ``move`` reference, else None.

    The cycle is move time + dwell (the moves go back and forth), inf for a single move.
    """
    r = cfg.reference
    if r.kind != "move":
        return None
    cycle = r.move_time_s + r.dwell_s if r.dwell_s is not None else math.inf
    return r.start_s, r.move_time_s + REST_SETTLE_S, cycle


def in_rest(t: Any, start: Any, settle: Any, cycle: Any) -> Any:
    """Whether t lies in a rest (module docstring); floats or arrays (one entry per case)."""
    phase = t - start
    finite = np.isfinite(cycle)
    cyc = np.where(finite, cycle, 1.0)
    local = np.where(finite, phase - np.floor(phase / cyc) * cyc, phase)
    return (phase >= 0.0) & (local >= settle)


def rest_max_abs_error_counts(
    cfg: RunConfig, t: Any, error: Any, in_window: Any
) -> float | None:
    """Max |e| in counts over the rests inside the window (None if no period is in one)."""
    schedule = rest_schedule(cfg)
    if schedule is None:
        return None
    sel = in_rest(t, *schedule) & in_window
    if not np.any(sel):
        return None
    return float(np.max(np.abs(error[sel]))) / RAD_PER_COUNT


def theta_extras(
    cfg: RunConfig, theta_initial: list[float], theta_final: list[float], end_s: float
) -> dict[str, Any]:
    """``theta_initial`` and, for the MRACS on a motor preset, the inertia θ implies and the
    load terms (module docstring), from the configuration and the two estimates alone."""
    from hil.build.law import nominal_model
    from hil.build.plant import motor_params

    out: dict[str, Any] = {"theta_initial": list(theta_initial)}
    c = cfg.control
    p = c.mracs
    if c.law != "mracs" or p is None or cfg.plant.preset is None or not theta_final:
        return out
    nd = p.model_order if p.model_order is not None else len(nominal_model(cfg).a) - 1
    n_b = 1 if p.shared_b_n else c.n
    n_base = nd + n_b
    if len(theta_final) != n_base + len(p.load_terms):  # m > 0: no 1/J reading
        return out
    if p.load_terms:
        from hil.design.limiting_zeros import limiting_zero_polys

        b_l = limiting_zero_polys(cfg.relative_degree, c.n, c.period_s)
        scale = max(abs(float(x)) for b in b_l for x in b)
        terms = LoadTerms(
            p.load_terms,
            period_s=c.period_s,
            delay_periods=c.delay_periods,
            bl_norm=[[float(x) / scale for x in b] for b in b_l],
            friction_velocity=p.friction_velocity,
        )
        out["load_final"] = terms.physical(theta_final, nd, n_base, p.shared_b_n)
    j = motor_params(cfg).inertia_kgm2 * cfg.plant.inertia_factor
    dist = cfg.disturbance
    if dist.load_step_at_s is not None and dist.load_step_at_s <= end_s:
        j *= dist.load_inertia_factor
    out["inertia_initial_kg_m2"] = implied_inertia(theta_initial, nd, n_b)
    out["inertia_implied_kg_m2"] = implied_inertia(theta_final, nd, n_b)
    out["inertia_true_kg_m2"] = j
    return out


def servo_summary(
    cfg: RunConfig,
    theta_initial: list[float],
    theta_final: list[float],
    t: Any,
    error: Any,
    window: tuple[int, int],
) -> dict[str, Any]:
    """Everything of the module docstring for ``hil sim --json`` (``SimResult.extra``);
    ``window`` is the metric window in periods, [first, end)."""
    out = theta_extras(cfg, theta_initial, theta_final, float(t[-1]) if len(t) else 0.0)
    if cfg.reference.kind == "move":
        idx = np.arange(len(t))
        out["rest_max_abs_error_counts"] = rest_max_abs_error_counts(
            cfg, t, error, (idx >= window[0]) & (idx < window[1])
        )
    return out
