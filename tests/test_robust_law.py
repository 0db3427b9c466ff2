"""The adaptive law on a real encoder and a real load (issue 17 item 3, docs/robust_law.md).

Seeded ``hil sim`` runs of tools/robust_law_scenarios.py: the demo's law (DMB1045 with
friction and current lag, over the wire, T = 2 ms, n = 2) started from the nominal model,
with encoder noise of σ counts on the law's measurement (the record stays on the true
position), a load torque at rest, 0.01 rad moves, a creep, a payload change mid-run. Each
test bounds the robust estimator (:data:`hil.adaptive.options.ROBUST_OPTIONS`) or the robust
law (that estimator with the feedback design :data:`hil.adaptive.options.ROBUST_FEEDBACK`)
and, where the law before it failed, shows that it did (the same run with the
configuration's own estimator and feedback). The bounds are the measured figures of
docs/robust_law.md with a margin; the targets of the issue that are not met are listed
there, not asserted here.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from hil.adaptive.options import ROBUST_FEEDBACK, ROBUST_OPTIONS, EstimatorOptions
from hil.batch.simulate import scalar_summary, simulate_batch
from hil.batch.support import batch_support
from hil.build.config import load_config, parse_config
from hil.build.law import build_law
from hil.config.run import RunConfig
from hil.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent


def _tool(name: str = "robust_law_scenarios") -> ModuleType:
    path = ROOT / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


TOOL = _tool()
_RUNS: dict[tuple[str, str, int], dict[str, Any]] = {}


def fig(name: str, robust: bool = True, seed: int = 1, law: str | None = None) -> dict[str, Any]:
    """The figures of one scenario (cached: every run is deterministic). ``law``: "before"
    (the file as it is), "estimator" (ROBUST_OPTIONS on the file's feedback; ``robust``
    True picks it), "robust" (ROBUST_OPTIONS and ROBUST_FEEDBACK), "pid" (the nominal PID)."""
    kind = law or ("estimator" if robust else "before")
    key = (name, kind, seed)
    if key not in _RUNS:
        sc = dataclasses.replace(TOOL.BY_NAME[name], seed=seed)
        if kind == "robust":
            _RUNS[key] = TOOL.robust(sc)
        elif kind == "pid":
            _RUNS[key] = TOOL.run(sc, base=TOOL.PID)
        else:
            _RUNS[key] = TOOL.run(sc, estimator=ROBUST_OPTIONS if kind == "estimator" else None)
        assert not _RUNS[key]["diverged"]
    return _RUNS[key]


def test_noise_free_moves_keep_the_encoder_resolution_at_rest() -> None:
    before, after = fig("moves", robust=False), fig("moves")
    assert after["rest_counts"] <= 2.0
    assert after["rms_rad"] <= before["rms_rad"]  # 6.7e-6 against 8.5e-6 rad
    assert abs(after["inertia_ratio"] - 1.0) <= 0.01


def test_load_torque_at_rest_is_taken_up_and_not_absorbed_by_the_inertia() -> None:
    before, after = fig("load_0.5nm", robust=False), fig("load_0.5nm")
    assert before["inertia_ratio"] > 1.5 and before["rest_counts"] > 30  # the failure (issue)
    assert abs(after["inertia_ratio"] - 1.0) <= 0.1
    assert after["rest_counts"] <= 12.0  # 10 counts: stiction-held, docs/robust_law.md
    assert after["rms_rad"] < 0.5 * before["rms_rad"]


def test_small_moves_and_creep_leave_the_inertia_estimate_alone() -> None:
    for name in ("small_moves", "small_moves_s1"):
        assert fig(name, robust=False)["inertia_ratio"] > 1.5  # the drift of the issue
        assert abs(fig(name)["inertia_ratio"] - 1.0) <= 0.01
    before, creep = fig("creep", robust=False), fig("creep")
    assert abs(creep["inertia_ratio"] - 1.0) <= 0.05
    assert creep["rest_counts"] < before["rest_counts"]
    assert creep["peak_torque_nm"] < 2.0  # the move after the creep: no hunting at 7 N·m


@pytest.mark.parametrize("name", ["payload_0.3x", "payload_5x", "payload_5x_s1"])
def test_payload_change_is_learned_within_a_second(name: str) -> None:
    before, after = fig(name, robust=False), fig(name)
    assert before["recovery_s"] > 1.4  # λ1 = 1: seconds, or never
    assert after["recovery_s"] <= 1.0
    assert abs(after["inertia_ratio"] - 1.0) <= 0.1


def test_inertia_estimate_within_ten_percent_at_the_end_of_every_scenario() -> None:
    """Issue 17's drift target, σ <= 1 count (σ = 2 as well, on these runs)."""
    for sc in TOOL.SCENARIOS:
        assert abs(fig(sc.name)["inertia_ratio"] - 1.0) <= 0.1, sc.name


