"""hil.config: up-front validation naming every bad field; unknown keys; round trip."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from hil.config import load_config, parse_config
from hil.errors import ConfigError, HilError

GOOD = {
    "plant": {"num": [1.0, 5.0], "den": [1.0, 10.0, 35.0, 50.0, 24.0]},
    "control": {"period_s": 0.03, "n": 3, "a_star": [1.0, -0.85]},
    "sim": {"duration_s": 3.0},
}


def _errors(mapping: dict) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(mapping, source="t.toml")
    lines = str(info.value).splitlines()
    assert lines[0].startswith("t.toml: ")
    return [line.strip() for line in lines[1:]]


def test_good_config_defaults_and_derived() -> None:
    cfg = parse_config(GOOD)
    assert cfg.control.law == "mracs"
    assert cfg.plant.relative_degree == 3
    assert cfg.num_periods == 100
    assert cfg.estimator.lambda1 == 1.0


def test_every_bad_field_is_named_in_one_error() -> None:
    bad = {
        "plant": {"num": [1.0, 2.0, 3.0], "den": [1.0, 1.0], "tpyo": 1},
        "control": {"period_s": -0.1, "n": 0, "law": "lqr", "a_star": [2.0, 1.0]},
        "estimator": {"lambda1": 1.5, "lambda2": 2.0, "p0": "big"},
        "reference": {"kind": "csv"},
        "sim": {"duration_s": 0, "wire": "yes"},
        "drive": {"torque_limit_nm": 40.0},
        "timing": {"overrun_policy": "panic"},
        "extra": {},
    }
    errs = _errors(bad)
    names = {e.split(":")[0] for e in errs}
    expected = {
        "plant.num",  # not strictly proper
        "plant.tpyo",  # unknown key
        "control.period_s",
        "control.n",
        "control.law",
        "control.a_star",
        "estimator.lambda1",
        "estimator.lambda2",
        "estimator.p0",
        "reference.path",
        "sim.duration_s",
        "sim.wire",
        "drive.torque_limit_nm",  # > int16 mN·m range
        "timing.overrun_policy",
        "extra",  # unknown section
    }
    assert expected <= names, expected - names


def test_cross_section_checks() -> None:
    errs = _errors(
        {
            "plant": {"num": [1.0, 5.0], "den": [1.0, 10.0, 35.0, 50.0, 24.0]},
            "control": {"period_s": 0.03, "n": 2, "delay_periods": 1},
            "sim": {"wire": True},
            "disturbance": {"load_step_at_s": 1.0},
        }
    )
    text = "\n".join(errs)
    assert "control.delay_periods" in text  # wire needs d = 2
    assert "disturbance.load_step_at_s" in text


def test_plant_forms_are_exclusive_and_nested_tables_checked() -> None:
    errs = _errors(
        {
            "plant": {
                "preset": "DMB1045",
                "num": [1.0],
                "den": [1.0, 0.0],
                "relocation": {"tau_s": -1.0, "bogus": 3},
            },
            "control": {"period_s": 0.002, "n": 2, "pid": {"zeta": 0.0}},
        }
    )
    names = {e.split(":")[0] for e in errs}
    assert {"plant.preset", "plant.relocation.tau_s", "plant.relocation.bogus",
            "control.pid.zeta"} <= names


def test_load_config_file_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("[control\nperiod_s = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    err = ConfigError("x")
    assert isinstance(err, HilError) and isinstance(err, ValueError)


def test_to_dict_round_trips(tmp_path: Path) -> None:
    """to_dict() of a resolved config, written as TOML-like data, parses to the same config."""
    cfg = parse_config(GOOD)
    d = cfg.to_dict()
    d.pop("source")
    again = parse_config(d)
    assert again == cfg
    csv = tmp_path / "ref.csv"
    csv.write_text("time_s,value\n0,0\n1,1\n")
    p = tmp_path / "c.toml"
    p.write_text(
        '[plant]\npreset = "DMB1045"\n[control]\nperiod_s = 0.002\nn = 2\n'
        '[reference]\nkind = "csv"\npath = "ref.csv"\n'
    )
    c2 = load_config(p)
    assert c2.resolve_path(c2.reference.path or "") == csv
    assert tomllib.loads(p.read_text())["control"]["n"] == 2
