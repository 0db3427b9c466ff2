"""The drive firmware: state machine, double-buffered playout, watchdog, torque limit.

:class:`DriveFirmware` is pure: no I/O and no clock. The pacing layer
(:mod:`firmware_sim.emulator`) hands it every received frame (:meth:`DriveFirmware.on_frame`)
and calls :meth:`DriveFirmware.on_period_boundary` at every boundary ``t_i = iT``; both return
the frames to transmit. Timing contract (``docs/architecture.md``, ``drivers/PROTOCOL.md``):

- At boundary ``iT`` the drive advances the plant over ``[(i-1)T, iT)`` with the sub-period
  torques latched for that period (``u_j`` held on the j-th ``T/n`` sub-interval), latches the
  encoder count ``y(i)``, then latches its double buffer for ``[iT, (i+1)T)``: the setpoint with
  ``seq = (i-1) mod 256`` (the answer to Feedback ``i-1``) if it arrived valid and in time,
  otherwise the last sub-period value held over the whole period (a *miss*). Feedback ``i``
  reports ``y(i)`` and that decision (``applied_seq``, MISSED, TORQUE_CLAMPED,
  ``consecutive_misses`` including this period). So the setpoint answering Feedback ``i`` acts
  over ``[(i+1)T, (i+2)T)``: a delay of ``d = 2`` periods in Mizuno's eq. (6).
- A setpoint is *expected* for the period starting at boundary ``i`` only if Feedback ``i-1`` was
  sent with the ENABLED flag; only expected periods can miss. ``expected == applied + misses``.
- Every miss has one cause (``drivers/PROTOCOL.md``, "Miss attribution"): *drive stalled* when
  the pacing layer says the host did not get its full budget because the drive itself was late
  (``on_period_boundary(drive_stalled=True)``), else *transport* when a setpoint frame of this
  node failed its CRC or length in the window, or the pacing layer reported a loss
  (:meth:`DriveFirmware.note_transport_loss`), else *host late*.
  ``misses == misses_host_late + misses_drive_stalled + misses_transport``. A MissReport with the
  three goes out before the Feedback of every missed period and with every heartbeat.
- After ``watchdog_periods`` consecutive misses the drive faults (WATCHDOG): torque off, latched
  until FAULT_RESET. A drive-stalled miss neither counts toward the watchdog nor resets it (the
  drive's own lateness is not evidence that the host is gone). DISABLED, FAULT and BOOT play
  zero torque.
- With ``encoder_jump_limit_counts`` set, two consecutive latched encoder counts that differ by
  more than it (an implausible jump: a glitch, not motion) fault the drive (ENCODER) at that
  boundary; the Feedback still reports the latched count (``drivers/PROTOCOL.md``,
  "Encoder glitches"). Off by default.
- Every Command gets a Status reply; a command not allowed in the current state is refused with
  ``Result.WRONG_STATE`` and changes nothing; out-of-range arguments get ``Result.BAD_ARGUMENT``.

Every setpoint frame addressed to this node ends in exactly one counter::

    setpoints_rx == accepted + crc_errors + length_errors + duplicates + stale + late + ignored
    accepted == applied + discarded + (1 if a setpoint is buffered else 0)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol

import can

from drivers.errors import FrameError, ParameterError
from drivers.protocol import (
    HEARTBEAT_PERIOD_S,
    MAX_N,
    MAX_NODE_ID,
    SETPOINT_CLASSIC_SLOTS,
    SETPOINT_FD_SLOTS,
    Command,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    FrameLengths,
    Function,
    HeartbeatDrive,
    HeartbeatHost,
    MissReport,
    Opcode,
    Result,
    Setpoint,
    Status,
    decode,
    encode,
    split_id,
)
from drivers.units import COUNTS_PER_REV, wrap_int32
from firmware_sim.faults import FOREIGN_TOKEN

__all__ = [
    "MAX_N",
    "MAX_PERIOD_US",
    "MAX_WATCHDOG_PERIODS",
    "MIN_PERIOD_US",
    "DriveFirmware",
    "EncoderPlant",
    "FirmwareCounters",
    "OutputEncoder",
    "PlantFactory",
]

# MAX_N (largest n per period: a 32-byte CAN FD SetpointFD frame) is drivers.protocol's,
# re-exported here for existing imports.

# Setpoint frame function -> (data length, torque slots), from the protocol module.
_SETPOINT_FRAMES: dict[int, tuple[int, int]] = {
    Function.SETPOINT: (FrameLengths.SETPOINT, SETPOINT_CLASSIC_SLOTS),
    Function.SETPOINT_FD: (FrameLengths.SETPOINT_FD, SETPOINT_FD_SLOTS),
}
_FN_COMMAND = int(Function.COMMAND)
_FN_HEARTBEAT_HOST = int(Function.HEARTBEAT_HOST)


#: The periods (whole µs) and watchdog lengths CONFIGURE accepts; the host checks its
#: configuration against these before it connects.
MIN_PERIOD_US = 100
MAX_PERIOD_US = 65_535
MAX_WATCHDOG_PERIODS = 255
# FeedbackFlags as plain ints on the per-period path (IntFlag arithmetic is slow).
_F_ENABLED = int(FeedbackFlags.ENABLED)
_F_CLAMPED = int(FeedbackFlags.TORQUE_CLAMPED)
_F_FAULT = int(FeedbackFlags.FAULT)
_F_MISSED = int(FeedbackFlags.MISSED)
_FLAGS = tuple(FeedbackFlags(v) for v in range(16))


class EncoderPlant(Protocol):
    """What the firmware needs from the motor: play one period, read the encoder."""

    def advance(self, torques_nm: Sequence[float]) -> object:
        """Hold ``torques_nm[j]`` over the j-th of the n sub-intervals of one period."""
        ...

    def encoder_counts(self) -> int:
        """The multi-turn encoder count now (unbounded Python int)."""
        ...


PlantFactory = Callable[[float, int], EncoderPlant]
"""Builds a plant for ``(period_s, n)``; lets CONFIGURE change the period or n."""


class _OutputPlant(Protocol):
    def advance(self, u: Sequence[float]) -> float: ...

    def output(self) -> float: ...


class OutputEncoder:
    """Give a plant with a scalar output (``LtiPlant``) an encoder.

    ``encoder_counts() = floor(output() * counts_per_unit)`` (as ``MotorPlant`` does), so an
    LTI plant whose output is an angle in rad reads like the DMB1045's 655,360 counts/rev
    encoder.

    Parameters
    ----------
    plant : object with ``advance(u) -> float`` and ``output() -> float``
        The plant, e.g. :class:`firmware_sim.plant.LtiPlant`.
    counts_per_unit : float
        Encoder counts per unit of the plant output (default: counts per rad).
    """

    def __init__(
        self, plant: _OutputPlant, counts_per_unit: float = COUNTS_PER_REV / (2.0 * math.pi)
    ) -> None:
        self.plant = plant
        self.counts_per_unit = counts_per_unit

    def advance(self, torques_nm: Sequence[float]) -> object:
        """Advance the wrapped plant by one period."""
        return self.plant.advance(torques_nm)

    def encoder_counts(self) -> int:
        """The output quantised to whole counts (floor)."""
        return math.floor(self.plant.output() * self.counts_per_unit)


@dataclass
class FirmwareCounters:
    """What the firmware counted; see the module docstring for the identities."""

    periods: int = 0
    """Period boundaries processed (one Feedback each)."""
    expected: int = 0
    """Periods that needed a setpoint (the previous Feedback was sent ENABLED)."""
    applied: int = 0
    """Expected periods played from a fresh, valid setpoint."""
    misses: int = 0
    """Expected periods without one (the last value held): ``expected == applied + misses``."""
    misses_host_late: int = 0
    """Misses with no valid setpoint within the host's budget (measured from the real send)."""
    misses_drive_stalled: int = 0
    """Misses because the drive itself was late (not counted toward the watchdog)."""
    misses_transport: int = 0
    """Misses with a lost or corrupt frame of this period on the transport."""
    watchdog_count: int = 0
    """Consecutive misses counted toward the watchdog (drive-stalled ones excluded)."""
    consecutive_misses: int = 0
    max_consecutive_misses: int = 0
    setpoints_rx: int = 0
    """Setpoint frames (classic or FD) addressed to this node."""
    accepted: int = 0
    """Valid, in-time setpoints put in the buffer."""
    discarded: int = 0
    """Buffered setpoints dropped because torque was removed before they could play."""
    crc_errors: int = 0
    length_errors: int = 0
    """Wrong frame length, or a classic Setpoint while n > 3."""
    duplicates: int = 0
    """A second setpoint for a period that already has one (even with other content)."""
    stale: int = 0
    """A seq that answers neither the last Feedback nor the one before."""
    late: int = 0
    """The answer to the previous Feedback, arriving after its period had started (a miss)."""
    ignored: int = 0
    """Setpoints while no setpoint was expected (not enabled)."""
    clamped: int = 0
    """Latched setpoints with at least one value beyond the torque limit."""
    commands_rx: int = 0
    refused_state: int = 0
    refused_argument: int = 0
    command_errors: int = 0
    """Command frames that failed to decode (no reply possible)."""
    host_heartbeats: int = 0
    other_frames: int = 0
    """Frames for other nodes or of drive-to-host types (not for us)."""
    faults: int = 0
    encoder_glitches: int = 0
    encoder_jumps: int = 0
    """Implausible encoder jumps detected (each faulted the drive with ENCODER)."""

    def as_dict(self) -> dict[str, int]:
        """All counters by name."""
        return asdict(self)

    def misses_by_cause(self) -> dict[str, int]:
        """The misses split by cause (their sum is ``misses``)."""
        return {"host_late": self.misses_host_late, "emulator_stall": self.misses_drive_stalled,
                "transport": self.misses_transport}


