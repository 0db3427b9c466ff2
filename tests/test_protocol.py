"""Codec tests: CRC-8 vectors, golden bytes per frame, round trips and rejection.

The byte-identity of the hand codec with the DBC (cantools) is in test_protocol_dbc.py.
"""

from __future__ import annotations

import random

import can
import pytest

from drivers.crc import CRC8_TABLE, crc8, crc8_register
from drivers.errors import FrameError, ProtocolError
from drivers.protocol import (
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
    Setpoint,
    Status,
    decode,
    e2e_crc,
    encode,
    encode_setpoint,
    frame_id,
    split_id,
)


def bitwise_crc8(data: bytes) -> int:
    """Reference CRC-8/SAE-J1850, bit by bit (independent of the table)."""
    reg = 0xFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


# AUTOSAR SWS_CRCLibrary, CRC8 (SAE-J1850) test vectors, plus the Rocksoft check value.
@pytest.mark.parametrize(
    ("data_hex", "expected"),
    [
        ("", 0x00),
        ("00000000", 0x59),
        ("F20183", 0x37),
        ("0FAA0055", 0x79),
        ("00FF5511", 0xB8),
        ("332255AABBCCDDEEFF", 0xCB),
        ("926B55", 0x8C),
        ("FFFFFFFF", 0x74),
        ("313233343536373839", 0x4B),  # "123456789"
    ],
)
def test_crc8_vectors(data_hex: str, expected: int) -> None:
    data = bytes.fromhex(data_hex)
    assert crc8(data) == expected
    assert bitwise_crc8(data) == expected


def test_crc8_table_matches_bitwise_and_chains() -> None:
    rng = random.Random(8)
    for _ in range(500):
        data = rng.randbytes(rng.randrange(0, 40))
        assert crc8(data) == bitwise_crc8(data)
        cut = rng.randrange(0, len(data) + 1)
        assert crc8(data[cut:], crc8_register(data[:cut])) == crc8(data)
    assert CRC8_TABLE[1] == 0x1D


def _crc_over(arb: int, data: bytes) -> int:
    """The E2E rule of PROTOCOL.md spelled out: id LE bytes, byte 0, bytes 2..end."""
    return bitwise_crc8(bytes((arb & 0xFF, arb >> 8)) + data[:1] + data[2:])


# Golden frames. Layout derived by hand from PROTOCOL.md (little-endian); the CRC byte (byte 1
# of periodic frames) is recomputed in the test by the bitwise reference over id+payload.
GOLDEN = [
    # Setpoint node 1 -> id 0x021; seq 05 | crc | 1=01 00 | -2=fe ff | 3=03 00
    (Setpoint(5, (1, -2, 3)), 1, 0x021, "05 b6 01 00 fe ff 03 00", False),
    # two torques: the third slot is sent as 0
    (Setpoint(0xFF, (-32768, 32767)), 15, 0x02F, "ff d7 00 80 ff 7f 00 00", False),
    # SetpointFD node 2 -> id 0x052, 32 bytes: seq 05 | crc | -5..4 as i16 LE |
    # 4 unused slots 0 | pad 00 00
    (
        Setpoint(5, (-5, -4, -3, -2, -1, 0, 1, 2, 3, 4)),
        2,
        0x052,
        "05 51 fb ff fc ff fd ff fe ff ff ff 00 00 01 00 02 00 03 00 04 00"
        " 00 00 00 00 00 00 00 00 00 00",
        True,
    ),
    # Feedback node 1 -> 0x031; seq 200=c8 | crc | -123456 = 0xfffe1dc0 -> c0 1d fe ff |
    # applied 199=c7 | flags ENABLED|MISSED=9 low nibble, misses 3 high nibble -> 0x39
    (
        Feedback(200, -123456, 199, FeedbackFlags.ENABLED | FeedbackFlags.MISSED, 3),
        1,
        0x031,
        "c8 70 c0 1d fe ff c7 39",
        False,
    ),
    # Command node 3 -> 0x013; CONFIGURE=04 | token 07 | 2000 us = d0 07 | n 03 | wd 05 |
    # 30000 = 30 75
    (Command(Opcode.CONFIGURE, 7, 2000, 3, 5, 30000), 3, 0x013, "04 07 d0 07 03 05 30 75", False),
    # Command TORQUE_OFF node 1: 02 | token 2a | zeros
    (Command(Opcode.TORQUE_OFF, 42), 1, 0x011, "02 2a 00 00 00 00 00 00", False),
    # Status node 3 -> 0x043; FAULT=03 | WATCHDOG=01 | reply 0 | token 0 | OK 0 | rsvd 0 |
    # 12 = 0c 00
    (
        Status(DriveState.FAULT, FaultCode.WATCHDOG, 0, 0, Result.OK, 12),
        3,
        0x043,
        "03 01 00 00 00 00 0c 00",
        False,
    ),
    # Status reply: DISABLED=01 | NONE | ENABLE=01 | token 09 | WRONG_STATE=01 | 0 | 65535 = ff ff
    (
        Status(DriveState.DISABLED, FaultCode.NONE, Opcode.ENABLE, 9, Result.WRONG_STATE, 65535),
        1,
        0x041,
        "01 00 01 09 01 00 ff ff",
        False,
    ),
    # HeartbeatHost node 3 -> 0x063; counter 09 | reserved 00
    (HeartbeatHost(9), 3, 0x063, "09 00", False),
    # HeartbeatDrive node 3 -> 0x073; counter 01 | DISABLED 01 | d0 07 | 03 | 05 | 30 75
    (
        HeartbeatDrive(1, DriveState.DISABLED, 2000, 3, 5, 30000),
        3,
        0x073,
        "01 01 d0 07 03 05 30 75",
        False,
    ),
    # MissReport node 1 -> 0x081; host 3 = 03 00 | stalled 258 = 02 01 | transport 0 | wd 2 | 0
    (MissReport(3, 258, 0, 2), 1, 0x081, "03 00 02 01 00 00 02 00", False),
]


