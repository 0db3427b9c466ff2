"""Adaptive MRACS vs the baselines a servo engineer would use, over a plant set (issue: honest
comparison).

Controllers (each keeps its settings fixed across the whole plant set):

* ``adaptive``  — the n-delay limiting-zero MRACS with the load terms (bias, Coulomb, viscous),
  started from the nominal model (rotor inertia, the preset's nominal friction), the settings of
  ``hil/data/demo.toml``;
* ``mracs_fixed`` — the same law with adaptation off (θ fixed at that nominal start);
* ``pid_nominal`` — the PID with feedforward tuned by :func:`hil.offline.tune.tune_pid` at the
  nominal
  plant;
* ``pid_robust``  — the same PID family tuned for the best worst case over the plant set.

Plants: the DMB1045 preset (friction and current lag on) with inertia 0.5, 1, 2, 5, 10 × the
rotor's and friction 0, 1, 2 × the preset's; references: the demo's minimum-jerk moves
(``move``) and the papers' step plus sine through 1/(1 − 0.98 z^-1)^2 (``step_sine``); over
the wire (d = 2, int16 mN·m torque, encoder counts), T = 2 ms, n = 2. The PIDs are tuned per
reference (the most favourable choice for them). The metric is the RMS of e = y − y_m over
the whole run (the adaptation transient included). Every cell is a ``hil sim`` run of a
configuration written to ``configs/`` in the output directory, so any cell can be re-run by hand.

Writes into the output directory (default ``out/robustness/``) ``robustness.md`` (tables),
a CSV with one row per run, a PNG plot (RMS vs inertia) and, with ``--json``, prints
everything as JSON.

Usage: .venv/bin/python tools/robustness.py [--out out/robustness] [--duration 4] [--jobs 2]
       [--pid-evaluations 400] [--json]
       .venv/bin/python tools/robustness.py --commissioned [--out out/robustness] [--jobs 2]

``--commissioned`` (issue 17, "identify, then adapt" against "identify, then fix the gains"):
on every scenario (the 15 plants × both references; encoder noise σ = 1 and 2 counts; a 0.5 N·m
load torque at rest; 0.01 rad moves; a creep then a 1 rad move; a payload change mid-run to
0.3× and 5×; a current lag of 0.5 and 1 ms) one ``hil identify`` commissioning run (the 5 s
excitation under the demo's adaptive law started from the nominal model, on the scenario's
initial plant with its noise; the scheduled load torque and payload change come after
commissioning) commissions both the adaptive law (its nominal model: θ(0) from Ĵ, the load
terms from the identified friction and load) and the auto-tuned PID (``hil tune pid --from``:
gain margin >= 6 dB, phase margin >= 45° on the identified loop, integral action, friction
feedforward from the identification, tuned on the scenario's reference on the identified
plant). The fixed rows stay: the adaptive law from the nominal model, the fixed-gain MRACS and
the shipped PIDs (``examples/compare/``). Columns: RMS (rad and counts), rest max (counts,
true position), torque step RMS (N·m), peak torque (N·m), inertia estimate / true at the end.
Writes ``commissioned.md``, ``commissioned.csv`` and ``commissioned.json`` and every cell's
configuration under ``commissioned/``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing
import signal
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.units import RAD_PER_COUNT  # noqa: E402
from hil.build.config import load_config, parse_config  # noqa: E402
from hil.offline.sim import simulate  # noqa: E402
from hil.offline.tune import (  # noqa: E402
    FRICTION_FACTORS,
    INERTIA_FACTORS,
    PidGains,
    PlantCase,
    dump_toml,
    tune_pid,
)

CONTROLLERS = ("adaptive", "mracs_fixed", "pid_nominal", "pid_robust")
LABELS = {
    "adaptive": "adaptive MRACS",
    "mracs_fixed": "fixed-gain MRACS",
    "pid_nominal": "PID tuned at nominal",
    "pid_robust": "PID tuned for worst case",
}
#: The law the tables compare (the demo's law before the robust options; its own file since the
#: demo moved to the robust law with encoder noise, see its header).
DEMO = ROOT / "examples" / "compare" / "comparison_law.toml"
COMPARE_DIR = ROOT / "examples" / "compare"
#: The initial-estimate mode that is the nominal model (rigid body: exact, b = 1/J).
THETA0_NOMINAL = "dc_matched"

REFERENCES: dict[str, dict[str, Any]] = {
    "move": {
        "kind": "move",
        "units": "rad",
        "amplitude": 1.0,
        "move_time_s": 0.6,
        "dwell_s": 0.4,
        "start_s": 0.1,
    },
    "step_sine": {
        "kind": "step_sine",
        "units": "rad",
        "amplitude": 0.5,
        "sine_amplitude": 0.5,
        "frequency_hz": 0.5,
        "start_s": 0.1,
        "model_num": [1.0],
        "model_den": [1.0, -1.96, 0.9604],
    },
}


def base_doc(ref: str, duration_s: float) -> dict[str, Any]:
    """The demo's configuration with reference ``ref``, the whole run as metric window."""
    import tomllib

    doc = tomllib.loads(DEMO.read_text(encoding="utf-8"))
    for section in ("bus", "drive", "timing", "telemetry"):  # hil run only
        doc.pop(section, None)
    doc["reference"] = dict(REFERENCES[ref])
    doc["sim"] = {"duration_s": duration_s, "metric_start_s": 0.0, "wire": True}
    return doc


