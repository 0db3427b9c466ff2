"""Host-side drive client: connect, configure, enable, stream setpoints/feedback, torque-off.

:class:`DriveClient` wraps an open python-can bus (see :func:`drivers.bus.open_bus`) and one
drive node. Every wait is bounded by a timeout on ``bus.recv``; nothing sleeps. Frames that
fail the CRC are dropped and counted (never returned); frames of other nodes and non-protocol
traffic are skipped and counted; drive faults become :class:`~drivers.errors.DriveFault`
carrying the fault code.

Per period the loop calls :meth:`DriveClient.recv_feedback` then
:meth:`DriveClient.send_setpoint`; both are kept lean (no logging, no allocation beyond the
frame and the decoded message).

Feedback sequence check (acceptance only moves forward): with ``step = (seq - last) mod 256``,
step 0 is a duplicate and step >= 128 an older frame; both are rejected, counted by reason
and never applied. A step of 2..8 counts ``step - 1`` lost frames and is accepted. A larger
jump forward is accepted only when the next Feedback continues it (``seq + 1``): one frame
alone never moves the host, so a replayed copy cannot. Stale frames never resynchronise the
tracking; the drive's own fresh reply (the token-matched Status of enable() and
reset_fault()) restarts it. Rejections beyond what a transport explains (a leaky bucket: each
rejection adds 1, each accepted Feedback drains ``reject_drain``, the run stops at
``reject_limit``) raise :class:`~drivers.errors.FeedbackIntegrityError`: another sender is
using this drive's Feedback identifier.

Waits end only when the bus is empty: when a wait's deadline passes (the process may have
been stopped: SIGSTOP, a VM stall), the frames already queued are still read, without
waiting, up to a bound, before a timeout is concluded. A drive's FAULT Status behind a
backlog is therefore found, and a command's reply behind one is not a timeout.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType

import can

from drivers.configured import ConfiguredDrive
from drivers.errors import (
    BusError,
    DriveFault,
    DriveRefused,
    DriveStateLost,
    DriveTimeout,
    FeedbackIntegrityError,
    FrameError,
)
from drivers.protocol import (
    MAX_N,
    Command,
    CrcError,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    FieldRangeError,
    Function,
    HeartbeatDrive,
    HeartbeatHost,
    Message,
    MissReport,
    Opcode,
    Result,
    Status,
    decode,
    encode,
    encode_setpoint,
)
from drivers.units import RAD_PER_COUNT, Unwrapper, torque_nm_to_mnm_sat

__all__ = ["ClientCounters", "DriveClient"]

_MAX_GAP = 8  # a forward step up to this is accepted at once (step - 1 frames lost)
# Frames read without waiting once a deadline has passed (a backlog after a stall): a bound,
# so a flooded bus cannot hold the caller forever (~1 s of a saturated 1 Mbit/s bus).
_MAX_FRAMES_PAST_DEADLINE = 8192
# Frames :meth:`DriveClient.discard_backlog` reads at most (~10 s of a saturated bus).
_MAX_BACKLOG = 100_000
_FAULT_FLAG = int(FeedbackFlags.FAULT)
_ENABLED_FLAG = int(FeedbackFlags.ENABLED)
_MISSED_FLAG = int(FeedbackFlags.MISSED)
_KNOWN_FUNCTIONS = frozenset(int(f) for f in Function)


@dataclass(slots=True)
class ClientCounters:
    """What the client saw and sent since construction (or :meth:`DriveClient.reset_counters`).

    Attributes
    ----------
    tx : int
        Frames sent.
    tx_errors : int
        Sends the bus refused.
    rx : int
        Frames of this node decoded successfully (any type).
    feedback : int
        Feedback frames accepted (returned by recv_feedback).
    status : int
        Status frames received.
    heartbeats : int
        HeartbeatDrive frames received.
    miss_reports : int
        MissReport frames received (the drive's misses by cause: ``last_miss_report``).
    crc_errors : int
        Periodic frames of this node with a bad CRC-8 (dropped).
    bad_frames : int
        Frames of this node with a wrong length (dropped).
    foreign_node_frames : int
        Protocol frames addressed to/from other node ids (skipped).
    other_frames : int
        Non-protocol traffic: extended ids, unknown functions, remote and error frames.
    ignored_frames : int
        Host→drive frames of this node seen on the bus (another host, or an echo).
    stale_feedback : int
        Feedback with a duplicate or older seq (rejected):
        ``rejected_duplicate + rejected_older``.
    rejected_duplicate : int
        Feedback with the seq of the last accepted one (rejected, never applied).
    rejected_older : int
        Feedback with a seq behind the last accepted one (rejected, never applied).
    rejected_jump : int
        Feedback jumping forward by more than 8 that the next frame did not continue
        (rejected, never applied).
    lost_feedback : int
        Feedback seqs skipped over (never received).
    feedback_resyncs : int
        Forward jumps accepted because the next Feedback continued them.
    skipped_feedback : int
        Feedback consumed while waiting for a command reply or heartbeat.
    torque_saturations : int
        Setpoints in which at least one torque saturated the int16 mN·m range.
    backlog_discarded : int
        Frames already queued before the bring-up's first request, discarded unread
        (:meth:`DriveClient.discard_backlog`).
    """

    tx: int = 0
    tx_errors: int = 0
    rx: int = 0
    feedback: int = 0
    status: int = 0
    heartbeats: int = 0
    miss_reports: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    foreign_node_frames: int = 0
    other_frames: int = 0
    ignored_frames: int = 0
    stale_feedback: int = 0
    rejected_duplicate: int = 0
    rejected_older: int = 0
    rejected_jump: int = 0
    lost_feedback: int = 0
    feedback_resyncs: int = 0
    skipped_feedback: int = 0
    torque_saturations: int = 0
    backlog_discarded: int = 0


class DriveClient(ConfiguredDrive):
    """Talk to one drive node over a python-can bus.

    Parameters
    ----------
    bus : can.BusABC
        An open bus (the client does not own it and never shuts it down).
    node_id : int
        Drive node id, 0..15 (default 1).
    reject_limit : float or None
        Level of the rejected-Feedback bucket at which :meth:`recv_feedback` raises
        :class:`~drivers.errors.FeedbackIntegrityError` (None: never).
    reject_drain : float
        What each accepted Feedback drains from the bucket. With the defaults (100, 1.0) a
        transport that duplicates every frame is tolerated (and counted), while a second
        sender adding more than one frame per period stops the run within ~100 periods.
    clock : callable
        Monotonic clock for every wait's deadline, s (injectable for tests).

    Notes
    -----
    Used as a context manager, the client sends torque-off on exit, whatever the exit path.
    """

    def __init__(
        self,
        bus: can.BusABC,
        node_id: int = 1,
        *,
        reject_limit: float | None = 100.0,
        reject_drain: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 <= node_id <= 15:
            raise FieldRangeError("node_id", f"{node_id!r} not in 0..15")
        if reject_limit is not None and not reject_limit >= 1.0:
            raise FieldRangeError("reject_limit", f"{reject_limit!r} not >= 1 (or None)")
        if not reject_drain >= 0.0:
            raise FieldRangeError("reject_drain", f"{reject_drain!r} not >= 0")
        self._reject_limit = reject_limit
        self._reject_drain = reject_drain
        self._reject_level = 0.0
        self._clock = clock
        self._bus = bus
        self._node = node_id
        self._feedback_id = (Function.FEEDBACK << 4) | node_id
        self.counters = ClientCounters()
        self._token = 0
        self._hb_counter = 0
        self._last_fb_seq: int | None = None
        self._jump_seq: int | None = None  # an unconfirmed forward jump (its seq)
        self._periods_elapsed = 1  # seq step of the last accepted Feedback
        # Drive-state supervision (docs/supervision.md): from a successful enable() until
        # torque_off(), every Feedback must say ENABLED and no other client may command us.
        self._supervising = False
        self._unwrapper = Unwrapper()
        self.last_status: Status | None = None
        """The latest Status frame received (any reply or unsolicited)."""
        self.last_heartbeat: HeartbeatDrive | None = None
        """The latest HeartbeatDrive received."""
        self.last_feedback: Feedback | None = None
        """The latest Feedback accepted."""
        self.last_miss_report: MissReport | None = None
        """The latest MissReport: the drive's misses since boot by cause."""
        self._miss_base: MissReport | None = None  # the last report before enable()
        self._period_s: float | None = None
        self._n: int | None = None
        self._torque_limit_nm: float | None = None
        self._watchdog_periods: int | None = None
        self._configured: Command | None = None
        # What a watchdog fault is blamed on (:meth:`_stall_cause`): Feedbacks accepted since
        # the last setpoint, and the longest gap between two setpoints on the host's clock
        # within the last watchdog_periods + 2 setpoints.
        self._unanswered = 0
        self._setpoints = 0
        self._last_setpoint_s: float | None = None
        self._stall_s = 0.0
        self._stall_at = 0

    # ------------------------------------------------------------------ properties
    @property
    def bus(self) -> can.BusABC:
        """The bus the client talks on."""
        return self._bus

    @property
    def node_id(self) -> int:
        """The drive's node id."""
        return self._node

    @property
    def state(self) -> int | None:
        """Last drive state seen in a Status or heartbeat (a DriveState), None if none yet."""
        status, hb = self.last_status, self.last_heartbeat
        if status is None:
            return None if hb is None else hb.state
        return status.state

    @property
    def position_counts(self) -> int | None:
        """Multi-turn encoder position of the last accepted Feedback (counts), None before."""
        return self._unwrapper.counts if self._unwrapper.started else None

    @property
    def clock_shifts(self) -> int:
        """Always 0: the drive is the clock master, its grid never moves on the host."""
        return 0

    @property
    def periods_elapsed(self) -> int:
        """Seq step from the previously accepted Feedback to the last one (1: none lost)."""
        return self._periods_elapsed

    @property
    def position_rad(self) -> float | None:
        """Multi-turn position of the last accepted Feedback in rad, None before."""
        return self._unwrapper.counts * RAD_PER_COUNT if self._unwrapper.started else None

    def reset_counters(self) -> None:
        """Zero every counter."""
        self.counters = ClientCounters()

    def _restart_tracking(self) -> None:
        """Feedback tracking restarts on the drive's own token-matched reply (not replayable)."""
        self._last_fb_seq = None
        self._jump_seq = None
        self._reject_level = 0.0
        self._unanswered = 0
        self._last_setpoint_s = None
        self._stall_s = 0.0
        self._stall_at = self._setpoints

    @property
    def misses_by_cause(self) -> dict[str, int] | None:
        """The drive's misses by cause since the last :meth:`enable`, from its MissReports
        (None if the drive sent none: a drive without miss attribution).

        Keys ``host_late``, ``emulator_stall`` (the drive itself was late) and ``transport``.
        """
        r = self.last_miss_report
        if r is None:
            return None
        b = self._miss_base
        if b is None:
            return {"host_late": r.host_late, "emulator_stall": r.drive_stalled,
                    "transport": r.transport}
        return {"host_late": (r.host_late - b.host_late) & 0xFFFF,
                "emulator_stall": (r.drive_stalled - b.drive_stalled) & 0xFFFF,
                "transport": (r.transport - b.transport) & 0xFFFF}

    @property
    def feedback_rejected(self) -> dict[str, int]:
        """Rejected Feedback frames by reason (never applied)."""
        c = self.counters
        return {"duplicate": c.rejected_duplicate, "older": c.rejected_older,
                "jump": c.rejected_jump}

    def reset_position(self, start_counts: int | None = None) -> None:
        """Restart multi-turn tracking (next Feedback is taken near ``start_counts``)."""
        self._unwrapper.reset(start_counts)

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> DriveClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.torque_off()

    # ------------------------------------------------------------------ sending
    def _send(self, frame: can.Message) -> None:
        try:
            self._bus.send(frame)
        except (can.CanError, OSError) as err:
            self.counters.tx_errors += 1
            raise BusError(
                f"node {self._node}: bus refused frame id 0x{frame.arbitration_id:03X}: {err}"
            ) from err
        self.counters.tx += 1

    def send_setpoint(self, seq: int, torques_nm: Sequence[float]) -> tuple[int, ...]:
        """Send the n sub-period torques answering Feedback ``seq``.

        Parameters
        ----------
        seq : int
            Seq of the Feedback being answered (any int; sent mod 256).
        torques_nm : sequence of float
            u_1..u_n in N·m; ``n`` must match :meth:`configure` when it was called. Each is
            rounded half away from zero to int16 mN·m and saturated (counted in
            ``counters.torque_saturations``). n ≤ 3 goes in a classic frame, 4..14 in CAN FD.

        Returns
        -------
        tuple[int, ...]
            The mN·m values sent (what the drive plays out, before its own torque clamp).

        Raises
        ------
        FieldRangeError
            Wrong number of torques, or a NaN torque.
        BusError
            The bus refused the frame.
        """
        n = self._n
        if n is not None and len(torques_nm) != n:
            raise FieldRangeError("torques_nm", f"{len(torques_nm)} values, configured n = {n}")
        saturated = False
        values = []
        for torque in torques_nm:
            mnm, sat = torque_nm_to_mnm_sat(torque)
            values.append(mnm)
            saturated |= sat
        if saturated:
            self.counters.torque_saturations += 1
        sent = tuple(values)
        self._send(encode_setpoint(self._node, seq & 0xFF, sent))
        now = self._clock()
        last, self._last_setpoint_s = self._last_setpoint_s, now
        self._setpoints += 1
        self._unanswered = 0
        if last is not None:
            gap = now - last
            if gap >= self._stall_s or self._setpoints - self._stall_at > (
                    self._watchdog_periods or 0) + 2:
                self._stall_s, self._stall_at = gap, self._setpoints
        return sent

    @staticmethod
    def quantize_torques(torques_nm: Sequence[float]) -> tuple[float, ...]:
        """The torques as the drive will receive them, in N·m (no I/O).

        Each value is rounded half away from zero to whole mN·m and saturated to int16,
        exactly as :meth:`send_setpoint` sends it (before the drive's own torque clamp).

        Raises
        ------
        FieldRangeError
            A torque is NaN.
        """
        return tuple(torque_nm_to_mnm_sat(t)[0] * 0.001 for t in torques_nm)

    def send_heartbeat(self) -> None:
        """Send one HeartbeatHost (the drive faults if they stop; send at ~10 Hz).

        Raises
        ------
        BusError
            The bus refused the frame.
        """
        counter = self._hb_counter
        self._hb_counter = (counter + 1) & 0xFF
        self._send(encode(HeartbeatHost(counter), self._node))

    # ------------------------------------------------------------------ receiving
    def _classify(self, frame: can.Message) -> Message | None:
        """Count a frame; return its message if it is a drive→host frame of this node."""
        counters = self.counters
        arb = frame.arbitration_id
        if (
            frame.is_extended_id
            or frame.is_error_frame
            or frame.is_remote_frame
            or arb > 0x7FF
            or (arb >> 4) not in _KNOWN_FUNCTIONS
        ):
            counters.other_frames += 1
            return None
        if arb & 0xF != self._node:
            counters.foreign_node_frames += 1
            return None
        try:
            msg = decode(frame)[1]
        except CrcError:
            counters.crc_errors += 1
            return None
        except FrameError:
            counters.bad_frames += 1
            return None
        counters.rx += 1
        if isinstance(msg, Status):
            counters.status += 1
            self.last_status = msg
        elif isinstance(msg, HeartbeatDrive):
            counters.heartbeats += 1
            self.last_heartbeat = msg
        elif isinstance(msg, MissReport):
            counters.miss_reports += 1
            self.last_miss_report = msg
        elif not isinstance(msg, Feedback):
            counters.ignored_frames += 1
            return None
        return msg

    def _recv(self, deadline: float, past_deadline: list[int]) -> can.Message | None:
        """The next frame, or None once ``deadline`` has passed and nothing is queued.

        Past the deadline, queued frames are still returned (without waiting) up to
        ``_MAX_FRAMES_PAST_DEADLINE``. A wait that expired while this process was not running
        (SIGSTOP, a VM stall) returns None although frames are queued: look once more.
        """
        clock = self._clock
        remaining = deadline - clock()
        if remaining <= 0.0:
            past_deadline[0] += 1
            if past_deadline[0] > _MAX_FRAMES_PAST_DEADLINE:
                return None
            remaining = 0.0
        try:
            frame = self._bus.recv(remaining)
            if frame is None and remaining > 0.0:
                frame = self._bus.recv(0.0)
        except (can.CanError, OSError) as err:
            raise BusError(f"node {self._node}: receive failed: {err}") from err
        return frame

    def _accept_feedback(self, fb: Feedback) -> bool:
        """Sequence check (module docstring); True if the Feedback is new and accepted."""
        last = self._last_fb_seq
        c = self.counters
        elapsed = 1
        if last is not None:
            seq = fb.seq
            step = (seq - last) & 0xFF
            if step == 0 or step >= 128:
                c.stale_feedback += 1
                if step == 0:
                    c.rejected_duplicate += 1
                else:
                    c.rejected_older += 1
                self._rejected()
                return False
            if step > _MAX_GAP:
                jump = self._jump_seq
                if jump is None or seq != (jump + 1) & 0xFF:
                    self._jump_seq = seq
                    c.rejected_jump += 1
                    self._rejected()
                    return False
                c.feedback_resyncs += 1
            c.lost_feedback += step - 1
            elapsed = step
        self._periods_elapsed = elapsed
        self._jump_seq = None
        self._last_fb_seq = fb.seq
        level = self._reject_level - self._reject_drain
        self._reject_level = level if level > 0.0 else 0.0
        return True

    def _rejected(self) -> None:
        self._reject_level += 1.0
        limit = self._reject_limit
        if limit is not None and self._reject_level >= limit:
            c = self.counters
            raise FeedbackIntegrityError(
                f"node {self._node}: Feedback id 0x{self._feedback_id:03X} carries frames"
                f" that do not move forward faster than the drive sends new ones"
                f" (rejected: {c.rejected_duplicate} duplicate, {c.rejected_older} older,"
                f" {c.rejected_jump} jump; {c.feedback} accepted): another sender on the bus"
                f" uses this node's Feedback identifier"
            )

    def _fault_code(self) -> int:
        status = self.last_status
        if status is not None and status.state == DriveState.FAULT:
            return status.fault_code
        return FaultCode.NONE

    def recv_feedback(self, timeout_s: float) -> Feedback:
        """Wait for this node's next Feedback.

        Interleaved Status and heartbeat frames are recorded (``last_status``,
        ``last_heartbeat``); frames failing the CRC, of other nodes, or with a stale seq are
        dropped and counted. The multi-turn position is updated (:attr:`position_counts`).

        Parameters
        ----------
        timeout_s : float
            Longest wait (s). With 0, frames already queued are still processed.

        Returns
        -------
        Feedback
            The decoded frame (``position_counts`` is the raw int32 wire value).

        Raises
        ------
        DriveFault
            A Status reports state FAULT, or the Feedback carries the FAULT flag (then
            ``fault_code`` is the last Status' code, or NONE if no Status told it yet).
        DriveTimeout
            No Feedback within ``timeout_s``.
        BusError
            The bus failed.
        """
        deadline = self._clock() + timeout_s
        past = [0]
        feedback_id = self._feedback_id
        while True:
            frame = self._recv(deadline, past)
            if frame is None:
                raise DriveTimeout(f"node {self._node}: no Feedback within {timeout_s} s")
            if frame.arbitration_id == feedback_id and not frame.is_extended_id:
                try:
                    fb = decode(frame)[1]
                except CrcError:
                    self.counters.crc_errors += 1
                    continue
                except FrameError:
                    self.counters.bad_frames += 1
                    continue
                assert isinstance(fb, Feedback)
                self.counters.rx += 1
                if not self._accept_feedback(fb):
                    continue
                self.counters.feedback += 1
                self._unanswered += 1
                self.last_feedback = fb
                self._unwrapper.update(fb.position_counts)
                if fb.flags & _FAULT_FLAG:
                    code = self._fault_code()
                    raise DriveFault(
                        f"node {self._node}: Feedback {fb.seq} flags FAULT: the drive latched "
                        f"{_fault_name(code)}" + self._stall_cause(code),
                        fault_code=code, missed=bool(fb.flags & _MISSED_FLAG),
                    )
                if self._supervising and not fb.flags & _ENABLED_FLAG:
                    raise DriveStateLost(
                        f"node {self._node}: drive left ENABLED (Feedback {fb.seq} without the "
                        f"ENABLED flag; the host did not disable it)", reason="drive_disabled")
                return fb
            msg = self._classify(frame)
            if isinstance(msg, Status):
                if msg.state == DriveState.FAULT:
                    raise DriveFault(
                        f"node {self._node}: drive FAULT: the drive latched "
                        f"{_fault_name(msg.fault_code)}" + self._stall_cause(msg.fault_code),
                        fault_code=msg.fault_code,
                    )
                if self._supervising:
                    self._supervise_status(msg)

    def _supervise_status(self, msg: Status) -> None:
        """A Status during the run: a reply to a Command this host did not send, or a state
        other than ENABLED, ends the run (docs/supervision.md)."""
        if (msg.reply_opcode == Opcode.ENABLE and msg.token == self._token
                and msg.state == DriveState.ENABLED):
            return  # a late duplicate of our own ENABLE's reply
        if msg.reply_opcode != 0:
            op = (Opcode(msg.reply_opcode).name if msg.reply_opcode in _OPCODE_NAMES
                  else f"opcode {msg.reply_opcode}")
            raise DriveStateLost(
                f"node {self._node}: another client on the bus sent this drive {op} (token "
                f"{msg.token}; drive now {_state_name(msg.state)})", reason="foreign_command")
        if msg.state != DriveState.ENABLED:
            raise DriveStateLost(
                f"node {self._node}: drive left ENABLED (Status: {_state_name(msg.state)})",
                reason="drive_disabled")

    def _stall_cause(self, code: int) -> str:
        """Why the drive latched ``code``: for a watchdog or a lost host heartbeat, this
        host's own stall when it explains the fault (Feedbacks left unanswered, or a gap
        between setpoints on its clock, longer than the watchdog); else the generic hint."""
        wd, period_s = self._watchdog_periods, self._period_s
        if code in (FaultCode.WATCHDOG, FaultCode.HOST_HEARTBEAT_LOST) and wd and period_s:
            recent = self._setpoints - self._stall_at <= wd + 2
            if self._unanswered >= wd:
                what = f"answered none of the last {self._unanswered} Feedbacks"
            elif recent and self._stall_s > wd * period_s:
                what = f"stalled {self._stall_s * 1e3:.1f} ms between two setpoints"
            elif code == FaultCode.WATCHDOG and self._last_setpoint_s is not None:
                return (f": this host answered the Feedbacks (the longest gap between its last "
                        f"setpoints {self._stall_s * 1e3:.1f} ms, the watchdog "
                        f"{wd * period_s * 1e3:.0f} ms): its setpoints were lost or came after "
                        "the deadline on the way (the transport, or a slow adapter)")
            else:
                return _fault_hint(code)
            return (f": the cause is this host, which {what}, longer than the drive's watchdog "
                    f"of {wd} periods ({wd * period_s * 1e3:.0f} ms) (an overloaded machine, or "
                    "a control thread without real-time priority: [timing] realtime_priority; "
                    "a larger watchdog_periods tolerates more)")
        return _fault_hint(code)

    @property
    def supervising(self) -> bool:
        """True from a successful :meth:`enable` to :meth:`torque_off`: every Feedback must
        carry ENABLED and no other client may command this drive."""
        return self._supervising

    def discard_backlog(self, max_frames: int = _MAX_BACKLOG) -> int:
        """Discard, without waiting, every frame already queued (at most ``max_frames``): what
        arrived while this host was busy before its bring-up (a recorder starting, a flooded
        bus) is older than any request it will send, and a reply queued behind it would wait
        out its deadline. Returns (and counts) the frames discarded."""
        n = 0
        try:
            while n < max_frames and self._bus.recv(0.0) is not None:
                n += 1
        except (can.CanError, OSError) as err:
            raise BusError(f"node {self._node}: receive failed: {err}") from err
        self.counters.backlog_discarded += n
        return n

    def wait_heartbeat(self, timeout_s: float, *, skip_boot: bool = True) -> HeartbeatDrive:
        """Wait for the drive's next heartbeat (the way to find out a drive is there).

        Feedback frames received meanwhile are counted in ``skipped_feedback``; Status
        frames are recorded. A faulted drive still answers (reset it with :meth:`reset_fault`).

        Parameters
        ----------
        timeout_s : float
            Longest wait (s).
        skip_boot : bool
            Pass over heartbeats that report state BOOT (the drive refuses commands until it
            has booted), so a returned heartbeat means the drive is ready for :meth:`configure`.

        Raises
        ------
        DriveTimeout
            No heartbeat within ``timeout_s``.
        """
        deadline = self._clock() + timeout_s
        past = [0]
        while True:
            frame = self._recv(deadline, past)
            if frame is None:
                raise DriveTimeout(f"node {self._node}: no heartbeat within {timeout_s} s")
            msg = self._classify(frame)
            if isinstance(msg, HeartbeatDrive):
                if skip_boot and msg.state == DriveState.BOOT:
                    continue
                return msg
            if isinstance(msg, Feedback):
                self.counters.skipped_feedback += 1

    # ------------------------------------------------------------------ commands
    def _next_token(self) -> int:
        self._token = self._token % 255 + 1  # 1..255; 0 never used
        return self._token

    def _command(self, command: Command, timeout_s: float, *, raise_on_fault: bool) -> Status:
        """Send a Command and wait for the Status echoing its opcode and token."""
        self._send(encode(command, self._node))
        deadline = self._clock() + timeout_s
        past = [0]
        opcode, token = command.opcode, command.token
        while True:
            frame = self._recv(deadline, past)
            if frame is None:
                raise DriveTimeout(
                    f"node {self._node}: no reply to {Opcode(opcode).name} (token {token})"
                    f" within {timeout_s} s (is the drive powered and on this bus at its "
                    "bitrate? On an overloaded machine an emulator may simply be starved: "
                    "[drive] heartbeat_timeout_s lengthens this wait)"
                )
            msg = self._classify(frame)
            if isinstance(msg, Status):
                if msg.reply_opcode == opcode and msg.token == token:
                    return msg
                if raise_on_fault and msg.state == DriveState.FAULT:
                    raise DriveFault(
                        f"node {self._node}: drive FAULT {_fault_name(msg.fault_code)}"
                        f" while waiting for the {Opcode(opcode).name} reply",
                        fault_code=msg.fault_code,
                    )
            elif isinstance(msg, Feedback):
                self.counters.skipped_feedback += 1

    def _checked(self, opcode: Opcode, status: Status) -> Status:
        if status.result != Result.OK:
            name = Result(status.result).name if status.result in _RESULT_NAMES else status.result
            raise DriveRefused(
                f"node {self._node}: {opcode.name} refused: {name}"
                f" (drive state {_state_name(status.state)})",
                result_code=status.result,
            )
        return status

    def configure(
        self,
        period_s: float,
        n: int,
        torque_limit_nm: float,
        watchdog_periods: int,
        timeout_s: float = 0.5,
    ) -> Status:
        """Configure period, sub-period count, torque limit and watchdog (drive DISABLED).

        Parameters
        ----------
        period_s : float
            Control period T (s); sent as whole µs, 1..65535.
        n : int
            Setpoints per period, 1..14.
        torque_limit_nm : float
            Drive-side clamp (N·m); sent as mN·m, 1..32767.
        watchdog_periods : int
            Consecutive misses that fault the drive, 1..255.
        timeout_s : float
            Longest wait for the Status reply.

        Returns
        -------
        Status
            The drive's reply.

        Raises
        ------
        FieldRangeError
            An argument outside the range above (nothing is sent).
        DriveRefused
            The drive refused (``result_code`` WRONG_STATE or BAD_ARGUMENT).
        DriveFault
            The drive reported a fault meanwhile.
        DriveTimeout
            No reply within ``timeout_s``.
        """
        period_us = round(period_s * 1e6)
        if not 1 <= period_us <= 0xFFFF:
            raise FieldRangeError("period_s", f"{period_s!r} s not in 1 µs .. 65.535 ms")
        if not 1 <= n <= MAX_N:
            raise FieldRangeError("n", f"{n!r} not in 1..{MAX_N}")
        limit_mnm, saturated = torque_nm_to_mnm_sat(torque_limit_nm)
        if saturated or limit_mnm < 1:
            raise FieldRangeError(
                "torque_limit_nm", f"{torque_limit_nm!r} N·m not in 0.001..32.767"
            )
        if not 1 <= watchdog_periods <= 0xFF:
            raise FieldRangeError("watchdog_periods", f"{watchdog_periods!r} not in 1..255")
        command = Command(
            Opcode.CONFIGURE, self._next_token(), period_us, n, watchdog_periods, limit_mnm
        )
        status = self._checked(
            Opcode.CONFIGURE, self._command(command, timeout_s, raise_on_fault=True)
        )
        self._period_s = period_us * 1e-6
        self._n = n
        self._torque_limit_nm = limit_mnm * 1e-3
        self._watchdog_periods = watchdog_periods
        self._configured = command
        return status

    def verify_configuration(self, timeout_s: float = 0.5) -> HeartbeatDrive:
        """Wait for the next heartbeat and check it carries what :meth:`configure` sent.

        Trust, but verify: a drive that acknowledged CONFIGURE must then report the same
        period, n, watchdog and torque limit in its heartbeat.

        Raises
        ------
        DriveRefused
            The heartbeat shows another configuration (both are named), or nothing was
            configured yet.
        DriveTimeout
            No heartbeat within ``timeout_s``.
        """
        sent = self._configured
        if sent is None:
            raise DriveRefused(f"node {self._node}: verify_configuration before configure")
        hb = self.wait_heartbeat(timeout_s)
        wanted = (sent.period_us, sent.n, sent.watchdog_periods, sent.torque_limit_mnm)
        got = (hb.period_us, hb.n, hb.watchdog_periods, hb.torque_limit_mnm)
        if got != wanted:
            raise DriveRefused(
                f"node {self._node}: drive reports (period_us, n, watchdog_periods, "
                f"torque_limit_mnm) = {got} after CONFIGURE {wanted}"
            )
        return hb

    def enable(self, timeout_s: float = 0.5) -> Status:
        """Enable torque (DISABLED → ENABLED); feedback sequence tracking restarts.

        Raises
        ------
        DriveRefused, DriveFault, DriveTimeout
            As for :meth:`configure`.
        """
        command = Command(Opcode.ENABLE, self._next_token())
        # The drive sends a MissReport with every heartbeat (just before it): the last one
        # before ENABLE is this run's baseline (a drive misses nothing while disabled).
        self._miss_base = self.last_miss_report
        status = self._checked(
            Opcode.ENABLE, self._command(command, timeout_s, raise_on_fault=True)
        )
        self._restart_tracking()
        self._supervising = True
        return status

    def reset_fault(self, timeout_s: float = 0.5) -> Status:
        """Clear a latched fault (FAULT → DISABLED); feedback sequence tracking restarts.

        Raises
        ------
        DriveRefused
            The drive refused (e.g. the fault condition persists).
        DriveTimeout
            No reply within ``timeout_s``.
        """
        command = Command(Opcode.FAULT_RESET, self._next_token())
        status = self._checked(
            Opcode.FAULT_RESET, self._command(command, timeout_s, raise_on_fault=False)
        )
        self._restart_tracking()
        return status

    def torque_off(self, timeout_s: float = 0.05, attempts: int = 2) -> bool:
        """Remove torque, best effort: never raises, even on a dead bus.

        Sends TORQUE_OFF up to ``attempts`` times, each waiting ``timeout_s`` for the reply.

        Returns
        -------
        bool
            True if the drive acknowledged and reports a state without torque
            (DISABLED, FAULT or BOOT); False otherwise.
        """
        self._supervising = False
        for _ in range(max(1, attempts)):
            try:
                status = self._command(
                    Command(Opcode.TORQUE_OFF, self._next_token()), timeout_s, raise_on_fault=False
                )
            except Exception:  # best effort on every exit path: never raise from here
                continue
            if status.state != DriveState.ENABLED:
                return True
        return False


_FAULT_NAMES = frozenset(int(v) for v in FaultCode)
_RESULT_NAMES = frozenset(int(v) for v in Result)
_STATE_NAMES = frozenset(int(v) for v in DriveState)
_OPCODE_NAMES = frozenset(int(v) for v in Opcode)


_FAULT_HINTS = {
    int(FaultCode.WATCHDOG): (
        ": the drive got no setpoint for [drive] watchdog_periods periods in a row, so the "
        "host fell behind (an overloaded machine, or a control thread without real-time "
        "priority: [timing] realtime_priority; a larger watchdog_periods tolerates more)"),
    int(FaultCode.HOST_HEARTBEAT_LOST): (
        ": the host's 10 Hz heartbeat stopped reaching the drive (the host process stalled, "
        "or the transport dropped it)"),
}


def _fault_hint(code: int) -> str:
    """The likely cause of a fault the host can do something about ('' for the others)."""
    return _FAULT_HINTS.get(code, "")


def _fault_name(code: int) -> str:
    return FaultCode(code).name if code in _FAULT_NAMES else f"code {code}"


def _state_name(state: int) -> str:
    return DriveState(state).name if state in _STATE_NAMES else f"{state}"
