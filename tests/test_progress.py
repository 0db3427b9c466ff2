"""Progress on long work (issue 20): a bar with an ETA on a terminal, hidden when stderr is not
one, and a line per stage on stderr in any case (``--json`` mode too: stdout holds the JSON
alone). The terminal is a pseudo-terminal given to the command as its stderr."""

from __future__ import annotations

import fcntl
import json
import os
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

from hil.cli import EXIT_OK
from hil.offline.autotune import max_auto_tune_evaluations
from hil.realtime.demo import DEMO_CONFIG

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
#: tqdm's counter "N/TOTAL [elapsed<remaining" (the remaining time is the ETA)
BAR = re.compile(r"(\d+)/(\d+) \[\d\d:\d\d<")


def _on_a_terminal(argv: list[str], cwd: Path) -> tuple[int, str, str]:
    """Run ``hil ARGV`` with its stderr on a pseudo-terminal; (exit code, stdout, stderr).
    The terminal is read until the command closes it (EOF), so the wait is bounded by the
    command's own end (and a timeout)."""
    master, slave = os.openpty()
    # a terminal's size, 100 columns by 30 rows (a bare pty has none: tqdm would draw nothing)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "hil", *argv], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=slave, stdin=subprocess.DEVNULL)
    os.close(slave)
    chunks: list[bytes] = []
    try:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every writer closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        out, _ = proc.communicate(timeout=300)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out.decode(), b"".join(chunks).decode(errors="replace")


