"""Offline closed-loop simulation of a run configuration (``hil sim``).

Timing models
-------------
Direct (``sim.wire = false``)
    y(i) is the exact plant output at t = iT; u(i) = law(y(i), y_m(i + d)) is applied on
    [iT, (i+1)T) (u_j on its T/n sub-interval): zero computation delay, d = 1, as in the
    papers' simulations. If ``control.delay_periods`` exceeds 1 + (plant dead time in whole
    periods), the extra periods are modelled as a transport delay of the input. With
    ``sim.quantize_encoder = true`` y(i) is read through the drive's encoder instead, whole
    counts as over the wire (Mizuno's DD setup measures the output in counts).
Wire (``sim.wire = true``, d = 2)
    The drive's double buffer exactly as the emulator plays it (docs/architecture.md): at
    t_i = iT the drive latches the encoder, floor(θ·655,360/2π) counts (plus the plant's
    encoder noise), which the controller converts to rad; the setpoint answering period i is
    rounded to int16 mN·m (:func:`drivers.units.torque_nm_to_mnm` semantics), clamped to the
    drive's torque limit, and played out over [(i+1)T, (i+2)T); during [0, T) the drive holds
    zero torque. A lockstep run of the same configuration over the full protocol must give the
    same trajectory to rounding.

Measurement noise
-----------------
``sim.encoder_noise_counts`` (σ in counts) or ``disturbance.output_noise_std`` (output units)
(:func:`hil.build.plant.measurement_noise_std`): read through the encoder, the motor adds
round(σ·N(0, 1)) counts to each reading (seeded by ``sim.seed``); otherwise Gaussian noise is
added to y. Only the measurement is noisy: with noise on, the plant's true position is
recorded too (:attr:`SimResult.y_true`), and :meth:`SimResult.true_position_figures` gives the
error on it.

Metrics
-------
The tracking error is e(i) = y(i) − y_m(i) in output units (rad for the DD motor), evaluated
over the window [``sim.metric_start_s``, ``sim.metric_end_s``) of the run. The torque step
(:attr:`SimResult.torque_step_rms`) is the RMS over the window of the period-to-period
change of each sub-period torque, u_j(i) − u_j(i−1), j = 1..n: the chatter a noisy estimate
puts on the shaft (``du_rms`` is the step *within* a period).

Divergence: a non-finite or too large output (|y| > ``sim.max_abs_y``) or input
(|u| > ``sim.max_abs_u``) stops the run; the result is truncated there and flagged.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import chain
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import ControlLaw, FloatArray
from hil.adaptive.mracs import NDelayMracs
from hil.build.law import build_law, build_reference, effective_torque_limit
from hil.build.plant import build_plant, measurement_noise_std
from hil.config.choices import DIVERGENCE_LIMIT_RAD
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.offline.servo_metrics import rest_max_abs_error_counts, servo_summary
from hil.realtime.controller import Controller

__all__ = ["SimResult", "input_transport_periods", "sim_controller", "sim_result", "simulate",
           "tracking_beyond", "u_beyond", "y_beyond"]


def input_transport_periods(cfg: RunConfig) -> int:
    """Periods between the law's output and the plant input in :func:`simulate`.

    1 over the wire (the drive's double buffer); directly, the part of
    ``control.delay_periods`` that neither the sampling (1) nor the plant's dead time covers.
    The setpoint of period i is played over [(i + this)T, (i + this + 1)T).
    """
    if cfg.sim.wire:
        return 1
    dead_periods = math.floor(cfg.plant.dead_time_s / cfg.control.period_s + 1e-9)
    return max(0, cfg.control.delay_periods - 1 - dead_periods)


@dataclass
class SimResult:
    """Trajectories and summary of one simulated run.

    Attributes
    ----------
    t : ndarray (N,)
        Sample instants iT, s.
    y, y_m, error : ndarray (N,)
        Measured output, reference y_m(i), e(i) = y(i) − y_m(i); output units.
    u : ndarray (N, n)
        Sub-period inputs as computed (after clamp/quantisation), input units.
    theta : ndarray (N, p)
        Parameter estimates after each period (p = 0 if the law has none).
    trace_p : ndarray (N,)
        trace P after each period (NaN if the law has none).
    rms_error, max_abs_error, max_abs_u, du_rms : float
        Over the metric window (see :class:`hil.realtime.controller.ControllerMetrics`).
    diverged : bool
        The run was stopped by the divergence check (``divergence`` says why).
    wall_time_s, cpu_time_s : float
        Wall-clock and this thread's CPU time of the simulation loop, s (setup and the
        conversion to arrays excluded); ``cpu_time_s`` is not part of :meth:`summary`.
    """

    t: FloatArray
    y: FloatArray
    y_m: FloatArray
    error: FloatArray
    u: FloatArray
    theta: FloatArray
    trace_p: FloatArray
    rms_error: float
    max_abs_error: float
    max_abs_u: float
    du_rms: float
    diverged: bool
    divergence: str
    theta_final: list[float]
    error_units: str
    input_units: str
    window_s: tuple[float, float]
    periods: int
    clamped_periods: int
    law: str
    n: int
    delay_periods: int
    wire: bool
    wall_time_s: float
    extra: dict[str, Any] = field(default_factory=dict)
    cpu_time_s: float = math.nan
    y_true: FloatArray | None = None
    """The plant's true output at the sample instants (recorded when there is measurement
    noise, else None: y is the measurement, to the encoder's resolution)."""
    window_periods: tuple[int, int] = (0, 0)
    """The metric window in periods, [first, end)."""

    @property
    def torque_step_rms(self) -> float:
        """RMS of u_j(i) − u_j(i−1) over the metric window (both periods in it), input units."""
        a, b = self.window_periods
        u = self.u[a : min(b, self.periods)]
        if len(u) < 2:
            return 0.0
        return float(np.sqrt(np.mean(np.diff(u, axis=0) ** 2)))

    def true_position_figures(self, cfg: RunConfig) -> dict[str, Any]:
        """With noise on: the error of the plant's *true* output against y_m over the window.

        ``rms_error_true``, ``max_abs_error_true`` (output units) and, for a move reference,
        ``rest_max_abs_error_true_counts`` (:mod:`hil.offline.servo_metrics`). Empty without noise.
        """
        if self.y_true is None:
            return {}
        a, b = self.window_periods
        e = self.y_true - self.y_m
        win = e[a : min(b, self.periods)]
        out: dict[str, Any] = {
            "rms_error_true": float(np.sqrt(np.mean(win**2))) if len(win) else math.nan,
            "max_abs_error_true": float(np.max(np.abs(win))) if len(win) else math.nan,
        }
        if cfg.reference.kind == "move":
            idx = np.arange(self.periods)
            out["rest_max_abs_error_true_counts"] = rest_max_abs_error_counts(
                cfg, self.t, e, (idx >= a) & (idx < b)
            )
        return out

    @property
    def realtime_factor(self) -> float:
        """Simulated time / wall-clock time."""
        sim_s = self.periods * (self.t[1] - self.t[0] if len(self.t) > 1 else 0.0)
        return sim_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (the ``hil sim --json`` document)."""
        return {
            "rms_error": self.rms_error,
            "max_abs_error": self.max_abs_error,
            "max_abs_u": self.max_abs_u,
            "du_rms": self.du_rms,
            "diverged": self.diverged,
            "divergence": self.divergence,
            "theta_final": self.theta_final,
            "error_units": self.error_units,
            "input_units": self.input_units,
            "window_s": list(self.window_s),
            "periods": self.periods,
            "clamped_periods": self.clamped_periods,
            "law": self.law,
            "n": self.n,
            "delay_periods": self.delay_periods,
            "wire": self.wire,
            "realtime_factor": self.realtime_factor,
            **self.extra,
        }


def _estimates(law: ControlLaw) -> tuple[list[float], float]:
    tel = law.telemetry()
    th = tel.get("theta")
    tp = tel.get("trace_p")
    theta = [] if th is None else [float(x) for x in np.atleast_1d(th)]
    return theta, (math.nan if tp is None else float(np.asarray(tp)))


#: The largest |y_m| a reference may reach (output units): beyond it the configuration is
#: refused before the run (``amplitude = 1e300`` would otherwise "track" with a bounded y).
MAX_ABS_REFERENCE = 1e6
#: ``simulate(progress=...)`` is called every this many periods (about 10 ms of the loop).
PROGRESS_EVERY = 4096


def y_beyond(abs_y: float, max_y: float, t_s: float) -> str:
    """Why a run stopped: the measurement left ``sim.max_abs_y`` (the one wording of every
    simulator: scalar, multi-axis, batched)."""
    return f"|y| = {abs_y:.3g} exceeds sim.max_abs_y = {max_y:g} at t = {t_s:g} s"


def tracking_beyond(error: float, limit: float, t_s: float) -> str:
    """Why a run stopped: |y − y_m| beyond the real-time loop's divergence limit."""
    return (f"tracking error {error:.3g} rad exceeds the divergence limit {limit:.3g} rad at "
            f"t = {t_s:g} s (the real-time loop stops there with torque off)")


