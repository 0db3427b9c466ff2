"""Watching the pty link: TappedBus mirrors the emulator's traffic onto a SocketcandHub.

The controller uses python-can's ``slcan`` on the pty; a watcher (python-can ``socketcand``
client, and ``python -m can.logger`` as a real tool) sees both directions. Waits are bounded.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from drivers.transports import SlcanPtyEndpoint, SocketcandHub, TappedBus

REPO = Path(__file__).resolve().parents[1]
RECV_S = 2.0


@dataclass
class Rig:
    hub: SocketcandHub
    emulator: TappedBus
    controller: can.BusABC


@pytest.fixture
def rig() -> Iterator[Rig]:
    hub = SocketcandHub()
    endpoint = SlcanPtyEndpoint()
    emulator = TappedBus(endpoint, hub.local_bus(listen=False))
    controller = can.Bus(interface="slcan", channel=endpoint.channel, sleep_after_open=0,
                         bitrate=1_000_000)
    try:
        assert endpoint.wait_open(RECV_S)
        yield Rig(hub, emulator, controller)
    finally:
        controller.shutdown()
        emulator.shutdown()
        hub.close()


def _watcher(hub: SocketcandHub) -> can.BusABC:
    host, port = hub.address
    return can.Bus(interface="socketcand", host=host, port=port, channel=hub.channel,
                   tcp_tune=True)


def _frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_watcher_sees_both_directions(rig: Rig) -> None:
    watcher = _watcher(rig.hub)
    try:
        rig.emulator.send(_frame(0x031, b"feedbk"))
        got = rig.controller.recv(RECV_S)
        assert got is not None and bytes(got.data) == b"feedbk"
        seen = watcher.recv(RECV_S)
        assert seen is not None and seen.arbitration_id == 0x031 and bytes(seen.data) == b"feedbk"

        rig.controller.send(_frame(0x021, b"setpt"))
        got = rig.emulator.recv(RECV_S)
        assert got is not None and bytes(got.data) == b"setpt"
        seen = watcher.recv(RECV_S)
        assert seen is not None and seen.arbitration_id == 0x021 and bytes(seen.data) == b"setpt"

        # a remote frame reaches the emulator; socketcand cannot mirror it: counted, not raised
        rig.controller.send(can.Message(arbitration_id=0x7, is_remote_frame=True, dlc=1,
                                        is_extended_id=False))
        got = rig.emulator.recv(RECV_S)
        assert got is not None and got.is_remote_frame
        assert rig.emulator.monitor_errors == 1
        # watcher traffic does not reach the emulator (the mirror is one-way)
        watcher.send(_frame(0x011, b"inject"))
        assert rig.emulator.recv(0.05) is None
        assert watcher.recv(0.05) is None
    finally:
        watcher.shutdown()


def test_python_can_logger_watches_the_link(rig: Rig) -> None:
    host, port = rig.hub.address
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", rig.hub.channel,
         "--bus-kwargs", f"host={host}", f"port={port}", "tcp_tune=True"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        assert rig.hub.wait_clients(1, 30.0), "can.logger did not attach"
        for i in range(3):
            rig.emulator.send(_frame(0x031, bytes([i]) * 8))
            assert rig.controller.recv(RECV_S) is not None
        rig.controller.send(_frame(0x021, b"\xee" * 8))
        assert rig.emulator.recv(RECV_S) is not None
        assert logger.stdout is not None
        fd = logger.stdout.fileno()
        out = b""
        deadline = time.monotonic() + 15.0
        while out.count(b"ID:") < 4 and time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.5)
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                out += chunk
        text = out.decode(errors="replace")
        assert text.count("ID:") == 4, text
        assert text.count("031") == 3 and text.count("ee ee ee ee ee ee ee ee") == 1
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(10)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.wait(5)
