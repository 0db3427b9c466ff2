"""The drive protocol codec: frames <-> typed messages, pure (no I/O).

The byte layout is defined by ``drivers/hil_drive.dbc`` (explained in ``drivers/PROTOCOL.md``);
this module is the hand-written, ``struct``-based hot path that ``tests/test_protocol_dbc.py``
proves byte-identical to cantools' reading of the DBC. Host and emulator share it, so they
cannot disagree about a byte.

Identifiers are 11-bit, ``id = function << 4 | node_id`` (see :class:`Function`); function 0x0
is the group function, whose low nibble is a message kind instead of a node id
(:class:`GroupKind`: 0x000 GroupTorqueOff, 0x001 GroupSync, for every node of the bus). The periodic
frames (Setpoint, SetpointFD, Feedback) carry end-to-end protection: byte 0 is a sequence
counter and byte 1 a CRC-8/SAE-J1850 (:mod:`drivers.crc`) computed over the two bytes of the
arbitration id (little-endian, the "data id") followed by every payload byte except byte 1.

Decoded enum-valued fields come back as the IntEnum member when the value is known and as
the plain ``int`` otherwise (a drive must be able to answer an unknown opcode, so the codec
does not refuse it). Encoding checks every field against its *wire* range only (u8, i16, ...);
whether a value makes sense (n ≤ 14, a positive period) is for the drive to judge.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, TypeAlias

import can

from drivers.crc import CRC8_INIT, CRC8_TABLE, crc8, crc8_register
from drivers.errors import CrcError, FieldRangeError, FrameError

__all__ = [
    "FEEDBACK_LENGTH",
    "GROUP_FUNCTION",
    "GROUP_TORQUE_OFF_HOST",
    "HEARTBEAT_PERIOD_S",
    "MAX_N",
    "MAX_NODE_ID",
    "PERIODIC_FUNCTIONS",
    "SETPOINT_CLASSIC_SLOTS",
    "SETPOINT_FD_LENGTH",
    "SETPOINT_FD_SLOTS",
    "Command",
    "CrcError",
    "DriveState",
    "FaultCode",
    "Feedback",
    "FeedbackFlags",
    "FieldRangeError",
    "FrameLengths",
    "Function",
    "GroupKind",
    "GroupSync",
    "GroupSyncFlags",
    "GroupTorqueOff",
    "HeartbeatDrive",
    "HeartbeatHost",
    "Message",
    "MissReport",
    "Opcode",
    "Result",
    "Setpoint",
    "Status",
    "crc8",
    "dbc_signals",
    "decode",
    "e2e_crc",
    "encode",
    "encode_group_sync",
    "encode_setpoint",
    "frame_id",
    "split_id",
]

MAX_NODE_ID = 15
SETPOINT_CLASSIC_SLOTS = 3
SETPOINT_FD_SLOTS = 14
MAX_N = SETPOINT_FD_SLOTS
FEEDBACK_LENGTH = 8
SETPOINT_FD_LENGTH = 32


class Function(IntEnum):
    """The frame type, bits 10..4 of the 11-bit identifier (``id = function << 4 | node_id``)."""

    COMMAND = 0x1
    SETPOINT = 0x2
    FEEDBACK = 0x3
    STATUS = 0x4
    SETPOINT_FD = 0x5
    HEARTBEAT_HOST = 0x6
    HEARTBEAT_DRIVE = 0x7
    MISS_REPORT = 0x8


#: The group function (bits 10..4 of the id = 0): its low nibble is a :class:`GroupKind`.
GROUP_FUNCTION = 0x0


#: GroupTorqueOff's axis when no axis caused it (the host's own stop: Ctrl-C, an error).
GROUP_TORQUE_OFF_HOST = 0xFF


class GroupKind(IntEnum):
    """The group frames' identifiers (function 0x0; the low nibble is the kind, not a node).

    Both beat every per-node frame in arbitration; GroupTorqueOff beats GroupSync.
    """

    TORQUE_OFF = 0x000
    SYNC = 0x001


PERIODIC_FUNCTIONS: frozenset[Function] = frozenset(
    {Function.SETPOINT, Function.FEEDBACK, Function.SETPOINT_FD}
)
"""The periodic frame types, which carry end-to-end protection (seq + CRC-8)."""


class Opcode(IntEnum):
    """Command opcodes (Command byte 0; echoed as Status.reply_opcode)."""

    ENABLE = 1
    TORQUE_OFF = 2
    FAULT_RESET = 3
    CONFIGURE = 4


#: Both heartbeats (host → drive, drive → host) are sent every this many seconds, 10 Hz
#: (drivers/PROTOCOL.md): the host's loop, the drive's firmware and the bus budget use it.
HEARTBEAT_PERIOD_S = 0.1


class DriveState(IntEnum):
    """Drive state machine: boot → disabled → enabled → fault (latched until reset)."""

    BOOT = 0
    DISABLED = 1
    ENABLED = 2
    FAULT = 3


class Result(IntEnum):
    """Outcome of a command, in its Status reply."""

    OK = 0
    WRONG_STATE = 1
    BAD_ARGUMENT = 2


class FaultCode(IntEnum):
    """Why the drive faulted (Status.fault_code)."""

    NONE = 0
    WATCHDOG = 1
    HOST_HEARTBEAT_LOST = 2
    OVERSPEED = 3
    ENCODER = 4
    BUS_OFF = 5
    INJECTED = 6
    OVERCURRENT = 7
    INTERNAL = 8


class FeedbackFlags(IntFlag):
    """Feedback status bits (low nibble of Feedback byte 7).

    TORQUE_CLAMPED and MISSED describe the setpoint the drive latched at this boundary for the
    period that starts now (``PROTOCOL.md``), so the host learns of a miss before its next step.
    """

    ENABLED = 1
    TORQUE_CLAMPED = 2
    FAULT = 4
    MISSED = 8


@dataclass(frozen=True, slots=True)
class Feedback:
    """Drive → host every period: the encoder latched at the period boundary.

    Attributes
    ----------
    seq : int
        Period index mod 256 (u8).
    position_counts : int
        Encoder count, int32, wraps modulo 2^32 (use :class:`drivers.units.Unwrapper`).
    applied_seq : int
        Seq of the setpoint latched at this boundary for the period that starts now (u8).
    flags : FeedbackFlags
        Status bits, 0..15.
    consecutive_misses : int
        Consecutive periods without a valid setpoint, saturating at 15 (u4).
    """

    seq: int
    position_counts: int
    applied_seq: int
    flags: FeedbackFlags
    consecutive_misses: int


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Host → drive every period: the n sub-period torques u_1..u_n for period seq+1.

    Attributes
    ----------
    seq : int
        Seq of the Feedback this answers (u8).
    torques_mnm : tuple[int, ...]
        int16 torques in mN·m. Up to 3 travel in a classic 8-byte frame (function 0x2),
        4..14 in a 32-byte CAN FD frame (function 0x5); unused slots are sent as 0.
        :func:`decode` returns every slot of the frame (3 or 14); the drive uses the first n.
    """

    seq: int
    torques_mnm: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Command:
    """Host → drive on demand; answered by a Status with ``reply_opcode``/``token`` echoed.

    Attributes
    ----------
    opcode : int
        An :class:`Opcode` (u8).
    token : int
        Echoed in the Status reply to match it (u8).
    period_us, n, watchdog_periods, torque_limit_mnm : int
        CONFIGURE arguments (u16, u8, u8, u16); 0 for the other opcodes.
    """

    opcode: int
    token: int = 0
    period_us: int = 0
    n: int = 0
    watchdog_periods: int = 0
    torque_limit_mnm: int = 0


