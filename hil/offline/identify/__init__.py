"""Identify a DD motor from a run: inertia, friction, load torque, current lag (``hil identify``).

What a drive does at commissioning, as a servo engineer would check it: estimate the plant
from measured positions and the torques the drive really applied, with confidence intervals.

Model
-----
The rigid body of :mod:`firmware_sim.motor` (angle θ rad, torque N·m):

.. math::

    J\\,\\ddot\\theta = \\tau_m - b\\,\\dot\\theta - F_c\\,\\mathrm{sgn}(\\dot\\theta) + \\tau_L,

with J the inertia, b the viscous and F_c the Coulomb friction, τ_L a constant load torque
(gravity, cable pull, a current-sensor offset: the torque the load adds) and τ_m the motor
torque: the applied setpoints u_j (each held for T/n) through either a first-order current
lag T_c (τ̇_m = (u − τ_m)/T_c) or a dead time L (τ_m(t) = u(t − L)).

Discretised exactly on the samples y(i) = θ(iT) + e(i) (e: the encoder's noise and
quantisation), integrated twice over a *segment* of samples i_0..i_1 (multiple shooting: each
segment has its own initial position and velocity):

    y(i) = θ_0 + ω_0 (t_i − t_0)
           + (1/J) [KK(i) − b VV(i) − F_c s (t_i − t_0)²/2 + τ_L (t_i − t_0)²/2] + e(i),

with KK(i) = ∫_{t_0}^{t_i} (t_i − s) τ_m(s) ds (computed from the applied torques on a grid
of 32 steps per sub-interval, the lag or the dead time applied exactly to the held torques),
VV(i) = ∫ θ ds (the trapezoid on the samples; b is small and its regressor barely noisy) and s
the segment's velocity sign. Segments are the runs of one measured velocity sign with
|velocity| > ``min_velocity`` (0.05 rad/s), a sample of margin at each end, cut to at most
``segment_periods`` (50) and at least 10 periods: near a reversal or at rest static friction,
not the model, decides, and those samples are left out.

Why this form and not the second difference Δ²y(i) = y(i+1) − 2y(i) + y(i−1) regressed on
the torque over [(i−1)T, (i+1)T]: in closed loop that torque was computed from y(i − 1),
whose noise e(i − 1) is in Δ²y(i) too, so noise and regressor correlate and the lag estimate
is biased (0.25 ms came out as 1 ms at σ = 1 count). Here the regressors of sample i use only
torques applied before t_i, computed from measurements before it, so e(i) is independent of
them (white measurement noise, no process noise: the output-error model is the true noise
model and least squares is consistent in closed loop).

Estimation
----------
Per segment the initial position and velocity are eliminated (Frisch–Waugh: every column and
y minus its fit by a + b·t on the segment); then linear least squares
(:func:`numpy.linalg.lstsq`) gives (1/J, b/J, F_c/J, τ_L/J), nested in a bounded scalar search
(:func:`scipy.optimize.minimize_scalar`, after a 17-point scan) of the lag or dead time for
the least residual sum of squares: separable least squares, the prediction-error method on
the discretised model. Covariance: per parameter the larger of the least-squares one
(σ̂²(JᵀJ)⁻¹ on the full Jacobian, the lag's column by central differences) and the
cluster-robust sandwich with one cluster per segment; mapped to (J, b, F_c, τ_L) by the delta
method. The intervals are ±1.96 standard errors (95 %); over 20 seeds at σ = 1 count their
coverage was 18–20 of 20 per parameter and the standardised errors had a spread of 0.86–1.07.

``delay_model = "auto"`` fits the lag and the dead time each alone (and no delay at all) and
keeps the smallest residual. A model whose fit is not significantly worse (likelihood ratio
below χ²₁'s 95 % point) is listed in ``indistinct_models`` and each parameter's interval is
widened to cover that model's estimate too: "where the data allow" the model is resolved.

Inputs
------
:func:`data_from_sim` (a :class:`hil.offline.sim.SimResult`: the torque played over [iT, (i+1)T) is
the setpoint of period i − :func:`hil.offline.sim.input_transport_periods`, clamped to the drive's
limit), :func:`data_from_trace` (a ``hil run --log-can`` trace: Feedback positions, and the
Setpoint answering Feedback i played over [(i+1)T, (i+2)T), a missed period holding the last
sub-period torque, as the drive does) and :func:`data_from_rrd` (a recording of ``hil run``
or ``hil sim``: ``servo/position`` and the torques as computed, with the run's configuration
for the timing). :func:`commission` runs an excitation (:func:`excitation_reference`) in
``hil sim`` with the configuration's law, plant and noise.
"""

from __future__ import annotations

from hil.offline.identify.model import DelayModel, Estimate, IdentData, Identification, identify
from hil.offline.identify.runs import (
    commission,
    commissioned_law,
    commissioning_config,
    data_from_rrd,
    data_from_sim,
    data_from_trace,
    excitation_reference,
    identified_config,
)

__all__ = [
    "DelayModel",
    "Estimate",
    "IdentData",
    "Identification",
    "commission",
    "commissioned_law",
    "commissioning_config",
    "data_from_rrd",
    "data_from_sim",
    "data_from_trace",
    "excitation_reference",
    "identified_config",
    "identify",
]
