"""Batched simulation (hil.batch.simulate) equals the scalar ``hil sim`` run of every case.

Each case below is run once through :func:`hil.batch.simulate.simulate_batch` (all together, so
cases
of one structure share a kernel and stop on their own) and once through the scalar simulator;
every field of the ``hil sim --json`` summary must agree to 1e-12 relative (the kernel repeats
the scalar floating-point operations, so in practice they are identical) and each must have
run on the compiled kernel (``path``). The cases cover every law and plant the kernel supports
(adaptive MRACS with RLS, fixed MRACS, with and without the load terms and one shared B_N, the
PID; the DD motor and coefficient plants with m = 1) in the direct and the wire timing models,
and the paths that matter: adapting every period, the dead zone, forgetting with the
covariance band, saturation, divergence of y and of u, load-inertia and torque steps, encoder
and output noise, the error at rest after moves, the sliding gate, and a case whose scalar
run raises.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.batch import jit as batch_jit
from hil.batch.simulate import flat_config, scalar_summary, simulate_batch
from hil.batch.support import unknown_fields
from hil.build.config import parse_config
from hil.build.law import build_law
from hil.config.run import RunConfig
from hil.offline.sim import simulate
from hil.sweep.spec import set_dotted

EX = Path(__file__).resolve().parent.parent / "examples"


def _cfg(name: str, over: dict[str, Any]) -> RunConfig:
    data = tomllib.loads((EX / name).read_text())
    data = copy.deepcopy(data)
    for key, value in over.items():
        set_dotted(data, key, value)
    return parse_config(data, source=f"{name} {over}", base_dir=EX)


SHORT = {"sim.duration_s": 1.5, "sim.metric_start_s": 0.3}
MR = "dd_motor_mracs.toml"
ROB = "dd_motor_robust_adaptive.toml"
FIX = "dd_motor_robust_mracs_fixed.toml"
PID = "dd_motor_robust_pid.toml"
WIRE = "dd_motor_wire.toml"
ROB_SHORT = {"sim.duration_s": 1.5, "sim.metric_start_s": 0.3, "disturbance.load_step_at_s": 0.6}
CMP = EX / "compare"  # the comparison's laws (examples/compare/)
CMP_ADA = str(CMP / "adaptive_step_sine.toml")
CMP_FIX = str(CMP / "mracs_fixed_step_sine.toml")
CMP_PID = str(CMP / "pid_robust_step_sine.toml")
MZ2 = "mizuno_sec6_n2.toml"
MZ3 = "mizuno_sec6_n3.toml"
MZ_SHORT = {"sim.duration_s": 12.0, "sim.metric_start_s": 2.0}
MOVE = {"kind": "move", "move_time_s": 0.3, "dwell_s": 0.4, "amplitude": 0.5, "units": "rad"}

CASES: list[tuple[str, str, dict[str, Any]]] = [
    ("mracs adapting every period", MR, {**SHORT, "estimator.dead_zone": 0.0}),
    ("mracs dead zone", MR, {**SHORT, "estimator.dead_zone": 2e-5}),
    ("mracs wide dead zone", MR, {**SHORT, "estimator.dead_zone": 1e-3}),
    ("mracs forgetting + band, wire", ROB, ROB_SHORT),
    ("mracs wire, inertia step 3x at 0", WIRE, {**SHORT, "disturbance.load_step_at_s": 0.0,
                                                "disturbance.load_inertia_factor": 3.0}),
    ("mracs torque step + encoder noise, wire", WIRE, {
        **SHORT, "disturbance.torque_nm": 2.0, "disturbance.torque_at_s": 0.7,
        "disturbance.output_noise_std": 2e-5, "sim.seed": 7}),
    ("mracs output noise, no friction, no lag", MR, {
        **SHORT, "disturbance.output_noise_std": 1e-5, "sim.seed": 3, "plant.friction": False,
        "plant.current_lag": False}),
    ("mracs plant set: inertia 3x, friction 2x", MR, {
        **SHORT, "plant.inertia_factor": 3.0, "plant.friction_factor": 2.0}),
    ("mracs plant set: inertia 0.5x, no friction, wire", WIRE, {
        **SHORT, "plant.inertia_factor": 0.5, "plant.friction_factor": 0.0}),
    ("mracs saturating", MR, {**SHORT, "control.torque_limit_nm": 0.3,
                              "estimator.dead_zone": 0.0}),
    ("mracs y diverges", MR, {**SHORT, "sim.max_abs_y": 0.3}),
    # a reference the torque limit cannot follow: the real-time loop's tracking-error limit
    ("mracs beyond the loop's divergence limit", MR, {**SHORT, "reference.amplitude": 50.0}),
    ("pid beyond the loop's divergence limit", PID, {**SHORT, "reference.amplitude": 50.0}),
    ("mracs u diverges", MR, {**SHORT, "sim.max_abs_u": 0.5}),
    ("mracs wrong start, lambda1", MR, {**SHORT, "estimator.theta0_scale": 0.1,
                                        "estimator.lambda1": 0.98, "estimator.trace_max": 10.0}),
    ("mracs short run", MR, {"sim.duration_s": 0.7, "sim.metric_start_s": 0.1}),
    ("mracs encoder in the direct model + noise", MR, {
        **SHORT, "sim.quantize_encoder": True, "disturbance.output_noise_std": 2e-5}),
    ("mracs diagonal P(0), dc-matched fit", MR, {
        **SHORT, "estimator.p0": [1.0, 1.0, 0.05, 0.05], "estimator.theta0": "dc_matched"}),
    ("mracs band reset, explicit theta0", MR, {
        **SHORT, "estimator.trace_min": 0.3, "estimator.band_policy": "reset",
        "estimator.theta0": [-2.0, 1.0, 20.0, 20.0]}),
    ("fixed mracs, wire", FIX, ROB_SHORT),
    ("fixed mracs direct", MR, {**SHORT, "estimator.adaptive": False}),
    ("pid wire", PID, ROB_SHORT),
    ("pid back-calculation saturating", PID, {
        **ROB_SHORT, "control.pid.ki": 300.0, "control.pid.anti_windup": "back_calculation",
        "control.torque_limit_nm": 0.5}),
    ("pid clamp anti-windup direct", PID, {
        **ROB_SHORT, "sim.wire": False, "control.delay_periods": 1, "control.pid.ki": 300.0,
        "control.torque_limit_nm": 1.0}),
    ("pid diverges", PID, {**ROB_SHORT, "sim.max_abs_u": 0.4}),
    ("pid feedforward, filtered derivative, current timing", PID, {
        **ROB_SHORT, "control.pid.reference_timing": "current",
        "control.pid.derivative_filter_s": 0.004, "control.pid.inertia_ff_kg_m2": 0.023,
        "control.pid.viscous_ff": 0.01, "control.pid.coulomb_ff_nm": 0.3}),
    ("pid explicit gains with integral", PID, {
        **ROB_SHORT, "control.pid.kp": 60.0, "control.pid.kd": 2.0, "control.pid.ki": 300.0}),
    ("mracs move reference (error at rest)", MR, {
        **SHORT, "reference": {"kind": "move", "move_time_s": 0.3, "dwell_s": 0.3,
                               "amplitude": 0.5, "units": "rad"}}),
    ("pid of the comparison (feedforward, current timing), plant set", CMP_PID, {
        **SHORT, "plant.inertia_factor": 0.5, "plant.friction_factor": 0.0}),
    ("pid encoder noise, move reference", PID, {
        **ROB_SHORT, "disturbance.output_noise_std": 2e-5, "sim.seed": 5, "reference": MOVE}),
    # the load terms of the regressor with one shared B_N (the demo's law): compiled only
    ("load terms adaptive, wire, plant set", CMP_ADA, {
        **SHORT, "plant.inertia_factor": 3.0, "plant.friction_factor": 2.0}),
    ("load terms adaptive, move reference (sliding gate)", CMP_ADA, {
        **SHORT, "reference": MOVE}),
    ("load terms adaptive, torque step + encoder noise, scaled theta0", CMP_ADA, {
        **SHORT, "disturbance.torque_nm": 1.5, "disturbance.torque_at_s": 0.6,
        "disturbance.output_noise_std": 2e-5, "sim.seed": 11, "estimator.theta0": "scaled",
        "estimator.theta0_scale": 0.7}),
    ("load terms adaptive, per-term load, inertia step", CMP_ADA, {
        **SHORT, "control.mracs.load_terms": ["coulomb", "viscous"],
        "disturbance.load_step_at_s": 0.5, "disturbance.load_inertia_factor": 2.0,
        "estimator.p0": [1e-06, 1e-06, 10.0, 1.0, 0.01]}),
    ("load terms fixed, wire, plant set", CMP_FIX, {
        **SHORT, "plant.inertia_factor": 7.0, "plant.friction_factor": 1.0}),
    # coefficient (LTI) plants under the MRACS with m = 1 (Mizuno's plant (49)): compiled only
    ("plant (49), n = 2, scaled theta0", MZ2, {**MZ_SHORT, "estimator.theta0_scale": 0.6}),
    ("plant (49), n = 3", MZ3, MZ_SHORT),
    ("plant (49), encoder, output noise, torque step, forgetting", MZ2, {
        **MZ_SHORT, "sim.quantize_encoder": True, "disturbance.output_noise_std": 1e-4,
        "sim.seed": 4, "disturbance.torque_nm": 0.2, "disturbance.torque_at_s": 4.0,
        "estimator.lambda1": 0.995, "estimator.lambda2": 1.0, "estimator.trace_max": 50.0}),
    ("plant (49), dead time, fixed gains", MZ2, {
        **MZ_SHORT, "plant.dead_time_s": 0.045, "control.delay_periods": 2,
        "estimator.adaptive": False}),
    ("plant (49) diverges", MZ2, {**MZ_SHORT, "sim.max_abs_y": 1.05}),
]
#: The cases of the load-term laws.
LOAD_CASES = {label for label, name, _ in CASES if name in (CMP_ADA, CMP_FIX)}


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))
    return bool(a == b) and type(a) is type(b)


@pytest.fixture(scope="module")
def batched() -> dict[str, Any]:
    """Every case through the compiled kernel, all at once (cases of a structure together)."""
    if not batch_jit.available():
        pytest.skip("the compiled batch kernel is off (HIL_BATCH_JIT=0) or numba is missing")
    cfgs = [_cfg(name, over) for _, name, over in CASES]
    res = simulate_batch(cfgs, min_group=1)
    return {label: (cfg, r) for (label, _, _), cfg, r in zip(CASES, cfgs, res, strict=True)}


def _check_equal(cfg: RunConfig, res: Any, path: str) -> None:
    assert res.kernel == "batched", res.fallback
    assert res.path == path  # the implementation the test names really ran
    assert res.error == ""
    scalar = scalar_summary(cfg)
    assert set(res.summary) == set(scalar)
    bad = {k: (scalar[k], res.summary[k]) for k in scalar if not _close(scalar[k], res.summary[k])}
    assert not bad


@pytest.mark.parametrize("label", [c[0] for c in CASES])
def test_batched_equals_scalar(batched: dict[str, Any], label: str) -> None:
    _check_equal(*batched[label], "compiled")


def test_without_the_compiled_kernel_every_case_runs_scalar(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """HIL_BATCH_JIT=0 (or no numba): the scalar simulator runs every case, named as such."""
    monkeypatch.setenv("HIL_BATCH_JIT", "0")
    short = {"sim.duration_s": 0.4, "sim.metric_start_s": 0.1}
    cfgs = [_cfg(MR, short), _cfg(PID, short)]
    res = simulate_batch(cfgs, min_group=1)
    assert [r.kernel for r in res] == ["scalar", "scalar"]
    assert all("HIL_BATCH_JIT=0" in r.fallback and r.path == "" for r in res)
    assert [r.summary for r in res] == [scalar_summary(c) for c in cfgs]


def test_the_cases_reach_the_paths_they_name(batched: dict[str, Any]) -> None:
    """Without this the equality above could be of cases that never diverge, saturate..."""
    s = {label: res.summary for label, (_, res) in batched.items()}
    assert s["mracs y diverges"]["diverged"] and "max_abs_y" in s["mracs y diverges"]["divergence"]
    for label in ("mracs beyond the loop's divergence limit",
                  "pid beyond the loop's divergence limit"):
        assert s[label]["diverged"] and "divergence limit" in s[label]["divergence"], s[label]
    assert s["mracs u diverges"]["diverged"] and "max_abs_u" in s["mracs u diverges"]["divergence"]
    assert s["pid diverges"]["diverged"]
    assert s["mracs saturating"]["max_abs_u"] == 0.3  # the law's limit was reached
    assert s["pid back-calculation saturating"]["max_abs_u"] == 0.5
    assert s["mracs short run"]["periods"] == 350
    assert not s["mracs adapting every period"]["diverged"]

    def rls_counts(label: str) -> Any:
        cfg, _ = batched[label]
        law = build_law(cfg)
        simulate(cfg, law=law, record_estimates=False)
        return law.rls  # type: ignore[attr-defined]

    every = rls_counts("mracs adapting every period")
    # δ = 0: only ε = 0 exactly counts as inside, i.e. at rest before the step at 0.1 s
    assert every.dead_zone_hits <= 50 and every.updates > 700
    dz = rls_counts("mracs dead zone")
    assert 0 < dz.dead_zone_hits < dz.updates
    assert rls_counts("mracs wide dead zone").dead_zone_hits > 0.5 * dz.updates
    assert rls_counts("mracs forgetting + band, wire").band_events > 0
    assert rls_counts("mracs band reset, explicit theta0").band_events > 0
    noisy = s["pid encoder noise, move reference"]
    assert noisy["rest_max_abs_error_counts"] is not None


def test_the_load_term_cases_reach_the_paths_they_name(batched: dict[str, Any]) -> None:
    """The load terms move, the sliding gate closes, the error at rest is scored."""
    s = {label: res.summary for label, (_, res) in batched.items()}
    for label in LOAD_CASES:
        assert len(s[label]["theta_final"]) == len(s[label]["theta_initial"]) > 4
    ada = s["load terms adaptive, wire, plant set"]
    assert ada["theta_final"][-3:] != ada["theta_initial"][-3:]  # the load terms adapted
    fix = s["load terms fixed, wire, plant set"]
    assert fix["theta_final"] == fix["theta_initial"]
    # the sliding gate's condition occurs (hil.adaptive.friction): the shaft still (a step
    # below ε·T) while the reference moves, in some periods, not all
    cfg, _ = batched["load terms adaptive, move reference (sliding gate)"]
    run = simulate(cfg, record_estimates=False)
    step = cfg.control.mracs.friction_velocity * cfg.control.period_s  # type: ignore[union-attr]
    dy = np.abs(np.diff(run.y))
    still = (dy[1:] < step) | (dy[:-1] < step)
    moving = np.abs(np.diff(run.y_m))[1:] > 0.0
    assert 0 < int(np.sum(still & moving)) < len(still)
    assert s["load terms adaptive, move reference (sliding gate)"][
        "rest_max_abs_error_counts"] is not None
    assert s["plant (49) diverges"]["diverged"]
    assert "max_abs_y" in s["plant (49) diverges"]["divergence"]
    assert s["plant (49), dead time, fixed gains"]["input_units"] == "plant input units"
    noisy = s["plant (49), encoder, output noise, torque step, forgetting"]
    assert noisy["theta_final"] != noisy["theta_initial"]


def test_a_case_whose_scalar_run_raises_is_rerun_and_records_it() -> None:
    """θ(0) = 0 with the zero guard off divides by b̂_0 = 0: Python raises; numpy would not."""
    cfg = _cfg(MR, {**SHORT, "estimator.theta0": "zero", "control.mracs.on_unstable_zero": "flag"})
    good = _cfg(MR, SHORT)
    res = simulate_batch([cfg, good], min_group=1)
    with pytest.raises(ZeroDivisionError) as err:
        simulate(cfg)
    assert res[0].summary is None and res[0].kernel == "scalar"
    assert res[0].error == f"ZeroDivisionError: {err.value}"
    assert res[1].kernel == "batched" and res[1].summary is not None


def test_unsupported_configurations_fall_back_to_the_scalar_simulator() -> None:
    for name, why in (("naive_mrac_plant49.toml", "LTI"), ("sogo_without_filter.toml", "LTI")):
        cfg = parse_config(tomllib.loads((EX / name).read_text()) | {"sim": {"duration_s": 12.0}},
                           base_dir=EX)
        res = simulate_batch([cfg], min_group=1)[0]
        assert res.kernel == "scalar" and why in res.fallback
        assert res.summary == scalar_summary(cfg)


def test_small_groups_run_on_the_scalar_simulator() -> None:
    cfgs = [_cfg(MR, {**SHORT, "estimator.theta0_scale": 0.3 + 0.1 * i}) for i in range(3)]
    res = simulate_batch(cfgs, min_group=4)
    assert [r.kernel for r in res] == ["scalar"] * 3 and "group of 3" in res[0].fallback
    assert [r.kernel for r in simulate_batch(cfgs, min_group=3)] == ["batched"] * 3


def test_fields_the_kernel_does_not_know_must_sit_at_their_defaults() -> None:
    cfg = _cfg(MR, SHORT)
    flat = flat_config(cfg)
    assert unknown_fields(cfg, flat) == []
    assert unknown_fields(cfg, {**flat, "control.friction_comp": 0.5}) == [
        "control.friction_comp"
    ]
    assert unknown_fields(cfg, {**flat, "plant.new_thing": True}) == ["plant.new_thing"]


@pytest.mark.parametrize("name", ["dd_robustness.toml", "mizuno49_theta0_mc.toml"])
def test_every_case_of_the_shipped_sweeps_is_batched(name: str) -> None:
    """examples/sweeps/: no case is left to the scalar simulator."""
    if not batch_jit.available():
        pytest.skip("the compiled batch kernel is off (HIL_BATCH_JIT=0) or numba is missing")
    from hil.batch.simulate import batch_support
    from hil.sweep import load_sweep

    spec = load_sweep(EX / "sweeps" / name)
    why = {batch_support(spec.config(c, build=False)[1])[1] for c in range(spec.num_cases)}
    assert why == {""}
