"""``hil sim`` of a multi-axis run file: N axes, one period, one group safety rule.

Each axis runs exactly what ``hil sim`` runs for it alone (:mod:`hil.offline.sim`: its law, its
:class:`~hil.realtime.controller.Controller`, its timing model, encoder and noise, its records and
figures, built by the same functions), and the plants are advanced together:

- **independent axes**: each axis's own plant (:func:`hil.build.plant.build_plant` of its
  configuration), so an axis of a multi-axis file gives the same trajectory bit for bit as
  ``hil sim`` of that axis alone (``tests/test_multiaxis_sim.py``);
- **a coupled plant** (``[plant] preset = "DD_ARM2"``): one
  :class:`firmware_sim.arm.ArmPlant` (:func:`hil.multiaxis.config.build_coupled_plant`),
  advanced once per period with every joint's n torques; each joint's law sees its own
  encoder (joint 2's measures the relative angle q2). With ``[group] decoupling =
  "inertia"`` the torques sent are W(q̂) u, W = M diag(M)^-1 at the measured q̂2 of the period,
  with ``"dynamics"`` plus c(q̂2, q̇_m), the Coriolis and centrifugal torques at the
  references' velocities over the period the setpoint plays in (rounded to whole mN·m over
  the wire); ``"computed_torque"`` normalises to the start pose instead, W = M(q̂)
  diag(M(0))^-1; ``"adaptive_computed_torque"`` takes M, the Coriolis terms and a friction
  feedforward from the arm's base parameters learned while it runs
  (:class:`hil.multiaxis.arm_law.ArmAdaptiveModel`, fed each period with the measured angles
  and the torques the drives played); each axis's records keep its law's own u.

Per period i: first every axis's measurement y(i) (the encoder latched at iT), then every
axis's law, then the plants over [iT, (i+1)T) with the torques the timing model applies (over
the wire the setpoints of period i − 1, int16 mN·m, the drive's limit).

Group safety: a fault on any axis ends the run for every axis at that period: a measurement
beyond ``sim.max_abs_y`` or not finite (no axis steps that period), a torque beyond
``sim.max_abs_u`` or not finite, an estimator that met a non-finite value (it freezes:
``Rls.frozen``) or raised :class:`~hil.errors.EstimatorError`. Every axis's records end
there (the faulting period's setpoints are computed and recorded, never applied); the result
names the first faulting axis in file order and its reason, and ``hil sim`` exits 1.

Arm figures: the end-effector (tip) position by forward kinematics of the true joint angles
against the tip path of the joints' references, x = l1 cos q1 + l2 cos(q1 + q2),
y = l1 sin q1 + l2 sin(q1 + q2), its error's RMS and maximum over the group's metric window,
in mm.
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT, torque_nm_to_mnm_sat
from firmware_sim.arm import ArmParams
from hil.adaptive.base import ControlLaw, FloatArray
from hil.adaptive.mracs import NDelayMracs
from hil.build.law import build_law
from hil.build.plant import SimPlant, build_plant, measurement_noise_std
from hil.config.choices import DIVERGENCE_LIMIT_RAD
from hil.errors import EstimatorError
from hil.multiaxis.arm_law import ArmAdaptiveModel
from hil.multiaxis.config import AxisConfig, MultiAxisConfig, build_coupled_plant
from hil.offline.sim import (
    SimResult,
    input_transport_periods,
    sim_controller,
    sim_result,
    tracking_beyond,
    u_beyond,
    y_beyond,
)

__all__ = ["ArmTrace", "MultiSimResult", "group_json", "group_text", "simulate_group", "tip_path"]


def tip_path(params: ArmParams, q1: FloatArray, q2: FloatArray) -> FloatArray:
    """End-effector positions (N, 2) of joint angles q1, q2 (rad), m."""
    l1, l2 = params.link1.length_m, params.link2.length_m
    return np.column_stack((l1 * np.cos(q1) + l2 * np.cos(q1 + q2),
                            l1 * np.sin(q1) + l2 * np.sin(q1 + q2)))


@dataclass
class ArmTrace:
    """The arm's end-effector: true and reference paths (N, 2), m, and the error figures."""

    params: ArmParams
    tip: FloatArray
    tip_ref: FloatArray
    tip_rms_error_mm: float
    tip_max_abs_error_mm: float


