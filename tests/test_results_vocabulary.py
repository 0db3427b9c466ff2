"""One vocabulary (issue 20): hil sim --json and hil demo --json report the shared figures
under the same names (hil.results), with consistent values for the same law."""

from __future__ import annotations

import json

import pytest

from hil.cli import EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG
from hil.results import RESULT_FIELDS, shared_keys

EXPECTED = {"periods", "error_window_s", "rms_error_rad", "max_abs_error_rad",
            "rms_error_counts", "max_abs_error_counts", "peak_torque_nm", "torque_step_rms_nm",
            "theta_initial",
            "theta_final", "estimates", "inertia_initial_kg_m2", "inertia_implied_kg_m2",
            "inertia_true_kg_m2", "load_final"}


def _json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    assert main(argv) == EXIT_OK
    doc: dict[str, object] = json.loads(capsys.readouterr().out)
    return doc


def test_sim_and_demo_share_their_names(capsys: pytest.CaptureFixture[str]) -> None:
    sim = _json(["sim", str(DEMO_CONFIG), "--duration", "0.6", "--json"], capsys)
    demo = _json(["demo", "--lockstep", "--duration", "0.6", "--no-telemetry", "--json"],
                 capsys)
    assert EXPECTED <= set(RESULT_FIELDS)
    assert shared_keys(sim) == shared_keys(demo) == EXPECTED
    # the same quantity in the same unit: counts and rad agree within each output
    for doc in (sim, demo):
        rms_rad = float(doc["rms_error_rad"])  # type: ignore[arg-type]
        rms_counts = float(doc["rms_error_counts"])  # type: ignore[arg-type]
        assert rms_counts == pytest.approx(rms_rad * 655360 / (2 * 3.141592653589793))
    est_sim = sim["estimates"]
    est_demo = demo["estimates"]
    assert isinstance(est_sim, dict) and isinstance(est_demo, dict)
    assert list(est_sim) == list(est_demo)
