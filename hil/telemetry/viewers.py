"""Viewer sinks: a spawned native Rerun viewer and a web viewer, each a ``rerun`` process.

Every server is bound to 127.0.0.1 (docs/architecture.md#safety): the SDK's own ``rr.spawn()``
and ``rr.serve_web_viewer()`` listen on 0.0.0.0, so these sinks start the ``rerun`` CLI
themselves with ``--bind 127.0.0.1`` and stream to it with a gRPC client sink. Split from
:mod:`hil.telemetry.sinks`, which re-exports every public name here.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import tempfile
import time
import urllib.parse
from collections.abc import Sequence
from pathlib import Path

import rerun as rr

from hil.telemetry.errors import TelemetryError
from hil.telemetry.sinks_base import LOCALHOST, RerunSink

__all__ = ["SpawnViewerSink", "WebViewerSink", "display_available", "free_local_port",
           "rerun_executable"]


def rerun_executable() -> str:
    """Path of the native ``rerun`` viewer binary that ships with the installed rerun-sdk.

    The ``rerun`` console script in the venv's ``bin/`` is a Python wrapper that runs the
    native binary (``rerun_cli/rerun``) as *its* child and forwards no signal: stopping the
    wrapper, or the parent-death signal reaching it, would leave the real server running
    as an orphan. So the binary inside the ``rerun_cli`` package is preferred; the
    wrapper (next to the interpreter, then on ``PATH``) is the fallback.

    Raises
    ------
    TelemetryError
        If no ``rerun`` executable is found.
    """
    suffix = ".exe" if sys.platform.startswith("win") else ""
    candidates: list[Path] = []
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        package = Path(spec.origin).parent
        if sys.platform == "darwin":
            candidates.append(package / "Rerun.app" / "Contents" / "MacOS" / "Rerun")
        candidates.append(package / f"rerun{suffix}")
    candidates += [
        Path(sys.executable).parent / f"rerun{suffix}",
        Path(sysconfig.get_path("scripts")) / f"rerun{suffix}",
    ]
    for candidate in candidates:
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    found = shutil.which("rerun")
    if found is None:
        raise TelemetryError("the `rerun` CLI (from rerun-sdk) is not installed next to Python")
    return found


def display_available(environ: dict[str, str] | None = None) -> bool:
    """Whether a native viewer window can open (X11 ``DISPLAY`` or ``WAYLAND_DISPLAY`` set).

    macOS and Windows always have a display; on Linux and other Unixes without either
    variable a spawned viewer cannot open a window (the SDK's ``rr.spawn`` then blocks
    about 11 s and the data is lost; docs/architecture.md#telemetry).
    """
    env = os.environ if environ is None else environ
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def free_local_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOCALHOST, 0))
        port: int = probe.getsockname()[1]
        return port


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex((LOCALHOST, port)) == 0


def _with_parent_death_signal(argv: list[str]) -> list[str]:
    """Prefix ``argv`` so Linux SIGTERMs the child when the controller dies (even by SIGKILL).

    Uses util-linux ``setpriv --pdeathsig``, which sets ``PR_SET_PDEATHSIG`` in the forked
    child and then execs ``argv`` (the setting survives ``execve``), so no Python code runs
    between fork and exec (a ``preexec_fn`` is not safe in a process running Rerun's
    threads). ``argv[0]`` must be the server itself, not a wrapper that forks it again:
    the signal reaches only the direct child (see :func:`rerun_executable`).

    Limitations (``prctl(2)``): the "parent" is the *thread* that forked, so the child
    is signalled when that thread exits, not only when the process does: start the sink
    from a thread that lives as long as the run (the main thread). If the parent dies
    between the fork and the ``prctl`` the child is not signalled. Without ``setpriv``
    (or off Linux) nothing is added and only :meth:`_RerunProcess.stop` / ``atexit``
    clean up.
    """
    setpriv = shutil.which("setpriv")
    if sys.platform.startswith("linux") and setpriv is not None:
        return [setpriv, "--pdeathsig", "TERM", "--", *argv]
    return argv


class _RerunProcess:
    """A ``rerun`` CLI child process whose listening ports are awaited with a bound.

    After the ports listen, the process must stay up for ``settle_s`` more: the native
    viewer opens its gRPC port *before* it fails to open a window (~50 ms later). Its
    log goes to an anonymous temporary file whose tail is quoted in errors.

    The child leads a new session and process group (``start_new_session``): a Ctrl-C
    in the terminal does not reach it before the controller has torn down, and
    :meth:`stop` signals the whole group, so anything the viewer forked goes too.
    """

    def __init__(
        self,
        args: Sequence[str],
        ports: Sequence[int],
        start_timeout_s: float,
        *,
        die_with_parent: bool,
        settle_s: float = 0.5,
    ) -> None:
        env = dict(os.environ)
        argv = [rerun_executable(), *args]
        if die_with_parent:
            argv = _with_parent_death_signal(argv)
        env["RERUN_APP_ONLY"] = "true"  # as rr.spawn does: no analytics opt-in prompt
        self._log = tempfile.TemporaryFile()
        self._args = " ".join(args)
        try:
            self.process = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        except OSError as err:
            self._log.close()
            raise TelemetryError(f"could not start the rerun viewer: {err}") from err
        try:
            self._await_ports(ports, start_timeout_s, settle_s)
        except BaseException:  # a timeout, Ctrl-C: never leave the child behind
            self.stop(close_log=False)
            raise

    def _await_ports(self, ports: Sequence[int], start_timeout_s: float, settle_s: float) -> None:
        deadline = time.monotonic() + start_timeout_s
        pending = list(ports)
        settled_at: float | None = None
        while True:
            if self.process.poll() is not None:
                raise self._failure(f"exited with code {self.process.returncode} while starting")
            now = time.monotonic()
            if pending and _port_open(pending[0]):
                pending.pop(0)
                continue
            if not pending:
                if settled_at is None:
                    settled_at = now + settle_s
                elif now >= settled_at:
                    return
            elif now > deadline:
                raise self._failure(
                    f"did not listen on 127.0.0.1:{pending[0]} within {start_timeout_s:g} s"
                )
            time.sleep(0.05)

    def _failure(self, what: str) -> TelemetryError:
        self.stop(close_log=False)
        tail = ""
        with contextlib.suppress(OSError, ValueError):
            self._log.seek(0)
            text = self._log.read().decode("utf-8", "replace")
            lines = [ln for ln in text.splitlines() if ln.strip()]
            tail = lines[-1][-300:] if lines else ""
        self._log.close()
        message = f"the rerun viewer ({self._args}) {what}"
        return TelemetryError(f"{message}: {tail}" if tail else message)

    def _signal_group(self, signum: int) -> None:
        """Send ``signum`` to the child's process group (the child itself if that fails)."""
        try:
            os.killpg(self.process.pid, signum)
        except (ProcessLookupError, PermissionError):
            if self.process.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    self.process.send_signal(signum)

    def stop(self, timeout_s: float = 5.0, *, close_log: bool = True) -> None:
        """SIGTERM the process group, wait (bounded), then SIGKILL it. Idempotent.

        On return the child has been reaped and no member of its group is left.
        """
        if self.process.returncode is None:
            self._signal_group(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self.process.wait(timeout=timeout_s)
            # stragglers the viewer forked: the group outlives its leader while they run,
            # and Linux does not reuse a PID that is still some live process's group id
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.process.pid, signal.SIGKILL)
        if close_log:
            self._log.close()


class SpawnViewerSink:
    """Start a native Rerun viewer on 127.0.0.1 and stream to it.

    Parameters
    ----------
    port : int or None
        gRPC port of the viewer; ``None`` picks a free one.
    memory_limit : str
        Viewer memory limit (oldest data dropped beyond it), e.g. ``"75%"`` or ``"4GB"``.
    start_timeout_s : float
        Bound on waiting for the viewer to listen.

    Raises
    ------
    TelemetryError
        At construction if there is no display to open a window on (instead of the
        SDK's ~11 s block that loses the data): use an ``.rrd`` file or ``--serve-web``.
    """

    def __init__(
        self,
        port: int | None = None,
        *,
        memory_limit: str = "75%",
        start_timeout_s: float = 20.0,
    ) -> None:
        if not display_available():
            raise TelemetryError(
                "cannot spawn a native Rerun viewer: no display (DISPLAY/WAYLAND_DISPLAY unset);"
                " save to a file with --rrd FILE or use --serve-web and open the URL in a browser"
            )
        self.port = free_local_port() if port is None else port
        self.memory_limit = memory_limit
        self.start_timeout_s = start_timeout_s
        self._process: _RerunProcess | None = None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{LOCALHOST}:{self.port}/proxy"

    @property
    def description(self) -> str:
        return f"native viewer ({self.grpc_url})"

    def open(self) -> list[RerunSink]:
        if self._process is None:
            self._process = _RerunProcess(
                [
                    "--bind",
                    LOCALHOST,
                    "--port",
                    str(self.port),
                    "--memory-limit",
                    self.memory_limit,
                    "--expect-data-soon",
                ],
                [self.port],
                self.start_timeout_s,
                die_with_parent=False,
            )
        return [rr.GrpcSink(self.grpc_url)]

    def close(self) -> None:
        """Leave the viewer window open for the user: it is theirs to close."""


class WebViewerSink:
    """Serve a web viewer on 127.0.0.1 and stream the recording to it.

    Starts ``rerun --serve-web --bind 127.0.0.1`` (a gRPC proxy that buffers the data for
    late viewers plus the HTTP server of the web viewer) and streams to the proxy. Open
    :attr:`url` in a browser. The server outlives :meth:`close` so the finished run can
    still be viewed; :meth:`shutdown` stops it (also done at interpreter exit, and Linux
    stops it if the controller process dies).

    Parameters
    ----------
    grpc_port, web_port : int or None
        Ports on 127.0.0.1; ``None`` picks free ones.
    server_memory_limit : str
        How much data the proxy buffers for late viewers.
    start_timeout_s : float
        Bound on waiting for both ports to listen.
    """

    def __init__(
        self,
        grpc_port: int | None = None,
        web_port: int | None = None,
        *,
        server_memory_limit: str = "1GiB",
        start_timeout_s: float = 20.0,
    ) -> None:
        self.grpc_port = free_local_port() if grpc_port is None else grpc_port
        self.web_port = free_local_port() if web_port is None else web_port
        if self.web_port == self.grpc_port:
            self.web_port = free_local_port()
        self.server_memory_limit = server_memory_limit
        self.start_timeout_s = start_timeout_s
        self._process: _RerunProcess | None = None

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://{LOCALHOST}:{self.grpc_port}/proxy"

    @property
    def url(self) -> str:
        """The web viewer's address, already pointed at this run's data."""
        query = urllib.parse.urlencode({"url": self.grpc_url})
        return f"http://{LOCALHOST}:{self.web_port}/?{query}"

    @property
    def description(self) -> str:
        return self.url

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.process.poll() is None

    @property
    def server_process(self) -> subprocess.Popen[bytes] | None:
        """The ``rerun --serve-web`` server process (``None`` before :meth:`open`)."""
        return None if self._process is None else self._process.process

    def open(self) -> list[RerunSink]:
        """Start the server (once) and return the gRPC sink streaming to it.

        Open it from the main thread (or one that lives as long as the run): on Linux the
        server gets SIGTERM when the thread that started it ends
        (:func:`_with_parent_death_signal`), so even a SIGKILLed controller leaves no server.
        """
        if self._process is None:
            self._process = _RerunProcess(
                [
                    "--serve-web",
                    "--bind",
                    LOCALHOST,
                    "--port",
                    str(self.grpc_port),
                    "--web-viewer-port",
                    str(self.web_port),
                    "--server-memory-limit",
                    self.server_memory_limit,
                ],
                [self.grpc_port, self.web_port],
                self.start_timeout_s,
                die_with_parent=True,
            )
            atexit.register(self.shutdown)
        return [rr.GrpcSink(self.grpc_url)]

    def close(self) -> None:
        """Keep serving: the finished run stays viewable until :meth:`shutdown`."""

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Stop the web viewer and its proxy, and reap them. Idempotent.

        SIGTERM to the server's process group, then SIGKILL after ``timeout_s``; on return
        the server process has exited and been waited for.
        """
        if self._process is not None:
            self._process.stop(timeout_s)
            atexit.unregister(self.shutdown)
