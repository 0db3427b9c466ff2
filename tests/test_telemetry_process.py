"""The telemetry recorder in a child process (hil/telemetry/process.py, issue 9).

The control process of a real-time run must make no Rerun call: with the recorder's thread in
the same interpreter, the control thread waited for the GIL behind Rerun calls (host-late
misses 37 per 10,000 in tools/bench_loop.py, against 0 without telemetry). These tests show the
child writes the same recording the in-process recorder writes, that the control process gains
no thread, and that every failure (open, write, a full ring, a dead parent or child) is loud
and keeps the file readable.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil.telemetry import RrdSink, Telemetry, TelemetryError
from hil.telemetry.process import ProcessTelemetry, supports
from hil.telemetry.readback import read_rrd
from hil.telemetry.sinks import RrdFrames

T = 0.002
COLS = ("servo/position", "servo/reference", "timing/aux")


def _rows(k: int) -> list[dict[str, float]]:
    """Rows as the loop gives them: the auxiliary column only every 10th period (a gap)."""
    out = []
    for i in range(k):
        row = {"servo/position": 0.001 * i, "servo/reference": 1.5 - 1e-4 * i}
        if i % 10 == 0:
            row["timing/aux"] = float(i)
        out.append(row)
    return out


def _record(tel: object, rows: list[dict[str, float]]) -> None:
    for i, row in enumerate(rows):
        tel.record(i, i * T, row)  # type: ignore[attr-defined]


def _wait_exit(pid: int, timeout_s: float) -> bool:
    """Bounded wait for a process that is not our child (pidfd, Linux)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        return bool(ready)
    finally:
        os.close(fd)


def test_the_child_writes_the_recording_the_in_process_recorder_writes(tmp_path: Path) -> None:
    rows = _rows(3000)
    common = {"recording_name": "t", "n": 2, "period_s": T, "config": {"control": {"n": 2}},
              "batch_size": 500, "recording_id": "same"}
    ref = Telemetry(RrdSink(tmp_path / "thread.rrd"), columns=COLS, wait_when_full=True, **common)
    _record(ref, rows)
    ref.log_event(5, 5 * T, "late period 5", "WARN")
    ref.close()
    tel = ProcessTelemetry(RrdSink(tmp_path / "process.rrd"), ring_seconds=60.0, **common)
    tel.fix_columns(COLS)
    _record(tel, rows)
    tel.log_event(5, 5 * T, "late period 5", "WARN")
    stats = tel.close()
    assert stats.write_error == "" and stats.rows_dropped == 0
    assert stats.rows_recorded == stats.rows_written == 3000 and stats.events_written == 1
    a, b = read_rrd(tmp_path / "thread.rrd"), read_rrd(tmp_path / "process.rrd")
    assert b.row_counts() == a.row_counts()
    assert b.row_counts()["timing/aux"] == 300  # the gaps stay gaps
    for path in COLS:
        assert b.series(path)[2].tolist() == a.series(path)[2].tolist()  # bit for bit
        assert b.series(path)[1].tolist() == a.series(path)[1].tolist()
    assert [e[2:] for e in b.events] == [e[2:] for e in a.events] == [("WARN", "late period 5")]
    assert b.documents == a.documents and "n = 2" in b.documents["config"]
    assert RrdFrames(tmp_path / "process.rrd").complete()


def _os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc (Linux)")
def test_the_control_process_gains_no_thread_and_records_without_a_system_call(
    tmp_path: Path,
) -> None:
    """No thread in this process (Rerun's or ours) can hold the GIL or a core for the
    recorder: the OS thread count is the same before, during and after recording."""
    before = _os_threads()
    tel = ProcessTelemetry(RrdSink(tmp_path / "r.rrd"), recording_name="t", n=2, period_s=T,
                           ring_seconds=60.0)
    tel.fix_columns(COLS)
    _record(tel, _rows(1000))
    during = _os_threads()
    tel.close()
    assert before == during == _os_threads()


