"""Host side of a CiA 402 drive in cyclic synchronous torque mode, on the ``canopen`` library.

:class:`Cia402Client` presents the interface of :class:`drivers.client.DriveClient` that the
controller loop uses (``recv_feedback``, ``send_setpoint``, ``send_heartbeat``, ``torque_off``,
``counters``, ``position_counts``, ``state``), so ``hil.realtime.loop.ControlLoop`` runs unchanged
on
either protocol. SDO, PDO, NMT, EMCY and the heartbeat are canopen's (``RemoteNode`` for the
drive, a ``LocalNode`` for the host's own heartbeat producer); this module decides what to send
when. The timing contract and the decisions behind it are in ``drivers/CIA402.md``:

- the host sends SYNC every T/n; before SYNC ``c`` it sends the RPDO (target torque 0x6071)
  that SYNC latches: with ``c = q·n + r`` that is ``u_{r+1}`` of the answer to TPDO ``q-1``;
- the drive sends TPDO ``p`` (statusword, position, RPDO miss mask) at SYNC ``p·n``; the answer
  to it plays over ``[(p+1)T, (p+2)T)``: the delay is d = 2, as with the hil protocol;
- an answer not given in time (the loop withheld it) is not sent: the drive holds its last
  torque over the whole period, and the next Feedback carries MISSED, as with the hil protocol.

Every wait is bounded (:class:`~drivers.cia402.clock.HostClock`); a drive fault (statusword
FAULT or an EMCY) raises :class:`Cia402Fault`; :meth:`Cia402Client.torque_off` never raises.
Every TPDO and every frame the host did not send are supervised (``drivers/CIA402.md``,
"Supervision"): a drive that left OPERATION ENABLED or NMT OPERATIONAL, a mode change, a second
SYNC producer, a foreign RPDO, a TPDO count, position step or torque actual that cannot be
raise :class:`drivers.errors.DriveStateLost` naming the reason. One lost TPDO costs a period
(:attr:`Cia402Client.periods_elapsed` = 2).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import canopen
from canopen.emcy import EmcyError
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.cia402.clock import HostClock, RealtimeClock
from drivers.cia402.objects import (
    DEFAULT_EDS,
    MODE_CST,
    SW_INTERNAL_LIMIT,
    Controlword,
    Index,
    PowerState,
    fault_code_of_emcy,
    interpolation_period,
    pdo_struct,
    power_state,
    sync_overflow,
)
from drivers.configured import ConfiguredDrive
from drivers.errors import (
    BusError,
    DriveFault,
    DriveRefused,
    DriveStateLost,
    DriveTimeout,
    FieldRangeError,
    HilError,
)
from drivers.protocol import DriveState, FaultCode, Feedback, FeedbackFlags
from drivers.units import COUNTS_PER_REV, INT16_MAX, INT16_MIN, RAD_PER_COUNT, Unwrapper

__all__ = [
    "DEFAULT_HOST_NODE_ID",
    "Cia402Client",
    "Cia402Counters",
    "Cia402Fault",
    "open_client",
]

DEFAULT_HOST_NODE_ID = 0x7F
"""Node id of the host's heartbeat (the drive's heartbeat consumer watches 0x700 + this)."""
HOST_HEARTBEAT_MS = 100
"""The host's heartbeat period (canopen's producer of the host's LocalNode)."""
DRIVE_HEARTBEAT_MS = 100
"""The drive's heartbeat period the host configures (0x1017)."""
_MAX_N = 16  # the RPDO miss mask is 16 bits
_NMT_OPERATIONAL = 0x05
_NMT_NAMES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
_NMT_COMMANDS = {0x02: "stop", 0x80: "enter pre-operational", 0x81: "reset node",
                 0x82: "reset communication"}
_SUPERVISED_SDO = {int(Index.TARGET_TORQUE)}
"""Objects whose SDO download by another client during a run is foreign process data."""
JUMP_MARGIN = 1.5
"""A TPDO position step may be this many times the max motor speed × elapsed time (+ 64
counts) before it is implausible (``tpdo_jump``; drivers/CIA402.md, "Supervision")."""

_FLAG = {v: FeedbackFlags(v) for v in range(16)}
_ENABLED = int(FeedbackFlags.ENABLED)
_CLAMPED = int(FeedbackFlags.TORQUE_CLAMPED)
_FAULTF = int(FeedbackFlags.FAULT)
_MISSED = int(FeedbackFlags.MISSED)
_NO_TORQUE_STATES = frozenset(
    {PowerState.SWITCH_ON_DISABLED, PowerState.READY_TO_SWITCH_ON, PowerState.SWITCHED_ON,
     PowerState.FAULT, PowerState.NOT_READY_TO_SWITCH_ON})
# (QUICK STOP ACTIVE is not one: the drive brakes there, and holds with 0x605A = 5/6.)


class Cia402Fault(DriveFault):
    """A CiA 402 drive fault: ``fault_code`` (ours) plus the EMCY it came with."""

    def __init__(self, message: str, *, fault_code: int, emcy_code: int = 0,
                 error_register: int = 0) -> None:
        super().__init__(message, fault_code=fault_code)
        self.emcy_code = emcy_code
        self.error_register = error_register


@dataclass(slots=True)
class Cia402Counters:
    """What the host sent and saw. The first fields mean what :class:`ClientCounters`' do.

    ``rx`` counts TPDOs, EMCYs and heartbeats of this node; SDO traffic is not counted.
    ``crc_errors``/``bad_frames``/``stale_feedback``/``lost_feedback`` exist for the loop's
    telemetry; CAN's own CRC protects CANopen frames, so the first two stay 0.
    """

    tx: int = 0
    tx_errors: int = 0
    rx: int = 0
    feedback: int = 0
    status: int = 0
    heartbeats: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    stale_feedback: int = 0
    lost_feedback: int = 0
    torque_saturations: int = 0
    syncs: int = 0
    rpdos: int = 0
    tpdos: int = 0
    emcys: int = 0
    held_periods: int = 0
    """Periods whose answer the loop withheld (nothing sent: the drive held its torque)."""
    drive_misses: int = 0
    """Latches the drive reported without a fresh RPDO (TPDO miss mask bits)."""
    sdo_transfers: int = 0
    sync_slips: int = 0
    """Real time with ``slip_after_s``: times the SYNC schedule was moved after a host stall."""
    tpdo_out_of_phase: int = 0
    """TPDOs that came after another SYNC than the period boundary (a SYNC lost/duplicated)."""
    duplicate_tpdos: int = 0
    """TPDOs equal to the one before them in the same SYNC cycle (ignored)."""


