"""The fast paths give exactly the floats of the reference code (no behaviour change).

* the generated straight-line NDelayMracs step (:mod:`hil.adaptive.mracs_codegen`,
  ``NDelayMracs(generated=True)``) against the generic code (``generated=False``, the
  reference implementation of eqs. 37-44, 33, 42);
* the generated RLS update (:mod:`hil.adaptive.rls_codegen`, ``Rls(unroll=True)``) against
  the generic list code (eqs. 38-41);
* :func:`hil.offline.sim.simulate` with its direct θ record and :meth:`Controller.step_list` against
  the same run through the ControlLaw protocol only (``step`` -> ndarray, ``telemetry()``).

Tolerance: none. Every comparison is ``==`` on Python floats or ``np.array_equal``, because
both paths perform the same IEEE operations in the same order.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware_sim.motor import DMB1045
from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue
from hil.adaptive.mracs import NDelayMracs
from hil.adaptive.options import EstimatorOptions
from hil.adaptive.rls import Rls
from hil.build.presets import DD_MOTOR_ESTIMATOR, dd_motor, from_transfer_function, mizuno_section6
from hil.config.run import load_config
from hil.offline.sim import simulate

ROOT = Path(__file__).resolve().parent.parent

def _est(**options: Any) -> EstimatorOptions:
    return dataclasses.replace(DD_MOTOR_ESTIMATOR, **options)


_CASES: dict[str, dict[str, Any]] = {
    "dd_d1": {"estimator": _est(dead_zone=0.0)},
    "dd_d2": {"estimator": _est(dead_zone=0.0), "delay_periods": 2},
    "dd_dead_zone": {"estimator": _est(dead_zone=2e-5)},
    "dd_no_omega": {"estimator": _est(dead_zone=0.0), "omega": None},
    "dd_shared": {"estimator": _est(dead_zone=0.0), "shared_b_n": True, "delay_periods": 2},
    "dd_n3_d2": {"estimator": _est(dead_zone=0.0), "n": 3, "delay_periods": 2},
    "dd_two_zero_omega": {"estimator": _est(dead_zone=0.0), "omega": (1.0, -1.5, 0.5)},
    "dd_forgetting_band": {
        "estimator": _est(dead_zone=0.0, lambda1=0.9, trace_max=0.5),
        "delay_periods": 2,
    },
    "dd_saturating": {"estimator": _est(dead_zone=0.0), "torque_limit_nm": 0.05},
}


def _state(law: NDelayMracs) -> dict[str, Any]:
    rls = law.rls
    assert rls is not None
    return {
        "theta": law.theta,
        "p": rls.p,
        "trace_p": rls.trace_p,
        "epsilon": rls.epsilon,
        "counters": (
            rls.updates,
            rls.dead_zone_hits,
            rls.band_events,
            rls.projection_events,
            rls.nonfinite_events,
            rls.frozen,
        ),
        "controller_theta": law.controller_theta,
        "compensators": law.compensators,
        "diophantine": law.diophantine,
        "signals": (
            law.v,
            law.u,
            law.mr_error,
            law.prediction_error,
            law.saturated,
            law.unstable_zero,
            law.unstable_zero_events,
            law.periods,
        ),
        "histories": (law._y, law._ym, law._v, law._u, law._w),
    }


def _drive(law: NDelayMracs, steps: int, seed: int) -> list[list[float]]:
    """A closed loop on a double integrator (the DD motor's rigid body, d - 1 periods of
    transport delay) with noise, missed setpoints now and then (the law is told the held
    value), and one NaN measurement near the end."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 3) * 0.002
    ref = 0.3 * np.sin(2 * math.pi * 1.3 * t) + 0.1 * np.sign(np.sin(2 * math.pi * 0.7 * t))
    ym = ref.tolist()
    noise = (2e-5 * rng.standard_normal(steps + 3)).tolist()
    pos, vel = 0.0, 0.0
    inv_j = 1.0 / (1.5 * DMB1045.inertia_kgm2)
    sub = 0.002 / law.n
    outs = []
    d = law.delay_periods
    queue = [[0.0] * law.n for _ in range(d - 1)]
    for i in range(steps):
        y = pos + noise[i]
        if i == steps - 50:
            y = math.nan
        u = law.step_list(y, ym[i + d])
        outs.append(list(u))
        applied = list(u)
        if i % 37 == 11:
            applied = [applied[-1]] * law.n  # a missed setpoint: the drive holds the last value
            law.record_applied(applied)
        queue.append(applied)
        for uj in queue.pop(0):
            acc = uj * inv_j - 2.0 * vel
            pos += vel * sub + 0.5 * acc * sub * sub
            vel += acc * sub
    return outs


