"""Zero-relocation post-filter (Sogo and Tashita): eqs. (2), (16)-(25) to the printed digits."""

from __future__ import annotations

import numpy as np
import pytest

from hil.design.ndelay import ndelay_model
from hil.design.relocation import (
    filter_tf,
    filtered_pulse_tf,
    numerator_series_31,
    relocation_filter,
    relocation_filter_for_plant,
    sample_zero_series,
    zoh_pulse_tf,
)
from hil.errors import DesignError

# DC motor, Sogo eq. (1): G(s) = 65.3 / (s (0.123 s + 1)), tau = 0.01
NUM = [65.3]
DEN = [0.123, 1.0, 0.0]
TAU = 0.01


def agrees(value: float, printed: str) -> bool:
    """``value`` rounds to ``printed`` (half a unit of its last printed digit)."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return abs(value - float(printed)) <= 0.5 * 10.0**-decimals * (1 + 1e-9)


def _real_sorted(zs: np.ndarray) -> list[float]:
    assert np.all(np.abs(np.imag(zs)) < 1e-12)
    return sorted(float(z) for z in np.real(zs))


def test_eq2_unfiltered_pulse_transfer_function() -> None:
    # eq. (2): 0.0258 (z + 0.973) / ((z - 1)(z - 0.921)); erratum: 0.921 is truncated 0.9219
    h = zoh_pulse_tf(NUM, DEN, TAU)
    assert agrees(h.gain, "0.0258")
    (zero,) = _real_sorted(h.zeros)
    assert agrees(zero, "-0.973")
    p_slow, p_one = _real_sorted(h.poles)
    assert agrees(p_one, "1.0000")
    assert agrees(p_slow, "0.9219")
    assert not agrees(p_slow, "0.921")  # as printed it is not rounded ...
    assert np.floor(p_slow * 1000) / 1000 == 0.921  # ... but truncated
    assert p_slow == pytest.approx(np.exp(-TAU / 0.123), rel=1e-12)


def test_eq23_filter() -> None:
    # eq. (23): C(s) = (s + 100)/(s + 391.9); 391.9 is 391.8699 rounded (erratum)
    q, p = relocation_filter_for_plant(NUM, DEN, TAU)
    assert q == pytest.approx(-100.0, rel=1e-15)
    assert agrees(-p, "391.9") and agrees(-p, "391.8699")
    assert p == pytest.approx(-400.0 + 1.0 / 0.123, rel=1e-14)
    assert relocation_filter(0.0, -1.0 / 0.123, TAU) == pytest.approx((q, p), rel=1e-15)
    fn, fd = filter_tf(q, p)
    np.testing.assert_allclose(fn, [1.0, 100.0])
    np.testing.assert_allclose(fd, [1.0, -p])


def test_eq24_filtered_pulse_transfer_function() -> None:
    # eq. (24): 0.013913 (z + 0.4505)(z - 0.3681) / ((z - 1)(z - 0.9219)(z - 0.01987))
    q, p = relocation_filter_for_plant(NUM, DEN, TAU)
    h = filtered_pulse_tf(NUM, DEN, TAU, q, p)
    assert agrees(h.gain, "0.013913")
    z_neg, z_pos = _real_sorted(h.zeros)
    assert agrees(z_neg, "-0.4505") and agrees(z_pos, "0.3681")
    p_fast, p_slow, p_one = _real_sorted(h.poles)
    assert agrees(p_fast, "0.01987") and agrees(p_slow, "0.9219") and agrees(p_one, "1.0")
    # erratum: computed with the unrounded p; with p = -391.9 the fast pole misses the print
    h_rounded = filtered_pulse_tf(NUM, DEN, TAU, q, -391.9)
    assert not agrees(_real_sorted(h_rounded.poles)[0], "0.01987")


def test_eq25_filter_robust_to_time_constant() -> None:
    # eq. (25): time constant 1.23, same filter:
    # 0.0014297 (z + 0.464)(z - 0.3682) / ((z - 1)(z - 0.9919)(z - 0.01987))
    q, p = relocation_filter_for_plant(NUM, DEN, TAU)
    h = filtered_pulse_tf(NUM, [1.23, 1.0, 0.0], TAU, q, p)
    assert agrees(h.gain, "0.0014297")
    z_neg, z_pos = _real_sorted(h.zeros)
    assert agrees(z_neg, "-0.464") and agrees(z_pos, "0.3682")
    p_fast, p_slow, _ = _real_sorted(h.poles)
    assert agrees(p_fast, "0.01987") and agrees(p_slow, "0.9919")
    h_rounded = filtered_pulse_tf(NUM, [1.23, 1.0, 0.0], TAU, q, -391.9)
    assert not agrees(h_rounded.gain, "0.0014297")  # (25) also used the unrounded p
    # the zeros stay inside the unit circle: cancellable by stable poles
    assert np.all(np.abs(h.zeros) < 1)


def test_eq22_minimizes_the_truncated_series() -> None:
    # with q = -1/tau, p = -4/tau - (p1 + p2): a_1 - b1/b0 = 3/tau, b1/b0 = 1/tau -> -1/2, +1/2
    p1, p2 = 0.0, -1.0 / 0.123
    q, p = relocation_filter(p1, p2, TAU)
    a1, ratio = -(p1 + p2 + p), -q
    g1, g2 = sample_zero_series(a1, ratio, TAU)
    assert g1 == pytest.approx(-0.5, abs=1e-12) and g2 == pytest.approx(0.5, abs=1e-12)
    for dq, dp in [(5.0, 0.0), (-5.0, 0.0), (0.0, 5.0), (0.0, -5.0)]:
        h1, h2 = sample_zero_series(-(p1 + p2 + p + dp), -(q + dq), TAU)
        assert abs(h1) >= abs(g1) - 1e-12 and abs(h2) >= abs(g2) - 1e-12


def test_sample_zero_series_converges_at_third_order() -> None:
    # eqs. (19)-(20) against the exact zeros of G(s) = (s + 5)/((s + 1)(s + 2)(s + 3)):
    # the truncation error of a 2nd-order series shrinks like tau^3.
    num, den = [1.0, 5.0], np.poly([-1.0, -2.0, -3.0])
    errors = []
    taus = [0.02, 0.01, 0.005]
    for tau in taus:
        exact = _real_sorted(zoh_pulse_tf(num, den, tau).zeros)
        g1, g2 = sample_zero_series(float(den[1]), 5.0, tau)
        errors.append(max(abs(exact[0] - g1), abs(exact[1] - g2)))
    slopes = np.diff(np.log(errors)) / np.diff(np.log(taus))
    assert np.all(np.abs(slopes - 3.0) < 0.2)


def test_numerator_series_with_erratum() -> None:
    # eqs. (16)-(18) to tau^4; (16) with the erratum's +a_1^2 b_0: error O(tau^5).
    a1, a2, a3, b0, b1 = 2.0, 3.0, 1.5, 1.3, 0.7
    for tau in (1e-2, 1e-3):
        exact = ndelay_model([b0, b1], [1.0, a1, a2, a3], tau, 1).b[0]
        series = np.array(numerator_series_31(a1, a2, b0, b1, tau))
        assert np.max(np.abs(exact - series)) < 1.0 * tau**5
    # as printed, (16) misses a_1^2 b_0 tau^4 / 4!: an error of order tau^4
    tau = 1e-3
    exact = ndelay_model([b0, b1], [1.0, a1, a2, a3], tau, 1).b[0]
    printed_beta1 = (
        b0 * tau**2 / 2 + (-a1 * b0 + b1) * tau**3 / 6 - (a2 * b0 + a1 * b1) * tau**4 / 24
    )
    assert abs(exact[0] - printed_beta1) == pytest.approx(a1**2 * b0 * tau**4 / 24, rel=1e-2)


def test_bad_inputs() -> None:
    with pytest.raises(DesignError, match="second-order"):
        relocation_filter_for_plant([1.0, 1.0], [1.0, 2.0, 3.0], TAU)
    with pytest.raises(DesignError, match="second-order"):
        relocation_filter_for_plant([1.0], [1.0, 2.0, 3.0, 4.0], TAU)
    with pytest.raises(DesignError, match="period"):
        relocation_filter(0.0, -1.0, 0.0)
    with pytest.raises(DesignError):
        relocation_filter(1j, 2j, TAU)
    with pytest.raises(DesignError, match="strictly proper"):
        zoh_pulse_tf([1.0, 0.0, 0.0], [1.0, 1.0], TAU)
