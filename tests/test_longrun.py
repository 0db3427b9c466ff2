"""Runs of hours: bounded memory, nothing sized by the run allocated after enable (issue 9).

All in lockstep (simulated drive time), so nothing here depends on the wall clock.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.client import DriveClient
from drivers.protocol import DriveState
from firmware_sim.emulator import Emulator
from hil.build.config import load_config
from hil.cli import EXIT_INTERRUPTED, main
from hil.config.run import RunConfig
from hil.realtime.demo import DEMO_CONFIG
from hil.realtime.loop import StopReason
from hil.realtime.runner import build_firmware, execute, lockstep_drive
from hil.realtime.scheduling import StopFlag, percentiles_us
from hil.realtime.stats import LogHistogram, RunningStats
from hil.telemetry.readback import read_rrd
from hil.telemetry.sinks import RrdFrames


@pytest.fixture(scope="module")
def demo_cfg() -> RunConfig:
    return load_config(DEMO_CONFIG)


def _start_allocation(cfg: RunConfig, duration_s: float, monkeypatch: pytest.MonkeyPatch
                      ) -> tuple[int, int]:
    """Peak bytes traced and blocks left allocated from ENABLE to the first Setpoint sent.

    The run is stopped after 3 setpoints (a Ctrl-C), whatever its duration.
    """
    stop = StopFlag()
    marks: dict[str, Any] = {"sent": 0}
    enable = DriveClient.enable
    send = DriveClient.send_setpoint

    def traced_enable(self: DriveClient, *args: Any, **kwargs: Any) -> Any:
        out = enable(self, *args, **kwargs)
        tracemalloc.start()
        marks["at_enable"] = tracemalloc.take_snapshot()
        tracemalloc.reset_peak()
        return out

    def counted_send(self: DriveClient, *args: Any, **kwargs: Any) -> Any:
        out = send(self, *args, **kwargs)
        marks["sent"] += 1
        if marks["sent"] == 1:
            marks["peak"] = tracemalloc.get_traced_memory()[1]
            diff = tracemalloc.take_snapshot().compare_to(marks["at_enable"], "filename")
            marks["kept"] = sum(d.size_diff for d in diff if d.size_diff > 0)
            tracemalloc.stop()
        if marks["sent"] == 3:
            stop.request()
        return out

    monkeypatch.setattr(DriveClient, "enable", traced_enable)
    monkeypatch.setattr(DriveClient, "send_setpoint", counted_send)
    cfg = cfg.with_duration(duration_s)
    with lockstep_drive(cfg) as (bus, _):
        out = execute(cfg, bus, stop=stop)
    assert out.result.stop_reason is StopReason.INTERRUPTED
    assert out.result.periods == 3
    return int(marks["peak"]), int(marks["kept"])


def test_a_one_hour_run_allocates_at_enable_what_a_one_second_run_does(
    demo_cfg: RunConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 9 item 1: ``ControlLoop.run()`` allocated its per-period arrays after ENABLE (an
    87 ms stall for one hour at T = 2 ms, 130 MB; the drive's watchdog faulted).

    Between ENABLE and the first Setpoint a one-hour run now allocates the same as a one-second
    run (to within 16 kB of interpreter noise) and less than 256 kB in all: whatever the
    duration, the first period is as fast as any other.
    """
    peak_1s, kept_1s = _start_allocation(demo_cfg, 1.0, monkeypatch)
    peak_1h, kept_1h = _start_allocation(demo_cfg, 3600.0, monkeypatch)
    assert peak_1h < 256 * 1024, peak_1h
    assert abs(peak_1h - peak_1s) < 16 * 1024, (peak_1s, peak_1h)
    assert abs(kept_1h - kept_1s) < 16 * 1024, (kept_1s, kept_1h)


_RSS_SCRIPT = textwrap.dedent("""
    import json, resource, sys
    from drivers.client import DriveClient
    from hil.build.config import load_config
    from hil.realtime.demo import DEMO_CONFIG
    from hil.realtime.scheduling import StopFlag
    from hil.realtime.runner import execute, lockstep_drive
    periods = int(sys.argv[1])
    cfg = load_config(DEMO_CONFIG)
    stop = StopFlag()
    send = DriveClient.send_setpoint
    sent = 0
    def counted(self, *args):
        global sent
        send(self, *args)
        sent += 1
        if sent == periods:
            stop.request()  # what Ctrl-C does, after exactly `periods` periods
    DriveClient.send_setpoint = counted
    with lockstep_drive(cfg) as (bus, _):
        out = execute(cfg, bus, until_stopped=True, stop=stop)
    print(json.dumps({"periods": out.result.periods, "stop": str(out.result.stop_reason),
                      "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
""")