@pytest.mark.parametrize("case", sorted(_CASES))
def test_generated_step_equals_generic_step(case: str) -> None:
    kw = _CASES[case]
    fast = dd_motor(inertia_kg_m2=2 * DMB1045.inertia_kgm2, **kw)
    ref = dd_motor(inertia_kg_m2=2 * DMB1045.inertia_kgm2, generated=False, **kw)
    assert fast.generated and not ref.generated  # the fast path really is under test
    steps = 1500
    out_fast = _drive(fast, steps, seed=3)
    out_ref = _drive(ref, steps, seed=3)
    assert out_fast == out_ref
    assert _state(fast) == _state(ref)
    assert fast.rls is not None and fast.rls.updates > steps // 2  # it really adapted
    # after reset both start again identically
    fast.reset()
    ref.reset()
    assert _drive(fast, 200, seed=4) == _drive(ref, 200, seed=4)
    assert _state(fast) == _state(ref)


def test_generated_step_holds_the_last_safe_design_like_the_reference() -> None:
    # An estimate with b_20 = 0 cannot be cancelled by (42): the zero guard fails and, with
    # on_unstable_zero = "hold", both paths keep controlling with the last safe design.
    kw: dict[str, Any] = {
        "n": 2,
        "delay_periods": 1,
        "nd": 2,
        "b_l": [[1.0, 3.0], [3.0, 1.0]],
        "a_star": [1.0, -1.4, 0.49],
        "theta0": [-2.0, 1.0, 1.0, 0.5],
        "estimator": EstimatorOptions(p0=0.1),
    }
    fast = NDelayMracs(**kw)
    ref = NDelayMracs(generated=False, **kw)
    assert fast.generated and not ref.generated
    for law in (fast, ref):
        law.step_list(0.0, 0.1)
        law.record_applied([0.0, 0.0])
        law.rls.theta = [-2.0, 1.0, 0.0, 0.5]  # type: ignore[union-attr]
    for i in range(20):
        assert fast.step_list(0.01 * i, 0.1) == ref.step_list(0.01 * i, 0.1)
    assert _state(fast) == _state(ref)
    assert fast.unstable_zero_events > 0


def test_fused_rls_update_equals_generic_code_exactly() -> None:
    # eqs. (38)-(41) with dead zone, forgetting, covariance band and projection
    rng = np.random.default_rng(5)
    for size in (1, 4, 7):
        lo = [-math.inf] * size
        lo[-1] = 0.05
        kw: dict[str, Any] = {
            "lambda1": 0.95,
            "trace_min": 0.5 * size,
            "trace_max": 10.0 * size,
            "theta_min": lo,
            "dead_zone": 0.02,
        }
        fast = Rls([0.1] * size, 2.0, **kw)
        slow = Rls([0.1] * size, 2.0, unroll=False, **kw)
        assert fast.generated and not slow.generated
        theta_true = rng.normal(size=size)
        theta_true[-1] = -0.5  # outside the projection bound: projection events
        for _ in range(400):
            xi = [float(x) for x in rng.normal(size=size)]
            y = float(np.dot(theta_true, xi)) + 0.05 * float(rng.normal())
            assert fast.update(y, xi) == slow.update(y, xi)
            assert fast.theta == slow.theta and fast.p == slow.p
            assert fast.trace_p == slow.trace_p
        for attr in ("updates", "dead_zone_hits", "band_events", "projection_events"):
            assert getattr(fast, attr) == getattr(slow, attr), attr
        assert fast.projection_events > 0 and fast.dead_zone_hits > 0 and fast.band_events > 0
        eps_fast = fast.update(math.nan, [0.0] * size)
        eps_slow = slow.update(math.nan, [0.0] * size)
        assert math.isnan(eps_fast) and math.isnan(eps_slow)
        assert fast.frozen and slow.frozen and fast.theta == slow.theta


