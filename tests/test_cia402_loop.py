"""The controller loop over CiA 402 in lockstep: the demo tracks exactly as over the hil protocol.

The mapping (``drivers/CIA402.md``) keeps d = 2 and the wire quantisation (0x6076 = 1 N·m, so
0x6071 per mille is mN·m), and the emulated drive plays the same MotorPlant, so the closed loop
over CiA 402 must equal ``hil sim`` (and the hil-protocol lockstep run) bit for bit: the extra
delay the mapping costs is zero periods.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from drivers.cia402.objects import PowerState
from hil.build.config import load_config, parse_config
from hil.config.run import RunConfig
from hil.errors import ConfigError
from hil.offline.sim import simulate
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.loop import StopReason
from hil.realtime.runner import execute, lockstep_drive


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(1.5)


def over_cia402(cfg: RunConfig) -> RunConfig:
    return dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, protocol="cia402"))


def test_demo_over_cia402_lockstep_equals_hil_sim_bit_for_bit(demo_cfg: RunConfig) -> None:
    cfg = over_cia402(demo_cfg)
    with lockstep_drive(cfg) as (link, drive):
        out = execute(cfg, link, history_periods=cfg.num_periods)
        assert drive.state == PowerState.READY_TO_SWITCH_ON  # torque off at the end
        drive.check_counters()
        counters = drive.counters
    res = out.result
    assert res.stop_reason is StopReason.COMPLETED, res.message
    sim = simulate(demo_cfg)
    assert res.periods == len(sim.y) == demo_cfg.num_periods
    np.testing.assert_array_equal(res.position_rad, sim.y)
    np.testing.assert_array_equal(res.torque_nm, sim.u)
    assert np.max(np.abs(res.reference_rad)) > 0.9
    assert not res.miss.any() and counters.misses == 0
    n = demo_cfg.control.n
    # one TPDO per period, n SYNCs and n RPDOs before each (2n + 1 frames per period)
    assert out.client_counters["tpdos"] == res.periods
    assert out.client_counters["syncs"] == out.client_counters["rpdos"] == n * res.periods


BAD = [
    ({"control": {"n": 3}}, "control.period_s: protocol cia402: T/n = 666.667 µs"),
    ({"drive": {"node_id": 0}}, "drive.node_id: must be >= 1"),
    ({"drive": {"eds": "missing.eds"}}, "drive.eds: file not found"),
    ({"drive": {"protocol": "canopen"}}, "drive.protocol: must be one of 'hil' or 'cia402'"),
    ({"drive": {"node_id": 127}}, "drive.node_id: protocol cia402: 127 is the host's own node "
                                  "id (its heartbeat 0x77F"),
    ({"drive": {"eds": "/dev/zero"}}, "drive.eds: /dev/zero is not a regular file"),
]


@pytest.mark.parametrize(("change", "message"), BAD)
def test_bad_cia402_configuration_names_the_field(change: dict[str, dict[str, object]],
                                                   message: str) -> None:
    data = tomllib.loads(DEMO_CONFIG.read_text())
    data["drive"]["protocol"] = "cia402"
    for section, fields in change.items():
        data[section].update(fields)
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_config(data)


def test_three_bad_cia402_fields_are_named_at_once(tmp_path: Path) -> None:
    """A bad value in a section no longer hides the CiA 402 checks of the others."""
    data = tomllib.loads(DEMO_CONFIG.read_text())
    data["drive"].update(protocol="cia402", node_id=0, eds="missing.eds")
    data["control"]["n"] = 3  # T/n = 666.667 µs
    with pytest.raises(ConfigError) as err:
        parse_config(data, base_dir=tmp_path)
    text = str(err.value)
    assert "3 bad field(s)" in text
    for line in ("drive.node_id: must be >= 1", "control.period_s: protocol cia402: T/n",
                 f"drive.eds: file not found: {tmp_path / 'missing.eds'}"):
        assert line in text


@pytest.mark.parametrize(("content", "message"), [
    ("not an ini file at all", "is not an EDS canopen can read"),
    ("[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\n"
     "DefaultValue=0x00020192\nPDOMapping=0\n", "lacks 0x1400, 0x1600"),
])
def test_an_eds_that_is_not_one_is_named(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "drive.eds").write_text(content)
    data = tomllib.loads(DEMO_CONFIG.read_text())
    data["drive"].update(protocol="cia402", eds="drive.eds")
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse_config(data, base_dir=tmp_path)


def test_a_refused_start_is_a_named_error_before_the_loop(demo_cfg: RunConfig) -> None:
    """The drive cannot run the configured T (its motor is built for 4 ms, no rebuild): NMT
    start makes it OPERATIONAL with EMCY 0x6320 and the bring-up names that; a DriveRefused is
    a HilError and no ValueError, which `hil run` reports in one line with exit 1."""
    from drivers.errors import DriveRefused, HilError
    from firmware_sim.cia402 import Cia402Drive
    from firmware_sim.cia402_lockstep import Cia402Lockstep
    from firmware_sim.motor import DMB1045, MotorPlant

    cfg = over_cia402(demo_cfg)

    def make(clock: object) -> Cia402Drive:
        plant = MotorPlant(DMB1045, period_s=0.004, n=2)
        return Cia402Drive(1, plant, clock=clock, period_s=0.004, n=2)  # type: ignore[arg-type]

    link = Cia402Lockstep(make)
    try:
        with pytest.raises(DriveRefused, match=r"EMCY 0x6320 .* at NMT start") as err:
            execute(cfg, link)  # type: ignore[arg-type]
        assert isinstance(err.value, HilError) and not isinstance(err.value, ValueError)
        assert link.drive.state != PowerState.OPERATION_ENABLED
        assert link.drive.torque_nm_now == 0.0
    finally:
        link.close()