def adaptive_doc(ref: str, duration_s: float, adaptive: bool) -> dict[str, Any]:
    """The demo's law started from the nominal model (theta0 nominal, nominal friction)."""
    doc = base_doc(ref, duration_s)
    est = dict(doc.get("estimator", {}))
    est["theta0"] = THETA0_NOMINAL
    est.pop("theta0_scale", None)
    est["load_theta0"] = "nominal"
    est["adaptive"] = adaptive
    doc["estimator"] = est
    return doc


def pid_doc(ref: str, duration_s: float, gains: PidGains) -> dict[str, Any]:
    doc = base_doc(ref, duration_s)
    doc.pop("estimator", None)
    control = {k: v for k, v in doc["control"].items() if not isinstance(v, dict)}
    control["law"] = "pid"
    control["pid"] = gains.as_config()
    doc["control"] = control
    return doc


def with_plant(doc: dict[str, Any], case: PlantCase) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    plant = dict(out["plant"])
    plant["inertia_factor"] = case.inertia_factor
    plant["friction_factor"] = case.friction_factor
    out["plant"] = plant
    return out


def run_case(path: str) -> dict[str, Any]:
    """One cell: ``hil sim`` of the written configuration (top level: picklable)."""
    cfg = load_config(path)
    res = simulate(cfg, record_estimates=False)
    s = res.summary()
    return {
        "rms_error": res.rms_error,
        "max_abs_error": res.max_abs_error,
        "max_abs_u": res.max_abs_u,
        "diverged": res.diverged,
        "rest_max_abs_error_counts": s.get("rest_max_abs_error_counts"),
        "rms_error_counts": res.rms_error / RAD_PER_COUNT,
    }


def _tune(args: tuple[str, str, float, int]) -> tuple[str, str, dict[str, Any]]:
    ref, plants, duration_s, evaluations = args
    doc = pid_doc(ref, duration_s, _placeholder_gains())
    cfg = parse_config(doc, source=f"robustness:{ref}")
    res = tune_pid(cfg, plants, max_evaluations=evaluations)
    return ref, plants, res.summary()


def _placeholder_gains() -> PidGains:
    return PidGains(1.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, "current")


def _gains(summary: dict[str, Any]) -> PidGains:
    g = summary["gains"]
    return PidGains(
        kp=g["kp"],
        kd=g["kd"],
        ki=g["ki"],
        derivative_filter_s=g["derivative_filter_s"],
        inertia_ff_kg_m2=g["inertia_ff_kg_m2"],
        coulomb_ff_nm=g["coulomb_ff_nm"],
        viscous_ff=g["viscous_ff"],
        reference_timing=g["reference_timing"],
    )


def pid_summary_from(path: Path) -> dict[str, Any]:
    """The tuning summary a PID configuration written by this tool stands for (its gains; the
    objective and bounds from its header comment are not re-read)."""
    import tomllib

    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    return {"gains": doc["control"]["pid"], "objective_rms": math.nan, "worst_plant": "(given)",
            "at_bound": [], "source": str(path)}


