"""``hil replay`` of CiA 402 traces (issue 16, item 11): the recorded conversation through the
real Cia402Client, its bring-up and the ControlLoop; every RPDO compared with the recorded one.

Traces come from the emulated CiA 402 drive: in lockstep (every frame on the channel, as
``--log-can`` writes them), with TPDOs lost on the way to the host, and from a real-time run
against the emulator process over slcan on a pty, recorded by ``drivers.trace.TracingBus`` as
``hil run --log-can`` does.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import can
import pytest

from drivers.trace import TracingBus
from firmware_sim.faults import FaultConfig, FaultInjector
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.config.run import RunConfig
from hil.offline.replay import read_trace, replay, replay_trace
from hil.realtime.demo import DEMO_CONFIG, emulator_process
from hil.realtime.runner import execute, lockstep_drive

DURATION = 0.4
PERIODS = 200
CIA402_TEXT = DEMO_CONFIG.read_text().replace("[drive]\n", '[drive]\nprotocol = "cia402"\n')


def _cfg(text: str = CIA402_TEXT, tmp: Path | None = None) -> RunConfig:
    path = (tmp or Path(".")) / "cia402.toml"
    path.write_text(text)
    return load_config(path).with_duration(DURATION)


def _record_lockstep(cfg: RunConfig, path: Path, faults: FaultInjector | None = None) -> object:
    writer = can.Logger(str(path))
    try:
        with lockstep_drive(cfg, faults=faults) as (link, _):
            link.add_listener(writer)
            out = execute(cfg, link)
    finally:
        writer.stop()
    return out


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cia402cfg") / "cia402.toml"
    path.write_text(CIA402_TEXT)
    return path


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory, config: Path) -> Path:
    path = tmp_path_factory.mktemp("cia402") / "run.blf"
    cfg = load_config(config).with_duration(DURATION)
    out = _record_lockstep(cfg, path)
    assert out.result.ok and out.result.periods == PERIODS  # type: ignore[attr-defined]
    return path


def _replay(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, object],
                                                                          str]:
    code = main(["replay", *args, "--duration", str(DURATION), "--json"])
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if cap.out.strip() else {}), cap.err


def test_a_cia402_lockstep_run_replays_identically_and_completely(
        trace: Path, config: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _replay([str(trace), str(config)], capsys)
    assert code == EXIT_OK, err
    assert out["protocol"] == "cia402"
    assert out["identical"] is True and out["complete"] is True and out["truncated"] is None
    assert out["periods"] == out["recorded_setpoints"] == out["computed_setpoints"] == PERIODS
    assert out["stop_reason"] == "completed" and out["first_difference"] is None
    # every RPDO of the run was compared: n per period
    rpdos = sum(f.arbitration_id == 0x201 for f in can.LogReader(str(trace)))
    assert rpdos == 2 * PERIODS


def test_a_changed_law_shows_as_the_first_differing_rpdo(
        trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    changed = tmp_path / "changed.toml"
    assert "theta0_scale = 0.8\n" in CIA402_TEXT
    changed.write_text(CIA402_TEXT.replace("theta0_scale = 0.8\n", "theta0_scale = 0.85\n"))
    code, out, err = _replay([str(trace), str(changed)], capsys)
    assert code == EXIT_FAULT, err
    assert out["identical"] is False and out["complete"] is False
    diff = out["first_difference"]
    assert isinstance(diff, dict) and 0 < diff["period"] < PERIODS
    assert diff["recorded"]["slot"] == diff["computed"]["slot"]
    assert diff["recorded"]["target_torque"] != diff["computed"]["target_torque"]


@pytest.mark.parametrize(("edit", "named"), [
    (("n = 2\n", "n = 4\n"), "control.n: the trace's SDO configuration has 2, CONFIG has 4"),
    (("torque_limit_nm = 30.0\n", "torque_limit_nm = 20.0\n"),
     "drive.torque_limit_nm: the trace's SDO configuration has 30 N·m, CONFIG has 20 N·m"),
    (("watchdog_periods = 10 ", "watchdog_periods = 4 "),
     "drive.watchdog_periods: the trace's SDO configuration has 10, CONFIG has 4"),
])
def test_a_config_that_does_not_match_the_sdo_configuration_is_bad_input(
        trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        edit: tuple[str, str], named: str) -> None:
    assert CIA402_TEXT.count(edit[0]) == 1
    other = tmp_path / "other.toml"
    other.write_text(CIA402_TEXT.replace(*edit))
    code, out, err = _replay([str(trace), str(other)], capsys)
    assert code == EXIT_CONFIG, err
    assert out == {} and named in err and "nothing was compared" in err


def test_a_cia402_trace_with_a_hil_protocol_config_says_so(
        trace: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _replay([str(trace), str(DEMO_CONFIG)], capsys)
    assert code == EXIT_CONFIG
    assert "no Setpoint of node 1" in err and "a CiA 402 trace?" in err


def test_a_cut_cia402_trace_is_truncated_exit_1_unless_partial(
        trace: Path, config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = trace.read_bytes()
    half = tmp_path / "half.blf"
    half.write_bytes(data[: len(data) * 2 // 3])
    code, out, err = _replay([str(half), str(config)], capsys)
    assert code == EXIT_FAULT, err
    assert "hil replay: trace truncated: half.blf is" in err and "cut short" in err
    assert out["identical"] is True and out["complete"] is False
    assert 0 < int(out["periods"]) < PERIODS  # type: ignore[call-overload]
    code, out, _ = _replay([str(half), str(config), "--partial"], capsys)
    assert code == EXIT_OK and out["complete"] is False


def test_a_run_that_lost_a_tpdo_replays_with_the_same_stop(tmp_path: Path) -> None:
    """TPDOs lost on the way to the host (the run waits for one after the boundary SYNC, the
    drive's watchdog EMCY arriving meanwhile): the replay sends the same SYNCs and RPDOs,
    waits as the run did and ends as the run ended, every RPDO identical."""
    cfg = _cfg(CIA402_TEXT, tmp_path)
    path = tmp_path / "lossy.blf"
    out = _record_lockstep(cfg, path, FaultInjector(FaultConfig(drop_tx=0.003, seed=2)))
    res = out.result  # type: ignore[attr-defined]
    frames = read_trace(path)
    syncs = sum(f.arbitration_id == 0x080 for f in frames)
    tpdos = sum(f.arbitration_id == 0x181 for f in frames)
    rpdos = sum(f.arbitration_id == 0x201 for f in frames)
    assert tpdos < syncs // 2, "a TPDO was lost"
    result = replay_trace(path, cfg)
    assert result.identical and result.complete, result.first_difference
    assert result.stop_reason == str(res.stop_reason)
    assert result.periods == result.recorded_setpoints == rpdos // 2


@pytest.mark.timeout(300)
def test_a_real_time_cia402_run_over_the_pty_replays_identically(tmp_path: Path) -> None:
    """Real time against the emulator process over slcan, traced by TracingBus as `hil run
    --log-can` does (SDO answers received on canopen's notifier thread may be logged before
    their requests): the replay is identical whatever the run's timing."""
    cfg = _cfg(CIA402_TEXT, tmp_path)
    cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, watchdog_periods=250))
    path = tmp_path / "realtime.log"
    with emulator_process(cfg, transport="pty") as emu:
        traced = TracingBus(emu.open_bus(), path)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.periods >= 1, out.result.message  # a loaded machine may end it early
    result = replay(read_trace(path), cfg)
    assert result.identical, (result.first_difference, result.notes, out.result.message)
    assert result.complete and result.protocol == "cia402"
    assert result.recorded_setpoints >= out.result.periods


