"""The group frames (issue 19): GroupSync (0x001) and GroupTorqueOff (0x000).

Golden bytes as docs/multi_axis.md proposed them (recomputed here with the CRC of
drivers/crc.py), the hand codec against cantools' reading of drivers/hil_drive.dbc on seeded
random frames in both directions, the end-to-end check of GroupSync, and arbitration order.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

import drivers
from drivers.crc import crc8
from drivers.errors import CrcError, FieldRangeError, FrameError
from drivers.protocol import (
    FaultCode,
    GroupKind,
    GroupSync,
    GroupSyncFlags,
    GroupTorqueOff,
    dbc_signals,
    decode,
    e2e_crc,
    encode,
    encode_group_sync,
)

DBC_PATH = Path(drivers.__file__).with_name("hil_drive.dbc")
SAMPLES = 2000


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC_PATH), strict=True)


@pytest.mark.parametrize(
    ("msg", "wire"),
    [
        (GroupSync(5, 1), "001#05B801"),
        (GroupSync(5, 1, GroupSyncFlags.MASTER_FAULT), "001#057511"),
        (GroupSync(0, 1), "001#00D901"),
        (GroupTorqueOff(FaultCode.INJECTED, 2), "000#0602"),
        (GroupTorqueOff(FaultCode.NONE, 15), "000#000F"),
    ],
)
def test_golden_bytes(msg: GroupSync | GroupTorqueOff, wire: str) -> None:
    frame = encode(msg)
    arb, data = wire.split("#")
    assert frame.arbitration_id == int(arb, 16)
    assert not frame.is_extended_id and not frame.is_fd
    assert bytes(frame.data).hex().upper() == data
    node, back = decode(frame)
    assert back == msg
    assert node == int(arb, 16) & 0xF  # the low nibble: the kind


def test_group_sync_crc_is_the_periodic_frames_crc() -> None:
    """CRC-8/SAE-J1850 over the data id 0x001 (2 bytes LE), byte 0 and byte 2."""
    for seq in (0, 5, 255):
        for packed in (0x01, 0x11, 0xF3):
            expected = crc8(bytes((0x01, 0x00, seq, packed)))
            assert e2e_crc(0x001, bytes((seq, 0, packed))) == expected
            frame = encode_group_sync(seq, packed & 0xF, packed >> 4)
            assert frame.data[1] == expected


def test_group_sync_bad_crc_and_lengths_refused() -> None:
    good = encode(GroupSync(7, 3))
    for bit in range(24):
        if 8 <= bit < 16:
            continue  # the CRC byte itself: a different value, still refused below
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(CrcError):
            decode(can.Message(arbitration_id=0x001, is_extended_id=False, data=data))
    data = bytearray(good.data)
    data[1] ^= 0x40
    with pytest.raises(CrcError):
        decode(can.Message(arbitration_id=0x001, is_extended_id=False, data=data))
    with pytest.raises(FrameError, match="expected 3"):
        decode(can.Message(arbitration_id=0x001, is_extended_id=False, data=b"\x07\x00"))
    with pytest.raises(FrameError, match="expected 2"):
        decode(can.Message(arbitration_id=0x000, is_extended_id=False, data=b"\x06"))
    for arb in range(0x002, 0x010):  # the rest of function 0 is unassigned
        with pytest.raises(FrameError, match="unknown identifier"):
            decode(can.Message(arbitration_id=arb, is_extended_id=False, data=b"\x00\x00"))


def test_field_ranges_named() -> None:
    with pytest.raises(FieldRangeError, match=r"GroupSync\.master_node"):
        encode(GroupSync(0, 16))
    with pytest.raises(FieldRangeError, match=r"GroupSync\.seq"):
        encode_group_sync(256, 1)
    with pytest.raises(FieldRangeError, match=r"GroupTorqueOff\.axis_node"):
        encode(GroupTorqueOff(0, 256))


def test_group_frames_win_arbitration() -> None:
    """GroupTorqueOff beats GroupSync, which beats every per-node frame (lowest id wins)."""
    off = encode(GroupTorqueOff(FaultCode.WATCHDOG, 1)).arbitration_id
    sync = encode(GroupSync(0, 1)).arbitration_id
    assert off == GroupKind.TORQUE_OFF < sync == GroupKind.SYNC < 0x010


@pytest.mark.parametrize("name", ["GroupSync", "GroupTorqueOff"])
def test_hand_codec_equals_cantools(db: Any, name: str) -> None:
    rng = random.Random(f"group-{name}")
    dbc_msg = db.get_message_by_name(name)
    for _ in range(SAMPLES):
        msg: GroupSync | GroupTorqueOff
        if name == "GroupSync":
            msg = GroupSync(rng.randrange(256), rng.randrange(16),
                            GroupSyncFlags(rng.randrange(16)))
        else:
            msg = GroupTorqueOff(rng.randrange(256), rng.randrange(256))
        ours = encode(msg, rng.randrange(16))  # the node id does not matter: fixed ids
        assert ours.arbitration_id == dbc_msg.frame_id
        signals = dbc_signals(msg)
        if name == "GroupSync":
            no_crc = dbc_msg.encode({**signals, "Crc": 0}, scaling=False, strict=True)
            signals["Crc"] = e2e_crc(dbc_msg.frame_id, no_crc)
        assert bytes(ours.data) == dbc_msg.encode(signals, scaling=False, strict=True)
        # decode: random payloads (CRC patched in) read the same under both codecs
        data = bytearray(rng.randbytes(dbc_msg.length))
        if name == "GroupSync":
            data[1] = e2e_crc(dbc_msg.frame_id, data)
        _, back = decode(can.Message(arbitration_id=dbc_msg.frame_id, is_extended_id=False,
                                     data=data))
        theirs = dbc_msg.decode(bytes(data), decode_choices=False, scaling=False)
        theirs.pop("Crc", None)
        assert dbc_signals(back) == theirs


def test_dbc_group_frames(db: Any) -> None:
    sync = db.get_message_by_name("GroupSync")
    off = db.get_message_by_name("GroupTorqueOff")
    assert (sync.frame_id, sync.length, off.frame_id, off.length) == (0x001, 3, 0x000, 2)
    assert not sync.is_fd and not off.is_fd
    choices = {int(k): str(v) for k, v in off.get_signal_by_name("Reason").choices.items()}
    assert choices == {int(v): v.name for v in FaultCode}
