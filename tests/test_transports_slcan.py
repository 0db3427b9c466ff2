"""slcan over a pseudo-terminal: python-can's real ``slcan`` client against SlcanPtyEndpoint.

Golden lines follow the Lawicel CAN232 command table and python-can 4.6's
``can/interfaces/slcan.py`` (which also speaks the CANable 2.0 ``d/D/b/B`` CAN FD letters).
Every wait is bounded by a recv timeout; nothing sleeps.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.errors import FrameError
from drivers.transports import SlcanPtyEndpoint, TransportClosed, TransportTimeout
from drivers.transports.slcan_codec import decode_frame, encode_frame

REPO = Path(__file__).resolve().parents[1]
RECV_S = 2.0  # bound for every single wait; a passing run never waits this long


def _std(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _ext(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True)


def _same_frame(a: can.Message | None, b: can.Message) -> bool:
    assert a is not None, "no frame within the timeout"
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.is_fd == b.is_fd
        and a.dlc == b.dlc
        and (b.is_remote_frame or bytes(a.data) == bytes(b.data))
    )


def _frame_zoo() -> list[can.Message]:
    """Standard and extended ids at their limits, every DLC 0..8, remote frames."""
    frames = [_std(0x7FF if k % 2 else 0x000, bytes(range(0xA0, 0xA0 + k))) for k in range(9)]
    frames += [_ext(0x1FFFFFFF if k % 2 else 0x0, bytes(range(k))) for k in range(9)]
    frames += [
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=3, is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, is_remote_frame=True, dlc=8, is_extended_id=True),
        can.Message(arbitration_id=0x124, is_remote_frame=True, dlc=0, is_extended_id=False),
    ]
    return frames


@pytest.fixture
def endpoint() -> Iterator[SlcanPtyEndpoint]:
    ep = SlcanPtyEndpoint(bitrate=1_000_000)
    try:
        yield ep
    finally:
        ep.shutdown()


def _open_host(ep: SlcanPtyEndpoint, **kwargs: Any) -> can.BusABC:
    """python-can's slcan client on the endpoint, once the endpoint has seen its ``O``."""
    kwargs.setdefault("bitrate", 1_000_000)
    host = can.Bus(interface="slcan", channel=ep.channel, sleep_after_open=0, **kwargs)
    # pty input reaches the master through the kernel's flip buffer a little later
    assert ep.wait_open(RECV_S)
    return host


def _service_until(ep: SlcanPtyEndpoint, done: Callable[[], bool]) -> None:
    """Let the endpoint answer host input until ``done()`` (bounded by RECV_S)."""
    deadline = time.monotonic() + RECV_S
    while not done() and time.monotonic() < deadline:
        assert ep.recv(0.01) is None
    assert done()


@pytest.fixture
def host(endpoint: SlcanPtyEndpoint) -> Iterator[can.BusABC]:
    bus = _open_host(endpoint)
    try:
        yield bus
    finally:
        bus.shutdown()


# ---------------------------------------------------------------- codec (golden bytes)
@pytest.mark.parametrize(
    ("msg", "line"),
    [
        (_std(0x123, b"\xab\xcd"), b"t1232ABCD\r"),
        (_std(0x7FF, b""), b"t7FF0\r"),
        (_ext(0x1FFFFFFF, bytes(range(8))), b"T1FFFFFFF80001020304050607\r"),
        (can.Message(arbitration_id=0x10, is_remote_frame=True, dlc=5, is_extended_id=False),
         b"r0105\r"),
        (can.Message(arbitration_id=0x10, is_remote_frame=True, dlc=2, is_extended_id=True),
         b"R000000102\r"),
        (can.Message(arbitration_id=0x51, is_fd=True, data=bytes(12), is_extended_id=False),
         b"d0519" + b"00" * 12 + b"\r"),
        (can.Message(arbitration_id=0x51, is_fd=True, bitrate_switch=True, data=b"\x01" * 32,
                     is_extended_id=True), b"B00000051D" + b"01" * 32 + b"\r"),
    ],
)
def test_codec_golden_lines(msg: can.Message, line: bytes) -> None:
    assert encode_frame(msg) == line
    assert _same_frame(decode_frame(line[:-1]), msg)