@pytest.mark.timeout(300)
def test_hil_run_log_can_of_a_cia402_run_replays_from_the_command_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The user's path: `hil emulate --protocol cia402` in its own process, `hil run CONFIG
    --log-can run.blf` against it over slcan, then `hil replay run.blf CONFIG`."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    config = tmp_path / "cia402.toml"
    config.write_text(CIA402_TEXT.replace("watchdog_periods = 10 ", "watchdog_periods = 100 "))
    emu = subprocess.Popen([sys.executable, "-m", "hil", "emulate", "--protocol", "cia402",
                            "--transport", "pty", "--n", "2"],
                           stdout=subprocess.PIPE, text=True, cwd=root)
    trace = tmp_path / "run.blf"
    try:
        assert emu.stdout is not None
        endpoint = emu.stdout.readline().split()
        assert endpoint[:2] == ["ENDPOINT", "slcan"], endpoint
        run = subprocess.run(
            [sys.executable, "-m", "hil", "run", str(config), "-i", "slcan", "-c", endpoint[2],
             "--duration", str(DURATION), "--log-can", str(trace), "--no-telemetry", "--json"],
            capture_output=True, text=True, cwd=root, timeout=120)
        assert run.returncode in (0, 1), run.stderr  # 1: late periods on a loaded machine
        periods = json.loads(run.stdout)["periods"]
    finally:
        emu.terminate()
        emu.communicate(timeout=20)
    code, out, err = _replay([str(trace), str(config)], capsys)
    assert code == EXIT_OK, (err, out)
    assert out["identical"] is True and out["complete"] is True
    assert out["protocol"] == "cia402" and out["recorded_setpoints"] >= periods >= 1


@pytest.mark.parametrize("percent", range(40, 100, 5))
def test_a_trace_cut_anywhere_is_identical_as_far_as_it_goes(
        trace: Path, tmp_path: Path, percent: int) -> None:
    """Wherever the cut falls (inside a period too: some of its RPDOs recorded, the TPDO
    the replay would answer lost), what both hold is compared and found identical; the
    count of the cut period's RPDOs is not a difference."""
    from hil.offline.replay import replay_trace

    data = trace.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) * percent // 100])
    result = replay_trace(cut, _cfg(tmp=tmp_path))
    assert result.identical, result.first_difference
    assert result.truncated and not result.complete
