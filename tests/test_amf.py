"""RLS adaptive model following with relocated zeros (Sogo and Tashita, sections 3-5)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.plant import LtiPlant
from hil.adaptive import ControlLaw
from hil.adaptive.amf import (
    RelocatedZeroAmf,
    sogo_desired_output,
    sogo_plant,
    sogo_reference_model,
)
from hil.adaptive.options import EstimatorOptions
from hil.design.poly import max_zero_radius
from hil.design.relocation import zoh_pulse_tf

PERIODS = 2000  # 20 s at τ = 0.01 s; the time constant changes at t = 10 s (section 5)


Run = tuple[np.ndarray, np.ndarray, list[float]]


def run(law: RelocatedZeroAmf, *, with_filter: bool, change: bool = True) -> Run:
    """Closed loop on the exact ZOH plant (C(s))G(s); T: 0.123 -> 1.23 s at t = 10 s."""
    num, den = sogo_plant(with_filter=with_filter)
    plant = LtiPlant(num, den, period_s=0.01, n=1)
    y_d = sogo_desired_output(PERIODS + 1)
    e = np.zeros(PERIODS)
    u = np.zeros(PERIODS)
    used_radius = []
    for k in range(PERIODS):
        if change and k == 1000:
            plant.set_transfer_function(*sogo_plant(with_filter=with_filter, time_constant_s=1.23))
        y = plant.output()
        e[k] = y - y_d[k]
        uk = law.step(y, float(y_d[k + 1]))
        u[k] = uk[0]
        used_radius.append(max_zero_radius(law.controller_theta[law.nd :]))
        plant.advance(uk.tolist())
    return e, u, used_radius


def du_rms(u: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.diff(u) ** 2)))


def wrong_theta(with_filter: bool) -> list[float]:
    """Initial estimate from the pulse transfer function for T = 0.4 s with β scaled by 1.5."""
    h = zoh_pulse_tf(*sogo_plant(with_filter=with_filter, time_constant_s=0.4), 0.01)
    b = list(np.trim_zeros(h.b, "b"))
    b += [0.0] * (h.a.size - 1 - len(b))
    return [float(x) for x in h.a[1:]] + [1.5 * float(x) for x in b]


def test_reference_model_and_filtered_plant_match_the_paper() -> None:
    # Eq. (28) normalised to DC gain 1 (erratum: 980.1 as printed); eqs. (24), (25): zeros,
    # poles and gain of the filtered motor for T = 0.123 and 1.23 s. Tolerance: the printed
    # 4-5 digits (5e-4 absolute on zeros/poles, 1e-3 relative on the gain).
    b, a = sogo_reference_model()
    assert np.sum(b) / np.sum(a) == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(np.sort(np.roots(a)).real, [0.9, 0.9, 0.9], atol=1e-4)
    y_d = sogo_desired_output(400)
    assert y_d[199] == pytest.approx(1.0, abs=1e-3) and y_d[399] == pytest.approx(0.0, abs=1e-3)
    for t_s, gain, zeros, poles in (
        (0.123, 0.013913, [-0.4505, 0.3681], [1.0, 0.9219, 0.01987]),
        (1.23, 0.0014297, [-0.464, 0.3682], [1.0, 0.9919, 0.01987]),
    ):
        h = zoh_pulse_tf(*sogo_plant(time_constant_s=t_s), 0.01)
        assert h.gain == pytest.approx(gain, rel=1e-3)
        np.testing.assert_allclose(np.sort(h.zeros.real), zeros, atol=5e-4)
        np.testing.assert_allclose(np.sort(h.poles.real)[::-1], poles, atol=5e-4)


@pytest.mark.parametrize("with_filter", [True, False])
def test_exact_model_following_with_true_parameters(with_filter: bool) -> None:
    # Fixed true parameters, no change: B̂ A* y = B̂ A* y_d from rest, so the sampled error is at
    # rounding level (< 1e-9) with or without the filter; without it the cancelled zero near
    # -1 (eq. 2: -0.973) makes the input ring at the Nyquist frequency (Fig. 1): over the last
    # second rms(Δu)/rms(u) > 1.5 (a pure alternation gives 2), with the filter < 0.5.
    law = RelocatedZeroAmf.sogo_design(
        with_filter=with_filter, estimator=EstimatorOptions(adaptive=False)
    )
    assert isinstance(law, ControlLaw)
    e, u, _ = run(law, with_filter=with_filter, change=False)
    assert np.max(np.abs(e)) < 1e-9
    tail = u[-100:]
    ringing = du_rms(tail) / float(np.sqrt(np.mean(tail**2)))
    if with_filter:
        assert max_zero_radius(law.theta[law.nd :]) == pytest.approx(0.4505, abs=5e-4)
        assert ringing < 0.5
    else:
        assert ringing > 1.5


@pytest.mark.parametrize("pole", [0.01, 0.8])
def test_with_filter_bounded_and_tracking_across_the_change(pole: float) -> None:
    # Section 5, Figs. 5-8: π_1 = π_2 = π_3 = pole, wrong initial estimates (T = 0.4 s, β x1.5),
    # T: 0.123 -> 1.23 s at 10 s. Bounds: |u| < 50 throughout; error over 5-10 s < 1e-3; error
    # over 13-20 s < 2e-2 (π = 0.8 recovers more slowly) and < 1e-3 for π = 0.01; the law never
    # cancels a B̂ zero outside the unit circle (guard "hold").
    law = RelocatedZeroAmf.sogo_design(with_filter=True, pole=pole, theta0=wrong_theta(True))
    e, u, radius = run(law, with_filter=True)
    assert np.all(np.isfinite(u)) and np.max(np.abs(u)) < 50.0
    assert np.max(np.abs(e[500:1000])) < 1e-3
    assert np.max(np.abs(e[1300:])) < (1e-3 if pole == 0.01 else 2e-2)
    assert max(radius) < 1.0
    assert law.telemetry()["zero_radius"] < 1.0


@pytest.mark.parametrize("pole", [0.01, 0.8])
def test_without_filter_the_input_vibrates(pole: float) -> None:
    # Fig. 9: the same unguarded adaptive law ("flag": cancels whatever B̂ it estimates) on the
    # motor without the relocation filter. After the change (13-20 s) its input vibrates:
    # du_rms more than 20x that of the filtered loop, and it flags estimates with zeros
    # outside the unit circle.
    law_f = RelocatedZeroAmf.sogo_design(with_filter=True, pole=pole, on_unstable_zero="flag")
    _, u_f, _ = run(law_f, with_filter=True)
    law = RelocatedZeroAmf.sogo_design(with_filter=False, pole=pole, on_unstable_zero="flag")
    _, u, _ = run(law, with_filter=False)
    assert du_rms(u[1300:]) > 20.0 * du_rms(u_f[1300:])
    assert law.unstable_zero_events > 0
