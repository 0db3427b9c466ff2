"""Draw the pictures of docs/architecture.md from the code's own facts, so they stay true.

``python tools/make_pictures.py [--out docs/images]`` writes:

- ``timing_contract.png``: Feedback(i) at iT, the Setpoint answering it, its play-out over
  [(i+1)T, (i+2)T) in n sub-intervals, a miss (the drive holds), a lost Feedback (the law runs
  that period on a prediction); n and the timing are the demo configuration's.
- ``cia402_slots.png``: the SYNC every T/n the host produces, the RPDO of each slot, the TPDO
  at each period boundary (drivers/CIA402.md).
- ``module_map.png``: the packages and wings of hil/, firmware_sim/ and drivers/ with the
  import edges between them, read from the code (tests/test_layering.py reads the same graph).
- ``batch_dispatch.png``: how ``hil sweep`` runs a case: grouped by structure
  (``hil.batch.support.batch_support``), the compiled kernel or the scalar simulator.

The demo in the viewer (``demo_viewer.png``) comes from tests/test_web_viewer.py, which
screenshots the web viewer headless (``tests/artifacts/web_viewer.png``); ``--viewer`` runs
that test and copies the picture.
"""

from __future__ import annotations

import argparse
import ast
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def timing_contract(out: Path) -> None:
    import matplotlib.pyplot as plt

    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG

    cfg = load_config(DEMO_CONFIG)
    n, t_ms = cfg.control.n, cfg.control.period_s * 1e3
    fig, ax = plt.subplots(figsize=(11, 4.2))
    periods = 5
    for i in range(periods + 1):
        ax.axvline(i, color="0.85", lw=1, zorder=0)
        ax.text(i, 3.35, f"{i}T", ha="center", fontsize=9)
    lost = 3  # Feedback(3) is lost on the bus
    for i in range(periods):
        y_fb, y_sp, y_play = 2.6, 1.8, 0.9
        if i == lost:
            ax.annotate("", (i + 0.05, y_sp + 0.25), (i, y_fb), arrowprops={
                "arrowstyle": "->", "color": "0.6", "ls": "--"})
            ax.text(i + 0.07, y_fb - 0.35, "Feedback lost:\nlaw runs period 3\non a prediction",
                    fontsize=7.5, color="0.35")
        else:
            ax.annotate("", (i + 0.35, y_sp), (i, y_fb),
                        arrowprops={"arrowstyle": "->", "color": "tab:blue"})
            ax.text(i + 0.02, y_fb + 0.12, f"Feedback({i})", fontsize=8, color="tab:blue")
            ax.text(i + 0.37, y_sp - 0.05, f"Setpoint({i})", fontsize=8, color="tab:orange")
        if i + 1 <= periods - 1 or i + 1 == periods:
            held = i == lost
            for j in range(n):
                x0 = i + 1 + j / n
                if x0 >= periods:
                    break
                ax.add_patch(plt.Rectangle((x0, y_play - 0.3), 1 / n, 0.6, fill=True,
                                           alpha=0.35 if not held else 0.15,
                                           color="tab:orange" if not held else "tab:red"))
                label = f"u{j + 1}({i})" if not held else "held"
                ax.text(x0 + 0.5 / n, y_play, label, ha="center", va="center", fontsize=7.5)
    ax.text(-0.05, 0.9, "played", ha="right", va="center", fontsize=9)
    ax.text(-0.05, 1.8, "host", ha="right", va="center", fontsize=9)
    ax.text(-0.05, 2.6, "drive", ha="right", va="center", fontsize=9)
    ax.set_xlim(-0.6, periods + 0.1)
    ax.set_ylim(0.3, 3.6)
    ax.axis("off")
    ax.set_title(f"Timing contract (T = {t_ms:g} ms, n = {n}): the setpoint answering "
                 "Feedback(i) plays over [(i+1)T, (i+2)T); no setpoint for period 3, so the "
                 "drive holds (MISSED)", fontsize=9.5)
    fig.tight_layout()
    fig.savefig(out / "timing_contract.png", dpi=110)
    plt.close(fig)