class DriveFirmware:
    """The drive firmware as a pure state machine (see the module docstring).

    Parameters
    ----------
    node_id : int
        CAN node id 0..15.
    plant : EncoderPlant
        The motor (``MotorPlant``, or ``OutputEncoder(LtiPlant(...))``), built for ``period_s``
        and ``n``.
    period_s : float
        Control period T in s.
    n : int
        Sub-period setpoints per period, 1..14.
    torque_limit_nm : float
        Clamp applied to every received torque, N·m.
    watchdog_periods : int
        Consecutive misses that fault the drive (>= 1).
    faults : FaultInjector or None
        Firmware-side fault injection (encoder glitches, a drive fault at a time, bus-off).
    plant_factory : PlantFactory or None
        Used when CONFIGURE changes the period or n: the plant is rebuilt for the new T/n and
        takes over the old one's state (angle, velocity; or the LTI state vector), so the
        encoder does not jump. Without it such a CONFIGURE is refused with BAD_ARGUMENT.
    max_torque_limit_nm : float
        Largest torque limit CONFIGURE accepts.
    host_heartbeat_timeout_s : float or None
        If set, an ENABLED drive that has not received a HeartbeatHost for longer than this
        (control time, counted from ENABLE or the last heartbeat) faults with
        HOST_HEARTBEAT_LOST. Off by default (hosts are not required to send heartbeats).
    encoder_jump_limit_counts : int or None
        If set, a latched encoder count differing from the previous one by more than this
        faults the drive with ENCODER (a plausibility check: choose it above the largest
        motion per period). Off by default.
    """

    def __init__(
        self,
        node_id: int,
        plant: EncoderPlant,
        *,
        period_s: float,
        n: int,
        torque_limit_nm: float,
        watchdog_periods: int,
        faults: FaultInjectorLike | None = None,
        plant_factory: PlantFactory | None = None,
        max_torque_limit_nm: float = 32.767,
        host_heartbeat_timeout_s: float | None = None,
        encoder_jump_limit_counts: int | None = None,
    ) -> None:
        if not 0 <= node_id <= MAX_NODE_ID:
            raise ParameterError(f"node_id must be 0..{MAX_NODE_ID}, got {node_id}")
        if not 1 <= n <= MAX_N:
            raise ParameterError(f"n must be 1..{MAX_N}, got {n}")
        if not period_s > 0.0:
            raise ParameterError(f"period_s must be > 0, got {period_s}")
        if not 1 <= watchdog_periods <= 255:
            raise ParameterError(f"watchdog_periods must be 1..255, got {watchdog_periods}")
        if encoder_jump_limit_counts is not None and encoder_jump_limit_counts < 1:
            raise ParameterError(
                f"encoder_jump_limit_counts must be >= 1, got {encoder_jump_limit_counts}"
            )
        self.encoder_jump_limit_counts = encoder_jump_limit_counts
        self._last_counts: int | None = None  # encoder count latched at the last boundary
        self.node_id = node_id
        self.plant = plant
        self.plant_factory = plant_factory
        self.faults = faults
        self.max_torque_limit_mnm = round(max_torque_limit_nm * 1000.0)
        self.period_s = float(period_s)
        self.n = int(n)
        self.torque_limit_mnm = round(torque_limit_nm * 1000.0)
        self.watchdog_periods = int(watchdog_periods)
        self.host_heartbeat_timeout_s = host_heartbeat_timeout_s
        self._host_heartbeat_s = 0.0  # control time of the last HeartbeatHost (or ENABLE)
        self.counters = FirmwareCounters()
        self.state = DriveState.BOOT
        self.fault_code = FaultCode.NONE
        self.time_s = 0.0
        """Control time of the last boundary, s (sum of the periods so far)."""
        self._k = -1  # index of the last boundary processed
        self._noise_restart = False  # restart the plant's encoder noise at the next boundary
        self._k_base = 0  # boundary index and time where the current period started to apply
        self._time_base_s = 0.0
        self._active_nm: list[float] = [0.0] * self.n  # torques for the period now playing
        self._hold_nm = 0.0  # last sub-period value played
        self._cut_from_j: int | None = None  # torque removed from this sub-interval on
        self._expect_seq: int | None = None  # seq of the setpoint for the next period
        self._pending: tuple[list[float], int, bool] | None = None  # (torques, seq, clamped)
        self._window_open = True
        self._last_applied_seq = 0
        self._prev_applied_seq: int | None = None  # seq latched at the previous boundary
        self._status_dirty = False
        self._transport_suspect = False  # a bad or lost frame in this period's window
        self._bus_off = False
        self._heartbeat_counter = 0
        self._heartbeat_every = self._heartbeat_periods()
        self.last_feedback: Feedback | None = None
        self.applied_torques_nm: tuple[float, ...] = tuple(self._active_nm)
        """Torques latched for the period that started at the last boundary, N·m."""

    # ------------------------------------------------------------------ inspection
    @property
    def period_index(self) -> int:
        """Index i of the last boundary processed (-1 before boot)."""
        return self._k

    @property
    def setpoint_ready(self) -> bool:
        """Whether the setpoint for the next period is buffered (lockstep may advance now)."""
        return self._pending is not None

    @property
    def setpoint_expected(self) -> bool:
        """Whether the next boundary needs a setpoint (the last Feedback was sent ENABLED)."""
        return self._expect_seq is not None

    @property
    def bus_off(self) -> bool:
        """Whether the CAN controller is in bus-off (set by fault injection)."""
        return self._bus_off

    def check_counters(self) -> None:
        """Raise AssertionError if the counter identities of the module docstring fail."""
        c = self.counters
        rejected = c.crc_errors + c.length_errors + c.duplicates + c.stale + c.late + c.ignored
        assert c.setpoints_rx == c.accepted + rejected, c
        assert c.accepted == c.applied + c.discarded + (self._pending is not None), c
        assert c.expected == c.applied + c.misses, c
        assert c.misses == c.misses_host_late + c.misses_drive_stalled + c.misses_transport, c

    # ------------------------------------------------------------------ frames in
    def close_window(self) -> None:
        """The deadline of the current period passed: a setpoint for it arriving now is late.

        Real-time pacing calls this at ``(i+1)T - guard``; without it the window closes at the
        boundary.
        """
        self._window_open = False

    def note_transport_loss(self) -> None:
        """The pacing layer lost a frame of this period (an injected drop or corruption of the
        setpoint, or of the Feedback it answers): a miss now is the transport's."""
        self._transport_suspect = True

    def on_frame(self, frame: can.Message, offset_s: float = 0.0) -> list[can.Message]:
        """Handle one received frame; return the frames to send (a Status for a Command).

        Parameters
        ----------
        frame : can.Message
            The received frame.
        offset_s : float
            Time since the last boundary when it arrived; a torque removal (TORQUE_OFF) takes
            effect from the sub-interval containing it.
        """
        function, node_id = split_id(frame.arbitration_id)
        if frame.is_extended_id or node_id != self.node_id or frame.is_remote_frame:
            self.counters.other_frames += 1
            return []
        layout = _SETPOINT_FRAMES.get(function)
        if layout is not None:
            self._on_setpoint(frame, layout)
            return []
        if function == _FN_COMMAND:
            try:
                _, msg = decode(frame)
            except FrameError:
                self.counters.command_errors += 1
                return []
            if not isinstance(msg, Command):  # pragma: no cover - decode maps ids to types
                self.counters.command_errors += 1
                return []
            return self._on_command(msg, offset_s)
        if function == _FN_HEARTBEAT_HOST:
            try:
                _, hb = decode(frame)
            except FrameError:
                self.counters.command_errors += 1
                return []
            if isinstance(hb, HeartbeatHost):
                self.counters.host_heartbeats += 1
                self._host_heartbeat_s = self.time_s
            return []
        self.counters.other_frames += 1
        return []

    def _on_setpoint(self, frame: can.Message, layout: tuple[int, int]) -> None:
        c = self.counters
        c.setpoints_rx += 1
        length, slots = layout
        if len(frame.data) != length or slots < self.n:
            c.length_errors += 1
            self._transport_suspect = True
            return
        try:
            _, msg = decode(frame)
        except FrameError:
            c.crc_errors += 1
            self._transport_suspect = True
            return
        if not isinstance(msg, Setpoint):  # pragma: no cover - decode maps ids to types
            c.crc_errors += 1
            return
        expect = self._expect_seq
        if expect is None or self.state != DriveState.ENABLED:
            c.ignored += 1
            return
        seq = msg.seq
        if seq == expect:
            if self._pending is not None:
                c.duplicates += 1
            elif not self._window_open:
                c.late += 1
            else:
                torques, clamped = self._clamp(msg.torques_mnm[: self.n])
                self._pending = (torques, seq, clamped)
                c.accepted += 1
        elif seq == (expect - 1) & 0xFF:
            if self._prev_applied_seq == seq:
                c.duplicates += 1
            else:
                c.late += 1
        else:
            c.stale += 1

    def _clamp(self, torques_mnm: Sequence[int]) -> tuple[list[float], bool]:
        limit = self.torque_limit_mnm
        clamped = False
        out: list[float] = []
        for t in torques_mnm:
            if t > limit:
                t, clamped = limit, True
            elif t < -limit:
                t, clamped = -limit, True
            out.append(t * 0.001)
        return out, clamped

    def _on_command(self, cmd: Command, offset_s: float) -> list[can.Message]:
        c = self.counters
        c.commands_rx += 1
        op = int(cmd.opcode)
        state = self.state
        result = Result.OK
        if op == Opcode.ENABLE:
            if state == DriveState.DISABLED:
                self._host_heartbeat_s = self.time_s
                c.watchdog_count = 0
                self._set_state(DriveState.ENABLED)
                self._noise_restart = True
            elif state != DriveState.ENABLED:
                result = Result.WRONG_STATE
        elif op == Opcode.TORQUE_OFF:
            # Always accepted: removing torque is never refused.
            if state == DriveState.ENABLED:
                self._remove_torque(offset_s)
                self._set_state(DriveState.DISABLED)
        elif op == Opcode.FAULT_RESET:
            if state == DriveState.FAULT and not self._bus_off:
                self.fault_code = FaultCode.NONE
                c.consecutive_misses = 0
                c.watchdog_count = 0
                self._set_state(DriveState.DISABLED)
            else:
                result = Result.WRONG_STATE
        elif op == Opcode.CONFIGURE:
            if state != DriveState.DISABLED:
                result = Result.WRONG_STATE
            else:
                result = self._configure(cmd)
        else:
            result = Result.BAD_ARGUMENT
        if result == Result.WRONG_STATE:
            c.refused_state += 1
        elif result == Result.BAD_ARGUMENT:
            c.refused_argument += 1
        self._status_dirty = False  # the reply carries the new state
        return [self._status(reply_opcode=op & 0xFF, token=cmd.token, result=result)]

    def _configure(self, cmd: Command) -> Result:
        period_us, n = int(cmd.period_us), int(cmd.n)
        wd, limit = int(cmd.watchdog_periods), int(cmd.torque_limit_mnm)
        if not (
            MIN_PERIOD_US <= period_us <= MAX_PERIOD_US
            and 1 <= n <= MAX_N
            and 1 <= wd <= MAX_WATCHDOG_PERIODS
        ):
            return Result.BAD_ARGUMENT
        if not 1 <= limit <= self.max_torque_limit_mnm:
            return Result.BAD_ARGUMENT
        period_s = period_us * 1e-6
        if n != self.n or abs(period_s - self.period_s) > 1e-9:
            if self.plant_factory is None:
                return Result.BAD_ARGUMENT
            new_plant = self.plant_factory(period_s, n)
            carry_state(self.plant, new_plant)
            self.plant = new_plant
            if self._k >= 0:  # the next boundary is one new period after the last one
                self._time_base_s, self._k_base = self.time_s, self._k
            self.period_s, self.n = period_s, n
            self._active_nm = [0.0] * n
            self._heartbeat_every = self._heartbeat_periods()
        self.watchdog_periods = wd
        self.torque_limit_mnm = limit
        return Result.OK

    # ------------------------------------------------------------------ boundary
    def on_period_boundary(self, *, drive_stalled: bool = False) -> list[can.Message]:
        """Process the boundary ``t_i = iT``; return [Status on change], [MissReport on a miss],
        Feedback, [MissReport, heartbeat].

        Parameters
        ----------
        drive_stalled : bool
            The pacing layer was late itself: the host did not get its full budget for the
            setpoint due now. A miss here is the drive's, not the host's (module docstring).

        See the module docstring for the order of events.
        """
        c = self.counters
        out: list[can.Message] = []
        self._k += 1
        k = self._k
        if k > 0:
            self.plant.advance(self.torques_to_play())
            # t_k = t_base + (k - k_base) T: exact nominal instants, no accumulated rounding.
            self.time_s = self._time_base_s + (k - self._k_base) * self.period_s
        self._cut_from_j = None
        faults = self.faults
        if self.state == DriveState.BOOT:
            self._set_state(DriveState.DISABLED)
        if faults is not None:
            bus_off = faults.bus_off_at(self.time_s)
            if bus_off and not self._bus_off:
                self._bus_off = True
                if self.state == DriveState.ENABLED:
                    self._fault(FaultCode.BUS_OFF)
            elif self._bus_off and not bus_off:
                self._bus_off = False
                self._status_dirty = True  # tell the host what happened while off the bus
            if faults.drive_fault_due(self.time_s) and self.state != DriveState.FAULT:
                self._fault(FaultCode.INJECTED)
            if faults.foreign_torque_off_due(self.time_s):
                # Another tool on the bus disables the drive; its Status reply goes out first.
                out += self._on_command(Command(Opcode.TORQUE_OFF, FOREIGN_TOKEN), 0.0)
        hb_timeout = self.host_heartbeat_timeout_s
        if (
            hb_timeout is not None
            and self.state == DriveState.ENABLED
            and self.time_s - self._host_heartbeat_s > hb_timeout + 1e-12
        ):
            self._fault(FaultCode.HOST_HEARTBEAT_LOST)
        if self._noise_restart:  # the first Feedback after enable reads noise draw 0
            self._noise_restart = False
            restart = getattr(self.plant, "restart_noise", None)
            if restart is not None:
                restart()
        counts = self.plant.encoder_counts()
        if faults is not None:
            glitch = faults.encoder_glitch(k)
            if glitch:
                c.encoder_glitches += 1
                counts += glitch
        jump_limit = self.encoder_jump_limit_counts
        if jump_limit is not None:
            last, self._last_counts = self._last_counts, counts
            if (
                last is not None
                and abs(counts - last) > jump_limit
                and self.state != DriveState.FAULT
            ):
                c.encoder_jumps += 1
                self._fault(FaultCode.ENCODER)
        c.periods += 1

        # Latch the double buffer for [iT, (i+1)T).
        flags = 0
        missed = False
        applied_seq = self._last_applied_seq
        pending, self._pending = self._pending, None
        self._prev_applied_seq = None
        if self._expect_seq is not None and self.state == DriveState.ENABLED:
            c.expected += 1
            if pending is not None:
                torques_nm, seq, clamped = pending
                self._active_nm = torques_nm
                self._hold_nm = torques_nm[-1]
                applied_seq = self._last_applied_seq = seq
                self._prev_applied_seq = seq
                c.applied += 1
                c.consecutive_misses = 0
                c.watchdog_count = 0
                if clamped:
                    c.clamped += 1
                    flags |= _F_CLAMPED
            else:
                missed = True
                c.misses += 1
                c.consecutive_misses += 1
                c.max_consecutive_misses = max(c.max_consecutive_misses, c.consecutive_misses)
                self._active_nm = [self._hold_nm] * self.n
                flags |= _F_MISSED
                if drive_stalled:
                    c.misses_drive_stalled += 1
                else:
                    if self._transport_suspect:
                        c.misses_transport += 1
                    else:
                        c.misses_host_late += 1
                    c.watchdog_count += 1
                    if c.watchdog_count >= self.watchdog_periods:
                        self._fault(FaultCode.WATCHDOG)
        elif pending is not None:
            c.discarded += 1
        if self.state != DriveState.ENABLED:
            self._active_nm = [0.0] * self.n
            self._hold_nm = 0.0
        self.applied_torques_nm = tuple(self._active_nm)

        enabled = self.state == DriveState.ENABLED
        if enabled:
            flags |= _F_ENABLED
        if self.state == DriveState.FAULT:
            flags |= _F_FAULT
        seq = k & 0xFF
        self._expect_seq = seq if enabled else None
        self._window_open = True
        self._transport_suspect = False
        fb = Feedback(
            seq=seq,
            position_counts=wrap_int32(counts),
            applied_seq=applied_seq,
            flags=_FLAGS[flags],
            consecutive_misses=min(c.consecutive_misses if missed else 0, 15),
        )
        self.last_feedback = fb
        if self._status_dirty:
            # A state change goes out before the Feedback that shows it, so a host learns
            # the fault code before it sees the FAULT flag.
            self._status_dirty = False
            out.append(self._status())
        if missed:
            out.append(self._miss_report())  # the host learns the cause with the MISSED flag
        out.append(encode(fb, self.node_id))
        if k % self._heartbeat_every == 0:
            # before the heartbeat: a host that waited for the heartbeat has the report too
            out.append(self._miss_report())
            out.append(self._heartbeat())
        return out

    # ------------------------------------------------------------------ helpers
    def _heartbeat_periods(self) -> int:
        return max(1, round(HEARTBEAT_PERIOD_S / self.period_s))

    def _set_state(self, state: DriveState) -> None:
        if state != self.state:
            self.state = state
            self._status_dirty = True
            if state != DriveState.ENABLED:
                self._expect_seq = None
                if self._pending is not None:
                    self._pending = None
                    self.counters.discarded += 1

    def _remove_torque(self, offset_s: float) -> None:
        j = int(offset_s / self.period_s * self.n) if offset_s > 0.0 else 0
        j = min(max(j, 0), self.n)
        self._cut_from_j = j if self._cut_from_j is None else min(self._cut_from_j, j)

    def _fault(self, code: FaultCode) -> None:
        self.fault_code = code
        self.counters.faults += 1
        self._remove_torque(0.0)
        self._active_nm = [0.0] * self.n
        self._hold_nm = 0.0
        self._set_state(DriveState.FAULT)
        self._status_dirty = True

    def power_down(self) -> None:
        """Remove torque now (an exit path): ENABLED becomes DISABLED, a fault stays latched."""
        if self.state == DriveState.ENABLED:
            self._remove_torque(0.0)
            self._set_state(DriveState.DISABLED)
        self._active_nm = [0.0] * self.n
        self._hold_nm = 0.0

    def torques_to_play(self) -> list[float]:
        """The sub-period torques the plant plays over the period that ends at the next
        boundary (a torque removal applied), N·m: what :meth:`on_period_boundary` advances the
        plant with. A plant shared by several nodes (``firmware_sim.group``) reads it first."""
        torques = self._active_nm
        cut = self._cut_from_j
        if cut is not None:
            torques = [t if j < cut else 0.0 for j, t in enumerate(torques)]
        return torques

    def torque_off_now(self, offset_s: float = 0.0) -> None:
        """Remove torque from the sub-interval containing ``offset_s`` and latch DISABLED, as
        TORQUE_OFF does but without a reply (the unsolicited Status goes out before the next
        Feedback): the group torque-off (drivers/PROTOCOL.md, "Group frames"). A fault stays."""
        if self.state == DriveState.ENABLED:
            self._remove_torque(offset_s)
            self._set_state(DriveState.DISABLED)

    def inject_fault(self, code: FaultCode = FaultCode.INJECTED, offset_s: float = 0.0) -> None:
        """Fault the drive now (torque off from the current sub-interval, latched)."""
        if self.state != DriveState.FAULT:
            self._fault(code)
            self._cut_from_j = None
            self._remove_torque(offset_s)

    def _status(
        self, *, reply_opcode: int = 0, token: int = 0, result: Result = Result.OK
    ) -> can.Message:
        return encode(
            Status(
                state=self.state,
                fault_code=self.fault_code,
                reply_opcode=reply_opcode,
                token=token,
                result=result,
                total_misses=min(self.counters.misses, 0xFFFF),
            ),
            self.node_id,
        )

    def _miss_report(self) -> can.Message:
        c = self.counters
        return encode(
            MissReport(
                host_late=min(c.misses_host_late, 0xFFFF),
                drive_stalled=min(c.misses_drive_stalled, 0xFFFF),
                transport=min(c.misses_transport, 0xFFFF),
                watchdog_count=min(c.watchdog_count, 0xFF),
            ),
            self.node_id,
        )

    def _heartbeat(self) -> can.Message:
        counter = self._heartbeat_counter
        self._heartbeat_counter = (counter + 1) & 0xFF
        return encode(
            HeartbeatDrive(
                counter=counter,
                state=self.state,
                period_us=round(self.period_s * 1e6),
                n=self.n,
                watchdog_periods=self.watchdog_periods,
                torque_limit_mnm=self.torque_limit_mnm,
            ),
            self.node_id,
        )


