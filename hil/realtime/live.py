"""Live operation: change whitelisted parameters of a running loop, or stop it, from outside.

A :class:`LiveControl` belongs to one run. Changes reach it two ways: ``hil ctl`` (or any
client) over a Unix socket that only the user can open (:class:`ControlServer`, a thread of
normal priority), or directly from Python (:meth:`LiveControl.submit`, what the tests and
``hil replay`` use). Every change is **validated before it is queued** (a bad value or an
unknown name is refused with its reason and nothing is applied) and **applied by the control
thread at a period boundary**, before that period's law step, so a change never lands in the
middle of a period. In lockstep a change may name the period it applies at
(``at_period``), so a run with changes is deterministic and ``hil replay`` reproduces it from
the recorded list (:attr:`LiveControl.applied`, written next to a ``--log-can`` trace as
``<trace>.changes.json``).

In the period the loop does one attribute read (:attr:`LiveControl.pending`) while nothing
is due; applying a change calls its setter with a value built by the thread that validated
it. Each applied change is a telemetry event with its old and new value.

Parameters (:func:`live_parameters`; docs/live.md lists them with units):

- ``reference.offset_rad``: shift of the reference (moves the target), rad;
- ``pid.kp``, ``pid.ki``, ``pid.kd``: the PID's gains (N·m/rad, N·m/(rad·s), N·m·s/rad);
- ``estimator.dead_zone``: the RLS dead zone, output units (rad);
- ``estimator.lambda1``, ``estimator.lambda2``: the forgetting weights of eq. (41);
- ``estimator.hold``: 1 freezes adaptation (estimates held), 0 resumes it;
- ``estimator.reset_covariance``: any value: P back to P(0);
- ``loop.overrun_policy``: 0 warn, 1 hold, 2 torque_off;
- actions ``stop`` (a clean end: torque off, exit 0) and ``torque_off`` (an operator's
  emergency stop: torque off, exit 1).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import selectors
import socket
import stat
import tempfile
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.adaptive.baselines import PidPositionLaw
from hil.adaptive.mracs import NDelayMracs
from hil.errors import ConfigError

__all__ = [
    "OVERRUN_POLICIES",
    "Change",
    "ControlServer",
    "LiveControl",
    "LiveParameter",
    "default_socket_path",
    "live_parameters",
    "request",
]

#: ``loop.overrun_policy`` values, in the order of their numeric codes.
OVERRUN_POLICIES = ("warn", "hold", "torque_off")
ACTIONS = ("stop", "torque_off")
#: Clients one server serves at once (more are refused with a message).
MAX_CLIENTS = 8
#: Longest request line, bytes.
MAX_LINE = 4096


@dataclass(frozen=True)
class LiveParameter:
    """One whitelisted parameter: how to read, check and set it."""

    name: str
    unit: str
    doc: str
    get: Callable[[], float]
    set: Callable[[float], None]
    check: Callable[[float], str | None]


@dataclass
class Change:
    """A validated change waiting for its period boundary (or done)."""

    name: str
    value: float
    at_period: int | None = None
    done: threading.Event = field(default_factory=threading.Event)
    period: int | None = None
    old: float | None = None
    error: str | None = None


def _finite_nonneg(v: float) -> str | None:
    return None if math.isfinite(v) and v >= 0.0 else f"must be finite and >= 0, got {v!r}"


def _finite(v: float) -> str | None:
    return None if math.isfinite(v) else f"must be finite, got {v!r}"


def _flag(v: float) -> str | None:
    return None if v in (0.0, 1.0) else f"must be 0 or 1, got {v!r}"


def live_parameters(controller: Any, loop: Any = None) -> dict[str, LiveParameter]:
    """The parameters of this run that may change while it runs (see the module docstring).

    ``controller`` is the run's :class:`hil.realtime.controller.Controller`; ``loop`` its
    :class:`hil.realtime.loop.ControlLoop` (for ``loop.overrun_policy``), optional.
    """
    params: dict[str, LiveParameter] = {}

    def add(name: str, unit: str, doc: str, get: Callable[[], float],
            set_: Callable[[float], None], check: Callable[[float], str | None]) -> None:
        params[name] = LiveParameter(name, unit, doc, get, set_, check)

    add("reference.offset_rad", "rad", "shift of the reference (moves the target)",
        controller.reference_shift, controller.shift_reference, _finite)
    law = controller.law
    if isinstance(law, PidPositionLaw):
        def gain_get(g: str) -> Callable[[], float]:
            return lambda: float(getattr(law, g))

        def gain_set(g: str) -> Callable[[float], None]:
            return lambda v: law.set_gain(g, v)

        for gain, unit in (("kp", "N·m/rad"), ("ki", "N·m/(rad·s)"), ("kd", "N·m·s/rad")):
            add(f"pid.{gain}", unit, f"the PID's {gain}", gain_get(gain), gain_set(gain),
                _finite_nonneg)
    if isinstance(law, NDelayMracs) and law.rls is not None:
        rls = law.rls

        def check_lambda1(v: float) -> str | None:
            return None if 0.0 < v <= 1.0 else f"must be in (0, 1], got {v!r}"

        def check_lambda2(v: float) -> str | None:
            return None if 0.0 <= v < 2.0 else f"must be in [0, 2), got {v!r}"

        add("estimator.dead_zone", "rad", "RLS dead zone (|prediction error| below: no update)",
            lambda: rls.dead_zone, lambda v: setattr(rls, "dead_zone", v), _finite_nonneg)
        add("estimator.lambda1", "1", "forgetting weight lambda1 of eq. (41)",
            lambda: rls.lambda1, lambda v: rls.set_forgetting(v, rls.lambda2), check_lambda1)
        add("estimator.lambda2", "1", "weight lambda2 of eq. (41)",
            lambda: rls.lambda2, lambda v: rls.set_forgetting(rls.lambda1, v), check_lambda2)
        add("estimator.hold", "0/1", "1 holds the estimates (adaptation frozen), 0 resumes",
            lambda: 1.0 if law.hold_adaptation else 0.0,
            lambda v: setattr(law, "hold_adaptation", v == 1.0), _flag)
        add("estimator.reset_covariance", "any", "P back to P(0) (the value is ignored)",
            lambda: rls.trace_p, lambda v: rls.reset_covariance(), _finite)
    if loop is not None:
        add("loop.overrun_policy", "0 warn, 1 hold, 2 torque_off", "the overrun policy",
            lambda: float(OVERRUN_POLICIES.index(str(loop.overrun_policy))),
            lambda v: loop.set_overrun_policy(OVERRUN_POLICIES[int(v)]),
            lambda v: None if v in (0.0, 1.0, 2.0) else f"must be 0, 1 or 2, got {v!r}")
    return params


class LiveControl:
    """The run's side of live operation: validated changes, applied at period boundaries."""

    def __init__(self, parameters: Mapping[str, LiveParameter]) -> None:
        self.parameters = dict(parameters)
        self._queue: deque[Change] = deque()
        self._lock = threading.Lock()
        #: True while a change is queued (the loop reads this one attribute per period).
        self.pending = False
        #: Changes applied so far, in order: (period, name, old, new) (grows with the changes
        #: made, not with the run's length).
        self.applied: list[tuple[int, str, float, float]] = []
        #: An action the loop is asked to take: "stop" or "torque_off" (None: none).
        self.action: str | None = None
        self.ended: str | None = None
        self._next_due: int | None = None

    # -------------------------------------------------------------- any thread
    def submit(self, name: str, value: Any = 0.0, *, at_period: int | None = None) -> Change:
        """Validate and queue a change; raises :class:`hil.errors.ConfigError` (nothing is
        queued) on an unknown name, a non-number or a bad value, or after the run ended."""
        if self.ended is not None:
            raise ConfigError(f"the run has ended ({self.ended}): nothing applied")
        if name not in self.parameters and name not in ACTIONS:
            known = ", ".join([*sorted(self.parameters), *ACTIONS])
            raise ConfigError(f"unknown parameter {name!r} (this run has: {known})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: value must be a number, got {value!r}")
        v = float(value)
        if name in self.parameters:
            problem = self.parameters[name].check(v)
            if problem:
                raise ConfigError(f"{name}: {problem}; nothing applied")
        if at_period is not None and (isinstance(at_period, bool) or
                                      not isinstance(at_period, int) or at_period < 0):
            raise ConfigError(f"at_period: must be an integer >= 0, got {at_period!r}")
        change = Change(name, v, at_period)
        with self._lock:
            self._queue.append(change)
            due = [c.at_period for c in self._queue]
            self._next_due = None if None in due else min(d for d in due if d is not None)
            self.pending = True
        return change

    def state(self) -> dict[str, float]:
        """Every parameter's current value (read from another thread: plain reads)."""
        return {name: p.get() for name, p in self.parameters.items()}

    def end(self, why: str) -> None:
        """The run is over: refuse new changes, fail the queued ones."""
        with self._lock:
            self.ended = why
            while self._queue:
                c = self._queue.popleft()
                c.error = f"the run ended ({why}) before the change was applied"
                c.done.set()
            self.pending = False

    # -------------------------------------------------------------- control thread
    def apply_due(self, period: int, log: Callable[[int, str], None] | None = None) -> None:
        """Apply every queued change due at ``period`` (call at the period boundary)."""
        due = self._next_due
        if due is not None and period < due:
            return
        with self._lock:
            keep: deque[Change] = deque()
            while self._queue:
                c = self._queue.popleft()
                if c.at_period is not None and c.at_period > period:
                    keep.append(c)
                    continue
                self._apply(c, period, log)
            self._queue = keep
            dues = [c.at_period for c in keep]
            self._next_due = (None if not keep or None in dues
                              else min(d for d in dues if d is not None))
            self.pending = bool(keep)

    def _apply(self, c: Change, period: int, log: Callable[[int, str], None] | None) -> None:
        c.period = period
        if c.name in ACTIONS:
            self.action = c.name
            self.applied.append((period, c.name, 0.0, c.value))
            if log is not None:
                log(period, f"live: {c.name} requested")
            c.done.set()
            return
        p = self.parameters[c.name]
        old = p.get()
        try:
            p.set(c.value)
        except Exception as err:  # a setter's own refusal: reported, the run goes on
            c.error = f"{c.name}: {err}"
            c.done.set()
            return
        c.old = old
        self.applied.append((period, c.name, old, c.value))
        if log is not None:
            log(period, f"live: {c.name} {old:.6g} -> {c.value:.6g} {p.unit}")
        c.done.set()

    # -------------------------------------------------------------- records
    def record(self) -> list[dict[str, Any]]:
        """The applied changes as JSON-able rows (period, name, old, new)."""
        return [{"period": k, "name": n, "old": o, "new": v} for k, n, o, v in self.applied]

    def replay_from(self, rows: list[dict[str, Any]]) -> None:
        """Queue recorded changes at their periods (``hil replay`` reproduces a run)."""
        for row in rows:
            self.submit(str(row["name"]), float(row["new"]), at_period=int(row["period"]))


