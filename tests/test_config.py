"""hil.config.run: up-front validation naming every bad field; unknown keys; round trip."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from hil.build.config import load_config, parse_config
from hil.errors import ConfigError, HilError

GOOD = {
    "plant": {"num": [1.0, 5.0], "den": [1.0, 10.0, 35.0, 50.0, 24.0]},
    "control": {"period_s": 0.03, "n": 3, "mracs": {"a_star": [1.0, -0.85]}},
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
        "control": {"period_s": -0.1, "n": 0, "law": "lqr", "mracs": {"a_star": [2.0, 1.0]}},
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
        "control.mracs.a_star",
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


# ------------------------------------------------------------------ one declaration per field


def test_error_lines_name_the_field_bound_and_value() -> None:
    errs = _errors({"control": {"period_s": -0.1, "tpyo": 1}, "estimator": {"p0": [1.0, -2.0]}})
    assert "control.period_s: must be > 0 (got -0.1)" in errs
    assert "control.tpyo: unknown key" in errs
    assert any(e.startswith("estimator.p0") and "-2.0" in e for e in errs), errs


def test_a_sub_table_of_another_law_is_an_error() -> None:
    errs = _errors({**GOOD, "control": {**GOOD["control"], "pid": {"zeta": 0.7}}})
    assert errs == ["control.pid: is for law = pid, but control.law = mracs"]
    errs = _errors({**GOOD, "control": {"period_s": 0.03, "a_star": [1.0, -0.5]}})
    assert errs == ["control.a_star: unknown key"]  # law fields live in [control.mracs]


def test_the_law_sub_table_is_filled_with_its_defaults() -> None:
    cfg = parse_config({"plant": GOOD["plant"], "control": {"period_s": 0.03, "n": 3}})
    assert cfg.control.mracs is not None and cfg.control.mracs.a_star == (1.0,)
    assert cfg.control.pid is None
    d = cfg.to_dict()
    d.pop("source")
    assert parse_config(d) == cfg


def test_a_reference_field_the_kind_does_not_use_is_an_error() -> None:
    errs = _errors({**GOOD, "reference": {"kind": "step", "frequency_hz": 2.0}})
    assert errs == ["reference.frequency_hz: not used by reference.kind = step"]


def test_choice_lists_are_the_owning_modules_literals() -> None:
    from typing import get_args

    from hil.config.choices import OverrunPolicy
    from hil.config.run import LAWS, ControlConfig, TimingConfig, law_table
    from hil.reference.dispatch import REFERENCE_KINDS, ReferenceKind

    assert set(LAWS) == {f for f in ControlConfig.__dataclass_fields__ if f in LAWS}
    assert all(law_table(law).__name__.lower().startswith(law.replace("_", "")) for law in LAWS)
    assert REFERENCE_KINDS == get_args(ReferenceKind)
    assert TimingConfig().overrun_policy is OverrunPolicy.WARN
    cfg = parse_config({**GOOD, "timing": {"overrun_policy": "torque_off"}})
    assert cfg.timing.overrun_policy is OverrunPolicy.TORQUE_OFF


def test_estimator_options_are_one_object_with_one_default_each() -> None:
    from hil.adaptive.options import EstimatorOptions

    cfg = parse_config({**GOOD, "estimator": {"p0": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0,
                                                     9.0, 10.0], "trace_max": 1e3}})
    opts = cfg.estimator.options
    assert type(opts) is EstimatorOptions
    assert opts.p0 == tuple(float(k) for k in range(1, 11)) and opts.trace_max == 1e3
    assert EstimatorOptions().trace_max == float("inf")  # no hidden cap
    errs = _errors({**GOOD, "estimator": {"p0": [1.0, 2.0]}})
    assert len(errs) == 1 and errs[0].startswith("estimator.p0: diagonal has 2 entries"), errs


# ------------------------------------------------------------------ validation holes (issue 9)


def test_theta0_scale_zero_is_rejected() -> None:
    errs = _errors({**GOOD, "estimator": {"theta0": "scaled", "theta0_scale": 0.0}})
    assert errs == ["estimator.theta0_scale: must be > 0 (got 0.0)"]


def test_an_unstable_a_star_is_rejected() -> None:
    """A double pole at z = 1.5: (1 - 1.5 z^-1)^2."""
    errs = _errors({**GOOD, "control": {"period_s": 0.03, "mracs": {"a_star": [1.0, -3.0, 2.25]}}})
    assert len(errs) == 1 and errs[0].startswith("control.mracs.a_star: A* must be stable")
    assert "1.5" in errs[0]


@pytest.mark.parametrize("period_s", [1e-9, 50e-6, 0.1, 0.0020005])
def test_periods_the_drive_refuses_are_rejected(period_s: float) -> None:
    from firmware_sim.firmware import MAX_PERIOD_US, MIN_PERIOD_US

    errs = _errors({"plant": GOOD["plant"], "control": {"period_s": period_s}})
    assert len(errs) == 1 and errs[0].startswith("control.period_s: must be "), errs
    assert f"{MIN_PERIOD_US * 1e-6:g}" in errs[0] or "microseconds" in errs[0]
    assert MAX_PERIOD_US == 65_535


def test_derived_sizes_are_bounded() -> None:
    from hil.config.run import MAX_PERIODS

    errs = _errors({**GOOD, "sim": {"duration_s": 1e12}})
    assert len(errs) == 1 and errs[0].startswith(f"sim.duration_s: at most {MAX_PERIODS:,}")
    with pytest.raises(ConfigError, match=r"sim\.duration_s: at most"):
        parse_config(GOOD).with_duration(1e12)
    errs = _errors({"plant": {**GOOD["plant"], "dead_time_s": 1e9}, "control": GOOD["control"]})
    assert len(errs) == 1 and errs[0].startswith("plant.dead_time_s: at most 50 periods"), errs


def test_checks_made_while_the_law_is_built_are_reported_with_dotted_names() -> None:
    errs = _errors({**GOOD, "estimator": {"theta0": [1.0, 2.0]}})
    assert errs == ["estimator.theta0: needs 10 entries for this law/plant (got 2)"]
    errs = _errors({**GOOD, "reference": {"kind": "sine", "frequency_hz": 30.0}})
    assert len(errs) == 1 and errs[0].startswith("reference.frequency_hz: must be below"), errs


def test_one_line_per_cause_not_its_echoes() -> None:
    """A bad value is reported once (no check that names it judges the default in its place); a
    bad entry of a list that could also be a number is named by its index."""
    errs = _errors({"plant": {"preset": "DMB1046"}, "control": {"period_s": 0.002, "n": 2}})
    assert errs == ["plant.preset: must be one of 'DMB1045' (got 'DMB1046')"]
    errs = _errors({**GOOD, "reference": {"kind": "ramp", "frequency_hz": 2.0}})
    assert errs == ["reference.kind: must be one of 'step', 'sine', 'step_sine', 'pulse_train', "
                    "'csv' or 'move' (got 'ramp')"]
    errs = _errors({**GOOD, "estimator": {"p0": [1.0] * 9 + [0.0]}})
    assert errs == ["estimator.p0[9]: must be > 0 (got 0.0)"]


def test_mracs_with_one_input_per_period_is_refused_for_relative_degree_two_and_up() -> None:
    errs = _errors({**GOOD, "control": {"period_s": 0.03, "n": 1}})
    assert len(errs) == 1 and errs[0].startswith("control.n: law = mracs needs n >= 2"), errs


def test_a_section_built_directly_raises_config_error_naming_every_field() -> None:
    import dataclasses

    from hil.adaptive.options import EstimatorOptions

    with pytest.raises(ConfigError) as info:
        EstimatorOptions(lambda1=2.0, dead_zone=-1.0)
    assert "EstimatorOptions.lambda1: must be <= 1" in str(info.value)
    assert "EstimatorOptions.dead_zone: must be >= 0" in str(info.value)
    cfg = parse_config(GOOD)
    with pytest.raises(ConfigError, match=r"SimConfig\.duration_s: must be > 0"):
        dataclasses.replace(cfg.sim, duration_s=-1.0)