def _peak_rss_kb(*periods: int) -> list[int]:
    """Peak RSS of one subprocess per entry of ``periods`` (run side by side)."""
    procs = [subprocess.Popen([sys.executable, "-c", _RSS_SCRIPT, str(p)], text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for p in periods]
    peaks = []
    for p, proc in zip(periods, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr[-2000:]
        out = json.loads(stdout.strip().splitlines()[-1])
        assert out == {**out, "periods": p, "stop": "interrupted"}
        peaks.append(int(out["maxrss_kb"]))
    return peaks


@pytest.mark.slow
def test_peak_rss_of_300k_lockstep_periods_equals_that_of_30k() -> None:
    """Issue 9: a lockstep run of 300,000 periods (10 min at T = 2 ms) peaks at the RSS of one
    of 30,000, within 5 %. Both are ``hil run`` without ``--duration`` (until Ctrl-C, here a
    stop request after exactly that many periods; the reference is the configured 5 s, then
    held). Before, the loop allocated 9 figures per period of the run at its start."""
    small, large = _peak_rss_kb(30_000, 300_000)
    assert large <= 1.05 * small, (small, large)


def test_log_histogram_percentiles_match_the_exact_ones_within_half_a_bucket() -> None:
    rng = np.random.default_rng(9)
    samples = np.concatenate([rng.lognormal(math.log(120e-6), 0.3, 20_000),
                              rng.uniform(1e-3, 5e-3, 30)])  # a tail of stalls
    h = LogHistogram()
    for x in samples.tolist():
        h.record(x)
    exact = percentiles_us(samples)
    got = h.percentiles_us()
    assert got["max_us"] == exact["max_us"]
    for key in ("median_us", "p99_us", "p999_us"):
        assert got[key] == pytest.approx(exact[key], rel=0.011), key
    assert h.count == samples.size and h.buckets == len(h.counts())


def test_log_histogram_edges_and_nan() -> None:
    h = LogHistogram()
    assert math.isnan(h.quantile(0.5)) and math.isnan(h.percentiles_us()["max_us"])
    for x in (0.0, -1e-6, float("nan"), 1e3):
        h.record(x)
    assert h.count == 3  # the NaN is not a sample
    assert h.min_s == -1e-6 and h.max_s == 1e3
    assert h.quantile(1.0) == 1e3 and h.quantile(0.0) == -1e-6
    assert h.counts()[0] == 2 and h.counts()[-1] == 1


def test_running_stats_against_numpy() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0.3, 2.0, 10_001)
    s = RunningStats()
    for v in x.tolist():
        s.add(v)
    s.add(float("inf"))
    assert s.count == x.size and s.nonfinite == 1
    assert s.mean == pytest.approx(x.mean(), rel=1e-12)
    assert s.std == pytest.approx(x.std(), rel=1e-12)
    assert s.rms == pytest.approx(math.sqrt(np.mean(x**2)), rel=1e-12)
    assert s.max_abs == np.max(np.abs(x))


def test_hil_run_without_duration_runs_until_ctrl_c_then_exits_130_with_the_data_flushed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``hil run`` without ``--duration`` runs until Ctrl-C (it ran the configured 5 s): here
    a real SIGINT after 300 periods (the configured reference covers 2500, it never ends by
    itself). Exit 130, torque off, and the .rrd is complete with every period run."""
    channel = "longrun-ctrl-c"
    emulator = Emulator.on_virtual(channel, build_firmware(load_config(DEMO_CONFIG)))
    emulator.start()
    send = DriveClient.send_setpoint
    sent = [0]

    def ctrl_c_after_300(self: DriveClient, *args: Any, **kwargs: Any) -> Any:
        out = send(self, *args, **kwargs)
        sent[0] += 1
        if sent[0] == 300:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(DriveClient, "send_setpoint", ctrl_c_after_300)
    rrd = tmp_path / "until.rrd"
    try:
        code = main(["run", str(DEMO_CONFIG), "-i", "virtual", "-c", channel, "--rrd", str(rrd),
                     "--json"])
        state = emulator.firmware.state
    finally:
        emulator.stop()
        emulator.close()
    out = json.loads(capsys.readouterr().out)
    assert code == EXIT_INTERRUPTED
    assert out["stop_reason"] == "interrupted" and out["periods"] == 300
    assert "torque off (acknowledged)" in out["events"]
    assert state == DriveState.DISABLED
    assert RrdFrames(rrd).complete()
    assert len(read_rrd(rrd).scalars["servo/position"]) == 300