@dataclass(frozen=True, slots=True)
class Status:
    """Drive → host on every state change and as the reply to every Command.

    Attributes
    ----------
    state : int
        A :class:`DriveState` (u8).
    fault_code : int
        A :class:`FaultCode` (u8), NONE unless faulted.
    reply_opcode : int
        Opcode of the Command this answers, 0 when unsolicited (u8).
    token : int
        Token of the Command this answers (u8).
    result : int
        A :class:`Result` (u8).
    total_misses : int
        Missed setpoints since boot, saturating (u16).
    """

    state: int
    fault_code: int
    reply_opcode: int
    token: int
    result: int
    total_misses: int


@dataclass(frozen=True, slots=True)
class HeartbeatHost:
    """Host → drive at 10 Hz; its loss faults the drive (HOST_HEARTBEAT_LOST)."""

    counter: int


@dataclass(frozen=True, slots=True)
class HeartbeatDrive:
    """Drive → host at 10 Hz and on boot: liveness plus the active configuration."""

    counter: int
    state: int
    period_us: int
    n: int
    watchdog_periods: int
    torque_limit_mnm: int


@dataclass(frozen=True, slots=True)
class MissReport:
    """Drive → host with every heartbeat and before the Feedback of every missed period.

    The drive's misses since boot by cause, each saturating at 65535 (u16); their sum is
    ``Status.total_misses``. See ``drivers/PROTOCOL.md`` ("Miss attribution").

    Attributes
    ----------
    host_late : int
        No valid setpoint within the host's budget, measured from when the drive really sent
        the Feedback it answers.
    drive_stalled : int
        The drive itself was late (its Feedback left late, or it woke late at the deadline).
        These never count toward the watchdog, nor against the host.
    transport : int
        The setpoint, or the Feedback it answers, was lost or corrupt on the way.
    watchdog_count : int
        Consecutive misses counted toward the watchdog now (u8).
    """

    host_late: int
    drive_stalled: int
    transport: int
    watchdog_count: int