def test_encoder_noise_is_not_chased() -> None:
    for seed in (1, 2, 3):
        before, after = fig("moves_s1", robust=False, seed=seed), fig("moves_s1", seed=seed)
        assert after["rms_rad"] < 0.75 * before["rms_rad"]
        assert after["rest_counts"] < before["rest_counts"]
        assert abs(after["inertia_ratio"] - 1.0) <= 0.05  # the law before: 20-30 % high
        assert after["peak_torque_nm"] < 3.0
    for name in ("load_0.5nm_s1", "small_moves_s1", "creep_s1"):
        assert fig(name)["rms_rad"] < fig(name, robust=False)["rms_rad"]


def test_two_counts_of_noise_do_not_destabilise_the_law() -> None:
    f = fig("moves_s2")
    assert f["rms_rad"] < 1e-4 and f["peak_torque_nm"] < 5.0


def test_long_rest_leaves_the_covariance_as_it_was() -> None:
    """No windup: λ1 < 1 forgets only on exciting data; a 6 s rest changes neither P nor b̂."""
    import tempfile

    from hil.build.law import build_law
    from hil.offline.sim import simulate

    sc = dataclasses.replace(TOOL.BY_NAME["moves"], overrides={
        "reference": {"dwell_s": 6.0}, "sim": {"duration_s": 7.0}})
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TOOL.scenario_config(sc, estimator=ROBUST_OPTIONS, workdir=Path(tmp))
        res = simulate(cfg, law=TOOL.NoisyMeasurement(build_law(cfg), 1.0, 3))
    T = cfg.control.period_s
    i0, i1 = math.ceil(1.0 / T), math.ceil(6.5 / T)  # the move ends at 0.7 s
    assert res.trace_p[i0] == res.trace_p[i1]
    assert res.theta[i0][2] == res.theta[i1][2]  # b̂ (θ: a_1, a_2, b_0, loads)
    assert res.theta[i0][3] != res.theta[i1][3]  # the bias is what keeps learning


def test_robust_options_run_on_the_scalar_law_in_batches() -> None:
    """The batched kernels do not mirror the options: such a case falls back to the scalar
    simulator (and gives its summary); at their defaults the kernel still runs it."""
    cfg = load_config(ROOT / "examples" / "dd_motor_mracs.toml").with_duration(0.5)
    key, why, _ = batch_support(cfg)
    assert key is not None, why
    for name, value in ROBUST_OPTIONS.items():
        if name == "lambda1" or value == getattr(EstimatorOptions(), name):
            continue  # forgetting predates the issue (the kernel mirrors it); a default
        other = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator,
                                                                       **{name: value}))
        key, why, _ = batch_support(other)
        assert key is None and name in why
    robust = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator,
                                                                    **ROBUST_OPTIONS))
    results = simulate_batch([robust] * 4, min_group=2)
    assert {r.kernel for r in results} == {"scalar"}
    assert results[0].summary == scalar_summary(robust)


# ---------------------------------------------------------------------------- the feedback


def _law_config(path: str = "examples/compare/adaptive_move.toml", **mracs: Any) -> RunConfig:
    """The configuration ``path`` with ``[control.mracs]`` fields replaced."""
    cfg = load_config(ROOT / path)
    mc = cfg.control.mracs
    assert mc is not None
    return dataclasses.replace(cfg, control=dataclasses.replace(
        cfg.control, mracs=dataclasses.replace(mc, **mracs)))


