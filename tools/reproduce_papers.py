"""Reproduce the papers' simulations from the shipped examples: a markdown table and PNG plots.

Runs every ``examples/*.toml`` (full configured duration), writes ``out/papers/results.md``
(one row per run: law, n, d, wire, metric window and the ``hil sim --json`` metrics) and, per
run, ``out/papers/<name>.png`` with output vs reference, tracking error and the sub-period
inputs — the three panels of Mizuno Fig. 2/4 and Sogo Figs. 5–6. Comparison figures overlay
the runs the papers compare: Mizuno Fig. 2 (n = 2 vs n = 3), the robustness run (adaptive vs
PD), the naive MRAC against the MRACS on plant (49), and Sogo with vs without the filter.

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

from hil.config import load_config
from hil.errors import HilError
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
    "sogo_with_filter": "Sogo sec. 5, Figs. 5-8 (with relocation filter)",
    "sogo_without_filter": "Sogo sec. 5, Fig. 9 (without the filter)",
    "demo": "hil demo configuration",
}

COMPARISONS = {
    "mizuno_fig2_n2_vs_n3": ("mizuno_sec6_n2", "mizuno_sec6_n3"),
    "plant49_naive_vs_mracs": ("naive_mrac_plant49", "mizuno_sec6_n3"),
    "robust_adaptive_vs_pid": ("dd_motor_robust_adaptive", "dd_motor_robust_pid"),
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
    (out / "results.md").write_text(header + "\n".join(rows) + "\n")
    print(f"wrote {out / 'results.md'} and {len(results)} plots")
    return 0


if __name__ == "__main__":
    sys.exit(main())
