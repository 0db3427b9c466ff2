"""Real-time helpers: deadline waits with an injected clock, stop flag, gc freeze, percentiles."""

from __future__ import annotations

import gc
import os
import signal

import numpy as np
import pytest

from hil.realtime import scheduling as rt


class FakeClock:
    """A clock that advances only when slept on or read (each read costs 1 µs of spinning)."""

    def __init__(self) -> None:
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def test_wait_until_sleeps_then_spins_to_the_deadline() -> None:
    clock = FakeClock()
    late = rt.wait_until(0.010, spin_s=0.001, clock=clock, sleep=clock.sleep)
    # One sleep to 1 ms before the deadline, then spinning in 1 µs steps.
    assert len(clock.sleeps) == 1
    assert clock.sleeps[0] == pytest.approx(0.009, abs=2e-6)
    assert 0.0 <= late <= 2e-6


def test_wait_until_past_deadline_returns_lateness_without_sleeping() -> None:
    clock = FakeClock()
    clock.now = 0.5
    late = rt.wait_until(0.2, clock=clock, sleep=clock.sleep)
    assert clock.sleeps == []
    assert late == pytest.approx(0.3, abs=1e-5)


def test_stop_flag_catches_sigterm_and_restores_handlers() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with rt.StopFlag() as flag:
        assert not flag.is_set
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag.is_set
        assert flag.signal_number == signal.SIGTERM
        flag.request(signal.SIGINT)  # the first request wins
        assert flag.signal_number == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before


def test_gc_frozen_restores_state_on_exception() -> None:
    assert gc.isenabled()
    with pytest.raises(RuntimeError), rt.gc_frozen():
        assert not gc.isenabled()
        raise RuntimeError("boom")
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_percentiles_ignore_nan_and_convert_to_microseconds() -> None:
    samples = np.array([1e-6, 2e-6, 3e-6, np.nan])
    stats = rt.percentiles_us(samples)
    assert stats["median_us"] == pytest.approx(2.0)
    assert stats["max_us"] == pytest.approx(3.0)
    assert np.isnan(rt.percentiles_us(np.array([np.nan]))["median_us"])


def test_pin_to_unavailable_cpu_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="not available"):
        rt.pin_to_cpu(10_000)


def test_realtime_thread_restores_the_policy_and_zero_changes_nothing() -> None:
    import os

    from hil.realtime.scheduling import realtime_priority_active, realtime_thread

    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    with realtime_thread(0) as granted:
        assert granted is False
        assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    with realtime_thread(10) as granted:
        # granted only where the system permits SCHED_FIFO; then this thread really runs under it
        assert realtime_priority_active() is granted or before[0] != os.SCHED_OTHER
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before


def test_realtime_thread_never_lowers_a_priority_the_thread_already_has() -> None:
    """``chrt -f 50 hil run``: the run asks for 10 and must keep 50 (and report 50)."""
    from hil.realtime.scheduling import current_realtime_priority, realtime_thread

    with realtime_thread(20) as outer:
        if not outer:
            pytest.skip("SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)")
        assert current_realtime_priority() == 20
        with realtime_thread(10) as inner:
            assert inner and current_realtime_priority() == 20
        assert current_realtime_priority() == 20
    assert current_realtime_priority() == 0
