"""The real-time group pacer and bus views (hil/multiaxis/realtime.py) on a scripted bus with
an injected clock: deterministic, no wall-clock wait. Golden frames from drivers.protocol."""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest

from drivers.client import DriveClient
from drivers.protocol import Feedback, FeedbackFlags, encode, encode_group_sync
from hil.multiaxis.realtime import GroupBus, RealtimePacer

T = 0.002


class ScriptedBus(can.BusABC):
    """Frames that arrive at given instants of a simulated clock; a wait advances it."""

    def __init__(self, script: list[tuple[float, can.Message]]) -> None:
        self.now = 0.0
        self.script = sorted(script, key=lambda e: e[0])
        self.sent: list[can.Message] = []
        super().__init__(channel="scripted")

    def clock(self) -> float:
        return self.now

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.script and (timeout is None or self.script[0][0] <= self.now + timeout):
            t, frame = self.script.pop(0)
            self.now = max(self.now, t)
            return frame
        self.now += timeout or 0.0
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True


def _fb(node: int, seq: int) -> can.Message:
    return encode(Feedback(seq=seq, position_counts=100 * node, applied_seq=(seq - 1) & 0xFF,
                           flags=FeedbackFlags.ENABLED, consecutive_misses=0), node)


def _sync(seq: int) -> can.Message:
    return encode_group_sync(seq, 1, 0)


_OPEN: list[tuple[ScriptedBus, GroupBus]] = []


def _setup(script: list[tuple[float, can.Message]]) -> tuple[ScriptedBus, GroupBus,
                                                               RealtimePacer]:
    bus = ScriptedBus(script)
    group = GroupBus(bus, [1, 2], clock=bus.clock)
    _OPEN.append((bus, group))
    return bus, group, RealtimePacer(group, T, feedback_timeout_s=0.1)


@pytest.fixture(autouse=True)
def _close() -> Iterator[None]:
    yield
    while _OPEN:
        bus, group = _OPEN.pop()
        group.close()
        bus.shutdown()


def test_a_period_ends_when_every_feedback_of_its_seq_is_in() -> None:
    bus, group, pacer = _setup([(0.010, _sync(5)), (0.0101, _fb(1, 5)), (0.0103, _fb(2, 5)),
                                (0.012, _sync(6)), (0.0121, _fb(1, 6)), (0.0122, _fb(2, 6))])
    pacer()
    assert bus.now == pytest.approx(0.0103)  # at the last Feedback, not later
    assert pacer.ready(0) and pacer.ready(1)
    clients = [DriveClient(group.view(n), n) for n in (1, 2)]
    assert [c.recv_feedback(0.0).seq for c in clients] == [5, 5]
    assert group.feedbacks_in() == pytest.approx(0.0103)  # the last one read
    assert group.feedbacks_in() is None  # reset per period
    pacer()
    assert bus.now == pytest.approx(0.0122) and pacer.ready(0) and pacer.ready(1)
    assert group.syncs == 2


def test_a_late_feedback_costs_its_axis_the_period_not_the_others() -> None:
    # node 2's Feedback of period 5 comes 1.5 ms after the GroupSync: past the T/2 budget
    bus, group, pacer = _setup([(0.010, _sync(5)), (0.0101, _fb(1, 5)), (0.0115, _fb(2, 5)),
                                (0.012, _sync(6)), (0.0121, _fb(1, 6)), (0.0122, _fb(2, 6))])
    pacer()
    assert bus.now == pytest.approx(0.010 + T / 2)
    assert pacer.ready(0) and not pacer.ready(1)
    c1, c2 = (DriveClient(group.view(n), n) for n in (1, 2))
    assert c1.recv_feedback(0.0).seq == 5
    pacer()  # period 6: node 2 has its late Feedback 5 and its Feedback 6 waiting
    assert pacer.ready(0) and pacer.ready(1)
    assert c2.recv_feedback(0.0).seq == 5  # the loop passes this one over (late_feedback)
    assert c2.recv_feedback(0.0).seq == 6


def test_a_later_feedback_is_not_taken_for_this_period() -> None:
    # node 2's Feedback of period 5 is lost: its Feedback 6 must wait for period 6
    bus, group, pacer = _setup([(0.010, _sync(5)), (0.0101, _fb(1, 5)),
                                (0.012, _sync(6)), (0.0121, _fb(1, 6)), (0.0122, _fb(2, 6))])
    pacer()
    assert bus.now == pytest.approx(0.011)  # the budget: the sync + T/2
    assert pacer.ready(0) and not pacer.ready(1)
    DriveClient(group.view(1), 1).recv_feedback(0.0)
    pacer()
    assert pacer.ready(0) and pacer.ready(1)


def test_a_lost_group_sync_starts_the_period_at_its_first_feedback() -> None:
    bus, group, pacer = _setup([(0.010, _sync(5)), (0.0101, _fb(1, 5)), (0.0102, _fb(2, 5)),
                                (0.0121, _fb(1, 6)), (0.0140, _fb(2, 6))])
    pacer()
    for n in (1, 2):
        DriveClient(group.view(n), n).recv_feedback(0.0)
    pacer()  # no GroupSync 6: the budget runs from node 1's Feedback 6
    assert bus.now == pytest.approx(0.0121 + T / 2)
    assert pacer.ready(0) and not pacer.ready(1)


def test_a_silent_bus_ends_the_period_after_the_timeout() -> None:
    bus, _group, pacer = _setup([])
    pacer()
    assert bus.now == pytest.approx(0.1)
    assert not pacer.ready(0) and not pacer.ready(1)


def test_frames_of_other_nodes_and_a_foreign_group_frame_are_counted_not_queued() -> None:
    _bus, group, _pacer = _setup([(0.0, _fb(3, 0)), (0.0, encode_group_sync(0, 1, 0)),
                                (0.0, can.Message(arbitration_id=0x000, data=b"\x00\x05",
                                                  is_extended_id=False))])
    while group.pump(0.0):
        pass
    assert group.foreign_frames == 2 and group.syncs == 1
    assert group.feedback_of(1, None) == 0 and group.feedback_of(2, None) == 0
