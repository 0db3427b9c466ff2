"""Sogo section 5 through hil.offline.sim: with the relocation filter the adaptive model-following
loop stays bounded and tracks across the time-constant change; without it the input rings."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.build.config import load_config
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_sogo_with_filter_bounded_and_tracking_across_change() -> None:
    """Sogo section 5 (examples/sogo_with_filter.toml), 16 s, T: 0.123 -> 1.23 s at 10 s.
    Before the change the error is at rounding level (exact nominal θ(0), < 1e-9 rad); after
    it the loop stays bounded (|u| < 30) and keeps tracking: |e| < 1e-3 rad from 10.5 s on
    (measured 1.8e-4; Fig. 5 shows the deviation staying attenuated)."""
    res = simulate(load_config(EXAMPLES / "sogo_with_filter.toml"), duration_s=16.0)
    assert not res.diverged
    before = (res.t >= 2.0) & (res.t < 10.0)
    after = res.t >= 10.5
    assert np.max(np.abs(res.error[before])) < 1e-9
    assert np.max(np.abs(res.error[after])) < 1e-3
    assert np.max(np.abs(res.u)) < 30.0
    # The estimates moved to the changed plant: the time constant enters α̂ (eq. 25's pole
    # 0.9919 instead of 0.9219), so α̂ differs from its initial value.
    assert np.max(np.abs(res.theta[-1, :3] - res.theta[0, :3])) > 1e-3


def test_sogo_without_filter_vibrates_after_change() -> None:
    """Without the relocation filter the cancelled zero (≈ −0.97, Sogo eq. 2) makes the input
    ring after the change: peak |u| after 10 s is > 10x the filtered loop's (measured 181 vs
    13.7), and it alternates sign period to period (Nyquist-frequency vibration, Fig. 9/10)."""
    without = simulate(load_config(EXAMPLES / "sogo_without_filter.toml"), duration_s=12.0)
    with_f = simulate(load_config(EXAMPLES / "sogo_with_filter.toml"), duration_s=12.0)
    late = without.t >= 10.0
    peak_without = np.max(np.abs(without.u[late]))
    peak_with = np.max(np.abs(with_f.u[with_f.t >= 10.0]))
    assert peak_without > 10.0 * peak_with
    u = without.u[late, 0]
    k = int(np.argmax(np.abs(u)))
    assert np.sign(u[k]) == -np.sign(u[k + 1]) == np.sign(u[k + 2])