def _poly_eval(p: list[float], z_inv: float) -> float:
    return sum(c * z_inv**k for k, c in enumerate(p))


@pytest.mark.parametrize("fields", [
    dict(ROBUST_FEEDBACK),
    {"rolloff": 2, "observer": (1.0, -1.2, 0.36)},
    {"observer": (1.0, -0.7)},
    {"integral": True, "observer": (1.0, -1.2, 0.36)},
    {"integral": True, "rolloff": 1, "observer": (1.0, -1.8, 1.08, -0.216)},
])
def test_feedback_design_places_the_poles_at_a_star_times_the_observer(
    fields: dict[str, Any],
) -> None:
    """Â L + z^-d D̂ = A* A_o with L = H_R L', D̂ = H_S D': D̂ vanishes at z = -1 (roll-off),
    L at z = 1 (integral action), and the reference term is A* A_o (exact model following)."""
    cfg = _law_config(**fields)
    law = build_law(cfg)
    ell, dd = law.diophantine  # type: ignore[attr-defined]
    a_hat = [1.0, *law.theta[:2]]  # type: ignore[attr-defined]
    d = cfg.control.delay_periods
    lhs = np.convolve(a_hat, ell)
    lhs = np.pad(lhs, (0, max(0, len(dd) + d - len(lhs))))
    lhs[d : d + len(dd)] += dd
    target = np.convolve(cfg.control.mracs.a_star, fields.get("observer", (1.0,)))  # type: ignore[union-attr]
    assert np.allclose(lhs[: len(target)], target, atol=1e-9)
    assert np.allclose(lhs[len(target):], 0.0, atol=1e-9)
    assert law._ref_poly == pytest.approx(list(target))  # type: ignore[attr-defined]
    rolloff = fields.get("rolloff", 0)
    if rolloff:
        assert abs(_poly_eval(dd, -1.0)) < 1e-9  # no noise gain at f_s / 2
        if rolloff == 2:  # a double zero: the derivative vanishes there too
            assert abs(sum(k * c * (-1.0) ** (k - 1) for k, c in enumerate(dd))) < 1e-9
    else:
        assert abs(_poly_eval(dd, -1.0)) > 1e-3
    assert (abs(_poly_eval(ell, 1.0)) < 1e-12) == bool(fields.get("integral"))
    assert law.generated  # type: ignore[attr-defined]  # issue 18: test_perf_equivalence


def test_feedback_defaults_are_eq_44_as_printed_and_keep_the_generated_step() -> None:
    """The options at their defaults, given explicitly: the generated step, bit for bit the
    law without them; any of them on: the generated step too, the generic code's floats
    (issue 18; the long runs are in tests/test_perf_equivalence.py)."""
    path = "examples/dd_motor_mracs.toml"
    plain = build_law(load_config(ROOT / path))
    explicit = build_law(_law_config(path, observer=(1.0,), rolloff=0, integral=False))
    assert plain.generated and explicit.generated  # type: ignore[attr-defined]
    rng = np.random.default_rng(7)
    for i in range(300):
        y, ym = 1e-3 * rng.standard_normal(), 0.1 * math.sin(0.05 * i)
        assert plain.step_list(y, ym) == explicit.step_list(y, ym)
    for fields in ({"rolloff": 1}, {"observer": (1.0, -0.5), "rolloff": 1}, {"integral": True}):
        fast = build_law(_law_config(path, **fields))
        ref = build_law(_law_config(path, **fields))
        ref.use_generated(False)  # type: ignore[attr-defined]
        assert fast.generated and not ref.generated  # type: ignore[attr-defined]
        for i in range(300):
            y, ym = 1e-3 * rng.standard_normal(), 0.1 * math.sin(0.05 * i)
            assert fast.step_list(y, ym) == ref.step_list(y, ym)


