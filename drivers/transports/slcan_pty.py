"""An slcan (Lawicel) USB-CAN adapter emulated on a pseudo-terminal.

The controller opens the pty's slave side exactly as it would open a USB-CAN adapter::

    can.Bus(interface="slcan", channel=endpoint.channel, sleep_after_open=0)

and the drive emulator uses the endpoint itself as its :class:`can.BusABC`: frames it sends
appear on the host as received frames, frames the host transmits come out of
:meth:`SlcanPtyEndpoint.recv`. The endpoint plays the adapter's firmware: it answers the
configuration commands python-can sends (``C``, ``Sn``, ``O``/``L``, ``V``, ``N``, ``F``,
``Z``, ...) with ``\\r`` (ok) or BELL (error), and, like a closed adapter, passes no frames
while the host has not opened the channel. Closing a pty discards what the host has not read
yet, so :meth:`SlcanPtyEndpoint.shutdown` first waits (bounded) until the host has read
everything sent, e.g. the emulator's final torque-off Status.

The endpoint has no thread of its own. Host input (commands and frames) is parsed in chunks
whenever the emulator calls :meth:`~can.BusABC.recv` or :meth:`send`, so an emulator that is
waiting for setpoints is also answering the adapter protocol.
"""

from __future__ import annotations

import array
import collections
import contextlib
import fcntl
import os
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from drivers.errors import FrameError
from drivers.transports.errors import TransportClosed, TransportError, TransportTimeout
from drivers.transports.slcan_codec import decode_frame, encode_frame

__all__ = ["SLCAN_BITRATES", "SlcanCounters", "SlcanPtyEndpoint"]

#: Lawicel ``Sn`` codes (python-can's table, including its ``S9`` = 83.3 kbit/s).
SLCAN_BITRATES: dict[int, int] = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 750_000,
    8: 1_000_000,
    9: 83_300,
}

_OK = b"\r"
_BELL = b"\a"
_FRAME_LETTERS = frozenset(b"tTrRdDbB")
_MAX_LINE = 256  # longest legal line: "B" + 8 + 1 + 128 + 4 = 142 bytes
_READ_CHUNK = 65536
_FLIP_SETTLE_S = 0.001  # written bytes reach the slave's input queue within this (flip buffer)
# ... on an idle machine. Under load the kernel worker that moves them runs later: bytes just
# written may be invisible to FIONREAD for a while. Drain waits this long after the last write
# unless it saw them arrive (test_shutdown_drains_unread_output_before_closing, issue 9).
_FLIP_WAIT_S = 0.05

# Lawicel "F" status bits.
_F_DATA_OVERRUN = 0x08
_F_BUS_ERROR = 0x80


@dataclass
class SlcanCounters:
    """Live counters of one :class:`SlcanPtyEndpoint` (monotonic, never reset)."""

    #: frames from the host handed to the emulator
    rx_frames: int = 0
    #: frames from the emulator written to the host
    tx_frames: int = 0
    #: malformed lines and unknown commands from the host (answered with BELL)
    rx_errors: int = 0
    #: host frames refused because the channel was closed or listen-only (BELL)
    rx_refused: int = 0
    #: host frames dropped because the emulator's receive queue was full
    rx_overruns: int = 0
    #: emulator frames dropped because the host had not opened the channel
    tx_dropped_closed: int = 0
    #: emulator frames not sent because the pty stayed full for the send timeout
    tx_timeouts: int = 0
    #: host frames the emulator's acceptance filter refused (never decoded, see set_filters)
    rx_filtered: int = 0
    #: frames dropped (both ways) because the host's ``Sn`` bit rate differs from the bus
    bitrate_drops: int = 0
    #: output bytes the host had not read when shutdown gave up draining (lost on close)
    shutdown_unread_bytes: int = 0


