"""``hil replay``: a recorded run replays through the controller bit for bit (issue 9).

Both traces come from the full protocol: one from a lockstep run, one from a real-time run
against the emulator process over slcan on a pty. The comparison does not depend on timing:
whatever the real-time run's latencies and misses were, the law's Setpoints are a function of
the Feedback frames it got, and those are in the trace.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from drivers.trace import TracingBus
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.offline.replay import read_trace, replay
from hil.realtime.demo import DEMO_CONFIG, emulator_process
from hil.realtime.runner import execute, lockstep_drive


@pytest.fixture(scope="module")
def lockstep_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    trace = tmp_path_factory.mktemp("replay") / "lockstep.blf"
    with lockstep_drive(cfg) as (bus, _):
        traced = TracingBus(bus, trace)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.ok and out.result.periods == 500
    return trace


def test_a_lockstep_run_replays_identically(lockstep_trace: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["replay", str(lockstep_trace), str(DEMO_CONFIG), "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK, out
    assert out["identical"] is True and out["periods"] == 500
    assert out["recorded_setpoints"] == out["computed_setpoints"] == 500
    assert out["first_difference"] is None


def test_a_change_of_the_law_shows_as_the_first_differing_period(
    lockstep_trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The initial estimate 0.8 -> 0.85 of the inertia: the replay says at which period the
    Setpoints first differ and gives both (the first moves, while the reference is still at
    rest, may agree to the mN·m)."""
    text = Path(DEMO_CONFIG).read_text()
    assert "theta0_scale = 0.8\n" in text
    changed = tmp_path / "changed.toml"
    changed.write_text(text.replace("theta0_scale = 0.8\n", "theta0_scale = 0.85\n"))
    code = main(["replay", str(lockstep_trace), str(changed), "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_FAULT
    assert out["identical"] is False
    diff = out["first_difference"]
    assert 0 <= diff["period"] < 500
    assert diff["recorded"]["seq"] == diff["computed"]["seq"]
    assert diff["recorded"]["torques_mnm"] != diff["computed"]["torques_mnm"]


def test_a_real_time_run_over_the_pty_replays_identically(tmp_path: Path) -> None:
    """Real time, a separate emulator process, slcan on a pty: whatever the timing was (misses
    included: the drive flags them in the Feedback the law is told about), the replay of the
    trace is identical. The run may even end early on a loaded machine; the periods it ran
    replay all the same."""
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=250))
    trace = tmp_path / "realtime.log"
    with emulator_process(cfg, transport="pty") as emu:
        traced = TracingBus(emu.open_bus(), trace)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    # On a loaded machine the run may stop after a few periods (a 100 ms stall is a lost
    # Feedback); it must have run at least one, and every one it ran must replay.
    assert out.result.periods >= 1, out.result.message
    result = replay(read_trace(trace), cfg)
    assert result.identical, (result.first_difference, out.result.message)
    assert result.periods == result.recorded_setpoints == out.result.periods




def test_a_trace_without_setpoints_or_a_missing_file_is_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(tmp_path / "none.asc"), str(DEMO_CONFIG)]) == EXIT_CONFIG
    empty = tmp_path / "empty.asc"
    empty.write_text("date Wed Dec 16 00:00:00 2026\nbase hex  timestamps absolute\n")
    assert main(["replay", str(empty), str(DEMO_CONFIG)]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "no Setpoint" in err and "Traceback" not in err
