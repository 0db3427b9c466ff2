"""Tests for firmware_sim.plant: exact n-delay simulation of LTI plants.

References: Mizuno 2007 eq. (3) (u_j held on the j-th T/n of each period), eq. (49) (the
fourth-order plant of section 6), Sogo section 5 (K/(s(Ts+1)), T 0.123 -> 1.23 s at 10 s).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as sg
from numpy.typing import NDArray

from firmware_sim.motor import DMB1045
from firmware_sim.plant import LtiPlant, PlantError, discretize, observability_realization

PLANT49_NUM = [1.0, 5.0]
PLANT49_DEN = np.poly([-1.0, -2.0, -3.0, -4.0])  # (s+1)(s+2)(s+3)(s+4)


def _reference_ndelay(
    num: object, den: object, period_s: float, n: int, u: NDArray[np.float64]
) -> NDArray[np.float64]:
    """y at each period end from an independent realization (scipy tf2ss, controllable form)
    discretized by cont2discrete at T/n and iterated over the n sub-steps."""
    a, b, c, d = sg.tf2ss(num, den)
    ad, bd, cd, _, _ = sg.cont2discrete((a, b, c, d), period_s / n, method="zoh")
    x = np.zeros(a.shape[0])
    out = np.empty(u.shape[0])
    for i, row in enumerate(u):
        for uj in row:
            x = ad @ x + bd[:, 0] * uj
        out[i] = (cd @ x)[0]
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_equals_exact_ndelay_difference_equation(n: int) -> None:
    # Mizuno eq. (49), T = 0.03 (section 6); relative tolerance 1e-12 of max |y|.
    period_s = 0.03
    rng = np.random.default_rng(49)
    u = rng.standard_normal((400, n))
    plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n)
    y = np.array([plant.advance(list(row)) for row in u])
    ref = _reference_ndelay(PLANT49_NUM, PLANT49_DEN, period_s, n, u)
    assert np.max(np.abs(y - ref)) <= 1e-12 * np.max(np.abs(ref))
    assert plant.time_s == pytest.approx(400 * period_s, rel=1e-15)
    assert plant.output() == y[-1]


def test_matches_lsim_on_fine_grid() -> None:
    # Independent integrator: scipy.signal.lsim on a grid 40x finer than T/n with the same
    # piecewise-constant input (interp=False). Tolerance 1e-9 of max |y| (lsim's own rounding).
    period_s, n, fine = 0.03, 3, 40
    rng = np.random.default_rng(3)
    u = rng.uniform(-1.0, 1.0, (100, n))
    plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n)
    y = np.array([plant.advance(list(row)) for row in u])
    u_fine = np.repeat(u.reshape(-1), fine)
    t_fine = np.arange(u_fine.size + 1) * (period_s / n / fine)
    _, y_fine, _ = sg.lsim((PLANT49_NUM, PLANT49_DEN), np.append(u_fine, 0.0), t_fine, interp=False)
    y_ref = y_fine[n * fine :: n * fine]
    assert y_ref.size == y.size
    assert np.max(np.abs(y - y_ref)) <= 1e-9 * np.max(np.abs(y_ref))


def test_equal_subinputs_are_zoh_at_period() -> None:
    # With u_1 = ... = u_n the n-delay input is the single-rate ZOH at T (tolerance 1e-12 rel).
    period_s, n = 0.03, 3
    rng = np.random.default_rng(7)
    v = rng.standard_normal(300)
    plant = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n)
    y = np.array([plant.advance([vi] * n) for vi in v])
    ref = _reference_ndelay(PLANT49_NUM, PLANT49_DEN, period_s, 1, v.reshape(-1, 1))
    assert np.max(np.abs(y - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_double_integrator_closed_form() -> None:
    # 1/(J s^2) under constant torque: y = tau t^2 / (2 J) exactly (to rounding).
    j = DMB1045.inertia_kgm2
    plant = LtiPlant([1.0 / j], [1.0, 0.0, 0.0], period_s=0.002, n=2)
    for _ in range(500):
        y = plant.advance([3.0, 3.0])
    t = 500 * 0.002
    assert y == pytest.approx(3.0 * t * t / (2 * j), rel=1e-12)
    assert plant.state[1] == pytest.approx(3.0 * t / j, rel=1e-12)  # x_2 = y'


@pytest.mark.parametrize("k_sub", [1, 2, 5])
def test_dead_time_multiple_of_subinterval(k_sub: int) -> None:
    # Dead time k*T/n shifts the sub-input sequence by k (zeros before t = 0).
    period_s, n = 0.03, 2
    rng = np.random.default_rng(k_sub)
    u = rng.standard_normal((200, n))
    plant = LtiPlant(
        PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n, dead_time_s=k_sub * period_s / n
    )
    y = np.array([plant.advance(list(row)) for row in u])
    shifted = np.concatenate([np.zeros(k_sub), u.reshape(-1)])[: u.size].reshape(u.shape)
    ref = _reference_ndelay(PLANT49_NUM, PLANT49_DEN, period_s, n, shifted)
    assert np.max(np.abs(y - ref)) <= 1e-12 * np.max(np.abs(ref))


def test_fractional_dead_time_exact() -> None:
    # Dead time 1.3 T/n: reference on a 10x finer exact grid where the delay is 13 fine
    # steps (input repeated 10x then shifted by 13). Tolerance 1e-11 rel.
    period_s, n, fine = 0.03, 2, 10
    rng = np.random.default_rng(13)
    u = rng.standard_normal((150, n))
    plant = LtiPlant(
        PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n, dead_time_s=1.3 * period_s / n
    )
    y = np.array([plant.advance(list(row)) for row in u])
    u_fine = np.concatenate([np.zeros(13), np.repeat(u.reshape(-1), fine)])[: u.size * fine]
    ref = _reference_ndelay(
        PLANT49_NUM, PLANT49_DEN, period_s, n * fine, u_fine.reshape(u.shape[0], n * fine)
    )
    assert np.max(np.abs(y - ref)) <= 1e-11 * np.max(np.abs(ref))


def test_time_varying_switch_is_state_continuous() -> None:
    # Sogo section 5: G = 65.3/(s(Ts+1)), T = 0.123 s -> 1.23 s at t = 10 s. The state is
    # (y, y') and is carried over; after the switch the output equals an independent
    # simulation of the new G started from the same (y, y'). Tolerance 1e-10 rel.
    k_gain, period_s, n = 65.3, 0.01, 2
    plant = LtiPlant([k_gain], [0.123, 1.0, 0.0], period_s=period_s, n=n)
    u = np.sin(0.7 * np.arange(2000 * n) * period_s / n).reshape(-1, n)
    for row in u[:1000]:
        plant.advance(list(row))
    before = plant.state
    plant.set_transfer_function([k_gain], [1.23, 1.0, 0.0])
    np.testing.assert_array_equal(plant.state, before)  # nothing jumps at the switch
    y_after = np.array([plant.advance(list(row)) for row in u[1000:]])
    # independent: tf2ss controllable form of K/(T s^2 + s): y = (K/T) x2, y' = (K/T) x1
    t_c = 1.23
    a, b, c, d = sg.tf2ss([k_gain], [t_c, 1.0, 0.0])
    ad, bd, cd, _, _ = sg.cont2discrete((a, b, c, d), period_s / n, method="zoh")
    scale = c[0, 1]
    assert scale == pytest.approx(k_gain / t_c)
    x = np.array([before[1] / scale, before[0] / scale])
    ref = []
    for row in u[1000:]:
        for uj in row:
            x = ad @ x + bd[:, 0] * uj
        ref.append((cd @ x)[0])
    assert np.max(np.abs(y_after - ref)) <= 1e-10 * np.max(np.abs(ref))
    # and the first step after the switch is small (continuity of y, y')
    assert abs(y_after[0] - before[0]) < abs(before[1]) * period_s + 1.0 * period_s**2 * k_gain


def test_set_transfer_function_rejects_order_change() -> None:
    plant = LtiPlant([1.0], [1.0, 1.0, 0.0], period_s=0.01, n=2)
    with pytest.raises(PlantError, match="order"):
        plant.set_transfer_function([1.0], [1.0, 1.0, 1.0, 0.0])


def test_reset_restores_initial_plant() -> None:
    plant = LtiPlant([1.0], [1.0, 1.0, 0.0], period_s=0.01, n=2)
    y1 = [plant.advance([1.0, -0.5]) for _ in range(50)]
    plant.set_transfer_function([2.0], [1.0, 3.0, 0.0])
    plant.advance([1.0, 1.0])
    plant.reset()
    assert plant.time_s == 0.0 and plant.output() == 0.0
    y2 = [plant.advance([1.0, -0.5]) for _ in range(50)]
    assert y1 == y2


def test_identity_hook_matches_period_map_and_clip_hook_saturates() -> None:
    # The per-sub-interval path (hook) and the whole-period product agree to 1e-12 rel;
    # a clipping hook equals feeding clipped inputs.
    period_s, n = 0.03, 3
    rng = np.random.default_rng(11)
    u = 3.0 * rng.standard_normal((200, n))
    calls: list[float] = []

    def ident(x: NDArray[np.float64], t: float, v: float) -> float:
        calls.append(t)
        return v

    fast = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n, dead_time_s=0.004)
    hooked = LtiPlant(
        PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n, dead_time_s=0.004, input_hook=ident
    )
    y_fast = np.array([fast.advance(list(r)) for r in u])
    y_hook = np.array([hooked.advance(list(r)) for r in u])
    assert np.max(np.abs(y_fast - y_hook)) <= 1e-12 * np.max(np.abs(y_fast))
    assert len(calls) == 2 * u.size  # fractional dead time: two pieces per sub-interval

    clipped = LtiPlant(
        PLANT49_NUM,
        PLANT49_DEN,
        period_s=period_s,
        n=n,
        input_hook=lambda x, t, v: min(1.0, max(-1.0, v)),
    )
    ref = LtiPlant(PLANT49_NUM, PLANT49_DEN, period_s=period_s, n=n)
    for r in u:
        a = clipped.advance(list(r))
        b = ref.advance(list(np.clip(r, -1.0, 1.0)))
        assert a == pytest.approx(b, rel=1e-12, abs=1e-15)


def test_observability_realization_markov_parameters() -> None:
    # C A^(k-1) B = h_k reproduce G(s): compare frequency responses at a few points.
    a, b, c = observability_realization(PLANT49_NUM, PLANT49_DEN)
    for s in (0.3j, 1.0 + 2.0j, 7.0j):
        g_ss = c @ np.linalg.solve(s * np.eye(4) - a, b)
        g_tf = np.polyval(PLANT49_NUM, s) / np.polyval(PLANT49_DEN, s)
        assert g_ss == pytest.approx(g_tf, rel=1e-12)
    assert b[:2].tolist() == [0.0, 0.0]  # relative degree 3: first states are y, y', y''
    phi, gam = discretize(a, b, 0.0)
    np.testing.assert_array_equal(phi, np.eye(4))
    np.testing.assert_array_equal(gam, np.zeros(4))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num": [1.0, 0.0], "den": [1.0, 1.0]}, "strictly proper"),
        ({"num": [1.0], "den": [0.0, 0.0]}, "den"),
        ({"num": [1.0], "den": [1.0, np.nan]}, "finite"),
        ({"num": [1.0], "den": [1.0, 1.0], "period_s": 0.0}, "period_s"),
        ({"num": [1.0], "den": [1.0, 1.0], "n": 0}, "n:"),
        ({"num": [1.0], "den": [1.0, 1.0], "dead_time_s": -1.0}, "dead_time_s"),
    ],
)
def test_bad_arguments_raise_plant_error(kwargs: dict[str, object], match: str) -> None:
    full: dict[str, object] = {"period_s": 0.01, "n": 2, **kwargs}
    with pytest.raises(PlantError, match=match):
        LtiPlant(**full)  # type: ignore[arg-type]


def test_wrong_input_length() -> None:
    plant = LtiPlant([1.0], [1.0, 1.0], period_s=0.01, n=2)
    with pytest.raises(PlantError, match="2 sub-period inputs"):
        plant.advance([1.0])
    assert isinstance(PlantError("x"), ValueError)


# ----------------------------------------------------------------- input filter (Sogo)
SOGO_K = 65.3
SOGO_TAU_S = 0.01  # Sogo's sample period
SOGO_Q = -1.0 / SOGO_TAU_S  # eq. (22): q = -1/tau
SOGO_P = -4.0 / SOGO_TAU_S + 1.0 / 0.123  # eq. (22): p = -4/tau - (p1 + p2) = -391.8699


def _pulse_response(plant: LtiPlant, length: int) -> NDArray[np.float64]:
    y = [plant.advance([1.0])]
    y += [plant.advance([0.0]) for _ in range(length - 1)]
    return np.array(y)


@pytest.mark.parametrize(
    ("t_c", "gain", "zeros", "poles"),
    [
        # Sogo eq. (24): T = 0.123
        (0.123, 0.013913, (-0.4505, 0.3681), (1.0, 0.9219, 0.01987)),
        # Sogo eq. (25): T = 1.23 with the same filter (23)
        (1.23, 0.0014297, (-0.464, 0.3682), (1.0, 0.9919, 0.01987)),
    ],
)
def test_input_filter_reproduces_sogo_pulse_transfer_function(
    t_c: float, gain: float, zeros: tuple[float, ...], poles: tuple[float, ...]
) -> None:
    # The ZOH pulse response of C(s) G(s) with C = (s + 100)/(s + 391.87) (eq. (23)) equals
    # that of the printed H(z); tolerance 1e-3 of max (the paper prints 4-5 digits).
    plant = LtiPlant(
        [SOGO_K], [0.123, 1.0, 0.0], period_s=SOGO_TAU_S, n=1,
        input_filter=([1.0, -SOGO_Q], [1.0, -SOGO_P]),
    )
    if t_c != 0.123:
        plant.set_transfer_function([SOGO_K], [t_c, 1.0, 0.0])
    y = _pulse_response(plant, 60)
    num = gain * np.poly(zeros)
    den = np.poly(poles)
    impulse = np.zeros(60)
    impulse[0] = 1.0
    # H(z) has relative degree 1: y(k+1) responds to u(k); plant.advance returns y(k+1)
    y_ref = sg.lfilter(np.concatenate([[0.0], num]), den, impulse)[1:]
    np.testing.assert_allclose(y[:59], y_ref, rtol=0, atol=1e-3 * np.max(np.abs(y_ref)))


def test_input_filter_equals_product_before_and_physical_model_across_switch() -> None:
    # Before the switch: identical to G*C as one transfer function (1e-12 rel). Across the
    # Sogo switch (T: 0.123 -> 1.23 s at 10 s): equal to an independent physical model with
    # state (theta, omega, filter state w) kept continuous (1e-10 rel):
    #   theta' = omega, omega' = (K v - omega)/T, w' = p w + u, v = u + (p - q) w.
    period_s, n = SOGO_TAU_S, 2
    filt = ([1.0, -SOGO_Q], [1.0, -SOGO_P])
    plant = LtiPlant([SOGO_K], [0.123, 1.0, 0.0], period_s=period_s, n=n, input_filter=filt)
    prod = LtiPlant(
        [SOGO_K * c for c in filt[0]], np.polymul([0.123, 1.0, 0.0], filt[1]),
        period_s=period_s, n=n,
    )
    rng = np.random.default_rng(23)
    u = rng.uniform(-1.0, 1.0, (2000, n))
    y = np.array([plant.advance(list(r)) for r in u[:1000]])
    y_prod = np.array([prod.advance(list(r)) for r in u[:1000]])
    assert np.max(np.abs(y - y_prod)) <= 1e-12 * np.max(np.abs(y_prod))
    plant.set_transfer_function([SOGO_K], [1.23, 1.0, 0.0])
    y = np.concatenate([y, [plant.advance(list(r)) for r in u[1000:]]])

    def phys(t_c: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        a = np.array(
            [[0.0, 1.0, 0.0], [0.0, -1.0 / t_c, SOGO_K * (SOGO_P - SOGO_Q) / t_c],
             [0.0, 0.0, SOGO_P]]
        )
        b = np.array([[0.0], [SOGO_K / t_c], [1.0]])
        ad, bd, *_ = sg.cont2discrete((a, b, np.eye(3), np.zeros((3, 1))), period_s / n)
        return ad, bd[:, 0]

    x = np.zeros(3)
    ref = []
    for i, r in enumerate(u):
        ad, bd = phys(0.123 if i < 1000 else 1.23)
        for uj in r:
            x = ad @ x + bd * uj
        ref.append(x[0])
    assert np.max(np.abs(y - ref)) <= 1e-10 * np.max(np.abs(ref))


def test_input_filter_errors_and_gain() -> None:
    with pytest.raises(PlantError, match="proper"):
        LtiPlant([1.0], [1.0, 0.0], period_s=0.01, n=1, input_filter=([1.0, 0.0], [1.0]))
    # a constant filter is a gain
    a = LtiPlant([1.0], [1.0, 1.0], period_s=0.01, n=2, input_filter=([3.0], [1.5]))
    b = LtiPlant([2.0], [1.0, 1.0], period_s=0.01, n=2)
    assert a.order == 1
    for _ in range(20):
        assert a.advance([1.0, 0.5]) == pytest.approx(b.advance([1.0, 0.5]), rel=1e-14)


@pytest.mark.parametrize(
    ("r", "n", "expected"),
    [
        # Mizuno eq. (51), section 7 (DD motor model): (T^2/8)(3 + z^-1), (T^2/8)(1 + 3 z^-1)
        (2, 2, [[3.0, 1.0], [1.0, 3.0]]),
        # Mizuno eq. (51), section 6: (T^3/162)(19 + 34 z^-1 + z^-2), (7 + 40 z^-1 + 7 z^-2),
        # (1 + 34 z^-1 + 19 z^-2)
        (3, 3, [[19.0, 34.0, 1.0], [7.0, 40.0, 7.0], [1.0, 34.0, 19.0]]),
    ],
)
def test_integrator_chain_reproduces_mizuno_limiting_zero_polynomials(
    r: int, n: int, expected: list[list[float]]
) -> None:
    # For G = 1/s^r the n-delay model is exact with A = (1 - z^-1)^r and B_j = B_jL:
    # A(z^-1) applied to the pulse response of input j gives z^-1 B_jL. Tolerance 1e-9 rel
    # (the pulse response of a chain of integrators grows like i^(r-1)).
    period_s = 0.03
    scale = period_s**r / {2: 8.0, 3: 162.0}[r]
    a_poly = np.poly(np.ones(r))  # (1 - z^-1)^r in ascending powers of z^-1
    for j in range(n):
        plant = LtiPlant([1.0], [1.0] + [0.0] * r, period_s=period_s, n=n)
        pulse = [0.0] * n
        pulse[j] = 1.0
        y = np.array([0.0, plant.advance(pulse)] + [plant.advance([0.0] * n) for _ in range(8)])
        b = np.convolve(a_poly, y)[: y.size]
        np.testing.assert_allclose(b[1 : 1 + r], scale * np.array(expected[j]), rtol=1e-9)
        assert np.max(np.abs(b[1 + r :])) <= 1e-9 * scale