class GroupSyncFlags(IntFlag):
    """GroupSync status bits (high nibble of byte 2)."""

    MASTER_FAULT = 1
    """The time master has faulted or is going torque-off: every follower goes torque-off."""


@dataclass(frozen=True, slots=True)
class GroupSync:
    """Time master → every node at each period boundary: the group's shared time base.

    A follower takes the end of this frame as its boundary iT (drivers/PROTOCOL.md, "Group
    frames"). End-to-end protected like the periodic frames (seq + CRC-8 over the data id
    0x001, byte 0 and byte 2).

    Attributes
    ----------
    seq : int
        Period index mod 256: the seq of every Feedback of that period (u8).
    master_node : int
        The time master's node id (u4).
    flags : int
        :class:`GroupSyncFlags` bits (u4): MASTER_FAULT. :func:`decode` returns the flag.
    """

    seq: int
    master_node: int
    flags: int = 0


@dataclass(frozen=True, slots=True)
class GroupTorqueOff:
    """Host → every node: torque off at receipt, each drive latches DISABLED.

    Attributes
    ----------
    reason : int
        Why: a :class:`FaultCode` (u8; NONE when the axis was lost or disabled, see
        drivers/PROTOCOL.md).
    axis_node : int
        The node id of the axis that caused it (u8); :data:`GROUP_TORQUE_OFF_HOST` (0xFF)
        when none did (the host's own stop).
    """

    reason: int
    axis_node: int


Message: TypeAlias = (
    Feedback | Setpoint | Command | Status | HeartbeatHost | HeartbeatDrive | MissReport
    | GroupSync | GroupTorqueOff
)
"""Any decoded protocol message."""


class FrameLengths:
    """Data length in bytes of each frame type."""

    COMMAND = 8
    SETPOINT = 8
    FEEDBACK = FEEDBACK_LENGTH
    STATUS = 8
    SETPOINT_FD = SETPOINT_FD_LENGTH
    HEARTBEAT_HOST = 2
    HEARTBEAT_DRIVE = 8
    MISS_REPORT = 8
    GROUP_TORQUE_OFF = 2
    GROUP_SYNC = 3


def frame_id(function: int, node_id: int) -> int:
    """Arbitration id of a frame type for a node: ``function << 4 | node_id``."""
    if not 0 <= node_id <= MAX_NODE_ID:
        raise FieldRangeError("node_id", f"{node_id!r} not in 0..{MAX_NODE_ID}")
    return (int(function) << 4) | node_id


def split_id(arbitration_id: int) -> tuple[int, int]:
    """Split an arbitration id into ``(function, node_id)`` (no check that the function exists)."""
    return arbitration_id >> 4, arbitration_id & 0xF


