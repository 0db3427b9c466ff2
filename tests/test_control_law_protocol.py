"""Every law satisfies the ControlLaw protocol, which holds what the loop really calls.

The loop, the simulator and the runner (hil/realtime/controller.py, hil/realtime/loop.py,
hil/offline/sim.py,
hil/realtime/runner.py) use ``n``, ``delay_periods``, ``step_list`` (the per-period call),
``record_applied`` and ``telemetry``; ``step`` and ``reset`` complete the protocol. mypy
checks the same statically where :func:`hil.build.law.build_law` returns each law as a
``ControlLaw``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest

from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue
from hil.build.config import load_config
from hil.build.law import build_law

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("*.toml")))
def test_every_configured_law_is_a_control_law_whose_list_step_equals_its_array_step(
    example: str,
) -> None:
    # Two fresh laws from the same config, one driven through step_list, one through step:
    # the same floats every period (== on Python floats), with a clamp reported now and then.
    cfg = load_config(EXAMPLES / example)
    fast, slow = build_law(cfg), build_law(cfg)
    assert isinstance(fast, ControlLaw)
    assert fast.n == cfg.control.n and fast.delay_periods >= 1
    y = 0.0
    for i in range(300):
        ref = 0.2 * math.sin(0.05 * i) + (0.1 if i >= 100 else 0.0)
        u_list = fast.step_list(y, ref)
        u_arr = slow.step(y, ref)
        assert isinstance(u_list, list) and all(type(v) is float for v in u_list)
        assert u_list == u_arr.tolist()
        if i % 41 == 7:
            held = [u_list[-1]] * fast.n
            fast.record_applied(held)
            slow.record_applied(held)
        y = 0.95 * y + 0.05 * ref
    tel = fast.telemetry()
    assert set(tel) == set(slow.telemetry())
    fast.reset()
    slow.reset()
    assert fast.step_list(0.0, 0.1) == slow.step(0.0, 0.1).tolist()


class _ArrayOnly:
    """Has step but no step_list: not a ControlLaw."""

    n = 1
    delay_periods = 1

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        return np.zeros(1)

    def record_applied(self, u_applied: Sequence[float]) -> None:
        return None

    def reset(self) -> None:
        return None

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return {}


class _Subclassed(_ArrayOnly, ControlLaw):
    """The same, subclassing the protocol: it inherits step_list from step."""


def test_a_law_without_step_list_is_not_a_control_law_unless_it_subclasses_the_protocol() -> None:
    assert not isinstance(_ArrayOnly(), ControlLaw)
    law = _Subclassed()
    assert isinstance(law, ControlLaw)
    assert law.step_list(0.0, 1.0) == [0.0]
