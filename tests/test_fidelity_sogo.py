"""Sogo section 5 with the relocation filter: why the denominator estimates do not converge to
the changed plant's (Figs. 7-8 show them converging) — a persistent-excitation limit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.config import load_config
from hil.design.ndelay import ndelay_model
from hil.factory import plant_tf
from hil.sim import simulate

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TAU_S = 0.01


def _true_theta(changed: bool) -> np.ndarray:
    """θ = (α_1..α_3, β_1..β_3) of eq. (29): the ZOH model of C(s)G(s), C designed for T = 0.123
    s and kept across the change (``hil.factory.plant_tf``)."""
    cfg = load_config(EXAMPLES / "sogo_with_filter.toml")
    tf = plant_tf(cfg, changed=changed)
    model = ndelay_model(tf.num, tf.den, TAU_S, 1, 0.0)
    a = [float(x) for x in model.a]
    b = [float(x) for x in np.trim_zeros(np.asarray(model.b[0]), "b")]
    return np.asarray(a[1:] + b)


def _freq_response(theta: np.ndarray, f_hz: float) -> complex:
    z = np.exp(2j * np.pi * f_hz * TAU_S)
    return complex(np.polyval(theta[3:], z) / np.polyval(np.r_[1.0, theta[:3]], z))


def test_sogo_estimates_are_data_equivalent_not_converged() -> None:
    """examples/sogo_with_filter.toml, 30 s (T: 0.123 -> 1.23 s at 10 s), last pulse period
    [26, 30) s. The final α̂ differ from the changed plant's by > 0.1 (measured
    [-2.219, 1.445, -0.226] vs [-2.012, 1.032, -0.020]), yet the estimate is as good as the
    truth on the data: its one-step prediction error (regression of eqs. 38-40) is < 1e-3 of
    the output's spread (measured 2.3e-5 rad vs std 0.45 rad; the pre-change model's is 5.1e-3)
    and its frequency response is within 10 % of the plant's at 1.25 and 5 Hz, while at 0.05
    Hz, below the pulse train's 0.25 Hz fundamental, it is off by > 30 % (measured 95 %).

    Cause, persistent excitation: the closed loop's regressor over a pulse period is nearly
    rank-deficient (column-scaled information matrix condition number > 1e8, measured 7e10),
    and the parameter error lies along its weakest eigenvector (|projection| > 0.99). The
    4 s, 50 % pulse train through H_m excites little besides its first harmonics and is flat
    for 2 s at a time, while λ1 = 0.98 remembers only ~0.5 s (50 periods). With λ1 = 0.995 the
    error shrinks to 0.09 (not asserted). The paper does not give λ1 or P(0)."""
    res = simulate(load_config(EXAMPLES / "sogo_with_filter.toml"), duration_s=30.0)
    assert not res.diverged
    before, after = _true_theta(False), _true_theta(True)
    est = np.asarray(res.theta_final)
    assert np.max(np.abs(est[:3] - after[:3])) > 0.1

    y = res.y
    u = res.u[:, 0]
    ks = range(int(26.0 / TAU_S), int(30.0 / TAU_S))
    phi = np.array([[-y[k - 1], -y[k - 2], -y[k - 3], u[k - 1], u[k - 2], u[k - 3]] for k in ks])
    y_now = y[list(ks)]

    def pred_rms(theta: np.ndarray) -> float:
        return float(np.sqrt(np.mean((y_now - phi @ theta) ** 2)))

    assert pred_rms(after) < 1e-12  # the regression is exact for the true θ (identity)
    spread = float(np.std(y_now))
    assert pred_rms(est) < 1e-3 * spread
    assert pred_rms(before) > 100.0 * pred_rms(est)

    for f_hz in (1.25, 5.0):
        assert abs(_freq_response(est, f_hz) / _freq_response(after, f_hz) - 1.0) < 0.1
    assert abs(_freq_response(est, 0.05) / _freq_response(after, 0.05) - 1.0) > 0.3

    scale = np.sqrt(np.mean(phi**2, axis=0))
    info = (phi / scale).T @ (phi / scale) / len(y_now)
    eig, vec = np.linalg.eigh(info)
    assert eig[-1] / eig[0] > 1e8
    d_theta = (est - after) * scale
    d_theta /= np.linalg.norm(d_theta)
    assert abs(float(vec[:, 0] @ d_theta)) > 0.99
