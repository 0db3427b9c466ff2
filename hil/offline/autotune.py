"""The auto-tuned PID a drive ships: designed on the identified plant within stability margins.

``hil tune pid CONFIG.toml --from IDENT.json``: the best RMS on the plant ``hil identify``
found, with gain margin >= 6 dB and phase margin >= 45° on the identified loop
(:mod:`hil.offline.margins`), integral action on and the friction feedforward from the
identification (docs/identify.md). :func:`config_margins` gives the margins of any PID on a
configuration's plant (``hil tune pid`` prints them for every PID it writes).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.adaptive.baselines import PidPositionLaw, ReferenceTiming
from hil.config.run import LAWS, RunConfig
from hil.errors import ConfigError, HilError
from hil.offline.margins import LoopModel, Margins, pid_margins
from hil.offline.tune import (
    TUNED_TIMINGS,
    PidGains,
    PlantCase,
    dump_toml,
    evaluate_pid,
    restarted_budget,
    restarted_nelder_mead,
    with_pid,
)

if TYPE_CHECKING:
    from hil.offline.identify import Identification

__all__ = [
    "GAIN_MARGIN_DB",
    "INTEGRAL_RATIO",
    "PHASE_MARGIN_DEG",
    "AutoTuneResult",
    "auto_tune_pid",
    "auto_tuned_config_text",
    "config_margins",
    "identified_loop",
]


#: The margins the auto-tuned PID keeps on the identified model, and its integral action:
#: K_i / K_p (the integral corner, rad/s) at least this fraction of the gain crossover.
GAIN_MARGIN_DB = 6.0
PHASE_MARGIN_DEG = 45.0
INTEGRAL_RATIO = 0.1
_AUTO_NAMES = ("kp", "kd", "ki", "derivative_filter_s")
_AUTO_BANDWIDTHS_HZ = (2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 12.0, 14.0, 17.0, 20.0)
_AUTO_ZETAS = (0.7, 1.0, 1.4, 2.0)
_AUTO_KI_RATIOS = (0.1, 0.2, 0.4)


@dataclass
class AutoTuneResult:
    """Outcome of :func:`auto_tune_pid`."""

    gains: PidGains
    margins: Margins
    rms: float
    integral_ratio: float
    grid_feasible: int
    evaluations: int
    wall_time_s: float
    constraints: dict[str, float]
    identified: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (``hil tune pid --from ... --json``)."""
        return {
            "plants": "identified",
            "gains": self.gains.as_config(),
            "objective_rms": self.rms,
            "margins": self.margins.as_dict(),
            "integral_ratio": self.integral_ratio,
            "constraints": self.constraints,
            "grid_feasible": self.grid_feasible,
            "evaluations": self.evaluations,
            "wall_time_s": self.wall_time_s,
            "identified": self.identified,
        }


def identified_loop(cfg: RunConfig, ident: Identification) -> LoopModel:
    """The loop model of the identified plant: Ĵ, b̂, the lag or dead time, the run's timing."""
    from hil.offline.margins import loop_model

    return loop_model(cfg, inertia_kg_m2=ident.inertia_kg_m2.value,
                      viscous=max(ident.viscous_nm_s_per_rad.value, 0.0),
                      current_lag_s=ident.lag_s, dead_time_s=ident.delay_s)


def _violation(m: Margins, gains: PidGains, gm: float, pm: float, ratio: float) -> float:
    """0 when the design meets the margins and the integral action, else how far it is."""
    if not m.stable:
        return 10.0
    wc = 2.0 * math.pi * m.crossover_hz if math.isfinite(m.crossover_hz) else math.inf
    have = gains.ki / (gains.kp * wc) if math.isfinite(wc) and gains.kp > 0 else 0.0
    return (max(0.0, gm - m.gain_margin_db) / gm + max(0.0, pm - m.phase_margin_deg) / pm
            + max(0.0, ratio - have) / ratio)


#: Rounds and trials per round of the compass polish of :func:`auto_tune_pid`.
_POLISH_ROUNDS, _POLISH_TRIALS = 8, 16


def max_auto_tune_evaluations(max_evaluations: int) -> int:
    """An upper bound on :func:`auto_tune_pid`'s simulated designs (a progress bar's ETA): for
    each reference timing the grid, a restarted Nelder-Mead and the compass polish."""
    grid = len(_AUTO_BANDWIDTHS_HZ) * len(_AUTO_ZETAS) * len(_AUTO_KI_RATIOS) * 2
    per_timing = grid + restarted_budget(max_evaluations) + _POLISH_ROUNDS * _POLISH_TRIALS
    return len(TUNED_TIMINGS) * per_timing


