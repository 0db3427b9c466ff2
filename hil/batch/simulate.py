"""Batched simulation: K independent cases of one structure run at once (``hil sweep``).

:func:`simulate_batch` takes validated configurations and returns, per case, the summary
``hil sim --json`` prints for it (:meth:`hil.offline.sim.SimResult.summary` without
``realtime_factor``, which is a wall-clock figure). Cases that share a structure (the same law
kind, n, d, design constants, period, wire model and plant kind) run in one compiled kernel
(:mod:`hil.batch.jit`, numba) with per-case parameters (θ(0), P(0), λ1, λ2, δ, trace band,
limits, plant parameters and load steps, torque disturbance, noise and seeds, reference,
duration, metric window, divergence bounds); each case stops on its own (divergence or its own
duration). Every case performs the floating-point operations of its scalar ``hil sim`` run in
the same order, so a batched summary equals the scalar one bit for bit; the tests hold it to
1e-12 relative.

What the kernel covers (docs/sweeps.md, "The batched kernel"): the DD-motor preset and
coefficient (LTI) plants, under the n-delay MRACS (adaptive or fixed, m <= 2, one or a shared
B_N, the load terms) read through its :class:`hil.adaptive.structure.MracsStructure`, or the
PID baseline on the motor. Everything else - the AMF, the naive MRAC, configuration fields the
kernel does not know about set away from their defaults, or every case when numba is missing
or ``HIL_BATCH_JIT=0`` - runs through the scalar simulator, case by case: still correct, only
slower, and counted (``kernel = "scalar"``). So is a batched case that reaches a path the
kernel does not reproduce (a division by zero, a NaN torque into the motor): it is rerun by
the scalar simulator, which then records what it raises.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import FloatArray
from hil.batch import jit as batch_jit
from hil.batch.motor import MotorArrays, motor_arrays
from hil.batch.support import batch_support, flat_config, lti_plant
from hil.build.law import build_reference, effective_torque_limit
from hil.build.plant import motor_params
from hil.config.choices import DIVERGENCE_LIMIT_RAD
from hil.config.run import RunConfig
from hil.offline.servo_metrics import rest_schedule, theta_extras
from hil.offline.sim import tracking_beyond, u_beyond, y_beyond

__all__ = [
    "CHUNK",
    "MIN_GROUP",
    "CaseResult",
    "batch_support",
    "flat_config",
    "scalar_summary",
    "simulate_batch",
]


@dataclass
class CaseResult:
    """The outcome of one case: its summary, or the error it raised.

    ``kernel`` is ``"batched"`` or ``"scalar"`` (the scalar simulator ran it, with the reason
    in ``fallback``); ``path`` names the batched implementation that ran it (``"compiled"``
    or ``"numpy"``; empty for a scalar run).
    """

    summary: dict[str, Any] | None
    error: str
    kernel: str
    fallback: str = ""
    path: str = ""


def scalar_summary(cfg: RunConfig) -> dict[str, Any]:
    """The ``hil sim --json`` summary of one case from the scalar simulator (no wall time)."""
    from hil.offline.sim import simulate

    s = simulate(cfg, record_estimates=False).summary()
    s.pop("realtime_factor", None)
    return s


def _run_scalar(cfg: RunConfig, why: str) -> CaseResult:
    try:
        return CaseResult(scalar_summary(cfg), "", "scalar", why)
    except Exception as err:  # a case's crash is that case's result, not the sweep's
        return CaseResult(None, f"{type(err).__name__}: {err}", "scalar", why)


# ------------------------------------------------------------------------------ a group
class _Group:
    """One structure's cases: their per-case arrays, the compiled kernel, the summaries."""

    def __init__(self, cfgs: Sequence[RunConfig], infos: Sequence[Any]) -> None:
        self.cfgs = cfgs
        c0 = cfgs[0]
        k = len(cfgs)
        self.k = k
        self.T = c0.control.period_s
        self.n = c0.control.n
        self.wire = c0.sim.wire
        # y through the drive's encoder (whole counts): over the wire, or sim.quantize_encoder
        self.counts = self.wire or bool(getattr(c0.sim, "quantize_encoder", False))
        self.proto = infos[0][0]
        self.cases = [info[1] for info in infos]  # MracsCase, or the PidPositionLaw
        self.is_pid = c0.control.law == "pid"
        self.d = self.proto.delay_periods
        d = self.d
        self.num = np.array([c.num_periods for c in cfgs])
        ends = [c.sim.metric_end_s if c.sim.metric_end_s is not None else c.sim.duration_s
                for c in cfgs]
        self.start = np.array([math.ceil(c.sim.metric_start_s / self.T - 1e-9) for c in cfgs])
        self.end = np.array([math.ceil(e / self.T - 1e-9) for e in ends])
        self.max_y = np.array([c.sim.max_abs_y for c in cfgs], dtype=float)
        # hil.offline.sim's tracking-error limit: the loop's, for a motor's shaft angle
        self.max_e = np.array([DIVERGENCE_LIMIT_RAD if c.plant.preset is not None else math.inf
                               for c in cfgs], dtype=float)
        self.max_u = np.array([c.sim.max_abs_u for c in cfgs], dtype=float)
        # references, shared between cases with the same reference settings
        refs: dict[str, int] = {}
        rows: list[FloatArray] = []
        idx = []
        width = int(self.num.max()) + d + 1
        for c in cfgs:
            key = repr((c.reference, c.num_periods, self.T, c.base_dir))
            if key not in refs:
                r = build_reference(c, c.num_periods + d + 1)
                row = np.full(width, r[-1])
                row[: len(r)] = r
                refs[key] = len(rows)
                rows.append(row)
            idx.append(refs[key])
        self.ref = np.array(rows)  # (R, width)
        self.ref_idx = np.array(idx)
        # limits: the Controller's and the drive's
        lims = [effective_torque_limit(c) for c in cfgs]
        self.lim = np.array([x if x is not None else math.inf for x in lims], dtype=float)
        self.drive_lim = np.array([c.drive.torque_limit_nm if self.wire else math.inf
                                   for c in cfgs], dtype=float)
        dead = [math.floor(c.plant.dead_time_s / self.T + 1e-9) for c in cfgs]
        transports = {1 if self.wire else max(0, c.control.delay_periods - 1 - dp)
                      for c, dp in zip(cfgs, dead, strict=True)}
        assert len(transports) == 1
        self.transport = transports.pop()
        # the plant: the motor preset, or a coefficient plant
        self.motor = c0.plant.preset is not None
        self.plant: MotorArrays | None = None
        self.lti: tuple[FloatArray, int, int, float] | None = None
        if self.motor:
            self.plant = motor_arrays(
                [_scaled_motor(c) for c in cfgs], period_s=self.T, n=self.n,
                friction=[c.plant.friction for c in cfgs],
                current_lag=[c.plant.current_lag for c in cfgs],
                load_steps=[(c.disturbance.load_step_at_s, c.disturbance.load_inertia_factor)
                            for c in cfgs],
            )
        else:
            plants = [lti_plant(c) for c in cfgs]
            self.lti = (np.array([p[0] for p in plants]), plants[0][1], plants[0][2],
                        plants[0][3])
        self.torque_events: dict[int, list[tuple[int, float]]] = {}
        for case, c in enumerate(cfgs):
            dist = c.disturbance
            if dist.torque_nm:
                ti = math.ceil(dist.torque_at_s / self.T - 1e-9)
                self.torque_events.setdefault(ti, []).append((case, dist.torque_nm))
        # measurement noise, drawn up front as the scalar run draws it: the motor's encoder
        # in whole counts, otherwise added to y
        stds = [c.disturbance.output_noise_std for c in cfgs]
        self.noise: FloatArray | None = None
        self.noise_mode = 0
        if any(x > 0 for x in stds):
            encoder = self.motor and self.counts
            self.noise_mode = 1 if encoder else 2
            self.noise = batch_jit.noise_table(
                [c.sim.seed for c in cfgs],
                [x / RAD_PER_COUNT for x in stds] if encoder else stds,
                [c.num_periods for c in cfgs], int(self.num.max()), encoder)
        # error at rest after moves (hil.offline.servo_metrics)
        sched = [rest_schedule(c) for c in cfgs]
        self.rest_on = np.array([s is not None for s in sched])
        self.rest_sched = [np.array([s[j] if s else math.inf for s in sched]) for j in range(3)]

    # -------------------------------------------------------------- the run
    def run(self) -> tuple[dict[int, CaseResult], list[int]]:
        """Simulate every case; returns (results by case, cases to rerun scalar)."""
        results: dict[int, CaseResult] = {}
        rerun: list[int] = []
        if self.is_pid:
            out = batch_jit.run_pid(batch_jit.prepare_pid(self, self.cases), self.k)
            law = _CompiledLaw(None, None)
        else:
            args = batch_jit.prepare_mracs(self, self.proto, self.cases)
            theta0 = args["theta0"]
            out = batch_jit.run_mracs(args, self.k, theta0.shape[0])
            if args["adaptive"]:  # the law reports θ(0) through its estimator's coordinates
                theta0 = theta0 * args["to_est"][:, None] * args["fe"][:, None]
            law = _CompiledLaw(theta0, out["o_theta"], self.proto.nd)
        status, periods, div = out["o_status"], out["o_periods"], out["o_div"]
        T = self.T
        for p in range(self.k):
            st = int(status[p])
            if st == 3:  # a path the kernel does not reproduce: the scalar run records it
                rerun.append(p)
                continue
            per = int(periods[p])
            msg = ""
            if st == 1:
                msg = y_beyond(float(div[p]), float(self.max_y[p]), per * T)
            elif st == 4:
                msg = tracking_beyond(float(div[p]), float(self.max_e[p]), per * T)
            elif st == 2:
                msg = u_beyond(float(div[p]), float(self.max_u[p]), (per - 1) * T)
            results[p] = CaseResult(self._summary(p, per, msg, out, law), "", "batched",
                                    path="compiled")
        return results, rerun

    def _summary(self, p: int, periods: int, msg: str, out: dict[str, Any],
                 law: _CompiledLaw) -> dict[str, Any]:
        """The case's ``hil sim --json`` summary (hil.offline.sim.SimResult.summary, no wall
        time)."""
        cfg = self.cfgs[p]
        count = max(0, min(int(self.end[p]), periods) - int(self.start[p]))
        ndu = count * (self.n - 1)
        rest = float(out["o_rest"][p])
        th0, th1 = law.theta_initial(p), law.theta_final(p)
        return {
            "rms_error": math.sqrt(float(out["o_sum_e2"][p]) / count) if count else 0.0,
            "max_abs_error": float(out["o_max_e"][p]),
            "max_abs_u": float(out["o_max_u"][p]),
            "du_rms": math.sqrt(float(out["o_sum_du2"][p]) / ndu) if ndu else 0.0,
            "diverged": bool(msg),
            "divergence": msg,
            "theta_final": th1,
            "error_units": cfg.reference.units,
            "input_units": "N·m" if self.motor else "plant input units",
            "window_s": [int(self.start[p]) * self.T, min(int(self.end[p]), periods) * self.T],
            "periods": periods,
            "clamped_periods": int(out["o_clamped"][p]),
            "law": cfg.control.law,
            "n": self.n,
            "delay_periods": self.d,
            "wire": self.wire,
            **theta_extras(self._extras_cfg(cfg, law.nd), th0, th1, (periods - 1) * self.T),
            **({"rest_max_abs_error_counts": rest / RAD_PER_COUNT if rest >= 0.0 else None}
               if self.rest_on[p] else {}),
        }

    def _extras_cfg(self, cfg: RunConfig, nd: int | None) -> RunConfig:
        """``cfg`` with ``control.mracs.model_order`` = the law's nd, its value anyway: then
        :func:`hil.offline.servo_metrics.theta_extras` reads nd instead of designing the nominal
        model
        again (two matrix exponentials per case)."""
        p = cfg.control.mracs
        if nd is None or p is None or p.model_order is not None:
            return cfg
        ctl = getattr(self, "_extras_control", None)
        if ctl is None:  # the structural fields it reads are the same for the whole group
            mracs = dataclasses.replace(p, model_order=nd)
            ctl = dataclasses.replace(cfg.control, mracs=mracs)
            self._extras_control = ctl
        return dataclasses.replace(cfg, control=ctl)


