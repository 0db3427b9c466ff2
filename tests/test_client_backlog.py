"""After a host stall the client reports the real cause (issue 9, item 7), deterministically.

A host stopped for a while (SIGSTOP, a VM stall) comes back to a backlog: the drive kept
running, faulted WATCHDOG, and its Status and hundreds of Feedback frames wait unread. The
wait that was in progress when the host stopped has expired, so the bus returns nothing
although frames are queued. Here the drive is the lockstep emulator; the stall is
``StallingHostBus.stall(n)`` (the emulator runs ``n`` periods while the host reads nothing,
then the host's wait returns empty-handed), and the host's clock is a fake that advances on
every reading, so a long backlog takes "time" to read.
"""

from __future__ import annotations

import itertools

import can
import pytest

from drivers.client import DriveClient
from drivers.errors import DriveFault
from drivers.protocol import FaultCode
from firmware_sim.emulator import Emulator, LockstepHostBus
from firmware_sim.firmware import DriveFirmware
from firmware_sim.motor import DMB1045, MotorPlant

T = 0.002
WATCHDOG = 10
_channels = itertools.count()


class TickingClock:
    """A monotonic clock that advances ``tick_s`` every time it is read."""

    def __init__(self, tick_s: float) -> None:
        self.now = 100.0
        self.tick_s = tick_s

    def __call__(self) -> float:
        self.now += self.tick_s
        return self.now


class StallingHostBus(LockstepHostBus):
    """A lockstep host bus whose next wait can be a host stall (see the module docstring)."""

    def __init__(self, bus: can.BusABC, emulator: Emulator, clock: TickingClock) -> None:
        super().__init__(bus, emulator)
        self._stall_periods = 0
        self._clock = clock

    def stall(self, periods: int) -> None:
        self._stall_periods = periods

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._stall_periods and timeout:
            for _ in range(self._stall_periods):
                self.emulator.service()  # the drive runs on; nobody reads
            self._clock.now += self._stall_periods * T
            self._stall_periods = 0
            return None  # the wait expired while the process was stopped
        return super().recv(timeout)


def _rig(tick_s: float) -> tuple[DriveClient, StallingHostBus, Emulator]:
    fw = DriveFirmware(1, MotorPlant(DMB1045, period_s=T, n=2), period_s=T, n=2,
                       torque_limit_nm=30.0, watchdog_periods=WATCHDOG)
    channel = f"test-backlog-{next(_channels)}"
    emu = Emulator.on_virtual(channel, fw)
    clock = TickingClock(tick_s)
    bus = StallingHostBus(can.Bus(interface="virtual", channel=channel), emu, clock)
    client = DriveClient(bus, 1, clock=clock)
    client.wait_heartbeat(1.0)
    client.configure(T, 2, 30.0, WATCHDOG)
    client.enable()
    for _ in range(20):
        fb = client.recv_feedback(0.1)
        client.send_setpoint(fb.seq, (0.0, 0.0))
    return client, bus, emu


@pytest.fixture
def rig() -> tuple[DriveClient, StallingHostBus, Emulator]:
    client, bus, emu = _rig(tick_s=0.0)
    yield client, bus, emu
    bus.shutdown()
    emu.close()


def test_stalled_host_finds_the_drives_fault_in_the_backlog(
    rig: tuple[DriveClient, StallingHostBus, Emulator],
) -> None:
    """The expired wait is not "no Feedback": the queued frames are read, the drive's
    WATCHDOG Status among them."""
    client, bus, emu = rig
    bus.stall(500)  # 1 s at T = 2 ms: the drive faults after WATCHDOG periods
    handled = 0
    with pytest.raises(DriveFault) as info:
        while handled < 1000:
            fb = client.recv_feedback(0.1)  # what the loop does with each old Feedback
            client.send_setpoint(fb.seq, (0.0, 0.0))
            handled += 1
    assert info.value.fault_code == FaultCode.WATCHDOG
    assert WATCHDOG - 2 <= handled <= WATCHDOG + 1  # the periods before the fault, in order
    assert emu.firmware.fault_code == FaultCode.WATCHDOG


def test_torque_off_reply_behind_a_long_backlog_is_not_a_timeout() -> None:
    """Reading 500 queued frames takes longer than TORQUE_OFF's 50 ms wait: the reply behind
    them is still found (every frame already queued is read before a timeout is concluded)."""
    client, bus, emu = _rig(tick_s=0.0005)  # every clock reading takes 0.5 ms
    try:
        for _ in range(500):
            emu.service()  # the host stalls; the drive faults and keeps reporting
        assert client.torque_off(timeout_s=0.05, attempts=1)
        assert client.counters.skipped_feedback >= 400
    finally:
        bus.shutdown()
        emu.close()