def auto_tune_pid(
    cfg: RunConfig,
    ident: Identification,
    *,
    gain_margin_db: float = GAIN_MARGIN_DB,
    phase_margin_deg: float = PHASE_MARGIN_DEG,
    integral_ratio: float = INTEGRAL_RATIO,
    duration_s: float | None = None,
    max_evaluations: int = 200,
    progress: Callable[[str], None] | None = None,
    on_evaluation: Callable[[int], None] | None = None,
) -> AutoTuneResult:
    """The PID for the best RMS on the identified plant, within the margins (module below).

    ``progress`` gets a line per stage, ``on_evaluation`` the count after every simulated
    design (a progress bar, its total :func:`max_auto_tune_evaluations`).

    The RMS is that of ``cfg``'s reference, timing, torque limit and encoder noise on the
    identified plant (:func:`hil.offline.identify.identified_config`); the feedforward is the
    identified inertia and friction (not tuned: a drive takes them from its identification);
    K_p, K_d, K_i and the derivative filter are searched, for both reference timings, under
    the constraints: closed loop stable, gain margin >= ``gain_margin_db`` and phase margin >=
    ``phase_margin_deg`` on the identified loop (:mod:`hil.offline.margins`: lag or dead time and
    the
    wire's delay included), and integral action K_i/K_p >= ``integral_ratio`` × ω_c. Method:
    pole-placement grid (bandwidth 2-20 Hz, ζ 0.7-2, K_i ratio 0.1-0.4, filter T/10 or T/2)
    -> the feasible points simulated -> restarted Nelder-Mead on log10 of the RMS from the
    best, an infeasible point scoring above every feasible one (the search stays inside) ->
    a compass polish (each parameter ±3 % and ±10 % until nothing improves).
    """
    from hil.adaptive.baselines import pid_gains
    from hil.offline.identify import identified_config

    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: the auto-tuned PID needs a motor preset")
    for name, v in (("gain_margin_db", gain_margin_db), ("phase_margin_deg", phase_margin_deg),
                    ("integral_ratio", integral_ratio)):
        if not (math.isfinite(v) and v > 0.0):
            raise ConfigError(f"{name}: must be > 0 (got {v!r})")
    t0 = time.perf_counter()
    doc = cfg.to_dict()
    doc.pop("source", None)
    control = doc["control"]
    for law in LAWS:
        control.pop(law, None)
    control["law"] = "pid"
    from hil.build.config import parse_config

    base = parse_config(doc, source=cfg.source, base_dir=cfg.base_dir)
    id_cfg = parse_config(identified_config(base, ident),
                          source=f"{cfg.source} (identified plant)", base_dir=cfg.base_dir)
    model = identified_loop(cfg, ident)
    j = ident.inertia_kg_m2.value
    ff = {"inertia_ff_kg_m2": j, "coulomb_ff_nm": max(ident.coulomb_nm.value, 0.0),
          "viscous_ff": max(ident.viscous_nm_s_per_rad.value, 0.0)}
    t = cfg.control.period_s
    lo = np.log10([1e-1, 1e-3, 1e-3, t / 100.0])
    hi = np.log10([1e6, 1e4, 1e8, 0.05])
    evaluations = 0
    say = progress or (lambda _s: None)

    def margins_of(g: PidGains) -> Margins:
        return pid_margins(model, g.kp, g.kd, g.ki, g.derivative_filter_s)

    def rms_of(g: PidGains) -> float:
        nonlocal evaluations
        evaluations += 1
        rms = evaluate_pid(id_cfg, g, [PlantCase()], duration_s=duration_s)[0]
        if on_evaluation is not None:
            on_evaluation(evaluations)
        return rms

    def gains(x: Sequence[float], timing: ReferenceTiming) -> PidGains:
        kp, kd, ki, tf = (float(10.0 ** float(v)) for v in x)
        return PidGains(kp=kp, kd=kd, ki=ki, derivative_filter_s=tf,
                        reference_timing=timing, **ff)

    def polish(cand: tuple[float, PidGains], fun: Callable[[np.ndarray], float]
               ) -> tuple[float, PidGains]:
        """Compass search: each parameter ×0.9, ×0.97, ×1.03, ×1.1 in turn, keeping any
        feasible improvement, until a whole round improves nothing (at most 8 rounds). The
        RMS is rugged near rest (friction), where a simplex stalls on a local ridge."""
        f, g = cand
        x = np.log10([g.kp, g.kd, g.ki, g.derivative_filter_s])
        for _round in range(_POLISH_ROUNDS):
            improved = False
            for k in range(4):
                for factor in (0.9, 0.97, 1.03, 1.1):
                    trial = x.copy()
                    trial[k] += math.log10(factor)
                    ft = fun(trial)
                    if ft < math.log10(f):
                        f, x, improved = 10.0**ft, trial, True
            if not improved:
                break
        return f, gains(np.clip(x, lo, hi).tolist(), g.reference_timing)

    best: tuple[float, PidGains] | None = None
    feasible = 0
    for timing in TUNED_TIMINGS:
        scored: list[tuple[float, PidGains]] = []
        for bw in _AUTO_BANDWIDTHS_HZ:
            for zeta in _AUTO_ZETAS:
                for ratio in _AUTO_KI_RATIOS:
                    kp, kd, ki = pid_gains(j, bw, zeta, ratio)
                    for tf in (t / 10.0, t / 2.0):
                        g = gains(np.log10([kp, kd, ki, tf]).tolist(), timing)
                        if _violation(margins_of(g), g, gain_margin_db, phase_margin_deg,
                                      integral_ratio) == 0.0:
                            scored.append((rms_of(g), g))
        feasible += len(scored)
        if not scored:
            say(f"grid ({timing}): no design meets the margins")
            continue
        f0, g0 = min(scored, key=lambda s: s[0])
        say(f"grid ({timing}): {len(scored)} designs meet the margins, best RMS {f0:.3g}")

        def fun(x: np.ndarray, timing: ReferenceTiming = timing) -> float:
            g = gains(np.clip(x, lo, hi).tolist(), timing)
            v = _violation(margins_of(g), g, gain_margin_db, phase_margin_deg, integral_ratio)
            if v > 0.0:
                return 10.0 + v  # above every feasible log10 RMS (< 3)
            return math.log10(rms_of(g))

        x0 = np.log10([g0.kp, g0.kd, g0.ki, g0.derivative_filter_s])
        fx, x = restarted_nelder_mead(fun, x0, lo, hi, max_evaluations)
        cand = (10.0**fx, gains(x.tolist(), timing)) if fx < 3.0 else (f0, g0)
        if cand[0] > f0:
            cand = (f0, g0)
        say(f"Nelder-Mead ({timing}): RMS {cand[0]:.3g}")
        cand = polish(cand, fun)
        say(f"compass polish ({timing}): RMS {cand[0]:.3g}")
        if best is None or cand[0] < best[0]:
            best = cand
    if best is None:
        raise HilError(
            f"no PID meets gain margin >= {gain_margin_db:g} dB and phase margin >= "
            f"{phase_margin_deg:g}° with integral action on the identified plant"
        )
    rms, g = best
    m = margins_of(g)
    wc = 2.0 * math.pi * m.crossover_hz
    return AutoTuneResult(
        gains=g,
        margins=m,
        rms=rms,
        integral_ratio=g.ki / (g.kp * wc),
        grid_feasible=feasible,
        evaluations=evaluations,
        wall_time_s=time.perf_counter() - t0,
        constraints={"gain_margin_db": gain_margin_db, "phase_margin_deg": phase_margin_deg,
                     "integral_ratio": integral_ratio},
        identified=ident.summary(),
    )