# ---------------------------------------------------------------------------------------------
# CRC: the register after the two data-id bytes is a constant per arbitration id; cache it.
_ID_REGISTER: tuple[int, ...] = tuple(
    crc8_register(bytes((i & 0xFF, i >> 8)), CRC8_INIT) for i in range(0x800)
)


def e2e_crc(arbitration_id: int, data: bytes | bytearray | memoryview) -> int:
    """End-to-end CRC-8 of a periodic frame.

    CRC-8/SAE-J1850 over ``arbitration_id`` as two little-endian bytes, then ``data[0]``,
    then ``data[2:]`` (everything but the CRC byte itself, which is ``data[1]``).

    Parameters
    ----------
    arbitration_id : int
        11-bit identifier of the frame.
    data : bytes-like
        The whole payload (its byte 1 is skipped).

    Returns
    -------
    int
        The CRC, 0..255.
    """
    table = CRC8_TABLE
    reg = table[_ID_REGISTER[arbitration_id] ^ data[0]]
    for byte in data[2:]:
        reg = table[reg ^ byte]
    return reg ^ 0xFF


# ---------------------------------------------------------------------------------------------
# struct layouts (little-endian), mirroring hil_drive.dbc
_SETPOINT = struct.Struct("<BBhhh")
_SETPOINT_FD = struct.Struct("<BB14hH")
_FEEDBACK = struct.Struct("<BBiBB")
_COMMAND = struct.Struct("<BBHBBH")
_STATUS = struct.Struct("<BBBBBBH")
_HB_HOST = struct.Struct("<BB")
_HB_DRIVE = struct.Struct("<BBHBBH")
_MISS_REPORT = struct.Struct("<HHHBB")
_GROUP_TORQUE_OFF = struct.Struct("<BB")
_GROUP_SYNC_ID = int(GroupKind.SYNC)
_GROUP_SYNC_FLAGS = tuple(GroupSyncFlags(i) for i in range(16))

_ZEROS_FD = (0,) * SETPOINT_FD_SLOTS
_FLAGS = tuple(FeedbackFlags(i) for i in range(16))
_OPCODES: dict[int, int] = {int(v): v for v in Opcode}
_STATES: dict[int, int] = {int(v): v for v in DriveState}
_RESULTS: dict[int, int] = {int(v): v for v in Result}
_FAULTS: dict[int, int] = {int(v): v for v in FaultCode}

_U8 = (0, 0xFF)
_U16 = (0, 0xFFFF)
_I16 = (-0x8000, 0x7FFF)
_I32 = (-0x8000_0000, 0x7FFF_FFFF)
_U4 = (0, 0xF)
_RANGES: dict[type, tuple[tuple[str, tuple[int, int]], ...]] = {
    Feedback: (
        ("seq", _U8),
        ("position_counts", _I32),
        ("applied_seq", _U8),
        ("flags", _U4),
        ("consecutive_misses", _U4),
    ),
    Setpoint: (("seq", _U8),),
    Command: (
        ("opcode", _U8),
        ("token", _U8),
        ("period_us", _U16),
        ("n", _U8),
        ("watchdog_periods", _U8),
        ("torque_limit_mnm", _U16),
    ),
    Status: (
        ("state", _U8),
        ("fault_code", _U8),
        ("reply_opcode", _U8),
        ("token", _U8),
        ("result", _U8),
        ("total_misses", _U16),
    ),
    HeartbeatHost: (("counter", _U8),),
    HeartbeatDrive: (
        ("counter", _U8),
        ("state", _U8),
        ("period_us", _U16),
        ("n", _U8),
        ("watchdog_periods", _U8),
        ("torque_limit_mnm", _U16),
    ),
    MissReport: (
        ("host_late", _U16),
        ("drive_stalled", _U16),
        ("transport", _U16),
        ("watchdog_count", _U8),
    ),
    GroupSync: (("seq", _U8), ("master_node", _U4), ("flags", _U4)),
    GroupTorqueOff: (("reason", _U8), ("axis_node", _U8)),
}