@dataclass
class MultiSimResult:
    """A simulated group: one :class:`~hil.offline.sim.SimResult` per axis and the group's figures.

    ``fault_axis`` / ``fault_reason``: the first axis (file order) that faulted and why; None
    and "" when the run completed.
    """

    config: MultiAxisConfig
    axes: dict[str, SimResult]
    periods: int
    fault_axis: str | None
    fault_reason: str
    wall_time_s: float
    cpu_time_s: float
    arm: ArmTrace | None = None
    inertia_true: dict[str, float] = field(default_factory=dict)
    """Coupled joints: the inertia each joint sees at the end pose, M_jj(q2), kg·m²."""

    @property
    def faulted(self) -> bool:
        """The group safety rule ended the run."""
        return self.fault_axis is not None

    @property
    def realtime_factor(self) -> float:
        """Simulated time / wall-clock time of the loop."""
        sim_s = self.periods * self.config.period_s
        return sim_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def group_summary(self) -> dict[str, Any]:
        """The group's figures (the ``group`` section of ``hil sim --json``)."""
        cfg = self.config
        out: dict[str, Any] = {
            "axes": list(cfg.names),
            "node_ids": [a.node_id for a in cfg.axes],
            "coupled_plant": cfg.coupling.preset if cfg.coupling is not None else None,
            "periods": self.periods,
            "period_s": cfg.period_s,
            "n": cfg.n,
            "faulted": self.faulted,
            "fault_axis": self.fault_axis,
            "fault_reason": self.fault_reason,
            "realtime_factor": self.realtime_factor,
        }
        rms = [r.rms_error / RAD_PER_COUNT for r in self.axes.values()
               if r.error_units == "rad"]
        if rms:
            out["worst_rms_error_counts"] = max(rms)
        rest = [r.extra.get("rest_max_abs_error_counts") for r in self.axes.values()]
        rest_vals = [v for v in rest if v is not None]
        if rest_vals:
            out["worst_rest_max_abs_error_counts"] = max(rest_vals)
        if self.arm is not None:
            out["tip_rms_error_mm"] = self.arm.tip_rms_error_mm
            out["tip_max_abs_error_mm"] = self.arm.tip_max_abs_error_mm
        return out


class _Axis:
    """One axis's controller, timing model and records (what :func:`hil.offline.sim.simulate`
    keeps)."""

    def __init__(self, axis: AxisConfig, law: ControlLaw | None, plant: SimPlant | None) -> None:
        cfg = axis.run
        self.axis = axis
        self.cfg = cfg
        self.law = build_law(cfg) if law is None else law
        self.ctrl, self.ref, self.window = sim_controller(cfg, self.law)
        self.plant = plant
        num = cfg.num_periods
        n = cfg.control.n
        wire = cfg.sim.wire
        self.counts = wire or cfg.sim.quantize_encoder
        self.pending: list[list[float]] = [[0.0] * n for _ in range(input_transport_periods(cfg))]
        self.drive_limit = cfg.drive.torque_limit_nm if wire else math.inf
        noise_std = measurement_noise_std(cfg)
        motor = cfg.plant.preset is not None
        rng = np.random.default_rng(cfg.sim.seed)
        self.noise: list[float] | None = (
            (rng.standard_normal(num) * noise_std).tolist()
            if noise_std > 0 and not (motor and self.counts) else None)
        self.ys: list[float] = [0.0] * num
        self.trues: list[float] | None = [0.0] * num if noise_std > 0 else None
        self.us: list[list[float]] = [[]] * num
        self.theta0 = _theta(self.law)
        mracs = self.law if isinstance(self.law, NDelayMracs) else None
        self.rls = mracs.rls if mracs is not None else getattr(self.law, "rls", None)
        self.raw = mracs is not None and self.rls is not None and bool(self.theta0)
        self.ths: list[list[float]] = []
        self.tps: list[float] = []
        self.max_y = cfg.sim.max_abs_y
        self.max_u = cfg.sim.max_abs_u
        # a motor's shaft angle: the loop's tracking-error limit (a coefficient plant has none)
        self.max_e = DIVERGENCE_LIMIT_RAD if motor else math.inf

    def measure_fault(self, i: int, y: float, true: float) -> str:
        """Record y(i); the reason it ends the run, or ""."""
        if self.noise is not None:
            y += self.noise[i]
        if not (-self.max_y <= y <= self.max_y):
            return y_beyond(abs(y), self.max_y, i * self.cfg.control.period_s)
        if not abs(y - self.ref[i]) <= self.max_e:  # the real-time loop's divergence limit
            return tracking_beyond(y - self.ref[i], self.max_e, i * self.cfg.control.period_s)
        self.ys[i] = y
        if self.trues is not None:
            self.trues[i] = true
        return ""

    def step_fault(self, i: int) -> str:
        """Run the law on y(i) and record; the reason it ends the run, or ""."""
        try:
            u = self.ctrl.step_list(i, self.ys[i])
        except EstimatorError as err:
            self.us[i] = [math.nan] * self.cfg.control.n
            self._record()
            return f"estimator: {err}"
        self.us[i] = u
        self._record()
        t = i * self.cfg.control.period_s
        big = max(abs(v) if v == v else math.inf for v in u)
        if not big <= self.max_u:
            return u_beyond(big, self.max_u, t)
        if self.rls is not None and self.rls.frozen:
            return (f"non-finite estimate: the estimator froze on a non-finite value "
                    f"at t = {t:g} s")
        return ""

    def _record(self) -> None:
        if not self.theta0:
            return
        if self.raw:
            self.ths.append(self.rls.theta)  # type: ignore[union-attr]
            self.tps.append(self.rls.trace_p)  # type: ignore[union-attr]
            return
        tel = self.law.telemetry()
        self.ths.append(np.asarray(tel["theta"], dtype=float).tolist())
        tp = tel.get("trace_p")
        self.tps.append(math.nan if tp is None else float(np.asarray(tp)))

    def applied(self, i: int, sent: list[float] | None = None) -> list[float]:
        """The torques the plant gets over [iT, (i+1)T) (transport delay, drive limit) when
        period i sends ``sent`` (None: the law's own torques)."""
        u = self.us[i] if sent is None else sent
        if self.pending:
            self.pending.append(u)
            u = self.pending.pop(0)
        lim = self.drive_limit
        if max(u) > lim or min(u) < -lim:
            u = [min(max(v, -lim), lim) for v in u]
        return u

    def result(self, periods: int, divergence: str, wall_s: float, cpu_s: float) -> SimResult:
        return sim_result(self.cfg, self.ctrl, self.ref, self.window, ys=self.ys, us=self.us,
                          trues=self.trues, ths=self.ths, tps=self.tps,
                          raw_estimates=self.raw, theta0=self.theta0, periods=periods,
                          divergence=divergence, wall_s=wall_s, cpu_s=cpu_s)