@pytest.mark.parametrize(("msg", "node", "arb", "data_hex", "fd"), GOLDEN)
def test_golden_bytes(msg: object, node: int, arb: int, data_hex: str, fd: bool) -> None:
    data = bytes.fromhex(data_hex)
    frame = encode(msg, node)  # type: ignore[arg-type]
    assert frame.arbitration_id == arb
    assert not frame.is_extended_id
    assert frame.is_fd is fd
    assert frame.dlc == len(data)
    assert bytes(frame.data) == data
    if arb >> 4 in (Function.SETPOINT, Function.SETPOINT_FD, Function.FEEDBACK):
        assert data[1] == _crc_over(arb, data) == e2e_crc(arb, data)
    node_out, back = decode(
        can.Message(arbitration_id=arb, is_extended_id=False, data=data, is_fd=fd)
    )
    assert node_out == node
    if isinstance(msg, Setpoint):
        slots = 14 if fd else 3
        padded = msg.torques_mnm + (0,) * (slots - len(msg.torques_mnm))
        assert back == Setpoint(msg.seq, padded)
    else:
        assert back == msg


def test_ids_and_enums() -> None:
    assert frame_id(Function.COMMAND, 1) == 0x011
    assert frame_id(Function.HEARTBEAT_DRIVE, 15) == 0x07F
    assert split_id(0x05A) == (5, 10)
    with pytest.raises(FieldRangeError):
        frame_id(Function.COMMAND, 16)
    # Command (lowest function) beats every other frame of any node in arbitration
    assert frame_id(Function.COMMAND, 15) < frame_id(Function.SETPOINT, 0)
    assert [int(v) for v in Opcode] == [1, 2, 3, 4]
    assert [int(v) for v in DriveState] == [0, 1, 2, 3]
    assert [int(v) for v in Result] == [0, 1, 2]
    assert [int(v) for v in FaultCode] == list(range(9))
    assert [int(v) for v in FeedbackFlags] == [1, 2, 4, 8]


def test_decoded_enums_are_members_and_unknown_values_pass_through() -> None:
    _, st = decode(encode(Status(3, 6, 4, 1, 2, 0), 1))
    assert isinstance(st, Status)
    assert st.state is DriveState.FAULT and st.fault_code is FaultCode.INJECTED
    assert st.reply_opcode is Opcode.CONFIGURE and st.result is Result.BAD_ARGUMENT
    _, cmd = decode(encode(Command(99, 1), 1))  # unknown opcode: the drive must still answer it
    assert isinstance(cmd, Command) and cmd.opcode == 99 and type(cmd.opcode) is int
    _, fb = decode(encode(Feedback(1, 2, 3, FeedbackFlags(6), 15), 1))
    assert (
        isinstance(fb, Feedback) and fb.flags is FeedbackFlags.TORQUE_CLAMPED | FeedbackFlags.FAULT
    )


def test_setpoint_classic_vs_fd_by_n() -> None:
    for n in range(1, 15):
        torques = tuple(range(100, 100 + n))
        frame = encode_setpoint(4, 17, torques)
        assert frame.is_fd is (n > 3)
        assert len(frame.data) == (32 if n > 3 else 8)
        assert frame.arbitration_id == (0x54 if n > 3 else 0x24)
        _, sp = decode(frame)
        assert isinstance(sp, Setpoint)
        assert sp.torques_mnm[:n] == torques
        assert all(v == 0 for v in sp.torques_mnm[n:])
        assert encode(Setpoint(17, torques), 4).data == frame.data


