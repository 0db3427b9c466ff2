"""The bus as a budget: frames per period per axis and the worst-case bus load (issue 19).

Frame lengths (11-bit identifiers, the only kind both protocols use), in bits on the wire
including the 3-bit intermission:

- Classic CAN, d data bytes: 47 + 8d bits before stuffing (SOF 1, identifier 11, RTR 1, IDE 1,
  r0 1, DLC 4, CRC 15, CRC delimiter 1, ACK 1, ACK delimiter 1, EOF 7, intermission 3) plus at
  most ⌊(34 + 8d − 1)/4⌋ stuff bits: stuffing covers the 34 + 8d bits from SOF to the end of
  the CRC, the first stuff bit comes after 5 equal bits and every further one after 4 (Davis,
  Burns, Bril & Lukkien, "Controller Area Network (CAN) schedulability analysis: refuted,
  revisited and revised", Real-Time Systems 35, 2007, section 3, with g = 34). 8 bytes: 111 + 24
  = 135 bits, the figure of the Linux kernel's ``include/linux/can/length.h``.
- CAN FD (ISO 11898-1:2015, ISO CRC), d data bytes, without bit-rate switch (the hil protocol's
  SetpointFD is sent with ``bitrate_switch=False``, drivers/PROTOCOL.md, so the whole frame is
  at the nominal rate): SOF 1, identifier 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4
  (22 bits), data 8d, stuff count 4, CRC 17 (d <= 16) or 21, fixed stuff bits 1 + ⌊(4 + CRC)/4⌋
  (6 or 7: one before the stuff count and one after every 4 bits of the CRC field), CRC
  delimiter 1, ACK 1, ACK delimiter 1, EOF 7, intermission 3; dynamic stuffing covers only the
  22 + 8d bits from SOF to the end of the data, at most ⌊(22 + 8d − 1)/4⌋ bits (Vector's CAN FD
  e-learning, "bit stuffing for CAN FD"; the kernel's ``can_frame_bits()`` gives 579 bits
  unstuffed and 712 worst case for 64 bytes, as this module does).

Frames per period (steady streaming, drivers/PROTOCOL.md and drivers/CIA402.md):

- hil protocol, per axis: Feedback (8 bytes) and Setpoint (8, n <= 3) or SetpointFD (32 bytes,
  CAN FD, 4 <= n <= 14) every period; HeartbeatHost (2), HeartbeatDrive (8) and the MissReport
  (8) that goes with every HeartbeatDrive, once every ``max(1, round(0.1 s / T))`` periods (the
  loop's and the drive's 10 Hz). Shared by a group of two or more axes: the time master's
  GroupSync (3 bytes) every period (drivers/PROTOCOL.md, "Group frames"; a lone drive sends
  none). A MissReport before a missed period's Feedback, a GroupTorqueOff and Command/Status
  exchanges are not steady traffic and are left out.
- CiA 402: n SYNCs per period (1 byte: the counter of 0x1019), shared by every node on the bus
  (one SYNC for all, as the standard intends); per axis n RPDO1 (0x6071, 2 bytes) and one
  TPDO1 (0x6041, 0x6064, 0x2001: 8 bytes); heartbeats of 1 byte, one per drive every
  ``DRIVE_HEARTBEAT_MS`` and one for the host (shared) every ``HOST_HEARTBEAT_MS``.

The load is the worst-case bits per period over the bits the bus carries in a period
(bitrate × T). A configuration above :data:`LOAD_LIMIT` (80 %) is refused before anything
reaches the wire (:func:`check_bus_load`); the headroom is for retransmissions after errors,
arbitration jitter and on-demand frames. The arithmetic is exact (``fractions.Fraction``), so a
figure on the limit is decided the same way everywhere. ``tools/bus_budget.py`` prints the
table of docs/multi_axis.md from :func:`max_axes`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from drivers.cia402.client import DRIVE_HEARTBEAT_MS, HOST_HEARTBEAT_MS
from drivers.errors import ParameterError
from drivers.protocol import HEARTBEAT_PERIOD_S, MAX_N, MAX_NODE_ID, FrameLengths

__all__ = [
    "CIA402_MAX_N",
    "LOAD_LIMIT",
    "PROTOCOLS",
    "BusLoad",
    "BusLoadError",
    "FrameRate",
    "bus_load",
    "check_bus_load",
    "classic_frame_bits",
    "fd_frame_bits",
    "frame_rates",
    "max_axes",
]

#: The largest bus load a configuration may have (worst-case stuffing).
LOAD_LIMIT = Fraction(4, 5)
#: The protocols (``[drive] protocol``).
PROTOCOLS = ("hil", "cia402")
#: CiA 402: at most 16 sub-periods (the 16-bit RPDO miss mask 0x2001, drivers/CIA402.md).
CIA402_MAX_N = 16
#: The hil protocol's heartbeat interval (HeartbeatHost, HeartbeatDrive + MissReport), s.
HIL_HEARTBEAT_S = Fraction(HEARTBEAT_PERIOD_S).limit_denominator(1000)  # drivers.protocol
#: Classic CAN frames carry at most 8 bytes; the hil protocol's n <= 3 fit one Setpoint.
_CLASSIC_SETPOINT_MAX_N = 3
#: CiA 402 process data (drivers/CIA402.md, "Which SYNC latches which u_j"), bytes.
_SYNC_BYTES = 1  # the SYNC counter (0x1019)
_RPDO_BYTES = 2  # 0x6071 target torque, INTEGER16
_TPDO_BYTES = 8  # 0x6041 statusword u16, 0x6064 position i32, 0x2001 miss mask u16
_HEARTBEAT_BYTES = 1  # NMT state
#: Node ids: hil protocol 0..15 (4 bits of the id); CANopen 1..127 less the host's 0x7F.
_MAX_AXES = {"hil": MAX_NODE_ID + 1, "cia402": 126}


class BusLoadError(ParameterError):
    """A configuration would load the bus above :data:`LOAD_LIMIT`; the message has the figure."""


def classic_frame_bits(data_bytes: int) -> tuple[int, int]:
    """(bits before stuffing, worst-case stuff bits) of a classic CAN frame, 11-bit id."""
    if not 0 <= data_bytes <= 8:
        raise ParameterError(f"data_bytes: a classic CAN frame has 0..8, got {data_bytes!r}")
    return 47 + 8 * data_bytes, (34 + 8 * data_bytes - 1) // 4


_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_frame_bits(data_bytes: int) -> tuple[int, int]:
    """(bits before dynamic stuffing, worst-case dynamic stuff bits) of a CAN FD frame, 11-bit
    id, no bit-rate switch. The fixed stuff bits of the CRC field are in the first figure."""
    if data_bytes not in _FD_LENGTHS:
        raise ParameterError(f"data_bytes: a CAN FD frame has one of {_FD_LENGTHS}, "
                             f"got {data_bytes!r}")
    crc = 17 if data_bytes <= 16 else 21
    fixed_stuff = 1 + (4 + crc) // 4
    head = 22 + 8 * data_bytes
    return head + 4 + crc + fixed_stuff + 13, (head - 1) // 4


@dataclass(frozen=True, slots=True)
class FrameRate:
    """One periodic frame stream.

    Attributes
    ----------
    name : str
        The frame (``"Feedback"``, ``"SYNC"``...).
    data_bytes : int
        Its data length.
    fd : bool
        A CAN FD frame (the bus must be CAN FD).
    per_period : Fraction
        Frames per control period.
    shared : bool
        One stream for the whole bus (the CiA 402 SYNC, the host's CANopen heartbeat, the hil
        protocol's GroupSync) rather than one per axis.
    group : bool
        Sent only by a group of two or more axes (the hil protocol's GroupSync: a lone drive
        is its own time base).
    """

    name: str
    data_bytes: int
    fd: bool
    per_period: Fraction
    shared: bool = False
    group: bool = False

    @property
    def bits(self) -> tuple[int, int]:
        """(bits before stuffing, worst-case stuff bits) of one frame."""
        return fd_frame_bits(self.data_bytes) if self.fd else classic_frame_bits(self.data_bytes)

    @property
    def worst_bits(self) -> int:
        """Bits of one frame with worst-case stuffing."""
        return sum(self.bits)


def _axes(count: int) -> str:
    return f"{count} ax{'is' if count == 1 else 'es'}"


def _period(period_s: float) -> Fraction:
    p = float(period_s)
    if not math.isfinite(p) or p <= 0.0:
        raise ParameterError(f"period_s: must be finite and > 0, got {period_s!r}")
    # 0.002 is not a binary fraction: take the decimal the user wrote (to the nanosecond)
    return Fraction(p).limit_denominator(10**9)


def _check_n(protocol: str, n: int) -> None:
    if protocol not in PROTOCOLS:
        raise ParameterError(f"protocol: one of {PROTOCOLS}, got {protocol!r}")
    top = MAX_N if protocol == "hil" else CIA402_MAX_N
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= top:
        raise ParameterError(f"n: protocol {protocol} takes 1..{top}, got {n!r}")


def frame_rates(protocol: str, n: int, period_s: float) -> tuple[FrameRate, ...]:
    """The steady frame streams of one axis (and the shared ones) at period T and n."""
    _check_n(protocol, n)
    t = _period(period_s)
    if protocol == "hil":
        hb = Fraction(1, max(1, round(HIL_HEARTBEAT_S / t)))
        if n <= _CLASSIC_SETPOINT_MAX_N:
            setpoint = FrameRate("Setpoint", FrameLengths.SETPOINT, False, Fraction(1))
        else:
            setpoint = FrameRate("SetpointFD", FrameLengths.SETPOINT_FD, True, Fraction(1))
        return (
            FrameRate("Feedback", FrameLengths.FEEDBACK, False, Fraction(1)),
            setpoint,
            FrameRate("HeartbeatHost", FrameLengths.HEARTBEAT_HOST, False, hb),
            FrameRate("HeartbeatDrive", FrameLengths.HEARTBEAT_DRIVE, False, hb),
            FrameRate("MissReport", FrameLengths.MISS_REPORT, False, hb),
            FrameRate("GroupSync", FrameLengths.GROUP_SYNC, False, Fraction(1), shared=True,
                      group=True),
        )
    return (
        FrameRate("SYNC", _SYNC_BYTES, False, Fraction(n), shared=True),
        FrameRate("RPDO1", _RPDO_BYTES, False, Fraction(n)),
        FrameRate("TPDO1", _TPDO_BYTES, False, Fraction(1)),
        FrameRate("drive heartbeat", _HEARTBEAT_BYTES, False,
                  t / Fraction(DRIVE_HEARTBEAT_MS, 1000)),
        FrameRate("host heartbeat", _HEARTBEAT_BYTES, False,
                  t / Fraction(HOST_HEARTBEAT_MS, 1000), shared=True),
    )


@dataclass(frozen=True, slots=True)
class BusLoad:
    """The budget of N axes on one bus (:func:`bus_load`)."""

    protocol: str
    axes: int
    n: int
    period_s: float
    bitrate_bps: int
    frames: tuple[FrameRate, ...]
    #: Worst-case bits per period of all streams (shared ones once, the others per axis).
    worst_bits_per_period: Fraction
    #: The same before stuffing.
    bits_per_period: Fraction

    @property
    def frames_per_period_per_axis(self) -> Fraction:
        """Frames per period that each axis adds (shared streams not counted)."""
        return sum((f.per_period for f in self.frames if not f.shared), Fraction(0))

    @property
    def frames_per_period(self) -> Fraction:
        """All frames per period on the bus."""
        return sum((f.per_period * (1 if f.shared else self.axes) for f in self.frames),
                   Fraction(0))

    @property
    def load(self) -> Fraction:
        """Bus load with worst-case stuffing, a fraction of the bus time (0.8 = 80 %)."""
        return self.worst_bits_per_period / (self.bitrate_bps * _period(self.period_s))

    @property
    def nominal_load(self) -> Fraction:
        """Bus load without stuffing."""
        return self.bits_per_period / (self.bitrate_bps * _period(self.period_s))

    @property
    def needs_fd(self) -> bool:
        """Whether a frame is CAN FD (the bus and every node must be FD-capable)."""
        return any(f.fd for f in self.frames)

    def summary(self) -> str:
        """One line: ``bus: 2 axes, hil, n=2, T=2 ms: 4.12 frames/period, 27.7 % load ...``."""
        return (f"bus: {_axes(self.axes)}, {self.protocol}, n={self.n}, "
                f"T={self.period_s * 1e3:g} ms, {self.bitrate_bps / 1e3:g} kbit/s: "
                f"{float(self.frames_per_period):.3f} frames/period "
                f"({float(self.frames_per_period_per_axis):.3f} per axis), load "
                f"{float(self.load) * 100:.1f} % worst case ({float(self.nominal_load) * 100:.1f}"
                f" % unstuffed){', CAN FD' if self.needs_fd else ''}")

    def as_dict(self) -> dict[str, Any]:
        """Plain figures for ``--json``."""
        return {
            "protocol": self.protocol, "axes": self.axes, "n": self.n,
            "period_s": self.period_s, "bitrate_bps": self.bitrate_bps,
            "frames_per_period": float(self.frames_per_period),
            "frames_per_period_per_axis": float(self.frames_per_period_per_axis),
            "worst_bits_per_period": float(self.worst_bits_per_period),
            "load": float(self.load), "nominal_load": float(self.nominal_load),
            "needs_fd": self.needs_fd,
            "frames": [{"name": f.name, "data_bytes": f.data_bytes, "fd": f.fd,
                        "per_period": float(f.per_period), "shared": f.shared,
                        "worst_bits": f.worst_bits} for f in self.frames],
        }


def bus_load(axes: int, protocol: str, n: int, period_s: float, bitrate_bps: int) -> BusLoad:
    """The bus budget of ``axes`` axes of ``protocol`` at T = ``period_s``, n, ``bitrate_bps``.

    Raises
    ------
    ParameterError
        An unknown protocol, n out of the protocol's range, T <= 0, a bitrate <= 0, or more
        axes than the protocol has node ids (hil: 16, CiA 402: 126).
    """
    frames = frame_rates(protocol, n, period_s)
    if isinstance(axes, bool) or not isinstance(axes, int) or not 1 <= axes <= _MAX_AXES[protocol]:
        raise ParameterError(f"axes: protocol {protocol} has node ids for 1.."
                             f"{_MAX_AXES[protocol]} axes, got {axes!r}")
    if isinstance(bitrate_bps, bool) or not isinstance(bitrate_bps, int) or bitrate_bps <= 0:
        raise ParameterError(f"bitrate_bps: must be an integer > 0, got {bitrate_bps!r}")
    if axes == 1:
        frames = tuple(f for f in frames if not f.group)
    worst, plain = Fraction(0), Fraction(0)
    for f in frames:
        count = f.per_period * (1 if f.shared else axes)
        worst += count * f.worst_bits
        plain += count * f.bits[0]
    return BusLoad(protocol, axes, n, float(period_s), bitrate_bps, frames, worst, plain)


def check_bus_load(load: BusLoad, limit: Fraction = LOAD_LIMIT) -> None:
    """Refuse a configuration whose worst-case load is above ``limit``.

    Raises
    ------
    BusLoadError
        With the figure: ``bus load 84.3 % (worst-case stuffing) > 80 %: 3 axes, hil, n=4,
        T=2 ms at 1000 kbit/s; at most 2 axes fit``.
    """
    if load.load > limit:
        fit = max_axes(load.protocol, load.n, load.period_s, load.bitrate_bps, limit)
        raise BusLoadError(
            f"bus load {float(load.load) * 100:.1f} % (worst-case stuffing) > "
            f"{float(limit) * 100:g} %: {_axes(load.axes)}, {load.protocol}, n={load.n}, "
            f"T={load.period_s * 1e3:g} ms at {load.bitrate_bps / 1e3:g} kbit/s; "
            f"at most {_axes(fit)} fit")


def max_axes(protocol: str, n: int, period_s: float, bitrate_bps: int,
             limit: Fraction = LOAD_LIMIT) -> int:
    """The most axes whose load is within ``limit`` (0 if not even one fits)."""
    fit = 0
    for axes in range(1, _MAX_AXES[protocol] + 1 if protocol in _MAX_AXES else 2):
        if bus_load(axes, protocol, n, period_s, bitrate_bps).load > limit:
            break
        fit = axes
    return fit
