"""socketcand on loopback: python-can's real ``socketcand`` client against SocketcandHub.

Golden elements follow socketcand's protocol text and python-can 4.6's
``can/interfaces/socketcand/socketcand.py`` (client writes ``< send ID LEN b0 b1 >`` with
unpadded lowercase hex bytes, reads ``< frame ID SECS.USECS HEXDATA >``). Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import errno
import json
import select
import socket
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
from drivers.transports import (
    SocketcandHub,
    TransportClosed,
    TransportConfigError,
    TransportError,
)
from drivers.transports.socketcand_codec import format_frame, parse_send, split_elements

REPO = Path(__file__).resolve().parents[1]
RECV_S = 2.0


def _client(hub: SocketcandHub, channel: str = "vcan0") -> can.BusABC:
    host, port = hub.address
    return can.Bus(interface="socketcand", host=host, port=port, channel=channel, tcp_tune=True)


def _std(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _ext(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True)


def _zoo() -> list[can.Message]:
    frames = [_std(0x7FF if k % 2 else 0x000, bytes(range(0xF0, 0xF0 + k))) for k in range(9)]
    frames += [_ext(0x1FFFFFFF if k % 2 else 0x0, bytes(range(k))) for k in range(9)]
    return frames


def _same(a: can.Message | None, b: can.Message) -> bool:
    assert a is not None, "no frame within the timeout"
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and bytes(a.data) == bytes(b.data)
    )


@pytest.fixture
def hub() -> Iterator[SocketcandHub]:
    with SocketcandHub() as h:
        yield h


# ---------------------------------------------------------------- codec (golden bytes)
def test_codec_golden_elements() -> None:
    assert format_frame(0x123, False, 1.5, b"\xab\xcd") == b"< frame 123 1.500000 ABCD >"
    assert format_frame(0x1, True, 1700000000.000001, b"") == (
        b"< frame 00000001 1700000000.000001  >"
    )
    # exactly what python-can's convert_can_message_to_ascii_message writes for these frames
    assert parse_send(b"send 123 3 1 a ff".split()) == (0x123, False, b"\x01\x0a\xff")
    assert parse_send(b"send 1FFFFFFF 0".split()) == (0x1FFFFFFF, True, b"")
    assert parse_send(b"send 051 20".split() + [b"0"] * 32) == (0x51, False, bytes(32))
    for bad in (b"send 12 1 0", b"send 800 0", b"send 123 2 1", b"send 123 1 100",
                b"send 123 9 " + b"0 " * 9, b"send 3FFFFFFF 0", b"send xyz 0"):
        with pytest.raises(FrameError):
            parse_send(bad.split())
    buf = bytearray(b"< hi >< open vcan0 >< raw")
    assert split_elements(buf) == ([b" hi ", b" open vcan0 "], False)
    assert buf == b"< raw"


# ---------------------------------------------------------------- python-can client
def test_client_and_local_bus_exchange_all_kinds(hub: SocketcandHub) -> None:
    local = hub.local_bus()
    client = _client(hub)
    try:
        assert hub.client_count == 1
        for msg in _zoo():
            client.send(msg)
            got = local.recv(RECV_S)
            assert _same(got, msg) and got is not None and not got.is_fd
            local.send(msg)
            assert _same(client.recv(RECV_S), msg)
        assert client.recv(0.0) is None and local.recv(0.0) is None  # nothing echoed back
        assert hub.counters.client_errors == 0
    finally:
        client.shutdown()
        local.shutdown()


def test_two_clients_are_one_bus(hub: SocketcandHub) -> None:
    a, b = _client(hub), _client(hub)
    local = hub.local_bus()
    try:
        a.send(_std(0x21, b"from a"))
        assert _same(b.recv(RECV_S), _std(0x21, b"from a"))
        assert _same(local.recv(RECV_S), _std(0x21, b"from a"))
        b.send(_ext(0x1234567, b"from b"))
        assert _same(a.recv(RECV_S), _ext(0x1234567, b"from b"))
        assert _same(local.recv(RECV_S), _ext(0x1234567, b"from b"))
        local.send(_std(0x31, b"drive"))
        assert _same(a.recv(RECV_S), _std(0x31, b"drive"))
        assert _same(b.recv(RECV_S), _std(0x31, b"drive"))
        assert a.recv(0.05) is None and b.recv(0.0) is None and local.recv(0.0) is None
    finally:
        a.shutdown()
        b.shutdown()
        local.shutdown()


def test_local_participants_see_each_other_and_refuse_unrepresentable(
    hub: SocketcandHub,
) -> None:
    emulator, monitor = hub.local_bus(), hub.local_bus()
    try:
        emulator.send(_std(0x71, b"\x01"))
        assert _same(monitor.recv(RECV_S), _std(0x71, b"\x01"))
        assert emulator.recv(0.0) is None
        with pytest.raises(TransportError):
            emulator.send(can.Message(arbitration_id=1, is_remote_frame=True, dlc=2))
        with pytest.raises(TransportError):
            emulator.send(can.Message(arbitration_id=1, data=bytes(9), check=False))
    finally:
        emulator.shutdown()
        monitor.shutdown()


def test_32_byte_frames_pass_as_an_extension(hub: SocketcandHub) -> None:
    """python-can's client writes/reads any payload length; the hub carries FD lengths."""
    local = hub.local_bus()
    client = _client(hub)
    try:
        fd = can.Message(arbitration_id=0x51, data=bytes(range(32)), is_fd=True,
                         is_extended_id=False)
        client.send(fd)
        got = local.recv(RECV_S)
        assert _same(got, fd) and got is not None and got.is_fd
        local.send(fd)
        back = client.recv(RECV_S)
        assert _same(back, fd) and back is not None and not back.is_fd  # client has no FD flag
    finally:
        client.shutdown()
        local.shutdown()


