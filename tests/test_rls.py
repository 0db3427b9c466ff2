"""RLS identifier, Mizuno eqs. (38)-(41): identities, dead zone, forgetting, safeguards."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.adaptive.rls import Rls
from hil.errors import ConfigError, EstimatorError, HilError

THETA_TRUE = np.array([-1.5, 0.7, 0.5, 0.25])  # y = 1.5y(i-1) - 0.7y(i-2) + 0.5u(i-1) + 0.25u(i-2)


Sample = tuple[float, list[float]]


def arx_data(num: int, seed: int = 0, theta: np.ndarray = THETA_TRUE) -> list[Sample]:
    """Noiseless ARX (y(i), ξ(i-1)), ξ = (-y(i-1), -y(i-2), u(i-1), u(i-2)) (eq. 37, erratum)."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(num + 2)
    y = np.zeros(num + 2)
    out = []
    for i in range(2, num + 2):
        xi = [float(-y[i - 1]), float(-y[i - 2]), float(u[i - 1]), float(u[i - 2])]
        y[i] = float(np.dot(theta, xi))
        out.append((float(y[i]), xi))
    return out


def test_rls_equals_regularised_batch_least_squares() -> None:
    # Identity for lambda1 = lambda2 = 1 (eq. 41 is the matrix-inversion lemma):
    # θ(N) = (P0^-1 + Σ ξξᵀ)^-1 (P0^-1 θ0 + Σ ξ y). Tolerance 1e-9 relative.
    data = arx_data(50, seed=1)
    theta0 = np.array([0.1, -0.2, 1.0, 0.0])
    p0 = np.diag([10.0, 5.0, 2.0, 1.0])
    rls = Rls(theta0, np.diag(p0), lambda1=1.0, lambda2=1.0)
    info = np.linalg.inv(p0)
    rhs = info @ theta0
    for y, xi in data:
        rls.update(y, xi)
        x = np.asarray(xi)
        info += np.outer(x, x)
        rhs += x * y
    expected = np.linalg.solve(info, rhs)
    np.testing.assert_allclose(rls.theta_array(), expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rls.p_array(), np.linalg.inv(info), rtol=1e-8, atol=1e-14)


def test_rls_converges_on_noiseless_arx() -> None:
    # Eqs. (38)-(41), λ1 = λ2 = 1, P(0) = 1e4 I: exact data => θ̂ -> θ (tolerance 1e-6 absolute).
    rls = Rls([0.0, 0.0, 0.0, 0.0], 1e4)
    for y, xi in arx_data(300, seed=2):
        rls.update(y, xi)
    np.testing.assert_allclose(rls.theta_array(), THETA_TRUE, atol=1e-6)
    assert abs(rls.epsilon) < 1e-5  # residual bias of the finite P(0)
    assert rls.updates == 300


def test_dead_zone_blocks_small_errors_only() -> None:
    # Dead zone (after eq. 41): |ε| <= δ => ε <- 0, θ unchanged (exactly).
    data = arx_data(100, seed=3)
    theta0 = THETA_TRUE + np.array([0.0, 0.0, 1e-4, 0.0])  # tiny error: |ε| <= 1e-4 * |u| < δ
    max_eps = max(abs(y - float(np.dot(theta0, xi))) for y, xi in data)
    rls = Rls(theta0, 100.0, dead_zone=1.01 * max_eps)
    for y, xi in data:
        rls.update(y, xi)
    assert rls.theta == list(theta0)
    assert rls.dead_zone_hits == 100
    # a larger error leaves the dead zone and the estimate moves towards the truth
    rls2 = Rls(THETA_TRUE + np.array([0.0, 0.0, 0.3, 0.0]), 100.0, dead_zone=1.01 * max_eps)
    for y, xi in data:
        rls2.update(y, xi)
    assert abs(rls2.theta[2] - THETA_TRUE[2]) < 0.3 * 1e-2
    assert rls2.dead_zone_hits < 100


def test_dead_zone_optionally_freezes_covariance() -> None:
    data = arx_data(20, seed=4)
    rls = Rls(THETA_TRUE, 1.0, lambda1=0.9, dead_zone=1.0, dead_zone_freezes_covariance=True)
    for y, xi in data:
        rls.update(y, xi)
    assert rls.trace_p == pytest.approx(4.0, rel=1e-15)


