"""Reproduce the papers' simulations from the shipped examples: a markdown table and PNG plots.

Runs every ``examples/*.toml`` (full configured duration), writes ``out/papers/results.md``
(one row per run: law, n, d, wire, metric window and the ``hil sim --json`` metrics) and, per
run, ``out/papers/<name>.png`` with output vs reference, tracking error and the sub-period
inputs — the three panels of Mizuno Fig. 2/4 and Sogo Figs. 5–6. Comparison figures overlay
the runs the papers compare: Mizuno Fig. 2 (n = 2 vs n = 3), the robustness run (adaptive vs
the same MRACS with fixed gains vs PD), the naive MRAC against the MRACS on plant (49), and Sogo
with vs without the filter. The markdown ends with the differences from the papers, their
figures computed from the runs (units of the section-7 dead zone and P(0), Fig. 2's n = 2 vs
n = 3 ordering, the Sogo estimates).

Usage: .venv/bin/python tools/reproduce_papers.py [--out out/papers] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hil.config import load_config
from hil.design.ndelay import ndelay_model
from hil.errors import HilError
from hil.factory import plant_tf
from hil.sim import SimResult, simulate

ROOT = Path(__file__).resolve().parent.parent

#: Example -> what it reproduces.
SOURCES = {
    "mizuno_sec6_n2": "Mizuno 2007 sec. 6, Fig. 2 (n = 2)",
    "mizuno_sec6_n3": "Mizuno 2007 sec. 6, Fig. 2 (n = 3)",
    "naive_mrac_plant49": "naive single-rate MRAC on plant (49) (the failure the paper avoids)",
    "dd_motor_mracs": "Mizuno 2007 sec. 7, Fig. 4 design (d = 1, no bus)",
    "dd_motor_wire": "Mizuno 2007 sec. 7 design over the wire (d = 2)",
    "dd_motor_robust_adaptive": "robustness: 5x load inertia at 5 s, MRACS",
    "dd_motor_robust_pid": "robustness: 5x load inertia at 5 s, fixed-gain PD",
    "dd_motor_robust_mracs_fixed": "robustness: 5x load inertia at 5 s, MRACS, adaptive = false",
    "sogo_with_filter": "Sogo sec. 5, Figs. 5-8 (with relocation filter)",
    "sogo_without_filter": "Sogo sec. 5, Fig. 9 (without the filter)",
    "demo": "hil demo configuration",
}

COMPARISONS = {
    "mizuno_fig2_n2_vs_n3": ("mizuno_sec6_n2", "mizuno_sec6_n3"),
    "plant49_naive_vs_mracs": ("naive_mrac_plant49", "mizuno_sec6_n3"),
    "robust_adaptive_vs_pid": (
        "dd_motor_robust_adaptive",
        "dd_motor_robust_mracs_fixed",
        "dd_motor_robust_pid",
    ),
    "sogo_with_vs_without_filter": ("sogo_with_filter", "sogo_without_filter"),
}


def _plot_one(name: str, res: SimResult, path: Path) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    axes[0].plot(res.t, res.y_m, "r-", lw=1.0, label="reference $y_m$")
    axes[0].plot(res.t, res.y, "b-", lw=1.0, label="output $y$")
    axes[0].set_ylabel(f"output [{res.error_units}]")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].plot(res.t, res.error, "k-", lw=0.8)
    axes[1].set_ylabel(f"error $y - y_m$ [{res.error_units}]")
    for j in range(res.n):
        axes[2].step(res.t, res.u[:, j], where="post", lw=0.8, label=f"$u_{j + 1}$")
    axes[2].set_ylabel(f"input [{res.input_units}]")
    axes[2].set_xlabel("time [s]")
    if res.n > 1:
        axes[2].legend(loc="best", fontsize=8)
    title = SOURCES.get(name, name)
    if res.diverged:
        title += " — DIVERGED: " + res.divergence
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_compare(title: str, runs: dict[str, SimResult], path: Path) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    first = next(iter(runs.values()))
    axes[0].plot(first.t, first.y_m, "k--", lw=0.8, label="reference")
    for name, res in runs.items():
        axes[0].plot(res.t, res.y, lw=1.0, label=name)
        axes[1].plot(res.t, res.error, lw=0.8, label=name)
        axes[2].plot(res.t, res.u[:, -1], lw=0.8, label=f"{name} $u_n$")
    axes[0].set_ylabel(f"output [{first.error_units}]")
    axes[1].set_ylabel("error $y - y_m$")
    axes[2].set_ylabel(f"input [{first.input_units}]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _sogo_truth_after_change(path: Path) -> list[float]:
    """α_1..α_3 of the changed plant's ZOH model behind the fixed relocation filter."""
    cfg = load_config(path)
    tf = plant_tf(cfg, changed=True)
    model = ndelay_model(tf.num, tf.den, cfg.control.period_s, 1, 0.0)
    return [float(x) for x in model.a[1:]]


