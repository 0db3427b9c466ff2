"""CI stops what the tests started by process group and PID (no ``pkill`` by name).

``.ci/run`` runs the suite as the leader of its own process group and kills that group after
it (its ``run_in_group`` block is run here as written); ``tests/conftest.py`` stops every child
the suite started that still runs, with the process group it leads.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from child_processes import SUITE, ChildTracker

ROOT = Path(__file__).resolve().parents[1]
CI_RUN = ROOT / ".ci" / "run"
LINUX = sys.platform.startswith("linux")

#: Starts a child that sleeps (the straggler), prints its PID, and exits with status 3.
LEAVE_A_STRAGGLER = (
    "import subprocess, sys; "
    "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); "
    "print(p.pid, flush=True); sys.exit(3)"
)


def _gone(pid: int) -> bool:
    """No such process, or only its zombie (exited, waiting for a parent to reap it)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _wait_gone(pid: int, proc: subprocess.Popen[str] | None = None) -> bool:
    """Bounded: a SIGKILLed process is gone once the kernel has torn it down (pidfd readable)."""
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        ready, _, _ = select.select([fd], [], [], 10.0)
        return bool(ready) or _gone(pid)
    finally:
        os.close(fd)


def _run_in_group_block() -> str:
    text = CI_RUN.read_text()
    start = text.index("# >>> run_in_group")
    end = text.index("# <<< run_in_group")
    return text[start:end]


def test_ci_run_does_not_kill_by_name() -> None:
    text = CI_RUN.read_text()
    assert "pkill" not in text and "killall" not in text
    assert 'run_in_group .venv/bin/python -m pytest -q' in text


@pytest.mark.skipif(not LINUX, reason="process groups and /proc as on the CI machine")
def test_run_in_group_keeps_the_status_and_stops_the_stragglers() -> None:
    script = _run_in_group_block() + (
        f'run_in_group {sys.executable} -c "{LEAVE_A_STRAGGLER}" || exit $?\n')
    proc = subprocess.run(["bash", "-c", "set -euo pipefail\n" + script], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    straggler = int(proc.stdout.split()[0])
    assert _wait_gone(straggler), f"straggler {straggler} still runs after run_in_group"


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="needs pidfds (Linux >= 5.3)")
def test_tracker_stops_a_child_and_the_group_it_leads() -> None:
    tracker = ChildTracker()
    child = subprocess.Popen([sys.executable, "-c", LEAVE_A_STRAGGLER.replace(
        "sys.exit(3)", "sys.stdin.read()")], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        text=True, start_new_session=True)
    tracker.record(child)
    quiet = subprocess.Popen([sys.executable, "-c", "pass"])
    tracker.record(quiet)
    assert quiet.wait(timeout=30) == 0  # a child that ended on its own is left alone
    try:
        assert child.stdout is not None
        grandchild = int(child.stdout.readline())
        assert os.getpgid(grandchild) == child.pid  # in the group the child leads
        assert tracker.stop_all() == [child.pid]
        assert child.wait(timeout=10) == -9
        assert _wait_gone(grandchild), "the group's other member was not stopped"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        assert child.stdin is not None
        child.stdin.close()
        assert child.stdout is not None
        child.stdout.close()


def test_the_suite_tracks_its_children() -> None:
    """conftest.py installed the tracker: a Popen made by any test is recorded."""
    tracker = SUITE
    if not tracker.supported:
        pytest.skip("no pidfds here")
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        assert any(c.pid == proc.pid for c in tracker._children)
    finally:
        proc.wait(timeout=30)
