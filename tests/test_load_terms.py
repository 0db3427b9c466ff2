"""Bias and friction terms of the MRACS regressor (hil.adaptive.friction) and the demo targets.

Unit checks of the terms (regressor entries, cancelling torque, the sliding gate), then the
shipped demo configuration (DMB1045 with friction and current lag, over the wire, d = 2):
it adapts from a wrong start to the plant, settles at rest to the encoder's resolution, and
without the terms it does not.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from drivers.units import RAD_PER_COUNT
from firmware_sim.motor import DMB1045
from hil.adaptive.friction import LoadTerms, implied_inertia, smooth_sign
from hil.adaptive.mracs import NDelayMracs
from hil.adaptive.options import EstimatorOptions
from hil.build.config import load_config
from hil.design.limiting_zeros import limiting_zero_polys
from hil.errors import ConfigError
from hil.offline.sim import simulate

DEMO = Path(__file__).resolve().parent.parent / "hil" / "data" / "demo.toml"
T = 0.002
J = DMB1045.inertia_kgm2


def _law(adaptive: bool = True, **kw: object) -> NDelayMracs:
    b_l = [list(map(float, p)) for p in limiting_zero_polys(2, 2, T)]
    args: dict[str, object] = dict(
        n=2, delay_periods=2, nd=2, b_l=b_l, a_star=[1.0, -1.2, 0.36],
        theta0=[-2.0, 1.0, 1.0 / J], shared_b_n=True, period_s=T,
        estimator=EstimatorOptions(adaptive=adaptive, p0=1.0),
        load_terms=("bias", "coulomb", "viscous"), load_theta0=(0.05, 0.3, 0.01),
        friction_velocity=0.003,
    )
    args.update(kw)
    return NDelayMracs(**args)  # type: ignore[arg-type]


def test_smooth_sign() -> None:
    assert [smooth_sign(v, 0.01) for v in (-1.0, -0.005, 0.0, 0.002, 3.0)] == [
        -1.0, -0.5, 0.0, 0.2, 1.0
    ]
    assert smooth_sign(-1e-9, 0.0) == -1.0


def test_load_entries_are_scaled_like_b_and_give_the_physical_values_back() -> None:
    """θ gains (β τ_b, −β F_c, −β b_v) with β = b̂_0 (eq. 36 units); ``physical`` inverts it."""
    law = _law()
    th = law.theta
    assert len(th) == 6
    beta = 1.0 / J
    assert th[3:] == pytest.approx([0.05 * beta, -0.3 * beta, -0.01 * beta], rel=1e-12)
    assert law.load is not None
    est = law.load.physical(th, 2, 3, True)
    assert est == pytest.approx({"bias_nm": 0.05, "coulomb_nm": 0.3,
                                 "viscous_nm_s_per_rad": 0.01}, rel=1e-12)
    assert implied_inertia(th, 2, 1) == pytest.approx(J, rel=1e-12)
    # the load terms have the generated step (issue 18; bit for bit the generic code:
    # tests/test_perf_equivalence.py)
    assert law.generated


def test_cancelling_torque_is_added_to_every_sub_period_input() -> None:
    """Same law with and without the terms, adaptation off, the same inputs: the outputs
    differ by exactly −τ_b + F_c sgn_ε(ẏ_m) + b_v ẏ_m, ẏ_m = (y_m(i+d) − y_m(i+d−1))/T."""
    with_terms = _law(adaptive=False)
    plain = _law(adaptive=False, load_terms=(), load_theta0=())
    ym = [0.0, 0.0, 2e-6, 8e-6, 2e-5, 4e-5]
    for k in range(1, len(ym)):
        a = with_terms.step_list(0.0, ym[k])
        b = plain.step_list(0.0, ym[k])
        v = (ym[k] - ym[k - 1]) / T
        expect = -0.05 + 0.3 * smooth_sign(v, 0.003) + 0.01 * v
        assert [x - y for x, y in zip(a, b, strict=True)] == pytest.approx([expect] * 2,
                                                                            abs=1e-12)


def test_sliding_gate_skips_updates_while_stuck_under_a_moving_reference() -> None:
    """y constant while y_m ramps: no RLS update once the Coulomb entry is non-zero; the
    shaft moving by more than ε·T per period: updates resume; reference at rest: updates."""
    law = _law()
    rls = law.rls
    assert rls is not None
    for k in range(6):  # reference ramps at 0.05 rad/s, shaft stuck
        law.step_list(0.0, 1e-4 * k)
    stuck = rls.updates
    assert stuck <= 3  # only the periods before the ramp reached the regressor
    for k in range(6, 12):  # shaft follows
        law.step_list(1e-4 * (k - 6), 1e-4 * k)
    assert rls.updates > stuck + 2
    rest = _law()
    for _ in range(8):  # reference and shaft at rest: learning goes on (bias)
        rest.step_list(0.0, 0.0)
    assert rest.rls is not None and rest.rls.updates == 7


def test_bad_load_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="load_terms"):
        _law(load_terms=("stribeck",))
    with pytest.raises(ConfigError, match="load_theta0"):
        _law(load_theta0=(0.3,))
    with pytest.raises(ConfigError, match="friction_velocity"):
        _law(friction_velocity=0.0)
    with pytest.raises(ConfigError, match="m = 0"):
        _law(m=1, theta0=[-2.0, 1.0, 1.0 / J, 0.0])


@pytest.fixture(scope="module")
def demo() -> dict[str, object]:
    return simulate(load_config(DEMO)).summary()


def test_demo_adapts_toward_the_plant(demo: dict[str, object]) -> None:
    """From 1.25 x the inertia and no friction known: the B-part of θ moves by > 5 % (it
    must move by 25 %), the final θ implies the inertia within 20 % (measured 1.3 %) and
    the Coulomb estimate within 20 % of the preset's 0.3 N·m."""
    th0 = demo["theta_initial"]
    th1 = demo["theta_final"]
    assert isinstance(th0, list) and isinstance(th1, list) and len(th0) == len(th1) == 6
    assert abs(th1[2] - th0[2]) / abs(th0[2]) > 0.05
    assert demo["inertia_initial_kg_m2"] == pytest.approx(1.25 * J, rel=1e-9)
    assert demo["inertia_true_kg_m2"] == J
    assert demo["inertia_implied_kg_m2"] == pytest.approx(J, rel=0.2)
    load = demo["load_final"]
    assert isinstance(load, dict)
    assert load["coulomb_nm"] == pytest.approx(DMB1045.coulomb_nm, rel=0.2)


