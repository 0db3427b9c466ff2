"""The drive-protocol seam: ``[drive] protocol = "hil" | "cia402"``.

The runner asks this module for the client of the configured protocol and for its bring-up;
everything protocol-specific lives in ``drivers/`` (``drivers/client.py`` for the hil protocol,
``drivers/cia402/`` for CiA 402) and ``firmware_sim/``. Both clients present the interface
:class:`hil.realtime.loop.ControlLoop` uses, so one loop, one telemetry and one summary serve both.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.cia402.client import Cia402Client
from drivers.cia402.client import open_client as open_cia402_client
from drivers.client import DriveClient
from hil.config.run import cia402_node, protocol_of

if TYPE_CHECKING:
    from hil.config.run import RunConfig

__all__ = [
    "cia402_emulator_argv",
    "cia402_lockstep",
    "open_client",
    "prepare_cia402",
]







def cia402_emulator_argv(cfg: RunConfig, *, transport: str, pace: str, monitor: bool,
                         extra_args: Sequence[str] = ()) -> list[str]:
    """``python -m firmware_sim.cia402_emulator`` for the configured plant (``hil demo``)."""
    c, plant = cfg.control, cfg.plant
    return [
        sys.executable, "-m", "firmware_sim.cia402_emulator",
        "--transport", transport, "--pace", pace, "--node", str(cia402_node(cfg)),
        "--period-s", repr(c.period_s), "--n", str(c.n),
        *(["--preset", plant.preset] if plant.preset else []),
        *(() if plant.friction else ("--no-friction",)),
        *(() if plant.current_lag else ("--no-current-lag",)),
        *(("--current-lag-s", repr(plant.current_lag_s))
          if plant.current_lag_s is not None else ()),
        *(("--encoder-noise-counts", repr(cfg.sim.encoder_noise_counts), "--seed",
           str(cfg.sim.seed)) if cfg.sim.encoder_noise_counts > 0 else ()),
        *(("--monitor",) if monitor else ()),
        *extra_args,
    ]


def _eds(cfg: RunConfig) -> Path | None:
    return None if cfg.drive.eds is None else cfg.resolve_path(cfg.drive.eds)


def open_client(cfg: RunConfig, bus: Any) -> DriveClient | Cia402Client:
    """The client of the configured protocol for the drive behind ``bus``."""
    if protocol_of(cfg) == "cia402":
        return open_cia402_client(bus, cia402_node(cfg), eds=_eds(cfg))
    return DriveClient(bus, node_id=cfg.bus.node_id)




def prepare_cia402(client: Cia402Client, cfg: RunConfig, *, reset_fault: bool = False) -> None:
    """CiA 402 bring-up (``drivers/CIA402.md``): heartbeat, fault check, SDO configuration
    read back, PDO mapping, NMT start, state machine to OPERATION ENABLED."""
    client.prepare(
        cfg.control.period_s,
        cfg.control.n,
        cfg.drive.torque_limit_nm,
        cfg.drive.watchdog_periods,
        heartbeat_timeout_s=cfg.drive.heartbeat_timeout_s,
        reset_fault=reset_fault,
    )


@contextlib.contextmanager
def cia402_lockstep(cfg: RunConfig, *, faults: Any = None) -> Iterator[tuple[Any, Any]]:
    """The configured plant behind an emulated CiA 402 drive in lockstep; yields (link, drive).

    The link (:class:`firmware_sim.cia402_lockstep.Cia402Lockstep`) stands in for the bus:
    :func:`open_client` on it gives a client paced on simulated time.
    """
    from firmware_sim.cia402 import Cia402Drive
    from firmware_sim.cia402_lockstep import Cia402Lockstep
    from hil.build.plant import build_plant

    c = cfg.control
    encoder_plant = build_plant(cfg)  # a SimPlant: it has its encoder

    def make(clock: Any) -> Cia402Drive:
        return Cia402Drive(cia402_node(cfg), encoder_plant, clock=clock, period_s=c.period_s,
                           n=c.n, faults=faults)

    link = Cia402Lockstep(make)
    try:
        yield link, link.drive
    finally:
        link.close()
