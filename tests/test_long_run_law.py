"""Long runs of the demo's adaptive law (issue 17, docs/robust_law.md#long-runs).

The demo's law forgets (λ1 = 0.995) in a direction its moves do not excite (a_1 − a_2, a
velocity pole of A): without a bound on trace P it winds P up exponentially (without the
velocity gate it diverges within a minute; the gate delays it); with the demo's
``trace_max`` (and the b_0 projection) it runs for minutes with the A part held and the
inertia estimate where it was. Seeded, deterministic simulations (the generated step: ~250×
real time).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hil.adaptive.mracs import NDelayMracs
from hil.build.law import build_law
from hil.config.run import RunConfig, load_fields
from hil.errors import ConfigError
from hil.offline.sim import simulate

DEMO = Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml"


def _demo(seed: int, **estimator: object) -> RunConfig:
    cfg = load_fields(DEMO)
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, seed=seed))
    if estimator:
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, **estimator))
    return cfg


def _with_mracs(cfg: RunConfig, **mracs: object) -> RunConfig:
    assert cfg.control.mracs is not None
    control = dataclasses.replace(cfg.control,
                                  mracs=dataclasses.replace(cfg.control.mracs, **mracs))
    return dataclasses.replace(cfg, control=control)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_demo_law_stays_bounded_for_two_minutes(seed: int) -> None:
    cfg = _demo(seed)
    law = build_law(cfg)
    res = simulate(cfg, duration_s=120.0, law=law)
    assert not res.diverged, res.divergence
    assert res.periods == 60_000
    summary = res.summary()
    inertia = summary["inertia_implied_kg_m2"] / summary["inertia_true_kg_m2"]
    assert 0.8 < inertia < 1.2
    # the A part (a double integrator, -2 and 1) does not drift
    assert np.max(np.abs(res.theta[:, 0] + 2.0)) < 1e-4
    assert np.max(np.abs(res.theta[:, 1] - 1.0)) < 1e-4
    # b_0 keeps its sign and stays in its projection range; trace P within its bound
    assert isinstance(law, NDelayMracs) and law.rls is not None
    assert np.min(res.theta[:, 2]) > 0.0
    assert np.nanmax(res.trace_p) <= cfg.estimator.trace_max * (1.0 + 1e-12)
    # the bound is what holds it: P reached it and was clamped
    assert law.rls.band_events > 0
    # still tracking at the end: the last minute's RMS error within 5 counts
    last = res.t >= 60.0
    counts = 2.0 * math.pi / 655_360
    assert np.sqrt(np.mean(res.error[last] ** 2)) < 5 * counts


def test_without_the_bound_the_forgetting_winds_p_up_and_the_law_diverges() -> None:
    # the mechanism: trace P grows as λ1^-N in the unexcited a_1 - a_2 direction, then the
    # noise drives the estimate (the run this file's fix exists for)
    cfg = _with_mracs(_demo(0, trace_max=math.inf), b0_projection=None)
    law = build_law(cfg)
    simulate(cfg, duration_s=20.0, law=law)  # 20 s: P(0) = 1e-6 on a_1, a_2, now ~3e5
    assert isinstance(law, NDelayMracs) and law.rls is not None
    assert law.rls.covariance_resets == 0  # not the resetting: the forgetting
    w, v = np.linalg.eigh(np.array(law.rls.p))
    assert w[-1] > 1e5
    assert v[0, -1] * v[1, -1] < 0.0 and abs(v[0, -1]) > 0.7 and abs(v[1, -1]) > 0.7
    assert np.sum(w[:-1]) < 1.0  # every other direction stays small
    # What the wound-up P does: the law without the velocity gate (the demo's law before
    # ROBUST_GATE and the stopping width) diverges within a minute; the gate alone only
    # delays it (P keeps growing as λ1^-N: measured bounded through 300 s at this seed)
    ungated = dataclasses.replace(
        _with_mracs(cfg, friction_stop_ratio=1.0),
        estimator=dataclasses.replace(cfg.estimator, excitation_velocity=0.0))
    res = simulate(ungated, duration_s=60.0)
    assert res.diverged
    assert "divergence limit" in res.divergence


def test_generated_step_equals_generic_with_the_bound_and_the_projection_active() -> None:
    # a tight projection (k = 1.26 around the nominal; the start is 0.8 b_0) that the first
    # move hits, and 30 s: trace P reaches trace_max and is clamped
    cfg = _with_mracs(_demo(3), b0_projection=1.26)
    runs = []
    for generated in (True, False):
        law = build_law(cfg)
        assert isinstance(law, NDelayMracs) and law.rls is not None
        assert law.generated, law.generated_refusal
        law.use_generated(generated)
        runs.append((simulate(cfg, duration_s=30.0, law=law), law.rls))
    (fast, rls_fast), (slow, rls_slow) = runs
    assert rls_fast.projection_events > 0 and rls_fast.band_events > 0
    assert rls_fast.projection_events == rls_slow.projection_events
    assert rls_fast.band_events == rls_slow.band_events
    assert np.array_equal(fast.theta, slow.theta)
    assert np.array_equal(fast.u, slow.u)
    assert np.array_equal(fast.y, slow.y)


def test_b0_projection_bounds_the_estimate_around_the_nominal() -> None:
    cfg = _demo(0)
    law = build_law(cfg)
    assert isinstance(law, NDelayMracs) and law.rls is not None
    st = law.rls.structure()
    scale = law.estimate_scale[2]
    b_start = law.theta[2]  # 0.8 b_0 (theta0_scale)
    b_nominal = b_start / 0.8
    assert st.bounded == (2,)
    assert st.theta_min[2] * scale == pytest.approx(b_nominal / 5.0, rel=1e-12)
    assert st.theta_max[2] * scale == pytest.approx(b_nominal * 5.0, rel=1e-12)
    # a start the projection does not allow is refused, naming the option
    far = _with_mracs(_demo(0, theta0_scale=0.1), b0_projection=5.0)
    with pytest.raises(ConfigError, match="b0_projection"):
        build_law(far)