def _check_int(field: str, value: object, bounds: tuple[int, int]) -> None:
    number: int
    if isinstance(value, int) and not isinstance(value, bool):
        number = value
    else:
        index = getattr(value, "__index__", None)
        if index is None:
            raise FieldRangeError(field, f"{value!r} is not an integer")
        number = int(index())
    lo, hi = bounds
    if not lo <= number <= hi:
        raise FieldRangeError(field, f"{value!r} not in {lo}..{hi}")


def _validate(msg: Message) -> None:
    """Raise FieldRangeError naming the first field outside its wire range."""
    name = type(msg).__name__
    for field, bounds in _RANGES[type(msg)]:
        _check_int(f"{name}.{field}", getattr(msg, field), bounds)
    if isinstance(msg, Setpoint):
        torques = msg.torques_mnm
        if not 1 <= len(torques) <= SETPOINT_FD_SLOTS:
            raise FieldRangeError(
                "Setpoint.torques_mnm", f"{len(torques)} values, need 1..{SETPOINT_FD_SLOTS}"
            )
        for j, value in enumerate(torques):
            _check_int(f"Setpoint.torques_mnm[{j}]", value, _I16)


def _check_node(node_id: int) -> None:
    if not 0 <= node_id <= MAX_NODE_ID:
        raise FieldRangeError("node_id", f"{node_id!r} not in 0..{MAX_NODE_ID}")


# ---------------------------------------------------------------------------------------------
# encoders


def encode_setpoint(node_id: int, seq: int, torques_mnm: Sequence[int]) -> can.Message:
    """Encode a Setpoint without building the dataclass (the per-period host path).

    Parameters
    ----------
    node_id : int
        Target drive, 0..15.
    seq : int
        u8 sequence number (the seq of the Feedback being answered).
    torques_mnm : sequence of int
        1..14 int16 torques in mN·m; ≤ 3 give a classic 8-byte frame, 4..14 a 32-byte CAN FD
        frame (``is_fd=True``).

    Returns
    -------
    can.Message
        The frame, CRC filled in.

    Raises
    ------
    FieldRangeError
        A field does not fit its wire range (the field is named).
    """
    n = len(torques_mnm)
    try:
        if not 0 <= node_id <= MAX_NODE_ID:
            raise TypeError
        if 1 <= n <= SETPOINT_CLASSIC_SLOTS:
            arb = 0x20 | node_id
            buf = bytearray(8)
            if n == 3:
                _SETPOINT.pack_into(buf, 0, seq, 0, *torques_mnm)
            else:
                _SETPOINT.pack_into(buf, 0, seq, 0, *torques_mnm, *_ZEROS_FD[: 3 - n])
            fd = False
        elif SETPOINT_CLASSIC_SLOTS < n <= SETPOINT_FD_SLOTS:
            arb = 0x50 | node_id
            buf = bytearray(SETPOINT_FD_LENGTH)
            _SETPOINT_FD.pack_into(buf, 0, seq, 0, *torques_mnm, *_ZEROS_FD[n:], 0)
            fd = True
        else:
            raise TypeError
    except (struct.error, TypeError):
        _check_node(node_id)
        _validate(Setpoint(seq, tuple(torques_mnm)))
        raise  # pragma: no cover - _validate always raises for what struct refuses
    buf[1] = e2e_crc(arb, buf)
    return can.Message(arbitration_id=arb, is_extended_id=False, data=buf, is_fd=fd)


def _enc_setpoint(msg: Setpoint, node_id: int) -> can.Message:
    return encode_setpoint(node_id, msg.seq, msg.torques_mnm)


def _enc_feedback(msg: Feedback, node_id: int) -> can.Message:
    flags = msg.flags
    misses = msg.consecutive_misses
    if not (0 <= flags <= 15 and 0 <= misses <= 15 and 0 <= node_id <= MAX_NODE_ID):
        _check_node(node_id)
        _validate(msg)
    arb = 0x30 | node_id
    buf = bytearray(8)
    try:
        _FEEDBACK.pack_into(
            buf, 0, msg.seq, 0, msg.position_counts, msg.applied_seq, flags | (misses << 4)
        )
    except (struct.error, TypeError):
        _validate(msg)
        raise  # pragma: no cover
    buf[1] = e2e_crc(arb, buf)
    return can.Message(arbitration_id=arb, is_extended_id=False, data=buf)