class _ProtocolOnly(ControlLaw):
    """Hides everything but the ControlLaw protocol (ndarray steps, telemetry()).

    Its ``step_list`` is the protocol's default: :meth:`step` converted to a list."""

    def __init__(self, law: ControlLaw) -> None:
        self._law = law
        self.n = law.n
        self.delay_periods = law.delay_periods

    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        return self._law.step(y, y_m_ahead)

    def record_applied(self, u_applied: Sequence[float]) -> None:
        self._law.record_applied(u_applied)

    def reset(self) -> None:
        self._law.reset()

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        return self._law.telemetry()


@pytest.mark.parametrize("example", ["dd_motor_mracs.toml", "dd_motor_wire.toml"])
def test_simulator_fast_paths_equal_the_protocol_path(example: str) -> None:
    from hil.build.law import build_law

    cfg = load_config(ROOT / "examples" / example)
    cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, dead_zone=0.0))
    law = build_law(cfg)
    assert isinstance(law, NDelayMracs) and law.generated  # the generated step runs
    fast = simulate(cfg, duration_s=1.5, law=law)
    slow = simulate(cfg, duration_s=1.5, law=_ProtocolOnly(build_law(cfg)))
    for name in ("y", "u", "theta", "trace_p", "error"):
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
    assert fast.theta.shape == (fast.periods, 4)
    assert fast.summary()["rms_error"] == slow.summary()["rms_error"]
    assert fast.theta_final == slow.theta_final
    assert fast.theta_final == fast.theta[-1].tolist()


def _amf_nb1(generated: bool) -> NDelayMracs:
    from hil.adaptive.amf import RelocatedZeroAmf

    return RelocatedZeroAmf(
        na=2,
        nb=1,
        feedback_poles=[0.5, 0.5],
        theta0=[-1.5, 0.6, 0.4],
        estimator=EstimatorOptions(p0=10.0, lambda1=0.98),
        generated=generated,
    )


def _r1_n1(generated: bool) -> NDelayMracs:
    return from_transfer_function(
        [1.0],
        [1.0, 0.0],
        period_s=0.01,
        n=1,
        a_star=[1.0, -0.6],
        theta0=[-1.0, 0.005],
        estimator=EstimatorOptions(p0=1.0),
        generated=generated,
    )


def _r1_n2_d3(generated: bool) -> NDelayMracs:
    return from_transfer_function(
        [1.0],
        [1.0, 0.5],
        period_s=0.01,
        n=2,
        a_star=[1.0, -0.6],
        estimator=EstimatorOptions(p0=1.0),
        delay_periods=3,
        generated=generated,
    )


@pytest.mark.parametrize("make", [_amf_nb1, _r1_n1, _r1_n2_d3])
def test_generated_step_equals_generic_step_for_other_structures(
    make: Callable[[bool], NDelayMracs],
) -> None:
    # r = 1, n = 1, d = 3, unnormalized regressor, Sogo's law with one β (m = 0)
    fast, ref = make(True), make(False)
    assert fast.generated and not ref.generated
    rng = np.random.default_rng(0)
    for i in range(1000):
        y = math.sin(0.01 * i) + 0.01 * float(rng.standard_normal())
        ym = math.sin(0.01 * (i + 1))
        assert fast.step_list(y, ym) == ref.step_list(y, ym)
    assert _state(fast) == _state(ref)


