"""Reproduce the papers' simulations from the shipped examples: a markdown table and PNG plots.

Runs every ``examples/*.toml`` and the demo configuration (full configured durations) and writes
``out/papers/results.md``: one row per run (law, n, d, wire, metric window, errors with their
units) and a list of where the runs differ from the papers, its figures computed here. With
matplotlib (``pip install -e '.[plots]'``) it also writes, per run, ``<name>.png`` (output vs
reference, tracking error, the sub-period inputs and the estimates θ̂(t), with the plant change
or inertia step marked) and the comparison figures the papers draw. What the examples are and
why: docs/examples.md. Units: docs/units.md.

Usage: .venv/bin/python tools/reproduce_papers.py [--out DIR] [--only NAME ...] [--no-plots]
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from firmware_sim.motor import DMB1045
from hil.build.config import load_config, parse_config
from hil.build.plant import plant_tf
from hil.config.run import RunConfig
from hil.design.ndelay import ndelay_model
from hil.errors import HilError
from hil.offline.sim import SimResult, simulate

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
DEMO = ROOT / "hil" / "data" / "demo.toml"

#: Run name -> what it reproduces (also the plot title).
SOURCES = {
    "mizuno_sec6_n2": "Mizuno 2007 sec. 6, Fig. 2: plant (49), n = 2",
    "mizuno_sec6_n3": "Mizuno 2007 sec. 6, Fig. 2: plant (49), n = 3",
    "naive_mrac_plant49": "Naive single-rate MRAC on plant (49): the failure the papers avoid",
    "dd_motor_mracs": "Mizuno 2007 sec. 7: DD motor, n-delay MRACS (d = 1, no bus)",
    "dd_motor_wire": "Mizuno 2007 sec. 7 design over the wire model (d = 2)",
    "dd_motor_robust_adaptive": "Robustness: 5x load inertia at 5 s, adaptive MRACS",
    "dd_motor_robust_pid": "Robustness: 5x load inertia at 5 s, robust-tuned PID",
    "dd_motor_robust_mracs_fixed": "Robustness: 5x load inertia at 5 s, MRACS with fixed gains",
    "sogo_with_filter": "Sogo sec. 5, Figs. 5-8: DC motor with the relocation filter",
    "sogo_without_filter": "Sogo sec. 5, Fig. 9: DC motor without the relocation filter",
    "demo": "hil demo configuration (DD motor over the wire model)",
}

#: Comparison figure -> (title, runs, legend labels).
COMPARISONS: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "mizuno_fig2_n2_vs_n3": (
        "Mizuno Fig. 2: plant (49), n = 2 vs n = 3",
        ("mizuno_sec6_n2", "mizuno_sec6_n3"), ("n = 2", "n = 3")),
    "plant49_naive_vs_mracs": (
        "Plant (49): naive single-rate MRAC vs 3-delay limiting-zero MRACS",
        ("naive_mrac_plant49", "mizuno_sec6_n3"), ("naive MRAC", "MRACS, n = 3")),
    "robust_adaptive_vs_pid": (
        "Robustness: 5x load inertia at 5 s",
        ("dd_motor_robust_adaptive", "dd_motor_robust_mracs_fixed", "dd_motor_robust_pid"),
        ("adaptive MRACS", "MRACS, fixed gains", "PID, robust-tuned")),
    "sogo_with_vs_without_filter": (
        "Sogo sec. 5: with vs without the relocation filter",
        ("sogo_with_filter", "sogo_without_filter"), ("with filter", "without filter")),
}

#: Runs of different length get their own time axes when one is this much longer.
SEPARATE_AXES_RATIO = 2.0


@dataclass
class Run:
    """One simulated configuration."""

    name: str
    cfg: RunConfig
    res: SimResult

    @property
    def has_encoder(self) -> bool:
        """The plant is a motor preset read by the 655,360 counts/rev encoder."""
        return self.cfg.plant.preset is not None and self.res.error_units == "rad"

    @property
    def end_s(self) -> float:
        return float(self.res.t[-1]) if len(self.res.t) else 0.0


def events(cfg: RunConfig) -> list[tuple[float, str]]:
    """Times the plant changes during the run, with a label for the plots."""
    out: list[tuple[float, str]] = []
    change = cfg.plant.change
    if change is not None:
        out.append((float(change.at_s), "plant change"))
    dist = cfg.disturbance
    if dist.load_step_at_s is not None and dist.load_inertia_factor != 1.0:
        out.append((float(dist.load_step_at_s), f"inertia ×{dist.load_inertia_factor:g}"))
    if dist.torque_nm != 0.0:
        out.append((float(dist.torque_at_s), f"{dist.torque_nm:g} N·m load torque"))
    return out


def _pyplot() -> Any | None:
    """matplotlib.pyplot with the file-only backend, or None when matplotlib is absent."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _mark_events(ax: Any, evs: list[tuple[float, str]], *, label: bool) -> None:
    for t, text in evs:
        ax.axvline(t, color="0.35", ls=":", lw=1.0)
        if label:
            ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(3, -3),
                        textcoords="offset points", va="top", fontsize=7, color="0.25")


