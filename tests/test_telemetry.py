"""Telemetry recorder: what goes in comes back out of the .rrd, nothing dropped, safe close.

Every test writes a real recording with the installed rerun-sdk and reads it back with
``rerun.chunk.RrdReader`` (through :func:`hil.telemetry.readback.read_rrd`).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.errors import HilError
from hil.telemetry import (
    VIEW_NAMES,
    MultiSink,
    RrdSink,
    SpawnViewerSink,
    Telemetry,
    TelemetryError,
    WebViewerSink,
    make_sink,
    paths,
    to_toml,
    web_viewer_url,
)
from hil.telemetry.readback import read_rrd
from hil.telemetry.recorder import MAX_EXTRA_BUFFERS

PERIOD_S = 0.002
N_SUB = 3


def _value(i: int, j: int) -> float:
    """A distinct, exactly representable value for period i, column j."""
    return i * 0.5 + j * 1000.0


def _run(
    tel: Telemetry, num_periods: int, columns: tuple[str, ...], start: int = 0
) -> None:
    for i in range(start, start + num_periods):
        tel.record(i, i * PERIOD_S, {c: _value(i, j) for j, c in enumerate(columns)})


def _check_series(rrd: Path, columns: tuple[str, ...], num_periods: int) -> None:
    back = read_rrd(rrd)
    assert back.num_recordings == 1
    assert set(back.row_counts()) == set(columns)
    for j, path in enumerate(columns):
        period, time_ns, value = back.series(path)
        assert len(period) == num_periods, path
        np.testing.assert_array_equal(period, np.arange(num_periods))
        # time timeline is a duration in ns: i*T, to the ns rounding of the SDK
        np.testing.assert_allclose(time_ns, np.arange(num_periods) * PERIOD_S * 1e9, atol=1.0)
        np.testing.assert_array_equal(value, [_value(i, j) for i in range(num_periods)])


def test_record_then_read_back_every_path_and_sample(tmp_path: Path) -> None:
    # 1234 periods: two full batches of 500 and a partial one flushed by close()
    num_periods = 1234
    columns = (*paths.standard_paths(N_SUB, num_theta=4), "servo/velocity")
    config = {
        "plant": {"period_s": PERIOD_S, "n": N_SUB, "num": [1.0], "den": [1.0, 2.0, 0.0]},
        "control": {"law": "ndelay_mracs", "gain": math.inf},
        "name": 'demo "run" ü',
    }
    rrd = tmp_path / "run.rrd"
    tel = Telemetry(
        RrdSink(rrd), recording_name="roundtrip", n=N_SUB, period_s=PERIOD_S, config=config
    )
    _run(tel, num_periods, columns)
    tel.log_event(17, 17 * PERIOD_S, "drive fault: WATCHDOG", "error")
    tel.log_event(900, 900 * PERIOD_S, "deadline miss", "WARNING")
    stats = tel.close()

    assert stats.rows_recorded == stats.rows_written == num_periods
    assert stats.samples_written == num_periods * len(columns)
    assert stats.send_errors == 0 and stats.unknown_keys == 0
    assert stats.batches_sent == 3
    _check_series(rrd, columns, num_periods)

    back = read_rrd(rrd)
    assert sorted(back.events) == [
        (17, round(17 * PERIOD_S * 1e9), "ERROR", "drive fault: WATCHDOG"),
        (900, round(900 * PERIOD_S * 1e9), "WARN", "deadline miss"),
    ]
    assert tomllib.loads(back.documents[paths.CONFIG]) == config
    # the blueprint travels with the recording, with every view of the layout
    assert set(VIEW_NAMES) <= back.blueprint_strings


def test_record_row_matches_record(tmp_path: Path) -> None:
    columns = paths.standard_paths(2)
    rrd = tmp_path / "rows.rrd"
    tel = Telemetry(
        RrdSink(rrd), recording_name="rows", n=2, period_s=PERIOD_S, columns=columns,
        batch_size=64,
    )
    for i in range(300):
        tel.record_row(i, i * PERIOD_S, [_value(i, j) for j in range(len(columns))])
    with pytest.raises(TelemetryError, match="expected"):
        tel.record_row(300, 300 * PERIOD_S, [1.0, 2.0])
    tel.close()
    _check_series(rrd, columns, 300)


def test_missing_key_writes_no_sample_and_unknown_key_is_counted_not_fatal(
    tmp_path: Path,
) -> None:
    """A key absent from a row (a decimated signal) writes no sample there, not a NaN row."""
    rrd = tmp_path / "keys.rrd"
    tel = Telemetry(RrdSink(rrd), recording_name="keys", n=1, period_s=PERIOD_S)
    tel.record(0, 0.0, {"servo/position": 1.0, "servo/error": 2.0})  # fixes the columns
    tel.record(1, PERIOD_S, {"servo/position": 3.0})
    tel.record(2, 2 * PERIOD_S, {"servo/position": 4.0, "servo/bogus": 9.0, "servo/error": 5.0})
    stats = tel.close()
    assert stats.columns == 2 and stats.unknown_keys == 1 and stats.rows_written == 3
    back = read_rrd(rrd)
    assert set(back.row_counts()) == {"servo/position", "servo/error"}
    np.testing.assert_array_equal(back.series("servo/position")[2], [1.0, 3.0, 4.0])
    periods, _, error = back.series("servo/error")
    assert periods.tolist() == [0, 2] and error.tolist() == [2.0, 5.0]
    assert [e[3] for e in back.events] == ["telemetry: key 'servo/bogus' is not a column; ignored"]


def test_background_stall_grows_buffers_within_a_bound_and_counts_what_it_drops(
    tmp_path: Path,
) -> None:
    """Issue 9: telemetry memory is bounded. With the flusher stuck, the recorder grows its pool
    by at most MAX_EXTRA_BUFFERS batches (it grew without limit: a stuck disk or viewer took
    the controller's memory with it); the rows it cannot keep are counted, never silently
    lost, and what was kept is written in full."""
    rrd = tmp_path / "stall.rrd"
    columns = ("servo/position", "timing/reply_latency_us")
    tel = Telemetry(
        RrdSink(rrd), recording_name="stall", n=1, period_s=PERIOD_S, batch_size=50,
        columns=columns,
    )
    # Block the background thread inside its first send until 40 batches were recorded.
    entered, release = threading.Event(), threading.Event()
    real_send = tel.recording.send_columns

    def stalled_send(*args: Any, **kwargs: Any) -> None:
        entered.set()
        assert release.wait(10.0), "test never released the flusher"
        real_send(*args, **kwargs)

    tel.recording.send_columns = stalled_send  # type: ignore[method-assign]
    _run(tel, 50, columns)
    assert entered.wait(10.0)
    _run(tel, 1950, columns, start=50)  # control thread keeps going while the flusher is stuck
    grown = tel.stats().buffers_allocated
    release.set()
    stats = tel.close()
    assert grown == MAX_EXTRA_BUFFERS
    # kept: the one in flight, 3 spares and 7 of the 8 grown; the 8th is the one being filled
    # again and again (its rows dropped) until the flusher frees a buffer
    kept = (1 + 3 + MAX_EXTRA_BUFFERS - 1) * 50
    assert stats.rows_recorded == 2000
    assert stats.rows_written == kept
    assert stats.rows_dropped == 2000 - kept
    assert read_rrd(rrd).row_counts() == dict.fromkeys(columns, kept)


def test_close_is_idempotent_and_record_after_close_is_ignored(tmp_path: Path) -> None:
    rrd = tmp_path / "idem.rrd"
    columns = ("servo/position",)
    tel = Telemetry(RrdSink(rrd), recording_name="idem", n=1, period_s=PERIOD_S)
    _run(tel, 10, columns)
    first = tel.close()
    size = rrd.stat().st_size
    second = tel.close()
    tel.record(10, 10 * PERIOD_S, {"servo/position": 1.0})
    tel.log_event(10, 10 * PERIOD_S, "late", "INFO")
    assert first == second and tel.closed
    assert tel.stats().rows_after_close == 1
    assert rrd.stat().st_size == size
    _check_series(rrd, columns, 10)


def test_exception_in_the_loop_still_leaves_a_complete_file(tmp_path: Path) -> None:
    rrd = tmp_path / "exc.rrd"
    columns = ("servo/position", "servo/error")
    with pytest.raises(ZeroDivisionError):
        with Telemetry(RrdSink(rrd), recording_name="exc", n=1, period_s=PERIOD_S) as tel:
            for i in range(10_000):
                tel.record(i, i * PERIOD_S, {c: _value(i, j) for j, c in enumerate(columns)})
                if i == 700:
                    _ = 1 / 0
    _check_series(rrd, columns, 701)


_CHILD = textwrap.dedent(
    """
    import sys, os
    from hil.telemetry import RrdSink, Telemetry
    mode, rrd = sys.argv[1], sys.argv[2]
    tel = Telemetry(RrdSink(rrd), recording_name=mode, n=1, period_s=0.002)
    try:
        for i in range(2000):
            tel.record(i, i * 0.002, {"servo/position": i * 0.5, "servo/error": i * 0.5 + 1000.0})
            if i == 1499:
                if mode == "sigint":
                    print("ready", flush=True)
                    sys.stdin.readline()  # the parent sends SIGINT while we wait here
                elif mode == "atexit":
                    raise SystemExit(3)  # no close(): the atexit hook must finalise the file
    finally:
        if mode == "sigint":
            tel.close()
    """
)


@pytest.mark.parametrize("mode", ["sigint", "atexit"])
def test_process_exit_paths_leave_a_complete_file(tmp_path: Path, mode: str) -> None:
    rrd = tmp_path / f"{mode}.rrd"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, mode, str(rrd)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        if mode == "sigint":
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "ready"
            proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    # SystemExit(3); an uncaught KeyboardInterrupt makes Python exit by SIGINT itself
    expected_rc = 3 if mode == "atexit" else -signal.SIGINT
    assert proc.returncode == expected_rc, err
    # periods 0..1499 were recorded before the interruption
    _check_series(rrd, ("servo/position", "servo/error"), 1500)


def test_spawn_without_display_fails_fast_with_a_clear_reason(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    if sys.platform in ("darwin", "win32"):
        pytest.skip("these platforms always have a display")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    start = time.monotonic()
    with pytest.raises(TelemetryError, match="no display") as info:
        SpawnViewerSink()
    assert time.monotonic() - start < 1.0
    assert isinstance(info.value, HilError) and isinstance(info.value, RuntimeError)
    with pytest.raises(TelemetryError, match="--serve-web"):
        make_sink(spawn=True)


def test_spawned_viewer_that_cannot_open_a_window_fails_with_its_reason(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    if not sys.platform.startswith("linux") or Path("/tmp/.X11-unix/X77").exists():
        pytest.skip("needs Linux with no X server on display :77")
    monkeypatch.setenv("DISPLAY", ":77")  # set, but nothing serves it
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    start = time.monotonic()
    with pytest.raises(TelemetryError, match="exited with code") as info:
        Telemetry(SpawnViewerSink(start_timeout_s=10.0), recording_name="x", n=1,
                  period_s=PERIOD_S)
    assert time.monotonic() - start < 10.0
    assert "X server" in str(info.value) or "display" in str(info.value).lower()


def test_make_sink_combinations(tmp_path: Path) -> None:
    assert make_sink() is None
    single = make_sink(tmp_path / "a.rrd")
    assert isinstance(single, RrdSink) and single.description == str(tmp_path / "a.rrd")
    assert single.path == tmp_path / "a.rrd"
    web = WebViewerSink(grpc_port=40001, web_port=40002)  # not opened: nothing listens
    assert web.url == (
        "http://127.0.0.1:40002/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A40001%2Fproxy"
    )
    assert web_viewer_url(MultiSink(single, web)) == web.url
    assert web_viewer_url(single) is None and web_viewer_url(None) is None
    both = MultiSink(RrdSink(tmp_path / "b.rrd"), RrdSink(tmp_path / "c.rrd"))
    tel = Telemetry(both, recording_name="tee", n=1, period_s=PERIOD_S)
    _run(tel, 20, ("servo/position",))
    tel.close()
    for name in ("b.rrd", "c.rrd"):
        _check_series(tmp_path / name, ("servo/position",), 20)


def test_invalid_arguments_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match="batch_size"):
        Telemetry(RrdSink(tmp_path / "x.rrd"), recording_name="x", n=1, period_s=PERIOD_S,
                  batch_size=0)
    with pytest.raises(TelemetryError, match="duplicate"):
        Telemetry(RrdSink(tmp_path / "y.rrd"), recording_name="y", n=1, period_s=PERIOD_S,
                  columns=["servo/error", "servo/error"])
    with pytest.raises(TelemetryError, match="reserved"):
        Telemetry(RrdSink(tmp_path / "z.rrd"), recording_name="z", n=1, period_s=PERIOD_S,
                  columns=[paths.EVENTS])


def test_to_toml_round_trips_through_tomllib() -> None:
    config: dict[str, Any] = {
        "title": "line1\nline2 \"quoted\" \\ tab\t ü θ̂",
        "flag": True,
        "count": -3,
        "gain": 1e-05,
        "limits": [-math.inf, math.inf],
        "nested": {"deeper": {"x": 1.5, "names": ["a", "b"]}, "y": 2},
        "empty": {},
        "weird key.with dots": 1,
        "np": {"scalar": np.float64(0.25), "vector": np.array([1.0, 2.0])},
    }
    parsed = tomllib.loads(to_toml({**config, "omitted": None}))
    expected = {**config, "np": {"scalar": 0.25, "vector": [1.0, 2.0]}}
    assert parsed == expected
    assert math.isnan(tomllib.loads(to_toml({"v": float("nan")}))["v"])


def test_torque_and_theta_paths() -> None:
    assert paths.torque_path(1) == "servo/torque/u1"
    assert paths.theta_path(0) == "adaptive/theta/0"
    with pytest.raises(ValueError):
        paths.torque_path(0)
    std = paths.standard_paths(4, num_theta=2)
    assert len(std) == len(set(std))
    assert [p for p in std if p.startswith("servo/torque/")] == [
        f"servo/torque/u{j}" for j in range(1, 5)
    ]
    assert all(p.startswith("servo/") for p in std[:3])


class _ClosesMidway(Mapping[str, float]):
    """A row whose iteration calls ``close()`` halfway, as a signal handler could."""

    def __init__(self, tel: Telemetry, row: dict[str, float]) -> None:
        self._tel, self._row = tel, row

    def __getitem__(self, key: str) -> float:
        return self._row[key]

    def __len__(self) -> int:
        return len(self._row)

    def __iter__(self) -> Iterator[str]:
        for k, key in enumerate(self._row):
            if k == len(self._row) // 2:
                self._tel.close()
            yield key


def test_close_interrupting_record_sends_each_row_once(tmp_path: Path) -> None:
    rrd = tmp_path / "midway.rrd"
    columns = ("servo/position", "servo/error", "timing/slack_us", "timing/miss")
    tel = Telemetry(
        RrdSink(rrd), recording_name="midway", n=1, period_s=PERIOD_S, batch_size=100,
        columns=columns,
    )
    _run(tel, 250, columns)  # two batches sent or queued, 50 rows in the open one
    tel.record(250, 250 * PERIOD_S, _ClosesMidway(tel, {c: -1.0 for c in columns}))
    assert tel.closed
    # the interrupted period 250 was not complete when close() sealed the batch
    _check_series(rrd, columns, 250)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux")
def test_flusher_thread_runs_niced(tmp_path: Path) -> None:
    tel = Telemetry(RrdSink(tmp_path / "nice.rrd"), recording_name="nice", n=1, period_s=PERIOD_S)
    try:
        tid = tel._thread.native_id
        assert tid is not None
        base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        assert tel._flusher_ready.wait(10.0)  # the flusher renices itself when it starts
        assert os.getpriority(os.PRIO_PROCESS, tid) == min(19, base + 10)
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    finally:
        tel.close()


def test_a_runs_events_name_enable_moves_misses_lost_feedback_live_changes_and_the_fault(
        tmp_path: Path) -> None:
    """The Events panel of a real run (the demo's law in lockstep against the emulator, its
    recording read back): the enable, each move's start and end, a setpoint the drive missed,
    a Feedback lost on the bus, a live change with its old and new value, and the drive's
    fault that ends the run, each at its period."""
    from firmware_sim.faults import FaultConfig, FaultInjector
    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG
    from hil.realtime.loop import StopReason
    from hil.realtime.runner import execute, lockstep_drive

    cfg = load_config(DEMO_CONFIG).with_duration(2.0)
    faults = FaultInjector(FaultConfig(seed=3, drop_rx=0.01, drop_tx=0.01, fault_at_s=1.9))
    rrd = tmp_path / "run.rrd"
    with lockstep_drive(cfg, faults=faults) as (bus, _):
        out = execute(cfg, bus, telemetry_sink=RrdSink(rrd),
                      changes=[{"period": 300, "name": "reference.offset_rad", "new": 0.01}])
    res = out.result
    assert res.stop_reason is StopReason.DRIVE_FAULT, res.message
    events = read_rrd(rrd).events
    by_text = [(p, level, text) for p, _, level, text in sorted(events)]

    def first(prefix: str) -> tuple[int, str, str]:
        hit = [e for e in by_text if e[2].startswith(prefix)]
        assert hit, (prefix, by_text)
        return hit[0]

    assert first("drive enabled")[:2] == (0, "INFO")
    moves = [e for e in by_text if e[2].startswith("move ")]
    assert moves[0][2].startswith("move starts") and moves[1][2].startswith("move ends")
    assert moves[0][0] < moves[1][0]
    live = first("live: ")
    assert live == (300, "INFO", "live: reference.offset_rad 0 -> 0.01 rad")  # old -> new
    assert first("late period")[1] == "WARN" and "drive missed the setpoint" in first(
        "late period")[2]
    assert first("Feedback of period")[1] == "WARN"
    fault = [e for e in by_text if e[1] == "ERROR"]
    assert fault and fault[-1][0] == res.periods and "fault" in fault[-1][2].lower(), by_text


def _views(container: Any) -> Iterator[Any]:
    for item in container.contents:
        if hasattr(item, "origin"):
            yield item
        else:
            yield from _views(item)


#: The unit each standard path is in (docs/units.md; estimates: eq. 36 on the DD motor).
UNITS = {
    paths.SERVO_REFERENCE: "rad", paths.SERVO_POSITION: "rad", paths.SERVO_ERROR: "rad",
    paths.SERVO_ERROR_COUNTS: "counts", "servo/torque/**": "N·m",
    "+ adaptive/theta/**": "pure numbers", "adaptive/theta/b/**": "rad/(N·m)",
    **{paths.estimate_path(t): "rad" for t in ("bias", "coulomb", "viscous")},
    paths.ADAPTIVE_TRACE_P: "pure number",
    paths.ADAPTIVE_V: "rad", paths.ADAPTIVE_MR_ERROR: "rad",
    paths.ADAPTIVE_PREDICTION_ERROR: "rad", paths.TIMING_REPLY_LATENCY_US: "µs",
    paths.TIMING_SLACK_US: "µs", paths.TIMING_WAKE_LATENCY_US: "µs",
    paths.TIMING_COMPUTE_US: "µs", paths.TIMING_MISS: "0/1", paths.DRIVE_CLAMPED: "0/1",
    paths.DRIVE_CONSECUTIVE_MISSES: "count", "bus/**": "frames",
    paths.DRIVE_STATE: "0 boot, 1 disabled, 2 enabled, 3 fault",
}


def test_every_plot_names_the_unit_of_its_series_and_no_series_flattens_another() -> None:
    from hil.adaptive.friction import LOAD_TERMS
    from hil.telemetry.blueprint import LOAD_TERM_NAMES, SERIES_STYLES, servo_blueprint

    assert LOAD_TERM_NAMES == LOAD_TERMS  # the blueprint's copy of the law's load terms

    views = list(_views(servo_blueprint().root_container))
    assert [v.name for v in views] == list(VIEW_NAMES)
    plots = [v for v in views if type(v).__name__ == "TimeSeriesView"]
    assert len(plots) == len(VIEW_NAMES) - 2  # all but the event log and the configuration
    where: dict[str, str] = {}
    for view in plots:
        shown = [c for c in view.contents if not c.startswith("- ")]
        for path in shown:
            assert path in UNITS, (view.name, path)  # every series has a known unit...
            assert f"({UNITS[path]}" in view.name or f", {UNITS[path]}" in view.name, (
                view.name, path)  # ...which its plot's title names
            where[path] = view.name
    # estimates of different magnitudes in different plots: b0 ~ 40 next to a_k ~ 1 or a
    # load term ~ 0.01 would flatten them, as Coulomb ~ 10 the bias; trace P (~1e-3..1e3)
    # apart from v (rad)
    groups = ["+ adaptive/theta/**", "adaptive/theta/b/**", paths.ADAPTIVE_TRACE_P,
              paths.ADAPTIVE_V, *(paths.estimate_path(t) for t in LOAD_TERMS)]
    assert len({where[g] for g in groups}) == len(groups)
    assert paths.estimate_path("a1").startswith("adaptive/theta/a/")
    assert paths.estimate_path("b1_0").startswith("adaptive/theta/b/")
    assert paths.estimate_path("coulomb").startswith("adaptive/theta/load/")
    # the reference distinguishable from the position it covers: another colour, thinner,
    # drawn on top (the viewer draws a view's series in path order)
    ref, pos = SERIES_STYLES[paths.SERVO_REFERENCE], SERIES_STYLES[paths.SERVO_POSITION]
    assert where[paths.SERVO_REFERENCE] == where[paths.SERVO_POSITION]
    assert ref.color != pos.color and ref.width * 2 <= pos.width
    assert sorted([paths.SERVO_REFERENCE, paths.SERVO_POSITION])[-1] == paths.SERVO_REFERENCE