def test_codec_timestamp_suffix_and_rejections() -> None:
    # Z1 timestamp: 4 hex digits of milliseconds modulo 60000 after the data
    assert encode_frame(_std(0x1, b"\x02"), timestamp_ms=60001) == b"t001102" + b"0001\r"
    for bad in (b"t12", b"t1239", b"t1232AB", b"t1232ABCDEF", b"t8000", b"tXYZ0",
                b"T2000000000", b"r1239", b"d0511", b"q1230"):
        with pytest.raises(FrameError):
            decode_frame(bad)
    with pytest.raises(FrameError):
        encode_frame(_std(0x800, b""))
    with pytest.raises(FrameError):
        encode_frame(can.Message(arbitration_id=1, is_fd=True, data=bytes(9)))


# ---------------------------------------------------------------- python-can slcan client
def test_host_to_endpoint_all_kinds(endpoint: SlcanPtyEndpoint, host: can.BusABC) -> None:
    for msg in _frame_zoo():
        host.send(msg)
        assert _same_frame(endpoint.recv(RECV_S), msg)
    assert endpoint.counters.rx_frames == len(_frame_zoo())
    assert endpoint.counters.rx_errors == 0
    assert endpoint.host_bitrate == 1_000_000 and endpoint.is_open


def test_endpoint_to_host_all_kinds(endpoint: SlcanPtyEndpoint, host: can.BusABC) -> None:
    for msg in _frame_zoo():
        endpoint.send(msg)
        got = host.recv(RECV_S)
        assert _same_frame(got, msg)
    assert endpoint.counters.tx_frames == len(_frame_zoo())


def test_can_fd_both_ways(endpoint: SlcanPtyEndpoint, host: can.BusABC) -> None:
    """python-can 4.6.1's slcan speaks CANable-2.0 FD: a 32-byte SetpointFD-sized frame passes."""
    for brs, ext in ((False, False), (True, False), (False, True)):
        fd = can.Message(arbitration_id=0x051, is_fd=True, bitrate_switch=brs,
                         data=bytes(range(32)), is_extended_id=ext)
        host.send(fd)
        got = endpoint.recv(RECV_S)
        assert _same_frame(got, fd) and got is not None and got.bitrate_switch == brs
        endpoint.send(fd)
        back = host.recv(RECV_S)
        assert _same_frame(back, fd) and back is not None and back.bitrate_switch == brs


def test_closed_channel_passes_nothing(endpoint: SlcanPtyEndpoint) -> None:
    endpoint.send(_std(0x031, b"stale"))  # nobody has opened the adapter yet: dropped
    assert endpoint.counters.tx_dropped_closed == 1
    host = _open_host(endpoint)
    try:
        endpoint.send(_std(0x031, b"fresh"))
        assert _same_frame(host.recv(RECV_S), _std(0x031, b"fresh"))
    finally:
        host.shutdown()
    # python-can sent "C" on shutdown: later frames are dropped again
    _service_until(endpoint, lambda: not endpoint.is_open)
    endpoint.send(_std(0x031, b"late"))
    assert not endpoint.is_open and endpoint.counters.tx_dropped_closed == 2


def test_version_status_and_commands(endpoint: SlcanPtyEndpoint, host: can.BusABC) -> None:
    stop = threading.Event()

    def service() -> None:  # the emulator side answers commands while it receives
        while not stop.is_set():
            endpoint.recv(0.02)

    worker = threading.Thread(target=service, daemon=True)
    worker.start()
    try:
        assert host.get_version(RECV_S) == (10, 13)  # type: ignore[attr-defined]
        assert host.get_serial_number(RECV_S) == "HIL1"  # type: ignore[attr-defined]
    finally:
        stop.set()
        worker.join(RECV_S)
    # unknown command -> BELL, counted; python-can opening produced no errors
    assert endpoint.counters.rx_errors == 0
    fd = os.open(endpoint.channel, os.O_WRONLY | os.O_NOCTTY)
    try:
        os.write(fd, b"Q\r")
    finally:
        os.close(fd)
    _service_until(endpoint, lambda: endpoint.counters.rx_errors == 1)


