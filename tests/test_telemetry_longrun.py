"""Telemetry of long runs (issue 9): size per period, decimation, rotation, loud write errors.

Write failures are real ones where possible, without root: a subprocess runs under a file-size
limit (RLIMIT_FSIZE), so Rerun's own file writer gets ``EFBIG`` mid-run, as it would get
``ENOSPC`` on a full disk. The free-space reserve is tested with an injected free-space probe.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from drivers.protocol import Feedback, FeedbackFlags
from hil.build.config import load_config
from hil.cli import EXIT_FAULT, main
from hil.cli._report import exit_code
from hil.config.run import RunConfig
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.period_log import PeriodLogger
from hil.realtime.runner import execute, lockstep_drive
from hil.telemetry import RrdSink
from hil.telemetry.blueprint import VIEW_NAMES
from hil.telemetry.readback import read_rrd
from hil.telemetry.sinks import RrdFrames

PERIODS = 5000  # 10 s at T = 2 ms


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG).with_duration(PERIODS * 0.002)


def _lockstep(cfg: RunConfig, sink: Any, **kw: Any) -> Any:
    with lockstep_drive(cfg) as (bus, _):
        return execute(cfg, bus, telemetry_sink=sink, **kw)


def test_default_recording_costs_at_most_166_bytes_per_period_with_servo_signals_at_full_rate(
    demo_cfg: RunConfig, tmp_path: Path
) -> None:
    """Issue 9: the .rrd grew 736 B per period (1.3 GB an hour). Target: <= 300 MB an hour at
    T = 2 ms, i.e. 166 B per period, with every servo signal at full rate. The cost of a period
    is the growth from a 10 s to a 20 s run (the blueprint, configuration and footer are paid
    once per file). Measured: ~140 B (with one count of encoder noise, the demo's default)."""
    sizes = []
    for k in (1, 2):
        rrd = tmp_path / f"size{k}.rrd"
        out = _lockstep(demo_cfg.with_duration(k * PERIODS * 0.002), RrdSink(rrd))
        assert out.telemetry_error is None and out.telemetry_rows_dropped == 0
        sizes.append(rrd.stat().st_size)
    per_period = (sizes[1] - sizes[0]) / PERIODS
    assert per_period <= 166.0, per_period
    counts = read_rrd(rrd).row_counts()
    for path in ("servo/reference", "servo/position", "servo/error_counts", "servo/torque/u1",
                 "servo/torque/u2"):
        assert counts[path] == 2 * PERIODS, path
    # auxiliary signals every 50 periods, plus the run's last window
    assert counts["timing/reply_latency_us"] == counts["bus/rx"] == 2 * PERIODS // 50 + 1


def test_rotation_gives_files_each_readable_on_its_own_holding_every_period_once(
    demo_cfg: RunConfig, tmp_path: Path
) -> None:
    rrd = tmp_path / "rot.rrd"
    periods = 4 * PERIODS
    out = _lockstep(demo_cfg.with_duration(periods * 0.002), RrdSink(rrd, max_bytes=400_000))
    assert out.telemetry_error is None
    files = [Path(f) for f in out.telemetry_files]
    assert files[0] == rrd and files[1] == tmp_path / "rot.001.rrd" and len(files) >= 3
    seen: list[int] = []
    for k, f in enumerate(files):
        assert RrdFrames(f).complete(), f  # finalised: footer written
        back = read_rrd(f)  # on its own
        assert back.num_recordings == 1 and "config" in back.documents
        counts = back.row_counts()
        if k == len(files) - 1 and "servo/position" not in counts:
            # the rotation fell on the run's end: the last file holds the final window only
            assert counts["timing/reply_latency_us"] == 1, counts
            continue
        assert set(counts) >= {"servo/position", "timing/reply_latency_us"}
        # the blueprint in the first file only (Rerun keeps ~1.4 MB per blueprint sent)
        assert (VIEW_NAMES[0] in back.blueprint_strings) == (k == 0)
        seen.extend(back.series("servo/position")[0].tolist())
        # the limit, passed by one batch at most (5 s of control time, ~0.4 MB)
        assert f.stat().st_size < 400_000 + 600_000
    assert sorted(seen) == list(range(periods))


_FSIZE_SCRIPT = textwrap.dedent("""
    import json, sys
    from hil.cli._report import exit_code
    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG
    from hil.realtime.runner import execute, lockstep_drive
    from hil.telemetry import RrdSink
    cfg = load_config(DEMO_CONFIG).with_duration(10.0)
    with lockstep_drive(cfg) as (bus, _):
        out = execute(cfg, bus, telemetry_sink=RrdSink(sys.argv[1]))
    print(json.dumps({"exit": exit_code(out), "error": out.telemetry_error,
                      "dropped": out.telemetry_rows_dropped, "stop": str(out.result.stop_reason),
                      "periods": out.result.periods}))
""")


def _limited(limit_bytes: int) -> Any:
    def set_limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return set_limit


def _readable_servo_rows(path: Path) -> int:
    return len(read_rrd(path).scalars.get("servo/position", []))


def test_a_write_failure_mid_run_is_a_fault_and_keeps_the_file_readable(tmp_path: Path) -> None:
    """Issue 9 item 3: with --rrd on a 300 KB filesystem ``hil run`` exited 0 and the .rrd
    could not be read. Under a 300 KB file-size limit (EFBIG from Rerun's writer, like ENOSPC)
    the servo completes its run, the outcome is a telemetry fault (exit 1) with the rows not
    written counted, and the file reads back up to the failure."""
    rrd = tmp_path / "full.rrd"
    proc = subprocess.run([sys.executable, "-c", _FSIZE_SCRIPT, str(rrd)], capture_output=True,
                          text=True, timeout=120, preexec_fn=_limited(300_000), check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["stop"] == "completed" and out["periods"] == PERIODS  # the servo went on
    assert out["exit"] == EXIT_FAULT and out["error"] and out["dropped"] > 0
    assert "telemetry: writing" in proc.stderr  # said at once, not only in the summary
    assert rrd.stat().st_size <= 300_000
    assert 0 < _readable_servo_rows(rrd) < PERIODS


def test_hil_sim_rrd_write_failure_exits_1_and_keeps_the_file_readable(tmp_path: Path) -> None:
    rrd = tmp_path / "sim.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "sim", str(DEMO_CONFIG), "--duration", "20", "--rrd",
         str(rrd)], capture_output=True, text=True, timeout=120,
        preexec_fn=_limited(300_000), check=False)
    assert proc.returncode == EXIT_FAULT, proc.stdout[-1000:] + proc.stderr[-1000:]
    assert "hil sim: error: telemetry to" in proc.stderr and "Traceback" not in proc.stderr
    assert 0 < _readable_servo_rows(rrd) < 10_000


