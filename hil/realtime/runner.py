"""One run of the controller against a drive: connect, configure, enable, loop, torque off.

:func:`execute` is what ``hil run`` and ``hil demo`` call. It owns the order of operations a
servo engineer expects from a real-time target:

1. wait for the drive's heartbeat and check its state (a latched fault is reported, not
   cleared, unless ``reset_fault=True``);
2. configure T, n, torque limit and watchdog (the drive must be disabled; an enabled drive is
   disabled first);
3. build the loop (:class:`hil.realtime.loop.ControlLoop`) with every buffer it needs, then enable
   and
   start bumplessly from the current encoder position: nothing sized by the run's length is
   allocated after the enable (a one-hour run would otherwise stall its first period for
   tens of ms, beyond a tight drive watchdog);
4. run the law every period, until the duration, a stop request (Ctrl-C) or a fault;
5. on every exit path: torque off, then the telemetry is flushed and closed; the caller closes
   the bus.

:func:`lockstep_drive` builds the in-process emulator of the configured plant on a python-can
``virtual`` channel, for ``hil demo --lockstep`` and the end-to-end tests.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

from drivers.cia402.client import Cia402Client
from drivers.client import DriveClient
from drivers.errors import DriveFault
from drivers.protocol import DriveState
from firmware_sim.emulator import Emulator, LockstepHostBus
from firmware_sim.firmware import DriveFirmware
from hil.build.law import build_law, build_reference_stream, effective_torque_limit
from hil.build.plant import build_plant
from hil.config.choices import OverrunPolicy
from hil.config.run import RunConfig, protocol_of
from hil.errors import ConfigError
from hil.realtime.controller import Controller
from hil.realtime.drives import cia402_lockstep, open_client, prepare_cia402
from hil.realtime.live import ControlServer, LiveControl, live_parameters
from hil.realtime.loop import ControlLoop, LoopOptions, RunResult
from hil.realtime.period_log import DEFAULT_AUX_EVERY
from hil.realtime.scheduling import (
    StopFlag,
    current_realtime_priority,
    gc_frozen,
    pin_to_cpu,
    realtime_priority_active,
    realtime_thread,
)

__all__ = [
    "RunOutcome",
    "build_controller",
    "build_firmware",
    "execute",
    "lockstep_drive",
    "prepare_drive",
]


@dataclass
class RunOutcome:
    """A finished run: the loop's result and where its data went."""

    result: RunResult
    telemetry: str | None
    telemetry_rows: int
    client_counters: dict[str, int]
    #: The drive's misses by cause (host_late, emulator_stall, transport), None if it has no
    #: miss attribution (drivers/PROTOCOL.md, MissReport).
    misses_by_cause: dict[str, int] | None = None
    #: Rejected Feedback frames by reason (duplicate, older, jump), never applied.
    feedback_rejected: dict[str, int] | None = None
    #: The write failure that stopped the recording (a telemetry fault: exit 1), or None.
    telemetry_error: str | None = None
    #: Rows recorded but not written (after a write failure, or a flusher far behind).
    telemetry_rows_dropped: int = 0
    #: Files written (several with ``--rrd-max-mb`` rotation).
    telemetry_files: tuple[str, ...] = ()
    #: The real-time priority the control thread really ran at (0: normal scheduling, because
    #: the run was in lockstep, ``timing.realtime_priority = 0`` or the system refused it; a
    #: thread already real-time, e.g. under ``chrt -f``, keeps and reports its own).
    realtime_priority: int = 0
    #: Whether the telemetry was recorded by a child process (hil/telemetry/process.py).
    telemetry_process: bool = False
    #: The live changes applied during the run (hil.realtime.live): period, name, old, new.
    live_changes: tuple[dict[str, Any], ...] = ()
    #: The control socket the run listened on for ``hil ctl``, or None.
    control_socket: str | None = None


def _makes_frames_on_demand(bus: Any) -> bool:
    """True for a lockstep bus, also behind a wrapper (``wrapped``, e.g. a
    :class:`drivers.trace.TracingBus`): its recv pumps the emulator, so it has no backlog and
    reading it dry would run the drive on."""
    seen = 0
    while bus is not None and seen < 8:
        if isinstance(bus, LockstepHostBus) or getattr(bus, "simulated", False):
            return True
        bus, seen = getattr(bus, "wrapped", None), seen + 1
    return False