def _fmt(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    return f"{x:.3g}"


def compare(
    out: Path,
    *,
    duration_s: float = 4.0,
    jobs: int = 2,
    pid_evaluations: int = 400,
    refs: tuple[str, ...] = ("move", "step_sine"),
    inertias: tuple[float, ...] = INERTIA_FACTORS,
    frictions: tuple[float, ...] = FRICTION_FACTORS,
    tuned: dict[tuple[str, str], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Tune the PIDs, run every cell, write the table, CSV and plot; return the results.

    ``tuned`` maps (reference, "nominal" | "robust") to a
    :meth:`hil.offline.tune.TuneResult.summary`
    to use instead of tuning (tests). Each controller's configuration at the nominal plant is
    also written as ``configs/<controller>_<reference>.toml`` in ``out``.
    """
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    cfg_dir = out / "configs"
    cfg_dir.mkdir(exist_ok=True)
    plants = [PlantCase(j, f) for j in inertias for f in frictions]
    with _pool(jobs) as pool:
        if tuned is None:
            tasks = [(r, p, duration_s, pid_evaluations) for r in refs
                     for p in ("nominal", "robust")]
            tuned = {(r, p): s for r, p, s in _progress(
                pool.imap(_tune, tasks), len(tasks), "PID tunings (minutes each)", "tuning")}
        cells: list[tuple[str, str, PlantCase, str]] = []
        for ref in refs:
            docs = {
                "adaptive": adaptive_doc(ref, duration_s, True),
                "mracs_fixed": adaptive_doc(ref, duration_s, False),
                "pid_nominal": pid_doc(ref, duration_s, _gains(tuned[(ref, "nominal")])),
                "pid_robust": pid_doc(ref, duration_s, _gains(tuned[(ref, "robust")])),
            }
            for ctrl, doc in docs.items():
                header = [f"tools/robustness.py: {LABELS[ctrl]}, reference {ref}, nominal plant"]
                if ctrl.startswith("pid_"):
                    t = tuned[(ref, ctrl[4:])]
                    header.append(
                        f"tuned by hil.offline.tune.tune_pid --plants {ctrl[4:]}: worst RMS "
                        f"{t['objective_rms']:.4g} rad at {t['worst_plant']}; at a search bound: "
                        f"{', '.join(t['at_bound']) or 'none'}"
                    )
                (cfg_dir / f"{ctrl}_{ref}.toml").write_text(
                    dump_toml(doc, header), encoding="utf-8"
                )
                for case in plants:
                    name = f"{ctrl}_{ref}_J{case.inertia_factor:g}_f{case.friction_factor:g}"
                    path = cfg_dir / f"{name}.toml"
                    path.write_text(
                        dump_toml(with_plant(doc, case), [f"tools/robustness.py cell {name}"]),
                        encoding="utf-8",
                    )
                    cells.append((ctrl, ref, case, str(path)))
        results = _progress(pool.imap(run_case, [c[3] for c in cells], chunksize=4),
                            len(cells), "cells")
    rows = []
    for (ctrl, ref, case, cell_path), r in zip(cells, results, strict=True):
        rows.append(
            {
                "controller": ctrl,
                "reference": ref,
                "inertia_factor": case.inertia_factor,
                "friction_factor": case.friction_factor,
                "config": str(Path(cell_path).relative_to(out)),
                **r,
            }
        )
    summary = _summarise(rows, refs)
    doc = {
        "duration_s": duration_s,
        "metric": "RMS of e = y - y_m over the whole run, rad",
        "rows": rows,
        "summary": summary,
        "pid_tuning": {f"{r}/{p}": s for (r, p), s in tuned.items()},
        "wall_time_s": time.perf_counter() - t0,
    }
    _write(out, doc, refs, inertias, frictions)
    return doc


def _summarise(rows: list[dict[str, Any]], refs: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for ref in refs:
        per: dict[str, Any] = {}
        for ctrl in CONTROLLERS:
            sel = [r for r in rows if r["controller"] == ctrl and r["reference"] == ref]
            rms = [r["rms_error"] if not r["diverged"] else math.inf for r in sel]
            k = max(range(len(sel)), key=lambda i: rms[i])
            nominal = [
                r["rms_error"]
                for r in sel
                if r["inertia_factor"] == 1.0 and r["friction_factor"] == 1.0
            ]
            rest = [r["rest_max_abs_error_counts"] for r in sel]
            per[ctrl] = {
                "worst_rms": rms[k],
                "worst_plant": f"J×{sel[k]['inertia_factor']:g} f×{sel[k]['friction_factor']:g}",
                "nominal_rms": nominal[0] if nominal else None,
                "worst_rest_counts": max(x for x in rest) if all(
                    x is not None for x in rest) else None,
            }
        ada = per["adaptive"]["worst_rms"]
        per["worst_case_ratio_pid_robust_over_adaptive"] = per["pid_robust"]["worst_rms"] / ada
        per["nominal_ratio_pid_nominal_over_adaptive"] = (
            per["pid_nominal"]["nominal_rms"] / per["adaptive"]["nominal_rms"]
        )
        out[ref] = per
    return out


def _write(
    out: Path,
    doc: dict[str, Any],
    refs: tuple[str, ...],
    inertias: tuple[float, ...],
    frictions: tuple[float, ...],
) -> None:
    rows = doc["rows"]
    with (out / "robustness.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [
        "# Adaptive MRACS vs baselines over the plant set",
        "",
        "DMB1045 preset (friction and 0.25 ms current lag), over the wire (d = 2), T = 2 ms, "
        f"n = 2, {doc['duration_s']:g} s per run; RMS of e = y − y_m over the whole run, rad. "
        "Each controller keeps its settings across the plant set; the PIDs are tuned per "
        "reference (`hil.offline.tune`). Produced by `tools/robustness.py`.",
    ]
    by = {(r["controller"], r["reference"], r["inertia_factor"], r["friction_factor"]): r
          for r in rows}
    for ref in refs:
        lines += ["", f"## Reference `{ref}`", ""]
        lines.append("| inertia × | friction × | " + " | ".join(LABELS[c] for c in CONTROLLERS)
                     + " |")
        lines.append("|---|---|" + "---|" * len(CONTROLLERS))
        for j in inertias:
            for f in frictions:
                cells = [by[(c, ref, j, f)] for c in CONTROLLERS]
                lines.append(
                    f"| {j:g} | {f:g} | "
                    + " | ".join(_fmt(math.inf if c["diverged"] else c["rms_error"])
                                 for c in cells) + " |"
                )
        s = doc["summary"][ref]
        lines.append("| **worst** | | " + " | ".join(
            f"**{_fmt(s[c]['worst_rms'])}** ({s[c]['worst_plant']})" for c in CONTROLLERS) + " |")
        if ref == "move":
            lines.append("| max rest error, counts | | " + " | ".join(
                _fmt(s[c]["worst_rest_counts"]) for c in CONTROLLERS) + " |")
        lines += [
            "",
            f"Worst case: PID tuned for worst case / adaptive = "
            f"**{s['worst_case_ratio_pid_robust_over_adaptive']:.3g}×**. "
            f"Nominal: PID tuned at nominal / adaptive = "
            f"**{s['nominal_ratio_pid_nominal_over_adaptive']:.3g}×**.",
        ]
    lines += ["", "PID gains (tuned by `hil.offline.tune.tune_pid`):", ""]
    for key, t in doc["pid_tuning"].items():
        g = t["gains"]
        lines.append(
            f"- `{key}`: kp {g['kp']:.4g}, kd {g['kd']:.4g}, ki {g['ki']:.3g}, T_f "
            f"{g['derivative_filter_s'] * 1e3:.3g} ms, J_ff {g['inertia_ff_kg_m2']:.4g}, "
            f"F_ff {g['coulomb_ff_nm']:.3g}, timing {g['reference_timing']}; objective "
            f"{t['objective_rms']:.3g} at {t['worst_plant']}; at a bound: "
            f"{', '.join(t['at_bound']) or 'none'}"
        )
    (out / "robustness.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    _plot(out, doc, refs, inertias, frictions)


def _plot(
    out: Path,
    doc: dict[str, Any],
    refs: tuple[str, ...],
    inertias: tuple[float, ...],
    frictions: tuple[float, ...],
) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a test extra
        return
    fig, axes = plt.subplots(1, len(refs), figsize=(6 * len(refs), 4.5), squeeze=False)
    styles = {0.0: ":", 1.0: "-", 2.0: "--"}
    colors = dict(zip(CONTROLLERS, ("C0", "C1", "C2", "C3"), strict=True))
    for ax, ref in zip(axes[0], refs, strict=True):
        for ctrl in CONTROLLERS:
            for f in frictions:
                ys = []
                for j in inertias:
                    r = next(x for x in doc["rows"] if x["controller"] == ctrl
                             and x["reference"] == ref and x["inertia_factor"] == j
                             and x["friction_factor"] == f)
                    ys.append(r["rms_error"] if not r["diverged"] else math.nan)
                ax.plot(inertias, ys, styles.get(f, "-"), color=colors[ctrl], marker="o", ms=3,
                        label=f"{LABELS[ctrl]}, friction ×{f:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("load inertia / rotor inertia")
        ax.set_ylabel("RMS error [rad]")
        ax.set_title(f"reference {ref}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=6, loc="best")
    fig.tight_layout()
    fig.savefig(out / "robustness.png", dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------
# --commissioned: identify, then adapt / identify, then fix the gains (issue 17)
# ------------------------------------------------------------------------------------------
COMMISSIONED = ("adaptive_identified", "pid_auto")
ALL_ROWS = (*COMMISSIONED, "adaptive", "mracs_fixed", "pid_nominal", "pid_robust")
C_LABELS = {
    "adaptive_identified": "adaptive, commissioned by hil identify",
    "pid_auto": "auto-tuned PID, commissioned by hil identify",
    **LABELS,
    "adaptive": "adaptive from the nominal model",
    "pid_nominal": "shipped PID tuned at nominal",
    "pid_robust": "shipped PID tuned for worst case",
}
#: Seconds of the commissioning excitation (``hil identify --excite``).
COMMISSION_S = 5.0
CREEP_CSV = "creep_then_move.csv"


def scenarios() -> list[dict[str, Any]]:
    """Every scenario: name, reference, plant case, section changes, kind."""
    out: list[dict[str, Any]] = []
    for ref in REFERENCES:
        for j in INERTIA_FACTORS:
            for f in FRICTION_FACTORS:
                out.append({"name": f"{ref} J×{j:g} f×{f:g}", "ref": ref, "case": (j, f),
                            "changes": {}, "kind": "plant set"})
    for ref in REFERENCES:
        for sigma in (1.0, 2.0):
            out.append({"name": f"{ref} noise σ={sigma:g}", "ref": ref, "case": (1.0, 1.0),
                        "changes": {"sim": {"encoder_noise_counts": sigma, "seed": 1}},
                        "kind": "noise", "sigma": sigma})
    move = [
        ("move load torque 0.5 N·m at rest (0.75 s)",
         {"disturbance": {"torque_nm": 0.5, "torque_at_s": 0.75}}, "load torque"),
        ("move 0.01 rad", {"reference": {"amplitude": 0.01}}, "small moves"),
        ("creep 2 mrad/s, then a 1 rad move", {"reference": {"kind": "csv", "path": CREEP_CSV,
                                                             "units": "rad"}}, "creep"),
        ("move payload ×0.3 at 2 s",
         {"disturbance": {"load_inertia_factor": 0.3, "load_step_at_s": 2.0}}, "payload change"),
        ("move payload ×5 at 2 s",
         {"disturbance": {"load_inertia_factor": 5.0, "load_step_at_s": 2.0}}, "payload change"),
        ("move current lag 0.5 ms", {"plant": {"current_lag_s": 5e-4}}, "current lag"),
        ("move current lag 1 ms", {"plant": {"current_lag_s": 1e-3}}, "current lag"),
    ]
    for name, changes, kind in move:
        out.append({"name": name, "ref": "move", "case": (1.0, 1.0), "changes": changes,
                    "kind": kind})
    return out


def _write_creep(path: Path, duration_s: float, period_s: float = 0.002) -> None:
    """2 mrad/s from 0.1 s to 2.1 s (below the law's friction_velocity, 3 mrad/s), held,
    then a 1 rad minimum-jerk move over 0.6 s from 2.5 s."""
    lines = ["time_s,value"]
    for i in range(round(duration_s / period_s) + 2):
        t = i * period_s
        y = 0.002 * min(max(t - 0.1, 0.0), 2.0)
        s_ = min(max((t - 2.5) / 0.6, 0.0), 1.0)
        y += 10 * s_**3 - 15 * s_**4 + 6 * s_**5
        lines.append(f"{t!r},{y!r}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def apply_scenario(doc: dict[str, Any], scen: dict[str, Any], *,
                   commissioning: bool = False) -> dict[str, Any]:
    """``doc`` on the scenario's plant with its changes; ``commissioning``: without what
    happens after commissioning (the scheduled load torque and payload change) and with the
    scenario's base reference."""
    out = with_plant(doc, PlantCase(*scen["case"]))
    for section, values in scen["changes"].items():
        if commissioning and section in ("disturbance", "reference"):
            continue
        merged = dict(out.get(section, {}))
        if section == "reference" and values.get("kind") == "csv":
            merged = {}
        merged.update(values)
        out[section] = merged
    return out


def _commission(args: tuple[dict[str, Any], str, float, int]) -> dict[str, Any]:
    """One scenario's commissioning: identify, then auto-tune the PID (picklable)."""
    import tempfile

    from hil.offline.autotune import auto_tune_pid
    from hil.offline.identify import commission, identify

    scen, out_dir, duration_s, evaluations = args
    base = Path(out_dir)
    ada = parse_config(apply_scenario(adaptive_doc(scen["ref"], duration_s, True), scen,
                                      commissioning=True), base_dir=base)
    with tempfile.TemporaryDirectory(prefix="hil-commission-") as tmp:
        data, _ = commission(ada, Path(tmp) / "excitation.csv", duration_s=COMMISSION_S)
    ident = identify(data)
    pid_cfg = parse_config(apply_scenario(pid_doc(scen["ref"], duration_s, _placeholder_gains()),
                                          scen, commissioning=True), base_dir=base)
    auto = auto_tune_pid(pid_cfg, ident, max_evaluations=evaluations)
    return {"name": scen["name"], "ident": ident.summary(), "auto": auto.summary()}


def run_cell(path: str) -> dict[str, Any]:
    """One cell: exactly the figures ``hil sim CELL.toml --json`` prints (picklable)."""
    from hil.offline.sim_report import sim_figures

    cfg = load_config(path)
    res = simulate(cfg, record_estimates=False)
    s = res.summary()
    s.update(sim_figures(res, cfg))
    rest = s.get("rest_max_abs_error_true_counts", s.get("rest_max_abs_error_counts"))
    j_true = s.get("inertia_true_kg_m2")
    if j_true is None:  # a PID: its inertia is the feedforward's, the plant's from the config
        from hil.build.plant import plant_params

        j_true = plant_params(cfg).inertia_kgm2
        dist = cfg.disturbance
        if dist.load_step_at_s is not None and dist.load_step_at_s <= cfg.sim.duration_s:
            j_true *= dist.load_inertia_factor
        pid = cfg.control.pid
        j_est = pid.inertia_ff_kg_m2 if pid is not None else math.nan
    else:
        j_est = s.get("inertia_implied_kg_m2", math.nan)
    return {
        "rms_error": res.rms_error,
        "rms_error_counts": res.rms_error / RAD_PER_COUNT,
        "max_abs_error_counts": res.max_abs_error / RAD_PER_COUNT,
        "rest_max_counts": rest,
        "torque_step_rms_nm": s["torque_step_rms_nm"],
        "max_abs_u": res.max_abs_u,
        "inertia_ratio": j_est / j_true if j_true else math.nan,
        "diverged": res.diverged,
    }


def compare_commissioned(out: Path, *, duration_s: float = 4.0, jobs: int = 2,
                         pid_evaluations: int = 200,
                         only: tuple[str, ...] | None = None,
                         fixed_pids: Path = COMPARE_DIR) -> dict[str, Any]:
    """Commission, run every cell, write ``commissioned.{md,csv,json}``; return the results.

    ``only`` restricts to the scenarios of these names (tests); the fixed PIDs' gains come
    from ``fixed_pids`` (``pid_{nominal,robust}_<reference>.toml``).
    """
    t0 = time.perf_counter()
    cdir = out / "commissioned"
    cdir.mkdir(parents=True, exist_ok=True)
    _write_creep(cdir / CREEP_CSV, duration_s)
    scens = [s for s in scenarios() if only is None or s["name"] in only]
    fixed = {(ref, kind): _gains(pid_summary_from(fixed_pids / f"pid_{kind}_{ref}.toml"))
             for ref in REFERENCES for kind in ("nominal", "robust")}
    with _pool(jobs) as pool:
        comm = {c["name"]: c for c in _progress(pool.imap(
            _commission, [(s, str(cdir), duration_s, pid_evaluations) for s in scens]),
            len(scens), "commissionings (identify, auto-tune)", "scenario")}
        cells: list[tuple[dict[str, Any], str, str]] = []
        from hil.build.plant import motor_params
        from hil.offline.identify import Identification, commissioned_law

        for k, scen in enumerate(scens):
            ref = scen["ref"]
            c = comm[scen["name"]]
            ident = Identification.from_summary(c["ident"])
            j0 = motor_params(parse_config(adaptive_doc(ref, duration_s, True))).inertia_kgm2
            docs = {
                "adaptive_identified": commissioned_law(
                    apply_scenario(adaptive_doc(ref, duration_s, True), scen), ident, j0),
                "pid_auto": apply_scenario(pid_doc(ref, duration_s, _gains(c["auto"])), scen),
                "adaptive": apply_scenario(adaptive_doc(ref, duration_s, True), scen),
                "mracs_fixed": apply_scenario(adaptive_doc(ref, duration_s, False), scen),
                "pid_nominal": apply_scenario(pid_doc(ref, duration_s, fixed[(ref, "nominal")]),
                                              scen),
                "pid_robust": apply_scenario(pid_doc(ref, duration_s, fixed[(ref, "robust")]),
                                             scen),
            }
            for ctrl, doc in docs.items():
                path = cdir / f"s{k:02d}_{ctrl}.toml"
                path.write_text(dump_toml(doc, [f"tools/robustness.py --commissioned: "
                                                f"{scen['name']}, {C_LABELS[ctrl]}"]),
                                encoding="utf-8")
                cells.append((scen, ctrl, str(path)))
        results = _progress(pool.imap(run_cell, [c[2] for c in cells], chunksize=4),
                            len(cells), "commissioned cells")
    rows = [{"scenario": scen["name"], "kind": scen["kind"], "reference": scen["ref"],
             "controller": ctrl, "config": str(Path(path).relative_to(out)), **r}
            for (scen, ctrl, path), r in zip(cells, results, strict=True)]
    doc = {
        "duration_s": duration_s,
        "commission_s": COMMISSION_S,
        "rows": rows,
        "commissioning": comm,
        "targets": _targets(rows),
        "wall_time_s": time.perf_counter() - t0,
    }
    _write_commissioned(out, doc)
    return doc


def _targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's targets, evaluated on the rows (adaptive and PID both commissioned)."""
    by = {(r["scenario"], r["controller"]): r for r in rows}
    names = list(dict.fromkeys(r["scenario"] for r in rows))
    kinds = {r["scenario"]: r["kind"] for r in rows}

    def rms(name: str, ctrl: str) -> float:
        r = by[(name, ctrl)]
        return math.inf if r["diverged"] else r["rms_error"]

    ti = [n for n in names if kinds[n] != "payload change"]
    ratios = {n: rms(n, "adaptive_identified") / rms(n, "pid_auto") for n in ti}
    pay = {n: rms(n, "pid_auto") / rms(n, "adaptive_identified")
           for n in names if kinds[n] == "payload change"}
    out: dict[str, Any] = {}
    if ratios:
        worst = max(ratios, key=lambda n: ratios[n])
        out["time_invariant_worst_ratio_adaptive_over_pid"] = {
            "value": ratios[worst], "scenario": worst, "target": "<= 1.0",
            "met": ratios[worst] <= 1.0}
    if pay:
        least = min(pay, key=lambda n: pay[n])
        out["payload_change_least_ratio_pid_over_adaptive"] = {
            "value": pay[least], "scenario": least, "target": ">= 10", "met": pay[least] >= 10.0}
    noisy = [n for n in names if kinds[n] == "noise" and n.startswith("move") and "σ=1" in n]
    for n in noisy:
        a, p = by[(n, "adaptive_identified")], by[(n, "pid_auto")]
        out["noise_sigma1_rms_ratio"] = {"value": a["rms_error"] / p["rms_error"],
                                         "target": "<= 1.2",
                                         "met": a["rms_error"] <= 1.2 * p["rms_error"]}
        out["noise_sigma1_torque_step_ratio"] = {
            "value": a["torque_step_rms_nm"] / p["torque_step_rms_nm"], "target": "<= 2",
            "met": a["torque_step_rms_nm"] <= 2.0 * p["torque_step_rms_nm"]}
        out["noise_sigma1_inertia_ratio"] = {"value": a["inertia_ratio"],
                                             "target": "within 10 %",
                                             "met": abs(a["inertia_ratio"] - 1.0) <= 0.1}
    rest_free = [by[(n, "adaptive_identified")]["rest_max_counts"] for n in names
                 if kinds[n] != "noise" and by[(n, "adaptive_identified")]["rest_max_counts"]
                 is not None]
    if rest_free:
        out["rest_noise_free_worst_counts"] = {"value": max(rest_free), "target": "<= 2",
                                               "met": max(rest_free) <= 2.0}
    drift = [(n, by[(n, "adaptive_identified")]["inertia_ratio"]) for n in names
             if not (kinds[n] == "noise" and "σ=2" in n)]
    if drift:
        n, v = max(drift, key=lambda d: abs(d[1] - 1.0))
        out["inertia_worst_ratio_sigma_le_1"] = {"value": v, "scenario": n,
                                                 "target": "within 10 %",
                                                 "met": abs(v - 1.0) <= 0.1}
    return out


def _write_commissioned(out: Path, doc: dict[str, Any]) -> None:
    rows = doc["rows"]
    with (out / "commissioned.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (out / "commissioned.json").write_text(json.dumps(_finite(doc), indent=1), encoding="utf-8")
    lines = [
        "# Identify, then adapt / identify, then fix the gains",
        "",
        "DMB1045 preset (friction, current lag), over the wire (d = 2), T = 2 ms, n = 2, "
        f"{doc['duration_s']:g} s per run. Per scenario one `hil identify` commissioning run "
        f"({doc['commission_s']:g} s excitation, the scenario's initial plant and noise) "
        "commissions the adaptive law and the auto-tuned PID (gain margin >= 6 dB, phase "
        "margin >= 45°, integral action). Rest max on the true position (with noise; "
        "noise-free the encoder's reading); inertia: the law's estimate at the end (PIDs: "
        "their feedforward inertia) / the plant's. Produced by `tools/robustness.py "
        "--commissioned`; every cell's configuration is in `commissioned/`.",
        "",
        "| scenario | controller | RMS rad | RMS counts | rest max counts | torque step "
        "RMS N·m | peak torque N·m | inertia est/true |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {C_LABELS[r['controller']]} | "
            f"{_fmt(math.inf if r['diverged'] else r['rms_error'])} | "
            f"{_fmt(r['rms_error_counts'])} | {_fmt(r['rest_max_counts'])} | "
            f"{_fmt(r['torque_step_rms_nm'])} | {_fmt(r['max_abs_u'])} | "
            f"{_fmt(r['inertia_ratio'])} |")
    lines += ["", "## Targets (adaptive and PID commissioned from the same identification)", ""]
    for key, t in doc["targets"].items():
        where = f" ({t['scenario']})" if "scenario" in t else ""
        lines.append(f"- `{key}`: {_fmt(t['value'])}{where}, target {t['target']}: "
                     f"{'met' if t['met'] else 'NOT MET'}")
    lines += ["", "## Commissioning", ""]
    for name, c in doc["commissioning"].items():
        i, a = c["ident"], c["auto"]
        m = a["margins"]
        lines.append(
            f"- {name}: Ĵ {i['inertia_kg_m2']['value']:.5g} kg·m², F̂_c "
            f"{i['coulomb_nm']['value']:.4g} N·m, load {i['load_torque_nm']['value']:.3g} N·m, "
            f"{i['delay_model']}; PID kp {a['gains']['kp']:.4g}, kd {a['gains']['kd']:.4g}, "
            f"ki {a['gains']['ki']:.4g}: GM {_fmt(m['gain_margin_db'])} dB, PM "
            f"{_fmt(m['phase_margin_deg'])}°")
    (out / "commissioned.md").write_text("\n".join(lines) + "\n", encoding="utf-8")


def _finite(x: Any) -> Any:
    """JSON-safe: inf/NaN become None."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _ignore_sigint() -> None:
    """A pool worker leaves Ctrl-C to the parent (which ends the pool): no traceback each."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool(jobs: int) -> Any:
    """The worker processes; leaving the ``with`` block (results read, an error, Ctrl-C)
    terminates them at once, so an interrupted run ends without waiting for its cells."""
    return multiprocessing.Pool(jobs, initializer=_ignore_sigint)


def _progress(results: Any, total: int, what: str, unit: str = "cell") -> list[Any]:
    """The pool's results in order, with a bar and ETA on a terminal (tqdm), a line per stage
    else (every stage of the run, the PID tunings included: none is silent)."""
    from tqdm import tqdm

    if not sys.stderr.isatty():
        print(f"robustness: {total} {what}", file=sys.stderr, flush=True)
    return list(tqdm(results, total=total, unit=unit, desc=what, file=sys.stderr,
                     disable=not sys.stderr.isatty(), leave=False))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "robustness"), help="output directory")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per run (default 4)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--pid-evaluations", type=int, default=400,
                    help="Nelder-Mead evaluations per PID tuning round (default 400)")
    ap.add_argument("--pid-configs", metavar="DIR",
                    help="take the PID gains from DIR/pid_{nominal,robust}_<reference>.toml "
                         "(e.g. examples/compare or an earlier run's configs/) instead of tuning")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--commissioned", action="store_true",
                    help="identify, then adapt / identify, then auto-tune the PID, on every "
                         "scenario (module docstring)")
    ap.add_argument("--law", metavar="CONFIG.toml",
                    help="the adaptive law to compare (its [control] and [estimator]; default "
                         "examples/compare/comparison_law.toml; hil/data/demo.toml is the "
                         "robust law the demo runs)")
    args = ap.parse_args(argv)
    if args.law:
        global DEMO  # read by base_doc, here and in the pool's (forked) workers
        DEMO = Path(args.law).resolve()
    if not (args.duration > 0 and args.jobs >= 1 and args.pid_evaluations >= 1):
        print("robustness: --duration, --jobs and --pid-evaluations must be positive",
              file=sys.stderr)
        return 2
    if args.commissioned:
        doc = compare_commissioned(Path(args.out), duration_s=args.duration, jobs=args.jobs,
                                   pid_evaluations=min(args.pid_evaluations, 200))
        if args.json:
            print(json.dumps(_finite(doc), indent=1))
        else:
            print((Path(args.out) / "commissioned.md").read_text(encoding="utf-8"))
        return 0
    tuned = None
    if args.pid_configs:
        tuned = {(ref, kind): pid_summary_from(Path(args.pid_configs) / f"pid_{kind}_{ref}.toml")
                 for ref in REFERENCES for kind in ("nominal", "robust")}
    doc = compare(Path(args.out), duration_s=args.duration, jobs=args.jobs,
                  pid_evaluations=args.pid_evaluations, tuned=tuned)
    if args.json:
        print(json.dumps(_finite(doc), indent=1))
    else:
        print((Path(args.out) / "robustness.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # Ctrl-C: one line and 130, never a traceback
        print("robustness: interrupted (the cells written so far are in --out)",
              file=sys.stderr)
        sys.exit(130)
