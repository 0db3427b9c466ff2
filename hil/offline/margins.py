"""Stability margins of the PID position loop on a DD-motor model (``hil tune pid``).

The loop a servo engineer draws: the PID of :class:`hil.adaptive.baselines.PidPositionLaw`
(feedback part; feedforward does not change stability) on the rigid body with its viscous
friction, current lag and dead time, sampled and held every period, with the transport delay
of the timing model (over the wire the setpoint of period i plays over [(i+1)T, (i+2)T)).
Coulomb friction and the torque limit are left out: margins are a property of the linear loop.

Controller (on −y; e = r − y, the integrator sums e(k)T after computing u(k), the derivative
is the backward difference through the backward-Euler low-pass α = T_f/(T_f + T)):

    C(z) = K_p + K_i T / (z − 1) + K_d (1 − α)(z − 1) / (T (z − α))

Plant: x = (θ, ω[, τ_m]) with J ω̇ = τ_m − b ω, T_c τ̇_m = u − τ_m; the dead time L = mT + l is
m whole periods and a fractional l (the held input switches l into the period: the exact
discretisation x(k+1) = Φ x(k) + Γ_0 u(k) + Γ_1 u(k−1)). P(z) is the pulse transfer function
from u(k) to y(k); L(z) = C(z) P(z).

Margins, on the frequency response over (0, π/T): the **phase margin** is the least
180° + ∠L over every gain crossover |L| = 1; the **gain margin** the least 1/|L| over every
phase crossover (∠L = −180° mod 360°) with |L| < 1, in dB: the factor by which the loop gain
can grow before the closed loop goes unstable. A PID on a double integrator is conditionally
stable (its phase starts at −270°), so a phase crossover with |L| > 1 gives the **lower gain
margin**: how far the gain can *drop*. ``stable`` is from the closed-loop poles (the roots of
D_C D_P + N_C N_P), which is what the margins are margins of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm
from scipy.signal import ss2tf

from firmware_sim.plant import discretize
from hil.adaptive.base import FloatArray

__all__ = ["LoopModel", "Margins", "loop_model", "pid_margins"]

_GRID = 4000


@dataclass(frozen=True)
class LoopModel:
    """The linear plant of the loop: rigid body, viscous friction, current lag, delays."""

    period_s: float
    inertia_kg_m2: float
    viscous_nm_s_per_rad: float = 0.0
    current_lag_s: float = 0.0
    dead_time_s: float = 0.0
    transport_periods: int = 1

    def polynomials(self) -> tuple[FloatArray, FloatArray]:
        """(N_P, D_P) of P(z) in descending powers of z."""
        t = self.period_s
        j, b, tc = self.inertia_kg_m2, self.viscous_nm_s_per_rad, self.current_lag_s
        if tc > 0.0:
            a = np.array([[0.0, 1.0, 0.0], [0.0, -b / j, 1.0 / j], [0.0, 0.0, -1.0 / tc]])
            bm = np.array([[0.0], [0.0], [1.0 / tc]])
        else:
            a = np.array([[0.0, 1.0], [0.0, -b / j]])
            bm = np.array([[0.0], [1.0 / j]])
        c = np.zeros((1, a.shape[0]))
        c[0, 0] = 1.0
        m, frac = divmod(self.dead_time_s / t, 1.0)
        if frac < 1e-12:
            frac = 0.0
        elif frac > 1.0 - 1e-12:
            m, frac = m + 1.0, 0.0
        el = frac * t
        phi, g0 = discretize(a, bm, t - el)
        phi = expm(a * t)
        if el > 0.0:
            _, gl = discretize(a, bm, el)
            g1 = expm(a * (t - el)) @ gl
        else:
            g1 = np.zeros_like(bm)
        n0, den = ss2tf(phi, g0.reshape(-1, 1), c, np.zeros((1, 1)))
        n1, _ = ss2tf(phi, g1.reshape(-1, 1), c, np.zeros((1, 1)))
        # P(z) = (z N0 + N1) / (z D) · z^-(transport + m)
        num = np.polyadd(np.polymul([1.0, 0.0], n0[0]), n1[0])
        shift = self.transport_periods + int(m) + 1
        den_full = np.polymul(den, np.concatenate([[1.0], np.zeros(shift)]))
        return np.trim_zeros(np.asarray(num, dtype=float), "f"), np.asarray(den_full, dtype=float)


def loop_model(cfg: Any, *, inertia_kg_m2: float | None = None, viscous: float | None = None,
               current_lag_s: float | None = None, dead_time_s: float = 0.0) -> LoopModel:
    """The :class:`LoopModel` of a run configuration's motor (:func:`hil.build.plant.plant_params`,
    the timing of :func:`hil.offline.sim.input_transport_periods`), each part overridable."""
    from hil.build.plant import plant_params
    from hil.offline.sim import input_transport_periods

    prm = plant_params(cfg)
    lag = prm.current_lag_s if cfg.plant.current_lag else 0.0
    return LoopModel(
        period_s=cfg.control.period_s,
        inertia_kg_m2=prm.inertia_kgm2 if inertia_kg_m2 is None else inertia_kg_m2,
        viscous_nm_s_per_rad=(prm.viscous_nm_s_per_rad if cfg.plant.friction else 0.0)
        if viscous is None else viscous,
        current_lag_s=lag if current_lag_s is None else current_lag_s,
        dead_time_s=dead_time_s,
        transport_periods=input_transport_periods(cfg),
    )


@dataclass(frozen=True)
class Margins:
    """Stability margins of one loop (module docstring); angles in degrees, gains in dB."""

    gain_margin_db: float
    phase_margin_deg: float
    lower_gain_margin_db: float
    crossover_hz: float
    stable: bool

    def meets(self, gain_margin_db: float, phase_margin_deg: float) -> bool:
        """Stable with at least these margins."""
        return bool(self.stable and self.gain_margin_db >= gain_margin_db
                    and self.phase_margin_deg >= phase_margin_deg)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``inf`` as None)."""
        def fin(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {"gain_margin_db": fin(self.gain_margin_db),
                "phase_margin_deg": fin(self.phase_margin_deg),
                "lower_gain_margin_db": fin(self.lower_gain_margin_db),
                "crossover_hz": fin(self.crossover_hz), "stable": self.stable}

    def text(self) -> str:
        """One line for the command's output."""
        def db(v: float) -> str:
            return f"{v:.2f} dB" if math.isfinite(v) else "inf"

        pm = f"{self.phase_margin_deg:.1f}°" if math.isfinite(self.phase_margin_deg) else "inf"
        return (f"gain margin {db(self.gain_margin_db)}, phase margin {pm} at "
                f"{self.crossover_hz:.3g} Hz, lower gain margin "
                f"{db(self.lower_gain_margin_db)}, closed loop "
                f"{'stable' if self.stable else 'UNSTABLE'}")


def _controller(period_s: float, kp: float, kd: float, ki: float, filter_s: float
                ) -> tuple[FloatArray, FloatArray]:
    t = period_s
    alpha = filter_s / (filter_s + t)
    zm1 = np.array([1.0, -1.0])
    zma = np.array([1.0, -alpha])
    num = np.polyadd(np.polyadd(kp * np.polymul(zm1, zma), ki * t * zma),
                     kd * (1.0 - alpha) / t * np.polymul(zm1, zm1))
    return np.asarray(num, dtype=float), np.asarray(np.polymul(zm1, zma), dtype=float)


def closed_loop_poles(model: LoopModel, kp: float, kd: float, ki: float, filter_s: float,
                      gain: float = 1.0) -> FloatArray:
    """Roots of D_C D_P + gain · N_C N_P (the closed loop with the loop gain scaled)."""
    nc, dc = _controller(model.period_s, kp, kd, ki, filter_s)
    npl, dpl = model.polynomials()
    char = np.polyadd(np.polymul(dc, dpl), gain * np.polymul(nc, npl))
    return np.asarray(np.roots(char), dtype=complex)


def pid_margins(model: LoopModel, kp: float, kd: float, ki: float, filter_s: float = 0.0
                ) -> Margins:
    """The margins of the PID (gains in N·m/rad, N·m·s/rad, N·m/(rad·s)) on ``model``."""
    t = model.period_s
    nc, dc = _controller(t, kp, kd, ki, filter_s)
    npl, dpl = model.polynomials()
    w = np.geomspace(1e-3 / t, math.pi / t * (1.0 - 1e-9), _GRID)
    z = np.exp(1j * w * t)
    loop = np.polyval(nc, z) * np.polyval(npl, z) / (np.polyval(dc, z) * np.polyval(dpl, z))
    mag = np.abs(loop)
    phase = np.degrees(np.unwrap(np.angle(loop)))
    logm = np.log(mag)
    pm, wc = math.inf, math.nan
    for k in np.nonzero(np.sign(logm[1:]) != np.sign(logm[:-1]))[0]:
        f = logm[k] / (logm[k] - logm[k + 1])
        ph = phase[k] + f * (phase[k + 1] - phase[k])
        margin = (ph + 180.0 + 180.0) % 360.0 - 180.0
        if margin < pm:
            pm, wc = margin, w[k] + f * (w[k + 1] - w[k])
    turns = np.floor((phase + 180.0) / 360.0)
    gm, lower = math.inf, math.inf
    for k in np.nonzero(turns[1:] != turns[:-1])[0]:
        target = 360.0 * max(turns[k], turns[k + 1]) - 180.0
        f = (target - phase[k]) / (phase[k + 1] - phase[k])
        lm = logm[k] + f * (logm[k + 1] - logm[k])
        db = -20.0 * lm / math.log(10.0)
        if db > 0.0:
            gm = min(gm, db)
        else:
            lower = min(lower, -db)
    poles = closed_loop_poles(model, kp, kd, ki, filter_s)
    stable = bool(np.max(np.abs(poles)) < 1.0)
    return Margins(float(gm), float(pm), float(lower),
                   float(wc) / (2.0 * math.pi) if math.isfinite(wc) else math.nan, stable)
