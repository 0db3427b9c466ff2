"""Batched simulation: K independent cases of one structure run at once (``hil sweep``).

:func:`simulate_batch` takes validated configurations and returns, per case, the summary
``hil sim --json`` prints for it (:meth:`hil.offline.sim.SimResult.summary` without
``realtime_factor``, which is a wall-clock figure). Cases that share a structure (the same law
kind, n, d, design constants, period, wire model and motor model) run in one vectorised kernel:
numpy arrays over the case axis, per-case parameters (θ(0), P(0), λ1, λ2, δ, trace band,
limits, plant inertia and load steps, friction torque disturbance, encoder noise, reference,
duration, metric window, divergence bounds), and each case stops on its own (divergence or its
own duration); stopped cases leave the arrays. Every case performs the floating-point
operations of its scalar ``hil sim`` run in the same order (see :mod:`hil.batch.laws` and
:mod:`hil.batch.motor`), so a batched summary equals the scalar one bit for bit; the tests hold
it to 1e-12 relative.

What the kernel covers: the DD-motor preset (friction, current lag, load-inertia step, load
torque, encoder noise, direct or wire timing model) under the n-delay MRACS (adaptive with RLS,
dead zone, forgetting and covariance band, or fixed) in the structure of its generated step
(m = 0, no computational delay, Ω with real zeros or none), or under the PID baseline.
Everything else - coefficient (LTI) plants, the AMF, the naive MRAC, configuration fields the
kernel does not know about set away from their defaults - runs through the scalar simulator,
case by case: still correct, only slower, and counted (``kernel = "scalar"``). So is a batched
case that reaches a path the kernel does not reproduce (a division by zero, a NaN torque):
it is rerun by the scalar simulator, which then records what it raises.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import FloatArray
from hil.batch import jit as batch_jit
from hil.batch.laws import BatchMracs, BatchPid, uniform
from hil.batch.motor import BatchMotor
from hil.batch.support import batch_support, flat_config
from hil.build.law import build_reference, effective_torque_limit
from hil.build.plant import motor_params
from hil.config.run import RunConfig
from hil.offline.servo_metrics import in_rest, rest_schedule, theta_extras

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
    in ``fallback``).
    """

    summary: dict[str, Any] | None
    error: str
    kernel: str
    fallback: str = ""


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


# ------------------------------------------------------------------------------ the kernel
def _round_mnm(w: FloatArray) -> FloatArray:
    """drivers.units.torque_nm_to_mnm_sat(w)[0] * 0.001 for finite w, elementwise."""
    x = w * 1000.0
    pos = np.where(x >= 32_767.5, 32_767.0, np.trunc(x + 0.5))
    neg = np.where(x <= -32_768.5, -32_768.0, -np.trunc(-x + 0.5))
    return np.where(x >= 0.0, pos, neg) * 0.001 + 0.0  # an int 0 is +0.0


