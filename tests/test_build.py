"""hil.build: a run file read and built once; what a build knows of the plant is asked once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import hil.build.law as law_module
from hil.build.config import load_config, parse_config
from hil.build.law import build_law, effective_torque_limit, nominal_model, nominal_plant
from hil.config.run import load_fields
from hil.errors import ConfigError
from hil.realtime.demo import DEMO_CONFIG

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("path", [DEMO_CONFIG, ROOT / "examples" / "dd_motor_mracs.toml"])
def test_a_build_asks_each_question_about_the_plant_once(
        monkeypatch: pytest.MonkeyPatch, path: Path) -> None:
    cfg = load_fields(path)
    calls: dict[str, int] = {"plant_tf": 0, "motor_params": 0}
    for name in calls:
        real = getattr(law_module, name)

        def counted(*args: object, _real: object = real, _name: str = name,
                    **kwargs: object) -> object:
            calls[_name] += 1
            return _real(*args, **kwargs)  # type: ignore[operator]

        monkeypatch.setattr(law_module, name, counted)
    build_law(cfg)
    assert calls == {"plant_tf": 1, "motor_params": 1}


def test_the_nominal_plant_is_the_one_the_law_is_designed_from() -> None:
    cfg = load_fields(DEMO_CONFIG)
    nom = nominal_plant(cfg)
    ref = nominal_model(cfg)
    assert list(nom.model.a) == list(ref.a)
    assert [list(b) for b in nom.model.b] == [list(b) for b in ref.b]
    assert nom.model.delay_periods == cfg.control.delay_periods
    assert nom.motor is not None and nom.torque_limit == effective_torque_limit(cfg) == 20.0
    a = build_law(cfg, nom).telemetry()["theta"]
    b = build_law(cfg).telemetry()["theta"]
    assert np.array_equal(np.asarray(a), np.asarray(b))


def test_fields_alone_do_not_build_but_load_config_does(tmp_path: Path) -> None:
    # a_star with an unstable root is a field error; a model order the plant cannot give
    # is only found when the law is built
    text = DEMO_CONFIG.read_text(encoding="utf-8").replace(
        "[control.mracs]", "[control.mracs]\nmodel_order = 7", 1)
    path = tmp_path / "bad_build.toml"
    path.write_text(text, encoding="utf-8")
    assert load_fields(path).control.mracs.model_order == 7  # type: ignore[union-attr]
    with pytest.raises(ConfigError, match=r"bad field"):
        load_config(path)


def test_parse_config_can_leave_the_build_to_its_caller() -> None:
    import tomllib

    data = tomllib.loads(DEMO_CONFIG.read_text(encoding="utf-8"))
    cfg = parse_config(data, source="demo", build=False)
    assert cfg.control.law == "mracs"
