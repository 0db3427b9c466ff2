"""``hil replay`` of damaged traces and mismatched configurations (issue 16, item 8).

A trace cut short is never "identical": a ``.blf`` cut in half (python-can's reader stops
silently at the cut), a ``.log`` or ``.asc`` cut mid-line, or a run whose final torque-off is
missing are exit 1 naming the truncation, unless ``--partial``; ``--json`` says ``complete``.
A CONFIG whose T, n, torque limit or watchdog differ from the trace's CONFIGURE is bad input
(exit 2) naming every mismatch, before any comparison. A run that lost Feedback frames replays
identically (the replay goes through the same DriveClient and ControlLoop as the run).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import can
import pytest

from drivers.protocol import Command, Function, Opcode, decode, split_id
from drivers.trace import TracingBus
from firmware_sim.faults import FaultConfig, FaultInjector
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.errors import ConfigError
from hil.offline.replay import read_trace, replay, replay_trace
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.runner import execute, lockstep_drive

PERIODS = 500


def _record(path: Path, faults: FaultInjector | None = None, duration: float = 1.0) -> int:
    cfg = load_config(DEMO_CONFIG).with_duration(duration)
    with lockstep_drive(cfg, faults=faults) as (bus, _):
        traced = TracingBus(bus, path)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.ok, out.result.message
    return int(out.client_counters["lost_feedback"])


@pytest.fixture(scope="module")
def traces(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("integrity")
    out = {}
    for suffix in (".blf", ".log", ".asc"):
        _record(d / f"run{suffix}")
        out[suffix] = d / f"run{suffix}"
    return out


def _replay(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, object],
                                                                          str]:
    code = main(["replay", *args, "--duration", "1.0", "--json"])
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if cap.out.strip() else {}), cap.err


def test_a_whole_trace_is_complete(traces: dict[str, Path],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    for trace in traces.values():
        code, out, err = _replay([str(trace), str(DEMO_CONFIG)], capsys)
        assert code == EXIT_OK, err
        assert out["identical"] is True and out["complete"] is True
        assert out["truncated"] is None and out["protocol"] == "hil"
        assert out["periods"] == out["recorded_setpoints"] == PERIODS


@pytest.mark.parametrize(("suffix", "reason"), [
    (".blf", r"half\.blf is [\d,]+ bytes, its BLF header says [\d,]+: the file was cut short"),
    (".log", r"half\.log ends in a partial record after [\d,]+ frames \(ValueError"),
    (".asc", r"half\.asc ends in a partial record \(its last frame has \d of 8 data bytes\)"),
])
def test_a_trace_cut_in_half_is_truncated_exit_1_unless_partial(
        traces: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        suffix: str, reason: str) -> None:
    data = traces[suffix].read_bytes()
    half = tmp_path / f"half{suffix}"
    half.write_bytes(data[: len(data) // 2])
    code, out, err = _replay([str(half), str(DEMO_CONFIG)], capsys)
    assert code == EXIT_FAULT, err
    assert "Traceback" not in err
    assert re.search("hil replay: trace truncated: " + reason, err), err
    assert "--partial accepts what it holds" in err
    # what it holds agrees, period by period, but it is not the whole run
    assert out["complete"] is False and re.match(reason, str(out["truncated"]))
    assert out["identical"] is True and 100 < int(out["periods"]) < PERIODS  # type: ignore[call-overload]
    code, out, err = _replay([str(half), str(DEMO_CONFIG), "--partial"], capsys)
    assert code == EXIT_OK, err
    assert out["complete"] is False and "--partial: the periods it holds were compared" in err
    # the text output says it too
    assert main(["replay", str(half), str(DEMO_CONFIG), "--duration", "1.0"]) == EXIT_FAULT
    assert "(TRUNCATED trace)" in capsys.readouterr().out


def test_a_run_without_its_final_torque_off_is_truncated(traces: dict[str, Path]) -> None:
    """Frames lost at the end whatever the format (a trace cut at a record boundary, a
    rotated run whose last parts are gone): the run must end with the host's torque-off."""
    frames = read_trace(traces[".blf"])
    ends = [k for k, f in enumerate(frames) if split_id(f.arbitration_id)[0] == Function.COMMAND
            and isinstance(m := decode(f)[1], Command) and m.opcode == Opcode.TORQUE_OFF]
    assert ends, "a run sends TORQUE_OFF on its way out"
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    result = replay(frames[: ends[-1]], cfg)
    assert result.identical and not result.complete
    assert result.truncated.startswith(f"the recorded run stops after {PERIODS} periods without "
                                       "the host's torque-off")
    assert replay(frames, cfg).complete


