"""The PID baseline with feedforward (hil.adaptive.baselines.PidPositionLaw).

Unit checks of the law against hand computations: reference timing, feedforward, derivative
filter, bad settings.
"""

from __future__ import annotations

import pytest

from hil.adaptive.baselines import PidPositionLaw
from hil.errors import DesignError

T = 0.002


def _law(**kw: object) -> PidPositionLaw:
    args: dict[str, object] = {"period_s": T, "n": 2, "kp": 0.0, "kd": 0.0, "delay_periods": 2}
    args.update(kw)
    return PidPositionLaw(**args)  # type: ignore[arg-type]


def test_reference_timing_current_uses_y_m_of_now() -> None:
    """The loop hands y_m(i + 2); "current" compares y(i) with y_m(i), two calls back, and
    "ahead" with y_m(i + 2): a pure P law on a ramp y_m(k) = k shows which."""
    cur = _law(kp=1.0, reference_timing="current")
    ahead = _law(kp=1.0, reference_timing="ahead")
    for i in range(6):
        u_cur = cur.step(0.0, float(i + 2))[0]
        u_ahead = ahead.step(0.0, float(i + 2))[0]
        assert u_ahead == pytest.approx(i + 2.0, abs=1e-12)
        # the first two calls have no y_m(i) yet: held at the first value handed (bumpless)
        assert u_cur == pytest.approx(max(i, 2.0), abs=1e-12)


def test_feedforward_is_inertia_times_reference_acceleration() -> None:
    """Gains zero: τ = J ÿ_m + b ẏ_m + F sgn_ε(ẏ_m) from the last three y_m(i + d) values
    (second and first backward differences over T), exact on a parabola y_m = t²."""
    j, b, f, eps = 0.05, 0.01, 0.3, 0.01
    law = _law(inertia_ff_kg_m2=j, viscous_ff=b, coulomb_ff_nm=f, friction_velocity=eps)
    for i in range(3, 10):
        ym = [((k + 2) * T) ** 2 for k in range(i + 1)]
        law.reset()
        for v in ym:
            u = law.step(0.0, v)[0]
        vel = (ym[-1] - ym[-2]) / T
        acc = (ym[-1] - 2 * ym[-2] + ym[-3]) / T**2
        assert acc == pytest.approx(2.0, rel=1e-6)
        sgn = min(vel / eps, 1.0)
        assert u == pytest.approx(j * acc + b * vel + f * sgn, rel=1e-9)


def test_derivative_filter_is_first_order() -> None:
    """A unit position step of y with kd = 1, T_f = 4T: the derivative term decays as
    α^k (α = T_f/(T_f + T)) from (1 − α)/T, the backward-Euler low-pass of the difference."""
    tf = 4 * T
    law = _law(kd=1.0, derivative_filter_s=tf, velocity_feedforward=False)
    law.step(0.0, 0.0)
    alpha = tf / (tf + T)
    outs = [law.step(1.0, 0.0)[0]] + [law.step(1.0, 0.0)[0] for _ in range(5)]
    for k, u in enumerate(outs):
        assert u == pytest.approx(-(1 - alpha) / T * alpha**k, rel=1e-12)


def test_pid_rejects_bad_settings() -> None:
    with pytest.raises(DesignError, match="reference_timing"):
        _law(reference_timing="later")
    with pytest.raises(DesignError, match="finite"):
        _law(inertia_ff_kg_m2=-1.0)