class _ShrinkingDisk:
    """Free space: plenty for the first ``calls`` looks, then ``then`` (bytes or an OSError)."""

    def __init__(self, calls: int, then: int | OSError) -> None:
        self.calls = calls
        self.then = then

    def __call__(self, _directory: Path) -> int:
        self.calls -= 1
        if self.calls >= 0:
            return 1 << 40
        if isinstance(self.then, OSError):
            raise self.then
        return self.then


@pytest.mark.parametrize("then", [64_000, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))],
                         ids=["reserve", "enospc"])
def test_running_out_of_space_stops_the_recording_cleanly_and_is_a_fault(
    demo_cfg: RunConfig, tmp_path: Path, then: int | OSError
) -> None:
    """The disk fills during the run (injected): the recording stops at the reserve with a
    complete file (footer written), the rest is counted as dropped and the run exits 1."""
    rrd = tmp_path / "reserve.rrd"
    out = _lockstep(demo_cfg, RrdSink(rrd, free_bytes=_ShrinkingDisk(2, then)))
    assert out.result.ok and out.result.periods == PERIODS
    assert out.telemetry_error and exit_code(out) == EXIT_FAULT
    assert out.telemetry_rows_dropped > 0
    assert RrdFrames(rrd).complete()
    rows = _readable_servo_rows(rrd)
    assert rows == out.telemetry_rows and 0 < rows < PERIODS


def test_too_little_space_at_the_start_is_refused_before_anything_is_sent(
    demo_cfg: RunConfig, tmp_path: Path
) -> None:
    sink = RrdSink(tmp_path / "x.rrd", free_bytes=lambda _d: 300_000)
    with lockstep_drive(demo_cfg) as (bus, emulator):
        with pytest.raises(Exception, match="300 kB free") as info:
            execute(demo_cfg, bus, telemetry_sink=sink)
        assert emulator.firmware.counters.host_heartbeats == 0
    assert "object at" not in str(info.value)