def test_lambda2_zero_keeps_p_constant() -> None:
    # Eq. (41) with λ1 = 1, λ2 = 0: P(i) = P(i-1) exactly (Mizuno section 6 setting).
    rls = Rls([0.0] * 4, [1.0, 2.0, 3.0, 4.0], lambda1=1.0, lambda2=0.0)
    for y, xi in arx_data(200, seed=5):
        rls.update(y, xi)
    np.testing.assert_array_equal(rls.p_array(), np.diag([1.0, 2.0, 3.0, 4.0]))
    # normalized gradient still converges on exact data (tolerance 1e-3)
    for y, xi in arx_data(3000, seed=6):
        rls.update(y, xi)
    np.testing.assert_allclose(rls.theta_array(), THETA_TRUE, atol=1e-3)


def test_forgetting_tracks_a_parameter_jump() -> None:
    # λ1 < 1 discounts old data: after a jump of b_0 (0.5 -> 1.0) it re-converges; λ1 = 1
    # (P shrinking like 1/i) lags far behind. Tolerances: 1e-3 vs > 1e-2 after 200 samples.
    before = arx_data(2000, seed=7)
    theta_new = THETA_TRUE + np.array([0.0, 0.0, 0.5, 0.0])
    after = arx_data(200, seed=8, theta=theta_new)
    results = {}
    for lam in (1.0, 0.95):
        rls = Rls([0.0] * 4, 100.0, lambda1=lam, lambda2=1.0)
        for y, xi in before + after:
            rls.update(y, xi)
        results[lam] = abs(rls.theta[2] - theta_new[2])
    assert results[0.95] < 1e-3
    assert results[1.0] > 1e-2


def test_covariance_band_clamps_and_resets() -> None:
    # λ1 = 0.9 without excitation: eq. (41) gives P(i) = P(i-1)/0.9, trace grows without bound.
    rls = Rls([0.0, 0.0], 1.0, lambda1=0.9, trace_max=10.0, band_policy="clamp")
    for _ in range(50):
        rls.update(0.0, [0.0, 0.0])
    assert rls.trace_p == pytest.approx(10.0, rel=1e-12)
    assert rls.band_events > 0
    np.testing.assert_allclose(rls.p_array(), 5.0 * np.eye(2), rtol=1e-12)

    rls_r = Rls([0.0, 0.0], 1.0, lambda1=0.9, trace_max=10.0, band_policy="reset")
    traces = []
    for _ in range(50):
        rls_r.update(0.0, [0.0, 0.0])
        traces.append(rls_r.trace_p)
    assert max(traces) <= 10.0
    assert min(traces) == pytest.approx(2.0)  # back to trace P(0) after each reset
    # lower edge: strong excitation with λ1 = 1 shrinks P; clamp keeps trace >= trace_min
    rls_lo = Rls([0.0] * 4, 1.0, trace_min=0.5)
    for y, xi in arx_data(500, seed=9):
        rls_lo.update(y, xi)
    assert rls_lo.trace_p >= 0.5 * (1 - 1e-12)
    np.testing.assert_allclose(rls_lo.theta_array(), THETA_TRUE, atol=1e-6)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nonfinite_regressor_freezes(bad: float) -> None:
    rls = Rls([0.0] * 4, 10.0)
    data = arx_data(20, seed=10)
    for y, xi in data[:10]:
        rls.update(y, xi)
    good_theta = list(rls.theta)
    good_p = rls.p_array()
    rls.update(1.0, [bad, 0.0, 0.0, 0.0])
    assert rls.frozen
    assert rls.nonfinite_events == 1
    assert rls.theta == good_theta
    np.testing.assert_array_equal(rls.p_array(), good_p)
    for y, xi in data[10:]:  # stays frozen on good data until reset()
        rls.update(y, xi)
    assert rls.theta == good_theta
    rls.reset()
    assert not rls.frozen and rls.theta == [0.0] * 4 and rls.nonfinite_events == 0


