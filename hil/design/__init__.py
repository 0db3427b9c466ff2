"""Pure control-design math (numpy/scipy only).

Polynomials are 1-D float arrays in ascending powers of z^-1 (:mod:`hil.design.poly`).
Equation numbers refer to Mizuno, Minamihama and Asai (2007) unless marked Sogo.
"""

from hil.design.diophantine import convolution_matrix, solve_bezout, solve_diophantine
from hil.design.limiting_zeros import (
    LimitingZeroModel,
    limiting_zero_coefficients,
    limiting_zero_design,
    limiting_zero_model,
    limiting_zero_polys,
    limiting_zero_scale,
    theta_from_polynomials,
)
from hil.design.ndelay import NDelayModel, continuous_tf, ndelay_model
from hil.design.poly import (
    ComplexArray,
    FloatArray,
    as_poly,
    max_zero_radius,
    padd,
    pdeg,
    pdivmod,
    pequal,
    peval,
    pfrom_zeros,
    pmul,
    pmul_all,
    pmul_floats,
    pscale,
    psub,
    ptrim,
    pzeros,
)
from hil.design.relocation import (
    PulseTransferFunction,
    filter_tf,
    filtered_pulse_tf,
    numerator_series_31,
    relocation_filter,
    relocation_filter_for_plant,
    sample_zero_series,
    zoh_pulse_tf,
)
from hil.design.zero_assignment import (
    ClosedFormInputDifference,
    feedforward_compensators,
    input_difference_compensators,
)

__all__ = [
    "ClosedFormInputDifference",
    "ComplexArray",
    "FloatArray",
    "LimitingZeroModel",
    "NDelayModel",
    "PulseTransferFunction",
    "as_poly",
    "continuous_tf",
    "convolution_matrix",
    "feedforward_compensators",
    "filter_tf",
    "filtered_pulse_tf",
    "input_difference_compensators",
    "limiting_zero_coefficients",
    "limiting_zero_design",
    "limiting_zero_model",
    "limiting_zero_polys",
    "limiting_zero_scale",
    "max_zero_radius",
    "ndelay_model",
    "numerator_series_31",
    "padd",
    "pdeg",
    "pdivmod",
    "pequal",
    "peval",
    "pfrom_zeros",
    "pmul",
    "pmul_all",
    "pmul_floats",
    "pscale",
    "psub",
    "ptrim",
    "pzeros",
    "relocation_filter",
    "relocation_filter_for_plant",
    "sample_zero_series",
    "solve_bezout",
    "solve_diophantine",
    "theta_from_polynomials",
    "zoh_pulse_tf",
]