def cia402_slots(out: Path) -> None:
    import matplotlib.pyplot as plt

    n = 2
    fig, ax = plt.subplots(figsize=(11, 2.8))
    slots = 3 * n
    for c in range(slots + 1):
        x = c / n
        ax.annotate("", (x, 1.6), (x, 2.2), arrowprops={"arrowstyle": "->", "color": "k"})
        ax.text(x, 2.3, f"SYNC {c}", ha="center", fontsize=8)
        if c % n == 0:
            ax.axvline(x, color="0.85", lw=1, zorder=0)
            ax.annotate("", (x + 0.12, 2.9), (x + 0.02, 2.5),
                        arrowprops={"arrowstyle": "->", "color": "tab:blue"})
            ax.text(x + 0.13, 2.9, f"TPDO (period {c // n})", fontsize=8, color="tab:blue")
        if c < slots:
            ax.add_patch(plt.Rectangle((x + 0.03, 0.8), 1 / n - 0.06, 0.5, alpha=0.35,
                                       color="tab:orange"))
            ax.text(x + 0.5 / n, 1.05, f"RPDO u{c % n + 1}", ha="center", va="center",
                    fontsize=8)
    ax.set_xlim(-0.2, slots / n + 0.3)
    ax.set_ylim(0.5, 3.2)
    ax.axis("off")
    ax.set_title("CiA 402 slots (n = 2): the host produces SYNC every T/n; the RPDO sent in a "
                 "slot latches at the next SYNC; the drive answers each period boundary's SYNC "
                 "with one TPDO", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "cia402_slots.png", dpi=110)
    plt.close(fig)


def _wing(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] not in ("hil", "firmware_sim", "drivers"):
        return None
    if parts[0] == "hil" and len(parts) > 1:
        return f"hil.{parts[1]}"
    return parts[0]


