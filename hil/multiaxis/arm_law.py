"""Adaptive computed torque for the two-link arm: the arm's base parameters estimated online.

``[group] decoupling = "adaptive_computed_torque"`` (:mod:`hil.multiaxis.config`) is
``"computed_torque"`` with the host's model of the arm learned while it runs: the torques
sent are τ = M̂(q̂) diag(M(0))^-1 u + ĉ(q̂, q̇_m) + F̂(q̇_m), M̂ and ĉ from the estimated **base
parameters** of the planar elbow arm (Spong, Hutchinson and Vidyasagar, *Robot Modeling and
Control*, section 7.4.1; the linear-in-the-parameters form of Craig, Hsu and Sastry, "Adaptive
control of mechanical manipulators", 1987, and of Slotine and Li, 1987):

    τ1 = a q̈1 + β (2 cos q2 q̈1 + cos q2 q̈2 − sin q2 (2 q̇1 q̇2 + q̇2²)) + d q̈2 + b1 q̇1 + f1 sgn q̇1
    τ2 = β (cos q2 q̈1 + sin q2 q̇1²) + d (q̈1 + q̈2) + b2 q̇2 + f2 sgn q̇2

(M11 = a + 2β cos q2, M12 = d + β cos q2, M22 = d: :attr:`firmware_sim.arm.ArmParams.
inertia_terms`), θ = (a, β, d, b1, f1, b2, f2): seven numbers that a payload, a tool or a
changed link change together, whatever the pose. Each joint's law then sees the constant
inertia its configuration holds at every pose and under every payload, as far as the
estimate is right; F̂ is the learned viscous and Coulomb friction of each joint at the
references' velocities q̇_m (a feedforward: at rest it is zero, and the joints' laws hold the
rest with their integral action).

How θ is learned (one default, these constants):

- **The data**: the measured joint angles (the laws' encoders, noise included) and the torques
  the drives played (known to the host: what it sent, through the transport delay and the
  drive's limit). Velocities and accelerations at the centre of a window of
  :data:`WINDOW` periods by a Savitzky–Golay fit of degree :data:`ORDER` (``scipy.signal.
  savgol_coeffs``; 40 ms at T = 2 ms: one count of noise becomes about 0.1 rad/s² of
  acceleration noise, against 6 rad/s² in the moves); the torque over the same window through
  the same smoothing, centred on the same instant (each period's mean torque, averaged with
  the previous period's: the mean over [(k−1)T, (k+1)T], centred at kT). The estimate lags
  the measurement by half a window (20 ms).
- **The estimator**: :class:`hil.adaptive.rls.Rls` with exponential forgetting
  λ = :data:`LAMBDA1` (a memory of about 1/(1 − λ) updates, 2 s of moving), two scalar updates
  per period (joint 1's equation, then joint 2's), P(0) = :data:`P0` (a payload of ±4 kg is
  Δa ≈ 0.6, Δβ ≈ 0.3, Δd ≈ 0.25 kg·m² on DD_ARM2), started from the preset's model,
  projected onto a ≥ a0/10, d ≥ d0/10.
- **Excitation gate**: an update only while an acceleration exceeds :data:`MIN_ACC` (rad/s²):
  at rest the regressor is the friction's alone and forgetting would wind P up.
- **Guard**: the mass matrix the decoupler uses is M̂(q2) only if it is positive definite
  (det above a tenth of the model's there); otherwise the preset's model.

Built in ``hil sim`` only (the wire side applies no decoupler yet, docs/multi_axis.md).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.signal import savgol_coeffs

from firmware_sim.arm import ArmParams
from hil.adaptive.rls import Rls

__all__ = ["BASE_PARAMETERS", "ArmAdaptiveModel", "base_regressor"]

#: The estimated base parameters, in order.
BASE_PARAMETERS: tuple[str, ...] = ("a", "beta", "d", "viscous1", "coulomb1", "viscous2",
                                    "coulomb2")
#: Savitzky–Golay window (periods, odd) and degree of the velocity and acceleration fit.
WINDOW = 21
ORDER = 3
#: Forgetting factor of the base-parameter RLS.
LAMBDA1 = 0.999
#: P(0): the prior variances of θ (kg·m², kg·m², kg·m², N·m·s, N·m, N·m·s, N·m)².
P0: tuple[float, ...] = (1.0, 0.25, 0.1, 1e-3, 0.1, 1e-3, 0.1)
#: Excitation gate: update only while |q̈1| or |q̈2| exceeds this, rad/s².
MIN_ACC = 0.5
#: Velocity scale of the smooth Coulomb sign tanh(q̇ / v), rad/s.
COULOMB_VELOCITY = 0.003


def base_regressor(q2: float, dq1: float, dq2: float, ddq1: float, ddq2: float
                   ) -> tuple[list[float], list[float]]:
    """The rows Y1, Y2 of τ = Y(q, q̇, q̈) θ for θ in :data:`BASE_PARAMETERS` order."""
    s, c = math.sin(q2), math.cos(q2)
    row1 = [ddq1, 2.0 * c * ddq1 + c * ddq2 - s * (2.0 * dq1 * dq2 + dq2 * dq2), ddq2,
            dq1, math.tanh(dq1 / COULOMB_VELOCITY), 0.0, 0.0]
    row2 = [0.0, c * ddq1 + s * dq1 * dq1, ddq1 + ddq2, 0.0, 0.0,
            dq2, math.tanh(dq2 / COULOMB_VELOCITY)]
    return row1, row2


class ArmAdaptiveModel:
    """The arm's model learned online (module docstring): :meth:`observe` once a period,
    :meth:`mass_matrix` and :attr:`inertia_terms` for the decoupler.

    Parameters
    ----------
    params : ArmParams
        The preset's model: the start of the estimate and the guard's fallback.
    period_s : float
        The control period T, s.
    """

    def __init__(self, params: ArmParams, period_s: float) -> None:
        self._params = params
        self._period = period_s
        a0, beta0, d0 = params.inertia_terms
        m1, m2 = params.motor1, params.motor2
        theta0 = [a0, beta0, d0, m1.viscous_nm_s_per_rad, m1.coulomb_nm,
                  m2.viscous_nm_s_per_rad, m2.coulomb_nm]
        lo = [0.1 * a0, -math.inf, 0.1 * d0, -math.inf, -math.inf, -math.inf, -math.inf]
        self.rls = Rls(theta0, list(P0), lambda1=LAMBDA1, theta_min=lo)
        self._vel = savgol_coeffs(WINDOW, ORDER, deriv=1, delta=period_s, use="dot")
        self._acc = savgol_coeffs(WINDOW, ORDER, deriv=2, delta=period_s, use="dot")
        self._smooth = savgol_coeffs(WINDOW, ORDER, deriv=0, use="dot")
        self._q1: deque[float] = deque(maxlen=WINDOW)
        self._q2: deque[float] = deque(maxlen=WINDOW)
        self._tau1: deque[float] = deque(maxlen=WINDOW)
        self._tau2: deque[float] = deque(maxlen=WINDOW)
        self._last_mean: tuple[float, float] | None = None
        self.updates = 0

    @property
    def theta(self) -> list[float]:
        """The estimate, :data:`BASE_PARAMETERS` order."""
        return list(self.rls.theta)

    @property
    def inertia_terms(self) -> tuple[float, float, float]:
        """(â, β̂, d̂), kg·m²."""
        th = self.rls.theta
        return th[0], th[1], th[2]

    def friction(self, dq1: float, dq2: float) -> tuple[float, float]:
        """The learned friction torques of the joints at velocities dq1, dq2, N·m."""
        th = self.rls.theta
        return (th[3] * dq1 + th[4] * math.tanh(dq1 / COULOMB_VELOCITY),
                th[5] * dq2 + th[6] * math.tanh(dq2 / COULOMB_VELOCITY))

    def mass_matrix(self, q2_rad: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """M̂(q2) if positive definite with a margin (module docstring), else the model's."""
        a, beta, d = self.inertia_terms
        c = math.cos(q2_rad)
        m11, m12 = a + 2.0 * beta * c, d + beta * c
        (n11, n12), (_, n22) = self._params.mass_matrix(q2_rad)
        if m11 > 0.0 and d > 0.0 and m11 * d - m12 * m12 > 0.1 * (n11 * n22 - n12 * n12):
            return ((m11, m12), (m12, d))
        return ((n11, n12), (n12, n22))

    def observe(self, q1: float, q2: float, torques: list[list[float]] | None) -> None:
        """Period i: the measured angles y(i) and the torques played over [(i−1)T, iT)
        (None before the first period)."""
        if torques is not None:
            mean = (sum(torques[0]) / len(torques[0]), sum(torques[1]) / len(torques[1]))
            if self._last_mean is not None:
                # the mean over [(k−1)T, (k+1)T], centred at kT = the previous sample's time
                self._tau1.append(0.5 * (self._last_mean[0] + mean[0]))
                self._tau2.append(0.5 * (self._last_mean[1] + mean[1]))
            self._last_mean = mean
        # the newest torque sample is centred at (i − 1)T: the angles' window without y(i)
        if len(self._tau1) == WINDOW and len(self._q1) == WINDOW:
            self._update()
        self._q1.append(q1)
        self._q2.append(q2)

    def _update(self) -> None:
        q1w = np.fromiter(self._q1, float, WINDOW)
        q2w = np.fromiter(self._q2, float, WINDOW)
        ddq1 = float(self._acc @ q1w)
        ddq2 = float(self._acc @ q2w)
        if max(abs(ddq1), abs(ddq2)) < MIN_ACC:
            return
        dq1 = float(self._vel @ q1w)
        dq2 = float(self._vel @ q2w)
        qc = float(self._smooth @ q2w)
        tau1 = float(self._smooth @ np.fromiter(self._tau1, float, WINDOW))
        tau2 = float(self._smooth @ np.fromiter(self._tau2, float, WINDOW))
        row1, row2 = base_regressor(qc, dq1, dq2, ddq1, ddq2)
        self.rls.update(tau1, row1)
        self.rls.update(tau2, row2)
        self.updates += 1