@pytest.mark.parametrize(("fields", "words"), [
    ({"observer": (1.0, -1.5)}, "observer: must be stable"),
    ({"observer": (0.5, -0.1)}, "observer: must be monic"),
    ({"observer": (1.0, -0.5, 0.06, 0.0, 0.0), "rolloff": 1, "integral": False,
      "a_star": (1.0, -1.2, 0.36, 0.0)}, None),
    ({"observer": (1.0, -2.0, 1.5, -0.5, 0.0625)}, "at most"),
])
def test_feedback_options_are_checked(fields: dict[str, Any], words: str | None) -> None:
    cfg = _law_config(**fields)
    if words is None:  # trailing zeros are dropped: degree 2 + 2 fits with a roll-off
        build_law(cfg)
        return
    with pytest.raises(ConfigError, match=words):
        build_law(cfg)


def test_rolloff_out_of_range_is_a_config_error() -> None:
    import tomllib

    from hil.build.config import parse_config

    doc = tomllib.loads((ROOT / "examples" / "compare" / "adaptive_move.toml").read_text())
    doc["control"]["mracs"]["rolloff"] = 3
    with pytest.raises(ConfigError, match="rolloff"):
        parse_config(doc)


def test_bias_and_integrator_hand_over_without_a_bump() -> None:
    """Moving τ̂_b by Δ moves the integrator's torque by −Δ: the same input as without the
    change. Without integral action the input moves by −Δ (the cancelling torque)."""
    for integral, bump in ((True, 0.0), (False, -0.05)):
        fb = dict(ROBUST_FEEDBACK, integral=integral)
        if not integral:
            fb["observer"] = [1.0, -1.2, 0.36]
        cfg = _law_config(**fb)
        laws = [build_law(cfg), build_law(cfg)]
        rng = np.random.default_rng(4)
        for i in range(60):
            y, ym = 1e-4 * rng.standard_normal(), 1e-3 * min(i, 30) / 30
            for law in laws:
                law.step_list(y, ym)
        moved = laws[1]
        rls = moved.rls  # type: ignore[attr-defined]
        names = moved.parameter_names  # type: ignore[attr-defined]
        th = list(rls.theta)
        k = names.index("bias")
        beta = th[2]  # shared b: β = b̂_0 (estimator coordinates)
        th[k] += beta * 0.05  # τ̂_b + 0.05 N·m
        rls.theta = th
        for law in laws:
            law.hold_adaptation = True  # type: ignore[attr-defined]
        u0, u1 = (law.step_list(2e-5, 1e-3) for law in laws)
        assert np.allclose(np.subtract(u1, u0), bump, atol=1e-9), (integral, u0, u1)


def test_lost_measurement_with_the_robust_feedback_predicts_and_skips() -> None:
    """step_missing on the general design: the model's prediction replaces y, the next nd
    updates are skipped, and the torques stay within 0.03 N·m of the clean run's."""
    cfg = _law_config(**ROBUST_FEEDBACK)
    clean, lossy = build_law(cfg), build_law(cfg)
    from hil.offline.sim import simulate

    res = simulate(cfg.with_duration(0.3))  # a measured trajectory to replay
    worst = 0.0
    for i, (y, ym) in enumerate(zip(res.y, res.y_m, strict=True)):
        ahead = float(res.y_m[min(i + cfg.control.delay_periods, len(res.y_m) - 1)])
        a = clean.step_list(float(y), ahead)
        if i == 100:
            b = lossy.step_missing(float(y), ahead)  # type: ignore[attr-defined]
            assert lossy._skip_updates == 2  # type: ignore[attr-defined]
        else:
            b = lossy.step_list(float(y), ahead)
        assert np.all(np.isfinite(b))
        worst = max(worst, float(np.max(np.abs(np.subtract(a, b)))))
        del ym
    assert lossy.predicted_steps == 1  # type: ignore[attr-defined]
    assert worst <= 0.03  # N·m (0.012 measured; before step_missing: a 20 N·m kick)
    assert worst > 0.0  # the lost period did change something


