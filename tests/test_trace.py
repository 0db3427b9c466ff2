"""CAN trace recording: every frame sent and received lands in a file python-can can read back."""

from __future__ import annotations

import threading
from pathlib import Path

import can
import pytest

from drivers.errors import BusConfigError, BusError
from drivers.trace import TracingBus, check_trace_path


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


# ------------------------------------------------------------- bounded memory (issue 9)
class _GatedWriter(can.Listener):
    """A writer that stalls on its first frame until the test opens the gate."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.entered = threading.Event()
        self.gate = threading.Event()
        self.frames: list[can.Message] = []
        self.stopped = False
        self.fail_at = fail_at

    def on_message_received(self, msg: can.Message) -> None:
        self.entered.set()
        assert self.gate.wait(timeout=30.0), "the test never opened the gate"
        if self.fail_at is not None and len(self.frames) == self.fail_at:
            raise OSError(28, "No space left on device")
        self.frames.append(msg)

    def stop(self) -> None:
        self.stopped = True


def _frame(k: int) -> can.Message:
    return can.Message(arbitration_id=0x21, data=k.to_bytes(2, "big"), is_extended_id=False)


def test_a_stalled_writer_bounds_the_queue_and_counts_the_dropped_frames(tmp_path: Path) -> None:
    """The writer stalls on frame 0: 10 more fit in the queue, the next 14 are dropped (not
    waited for, not queued), and after the stall exactly the kept frames are written."""
    writer = _GatedWriter()
    bus = TracingBus(can.Bus(interface="virtual", channel="trace-stall"), tmp_path / "t.log",
                     max_queued=10, writer=writer)
    try:
        bus.send(_frame(0))
        assert writer.entered.wait(timeout=10.0)  # the writer holds frame 0 and is stalled
        for k in range(1, 25):
            bus.send(_frame(k))  # returns at once: the servo never waits for the trace
        assert bus.frames_dropped == 14
        assert bus.frames_written == 0
    finally:
        writer.gate.set()
        bus.shutdown()
    assert [int.from_bytes(f.data, "big") for f in writer.frames] == list(range(11))
    assert writer.stopped
    assert bus.report() == {"trace_files": [str(tmp_path / "t.log")],
                            "trace_frames_written": 11, "trace_frames_dropped": 14}


def test_a_lockstep_trace_waits_for_its_writer_and_loses_nothing(tmp_path: Path) -> None:
    """``wait_when_full`` (a bus without a deadline, such as a lockstep drive, which runs
    faster than the writer): the sender waits at the bound instead of dropping, and every
    frame is written once, in order."""
    import threading

    writer = _GatedWriter()
    bus = TracingBus(can.Bus(interface="virtual", channel="trace-wait"), tmp_path / "t.log",
                     max_queued=10, writer=writer, wait_when_full=True)
    sender = threading.Thread(target=lambda: [bus.send(_frame(k)) for k in range(25)])
    try:
        sender.start()
        assert writer.entered.wait(timeout=10.0)  # the writer holds frame 0 and is stalled
        sender.join(timeout=0.2)
        assert sender.is_alive() and bus.frames_dropped == 0  # waiting at the bound
    finally:
        writer.gate.set()
        sender.join(timeout=30.0)
        bus.shutdown()
    assert not sender.is_alive()
    assert [int.from_bytes(f.data, "big") for f in writer.frames] == list(range(25))
    assert bus.frames_dropped == 0 and bus.frames_written == 25


def test_a_write_error_stops_the_trace_not_the_run_and_is_reported(tmp_path: Path) -> None:
    writer = _GatedWriter(fail_at=4)
    writer.gate.set()
    bus = TracingBus(can.Bus(interface="virtual", channel="trace-full"), tmp_path / "t.log",
                     writer=writer)
    try:
        for k in range(20):
            bus.send(_frame(k))  # never raises into the caller
    finally:
        bus.shutdown()
    assert len(writer.frames) == 4 and writer.stopped  # closed at the error: readable
    report = bus.report()
    assert report["trace_frames_written"] == 4 and report["trace_frames_dropped"] == 16
    assert "No space left on device" in report["trace_error"]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_rotation_writes_parts_each_readable_with_every_frame_in_order(
    tmp_path: Path, suffix: str
) -> None:
    """python-can's SizedRotatingLogger at 20 kB: FILE, FILE.001, ... each a complete trace
    that can.LogReader reads alone; together, every frame once, in order."""
    path = tmp_path / f"trace{suffix}"
    max_bytes = 20_000
    sent = 4000
    bus = TracingBus(can.Bus(interface="virtual", channel=f"trace-rot{suffix}"), path,
                     max_bytes=max_bytes)
    try:
        for k in range(sent):
            bus.send(_frame(k))
    finally:
        bus.shutdown()
    files = bus.files
    assert files[0] == path
    assert [f.name for f in files[1:3]] == [f"trace.001{suffix}", f"trace.002{suffix}"]
    assert len(files) >= 4
    assert sorted(tmp_path.iterdir()) == sorted(files)  # nothing else (no time-stamped names)
    seen: list[int] = []
    for f in files:
        part = [int.from_bytes(m.data, "big") for m in can.LogReader(str(f))]
        assert part, f  # every part holds frames and reads on its own
        seen += part
        # a part ends at the first frame past the size (BLF: its uncompressed buffer counts)
        assert f.stat().st_size <= max_bytes + 256, f
    assert seen == list(range(sent))
    assert bus.report()["trace_frames_written"] == sent
    assert bus.frames_dropped == 0


def test_rotation_of_a_format_python_can_cannot_rotate_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BusConfigError, match=r"cannot rotate '\.mf4'"):
        check_trace_path(tmp_path / "t.mf4", max_bytes=1_000_000)
    with pytest.raises(BusConfigError, match="must be > 0"):
        check_trace_path(tmp_path / "t.blf", max_bytes=0)