def _theta(law: ControlLaw) -> list[float]:
    th = law.telemetry().get("theta")
    return [] if th is None else [float(x) for x in np.atleast_1d(th)]


def simulate_group(
    cfg: MultiAxisConfig,
    *,
    duration_s: float | None = None,
    laws: dict[str, ControlLaw] | None = None,
) -> MultiSimResult:
    """Simulate every axis of ``cfg`` together (module docstring).

    Parameters
    ----------
    cfg : MultiAxisConfig
        Validated multi-axis configuration.
    duration_s : float, optional
        Override ``sim.duration_s`` (every axis).
    laws : dict, optional
        Axis name -> a law to use instead of the one its configuration builds.
    """
    if duration_s is not None:
        cfg = cfg.with_duration(duration_s)
    laws = laws or {}
    unknown = set(laws) - set(cfg.names)
    if unknown:
        raise KeyError(f"laws: no axis {', '.join(sorted(unknown))}")
    coupled = cfg.coupling is not None
    arm = build_coupled_plant(cfg) if coupled else None
    axes = [_Axis(a, laws.get(a.name), None if coupled else build_plant(a.run))
            for a in cfg.axes]
    if arm is not None:
        axes.sort(key=lambda ax: ax.axis.joint if ax.axis.joint is not None else 0)
    decouple = None
    learned: ArmAdaptiveModel | None = None
    played: list[list[float]] | None = None
    if cfg.coupling is not None and cfg.group.decoupling != "none":
        velocities = None
        if cfg.group.decoupling in ("dynamics", "computed_torque", "adaptive_computed_torque"):
            velocities = (_reference_velocity(axes[0]), _reference_velocity(axes[1]))
        if cfg.group.decoupling == "adaptive_computed_torque":
            learned = ArmAdaptiveModel(cfg.coupling.params, cfg.period_s)
        decouple = _Decoupler(cfg.coupling.params, quantize=axes[0].cfg.sim.wire,
                              velocities=velocities,
                              start_pose=cfg.group.decoupling in (
                                  "computed_torque", "adaptive_computed_torque"),
                              model=learned)
    num = cfg.num_periods
    periods = num
    fault_axis: str | None = None
    reason = ""
    gc_was_enabled = gc.isenabled()
    gc.disable()  # no reference cycles in the loop (as hil.offline.sim.simulate)
    try:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        for i in range(num):
            # ---- every axis's measurement at iT
            if arm is not None:
                enc = arm.encoder_counts()
                out = arm.output()
                for j, ax in enumerate(axes):
                    y = enc[j] * RAD_PER_COUNT if ax.counts else out[j]
                    why = ax.measure_fault(i, y, out[j])
                    if why and fault_axis is None:
                        fault_axis, reason = ax.axis.name, why
            else:
                for ax in axes:
                    plant = ax.plant
                    assert plant is not None
                    true = plant.output()
                    y = plant.encoder_counts() * RAD_PER_COUNT if ax.counts else true
                    why = ax.measure_fault(i, y, true)
                    if why and fault_axis is None:
                        fault_axis, reason = ax.axis.name, why
            if fault_axis is not None:
                periods = i
                break
            # ---- every axis's law
            for ax in axes:
                why = ax.step_fault(i)
                if why and fault_axis is None:
                    fault_axis, reason = ax.axis.name, why
            if fault_axis is not None:
                periods = i + 1
                break
            # ---- the plants over [iT, (i+1)T)
            if arm is not None and decouple is not None:
                if learned is not None:
                    learned.observe(axes[0].ys[i], axes[1].ys[i], played)
                sent = decouple([ax.us[i] for ax in axes], axes[1].ys[i], i)
                played = [ax.applied(i, sent[j]) for j, ax in enumerate(axes)]
                arm.advance(played)
            elif arm is not None:
                arm.advance([ax.applied(i) for ax in axes])
            else:
                for ax in axes:
                    ax.plant.advance(ax.applied(i))  # type: ignore[union-attr]
        wall = time.perf_counter() - t0
        cpu = time.thread_time() - c0
    finally:
        if gc_was_enabled:
            gc.enable()
    order = {name: k for k, name in enumerate(cfg.names)}
    axes.sort(key=lambda ax: order[ax.axis.name])
    results: dict[str, SimResult] = {}
    for ax in axes:
        why = reason if ax.axis.name == fault_axis else (
            f"group stop: axis {fault_axis}: {reason}" if fault_axis is not None else "")
        results[ax.axis.name] = ax.result(periods, why, wall, cpu)
    trace = None
    inertia: dict[str, float] = {}
    if arm is not None and cfg.coupling is not None:
        params = cfg.coupling.plant_params
        trace = _arm_trace(params, [results[a.name] for a in cfg.axes])
        q2 = arm.position_rad[1]
        mass = params.mass_matrix(q2)
        for a in cfg.axes:
            if a.joint is not None:
                inertia[a.name] = mass[a.joint][a.joint]
                if "inertia_true_kg_m2" in results[a.name].extra:
                    results[a.name].extra["inertia_true_kg_m2"] = inertia[a.name]
    return MultiSimResult(config=cfg, axes=results, periods=periods, fault_axis=fault_axis,
                          fault_reason=reason, wall_time_s=wall, cpu_time_s=cpu, arm=trace,
                          inertia_true=inertia)


