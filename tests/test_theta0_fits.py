"""The initial estimates by name give what their names say (Mizuno eqs. 16-19, plant (49)).

``theta0 = "ls_fit"`` is the plain least-squares fit of the B_jN, which leaves each channel's
DC gain 8-10 % low at T = 0.03 s; ``"dc_matched"`` is the same fit constrained so that each
B_jN·B_jL channel's DC gain equals the plant's B_j(1)/A(1). The fixed-parameter error of the
section-6 runs comes from that DC gain: with the DC-matched fit n = 3 tracks better than
n = 2, as Mizuno's Fig. 2 says.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hil.build.config import load_config
from hil.build.law import fit_b_n, nominal_model
from hil.config.run import RunConfig
from hil.design.limiting_zeros import limiting_zero_polys
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
R = 3  # plant (49): (s + 5)/((s+1)(s+2)(s+3)(s+4))


def _cfg(n: int, **estimator: object) -> RunConfig:
    cfg = load_config(EXAMPLES / f"mizuno_sec6_n{n}.toml")
    return dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, **estimator))


def _channel_dc_ratios(n: int, dc_matched: bool) -> list[float]:
    """B_jN(1)·B_jL(1) / B_j(1) per channel j (the fitted over the plant's DC gain)."""
    cfg = _cfg(n)
    model = nominal_model(cfg)
    b_n = fit_b_n(model, R, dc_matched=dc_matched)
    b_l = limiting_zero_polys(R, n, cfg.control.period_s)
    return [
        float(np.sum(bn) * np.sum(bl) / np.sum(bj))
        for bn, bl, bj in zip(b_n, b_l, model.b, strict=True)
    ]


@pytest.mark.parametrize("n", [2, 3])
def test_dc_matched_fit_matches_each_channel_dc_gain(n: int) -> None:
    ratios = _channel_dc_ratios(n, dc_matched=True)
    assert ratios == pytest.approx([1.0] * n, rel=1e-10)


@pytest.mark.parametrize("n", [2, 3])
def test_ls_fit_is_the_least_squares_fit_and_leaves_the_dc_gain_8_to_10_percent_low(
    n: int,
) -> None:
    """Measured DC ratios: n = 2 [0.907, 0.911], n = 3 [0.898, 0.920, 0.902]."""
    ratios = _channel_dc_ratios(n, dc_matched=False)
    assert all(0.89 < r < 0.93 for r in ratios), ratios
    # Least squares: the residual B_j - B_jN B_jL is orthogonal to every column of the fit.
    cfg = _cfg(n)
    model = nominal_model(cfg)
    b_l = limiting_zero_polys(R, n, cfg.control.period_s)
    for bn, bl, bj in zip(fit_b_n(model, R, dc_matched=False), b_l, model.b, strict=True):
        m = len(bn) - 1
        rows = max(len(bj), m + R)
        cols = np.zeros((rows, m + 1))
        for k in range(m + 1):
            cols[k : k + R, k] = bl
        res = np.zeros(rows)
        res[: len(bj)] = bj
        res -= cols @ np.asarray(bn)
        assert np.max(np.abs(cols.T @ res)) < 1e-9 * np.max(np.abs(cols.T @ cols @ bn))


def test_fixed_parameter_error_comes_from_the_ls_fit_dc_gain() -> None:
    """Section 6 with adaptation off (60 s, window [10, 60) s). LS fit: both n about 3.2e-3
    (measured 3.20e-3 and 3.27e-3); DC-matched fit: three orders of magnitude smaller and n = 3
    wins (measured 3.67e-6 vs 3.23e-6)."""
    rms = {
        (fit, n): simulate(_cfg(n, adaptive=False, theta0=fit)).rms_error
        for fit in ("ls_fit", "dc_matched")
        for n in (2, 3)
    }
    for n in (2, 3):
        assert 2.5e-3 < rms["ls_fit", n] < 4e-3
        assert rms["dc_matched", n] < 1e-5
    assert rms["dc_matched", 3] < rms["dc_matched", 2]
