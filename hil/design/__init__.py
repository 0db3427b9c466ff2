"""Pure control-design math (numpy/scipy only).

Polynomials are 1-D float arrays in ascending powers of z^-1 (:mod:`hil.design.poly`).
Equation numbers refer to Mizuno, Minamihama and Asai (2007) unless marked Sogo.
"""

from hil.design.diophantine import convolution_matrix, solve_bezout, solve_diophantine
from hil.design.limiting_zeros import (
    LimitingZeroModel,
    limiting_zero_coefficients,
    limiting_zero_model,
    limiting_zero_polys,
    limiting_zero_scale,
)
from hil.design.ndelay import NDelayModel, continuous_tf, ndelay_model
from hil.design.poly import (
    ComplexArray,
    FloatArray,
    as_poly,
    padd,
    pdeg,
    pdivmod,
    pequal,
    peval,
    pfrom_zeros,
    pmul,
    pmul_all,
    pscale,
    psub,
    ptrim,
    pzeros,
)

__all__ = [
    "ComplexArray",
    "FloatArray",
    "LimitingZeroModel",
    "NDelayModel",
    "as_poly",
    "continuous_tf",
    "convolution_matrix",
    "limiting_zero_coefficients",
    "limiting_zero_model",
    "limiting_zero_polys",
    "limiting_zero_scale",
    "ndelay_model",
    "padd",
    "pdeg",
    "pdivmod",
    "pequal",
    "peval",
    "pfrom_zeros",
    "pmul",
    "pmul_all",
    "pscale",
    "psub",
    "ptrim",
    "pzeros",
    "solve_bezout",
    "solve_diophantine",
]