class _Group:
    """One structure's cases: setup, the period loop, per-case stop and summaries."""

    def __init__(self, cfgs: Sequence[RunConfig], infos: Sequence[Any]) -> None:
        self.cfgs = cfgs
        laws = [info[0] for info in infos]
        c0 = cfgs[0]
        k = len(cfgs)
        self.k = k
        self.T = c0.control.period_s
        self.n = c0.control.n
        self.wire = c0.sim.wire
        # y through the drive's encoder (whole counts): over the wire, or sim.quantize_encoder
        self.counts = self.wire or bool(getattr(c0.sim, "quantize_encoder", False))
        self.d = laws[0].delay_periods
        d = self.d
        self.num = np.array([c.num_periods for c in cfgs])
        ends = [c.sim.metric_end_s if c.sim.metric_end_s is not None else c.sim.duration_s
                for c in cfgs]
        self.start = np.array([math.ceil(c.sim.metric_start_s / self.T - 1e-9) for c in cfgs])
        self.end = np.array([math.ceil(e / self.T - 1e-9) for e in ends])
        self.max_y = uniform([c.sim.max_abs_y for c in cfgs])
        self.max_u = uniform([c.sim.max_abs_u for c in cfgs])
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
        self.shared_ref = len(rows) == 1
        self.ref_list = self.ref[0].tolist() if self.shared_ref else []
        # limits: the Controller's and the drive's
        lims = [effective_torque_limit(c) for c in cfgs]
        self.lim = uniform([x if x is not None else math.inf for x in lims])
        self.law_lim_same = all(
            getattr(law, "input_limit", None) == (x if x is not None else math.inf)
            for law, x in zip(laws, lims, strict=True)
        )
        self.drive_lim = uniform([c.drive.torque_limit_nm if self.wire else math.inf
                                  for c in cfgs])
        dead = [math.floor(c.plant.dead_time_s / self.T + 1e-9) for c in cfgs]
        transports = {1 if self.wire else max(0, c.control.delay_periods - 1 - dp)
                      for c, dp in zip(cfgs, dead, strict=True)}
        assert len(transports) == 1
        self.transport = transports.pop()
        # the plant
        steps = [(c.disturbance.load_step_at_s, c.disturbance.load_inertia_factor) for c in cfgs]
        noise = [c.disturbance.output_noise_std / RAD_PER_COUNT for c in cfgs]
        self.plant = BatchMotor(
            [_scaled_motor(c) for c in cfgs], period_s=self.T, n=self.n,
            friction=[c.plant.friction for c in cfgs],
            current_lag=[c.plant.current_lag for c in cfgs], load_steps=steps,
            noise_counts_std=noise if self.counts else [0.0] * k,
            seeds=[c.sim.seed for c in cfgs],
        )
        self.torque_events: dict[int, list[tuple[int, float]]] = {}
        for case, c in enumerate(cfgs):
            dist = c.disturbance
            if dist.torque_nm:
                ti = math.ceil(dist.torque_at_s / self.T - 1e-9)
                self.torque_events.setdefault(ti, []).append((case, dist.torque_nm))
        self.sim_noise: FloatArray | None = None
        if not self.counts and any(c.disturbance.output_noise_std > 0 for c in cfgs):
            nz = np.zeros((k, int(self.num.max())))
            for case, c in enumerate(cfgs):
                std = c.disturbance.output_noise_std
                if std > 0:
                    rng = np.random.default_rng(c.sim.seed)
                    nz[case, : c.num_periods] = rng.standard_normal(c.num_periods) * std
            self.sim_noise = nz.T.copy()
        if c0.control.law == "pid":
            self.law: Any = BatchPid([info[1] for info in infos])
        else:
            self.law = BatchMracs(laws[0], [info[1] for info in infos])
            # The MRACS limits its own inputs (NaN -> 0) to the Controller's limit; with the
            # mN·m rounding (at most half a unit up) and the drive's clamp, every torque the
            # motor gets is finite and within this bound: its own clamp is then the identity.
            bound = float(np.max(self.lim)) + (0.0005 if self.wire else 0.0)
            if self.wire:
                bound = min(bound, float(np.max(self.drive_lim)))
            self.plant.bounded = bound <= self.plant.limit
        self.is_pid = c0.control.law == "pid"
        z = np.zeros(k)
        self.sum_e2, self.max_e, self.max_uabs, self.sum_du2 = z.copy(), z.copy(), z.copy(), z
        # error at rest after moves (hil.offline.servo_metrics), -1: no rest period seen yet
        sched = [rest_schedule(c) for c in cfgs]
        self.rest_on = np.array([s is not None for s in sched])
        self.rest_sched = [np.array([s[j] if s else math.inf for s in sched]) for j in range(3)]
        self.rest_max = np.full(k, -1.0)
        self.t_now = 0.0
        self.clamped = np.zeros(k, dtype=np.int64)
        self.pos = np.arange(k)  # original case of each position
        self.pending: list[list[Any]] = []

    # -------------------------------------------------------------- stopping and compaction
    def _keep(self, keep: Any) -> None:
        idx = np.flatnonzero(keep)
        self.pos = self.pos[idx]
        self.num, self.start, self.end = self.num[idx], self.start[idx], self.end[idx]
        self.ref_idx = self.ref_idx[idx]
        for name in ("max_y", "max_u", "lim", "drive_lim"):
            v = getattr(self, name)
            if isinstance(v, np.ndarray):
                setattr(self, name, v[idx])
        for name in ("sum_e2", "max_e", "max_uabs", "sum_du2", "clamped", "rest_on", "rest_max"):
            setattr(self, name, getattr(self, name)[idx])
        self.rest_sched = [a[idx] for a in self.rest_sched]
        if self.sim_noise is not None:
            self.sim_noise = self.sim_noise[:, idx]
        self.pending = [[a[idx] for a in p] for p in self.pending]
        self.plant.keep(idx)
        self.law.keep(idx)
        remap = {int(old): new for new, old in enumerate(idx)}
        self.torque_events = {
            i: [(remap[c], t) for c, t in ev if c in remap] for i, ev in self.torque_events.items()
        }
        self.k = len(idx)

    def _finish(self, at: Any, periods: int, why: Callable[[int], str]) -> None:
        for p in (np.flatnonzero(at) if at.dtype == bool else at):
            case = int(self.pos[p])
            cfg = self.cfgs[case]
            count = max(0, min(int(self.end[p]), periods) - int(self.start[p]))
            ndu = count * (self.n - 1)
            msg = why(int(p))
            self.results[case] = CaseResult(
                {
                    "rms_error": math.sqrt(float(self.sum_e2[p]) / count) if count else 0.0,
                    "max_abs_error": float(self.max_e[p]),
                    "max_abs_u": float(self.max_uabs[p]),
                    "du_rms": math.sqrt(float(self.sum_du2[p]) / ndu) if ndu else 0.0,
                    "diverged": bool(msg),
                    "divergence": msg,
                    "theta_final": self.law.theta_final(int(p)),
                    "error_units": cfg.reference.units,
                    "input_units": "N·m",
                    "window_s": [
                        int(self.start[p]) * self.T, min(int(self.end[p]), periods) * self.T
                    ],
                    "periods": periods,
                    "clamped_periods": int(self.clamped[p]),
                    "law": cfg.control.law,
                    "n": self.n,
                    "delay_periods": self.d,
                    "wire": self.wire,
                    **theta_extras(self._extras_cfg(cfg), self.law.theta_initial(int(p)),
                                   self.law.theta_final(int(p)), (periods - 1) * self.T),
                    **({"rest_max_abs_error_counts": float(self.rest_max[p]) / RAD_PER_COUNT
                        if self.rest_max[p] >= 0.0 else None} if self.rest_on[p] else {}),
                },
                "",
                "batched",
            )

    def _extras_cfg(self, cfg: RunConfig) -> RunConfig:
        """``cfg`` with ``control.mracs.model_order`` = the law's nd, its value anyway: then
        :func:`hil.offline.servo_metrics.theta_extras` reads nd instead of designing the nominal
        model
        again (two matrix exponentials per case)."""
        nd = getattr(self.law, "nd", None)
        p = cfg.control.mracs
        if nd is None or p is None or p.model_order is not None:
            return cfg
        ctl = getattr(self, "_extras_control", None)
        if ctl is None:  # the structural fields it reads are the same for the whole group
            mracs = dataclasses.replace(p, model_order=nd)
            ctl = dataclasses.replace(cfg.control, mracs=mracs)
            self._extras_control = ctl
        return dataclasses.replace(cfg, control=ctl)

    # -------------------------------------------------------------- the loop
    def run(self) -> tuple[dict[int, CaseResult], list[int]]:
        """Simulate every case; returns (results by case, cases to rerun scalar)."""
        self.results: dict[int, CaseResult] = {}
        self.rerun: list[int] = []
        if isinstance(self.law, BatchMracs) and batch_jit.available():
            args = batch_jit.prepare(self)
            if args is not None:
                return self._run_jit(args)
        return self._run_numpy()

    def _run_jit(self, args: dict[str, Any]) -> tuple[dict[int, CaseResult], list[int]]:
        out = batch_jit.run_mracs(args, self.k, self.law.size)
        status, periods, div = out["o_status"], out["o_periods"], out["o_div"]
        self.sum_e2, self.max_e = out["o_sum_e2"], out["o_max_e"]
        self.max_uabs, self.sum_du2 = out["o_max_u"], out["o_sum_du2"]
        self.clamped = out["o_clamped"]
        theta = out["o_theta"]
        self.law.theta_final = lambda p: [float(x) for x in theta[:, p]]
        T = self.T
        for p in range(self.k):
            st = int(status[p])
            if st == 3:
                self.rerun.append(int(self.pos[p]))
                continue
            per = int(periods[p])
            if st == 1:
                why = _y_message(div, self.max_y, per * T)
            elif st == 2:
                why = _u_message(div, self.max_u, (per - 1) * T)
            else:
                why = _no_message
            self._finish(np.array([p]), per, why)
        return self.results, self.rerun

    def _run_numpy(self) -> tuple[dict[int, CaseResult], list[int]]:
        n, d, T = self.n, self.d, self.T
        self.pending = [[np.zeros(self.k) for _ in range(n)] for _ in range(self.transport)]
        nmax = int(self.num.max())
        uniform_window = bool(
            np.all(self.start == self.start[0]) and np.all(self.end == self.end[0])
        )
        with np.errstate(all="ignore"):
            for i in range(nmax):
                if self.k == 0:
                    break
                done = self.num == i
                if done.any():
                    self._finish(done, i, _no_message)
                    self._keep(~done)
                    if self.k == 0:
                        break
                plant = self.plant
                if self.counts:
                    y = plant.encoder_counts() * RAD_PER_COUNT
                else:
                    y = plant.th
                    if self.sim_noise is not None:
                        y = y + self.sim_noise[i]
                ok = np.abs(y) <= self.max_y
                if not ok.all():
                    bad = ~ok
                    self._finish(bad, i, _y_message(y, self.max_y, i * T))
                    self._keep(ok)
                    if self.k == 0:
                        break
                    y = y[ok]
                    plant = self.plant
                if self.shared_ref:
                    ym = self.ref_list[min(i + d, len(self.ref_list) - 1)] + 0.0
                    r_now: Any = self.ref_list[i] + 0.0
                else:
                    ym = self.ref[self.ref_idx, i + d] + 0.0
                    r_now = self.ref[self.ref_idx, i] + 0.0
                ul = self.law.step(y, ym)
                ul = self._controller(ul)
                # metrics over the window
                if uniform_window:
                    in_win: Any = self.start[0] <= i < self.end[0]
                else:
                    in_win = (self.start <= i) & (i < self.end)
                if in_win is not False:
                    self.t_now = i * T
                    self._metrics(y, r_now, ul, in_win)
                # divergence of the input
                big: Any = 0.0
                for u in ul:
                    big = big + np.abs(u)
                over = ~(big <= self.max_u)
                if over.any():
                    big2: Any = None
                    for u in ul:
                        a = np.where(u == u, np.abs(u), math.inf)
                        big2 = a if big2 is None else np.maximum(big2, a)
                    over &= ~(big2 <= self.max_u)
                    if over.any():
                        self._finish(over, i + 1, _u_message(big2, self.max_u, i * T))
                        keep = ~over
                        self._keep(keep)
                        ul = [u[keep] for u in ul]
                        if self.k == 0:
                            break
                ev = self.torque_events.get(i)
                if ev:
                    cases = np.array([c for c, _ in ev])
                    self.plant.set_load_torque(cases, np.array([t for _, t in ev]))
                if self.transport:
                    self.pending.append(ul)
                    applied = self.pending.pop(0)
                else:
                    applied = ul
                dl = self.drive_lim
                if not (isinstance(dl, float) and math.isinf(dl)):
                    applied = [np.minimum(np.maximum(v, -dl), dl) for v in applied]
                nan_cases = self.plant.advance(applied)
                unsafe = nan_cases | self.law.unsafe
                if unsafe.any():
                    self.rerun.extend(int(self.pos[p]) for p in np.flatnonzero(unsafe))
                    self._keep(~unsafe)
        if self.k:
            self._finish(np.ones(self.k, dtype=bool), nmax, _no_message)
        return self.results, self.rerun

    def _controller(self, ul: list[Any]) -> list[Any]:
        """hil.realtime.controller.Controller.step_list: clamp, mN·m rounding, record_applied."""
        lim = self.lim
        if not self.wire and self.law_lim_same and not self.is_pid:
            return ul  # the law limits to the same value: nothing to clamp
        if not self.wire and isinstance(lim, float) and math.isinf(lim):
            return ul
        trigger: Any = True
        if not self.wire:
            trigger = np.zeros(self.k, dtype=bool)
            for u in ul:
                trigger |= (u > lim) | (u < -lim)
            if not trigger.any():
                return ul
        out = []
        changed = np.zeros(self.k, dtype=bool)
        clamped = np.zeros(self.k, dtype=bool)
        for u in ul:
            w = np.minimum(np.maximum(u, -lim), lim)
            clamped |= (u > lim) | (u < -lim)
            if self.wire:
                w = np.where(w - w == 0.0, _round_mnm(w), w)
            w = np.where(trigger, w, u)
            changed |= w != u
            out.append(w)
        clamped &= trigger
        self.clamped = self.clamped + clamped
        res = [np.where(changed, w, u) for w, u in zip(out, ul, strict=True)]
        if self.is_pid:
            self.law.record_applied(res, changed)
        else:
            self.law.record_applied(res)
        return res

    def _metrics(self, y: FloatArray, r_now: Any, ul: list[Any], in_win: Any) -> None:
        e = y - r_now
        sq = self.sum_e2 + e * e
        me = np.maximum(self.max_e, np.abs(e))  # y and y_m are finite: no NaN to propagate
        mu = self.max_uabs
        for u in ul:
            mu = np.maximum(mu, np.abs(u))
        du2: Any = None
        if self.n == 2:
            du = ul[0] - ul[1]
            du2 = self.sum_du2 + du * du
        elif self.n > 2:
            acc: Any = 0.0
            prev = ul[0]
            for cur in ul[1:]:
                du = prev - cur
                acc = acc + du * du
                prev = cur
            du2 = self.sum_du2 + acc
        if self.rest_on.any():
            rest = in_rest(self.t_now, *self.rest_sched) & self.rest_on & in_win
            ae = np.abs(e)
            self.rest_max = np.where(rest & (ae > self.rest_max), ae, self.rest_max)
        if in_win is True:
            self.sum_e2, self.max_e, self.max_uabs = sq, me, mu
            if du2 is not None:
                self.sum_du2 = du2
        else:
            self.sum_e2 = np.where(in_win, sq, self.sum_e2)
            self.max_e = np.where(in_win, me, self.max_e)
            self.max_uabs = np.where(in_win, mu, self.max_uabs)
            if du2 is not None:
                self.sum_du2 = np.where(in_win, du2, self.sum_du2)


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


