"""The controller loop over CiA 402 in lockstep: the demo tracks exactly as over the hil protocol.

The mapping (``drivers/CIA402.md``) keeps d = 2 and the wire quantisation (0x6076 = 1 N·m, so
0x6071 per mille is mN·m), and the emulated drive plays the same MotorPlant, so the closed loop
over CiA 402 must equal ``hil sim`` (and the hil-protocol lockstep run) bit for bit: the extra
delay the mapping costs is zero periods.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

import hil.protocols
import hil.runner
from drivers.cia402.objects import PowerState
from hil.config import RunConfig, load_config
from hil.demo import DEMO_CONFIG
from hil.loop import StopReason
from hil.runner import execute, lockstep_drive
from hil.sim import simulate


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(1.5)


@pytest.fixture
def cia402(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(hil.protocols, "protocol_of", lambda cfg: "cia402")
    monkeypatch.setattr(hil.runner, "protocol_of", lambda cfg: "cia402")
    yield


def test_demo_over_cia402_lockstep_equals_hil_sim_bit_for_bit(demo_cfg: RunConfig,
                                                              cia402: None) -> None:
    with lockstep_drive(demo_cfg) as (link, drive):
        out = execute(demo_cfg, link, history_periods=demo_cfg.num_periods)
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