def prepare_drive(
    client: DriveClient | Cia402Client, cfg: RunConfig, *, reset_fault: bool = False,
    enable: bool = True, discard_backlog: bool = False,
) -> None:
    """Heartbeat, state check, configure and enable (steps 1-3 of the module docstring).

    ``discard_backlog``: first drop every frame queued since the bus was opened (a real bus
    only: a lockstep bus makes its frames on demand).

    With ``enable=False`` the drive is left configured and DISABLED (a group enables every
    axis only once all are configured: ``hil/multiaxis/loop.py``).

    Raises
    ------
    DriveTimeout
        No heartbeat or no reply.
    DriveFault
        The drive is in a latched fault and ``reset_fault`` is false.
    DriveRefused
        The drive refused the configuration, or its heartbeat does not show it afterwards.
    """
    if isinstance(client, Cia402Client):  # drivers/CIA402.md, "Bring-up"
        if not enable:
            raise ConfigError("a CiA 402 group bring-up is not built yet (issue 19)")
        prepare_cia402(client, cfg, reset_fault=reset_fault)
        return
    timeout_s = cfg.drive.heartbeat_timeout_s
    # What queued up since the bus was opened (the recorder's child starting, a flood of
    # other nodes' frames) is older than this bring-up: a reply behind it would wait out its
    # deadline (6,800 foreign frames/s with telemetry on: no reply to CONFIGURE in 1 s)
    if discard_backlog:
        client.discard_backlog()
    hb = client.wait_heartbeat(timeout_s)
    if hb.state == DriveState.FAULT:
        if not reset_fault:
            status = client.last_status
            code = status.fault_code if status is not None else 0
            raise DriveFault(
                f"node {client.node_id}: drive is in a latched FAULT (code {code}); "
                "clear the cause, then run again with --reset-fault",
                fault_code=code,
            )
        client.reset_fault()
    elif hb.state == DriveState.ENABLED:
        client.torque_off()
    client.configure(
        cfg.control.period_s,
        cfg.control.n,
        cfg.drive.torque_limit_nm,
        cfg.drive.watchdog_periods,
        timeout_s=timeout_s,
    )
    client.verify_configuration(timeout_s)
    if enable:
        client.enable()


def build_controller(cfg: RunConfig, num_periods: int) -> Controller:
    """The law and its reference over ``num_periods`` (held at its last value after that).

    The reference is computed a chunk at a time (the memory of a run does not grow with
    its length), with the same bits as ``hil sim``'s array.
    """
    law = build_law(cfg)
    reference = build_reference_stream(cfg, num_periods + law.delay_periods + 1)
    return Controller(
        law,
        reference,
        torque_limit_nm=effective_torque_limit(cfg),
        quantize_mnm=True,
    )


