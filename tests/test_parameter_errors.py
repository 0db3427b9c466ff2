"""Bad constructor arguments raise one error type across hil/ and firmware_sim/.

That type is :class:`drivers.errors.ParameterError` (a :class:`~drivers.errors.HilError`
and a ``ValueError``), raised directly or as one of its subclasses (ConfigError,
DesignError, PlantError, TelemetryConfigError), with a message naming the bad argument.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
from collections.abc import Callable
from pathlib import Path

import pytest

from drivers.errors import HilError, ParameterError

ROOT = Path(__file__).resolve().parent.parent


def _bad_calls() -> dict[str, tuple[Callable[[], object], str]]:
    from firmware_sim.cli import make_plant_factory
    from firmware_sim.emulator import Emulator
    from firmware_sim.faults import FaultConfig
    from firmware_sim.firmware import DriveFirmware, OutputEncoder
    from firmware_sim.motor import DMB1045, MotorParams, MotorPlant
    from firmware_sim.plant import LtiPlant
    from hil.adaptive.amf import RelocatedZeroAmf
    from hil.adaptive.baselines import NaiveMrac, PidPositionLaw
    from hil.adaptive.mracs import NDelayMracs
    from hil.adaptive.rls import Rls
    from hil.build.presets import dd_motor
    from hil.design.zero_assignment import ClosedFormInputDifference
    from hil.realtime.controller import Controller
    from hil.telemetry.sinks import MultiSink

    def plant() -> OutputEncoder:
        return OutputEncoder(LtiPlant([1.0], [1.0, 0.0, 0.0], period_s=0.002, n=2))

    law = dd_motor()
    return {
        "mracs_n": (
            lambda: NDelayMracs(
                n=0, delay_periods=1, nd=1, b_l=[], a_star=[1.0], theta0=[0.0, 1.0]
            ),
            "n:",
        ),
        "mracs_omega": (
            lambda: NDelayMracs(
                n=2,
                delay_periods=1,
                nd=1,
                b_l=[[1.0], [1.0]],
                a_star=[1.0, -0.5],
                theta0=[-1.0, 1.0, 1.0],
                omega=(1.0, -2.0, 1.0),
            ),
            "omega",
        ),
        "dd_motor_inertia": (lambda: dd_motor(inertia_kg_m2=-1.0), "inertia_kg_m2"),
        "rls_lambda1": (lambda: Rls([0.0], 1.0, lambda1=2.0), "lambda1"),
        "rls_p0": (lambda: Rls([0.0, 0.0], [1.0, -1.0]), "p0"),
        "amf_nb": (
            lambda: RelocatedZeroAmf(na=2, nb=0, feedback_poles=[0.5, 0.5], theta0=[0.0] * 3),
            "nb",
        ),
        "pid_period": (lambda: PidPositionLaw(period_s=0.0, n=2, kp=1.0, kd=0.1), "period_s"),
        "naive_mrac_a": (lambda: NaiveMrac([2.0, 1.0], [1.0]), "monic"),
        "closed_form_omega": (
            lambda: ClosedFormInputDifference([[1.0], [1.0]], [[0.5], [0.5]], (0.0, 1.0)),
            "omega",
        ),
        "controller_reference": (lambda: Controller(law, []), "reference"),
        "lti_plant_period": (
            lambda: LtiPlant([1.0], [1.0, 0.0], period_s=-1.0, n=1),
            "period_s",
        ),
        "motor_params": (
            lambda: dataclasses.replace(DMB1045, inertia_kgm2=0.0),
            "inertia_kgm2",
        ),
        "motor_plant_n": (lambda: MotorPlant(DMB1045, period_s=0.002, n=0), "n:"),
        "motor_params_type": (lambda: MotorPlant("DMB1045", period_s=0.002, n=2), "params"),  # type: ignore[arg-type]
        "firmware_node_id": (
            lambda: DriveFirmware(
                999, plant(), period_s=0.002, n=2, torque_limit_nm=30.0, watchdog_periods=5
            ),
            "node_id",
        ),
        "firmware_watchdog": (
            lambda: DriveFirmware(
                1, plant(), period_s=0.002, n=2, torque_limit_nm=30.0, watchdog_periods=0
            ),
            "watchdog_periods",
        ),
        "faults_rate": (lambda: FaultConfig(drop_rx=1.5), "drop_rx"),
        "faults_bus_off": (lambda: FaultConfig(bus_off=((2.0, 1.0),)), "bus_off"),
        "emulator_pace": (
            lambda: Emulator(
                None,  # type: ignore[arg-type]  # refused before the bus is touched
                DriveFirmware(
                    1, plant(), period_s=0.002, n=2, torque_limit_nm=30.0, watchdog_periods=5
                ),
                pace="fast",  # type: ignore[arg-type]
            ),
            "pace",
        ),
        "plant_factory_tf": (lambda: make_plant_factory(tf_num=[1.0]), "tf_den"),
        "multisink_empty": (lambda: MultiSink(), "at least one sink"),
        "motor_params_direct": (
            lambda: MotorParams(**{**dataclasses.asdict(DMB1045), "counts_per_rev": 0}),
            "counts_per_rev",
        ),
    }


_CASES = _bad_calls()


@pytest.mark.parametrize("case", sorted(_CASES))
def test_bad_constructor_argument_raises_the_one_parameter_error(case: str) -> None:
    make, field = _CASES[case]
    with pytest.raises(ParameterError, match=field) as info:
        make()
    # the same error is a HilError (the project's tree) and a ValueError (callers' habit)
    assert isinstance(info.value, HilError) and isinstance(info.value, ValueError)


# Raised in constructors for the environment, not for an argument: allowed to be other types.
_ENVIRONMENT_FAILURES = (
    "could not open telemetry sink",
    "could not start the rerun viewer",
    "cannot spawn a native Rerun viewer",
    "cannot allocate the telemetry ring",  # hil.telemetry.process: no memory for the ring
    "telemetry process failed to start",  # ... or the child's own report (sink open error)
)


def _constructor_raises() -> list[tuple[str, int, str, str]]:
    found = []
    for package in ("hil", "firmware_sim"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "__main__.py":
                continue
            rel = path.relative_to(ROOT)
            module = ".".join(rel.with_suffix("").parts)
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if not (
                    isinstance(node, ast.FunctionDef)
                    and node.name in ("__init__", "__post_init__")
                ):
                    continue
                for sub in ast.walk(node):
                    if isinstance(sub, ast.Raise) and isinstance(sub.exc, ast.Call):
                        found.append(
                            (module, sub.lineno, ast.unparse(sub.exc.func), ast.unparse(sub.exc))
                        )
    return found


def test_no_constructor_in_hil_or_firmware_sim_raises_another_type_for_an_argument() -> None:
    raises = _constructor_raises()
    assert len(raises) > 50  # the scan really sees the constructors' checks
    wrong = []
    for module, line, name, call in raises:
        cls = eval(name, vars(importlib.import_module(module)))  # the class the raise names
        if issubclass(cls, ParameterError):
            continue
        if any(text in call for text in _ENVIRONMENT_FAILURES):
            continue
        wrong.append(f"{module}:{line}: raise {name}(...)")
    assert not wrong, "raise drivers.errors.ParameterError (or a subclass) instead:\n" + "\n".join(
        wrong
    )
