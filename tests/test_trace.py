"""CAN trace recording: every frame sent and received lands in a file python-can can read back."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from drivers.errors import BusError
from drivers.trace import TracingBus


@pytest.mark.parametrize("suffix", [".asc", ".log", ".blf"])
def test_trace_records_sent_and_received_frames(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"trace{suffix}"
    channel = f"trace-test-{suffix}"
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    bus = TracingBus(can.Bus(interface="virtual", channel=channel), path)
    try:
        for k in range(50):
            bus.send(can.Message(arbitration_id=0x21, data=bytes([k, 1, 2]), is_extended_id=False))
            peer.send(can.Message(arbitration_id=0x31, data=bytes([k]), is_extended_id=False))
            got = bus.recv(timeout=1.0)
            assert got is not None and got.arbitration_id == 0x31
    finally:
        bus.shutdown()
        peer.shutdown()
    frames = list(can.LogReader(str(path)))
    assert len(frames) == 100
    sent = [f for f in frames if f.arbitration_id == 0x21]
    received = [f for f in frames if f.arbitration_id == 0x31]
    assert [f.data[0] for f in sent] == list(range(50))
    assert [f.data[0] for f in received] == list(range(50))


def test_unwritable_trace_is_a_bus_error(tmp_path: Path) -> None:
    inner = can.Bus(interface="virtual", channel="trace-bad")
    try:
        with pytest.raises(BusError, match="cannot write CAN trace"):
            TracingBus(inner, tmp_path / "trace.unknownsuffix")
    finally:
        inner.shutdown()
