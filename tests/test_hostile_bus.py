"""A hostile or noisy third party on the drive's bus, in lockstep (deterministic).

Issue 9, item 2: a client on the bus re-sent every Feedback it saw, and also the one from 5
periods earlier; the host resynchronised onto the old measurements (max error 1,090 counts
with the duplicates alone, 13,724 with the old copies, against 106 in a clean run) and the run
still ended "completed". Here the copies come from :class:`ReplayingHostBus`, which hands the
host every Feedback of its node followed by the copies a replaying client would have put on
the bus right behind it.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools

import can
import numpy as np
import pytest

from drivers.protocol import Function
from firmware_sim.emulator import Emulator, LockstepHostBus
from hil.config.run import RunConfig
from hil.realtime.demo import demo_config
from hil.realtime.loop import StopReason
from hil.realtime.runner import RunOutcome, build_firmware, execute

_channels = itertools.count()
FEEDBACK_ID = (Function.FEEDBACK << 4) | 1


class ReplayingHostBus(LockstepHostBus):
    """The host's lockstep bus with a replaying client on the wire (module docstring).

    Parameters
    ----------
    duplicate : bool
        Re-send each Feedback unchanged right after it.
    replay_age : int or None
        Also re-send the Feedback from this many periods earlier.
    """

    def __init__(self, bus: can.BusABC, emulator: Emulator, *, duplicate: bool,
                 replay_age: int | None) -> None:
        super().__init__(bus, emulator)
        self._duplicate = duplicate
        self._age = replay_age
        self._seen: collections.deque[can.Message] = collections.deque(maxlen=64)
        self._copies: collections.deque[can.Message] = collections.deque()
        self.injected = 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._copies:
            self.injected += 1
            return self._copies.popleft(), False
        frame, filtered = super()._recv_internal(timeout)
        if frame is not None and frame.arbitration_id == FEEDBACK_ID:
            self._seen.append(frame)
            if self._duplicate:
                self._copies.append(_copy(frame))
            if self._age is not None and len(self._seen) > self._age:
                self._copies.append(_copy(self._seen[-1 - self._age]))
        return frame, filtered


def _copy(frame: can.Message) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False,
                       data=bytes(frame.data), is_rx=True)


def _cfg() -> RunConfig:
    cfg = demo_config().with_duration(2.0)
    return dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=10))


def _run(cfg: RunConfig, **hostile: object) -> RunOutcome:
    firmware = build_firmware(cfg)
    channel = f"test-hostile-{next(_channels)}"
    emu = Emulator.on_virtual(channel, firmware)
    inner = can.Bus(interface="virtual", channel=channel)
    host = (ReplayingHostBus(inner, emu, **hostile) if hostile  # type: ignore[arg-type]
            else LockstepHostBus(inner, emu))
    try:
        return execute(cfg, host)
    finally:
        host.shutdown()
        emu.close()


@pytest.fixture(scope="module")
def clean() -> RunOutcome:
    return _run(_cfg())


def test_duplicated_feedback_is_rejected_counted_and_changes_nothing(clean: RunOutcome) -> None:
    out = _run(_cfg(), duplicate=True, replay_age=None)
    res, ref = out.result, clean.result
    assert res.stop_reason is StopReason.COMPLETED, res.message
    assert res.periods == ref.periods == 1000
    # not one rejected frame reached the law: the run is the clean run, bit for bit
    np.testing.assert_array_equal(res.position_rad, ref.position_rad)
    np.testing.assert_array_equal(res.torque_nm, ref.torque_nm)
    assert res.summary()["max_abs_error_counts"] == ref.summary()["max_abs_error_counts"]
    bus = out.client_counters
    assert bus["rejected_duplicate"] >= res.periods - 1  # counted and reported
    assert bus["rejected_older"] == bus["rejected_jump"] == bus["feedback_resyncs"] == 0


def test_replayed_old_feedback_never_moves_the_host_and_stops_the_run(clean: RunOutcome) -> None:
    """Each Feedback followed by a duplicate and the copy from 5 periods earlier: more stale
    frames than new ones, sustained. None is applied (the periods run are the clean run's),
    and the run stops with torque off as an error instead of completing silently."""
    out = _run(_cfg(), duplicate=True, replay_age=5)
    res, ref = out.result, clean.result
    assert res.stop_reason is StopReason.ERROR
    assert "another sender" in res.message and "0x031" in res.message
    assert 50 <= res.periods <= 150
    k = res.periods
    np.testing.assert_array_equal(res.position_rad[:k], ref.position_rad[:k])
    np.testing.assert_array_equal(res.torque_nm[:k], ref.torque_nm[:k])
    assert res.events[-1] == "torque off (acknowledged)"
    bus = out.client_counters
    assert bus["rejected_older"] >= k - 10 and bus["feedback_resyncs"] == 0
