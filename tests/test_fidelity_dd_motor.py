"""Mizuno section 7 on the DMB1045 model (friction + current lag): the dead zone's units, and
convergence of the adaptive MRACS from wrong inertia estimates, through ``hil.offline.sim``."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.units import RAD_PER_COUNT
from firmware_sim.motor import DMB1045
from hil.build.config import parse_config
from hil.config.run import RunConfig
from hil.offline.sim import SimResult, simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
INV_J = 1.0 / DMB1045.inertia_kgm2  # 1/J of the rotor (Mizuno Table 1), true b_j0 of eq. (51)


def _cfg(name: str, **sections: dict[str, Any]) -> RunConfig:
    """The example ``name`` with the given TOML sections updated key by key."""
    with open(EXAMPLES / name, "rb") as fh:
        doc: dict[str, Any] = tomllib.load(fh)
    for sec, values in sections.items():
        doc.setdefault(sec, {}).update(values)
    return parse_config(doc)


def _rms(res: SimResult, start_s: float, end_s: float) -> float:
    w = (res.t >= start_s - 1e-9) & (res.t < end_s - 1e-9)
    return float(np.sqrt(np.mean(res.error[w] ** 2)))


def _b_sum(theta: Any) -> float:
    """b̂_10 + b̂_20: with the section-4 design u_1 ≈ u_2, so only the sum is excited."""
    return float(sum(list(theta)[2:]))


@pytest.mark.parametrize("name", ["dd_motor_mracs.toml", "dd_motor_wire.toml"])
def test_section7_dead_zone_in_degrees_lets_the_example_adapt(name: str) -> None:
    """The paper's δ = 0.001 read as degrees (docs/papers.md#units-of-δ-and-p0): read as rad it
    exceeds every prediction error and θ̂ never moves; read as degrees the estimate moves (b̂ by
    > 10 %) and the example tracks better than the same law with adaptive = false over the
    metric window, within 1e-3 rad, with the input bounded by 5 N·m (1/6 of rated)."""
    cfg = _cfg(name)
    dz = cfg.estimator.dead_zone
    assert dz == pytest.approx(math.radians(0.001), rel=1e-4)
    assert 1.0 < dz / RAD_PER_COUNT < 2.0

    ada = simulate(cfg)
    fixed = simulate(_cfg(name, estimator={"adaptive": False}))
    as_rad = simulate(_cfg(name, estimator={"dead_zone": 0.001}))
    for res in (ada, fixed, as_rad):
        assert not res.diverged
    assert as_rad.theta_final == list(as_rad.theta[0])  # the rad reading blocks adaptation
    moved = np.abs(np.asarray(ada.theta_final[2:]) / np.asarray(ada.theta[0][2:]) - 1.0)
    assert np.max(moved) > 0.1
    assert ada.rms_error < 0.95 * fixed.rms_error
    assert ada.max_abs_error < 1e-3
    assert ada.max_abs_u < 5.0


@pytest.mark.parametrize("scale", [0.2, 5.0])
def test_adaptive_mracs_converges_from_wrong_inertia_on_dmb1045(scale: float) -> None:
    """dd_motor_wire.toml (d = 2, encoder counts, int16 mN·m; Coulomb 0.3 N·m, stiction, viscous
    friction and the 0.25 ms current lag), 12 s, starting from b̂_j0 = scale/J, i.e. an
    inertia estimate J/scale 5x too large (0.2) or 5x too small (5.0).

    The tracking error converges: its RMS over [8, 12) s is below 0.7x that over [0, 2) s and
    below half that of the same law with adaptive = false from the same estimate (measured
    4.5e-4 vs 8.1e-4 and 6.5e-3 rad for 0.2; 4.1e-4 vs 1.1e-3 and 4.8e-3 rad for 5.0).

    The gain estimate does NOT approach 1/J: the rigid-body model (51) has no friction term,
    and the Coulomb friction (0.3 N·m) exceeds this reference's inertial torque (J·a ≈ 0.11
    N·m), so least squares explains part of the friction with a lower gain. It converges
    instead to one friction-biased value whichever side it starts from (b̂_10 + b̂_20 ≈ 37 vs
    2/J = 87: the two starts, 25x apart, end within 20 % of each other, below 0.6 · 2/J). With
    the friction switched off the same run does approach 1/J: |b̂ sum − 2/J| shrinks to below
    a quarter of its initial value (measured 0.04 and 0.08 of it; the dead zone stops it
    short)."""
    est = {"theta0": "scaled", "theta0_scale": scale}
    dur = 12.0
    ada = simulate(_cfg("dd_motor_wire.toml", estimator=est), duration_s=dur)
    fixed = simulate(
        _cfg("dd_motor_wire.toml", estimator={**est, "adaptive": False}), duration_s=dur
    )
    smooth = simulate(
        _cfg("dd_motor_wire.toml", estimator=est, plant={"friction": False}), duration_s=dur
    )
    for res in (ada, fixed, smooth):
        assert not res.diverged
    # The fixed gains 5x too high (scale 0.2) drive the torque to the 30 N·m limit.
    assert ada.max_abs_u < 30.0 and smooth.max_abs_u < 30.0 and fixed.max_abs_u <= 30.0
    b0 = _b_sum(ada.theta[0])
    assert b0 == pytest.approx(2.0 * scale * INV_J, rel=1e-6)
    late = _rms(ada, 8.0, dur)
    assert late < 0.7 * _rms(ada, 0.0, 2.0)
    assert late < 0.5 * _rms(fixed, 8.0, dur)
    # Friction bias: the limit is well below 2/J ...
    assert _b_sum(ada.theta_final) < 0.6 * 2.0 * INV_J
    # ... and independent of the start (the other start's limit, same configuration).
    other = simulate(
        _cfg("dd_motor_wire.toml", estimator={**est, "theta0_scale": 1.0 / scale}),
        duration_s=dur,
    )
    assert _b_sum(ada.theta_final) == pytest.approx(_b_sum(other.theta_final), rel=0.2)
    # Without friction the model structure is right and b̂ approaches 1/J.
    err0 = abs(b0 - 2.0 * INV_J)
    assert abs(_b_sum(smooth.theta_final) - 2.0 * INV_J) < 0.25 * err0