def module_map(out: Path) -> None:
    import matplotlib.pyplot as plt

    edges: Counter[tuple[str, str]] = Counter()
    wings: set[str] = set()
    for pkg in ("hil", "firmware_sim", "drivers"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            mod = ".".join(p for p in rel.parts if p != "__init__")
            src = _wing(mod)
            assert src is not None
            wings.add(src)
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                targets = []
                if isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    targets = [node.module]
                elif isinstance(node, ast.Import):
                    targets = [a.name for a in node.names]
                for t in targets:
                    dst = _wing(t)
                    if dst is not None and dst != src:
                        edges[(src, dst)] += 1
    # rows bottom to top: the wire and the math, the laws and signals, then the wings in the
    # order tests/test_layering.py enforces (a wing imports only rows below it)
    layers = {
        "drivers": 0, "firmware_sim": 1, "hil.design": 0, "hil.errors": 0, "hil.schema": 0,
        "hil.results": 0, "hil.adaptive": 1, "hil.reference": 1, "hil.config": 2,
        "hil.build": 3, "hil.telemetry": 3, "hil.realtime": 4, "hil.offline": 5,
        "hil.multiaxis": 5, "hil.batch": 6, "hil.sweep": 6, "hil.cli": 7,
    }
    order = sorted(wings, key=lambda w: (layers.get(w, 7), w))
    rows: dict[int, list[str]] = {}
    for w in order:
        rows.setdefault(layers.get(w, 7), []).append(w)
    pos = {}
    for level, names in rows.items():
        for k, name in enumerate(names):  # a crowded row is staggered so labels stay legible
            stagger = (0.3 if k % 2 else -0.3) if len(names) > 8 else 0.0
            pos[name] = ((k + 0.5) / len(names), level + stagger)
    fig, ax = plt.subplots(figsize=(13, 8))
    for (a, b), count in edges.items():
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ax.annotate("", (x1, y1), (x0, y0), arrowprops={
            "arrowstyle": "->", "color": "0.7", "lw": 0.4 + 0.15 * min(count, 8)})
    for name, (x, y) in pos.items():
        ax.text(x, y, name.replace("hil.", "hil/"), ha="center", va="center", fontsize=7.5,
                bbox={"boxstyle": "round", "fc": "#eef4fb" if y < 1.5 else "#fdf1e3",
                      "ec": "0.5"})
    ax.set_ylim(-0.5, max(rows) + 0.5)
    ax.set_xlim(-0.05, 1.05)
    ax.axis("off")
    ax.set_title("Module map: arrows point from importer to imported (read from the code); "
                 "bottom: the wire and the math, top: the command line", fontsize=9.5)
    fig.tight_layout()
    fig.savefig(out / "module_map.png", dpi=100)
    plt.close(fig)


def batch_dispatch(out: Path) -> None:
    """How ``hil sweep`` runs a case: grouped by structure, the compiled kernel or the scalar
    simulator (the boxes name the functions that decide, so the picture follows the code)."""
    import matplotlib.pyplot as plt

    from hil.batch.simulate import MIN_GROUP
    from hil.sweep.engine import __name__ as engine_module

    boxes = {
        "spec": (0.10, 0.80, "hil sweep SWEEP.toml\nhil.sweep.spec: cases\n"
                             "(grid x random x variants)"),
        "engine": (0.10, 0.50, f"{engine_module}\nbatches of batch_size cases\n"
                               "process pool (local) or Dask"),
        "support": (0.45, 0.50, "hil.batch.support.batch_support(cfg)\n"
                                "group key: one structure\n(law, plant, n, options)"),
        "kernel": (0.82, 0.72, "compiled kernel (numba)\nhil.batch.jit: MRACS or PID\n"
                               "on a DD motor or an LTI plant\n= scalar hil sim, bit for bit"),
        "scalar": (0.82, 0.28, "scalar hil sim per case\n(hil.offline.sim.simulate)\n"
                               "reason in CaseResult.fallback"),
        "table": (0.45, 0.12, "hil.sweep.table: one row per case\nParquet parts, atomic, "
                              "checksummed\nunits in the schema"),
    }
    fig, ax = plt.subplots(figsize=(11, 5.5))
    art = {name: ax.text(x, y, text, ha="center", va="center", fontsize=8.5,
                         bbox={"boxstyle": "round", "fc": "#eef4fb", "ec": "0.4"})
           for name, (x, y, text) in boxes.items()}
    # (from, its anchor, to, its anchor, label): anchors are fractions of the text's box
    # (from, its anchor, to, its anchor, label, label position)
    arrows = [("spec", (0.5, 0.0), "engine", (0.5, 1.0), "", (0, 0)),
              ("engine", (1.0, 0.5), "support", (0.0, 0.5), "each batch", (0.29, 0.53)),
              ("support", (1.0, 0.7), "kernel", (0.0, 0.5),
               f"covered, >= {MIN_GROUP} cases\nof one structure", (0.62, 0.66)),
              ("support", (1.0, 0.3), "scalar", (0.0, 0.5),
               "not covered, a small group,\nno numba, HIL_BATCH_JIT=0", (0.56, 0.33)),
              ("kernel", (0.0, 0.0), "table", (0.8, 1.0), "", (0, 0)),
              ("scalar", (0.0, 0.3), "table", (1.0, 0.5), "", (0, 0))]
    fig.canvas.draw()  # the text boxes' extents
    for a, fa, b, fb, label, (lx, ly) in arrows:
        ax.annotate("", xy=fb, xycoords=art[b], xytext=fa, textcoords=art[a],
                    arrowprops={"arrowstyle": "->", "color": "0.35", "lw": 1.2})
        if label:
            ax.text(lx, ly, label, ha="center", fontsize=7.5, color="0.25")
    ax.set_xlim(-0.08, 1.05)
    ax.set_ylim(0.0, 0.95)
    ax.axis("off")
    ax.set_title("Batch dispatch: which implementation runs a sweep's case", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "batch_dispatch.png", dpi=100)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--viewer", action="store_true",
                    help="also screenshot the demo in the web viewer (needs chromium)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    timing_contract(args.out)
    cia402_slots(args.out)
    module_map(args.out)
    batch_dispatch(args.out)
    if args.viewer:
        subprocess.run([sys.executable, "-m", "pytest", "-q", "tests/test_web_viewer.py"],
                       cwd=ROOT, check=True)
        shutil.copy(ROOT / "tests" / "artifacts" / "web_viewer.png",
                    args.out / "demo_viewer.png")
    for p in sorted(args.out.glob("*.png")):
        print(p.relative_to(ROOT) if p.is_relative_to(ROOT) else p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