def test_bitrate_mismatch_blocks_frames(endpoint: SlcanPtyEndpoint) -> None:
    host = _open_host(endpoint, bitrate=500_000)
    try:
        host.send(_std(0x21, b"\x01"))
        _service_until(endpoint, lambda: endpoint.counters.bitrate_drops == 1)
        assert endpoint.host_bitrate == 500_000
        endpoint.send(_std(0x31, b"\x02"))
        assert endpoint.counters.bitrate_drops == 2
        assert endpoint.counters.rx_frames == 0 and endpoint.counters.tx_frames == 0
    finally:
        host.shutdown()


def test_2000_frames_each_way_no_loss(endpoint: SlcanPtyEndpoint, host: can.BusABC) -> None:
    count = 2000
    received: list[can.Message] = []

    def drain() -> None:
        while len(received) < count:
            msg = endpoint.recv(RECV_S)
            if msg is None:
                return
            received.append(msg)

    reader = threading.Thread(target=drain)
    reader.start()
    for i in range(count):
        host.send(_std(0x21, i.to_bytes(2, "little") + b"\x55" * (i % 7)))
    reader.join(30)
    assert [int.from_bytes(m.data[:2], "little") for m in received] == list(range(count))
    assert all(bytes(m.data[2:]) == b"\x55" * (i % 7) for i, m in enumerate(received))

    def flood() -> None:
        for i in range(count):
            endpoint.send(_ext(0x1000 + (i % 5), i.to_bytes(4, "little")), timeout=RECV_S)

    writer = threading.Thread(target=flood)
    writer.start()
    got = [host.recv(RECV_S) for _ in range(count)]
    writer.join(30)
    assert all(m is not None for m in got)
    assert [int.from_bytes(m.data, "little") for m in got if m] == list(range(count))
    assert [m.arbitration_id for m in got if m] == [0x1000 + (i % 5) for i in range(count)]
    assert endpoint.counters.tx_timeouts == 0 and endpoint.counters.rx_overruns == 0


def test_full_pty_times_out_without_cutting_a_frame(endpoint: SlcanPtyEndpoint) -> None:
    host = _open_host(endpoint)
    try:
        endpoint.send(_std(0x1, b""))
        sent = 1
        with pytest.raises(TransportTimeout):
            for i in range(100_000):  # the pty holds a few kB: this ends long before
                endpoint.send(_std(0x2, (i % 65536).to_bytes(2, "little") + b"\xee" * 6),
                              timeout=0.0)
                sent += 1
        assert endpoint.counters.tx_timeouts == 1
        got: list[can.Message | None] = []
        reader = threading.Thread(target=lambda: got.extend(host.recv(RECV_S) for _ in range(sent)))
        reader.start()
        deadline = time.monotonic() + 20.0
        while reader.is_alive() and time.monotonic() < deadline:
            # the emulator keeps servicing: its recv writes the tail of a frame cut by the
            # full pty as soon as there is room
            endpoint.recv(0.01)
        reader.join(RECV_S)
        assert len(got) == sent
        assert all(m is not None for m in got)
        assert [m.arbitration_id for m in got if m][1:] == [0x2] * (sent - 1)
        assert [int.from_bytes(m.data[:2], "little") for m in got[1:] if m] == list(range(sent - 1))
        assert host.recv(0.05) is None  # the refused frame never appears
    finally:
        host.shutdown()