def encode_group_sync(seq: int, master_node: int, flags: int = 0) -> can.Message:
    """Encode a GroupSync without building the dataclass (the time master's per-period path).

    Raises
    ------
    FieldRangeError
        A field does not fit its wire range (the field is named).
    """
    if not (0 <= seq <= 0xFF and 0 <= master_node <= 0xF and 0 <= flags <= 0xF):
        _validate(GroupSync(seq, master_node, flags))
    buf = bytearray((seq, 0, master_node | (flags << 4)))
    buf[1] = e2e_crc(_GROUP_SYNC_ID, buf)
    return can.Message(arbitration_id=_GROUP_SYNC_ID, is_extended_id=False, data=buf)


def _enc_group_sync(msg: GroupSync, node_id: int) -> can.Message:
    return encode_group_sync(msg.seq, msg.master_node, msg.flags)


def _enc_group_torque_off(msg: GroupTorqueOff, node_id: int) -> can.Message:
    try:
        data = bytearray(_GROUP_TORQUE_OFF.pack(msg.reason, msg.axis_node))
    except (struct.error, TypeError):
        _validate(msg)
        raise  # pragma: no cover
    return can.Message(arbitration_id=int(GroupKind.TORQUE_OFF), is_extended_id=False, data=data)


def _enc_plain(
    layout: struct.Struct, function: int, values: Callable[[Any], tuple[int, ...]]
) -> Callable[[Any, int], can.Message]:
    def enc(msg: Any, node_id: int) -> can.Message:
        _check_node(node_id)
        try:
            data = bytearray(layout.pack(*values(msg)))
        except (struct.error, TypeError):
            _validate(msg)
            raise  # pragma: no cover
        return can.Message(
            arbitration_id=(function << 4) | node_id, is_extended_id=False, data=data
        )

    return enc


_ENCODERS: dict[type, Callable[[Any, int], can.Message]] = {
    Setpoint: _enc_setpoint,
    Feedback: _enc_feedback,
    Command: _enc_plain(
        _COMMAND,
        Function.COMMAND,
        lambda m: (m.opcode, m.token, m.period_us, m.n, m.watchdog_periods, m.torque_limit_mnm),
    ),
    Status: _enc_plain(
        _STATUS,
        Function.STATUS,
        lambda m: (m.state, m.fault_code, m.reply_opcode, m.token, m.result, 0, m.total_misses),
    ),
    HeartbeatHost: _enc_plain(_HB_HOST, Function.HEARTBEAT_HOST, lambda m: (m.counter, 0)),
    HeartbeatDrive: _enc_plain(
        _HB_DRIVE,
        Function.HEARTBEAT_DRIVE,
        lambda m: (m.counter, m.state, m.period_us, m.n, m.watchdog_periods, m.torque_limit_mnm),
    ),
    MissReport: _enc_plain(
        _MISS_REPORT,
        Function.MISS_REPORT,
        lambda m: (m.host_late, m.drive_stalled, m.transport, m.watchdog_count, 0),
    ),
    GroupSync: _enc_group_sync,
    GroupTorqueOff: _enc_group_torque_off,
}


def encode(msg: Message, node_id: int = 0) -> can.Message:
    """Encode a protocol message for a node as a python-can frame.

    Parameters
    ----------
    msg : Message
        Any of Feedback, Setpoint, Command, Status, HeartbeatHost, HeartbeatDrive,
        MissReport, GroupSync, GroupTorqueOff.
    node_id : int
        Drive node, 0..15; the identifier is ``function << 4 | node_id``. Ignored by the
        group frames, whose identifiers are fixed (:class:`GroupKind`).

    Returns
    -------
    can.Message
        Standard-id frame; for Setpoint with 4..14 torques a 32-byte CAN FD frame
        (``is_fd=True``). Periodic frames carry their CRC-8.

    Raises
    ------
    FieldRangeError
        A field does not fit its wire range (the field is named), or ``node_id`` is out of range.
    TypeError
        ``msg`` is not a protocol message.
    """
    try:
        encoder = _ENCODERS[type(msg)]
    except KeyError:
        raise TypeError(f"not a protocol message: {type(msg).__name__}") from None
    return encoder(msg, node_id)