def config_margins(cfg: RunConfig, gains: PidGains | None = None) -> Margins:
    """The margins of ``gains`` (default: the configuration's own PID) on its plant."""
    from hil.offline.margins import loop_model

    if gains is None:
        from hil.build.law import build_law

        law = build_law(cfg)
        if not isinstance(law, PidPositionLaw):
            raise ConfigError(f"control.law: margins are of a PID, not {cfg.control.law}")
        kp, kd, ki, tf = law.kp, law.kd, law.ki, law.derivative_filter_s
    else:
        kp, kd, ki, tf = gains.kp, gains.kd, gains.ki, gains.derivative_filter_s
    return pid_margins(loop_model(cfg), kp, kd, ki, tf)


def auto_tuned_config_text(source: dict[str, Any], result: AutoTuneResult, source_name: str,
                           ident_name: str) -> str:
    """The TOML document ``source`` with ``control.law = "pid"`` and the auto-tuned gains
    (the plant stays the configuration's: the gains are designed on the identified one)."""
    doc = with_pid(source, result.gains)
    m = result.margins
    header = [
        f"PID auto-tuned by `hil tune pid {source_name} --from {ident_name}` (hil.offline.autotune."
        "auto_tune_pid: best RMS on the identified plant within the margins).",
        f"On the identified loop: {m.text()}; RMS {result.rms:.4g} rad.",
        f"Constraints: gain margin >= {result.constraints['gain_margin_db']:g} dB, phase margin "
        f">= {result.constraints['phase_margin_deg']:g}°, K_i/K_p >= "
        f"{result.constraints['integral_ratio']:g} × crossover; feedforward from the "
        "identification.",
    ]
    return dump_toml(doc, header)