def execute(
    cfg: RunConfig,
    bus: can.BusABC,
    *,
    telemetry_sink: Any = None,
    duration_s: float | None = None,
    until_stopped: bool = False,
    stop: StopFlag | None = None,
    reset_fault: bool = False,
    recording_name: str = "hil run",
    history_periods: int = 0,
    telemetry_every: int = 1,
    telemetry_aux_every: int = DEFAULT_AUX_EVERY,
    observe: Callable[[ControlLoop], None] | None = None,
    changes: Sequence[Mapping[str, Any]] = (),
    control_socket: str | os.PathLike[str] | None = None,
) -> RunOutcome:
    """Run ``cfg`` against the drive on ``bus``. Torque is off when this returns or raises.

    Parameters
    ----------
    cfg : RunConfig
        Validated configuration (``[control]``, ``[drive]``, ``[timing]`` are used).
    bus : can.BusABC
        Open bus to the drive (the caller closes it).
    telemetry_sink : hil.telemetry.TelemetrySink, optional
        Where the run's telemetry goes; ``None`` for none.
    duration_s : float, optional
        Override the configured duration.
    until_stopped : bool
        Run until ``stop`` is set (Ctrl-C / SIGTERM) or a fault, whatever the duration; the
        reference covers the configured ``sim.duration_s`` and then holds its last value.
    stop : StopFlag, optional
        Set by SIGINT/SIGTERM handlers.
    reset_fault : bool
        Clear a latched drive fault before configuring.
    recording_name : str
        Name of the Rerun recording.
    history_periods : int
        Keep the first this many periods as arrays in the result (tests, benchmarks).
    telemetry_every, telemetry_aux_every : int
        Telemetry decimation of the servo and the auxiliary signals
        (:mod:`hil.realtime.period_log`).
    observe : callable, optional
        Called with the built loop before the drive is enabled (monitors such as
        ``tools/soak.py`` read :attr:`ControlLoop.result` from another thread).
    changes : sequence of mappings
        Live changes to apply at given periods (``{"period", "name", "new"}`` rows, as
        :meth:`hil.realtime.live.LiveControl.record` writes them): ``hil replay`` reproduces a run.
    control_socket : path, optional
        Serve ``hil ctl`` on this Unix socket during the run
        (:class:`hil.realtime.live.ControlServer`).
    """
    if duration_s is not None:
        cfg = cfg.with_duration(duration_s)
    num_periods = cfg.num_periods
    ctrl = build_controller(cfg, num_periods)
    if cfg.timing.cpu is not None:
        try:
            pin_to_cpu(cfg.timing.cpu)
        except ValueError as err:
            raise ConfigError(f"timing.cpu: {err}") from err
    options = LoopOptions(
        period_s=cfg.control.period_s,
        num_periods=None if until_stopped else num_periods,
        torque_limit_nm=cfg.drive.torque_limit_nm,
        overrun_policy=OverrunPolicy(cfg.timing.overrun_policy),
        overrun_limit=cfg.timing.overrun_k,
        simulated_time=isinstance(bus, LockstepHostBus) or getattr(bus, "simulated", False),
        # Spinning only under normal scheduling (the run's own priority included).
        busy_poll_s=(300e-6 if cfg.timing.busy_wait and not cfg.timing.realtime_priority
                     and not realtime_priority_active() else 0.0),
        history_periods=history_periods,
        telemetry_every=telemetry_every,
        telemetry_aux_every=telemetry_aux_every,
    )
    telemetry: Any = None
    if telemetry_sink is not None:
        telemetry = _open_telemetry(cfg, telemetry_sink, recording_name,
                                    realtime=not options.simulated_time)
    try:
        client = open_client(cfg, bus)  # hil.realtime.drives: DriveClient or Cia402Client
    except BaseException:
        if telemetry is not None:  # its child process must not outlive a run that never ran
            telemetry.close()
        raise
    result: RunResult | None = None
    live = None
    server: ControlServer | None = None
    running_at = 0
    rows = 0
    stats: Any = None
    try:
        live = LiveControl({})
        loop = ControlLoop(client, ctrl, options, telemetry=telemetry, stop=stop, live=live)
        live.parameters.update(live_parameters(ctrl, loop))
        live.replay_from([dict(c) for c in changes])
        if control_socket is not None:
            server = ControlServer(live, control_socket,
                                   status=lambda: loop.result.summary_brief())
            print(f"control: hil ctl --socket {server.path} state   (set NAME VALUE, stop, "
                  "torque-off)", file=sys.stderr, flush=True)
        if observe is not None:
            observe(loop)
        # Collect and freeze before enabling: a collection inside the run would be a stall.
        # The control thread alone goes real-time, for the loop only: threads the bring-up
        # starts (canopen's heartbeat producer for CiA 402) stay at normal priority.
        priority = 0 if options.simulated_time else cfg.timing.realtime_priority
        ctrl.warm_up()  # the first periods after ENABLE cost what the rest cost
        with gc_frozen(cfg.timing.gc_freeze):
            prepare_drive(client, cfg, reset_fault=reset_fault,
                          discard_backlog=not _makes_frames_on_demand(bus))
            with realtime_thread(priority) as granted:
                running_at = current_realtime_priority()  # what the run really gets
                if priority and not granted:
                    print(f"hil: SCHED_FIFO {priority} for the control thread was refused (it "
                          "needs root, CAP_SYS_NICE or `ulimit -r`); running under normal "
                          "scheduling", file=sys.stderr, flush=True)
                result = loop.run()
    finally:
        if server is not None:
            server.close()
        if result is None:  # the loop did not run (it sends torque-off itself when it does)
            client.torque_off()
        if isinstance(client, Cia402Client):
            client.close()  # its heartbeat producer and canopen's notifier; the bus stays
        if telemetry is not None:
            stats = telemetry.close()
            rows = int(stats.rows_written)
    counters = {k: int(v) for k, v in dataclasses.asdict(client.counters).items()}
    return RunOutcome(
        result=result,
        telemetry=telemetry_sink.description if telemetry_sink is not None else None,
        telemetry_rows=rows,
        client_counters=counters,
        misses_by_cause=getattr(client, "misses_by_cause", None),
        feedback_rejected=getattr(client, "feedback_rejected", None),
        telemetry_error=(stats.write_error or None) if stats is not None else None,
        telemetry_rows_dropped=stats.rows_dropped if stats is not None else 0,
        telemetry_files=stats.files if stats is not None else (),
        realtime_priority=running_at,
        telemetry_process=_is_process_telemetry(telemetry),
        live_changes=tuple(live.record()) if live is not None else (),
        control_socket=str(control_socket) if control_socket is not None else None,
    )


