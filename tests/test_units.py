"""Wire units: counts <-> rad, N·m <-> int16 mN·m, int32 wrap and multi-turn unwrapping."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import ProtocolError
from drivers.units import (
    COUNTS_PER_REV,
    Unwrapper,
    counts_to_rad,
    rad_to_counts,
    torque_mnm_to_nm,
    torque_nm_to_mnm,
    torque_nm_to_mnm_sat,
    wrap_int32,
)


def test_counts_rad() -> None:
    assert COUNTS_PER_REV == 655_360
    assert counts_to_rad(COUNTS_PER_REV) == pytest.approx(2 * math.pi, rel=1e-15)
    assert counts_to_rad(-COUNTS_PER_REV // 4) == pytest.approx(-math.pi / 2, rel=1e-15)
    assert rad_to_counts(math.pi) == COUNTS_PER_REV // 2
    half_count_rad = math.pi / COUNTS_PER_REV  # exactly half a count
    assert rad_to_counts(half_count_rad * 1.0000001) == 1
    assert rad_to_counts(-half_count_rad * 1.0000001) == -1
    rng = random.Random(3)
    for _ in range(1000):
        c = rng.randrange(-(10**10), 10**10)
        assert rad_to_counts(counts_to_rad(c)) == c
    with pytest.raises(ProtocolError):
        rad_to_counts(math.nan)
    with pytest.raises(ValueError):
        rad_to_counts(math.inf)


@pytest.mark.parametrize(
    ("torque_nm", "expected", "saturated"),
    [
        (0.0, 0, False),
        (1.2344, 1234, False),
        (-1.2346, -1235, False),
        (0.0005, 1, False),  # half away from zero
        (-0.0005, -1, False),
        (0.0015, 2, False),
        (-0.0025, -3, False),
        (-0.0004999, 0, False),
        (30.0, 30000, False),
        (32.767, 32767, False),
        (32.7674, 32767, False),
        (32.7675, 32767, True),
        (-32.768, -32768, False),
        (-32.7684, -32768, False),
        (-32.7685, -32768, True),
        (1e9, 32767, True),
        (-math.inf, -32768, True),
    ],
)
def test_torque_rounding_and_saturation(torque_nm: float, expected: int, saturated: bool) -> None:
    assert torque_nm_to_mnm_sat(torque_nm) == (expected, saturated)
    assert torque_nm_to_mnm(torque_nm) == expected


def test_torque_nan_and_back() -> None:
    with pytest.raises(ValueError, match="NaN"):
        torque_nm_to_mnm(math.nan)
    assert torque_mnm_to_nm(-1500) == pytest.approx(-1.5)
    rng = random.Random(5)
    for _ in range(1000):
        mnm = rng.randrange(-32768, 32768)
        assert torque_nm_to_mnm(torque_mnm_to_nm(mnm)) == mnm


def test_wrap_int32() -> None:
    assert wrap_int32(0) == 0
    assert wrap_int32(2**31 - 1) == 2**31 - 1
    assert wrap_int32(2**31) == -(2**31)
    assert wrap_int32(-(2**31) - 1) == 2**31 - 1
    assert wrap_int32(2**32 + 5) == 5
    assert wrap_int32(-(2**32) * 7 - 5) == -5


@settings(max_examples=60, deadline=None)
@given(
    start=st.integers(-(10**4) * COUNTS_PER_REV, 10**4 * COUNTS_PER_REV),
    direction=st.sampled_from([-1, 1]),
    seed=st.integers(0, 2**32),
)
def test_unwrapper_tracks_across_wraps(start: int, direction: int, seed: int) -> None:
    """±10^4 rev (≈6.6e9 counts, three int32 wraps) in either direction, from any start."""
    rng = random.Random(seed)
    target = direction * 10**4 * COUNTS_PER_REV
    # steps up to 2^30 counts per sample (≈1638 rev), mostly forward, with reversals
    steps = max(8, abs(target - start) // 2**29)
    pos = start
    unwrap_known = Unwrapper(start_counts=start)
    unwrap_free = Unwrapper()
    first_wire = wrap_int32(start)
    assert unwrap_known.update(first_wire) == start
    assert unwrap_free.update(first_wire) == first_wire
    for _ in range(steps):
        remaining = target - pos
        step = remaining // 4 + rng.randrange(-(2**27), 2**27)
        step = max(-(2**30), min(2**30, step))
        pos += step
        wire = wrap_int32(pos)
        assert -(2**31) <= wire < 2**31
        assert unwrap_known.update(wire) == pos
        assert unwrap_free.update(wire) == pos - start + first_wire
    pos = target
    assert unwrap_known.update(wrap_int32(pos)) == target
    assert unwrap_known.counts == target


def test_unwrapper_start_and_reset() -> None:
    u = Unwrapper(start_counts=5 * 2**32 + 10)
    assert not u.started
    assert u.update(wrap_int32(5 * 2**32 + 3)) == 5 * 2**32 + 3
    assert u.started
    assert u.update(wrap_int32(5 * 2**32 - 3)) == 5 * 2**32 - 3
    u.reset()
    assert u.counts == 0 and not u.started
    assert u.update(-7) == -7
    u.reset()
    # a sample exactly at the int32 boundary, then one count past it
    assert u.update(2**31 - 1) == 2**31 - 1
    assert u.update(-(2**31)) == 2**31
    assert u.update(-(2**31) + 1) == 2**31 + 1
    assert u.update(2**31 - 2) == 2**31 - 2