class Cia402Client(ConfiguredDrive):
    """Talk to one CiA 402 drive (see the module docstring).

    Parameters
    ----------
    network : canopen.Network
        A network on a python-can bus. Real time: connected (``network.connect(bus=...)``
        runs canopen's notifier). Lockstep: the link's host network (frames delivered in the
        calling thread).
    node_id : int
        The drive's node id, 1..127.
    eds : path
        The drive's EDS (default: the emulated drive's, ``drivers/cia402_drive.eds``).
    clock : HostClock, optional
        Default :class:`RealtimeClock`.
    host_node_id : int
        Node id of the host's heartbeat producer.
    sdo_timeout_s : float
        SDO response timeout (canopen's ``RESPONSE_TIMEOUT``).
    """

    def __init__(
        self,
        network: canopen.Network,
        node_id: int = 1,
        *,
        eds: str | Path = DEFAULT_EDS,
        clock: HostClock | None = None,
        host_node_id: int = DEFAULT_HOST_NODE_ID,
        sdo_timeout_s: float = 0.3,
        max_speed_rpm: float | None = None,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise FieldRangeError("node_id", f"{node_id!r} not in 1..127 (CANopen)")
        if not 1 <= host_node_id <= 127:
            raise FieldRangeError("host_node_id", f"{host_node_id!r} not in 1..127 (CANopen)")
        if host_node_id == node_id:
            raise FieldRangeError("node_id", f"{node_id} is the host's own node id (its "
                                  "heartbeat): give the drive another one")
        self.network = network
        self._node_id = node_id
        try:
            self.node: canopen.RemoteNode = network.add_node(node_id, str(eds))
        except (OSError, KeyError, ValueError) as err:
            raise FieldRangeError("eds", f"cannot read {eds}: {err}") from err
        self.node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
        self._clock: HostClock = clock if clock is not None else RealtimeClock()
        self._cond = threading.Condition()
        self.counters = Cia402Counters()
        self.host_node_id = host_node_id
        self._host = _host_node(host_node_id)
        network[host_node_id] = self._host
        self.node.emcy.add_callback(self._on_emcy)
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self._unwrapper = Unwrapper()
        self._emcy: EmcyError | None = None
        self._heartbeat_state: int | None = None
        self._statusword: int | None = None
        self._tpdo_count = 0
        self._tpdo: tuple[int, int, int] | None = None
        self._rpdo: Any = None
        self._rpdo_cob = 0
        self._rpdo_pack: Callable[..., bytes] = bytes
        self._tpdo_unpack: Callable[[bytes], tuple[Any, ...]] = tuple
        self._n: int | None = None
        self._period_s: float | None = None
        self._cycle_s = 0.0
        self._rated_mnm = 1000
        self._limit_pm = 0
        self._torque_limit_nm: float | None = None
        self._watchdog_periods: int | None = None
        self._syncs = 0
        self._t0 = 0.0
        self._sync_tx_s: float | None = None  # host clock at the last SYNC sent
        self._stall_s = 0.0
        """Longest gap between two SYNCs this host sent since the last accepted TPDO, s: a
        host stall, named as the cause of the drive's watchdog (:meth:`_fault_error`)."""
        self._later_emcy = 0  # the last EMCY code after the first (the cause), 0: none
        self._answers: dict[int, tuple[int, ...]] = {}
        self._period = -1  # index p of the last TPDO received
        self._periods_elapsed = 1  # periods from the previous TPDO to the last one
        self._first_period = 0
        self._last_answered = -1
        self._held_run = 0
        self._awaiting = False
        self._seen = 0
        self._tpdo_at_sync = 0
        self._sync_overflow = 0
        self._poll_bus: can.BusABC | None = None
        self._polling = False
        self._notifier_owned = False
        self._clock_now = time.perf_counter
        self.slip_after_s: float | None = None
        """Real time: when the host is this late for a SYNC, move the SYNC schedule instead of
        catching up with SYNCs back to back. None (default): strict, the period boundaries stay
        on their grid, as the loop's slack and overrun figures assume."""
        self.tpdo_rx_s = 0.0
        """``time.perf_counter()`` when the last TPDO was received (for latency figures)."""
        self.first_rpdo_tx_s = 0.0
        """... when the first RPDO after it went out (u_2 of the answer playing)."""
        self.last_rpdo_tx_s = 0.0
        """... when the last RPDO so far went out."""
        self.last_feedback: Feedback | None = None
        self.last_miss_mask = 0
        # ---- supervision (drivers/CIA402.md, "Supervision")
        self.max_speed_rpm = max_speed_rpm
        """Bound of TPDO position steps, rpm (None: the drive's 0x6080, read at configure)."""
        self.torque_tolerance_pm = 50
        """|0x6077 - command| allowed, per mille of 0x6076, plus ``torque_tolerance_rel``."""
        self.torque_tolerance_rel = 0.05
        self.torque_mismatch_periods = 2
        """Consecutive implausible torque actual values that end the run."""
        self._supervising = False
        self._lost: DriveStateLost | None = None
        self._subscribed = False
        self._tpdo_accepted = 0
        self._lost_run = 0
        self._last_tpdo_data = b""
        self._last_raw_pos = 0
        self._jump_counts = 0.0
        self._tpdo2: tuple[Any, ...] | None = None
        self._tpdo2_count = 0
        self._tpdo2_checked = 0
        self._tpdo2_unpack: Callable[[bytes], tuple[Any, ...]] | None = None
        self._tpdo2_torque: int | None = None  # positions in TPDO2
        self._tpdo2_mode: int | None = None
        self._cmd_hist = [0] * (2 * _MAX_N + 1)
        """The torque (per mille, clamped) latched at each of the last 2n+1 SYNCs."""
        self._cmd_cur = 0
        self._mismatch_run = 0

    # ------------------------------------------------------------------ properties
    @property
    def node_id(self) -> int:
        """The drive's node id."""
        return self._node_id

    @property
    def clock(self) -> HostClock:
        """The clock pacing the SYNCs."""
        return self._clock

    @property
    def power_state(self) -> PowerState | None:
        """CiA 402 state from the last statusword seen (TPDO or SDO), None before."""
        sw = self._statusword
        return None if sw is None else power_state(sw)

    @property
    def state(self) -> int | None:
        """The state as a :class:`drivers.protocol.DriveState` (for telemetry)."""
        ps = self.power_state
        if ps is None:
            return None
        if ps == PowerState.OPERATION_ENABLED:
            return DriveState.ENABLED
        if ps in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            return DriveState.FAULT
        if ps == PowerState.NOT_READY_TO_SWITCH_ON:
            return DriveState.BOOT
        return DriveState.DISABLED

    @property
    def position_counts(self) -> int | None:
        """Multi-turn encoder position of the last TPDO, counts (None before)."""
        return self._unwrapper.counts if self._unwrapper.started else None

    @property
    def clock_shifts(self) -> int:
        """SYNC schedule slips so far (``counters.sync_slips``): the grid moved."""
        return self.counters.sync_slips

    @property
    def periods_elapsed(self) -> int:
        """Periods from the previous TPDO to the last one (1: none lost)."""
        return self._periods_elapsed

    @property
    def position_rad(self) -> float | None:
        """Multi-turn position of the last TPDO, rad (None before)."""
        return self._unwrapper.counts * RAD_PER_COUNT if self._unwrapper.started else None

    @property
    def last_emcy(self) -> EmcyError | None:
        """The last EMCY received (an error reset clears it)."""
        return self._emcy

    def reset_counters(self) -> None:
        """Zero every counter."""
        self.counters = Cia402Counters()

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> Cia402Client:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.torque_off()

    def close(self) -> None:
        """Stop the host heartbeat (and canopen's notifier if :func:`open_client` started it).

        The bus stays the caller's: it is not shut down.
        """
        self._host.nmt.stop_heartbeat()
        self._polling = False
        notifier = self.network.notifier
        if self._notifier_owned and notifier is not None:
            notifier.stop(1.0)
            self.network.notifier = None
            self._notifier_owned = False

    # ------------------------------------------------------------------ callbacks
    def _on_emcy(self, entry: EmcyError) -> None:
        with self._cond:
            self.counters.emcys += 1
            self.counters.rx += 1
            if entry.code & 0xFF00 == 0:  # error reset
                self._emcy = None
                self._later_emcy = 0
            elif self._emcy is None:
                # The first EMCY is the cause: a drive that faulted on SYNC loss (a host stall)
                # reports the lost host heartbeat after it too, which is not what latched.
                self._emcy = entry
            elif entry.code != self._emcy.code:
                self._later_emcy = entry.code
            self._cond.notify_all()

    def _on_heartbeat(self, state: int) -> None:
        with self._cond:
            self.counters.heartbeats += 1
            self.counters.rx += 1
            self._heartbeat_state = state
            if state != _NMT_OPERATIONAL:
                self._found("nmt_state", f"drive left OPERATIONAL: its heartbeat shows "
                                         f"{_NMT_NAMES.get(state, hex(state))} (0x{state:02X})")
            self._cond.notify_all()

    def _found(self, reason: str, what: str) -> None:
        """Record the first supervision finding while streaming (raised by recv_feedback)."""
        if self._supervising and self._lost is None:
            self._lost = DriveStateLost(f"node {self._node_id}: {what}", reason=reason)

    def _lose(self, reason: str, message: str) -> DriveStateLost:
        """The run ends for ``reason``: record it (:attr:`state_lost`), stop supervising."""
        self._supervising = False
        if self._lost is None:
            self._lost = DriveStateLost(message, reason=reason)
        return self._lost

    @property
    def state_lost(self) -> DriveStateLost | None:
        """What supervision found (the error recv_feedback raised), None if nothing."""
        return self._lost

    def _on_foreign_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # The host's own frames never come back to it: any SYNC seen is another producer's.
        with self._cond:
            counter = f", counter {data[0]}" if data else ", no counter"
            self._found("second_sync_master",
                        f"a SYNC this host did not send (0x{can_id:03X}, {len(data)} bytes"
                        f"{counter}): a second SYNC producer on the bus")
            self._cond.notify_all()

    def _on_foreign_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._cond:
            self._found("foreign_rpdo", f"a frame on the drive's RPDO COB-ID 0x{can_id:03X} "
                                        f"that this host did not send ({bytes(data).hex()})")
            self._cond.notify_all()

    def _on_foreign_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self._node_id) or data[0] == 0x01:
            return
        with self._cond:
            name = _NMT_COMMANDS.get(data[0], f"0x{data[0]:02X}")
            self._found("nmt_state", f"drive left OPERATIONAL: NMT {name} from another node")
            self._cond.notify_all()

    def _on_foreign_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # An SDO download request (ccs 1) to the drive that this host did not send.
        if len(data) < 4 or data[0] & 0xE0 != 0x20:
            return
        index = data[1] | data[2] << 8
        if index in _SUPERVISED_SDO:
            with self._cond:
                self._found("foreign_rpdo", f"another client wrote {_obj_name(index, data[3])} "
                                            "by SDO during the run")
                self._cond.notify_all()

    def _on_tpdo2(self, can_id: int, data: bytearray, timestamp: float) -> None:
        unpack = self._tpdo2_unpack
        try:
            values = unpack(bytes(data)) if unpack is not None else ()
        except Exception:
            self.counters.bad_frames += 1
            return
        with self._cond:
            self._tpdo2 = values
            self._tpdo2_count += 1
            self.counters.rx += 1

    def _on_tpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        raw = bytes(data)
        try:
            values = self._tpdo_unpack(raw)
            sw, pos = values[0], values[1]
            mask = values[2] if len(values) > 2 else 0
        except Exception:
            self.counters.bad_frames += 1
            return
        with self._cond:
            if raw == self._last_tpdo_data and self._tpdo_at_sync == self._syncs:
                self.counters.duplicate_tpdos += 1  # the same frame again (a retransmission)
                return
            self._last_tpdo_data = raw
            self.tpdo_rx_s = self._clock_now()
            self._tpdo_at_sync = self._syncs
            self._tpdo = (sw, pos, mask)
            self._tpdo_count += 1
            self.counters.tpdos += 1
            self.counters.rx += 1
            self._cond.notify_all()

    def _wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        if self._polling:  # on the wall clock: a stepped clock's floor applies too
            floor = float(getattr(self._clock, "min_wait_s", 0.0))
            return self._poll_until(predicate, max(timeout_s, floor))
        return self._clock.run_until(predicate, timeout_s, self._cond)

    def _poll_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Streaming on a real bus: read it in this thread (no notifier hand-over)."""
        bus = self._poll_bus
        assert bus is not None
        listeners = self.network.listeners
        deadline = time.perf_counter() + timeout_s
        while not predicate():
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0:
                return predicate()
            try:
                msg = bus.recv(remaining)
            except (can.CanError, OSError) as err:
                raise BusError(f"node {self._node_id}: receive failed: {err}") from err
            if msg is not None:
                for listener in listeners:
                    listener.on_message_received(msg)
        return True

    def _streaming(self) -> None:
        """After enable: stop canopen's notifier and read the bus in the loop's thread."""
        notifier = self.network.notifier
        if self._poll_bus is not None and self._notifier_owned and notifier is not None:
            notifier.stop(1.0)
            self.network.notifier = None
            self._polling = True

    def _servicing(self) -> None:
        """Before an SDO transfer: canopen's notifier again (its client waits on a queue)."""
        if self._polling:
            self._polling = False
            bus = self._poll_bus
            assert bus is not None
            self.network.notifier = can.Notifier(bus, self.network.listeners,
                                                 self.network.NOTIFIER_CYCLE)

    # ------------------------------------------------------------------ SDO helpers
    def _sdo_write(self, index: int, subindex: int | None, value: int) -> None:
        self._servicing()
        obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
        try:
            obj.raw = value
        except SdoAbortedError as err:
            name = _obj_name(index, subindex)
            raise DriveRefused(
                f"node {self._node_id}: drive refused {name} = {value}: {err}",
                result_code=int(err.code)) from err
        except SdoCommunicationError as err:
            raise DriveTimeout(f"node {self._node_id}: no SDO answer writing "
                               f"{_obj_name(index, subindex)}: {err}") from err
        self.counters.sdo_transfers += 1

    def _sdo_read(self, index: int, subindex: int | None = None) -> int:
        self._servicing()
        obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
        try:
            value = int(obj.raw)
        except SdoAbortedError as err:
            raise DriveRefused(f"node {self._node_id}: drive refused reading "
                               f"{_obj_name(index, subindex)}: {err}",
                               result_code=int(err.code)) from err
        except SdoCommunicationError as err:
            raise DriveTimeout(f"node {self._node_id}: no SDO answer reading "
                               f"{_obj_name(index, subindex)}: {err}") from err
        self.counters.sdo_transfers += 1
        return value

    def read_statusword(self) -> PowerState:
        """Read 0x6041 by SDO; returns (and records) the state."""
        sw = self._sdo_read(Index.STATUSWORD)
        self._statusword = sw
        return power_state(sw)

    # ------------------------------------------------------------------ bring-up
    def wait_heartbeat(self, timeout_s: float) -> int:
        """Wait for the drive's next heartbeat; return its NMT state code (0x7F pre-op...).

        Raises
        ------
        DriveTimeout
            None within ``timeout_s``.
        """
        seen = self.counters.heartbeats
        if not self._wait(lambda: self.counters.heartbeats > seen, timeout_s):
            raise DriveTimeout(f"node {self._node_id}: no heartbeat within {timeout_s} s")
        assert self._heartbeat_state is not None
        return self._heartbeat_state

    def identify(self, timeout_s: float = 1.0) -> int:
        """Find the drive: SDO read of the device type (0x1000), retried until ``timeout_s``
        (a drive may still be booting; one that sends no heartbeat is found too); check it
        is a CiA 402 device. Returns the device type.

        Raises
        ------
        DriveTimeout
            No SDO answer within ``timeout_s``.
        DriveRefused
            The device type is not CiA 402 (profile number in its low 16 bits).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                device = self._sdo_read(Index.DEVICE_TYPE)
                break
            except DriveTimeout:
                if time.monotonic() >= deadline:
                    raise
        if device & 0xFFFF != 402:
            raise DriveRefused(f"node {self._node_id}: device type 0x{device:08X} is profile "
                               f"{device & 0xFFFF}, not a CiA 402 drive")
        return device

    def configure(
        self,
        period_s: float,
        n: int,
        torque_limit_nm: float,
        watchdog_periods: int,
        *,
        heartbeat_consumer_s: float = 0.35,
    ) -> None:
        """NMT pre-operational, then the SDO configuration, read back and verified.

        Sets 0x6060 = 10 (CST), 0x1006 = T/n (µs), 0x60C2 = T/n, 0x6076 rated torque = 1 N·m
        (so 0x6071/0x6072 per mille are mN·m; a drive whose 0x6076 is read-only keeps its own
        and the host scales), 0x6072 max torque, 0x2000 watchdog = ``watchdog_periods × n``
        cycles, 0x1017 drive heartbeat, 0x1016 host-heartbeat consumer, RPDO1 = 0x6071 type 1,
        TPDO1 = 0x6041, 0x6064, 0x2001 type n.

        Raises
        ------
        FieldRangeError
            An argument out of range (nothing is sent).
        DriveRefused
            An SDO abort, or a read-back that differs (both values named).
        DriveTimeout
            No SDO answer.
        """
        cycle_us = round(period_s * 1e6 / n) if n >= 1 else 0
        if not 1 <= n <= _MAX_N:
            raise FieldRangeError("n", f"{n!r} not in 1..{_MAX_N} (16-bit RPDO miss mask)")
        if not 100 <= cycle_us <= 0xFFFF or abs(cycle_us * n * 1e-6 - period_s) > 1e-9:
            raise FieldRangeError(
                "period_s", f"{period_s!r} s / n = {n} must be a whole number of µs "
                "(100 µs .. 65.535 ms): the SYNC cycle 0x1006 is in µs")
        try:
            ip_value, ip_index = interpolation_period(cycle_us)
        except ValueError as err:
            raise FieldRangeError("period_s", f"T/n: {err} (0x60C2)") from err
        if not 0.001 <= torque_limit_nm <= 32.767:
            raise FieldRangeError("torque_limit_nm", f"{torque_limit_nm!r} not in 0.001..32.767")
        if not 1 <= watchdog_periods * n <= 0xFFFF:
            raise FieldRangeError("watchdog_periods", f"{watchdog_periods!r} × n out of range")
        hb_ms = round(heartbeat_consumer_s * 1000)
        if not HOST_HEARTBEAT_MS < hb_ms <= 0xFFFF:
            raise FieldRangeError("heartbeat_consumer_s",
                                  f"{heartbeat_consumer_s!r} s: over {HOST_HEARTBEAT_MS} ms")
        node = self.node
        node.nmt.state = "PRE-OPERATIONAL"
        self._start_host_heartbeat()
        writes: list[tuple[int, int | None, int]] = [(Index.MODES_OF_OPERATION, None, MODE_CST)]
        overflow = 0
        if self._has(Index.SYNC_OVERFLOW):
            # SYNCs with a counter: a drive keeps its slot phase across a lost SYNC. CiA 301
            # allows changing 0x1019 only while 0x1006 is 0.
            overflow = sync_overflow(n)
            writes += [(Index.CYCLE_PERIOD_US, None, 0), (Index.SYNC_OVERFLOW, None, overflow)]
        writes.append((Index.CYCLE_PERIOD_US, None, cycle_us))
        if self._has(Index.INTERPOLATION_PERIOD, 1):  # optional in CST (CiA 402)
            writes += [(Index.INTERPOLATION_PERIOD, 1, ip_value),
                       (Index.INTERPOLATION_PERIOD, 2, ip_index)]
        for index, sub, value in writes:
            self._sdo_write(index, sub, value)
        self._check_mode_display()
        rated = self._sdo_read(Index.RATED_TORQUE)
        rated_od = node.object_dictionary.get_variable(Index.RATED_TORQUE)
        if rated != 1000 and rated_od is not None and rated_od.writable:
            try:
                self._sdo_write(Index.RATED_TORQUE, None, 1000)
                rated = 1000
            except DriveRefused:
                pass  # read-only on this drive: keep its rated torque and scale
        self._rated_mnm = rated
        limit_pm = round(torque_limit_nm * 1e6 / rated)
        if not 1 <= limit_pm <= 0xFFFF:
            raise FieldRangeError(
                "torque_limit_nm",
                f"{torque_limit_nm!r} N·m is {limit_pm} per mille of {rated} mN·m")
        rest: list[tuple[int, int | None, int]] = [(Index.MAX_TORQUE, None, limit_pm)]
        if self._has(Index.WATCHDOG_CYCLES):  # the emulated drive's vendor object
            rest.append((Index.WATCHDOG_CYCLES, None, watchdog_periods * n))
        rest.append((Index.PRODUCER_HEARTBEAT_MS, None, DRIVE_HEARTBEAT_MS))
        if self._has(Index.CONSUMER_HEARTBEAT, 1):
            rest.append((Index.CONSUMER_HEARTBEAT, 1, (self.host_node_id << 16) | hb_ms))
        for index, sub, value in rest:
            self._sdo_write(index, sub, value)
        # A drive without the vendor watchdog: RPDO deadline monitoring (CiA 301 event timer
        # of RPDO1, 0x1400 sub 5) where the EDS has it, at watchdog_periods periods.
        rpdo_timer_ms = None
        if not self._has(Index.WATCHDOG_CYCLES) and self._has(Index.RPDO1_COMM, 5):
            rpdo_timer_ms = max(1, round(watchdog_periods * period_s * 1000))
        self._map_pdos(n, rpdo_timer_ms)
        # Read back and verify every value written (a drive may accept and ignore).
        final = {(index, sub): value for index, sub, value in writes + rest}
        for (index, sub), value in final.items():
            got = self._sdo_read(index, sub)
            if got != value:
                raise DriveRefused(f"node {self._node_id}: {_obj_name(index, sub)} reads "
                                   f"{got} after writing {value}")
        self._verify_pdos(n)
        speed = self.max_speed_rpm
        if speed is None and self._has(Index.MAX_MOTOR_SPEED):
            speed = self._sdo_read(Index.MAX_MOTOR_SPEED)
        self._jump_counts = 0.0 if not speed else \
            JUMP_MARGIN * speed / 60.0 * COUNTS_PER_REV * cycle_us * n * 1e-6 + 64.0
        self._n, self._period_s, self._cycle_s = n, cycle_us * n * 1e-6, cycle_us * 1e-6
        self._sync_overflow = overflow
        self._limit_pm = limit_pm
        self._torque_limit_nm = limit_pm * rated * 1e-6
        self._watchdog_periods = watchdog_periods

    def _start_host_heartbeat(self) -> None:
        nmt = self._host.nmt
        if nmt._send_task is None:
            nmt.state = "OPERATIONAL"
            nmt.start_heartbeat(HOST_HEARTBEAT_MS)

    def _has(self, index: int, subindex: int = 0) -> bool:
        """Whether the drive's EDS has the object."""
        return self.node.object_dictionary.get_variable(index, subindex) is not None

    def _check_mode_display(self) -> None:
        """0x6061 must show CST after 0x6060 = 10 (a drive may accept and not switch)."""
        if self._has(Index.MODES_OF_OPERATION_DISPLAY):
            shown = self._sdo_read(Index.MODES_OF_OPERATION_DISPLAY)
            if shown != MODE_CST:
                raise DriveRefused(f"node {self._node_id}: modes of operation display 0x6061 "
                                   f"shows {shown} after 0x6060 = {MODE_CST} (CST)")

    def _tpdo2_objects(self) -> list[int]:
        """TPDO2 content (supervision): torque actual, mode display, velocity actual, as far
        as the drive has them and a second TPDO."""
        if not (self._has(Index.TPDO2_COMM, 1) and self._has(Index.TPDO2_MAP, 1)):
            return []
        return [int(i) for i in (Index.TORQUE_ACTUAL, Index.MODES_OF_OPERATION_DISPLAY,
                                 Index.VELOCITY_ACTUAL) if self._has(i)]

    def _tpdo_objects(self) -> list[tuple[int, int, int]]:
        """TPDO1 content: statusword, position, and the miss mask if the drive has it."""
        want = [(int(Index.STATUSWORD), 0, 16), (int(Index.POSITION_ACTUAL), 0, 32)]
        if self._has(Index.RPDO_MISS_MASK):
            want.append((int(Index.RPDO_MISS_MASK), 0, 16))
        return want

    def _map_pdos(self, n: int, rpdo_timer_ms: int | None = None) -> None:
        node = self.node
        try:
            node.rpdo.read()
            node.tpdo.read()
            rpdo, tpdo = node.rpdo[1], node.tpdo[1]
            rpdo.clear()
            rpdo.add_variable(Index.TARGET_TORQUE)
            rpdo.trans_type = 1
            rpdo.enabled = True
            tpdo.clear()
            if rpdo_timer_ms is not None:
                rpdo.event_timer = rpdo_timer_ms
            for index, _, _ in self._tpdo_objects():
                tpdo.add_variable(index)
            tpdo.trans_type = n
            tpdo.enabled = True
            extra = self._tpdo2_objects()
            if extra:
                tpdo2 = node.tpdo[2]
                tpdo2.clear()
                for index in extra:
                    tpdo2.add_variable(index)
                tpdo2.trans_type = n
                tpdo2.enabled = True
            node.rpdo.save()
            node.tpdo.save()
        except SdoAbortedError as err:
            raise DriveRefused(f"node {self._node_id}: drive refused the PDO mapping: {err}",
                               result_code=int(err.code)) from err
        except SdoCommunicationError as err:
            raise DriveTimeout(f"node {self._node_id}: no SDO answer mapping PDOs: {err}") from err

    def _verify_pdos(self, n: int) -> None:
        node = self.node
        try:
            node.rpdo.read()
            node.tpdo.read()
        except (SdoAbortedError, SdoCommunicationError) as err:
            raise DriveRefused(f"node {self._node_id}: reading the PDO mapping back: {err}") \
                from err
        rpdo, tpdo = node.rpdo[1], node.tpdo[1]
        got_r = [(v.index, v.subindex, v.length) for v in rpdo.map]
        got_t = [(v.index, v.subindex, v.length) for v in tpdo.map]
        want_r = [(Index.TARGET_TORQUE, 0, 16)]
        want_t = self._tpdo_objects()
        if (got_r, rpdo.trans_type, rpdo.enabled) != (want_r, 1, True):
            raise DriveRefused(f"node {self._node_id}: RPDO1 reads {got_r} type "
                               f"{rpdo.trans_type} after mapping {want_r} type 1")
        if (got_t, tpdo.trans_type, tpdo.enabled) != (want_t, n, True):
            raise DriveRefused(f"node {self._node_id}: TPDO1 reads {got_t} type "
                               f"{tpdo.trans_type} after mapping {want_t} type {n}")
        # Hot path: the verified layouts as structs; canopen's PdoMap objects stay the
        # configuration (their own per-frame decoding is not needed).
        self._rpdo = rpdo
        self._rpdo_cob = int(rpdo.cob_id)
        self._rpdo_pack = pdo_struct(rpdo).pack
        self._tpdo_unpack = pdo_struct(tpdo).unpack
        net = self.network
        cob = int(tpdo.cob_id)
        if cob in net.subscribers and tpdo.on_message in net.subscribers[cob]:
            net.unsubscribe(cob, tpdo.on_message)
        net.subscribe(cob, self._on_tpdo)
        extra = self._tpdo2_objects()
        self._tpdo2_unpack = None
        self._tpdo2_torque = self._tpdo2_mode = None
        if extra:
            tpdo2 = node.tpdo[2]
            got2 = [int(v.index) for v in tpdo2.map]
            if (got2, tpdo2.trans_type, tpdo2.enabled) != (extra, n, True):
                raise DriveRefused(f"node {self._node_id}: TPDO2 reads {got2} type "
                                   f"{tpdo2.trans_type} after mapping {extra} type {n}")
            self._tpdo2_unpack = pdo_struct(tpdo2).unpack
            torque, mode = int(Index.TORQUE_ACTUAL), int(Index.MODES_OF_OPERATION_DISPLAY)
            self._tpdo2_torque = extra.index(torque) if torque in extra else None
            self._tpdo2_mode = extra.index(mode) if mode in extra else None
            cob2 = int(tpdo2.cob_id)
            if cob2 in net.subscribers and tpdo2.on_message in net.subscribers[cob2]:
                net.unsubscribe(cob2, tpdo2.on_message)
            if cob2 not in net.subscribers or self._on_tpdo2 not in net.subscribers[cob2]:
                net.subscribe(cob2, self._on_tpdo2)
        if not self._subscribed:
            # What the host never sends itself but must notice (it never hears its own).
            self._subscribed = True
            net.subscribe(int(net.sync.cob_id), self._on_foreign_sync)
            net.subscribe(self._rpdo_cob, self._on_foreign_rpdo)
            net.subscribe(0, self._on_foreign_nmt)
            net.subscribe(0x600 + self._node_id, self._on_foreign_sdo)

    def _controlword(self, word: int) -> PowerState:
        self._sdo_write(Index.CONTROLWORD, None, word)
        return self.read_statusword()

    def _transition(self, word: int, want: PowerState, timeout_s: float) -> None:
        """Write ``word``, then read the statusword until it shows ``want`` (a real drive may
        take a few ms, e.g. to close its power stage), at most ``timeout_s`` of wall time."""
        got = self._controlword(word)
        deadline = time.monotonic() + timeout_s
        while got != want and time.monotonic() < deadline:
            if got in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
                raise self._fault_error(f"FAULT after controlword 0x{word:04X}")
            got = self.read_statusword()
        if got != want:
            raise DriveRefused(f"node {self._node_id}: controlword 0x{word:04X} left the "
                               f"drive in {got.name}, not {want.name}")

    def enable(self, timeout_s: float = 0.5) -> None:
        """NMT start, then shutdown → switch on → enable operation, each checked.

        Raises
        ------
        DriveRefused
            A transition did not happen (the state reached is named), or not configured.
        DriveFault
            The drive is in FAULT.
        """
        if self._n is None:
            raise DriveRefused(f"node {self._node_id}: enable before configure")
        self._supervising = False
        self._lost = None
        self._emcy = None
        seen = self.counters.heartbeats  # before the command: its answer may come inside it
        self.node.nmt.state = "OPERATIONAL"
        self._syncs = 0  # the drive counts SYNCs (TPDO type n) from NMT start
        self._await_operational(seen)
        state = self.read_statusword()
        if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            raise self._fault_error("drive in FAULT at enable")
        self._check_mode_display()  # the mode is set before enabling, and verified
        steps = ((Controlword.SHUTDOWN, PowerState.READY_TO_SWITCH_ON),
                 (Controlword.SWITCH_ON, PowerState.SWITCHED_ON),
                 (Controlword.ENABLE_OPERATION, PowerState.OPERATION_ENABLED))
        for word, want in steps:
            self._transition(word, want, timeout_s)
        self._emcy = None
        self._answers.clear()
        self._period = -1
        self._first_period = 1 << 62  # zero torque until the first TPDO's answer
        self._held_run = 0
        self._last_answered = -1
        self._awaiting = False
        self._unwrapper.reset()
        self._tpdo_accepted = self._tpdo_count
        self._tpdo_at_sync = -1
        self._lost_run = 0
        self._mismatch_run = 0
        self._cmd_cur = 0
        self._cmd_hist = [0] * len(self._cmd_hist)
        self._tpdo2 = None
        self._tpdo2_checked = self._tpdo2_count
        self._supervising = True
        self._sync_tx_s = None
        self._stall_s = 0.0
        self._later_emcy = 0
        self._streaming()
        self._t0 = self._clock.now() - self._syncs * self._cycle_s

    def _await_operational(self, seen: int,
                           timeout_s: float = 2.5 * DRIVE_HEARTBEAT_MS * 1e-3) -> None:
        """After NMT start: wait for a heartbeat (after the ``seen``-th) showing OPERATIONAL
        (0x05); name what came instead (an EMCY the start raised, another NMT state, or
        nothing)."""

        def done() -> bool:
            return self._emcy is not None or (
                self.counters.heartbeats > seen and self._heartbeat_state == _NMT_OPERATIONAL)

        ok = self._wait(done, timeout_s)
        if self._emcy is not None:
            e = self._emcy
            raise DriveRefused(f"node {self._node_id}: the drive reported EMCY 0x{e.code:04X} "
                               f"({e.get_desc()}) at NMT start: it cannot run this "
                               "configuration (drivers/CIA402.md, \"NMT start\")")
        if not ok:
            state = self._heartbeat_state if self.counters.heartbeats > seen else None
            shown = "no heartbeat" if state is None else \
                f"heartbeat {_NMT_NAMES.get(state, hex(state))} (0x{state:02X})"
            raise DriveRefused(f"node {self._node_id}: NMT start: {shown} within {timeout_s} "
                               "s, not OPERATIONAL (0x05)")

    def reset_fault(self) -> None:
        """Fault reset (controlword bit 7 rising edge); the drive goes to SWITCH ON DISABLED.

        Raises
        ------
        DriveRefused
            The drive stays in FAULT.
        """
        self._sdo_write(Index.CONTROLWORD, None, Controlword.DISABLE_VOLTAGE)
        state = self._controlword(Controlword.FAULT_RESET)
        if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            raise DriveRefused(f"node {self._node_id}: fault reset refused (drive stays FAULT)")
        self._emcy = None

    def quick_stop(self) -> PowerState:
        """Controlword quick stop (the drive brakes as 0x605A says); returns the state."""
        self._supervising = False
        return self._controlword(Controlword.QUICK_STOP)

    def prepare(self, period_s: float, n: int, torque_limit_nm: float, watchdog_periods: int,
                *, heartbeat_timeout_s: float = 1.0, reset_fault: bool = False) -> None:
        """The whole bring-up: heartbeat, fault check, configure, enable.

        Raises
        ------
        DriveFault
            The drive is in a latched fault and ``reset_fault`` is false.
        DriveTimeout, DriveRefused
            As for :meth:`configure` and :meth:`enable`.
        """
        self.identify(heartbeat_timeout_s)
        state = self.read_statusword()
        if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            if not reset_fault:
                code = self._sdo_read(Index.ERROR_CODE)
                raise Cia402Fault(
                    f"node {self._node_id}: drive is in a latched FAULT (EMCY 0x{code:04X}); "
                    "clear the cause, then run again with --reset-fault",
                    fault_code=fault_code_of_emcy(code), emcy_code=code)
            self.reset_fault()
        elif state != PowerState.SWITCH_ON_DISABLED:
            # The standard way back (from QUICK STOP ACTIVE too: transition 12).
            got = self._controlword(Controlword.DISABLE_VOLTAGE)
            if got != PowerState.SWITCH_ON_DISABLED:
                raise DriveRefused(f"node {self._node_id}: disable voltage left the drive in "
                                   f"{got.name}, not SWITCH_ON_DISABLED")
        self.configure(period_s, n, torque_limit_nm, watchdog_periods)
        self.enable()

    # ------------------------------------------------------------------ streaming
    def _fault_error(self, what: str) -> Cia402Fault:
        e = self._emcy
        if e is None:
            return Cia402Fault(f"node {self._node_id}: {what}", fault_code=FaultCode.NONE)
        code = fault_code_of_emcy(e.code, bytes(e.data))
        return Cia402Fault(
            f"node {self._node_id}: {what}: EMCY 0x{e.code:04X} ({e.get_desc()}), error "
            f"register 0x{e.register:02X}: the drive latched {FaultCode(code).name}"
            + self._stall_cause(code),
            fault_code=code, emcy_code=e.code, error_register=e.register)

    def _stall_cause(self, code: int) -> str:
        """A watchdog (SYNC loss, RPDO timeout) or a lost host heartbeat the host's own stall
        explains: say so, with the gap measured on the host's clock ('' otherwise)."""
        if code not in (FaultCode.WATCHDOG, FaultCode.HOST_HEARTBEAT_LOST):
            return ""
        period_s, wd = self._period_s, self._watchdog_periods
        if not period_s or not wd or self._stall_s <= wd * period_s:
            return ""
        later = (f"; its later EMCY 0x{self._later_emcy:04X} follows from the same stall"
                 if self._later_emcy else "")
        return (f": the cause is this host, which stalled {self._stall_s * 1e3:.1f} ms without "
                f"sending a SYNC, longer than the drive's watchdog of {wd} periods "
                f"({wd * period_s * 1e3:.0f} ms){later} (an overloaded machine, or a control "
                "thread without real-time priority: [timing] realtime_priority)")

    def _slot(self, c: int) -> int | None:
        """Target torque (per mille) the RPDO before SYNC ``c`` carries; None: send nothing."""
        n = self._n or 1
        q, r = divmod(c, n)
        answer_of = q - 1  # the answer to TPDO q-1 plays over plant period q
        if answer_of < self._first_period:
            return 0  # before the first answer: zero torque, explicitly
        answer = self._answers.get(answer_of)
        return None if answer is None else answer[r]

    def send_setpoint(self, seq: int, torques_nm: Sequence[float]) -> tuple[int, ...]:
        """Give the answer u_1..u_n to the last Feedback (sent later, one RPDO per SYNC).

        Parameters
        ----------
        seq : int
            Seq of the Feedback being answered (checked against the last one, mod 256).
        torques_nm : sequence of float
            u_1..u_n, N·m; each becomes per mille of the rated torque, rounded half away from
            zero and saturated to int16 (counted in ``torque_saturations``).

        Returns
        -------
        tuple[int, ...]
            The 0x6071 values (per mille of 0x6076; mN·m with the default 1 N·m).

        Raises
        ------
        FieldRangeError
            Wrong count, NaN, or ``seq`` not the last Feedback's.
        """
        n = self._n
        if n is None or len(torques_nm) != n:
            raise FieldRangeError("torques_nm", f"{len(torques_nm)} values, configured n = {n}")
        if (seq - self._period) & 0xFF:
            raise FieldRangeError("seq", f"{seq} does not answer Feedback {self._period & 0xFF}")
        scale = 1e6 / self._rated_mnm
        out = []
        saturated = False
        for t in torques_nm:
            x = t * scale
            if x != x:
                raise FieldRangeError("torques_nm", "torque is NaN")
            v = int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)
            if v > INT16_MAX:
                v, saturated = INT16_MAX, True
            elif v < INT16_MIN:
                v, saturated = INT16_MIN, True
            out.append(v)
        if saturated:
            self.counters.torque_saturations += 1
        values = tuple(out)
        self._answers[self._period] = values
        self._answers.pop(self._period - 2, None)
        return values

    def send_heartbeat(self) -> None:
        """No-op: canopen's producer (host LocalNode, 0x1017 = 100 ms) sends the heartbeat."""

    def _send_rpdo(self, value: int) -> None:
        try:
            self.network.send_message(self._rpdo_cob, self._rpdo_pack(value))
        except Exception as err:
            self.counters.tx_errors += 1
            raise BusError(f"node {self._node_id}: bus refused the RPDO: {err}") from err
        self.counters.tx += 1
        self.counters.rpdos += 1
        t = self._clock_now()
        if self.first_rpdo_tx_s < self.tpdo_rx_s:
            self.first_rpdo_tx_s = t
        self.last_rpdo_tx_s = t

    def _send_sync(self) -> None:
        now = self._clock.now()
        last, self._sync_tx_s = self._sync_tx_s, now
        if last is not None and now - last > self._stall_s:
            self._stall_s = now - last
        overflow = self._sync_overflow
        try:
            if overflow:  # counter 1..overflow; SYNC c (from 1 after NMT start) carries c
                self.network.sync.transmit((self._syncs - 1) % overflow + 1)
            else:
                self.network.sync.transmit()
        except Exception as err:
            self.counters.tx_errors += 1
            raise BusError(f"node {self._node_id}: bus refused SYNC: {err}") from err
        self.counters.tx += 1
        self.counters.syncs += 1

    def recv_feedback(self, timeout_s: float) -> Feedback:
        """Play the SYNC/RPDO slots up to the next period boundary; return its TPDO.

        One lost TPDO (or a lost boundary SYNC: the drive sends the TPDO one SYNC late) is
        tolerated: the host plays the next period and returns its TPDO with
        :attr:`periods_elapsed` = 2. Two in a row end the run.

        Raises
        ------
        Cia402Fault
            The statusword shows FAULT or an EMCY arrived.
        DriveStateLost
            Supervision (drivers/CIA402.md, "Supervision"): the drive left OPERATION ENABLED
            or NMT OPERATIONAL, its mode changed, or a frame the host cannot trust (another
            SYNC producer, a foreign RPDO, a TPDO count or position step that cannot be).
        DriveTimeout
            No TPDO within ``timeout_s`` after the boundary SYNC (twice in a row).
        BusError
            The bus refused a frame.
        """
        n = self._n
        if n is None or self._rpdo is None:
            raise DriveRefused(f"node {self._node_id}: recv_feedback before configure/enable")
        self._check_findings()
        while True:
            if not self._awaiting:  # (a retry after a timeout only waits: the SYNCs went out)
                self._play_period(n)
                self._awaiting = True
            c = self._syncs
            tolerable = self._lost_run == 0 and self._period >= 0
            wait_s = timeout_s
            if self._period >= 0:
                # A TPDO not here within half the drive's watchdog is lost (the SYNCs stop
                # while the host waits: it must go on before the drive's SYNC-loss watchdog).
                period_s = self._period_s or timeout_s
                wait_s = min(timeout_s, max(period_s, 0.5 * (self._watchdog_periods or 2)
                                            * period_s))
            got = self._wait(self._tpdo_or_finding, wait_s)
            self._check_findings()
            if self._emcy is not None:
                raise self._fault_error("drive fault")
            if got:
                break
            if not tolerable:
                raise self._no_tpdo(c, timeout_s)
            self._lost_run = 1  # lost: go on with the next period
            self.counters.lost_feedback += 1
            self._awaiting = False
        self._awaiting = False
        p = c // n
        elapsed = p - self._period if self._period >= 0 else 1
        count = self._tpdo_count - self._tpdo_accepted
        if count > elapsed:
            self.counters.tpdo_out_of_phase += 1
            raise self._lose(
                "tpdo_count", f"node {self._node_id}: {count} TPDOs in {elapsed} period(s) of "
                f"{n} SYNCs (another sender on the TPDO COB-ID, or the drive counts SYNCs "
                "differently: drivers/CIA402.md)")
        self._tpdo_accepted = self._tpdo_count
        self._lost_run = 0
        tpdo = self._tpdo
        assert tpdo is not None
        sw, pos, mask = tpdo
        self._statusword = sw
        state = power_state(sw)
        if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE) or self._emcy:
            raise self._fault_error(f"TPDO {p} statusword 0x{sw:04X} ({state.name})")
        if state != PowerState.OPERATION_ENABLED:
            reason = "quick_stop" if state == PowerState.QUICK_STOP_ACTIVE else "drive_disabled"
            raise self._lose(
                reason, f"node {self._node_id}: drive left OPERATION ENABLED: statusword "
                f"0x{sw:04X} ({state.name}) in TPDO {p}, not asked by this host")
        limit = self._jump_counts
        if limit and self._period >= 0:
            step = ((pos - self._last_raw_pos + 0x80000000) & 0xFFFFFFFF) - 0x80000000
            if abs(step) > limit * elapsed:
                raise self._lose(
                    "tpdo_jump", f"node {self._node_id}: TPDO {p} position moved {step} counts "
                    f"in {elapsed} period(s), more than the max motor speed allows "
                    f"({limit * elapsed:.0f})")
        self._last_raw_pos = pos
        if self._period < 0:
            self._first_period = p
        self._periods_elapsed = elapsed
        self._period = p
        self._stall_s = 0.0
        self.counters.feedback += 1
        self._unwrapper.update(pos)
        self._check_tpdo2(n)
        flags = _ENABLED
        self.last_miss_mask = mask
        if mask:
            self.counters.drive_misses += bin(mask).count("1")
        answer = self._answers.get(p - 1)
        if p > self._first_period:
            if answer is None:
                flags |= _MISSED
                self._held_run += 1
                self.counters.held_periods += 1
            else:
                self._held_run = 0
                self._last_answered = p - 1
                lim = self._limit_pm
                if any(v > lim or v < -lim for v in answer):
                    flags |= _CLAMPED
        if sw & SW_INTERNAL_LIMIT:
            flags |= _CLAMPED
        fb = Feedback(seq=p & 0xFF, position_counts=pos,
                      applied_seq=self._last_answered & 0xFF, flags=_FLAG[flags],
                      consecutive_misses=min(self._held_run, 15))
        self.last_feedback = fb
        return fb

    def _play_period(self, n: int) -> None:
        """SYNCs (each after its RPDO) up to the next period boundary."""
        clock = self._clock
        answers, first = self._answers, self._first_period
        lim = self._limit_pm
        while True:
            c = self._syncs + 1
            q, r = divmod(c, n)  # inline _slot(c): the hot path
            if q - 1 < first:
                value: int | None = 0
            else:
                answer = answers.get(q - 1)
                value = None if answer is None else answer[r]
            if value is not None:
                self._send_rpdo(value)
                self._cmd_cur = lim if value > lim else -lim if value < -lim else value
            hist = self._cmd_hist
            hist[c % len(hist)] = self._cmd_cur
            due = self._t0 + c * self._cycle_s
            slip = self.slip_after_s
            if slip is not None and not clock.simulated and clock.now() > due + slip:
                # The host stalled: move the schedule instead of bursting SYNCs to catch
                # up (the drive would see them back to back).
                late = clock.now() - due
                self._t0 += late
                due += late
                self.counters.sync_slips += 1
            clock.sleep_until(due)
            self._syncs = c  # before the send: in lockstep its TPDO arrives inside it
            self._send_sync()
            self._check_findings()
            if self._emcy is not None:
                raise self._fault_error("drive fault")
            if r == 0:
                return

    def _tpdo_or_finding(self) -> bool:
        return (self._tpdo_at_sync == self._syncs or self._lost is not None
                or self._emcy is not None)

    def _check_findings(self) -> None:
        lost = self._lost
        if lost is not None:
            self._supervising = False
            raise lost

    def _check_tpdo2(self, n: int) -> None:
        """Mode display and torque actual of the last TPDO2, if a new one came.

        Which boundary a TPDO2 belongs to is not known for sure (a host that reads the bus
        only while it waits may read it a period late, and transports need not keep TPDO1
        and TPDO2 in order), so the torque actual is compared with the torque latched at each
        of the last 2n + 1 SYNCs: implausible only if it is far from all of them.
        """
        values = self._tpdo2
        if values is None or self._tpdo2_count == self._tpdo2_checked:
            return
        self._tpdo2_checked = self._tpdo2_count
        mode_i, torque_i = self._tpdo2_mode, self._tpdo2_torque
        if mode_i is not None and values[mode_i] != MODE_CST:
            raise self._lose("mode_changed", f"node {self._node_id}: modes of operation display "
                             f"0x6061 shows {values[mode_i]}, not {MODE_CST} (CST)")
        if torque_i is None:
            return
        actual = values[torque_i]
        hist = self._cmd_hist
        size = len(hist)
        c = self._syncs
        near = hist[c % size]  # the nearest of the last 2n + 1 commands
        gap = abs(actual - near)
        for k in range(1, min(2 * n + 1, c)):
            v = hist[(c - k) % size]
            if abs(actual - v) < gap:
                near, gap = v, abs(actual - v)
        tol = self.torque_tolerance_pm + self.torque_tolerance_rel * abs(near)
        if gap > tol:
            self._mismatch_run += 1
            if self._mismatch_run >= self.torque_mismatch_periods:
                raise self._lose(
                    "torque_mismatch", f"node {self._node_id}: torque actual 0x6077 = {actual} ‰ "
                    f"at SYNC {c}, "
                    f"nearest command of the last 2 periods {near} ‰ (tolerance {tol:.0f} ‰, "
                    f"{self._mismatch_run} periods in a row): another source of target "
                    "torque, or the drive limits it")
        else:
            self._mismatch_run = 0

    def _no_tpdo(self, c: int, timeout_s: float) -> HilError:
        """Name why the TPDO of boundary SYNC ``c`` did not come."""
        if self._lost is None and self._tpdo_count > self._tpdo_accepted:
            self.counters.tpdo_out_of_phase += 1
            return self._lose(
                "tpdo_count", f"node {self._node_id}: TPDO after SYNC {self._tpdo_at_sync}, "
                f"expected after SYNC {c} (a SYNC was lost or duplicated; drivers/CIA402.md)")
        if self._lost is None:  # the drive's heartbeat tells whether it left OPERATIONAL
            seen = self.counters.heartbeats
            self._wait(lambda: self.counters.heartbeats > seen or self._lost is not None,
                       1.5 * DRIVE_HEARTBEAT_MS * 1e-3)
            if self._lost is None and self.counters.heartbeats == seen:
                self._supervising = False
                return DriveTimeout(f"node {self._node_id}: no TPDO after SYNC {c} and no "
                                    "heartbeat: the drive is gone (power, cable, bus)")
        if self._lost is not None:
            self._supervising = False
            return self._lost
        self._supervising = False
        if self._period < 0:
            return DriveTimeout(
                f"node {self._node_id}: no first TPDO within {timeout_s} s after SYNC {c}: the "
                f"drive is OPERATIONAL but sends no TPDO1 on 0x{self._tpdo_cob():03X}")
        return DriveTimeout(f"node {self._node_id}: no TPDO within {timeout_s} s after "
                            f"SYNC {c} (the drive is OPERATIONAL; drivers/CIA402.md)")

    def _tpdo_cob(self) -> int:
        return int(self.node.tpdo[1].cob_id)

    def play_idle(self, syncs: int) -> None:
        """Send ``syncs`` SYNCs with no RPDO (the drive holds): for tests of hold and loss."""
        for _ in range(syncs):
            c = self._syncs + 1
            self._clock.sleep_until(self._t0 + c * self._cycle_s)
            self._syncs = c
            self._send_sync()

    # ------------------------------------------------------------------ torque off
    def torque_off(self, timeout_s: float = 0.05, attempts: int = 2) -> bool:
        """Remove torque, best effort, never raises.

        Controlword shutdown (0x06) by SDO, read back; from QUICK STOP ACTIVE (which shutdown
        does not leave, CiA 402) disable voltage (0x00, transition 12); if SDO fails, NMT
        pre-operational (the drive's abort connection option 0x6007 removes torque when it
        leaves OPERATIONAL with power on). Returns True if the drive acknowledged a state
        without torque.
        """
        self._supervising = False
        sdo = self.node.sdo
        old = sdo.RESPONSE_TIMEOUT
        sdo.RESPONSE_TIMEOUT = timeout_s
        try:
            for _ in range(max(1, attempts)):
                try:
                    state = self._controlword(Controlword.SHUTDOWN)
                    if state == PowerState.QUICK_STOP_ACTIVE:
                        state = self._controlword(Controlword.DISABLE_VOLTAGE)
                except Exception:  # best effort on every exit path: never raise from here
                    continue
                if state in _NO_TORQUE_STATES:
                    return True
            try:
                self.node.nmt.state = "PRE-OPERATIONAL"
            except Exception:
                pass
            return False
        finally:
            sdo.RESPONSE_TIMEOUT = old


