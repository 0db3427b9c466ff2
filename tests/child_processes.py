"""The suite stops what it started: every child process, and the process group it leads.

:class:`ChildTracker` records each :class:`subprocess.Popen` the test process creates (a pidfd
per child, so a recycled PID is never signalled) and, at the end of the session, SIGKILLs the
ones still running: the whole process group when the child leads its own (a Rerun server,
Chromium, anything started with ``start_new_session``), else the child itself. A child's
children that stay in the suite's own process group are stopped by ``.ci/run``, which runs the
suite as the leader of a process group and kills that group afterwards.

Only Linux has pidfds; elsewhere the tracker records nothing.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import threading
from dataclasses import dataclass
from typing import Any

__all__ = ["SUITE", "ChildTracker"]


@dataclass
class _Child:
    pid: int
    pidfd: int
    leads_group: bool


def _exited(pidfd: int) -> bool:
    """A pidfd becomes readable once its process has exited (zombie or reaped)."""
    ready, _, _ = select.select([pidfd], [], [], 0.0)
    return bool(ready)


def _unreaped(pidfd: int) -> bool:
    """The process exited but is still this process's unreaped child (a zombie)."""
    try:
        info = os.waitid(os.P_PIDFD, pidfd, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except (ChildProcessError, OSError, AttributeError):
        return False
    return info is not None


class ChildTracker:
    """Records child processes and stops those still running (see the module docstring)."""

    def __init__(self) -> None:
        self._children: list[_Child] = []
        self._lock = threading.Lock()
        self._original_init: Any = None

    @property
    def supported(self) -> bool:
        return hasattr(os, "pidfd_open") and hasattr(signal, "pidfd_send_signal")

    def record(self, proc: subprocess.Popen[Any]) -> None:
        """Track ``proc`` (a started child of this process)."""
        if not self.supported or proc.pid is None:
            return
        try:
            pidfd = os.pidfd_open(proc.pid)
            leads_group = os.getpgid(proc.pid) == proc.pid
        except (ProcessLookupError, PermissionError, OSError):
            return  # already gone
        with self._lock:
            self._prune()
            self._children.append(_Child(proc.pid, pidfd, leads_group))

    def _prune(self) -> None:
        """Forget children that have exited and lead no group (nothing left to stop)."""
        keep = []
        for child in self._children:
            if not child.leads_group and _exited(child.pidfd):
                os.close(child.pidfd)
            else:
                keep.append(child)
        self._children = keep

    def install(self) -> None:
        """Record every ``subprocess.Popen`` created from now on in this process."""
        if not self.supported or self._original_init is not None:
            return
        original = subprocess.Popen.__init__
        tracker = self

        def init(self: subprocess.Popen[Any], *args: Any, **kwargs: Any) -> None:
            original(self, *args, **kwargs)
            tracker.record(self)

        self._original_init = original
        subprocess.Popen.__init__ = init  # type: ignore[method-assign]

    def uninstall(self) -> None:
        if self._original_init is not None:
            subprocess.Popen.__init__ = self._original_init  # type: ignore[method-assign]
            self._original_init = None

    def stop_all(self) -> list[int]:
        """SIGKILL every tracked child still running (its group if it leads one).

        Returns the PIDs that were still running (or whose group still had members).
        """
        stopped = []
        with self._lock:
            children, self._children = self._children, []
        for child in children:
            alive = not _exited(child.pidfd)
            if alive:
                stopped.append(child.pid)
                with contextlib.suppress(ProcessLookupError):
                    signal.pidfd_send_signal(child.pidfd, signal.SIGKILL)
            if child.leads_group and (alive or _unreaped(child.pidfd)):
                # While the leader is not reaped its PID, hence the group id, cannot be reused:
                # the group is the one the child started (stragglers included).
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(child.pid, signal.SIGKILL)
            os.close(child.pidfd)
        return stopped


#: The suite's tracker: installed by ``tests/conftest.py``, stopped at the end of the session.
SUITE = ChildTracker()
