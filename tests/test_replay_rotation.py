"""``hil replay FILE`` of a trace rotated by ``--log-can-max-mb``: its parts replay as one run.

The trace comes from a lockstep run of the demo (500 periods, the full protocol) recorded by
:class:`drivers.trace.TracingBus` rotating at a few kB, so it lands in several parts: FILE,
FILE.001, FILE.002... Given FILE, the replay reads them all, in order, and reproduces every
Setpoint of the run; a lost part, a gap in the frames or a changed law is never "identical".
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import can
import pytest

from drivers.protocol import Setpoint, decode
from drivers.trace import TracingBus
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_FAULT, EXIT_OK, main
from hil.errors import ConfigError
from hil.offline.replay import iter_trace, replay, replay_trace, trace_parts
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.runner import execute, lockstep_drive

PERIODS = 500


def _record(path: Path, max_bytes: int | None) -> list[Path]:
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    with lockstep_drive(cfg) as (bus, _):
        traced = TracingBus(bus, path, max_bytes=max_bytes)
        try:
            out = execute(cfg, traced)
        finally:
            traced.shutdown()
    assert out.result.ok and out.result.periods == PERIODS
    assert traced.frames_dropped == 0
    return traced.files


@pytest.fixture(scope="module", params=[".blf", ".log"])
def rotated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
            ) -> list[Path]:
    """The parts of a rotated lockstep trace (.blf: binary, compressed; .log: candump text)."""
    suffix = request.param
    files = _record(tmp_path_factory.mktemp("rotated") / f"run{suffix}", 12_000)
    assert len(files) >= 4, files
    assert [f.name for f in files[:3]] == [f"run{suffix}", f"run.001{suffix}",
                                           f"run.002{suffix}"]
    return files


def _setpoints(path: Path) -> int:
    return sum(isinstance(decode(m)[1], Setpoint) for m in iter_trace([path]))


def _copy(files: list[Path], dest: Path) -> list[Path]:
    dest.mkdir()
    return [Path(shutil.copy(f, dest / f.name)) for f in files]


def test_the_first_part_replays_the_whole_rotated_run(
    rotated: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    # Each part holds only a piece of the run: the Setpoints of all of them are the run's.
    per_part = [_setpoints(f) for f in rotated]
    assert all(0 < k < PERIODS for k in per_part) and sum(per_part) == PERIODS
    code = main(["replay", str(rotated[0]), str(DEMO_CONFIG), "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK, out
    assert out["identical"] is True and out["first_difference"] is None
    assert out["periods"] == out["recorded_setpoints"] == out["computed_setpoints"] == PERIODS
    assert out["trace_files"] == [str(f) for f in rotated]
    assert out["notes"] == []

    assert main(["replay", str(rotated[0]), str(DEMO_CONFIG), "--duration", "1.0"]) == EXIT_OK
    text = capsys.readouterr().out
    assert f"identical over {PERIODS} periods" in text
    assert f"trace: {len(rotated)} parts, {rotated[0]} .. {rotated[-1].name}\n" in text


def test_an_unrotated_trace_is_one_file_and_other_names_are_not_parts(tmp_path: Path) -> None:
    """Single file: the same replay as before, ``trace_files`` is the file. Files that are not
    named FILE.NNN (another stem, another suffix, no number) are never taken as parts."""
    trace = tmp_path / "run.blf"
    assert _record(trace, None) == [trace]
    for name in ("run.001.log", "run2.001.blf", "run.x01.blf", "run.blf.001"):
        (tmp_path / name).write_text("not a trace")
    assert trace_parts(trace) == [trace]
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    result = replay_trace(trace, cfg)
    assert result.identical and result.periods == PERIODS
    assert result.trace_files == [str(trace)]
    assert result.to_dict() == {**replay(list(iter_trace([trace])), cfg).to_dict(),
                                "trace_files": [str(trace)]}


def test_a_missing_middle_part_is_refused_naming_it(
    rotated: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = _copy(rotated, tmp_path / "gap")
    files[2].unlink()
    code = main(["replay", str(files[0]), str(DEMO_CONFIG), "--duration", "1.0", "--json"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert f"part {files[2]} is missing, but {files[3].name} exists" in err
    assert "Traceback" not in err


def test_frames_missing_between_parts_show_as_a_difference_at_the_gap(
    rotated: list[Path], tmp_path: Path
) -> None:
    """A part lost and the next renamed into its place (the numbering has no gap, the frames
    have): the replay agrees up to the gap, then differs, and the notes name the jump in the
    recorded Setpoints' sequence."""
    files = _copy(rotated, tmp_path / "renamed")
    before = _setpoints(files[0]) + _setpoints(files[1])
    files[2].unlink()
    for k in range(3, len(files)):
        files[k].rename(files[k - 1])
    cfg = load_config(DEMO_CONFIG).with_duration(1.0)
    result = replay_trace(files[0], cfg)
    assert not result.identical
    assert len(result.trace_files) == len(rotated) - 1
    diff = result.first_difference
    assert diff is not None
    # The last Feedback of part 1 may be answered in the lost part 2: one period of slack.
    assert before - 1 <= diff["period"] <= before, (diff, before)
    assert any("sequence jumps 1 time(s)" in n for n in result.notes), result.notes


def test_a_changed_law_parameter_is_caught_in_a_rotated_trace(
    rotated: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = Path(DEMO_CONFIG).read_text()
    assert "theta0_scale = 0.8\n" in text
    changed = tmp_path / "changed.toml"
    changed.write_text(text.replace("theta0_scale = 0.8\n", "theta0_scale = 0.85\n"))
    code = main(["replay", str(rotated[0]), str(changed), "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_FAULT
    assert out["identical"] is False and out["trace_files"] == [str(f) for f in rotated]
    diff = out["first_difference"]
    assert 0 <= diff["period"] < PERIODS
    assert diff["recorded"]["seq"] == diff["computed"]["seq"]
    assert diff["recorded"]["torques_mnm"] != diff["computed"]["torques_mnm"]


def test_a_later_part_alone_replays_alone_and_says_which_to_give(
    rotated: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["replay", str(rotated[2]), str(DEMO_CONFIG), "--duration", "1.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["trace_files"] == [str(rotated[2])]
    assert out["recorded_setpoints"] == _setpoints(rotated[2])
    assert f"part 2 of the trace {rotated[0].name}" in out["notes"][0]
    # Without the periods before it (the position origin, the estimates), it cannot match.
    assert code == EXIT_FAULT and out["identical"] is False
    assert out["first_difference"]["period"] == 0


def test_an_unreadable_part_is_bad_input(
    rotated: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = _copy(rotated, tmp_path / "bad")
    files[1].write_bytes(b"\x00garbage" * 10 if files[1].suffix == ".blf" else b"garbage\n")
    code = main(["replay", str(files[0]), str(DEMO_CONFIG), "--duration", "1.0"])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG, err
    assert "Traceback" not in err


def test_the_parts_are_opened_one_after_the_other(rotated: list[Path], tmp_path: Path) -> None:
    """The stream opens a part only when it gets to it (nothing is read ahead into memory):
    part 1 removed after the first frame of part 0 is found missing only at its turn."""
    files = _copy(rotated, tmp_path / "lazy")
    frames = iter_trace(files)
    assert isinstance(next(frames), can.Message)
    files[1].unlink()
    n_first = sum(1 for _ in iter_trace(files[:1]))
    got = 1
    with pytest.raises(ConfigError, match=f"{files[1]} does not exist"):
        for _ in frames:
            got += 1
    assert got == n_first  # every frame of part 0 came before the error