def test_nonfinite_raise_policy_and_overflow() -> None:
    rls = Rls([0.0, 0.0], 1.0, on_nonfinite="raise")
    with pytest.raises(EstimatorError) as info:
        rls.update(math.nan, [1.0, 1.0])
    assert isinstance(info.value, HilError) and isinstance(info.value, ArithmeticError)
    # overflow in P ξ ξᵀ P (finite inputs, inf result) is caught too, estimate kept
    rls2 = Rls([0.0, 0.0], 1.0)
    rls2.update(1e200, [1e200, 1e200])
    assert rls2.frozen and rls2.theta == [0.0, 0.0]


def test_projection_keeps_gain_positive() -> None:
    # Data generated with b_0 = -0.5 (wrong sign for the law): projection keeps b̂_0 >= 0.1.
    theta = THETA_TRUE * np.array([1.0, 1.0, -1.0, 1.0])
    rls = Rls([0.0, 0.0, 1.0, 0.0], 100.0, theta_min=[-math.inf, -math.inf, 0.1, -math.inf])
    for y, xi in arx_data(200, seed=11, theta=theta):
        rls.update(y, xi)
        assert rls.theta[2] >= 0.1
    assert rls.projection_events > 0


def test_bad_configuration_is_rejected() -> None:
    with pytest.raises(ConfigError):
        Rls([0.0], 1.0, lambda1=0.0)
    with pytest.raises(ConfigError):
        Rls([0.0], 1.0, lambda2=2.0)
    with pytest.raises(ConfigError):
        Rls([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]])  # not positive definite
    with pytest.raises(ConfigError):
        Rls([0.0], 1.0, dead_zone=-1.0)
    with pytest.raises(ConfigError):
        Rls([0.0], 100.0, trace_max=10.0)