def test_shutdown_wakes_blocked_receiver_and_is_idempotent() -> None:
    ep = SlcanPtyEndpoint()
    outcome: list[BaseException] = []

    def blocked() -> None:
        try:
            ep.recv(30.0)
        except BaseException as err:
            outcome.append(err)

    worker = threading.Thread(target=blocked)
    worker.start()
    deadline = time.monotonic() + RECV_S
    while not ep._rx_lock.locked() and time.monotonic() < deadline:
        pass  # until the receiver is inside its poll (bounded); either way the test holds
    ep.shutdown()
    worker.join(RECV_S)
    assert not worker.is_alive()
    assert len(outcome) == 1 and isinstance(outcome[0], TransportClosed)
    assert isinstance(outcome[0], can.CanError) and isinstance(outcome[0], OSError)
    ep.shutdown()
    with pytest.raises(TransportClosed):
        ep.send(_std(0x1, b""))


def test_shutdown_drains_unread_output_before_closing() -> None:
    """Closing a pty discards unread data: shutdown first waits until the host read it all."""
    ep = SlcanPtyEndpoint(drain_timeout_s=30.0)
    host = _open_host(ep)
    frames = [_std(0x031, i.to_bytes(2, "little") + b"\x5a" * 6) for i in range(300)]
    closer = threading.Thread(target=ep.shutdown)
    try:
        for msg in frames:
            ep.send(msg)
        # the host has not read anything yet (bytes reach the slave's queue through the
        # kernel's flip buffer, later under load: a bounded wait for the first of them)
        deadline = time.monotonic() + RECV_S
        while ep.unread_bytes == 0 and time.monotonic() < deadline:
            select.select([], [], [], 0.001)
        assert ep.unread_bytes > 0
        closer.start()  # shutdown now blocks in drain() until the host has read it all
        got = [host.recv(RECV_S) for _ in frames]
        assert all(_same_frame(a, b) for a, b in zip(got, frames, strict=True))
        closer.join(RECV_S)
        assert not closer.is_alive()
        assert ep.counters.shutdown_unread_bytes == 0
    finally:
        ep.shutdown()
        with contextlib.suppress(can.CanError, OSError):  # its "C" meets a closed pty
            host.shutdown()


def test_shutdown_drain_is_bounded_and_counts_what_is_lost() -> None:
    """A host that never reads delays shutdown by at most ``drain_timeout_s``; loss counted."""
    ep = SlcanPtyEndpoint(drain_timeout_s=0.05)
    host = _open_host(ep)
    msg = _std(0x041, b"\x01" * 8)
    try:
        for _ in range(10):
            ep.send(msg)
        t0 = time.monotonic()
        ep.shutdown()
        assert time.monotonic() - t0 < RECV_S
        line = len(encode_frame(msg))
        # the 10 frames, plus at most the adapter's replies to the host's open commands
        assert 10 * line <= ep.counters.shutdown_unread_bytes <= 10 * line + 16
    finally:
        with contextlib.suppress(can.CanError, OSError):
            host.shutdown()


def test_shutdown_does_not_wait_for_a_host_that_closed_the_channel() -> None:
    """After the host's ``C`` nothing more will be read: no drain wait, nothing counted."""
    ep = SlcanPtyEndpoint(drain_timeout_s=30.0)
    host = _open_host(ep)
    try:
        ep.send(_std(0x041, b"\x02" * 8))
        host.shutdown()  # python-can sends "C" and closes the serial port unread
        t0 = time.monotonic()
        ep.shutdown()
        assert time.monotonic() - t0 < RECV_S and not ep.is_open
        assert ep.counters.shutdown_unread_bytes == 0
    finally:
        ep.shutdown()


# ---------------------------------------------------------------- cross-process
def _read_line(stream: object, timeout_s: float) -> str:
    fd = stream.fileno()  # type: ignore[attr-defined]
    ready, _, _ = select.select([fd], [], [], timeout_s)
    assert ready, "child printed nothing in time"
    return stream.readline()  # type: ignore[attr-defined]


