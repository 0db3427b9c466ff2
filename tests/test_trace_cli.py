"""``hil run --log-can FILE --log-can-max-mb MB``: the trace rotates, the summary says so."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

from drivers.protocol import Setpoint, decode
from firmware_sim.emulator import Emulator
from hil.build.config import load_config
from hil.cli import EXIT_CONFIG, EXIT_OK, main
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.runner import build_firmware


def test_run_rotates_the_can_trace_and_reports_the_files_and_drops(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """0.4 s against a threaded emulator, the trace rotated at 5 kB: several candump files,
    each readable, holding together every Setpoint of the run; --json reports them."""
    channel = "cli-trace-rotation"
    emulator = Emulator.on_virtual(channel, build_firmware(load_config(DEMO_CONFIG)))
    emulator.start()
    trace = tmp_path / "trace.log"
    try:
        code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", channel, "--duration",
                     "0.4", "--no-telemetry", "--json", "--log-can", str(trace),
                     "--log-can-max-mb", "0.005"])
    finally:
        emulator.stop()
        emulator.close()
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_OK, out
    assert out["periods"] == 200
    files = [Path(f) for f in out["trace_files"]]
    assert files[0] == trace and files[1].name == "trace.001.log" and len(files) >= 3
    assert out["trace_frames_dropped"] == 0 and "trace_error" not in out
    frames = [m for f in files for m in can.LogReader(str(f))]
    assert len(frames) == out["trace_frames_written"]
    assert sum(isinstance(decode(m)[1], Setpoint) for m in frames) == 200


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--log-can-max-mb", "0"], "--log-can-max-mb: must be > 0"),
     (["--log-can-max-mb", "1"], "--log-can-max-mb: needs --log-can FILE"),
     (["--log-can", "t.mf4", "--log-can-max-mb", "1"], "cannot rotate '.mf4'")],
)
def test_bad_trace_rotation_is_refused_before_the_bus_opens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    code = main(["run", str(DEMO_CONFIG), "-i", "no-such-interface", "-c", "x",
                 "--no-telemetry", *extra])
    err = capsys.readouterr().err
    assert code == EXIT_CONFIG
    assert message in err and "Traceback" not in err
