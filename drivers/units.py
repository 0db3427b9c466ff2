"""Wire units and their conversions.

On the wire, position is an int32 count of a 655,360 counts/rev encoder that wraps modulo
2^32, and torque is an int16 in mN·m. The controller works in rad and N·m. Everything
here is plain Python arithmetic (no numpy) so the drive client's per-period path stays lean.
"""

from __future__ import annotations

import math

from drivers.protocol import FieldRangeError

__all__ = [
    "COUNTS_PER_REV",
    "INT16_MAX",
    "INT16_MIN",
    "RAD_PER_COUNT",
    "Unwrapper",
    "counts_to_rad",
    "rad_to_counts",
    "torque_mnm_to_nm",
    "torque_nm_to_mnm",
    "torque_nm_to_mnm_sat",
    "wrap_int32",
]

COUNTS_PER_REV = 655_360
"""Encoder counts per mechanical revolution (DMB1045 encoder)."""

RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV
"""Angle of one encoder count in rad."""

INT16_MIN = -32_768
INT16_MAX = 32_767
_INT32_SPAN = 1 << 32
_INT32_HALF = 1 << 31


def counts_to_rad(counts: int) -> float:
    """Convert encoder counts to rad: ``counts * 2π / COUNTS_PER_REV``."""
    return counts * RAD_PER_COUNT


def rad_to_counts(rad: float) -> int:
    """Convert rad to the nearest whole encoder count (ties away from zero).

    Raises
    ------
    FieldRangeError
        If ``rad`` is NaN or infinite.
    """
    if not math.isfinite(rad):
        raise FieldRangeError("rad", f"position {rad!r} rad is not finite")
    x = rad / RAD_PER_COUNT
    return math.floor(x + 0.5) if x >= 0.0 else -math.floor(-x + 0.5)


def torque_nm_to_mnm_sat(torque_nm: float) -> tuple[int, bool]:
    """Convert N·m to the int16 mN·m wire value, reporting saturation.

    The product ``torque_nm * 1000`` (a double) is rounded half away from zero, then
    saturated to the int16 range [-32768, 32767].

    Parameters
    ----------
    torque_nm : float
        Torque in N·m (±inf saturates).

    Returns
    -------
    tuple[int, bool]
        ``(torque_mnm, saturated)``.

    Raises
    ------
    FieldRangeError
        If ``torque_nm`` is NaN.
    """
    x = torque_nm * 1000.0
    if x >= 0.0:
        if x >= 32_767.5:
            return INT16_MAX, True
        return int(x + 0.5), False
    if x < 0.0:
        if x <= -32_768.5:
            return INT16_MIN, True
        return -int(-x + 0.5), False
    raise FieldRangeError("torque_nm", "torque is NaN")


def torque_nm_to_mnm(torque_nm: float) -> int:
    """Convert N·m to the int16 mN·m wire value (rounded half away from zero, saturated).

    See :func:`torque_nm_to_mnm_sat`, which also reports whether the value saturated.
    """
    return torque_nm_to_mnm_sat(torque_nm)[0]


def torque_mnm_to_nm(torque_mnm: int) -> float:
    """Convert a wire torque in mN·m to N·m."""
    return torque_mnm * 0.001


def wrap_int32(counts: int) -> int:
    """Reduce an integer modulo 2^32 into the signed int32 range [-2^31, 2^31).

    This is what a multi-turn encoder count looks like on the wire.
    """
    return ((counts + _INT32_HALF) & 0xFFFF_FFFF) - _INT32_HALF


class Unwrapper:
    """Track a multi-turn position from int32 wire samples that wrap modulo 2^32.

    Each update adds the shortest signed difference (mod 2^32) from the previous sample,
    so the result is exact as long as the shaft moves less than 2^31 counts (3,276 rev)
    between two samples.

    Parameters
    ----------
    start_counts : int or None
        A multi-turn value the first sample is near (the first result is the integer
        congruent to the sample mod 2^32 closest to it). ``None``: the first sample is
        taken at face value, as a signed int32.
    """

    __slots__ = ("_last_wire", "_start", "_total")

    def __init__(self, start_counts: int | None = None) -> None:
        self._start = start_counts
        self._last_wire: int | None = None
        self._total = 0

    def reset(self, start_counts: int | None = None) -> None:
        """Forget the history; the next sample starts a new track (see the class doc)."""
        self._start = start_counts
        self._last_wire = None
        self._total = 0

    @property
    def started(self) -> bool:
        """Whether at least one sample has been seen since construction or reset."""
        return self._last_wire is not None

    @property
    def counts(self) -> int:
        """The multi-turn position of the last sample, in counts (0 before the first)."""
        return self._total

    def update(self, wire_counts: int) -> int:
        """Feed one wire sample (any int, taken mod 2^32); return the multi-turn count."""
        last = self._last_wire
        if last is None:
            wire = wrap_int32(wire_counts)
            start = self._start
            self._total = wire if start is None else start + wrap_int32(wire - start)
        else:
            self._total += ((wire_counts - last + _INT32_HALF) & 0xFFFF_FFFF) - _INT32_HALF
        self._last_wire = wire_counts
        return self._total