@dataclass
class _CompiledLaw:
    """What :meth:`_Group._summary` reads of a law after the compiled kernel ran."""

    theta0: FloatArray | None  # (size, K), eq. (36) units; None: a PID
    theta: FloatArray | None  # θ at the end, (size, K)
    nd: int | None = None

    def theta_initial(self, pos: int) -> list[float]:
        return [] if self.theta0 is None else [float(x) for x in self.theta0[:, pos]]

    def theta_final(self, pos: int) -> list[float]:
        return [] if self.theta is None else [float(x) for x in self.theta[:, pos]]


def _scaled_motor(cfg: RunConfig) -> Any:
    """The case's motor parameters as hil.build.plant.build_plant scales them (a plant-set member:
    ``plant.inertia_factor``, ``plant.friction_factor``)."""
    prm = motor_params(cfg)
    fi = getattr(cfg.plant, "inertia_factor", 1.0)
    ff = getattr(cfg.plant, "friction_factor", 1.0)
    if fi != 1.0 or ff != 1.0:
        prm = dataclasses.replace(
            prm,
            inertia_kgm2=prm.inertia_kgm2 * fi,
            viscous_nm_s_per_rad=prm.viscous_nm_s_per_rad * ff,
            coulomb_nm=prm.coulomb_nm * ff,
            stiction_nm=prm.stiction_nm * ff,
        )
    return prm