def test_cross_process_echo_over_pty() -> None:
    child = subprocess.Popen(
        [sys.executable, "-m", "drivers.transports.responder", "--transport", "slcan"],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        info = json.loads(_read_line(child.stdout, 15.0))
        assert info["transport"] == "slcan"
        host = can.Bus(interface="slcan", channel=info["channel"], sleep_after_open=0,
                       bitrate=1_000_000)
        try:
            frames = [*_frame_zoo(), *(_std(0x21, i.to_bytes(4, "little")) for i in range(200))]
            for msg in frames:
                host.send(msg)
                assert _same_frame(host.recv(RECV_S), msg)
        finally:
            host.shutdown()
        assert child.stdin is not None
        child.stdin.close()  # end of file: the child shuts its endpoint down and exits
        assert child.wait(timeout=10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)


def test_stable_symlink_to_the_pty(tmp_path: Path) -> None:
    link = tmp_path / "hil-slcan"
    link.symlink_to("/nonexistent")  # a stale link from an earlier run is replaced
    ep = SlcanPtyEndpoint(link=link)
    try:
        assert os.readlink(link) == ep.channel
        host = can.Bus(interface="slcan", channel=str(link), sleep_after_open=0)
        try:
            assert ep.wait_open(RECV_S)
            host.send(_std(0x21, b"\x01"))
            assert _same_frame(ep.recv(RECV_S), _std(0x21, b"\x01"))
        finally:
            host.shutdown()
    finally:
        ep.shutdown()
    assert not link.exists() and not link.is_symlink()


def test_protocol_setpoint_fd_n14_crosses_the_pty(
    endpoint: SlcanPtyEndpoint, host: can.BusABC
) -> None:
    """n = 14: the drive protocol's 32-byte SetpointFD passes slcan intact (decode, CRC)."""
    from drivers.protocol import Setpoint, decode, encode

    torques = tuple(range(-7000, 7000, 1000))  # 14 values, mN·m
    frame = encode(Setpoint(seq=42, torques_mnm=torques), 1)
    assert frame.is_fd and len(frame.data) == 32
    host.send(frame)
    got = endpoint.recv(RECV_S)
    assert got is not None and got.is_fd
    node, msg = decode(got)
    assert node == 1 and msg == Setpoint(seq=42, torques_mnm=torques)


def test_sub_millisecond_waits_are_not_rounded_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 0.3 ms recv timeout must wait 0.3 ms, not a whole millisecond: the emulator waits that
    way for its next period boundary, and poll()'s millisecond timeouts made every boundary up
    to 1 ms late (Feedback lateness spread uniformly over 0-1 ms)."""
    waits: list[float | None] = []
    real_select = select.select

    def recording_select(r: Any, w: Any, x: Any, timeout: float | None = None) -> Any:
        waits.append(timeout)
        return real_select(r, w, x, timeout)

    ep = SlcanPtyEndpoint()
    try:
        monkeypatch.setattr(select, "select", recording_select)
        assert ep.recv(timeout=0.0003) is None
    finally:
        monkeypatch.undo()
        ep.shutdown()
    assert waits, "recv did not wait in select"
    assert all(w is not None and 0.0 < w <= 0.0003 for w in waits), waits


def test_acceptance_filter_refuses_before_decoding(endpoint: SlcanPtyEndpoint,
                                                   host: can.BusABC) -> None:
    """A single standard filter (what the emulator sets for its node) is the adapter's
    acceptance filter: refused frames are acknowledged, counted, never queued."""
    endpoint.set_filters([{"can_id": 0x001, "can_mask": 0x00F, "extended": False}])
    host.send(_std(0x122, b"\x01"))  # another node
    host.send(_ext(0x021, b"\x02"))  # extended: not a protocol id
    host.send(_std(0x021, b"\x03"))  # ours
    got = endpoint.recv(RECV_S)
    assert got is not None and got.arbitration_id == 0x021 and bytes(got.data) == b"\x03"
    assert endpoint.recv(0.05) is None
    assert endpoint.counters.rx_filtered == 2