def _theta_panel(ax: Any, res: SimResult) -> None:
    """θ̂_k(t) / θ̂_k(0): every estimate on one dimensionless axis (1 = the initial value)."""
    th = np.asarray(res.theta, dtype=float)
    th0 = th[0]
    shown = []
    for k in range(th.shape[1]):
        if th0[k] != 0.0:
            rel = th[:, k] / th0[k]
            shown.append(rel)
            ax.plot(res.t, rel, lw=0.9, label=f"$\\hat\\theta_{{{k + 1}}}$")
    ax.axhline(1.0, color="0.6", lw=0.6)
    if shown:  # a transient spike should not flatten the settled estimates
        lo, hi = np.nanpercentile(np.concatenate(shown), [0.5, 99.5])
        lo, hi = min(lo, 1.0), max(hi, 1.0)
        pad = 0.08 * (hi - lo) or 0.1
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_ylabel("estimate / initial value")
    ax.set_title("estimates $\\hat\\theta_k(t)/\\hat\\theta_k(0)$", fontsize=9, loc="left")
    if th.shape[1] <= 12:
        ax.legend(loc="best", fontsize=7, ncol=min(6, th.shape[1]))


def _adapts(res: SimResult) -> bool:
    th = np.asarray(res.theta, dtype=float)
    return th.ndim == 2 and th.shape[1] > 0 and bool(np.any(th[-1] != th[0]))


def plot_one(plt: Any, run: Run, path: Path) -> None:
    """Output vs reference, error, inputs and (for adaptive laws) the estimates of one run."""
    res = run.res
    rows = 4 if _adapts(res) else 3
    fig, axes = plt.subplots(rows, 1, figsize=(8.5, 2.3 * rows + 0.8), sharex=True,
                             layout="constrained")
    evs = events(run.cfg)
    ax = axes[0]
    ax.plot(res.t, res.y_m, "r-", lw=1.0, label="reference $y_m$")
    ax.plot(res.t, res.y, "b-", lw=1.0, label="output $y$")
    ax.set_ylabel(f"output [{res.error_units}]")
    ax.legend(loc="best", fontsize=8)
    ax = axes[1]
    ax.plot(res.t, res.error, "k-", lw=0.8)
    w0, w1 = res.window_s
    ax.axvspan(w0, w1, color="0.93", zorder=0, label=f"metric window [{w0:g}, {w1:g}) s")
    ax.set_ylabel(f"error $y - y_m$ [{res.error_units}]")
    ax.legend(loc="best", fontsize=7)
    if run.has_encoder:
        sec = ax.secondary_yaxis("right", functions=(lambda r: r / RAD_PER_COUNT,
                                                     lambda c: c * RAD_PER_COUNT))
        sec.set_ylabel("[counts]")
    ax = axes[2]
    for j in range(res.n):
        ax.step(res.t, res.u[:, j], where="post", lw=0.8, label=f"$u_{j + 1}$")
    ax.set_ylabel(f"input [{res.input_units}]")
    if res.n > 1:
        ax.legend(loc="best", fontsize=8)
    if rows == 4:
        _theta_panel(axes[3], res)
    for i, a in enumerate(axes):
        _mark_events(a, evs, label=i == 0)
    axes[-1].set_xlabel("time [s]")
    title = SOURCES.get(run.name, run.name)
    if res.diverged:
        title += f"\nstopped: {res.divergence}"
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def separate_axes(ends_s: list[float]) -> bool:
    """Whether runs ending at these times need their own time axes (one is far longer)."""
    return max(ends_s) > SEPARATE_AXES_RATIO * max(min(ends_s), 1e-12)