def _reference_velocity(ax: _Axis) -> list[float]:
    """Per period i, the reference velocity over the period the setpoint of i plays in,
    [(i + k)T, (i + k + 1)T), k the axis's transport delay: (y_m(i+k+1) - y_m(i+k)) / T."""
    k = len(ax.pending)
    ref = ax.ref
    num = ax.cfg.num_periods
    period = ax.cfg.control.period_s
    return [(float(ref[i + k + 1]) - float(ref[i + k])) / period for i in range(num)]


class _Decoupler:
    """τ = M(q̂) diag(M(q̂))^-1 u per sub-period (``[group] decoupling = "inertia"``,
    :mod:`hil.multiaxis.config`), q̂2 the measured joint-2 angle; with ``start_pose``
    (``"computed_torque"``) τ = M(q̂) diag(M(0))^-1 u; over the wire rounded to whole mN·m as
    the drive receives it (:func:`drivers.units.torque_nm_to_mnm_sat`)."""

    def __init__(self, params: ArmParams, *, quantize: bool,
                 velocities: tuple[list[float], list[float]] | None = None,
                 start_pose: bool = False, model: ArmAdaptiveModel | None = None) -> None:
        self._params = params
        self._quantize = quantize
        self._beta = params.inertia_terms[1]
        self._v = velocities
        self._model = model
        self._start: tuple[float, float] | None = None
        if start_pose:
            (d1, _), (_, d2) = params.mass_matrix(0.0)
            self._start = (d1, d2)

    def __call__(self, u: list[list[float]], q2: float, i: int = 0) -> list[list[float]]:
        if self._model is not None:  # the learned model (hil.multiaxis.arm_law)
            (m11, m12), (_, m22) = self._model.mass_matrix(q2)
            self._beta = self._model.inertia_terms[1]
        else:
            (m11, m12), (_, m22) = self._params.mass_matrix(q2)
        d1, d2 = (m11, m22) if self._start is None else self._start
        w11, w12, w21, w22 = m11 / d1, m12 / d2, m12 / d1, m22 / d2
        u1, u2 = u
        c1 = c2 = 0.0
        if self._v is not None:  # Coriolis and centrifugal torques at the reference velocities
            v1, v2 = self._v[0][i], self._v[1][i]
            hs = self._beta * math.sin(q2)
            c1, c2 = -hs * (2.0 * v1 * v2 + v2 * v2), hs * v1 * v1
            if self._model is not None:  # and the learned friction at the references' velocities
                f1, f2 = self._model.friction(v1, v2)
                c1, c2 = c1 + f1, c2 + f2
        t1 = [w11 * a + w12 * b + c1 for a, b in zip(u1, u2, strict=True)]
        t2 = [w21 * a + w22 * b + c2 for a, b in zip(u1, u2, strict=True)]
        if self._quantize:
            t1 = [torque_nm_to_mnm_sat(v)[0] * 0.001 for v in t1]
            t2 = [torque_nm_to_mnm_sat(v)[0] * 0.001 for v in t2]
        return [t1, t2]


