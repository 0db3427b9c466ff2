"""``tools/reproduce_papers.py`` as a user runs it: choices, plot count, units, no matplotlib."""

from __future__ import annotations

import importlib.util
import re
import struct
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from drivers.units import RAD_PER_COUNT

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "reproduce_papers.py"


def _tool() -> ModuleType:
    """The tool as a module (tools/ is not a package)."""
    if "reproduce_papers" in sys.modules:
        return sys.modules["reproduce_papers"]
    spec = importlib.util.spec_from_file_location("reproduce_papers", TOOL)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce_papers"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", head[16:24])
    return width, height


def test_a_typo_in_only_is_an_error_naming_the_choices(capsys: pytest.CaptureFixture[str],
                                                       tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        _tool().main(["--out", str(tmp_path), "--only", "sogo_with_filtr"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'sogo_with_filtr'" in err
    for name in ("sogo_with_filter", "mizuno_sec6_n3", "dd_motor_wire", "demo"):
        assert name in err
    assert not (tmp_path / "results.md").exists()


def test_the_plot_count_it_prints_is_what_it_wrote(capsys: pytest.CaptureFixture[str],
                                                   tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    tool = _tool()
    assert tool.main(["--out", str(tmp_path), "--only", "naive_mrac_plant49",
                      "mizuno_sec6_n3"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["mizuno_sec6_n3.png", "naive_mrac_plant49.png", "plant49_naive_vs_mracs.png"]
    assert re.search(rf"and {len(pngs)} plots in ", last), last
    # a 0.24 s run and a 60 s run are drawn on their own time axes, side by side
    assert tool.separate_axes([0.24, 60.0]) and not tool.separate_axes([12.0, 12.0])
    width, height = _png_size(tmp_path / "plant49_naive_vs_mracs.png")
    assert width > height
    # the adaptive run gets the estimates panel: taller than the naive (non-adaptive) figure
    assert _png_size(tmp_path / "mizuno_sec6_n3.png")[1] > \
        _png_size(tmp_path / "naive_mrac_plant49.png")[1]


def test_table_states_units_counts_and_windows(capsys: pytest.CaptureFixture[str],
                                              tmp_path: Path) -> None:
    assert _tool().main(["--out", str(tmp_path), "--no-plots", "--only", "dd_motor_wire",
                         "sogo_with_filter"]) == 0
    out = capsys.readouterr().out
    text = (tmp_path / "results.md").read_text(encoding="utf-8")
    assert "| metric window [s] |" in text and "| RMS e [counts] |" in text
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[1:-1]]
            for r in text.splitlines() if r.startswith("| dd_motor_wire") or
            r.startswith("| sogo_with_filter")}
    head = [c.strip() for c in next(r for r in text.splitlines()
                                    if r.startswith("| run |")).split("|")[1:-1]]
    wire = dict(zip(head, rows["dd_motor_wire"], strict=True))
    assert wire["metric window [s]"] == "[1, 6)" and wire["e unit"] == "rad"
    assert float(wire["RMS e [counts]"]) == pytest.approx(
        float(wire["RMS e"]) / RAD_PER_COUNT, rel=2e-2)
    assert wire["u unit"] == "N·m"
    sogo = dict(zip(head, rows["sogo_with_filter"], strict=True))
    assert sogo["RMS e [counts]"] == "–"  # no encoder on the paper's DC motor
    assert re.search(r"dd_motor_wire: RMS e [\d.e-]+ rad = [\d.]+ counts over \[1, 6\) s", out)
    assert "and 0 plots" in out


def test_without_matplotlib_one_line_and_the_table(tmp_path: Path) -> None:
    code = ("import runpy, sys; sys.modules['matplotlib'] = None; "
            f"sys.argv = ['reproduce_papers.py', '--out', {str(tmp_path)!r}, '--only', "
            "'naive_mrac_plant49']; "
            f"runpy.run_path({str(TOOL)!r}, run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "reproduce_papers: no plots, matplotlib is not installed (pip install -e '.[plots]'); "
        "writing the table only"]
    assert (tmp_path / "results.md").is_file()
    assert not list(tmp_path.glob("*.png"))
    assert "and 0 plots" in proc.stdout
