"""The public structure of a law, for its fast paths (issue 18).

A fast path of a law (the generated scalar step of :mod:`hil.adaptive.mracs_codegen`, the
generated RLS update of :mod:`hil.adaptive.rls_codegen`, a batch kernel) needs what the
law fixed at construction: orders, history lengths, delays, design constants, load terms,
estimator options. :meth:`hil.adaptive.mracs.NDelayMracs.structure` and
:meth:`hil.adaptive.rls.Rls.structure` give it as one frozen, typed value, so a fast path
reads the law's construction through this module only (no private attributes of the law,
no guard against them changing). What changes while the law runs (the signals, θ̂, P, the
live settings of :mod:`hil.realtime.live`: dead zone, forgetting, hold) is state, not structure.

Every float here is the very float the generic code computes with (copied, never
recomputed), so a fast path that uses them as literals performs the generic code's
floating-point operations exactly.

This module imports nothing of the laws: the laws and the generators both import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.adaptive.options import EstimatorOptions
from hil.design.zero_assignment import ClosedFormInputDifference

__all__ = ["FeedbackStructure", "LoadStructure", "MracsStructure", "RlsStructure"]

Floats = tuple[float, ...]


@dataclass(frozen=True)
class RlsStructure:
    """What :class:`hil.adaptive.rls.Rls` fixed at construction.

    Attributes
    ----------
    size : int
        Number of parameters.
    p0 : tuple of tuple of float
        P(0), the full matrix (what resets go back to).
    theta_min, theta_max : tuple of float
        Projection bounds (±inf: unbounded); ``bounded`` lists the projected entries.
    bounded : tuple of int
        Entries with a finite bound, ascending.
    filter_pole : float
        c of the regressor filter ((1 - c)/(1 - c z^-1))^2 (0: none).
    random_walk : tuple of float
        Q, added to diag P after every update that moves P; ``walk`` lists the non-zero ones.
    walk : tuple of int
        Entries with Q_k > 0, ascending.
    reset_error : float
        Covariance resetting threshold (0: never).
    reset_periods : int
        The running mean's window of covariance resetting.
    dead_zone_freezes_covariance : bool
        P stays while inside the dead zone.
    unroll : bool
        The estimator was asked for its generated update (``Rls(unroll=...)``).
    """

    size: int
    p0: tuple[Floats, ...]
    theta_min: Floats
    theta_max: Floats
    bounded: tuple[int, ...]
    filter_pole: float
    random_walk: Floats
    walk: tuple[int, ...]
    reset_error: float
    reset_periods: int
    dead_zone_freezes_covariance: bool
    unroll: bool

    @property
    def filtered(self) -> bool:
        """True with a regressor filter."""
        return self.filter_pole > 0.0


@dataclass(frozen=True)
class LoadStructure:
    """The load terms of a law (:class:`hil.adaptive.friction.LoadTerms`).

    Attributes
    ----------
    terms : tuple of str
        The terms, in their order in θ (a subset of ``bias``, ``coulomb``, ``viscous``).
    period_s : float
        T, s.
    friction_velocity : float
        ε of the smooth sign, output units/s.
    excitation_acc : float
        The excitation gate's threshold (0: no gate).
    load_gain : float
        The gain of a load-only update (estimator option ``load_gain``).
    bl_norm : tuple of tuple of float
        B_jL / s, the filter of the terms' regressor entries.
    weights : tuple of float
        B_jL(1) / s, the weights of β.
    kappa : float
        Σ_j B_jL(1) / s.
    len_phi : int
        Length of each term's signal history.
    sliding_gate : bool
        The sliding gate is on (a ``coulomb`` term).
    first_index : int
        Index in θ of the first load entry (the number of base entries).
    excitation_velocity : float
        The velocity gate's threshold on |ẏ_m| (0: no gate).
    excitation_hold : int
        The velocity gate's window, periods.
    friction_stop_ratio : float
        The smooth sign's width factor while the reference slows down (1: none).
    stop_threshold : float
        SLOWING × ε: how much |ẏ_m| must fall in a period to count as slowing down.
    stop_width : float
        ε × ``friction_stop_ratio``: the smooth sign's width while slowing down.
    """

    terms: tuple[str, ...]
    period_s: float
    friction_velocity: float
    excitation_acc: float
    load_gain: float
    bl_norm: tuple[Floats, ...]
    weights: Floats
    kappa: float
    len_phi: int
    sliding_gate: bool
    first_index: int
    excitation_velocity: float = 0.0
    excitation_hold: int = 1
    friction_stop_ratio: float = 1.0
    stop_threshold: float = 0.0
    stop_width: float = 0.0


@dataclass(frozen=True)
class FeedbackStructure:
    """The generalised feedback design ``Â H_R L' + z^-d H_S D' = A* A_o`` of
    :class:`hil.adaptive.mracs.NDelayMracs` (``observer``, ``rolloff``, ``integral``).

    Attributes
    ----------
    h_r, h_s : tuple of float
        The fixed parts H_R (1 or 1 - z^-1) and H_S ((1 + z^-1)^k).
    n_l, n_d : int
        Coefficients of L' and D'.
    poly : tuple of float
        A* A_o (trailing zeros trimmed): the right-hand side and the reference polynomial.
    """

    h_r: Floats
    h_s: Floats
    n_l: int
    n_d: int
    poly: Floats

    @property
    def rolloff(self) -> int:
        """k of H_S = (1 + z^-1)^k."""
        return len(self.h_s) - 1


@dataclass(frozen=True)
class MracsStructure:
    """What :class:`hil.adaptive.mracs.NDelayMracs` fixed at construction.

    Attributes
    ----------
    n, delay_periods, nd, m, r : int
        Sub-period inputs, d, order of A, degree of B_jN, relative degree.
    shared_b_n : bool
        One estimated B_N for all j.
    n_base : int
        Entries of θ without the load terms (nd + n_b (m + 1)).
    n_theta : int
        All entries of θ.
    adaptive : bool
        False: fixed gains (θ = ``theta0``; ``rls`` is None).
    computational_delay_periods : int
        d_c.
    zero_radius_max : float
        The zero guard's radius.
    b_l_norm : tuple of tuple of float
        B_jL / s (s = ``regressor_scale``).
    regressor_scale : float
        s.
    to_est, from_est : tuple of float
        Factors from eq. (36) units to the estimator's coordinates and back.
    theta0 : tuple of float
        θ(0), eq. (36) units, load entries included.
    a_star, b_star : tuple of float
        A*, B*.
    a_star_pad : tuple of float
        A* padded with zeros to d + ``len_d`` coefficients (the d >= 2 division).
    ref_poly : tuple of float
        The reference term's polynomial (A*, or A* A_o with an observer).
    g0 : tuple of tuple of float
        G_j0 of eq. (21).
    omega_design : ClosedFormInputDifference
        The section-4 design (its real-zero constants).
    len_u, len_w, len_y, len_ym, len_v, len_d, len_g, len_lb : int
        History and polynomial lengths of the generic code.
    lb : tuple of float
        L B* of eq. (43) as constructed (fixed for d = 1 without a feedback design).
    feedback : FeedbackStructure or None
        The generalised feedback design; None: eq. (44) as printed.
    load : LoadStructure or None
        The load terms; None: none.
    bumpless : bool
        Integral action with a bias term: the bias and the integrator hand over bumplessly.
    bias_index : int
        Index in θ of the bias entry when ``bumpless`` (else -1).
    estimator : EstimatorOptions
        The estimator's options, whole.
    rls : RlsStructure or None
        The estimator's structure (None with fixed gains).
    """

    n: int
    delay_periods: int
    nd: int
    m: int
    r: int
    shared_b_n: bool
    n_base: int
    n_theta: int
    adaptive: bool
    computational_delay_periods: int
    zero_radius_max: float
    b_l_norm: tuple[Floats, ...]
    regressor_scale: float
    to_est: Floats
    from_est: Floats
    theta0: Floats
    a_star: Floats
    b_star: Floats
    a_star_pad: Floats
    ref_poly: Floats
    g0: tuple[Floats, ...]
    omega_design: ClosedFormInputDifference
    len_u: int
    len_w: int
    len_y: int
    len_ym: int
    len_v: int
    len_d: int
    len_g: int
    len_lb: int
    lb: Floats
    feedback: FeedbackStructure | None
    load: LoadStructure | None
    bumpless: bool
    bias_index: int
    estimator: EstimatorOptions
    rls: RlsStructure | None

    @property
    def n_b(self) -> int:
        """Number of estimated B_jN polynomials (1 with ``shared_b_n``)."""
        return 1 if self.shared_b_n else self.n
