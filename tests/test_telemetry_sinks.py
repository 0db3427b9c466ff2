"""The web viewer's server process never outlives its owner.

:class:`hil.telemetry.WebViewerSink` starts ``rerun --serve-web`` as a child. These tests
check that ``shutdown()`` stops and reaps it (bounded wait on the ``Popen`` object), that
the child is the server itself (so signals reach it, not a Python wrapper that would
leave the server orphaned), and that a controller killed with SIGKILL still takes the
server with it (Linux parent-death signal; awaited on a pidfd with a timeout).
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hil.telemetry import WebViewerSink
from hil.telemetry.sinks import rerun_executable

EXIT_BOUND_S = 10.0
LINUX = sys.platform.startswith("linux")

#: Runs its argv as a child subreaper: the server orphaned by the killed controller is
#: re-parented to this process and reaped here (this machine's PID 1 reaps only late),
#: and this process exits only once every descendant has.
REAPER = """
import ctypes, os, subprocess, sys
ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
code = subprocess.Popen(sys.argv[1:]).wait()
while True:
    try:
        os.wait()
    except ChildProcessError:
        break
sys.exit(code if code >= 0 else 128 - code)
"""


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_rerun_executable_is_the_native_server_not_the_python_wrapper() -> None:
    exe = Path(rerun_executable())
    with exe.open("rb") as f:
        head = f.read(4)
    assert not head.startswith(b"#!"), f"{exe} is a script: signals would not reach the server"


def test_shutdown_stops_and_reaps_the_server() -> None:
    sink = WebViewerSink()
    try:
        sink.open()
        server = sink.server_process
        assert server is not None and sink.running
        if LINUX:  # the child we signal is the server binary itself
            assert Path(os.readlink(f"/proc/{server.pid}/exe")).name == "rerun"
        assert os.getpgid(server.pid) == server.pid  # leads its own process group
    finally:
        sink.shutdown()
    assert server.wait(timeout=EXIT_BOUND_S) is not None  # bounded; already reaped
    assert not sink.running
    assert not _group_alive(server.pid), "a member of the server's process group is left"
    sink.shutdown()  # idempotent


@pytest.mark.skipif(not hasattr(os, "pidfd_open"), reason="needs os.pidfd_open (Linux >= 5.3)")
def test_server_dies_with_a_sigkilled_controller() -> None:
    script = (
        "import sys\n"
        "from hil.telemetry import WebViewerSink\n"
        "s = WebViewerSink()\n"
        "s.open()\n"
        "import os\n"
        "print(os.getpid(), s.server_process.pid, flush=True)\n"
        "sys.stdin.read()\n"  # block until killed
    )
    reaper = subprocess.Popen(
        [sys.executable, "-c", REAPER, sys.executable, "-c", script],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    pidfd: int | None = None
    try:
        assert reaper.stdout is not None
        ready, _, _ = select.select([reaper.stdout], [], [], 30.0)
        assert ready, "the controller did not report its server within 30 s"
        controller_pid, server_pid = map(int, reaper.stdout.readline().split())
        pidfd = os.pidfd_open(server_pid)
        os.kill(controller_pid, signal.SIGKILL)  # not reaped before the reaper waits for it
        gone, _, _ = select.select([pidfd], [], [], EXIT_BOUND_S)  # readable once it exits
        assert gone, f"server {server_pid} still running {EXIT_BOUND_S} s after its owner died"
        # the reaper exits with the controller's status once the server is reaped too
        assert reaper.wait(timeout=EXIT_BOUND_S) == 128 + signal.SIGKILL
        assert not _group_alive(server_pid), "a member of the server's process group is left"
    finally:
        if pidfd is not None:
            try:
                signal.pidfd_send_signal(pidfd, signal.SIGKILL)  # only if the test failed
            except ProcessLookupError:
                pass
            os.close(pidfd)
        if reaper.poll() is None:
            reaper.kill()
            reaper.wait(timeout=EXIT_BOUND_S)
