"""The slcan (Lawicel CAN232/CANUSB) ASCII frame format, as python-can 4.6 speaks it.

Pure functions, no I/O. One frame is one line terminated by ``\\r``:

==========  ===========================================  ==============================
command     layout                                       meaning
==========  ===========================================  ==============================
``t``       ``tIIILDD..``  3 hex id, DLC digit 0-8       standard data frame
``T``       ``TIIIIIIIILDD..`` 8 hex id                  extended data frame
``r``/``R`` ``rIIIL`` / ``RIIIIIIIIL``                   remote frames (no data)
``d``/``D`` ``dIIIL..`` L = FD DLC code 0-F (hex)        CAN FD, no bit-rate switch
``b``/``B`` as ``d``/``D``                               CAN FD with bit-rate switch
==========  ===========================================  ==============================

The FD letters are the non-standard CANable 2.0 extension that python-can's ``slcan``
interface implements (``d``/``D``/``b``/``B`` plus ``Y2``/``Y5`` data bit rates). python-can
ignores anything after the data bytes (it stamps received frames with ``time.time()``), so the
optional Lawicel timestamp (``Z1``: 4 hex digits, milliseconds modulo 60 000) may be appended.
"""

from __future__ import annotations

import binascii

import can

from drivers.errors import FrameError

__all__ = [
    "FD_DLC_TO_LEN",
    "FD_LEN_TO_DLC",
    "decode_frame",
    "encode_frame",
]

#: CAN FD DLC code -> payload length in bytes (ISO 11898-1).
FD_DLC_TO_LEN: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: payload length -> CAN FD DLC code, for the lengths CAN FD allows.
FD_LEN_TO_DLC: dict[int, int] = {n: code for code, n in enumerate(FD_DLC_TO_LEN)}

_HEX = frozenset(b"0123456789ABCDEFabcdef")
_STD_MAX = 0x7FF
_EXT_MAX = 0x1FFFFFFF


def encode_frame(msg: can.Message, *, timestamp_ms: int | None = None) -> bytes:
    """Encode one frame as the slcan line an adapter sends to the host.

    Parameters
    ----------
    msg : can.Message
        The frame. Classic data and remote frames and CAN FD frames (payload length one of
        :data:`FD_DLC_TO_LEN`) are representable; error frames are not.
    timestamp_ms : int or None
        If given, the Lawicel timestamp (milliseconds, reduced modulo 60 000) appended after
        the data, as an adapter does after ``Z1``.

    Returns
    -------
    bytes
        The line including its ``\\r`` terminator, e.g. ``b"t1232ABCD\\r"``.

    Raises
    ------
    FrameError
        For error frames, ids out of range, classic frames longer than 8 bytes or FD payload
        lengths CAN FD does not have.
    """
    if msg.is_error_frame:
        raise FrameError("slcan cannot carry error frames")
    can_id = msg.arbitration_id
    ext = msg.is_extended_id
    if can_id < 0 or can_id > (_EXT_MAX if ext else _STD_MAX):
        raise FrameError(f"arbitration id 0x{can_id:X} out of range (extended={ext})")
    if msg.is_fd:
        if msg.is_remote_frame:
            raise FrameError("CAN FD has no remote frames")
        length = len(msg.data)
        code = FD_LEN_TO_DLC.get(length)
        if code is None:
            raise FrameError(f"{length} bytes is not a CAN FD payload length")
        letter = ("B" if ext else "b") if msg.bitrate_switch else ("D" if ext else "d")
        head = f"{letter}{can_id:08X}{code:X}" if ext else f"{letter}{can_id:03X}{code:X}"
        body = binascii.hexlify(msg.data).upper()
    elif msg.is_remote_frame:
        dlc = msg.dlc
        if not 0 <= dlc <= 8:
            raise FrameError(f"classic DLC {dlc} out of range")
        head = f"R{can_id:08X}{dlc:d}" if ext else f"r{can_id:03X}{dlc:d}"
        body = b""
    else:
        dlc = len(msg.data)
        if dlc > 8:
            raise FrameError(f"classic frame with {dlc} bytes (set is_fd for CAN FD)")
        head = f"T{can_id:08X}{dlc:d}" if ext else f"t{can_id:03X}{dlc:d}"
        body = binascii.hexlify(msg.data).upper()
    tail = b"\r" if timestamp_ms is None else f"{timestamp_ms % 60000:04X}\r".encode()
    return head.encode() + body + tail


def _hex_int(field: bytes) -> int:
    if not field or not _HEX.issuperset(field):
        raise FrameError(f"not a hex field: {field!r}")
    return int(field, 16)


def decode_frame(line: bytes, *, timestamp: float = 0.0, channel: str | None = None) -> can.Message:
    """Decode one slcan frame line sent by the host (without its ``\\r``).

    The layout must be exact: id width, DLC and data length agree and nothing follows the
    data (python-can never sends a timestamp to the adapter).

    Parameters
    ----------
    line : bytes
        The line, first byte one of ``tTrRdDbB``, terminator stripped.
    timestamp : float
        Receive timestamp to put in the message (seconds, python-can convention ``time.time()``).
    channel : str or None
        Channel name to put in the message.

    Returns
    -------
    can.Message
        The frame, ``is_rx=True``.

    Raises
    ------
    FrameError
        If the line is not a well-formed frame.
    """
    if not line:
        raise FrameError("empty line")
    letter = line[0:1]
    ext = letter in b"TRDB"
    id_end = 9 if ext else 4
    if len(line) < id_end + 1:
        raise FrameError(f"truncated frame {line!r}")
    can_id = _hex_int(line[1:id_end])
    if can_id > (_EXT_MAX if ext else _STD_MAX):
        raise FrameError(f"arbitration id 0x{can_id:X} out of range in {line!r}")
    code = line[id_end] - 48
    if letter in b"rR":
        if not 0 <= code <= 8 or len(line) != id_end + 1:
            raise FrameError(f"bad remote frame {line!r}")
        return can.Message(
            timestamp=timestamp,
            arbitration_id=can_id,
            is_extended_id=ext,
            is_remote_frame=True,
            dlc=code,
            is_rx=True,
            channel=channel,
            check=False,
        )
    is_fd = letter in b"dDbB"
    if is_fd:
        code = _hex_int(line[id_end : id_end + 1])
        length = FD_DLC_TO_LEN[code]
    elif letter in b"tT":
        if not 0 <= code <= 8:
            raise FrameError(f"bad DLC in {line!r}")
        length = code
    else:
        raise FrameError(f"not a frame command: {line!r}")
    data_hex = line[id_end + 1 :]
    if len(data_hex) != 2 * length or not _HEX.issuperset(data_hex):
        raise FrameError(f"data does not match DLC in {line!r}")
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id,
        is_extended_id=ext,
        data=binascii.unhexlify(data_hex),
        dlc=length,
        is_fd=is_fd,
        bitrate_switch=letter in b"bB",
        is_rx=True,
        channel=channel,
        check=False,
    )