def test_wrong_channel_is_refused(hub: SocketcandHub) -> None:
    with pytest.raises(can.CanError, match="could not open bus"):
        _client(hub, channel="can7")
    assert hub.client_count == 0


def test_bind_refuses_non_loopback_by_default() -> None:
    for host in ("0.0.0.0", "192.0.2.1"):
        with pytest.raises(TransportConfigError, match="loopback"):
            SocketcandHub(host=host)
    with SocketcandHub(host="localhost") as h:
        assert h.address[0].startswith("127.")


def test_2000_frames_each_way_no_loss(hub: SocketcandHub) -> None:
    count = 2000
    local = hub.local_bus()
    client = _client(hub)
    try:
        for i in range(count):
            client.send(_std(0x21, i.to_bytes(2, "little") + b"\x77" * (i % 7)))
        got = [local.recv(RECV_S) for _ in range(count)]
        assert [int.from_bytes(m.data[:2], "little") for m in got if m] == list(range(count))
        assert all(bytes(m.data[2:]) == b"\x77" * (i % 7) for i, m in enumerate(got) if m)
        for i in range(count):
            local.send(_ext(0x1000 + i % 3, i.to_bytes(4, "little")))
        back = [client.recv(RECV_S) for _ in range(count)]
        assert [int.from_bytes(m.data, "little") for m in back if m] == list(range(count))
        assert [m.arbitration_id for m in back if m] == [0x1000 + i % 3 for i in range(count)]
        assert hub.counters.dropped_slow_client == 0 and hub.counters.dropped_local_overrun == 0
    finally:
        client.shutdown()
        local.shutdown()


