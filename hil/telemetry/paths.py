"""Entity paths of a run's recording, grouped by concern (docs/architecture.md#telemetry).

The loop may log any other key too; these are the ones the blueprint
(:mod:`hil.telemetry.blueprint`) lays out. Units are in the names where they are not the
plant's own (position rad, torque N·m for the DD motor).
"""

from __future__ import annotations

__all__ = [
    "ADAPTIVE_MR_ERROR",
    "ADAPTIVE_PREDICTION_ERROR",
    "ADAPTIVE_TRACE_P",
    "ADAPTIVE_V",
    "ARM_LINKS",
    "ARM_TIP",
    "ARM_TIP_PATH",
    "ARM_TIP_REFERENCE",
    "AXES",
    "BUS_CRC_ERRORS",
    "BUS_DROPPED",
    "BUS_LOST_FEEDBACK",
    "BUS_RX",
    "BUS_TX",
    "CONFIG",
    "DRIVE_CLAMPED",
    "DRIVE_CONSECUTIVE_MISSES",
    "DRIVE_STATE",
    "EVENTS",
    "PERIOD_TIMELINE",
    "SERVO_ERROR",
    "SERVO_ERROR_COUNTS",
    "SERVO_POSITION",
    "SERVO_REFERENCE",
    "TIME_TIMELINE",
    "TIMING_COMPUTE_US",
    "TIMING_MISS",
    "TIMING_MISSES_EMULATOR_STALL",
    "TIMING_MISSES_HOST_LATE",
    "TIMING_MISSES_TRANSPORT",
    "TIMING_OVERRUN",
    "TIMING_REPLY_LATENCY_US",
    "TIMING_SLACK_US",
    "TIMING_WAKE_LATENCY_US",
    "axis_path",
    "estimate_path",
    "standard_paths",
    "theta_path",
    "torque_path",
]

#: Timeline of control time in seconds (a Rerun *duration* timeline): ``i * period_s``.
TIME_TIMELINE = "time"
#: Timeline of the period index ``i`` (a Rerun *sequence* timeline).
PERIOD_TIMELINE = "period"

SERVO_REFERENCE = "servo/reference"
SERVO_POSITION = "servo/position"
SERVO_ERROR = "servo/error"
#: The tracking error in encoder counts (655,360 per rev), what every summary leads with.
SERVO_ERROR_COUNTS = "servo/error_counts"

ADAPTIVE_TRACE_P = "adaptive/trace_p"
ADAPTIVE_V = "adaptive/v"
ADAPTIVE_MR_ERROR = "adaptive/mr_error"
ADAPTIVE_PREDICTION_ERROR = "adaptive/prediction_error"

TIMING_WAKE_LATENCY_US = "timing/wake_latency_us"
TIMING_COMPUTE_US = "timing/compute_us"
TIMING_REPLY_LATENCY_US = "timing/reply_latency_us"
TIMING_SLACK_US = "timing/slack_us"
TIMING_MISS = "timing/miss"
TIMING_OVERRUN = "timing/overrun"
#: The drive's misses since boot by cause (its MissReport, drivers/PROTOCOL.md), cumulative.
TIMING_MISSES_HOST_LATE = "timing/misses/host_late"
TIMING_MISSES_EMULATOR_STALL = "timing/misses/emulator_stall"
TIMING_MISSES_TRANSPORT = "timing/misses/transport"

BUS_TX = "bus/tx"
BUS_RX = "bus/rx"
BUS_CRC_ERRORS = "bus/crc_errors"
BUS_DROPPED = "bus/dropped"
BUS_LOST_FEEDBACK = "bus/lost_feedback"

DRIVE_STATE = "drive/state"
DRIVE_CONSECUTIVE_MISSES = "drive/consecutive_misses"
DRIVE_CLAMPED = "drive/clamped"

#: Faults and warnings (``TextLog``), see :meth:`hil.telemetry.Telemetry.log_event`.
EVENTS = "events"
#: The resolved run configuration (static ``TextDocument``, TOML text).
CONFIG = "config"


#: A multi-axis run (docs/multi_axis.md): every axis's paths under ``axes/<name>/``; the
#: coupled arm's 2-D view (metres, the base at the origin) under ``arm/``: the links at the
#: current time (base - elbow - tip), the tip, and the tip's whole path and reference path.
AXES = "axes"
ARM_LINKS = "arm/links"
ARM_TIP = "arm/tip"
ARM_TIP_PATH = "arm/tip_path"
ARM_TIP_REFERENCE = "arm/tip_reference"


def axis_path(axis: str, path: str) -> str:
    """The entity path of one axis's ``path`` in a multi-axis run: ``axes/<axis>/<path>``."""
    if not axis or "/" in axis:
        raise ValueError(f"bad axis name {axis!r}")
    return f"{AXES}/{axis}/{path}"


def torque_path(j: int) -> str:
    """Entity path of the j-th sub-period torque ``u_j`` (1-based, Mizuno eq. 6)."""
    if j < 1:
        raise ValueError(f"sub-period index starts at 1, got {j}")
    return f"servo/torque/u{j}"


def theta_path(k: int) -> str:
    """Entity path of the k-th parameter estimate ``θ̂_k`` (0-based, the law's own order)."""
    if k < 0:
        raise ValueError(f"parameter index starts at 0, got {k}")
    return f"adaptive/theta/{k}"


def estimate_path(name: str) -> str:
    """Entity path of the estimate named ``name`` (a law's ``parameter_names``), grouped so
    that no series flattens another in the viewer: the A-part ``a_k`` under
    ``adaptive/theta/a``, the B-part ``b...`` under ``adaptive/theta/b``, the load terms
    under ``adaptive/theta/load``."""
    if not name or "/" in name:
        raise ValueError(f"bad estimate name {name!r}")
    rest = name[1:].replace("_", "")
    if name[0] in "ab" and rest.isdigit():
        return f"adaptive/theta/{name[0]}/{name}"
    return f"adaptive/theta/load/{name}"


def standard_paths(n: int, num_theta: int = 0) -> tuple[str, ...]:
    """All standard scalar paths for ``n`` sub-period inputs and ``num_theta`` estimates.

    Parameters
    ----------
    n : int
        Number of sub-period inputs per period (``u_1..u_n``).
    num_theta : int
        Number of parameter estimates θ̂ to include.

    Returns
    -------
    tuple of str
        Paths in a stable order (servo, adaptive, timing, bus, drive), usable as the
        ``columns`` argument of :class:`hil.telemetry.Telemetry`.
    """
    return (
        SERVO_REFERENCE,
        SERVO_POSITION,
        SERVO_ERROR,
        *(torque_path(j) for j in range(1, n + 1)),
        *(theta_path(k) for k in range(num_theta)),
        ADAPTIVE_TRACE_P,
        ADAPTIVE_V,
        ADAPTIVE_MR_ERROR,
        ADAPTIVE_PREDICTION_ERROR,
        TIMING_WAKE_LATENCY_US,
        TIMING_COMPUTE_US,
        TIMING_REPLY_LATENCY_US,
        TIMING_SLACK_US,
        TIMING_MISS,
        BUS_TX,
        BUS_RX,
        BUS_CRC_ERRORS,
        BUS_DROPPED,
        DRIVE_STATE,
        DRIVE_CONSECUTIVE_MISSES,
        DRIVE_CLAMPED,
    )