def _fidelity_notes(results: dict[str, SimResult]) -> str:
    """Where the runs differ from the papers, with this run's figures (markdown)."""
    out = ["", "## Differences from the papers", ""]
    n2, n3 = results.get("mizuno_sec6_n2"), results.get("mizuno_sec6_n3")
    if n2 is not None and n3 is not None:
        ok = n3.rms_error < n2.rms_error
        out.append(
            f"- **Mizuno Fig. 2 (n = 3 tracks better than n = 2): "
            f"{'reproduced' if ok else 'NOT reproduced'}.** RMS e over [10, 60) s: "
            f"n = 2 {_fmt(n2.rms_error)}, n = 3 {_fmt(n3.rms_error)}. With the nominal "
            "parameters fixed both n give the same error (3.20e-3 vs 3.27e-3: the B_je neglected "
            "by the limiting-zero model at T = 0.03 dominate), so the ordering comes from the "
            "adaptation and moves with what the paper leaves open (P(0), initial estimates, y_m; "
            "λ2 = 0 makes eq. 41 a constant-gain gradient, P(i) = P(0)). Faster y_m favour n = 3 "
            "but need |u| up to 3e4; P(0) from 0.01 to 100 keeps n = 2 ahead. Details in "
            "`examples/mizuno_sec6_n3.toml`."
        )
    out.append(
        "- **Mizuno section 7, units of δ = 0.001 and P(0) = 0.1 (not stated).** δ is read as "
        "degrees: 0.001° = 1.745e-5 rad = 1.82 encoder counts, just above the quantisation part "
        "of the prediction error (±2 counts); read as rad (104 counts) the estimator never "
        "adapts. P(0) = 0.1·I acts on the law's normalized parameters (y in rad, b-regressor ≈ "
        "u in N·m); in degrees its a-block would be 328 rad⁻², and its b-block depends on input "
        "units the paper does not give."
    )
    for name in ("dd_motor_mracs", "dd_motor_wire"):
        res = results.get(name)
        if res is not None and len(res.theta):
            b0 = [float(x) for x in res.theta[0][2:]]
            b1 = [float(x) for x in res.theta_final[2:]]
            out.append(
                f"  - `{name}`: b̂_j0 {', '.join(map(_fmt, b0))} → {', '.join(map(_fmt, b1))} "
                f"(1/J = {_fmt(1.0 / 23e-3)}): friction biases the rigid-body gain low; "
                "tracking still improves over fixed gains (tests/test_fidelity_dd_motor.py)."
            )
    rob = [results.get(k) for k in COMPARISONS["robust_adaptive_vs_pid"]]
    if all(r is not None for r in rob):
        a, f, p = (r.rms_error for r in rob if r is not None)
        out.append(
            "- **Robustness (5x inertia at 5 s), RMS e after the step:** adaptive MRACS "
            f"{_fmt(a)}, same MRACS with fixed gains {_fmt(f)}, PD {_fmt(p)} rad."
        )
    sogo = results.get("sogo_with_filter")
    if sogo is not None and len(sogo.theta):
        truth = _sogo_truth_after_change(ROOT / "examples" / "sogo_with_filter.toml")
        est = [float(x) for x in sogo.theta_final[:3]]
        err = float(np.max(np.abs(np.subtract(est, truth))))
        out.append(
            f"- **Sogo Figs. 7-8 (estimates converge): not reproduced.** Final α̂ "
            f"[{', '.join(map(_fmt, est))}] vs the changed plant's [{', '.join(map(_fmt, truth))}] "
            f"(max error {_fmt(err)}). The estimate is data-equivalent (it predicts the last pulse "
            "period to ~2e-5 rad); the pulse train does not excite the loop persistently (the "
            "error lies on the information matrix's weakest eigenvector) and λ1 = 0.98 forgets "
            "within 0.5 s of 2 s flat segments (tests/test_fidelity_sogo.py). Tracking is not "
            "affected."
        )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "papers"))
    ap.add_argument("--only", nargs="*", help="example names (without .toml)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    paths = sorted((ROOT / "examples").glob("*.toml"))
    if args.only:
        paths = [p for p in paths if p.stem in set(args.only)]
    results: dict[str, SimResult] = {}
    rows = []
    for p in paths:
        try:
            cfg = load_config(p)
            t0 = time.perf_counter()
            res = simulate(cfg)
            wall = time.perf_counter() - t0
        except HilError as err:
            print(f"{p.name}: skipped: {err}", file=sys.stderr)
            rows.append(f"| {p.stem} | {SOURCES.get(p.stem, '')} | not run: {err} |" + " |" * 10)
            continue
        results[p.stem] = res
        _plot_one(p.stem, res, out / f"{p.stem}.png")
        w0, w1 = res.window_s
        rows.append(
            f"| {p.stem} | {SOURCES.get(p.stem, '')} | {res.law} | {res.n} | {res.delay_periods} "
            f"| {'yes' if res.wire else 'no'} | {res.periods * cfg.control.period_s:g} "
            f"| [{w0:g}, {w1:g}) | {_fmt(res.rms_error)} | {_fmt(res.max_abs_error)} "
            f"| {res.error_units} | {_fmt(res.max_abs_u)} | {_fmt(res.du_rms)} "
            f"| {'**yes**' if res.diverged else 'no'} |"
        )
        print(f"{p.name}: rms {res.rms_error:.3g} {res.error_units}, max|u| "
              f"{res.max_abs_u:.3g}, diverged {res.diverged} ({wall:.1f} s)")
    for cname, names in COMPARISONS.items():
        runs = {n: results[n] for n in names if n in results}
        if len(runs) == len(names):
            _plot_compare(cname.replace("_", " "), runs, out / f"{cname}.png")
    header = (
        "# Reproduction of the papers' simulations\n\n"
        "Generated by `tools/reproduce_papers.py` from `examples/*.toml` (full durations). "
        "Error e = y − y_m over the metric window; du_rms = RMS of the sub-period input "
        "differences u_j − u_{j+1} (Mizuno section 4). Plots: `<example>.png` (output, error, "
        "inputs) and the comparison figures "
        + ", ".join(f"`{c}.png`" for c in COMPARISONS)
        + ".\n\n"
        "| example | reproduces | law | n | d | wire | duration s | window s | rms error "
        "| max abs error | error units | max abs u | du_rms | diverged |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    (out / "results.md").write_text(header + "\n".join(rows) + "\n" + _fidelity_notes(results))
    print(f"wrote {out / 'results.md'} and {len(results)} plots")
    return 0


if __name__ == "__main__":
    sys.exit(main())