def _host_node(node_id: int) -> canopen.LocalNode:
    """The host's own LocalNode: an object dictionary with just 0x1017 for the heartbeat."""
    od = ObjectDictionary()
    var = ODVariable("Producer heartbeat time", 0x1017)
    var.data_type = canopen.objectdictionary.UNSIGNED16
    var.access_type = "rw"
    var.default = 0
    od.add_object(var)
    return canopen.LocalNode(node_id, od)


def _obj_name(index: int, subindex: int | None) -> str:
    try:
        name = Index(index).name
    except ValueError:
        name = "object"
    return f"0x{index:04X}" + (f"sub{subindex}" if subindex is not None else "") + f" ({name})"


def open_client(bus: Any, node_id: int = 1, *, eds: str | Path | None = None,
                **kwargs: Any) -> Cia402Client:
    """A :class:`Cia402Client` for the drive behind ``bus``.

    ``bus`` is a python-can bus (a canopen network is connected on it, with canopen's notifier
    thread; :meth:`Cia402Client.close` stops it, the bus stays the caller's) or a lockstep link
    (anything with ``host_network`` and the :class:`HostClock` methods, e.g.
    :class:`firmware_sim.cia402_lockstep.Cia402Lockstep`), which paces the client itself.
    """
    eds_path = DEFAULT_EDS if eds is None else eds
    network = getattr(bus, "host_network", None)
    if network is not None:
        return Cia402Client(network, node_id, eds=eds_path, clock=bus, **kwargs)
    network = canopen.Network(bus)
    # A short notifier cycle: it is stopped when streaming starts (the loop then reads the bus
    # itself) and restarted for SDO, and each stop waits for its current read to end.
    network.NOTIFIER_CYCLE = 0.002
    client = Cia402Client(network, node_id, eds=eds_path, **kwargs)
    network.connect()
    client._notifier_owned = True
    client._poll_bus = bus
    return client
