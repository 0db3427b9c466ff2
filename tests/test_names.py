"""Named estimates (issue 20): each law names its parameters; the viewer's paths, the
summaries and --json use those names."""

from __future__ import annotations

import json

import pytest

from hil.adaptive.base import estimate_names, format_estimates, unit_label
from hil.build.config import load_config
from hil.build.law import build_law
from hil.cli import EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG
from hil.telemetry import paths


def test_the_demo_law_names_its_parameters() -> None:
    law = build_law(load_config(DEMO_CONFIG))
    names = law.parameter_names  # type: ignore[attr-defined]
    assert names == ["a1", "a2", "b0", "bias", "coulomb", "viscous"]
    assert law.parameter_units == ["1", "1", "y/u", "y", "y", "y"]  # type: ignore[attr-defined]
    assert [paths.estimate_path(n) for n in names] == [
        "adaptive/theta/a/a1", "adaptive/theta/a/a2", "adaptive/theta/b/b0",
        "adaptive/theta/load/bias", "adaptive/theta/load/coulomb",
        "adaptive/theta/load/viscous"]
    assert paths.estimate_path("b2_1") == "adaptive/theta/b/b2_1"
    with pytest.raises(ValueError):
        paths.estimate_path("a/b")


def test_a_law_without_names_gets_numbered_ones() -> None:
    assert estimate_names(object(), 3) == (["theta0", "theta1", "theta2"], ["", "", ""])


def test_estimates_print_aligned_with_six_digits() -> None:
    lines = format_estimates(["a1", "b0"], [-1.9999999998106663, 42.91531343161594],
                             ["1", "y/u"], y_unit="rad", u_unit="N·m")
    assert lines == ["  a1            -2  (pure number)", "  b0       42.9153  rad/(N·m)"]
    assert unit_label("y", "rad", "N·m") == "rad"


def test_demo_json_and_text_use_the_names(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--lockstep", "--duration", "0.4", "--no-telemetry", "--json"]) \
        == EXIT_OK
    doc = json.loads(capsys.readouterr().out)
    est = doc["estimates"]
    assert list(est) == ["a1", "a2", "b0", "bias", "coulomb", "viscous"]
    assert est["b0"]["unit"] == "y/u" and est["b0"]["final"] == doc["theta_final"][2]
    assert main(["demo", "--lockstep", "--duration", "0.4", "--no-telemetry"]) == EXIT_OK
    text = capsys.readouterr().out
    assert "theta_final" not in text
    assert "  b0 " in text and "rad/(N·m)" in text