def changes_path(trace: str | os.PathLike[str]) -> Path:
    """Where a run's live changes are written next to its CAN trace."""
    return Path(f"{os.fspath(trace)}.changes.json")


def write_changes(trace: str | os.PathLike[str],
                  rows: Sequence[Mapping[str, Any]]) -> Path | None:
    """Write a run's applied changes (:meth:`LiveControl.record` rows) next to its trace,
    where :func:`read_changes` finds them; None if there were none."""
    if not rows:
        return None
    path = changes_path(trace)
    path.write_text(json.dumps([dict(r) for r in rows], indent=1) + "\n")
    return path


def read_changes(trace: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The live changes recorded next to a trace ([] if none)."""
    path = changes_path(trace)
    if not path.is_file():
        return []
    try:
        rows = json.loads(path.read_text())
        if not isinstance(rows, list):
            raise ValueError("not a list")
        return [dict(r) for r in rows]
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{path}: not a list of live changes: {err}") from err


# ------------------------------------------------------------------------ the socket
def default_socket_path(pid: int | None = None) -> Path:
    """``$XDG_RUNTIME_DIR/hil/run-PID.sock``, else ``/tmp/hil-UID/run-PID.sock`` (0700)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    root = Path(base) / "hil" if base else Path(tempfile.gettempdir()) / f"hil-{os.getuid()}"
    return root / f"run-{os.getpid() if pid is None else pid}.sock"


def _private_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid() or stat.S_IMODE(st.st_mode) & 0o077:
        raise ConfigError(f"{path}: must be a directory of this user that nobody else can "
                          "open (mode 0700)")


class ControlServer:
    """Serves ``hil ctl`` on a Unix socket readable by the user alone (one thread).

    Requests are JSON lines: ``{"op": "state"}``, ``{"op": "list"}``,
    ``{"op": "set", "name": N, "value": V}``, ``{"op": "stop"}``, ``{"op": "torque_off"}``;
    each gets one JSON line back (``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``).
    A ``set`` is answered once the control thread applied it (with the period), or refused.
    """

    def __init__(self, live: LiveControl, path: str | os.PathLike[str] | None = None, *,
                 status: Callable[[], Mapping[str, Any]] | None = None,
                 apply_timeout_s: float = 2.0) -> None:
        self.live = live
        self.path = Path(path) if path is not None else default_socket_path()
        self._status = status
        self._apply_timeout_s = apply_timeout_s
        _private_dir(self.path.parent)
        with contextlib.suppress(FileNotFoundError):
            if self.path.is_socket():
                self.path.unlink()  # a stale socket of a dead run
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            self._sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self._sock.listen(MAX_CLIENTS)
        self._sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._sock, selectors.EVENT_READ, None)
        self._wake_r, self._wake_w = socket.socketpair()
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._clients: dict[socket.socket, bytearray] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._serve, name="hil-ctl", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop serving and remove the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._thread.join(timeout=5.0)
        for s in [*self._clients, self._sock, self._wake_r, self._wake_w]:
            with contextlib.suppress(OSError):
                s.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> ControlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _serve(self) -> None:
        while not self._closed:
            for key, _ in self._sel.select(timeout=0.5):
                if key.data == "wake":
                    return
                if key.fileobj is self._sock:
                    self._accept()
                else:
                    self._read(key.fileobj)  # type: ignore[arg-type]

    def _accept(self) -> None:
        try:
            conn, _ = self._sock.accept()
        except OSError:
            return
        if len(self._clients) >= MAX_CLIENTS:
            with contextlib.suppress(OSError):
                conn.sendall(b'{"ok": false, "error": "too many clients"}\n')
            conn.close()
            return
        conn.setblocking(False)
        self._clients[conn] = bytearray()
        self._sel.register(conn, selectors.EVENT_READ, "client")

    def _drop(self, conn: socket.socket) -> None:
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(conn)
        self._clients.pop(conn, None)
        with contextlib.suppress(OSError):
            conn.close()

    def _read(self, conn: socket.socket) -> None:
        try:
            data = conn.recv(MAX_LINE)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:  # the client left (mid-command too): nothing of its is pending
            self._drop(conn)
            return
        buf = self._clients[conn]
        buf += data
        while b"\n" in buf:
            line, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            reply = self.handle(line)
            try:
                conn.setblocking(True)
                conn.settimeout(1.0)
                conn.sendall((json.dumps(reply) + "\n").encode())
                conn.setblocking(False)
            except OSError:
                self._drop(conn)
                return
        if len(buf) > MAX_LINE:
            with contextlib.suppress(OSError):
                conn.sendall(b'{"ok": false, "error": "request line too long"}\n')
            self._drop(conn)

    def handle(self, line: bytes) -> dict[str, Any]:
        """One request line in, one reply out (never raises)."""
        try:
            req = json.loads(line)
            if not isinstance(req, dict):
                raise ValueError("a request is a JSON object")
        except ValueError as err:
            return {"ok": False, "error": f"bad request: {err}"}
        op = req.get("op")
        live = self.live
        try:
            if op == "state":
                out: dict[str, Any] = {"ok": True, "parameters": live.state(),
                                       "ended": live.ended}
                if self._status is not None:
                    out["run"] = dict(self._status())
                return out
            if op == "list":
                return {"ok": True, "parameters": {
                    n: {"unit": p.unit, "doc": p.doc} for n, p in live.parameters.items()},
                    "actions": list(ACTIONS)}
            if op in ACTIONS:
                change = live.submit(op)
            elif op == "set":
                change = live.submit(str(req.get("name")), req.get("value"))
            else:
                return {"ok": False, "error": f"unknown op {op!r} (state, list, set, stop, "
                                              "torque_off)"}
        except ConfigError as err:
            return {"ok": False, "error": str(err)}
        if not change.done.wait(self._apply_timeout_s):
            return {"ok": True, "queued": True, "note": "not applied yet (no period boundary "
                    f"within {self._apply_timeout_s:g} s)"}
        if change.error is not None:
            return {"ok": False, "error": change.error}
        return {"ok": True, "applied_at_period": change.period, "old": change.old,
                "new": change.value}


def request(path: str | os.PathLike[str], req: Mapping[str, Any],
            timeout_s: float = 5.0) -> dict[str, Any]:
    """Send one request to a run's control socket and return its reply (``hil ctl``)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(os.fspath(path))
        except OSError as err:
            raise ConfigError(f"cannot reach a run at {path}: {err.strerror or err}") from err
        s.sendall((json.dumps(dict(req)) + "\n").encode())
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                raise ConfigError(f"{path}: the run closed the connection without a reply")
            buf += chunk
    reply: dict[str, Any] = json.loads(buf.partition(b"\n")[0])
    return reply
