"""DriveClient.verify_configuration against the lockstep emulator: trust, but verify."""

from __future__ import annotations

import pytest

from drivers.client import DriveClient
from drivers.errors import DriveRefused
from firmware_sim.emulator import Emulator
from firmware_sim.firmware import DriveFirmware
from firmware_sim.motor import DMB1045, MotorPlant


def _drive(channel: str) -> tuple[Emulator, DriveFirmware]:
    plant = MotorPlant(DMB1045, period_s=0.002, n=2)
    firmware = DriveFirmware(1, plant, period_s=0.002, n=2, torque_limit_nm=30.0,
                             watchdog_periods=5)
    return Emulator.on_virtual(channel, firmware), firmware


def test_heartbeat_after_configure_carries_the_configuration() -> None:
    emulator, _ = _drive("verify-ok")
    bus = emulator.host_bus("verify-ok")
    try:
        client = DriveClient(bus, 1)
        client.wait_heartbeat(1.0)
        client.configure(0.002, 2, 12.5, 20)
        hb = client.verify_configuration(1.0)
        assert (hb.period_us, hb.n, hb.watchdog_periods, hb.torque_limit_mnm) == (
            2000, 2, 20, 12500)
    finally:
        bus.shutdown()
        emulator.close()


def test_a_drive_that_does_not_show_the_configuration_is_refused() -> None:
    emulator, firmware = _drive("verify-bad")
    bus = emulator.host_bus("verify-bad")
    try:
        client = DriveClient(bus, 1)
        client.wait_heartbeat(1.0)
        client.configure(0.002, 2, 12.5, 20)
        firmware.torque_limit_mnm = 30000  # acknowledged, then not applied
        with pytest.raises(DriveRefused, match=r"\(2000, 2, 20, 30000\) after CONFIGURE"):
            client.verify_configuration(1.0)
    finally:
        bus.shutdown()
        emulator.close()


def test_verify_before_configure_is_an_error() -> None:
    emulator, _ = _drive("verify-early")
    bus = emulator.host_bus("verify-early")
    try:
        with pytest.raises(DriveRefused, match="before configure"):
            DriveClient(bus, 1).verify_configuration(0.1)
    finally:
        bus.shutdown()
        emulator.close()
