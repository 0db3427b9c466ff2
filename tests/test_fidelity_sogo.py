"""Sogo section 5 with the relocation filter: the estimates converge to the true plant's, before
and after the change, as Sogo's Figs. 7-8 show, once nothing caps the covariance."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from hil.build.config import load_config
from hil.build.plant import plant_tf
from hil.design.ndelay import ndelay_model
from hil.offline.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TAU_S = 0.01


def _true_theta(changed: bool) -> np.ndarray:
    """θ = (α_1..α_3, β_1..β_3) of eq. (29): the ZOH model of C(s)G(s), C designed for T = 0.123
    s and kept across the change (``hil.build.plant.plant_tf``)."""
    cfg = load_config(EXAMPLES / "sogo_with_filter.toml")
    tf = plant_tf(cfg, changed=changed)
    model = ndelay_model(tf.num, tf.den, TAU_S, 1, 0.0)
    a = [float(x) for x in model.a]
    b = [float(x) for x in np.trim_zeros(np.asarray(model.b[0]), "b")]
    return np.asarray(a[1:] + b)


def test_sogo_estimates_converge_to_the_true_plant_without_a_covariance_cap() -> None:
    """examples/sogo_with_filter.toml, 30 s (T: 0.123 -> 1.23 s at 10 s). With no cap on
    trace P (the default ``estimator.trace_max = inf``) θ̂ equals the initial plant's θ just
    before the change and the changed plant's at the end, every entry within 1e-6 (measured
    1.8e-11 at 9.9 s and 9.2e-10 at 30 s): Figs. 7-8.

    The earlier build capped trace P at 1e4 without saying so; with that cap, now an explicit
    option, the estimates stay > 0.1 away from the changed plant's (measured 0.41) and the
    tracking error over [2, 30) s is larger (1.5e-3 vs 8.2e-4 rad RMS)."""
    cfg = load_config(EXAMPLES / "sogo_with_filter.toml")
    assert cfg.estimator.trace_max == np.inf
    res = simulate(cfg, duration_s=30.0)
    assert not res.diverged
    before, after = _true_theta(False), _true_theta(True)
    assert np.max(np.abs(res.theta[int(9.9 / TAU_S)] - before)) < 1e-6
    assert np.max(np.abs(np.asarray(res.theta_final) - after)) < 1e-6

    capped = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, trace_max=1e4))
    res_capped = simulate(capped, duration_s=30.0)
    assert np.max(np.abs(np.asarray(res_capped.theta_final) - after)) > 0.1
    assert res_capped.rms_error > 1.5 * res.rms_error