@pytest.mark.parametrize(
    ("msg", "field"),
    [
        (Setpoint(256, (0,)), "Setpoint.seq"),
        (Setpoint(-1, (0,)), "Setpoint.seq"),
        (Setpoint(0, (0, 32768)), "Setpoint.torques_mnm[1]"),
        (Setpoint(0, (0, 0, 0, 0, -32769)), "Setpoint.torques_mnm[4]"),
        (Setpoint(0, (1.5,)), "Setpoint.torques_mnm[0]"),  # type: ignore[arg-type]
        (Setpoint(0, ()), "Setpoint.torques_mnm"),
        (Setpoint(0, (0,) * 15), "Setpoint.torques_mnm"),
        (Feedback(0, 2**31, 0, FeedbackFlags(0), 0), "Feedback.position_counts"),
        (Feedback(0, 0, 0, 16, 0), "Feedback.flags"),  # type: ignore[arg-type]
        (Feedback(0, 0, 0, FeedbackFlags(0), 16), "Feedback.consecutive_misses"),
        (Feedback(0, 0, 300, FeedbackFlags(0), 1), "Feedback.applied_seq"),
        (Command(1, 256), "Command.token"),
        (Command(4, 0, 70000), "Command.period_us"),
        (Command(4, 0, 2000, 3, 5, -1), "Command.torque_limit_mnm"),
        (Status(0, 0, 0, 0, 0, 65536), "Status.total_misses"),
        (HeartbeatHost(256), "HeartbeatHost.counter"),
        (HeartbeatDrive(0, 0, 0, 256, 0, 0), "HeartbeatDrive.n"),
    ],
)
def test_encode_rejects_out_of_range_naming_the_field(msg: object, field: str) -> None:
    with pytest.raises(FieldRangeError) as info:
        encode(msg, 1)  # type: ignore[arg-type]
    assert info.value.field == field
    assert isinstance(info.value, ValueError) and isinstance(info.value, ProtocolError)


def test_encode_rejects_bad_node_and_type() -> None:
    with pytest.raises(FieldRangeError, match="node_id"):
        encode(HeartbeatHost(0), 16)
    with pytest.raises(FieldRangeError, match="node_id"):
        encode_setpoint(-1, 0, (0,))
    with pytest.raises(TypeError):
        encode("nope", 1)  # type: ignore[arg-type]


def test_decode_rejects_length_id_crc() -> None:
    good = encode(Feedback(1, 1000, 0, FeedbackFlags.ENABLED, 0), 1)
    # every single-bit flip of an E2E frame is caught (CRC-8 detects all 1-bit errors)
    for bit in range(64):
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(CrcError):
            decode(can.Message(arbitration_id=0x031, is_extended_id=False, data=data))
    # the same payload sent under another node's id fails: the id is in the CRC
    with pytest.raises(CrcError):
        decode(can.Message(arbitration_id=0x032, is_extended_id=False, data=good.data))
    with pytest.raises(FrameError, match="7 data bytes"):
        decode(can.Message(arbitration_id=0x031, is_extended_id=False, data=good.data[:7]))
    with pytest.raises(FrameError, match="unknown identifier"):
        decode(can.Message(arbitration_id=0x091, is_extended_id=False, data=good.data))
    with pytest.raises(FrameError, match="unknown identifier"):
        decode(can.Message(arbitration_id=0x00F, is_extended_id=False, data=good.data))  # 0x000
    # and 0x001 are the group frames (tests/test_multiaxis_wire_frames.py)
    with pytest.raises(FrameError, match="extended"):
        decode(can.Message(arbitration_id=0x031, is_extended_id=True, data=good.data))
    with pytest.raises(FrameError):
        decode(can.Message(arbitration_id=0x011, is_extended_id=False, is_remote_frame=True, dlc=8))
    with pytest.raises(FrameError, match="2 data bytes"):
        decode(can.Message(arbitration_id=0x051, is_extended_id=False, data=b"\0\0", is_fd=True))


def test_random_round_trips() -> None:
    rng = random.Random(2024)
    for _ in range(2000):
        node = rng.randrange(16)
        kind = rng.randrange(6)
        msg: Message
        if kind == 0:
            n = rng.randrange(1, 15)
            msg = Setpoint(
                rng.randrange(256), tuple(rng.randrange(-32768, 32768) for _ in range(n))
            )
        elif kind == 1:
            msg = Feedback(
                rng.randrange(256),
                rng.randrange(-(2**31), 2**31),
                rng.randrange(256),
                FeedbackFlags(rng.randrange(16)),
                rng.randrange(16),
            )
        elif kind == 2:
            msg = Command(
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(65536),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(65536),
            )
        elif kind == 3:
            msg = Status(
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(65536),
            )
        elif kind == 4:
            msg = HeartbeatHost(rng.randrange(256))
        else:
            msg = HeartbeatDrive(
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(65536),
                rng.randrange(256),
                rng.randrange(256),
                rng.randrange(65536),
            )
        frame = encode(msg, node)
        node_out, back = decode(frame)
        assert node_out == node
        if isinstance(msg, Setpoint):
            assert isinstance(back, Setpoint)
            assert back.seq == msg.seq
            n = len(msg.torques_mnm)
            assert back.torques_mnm[:n] == msg.torques_mnm
            assert len(back.torques_mnm) == (3 if n <= 3 else 14)
        else:
            assert back == msg