# ---------------------------------------------------------------- the laws that ship (issue 18)
# The demo's robust law (load terms, ROBUST_FEEDBACK, ROBUST_OPTIONS), the examples' load-term
# laws (adaptive and fixed gains) and the fixed-gain law without load terms: the generated
# step against the generic code, in a closed loop with everything a run does to a law.

_SHIPPED = [
    "hil/data/demo.toml",
    "examples/dd_motor_robust_law.toml",
    "examples/compare/comparison_law.toml",
    "examples/compare/adaptive_move.toml",
    "examples/compare/mracs_fixed_move.toml",
    "examples/dd_motor_robust_mracs_fixed.toml",
]


def _drive_shipped(law: NDelayMracs, steps: int, seed: int) -> list[list[float]]:
    """A closed loop on the DD motor's rigid body with Coulomb friction and a load torque
    that steps on, a payload change (inertia ×3) half way, encoder-sized noise, minimum-jerk
    moves with rests, missed setpoints (the held value recorded), lost measurements
    (:meth:`step_missing`), one NaN, and the live changes of :mod:`hil.realtime.live` (dead zone,
    forgetting, hold, covariance reset) where the law adapts."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 3) * 0.002
    phase = np.mod(t, 1.0)
    s = np.clip((phase - 0.1) / 0.5, 0.0, 1.0)
    ref = (10 * s**3 - 15 * s**4 + 6 * s**5) * np.where(np.mod(t, 2.0) < 1.0, 1.0, -1.0)
    ym = ref.tolist()
    noise = (9.6e-6 * rng.standard_normal(steps + 3)).tolist()
    pos, vel = 0.0, 0.0
    sub = 0.002 / law.n
    outs: list[list[float]] = []
    d = law.delay_periods
    queue = [[0.0] * law.n for _ in range(d - 1)]
    rls = law.rls
    for i in range(steps):
        j = DMB1045.inertia_kgm2 * (3.0 if i >= steps // 2 else 1.0)
        load = 0.2 if i >= steps // 3 else 0.0
        y = pos + noise[i]
        if i == steps - 40:
            y = math.nan
        if rls is not None and i == steps // 4:
            rls.dead_zone *= 2.0
            rls.set_forgetting(0.99, 1.0)
        if rls is not None and i == steps // 4 + 200:
            law.hold_adaptation = True
        if rls is not None and i == steps // 4 + 260:
            law.hold_adaptation = False
            rls.reset_covariance()
        if i % 97 == 50:
            u = law.step_missing(pos, ym[i + d])  # a lost Feedback: the law predicts y(i)
        else:
            u = law.step_list(y, ym[i + d])
        outs.append(list(u))
        applied = list(u)
        if i % 37 == 11:
            applied = [applied[-1]] * law.n  # a missed setpoint: the drive holds the last value
            law.record_applied(applied)
        queue.append(applied)
        for uj in queue.pop(0):
            fric = 0.3 * math.tanh(vel / 1e-3)
            acc = (uj - load - fric) / j
            pos += vel * sub + 0.5 * acc * sub * sub
            vel += acc * sub
    return outs


def _law_state(law: NDelayMracs) -> dict[str, Any]:
    rls = law.rls
    state: dict[str, Any] = {
        "theta": law.theta,
        "controller_theta": law.controller_theta,
        "compensators": law.compensators,
        "diophantine": law.diophantine,
        "signals": (law.v, law.u, law.mr_error, law.prediction_error, law.saturated,
                    law.unstable_zero, law.unstable_zero_events, law.periods,
                    law.predicted_steps, law.nonfinite_inputs),
        "histories": (law._y, law._ym, law._v, law._u, law._w),
        "tau_b": law._tau_b,
    }
    if law.load is not None:
        state["load"] = (law.load._phi, law.load._reg, law.load._acc, law.load._v_prev)
    if rls is not None:
        state["rls"] = (rls.p, rls.trace_p, rls.epsilon, rls.updates, rls.dead_zone_hits,
                        rls.band_events, rls.projection_events, rls.covariance_resets,
                        rls.frozen, rls._f1, rls._f2, rls._err2)
    return state


#: variants the options allow beside the shipped files: the estimator's robust options
#: without the robust feedback (the excitation gate's load-only updates then run), the
#: robust feedback with rolloff 2 and separate B_jN, a plain estimator with integral action
_VARIANTS: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "robust_options_only": ("hil/data/demo.toml",
                            {"observer": (1.0,), "rolloff": 0, "integral": False}, {}),
    "rolloff2_separate_b": ("examples/dd_motor_robust_law.toml",
                            {"rolloff": 2, "shared_b_n": False},
                            {"p0": (1e-6, 1e-6, 10.0, 10.0, 0.1, 1.0, 0.01)}),
    "integral_no_bias": ("examples/compare/comparison_law.toml",
                         {"integral": True, "load_terms": ("coulomb", "viscous")},
                         {"p0": (1e-6, 1e-6, 10.0, 1.0, 0.01)}),
}


def _variant(name: str) -> Any:
    path, mracs, est = _VARIANTS[name]
    cfg = load_config(ROOT / path)
    mc = cfg.control.mracs
    assert mc is not None
    return dataclasses.replace(
        cfg, control=dataclasses.replace(cfg.control, mracs=dataclasses.replace(mc, **mracs)),
        estimator=dataclasses.replace(cfg.estimator, **est))


@pytest.mark.parametrize("path", [*_SHIPPED, *_VARIANTS])
def test_generated_step_of_each_shipped_law_equals_the_generic_step(path: str) -> None:
    from hil.build.law import build_law

    cfg = _variant(path) if path in _VARIANTS else load_config(ROOT / path)
    fast = build_law(cfg)
    ref = build_law(cfg)
    assert isinstance(fast, NDelayMracs) and isinstance(ref, NDelayMracs)
    ref.use_generated(False)
    assert fast.generated and fast.generated_refusal is None, fast.generated_refusal
    assert not ref.generated
    # vacuity guard: count the periods the generated step handed to the generic code
    generic_calls = [0]
    inner = fast._step_generic

    def counting(y: float, y_m_ahead: float, predicted: bool = False) -> list[float]:
        if not predicted:
            generic_calls[0] += 1
        return inner(y, y_m_ahead, predicted)

    fast._step_generic = counting  # type: ignore[method-assign]
    for law in (fast, ref):  # the controller's warm-up (hil.realtime.controller), then its reset
        for _ in range(30):
            law.step_list(0.0, 0.0)
        law.reset()
    generic_calls[0] = 0
    steps = 6000
    a = _drive_shipped(fast, steps, seed=5)
    b = _drive_shipped(ref, steps, seed=5)
    assert a == b  # every input of every period, ==
    assert _law_state(fast) == _law_state(ref)
    # the first period, the NaN, the held and skipped ones: a few hundred at most of 6000
    assert generic_calls[0] < steps // 10, generic_calls[0]
    if fast.rls is not None:
        assert fast.rls.updates > 100  # the estimator really ran
    fast.reset()
    ref.reset()
    assert _drive_shipped(fast, 600, seed=6) == _drive_shipped(ref, 600, seed=6)


def test_uncovered_structures_are_refused_by_name() -> None:
    from hil.adaptive.mracs_codegen import refusal

    law = mizuno_section6(3)  # m = 1
    assert not law.generated and law.generated_refusal is not None
    assert "m = 1" in law.generated_refusal
    assert refusal(law.structure()) == law.generated_refusal
    d_c = NDelayMracs(n=1, delay_periods=1, nd=1, b_l=[[1.0]], a_star=[1.0, -0.5],
                      theta0=[-0.9, 1.0], computational_delay_periods=1)
    assert not d_c.generated and d_c.generated_refusal == "computational_delay_periods > 0"


@pytest.mark.parametrize(("options", "events"), [
    ({"filter_pole": 0.5, "lambda1": 0.995, "reset_error": 0.05, "reset_periods": 25,
      "dead_zone": 0.005}, ("covariance_resets", "dead_zone_hits")),
    ({"filter_pole": 0.3, "random_walk": [0.0, 0.0, 1e-3, 0.0, 1e-4], "lambda1": 0.99,
      "trace_min": 0.5, "theta_min": [-1.0, -1.0, 0.2, -1.0, -1.0]},
     ("band_events", "projection_events")),
    ({"reset_error": 0.02, "reset_periods": 10, "band_policy": "reset", "trace_min": 0.5},
     ("covariance_resets", "band_events")),
])
def test_generated_rls_update_with_robust_options_equals_the_list_code(
    options: dict[str, Any], events: tuple[str, ...]
) -> None:
    rng = np.random.default_rng(1)
    fast = Rls([0.1] * 5, [1.0, 1.0, 10.0, 1.0, 0.01], **options)
    slow = Rls([0.1] * 5, [1.0, 1.0, 10.0, 1.0, 0.01], unroll=False, **options)
    assert fast.generated and not slow.generated
    true = np.array([0.5, -0.2, 1.0, 0.3, -0.1])
    for i in range(3000):
        xi = rng.standard_normal(5).tolist()
        y = float(true @ xi + 0.01 * rng.standard_normal()) * (3.0 if i > 1500 else 1.0)
        if i % 7 == 3:  # a skipped update: the filter alone
            fast.advance_filter(y, xi)
            slow.filtered(y, xi)
            continue
        if i % 11 == 5:  # a load-only update (the free entries)
            assert fast.update(y, xi, [3, 4], 0.1) == slow.update(y, xi, [3, 4], 0.1)
            continue
        assert fast.update(y, xi) == slow.update(y, xi)
        assert fast.theta == slow.theta and fast.p == slow.p and fast.trace_p == slow.trace_p
    counters = ("updates", "dead_zone_hits", "band_events", "projection_events",
                "covariance_resets")
    assert [getattr(fast, c) for c in counters] == [getattr(slow, c) for c in counters]
    assert fast.updates > 1000
    assert all(getattr(fast, e) > 0 for e in events)  # the option's branch really ran


def test_the_demo_simulated_on_the_wire_is_the_same_run_with_and_without_the_generated_step(
) -> None:
    # hil sim of the demo file (wire, mN·m quantisation, encoder noise, record_applied):
    # the generated step gives the very run of the generic code
    from hil.build.law import build_law

    cfg = load_config(ROOT / "hil/data/demo.toml")
    fast = build_law(cfg)
    ref = build_law(cfg)
    assert isinstance(fast, NDelayMracs) and isinstance(ref, NDelayMracs)
    ref.use_generated(False)
    assert fast.generated and not ref.generated
    a = simulate(cfg, duration_s=2.5, law=fast)
    b = simulate(cfg, duration_s=2.5, law=ref)
    for name in ("y", "u", "theta", "trace_p", "error"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.theta_final == b.theta_final
    assert fast.rls is not None and fast.rls.updates > 100


def test_a_pickled_law_rebuilds_its_generated_step_and_continues_the_same_floats() -> None:
    import pickle

    from hil.build.law import build_law

    law = build_law(load_config(ROOT / "hil/data/demo.toml"))
    assert isinstance(law, NDelayMracs) and law.generated
    _drive_shipped(law, 300, seed=2)
    copy = pickle.loads(pickle.dumps(law))
    assert isinstance(copy, NDelayMracs) and copy.generated
    assert copy.rls is not None and copy.rls.generated
    assert _drive_shipped(copy, 500, seed=3) == _drive_shipped(law, 500, seed=3)
    assert _law_state(copy) == _law_state(law)
    ref = build_law(load_config(ROOT / "hil/data/demo.toml"))
    assert isinstance(ref, NDelayMracs)
    ref.use_generated(False)
    assert not pickle.loads(pickle.dumps(ref)).generated  # the choice survives
    refused = pickle.loads(pickle.dumps(mizuno_section6(3)))
    assert not refused.generated and "m = 1" in str(refused.generated_refusal)