def test_rrd_open_error_names_the_path_not_a_python_repr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 9 item 6: a --rrd open error printed ``<hil.telemetry.sinks.RrdSink object at
    0x...>``. It names the file and the reason, in one line, exit 1."""
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", "rrd-open-test", "--duration",
                 "0.1", "--rrd", str(blocker / "run.rrd")])
    err = capsys.readouterr().err
    assert code == EXIT_FAULT
    assert "object at 0x" not in err and str(blocker / "run.rrd") in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


class _Tel:
    def __init__(self) -> None:
        self.rows: list[tuple[int, dict[str, float]]] = []

    def record(self, period: int, time_s: float, values: dict[str, float]) -> None:
        self.rows.append((period, dict(values)))


def test_decimated_auxiliary_signals_keep_the_worst_case_of_their_window() -> None:
    law = SimpleNamespace(telemetry=lambda: {"trace_p": 1.0})
    counters = SimpleNamespace(tx=1, rx=2, crc_errors=0, bad_frames=0, stale_feedback=0,
                               lost_feedback=0)
    client: Any = SimpleNamespace(counters=counters, state=3)
    logger = PeriodLogger(law, client, 1, 0.002, aux_every=5)  # type: ignore[arg-type]
    tel = _Tel()
    for i in range(12):
        flags = FeedbackFlags.TORQUE_CLAMPED if i == 7 else FeedbackFlags(0)
        fb = Feedback(seq=i, position_counts=0, applied_seq=i, flags=flags,
                      consecutive_misses=2 if i == 3 else 0)
        wake = 900e-6 if i == 8 else 100e-6
        slack = -50e-6 if i == 6 else 1e-3
        logger.log(tel, i, 0.0, 0.0, [0.5], wake, 10e-6, 20e-6, slack, i == 4, False, fb)
    logger.finish(tel)
    aux = [(p, r) for p, r in tel.rows if "timing/wake_latency_us" in r]
    assert [p for p, _ in aux] == [0, 5, 10, 11]  # windows (-4..0], (0..5], (5..10], (10..11]
    by_p = dict(aux)
    assert by_p[5]["timing/miss"] == 1.0 and by_p[5]["drive/consecutive_misses"] == 2.0
    assert by_p[10]["timing/wake_latency_us"] == pytest.approx(900.0)
    assert by_p[10]["timing/slack_us"] == pytest.approx(-50.0)
    assert by_p[10]["drive/clamped"] == 1.0 and by_p[10]["timing/miss"] == 0.0
    assert by_p[11]["timing/wake_latency_us"] == pytest.approx(100.0)
    assert sum("servo/position" in r for _, r in tel.rows) == 12  # servo: every period


def test_hil_run_rotates_the_rrd_by_default_so_rerun_memory_is_bounded(tmp_path: Path) -> None:
    """Rerun keeps memory for every chunk of the file it is writing until the file is finished
    (about 13 B per period measured over an hour): only rotation bounds it. ``hil run`` and
    ``hil demo`` rotate at 256 MB unless told otherwise; ``--rrd-max-mb 0`` is one file; a
    negative size is a usage error naming the option."""
    import argparse

    from hil.cli.run import DEFAULT_RRD_MAX_MB, add_telemetry_options, telemetry_sink
    from hil.errors import ConfigError

    parser = argparse.ArgumentParser()
    add_telemetry_options(parser)
    cfg = load_config(DEMO_CONFIG)
    rrd = str(tmp_path / "r.rrd")
    sink = telemetry_sink(parser.parse_args(["--rrd", rrd]), cfg)
    assert isinstance(sink, RrdSink) and sink.max_bytes == int(DEFAULT_RRD_MAX_MB * 1e6)
    one = telemetry_sink(parser.parse_args(["--rrd", rrd, "--rrd-max-mb", "0"]), cfg)
    assert isinstance(one, RrdSink) and one.max_bytes is None
    with pytest.raises(ConfigError, match="--rrd-max-mb: must be >= 0"):
        telemetry_sink(parser.parse_args(["--rrd", rrd, "--rrd-max-mb", "-1"]), cfg)