def test_robust_feedback_runs_on_the_scalar_law_in_batches() -> None:
    """The batched kernels do not mirror observer, rolloff, integral: a case with any of them
    falls back to the scalar simulator, and gives its summary."""
    for name, value in ROBUST_FEEDBACK.items():
        other = _law_config(**{name: tuple(value) if isinstance(value, list) else value})
        key, why, _ = batch_support(other.with_duration(0.3))
        assert key is None and name in why
    robust = _law_config(**{k: tuple(v) if isinstance(v, list) else v
                            for k, v in ROBUST_FEEDBACK.items()}).with_duration(0.3)
    results = simulate_batch([robust] * 3, min_group=2)
    assert {r.kernel for r in results} == {"scalar"}
    assert results[0].summary == scalar_summary(robust)


# ---------------------------------------------------------------------- the robust law


def test_torque_step_at_one_count_of_noise_is_within_twice_the_pids() -> None:
    """Issue 17: torque step RMS <= 2x the PID's at σ = 1 (0.051-0.053 against 0.027 N·m);
    the robust estimator alone: 0.48 (18x). RMS and rest improve with it."""
    for seed in (1, 2, 3):
        law, pid = fig("moves_s1", law="robust", seed=seed), fig("moves_s1", law="pid", seed=seed)
        est = fig("moves_s1", seed=seed)
        assert law["torque_step_rms_nm"] <= 2.0 * pid["torque_step_rms_nm"], seed
        assert est["torque_step_rms_nm"] > 10.0 * pid["torque_step_rms_nm"]  # the estimator's
        assert law["rms_rad"] < est["rms_rad"] and law["rest_counts"] <= 3.0, seed
        assert abs(law["inertia_ratio"] - 1.0) <= 0.05
    quiet = fig("moves", law="robust")
    assert quiet["torque_step_rms_nm"] < 0.25 * fig("moves", robust=False)["torque_step_rms_nm"]
    assert quiet["rms_rad"] < fig("moves", law="pid")["rms_rad"] and quiet["rest_counts"] <= 2.0


def test_load_torque_at_rest_is_held_by_the_integrator() -> None:
    """Issue 17: 0.5 N·m at rest, <= 2 counts noise-free (1.2; the estimator alone: 10, the
    law before: 37); at σ = 1 2.8, 3.2, 2.0 counts for seeds 1-3 (the target is 3: seed 2
    misses it by 0.2 since ``friction_stop_ratio``, which took it from 2.2, a trade written
    in docs/robust_law.md; seed 4: 7.8; the estimator alone: 26)."""
    law = fig("load_0.5nm", law="robust")
    assert law["rest_counts"] <= 2.0 < fig("load_0.5nm")["rest_counts"] / 4
    assert abs(law["inertia_ratio"] - 1.0) <= 0.1
    for seed in (1, 2, 3):
        assert fig("load_0.5nm_s1", law="robust", seed=seed)["rest_counts"] <= 3.5


@pytest.mark.parametrize("name", ["payload_0.3x", "payload_5x", "payload_0.3x_s1",
                                  "payload_5x_s1"])
def test_robust_law_payload_recovery_and_rest(name: str) -> None:
    f = fig(name, law="robust")
    assert f["recovery_s"] <= 0.6  # 0.50, 0.10, 0.53, 0.10 s
    # issue 17's rest targets (2 noise-free, 3 at σ = 1), but the 0.3× payload at σ = 1: 4.2
    # counts in the first rest after the change, Ĵ still converging, with the Coulomb
    # compensation on to the move's end (friction_stop_ratio; 3.0 without it): not met
    limit = {"payload_0.3x_s1": 4.5}.get(name, 2.0 if "_s1" not in name else 3.0)
    assert f["rest_counts"] <= limit
    assert abs(f["inertia_ratio"] - 1.0) <= 0.1


def test_robust_law_learns_the_0_3x_payload_at_one_count_within_a_second() -> None:
    """Issue 17: within 10 % in <= 1 s at σ = 1 (0.46-0.52 s, seeds 1-5; the robust
    estimator alone: 2.1 s, the law before: never)."""
    for seed in (1, 2, 3, 4, 5):
        assert fig("payload_0.3x_s1", law="robust", seed=seed)["recovery_s"] <= 1.0, seed
    assert fig("payload_0.3x_s1")["recovery_s"] > 1.0