def _at(v: Any, p: int) -> float:
    return float(v[p]) if isinstance(v, np.ndarray) else float(v)


def _no_message(p: int) -> str:
    return ""


def _y_message(y: FloatArray, max_y: Any, t_s: float) -> Callable[[int], str]:
    """hil.offline.sim's divergence message for the output of the case at position p."""
    def msg(p: int) -> str:
        return (f"|y| = {abs(float(y[p])):.3g} exceeds sim.max_abs_y = {_at(max_y, p):g} "
                f"at t = {t_s:g} s")
    return msg


def _u_message(big: FloatArray, max_u: Any, t_s: float) -> Callable[[int], str]:
    """hil.offline.sim's divergence message for the input of the case at position p."""
    def msg(p: int) -> str:
        return (f"|u| = {float(big[p]):.3g} exceeds sim.max_abs_u = {_at(max_u, p):g} "
                f"at t = {t_s:g} s")
    return msg


# ------------------------------------------------------------------------------ public entry
#: Below this many cases of one structure the scalar simulator is faster than the kernel
#: (whose cost per period is ~200 numpy calls whatever K is).
MIN_GROUP = 8
#: Largest number of cases in one kernel: more, and the working set leaves the CPU caches
#: (per case ~40 arrays of 8 bytes, P is 16 of them).
CHUNK = 2048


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
        # chunks of at most CHUNK cases: beyond that the arrays leave the caches
        nchunks = -(-len(members) // CHUNK)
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
