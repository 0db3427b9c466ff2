"""The extended comparison (tools/robustness.py --commissioned, issue 17 item 5).

Both the auto-tuned PID and the adaptive law are commissioned from the *same* ``hil identify``
run of each scenario's plant; the table must agree with the individual ``hil sim`` runs it is
made of. A small table here (two scenarios, short runs, few PID evaluations: the machinery,
not the figures; the figures are in docs/identify.md and the tool's output).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import tomllib
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from hil.build.config import load_config
from hil.cli import main

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("move J×1 f×1", "move payload ×0.3 at 2 s")


def _tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("robustness", ROOT / "tools" / "robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["robustness"] = mod  # the process pool pickles its functions by module name
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def table(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("commissioned")
    doc = _tool().compare_commissioned(out, duration_s=2.0, jobs=1, pid_evaluations=10,
                                       only=SCENARIOS)
    return out, doc


def test_every_scenario_of_the_issue_is_there() -> None:
    kinds = {s["kind"] for s in _tool().scenarios()}
    assert kinds == {"plant set", "noise", "load torque", "small moves", "creep",
                     "payload change", "current lag"}
    assert sum(s["kind"] == "plant set" for s in _tool().scenarios()) == 30


def test_table_agrees_with_the_hil_sim_runs(table: tuple[Path, dict[str, Any]],
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out, doc = table
    rows = doc["rows"]
    assert len(rows) == len(SCENARIOS) * 6
    md = (out / "commissioned.md").read_text(encoding="utf-8")
    for row in rows:
        assert main(["sim", str(out / row["config"]), "--json"]) in (0, 1)
        sim = json.loads(capsys.readouterr().out)
        assert sim["rms_error"] == row["rms_error"]
        assert sim["torque_step_rms_nm"] == row["torque_step_rms_nm"]
        assert sim["max_abs_u"] == row["max_abs_u"]
        rest = sim.get("rest_max_abs_error_true_counts", sim.get("rest_max_abs_error_counts"))
        assert rest == row["rest_max_counts"]
        assert f"{row['rms_error']:.3g}" in md
    assert (out / "commissioned.csv").read_text(encoding="utf-8").count("\n") == len(rows) + 1


def test_both_are_commissioned_from_the_same_identification(
        table: tuple[Path, dict[str, Any]]) -> None:
    """The adaptive law's initial inertia and load terms and the auto-tuned PID's feedforward
    are the very numbers of that scenario's identification; the PID keeps its margins."""
    out, doc = table
    for k, name in enumerate(SCENARIOS):
        ident = doc["commissioning"][name]["ident"]
        j = ident["inertia_kg_m2"]["value"]
        ada = load_config(out / "commissioned" / f"s{k:02d}_adaptive_identified.toml")
        pid = load_config(out / "commissioned" / f"s{k:02d}_pid_auto.toml")
        assert ada.estimator.theta0_scale == pytest.approx(0.023 / j, rel=1e-12)
        assert ada.estimator.load_theta0[1] == pytest.approx(ident["coulomb_nm"]["value"])
        assert pid.control.pid is not None
        assert pid.control.pid.inertia_ff_kg_m2 == pytest.approx(j, rel=1e-12)
        assert pid.control.pid.coulomb_ff_nm == pytest.approx(ident["coulomb_nm"]["value"])
        m = doc["commissioning"][name]["auto"]["margins"]
        assert m["stable"] and m["gain_margin_db"] >= 6.0 and m["phase_margin_deg"] >= 45.0
        # the true plant is simulated, not the identified one
        src = tomllib.loads((out / "commissioned" / f"s{k:02d}_pid_auto.toml")
                            .read_text(encoding="utf-8"))
        assert "coulomb_nm" not in src["plant"]


def test_targets_are_computed_from_the_rows(table: tuple[Path, dict[str, Any]]) -> None:
    _, doc = table
    by = {(r["scenario"], r["controller"]): r for r in doc["rows"]}
    t = doc["targets"]
    pay = t["payload_change_least_ratio_pid_over_adaptive"]
    name = "move payload ×0.3 at 2 s"
    assert pay["value"] == pytest.approx(
        by[(name, "pid_auto")]["rms_error"] / by[(name, "adaptive_identified")]["rms_error"])
    ti = t["time_invariant_worst_ratio_adaptive_over_pid"]
    name = "move J×1 f×1"
    assert ti["value"] == pytest.approx(
        by[(name, "adaptive_identified")]["rms_error"] / by[(name, "pid_auto")]["rms_error"])
    assert ti["met"] is (ti["value"] <= 1.0)


def test_commissioned_robust_law_is_not_thrown_off_by_the_step_sine(tmp_path: Path) -> None:
    """Issue 17, the time-invariant ratio that failed: the robust law (hil/data/demo.toml)
    commissioned by ``hil identify`` on the step + sine at σ = 1 learnt the friction's error at
    the step's start and at each reversal as inertia (RMS 1.73e-4 rad, 4.1× the same law with
    adaptation off). With the velocity gate (ROBUST_GATE) adapting costs nothing there:
    within 1.1× of the fixed law (docs/robust_law.md), the inertia within 3 %."""
    tool = _tool()
    tool.DEMO = ROOT / "hil" / "data" / "demo.toml"  # what --law sets (the forked pool too)
    doc = tool.compare_commissioned(tmp_path, duration_s=4.0, jobs=1, pid_evaluations=10,
                                    only=("step_sine noise σ=1",))
    by = {r["controller"]: r for r in doc["rows"]}
    ada, fixed = by["adaptive_identified"], by["mracs_fixed"]
    assert not ada["diverged"] and not fixed["diverged"]
    assert ada["rms_error"] <= 1.1 * fixed["rms_error"]
    assert abs(ada["inertia_ratio"] - 1.0) <= 0.03