def test_unrolled_kernel_matches_generic_code() -> None:
    # The generated straight-line update (size <= UNROLL_MAX) is the same arithmetic as the
    # generic list code: estimates and covariance agree to 1e-13 relative, with forgetting.
    rng = np.random.default_rng(12)
    for size in (1, 3, 6, 10):
        theta_true = rng.normal(size=size)
        fast = Rls([0.0] * size, 10.0, lambda1=0.97, lambda2=1.0, trace_max=1e3)
        slow = Rls([0.0] * size, 10.0, lambda1=0.97, lambda2=1.0, trace_max=1e3, unroll=False)
        for _ in range(300):
            xi = [float(x) for x in rng.normal(size=size)]
            y = float(np.dot(theta_true, xi))
            assert fast.update(y, xi) == pytest.approx(slow.update(y, xi), rel=1e-12, abs=1e-14)
        np.testing.assert_allclose(fast.theta_array(), slow.theta_array(), rtol=1e-13)
        np.testing.assert_allclose(fast.p_array(), slow.p_array(), rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------- robust options (issue 17)
# Each option off is the estimator above bit for bit (the generated update keeps running);
# on, it does what docs/robust_law.md says, checked against the plain update on the same data.


def test_robust_options_off_keep_the_generated_update_and_its_floats() -> None:
    data = arx_data(60, seed=3)
    plain = Rls([0.0] * 4, 10.0, lambda1=0.98)
    explicit = Rls([0.0] * 4, 10.0, lambda1=0.98, filter_pole=0.0, random_walk=0.0,
                   reset_error=0.0, reset_periods=25)
    assert plain.generated and explicit.generated
    for y, xi in data:
        assert plain.update(y, xi) == explicit.update(y, xi)
    assert plain.theta == explicit.theta and plain.p == explicit.p
    # on, each has its generated update too (issue 18), bit for bit the list code's:
    # tests/test_perf_equivalence.py runs both on the same data
    for kw in ({"filter_pole": 0.5}, {"random_walk": 1e-3}, {"reset_error": 1.0}):
        assert Rls([0.0] * 4, 10.0, **kw).generated  # type: ignore[arg-type]
        assert not Rls([0.0] * 4, 10.0, unroll=False, **kw).generated  # type: ignore[arg-type]


def test_free_update_moves_only_the_free_entries_and_leaves_p() -> None:
    rls = Rls([0.1, 0.2, 0.3, 0.4], [1.0, 2.0, 3.0, 4.0])
    p_before = [list(r) for r in rls.p]
    xi = [0.5, -1.0, 2.0, 1.5]
    eps = rls.update(1.0, xi, free=[2])
    assert eps == pytest.approx(1.0 - (0.05 - 0.2 + 0.6 + 0.6), abs=1e-15)
    assert rls.theta[:2] == [0.1, 0.2] and rls.theta[3] == 0.4
    # P's own block: Δθ_2 = p_22 ξ_2 ε / (1 + ξ_2 p_22 ξ_2)
    assert rls.theta[2] == pytest.approx(0.3 + 3.0 * 2.0 * eps / (1.0 + 2.0 * 3.0 * 2.0))
    assert rls.p == p_before and rls.updates == 1


def test_free_update_with_a_fixed_gain_takes_that_fraction_of_the_error() -> None:
    rls = Rls([0.0, 0.0, 0.0], 1e-6)  # P tiny: the fixed gain does not depend on it
    xi = [0.0, 0.3, 0.7]
    y = 2.0
    for _ in range(5):
        before = y - rls.predict(xi)
        rls.update(y, xi, free=[1, 2], free_gain=0.25)
        assert y - rls.predict(xi) == pytest.approx(0.75 * before, rel=1e-12)
    assert rls.theta[0] == 0.0
    # inside the dead zone nothing moves
    dz = Rls([0.0, 0.0], 1.0, dead_zone=0.5)
    dz.update(0.4, [1.0, 1.0], free=[0], free_gain=1.0)
    assert dz.theta == [0.0, 0.0] and dz.dead_zone_hits == 1


def test_random_walk_adds_q_to_the_diagonal_after_each_update() -> None:
    q = [0.0, 1e-3, 0.0, 2e-3]
    plain = Rls([0.0] * 4, 5.0, unroll=False)
    walk = Rls([0.0] * 4, 5.0, random_walk=q)
    for y, xi in arx_data(3, seed=1):
        plain.update(y, xi)
        walk_p = [list(r) for r in walk.p]
        walk.update(y, xi)
        # one step from the same P: the walk's P is the plain update of walk_p plus diag(Q)
        ref = Rls([0.0] * 4, np.array(walk_p), unroll=False)
        ref.theta = list(walk.theta)  # θ does not enter the P update
        ref.update(y, xi)
        got = np.array(walk.p) - np.array(ref.p)
        assert np.allclose(got, np.diag(q), atol=1e-15)
    with pytest.raises(ConfigError, match="random_walk"):
        Rls([0.0] * 2, 1.0, random_walk=-1.0)


def test_covariance_resets_on_a_persistent_error_only() -> None:
    theta = [-1.5, 0.7, 0.5, 0.25]
    rls = Rls(theta, 10.0, reset_error=0.1, reset_periods=5)
    for y, xi in arx_data(200, seed=2):
        rls.update(y, xi)  # the model holds: ε = 0, no reset
    assert rls.covariance_resets == 0 and rls.trace_p < 1.0
    # the plant changes (b doubles): large errors, P back to P(0) within a few updates
    changed = np.array([-1.5, 0.7, 1.0, 0.5])
    for y, xi in arx_data(6, seed=4, theta=changed):
        rls.update(y, xi)
        if rls.covariance_resets:
            break
    assert rls.covariance_resets == 1
    assert rls.telemetry()["covariance_resets"] == 1.0


def test_regressor_filter_is_the_second_order_low_pass_on_y_and_xi() -> None:
    from scipy.signal import lfilter

    c = 0.6
    data = arx_data(40, seed=5)
    rls = Rls([0.0] * 4, 1.0, filter_pole=c)
    got = [rls.filtered(y, xi) for y, xi in data]
    num, den = [(1.0 - c) ** 2], [1.0, -2.0 * c, c * c]
    ys = lfilter(num, den, [y for y, _ in data])
    xis = lfilter(num, den, np.array([xi for _, xi in data]), axis=0)
    assert np.allclose([g[0] for g in got], ys, rtol=1e-12, atol=1e-15)
    assert np.allclose([g[1] for g in got], xis, rtol=1e-12, atol=1e-15)
    # with the filter, the noiseless ARX is still identified exactly (F is linear)
    est = Rls([0.0] * 4, 1e4, filter_pole=c)
    for y, xi in arx_data(400, seed=6):
        est.update(y, xi)
    assert np.allclose(est.theta, THETA_TRUE, atol=1e-4)
    with pytest.raises(ConfigError, match="filter_pole"):
        Rls([0.0], 1.0, filter_pole=1.0)