@pytest.fixture(scope="module")
def identification(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo plant identified from its commissioning run (``hil identify --excite``)."""
    path = tmp_path_factory.mktemp("ident") / "ident.json"
    proc = subprocess.run([sys.executable, "-m", "hil", "identify", str(DEMO_CONFIG),
                           "--excite", "--json"], capture_output=True, text=True, timeout=300,
                          check=True)
    path.write_text(proc.stdout)
    # its stages, one line each with the time since the start, on stderr
    stages = [line.split("] ", 1)[1] for line in proc.stderr.splitlines() if "] " in line]
    assert stages[0].startswith("commissioning run: 5 s of excitation")
    assert stages[1].startswith("fitting inertia") and stages[-1] == "done"
    return path


def test_tune_from_an_identification_shows_a_bar_and_its_stages_on_a_terminal(
        identification: Path, tmp_path: Path) -> None:
    code, out, err = _on_a_terminal(
        ["tune", "pid", str(EXAMPLES / "compare" / "pid_nominal_move.toml"), "--from",
         str(identification), "--json", "--duration", "0.3", "--max-evaluations", "4"],
        tmp_path)
    assert code == EXIT_OK, err
    doc = json.loads(out)  # stdout: the JSON alone
    # the bar: counts of the simulated designs against the bound, with an ETA
    counts = [(int(a), int(b)) for a, b in BAR.findall(err)]
    assert counts, err
    assert {b for _, b in counts} == {max_auto_tune_evaluations(4)}
    assert max(a for a, _ in counts) <= doc["evaluations"] <= max_auto_tune_evaluations(4)
    assert "\r" in err  # a line rewritten in place
    # a line per stage, for both reference timings
    for timing in ("current", "ahead"):
        assert f"grid ({timing}):" in err and f"compass polish ({timing}): RMS" in err


def test_tune_from_an_identification_prints_its_stages_in_json_mode(
        identification: Path, tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "tune", "pid",
         str(EXAMPLES / "compare" / "pid_nominal_move.toml"), "--from", str(identification),
         "--json", "--duration", "0.3", "--max-evaluations", "4"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == EXIT_OK, proc.stderr
    json.loads(proc.stdout)  # stdout: the JSON alone
    lines = proc.stderr.splitlines()
    assert [line.split(":")[0].strip() for line in lines] == [
        "grid (current)", "Nelder-Mead (current)", "compass polish (current)",
        "grid (ahead)", "Nelder-Mead (ahead)", "compass polish (ahead)"], proc.stderr
    assert "\r" not in proc.stderr  # not a terminal: no bar


SWEEP = f"""
[sweep]
base = "{EXAMPLES / 'dd_motor_mracs.toml'}"
batch_size = 2
[base.sim]
duration_s = 0.4
metric_start_s = 0.1
[[axis]]
name = "plant.inertia_factor"
values = [1.0, 2.0, 3.0, 4.0]
"""


def test_sweep_shows_a_bar_on_a_terminal_and_its_stages_in_json_mode(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(SWEEP)
    argv = ["sweep", "s.toml", "--workers", "1", "--no-plot", "--json"]
    code, out, err = _on_a_terminal([*argv, "--out", "tty"], tmp_path)
    assert code == EXIT_OK, err
    assert json.loads(out)["cases"] == 4
    assert "hil sweep" in err and "4/4 [" in err and "case" in err, err  # tqdm's bar
    # not a terminal: the stage lines alone
    proc = subprocess.run([sys.executable, "-m", "hil", *argv, "--out", "log"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == EXIT_OK, proc.stderr
    assert json.loads(proc.stdout)["ran"] == 4
    stages = [line.split("] ", 1)[1] for line in proc.stderr.splitlines()]
    assert stages == ["hil sweep: 4 cases in batches of 2 on the local engine, into log",
                      f"hil sweep: done: 4 cases run, 0 already done; table "
                      f"{Path('log') / 'results.parquet'}"], proc.stderr


def test_hil_sim_shows_its_periods_on_a_terminal_and_nothing_without_one(tmp_path: Path) -> None:
    """A long ``hil sim`` draws a bar of its periods with an ETA on a terminal; with ``--json``
    through a pipe its stderr stays free of it (stdout is the JSON alone)."""
    argv = ["sim", str(DEMO_CONFIG), "--duration", "40"]  # 20,000 periods, a bar of 4 steps
    code, _out, err = _on_a_terminal(argv, tmp_path)
    assert code in (0, 1), err[-2000:]  # the run's own verdict; the bar is what is checked
    counts = [(int(a), int(b)) for a, b in BAR.findall(err)]
    assert counts and all(b == 20_000 for _, b in counts), err[-2000:]
    assert any(0 < a < 20_000 for a, _ in counts), counts  # it moved before the end
    proc = subprocess.run([sys.executable, "-m", "hil", *argv, "--json"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert not BAR.search(proc.stderr)
    assert json.loads(proc.stdout)["periods"] > 0


def test_hil_replay_shows_the_periods_it_compared_on_a_terminal(tmp_path: Path) -> None:
    """``hil replay`` of a 20 s lockstep trace (10,000 periods): a bar of the periods
    compared with an ETA, and the replay's own verdict (identical) unchanged."""
    from drivers.trace import TracingBus
    from hil.build.config import load_config
    from hil.realtime.runner import execute, lockstep_drive

    config = EXAMPLES / "dd_motor_mracs.toml"
    cfg = load_config(config).with_duration(20.0)
    trace = tmp_path / "run.blf"
    with lockstep_drive(cfg) as (bus, _):
        traced = TracingBus(bus, trace)
        try:
            assert execute(cfg, traced).result.periods == 10_000
        finally:
            traced.shutdown()
    code, out, err = _on_a_terminal(["replay", str(trace), str(config), "--duration", "20"],
                                    tmp_path)
    assert code == EXIT_OK, out + err[-2000:]
    assert "identical" in out
    counts = [(int(a), int(b)) for a, b in BAR.findall(err)]
    assert counts and all(b == 10_000 for _, b in counts), err[-2000:]
    assert any(0 < a < 10_000 for a, _ in counts), counts


def test_hil_identify_shows_its_commissioning_run_on_a_terminal(tmp_path: Path) -> None:
    """``hil identify --excite`` of 20 s: the commissioning run's periods as a bar, beside
    its stage lines."""
    code, out, err = _on_a_terminal(
        ["identify", str(DEMO_CONFIG), "--excite", "--duration", "20"], tmp_path)
    assert code == EXIT_OK, out + err[-2000:]
    counts = [(int(a), int(b)) for a, b in BAR.findall(err)]
    assert counts and all(b == 10_000 for _, b in counts), err[-2000:]
    assert any(0 < a < 10_000 for a, _ in counts), counts
    assert "commissioning run" in err and "fitting inertia" in err
