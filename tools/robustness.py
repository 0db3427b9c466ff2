"""Adaptive MRACS vs the baselines a servo engineer would use, over a plant set (issue: honest
comparison).

Controllers (each keeps its settings fixed across the whole plant set):

* ``adaptive``  — the n-delay limiting-zero MRACS with the load terms (bias, Coulomb, viscous),
  started from the nominal model (rotor inertia, the preset's nominal friction), the settings of
  ``hil/data/demo.toml``;
* ``mracs_fixed`` — the same law with adaptation off (θ fixed at that nominal start);
* ``pid_nominal`` — the PID with feedforward tuned by :func:`hil.tune.tune_pid` at the nominal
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
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.units import RAD_PER_COUNT  # noqa: E402
from hil.config import load_config, parse_config  # noqa: E402
from hil.sim import simulate  # noqa: E402
from hil.tune import (  # noqa: E402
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
DEMO = ROOT / "hil" / "data" / "demo.toml"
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

    ``tuned`` maps (reference, "nominal" | "robust") to a :meth:`hil.tune.TuneResult.summary`
    to use instead of tuning (tests). Each controller's configuration at the nominal plant is
    also written as ``configs/<controller>_<reference>.toml`` in ``out``.
    """
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    cfg_dir = out / "configs"
    cfg_dir.mkdir(exist_ok=True)
    plants = [PlantCase(j, f) for j in inertias for f in frictions]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        if tuned is None:
            tasks = [(r, p, duration_s, pid_evaluations) for r in refs
                     for p in ("nominal", "robust")]
            tuned = {(r, p): s for r, p, s in pool.map(_tune, tasks)}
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
                        f"tuned by hil.tune.tune_pid --plants {ctrl[4:]}: worst RMS "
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
        results = list(pool.map(run_case, [c[3] for c in cells], chunksize=4))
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
        "reference (`hil.tune`). Produced by `tools/robustness.py`.",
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
    lines += ["", "PID gains (tuned by `hil.tune.tune_pid`):", ""]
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


def _finite(x: Any) -> Any:
    """JSON-safe: inf/NaN become None."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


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
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.jobs >= 1 and args.pid_evaluations >= 1):
        print("robustness: --duration, --jobs and --pid-evaluations must be positive",
              file=sys.stderr)
        return 2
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
    sys.exit(main())