def _raw_handshake(hub: SocketcandHub, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(RECV_S)
    sock.connect(hub.address)
    assert sock.recv(64) == b"< hi >"
    sock.sendall(b"< open vcan0 >")
    assert sock.recv(64) == b"< ok >"
    sock.sendall(b"< bogus >")  # unknown command in the handshake: an error reply
    assert sock.recv(64).startswith(b"< error")
    sock.sendall(b"< rawmode >")
    assert sock.recv(64) == b"< ok >"
    return sock


def test_slow_client_is_dropped_from_not_waited_for() -> None:
    with SocketcandHub(client_buffer_bytes=4096, handshake_grace_s=0.0) as hub:
        sock = _raw_handshake(hub, rcvbuf=4096)
        local = hub.local_bus()
        try:
            sock.sendall(b"< echo >")  # ends the grace period; then it stops reading
            for i in range(200_000):
                local.send(_std(0x31, i.to_bytes(4, "little") + bytes(4)))
                if hub.counters.dropped_slow_client:
                    break
            assert hub.counters.dropped_slow_client >= 1  # the sender was never blocked
        finally:
            sock.close()
            local.shutdown()


def test_handshake_reply_is_never_glued_to_traffic() -> None:
    """A client slow to read its ``< ok >`` must still read it alone (python-can compares it).

    Frames are put on the bus after the ``< ok >`` reached the client's socket but before the
    client reads it; without the hub's hold-back they would share that read.
    """
    with SocketcandHub(handshake_grace_s=30.0) as hub:
        local = hub.local_bus()
        sock = socket.create_connection(hub.address, timeout=RECV_S)
        try:
            assert sock.recv(64) == b"< hi >"
            sock.sendall(b"< open vcan0 >")
            assert sock.recv(64) == b"< ok >"
            sock.sendall(b"< rawmode >")
            ready, _, _ = select.select([sock], [], [], RECV_S)
            assert ready
            for i in range(20):  # traffic while the client has not read yet
                local.send(_std(0x31, bytes([i])))
            assert sock.recv(256) == b"< ok >"
            sock.sendall(b"< echo >")  # proves it read the ok: held frames follow in order
            got = bytearray()
            while got.count(b">") < 21:
                chunk = sock.recv(4096)
                assert chunk
                got += chunk
            elements, _ = split_elements(got)
            frames = [e for e in elements if e.startswith(b" frame")]
            assert [e.split()[1] for e in frames] == [b"031"] * 20
            assert [bytes.fromhex(e.split()[3].decode())[0] for e in frames] == list(range(20))
            assert [e for e in elements if not e.startswith(b" frame")] == [b" echo "]
        finally:
            sock.close()
            local.shutdown()


def test_python_can_clients_attach_during_traffic(hub: SocketcandHub) -> None:
    """Frames flowing while clients attach must not be glued to the handshake's ``< ok >``."""
    stop = threading.Event()
    local = hub.local_bus()

    def chatter() -> None:
        i = 0
        while not stop.is_set():
            local.send(_std(0x31, i.to_bytes(4, "little")))
            i += 1
            stop.wait(0.0002)

    talker = threading.Thread(target=chatter)
    talker.start()
    try:
        for _ in range(5):
            client = _client(hub)  # raises on a corrupted handshake
            try:
                first = client.recv(RECV_S)
                assert first is not None and first.arbitration_id == 0x31
            finally:
                client.shutdown()
    finally:
        stop.set()
        talker.join(RECV_S)
        local.shutdown()


def test_close_is_clean_and_idempotent() -> None:
    hub = SocketcandHub()
    local = hub.local_bus()
    client = _client(hub)
    outcome: list[BaseException] = []

    def blocked() -> None:
        try:
            local.recv(30.0)
        except BaseException as err:
            outcome.append(err)

    waiter = threading.Thread(target=blocked)
    waiter.start()
    address = hub.address
    hub.close()
    waiter.join(RECV_S)
    assert not waiter.is_alive() and len(outcome) == 1
    assert isinstance(outcome[0], TransportClosed)
    assert not hub._thread.is_alive()
    with pytest.raises(TransportClosed):
        local.send(_std(0x1, b""))
    with pytest.raises(TransportClosed):
        hub.local_bus()
    hub.close()
    client.shutdown()
    with pytest.raises(ConnectionRefusedError), socket.create_connection(address, timeout=RECV_S):
        pass


# ---------------------------------------------------------------- cross-process
def test_cross_process_echo_over_socketcand() -> None:
    child = subprocess.Popen(
        [sys.executable, "-m", "drivers.transports.responder", "--transport", "socketcand"],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdin is not None
        ready, _, _ = select.select([child.stdout.fileno()], [], [], 15.0)
        assert ready, "child printed nothing in time"
        info = json.loads(child.stdout.readline())
        assert info["host"] == "127.0.0.1"
        client = can.Bus(interface="socketcand", host=info["host"], port=info["port"],
                         channel=info["channel"], tcp_tune=True)
        try:
            for i, msg in enumerate([*_zoo(), *(_std(0x21, j.to_bytes(4, "little"))
                                               for j in range(200))]):
                client.send(msg)
                assert _same(client.recv(RECV_S), msg), i
        finally:
            client.shutdown()
        child.stdin.close()
        assert child.wait(timeout=10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)


def test_a_client_leaving_does_not_disturb_the_others(hub: SocketcandHub) -> None:
    leaver, stayer = _client(hub), _client(hub)
    local = hub.local_bus()
    try:
        leaver.shutdown()  # abrupt close: the hub notices on its next write or read
        for i in range(20):
            local.send(_std(0x31, bytes([i])))
        got = [stayer.recv(RECV_S) for _ in range(20)]
        assert [m.data[0] for m in got if m] == list(range(20))
        stayer.send(_std(0x21, b"ok"))
        assert _same(local.recv(RECV_S), _std(0x21, b"ok"))
    finally:
        stayer.shutdown()
        local.shutdown()


def test_protocol_setpoint_fd_n14_crosses_the_hub(hub: SocketcandHub) -> None:
    """n = 14 over python-can's socketcand client: 32 bytes arrive, the codec accepts them."""
    from drivers.protocol import Setpoint, decode, encode

    torques = tuple(range(-7000, 7000, 1000))
    local = hub.local_bus()
    client = _client(hub)
    try:
        client.send(encode(Setpoint(seq=7, torques_mnm=torques), 1))
        got = local.recv(RECV_S)
        assert got is not None
        assert decode(got) == (1, Setpoint(seq=7, torques_mnm=torques))
    finally:
        client.shutdown()
        local.shutdown()


def test_local_acceptance_filter_refuses_before_building_the_frame(hub: SocketcandHub) -> None:
    drive = hub.local_bus()
    drive.set_filters([{"can_id": 0x001, "can_mask": 0x00F, "extended": False}])
    other = hub.local_bus()
    try:
        other.send(_std(0x122, b"\x01"))
        other.send(_ext(0x021, b"\x02"))
        other.send(_std(0x021, b"\x03"))
        got = drive.recv(RECV_S)
        assert got is not None and got.arbitration_id == 0x021 and bytes(got.data) == b"\x03"
        assert drive.recv(0.0) is None
        assert hub.counters.filtered_local == 2
    finally:
        drive.shutdown()
        other.shutdown()


# ---------------------------------------------------------------- hardening (issue 9, item 4)
def _wait(condition: Callable[[], bool], what: str, timeout_s: float = RECV_S) -> None:
    """Bounded wait for a condition the hub's thread makes true."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        select.select([], [], [], 0.001)


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _poke(hub: SocketcandHub) -> None:
    """Wake the selector thread so it looks at the (fake) clock again."""
    hub._wake_w.send(b"t")


def test_accept_pauses_while_descriptors_are_exhausted() -> None:
    """EMFILE on accept: the waiting connection keeps the listener readable. The hub stops
    watching it for accept_pause_s instead of spinning, then accepts once descriptors free."""
    with SocketcandHub(accept_pause_s=0.02) as hub:
        calls = [0]
        real_accept = hub._accept_fn

        def exhausted() -> tuple[socket.socket, Any]:
            calls[0] += 1
            raise OSError(errno.EMFILE, "Too many open files")

        hub._accept_fn = exhausted
        sock = socket.create_connection(hub.address, timeout=RECV_S)
        try:
            _wait(lambda: hub.counters.accept_paused >= 5, "five accept pauses")
            assert calls[0] <= hub.counters.accept_paused + 1  # one attempt per pause: no spin
            hub._accept_fn = real_accept
            assert sock.recv(64) == b"< hi >"  # served once descriptors are back
        finally:
            sock.close()


def test_a_client_that_asks_and_never_reads_is_dropped() -> None:
    """``< x >`` over and over before the handshake, never reading: each gets an error reply;
    once the unread replies pass client_buffer_bytes the client is dropped (it took the
    emulator from 116 to 240 MB at 100 % CPU before)."""
    with SocketcandHub(client_buffer_bytes=4096) as hub:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.settimeout(RECV_S)
        sock.connect(hub.address)
        try:
            with contextlib.suppress(OSError):  # the hub hangs up while we still send
                for _ in range(2000):
                    sock.sendall(b"< x >" * 100)
                    if hub.counters.dropped_flooding:
                        break
            _wait(lambda: hub.counters.dropped_flooding == 1, "the flooding client dropped")
            _wait(lambda: not hub._all_clients, "the client gone")
        finally:
            sock.close()


def test_handshake_and_idle_timeouts_on_an_injected_clock() -> None:
    clock = _Clock()
    with SocketcandHub(handshake_timeout_s=5.0, idle_timeout_s=60.0, clock=clock,
                       handshake_grace_s=0.0) as hub:
        silent = socket.create_connection(hub.address, timeout=RECV_S)
        raw = _raw_handshake(hub)
        local = hub.local_bus()
        try:
            assert silent.recv(64) == b"< hi >"
            clock.t += 5.5  # the silent one never opened a bus; the raw one is in raw mode
            _poke(hub)
            _wait(lambda: hub.counters.dropped_handshake_timeout == 1, "handshake timeout")
            assert silent.recv(64) == b""  # closed by the hub
            clock.t += 40.0
            local.send(_std(0x31, b"\x01"))  # traffic to it: not idle
            assert b"frame" in raw.recv(256)
            clock.t += 40.0
            _poke(hub)
            assert hub.client_count == 1 and hub.counters.dropped_idle == 0
            clock.t += 30.0  # 70 s since anything moved
            _poke(hub)
            _wait(lambda: hub.counters.dropped_idle == 1, "idle timeout")
            _wait(lambda: hub.client_count == 0, "the idle client detached")
        finally:
            silent.close()
            raw.close()
            local.shutdown()


def test_one_flooding_client_gets_its_turn_and_a_cpu_budget() -> None:
    """A client pouring ``< echo >`` is handled elements_per_round at a time, in turn with
    the others, and the hub's thread keeps within its CPU budget: a frame from another
    client still crosses the bus."""
    with SocketcandHub(elements_per_round=16, cpu_budget=0.05) as hub:
        flood = _raw_handshake(hub)
        other = _client(hub)
        local = hub.local_bus()
        try:
            assert hub.wait_clients(2, RECV_S)
            flood.sendall(b"< echo >" * 20000)
            other.send(_std(0x21, b"\x05"))
            got = local.recv(RECV_S)
            assert got is not None and got.arbitration_id == 0x21
            _wait(lambda: hub.counters.cpu_budget_pauses >= 1, "a CPU budget pause")
        finally:
            flood.close()
            other.shutdown()
            local.shutdown()


def test_a_client_over_the_cpu_budget_is_throttled_not_the_bus() -> None:
    """Over the CPU budget the hub stops reading the client that used the window (here one
    pouring 20,000 frames of node 2), not the whole bus: another client's frame (the host's
    setpoint) crosses at once. With a budget of 0.005 % a pause of the hub's thread would
    last several seconds; the frame must come within RECV_S (2 s) of its send, ahead of the
    rest of the flood."""
    with SocketcandHub(elements_per_round=16) as hub:
        flood = _raw_handshake(hub)
        other = _client(hub)
        local = hub.local_bus()
        try:
            assert hub.wait_clients(2, RECV_S)
            hub._cpu_budget = 0.00005  # after the handshakes, which it would throttle too
            flood.sendall(b"< send 022 2 01 02 >" * 20000)
            _wait(lambda: hub.counters.cpu_budget_pauses >= 1, "a CPU budget pause")
            other.send(_std(0x21, b"\x05"))
            deadline = time.monotonic() + RECV_S
            flooded = 0
            while True:
                got = local.recv(max(0.0, deadline - time.monotonic()))
                assert got is not None, "the other client's frame did not cross in time"
                if got.arbitration_id == 0x21:
                    break
                flooded += 1
            assert flooded < 20000  # it overtook the throttled flood
        finally:
            flood.close()
            other.shutdown()
            local.shutdown()


_EMFILE_CHILD = r"""
import json, os, resource, socket, time
from drivers.transports.socketcand_hub import SocketcandHub
hub = SocketcandHub(accept_pause_s=0.05)
top = max(int(fd) for fd in os.listdir("/proc/self/fd"))
hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
resource.setrlimit(resource.RLIMIT_NOFILE, (top + 16, hard))
held = []
try:
    while True:  # take every descriptor left
        held.append(os.open(os.devnull, os.O_RDONLY))
except OSError:
    pass
os.close(held.pop())  # one for the client's socket
client = socket.create_connection(hub.address, timeout=2.0)  # the hub cannot accept it
deadline = time.monotonic() + 2.0
while hub.counters.accept_paused == 0 and time.monotonic() < deadline:
    time.sleep(0.001)
t0 = time.process_time()
time.sleep(0.5)  # the measuring window: a spinning accept loop burns its CPU share in it
used = time.process_time() - t0
print(json.dumps({"cpu_s": used, "paused": hub.counters.accept_paused}), flush=True)
os._exit(0)  # no descriptor is left for the interpreter's own teardown
"""


def test_exhausted_descriptors_do_not_spin_the_hub() -> None:
    """With RLIMIT_NOFILE lowered so the hub cannot accept (EMFILE), it uses no CPU to speak
    of (it spun at 100 % and the running drive faulted WATCHDOG)."""
    out = subprocess.run([sys.executable, "-c", _EMFILE_CHILD], capture_output=True, text=True,
                         timeout=60, cwd=REPO, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["paused"] >= 1
    # 0.5 s of a spinning thread is 0.5 s of CPU on a quiet core, ~0.07 s on this loaded VM
    # (load average 12 on 2 cores); pausing costs ~0.002 s
    assert result["cpu_s"] < 0.02, result