def test_robust_law_keeps_the_inertia_within_ten_percent_everywhere() -> None:
    for sc in TOOL.SCENARIOS:
        assert abs(fig(sc.name, law="robust")["inertia_ratio"] - 1.0) <= 0.1, sc.name


def test_robust_law_over_a_long_rest_changes_no_estimate() -> None:
    """With integral action the rest is the integrator's: θ and P stay as they are over a
    6 s rest at σ = 1 (no load-only updates that would learn the stiction as a bias)."""
    import tempfile

    from hil.offline.sim import simulate

    sc = dataclasses.replace(TOOL.BY_NAME["moves"], overrides={
        "reference": {"dwell_s": 6.0}, "sim": {"duration_s": 7.0}})
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TOOL.scenario_config(sc, estimator=TOOL.ROBUST_LAW_ESTIMATOR, workdir=Path(tmp),
                                   feedback=ROBUST_FEEDBACK)
        res = simulate(cfg, law=TOOL.NoisyMeasurement(build_law(cfg), 1.0, 3))
    T = cfg.control.period_s
    i0, i1 = math.ceil(1.0 / T), math.ceil(6.5 / T)
    assert res.trace_p[i0] == res.trace_p[i1]
    assert list(res.theta[i0]) == list(res.theta[i1])
    err = (res.y - res.y_m)[i0:i1] / TOOL.RAD_PER_COUNT
    assert np.max(np.abs(err)) <= 3.5  # the integrator holds it (3.2 counts, 30 s: the same)


def test_the_shipped_robust_example_is_the_robust_law() -> None:
    """examples/dd_motor_robust_law.toml is the tool's robust law (no drift between them):
    the same configuration, field by field, as adaptive_move.toml with the constants merged,
    and its run gives the robust row of the table."""
    shipped = load_config(ROOT / "examples" / "dd_motor_robust_law.toml")
    built = TOOL.scenario_config(TOOL.BY_NAME["moves"], estimator=TOOL.ROBUST_LAW_ESTIMATOR,
                                 feedback=ROBUST_FEEDBACK)
    assert shipped.to_dict() | {"source": ""} == built.to_dict() | {"source": ""}
    from hil.offline.sim import simulate

    f = TOOL.figures(shipped, simulate(shipped))
    assert f == fig("moves", law="robust")


# ------------------------------------------------ the velocity gate and the stopping width


def _robust_run(sc: Any, **changes: Any) -> dict[str, Any]:
    """The robust law on ``sc`` with ``[estimator]`` / ``[control.mracs]`` fields changed
    (``friction_stop_ratio`` goes to the feedback, every other field to the estimator)."""
    fb = dict(ROBUST_FEEDBACK)
    est = dict(TOOL.ROBUST_LAW_ESTIMATOR)
    for k, v in changes.items():
        (fb if k == "friction_stop_ratio" else est)[k] = v
    f: dict[str, Any] = TOOL.run(sc, estimator=est, feedback=fb)
    assert not f["diverged"]
    return f


@pytest.mark.parametrize(("sigma", "plant"), [(0.0, {}), (1.0, {}),
                                              (0.0, {"inertia_factor": 0.5,
                                                     "friction_factor": 2.0})])
def test_velocity_gate_keeps_the_step_sine_start_and_reversals_out_of_the_estimate(
    sigma: float, plant: dict[str, float]
) -> None:
    """The step + sine of tools/robustness.py: at the step's start and at every reversal the
    acceleration is large while the velocity passes zero (stiction, the friction's sign
    change). Without the velocity gate the full updates there teach the inertia the
    friction's error; with it (ROBUST_GATE) the RMS is 2.3-2.6× lower: 4.7e-5 against
    1.09e-4 rad, 4.3e-5 against 1.13e-4 at σ = 1, 8.8e-5 against 1.34e-4 on J×0.5, f×2."""
    step_sine = _tool("robustness").REFERENCES["step_sine"]
    sc = TOOL.Scenario("step_sine", {"plant": plant}, sigma_counts=sigma, reference=step_sine)
    gated, ungated = _robust_run(sc), _robust_run(sc, excitation_velocity=0.0)
    assert gated["rms_rad"] < 0.75 * ungated["rms_rad"]
    assert abs(gated["inertia_ratio"] - 1.0) <= 0.07  # 1.059, 0.989, 1.038


