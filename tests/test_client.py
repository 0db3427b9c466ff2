"""DriveClient against a scripted fake drive on python-can ``virtual`` buses, one thread.

The client's bus is a VirtualBus whose ``send`` runs the fake drive's ``service()`` right
after delivering the frame, so a command's Status reply is already queued when the client
starts waiting for it: no threads, no sleeps, deterministic.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from drivers.client import DriveClient
from drivers.errors import (
    BusError,
    DriveFault,
    DriveRefused,
    DriveTimeout,
    FeedbackIntegrityError,
)
from drivers.protocol import (
    Command,
    DriveState,
    FaultCode,
    Feedback,
    FeedbackFlags,
    FieldRangeError,
    HeartbeatDrive,
    HeartbeatHost,
    Message,
    Opcode,
    Result,
    Setpoint,
    Status,
    decode,
    encode,
)
from drivers.units import COUNTS_PER_REV, wrap_int32

_channels = itertools.count()


class HookedBus(VirtualBus):
    """A virtual bus that calls ``after_send`` once the frame is delivered."""

    def __init__(self, channel: str) -> None:
        super().__init__(channel=channel)
        self.after_send: Callable[[], None] | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        if self.after_send is not None:
            self.after_send()


class FakeDrive:
    """Just enough drive: a state machine that answers every Command with a Status."""

    def __init__(self, channel: str, node_id: int = 1, rated_mnm: int = 30000) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.node = node_id
        self.rated_mnm = rated_mnm
        self.state = DriveState.DISABLED
        self.fault_code = FaultCode.NONE
        self.config = (0, 0, 0, 0)  # period_us, n, watchdog, limit
        self.mute = False
        self.received: list[Message] = []
        self.setpoints: list[tuple[can.Message, Setpoint]] = []
        self.before_reply: list[Message] = []  # sent ahead of the next reply
        self.hb = 0

    def send(self, msg: Message, node: int | None = None) -> None:
        self.bus.send(encode(msg, self.node if node is None else node))

    def send_raw(self, frame: can.Message) -> None:
        self.bus.send(frame)

    def status(self, reply_opcode: int = 0, token: int = 0, result: int = Result.OK) -> Status:
        return Status(self.state, self.fault_code, reply_opcode, token, result, 0)

    def heartbeat(self) -> None:
        p, n, wd, lim = self.config
        self.send(HeartbeatDrive(self.hb, self.state, p, n, wd, lim))
        self.hb = (self.hb + 1) & 0xFF

    def feedback(
        self,
        seq: int,
        position: int = 0,
        applied: int = 0,
        flags: FeedbackFlags = FeedbackFlags.ENABLED,
        misses: int = 0,
    ) -> None:
        self.send(Feedback(seq & 0xFF, wrap_int32(position), applied & 0xFF, flags, misses))

    def fault(self, code: FaultCode) -> None:
        self.state = DriveState.FAULT
        self.fault_code = code
        self.send(self.status())

    def service(self) -> None:
        while (frame := self.bus.recv(0)) is not None:
            node, msg = decode(frame)
            if node != self.node:
                continue
            self.received.append(msg)
            if isinstance(msg, Setpoint):
                self.setpoints.append((frame, msg))
            elif isinstance(msg, Command) and not self.mute:
                for extra in self.before_reply:
                    self.send(extra)
                self.before_reply = []
                self.send(self.status(msg.opcode, msg.token, self._execute(msg)))

    def _execute(self, cmd: Command) -> int:
        if cmd.opcode == Opcode.CONFIGURE:
            if self.state != DriveState.DISABLED:
                return Result.WRONG_STATE
            if not (
                1 <= cmd.n <= 14 and cmd.period_us > 0 and cmd.torque_limit_mnm <= self.rated_mnm
            ):
                return Result.BAD_ARGUMENT
            self.config = (cmd.period_us, cmd.n, cmd.watchdog_periods, cmd.torque_limit_mnm)
            return Result.OK
        if cmd.opcode == Opcode.ENABLE:
            if self.state != DriveState.DISABLED or self.config[1] == 0:
                return Result.WRONG_STATE
            self.state = DriveState.ENABLED
            return Result.OK
        if cmd.opcode == Opcode.TORQUE_OFF:
            if self.state == DriveState.ENABLED:
                self.state = DriveState.DISABLED
            return Result.OK
        if cmd.opcode == Opcode.FAULT_RESET:
            if self.state != DriveState.FAULT:
                return Result.WRONG_STATE
            self.state, self.fault_code = DriveState.DISABLED, FaultCode.NONE
            return Result.OK
        return Result.BAD_ARGUMENT


@pytest.fixture
def rig() -> Iterator[tuple[DriveClient, FakeDrive]]:
    channel = f"test-client-{next(_channels)}"
    host_bus = HookedBus(channel)
    drive = FakeDrive(channel)
    host_bus.after_send = drive.service
    client = DriveClient(host_bus, node_id=1)
    yield client, drive
    host_bus.shutdown()
    drive.bus.shutdown()


def _configured(rig: tuple[DriveClient, FakeDrive], n: int = 3) -> tuple[DriveClient, FakeDrive]:
    client, drive = rig
    client.configure(period_s=0.002, n=n, torque_limit_nm=30.0, watchdog_periods=5)
    client.enable()
    return client, drive


def test_wait_heartbeat(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = rig
    with pytest.raises(DriveTimeout) as info:
        client.wait_heartbeat(timeout_s=0.0)
    assert isinstance(info.value, TimeoutError)
    drive.state = DriveState.BOOT
    drive.heartbeat()  # a booting drive's heartbeat is passed over (commands would be refused)
    drive.state = DriveState.DISABLED
    drive.feedback(0)  # a Feedback before the heartbeat is skipped, and counted
    drive.send(Status(DriveState.DISABLED, 0, 0, 0, 0, 0))
    drive.heartbeat()
    hb = client.wait_heartbeat(timeout_s=1.0)
    assert hb == HeartbeatDrive(1, DriveState.DISABLED, 0, 0, 0, 0)
    assert client.last_heartbeat == hb and client.state == DriveState.DISABLED
    c = client.counters
    assert (c.skipped_feedback, c.status, c.heartbeats, c.rx) == (1, 1, 2, 4)
    drive.state = DriveState.BOOT
    drive.heartbeat()
    assert client.wait_heartbeat(timeout_s=1.0, skip_boot=False).state == DriveState.BOOT


def test_configure_sends_wire_values_and_waits_for_matching_token(
    rig: tuple[DriveClient, FakeDrive],
) -> None:
    client, drive = rig
    # a stale reply (other token) and a Feedback arrive first: both are passed over
    drive.before_reply = [
        Status(DriveState.DISABLED, 0, Opcode.CONFIGURE, 200, Result.BAD_ARGUMENT, 0),
        Feedback(3, 0, 0, FeedbackFlags(0), 0),
    ]
    status = client.configure(period_s=0.002, n=3, torque_limit_nm=12.3456, watchdog_periods=5)
    assert status.result == Result.OK and status.reply_opcode == Opcode.CONFIGURE
    (cmd,) = drive.received
    assert isinstance(cmd, Command)
    assert (cmd.period_us, cmd.n, cmd.watchdog_periods, cmd.torque_limit_mnm) == (2000, 3, 5, 12346)
    assert status.token == cmd.token != 200
    assert (client.n, client.period_s, client.watchdog_periods) == (3, 0.002, 5)
    assert client.torque_limit_nm == pytest.approx(12.346)
    assert client.counters.skipped_feedback == 1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n": 0}, "n"),
        ({"n": 15}, "n"),
        ({"period_s": 0.0}, "period_s"),
        ({"period_s": 0.07}, "period_s"),
        ({"torque_limit_nm": 40.0}, "torque_limit_nm"),
        ({"torque_limit_nm": 0.0}, "torque_limit_nm"),
        ({"watchdog_periods": 0}, "watchdog_periods"),
    ],
)
def test_configure_validates_before_sending(
    rig: tuple[DriveClient, FakeDrive], kwargs: dict[str, Any], field: str
) -> None:
    client, drive = rig
    args: dict[str, Any] = {
        "period_s": 0.002,
        "n": 3,
        "torque_limit_nm": 30.0,
        "watchdog_periods": 5,
    }
    args.update(kwargs)
    with pytest.raises(FieldRangeError) as info:
        client.configure(**args)
    assert info.value.field == field
    assert drive.received == [] and client.counters.tx == 0


def test_refusals_carry_result_code(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = rig
    with pytest.raises(DriveRefused) as info:
        client.enable()  # not configured yet: the fake refuses
    assert info.value.result_code == Result.WRONG_STATE
    drive.rated_mnm = 10000
    with pytest.raises(DriveRefused) as info:
        client.configure(period_s=0.002, n=3, torque_limit_nm=20.0, watchdog_periods=5)
    assert info.value.result_code == Result.BAD_ARGUMENT
    assert client.n is None  # a refused configuration is not recorded
    with pytest.raises(DriveRefused) as info:
        client.reset_fault()
    assert info.value.result_code == Result.WRONG_STATE


def test_no_reply_times_out(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = rig
    drive.mute = True
    with pytest.raises(DriveTimeout, match="CONFIGURE"):
        client.configure(
            period_s=0.002, n=3, torque_limit_nm=30.0, watchdog_periods=5, timeout_s=0.0
        )


def test_periodic_exchange_classic_and_multiturn(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig, n=3)
    # positions sweep forward through int32 wrap (≈ 3277 rev) in 300 periods of ~ 30 rev
    step = 30 * COUNTS_PER_REV + 12345
    start = 2**31 - 100 * step
    for i in range(300):
        drive.feedback(i, start + i * step, applied=i - 1)
        fb = client.recv_feedback(timeout_s=1.0)
        assert fb.seq == i & 0xFF
        assert fb.position_counts == wrap_int32(start + i * step)
        assert client.position_counts == wrap_int32(start) + i * step
        sent = client.send_setpoint(i, (0.0015 * i, -0.0025, 1.0))
        frame, sp = drive.setpoints[-1]
        assert not frame.is_fd and len(frame.data) == 8
        assert sp.seq == i & 0xFF
        # N·m -> mN·m, ties away from zero
        assert sp.torques_mnm == sent == (math.floor(1.5 * i + 0.5), -3, 1000)
    assert client.position_rad == pytest.approx(
        (wrap_int32(start) + 299 * step) * 2 * math.pi / COUNTS_PER_REV
    )
    c = client.counters
    assert (c.feedback, c.lost_feedback, c.stale_feedback, c.crc_errors) == (300, 0, 0, 0)
    assert c.tx == 2 + 300  # configure, enable, 300 setpoints


def test_quantize_torques_matches_what_is_sent(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig)
    torques = (0.0015, -0.0025, 40.0)
    q = client.quantize_torques(torques)
    assert q == pytest.approx((0.002, -0.003, 32.767), abs=1e-12)
    sent = client.send_setpoint(0, torques)
    assert tuple(v * 0.001 for v in sent) == q
    assert drive.setpoints[-1][1].torques_mnm == (2, -3, 32767)


def test_fd_setpoints_for_n_above_3(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig, n=6)
    sent = client.send_setpoint(258, (-1.0, -0.5, 0.0, 0.5, 1.0, 33.0))
    frame, sp = drive.setpoints[-1]
    assert frame.is_fd and len(frame.data) == 32 and frame.arbitration_id == 0x051
    assert sp.seq == 2
    assert sent == (-1000, -500, 0, 500, 1000, 32767)
    assert sp.torques_mnm == (*sent, 0, 0, 0, 0, 0, 0, 0, 0)
    assert client.counters.torque_saturations == 1
    with pytest.raises(FieldRangeError, match="configured n = 6"):
        client.send_setpoint(0, (0.0,) * 3)
    with pytest.raises(FieldRangeError, match="NaN"):
        client.send_setpoint(0, (0.0, 0.0, math.nan, 0.0, 0.0, 0.0))


def test_interleaved_and_bad_frames_are_skipped_and_counted(
    rig: tuple[DriveClient, FakeDrive],
) -> None:
    client, drive = _configured(rig)
    client.reset_counters()
    good = encode(Feedback(7, 1234, 6, FeedbackFlags.ENABLED, 0), 1)
    corrupted = bytearray(good.data)
    corrupted[3] ^= 0x10
    drive.send(Status(DriveState.ENABLED, 0, 0, 0, 0, 4))  # unsolicited, not a fault
    drive.heartbeat()
    drive.send(Feedback(7, 999, 6, FeedbackFlags(1), 0), node=2)  # another node's Feedback
    drive.send_raw(can.Message(arbitration_id=0x031, is_extended_id=True, data=good.data))
    drive.send_raw(can.Message(arbitration_id=0x200, is_extended_id=False, data=b"\x01"))
    drive.send_raw(can.Message(arbitration_id=0x031, is_extended_id=False, data=corrupted))
    drive.send_raw(can.Message(arbitration_id=0x031, is_extended_id=False, data=good.data[:6]))
    drive.send(HeartbeatHost(3))  # host->drive frame of our node (another host)
    drive.send_raw(good)
    fb = client.recv_feedback(timeout_s=1.0)
    assert fb == Feedback(7, 1234, 6, FeedbackFlags.ENABLED, 0)
    assert client.last_status is not None and client.last_status.total_misses == 4
    c = client.counters
    assert (c.status, c.heartbeats, c.foreign_node_frames, c.other_frames) == (1, 1, 1, 2)
    assert (c.crc_errors, c.bad_frames, c.ignored_frames, c.feedback) == (1, 1, 1, 1)
    assert c.rx == 4  # status, heartbeat, HeartbeatHost, the good feedback
    with pytest.raises(DriveTimeout):
        client.recv_feedback(timeout_s=0.0)


def test_feedback_sequence_checks(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig)
    for seq in (10, 10, 9, 11, 14):  # duplicate and older rejected; 12, 13 lost
        drive.feedback(seq, position=seq)
    assert client.recv_feedback(1.0).seq == 10
    assert client.recv_feedback(1.0).seq == 11
    assert client.recv_feedback(1.0).seq == 14
    c = client.counters
    assert (c.stale_feedback, c.lost_feedback, c.feedback) == (2, 2, 3)
    assert client.feedback_rejected == {"duplicate": 1, "older": 1, "jump": 0}
    # gaps up to 8 are lost frames; 255 -> 0 is next
    for seq in (22, *range(23, 30)):
        drive.feedback(seq)
    for seq in (22, *range(23, 30)):
        assert client.recv_feedback(1.0).seq == seq
    assert c.lost_feedback == 2 + 7
    # a longer jump forward is taken only when the next frame continues it
    for seq in (100, 110, 111, 200, 201):
        drive.feedback(seq)
    assert client.recv_feedback(1.0).seq == 111  # 100 and 110 alone moved nothing
    assert client.recv_feedback(1.0).seq == 201
    assert (c.rejected_jump, c.feedback_resyncs) == (3, 2)
    for seq in range(202, 262):  # 255 -> 0 is next
        drive.feedback(seq)
        assert client.recv_feedback(1.0).seq == seq & 0xFF
    assert c.lost_feedback == 2 + 7 + (111 - 29 - 1) + (201 - 111 - 1)
    assert c.stale_feedback == 2


def test_stale_frames_never_resynchronise(rig: tuple[DriveClient, FakeDrive]) -> None:
    """Issue 9: three stale frames used to move the host back in time; now nothing does but
    a forward frame (or the drive's own token-matched reply to enable/reset)."""
    client, drive = _configured(rig)
    drive.feedback(50, position=5000)
    assert client.recv_feedback(1.0).seq == 50
    for old in (45, 46, 47, 45, 50, 50):  # replayed copies, older and duplicate
        drive.feedback(old, position=old * 100)
    drive.feedback(51, position=5100)
    fb = client.recv_feedback(1.0)
    assert (fb.seq, client.position_counts) == (51, 5100)
    assert client.feedback_rejected == {"duplicate": 2, "older": 4, "jump": 0}
    assert client.counters.feedback_resyncs == 0
    # the drive restarting its counter is known from its own reply: enable() restarts tracking
    client.torque_off()
    client.enable()
    drive.feedback(0, position=5200)
    assert client.recv_feedback(1.0).seq == 0


def test_sustained_foreign_feedback_is_a_fault(rig: tuple[DriveClient, FakeDrive]) -> None:
    """Duplicates at the rate of a transport are counted; a second sender is an error."""
    client, drive = _configured(rig)
    for seq in range(40):  # every frame duplicated: tolerated, counted
        drive.feedback(seq)
        drive.feedback(seq)
    for seq in range(40):
        assert client.recv_feedback(1.0).seq == seq
    assert client.counters.rejected_duplicate == 39  # the last one is still queued
    with pytest.raises(FeedbackIntegrityError, match=r"0x031.*another sender"):
        for seq in range(40, 400):  # each new frame followed by two old copies
            drive.feedback(seq)
            drive.feedback(seq - 5)
            drive.feedback(seq - 6)
            assert client.recv_feedback(1.0).seq == seq
    assert client.counters.feedback < 40 + 110


def test_faults_are_typed_errors_with_code(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig)
    drive.feedback(0)
    assert client.recv_feedback(1.0).seq == 0
    drive.fault(FaultCode.WATCHDOG)
    with pytest.raises(DriveFault) as info:
        client.recv_feedback(1.0)
    assert info.value.fault_code == FaultCode.WATCHDOG
    # Feedback with the FAULT flag after the Status: the code from that Status
    drive.feedback(1, flags=FeedbackFlags.FAULT)
    with pytest.raises(DriveFault) as info:
        client.recv_feedback(1.0)
    assert info.value.fault_code == FaultCode.WATCHDOG
    with pytest.raises(DriveRefused):
        client.enable()  # refused in FAULT
    status = client.reset_fault()
    assert status.state == DriveState.DISABLED and client.state == DriveState.DISABLED
    client.enable()
    # a FAULT flag with no Status yet: fault_code NONE (not reported yet)
    drive.feedback(2, flags=FeedbackFlags.FAULT)
    with pytest.raises(DriveFault) as info:
        client.recv_feedback(1.0)
    assert info.value.fault_code == FaultCode.NONE


def test_fault_while_waiting_for_reply(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = rig
    client.configure(period_s=0.002, n=3, torque_limit_nm=30.0, watchdog_periods=5)
    drive.before_reply = [Status(DriveState.FAULT, FaultCode.OVERSPEED, 0, 0, 0, 0)]
    with pytest.raises(DriveFault) as info:
        client.enable()
    assert info.value.fault_code == FaultCode.OVERSPEED


def test_torque_off_best_effort(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig)
    assert drive.state == DriveState.ENABLED
    assert client.torque_off() is True
    assert drive.state == DriveState.DISABLED
    drive.mute = True
    assert client.torque_off(timeout_s=0.0, attempts=3) is False
    assert (
        sum(isinstance(m, Command) and m.opcode == Opcode.TORQUE_OFF for m in drive.received) == 4
    )
    client.bus.shutdown()  # dead bus: still no exception
    assert client.torque_off(timeout_s=0.0) is False
    with pytest.raises(BusError):
        client.send_setpoint(0, (0.0, 0.0, 0.0))
    assert client.counters.tx_errors >= 2


def test_context_manager_sends_torque_off_on_error(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = _configured(rig)
    with pytest.raises(RuntimeError), client:
        raise RuntimeError("controller blew up")
    assert drive.state == DriveState.DISABLED


def test_heartbeat_counter_wraps(rig: tuple[DriveClient, FakeDrive]) -> None:
    client, drive = rig
    for _ in range(258):
        client.send_heartbeat()
    counters = [m.counter for m in drive.received if isinstance(m, HeartbeatHost)]
    assert counters == [i & 0xFF for i in range(258)]


def test_bad_node_id() -> None:
    with VirtualBus(channel="unused-node-test") as bus, pytest.raises(FieldRangeError):
        DriveClient(bus, node_id=16)


# ---------------------------------------------------------------------------------------------
# Against the real drive firmware (firmware_sim), lockstep in one thread: the two ends of the
# wire share only the codec, so this is where a disagreement about the protocol would show.


def _emulated(channel: str) -> tuple[DriveClient, Any, Any]:
    from firmware_sim.emulator import Emulator
    from firmware_sim.firmware import DriveFirmware, OutputEncoder
    from firmware_sim.plant import LtiPlant

    plant = OutputEncoder(LtiPlant([1.0], [1.0, 0.0, 0.0], period_s=0.002, n=3))  # 1/s^2
    firmware = DriveFirmware(
        1, plant, period_s=0.002, n=3, torque_limit_nm=30.0, watchdog_periods=5
    )
    emulator = Emulator.on_virtual(channel, firmware)
    return DriveClient(emulator.host_bus(channel), node_id=1), firmware, emulator


def test_against_emulated_firmware_lockstep() -> None:
    client, firmware, emulator = _emulated(f"test-client-emu-{next(_channels)}")
    try:
        hb = client.wait_heartbeat(timeout_s=1.0)
        assert hb.state == DriveState.DISABLED
        client.configure(period_s=0.002, n=3, torque_limit_nm=20.0, watchdog_periods=5)
        client.enable()
        for _ in range(50):
            fb = client.recv_feedback(timeout_s=1.0)
            # the multi-turn position is the encoder the firmware latched at this boundary
            assert client.position_counts == firmware.plant.encoder_counts()
            assert not fb.flags & FeedbackFlags.MISSED
            client.send_setpoint(fb.seq, (25.0, 25.0, 25.0))  # above the 20 N·m limit
        fb = client.recv_feedback(timeout_s=1.0)
        assert fb.flags & FeedbackFlags.TORQUE_CLAMPED
        assert client.torque_off() is True
        c = client.counters
        assert (c.crc_errors, c.bad_frames, c.stale_feedback, c.lost_feedback) == (0, 0, 0, 0)
        assert c.feedback == 51
        assert firmware.counters.misses == 0 and firmware.counters.crc_errors == 0
    finally:
        client.bus.shutdown()
        emulator.close()


def test_emulated_watchdog_fault_reaches_host_with_code() -> None:
    client, _, emulator = _emulated(f"test-client-emu-{next(_channels)}")
    try:
        with pytest.raises(DriveRefused) as refused:
            client.configure(period_s=0.002, n=3, torque_limit_nm=20.0, watchdog_periods=5)
        assert refused.value.result_code == Result.WRONG_STATE  # still booting
        assert client.wait_heartbeat(timeout_s=1.0).state == DriveState.DISABLED
        client.configure(period_s=0.002, n=3, torque_limit_nm=20.0, watchdog_periods=5)
        client.enable()
        with pytest.raises(DriveFault) as info:
            for _ in range(20):  # no setpoints: 5 consecutive misses fault the drive
                client.recv_feedback(timeout_s=1.0)
        assert info.value.fault_code == FaultCode.WATCHDOG
        status = client.reset_fault()
        assert status.state == DriveState.DISABLED
    finally:
        client.bus.shutdown()
        emulator.close()


def test_discard_backlog_drops_what_queued_before_the_bring_up() -> None:
    """20,000 frames of another node queued while the host was busy (its recorder starting,
    a flooded bus): the bring-up drops them unread, counts them, and a reply that arrives
    afterwards is the next frame (before, a CONFIGURE reply behind such a backlog waited out
    its deadline: tools/bench_flood.py at 6,800 frames/s with telemetry on)."""
    channel = f"backlog-{id(object())}"
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    other = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        for k in range(20_000):
            other.send(can.Message(arbitration_id=0x032, data=bytes([k & 0xFF] * 8),
                                   is_extended_id=False))
        client = DriveClient(host, node_id=1)
        assert client.discard_backlog(max_frames=100) == 100  # bounded
        assert client.discard_backlog() == 19_900
        assert client.counters.backlog_discarded == 20_000
        assert host.recv(0.0) is None
        other.send(can.Message(arbitration_id=0x021, data=b"\x00" * 8, is_extended_id=False))
        frame = host.recv(1.0)
        assert frame is not None and frame.arbitration_id == 0x021
    finally:
        host.shutdown()
        other.shutdown()
