"""The hand-written codec is byte-identical to cantools' reading of drivers/hil_drive.dbc.

For every frame type and thousands of seeded random messages: (1) encode — our bytes equal
cantools' encoding of the same signal values, where the Crc signal value is computed by our
CRC over cantools' own bytes; (2) decode — random payloads (with a valid CRC patched in for
the E2E frames) decode to the same field values under both codecs.
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

import drivers
from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    FrameLengths,
    Function,
    HeartbeatDrive,
    HeartbeatHost,
    Message,
    MissReport,
    Opcode,
    Result,
    Setpoint,
    Status,
    dbc_signals,
    decode,
    e2e_crc,
    encode,
)

DBC_PATH = Path(drivers.__file__).with_name("hil_drive.dbc")
SAMPLES = 2000
E2E = {Function.SETPOINT, Function.SETPOINT_FD, Function.FEEDBACK}


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC_PATH), strict=True)


def _u(rng: random.Random, bits: int) -> int:
    return rng.randrange(1 << bits)


def _i(rng: random.Random, bits: int) -> int:
    return rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))


GENERATORS: dict[str, Callable[[random.Random], Message]] = {
    "Setpoint": lambda r: Setpoint(_u(r, 8), tuple(_i(r, 16) for _ in range(r.randrange(1, 4)))),
    "SetpointFD": lambda r: Setpoint(_u(r, 8), tuple(_i(r, 16) for _ in range(r.randrange(4, 15)))),
    "Feedback": lambda r: Feedback(
        _u(r, 8), _i(r, 32), _u(r, 8), FeedbackFlags(_u(r, 4)), _u(r, 4)
    ),
    "Command": lambda r: Command(_u(r, 8), _u(r, 8), _u(r, 16), _u(r, 8), _u(r, 8), _u(r, 16)),
    "Status": lambda r: Status(_u(r, 8), _u(r, 8), _u(r, 8), _u(r, 8), _u(r, 8), _u(r, 16)),
    "HeartbeatHost": lambda r: HeartbeatHost(_u(r, 8)),
    "HeartbeatDrive": lambda r: HeartbeatDrive(
        _u(r, 8), _u(r, 8), _u(r, 16), _u(r, 8), _u(r, 8), _u(r, 16)
    ),
    "MissReport": lambda r: MissReport(_u(r, 16), _u(r, 16), _u(r, 16), _u(r, 8)),
}


def test_dbc_matches_protocol_tables(db: Any) -> None:
    """The DBC defines exactly our frame types, ids (node 1), lengths, FD flag and enums."""
    expected = {
        "Command": (Function.COMMAND, FrameLengths.COMMAND),
        "Setpoint": (Function.SETPOINT, FrameLengths.SETPOINT),
        "Feedback": (Function.FEEDBACK, FrameLengths.FEEDBACK),
        "Status": (Function.STATUS, FrameLengths.STATUS),
        "SetpointFD": (Function.SETPOINT_FD, FrameLengths.SETPOINT_FD),
        "HeartbeatHost": (Function.HEARTBEAT_HOST, FrameLengths.HEARTBEAT_HOST),
        "HeartbeatDrive": (Function.HEARTBEAT_DRIVE, FrameLengths.HEARTBEAT_DRIVE),
        "MissReport": (Function.MISS_REPORT, FrameLengths.MISS_REPORT),
    }
    group = {"GroupTorqueOff", "GroupSync"}  # fixed ids: tests/test_multiaxis_wire_frames.py
    assert {m.name for m in db.messages} == set(expected) | group
    for name, (function, length) in expected.items():
        m = db.get_message_by_name(name)
        assert m.frame_id == (function << 4) | 1
        assert m.length == length
        assert m.is_fd is (name == "SetpointFD")
        assert not m.is_extended_frame
        bits = sorted((s.start, s.start + s.length) for s in m.signals)
        assert bits[0][0] == 0 and bits[-1][1] == 8 * length  # signals tile the payload
        assert all(a[1] == b[0] for a, b in itertools.pairwise(bits))
        assert all(s.byte_order == "little_endian" for s in m.signals)

    def choices(msg: str, sig: str) -> dict[int, str]:
        return {
            int(k): str(v)
            for k, v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.items()
        }

    assert choices("Command", "Opcode") == {int(v): v.name for v in Opcode}
    assert choices("Status", "State") == {int(v): v.name for v in DriveState}
    assert choices("HeartbeatDrive", "State") == {int(v): v.name for v in DriveState}
    assert choices("Status", "FaultCode") == {int(v): v.name for v in FaultCode}
    assert choices("Status", "Result") == {int(v): v.name for v in Result}
    assert choices("Status", "ReplyOpcode") == {
        0: "UNSOLICITED",
        **{int(v): v.name for v in Opcode},
    }


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_hand_encode_equals_cantools(db: Any, name: str) -> None:
    rng = random.Random(f"encode-{name}")
    dbc_msg = db.get_message_by_name(name)
    function = dbc_msg.frame_id >> 4
    for _ in range(SAMPLES):
        node = rng.randrange(16)
        arb = (function << 4) | node
        msg = GENERATORS[name](rng)
        ours = encode(msg, node)
        assert ours.arbitration_id == arb
        assert ours.is_fd is dbc_msg.is_fd
        signals = dbc_signals(msg)
        if function in E2E:
            no_crc = dbc_msg.encode({**signals, "Crc": 0}, scaling=False, strict=True)
            signals["Crc"] = e2e_crc(arb, no_crc)
        theirs = dbc_msg.encode(signals, scaling=False, strict=True)
        assert bytes(ours.data) == theirs, (name, msg)


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_hand_decode_equals_cantools(db: Any, name: str) -> None:
    rng = random.Random(f"decode-{name}")
    dbc_msg = db.get_message_by_name(name)
    function = dbc_msg.frame_id >> 4
    for _ in range(SAMPLES):
        node = rng.randrange(16)
        arb = (function << 4) | node
        data = bytearray(rng.randbytes(dbc_msg.length))
        if function in E2E:
            data[1] = e2e_crc(arb, data)
        frame = can.Message(
            arbitration_id=arb, is_extended_id=False, data=data, is_fd=dbc_msg.is_fd
        )
        node_out, msg = decode(frame)
        assert node_out == node
        theirs = dbc_msg.decode(bytes(data), decode_choices=False, scaling=False)
        ours = dbc_signals(msg)
        for ignored in ("Reserved", "Pad"):
            ours.pop(ignored, None)
            theirs.pop(ignored, None)
        theirs.pop("Crc", None)
        assert ours == theirs, (name, data.hex())