# ---------------------------------------------------------------------------------------------
# decoders: each takes (arbitration_id, data) with the length already checked


def _check_crc(arb: int, data: bytearray) -> None:
    table = CRC8_TABLE
    reg = table[_ID_REGISTER[arb] ^ data[0]]
    for byte in data[2:]:
        reg = table[reg ^ byte]
    if reg ^ 0xFF != data[1]:
        raise CrcError(
            f"CRC mismatch on id 0x{arb:03X}: got 0x{data[1]:02X}, expected 0x{reg ^ 0xFF:02X}"
        )


def _dec_setpoint(arb: int, data: bytearray) -> Message:
    _check_crc(arb, data)
    seq, _, u1, u2, u3 = _SETPOINT.unpack(data)
    return Setpoint(seq, (u1, u2, u3))


def _dec_setpoint_fd(arb: int, data: bytearray) -> Message:
    _check_crc(arb, data)
    fields = _SETPOINT_FD.unpack(data)
    return Setpoint(fields[0], fields[2:16])


def _dec_feedback(arb: int, data: bytearray) -> Message:
    _check_crc(arb, data)
    seq, _, position, applied, packed = _FEEDBACK.unpack(data)
    return Feedback(seq, position, applied, _FLAGS[packed & 0xF], packed >> 4)


def _dec_command(arb: int, data: bytearray) -> Message:
    op, token, period_us, n, wd, limit = _COMMAND.unpack(data)
    return Command(_OPCODES.get(op, op), token, period_us, n, wd, limit)


def _dec_status(arb: int, data: bytearray) -> Message:
    state, fault, reply, token, result, _, misses = _STATUS.unpack(data)
    return Status(
        _STATES.get(state, state),
        _FAULTS.get(fault, fault),
        _OPCODES.get(reply, reply),
        token,
        _RESULTS.get(result, result),
        misses,
    )


def _dec_hb_host(arb: int, data: bytearray) -> Message:
    return HeartbeatHost(data[0])


def _dec_hb_drive(arb: int, data: bytearray) -> Message:
    counter, state, period_us, n, wd, limit = _HB_DRIVE.unpack(data)
    return HeartbeatDrive(counter, _STATES.get(state, state), period_us, n, wd, limit)


def _dec_miss_report(arb: int, data: bytearray) -> Message:
    host, stalled, transport, watchdog, _ = _MISS_REPORT.unpack(data)
    return MissReport(host, stalled, transport, watchdog)


def _dec_group_sync(arb: int, data: bytearray) -> Message:
    _check_crc(arb, data)
    packed = data[2]
    return GroupSync(data[0], packed & 0xF, _GROUP_SYNC_FLAGS[packed >> 4])


def _dec_group_torque_off(arb: int, data: bytearray) -> Message:
    reason, axis = _GROUP_TORQUE_OFF.unpack(data)
    return GroupTorqueOff(_FAULTS.get(reason, reason), axis)


_DecodeFn = Callable[[int, bytearray], Message]
_DECODERS: dict[int, tuple[int, _DecodeFn]] = {
    Function.COMMAND: (FrameLengths.COMMAND, _dec_command),
    Function.SETPOINT: (FrameLengths.SETPOINT, _dec_setpoint),
    Function.FEEDBACK: (FrameLengths.FEEDBACK, _dec_feedback),
    Function.STATUS: (FrameLengths.STATUS, _dec_status),
    Function.SETPOINT_FD: (FrameLengths.SETPOINT_FD, _dec_setpoint_fd),
    Function.HEARTBEAT_HOST: (FrameLengths.HEARTBEAT_HOST, _dec_hb_host),
    Function.HEARTBEAT_DRIVE: (FrameLengths.HEARTBEAT_DRIVE, _dec_hb_drive),
    Function.MISS_REPORT: (FrameLengths.MISS_REPORT, _dec_miss_report),
}
_GROUP_DECODERS: dict[int, tuple[int, _DecodeFn]] = {
    GroupKind.TORQUE_OFF: (FrameLengths.GROUP_TORQUE_OFF, _dec_group_torque_off),
    GroupKind.SYNC: (FrameLengths.GROUP_SYNC, _dec_group_sync),
}


