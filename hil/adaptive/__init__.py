"""Estimators and control laws as clock-free objects.

Public API: :class:`ControlLaw` (the protocol every law implements), :class:`Rls`
(Mizuno eqs. 38-41 with safeguards), :class:`NDelayMracs` (Mizuno sections 3-5) and
:class:`RelocatedZeroAmf` (Sogo section 4).
"""

from hil.adaptive.amf import (
    RelocatedZeroAmf,
    sogo_desired_output,
    sogo_plant,
    sogo_reference_model,
)
from hil.adaptive.base import ControlLaw, FloatArray, TelemetryValue
from hil.adaptive.mracs import NDelayMracs
from hil.adaptive.rls import Rls
from hil.design.limiting_zeros import limiting_zero_design, theta_from_polynomials

__all__ = [
    "ControlLaw",
    "FloatArray",
    "NDelayMracs",
    "RelocatedZeroAmf",
    "Rls",
    "TelemetryValue",
    "limiting_zero_design",
    "sogo_desired_output",
    "sogo_plant",
    "sogo_reference_model",
    "theta_from_polynomials",
]