# ------------------------------------------------------------------------------ public entry
#: Below this many cases of one structure the scalar simulator runs them: the kernel's
#: per-case setup (its arrays, the reference) and, in a fresh process, loading the compiled
#: kernel cost about as much as simulating a few cases.
MIN_GROUP = 8
#: Largest number of cases in one kernel call: bounds the per-case arrays, and the noise
#: tables of noisy cases (8 bytes per case and period) to :data:`NOISE_VALUES` values.
CHUNK = 2048
NOISE_VALUES = 4_000_000


def simulate_batch(cfgs: Iterable[RunConfig], *, min_group: int = MIN_GROUP) -> list[CaseResult]:
    """Simulate every configuration; batched where the kernel covers it, else scalar.

    Cases of one structure are batched when there are at least ``min_group`` of them (fewer
    run on the scalar simulator, counted with that reason). Returns one :class:`CaseResult`
    per configuration, in order.
    """
    cfg_list = list(cfgs)
    results: list[CaseResult | None] = [None] * len(cfg_list)
    groups: dict[tuple[Any, ...], list[tuple[int, Any]]] = {}
    for i, cfg in enumerate(cfg_list):
        try:
            key, why, info = batch_support(cfg)
        except Exception as err:  # building the law failed: the scalar run reports it
            key, why, info = None, f"{type(err).__name__}", None
        if key is None:
            results[i] = _run_scalar(cfg, why)
        else:
            groups.setdefault(key, []).append((i, info))
    for members in groups.values():
        if len(members) < min_group:
            why = f"group of {len(members)} < {min_group} cases"
            for i, _ in members:
                results[i] = _run_scalar(cfg_list[i], why)
            continue
        # chunks of at most CHUNK cases (fewer with noise tables: NOISE_VALUES at most)
        most = CHUNK
        if any(cfg_list[i].disturbance.output_noise_std > 0 for i, _ in members):
            longest = max(cfg_list[i].num_periods for i, _ in members)
            most = max(1, min(CHUNK, NOISE_VALUES // max(longest, 1)))
        nchunks = -(-len(members) // most)
        size = -(-len(members) // nchunks)
        for start in range(0, len(members), size):
            chunk = members[start : start + size]
            idx = [i for i, _ in chunk]
            try:
                group = _Group([cfg_list[i] for i in idx], [info for _, info in chunk])
                done, rerun = group.run()
            except Exception as err:  # e.g. a reference that does not build: case by case
                done, rerun = {}, list(range(len(idx)))
                why = f"batch setup failed ({type(err).__name__})"
            else:
                why = "rare path (rerun)"
            for local, res in done.items():
                results[idx[local]] = res
            for local in rerun:
                results[idx[local]] = _run_scalar(cfg_list[idx[local]], why)
    out: list[CaseResult] = []
    for r in results:
        assert r is not None
        out.append(r)
    return out
