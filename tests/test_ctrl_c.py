"""Ctrl-C on every long command of the README: exit 130, one line, no traceback (issue 20).

Each command runs as its own process group and gets SIGINT as a terminal's Ctrl-C would
deliver it, once it is busy: the wait for that is bounded (its CPU time, or its first line of
output), never a fixed sleep.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.cli import EXIT_INTERRUPTED
from hil.realtime.demo import DEMO_CONFIG

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _cpu_s(pid: int) -> float:
    """User + system CPU time of ``pid`` so far, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _interrupt_when_busy(argv: list[str], busy_cpu_s: float, tmp_path: Path,
                         program: tuple[str, ...] = ("-m", "hil")) -> tuple[int, str]:
    proc = subprocess.Popen([sys.executable, *program, *argv], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while _cpu_s(proc.pid) < busy_cpu_s:
            assert proc.poll() is None, "the command ended before it was interrupted"
            assert time.monotonic() < deadline, "the command never got busy"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, out + err


@pytest.mark.parametrize("argv, busy", [
    (["sim", str(DEMO_CONFIG), "--duration", "3000"], 2.0),
    (["demo", "--lockstep", "--duration", "3000", "--no-telemetry"], 2.0),
    (["demo", "--duration", "3000", "--no-telemetry"], 2.0),
    (["tune", "pid", str(EXAMPLES / "compare" / "pid_nominal_move.toml")], 2.0),
    (["sweep", "long_sweep.toml", "--out", "sweep-out", "--workers", "1"], 1.0),
    (["identify", str(DEMO_CONFIG), "--excite", "--duration", "600"], 2.0),
], ids=["sim", "demo-lockstep", "demo-realtime", "tune", "sweep", "identify"])
def test_ctrl_c_is_exit_130_without_a_traceback(argv: list[str], busy: float,
                                                tmp_path: Path) -> None:
    # A sweep long enough to be interrupted (50,000 cases; the shipped ones take seconds).
    mc = (EXAMPLES / "sweeps" / "mizuno49_theta0_mc.toml").read_text()
    (tmp_path / "long_sweep.toml").write_text(
        mc.replace("samples = 100", "samples = 25000")
        .replace('"../mizuno_sec6_n', f'"{EXAMPLES}/mizuno_sec6_n'))
    code, err = _interrupt_when_busy(argv, busy, tmp_path)
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "interrupted" in err, err  # said in one line (the command's, or the summary's)


def test_ctrl_c_stops_the_emulator_cleanly(tmp_path: Path) -> None:
    """``hil emulate`` is a server that runs until Ctrl-C: once it printed its ENDPOINT line (a
    bounded wait on its output), SIGINT to its process group ends it as its docs say, torque
    off, its COUNTERS line, exit 0 (a server stopped normally), no traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "hil", "emulate", "--transport", "socketcand"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # ENDPOINT ... (the emulator is up); EOF if it died
        assert line.startswith("ENDPOINT"), line
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    assert "COUNTERS" in out
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err


def test_ctrl_c_ends_hil_run_with_130_after_torque_off(tmp_path: Path) -> None:
    """``hil run`` without ``--duration`` runs until Ctrl-C: against the emulator as a
    socketcand hub, SIGINT once the run is busy gives 130, the summary, no traceback."""
    emu = subprocess.Popen([sys.executable, "-m", "hil", "emulate", "--transport", "socketcand"],
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                           text=True, start_new_session=True)
    try:
        assert emu.stdout is not None
        endpoint = emu.stdout.readline().split()  # ENDPOINT socketcand HOST PORT CHANNEL
        assert endpoint[:2] == ["ENDPOINT", "socketcand"], endpoint
        host, port, channel = endpoint[2], endpoint[3], endpoint[4]
        code, out = _interrupt_when_busy(
            ["run", str(DEMO_CONFIG), "-i", "socketcand", "-c", channel, "--host", host,
             "--port", port, "--no-telemetry", "--no-ctl"], 2.0, tmp_path)
    finally:
        os.killpg(emu.pid, signal.SIGTERM)
        emu.communicate(timeout=30)
    assert code == EXIT_INTERRUPTED, out
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out
    assert "interrupted" in out


def test_ctrl_c_ends_hil_replay_with_130(tmp_path: Path) -> None:
    """``hil replay`` of a long trace (a lockstep run of 160 s, 80,000 periods: seconds to
    replay) interrupted once busy: 130, one line, no traceback."""
    from drivers.trace import TracingBus
    from hil.build.config import load_config
    from hil.realtime.runner import execute, lockstep_drive

    config = EXAMPLES / "dd_motor_mracs.toml"
    cfg = load_config(config).with_duration(160.0)
    trace = tmp_path / "long.blf"
    with lockstep_drive(cfg) as (bus, _):
        traced = TracingBus(bus, trace)
        try:
            assert execute(cfg, traced).result.periods == 80000
        finally:
            traced.shutdown()
    code, err = _interrupt_when_busy(["replay", str(trace), str(config), "--duration", "160"],
                                     2.0, tmp_path)
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    (line,) = err.strip().splitlines()  # one line: how far it got, identical so far
    assert line.startswith("hil replay: interrupted after "), line
    assert line.endswith(" periods of the trace (identical so far)"), line
    replayed = int(line.split("after ")[1].split(" ")[0].replace(",", ""))
    assert 0 < replayed < 80000, line


def _interrupt_after_line(cmd: list[str], prefix: str, tmp_path: Path) -> tuple[int, str]:
    """Run ``cmd``; once it printed a stderr line starting with ``prefix`` (a bounded wait:
    EOF if it dies first), SIGINT its process group; (exit code, all of stderr)."""
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    seen: list[str] = []
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            seen.append(line)
            if line.startswith(prefix):
                break
        assert proc.poll() is None, "".join(seen)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, "".join(seen) + err


def test_ctrl_c_ends_tools_robustness_with_130(tmp_path: Path) -> None:
    """tools/robustness.py (minutes on a process pool): Ctrl-C once its pool works (its
    first stage line) gives 130 and its one line, no traceback from it or its workers."""
    code, err = _interrupt_after_line(
        [sys.executable, str(ROOT / "tools" / "robustness.py"), "--out", str(tmp_path / "o"),
         "--jobs", "2"], "robustness: ", tmp_path)
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == (
        "robustness: interrupted (the cells written so far are in --out)"), err


def test_ctrl_c_ends_tools_reproduce_papers_with_130(tmp_path: Path) -> None:
    """tools/reproduce_papers.py with its plots (12 runs, a plot after each): Ctrl-C once
    its first plot is written gives 130 and its one line. (A CPU-time trigger was flaky: the
    generated law step made the whole job about 5 s of CPU, so a 3 s trigger could land as
    it exited.)"""
    pytest.importorskip("matplotlib")
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "reproduce_papers.py"),
                             "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while not any(out.glob("*.png")):  # a bounded wait on the job's own progress
            assert proc.poll() is None, "the job ended before its first plot"
            assert time.monotonic() < deadline, "no plot within 120 s"
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    code, err = proc.returncode, stdout + stderr
    assert len(list(out.glob("*.png"))) < 16, "interrupted only at its end"
    assert code == EXIT_INTERRUPTED, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.strip().splitlines()[-1] == (
        "reproduce_papers: interrupted (the runs finished so far were printed)"), err