def test_demo_error_at_rest_is_at_the_encoder_resolution() -> None:
    """With one count of encoder noise (the demo's default), every rest from 0.2 s after its
    move's end: |e| <= 2 counts on the motor's true position (measured 1.63; the measured
    position carries the noise, 4.8 counts), and a smooth torque: its period-to-period step
    RMS below 0.1 N·m (measured 0.047; the law before the robust feedback: 0.72)."""
    cfg = load_config(DEMO)
    assert cfg.sim.encoder_noise_counts == 1.0  # vacuity: the noise is on
    result = simulate(cfg)
    true = result.true_position_figures(cfg)
    assert true["rest_max_abs_error_true_counts"] <= 2.0
    assert result.torque_step_rms < 0.1


def test_without_the_load_terms_friction_leaves_tens_of_counts_at_rest() -> None:
    """The demo's law without bias/friction terms (same start): > 10 counts at rest and an
    inertia estimate biased by the friction it cannot model (16.8 counts with the demo's
    b_0 projection, which the estimate then hits; 296 without it)."""
    cfg = load_config(DEMO)
    assert cfg.control.mracs is not None
    mracs = dataclasses.replace(cfg.control.mracs, load_terms=())
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, mracs=mracs),
                              estimator=dataclasses.replace(cfg.estimator, p0=(1e-6, 1e-6, 1.0)))
    s = simulate(cfg).summary()
    assert s["rest_max_abs_error_counts"] > 10.0
    assert math.isfinite(s["rms_error"]) and s["rms_error"] > 3 * simulate(
        load_config(DEMO)).rms_error
    assert RAD_PER_COUNT == pytest.approx(2 * math.pi / 655_360)


def test_hil_demo_summary_shows_the_estimates_at_start_and_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`hil demo --lockstep --json` (2 s): θ at start and end and the inertia they imply; the
    lockstep run over the full protocol ends where `hil sim` of the same file does."""
    import json

    from hil.cli import main

    monkeypatch.chdir(tmp_path)  # the demo writes demo.rrd here
    assert main(["demo", "--lockstep", "--json", "--duration", "2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["theta_initial"][2] == pytest.approx(0.8 / J, rel=1e-12)
    assert doc["inertia_implied_kg_m2"] == pytest.approx(J, rel=0.2)
    sim = simulate(load_config(DEMO), duration_s=2.0).summary()
    assert doc["theta_final"] == pytest.approx(sim["theta_final"], rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------- rest and excitation gates


def _terms(**kw: object) -> LoadTerms:
    b_l = [list(map(float, p)) for p in limiting_zero_polys(2, 2, T)]
    s = max(abs(x) for b in b_l for x in b)
    args: dict[str, object] = dict(period_s=T, delay_periods=2,
                                   bl_norm=[[x / s for x in b] for b in b_l],
                                   friction_velocity=0.003)
    args.update(kw)
    return LoadTerms(("bias", "coulomb", "viscous"), **args)  # type: ignore[arg-type]


def _feed(terms: LoadTerms, ym_ahead: list[float]) -> list[list[int] | None]:
    """free_entries after each period of the reference y_m(i + d) = ym_ahead[i]."""
    out: list[list[int] | None] = []
    prev = 0.0
    theta = [-2.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    for v in ym_ahead:
        terms.torque(theta, 2, 3, True, [v, prev])
        out.append(terms.free_entries(3))
        prev = v
    return out


def test_gates_off_every_update_is_a_full_one() -> None:
    terms = _terms()
    assert _feed(terms, [0.0] * 10 + [1e-3 * k * k for k in range(10)]) == [None] * 20


def test_excitation_gate_at_rest_and_under_an_accelerating_reference() -> None:
    terms = _terms(excitation_acc=5.0)
    ramp = [1e-3 * k * k for k in range(1, 11)]  # 2e-3 rad per period²: 500 rad/s²
    got = _feed(terms, [0.0] * 3 + ramp + [ramp[-1]] * 8)
    assert got[:3] == [[3, 4, 5]] * 3  # the reference starts at rest
    assert got[3:16] == [None] * 13  # exciting, and for d = 2 periods after (the window)
    assert got[16:] == [[3, 4, 5]] * 5


def test_excitation_gate_moves_only_the_load_terms_under_a_creep() -> None:
    terms = _terms(excitation_acc=5.0)
    creep = [5e-4 * T * k for k in range(1, 50)]  # 0.5 mrad/s: no acceleration after the start
    got = _feed(terms, creep)
    # its start is a velocity step of 0.25 rad/s² in one period, below the 5 rad/s² gate
    assert got == [[3, 4, 5]] * len(creep)
    fast = _feed(_terms(excitation_acc=5.0), [0.5 * 20.0 * (T * k) ** 2 for k in range(1, 30)])
    assert fast == [None] * 29  # 20 rad/s² > 5: every update full
    with pytest.raises(ConfigError, match="excitation_acc"):
        _terms(excitation_acc=-1.0)
