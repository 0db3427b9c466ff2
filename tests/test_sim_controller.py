"""hil.realtime.controller.Controller: reference look-ahead, clamp, mN·m quantisation, metrics."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue
from hil.errors import ConfigError
from hil.realtime.controller import Controller


class _Echo(ControlLaw):
    """A law returning fixed torques; records what it was given."""

    def __init__(self, torques: Sequence[float], delay_periods: int = 2) -> None:
        self.n = len(torques)
        self.delay_periods = delay_periods
        self.torques = np.asarray(torques, dtype=float)
        self.seen: list[tuple[float, float]] = []
        self.applied: list[list[float]] = []

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        self.seen.append((y, y_m_ahead))
        return self.torques.copy()

    def record_applied(self, u_applied: Sequence[float]) -> None:
        self.applied.append([float(v) for v in u_applied])

    def reset(self) -> None:
        return None

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return {}


def test_reference_look_ahead_and_hold() -> None:
    """The law gets y_m(i + d) (d = 2); past the end the last sample is held."""
    law = _Echo([0.0, 0.0])
    ctrl = Controller(law, [0.0, 1.0, 2.0, 3.0])
    for i in range(4):
        ctrl.step(i, 0.0)
    assert [s[1] for s in law.seen] == [2.0, 3.0, 3.0, 3.0]
    ctrl.rebase(10.0)  # bumpless start: the reference now starts at the measured 10
    assert ctrl.y_m(0) == 10.0 and ctrl.y_m(99) == 13.0


def test_clamp_and_quantise_tell_the_law() -> None:
    """Outputs are clamped to ±limit and rounded half away from zero to whole mN·m (as
    drivers.units.torque_nm_to_mnm); the law is told the applied values."""
    law = _Echo([1.23449, -0.0005, 50.0])
    ctrl = Controller(law, [0.0], torque_limit_nm=30.0, quantize_mnm=True)
    u = ctrl.step(0, 0.0)
    assert u.tolist() == pytest.approx([1.234, -0.001, 30.0], abs=1e-15)
    assert ctrl.last_u_list == u.tolist()
    assert law.applied == [u.tolist()]
    assert ctrl.metrics().clamped_periods == 1


def test_untouched_output_is_not_reported() -> None:
    law = _Echo([0.5, 0.25], delay_periods=1)
    ctrl = Controller(law, [0.0], torque_limit_nm=1.0)
    ctrl.step(0, 0.0)
    assert law.applied == []


def test_metrics_window_and_values() -> None:
    """e = y − y_m over [start, end); du over u_1 − u_2; max |u| over the window."""
    law = _Echo([2.0, -1.0], delay_periods=1)
    ref = [0.0, 1.0, 2.0, 3.0, 4.0]
    ctrl = Controller(law, ref, metric_start=1, metric_end=3)
    for i, y in enumerate([5.0, 1.5, 1.0, 9.0, 9.0]):
        ctrl.step(i, y)
    m = ctrl.metrics()
    assert m.periods == 2
    assert m.rms_error == pytest.approx(np.sqrt((0.5**2 + 1.0**2) / 2), rel=1e-15)
    assert m.max_abs_error == 1.0
    assert m.max_abs_u == 2.0
    assert m.du_rms == 3.0


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError):
        Controller(_Echo([0.0]), [])
    with pytest.raises(ConfigError):
        Controller(_Echo([0.0]), [0.0], torque_limit_nm=0.0)
