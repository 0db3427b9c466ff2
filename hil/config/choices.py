"""The choice types a run file names, with no dependency on what builds or runs them.

The builders (:mod:`hil.build`) and the real-time loop (:mod:`hil.realtime`) import these from
here, so the configuration never has to import them back.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Literal, get_args

__all__ = ["DIVERGENCE_LIMIT_RAD", "PROTOCOLS", "DriveProtocol", "OverrunPolicy", "Theta0Mode"]

#: |y − y_m| beyond this (rad, a motor's shaft) is a run that diverged: the real-time loop
#: stops with torque off, ``hil sim`` stops and reports it (one limit, so the simulation
#: predicts the run's end as it predicts its samples).
DIVERGENCE_LIMIT_RAD = 2.0 * math.pi


#: ``[estimator] theta0`` by name: the least-squares limiting-zero fit of the B_jN, the same
#: fit with each channel's DC gain matched to the plant's, zeros, or the LS fit with every B
#: coefficient times ``theta0_scale`` (a wrong gain: a wrong inertia J/scale for the motor).
Theta0Mode = Literal["ls_fit", "dc_matched", "scaled", "zero"]


class OverrunPolicy(StrEnum):
    """``[timing] overrun_policy``: what the loop does when a period is late
    (:mod:`hil.realtime.loop`)."""

    WARN = "warn"
    HOLD = "hold"
    TORQUE_OFF = "torque_off"


#: ``[drive] protocol``: the hil protocol (drivers/PROTOCOL.md) or CiA 402 (drivers/CIA402.md).
DriveProtocol = Literal["hil", "cia402"]


PROTOCOLS: tuple[str, ...] = get_args(DriveProtocol)