def _arm_trace(params: ArmParams, joints: list[SimResult]) -> ArmTrace:
    """The tip's true and reference paths and its error over the metric window."""
    j1, j2 = joints

    def true(r: SimResult) -> FloatArray:
        return r.y_true if r.y_true is not None else r.y

    tip = tip_path(params, true(j1), true(j2))
    ref = tip_path(params, j1.y_m, j2.y_m)
    a, b = j1.window_periods
    err = np.hypot(*(tip - ref)[a:b].T) * 1e3
    return ArmTrace(
        params=params, tip=tip, tip_ref=ref,
        tip_rms_error_mm=float(np.sqrt(np.mean(err**2))) if len(err) else math.nan,
        tip_max_abs_error_mm=float(np.max(err)) if len(err) else math.nan,
    )


def group_json(result: MultiSimResult) -> dict[str, Any]:
    """The ``hil sim --json`` document of a group: ``axes`` (name -> the single-axis document,
    :func:`hil.offline.sim_report.sim_summary`, plus ``node_id``) and ``group``
    (:meth:`group_summary`)."""
    from hil.offline.sim_report import sim_summary

    axes: dict[str, Any] = {}
    for a in result.config.axes:
        doc = sim_summary(result.axes[a.name], a.run)
        axes[a.name] = {"node_id": a.node_id, **doc}
    return {"axes": axes, "group": result.group_summary()}


def group_text(result: MultiSimResult) -> str:
    """The text summary: each axis's (:func:`hil.offline.sim_report.sim_text`), then the group's."""
    from hil.offline.sim_report import sim_text

    cfg = result.config
    g = result.group_summary()
    lines = [f"hil sim {cfg.source}: {len(cfg.axes)} axes ("
             + ", ".join(f"{a.name} node {a.node_id}" for a in cfg.axes) + ")"
             + (f" on the coupled plant {cfg.coupling.preset}" if cfg.coupling else "")
             + f", {result.periods} periods of {cfg.period_s * 1e3:g} ms"]
    for a in cfg.axes:
        text = sim_text(result.axes[a.name], a.run).splitlines()
        lines.append(f"axis {a.name}:")
        lines.extend(text[1:-1])  # without the head and the speed: the group's
    if result.arm is not None:
        lines.append(f"end effector: error of the tip against the reference path rms "
                     f"{g['tip_rms_error_mm']:.4g} mm, max {g['tip_max_abs_error_mm']:.4g} mm")
    if result.faulted:
        lines.append(f"GROUP STOP: axis {result.fault_axis}: {result.fault_reason} "
                     "(every axis stopped at that period)")
    else:
        lines.append("every axis bounded (no fault)")
    lines.append(f"simulated {result.realtime_factor:.0f}x real time")
    return "\n".join(lines)


