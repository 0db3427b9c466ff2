"""Exact n-delay discretization (Mizuno 2007, eqs. 5-8) against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.signal import cont2discrete, residue, tf2ss

from firmware_sim.motor import DMB1045
from hil.design.ndelay import NDelayModel, ndelay_model
from hil.design.poly import pequal
from hil.errors import DesignError

# Plant (49): G(s) = (s + 5) / ((s + 1)(s + 2)(s + 3)(s + 4)); DD-motor-like 1/(J s^2 + c s).
NUM49 = [1.0, 5.0]
DEN49 = [1.0, 10.0, 35.0, 50.0, 24.0]
NUM_DD = [1.0]
DEN_DD = [DMB1045.inertia_kgm2, 0.05, 0.0]


def _simulate_continuous(
    num: list[float], den: list[float], period_s: float, u: np.ndarray, dead_time_s: float
) -> np.ndarray:
    """y(iT) of G(s) e^{-s tau} from rest, by ODE integration (independent of expm)."""
    a, b, c, _ = tf2ss(num, den)
    periods, n = u.shape
    h = period_s / n
    # breakpoints where the delayed, piecewise-constant input changes
    edges = sorted(
        {k * h + dead_time_s for k in range(periods * n + 1)}
        | {i * period_s for i in range(periods)}
    )
    edges = [t for t in edges if t <= (periods - 1) * period_s + 1e-15]
    flat = u.reshape(-1)

    def input_at(t: float) -> float:
        k = int(np.floor((t - dead_time_s) / h + 1e-9))
        return float(flat[k]) if 0 <= k < flat.size else 0.0

    x = np.zeros(a.shape[0])
    y = np.zeros(periods)
    t_now = 0.0
    sample = 1
    for t_next in [*edges[1:], (periods - 1) * period_s]:
        if t_next > t_now + 1e-15:
            v = input_at(0.5 * (t_now + t_next))
            sol = solve_ivp(
                lambda _t, xx, v=v: a @ xx + b[:, 0] * v,
                (t_now, t_next),
                x,
                method="DOP853",
                rtol=1e-11,
                atol=1e-15,
            )
            x = sol.y[:, -1]
            t_now = t_next
        while sample < periods and abs(t_now - sample * period_s) < 1e-12:
            y[sample] = float(c[0] @ x)
            sample += 1
    return y


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize(("num", "den"), [(NUM49, DEN49), (NUM_DD, DEN_DD)])
def test_sum_of_b_is_the_zoh_numerator(num: list[float], den: list[float], n: int) -> None:
    period_s = 0.03
    model = ndelay_model(num, den, period_s, n)
    zoh_num, zoh_den, _ = cont2discrete((num, den), period_s, method="zoh")
    zoh_num = np.ravel(zoh_num)
    assert model.delay_periods == 1
    assert abs(zoh_num[0]) < 1e-12 * np.max(np.abs(zoh_num))  # one period of delay
    assert pequal(model.b_sum(), zoh_num[1:], rtol=1e-9)
    assert pequal(model.a, zoh_den, rtol=1e-12)


def test_a_is_char_poly_of_phi_to_the_n() -> None:
    # eq. (7): A(z^-1) = z^-nc det(z I - Phi^n), Phi = exp(A_c T/n), with scipy's realization
    period_s, n = 0.03, 3
    ac, _, _, _ = tf2ss(NUM49, DEN49)
    phi_n = np.linalg.matrix_power(expm(ac * period_s / n), n)
    model = ndelay_model(NUM49, DEN49, period_s, n)
    assert pequal(model.a, np.real(np.poly(phi_n)), rtol=1e-12)
    assert model.order == 4 and len(model.b) == 3 and all(b.size == 4 for b in model.b)


@pytest.mark.parametrize("dead_time_s", [0.0, 0.01, 0.03, 0.047, 0.071])
def test_matches_direct_simulation_with_dead_time(dead_time_s: float) -> None:
    # T = 0.03, n = 3: dead times 0, one sub-period, one period, and two non-multiples of T/n.
    period_s, n, periods = 0.03, 3, 25
    rng = np.random.default_rng(7)
    u = rng.normal(size=(periods, n))
    model = ndelay_model(NUM49, DEN49, period_s, n, dead_time_s=dead_time_s)
    assert model.delay_periods == 1 + int(dead_time_s // period_s + 1e-9)
    y_model = model.simulate(u)
    y_ode = _simulate_continuous(NUM49, DEN49, period_s, u, dead_time_s)
    scale = np.max(np.abs(y_ode))
    assert scale > 1e-4
    np.testing.assert_allclose(y_model, y_ode, rtol=0, atol=1e-8 * scale)


def test_step_response_matches_closed_form() -> None:
    # y(t) = sum_k r_k e^{p_k t} for Y(s) = G(s)/s (simple poles), plant (49)
    period_s, n, periods = 0.03, 3, 200
    r, p, k = residue(NUM49, np.polymul(DEN49, [1.0, 0.0]))
    assert k.size == 0
    t = np.arange(periods) * period_s
    y_exact = np.real(np.exp(np.outer(t, p)) @ r)
    model = ndelay_model(NUM49, DEN49, period_s, n)
    y = model.simulate(np.ones((periods, n)))
    # 200 steps of a recursion with poles near 1: rounding grows to ~1e-12 of a 0.2 output
    np.testing.assert_allclose(y, y_exact, rtol=0, atol=1e-10)
    assert y[-1] == pytest.approx(5.0 / 24.0, rel=1e-2)  # t = 6 s: near the DC gain 5/24


def test_dead_time_of_whole_periods_only_shifts() -> None:
    base = ndelay_model(NUM49, DEN49, 0.03, 3)
    shifted = ndelay_model(NUM49, DEN49, 0.03, 3, dead_time_s=0.06)
    assert shifted.delay_periods == 3
    for b0, b1 in zip(base.b, shifted.b, strict=True):
        assert pequal(b0, b1, rtol=1e-10)


def test_dead_time_of_one_sub_period_moves_the_last_input_to_the_next_period() -> None:
    model = ndelay_model(NUM49, DEN49, 0.03, 3, dead_time_s=0.01)
    assert model.delay_periods == 1
    assert all(b.size == 5 for b in model.b)  # degree n_c with a straddling dead time
    assert model.b[2][0] == 0.0  # u_3 acts only from the next period
    assert abs(model.b[0][0]) > 0.0


def test_fractional_dead_time_structure_is_exact() -> None:
    # tau = 0.047 = 1 T + 1.7 T/n (T = 0.03, n = 3): the delayed windows of u_1, u_2, u_3
    # are [1.7, 2.7), [2.7, 3.7), [3.7, 4.7) sub-periods into the period after the dead time:
    # u_1 stays inside (last coefficient exactly 0), u_2 straddles, u_3 moves to the next.
    model = ndelay_model(NUM49, DEN49, 0.03, 3, dead_time_s=0.047)
    assert model.delay_periods == 2
    b1, b2, b3 = model.b
    assert b1[-1] == 0.0 and b1[0] != 0.0
    assert b2[0] != 0.0 and b2[-1] != 0.0
    assert b3[0] == 0.0 and b3[-1] != 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num": [1, 0, 0], "den": [1, 1]}, "strictly proper"),
        ({"num": [1, 1], "den": [1, 1]}, "strictly proper"),
        ({"num": [1], "den": [1, 1], "n": 0}, "n must be"),
        ({"num": [1], "den": [1, 1], "period_s": 0.0}, "period"),
        ({"num": [1], "den": [1, 1], "period_s": -1.0}, "period"),
        ({"num": [1], "den": [1, 1], "dead_time_s": -0.1}, "dead time"),
        ({"num": [0.0], "den": [1, 1]}, "zero"),
        ({"num": [1], "den": [0.0, 0.0]}, "zero"),
        ({"num": [1], "den": [3.0]}, "degree"),
    ],
)
def test_bad_input_is_a_design_error(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"period_s": 0.01, "n": 2}
    args.update(kwargs)
    with pytest.raises(DesignError, match=match):
        ndelay_model(**args)  # type: ignore[arg-type]


def test_model_is_read_only_and_validated() -> None:
    model = ndelay_model(NUM49, DEN49, 0.03, 2)
    with pytest.raises(ValueError):
        model.a[0] = 2.0
    with pytest.raises(DesignError):
        NDelayModel(a=np.array([1.0, -0.5]), b=(np.ones(1),), delay_periods=1, period_s=0.1, n=2)
    with pytest.raises(DesignError):
        model.simulate(np.zeros((3, 3)))