def carry_state(old: object, new: object) -> None:
    """Give a rebuilt plant the old one's state, so the encoder does not jump on CONFIGURE.

    MotorPlant: angle and velocity (torque is off: the drive is DISABLED). LtiPlant (inside an
    OutputEncoder): the continuous-time state vector, which does not depend on T or n.
    """
    if isinstance(old, OutputEncoder) and isinstance(new, OutputEncoder):
        old, new = old.plant, new.plant
    set_state = getattr(new, "set_state", None)
    if set_state is None:
        return
    if hasattr(old, "position_rad") and hasattr(old, "velocity_rad_s"):
        set_state(position_rad=old.position_rad, velocity_rad_s=old.velocity_rad_s)
    elif hasattr(old, "state"):
        set_state(old.state)


class FaultInjectorLike(Protocol):
    """The firmware-side part of :class:`firmware_sim.faults.FaultInjector`."""

    def bus_off_at(self, time_s: float) -> bool:
        """Whether the CAN controller is bus-off at control time ``time_s``."""
        ...

    def drive_fault_due(self, time_s: float) -> bool:
        """True once, at the first boundary at or after the configured fault time."""
        ...

    def foreign_torque_off_due(self, time_s: float) -> bool:
        """True once, at the first boundary at or after the configured foreign TORQUE_OFF."""
        ...

    def encoder_glitch(self, period_index: int) -> int:
        """Counts to add to the encoder latched at boundary ``period_index`` (0: none)."""
        ...
