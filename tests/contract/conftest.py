"""Fixtures of the contract suite; the drives and backends are in ``contract_drives.py``."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from contract_drives import (  # tests/contract is on sys.path for its conftest
    TARGETS,
    DriveOptions,
    DriveUnderTest,
    _start_cia402,
    _start_env,
    _start_lockstep,
    _start_pty,
)


@pytest.fixture(params=TARGETS, ids=[f"{p}-{b}" for p, b in TARGETS])
def target(request: pytest.FixtureRequest) -> tuple[str, str]:
    protocol, backend = request.param
    return str(protocol), str(backend)


@pytest.fixture
def protocol(target: tuple[str, str]) -> str:
    return target[0]


@pytest.fixture
def backend(target: tuple[str, str]) -> str:
    return target[1]


@pytest.fixture
def start_drive(target: tuple[str, str]) -> Iterator[Callable[..., DriveUnderTest]]:
    """``start_drive(emulator_only=False, **DriveOptions fields) -> DriveUnderTest``.

    With ``emulator_only=True`` (the test sets the plant, injects faults or reads drive
    counters) the env backends are skipped.
    """
    protocol, backend = target
    started: list[DriveUnderTest] = []

    def start(emulator_only: bool = False, **kwargs: Any) -> DriveUnderTest:
        if backend == "env" and emulator_only:
            pytest.skip("needs an emulated drive (plant choice, fault injection or counters)")
        options = DriveOptions(**kwargs)
        if protocol == "cia402":
            dut = _start_cia402(backend, options)
        else:
            dut = {"lockstep": _start_lockstep, "pty": _start_pty, "env": _start_env}[backend](
                options)
            dut.host.feedback()  # booted and talking
        started.append(dut)
        return dut

    yield start
    for dut in started:
        dut.close()
