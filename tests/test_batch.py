"""Batched simulation (hil.batch.simulate) equals the scalar ``hil sim`` run of every case.

Each case below is run once through :func:`hil.batch.simulate.simulate_batch` (all together, so
cases
of one structure share a kernel and stop on their own) and once through the scalar simulator;
every field of the ``hil sim --json`` summary must agree to 1e-12 relative (the kernel repeats
the scalar floating-point operations, so in practice they are identical). The cases cover
every law the kernel supports (adaptive MRACS with RLS, fixed MRACS, PID) in the direct and the
wire timing models, and the paths that matter: adapting every period, the dead zone, forgetting
with the covariance band, saturation, divergence of y and of u, load-inertia and torque steps,
encoder and output noise, and a case whose scalar run raises.
"""

from __future__ import annotations

import copy
import math
import os
import tomllib
from pathlib import Path
from typing import Any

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
]


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))
    return bool(a == b) and type(a) is type(b)


def _run_all(jit: bool) -> dict[str, Any]:
    cfgs = [_cfg(name, over) for _, name, over in CASES]
    old = os.environ.get("HIL_BATCH_JIT")
    os.environ["HIL_BATCH_JIT"] = "1" if jit else "0"
    try:
        res = simulate_batch(cfgs, min_group=1)
    finally:
        if old is None:
            del os.environ["HIL_BATCH_JIT"]
        else:
            os.environ["HIL_BATCH_JIT"] = old
    return {label: (cfg, r) for (label, _, _), cfg, r in zip(CASES, cfgs, res, strict=True)}


@pytest.fixture(scope="module")
def batched() -> dict[str, Any]:
    """Every case through the numpy kernel."""
    return _run_all(jit=False)


@pytest.fixture(scope="module")
def batched_jit() -> dict[str, Any]:
    """Every case through the compiled kernel where it applies (numba installed)."""
    if not batch_jit.available() and "HIL_BATCH_JIT" not in os.environ:
        pytest.skip("numba is not installed (pip install 'hil[fast]')")
    return _run_all(jit=True)


def _check_equal(cfg: RunConfig, res: Any) -> None:
    assert res.kernel == "batched", res.fallback
    assert res.error == ""
    scalar = scalar_summary(cfg)
    assert set(res.summary) == set(scalar)
    bad = {k: (scalar[k], res.summary[k]) for k in scalar if not _close(scalar[k], res.summary[k])}
    assert not bad


@pytest.mark.parametrize("label", [c[0] for c in CASES])
def test_batched_equals_scalar(batched: dict[str, Any], label: str) -> None:
    _check_equal(*batched[label])


@pytest.mark.parametrize("label", [c[0] for c in CASES])
def test_compiled_batch_equals_scalar(batched_jit: dict[str, Any], label: str) -> None:
    _check_equal(*batched_jit[label])


def test_the_cases_reach_the_paths_they_name(batched: dict[str, Any]) -> None:
    """Without this the equality above could be of cases that never diverge, saturate..."""
    s = {label: res.summary for label, (_, res) in batched.items()}
    assert s["mracs y diverges"]["diverged"] and "max_abs_y" in s["mracs y diverges"]["divergence"]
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
    lti = parse_config(
        tomllib.loads((EX / "mizuno_sec6_n2.toml").read_text()) | {"sim": {"duration_s": 3.0}},
        base_dir=EX,
    )
    res = simulate_batch([lti], min_group=1)[0]
    assert res.kernel == "scalar" and "LTI" in res.fallback
    assert _close(res.summary, scalar_summary(lti)) or res.summary == scalar_summary(lti)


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
