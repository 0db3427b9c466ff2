"""CRC-8/SAE-J1850, the end-to-end checksum of the periodic frames.

Parameters (Rocksoft model, as in the AUTOSAR ``Crc_CalculateCRC8`` routine):
width 8, poly 0x1D, init 0xFF, refin/refout false, xorout 0xFF; the check value of
ASCII ``"123456789"`` is 0x4B. Table-driven, one lookup per byte.
"""

from __future__ import annotations

__all__ = [
    "CRC8_CHECK",
    "CRC8_INIT",
    "CRC8_POLY",
    "CRC8_TABLE",
    "CRC8_XOROUT",
    "crc8",
    "crc8_register",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
CRC8_CHECK = 0x4B  # crc8(b"123456789")


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        reg = byte
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
        table.append(reg)
    return tuple(table)


CRC8_TABLE: tuple[int, ...] = _make_table(CRC8_POLY)


def crc8_register(data: bytes | bytearray | memoryview, register: int = CRC8_INIT) -> int:
    """Advance the raw CRC register over ``data`` (no final xor).

    Parameters
    ----------
    data : bytes-like
        Bytes to feed, in order.
    register : int
        Register value to start from (``CRC8_INIT`` for a fresh computation, or the result
        of an earlier call to continue one).

    Returns
    -------
    int
        The register after the last byte; ``register ^ CRC8_XOROUT`` is the CRC.
    """
    table = CRC8_TABLE
    for byte in data:
        register = table[register ^ byte]
    return register


def crc8(data: bytes | bytearray | memoryview, register: int = CRC8_INIT) -> int:
    """CRC-8/SAE-J1850 of ``data``.

    Parameters
    ----------
    data : bytes-like
        The message bytes.
    register : int
        Starting register (default ``CRC8_INIT``); pass a value from :func:`crc8_register`
        to checksum a message fed in pieces.

    Returns
    -------
    int
        The checksum, 0..255. ``crc8(b"123456789") == 0x4B``.
    """
    table = CRC8_TABLE
    for byte in data:
        register = table[register ^ byte]
    return register ^ CRC8_XOROUT
