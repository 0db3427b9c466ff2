"""The controller loop over the full protocol against the in-process lockstep emulator.

Everything here is deterministic: the emulator advances only when the host waits for it
(``firmware_sim.emulator.LockstepHostBus``), so no test depends on wall-clock timing.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.protocol import DriveState, FaultCode
from firmware_sim.faults import FaultConfig, FaultInjector
from hil.build.config import load_config
from hil.config.run import RunConfig
from hil.offline.sim import simulate
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.loop import StopReason
from hil.realtime.runner import execute, lockstep_drive
from hil.realtime.scheduling import StopFlag


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(1.5)


def test_lockstep_run_matches_hil_sim_bit_for_bit(demo_cfg: RunConfig) -> None:
    """Issue 5: the DD-motor adaptive run over the full protocol equals ``hil sim`` (d = 2).

    Same plant (DMB1045 with friction and current-loop lag), same law (n-delay MRACS designed
    for d = 2), same wire quantisation. Tolerance: exact equality of every sampled position
    and every sub-period torque (the sim's wire model is built to match to rounding, and it
    does to the last bit).
    """
    assert demo_cfg.sim.wire and demo_cfg.control.delay_periods == 2
    with lockstep_drive(demo_cfg) as (bus, emulator):
        out = execute(demo_cfg, bus, history_periods=demo_cfg.num_periods)
        firmware = emulator.firmware
        assert firmware.state == DriveState.DISABLED  # torque off at the end
        heartbeats = firmware.counters.host_heartbeats
    res = out.result
    assert res.stop_reason is StopReason.COMPLETED, res.message
    sim = simulate(demo_cfg)
    assert res.periods == len(sim.y) == demo_cfg.num_periods
    np.testing.assert_array_equal(res.position_rad, sim.y)
    np.testing.assert_array_equal(res.torque_nm, sim.u)
    # The run tracked (a real closed loop, not a run of zeros): the move is 1 rad.
    assert np.max(np.abs(res.reference_rad)) > 0.9
    assert out.client_counters["crc_errors"] == 0
    assert not res.miss.any()
    assert heartbeats == -(-res.periods // 50)  # 10 Hz host heartbeat at T = 2 ms


def test_drive_fault_mid_run_stops_with_its_code_and_keeps_the_data(demo_cfg: RunConfig) -> None:
    """A drive fault at t = 0.5 s ends the loop with the fault code; data up to it is kept."""
    faults = FaultInjector(FaultConfig(fault_at_s=0.5))
    with lockstep_drive(demo_cfg, faults=faults) as (bus, emulator):
        out = execute(demo_cfg, bus, history_periods=demo_cfg.num_periods)
        assert emulator.firmware.state == DriveState.FAULT
        assert emulator.firmware.applied_torques_nm == (0.0,) * demo_cfg.control.n
    res = out.result
    assert res.stop_reason is StopReason.DRIVE_FAULT
    assert res.fault_code == FaultCode.INJECTED
    # The fault came at 0.5 s of drive time; the loop started a few periods after boot.
    assert 150 <= res.periods <= 251
    assert res.position_rad.shape == (res.periods,)
    assert np.all(np.isfinite(res.position_rad))


def test_dropped_setpoints_are_misses_the_law_is_told_about(demo_cfg: RunConfig) -> None:
    """5 % of host -> drive frames dropped: misses are reported, counted and survived."""
    faults = FaultInjector(FaultConfig(seed=3, drop_rx=0.05))
    with lockstep_drive(demo_cfg, faults=faults) as (bus, emulator):
        out = execute(demo_cfg, bus)
        fw_misses = emulator.firmware.counters.misses
    res = out.result
    assert res.stop_reason is StopReason.COMPLETED, res.message
    reported = res.stats.misses
    # Every miss the drive counted while the loop ran was reported in a Feedback flag.
    assert reported > 20
    assert reported <= fw_misses
    assert res.stats.error_rad.max_abs < 0.05  # rad: still tracking the 1 rad move


def test_lost_feedback_ends_the_run_with_torque_off(demo_cfg: RunConfig) -> None:
    """Bus-off from 0.3 s: no Feedback arrives, the loop stops (FEEDBACK_LOST) and torque is
    removed by the drive's watchdog, whose fault is latched."""
    faults = FaultInjector(FaultConfig(bus_off=((0.3, 1e9),)))
    with lockstep_drive(demo_cfg, faults=faults) as (bus, emulator):
        out = execute(demo_cfg, bus, history_periods=demo_cfg.num_periods)
        assert emulator.firmware.state == DriveState.FAULT
        assert emulator.firmware.applied_torques_nm == (0.0,) * demo_cfg.control.n
    assert out.result.stop_reason is StopReason.FEEDBACK_LOST


def test_stop_request_ends_the_run_with_torque_off(demo_cfg: RunConfig) -> None:
    """A stop request (what SIGINT/SIGTERM set) ends the loop at the next period."""
    stop = StopFlag()
    stop.request()
    with lockstep_drive(demo_cfg) as (bus, emulator):
        out = execute(demo_cfg, bus, stop=stop)
        assert emulator.firmware.state == DriveState.DISABLED
    assert out.result.stop_reason is StopReason.INTERRUPTED
    assert out.result.periods == 0