def test_a_sink_that_cannot_open_fails_in_the_constructor_naming_the_file(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(TelemetryError, match=r"file/run\.rrd"):
        ProcessTelemetry(RrdSink(blocker / "run.rrd"), recording_name="t", n=2, period_s=T)


def test_only_plain_file_sinks_go_to_a_child() -> None:
    assert supports(RrdSink("x.rrd"))
    assert not supports(RrdSink("x.rrd", free_bytes=lambda _d: 1 << 40))  # only we see it
    with pytest.raises(TelemetryError, match=r"records \.rrd files only"):
        ProcessTelemetry(RrdSink("x.rrd", free_bytes=lambda _d: 1), recording_name="t", n=2,
                         period_s=T)


def test_a_child_far_behind_drops_rows_counted_and_the_loop_never_waits(tmp_path: Path) -> None:
    """The child is stopped (SIGSTOP): the ring fills, later rows are dropped and counted,
    and ``record`` returns at once; the child then writes what the ring held."""
    tel = ProcessTelemetry(RrdSink(tmp_path / "r.rrd"), recording_name="t", n=2, period_s=T,
                           batch_size=50, ring_seconds=0.2)  # 100 rows
    tel.fix_columns(COLS)
    os.kill(tel.pid, signal.SIGSTOP)
    try:
        _record(tel, _rows(160))
    finally:
        os.kill(tel.pid, signal.SIGCONT)
    stats = tel.close()
    assert stats.rows_recorded == 160
    assert stats.rows_dropped == 60 and stats.rows_written == 100
    assert len(read_rrd(tmp_path / "r.rrd").scalars["servo/position"]) == 100


def test_a_dead_child_is_a_telemetry_fault(tmp_path: Path) -> None:
    tel = ProcessTelemetry(RrdSink(tmp_path / "r.rrd"), recording_name="t", n=2, period_s=T)
    tel.fix_columns(COLS)
    _record(tel, _rows(10))
    os.kill(tel.pid, signal.SIGKILL)
    assert _wait_exit(tel.pid, 10.0)
    assert tel.stats().write_error  # seen while running
    with pytest.raises(TelemetryError):
        tel.raise_if_failed()
    _record(tel, _rows(10))  # the loop goes on
    stats = tel.close()
    assert stats.write_error and stats.rows_dropped == 20 - stats.rows_written


_ORPHAN = textwrap.dedent("""
    import os, sys
    from hil.telemetry import RrdSink
    from hil.telemetry.process import ProcessTelemetry
    tel = ProcessTelemetry(RrdSink(sys.argv[1]), recording_name="t", n=2, period_s=0.002,
                           ring_seconds=60.0)
    tel.fix_columns(["servo/position"])
    for i in range(2000):
        tel.record(i, i * 0.002, {"servo/position": float(i)})
    print(tel.pid, flush=True)
    os._exit(3)  # no close: a controller killed mid-run
""")


def test_a_dead_parent_leaves_a_complete_file_with_every_row_it_recorded(tmp_path: Path) -> None:
    rrd = tmp_path / "orphan.rrd"
    proc = subprocess.run([sys.executable, "-c", _ORPHAN, str(rrd)], capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 3, proc.stderr[-2000:]
    child = int(proc.stdout.split()[0])
    assert _wait_exit(child, 60.0), "the recorder outlived its parent"
    assert RrdFrames(rrd).complete()
    # the parent sent its columns and 2000 rows and died at once, often within one poll of
    # the child: the child must still read the pipe to its end (this lost every row in
    # about 1 run of 20 on a loaded machine)
    assert len(read_rrd(rrd).scalars.get("servo/position", [])) == 2000, proc.stderr[-2000:]


def test_a_write_failure_in_the_child_is_loud_and_keeps_the_file_readable(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """EFBIG from Rerun's writer in the child (a 300 KB file-size limit set on the child
    alone, like a full disk): the child says so at once on stderr, the counters carry the
    failure and every row not written, and the file reads back up to the failure."""
    import resource

    rrd = tmp_path / "full.rrd"
    tel = ProcessTelemetry(RrdSink(rrd), recording_name="t", n=2, period_s=T, batch_size=500,
                           ring_seconds=100.0)
    resource.prlimit(tel.pid, resource.RLIMIT_FSIZE, (300_000, 300_000))
    tel.fix_columns(COLS)
    _record(tel, _rows(30000))
    stats = tel.close()
    assert stats.write_error and 0 < stats.rows_written < 30000
    assert stats.rows_dropped == 30000 - stats.rows_written
    assert "telemetry: writing" in capfd.readouterr().err
    rows = len(read_rrd(rrd).scalars.get("servo/position", []))
    assert stats.rows_written <= rows < 30000  # at least what was known written


def test_the_runner_records_real_time_files_in_a_child_and_everything_else_in_process(
    tmp_path: Path,
) -> None:
    """Lockstep has no deadline: its recorder waits rather than drops, in this process; a
    live viewer stays in process too (``supports``); a real-time ``.rrd`` goes to a child
    unless ``[telemetry] separate_process = false``. tests/test_realtime_processes.py shows a
    whole real-time run recorded by the child."""
    import dataclasses

    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG
    from hil.realtime.runner import _open_telemetry, execute, lockstep_drive

    cfg = load_config(DEMO_CONFIG).with_duration(0.2)
    with lockstep_drive(cfg) as (bus, _):
        out = execute(cfg, bus, telemetry_sink=RrdSink(tmp_path / "l.rrd"))
    assert out.telemetry_process is False and out.telemetry_rows > out.result.periods - 1
    assert out.realtime_priority == 0  # lockstep never asks for SCHED_FIFO
    off = dataclasses.replace(cfg, telemetry=dataclasses.replace(cfg.telemetry,
                                                                 separate_process=False))
    for config, realtime, kind in ((cfg, True, ProcessTelemetry), (cfg, False, Telemetry),
                                   (off, True, Telemetry)):
        tel = _open_telemetry(config, RrdSink(tmp_path / f"{kind.__name__}.rrd"), "t",
                              realtime=realtime)
        try:
            assert type(tel) is kind
        finally:
            tel.close()


def test_the_child_leaves_the_controllers_priority_and_cpu(tmp_path: Path) -> None:
    """A controller started under ``chrt -f`` or pinned with ``[timing] cpu``: the child (and
    Rerun's threads, which it starts later) must not compete with the control thread at its
    priority on its CPU. The child moves itself to normal scheduling on every CPU."""
    from hil.realtime.scheduling import realtime_thread

    before = os.sched_getaffinity(0)
    if len(before) < 2:
        pytest.skip("needs two CPUs to show the affinity")
    with realtime_thread(10) as granted:
        if not granted:
            pytest.skip("SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)")
        os.sched_setaffinity(0, {min(before)})
        try:
            tel = ProcessTelemetry(RrdSink(tmp_path / "r.rrd"), recording_name="t", n=2,
                                   period_s=T)
        finally:
            os.sched_setaffinity(0, before)
    try:
        assert os.sched_getscheduler(tel.pid) == os.SCHED_OTHER
        assert os.sched_getaffinity(tel.pid) == before
        assert os.getpgid(tel.pid) != os.getpgid(0)  # a terminal's Ctrl-C is the parent's
    finally:
        tel.close()


def test_closing_a_child_that_does_not_answer_is_bounded_and_a_fault(tmp_path: Path) -> None:
    tel = ProcessTelemetry(RrdSink(tmp_path / "r.rrd"), recording_name="t", n=2, period_s=T)
    tel.fix_columns(COLS)
    _record(tel, _rows(10))
    os.kill(tel.pid, signal.SIGSTOP)
    import time

    t0 = time.monotonic()
    stats = tel.close(timeout_s=1.0)
    assert time.monotonic() - t0 < 10.0  # one deadline for the answer and the exit
    assert stats.write_error and "did not answer" in stats.write_error
    assert _wait_exit(tel.pid, 10.0)  # killed, not left stopped


def test_files_the_child_started_are_listed_even_when_it_dies(tmp_path: Path) -> None:
    import time

    rrd = tmp_path / "rot.rrd"
    tel = ProcessTelemetry(RrdSink(rrd, max_bytes=40_000), recording_name="t", n=2,
                           period_s=T, batch_size=200, ring_seconds=60.0)
    tel.fix_columns(COLS)
    _record(tel, _rows(6000))
    deadline = time.monotonic() + 60.0
    while len(tel.stats().files) < 3 and time.monotonic() < deadline:  # bounded
        time.sleep(0.02)
    os.kill(tel.pid, signal.SIGKILL)
    stats = tel.close()
    assert stats.write_error
    assert len(stats.files) >= 3 and stats.files[0] == str(rrd)
    assert stats.files[1] == str(tmp_path / "rot.001.rrd")
    assert all(Path(f).exists() for f in stats.files)
    assert RrdFrames(Path(stats.files[0])).complete()  # finished before the next began


def test_a_long_non_ascii_event_is_cut_not_replaced(tmp_path: Path) -> None:
    tel = ProcessTelemetry(RrdSink(tmp_path / "e.rrd"), recording_name="t", n=2, period_s=T)
    tel.fix_columns(COLS)
    _record(tel, _rows(5))
    tel.log_event(3, 3 * T, "é" * 900 + "\n∆", "WARN")
    stats = tel.close()
    assert stats.events_written == 1 and stats.send_errors == 0
    (text,) = [e[3] for e in read_rrd(tmp_path / "e.rrd").events]
    assert text.startswith("éééé") and set(text) <= {"é", "\n", "∆"}


def test_a_client_that_cannot_open_leaves_no_recorder_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The recorder starts before the drive client; if the client cannot be made (a bad EDS,
    say) the recorder's child is closed with it."""
    import can

    import hil.realtime.runner as runner
    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG

    made: list[object] = []
    real = runner._open_telemetry

    def spy(*args: object, **kw: object) -> object:
        made.append(real(*args, **kw))  # type: ignore[arg-type]
        return made[-1]

    def refuse(*_a: object) -> object:
        raise runner.ConfigError("drive.eds: not an EDS file")

    monkeypatch.setattr(runner, "_open_telemetry", spy)
    monkeypatch.setattr(runner, "open_client", refuse)
    cfg = load_config(DEMO_CONFIG).with_duration(0.1)
    bus = can.Bus(interface="virtual", channel="no-client")  # real time: a child recorder
    try:
        with pytest.raises(runner.ConfigError, match=r"drive\.eds"):
            runner.execute(cfg, bus, telemetry_sink=RrdSink(tmp_path / "x.rrd"))
    finally:
        bus.shutdown()
    (tel,) = made
    assert isinstance(tel, ProcessTelemetry) and tel.closed
    assert _wait_exit(tel.pid, 10.0)
