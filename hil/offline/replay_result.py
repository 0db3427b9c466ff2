"""What a replay finds: the scan of a recorded run, its configuration check and the result.

Shared by the two protocols' replays (:mod:`hil.offline.replay` for the hil protocol and the
dispatch, :mod:`hil.offline.replay_cia402` for CiA 402).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.units import torque_nm_to_mnm_sat
from hil.config.run import RunConfig
from hil.errors import ConfigError

__all__ = ["PROGRESS_EVERY", "Progress", "ReplayResult", "RunScan", "check_configuration",
           "truncation"]

#: ``progress(periods_done, periods)``: a replay's report of how far it got (``hil replay``'s
#: bar on a terminal), called every :data:`PROGRESS_EVERY` periods compared.
Progress = Callable[[int, int], None]
PROGRESS_EVERY = 4096


@dataclass
class ReplayResult:
    """The comparison of the computed Setpoints with the recorded ones."""

    identical: bool
    #: Setpoints compared (the shorter of the recorded and the computed sequences).
    periods: int
    recorded_setpoints: int
    computed_setpoints: int
    #: The first period whose Setpoint differs: its index and both Setpoints (torques in mN·m,
    #: frame bytes in hex), or None.
    first_difference: dict[str, Any] | None = None
    stop_reason: str = ""
    notes: list[str] = field(default_factory=list)
    #: The files read, in order (all the parts of a rotated trace); empty for frames in memory.
    trace_files: list[str] = field(default_factory=list)
    #: Every period of the recorded run was compared (the trace is whole and all agreed in
    #: number); see :attr:`truncated` when not.
    complete: bool = False
    #: How the trace is cut short ("" if it is whole).
    truncated: str = ""
    protocol: str = "hil"
    #: Drive periods the recorded run went through (lost Feedback included).
    recorded_periods: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "identical": self.identical,
            "complete": self.complete,
            "truncated": self.truncated or None,
            "protocol": self.protocol,
            "recorded_periods": self.recorded_periods,
            "periods": self.periods,
            "recorded_setpoints": self.recorded_setpoints,
            "computed_setpoints": self.computed_setpoints,
            "first_difference": self.first_difference,
            "stop_reason": self.stop_reason,
            "notes": self.notes,
            "trace_files": self.trace_files,
        }


@dataclass
class RunScan:
    """What a first pass over a trace found (before anything is replayed)."""

    #: Recorded Setpoints of the node (CiA 402: RPDOs).
    recorded: int = 0
    #: Drive periods the run went through (hil: those its Setpoints span, lost Feedback
    #: included; CiA 402: the node's TPDOs).
    periods: int = 0
    #: The host's torque-off came after the last period (the recorded run is whole).
    ended: bool = False
    #: Field -> the trace's value, in CONFIG's terms (``period_us``, ``n``,
    #: ``torque_limit_mnm``, ``watchdog_periods``); empty if the trace configured nothing.
    configured: dict[str, int] = field(default_factory=dict)
    #: CANopen SYNCs seen (a CiA 402 trace given with a hil-protocol CONFIG).
    syncs: int = 0


def check_configuration(scan: RunScan, cfg: RunConfig, what: str) -> list[str]:
    """Compare the trace's configuration with ``cfg``'s; raise :class:`ConfigError` naming
    every mismatch. Returns notes (nothing configured in the trace: nothing checked)."""
    if not scan.configured:
        return [f"the trace holds no {what}: T, n, torque limit and watchdog were not checked "
                "against CONFIG"]
    n = cfg.control.n
    wanted = {
        "period_us": (round(cfg.control.period_s * 1e6), "control.period_s", 1e-6, "s"),
        "n": (n, "control.n", 1, ""),
        "torque_limit_mnm": (torque_nm_to_mnm_sat(cfg.drive.torque_limit_nm)[0],
                             "drive.torque_limit_nm", 1e-3, "N·m"),
        "watchdog_periods": (cfg.drive.watchdog_periods, "drive.watchdog_periods", 1, ""),
    }
    bad = []
    for key, got in scan.configured.items():
        want, name, scale, unit = wanted[key]
        if got != want:
            bad.append(f"{name}: the trace's {what} has {got * scale:g}{unit and ' ' + unit}, "
                       f"CONFIG has {want * scale:g}{unit and ' ' + unit}")
    if bad:
        raise ConfigError(f"trace and CONFIG disagree ({len(bad)} field(s)), nothing was "
                          "compared: " + "; ".join(bad) + " (replay with the run's own "
                          "configuration)")
    return []


def truncation(frames: Iterable[can.Message], scan: RunScan) -> str:
    """How the trace just scanned is cut short ("" if whole): its files (what
    :class:`~hil.offline.replay_trace.TraceFrames` noted in that pass), else a run without its
    end."""
    cut = str(getattr(frames, "truncated", ""))
    if cut or scan.ended:
        return cut
    return (f"the recorded run stops after {scan.periods} periods without the host's "
            "torque-off (every exit path of `hil run` sends one): the rest of the run is "
            "missing from the trace")
