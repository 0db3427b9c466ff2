"""Tests for hil.reference.trajectories (precomputed reference trajectories) and
hil.reference.dispatch (by kind)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.errors import ConfigError
from hil.reference import dispatch as reference
from hil.reference import trajectories as ref

T_S = 0.002


def test_step_values_and_boundary() -> None:
    y = ref.step(amplitude=0.5, start_s=0.1, offset=-1.0, period_s=T_S, num_periods=100)
    assert y.shape == (100,) and y.dtype == np.float64
    # 0.1 s is sample 50 despite 50 * 0.002 rounding
    assert np.all(y[:50] == -1.0) and np.all(y[50:] == -0.5)


def test_sine_values() -> None:
    y = ref.sine(amplitude=2.0, freq_hz=5.0, phase_rad=0.3, period_s=T_S, num_periods=1000)
    t = np.arange(1000) * T_S
    np.testing.assert_allclose(y, 2.0 * np.sin(2 * math.pi * 5.0 * t + 0.3), rtol=0, atol=1e-12)
    delayed = ref.sine(amplitude=1.0, freq_hz=5.0, start_s=0.5, period_s=T_S, num_periods=1000)
    assert np.all(delayed[:250] == 0.0)
    assert delayed[250 + 25] == pytest.approx(1.0, abs=1e-12)  # quarter period of 5 Hz


def test_step_sine_is_sum() -> None:
    kw = {"period_s": T_S, "num_periods": 500}
    y = ref.step_sine(step_amplitude=1.0, sine_amplitude=0.2, freq_hz=2.0, start_s=0.1, **kw)
    s1 = ref.step(amplitude=1.0, start_s=0.1, **kw)
    s2 = ref.sine(amplitude=0.2, freq_hz=2.0, start_s=0.1, **kw)
    np.testing.assert_array_equal(y, s1 + s2)


def test_sogo_pulse_train_timing() -> None:
    # Sogo section 5: r = 1 on [4(k-1), 4k-2), 0 on [4k-2, 4k); tau = 0.01 s.
    r = ref.pulse_train(
        amplitude=1.0, pulse_period_s=4.0, duty=0.5, period_s=0.01, num_periods=1200
    )
    assert np.all(r[0:200] == 1.0) and np.all(r[200:400] == 0.0)
    assert np.all(r[400:600] == 1.0) and np.all(r[600:800] == 0.0)


def test_sogo_model_dc_gain_erratum() -> None:
    # Sogo eq. (28) as printed: H_m(1) = 0.99^2 / 0.1^3 = 980.1 (docs/papers.md, errata).
    assert ref.dc_gain(ref.SOGO_HM_NUM, ref.SOGO_HM_DEN) == pytest.approx(980.1, rel=1e-12)
    assert np.roots(ref.SOGO_HM_DEN) == pytest.approx([0.9, 0.9, 0.9], abs=1e-4)


def test_pulse_train_through_model_normalised() -> None:
    # y_m = H_m r / H_m(1): recursion (1 - 0.9 z^-1)^3 y = z^-1 (1 - 0.01 z^-1)^2 r / 980.1
    # holds to 1e-12; each 2 s plateau settles to the pulse amplitude (1e-4).
    n = 1200
    y = ref.pulse_train_through_model(period_s=0.01, num_periods=n, amplitude=2.0)
    r = ref.pulse_train(amplitude=2.0, pulse_period_s=4.0, duty=0.5, period_s=0.01, num_periods=n)
    a, b = ref.SOGO_HM_DEN, ref.SOGO_HM_NUM
    for i in range(n):
        lhs = sum(a[k] * y[i - k] for k in range(4) if i - k >= 0)
        rhs = sum(b[k] * r[i - k] for k in range(4) if i - k >= 0) / 980.1
        assert lhs == pytest.approx(rhs, abs=1e-12)
    assert y[0] == 0.0  # one period of delay
    assert y[199] == pytest.approx(2.0, abs=1e-4)
    assert y[399] == pytest.approx(0.0, abs=1e-4)
    raw = ref.pulse_train_through_model(period_s=0.01, num_periods=n, normalize_dc_gain=False)
    assert raw[199] == pytest.approx(980.1, rel=1e-4)


def test_pulse_train_model_errors() -> None:
    kw = {"period_s": 0.01, "num_periods": 10}
    with pytest.raises(ConfigError, match=r"^model_den: the reference model must be stable"):
        ref.pulse_train_through_model(model_num=[0.0, 1.0], model_den=[1.0, -1.5], **kw)
    with pytest.raises(ConfigError, match=r"^model_den:"):
        ref.pulse_train_through_model(model_num=[0.0, 1.0], model_den=[0.0, 1.0], **kw)
    with pytest.raises(ConfigError, match=r"^model_num: the DC gain is zero"):
        ref.pulse_train_through_model(model_num=[1.0, -1.0], model_den=[1.0, -0.5], **kw)
    with pytest.raises(ConfigError, match=r"^duty:"):
        ref.pulse_train_through_model(duty=1.0, **kw)
    with pytest.raises(ConfigError, match=r"^model_den: has a pole at z = 1"):
        ref.dc_gain([1.0], [1.0, -1.0])


def test_csv_with_header_interpolates(tmp_path: Path) -> None:
    p = tmp_path / "ref.csv"
    p.write_text("value,time_s,comment\n0.0,0.0,a\n1.0,0.01,b\n-1.0,0.02,c\n")
    y = ref.from_csv(p, period_s=0.002, num_periods=15)
    expected = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 0.6, 0.2, -0.2, -0.6, -1.0, -1.0, -1.0, -1.0, -1.0]
    np.testing.assert_allclose(y, expected, atol=1e-12)


def test_csv_without_header(tmp_path: Path) -> None:
    p = tmp_path / "ref.csv"
    p.write_text("0.1,5\n0.2,7\n\n")
    y = ref.from_csv(p, period_s=0.05, num_periods=6, offset=1.0)
    np.testing.assert_allclose(y, [6.0, 6.0, 6.0, 7.0, 8.0, 8.0], atol=1e-12)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "is empty"),
        ("time_s,value\n0,1\n", "at least two data rows"),
        ("time_s,value\n0,1\n0.1,abc\n", "line 3: not a"),
        ("time_s,value\n0,1\n0,2\n", "line 3: times must be strictly increasing"),
        ("time_s,value\n0,1\n0.1,nan\n", "line 3: values must be finite"),
        ("t,value\n0,1\n0.1,2\n", "no column 'time_s'"),
        ("0,1,2\n0.1,2,3\n", "exactly two columns"),
        ("time_s,value\n0,1\n0.1\n", "line 3: not a"),
    ],
)
def test_csv_errors(tmp_path: Path, content: str, match: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(content)
    with pytest.raises(ConfigError, match=match) as info:
        ref.from_csv(p, period_s=0.01, num_periods=5)
    assert str(info.value).startswith("path: ")


def test_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^path: cannot read"):
        ref.from_csv(tmp_path / "nope.csv", period_s=0.01, num_periods=5)


def test_min_jerk_move() -> None:
    # Delta (10 s^3 - 15 s^4 + 6 s^5): y(t_0) = 0, y(t_0 + t_m/2) = Delta/2, y(end) = Delta,
    # monotonic, peak velocity 1.875 Delta / t_m (finite differences, 1e-3 rel).
    y = ref.min_jerk_move(
        amplitude=2.0, move_time_s=0.5, start_s=0.1, period_s=T_S, num_periods=500
    )
    assert np.all(y[:51] == 0.0)
    assert y[50 + 125] == pytest.approx(1.0, abs=1e-12)
    assert np.all(y[300:] == 2.0)
    assert np.all(np.diff(y) >= 0.0)
    v = np.diff(y) / T_S
    assert np.max(v) == pytest.approx(1.875 * 2.0 / 0.5, rel=1e-3)


def test_min_jerk_back_and_forth() -> None:
    y = ref.min_jerk_move(
        amplitude=1.0, move_time_s=0.2, dwell_s=0.1, offset=3.0, period_s=T_S, num_periods=1000
    )
    # cycle 0.6 s: out [0, 0.2), dwell [0.2, 0.3), back [0.3, 0.5), dwell [0.5, 0.6)
    assert y[125] == pytest.approx(4.0) and y[275] == pytest.approx(3.0)
    assert y[300 + 125] == pytest.approx(4.0)
    assert np.max(np.abs(np.diff(y))) < 1.875 / 0.2 * T_S * 1.01  # no jumps at the turns
    # dwell 0: straight back after each move (period 0.4 s)
    z = ref.min_jerk_move(
        amplitude=1.0, move_time_s=0.2, dwell_s=0.0, period_s=T_S, num_periods=400
    )
    np.testing.assert_allclose(z[[50, 100, 150, 200, 300]], [0.5, 1.0, 0.5, 0.0, 1.0], atol=1e-9)


def test_build_reference_dispatch_and_errors(tmp_path: Path) -> None:
    kw = {"period_s": T_S, "num_periods": 50}
    np.testing.assert_array_equal(
        reference.build_reference("step", amplitude=1.0, start_s=0.01, **kw),
        ref.step(amplitude=1.0, start_s=0.01, **kw),
    )
    kinds = {"step", "sine", "step_sine", "pulse_train", "csv", "move"}
    assert set(reference.REFERENCE_KINDS) == kinds
    p = tmp_path / "r.csv"
    p.write_text("0,0\n1,1\n")
    assert reference.build_reference("csv", path=p, **kw)[10] == pytest.approx(10 * T_S)
    with pytest.raises(ConfigError, match=r"^kind:"):
        reference.build_reference("ramp", **kw)
    with pytest.raises(ConfigError, match=r"^frequency_hz: not a parameter"):
        reference.build_reference("sine", amplitude=1.0, frequency_hz=1.0, **kw)
    with pytest.raises(ConfigError, match=r"^freq_hz: required"):
        reference.build_reference("sine", amplitude=1.0, **kw)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"period_s": 0.0}, "^period_s:"),
        ({"period_s": math.inf}, "^period_s:"),
        ({"num_periods": 0}, "^num_periods:"),
        ({"num_periods": True}, "^num_periods:"),
        ({"num_periods": 2.5}, "^num_periods:"),
        ({"amplitude": math.nan}, "^amplitude:"),
        ({"freq_hz": -1.0}, "^freq_hz:"),
        ({"freq_hz": 250.0}, "^freq_hz: must be below the Nyquist"),
        ({"start_s": -0.1}, "^start_s:"),
        ({"phase_rad": "x"}, "^phase_rad:"),
    ],
)
def test_sine_bad_arguments_named(kwargs: dict[str, object], match: str) -> None:
    full: dict[str, object] = {
        "amplitude": 1.0,
        "freq_hz": 1.0,
        "period_s": T_S,
        "num_periods": 10,
        **kwargs,
    }
    with pytest.raises(ConfigError, match=match):
        ref.sine(**full)  # type: ignore[arg-type]
    assert issubclass(ConfigError, ValueError)
