"""The honest comparison (tools/robustness.py) and the targets it is about.

DMB1045 preset with friction and current lag, over the wire (d = 2), T = 2 ms, n = 2; the
plant set is inertia 0.5-10x times friction 0-2x; each controller keeps its settings across
it. The controllers are the shipped ``examples/compare/*.toml`` (written by the tool: the
demo's adaptive law started from the nominal model, the same law with adaptation off, and
the PIDs ``hil tune pid`` tuned at nominal and for the worst case). Runs of 4 s, RMS over
the whole run (the adaptation transient included).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import tomllib
from pathlib import Path
from types import ModuleType

import pytest

from hil.build.config import load_config, parse_config
from hil.cli import main
from hil.config.run import RunConfig
from hil.offline.sim import simulate
from hil.offline.tune import PlantCase, plant_set, plant_variant

ROOT = Path(__file__).resolve().parent.parent
COMPARE = ROOT / "examples" / "compare"
REFS = ("move", "step_sine")


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("robustness", ROOT / "tools" / "robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["robustness"] = mod  # the process pool pickles its functions by module name
    spec.loader.exec_module(mod)
    return mod


def _cfg(ctrl: str, ref: str) -> RunConfig:
    return load_config(COMPARE / f"{ctrl}_{ref}.toml")


def _rms(cfg: RunConfig, case: PlantCase) -> float:
    res = simulate(plant_variant(cfg, case), record_estimates=False)
    assert not res.diverged, res.divergence
    return res.rms_error


@pytest.fixture(scope="module")
def worst() -> dict[tuple[str, str], float]:
    """Worst RMS over the whole plant set, adaptive MRACS and robust-tuned PID, per reference."""
    out = {}
    for ref in REFS:
        for ctrl in ("adaptive", "pid_robust"):
            cfg = _cfg(ctrl, ref)
            out[(ctrl, ref)] = max(_rms(cfg, case) for case in plant_set("robust"))
    return out


@pytest.mark.parametrize("ref", REFS)
def test_adaptive_worst_case_is_ten_times_below_the_robust_pid(
    ref: str, worst: dict[tuple[str, str], float]
) -> None:
    """The target: at least 10x (figures: `tools/robustness.py`, README)."""
    assert 10.0 * worst[("adaptive", ref)] <= worst[("pid_robust", ref)]


@pytest.mark.parametrize("ref", REFS)
def test_adaptive_at_nominal_is_no_worse_than_the_pid_tuned_there(ref: str) -> None:
    nominal = PlantCase()
    assert _rms(_cfg("adaptive", ref), nominal) <= _rms(_cfg("pid_nominal", ref), nominal)


def test_adaptive_settles_to_two_counts_after_every_move_at_nominal() -> None:
    res = simulate(_cfg("adaptive", "move"))
    rest = res.summary()["rest_max_abs_error_counts"]
    assert rest is not None and rest <= 2.0


@pytest.mark.parametrize("ref", REFS)
def test_shipped_configurations_are_the_tools(ref: str) -> None:
    """examples/compare/ is what tools/robustness.py runs (no drift between them)."""
    tool = _tool()
    for ctrl, doc in (
        ("adaptive", tool.adaptive_doc(ref, 4.0, True)),
        ("mracs_fixed", tool.adaptive_doc(ref, 4.0, False)),
    ):
        assert parse_config(doc).to_dict() | {"source": ""} == _cfg(ctrl, ref).to_dict() | {
            "source": ""
        }
    for ctrl in ("pid_nominal", "pid_robust"):
        gains = tomllib.loads((COMPARE / f"{ctrl}_{ref}.toml").read_text("utf-8"))
        doc = tool.pid_doc(ref, 4.0, tool._gains({"gains": gains["control"]["pid"]}))
        assert parse_config(doc).to_dict() | {"source": ""} == _cfg(ctrl, ref).to_dict() | {
            "source": ""
        }


def test_comparison_table_agrees_with_the_hil_sim_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A small table (move, inertia 1x and 10x, friction 1x, 1 s runs, the shipped PID gains):
    every row's RMS is what `hil sim CELL.toml --json` prints for its configuration, and the
    markdown table shows it."""
    tool = _tool()
    tuned = {}
    for kind in ("nominal", "robust"):
        doc = tomllib.loads((COMPARE / f"pid_{kind}_move.toml").read_text("utf-8"))
        tuned[("move", kind)] = {
            "gains": doc["control"]["pid"], "objective_rms": 0.0, "worst_plant": "-",
            "at_bound": [],
        }
    out = tmp_path / "cmp"
    res = tool.compare(out, duration_s=1.0, jobs=1, refs=("move",), inertias=(1.0, 10.0),
                       frictions=(1.0,), tuned=tuned)
    rows = res["rows"]
    assert len(rows) == 4 * 2
    table = (out / "robustness.md").read_text("utf-8")
    for row in rows:
        assert main(["sim", str(out / row["config"]), "--json"]) in (0, 1)
        doc = json.loads(capsys.readouterr().out)
        assert doc["rms_error"] == row["rms_error"]
        assert doc["rest_max_abs_error_counts"] == row["rest_max_abs_error_counts"]
        assert f"{row['rms_error']:.3g}" in table
    s = res["summary"]["move"]
    assert s["worst_case_ratio_pid_robust_over_adaptive"] == pytest.approx(
        s["pid_robust"]["worst_rms"] / s["adaptive"]["worst_rms"], rel=1e-12
    )
    assert (out / "robustness.csv").read_text("utf-8").count("\n") == len(rows) + 1


@pytest.mark.parametrize("ref", REFS)
def test_robust_pid_is_a_local_optimum_of_its_family(ref: str) -> None:
    """The shipped robust gains are not a weak PID: changing the stiffness kp or the
    feedforward inertia by ±10 % does not lower the worst RMS over the plant set by more than
    1 % (measured: ±10 % and ±20 % of any of the seven continuous parameters gain at most
    0.04 %; the gains come from a global search, differential evolution over log-gains, both
    reference timings, both derivative modes and every anti-windup, from tune_pid's optimum)."""
    import dataclasses

    from hil.offline.tune import evaluate_pid

    tool = _tool()
    cfg = _cfg("pid_robust", ref)
    doc = tomllib.loads((COMPARE / f"pid_robust_{ref}.toml").read_text("utf-8"))
    gains = tool._gains({"gains": doc["control"]["pid"]})
    plants = plant_set("robust")
    base = max(evaluate_pid(cfg, gains, plants))
    for name in ("kp", "inertia_ff_kg_m2"):
        for factor in (0.9, 1.1):
            g = dataclasses.replace(gains, **{name: getattr(gains, name) * factor})
            assert max(evaluate_pid(cfg, g, plants)) > 0.99 * base, (name, factor)
