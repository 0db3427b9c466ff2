"""A socketcand-compatible TCP server that makes its clients one CAN bus.

python-can's ``socketcand`` interface (and so ``python -m can.logger -i socketcand``,
``python -m can.viewer``) connects to it unchanged::

    can.Bus(interface="socketcand", host=host, port=port, channel="vcan0", tcp_tune=True)

Every frame one participant sends reaches every other participant (not the sender), like a
bus: TCP clients and in-process participants from :meth:`SocketcandHub.local_bus`, which the
drive emulator uses as its :class:`can.BusABC`.

One selector thread accepts clients, runs their handshakes and reads their frames. Frames
from an in-process participant are written to the client sockets directly from the sending
thread (no hand-off), so a local ``send`` costs one non-blocking ``send()`` per client. A
client that does not keep up gets its frames buffered up to a bound, then dropped and
counted: a slow listener never stalls the bus.

Hardening (any local process can connect): while file descriptors are exhausted (EMFILE,
ENFILE) the hub stops accepting for ``accept_pause_s`` instead of spinning on a listener that
stays readable; a client that has not finished its handshake within ``handshake_timeout_s``,
or on which nothing has moved either way for ``idle_timeout_s``, is dropped; a client whose
queued replies (``< x >`` sent repeatedly and never read) pass ``client_buffer_bytes`` is
dropped; each client's input is handled at most ``elements_per_round`` elements per round, in
turn; and the selector thread keeps within ``cpu_budget`` of a core over 50 ms windows: when over,
the client whose elements used most of the window is not read for the rest of it (its
input waits in the kernel, then TCP pushes back), while the others go on being served, so a
flooding participant costs the host's setpoints nothing. With ``thread_priority`` it runs
under SCHED_FIFO at that priority: the emulator gives it one below its own loop, so the
drive's periodic work comes first.

Handshake detail: python-can's client checks each handshake reply with one ``recv`` and an
exact comparison, so ``< ok >`` must arrive alone. After a client enters raw mode the hub
therefore holds frames for it for ``handshake_grace_s`` (or until the client sends its first
element, which proves it read the ``< ok >``), then flushes them in order.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import ipaddress
import logging
import os
import queue
import select
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from drivers.errors import FrameError
from drivers.transports.errors import TransportClosed, TransportConfigError, TransportError
from drivers.transports.socketcand_codec import (
    FD_LENGTHS,
    format_frame,
    parse_send,
    split_elements,
)

__all__ = ["HubBus", "HubCounters", "SocketcandHub"]

_LOG = logging.getLogger(__name__)
_HI = b"< hi >"
_OK = b"< ok >"
_RECV_CHUNK = 65536
_FD_EXHAUSTED = frozenset((errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM))
_CPU_WINDOW_S = 0.05
_MAX_SNDBUF = 256 * 1024
_STATE_GREETED, _STATE_OPEN, _STATE_RAW = 0, 1, 2


@dataclass
class HubCounters:
    """Live counters of one :class:`SocketcandHub` (monotonic, never reset)."""

    #: TCP connections accepted
    clients_accepted: int = 0
    #: frames received from TCP clients and from local participants
    frames_in: int = 0
    #: frame deliveries to participants (one frame to k others counts k)
    deliveries: int = 0
    #: malformed elements, unknown commands and garbage from clients
    client_errors: int = 0
    #: deliveries dropped because a client's output buffer was full
    dropped_slow_client: int = 0
    #: deliveries dropped because a local participant's queue was full
    dropped_local_overrun: int = 0
    #: frames a local participant's acceptance filter refused (never built nor queued)
    filtered_local: int = 0
    #: times accepting paused because file descriptors were exhausted (EMFILE, ENFILE)
    accept_paused: int = 0
    #: clients dropped for not finishing the handshake in time
    dropped_handshake_timeout: int = 0
    #: clients dropped because nothing moved either way for idle_timeout_s
    dropped_idle: int = 0
    #: clients dropped because their unread replies passed client_buffer_bytes
    dropped_flooding: int = 0
    #: times the selector thread went over its CPU budget: the client that used most of the
    #: window is not read for the rest of it (the thread itself pauses only when no client
    #: caused it), so a flooding client never delays the others' frames
    cpu_budget_pauses: int = 0


def _check_host(host: str, allow_non_loopback: bool) -> str:
    """Resolve ``host`` to an IPv4 address and refuse non-loopback unless allowed."""
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise TransportConfigError(f"cannot resolve {host!r} to an IPv4 address") from err
    addrs = {str(info[4][0]) for info in infos}
    if not allow_non_loopback and not all(ipaddress.ip_address(a).is_loopback for a in addrs):
        raise TransportConfigError(
            f"refusing to serve the bus on {host!r} ({', '.join(sorted(addrs))}): "
            "only loopback addresses unless allow_non_loopback=True"
        )
    return sorted(addrs)[0]


class _Client:
    """One TCP client: handshake state, input buffer, bounded output buffer."""

    def __init__(self, sock: socket.socket, peer: tuple[str, int], now: float) -> None:
        self.sock = sock
        self.peer = peer
        self.accepted_at = now
        self.last_activity = now  # bytes received from it, or sent to it
        self.state = _STATE_GREETED
        self.inbuf = bytearray()
        self.lock = threading.Lock()  # out, pending, live, dead
        self.out = bytearray()  # bytes accepted but not yet taken by the socket
        self.pending = bytearray()  # frames held during the handshake grace period
        self.live = False  # in raw mode and past the grace period
        self.grace_until = 0.0
        self.dead = False
        self.backlog = False  # elements left for the next round
        self.elements: collections.deque[bytes] = collections.deque()  # parsed, not handled
        self.window_elements = 0  # elements handled in the current CPU-budget window
        self.throttled_until = 0.0  # over the budget: its input is not read until then


class HubBus(can.BusABC):
    """An in-process participant of a :class:`SocketcandHub` (the emulator's bus).

    Created by :meth:`SocketcandHub.local_bus`; ``send`` reaches every other participant,
    ``recv`` returns frames from all of them.
    """

    def __init__(
        self,
        hub: SocketcandHub,
        *,
        queue_frames: int,
        listen: bool = True,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        self._hub = hub
        # queue.Queue, not SimpleQueue: on CPython 3.11/3.12 a SimpleQueue.get(timeout) that a
        # signal interrupts can compute a negative wait and block for ever (seen as an
        # emulator that outlived its SIGTERM); Queue's Condition-based wait does not.
        self._queue: queue.Queue[can.Message | None] = queue.Queue()
        self._queue_frames = queue_frames
        self._accept: tuple[tuple[int, int], ...] | None = None  # (can_id, can_mask) pairs
        self.listen = listen
        self.channel = hub.channel
        self.channel_info = f"socketcand hub {hub.address[0]}:{hub.address[1]} {hub.channel}"
        super().__init__(channel=hub.channel, can_filters=can_filters, **kwargs)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Standard-id filters are applied by the hub before it builds the frame (a CAN
        controller's acceptance filter: a frame passes if one matches); anything with an
        extended-id filter is left to python-can."""
        accept = None
        if filters and not any(f.get("extended", False) for f in filters):
            accept = tuple((int(f["can_id"]) & int(f["can_mask"]) & 0x7FF,
                            int(f["can_mask"]) & 0x7FF) for f in filters)
        self._accept = accept

    def _refuses(self, can_id: int, ext: bool) -> bool:
        accept = self._accept
        if accept is None:
            return False
        if ext:
            return True
        for want, mask in accept:
            if can_id & mask == want:
                return False
        return True

    def _deliver(self, msg: can.Message) -> bool:
        if self._is_shutdown:
            return True
        if self._queue.qsize() >= self._queue_frames:
            return False
        self._queue.put(msg)
        return True

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise TransportClosed("hub participant is shut down")
        try:
            msg = self._queue.get(timeout=timeout) if timeout is None or timeout > 0 else (
                self._queue.get_nowait()
            )
        except queue.Empty:
            return None, False
        if msg is None:  # shutdown sentinel
            raise TransportClosed("hub participant is shut down")
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put a frame on the hub's bus (every other participant receives it).

        Parameters
        ----------
        msg : can.Message
            A data frame; payload of a classic (0..8) or CAN FD length.
        timeout : float or None
            Ignored: the hub never blocks a sender (slow listeners drop instead).

        Raises
        ------
        TransportError
            For remote or error frames (socketcand rawmode has no flag for them), a payload
            length CAN FD does not have, or a shut-down participant / hub.
        """
        if self._is_shutdown:
            raise TransportClosed("hub participant is shut down")
        if msg.is_remote_frame or msg.is_error_frame:
            raise TransportError("socketcand rawmode cannot carry remote or error frames")
        if len(msg.data) not in FD_LENGTHS:
            raise TransportError(f"{len(msg.data)}-byte payload is not a CAN (FD) length")
        self._hub._broadcast(self, msg.arbitration_id, msg.is_extended_id, bytes(msg.data))

    def shutdown(self) -> None:
        """Leave the hub; a receiver blocked in ``recv`` gets :class:`TransportClosed`."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._hub._detach_local(self)
        self._queue.put(None)


class SocketcandHub:
    """A socketcand server on loopback joining all its participants into one bus.

    Parameters
    ----------
    host : str
        Address to bind; must be loopback (default 127.0.0.1) unless ``allow_non_loopback``.
    port : int
        TCP port; 0 picks a free one (see :attr:`address`).
    channel : str
        The bus name clients must ``open`` (python-can's ``channel``).
    allow_non_loopback : bool
        Permit binding a non-loopback address. The bus then accepts frames from the network.
    client_buffer_bytes : int
        Per-client output bound; deliveries beyond it are dropped and counted.
    local_queue_frames : int
        Per-local-participant receive queue bound.
    handshake_grace_s : float
        How long frames for a client that just entered raw mode are held back (see module
        docstring).
    handshake_timeout_s : float
        A client not in raw mode this long after connecting is dropped.
    idle_timeout_s : float or None
        A client on which no byte moved either way for this long is dropped (None: never).
    accept_pause_s : float
        How long accepting pauses when file descriptors are exhausted.
    elements_per_round : int
        Most elements handled per client per round of the selector thread (the rest waits
        for its next turn, after the other clients'). It bounds how long one client's flood
        delays another client's frame (the host's setpoint behind a backlog of foreign
        frames): 16 elements, ~0.3 ms of this thread's time, where 256 were ~5 ms, more than
        a 2 ms period.
    cpu_budget : float
        Largest share of a core the selector thread uses, over 50 ms windows.
    thread_priority : int or None
        Run the selector thread under SCHED_FIFO at this priority when permitted.
    clock : callable
        Monotonic clock for the timeouts, s (injectable).

    Raises
    ------
    TransportConfigError
        Non-loopback address without ``allow_non_loopback``, or an address that does not resolve.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        channel: str = "vcan0",
        *,
        allow_non_loopback: bool = False,
        client_buffer_bytes: int = 1 << 20,
        local_queue_frames: int = 65536,
        handshake_grace_s: float = 0.25,
        handshake_timeout_s: float = 5.0,
        idle_timeout_s: float | None = 300.0,
        accept_pause_s: float = 0.1,
        elements_per_round: int = 16,
        cpu_budget: float = 0.5,
        thread_priority: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not channel or any(c.isspace() or c in "<>" for c in channel):
            raise TransportConfigError(f"bad channel name {channel!r}")
        bind_ip = _check_host(host, allow_non_loopback)
        self.channel = channel
        self.counters = HubCounters()
        self._client_buffer_bytes = client_buffer_bytes
        self._local_queue_frames = local_queue_frames
        self._grace_s = handshake_grace_s
        self._handshake_timeout_s = handshake_timeout_s
        self._idle_timeout_s = idle_timeout_s
        self._accept_pause_s = accept_pause_s
        self._elements_per_round = max(1, int(elements_per_round))
        self._cpu_budget = cpu_budget
        self._thread_priority = thread_priority
        self._clock = clock
        self._accept_resume: float | None = None  # accepting paused until then
        self._cpu_window = (0.0, 0.0)  # (clock, thread CPU time) at the window's start
        self._lock = threading.Lock()  # the participant tuples below
        self._attached = threading.Condition(self._lock)  # notified when a client attaches
        self._clients: tuple[_Client, ...] = ()  # clients in raw mode
        self._locals: tuple[HubBus, ...] = ()
        self._closed = False

        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((bind_ip, port))
            self._listener.listen(16)
            self._listener.setblocking(False)
        except OSError as err:
            self._listener.close()
            raise TransportError(f"cannot listen on {bind_ip}:{port}: {err}") from err
        addr = self._listener.getsockname()
        self._address: tuple[str, int] = (str(addr[0]), int(addr[1]))
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._all_clients: dict[int, _Client] = {}  # selector thread only
        self._deferred: set[_Client] = set()  # clients with frames queued this round
        self._accept_fn: Callable[[], tuple[socket.socket, Any]] = self._listener.accept
        self._thread = threading.Thread(
            target=self._serve, name=f"socketcand-hub-{self._address[1]}", daemon=True
        )
        self._thread.start()

    # ------------------------------------------------------------------ public API
    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` the hub listens on."""
        return self._address

    @property
    def client_count(self) -> int:
        """TCP clients currently in raw mode (attached to the bus)."""
        return len(self._clients)

    def wait_clients(self, count: int, timeout_s: float) -> bool:
        """Wait until at least ``count`` TCP clients are attached (in raw mode).

        Parameters
        ----------
        count : int
            Number of clients to wait for.
        timeout_s : float
            Upper bound on the wait, seconds.

        Returns
        -------
        bool
            Whether that many clients are attached.
        """
        with self._attached:
            return self._attached.wait_for(lambda: len(self._clients) >= count, timeout_s)

    def local_bus(self, *, listen: bool = True, **kwargs: Any) -> HubBus:
        """A new in-process participant (a :class:`can.BusABC`) on this hub's bus.

        Parameters
        ----------
        listen : bool
            False for a send-only participant (a mirror feeding watchers): it is never
            delivered frames, so nothing queues up for it.
        **kwargs : Any
            Passed to :class:`can.BusABC` (e.g. ``can_filters``).
        """
        if self._closed:
            raise TransportClosed("socketcand hub is shut down")
        bus = HubBus(self, queue_frames=self._local_queue_frames, listen=listen, **kwargs)
        with self._lock:
            self._locals = (*self._locals, bus)
        return bus

    def close(self) -> None:
        """Disconnect every client, shut local participants down, stop the thread."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._thread.join(5.0)
        for bus in self._locals:
            bus.shutdown()
        for client in list(self._all_clients.values()):
            self._drop_client(client)
        self._selector.close()
        for sock in (self._listener, self._wake_r, self._wake_w):
            sock.close()

    def __enter__(self) -> SocketcandHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the bus
    def _detach_local(self, bus: HubBus) -> None:
        with self._lock:
            self._locals = tuple(b for b in self._locals if b is not bus)

    def _broadcast(
        self, origin: object, can_id: int, ext: bool, data: bytes
    ) -> None:
        """Deliver one frame to every participant except ``origin``."""
        if self._closed:
            raise TransportClosed("socketcand hub is shut down")
        now = time.time()
        counters = self.counters
        counters.frames_in += 1
        clients = self._clients
        if len(clients) > (1 if origin in clients else 0):
            line = format_frame(can_id, ext, now, data)
            # From a TCP client (this selector thread): queued, sent once per round
            # (_flush_deferred), one send() for a round's frames instead of one per frame.
            defer = isinstance(origin, _Client)
            for client in clients:
                if client is not origin:
                    self._client_write(client, line, defer=defer)
        for bus in self._locals:
            if bus is origin or not bus.listen:
                continue
            if bus._refuses(can_id, ext):
                counters.filtered_local += 1
                continue
            msg = can.Message(
                timestamp=now,
                arbitration_id=can_id,
                is_extended_id=ext,
                data=data,
                dlc=len(data),
                is_fd=len(data) > 8,
                is_rx=True,
                channel=self.channel,
                check=False,
            )
            if bus._deliver(msg):
                counters.deliveries += 1
            else:
                counters.dropped_local_overrun += 1

    def _client_write(self, client: _Client, line: bytes, *, defer: bool = False) -> None:
        """Queue or send one frame element to a client; never blocks. ``defer``: queue it
        for :meth:`_flush_deferred` at the end of the selector thread's round."""
        wake = False
        with client.lock:
            if client.dead:
                return
            if not client.live:
                if len(client.pending) + len(line) > self._client_buffer_bytes:
                    self.counters.dropped_slow_client += 1
                else:
                    client.pending += line
                    self.counters.deliveries += 1
                return
            if client.out or defer:
                if len(client.out) + len(line) > self._client_buffer_bytes:
                    self.counters.dropped_slow_client += 1
                    return
                client.out += line
                self.counters.deliveries += 1
                if defer:
                    self._deferred.add(client)
                elif client in self._deferred:
                    # A local participant's frame (the drive's Feedback) behind this round's
                    # queued frames: send them all now, it does not wait for the round's end.
                    self._send_out(client)
                return
            try:
                sent = client.sock.send(line)
            except BlockingIOError:
                sent = 0
            except OSError:
                client.dead = True
                wake = True
                sent = len(line)
            if not client.dead:
                self.counters.deliveries += 1
                if sent:
                    client.last_activity = self._clock()
            if sent < len(line):
                client.out += line[sent:]
                wake = True  # the selector thread must watch for writability
        if wake:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"w")

    # ------------------------------------------------------------------ selector thread
    def _serve(self) -> None:
        if self._thread_priority is not None:
            with contextlib.suppress(OSError, AttributeError):  # not permitted: normal
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._thread_priority))
        sel = self._selector
        self._cpu_window = (self._clock(), time.thread_time())
        while not self._closed:
            timeout = self._next_timeout()
            for key, events in sel.select(timeout):
                obj = key.fileobj
                if obj is self._listener:
                    self._accept()
                elif obj is self._wake_r:
                    with contextlib.suppress(OSError):
                        self._wake_r.recv(4096)
                else:
                    client = key.data
                    try:
                        if events & selectors.EVENT_WRITE:
                            self._flush(client)
                        if events & selectors.EVENT_READ and not client.dead:
                            self._read(client)
                    except Exception:  # one bad client must not stop the bus
                        if not self._closed:  # a frame that raced the shutdown: no fault
                            _LOG.exception("socketcand hub: dropping client %s", client.peer)
                        client.dead = True
            self._work_backlogs()
            self._flush_deferred()
            self._end_graces()
            self._check_timeouts()
            self._update_interest()
            self._keep_cpu_budget()

    def _next_timeout(self) -> float | None:
        """Until the next grace end, timeout check or accept resume (0 with input waiting)."""
        now = self._clock()
        waits: list[float] = []
        for c in self._all_clients.values():
            if c.throttled_until > now:
                waits.append(c.throttled_until - now)
                continue
            if c.backlog:
                return 0.0  # elements left over from the last round
            if c.state == _STATE_RAW and not c.live:
                waits.append(c.grace_until - now)
            if c.state != _STATE_RAW:
                waits.append(c.accepted_at + self._handshake_timeout_s - now)
            elif self._idle_timeout_s is not None:
                waits.append(c.last_activity + self._idle_timeout_s - now)
        if self._accept_resume is not None:
            waits.append(self._accept_resume - now)
        return max(0.0, min(waits)) if waits else None

    def _keep_cpu_budget(self) -> None:
        """Pause for the rest of the window when this thread used more than its share."""
        start, cpu0 = self._cpu_window
        now = self._clock()
        elapsed = now - start
        if elapsed < _CPU_WINDOW_S:
            used = time.thread_time() - cpu0
            if used > self._cpu_budget * _CPU_WINDOW_S:
                self.counters.cpu_budget_pauses += 1
                # rest until the share is back within budget: the heaviest client only
                until = start + used / self._cpu_budget
                heaviest = max(self._all_clients.values(), default=None,
                               key=lambda c: c.window_elements)
                if heaviest is not None and heaviest.window_elements > 0:
                    heaviest.throttled_until = until
                else:  # (no client's input caused it) close() still wakes it
                    with contextlib.suppress(OSError, ValueError):
                        select.select([self._wake_r], [], [], max(0.0, until - now))
                self._new_cpu_window()
            return
        self._new_cpu_window()

    def _new_cpu_window(self) -> None:
        self._cpu_window = (self._clock(), time.thread_time())
        for c in self._all_clients.values():
            c.window_elements = 0

    def _check_timeouts(self) -> None:
        now = self._clock()
        for client in list(self._all_clients.values()):
            if client.dead:
                continue
            if client.state != _STATE_RAW:
                if now - client.accepted_at > self._handshake_timeout_s:
                    self.counters.dropped_handshake_timeout += 1
                    client.dead = True
            elif (self._idle_timeout_s is not None
                  and now - client.last_activity > self._idle_timeout_s):
                self.counters.dropped_idle += 1
                client.dead = True
        if self._accept_resume is not None and now >= self._accept_resume:
            self._accept_resume = None
            with contextlib.suppress(KeyError, ValueError):
                self._selector.register(self._listener, selectors.EVENT_READ, None)

    def _grace_timeout(self) -> float | None:
        return self._next_timeout()

    def _end_graces(self) -> None:
        now = time.monotonic()
        for client in self._all_clients.values():
            if client.state == _STATE_RAW and not client.live and now >= client.grace_until:
                self._go_live(client)

    def _go_live(self, client: _Client) -> None:
        with client.lock:
            client.live = True
            client.out += client.pending
            client.pending.clear()
        self._flush(client)

    def _update_interest(self) -> None:
        now = self._clock()
        for client in list(self._all_clients.values()):
            if client.dead:
                self._drop_client(client)
                continue
            read = client.throttled_until <= now
            want = (selectors.EVENT_READ if read else 0) | (
                selectors.EVENT_WRITE if client.out else 0)
            if not want:  # throttled, nothing to send: out of the selector until it ends
                if self._registered(client):
                    self._selector.unregister(client.sock)
                continue
            if self._registered(client):
                if self._selector.get_key(client.sock).events != want:
                    self._selector.modify(client.sock, want, client)
            else:
                self._selector.register(client.sock, want, client)

    def _registered(self, client: _Client) -> bool:
        try:
            self._selector.get_key(client.sock)
        except KeyError:
            return False
        return True

    def _accept(self) -> None:
        while True:
            try:
                sock, peer = self._accept_fn()
            except BlockingIOError:
                return
            except OSError as err:
                if err.errno in _FD_EXHAUSTED:
                    # The listener stays readable while the connection waits: stop watching
                    # it for a while instead of spinning (the running drive must not starve).
                    self.counters.accept_paused += 1
                    self._accept_resume = self._clock() + self._accept_pause_s
                    with contextlib.suppress(KeyError, ValueError):
                        self._selector.unregister(self._listener)
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # The kernel's send buffer is part of what a client that never reads holds:
            # bounded too (autotuning would let it grow to megabytes).
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF,
                                min(self._client_buffer_bytes, _MAX_SNDBUF))
            client = _Client(sock, (str(peer[0]), int(peer[1])), self._clock())
            self.counters.clients_accepted += 1
            self._all_clients[sock.fileno()] = client
            self._selector.register(sock, selectors.EVENT_READ, client)
            self._reply(client, _HI)

    def _reply(self, client: _Client, element: bytes) -> None:
        """A handshake reply: its own write, so the client reads it alone.

        A client whose unread replies pass ``client_buffer_bytes`` (it keeps asking and never
        reads) is dropped.
        """
        with client.lock:
            if len(client.out) + len(element) > self._client_buffer_bytes:
                if not client.dead:
                    self.counters.dropped_flooding += 1
                client.dead = True
                return
            client.out += element
        self._flush(client)

    def _flush(self, client: _Client) -> None:
        with client.lock:
            self._send_out(client)

    def _send_out(self, client: _Client) -> None:
        """Send what ``client.out`` holds as far as the socket takes it (``client.lock``
        held)."""
        while client.out and not client.dead:
            try:
                sent = client.sock.send(client.out)
            except BlockingIOError:
                return
            except OSError:
                client.dead = True
                return
            del client.out[:sent]
            client.last_activity = self._clock()

    def _read(self, client: _Client) -> None:
        if client.backlog:
            return  # its last chunk is not handled yet: it waits for its turn
        try:
            chunk = client.sock.recv(_RECV_CHUNK)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            client.dead = True
            return
        client.last_activity = self._clock()
        client.inbuf += chunk
        self._handle_some(client)

    def _handle_some(self, client: _Client) -> None:
        """Handle at most ``elements_per_round`` elements; the rest waits for the next round."""
        todo = client.elements
        if not todo:
            elements, garbage = split_elements(client.inbuf)
            if garbage:
                self.counters.client_errors += 1
            todo.extend(elements)
        count = min(self._elements_per_round, len(todo))
        client.window_elements += count
        for _ in range(count):
            self._handle(client, todo.popleft().split())
            if client.dead:
                todo.clear()
                break
        client.backlog = bool(todo) or (bool(client.inbuf) and b">" in client.inbuf)

    def _flush_deferred(self) -> None:
        """Send what this round queued for each client (selector thread only)."""
        deferred = self._deferred
        while deferred:
            self._flush(deferred.pop())

    def _work_backlogs(self) -> None:
        now = self._clock()
        for client in list(self._all_clients.values()):
            if client.backlog and not client.dead and client.throttled_until <= now:
                self._handle_some(client)

    def _handle(self, client: _Client, tokens: list[bytes]) -> None:
        cmd = tokens[0] if tokens else b""
        if client.state == _STATE_RAW:
            if not client.live:  # it sent something, so it has read the "< ok >"
                self._go_live(client)
            if cmd == b"send":
                try:
                    can_id, ext, data = parse_send(tokens)
                except FrameError:
                    self.counters.client_errors += 1  # no "< error >": python-can chokes on it
                    return
                self._broadcast(client, can_id, ext, data)
            elif cmd == b"echo":
                self._client_write(client, b"< echo >")
            else:
                self.counters.client_errors += 1
        elif cmd == b"open" and client.state == _STATE_GREETED:
            if len(tokens) == 2 and tokens[1].decode("ascii", "replace") == self.channel:
                client.state = _STATE_OPEN
                self._reply(client, _OK)
            else:
                self.counters.client_errors += 1
                self._reply(client, b"< error could not open bus >")
        elif cmd == b"rawmode" and client.state == _STATE_OPEN:
            client.state = _STATE_RAW
            client.grace_until = time.monotonic() + self._grace_s
            with self._lock:
                self._clients = (*self._clients, client)
                self._attached.notify_all()
            self._reply(client, _OK)
        elif cmd == b"echo":
            self._reply(client, b"< echo >")
        else:
            self.counters.client_errors += 1
            self._reply(client, b"< error unknown command >")

    def _drop_client(self, client: _Client) -> None:
        with client.lock:
            client.dead = True
        with self._lock:
            self._clients = tuple(c for c in self._clients if c is not client)
        fd = client.sock.fileno()
        if fd >= 0:
            self._all_clients.pop(fd, None)
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(client.sock)
        else:
            for key, value in list(self._all_clients.items()):
                if value is client:
                    del self._all_clients[key]
        client.sock.close()