@pytest.mark.parametrize(("edit", "named"), [
    (("n = 2\n", "n = 3\n"), ["control.n: the trace's CONFIGURE has 2, CONFIG has 3"]),
    (("period_s = 0.002\n", "period_s = 0.0025\n"),
     ["control.period_s: the trace's CONFIGURE has 0.002 s, CONFIG has 0.0025 s"]),
    (("torque_limit_nm = 30.0\n", "torque_limit_nm = 25.0\n"),
     ["drive.torque_limit_nm: the trace's CONFIGURE has 30 N·m, CONFIG has 25 N·m"]),
    (("watchdog_periods = 10 ", "watchdog_periods = 5 "),
     ["drive.watchdog_periods: the trace's CONFIGURE has 10, CONFIG has 5"]),
])
def test_a_config_that_does_not_match_the_trace_is_bad_input_naming_the_mismatch(
        traces: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        edit: tuple[str, str], named: list[str]) -> None:
    text = DEMO_CONFIG.read_text()
    assert text.count(edit[0]) == 1
    config = tmp_path / "other.toml"
    config.write_text(text.replace(*edit))
    code, out, err = _replay([str(traces[".blf"]), str(config)], capsys)
    assert code == EXIT_CONFIG, err
    assert out == {}  # nothing compared, nothing printed on stdout
    assert err.startswith("hil replay: error: trace and CONFIG disagree (1 field(s)), nothing "
                          "was compared: ")
    for name in named:
        assert name in err
    assert "DIFFERENT" not in err and "Traceback" not in err


def test_every_mismatch_is_named_at_once(traces: dict[str, Path], tmp_path: Path) -> None:
    text = (DEMO_CONFIG.read_text().replace("n = 2\n", "n = 3\n")
            .replace("watchdog_periods = 10 ", "watchdog_periods = 5 "))
    config = tmp_path / "other.toml"
    config.write_text(text)
    with pytest.raises(ConfigError, match=r"disagree \(2 field\(s\)\).*control\.n.*"
                                          r"drive\.watchdog_periods"):
        replay_trace(traces[".blf"], load_config(config).with_duration(1.0))


def test_a_run_that_lost_feedback_frames_replays_identically(tmp_path: Path) -> None:
    """Feedback lost on its way to the host (p = 0.005): the run and its replay go through the
    same DriveClient and ControlLoop, so every Setpoint agrees and the replay is complete."""
    trace = tmp_path / "lossy.blf"
    lost = _record(trace, FaultInjector(FaultConfig(drop_tx=0.005, seed=3)), duration=2.0)
    assert lost >= 2
    result = replay_trace(trace, load_config(DEMO_CONFIG).with_duration(2.0))
    assert result.identical and result.complete, result.first_difference
    sent = sum(split_id(f.arbitration_id)[0] == Function.SETPOINT for f in read_trace(trace))
    assert result.periods == result.recorded_setpoints == result.computed_setpoints == sent
    assert any("sequence jumps" in n for n in result.notes)


def test_a_trace_truncated_at_a_rotation_boundary_is_named(tmp_path: Path) -> None:
    """A first part alone (its later parts lost, no numbering gap to see): the run's end is
    missing, the replay says so."""
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    path = tmp_path / "rot.log"
    with lockstep_drive(cfg) as (bus, _):
        traced = TracingBus(bus, path, max_bytes=12_000)
        try:
            execute(cfg, traced)
        finally:
            traced.shutdown()
    files = traced.files
    assert len(files) >= 3
    for f in files[1:]:
        f.unlink()
    result = replay_trace(path, cfg)
    assert result.identical and not result.complete
    assert "without the host's torque-off" in result.truncated
    frames = list(can.LogReader(str(path)))
    assert result.recorded_setpoints == sum(
        split_id(f.arbitration_id)[0] == Function.SETPOINT for f in frames)


def test_a_difference_from_another_duration_says_so(traces: dict[str, Path],
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["replay", str(traces[".blf"]), str(DEMO_CONFIG), "--duration", "0.5",
                 "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_FAULT and out["identical"] is False
    assert out["recorded_periods"] == PERIODS
    assert (f"the recorded run went through {PERIODS} periods, CONFIG's duration gives 250"
            in " ".join(out["notes"]))