def _is_process_telemetry(telemetry: Any) -> bool:
    from hil.telemetry.process import ProcessTelemetry  # no rerun import

    return isinstance(telemetry, ProcessTelemetry)


def _open_telemetry(cfg: RunConfig, sink: Any, name: str, *, realtime: bool) -> Any:
    """The run's recorder: in a child process for an ``.rrd`` in real time
    (``telemetry.separate_process``; no Rerun call then shares the control process's GIL),
    else in this process (a live viewer; lockstep, which waits rather than drops)."""
    from hil.telemetry import RrdSink, Telemetry
    from hil.telemetry.process import ProcessTelemetry, supports

    # A file alone is read after the run: batches of 5 s of control time (fewer, larger
    # chunks: smaller files). A live viewer gets them every second.
    batch_s = 5.0 if isinstance(sink, RrdSink) else 1.0
    common: dict[str, Any] = {
        "recording_name": name, "n": cfg.control.n, "period_s": cfg.control.period_s,
        "config": cfg.to_dict(), "batch_size": max(1, round(batch_s / cfg.control.period_s)),
        "flush_interval_s": batch_s}
    if realtime and cfg.telemetry.separate_process and supports(sink):
        return ProcessTelemetry(sink, **common)
    return Telemetry(sink, wait_when_full=not realtime, **common)  # lockstep: drop nothing


_channels = itertools.count()


def build_firmware(cfg: RunConfig, *, faults: Any = None) -> DriveFirmware:
    """The drive firmware with the configured plant (the same plant ``hil sim`` builds)."""
    c = cfg.control
    return DriveFirmware(
        cfg.bus.node_id,
        build_plant(cfg),
        period_s=c.period_s,
        n=c.n,
        torque_limit_nm=cfg.drive.torque_limit_nm,
        watchdog_periods=cfg.drive.watchdog_periods,
        faults=faults,
    )


@contextlib.contextmanager
def lockstep_drive(cfg: RunConfig, *, faults: Any = None) -> Iterator[tuple[can.BusABC, Emulator]]:
    """The configured plant behind an in-process lockstep emulator; yields (host bus, emulator).

    The host bus is a :class:`firmware_sim.emulator.LockstepHostBus`: waiting on it advances
    the emulator, so a :class:`DriveClient` runs the whole protocol in one thread,
    deterministically and as fast as the host computes.
    """
    if protocol_of(cfg) == "cia402":
        with cia402_lockstep(cfg, faults=faults) as pair:
            yield pair
        return
    firmware = build_firmware(cfg, faults=faults)
    channel = f"hil-lockstep-{os.getpid()}-{next(_channels)}"
    emulator = Emulator.on_virtual(channel, firmware)
    host = emulator.host_bus(channel)
    try:
        yield host, emulator
    finally:
        host.shutdown()
        emulator.close()