def decode(frame: can.Message) -> tuple[int, Message]:
    """Decode a python-can frame into ``(node_id, message)``.

    Parameters
    ----------
    frame : can.Message
        A received frame.

    Returns
    -------
    tuple[int, Message]
        The node id (low 4 bits of the identifier; for the group frames, which address every
        node, their :class:`GroupKind`) and the typed message. A Setpoint comes back with
        every slot of its frame (3 for classic, 14 for CAN FD).

    Raises
    ------
    CrcError
        A periodic frame whose CRC-8 does not match (a :class:`FrameError`).
    FrameError
        Extended, remote or error frame; unknown function; wrong data length.
    """
    arb = frame.arbitration_id
    if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame:
        raise FrameError(f"not a protocol frame (extended, remote or error): id 0x{arb:X}")
    function = arb >> 4
    entry = _DECODERS.get(function) if function else _GROUP_DECODERS.get(arb)
    if entry is None or arb > 0x7FF:
        raise FrameError(f"unknown identifier 0x{arb:03X}")
    length, decoder = entry
    data = frame.data
    if len(data) != length:
        raise FrameError(f"id 0x{arb:03X}: {len(data)} data bytes, expected {length}")
    return arb & 0xF, decoder(arb, data)


def dbc_signals(msg: Message) -> dict[str, int]:
    """The message as the raw signal values of ``drivers/hil_drive.dbc`` (``Crc`` excluded).

    Unused Setpoint slots are 0; ``Reserved``/``Pad`` are 0. For checking this codec against
    cantools (tests, ``tools/bench_codec.py``); the hot path never builds these dicts.
    """
    if isinstance(msg, Setpoint):
        slots = 3 if len(msg.torques_mnm) <= 3 else 14
        torques = msg.torques_mnm + (0,) * (slots - len(msg.torques_mnm))
        out = {"Seq": msg.seq, **{f"U{j + 1}": v for j, v in enumerate(torques)}}
        if slots == 14:
            out["Pad"] = 0
        return out
    if isinstance(msg, Feedback):
        f = int(msg.flags)
        return {
            "Seq": msg.seq,
            "Position": msg.position_counts,
            "AppliedSeq": msg.applied_seq,
            "Enabled": f & 1,
            "TorqueClamped": (f >> 1) & 1,
            "Fault": (f >> 2) & 1,
            "Missed": (f >> 3) & 1,
            "ConsecutiveMisses": msg.consecutive_misses,
        }
    if isinstance(msg, Command):
        return {
            "Opcode": msg.opcode,
            "Token": msg.token,
            "PeriodUs": msg.period_us,
            "N": msg.n,
            "WatchdogPeriods": msg.watchdog_periods,
            "TorqueLimit": msg.torque_limit_mnm,
        }
    if isinstance(msg, Status):
        return {
            "State": msg.state,
            "FaultCode": msg.fault_code,
            "ReplyOpcode": msg.reply_opcode,
            "Token": msg.token,
            "Result": msg.result,
            "Reserved": 0,
            "TotalMisses": msg.total_misses,
        }
    if isinstance(msg, HeartbeatHost):
        return {"Counter": msg.counter, "Reserved": 0}
    if isinstance(msg, GroupSync):
        flags = int(msg.flags)
        return {"Seq": msg.seq, "MasterNode": msg.master_node, "MasterFault": flags & 1,
                "Reserved": flags >> 1}
    if isinstance(msg, GroupTorqueOff):
        return {"Reason": msg.reason, "Axis": msg.axis_node}
    if isinstance(msg, MissReport):
        return {
            "HostLate": msg.host_late,
            "DriveStalled": msg.drive_stalled,
            "Transport": msg.transport,
            "WatchdogCount": msg.watchdog_count,
            "Reserved": 0,
        }
    return {
        "Counter": msg.counter,
        "State": msg.state,
        "PeriodUs": msg.period_us,
        "N": msg.n,
        "WatchdogPeriods": msg.watchdog_periods,
        "TorqueLimit": msg.torque_limit_mnm,
    }