def u_beyond(big: float, max_u: float, t_s: float) -> str:
    """Why a run stopped: an input beyond ``sim.max_abs_u`` (or not finite)."""
    return f"|u| = {big:.3g} exceeds sim.max_abs_u = {max_u:g} at t = {t_s:g} s"


def simulate(
    cfg: RunConfig,
    *,
    duration_s: float | None = None,
    law: ControlLaw | None = None,
    record_estimates: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Simulate the closed loop described by ``cfg``.

    Parameters
    ----------
    cfg : RunConfig
        Validated configuration.
    duration_s : float, optional
        Override ``sim.duration_s``.
    law : ControlLaw, optional
        Use this law instead of building one from the configuration.
    record_estimates : bool
        Record θ̂ and trace P every period (for :class:`~hil.adaptive.mracs.NDelayMracs` a
        reference to the estimator's θ list per period; other laws: a ``telemetry()`` call).
    progress : callable, optional
        Called as ``progress(periods_done, periods)`` every :data:`PROGRESS_EVERY` periods
        and at the end (``hil sim``'s bar on a terminal).

    Returns
    -------
    SimResult
    """
    if duration_s is not None:
        cfg = cfg.with_duration(duration_s)
    c = cfg.control
    period_s = c.period_s
    n = c.n
    num_periods = cfg.num_periods
    law = build_law(cfg) if law is None else law
    ctrl, ref, (start_i, end_i) = sim_controller(cfg, law)
    wire = cfg.sim.wire
    plant = build_plant(cfg)
    motor = cfg.plant.preset is not None
    # y through the drive's encoder (whole counts): always over the wire, optionally direct.
    counts = wire or cfg.sim.quantize_encoder

    # Transport delay (periods) between the controller and the plant input.
    transport = input_transport_periods(cfg)
    pending: list[list[float]] = [[0.0] * n for _ in range(transport)]
    drive_limit = cfg.drive.torque_limit_nm if wire else math.inf

    # Output noise: the motor's encoder adds its own when y is read in counts.
    rng = np.random.default_rng(cfg.sim.seed)
    noise_std = measurement_noise_std(cfg)
    noise = (
        rng.standard_normal(num_periods) * noise_std
        if noise_std > 0 and not (motor and counts)
        else None
    )

    ys: list[float] = [0.0] * num_periods
    # The true output beside a noisy measurement (the metrics at rest use it).
    trues: list[float] | None = [0.0] * num_periods if noise_std > 0 else None
    us: list[list[float]] = [[]] * num_periods
    theta0, _ = _estimates(law)
    p = len(theta0)
    rec = record_estimates and p > 0
    # θ̂ and trace P: an NDelayMracs estimator publishes a new θ list on every update and never
    # mutates it, so a reference per period is a record (scaled to eq. 36 units after the run,
    # the same products as its telemetry()); other laws go through telemetry().
    mracs = law if isinstance(law, NDelayMracs) else None
    rls = mracs.rls if mracs is not None else None
    raw_rec = rec and rls is not None
    ths: list[list[float]] = [[]] * (num_periods if raw_rec else 0)
    tps: list[float] = [0.0] * (num_periods if raw_rec else 0)
    ths_tel: list[list[float]] = []
    tps_tel: list[float] = []
    tel_rec = rec and not raw_rec
    telemetry = law.telemetry
    max_y = cfg.sim.max_abs_y
    # a motor's shaft angle: the loop's tracking-error limit (a coefficient plant has none)
    max_e = DIVERGENCE_LIMIT_RAD if motor else math.inf
    max_u = cfg.sim.max_abs_u
    diverged = ""
    step = ctrl.step_list
    advance = plant.advance
    encoder = plant.encoder_counts
    output = plant.output
    noise_list = noise.tolist() if noise is not None else None
    clamp_drive = wire and math.isfinite(drive_limit)
    periods = num_periods
    # The loop creates no reference cycles: the cyclic GC only costs time here (its passes
    # over the growing records), so it is paused for the loop and restored after.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        for i in range(num_periods):
            if progress is not None and not i % PROGRESS_EVERY:
                progress(i, num_periods)
            # ---- measurement y(i)
            y = encoder() * RAD_PER_COUNT if counts else output()
            if noise_list is not None:
                y += noise_list[i]
            if trues is not None:
                trues[i] = output()
            if not (-max_y <= y <= max_y):
                diverged = y_beyond(abs(y), max_y, i * period_s)
                periods = i
                break
            if not abs(y - ref[i]) <= max_e:  # the real-time loop's divergence limit
                diverged = tracking_beyond(y - ref[i], max_e, i * period_s)
                periods = i
                break
            ys[i] = y
            # ---- control
            u_list = step(i, y)
            us[i] = u_list
            if raw_rec:
                ths[i] = rls.theta  # type: ignore[union-attr]
                tps[i] = rls.trace_p  # type: ignore[union-attr]
            elif tel_rec:
                tel = telemetry()
                ths_tel.append(np.asarray(tel["theta"], dtype=float).tolist())
                tp = tel.get("trace_p")
                tps_tel.append(math.nan if tp is None else float(np.asarray(tp)))
            big = sum(map(abs, u_list))
            if not big <= max_u:
                big = max(abs(v) if v == v else math.inf for v in u_list)
                if not big <= max_u:
                    diverged = u_beyond(big, max_u, i * period_s)
                    periods = i + 1
                    break
            # ---- plant over [iT, (i+1)T) (its scheduled disturbances included)
            if transport:
                pending.append(u_list)
                applied = pending.pop(0)
            else:
                applied = u_list
            if clamp_drive and (max(applied) > drive_limit or min(applied) < -drive_limit):
                applied = [min(max(v, -drive_limit), drive_limit) for v in applied]
            advance(applied)
        if progress is not None:
            progress(periods, num_periods)
        wall = time.perf_counter() - t0
        cpu = time.thread_time() - c0
    finally:
        if gc_was_enabled:
            gc.enable()

    if not raw_rec:
        ths, tps = ths_tel, tps_tel
    return sim_result(cfg, ctrl, ref, (start_i, end_i), ys=ys, us=us, trues=trues, ths=ths,
                      tps=tps, raw_estimates=raw_rec, theta0=theta0, periods=periods,
                      divergence=diverged, wall_s=wall, cpu_s=cpu)


def sim_controller(cfg: RunConfig, law: ControlLaw
                   ) -> tuple[Controller, FloatArray, tuple[int, int]]:
    """The :class:`Controller` of a simulated run, its reference and metric window (periods).

    Raises ConfigError for a reference no run could follow (beyond :data:`MAX_ABS_REFERENCE`).
    """
    period_s = cfg.control.period_s
    ref = build_reference(cfg, cfg.num_periods + law.delay_periods + 1)
    peak_ref = float(np.max(np.abs(ref))) if len(ref) else 0.0
    if not peak_ref <= MAX_ABS_REFERENCE:  # NaN too: a reference no run could follow
        raise ConfigError(
            f"reference: |y_m| reaches {peak_ref:.3g}, beyond {MAX_ABS_REFERENCE:g} output "
            "units (160,000 revolutions in rad): no run could follow it")
    start_i = math.ceil(cfg.sim.metric_start_s / period_s - 1e-9)
    end_s = cfg.sim.metric_end_s if cfg.sim.metric_end_s is not None else cfg.sim.duration_s
    end_i = math.ceil(end_s / period_s - 1e-9)
    ctrl = Controller(
        law,
        ref,
        torque_limit_nm=effective_torque_limit(cfg),
        quantize_mnm=cfg.sim.wire,
        metric_start=start_i,
        metric_end=end_i,
    )
    return ctrl, ref, (start_i, end_i)


def sim_result(
    cfg: RunConfig,
    ctrl: Controller,
    ref: FloatArray,
    window: tuple[int, int],
    *,
    ys: list[float],
    us: list[list[float]],
    trues: list[float] | None,
    ths: list[list[float]],
    tps: list[float],
    raw_estimates: bool,
    theta0: list[float],
    periods: int,
    divergence: str,
    wall_s: float,
    cpu_s: float,
) -> SimResult:
    """The :class:`SimResult` of a simulated run from its per-period records.

    ``ys``, ``us``, ``trues``, ``ths``, ``tps`` may be longer than ``periods`` (preallocated;
    they are cut here). ``ths``: per period the estimator's own θ list when
    ``raw_estimates`` (an :class:`~hil.adaptive.mracs.NDelayMracs`: scaled to eq. 36 units
    here), else the law's ``telemetry()`` θ.
    """
    law = ctrl.law
    c = cfg.control
    period_s = c.period_s
    n = c.n
    start_i, end_i = window
    p = len(theta0)
    diverged = divergence
    del ys[periods:]
    del us[periods:]
    if trues is not None:
        del trues[periods:]
    if raw_estimates:
        del ths[periods:]
        del tps[periods:]
        assert isinstance(law, NDelayMracs)
        scale = np.array(law.estimate_scale, dtype=np.float64)
        th_arr = np.fromiter(chain.from_iterable(ths), np.float64, periods * p)
        th_arr = th_arr.reshape(periods, p) * scale
        tp_arr = np.asarray(tps, dtype=float)
    else:
        th_arr = np.asarray(ths, dtype=float).reshape(len(ths), p)
        tp_arr = np.asarray(tps, dtype=float)
    y_arr = np.asarray(ys, dtype=float)
    u_arr = np.fromiter(chain.from_iterable(us), np.float64, periods * n).reshape(periods, n)
    ym = ref[:periods].copy()
    t = np.arange(periods, dtype=np.float64) * period_s
    m = ctrl.metrics()
    theta_final, _ = _estimates(law)
    units = cfg.reference.units
    window_s = (start_i * period_s, min(end_i, periods) * period_s)
    wire = cfg.sim.wire
    motor = cfg.plant.preset is not None
    return SimResult(
        t=t,
        y=y_arr,
        y_m=ym,
        error=y_arr - ym,
        u=u_arr,
        theta=th_arr,
        trace_p=tp_arr,
        rms_error=m.rms_error,
        max_abs_error=m.max_abs_error,
        max_abs_u=m.max_abs_u,
        du_rms=m.du_rms,
        diverged=bool(diverged),
        divergence=diverged,
        theta_final=theta_final,
        error_units=units,
        input_units="N·m" if motor else "plant input units",
        window_s=window_s,
        periods=periods,
        clamped_periods=m.clamped_periods,
        law=c.law,
        n=n,
        delay_periods=law.delay_periods,
        wire=wire,
        wall_time_s=wall_s,
        cpu_time_s=cpu_s,
        y_true=None if trues is None else np.asarray(trues, dtype=float),
        window_periods=(start_i, min(end_i, periods)),
        extra=servo_summary(
            cfg, theta0, theta_final, t, y_arr - ym, (start_i, min(end_i, periods))
        ),
    )