class SlcanPtyEndpoint(can.BusABC):
    """The device side of an slcan adapter on a pseudo-terminal, and the emulator's bus.

    Parameters
    ----------
    bitrate : int
        Bit rate of the emulated bus in bit/s. If the host sets a different one with ``Sn``,
        frames do not pass (counted in :attr:`SlcanCounters.bitrate_drops`, status ``F``
        reports a bus error), as on a real bus with mismatched bit timing. A host that never
        sends ``Sn`` is taken to match.
    ack_frames : bool
        Answer each transmitted host frame with ``z\\r`` / ``Z\\r`` (Lawicel auto-poll
        behaviour, the default) instead of a bare ``\\r``.
    send_timeout_s : float
        Default time :meth:`send` waits for room in the pty when the host is not reading
        (used when ``send`` gets ``timeout=None``). The default 0 never blocks the emulator:
        a host that stops reading loses frames, as with a real adapter whose buffer
        overflows. The pty holds about 18 kB (some 800 classic frames).
    rx_queue_frames : int
        Bound on parsed host frames waiting for the emulator; beyond it frames are dropped
        and the data-overrun status bit is set.
    drain_timeout_s : float
        Longest time :meth:`shutdown` waits for the host to read what was sent (closing a
        pty discards unread data); see :meth:`drain`.
    link : str or os.PathLike or None
        If given, a symbolic link created at this path to the pty slave (a stable name for
        configuration files, like ``/dev/serial/by-id/...``); replaced if it is already a
        symlink, removed on shutdown.
    can_filters : can.typechecking.CanFilters or None
        python-can software filters for :meth:`recv`.
    **kwargs : Any
        Passed to :class:`can.BusABC`.

    Attributes
    ----------
    channel : str
        Path of the pty slave (``/dev/pts/N``), the ``channel`` for python-can's ``slcan``.
    counters : SlcanCounters
        Live counters.
    """

    def __init__(
        self,
        *,
        bitrate: int = 1_000_000,
        ack_frames: bool = True,
        send_timeout_s: float = 0.0,
        rx_queue_frames: int = 4096,
        drain_timeout_s: float = 0.5,
        link: str | os.PathLike[str] | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,
    ) -> None:
        if bitrate not in SLCAN_BITRATES.values():
            raise ValueError(f"bitrate {bitrate} has no slcan Sn code")
        if send_timeout_s < 0 or rx_queue_frames < 1 or not drain_timeout_s >= 0:
            raise ValueError(
                "send_timeout_s and drain_timeout_s must be >= 0 and rx_queue_frames >= 1"
            )
        self.bitrate = bitrate
        self.drain_timeout_s = drain_timeout_s
        self.ack_frames = ack_frames
        self.send_timeout_s = send_timeout_s
        self.counters = SlcanCounters()
        self._rx_queue_frames = rx_queue_frames

        master, slave = os.openpty()
        try:
            tty.setraw(slave, termios.TCSANOW)
            fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
            self.channel: str = os.ttyname(slave)
            wake_r, wake_w = os.pipe()
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        os.set_blocking(wake_r, False)
        self._master = master
        # Holding the slave open keeps the pty alive while no host has it open: no EIO on the
        # master, and a host may close and reopen the adapter.
        self._slave = slave
        self._wake_r = wake_r
        self._wake_w = wake_w
        self._closed = False
        self.link: str | None = None
        if link is not None:
            self._make_link(os.fspath(link))

        # Adapter state, changed only by host commands.
        self._open = False
        self._listen_only = False
        self._host_bitrate: int | None = None
        self._timestamps = False
        self._status = 0

        self._accept: tuple[int, int] | None = None  # (can_id, can_mask) of a standard filter
        self._rx_lock = threading.Lock()  # parsing state below
        self._rx_buf = bytearray()
        self._rx_frames: collections.deque[can.Message] = collections.deque()
        self._tx_lock = threading.Lock()  # writes to the master
        self._tx_backlog = bytearray()  # the unwritten tail of a frame already started
        self._last_write_s = 0.0  # time.monotonic() of the last write to the master

        self.channel_info = f"slcan pty endpoint {self.channel}"
        self._can_protocol = can.CanProtocol.CAN_FD
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _make_link(self, path: str) -> None:
        try:
            if os.path.islink(path):
                os.unlink(path)
            os.symlink(self.channel, path)
        except OSError as err:
            self._close_fds()
            raise TransportError(f"cannot link {path} -> {self.channel}: {err}") from err
        self.link = path

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    # ------------------------------------------------------------------ adapter state
    @property
    def is_open(self) -> bool:
        """Whether the host has opened the channel (``O`` or ``L``) and not closed it."""
        return self._open

    @property
    def host_bitrate(self) -> int | None:
        """The bit rate the host last set with ``Sn`` (None if it never did)."""
        return self._host_bitrate

    def _bitrate_ok(self) -> bool:
        return self._host_bitrate is None or self._host_bitrate == self.bitrate

    # ------------------------------------------------------------------ host -> emulator
    def _handle_line(self, line: bytes, replies: bytearray) -> None:
        """Act on one command line from the host and append the adapter's reply."""
        while line[:1] == b"\n":  # tolerate CR LF terminated input
            line = line[1:]
        if not line:
            replies += _OK
            return
        cmd = line[0]
        if cmd in _FRAME_LETTERS:
            self._handle_frame(line, replies)
        elif cmd == 0x4F or cmd == 0x4C:  # "O" open, "L" listen-only open
            # python-can sends "O" twice when it sets a bit rate; reopening is accepted.
            if len(line) != 1:
                self._error(replies)
            else:
                self._open = True
                self._listen_only = cmd == 0x4C
                replies += _OK
        elif cmd == 0x43:  # "C" close
            self._open = False
            self._listen_only = False
            replies += _OK
        elif cmd == 0x53:  # "Sn" bit rate
            code = line[1] - 48 if len(line) == 2 else -1
            if self._open or code not in SLCAN_BITRATES:
                self._error(replies)
            else:
                self._host_bitrate = SLCAN_BITRATES[code]
                replies += _OK
        elif cmd == 0x73:  # "sxxyy" BTR registers: accepted, taken to match the bus
            if self._open or len(line) != 5:
                self._error(replies)
            else:
                self._host_bitrate = None
                replies += _OK
        elif cmd == 0x59:  # "Yn" CAN FD data bit rate (CANable 2.0 extension)
            if self._open or line[1:] not in (b"2", b"5"):
                self._error(replies)
            else:
                replies += _OK
        elif cmd == 0x56:  # "V" hardware/software version
            replies += b"V1013\r"
        elif cmd == 0x76:  # "v" detailed software version
            replies += b"v0113\r"
        elif cmd == 0x4E:  # "N" serial number
            replies += b"NHIL1\r"
        elif cmd == 0x46:  # "F" status flags, cleared by reading
            status = self._status | (0 if self._bitrate_ok() else _F_BUS_ERROR)
            self._status = 0
            replies += f"F{status:02X}\r".encode()
        elif cmd == 0x5A:  # "Zn" timestamps on/off
            if line[1:] not in (b"0", b"1"):
                self._error(replies)
            else:
                self._timestamps = line[1:] == b"1"
                replies += _OK
        elif cmd in (0x4D, 0x6D):  # "Mxxxxxxxx"/"mxxxxxxxx" acceptance code/mask: accepted
            if self._open or len(line) != 9:
                self._error(replies)
            else:
                replies += _OK
        else:
            self._error(replies)

    def _error(self, replies: bytearray) -> None:
        self.counters.rx_errors += 1
        replies += _BELL

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """A single standard-id filter becomes the adapter's acceptance filter: host frames it
        refuses are acknowledged on the bus but never decoded nor queued (``rx_filtered``), as
        a CAN controller's hardware filter does. Anything else is left to python-can."""
        accept = None
        if filters is not None and len(filters) == 1 and not filters[0].get("extended", False):
            f = filters[0]
            accept = (int(f["can_id"]) & 0x7FF, int(f["can_mask"]) & 0x7FF)
        self._accept = accept

    def _refused(self, line: bytes) -> bool:
        accept = self._accept
        if accept is None:
            return False
        if line[0] in b"TRDB":  # extended id: a standard-id filter refuses it
            return True
        try:
            arb = int(line[1:4], 16)
        except ValueError:
            return False  # malformed: let the decoder report it
        return arb & accept[1] != accept[0] & accept[1]

    def _handle_frame(self, line: bytes, replies: bytearray) -> None:
        if not self._open or self._listen_only:
            self.counters.rx_refused += 1
            replies += _BELL
            return
        if self._refused(line):
            self.counters.rx_filtered += 1
            replies += _OK if not self.ack_frames else (b"Z\r" if line[0] in b"TRDB" else b"z\r")
            return
        try:
            msg = decode_frame(line, timestamp=time.time(), channel=self.channel)
        except FrameError:
            self._error(replies)
            return
        if not self._bitrate_ok():
            self.counters.bitrate_drops += 1
        elif len(self._rx_frames) >= self._rx_queue_frames:
            self.counters.rx_overruns += 1
            self._status |= _F_DATA_OVERRUN
        else:
            self._rx_frames.append(msg)
            self.counters.rx_frames += 1
        if not self.ack_frames:
            replies += _OK
        elif line[0] in b"TRDB":
            replies += b"Z\r"
        else:
            replies += b"z\r"

    def _drain_input(self) -> bool:
        """Read everything the host has written so far and act on it (rx lock held).

        Returns
        -------
        bool
            False if the pty reported end of file / an I/O error.
        """
        buf = self._rx_buf
        alive = True
        while True:
            try:
                chunk = os.read(self._master, _READ_CHUNK)
            except BlockingIOError:
                break
            except OSError:
                alive = False
                break
            if not chunk:
                alive = False
                break
            buf += chunk
            if len(chunk) < _READ_CHUNK:
                break
        if not buf:
            return alive
        replies = bytearray()
        start = 0
        while True:
            end = buf.find(b"\r", start)
            if end < 0:
                break
            self._handle_line(bytes(buf[start:end]), replies)
            start = end + 1
        del buf[:start]
        if len(buf) > _MAX_LINE:  # garbage without a terminator
            self.counters.rx_errors += 1
            buf.clear()
        if replies:
            self._write(bytes(replies), deadline=0.0)
        return alive

    def _poll_drain(self) -> None:
        """Process pending host input without waiting, unless a receiver is doing it now."""
        if self._rx_lock.acquire(blocking=False):
            try:
                if not self._closed:
                    self._drain_input()
            finally:
                self._rx_lock.release()

    def _pump(self, deadline: float | None, done: Callable[[], bool]) -> bool:
        """Service host input until ``done()`` or the ``time.monotonic()`` deadline.

        Returns the final ``done()``. Raises :class:`TransportClosed` after shutdown.
        """
        with self._rx_lock:
            while True:
                if self._closed:
                    raise TransportClosed("slcan endpoint is shut down")
                self._flush_backlog()
                if done():
                    return True
                if deadline is None:
                    wait_s: float | None = None
                else:
                    wait_s = deadline - time.monotonic()
                    if wait_s <= 0:
                        self._drain_input()  # one last non-blocking look
                        return done()
                # select, not poll: poll's timeout is whole milliseconds (a 0.3 ms wait became
                # up to 1 ms, which made the emulator's period boundaries up to 1 ms late);
                # select's is microseconds.
                master, wake_r = self._master, self._wake_r
                readable, _, _ = select.select(
                    [master, wake_r], [master] if self._tx_backlog else [], [], wait_s
                )
                if wake_r in readable:
                    with contextlib.suppress(OSError):
                        os.read(wake_r, 64)
                if self._closed:
                    raise TransportClosed("slcan endpoint is shut down")
                if master in readable:
                    if not self._drain_input():
                        raise TransportError(f"pty {self.channel} failed")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        frames = self._rx_frames
        if not frames:
            deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
            if not self._pump(deadline, lambda: bool(frames)):
                return None, False
        try:
            return frames.popleft(), False
        except IndexError:  # another receiver thread took it
            return None, False

    def wait_open(self, timeout_s: float) -> bool:
        """Service host input until the host has opened the channel (``O``/``L``).

        Host frames arriving meanwhile are queued for :meth:`recv`, not lost.

        Parameters
        ----------
        timeout_s : float
            Upper bound on the wait, seconds.

        Returns
        -------
        bool
            Whether the channel is open.
        """
        return self._pump(time.monotonic() + max(timeout_s, 0.0), lambda: self._open)

    # ------------------------------------------------------------------ emulator -> host
    def _write(self, data: bytes, *, deadline: float | None) -> bool:
        """Write ``data`` after any backlog; False if not a byte of it went out by ``deadline``.

        ``deadline`` is a ``time.monotonic()`` instant, ``0.0`` for "do not wait", None to wait
        indefinitely. Bytes of ``data`` that could not be written once the first one was are
        kept as backlog and written before anything else, so a frame is never cut.
        """
        with self._tx_lock:
            backlog_len = len(self._tx_backlog)
            buf = self._tx_backlog + data if backlog_len else data
            done = 0
            total = len(buf)
            while done < total:
                try:
                    done += os.write(self._master, buf[done:])
                    self._last_write_s = time.monotonic()
                    continue
                except BlockingIOError:
                    pass
                if deadline is not None and time.monotonic() >= deadline:
                    break
                if self._closed:
                    break
                wait_s = 0.05 if deadline is None else min(0.05, deadline - time.monotonic())
                select.select([], [self._master], [], max(wait_s, 0.0))
            if done < backlog_len or (done == backlog_len and data):
                # nothing of data went out: keep the old backlog only, data is dropped
                self._tx_backlog = bytearray(buf[done:backlog_len])
                return False
            self._tx_backlog = bytearray(buf[done:])
            return True

    def _flush_backlog(self) -> None:
        if self._tx_backlog:
            self._write(b"", deadline=0.0)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put one frame on the emulated bus, i.e. hand it to the host as a received frame.

        A frame sent while the host has not opened the channel, or with mismatched bit rates,
        is dropped and counted (an adapter that is closed does not listen to the bus).

        Parameters
        ----------
        msg : can.Message
            The frame (classic, remote or CAN FD; not an error frame).
        timeout : float or None
            Seconds to wait for room in the pty if the host is not reading; None uses
            ``send_timeout_s``.

        Raises
        ------
        TransportTimeout
            The pty stayed full for the whole timeout; the frame was not sent.
        TransportError
            The frame cannot be represented in slcan, or the endpoint is shut down.
        """
        if self._closed:
            raise TransportClosed("slcan endpoint is shut down")
        try:
            line = encode_frame(
                msg,
                timestamp_ms=int(time.monotonic() * 1000.0) if self._timestamps else None,
            )
        except FrameError as err:
            raise TransportError(str(err)) from err
        self._poll_drain()  # a pending "O" from the host must count before this frame
        if not self._open:
            self.counters.tx_dropped_closed += 1
            return
        if not self._bitrate_ok():
            self.counters.bitrate_drops += 1
            return
        wait_s = self.send_timeout_s if timeout is None else max(timeout, 0.0)
        if not self._write(line, deadline=time.monotonic() + wait_s):
            self.counters.tx_timeouts += 1
            self._status |= _F_DATA_OVERRUN
            raise TransportTimeout(f"pty {self.channel} full for {wait_s} s: host not reading")
        self.counters.tx_frames += 1

    # ------------------------------------------------------------------ lifecycle
    def fileno(self) -> int:
        """The pty master, readable when the host has written something."""
        return self._master

    @property
    def unread_bytes(self) -> int:
        """Output bytes the host has not read yet (kernel pty queue plus our own backlog)."""
        count = array.array("i", [0])
        try:
            fcntl.ioctl(self._slave, termios.FIONREAD, count, True)
        except OSError:
            return len(self._tx_backlog)
        return count[0] + len(self._tx_backlog)

    def drain(self, timeout_s: float) -> bool:
        """Wait until the host has read everything sent so far, or has closed the channel.

        Host input keeps being served meanwhile (frames are queued for :meth:`recv`, a ``C``
        ends the wait: a closed adapter reads nothing more). Written bytes reach the slave's
        input queue through the kernel's flip buffer a little later, so an empty queue counts
        only when it is still empty a millisecond later.

        Parameters
        ----------
        timeout_s : float
            Upper bound on the wait, seconds.

        Returns
        -------
        bool
            Whether nothing is left unread (or the host closed the channel).
        """
        deadline = time.monotonic() + max(timeout_s, 0.0)
        empty_since: float | None = None
        seen_write = -1.0  # the last write whose bytes were seen queued
        while not self._closed:
            self._flush_backlog()
            self._poll_drain()
            if not self._open:
                return True
            now = time.monotonic()
            if self.unread_bytes == 0:
                if empty_since is None:
                    empty_since = now
                # empty, and still a moment later; bytes of the last write were seen queued
                # (then read), or long enough ago to have reached the queue
                elif now - empty_since >= _FLIP_SETTLE_S and (
                    seen_write >= self._last_write_s or now - self._last_write_s >= _FLIP_WAIT_S
                ):
                    return True
            else:
                empty_since = None
                seen_write = self._last_write_s
            left = deadline - now
            if left <= 0.0:
                return False
            # woken early by host input (e.g. its "C"); otherwise re-check the queue
            select.select([self._master], [], [], min(left, _FLIP_SETTLE_S))
        return False

    def shutdown(self) -> None:
        """Drain pending output (:meth:`drain`, at most ``drain_timeout_s``), close the pty.

        The host then sees an I/O error. Output still unread after the drain is lost and
        counted (:attr:`SlcanCounters.shutdown_unread_bytes`). Safe to call more than once.
        """
        if self._closed:
            return
        if not self.drain(self.drain_timeout_s):
            self.counters.shutdown_unread_bytes += self.unread_bytes
        super().shutdown()
        self._closed = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        with self._rx_lock, self._tx_lock:  # wait for a blocked receiver/sender to leave
            self._close_fds()
        if self.link is not None:
            with contextlib.suppress(OSError):
                if os.path.islink(self.link) and os.readlink(self.link) == self.channel:
                    os.unlink(self.link)