def test_velocity_gate_holds_updates_for_its_window() -> None:
    """LoadTerms.free_entries: none (the empty list) within ``excitation_hold`` periods of
    |ẏ_m| below ``excitation_velocity``, all (None) after; the gate off at 0."""
    from hil.adaptive.friction import LoadTerms

    def terms(v_min: float, hold: int) -> LoadTerms:
        return LoadTerms(["bias", "coulomb"], period_s=0.002, delay_periods=2,
                         bl_norm=[[1.0]], friction_velocity=0.003,
                         excitation_velocity=v_min, excitation_hold=hold)

    lt = terms(0.03, 3)
    theta = [0.0, 0.0, 40.0, 0.0, -10.0]
    ym = [0.0, 0.0]
    seen = []
    for k in range(12):  # at rest for 4 periods, then 0.1 rad/s
        if k >= 4:
            ym = [ym[0] + 0.1 * 0.002, ym[0]]
        lt.torque(theta, 2, 3, True, ym)
        seen.append(lt.free_entries(3))
    # a window of 3 periods: the last slow one and the 2 after it
    assert seen[:6] == [[]] * 6
    assert seen[6:] == [None] * 6
    off = terms(0.0, 3)
    off.torque(theta, 2, 3, True, [0.0, 0.0])
    assert off.free_entries(3) is None
    for bad in ({"excitation_velocity": -1.0}, {"excitation_velocity": math.inf},
                {"excitation_hold": 0}):
        with pytest.raises(ConfigError):
            LoadTerms(["bias"], period_s=0.002, delay_periods=2, bl_norm=[[1.0]],
                      friction_velocity=0.003, **bad)  # type: ignore[arg-type]


def test_stopping_width_brings_small_moves_to_the_target() -> None:
    """friction_stop_ratio 0.3 (ROBUST_FEEDBACK): the Coulomb compensation stays on while
    the reference slows to its stop; with the full width a 0.01 rad move stopped 5 counts
    short (friction held the shaft before the integrator broke it free). Noise-free rest:
    0.01 rad moves 1.0 counts (5.0 at ratio 1); at σ = 1 2.0 (8.0). The creep (a constant
    0.5 mrad/s, sampled: its rounding jitter is no slowing down, hil.adaptive.friction.SLOWING)
    keeps the full width: the same run, the same torque steps, as at ratio 1."""
    small, creep = TOOL.BY_NAME["small_moves"], TOOL.BY_NAME["creep"]
    assert fig("small_moves", law="robust")["rest_counts"] <= 1.5
    assert _robust_run(small, friction_stop_ratio=1.0)["rest_counts"] > 4.0
    full = _robust_run(creep, friction_stop_ratio=1.0)
    assert fig("creep", law="robust")["torque_step_rms_nm"] <= 1.05 * full["torque_step_rms_nm"]
    assert fig("small_moves_s1", law="robust")["rest_counts"] <= 3.0
    assert fig("small_moves_s1", law="robust")["rest_counts"] < _robust_run(
        TOOL.BY_NAME["small_moves_s1"], friction_stop_ratio=1.0)["rest_counts"] - 3.0


@pytest.mark.parametrize("value", [0.0, -0.3, 1.5])
def test_friction_stop_ratio_out_of_range_is_a_config_error(value: float) -> None:
    with pytest.raises(ConfigError, match="friction_stop_ratio"):
        build_law(_law_config(friction_stop_ratio=value))
    import tomllib

    doc = tomllib.loads((ROOT / "examples" / "compare" / "adaptive_move.toml").read_text())
    doc["control"]["mracs"]["friction_stop_ratio"] = value
    with pytest.raises(ConfigError, match="friction_stop_ratio"):
        parse_config(doc)
