"""The socketcand ASCII protocol subset python-can 4.6's ``socketcand`` client speaks.

Pure functions, no I/O. Every element is ``< ... >``:

- server greeting ``< hi >``; client ``< open CHANNEL >`` -> ``< ok >``; client
  ``< rawmode >`` -> ``< ok >``;
- client -> server ``< send ID LEN B0 B1 ... >``: ID 3 hex digits (standard) or 8 (extended),
  LEN hex, each byte in hex without padding (python-can writes ``f"{x:x}"``);
- server -> client ``< frame ID SECS.USECS DATA >``: DATA is the payload as contiguous hex.

Classic socketcand has no CAN FD or remote-frame flag in rawmode. python-can's client writes and
reads payloads of any length, so this implementation carries payloads of every CAN FD length
(up to 64 bytes) as an extension; the receiving python-can client then reports them with
``is_fd=False`` and the full data.
"""

from __future__ import annotations

import binascii

from drivers.errors import FrameError

__all__ = ["FD_LENGTHS", "format_frame", "parse_send", "split_elements"]

#: payload lengths a frame may have (classic 0..8 and the CAN FD lengths).
FD_LENGTHS: frozenset[int] = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
_STD_MAX = 0x7FF
_EXT_MAX = 0x1FFFFFFF
_MAX_ELEMENT = 512  # longest legal element: a 64-byte send is about 210 characters


def format_frame(can_id: int, is_extended_id: bool, timestamp_s: float, data: bytes) -> bytes:
    """One ``< frame ... >`` element as a socketcand server sends it.

    Parameters
    ----------
    can_id : int
        Arbitration id.
    is_extended_id : bool
        29-bit id (written with 8 hex digits; standard ids with 3, which is how the client
        tells them apart).
    timestamp_s : float
        Reception time in seconds (``time.time()``), written as ``SECS.USECS``.
    data : bytes
        Payload.

    Returns
    -------
    bytes
        e.g. ``b"< frame 123 1700000000.000001 ABCD >"``.
    """
    usecs_total = round(timestamp_s * 1_000_000)
    secs, usecs = divmod(usecs_total, 1_000_000)
    ident = f"{can_id:08X}" if is_extended_id else f"{can_id:03X}"
    return (
        f"< frame {ident} {secs}.{usecs:06d} ".encode()
        + binascii.hexlify(data).upper()
        + b" >"
    )


def split_elements(buf: bytearray) -> tuple[list[bytes], bool]:
    """Cut the complete ``< ... >`` elements off the front of ``buf`` (in place).

    Returns
    -------
    elements : list of bytes
        The inner text of each complete element, without the angle brackets.
    garbage : bool
        True if bytes outside any element, or an element too long to be legal, were discarded.
    """
    elements: list[bytes] = []
    garbage = False
    pos = 0
    n = len(buf)
    while pos < n:
        start = buf.find(b"<", pos)
        if start < 0:
            garbage = garbage or bool(buf[pos:].strip())
            pos = n
            break
        if buf[pos:start].strip():
            garbage = True
        end = buf.find(b">", start)
        if end < 0:
            if n - start > _MAX_ELEMENT:
                garbage = True
                pos = n
            else:
                pos = start
            break
        elements.append(bytes(buf[start + 1 : end]))
        pos = end + 1
    del buf[:pos]
    return elements, garbage


def parse_send(tokens: list[bytes]) -> tuple[int, bool, bytes]:
    """Decode the tokens of a ``< send ID LEN B0 .. >`` element (``tokens[0] == b"send"``).

    Returns
    -------
    can_id : int
    is_extended_id : bool
    data : bytes

    Raises
    ------
    FrameError
        Id not 3 or 8 hex digits or out of range, LEN not matching the byte count, a byte
        not 1-2 hex digits, or a payload length CAN FD does not have.
    """
    if len(tokens) < 3:
        raise FrameError(f"truncated send element {tokens!r}")
    ident = tokens[1]
    try:
        can_id = int(ident, 16)
        length = int(tokens[2], 16)
        payload = bytes(int(tok, 16) for tok in tokens[3:] if len(tok) <= 2)
    except ValueError as err:
        raise FrameError(f"bad send element {tokens!r}") from err
    if len(ident) == 3:
        ext = False
        if can_id > _STD_MAX:
            raise FrameError(f"standard id 0x{can_id:X} out of range")
    elif len(ident) == 8:
        ext = True
        if can_id > _EXT_MAX:
            raise FrameError(f"extended id 0x{can_id:X} out of range")
    else:
        raise FrameError(f"id {ident!r} is neither 3 nor 8 hex digits")
    if len(payload) != len(tokens) - 3 or len(payload) != length or length not in FD_LENGTHS:
        raise FrameError(f"length {length} does not match the {len(tokens) - 3} data bytes")
    return can_id, ext, payload