def plot_compare(plt: Any, title: str, runs: list[Run], labels: tuple[str, ...],
                 path: Path) -> None:
    """The runs a paper compares: overlaid on one time axis, or side by side when their
    lengths differ by more than :data:`SEPARATE_AXES_RATIO`."""
    separate = separate_axes([r.end_s for r in runs])
    cols = len(runs) if separate else 1
    fig, axes = plt.subplots(3, cols, figsize=(5.0 * cols if separate else 9.0, 8.0),
                             sharex="col", layout="constrained", squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (run, label) in enumerate(zip(runs, labels, strict=True)):
        col = i if separate else 0
        res, color = run.res, colors[i % len(colors)]
        ax_y, ax_e, ax_u = axes[0][col], axes[1][col], axes[2][col]
        if separate or i == 0:
            ax_y.plot(res.t, res.y_m, "k--", lw=0.8, label="reference $y_m$")
        ax_y.plot(res.t, res.y, lw=1.0, color=color, label=label)
        rms = f"RMS {res.rms_error:.3g} {res.error_units} over [{res.window_s[0]:g}, " \
              f"{res.window_s[1]:g}) s"
        ax_e.plot(res.t, res.error, lw=0.8, color=color, label=f"{label}: {rms}")
        ax_u.plot(res.t, res.u[:, -1], lw=0.8, color=color, label=f"{label}: $u_{{{res.n}}}$")
        ax_y.set_ylabel(f"output [{res.error_units}]")
        ax_e.set_ylabel(f"error $y - y_m$ [{res.error_units}]")
        ax_u.set_ylabel(f"input [{res.input_units}]")
        ax_u.set_xlabel("time [s]")
        if separate:
            ax_y.set_title(label + (" (stopped: diverged)" if res.diverged else ""),
                           fontsize=9)
        for ax in (ax_y, ax_e, ax_u):
            _mark_events(ax, events(run.cfg), label=ax is ax_y and (separate or i == 0))
    for ax in axes.flat:
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _variant(path: Path, section: str, **values: Any) -> RunConfig:
    """The configuration at ``path`` with ``[section]`` keys replaced."""
    with open(path, "rb") as fh:
        doc: dict[str, Any] = tomllib.load(fh)
    doc.setdefault(section, {}).update(values)
    return parse_config(doc, source=f"{path.name} ({section} {values})", base_dir=path.parent)


def _sogo_truth_after_change(cfg: RunConfig) -> list[float]:
    """α_1..α_3 of the changed plant's ZOH model behind the fixed relocation filter."""
    tf = plant_tf(cfg, changed=True)
    model = ndelay_model(tf.num, tf.den, cfg.control.period_s, 1, 0.0)
    return [float(x) for x in model.a[1:]]


def fidelity_notes(runs: dict[str, Run]) -> str:
    """Where the runs differ from the papers, with this run's figures (markdown)."""
    out = ["", "## Differences from the papers", "",
           "Why, and what the papers leave open: docs/papers.md. Errors are RMS over each "
           "run's metric window (table above).", ""]
    n2, n3 = runs.get("mizuno_sec6_n2"), runs.get("mizuno_sec6_n3")
    if n2 is not None and n3 is not None:
        ok = n3.res.rms_error < n2.res.rms_error
        w0, w1 = n2.res.window_s
        line = (f"- **Mizuno Fig. 2 (n = 3 tracks better than n = 2): "
                f"{'reproduced' if ok else 'not reproduced'}.** RMS e over [{w0:g}, {w1:g}) s: "
                f"n = 2 {_fmt(n2.res.rms_error)}, n = 3 {_fmt(n3.res.rms_error)} "
                f"({n2.res.error_units}).")
        try:
            fixed = {
                fit: [simulate(_variant(EXAMPLES / f"{r.name}.toml", "estimator",
                                        adaptive=False, theta0=fit)).rms_error
                      for r in (n2, n3)]
                for fit in ("ls_fit", "dc_matched")
            }
            ls, dc = fixed["ls_fit"], fixed["dc_matched"]
            line += (f" With fixed parameters from the plain least-squares fit of the B_jN "
                     f"(theta0 = \"ls_fit\"): n = 2 {_fmt(ls[0])}, n = 3 {_fmt(ls[1])}; that "
                     "fit leaves each channel's DC gain 8-10 % low, which is where this error "
                     "comes from (not from the neglected B_je). With the DC-matched fit "
                     f"(theta0 = \"dc_matched\"): n = 2 {_fmt(dc[0])}, n = 3 {_fmt(dc[1])}"
                     f"{': n = 3 wins, as Fig. 2 says' if dc[1] < dc[0] else ''}.")
        except HilError as err:
            line += f" (fixed-parameter runs not computed: {err})"
        out.append(line)
    for name in ("dd_motor_mracs", "dd_motor_wire"):
        run = runs.get(name)
        if run is not None and len(run.res.theta):
            b0 = [float(x) for x in run.res.theta[0][2:]]
            b1 = [float(x) for x in run.res.theta_final[2:]]
            inv_j = 1.0 / DMB1045.inertia_kgm2
            out.append(
                f"- **`{name}`: gain estimates b̂_j0** {', '.join(map(_fmt, b0))} → "
                f"{', '.join(map(_fmt, b1))} (1/J = {_fmt(inv_j)} 1/(kg·m²)): friction biases "
                "the rigid-body gain low; tracking still improves over fixed gains "
                "(tests/test_fidelity_dd_motor.py).")
    rob = [runs.get(k) for k in COMPARISONS["robust_adaptive_vs_pid"][1]]
    if all(r is not None for r in rob):
        a, f, p = (r.res for r in rob if r is not None)
        out.append(
            f"- **Robustness (5x inertia at 5 s), RMS e over [{a.window_s[0]:g}, "
            f"{a.window_s[1]:g}) s:** adaptive MRACS {_fmt(a.rms_error)} rad "
            f"({_fmt(a.rms_error / RAD_PER_COUNT)} counts), same MRACS with fixed gains "
            f"{_fmt(f.rms_error)} rad ({_fmt(f.rms_error / RAD_PER_COUNT)} counts), "
            f"robust-tuned PID {_fmt(p.rms_error)} rad "
            f"({_fmt(p.rms_error / RAD_PER_COUNT)} counts).")
    sogo = runs.get("sogo_with_filter")
    if sogo is not None and len(sogo.res.theta):
        truth = _sogo_truth_after_change(sogo.cfg)
        est = [float(x) for x in sogo.res.theta_final[:3]]
        err = float(np.max(np.abs(np.subtract(est, truth))))
        out.append(
            f"- **Sogo Figs. 7-8 (estimates converge): "
            f"{'reproduced' if err < 1e-6 else 'not reproduced'}.** Final α̂ "
            f"[{', '.join(map(_fmt, est))}] vs the changed plant's [{', '.join(map(_fmt, truth))}] "
            f"(max difference {_fmt(err)}), with no cap on trace P "
            f"(estimator.trace_max = {_fmt(sogo.cfg.estimator.trace_max)}; "
            "tests/test_fidelity_sogo.py).")
    without = runs.get("sogo_without_filter")
    if sogo is not None and without is not None:
        out.append(
            f"- **Sogo Fig. 9 (divergence without the filter): the loop rings instead.** Peak "
            f"|u| {_fmt(without.res.max_abs_u)} {without.res.input_units} without the filter, "
            f"{_fmt(sogo.res.max_abs_u)} with it; diverged: "
            f"{'yes' if without.res.diverged else 'no'}.")
    return "\n".join(out) + "\n"


def table_row(run: Run, wall_s: float) -> str:
    res = run.res
    w0, w1 = res.window_s
    counts = (f"{_fmt(res.rms_error / RAD_PER_COUNT)} | {_fmt(res.max_abs_error / RAD_PER_COUNT)}"
              if run.has_encoder else "– | –")
    return (f"| {run.name} | {SOURCES.get(run.name, '')} | {res.law} | {res.n} "
            f"| {res.delay_periods} | {'yes' if res.wire else 'no'} "
            f"| {res.periods * run.cfg.control.period_s:g} | [{w0:g}, {w1:g}) "
            f"| {_fmt(res.rms_error)} | {_fmt(res.max_abs_error)} | {res.error_units} "
            f"| {counts} | {_fmt(res.max_abs_u)} | {_fmt(res.du_rms)} | {res.input_units} "
            f"| {'**yes**' if res.diverged else 'no'} | {wall_s:.1f} |")


TABLE_HEAD = (
    "| run | reproduces | law | n | d | wire | duration [s] | metric window [s] "
    "| RMS e | max abs e | e unit | RMS e [counts] | max abs e [counts] | max abs u "
    "| du_rms | u unit | diverged | wall time [s] |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
)


def available_runs() -> dict[str, Path]:
    """Run name -> configuration file: every example, then the demo."""
    runs = {p.stem: p for p in sorted(EXAMPLES.glob("*.toml"))}
    runs["demo"] = DEMO
    return runs


def main(argv: list[str] | None = None) -> int:
    available = available_runs()
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "out" / "papers"),
                    help="output directory (default out/papers)")
    ap.add_argument("--only", nargs="+", choices=sorted(available), metavar="NAME",
                    help="run only these (example names without .toml, or demo): "
                         + ", ".join(sorted(available)))
    ap.add_argument("--no-plots", action="store_true", help="write the table only")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plt = None if args.no_plots else _pyplot()
    if plt is None and not args.no_plots:
        print("reproduce_papers: no plots, matplotlib is not installed "
              "(pip install -e '.[plots]'); writing the table only", file=sys.stderr)
    selected = {k: v for k, v in available.items() if not args.only or k in args.only}
    runs: dict[str, Run] = {}
    rows = []
    written: list[Path] = []
    from tqdm import tqdm

    # A bar with ETA on a terminal; a line per run either way (below).
    bar = tqdm(selected.items(), total=len(selected), unit="run", file=sys.stderr,
               disable=not sys.stderr.isatty(), leave=False)
    for name, path in bar:
        bar.set_postfix_str(name)
        try:
            cfg = load_config(path)
            t0 = time.perf_counter()
            res = simulate(cfg)
            wall = time.perf_counter() - t0
        except HilError as err:
            print(f"{name}: not run: {err}", file=sys.stderr)
            rows.append(f"| {name} | {SOURCES.get(name, '')} | not run: {err} |" + " |" * 15)
            continue
        run = runs[name] = Run(name, cfg, res)
        rows.append(table_row(run, wall))
        if plt is not None:
            plot_one(plt, run, out / f"{name}.png")
            written.append(out / f"{name}.png")
        counts = (f" = {res.rms_error / RAD_PER_COUNT:.3g} counts" if run.has_encoder else "")
        print(f"{name}: RMS e {res.rms_error:.3g} {res.error_units}{counts} over "
              f"[{res.window_s[0]:g}, {res.window_s[1]:g}) s, max |u| {res.max_abs_u:.3g} "
              f"{res.input_units}, diverged {'yes' if res.diverged else 'no'} ({wall:.1f} s)")
    if plt is not None:
        for cname, (title, names, labels) in COMPARISONS.items():
            if all(n in runs for n in names):
                plot_compare(plt, title, [runs[n] for n in names], labels, out / f"{cname}.png")
                written.append(out / f"{cname}.png")
    header = (
        "# Reproduction of the papers' simulations\n\n"
        "Generated by `tools/reproduce_papers.py` from `examples/*.toml` and the demo "
        "configuration (full durations); what each run is: docs/examples.md. e = y − y_m, in "
        "the output's unit and, for the motor preset, in encoder counts (655,360 per "
        "revolution), over the stated metric window; du_rms = RMS of the sub-period input "
        "differences u_j − u_{j+1} (Mizuno section 4). "
        + (f"Plots: {', '.join(f'`{p.name}`' for p in written)}." if written else "No plots.")
        + "\n\n" + TABLE_HEAD
    )
    results = out / "results.md"
    results.write_text(header + "\n".join(rows) + "\n" + fidelity_notes(runs), encoding="utf-8")
    missing = [p for p in written if not p.is_file()]
    assert not missing, missing
    print(f"wrote {results} and {len(written)} plot{'s' if len(written) != 1 else ''}"
          + (f" in {out}" if written else ""))
    return 0


def _main_interruptible() -> int:
    try:
        return main()
    except KeyboardInterrupt:
        print("reproduce_papers: interrupted (the runs finished so far were printed)",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(_main_interruptible())
