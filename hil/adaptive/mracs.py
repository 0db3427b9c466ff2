"""n-delay limiting-zero MRACS (Mizuno, Minamihama and Asai 2007, sections 3-5).

Plant model (19), with d the delay in periods of T (erratum: not in T/n steps)::

    A(z^-1) y(i) = z^-d sum_j B_jN(z^-1) B_jL(z^-1) u_j(i)

B_jL (degree r - 1, eq. 14) are known; A (order nd) and B_jN (degree m) are estimated by
:class:`hil.adaptive.rls.Rls` with the regressor of eq. (37), written with -y (erratum: with
A = 1 + a_1 z^-1 + ... the regression y(i) = θᵀξ(i-1) needs -y(i-k)):

    θ = (a_1..a_nd, b_10..b_1m, ..., b_n0..b_nm)                         (36)
    ξ(i-1) = (-y(i-1)..-y(i-nd), w_1(i-d)..w_1(i-d-m), ..., w_n(i-d)..)  (37)
    w_j(i) = B_jL(z^-1) u_j(i)   (with the input actually applied)

Control law, every period, from the current estimates:

    B̂_jN(z^-1) u_j(i) = G_j(z^-1) v(i)                                 (20), (42)
    L B* v(i) = A* y_m(i+d) - D̂ y(i)                                  (22), (43)
    Â L + z^-d D̂ = A*                                                 (25), (44)

G_j0 solve sum_j G_j0 B_jL = B* (eq. 21, :func:`hil.design.diophantine.solve_bezout`).
With the section-4 input-difference improvement (``omega`` given, default Ω = 1 - z^-1) the
compensators become G_j = G_j0 + (prod_{k≠j} B_kL) T_j with sum_j T_j = 0 (eqs. 29, 30), the
T_j chosen so that G_j/B̂_jN - G_{j+1}/B̂_{j+1,N} vanishes at every zero of Ω (eq. 33): the
sub-period input differences then converge to zero for references modelled by Ω (eq. 34).
Because B̂_jN is estimated, the T_j are re-solved every period, in closed form
(:class:`hil.design.zero_assignment.ClosedFormInputDifference`).

The Diophantine (44) is re-solved every period by power-series division (deg L = d - 1,
a handful of flops for d = 1, 2). All of the hot path uses plain Python floats; for the
structures that ship (load terms, the robust feedback and estimator options, fixed gains
included) it runs as generated straight-line code (:mod:`hil.adaptive.mracs_codegen`), which
reads the law's public :class:`hil.adaptive.structure.MracsStructure` (:meth:`NDelayMracs.
structure`).
Ready-made designs (Mizuno sections 6 and 7) are in :mod:`hil.build.presets`.

Units: the law works in the plant's output and input units (DD motor factories: y in rad,
u in N·m). The dead zone δ is in output units; P(0) applies to the *normalized* parameters
when ``normalize_regressor`` is True: the regressor uses B_jL / s with s the largest
|coefficient| of the B_jL (so the b-entries of ξ are of the size of u), and the estimator
holds s·b_jk; θ in telemetry is always in the units of eq. (36).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from operator import mul
from typing import Literal, get_args

import numpy as np

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.adaptive.friction import LoadTerms
from hil.adaptive.mracs_codegen import generate_step, refusal
from hil.adaptive.options import EstimatorOptions
from hil.adaptive.rls import Rls
from hil.adaptive.structure import FeedbackStructure, MracsStructure
from hil.design.diophantine import solve_bezout
from hil.design.limiting_zeros import Coeffs
from hil.design.poly import max_zero_radius, pmul_floats
from hil.design.zero_assignment import ClosedFormInputDifference
from hil.errors import ConfigError, DesignError, EstimatorError, raise_problems

__all__ = ["NDelayMracs", "UnstableZeroPolicy"]

UnstableZeroPolicy = Literal["flag", "hold"]


class NDelayMracs:
    """n-delay limiting-zero model reference adaptive control system.

    Parameters
    ----------
    n : int
        Sub-period inputs per period (n >= 1).
    delay_periods : int
        Plant delay d in periods of T (1 without dead time and bus; 2 over the drive's double
        buffer).
    nd : int
        Order of A(z^-1) (number of estimated a_k).
    b_l : sequence of n sequences
        Known limiting-zero polynomials B_1L..B_nL (eq. 14), ascending powers of z^-1, all of
        degree r - 1 (r = relative degree). From
        :func:`hil.design.limiting_zeros.limiting_zero_polys` or given.
    a_star : sequence of float
        A*(z^-1), monic Hurwitz (eq. 26).
    theta0 : sequence of float
        Initial estimate in the layout of eq. (36), length nd + n (m + 1). In ``adaptive=False``
        mode these are the (fixed, e.g. true) parameters.
    m : int
        Degree of B_jN (default 0).
    b_star : sequence of float
        B*(z^-1), Hurwitz (eq. 12); default 1.
    omega : sequence of float or None
        Ω(z^-1) of eq. (32) for the section-4 input-difference improvement (default
        1 - z^-1, step references); ``None`` turns the improvement off (plain eq. 21 G_j).
    estimator : EstimatorOptions, optional
        The estimator's options, whole (:class:`hil.adaptive.options.EstimatorOptions`, its
        defaults when None): ``adaptive = False`` means no estimation, θ = ``theta0``
        throughout; the rest go to :class:`hil.adaptive.rls.Rls` (dead zone in output units;
        P(0) in normalized parameter units, see module docstring).
    b0_min : float or None
        Projection: keep every b̂_j0 >= ``b0_min`` (> 0, eq. 36 units) so (42) never divides by
        ~0. Default: none.
    b0_max : float or None
        Projection: keep every b̂_j0 <= ``b0_max`` (eq. 36 units; with ``b0_min`` the
        physical range of the inertia, Ioannou & Sun's parameter projection; the run file's
        ``control.mracs.b0_projection``). Default: none.
    input_limit : float
        Symmetric limit |u_j| <= input_limit applied inside the law (input units, N·m for the
        DD motor); the regressor uses the limited value. Default: no limit.
    normalize_regressor : bool
        Scale the B_jL-filtered inputs by 1/s in the regressor (default True).
    computational_delay_periods : int
        d_c of eqs. (42)-(43): the law uses the estimate θ̂(i - d_c) (default 0).
    zero_radius_max : float
        B̂_jN (m >= 1) is cancelled by (42): estimates whose zeros have |z| >= this radius are
        unsafe to cancel (default 1.0).
    on_unstable_zero : {"hold", "flag"}
        "hold": keep controlling with the last estimate whose B̂_jN zeros were inside
        ``zero_radius_max`` (and count the event); "flag": use it anyway, only report it.
    shared_b_n : bool
        Estimate one B_N common to all j (θ = (a_1..a_nd, b_0..b_m), regressor entries
        sum_j w_j). Exact for 1/(J s^r) plants; it keeps b̂ identifiable when the section-4
        improvement makes u_1 ≈ ... ≈ u_n (then the separate b_j0 of eq. 36 are nearly
        collinear in the regressor). Default False (eq. 36 as printed).
    generated : bool
        Run the generated straight-line step of :mod:`hil.adaptive.mracs_codegen` where this
        structure has one (default True; identical floats, several times faster). False runs
        the generic code only; :attr:`generated` says which one runs and
        :attr:`generated_refusal` why the generator refused (m > 0, d_c > 0, an Ω with
        complex zeros, an estimator without a generated update).
    load_terms, load_theta0, period_s, friction_velocity
        Load torques in the regressor (:mod:`hil.adaptive.friction`: any of ``"bias"``,
        ``"coulomb"``, ``"viscous"``; m = 0), their initial values (N·m, N·m, N·m·s/rad),
        T in s and the smooth sign's width (output units/s). θ gains one entry per term.
    friction_stop_ratio
        In (0, 1]: the smooth sign's width while the reference slows down, as a fraction of
        ``friction_velocity`` (the Coulomb compensation stays on until the reference has
        stopped, :meth:`hil.adaptive.friction.LoadTerms.coulomb_width`); 1: the same width.
    observer, rolloff, integral
        The feedback design of :meth:`_update_controller` generalised to a pole placement with
        fixed parts (Åström & Wittenmark, ch. 5): ``Â H_R L' + z^-d H_S D' = A* A_o`` with
        L = H_R L', D̂ = H_S D', and the reference term A* A_o y_m(i + d), so that y still
        follows y_m exactly with exact parameters. ``observer`` is A_o (monic, stable; default
        1), ``rolloff`` the number k of zeros of H_S = (1 + z^-1)^k at the Nyquist frequency
        (the feedback passes no encoder noise at f_s/2), ``integral`` puts H_R = 1 - z^-1 in
        L (integral action on the error, a servo drive's position-loop integrator). With a
        ``bias`` load term the integrator and τ̂_b hand torque over bumplessly
        (:meth:`_transfer_bias`), and the excitation gate's load-only updates are off (the
        integrator holds the rest). All at their defaults: eq. (44) as printed, bit for bit.
        The generated step (:mod:`hil.adaptive.mracs_codegen`) mirrors them (the closed-form
        design of :meth:`_solve_feedback`); the batch kernels fall back to the scalar law
        (unknown ``control.mracs`` fields). docs/robust_law.md.

    Notes
    -----
    Call :meth:`step` once per period with y(i) and y_m(i + d); it returns u_1(i)..u_n(i).
    Reference values before the first call are taken as zero (y_m(j) = 0 for j < d).
    """

    def __init__(
        self,
        *,
        n: int,
        delay_periods: int,
        nd: int,
        b_l: Sequence[Coeffs],
        a_star: Coeffs,
        theta0: Coeffs,
        m: int = 0,
        b_star: Coeffs = (1.0,),
        omega: Coeffs | None = (1.0, -1.0),
        estimator: EstimatorOptions | None = None,
        b0_min: float | None = None,
        b0_max: float | None = None,
        input_limit: float = math.inf,
        normalize_regressor: bool = True,
        computational_delay_periods: int = 0,
        zero_radius_max: float = 1.0,
        on_unstable_zero: UnstableZeroPolicy = "hold",
        shared_b_n: bool = False,
        generated: bool = True,
        load_terms: Sequence[str] = (),
        load_theta0: Sequence[float] = (),
        period_s: float | None = None,
        friction_velocity: float = 0.01,
        friction_stop_ratio: float = 1.0,
        observer: Coeffs = (1.0,),
        rolloff: int = 0,
        integral: bool = False,
    ) -> None:
        # Every argument is checked before anything is raised: all the problems come at once
        # (a dependent check runs only when what it depends on is sound).
        problems: list[str] = []
        n_ok = int(n) == n and n >= 1
        if not n_ok:
            problems.append(f"n: must be an integer >= 1, got {n}")
        if int(delay_periods) != delay_periods or delay_periods < 1:
            problems.append(f"delay_periods: must be an integer >= 1, got {delay_periods}")
        nd_ok = int(nd) == nd and nd >= 1
        if not nd_ok:
            problems.append(f"nd: must be an integer >= 1, got {nd}")
        m_ok = int(m) == m and m >= 0
        if not m_ok:
            problems.append(f"m: must be an integer >= 0, got {m}")
        bl = [[float(x) for x in b] for b in b_l]
        r = len(bl[0]) if bl else 0
        if n_ok and len(b_l) != n:
            problems.append(f"b_l: need n = {n} polynomials, got {len(b_l)}")
        elif r < 1 or any(len(b) != r for b in bl):
            problems.append("b_l: all B_jL must have the same number (r >= 1) of coefficients")
        elif not all(math.isfinite(x) for b in bl for x in b):
            problems.append("b_l: coefficients must be finite")
        a_st = [float(x) for x in a_star]
        if not a_st or abs(a_st[0] - 1.0) > 1e-12:
            problems.append(f"a_star: must be monic, got a*_0 = {a_st[0] if a_st else None}")
        b_st = [float(x) for x in b_star]
        if not b_st or b_st[0] == 0.0:
            problems.append("b_star: b*_0 must be non-zero")
        self.shared_b_n = bool(shared_b_n)
        n_b = 1 if self.shared_b_n else n  # number of estimated B_jN polynomials
        if n_ok and nd_ok and m_ok:
            n_theta = nd + n_b * (m + 1)
            if len(theta0) != n_theta:
                problems.append(
                    f"theta0: need nd + {n_b}(m+1) = {n_theta} entries, got {len(theta0)}")
        if not (input_limit > 0.0):
            problems.append(f"input_limit: must be > 0, got {input_limit}")
        if int(computational_delay_periods) != computational_delay_periods or (
            computational_delay_periods < 0
        ):
            problems.append("computational_delay_periods: must be an integer >= 0")
        if on_unstable_zero not in get_args(UnstableZeroPolicy):
            problems.append(f"on_unstable_zero: 'hold' or 'flag', got {on_unstable_zero!r}")
        raise_problems(problems)
        n_theta = nd + n_b * (m + 1)
        self.n = int(n)
        self.delay_periods = int(delay_periods)
        self.nd = int(nd)
        self.m = int(m)
        self.r = r
        est = EstimatorOptions() if estimator is None else estimator
        self.estimator = est
        self.adaptive = est.adaptive
        self.input_limit = float(input_limit)
        self.zero_radius_max = float(zero_radius_max)
        self.on_unstable_zero: UnstableZeroPolicy = on_unstable_zero
        self.d_c = int(computational_delay_periods)
        self.b_l = bl
        self.a_star = a_st
        self.b_star = b_st
        scale = max(abs(x) for b in bl for x in b) if normalize_regressor else 1.0
        if scale == 0.0:
            raise ConfigError("b_l: all coefficients are zero")
        self.regressor_scale = scale
        # θ in the estimator's (normalized) coordinates: b-entries multiplied by s.
        self._to_est = [1.0] * nd + [scale] * (n_b * (m + 1))
        self._theta0 = [float(x) for x in theta0]
        if not all(math.isfinite(x) for x in self._theta0):
            raise ConfigError("theta0: must be finite")
        theta0_est = [t * c for t, c in zip(self._theta0, self._to_est, strict=True)]
        lo: list[float] | None = None
        hi: list[float] | None = None
        if b0_min is not None:
            if not b0_min > 0.0:
                raise ConfigError(f"b0_min: must be > 0, got {b0_min}")
            lo = [-math.inf] * n_theta
            for j in range(n_b):
                lo[nd + j * (m + 1)] = b0_min * scale
                if self._theta0[nd + j * (m + 1)] < b0_min:
                    raise ConfigError("theta0: an initial b_j0 is below b0_min")
        if b0_max is not None:
            if not (b0_max > 0.0 and math.isfinite(b0_max)):
                raise ConfigError(f"b0_max: must be finite and > 0, got {b0_max}")
            if b0_min is not None and b0_max < b0_min:
                raise ConfigError(f"b0_max: must be >= b0_min ({b0_min}), got {b0_max}")
            hi = [math.inf] * n_theta
            for j in range(n_b):
                hi[nd + j * (m + 1)] = b0_max * scale
                if self._theta0[nd + j * (m + 1)] > b0_max:
                    raise ConfigError("theta0: an initial b_j0 is above b0_max")
        self._n_base = n_theta
        self.load: LoadTerms | None = None
        if load_terms:  # bias/friction torques (hil.adaptive.friction), scaled like the b_jk
            if m != 0 or period_s is None:
                raise ConfigError("load_terms: need m = 0 and period_s")
            self.load = LoadTerms(load_terms, period_s=period_s, delay_periods=delay_periods,
                                  bl_norm=[[x / scale for x in b] for b in bl],
                                  friction_velocity=friction_velocity,
                                  friction_stop_ratio=friction_stop_ratio,
                                  excitation_acc=est.excitation_acc,
                                  excitation_velocity=est.excitation_velocity,
                                  excitation_hold=est.excitation_hold)
            extra = self.load.coefficients(load_theta0, self._theta0[nd:], self.shared_b_n)
            self._theta0 += extra
            self._to_est += [scale] * len(extra)
            theta0_est += [t * scale for t in extra]
            lo = None if lo is None else lo + [-math.inf] * len(extra)
            hi = None if hi is None else hi + [math.inf] * len(extra)
        #: bumpless transfer bias <-> integrator (integral action with a bias load term)
        terms = () if self.load is None else self.load.terms
        self._bumpless = bool(integral) and "bias" in terms
        self._bias_index = n_theta + terms.index("bias") if self._bumpless else -1
        self.rls: Rls | None = None
        self._raise_nonfinite = est.on_nonfinite == "raise"
        if self.adaptive:
            self.rls = Rls.from_options(theta0_est, est, theta_min=lo, theta_max=hi)
        self._bl_norm = [[x / scale for x in b] for b in bl]

        # Eq. (21): a fixed particular solution G_j0.
        try:
            g0 = solve_bezout([np.asarray(b) for b in bl], np.asarray(b_st))
        except DesignError as err:
            raise ConfigError(f"b_l/b_star: no compensators solve eq. (21): {err}") from err
        self._g0 = [[float(x) for x in g] for g in g0]
        # Section 4 (eqs. 29-34): the T_j of eq. (33), re-solved every period in closed form.
        self.omega_design = ClosedFormInputDifference(bl, self._g0, omega)
        self.omega = self.omega_design.omega
        # History lengths.
        len_g = self.omega_design.len_g
        self._len_g = len_g
        self._len_d = max(nd, len(a_st) - self.delay_periods, 1)
        self._len_lb = self.delay_periods + len(b_st) - 1
        #: the reference term's polynomial: A* (eq. 43), A* A_o with an observer
        self._ref_poly = a_st
        self._feedback = self._feedback_design(observer, rolloff, integral)
        self._fb_good: tuple[list[float], list[float]] = ([], [])  # the last solved design
        self._len_y = max(nd, self._len_d)
        self._len_v = max(len_g, self._len_lb)
        self._len_u = max(r, m, 1)
        self._len_w = self.delay_periods + m
        self._len_ym = max(len(self._ref_poly), self.delay_periods + 1)
        self._a_star_pad = a_st + [0.0] * (self.delay_periods + self._len_d - len(a_st))
        self._zeros_d = [0.0] * self._len_d
        self._lb = pmul_floats([1.0] + [0.0] * (self.delay_periods - 1), b_st)
        self._lb_tail = self._lb[1:]
        self._from_est = [1.0 / c for c in self._to_est]
        self._fd_src: list[float] | None = None
        self._fd: tuple[float | bool, ...] = ()
        self._design_stale = False
        self._L: list[float] = []
        self._D: list[float] = []
        self._lb0 = tuple(self._lb)
        self.reset()
        #: why :meth:`step_list` runs the generic code (None: the generated step runs);
        #: :func:`hil.adaptive.mracs_codegen.refusal` names what the generator does not cover
        self.generated_refusal: str | None = (
            refusal(self.structure()) if generated else "generated=False"
        )
        self._fast = (
            generate_step(self.structure()) if self.generated_refusal is None else None
        )

    def structure(self) -> MracsStructure:
        """What this law fixed at construction, for its fast paths
        (:class:`hil.adaptive.structure.MracsStructure`): the generated step and the batch
        kernels read it, and nothing private of the law."""
        load = self.load
        return MracsStructure(
            n=self.n,
            delay_periods=self.delay_periods,
            nd=self.nd,
            m=self.m,
            r=self.r,
            shared_b_n=self.shared_b_n,
            n_base=self._n_base,
            n_theta=len(self._theta0),
            adaptive=self.adaptive,
            computational_delay_periods=self.d_c,
            zero_radius_max=self.zero_radius_max,
            b_l_norm=tuple(tuple(b) for b in self._bl_norm),
            regressor_scale=self.regressor_scale,
            to_est=tuple(self._to_est),
            from_est=tuple(self._from_est),
            theta0=tuple(self._theta0),
            a_star=tuple(self.a_star),
            b_star=tuple(self.b_star),
            a_star_pad=tuple(self._a_star_pad),
            ref_poly=tuple(self._ref_poly),
            g0=tuple(tuple(g) for g in self._g0),
            omega_design=self.omega_design,
            len_u=self._len_u,
            len_w=self._len_w,
            len_y=self._len_y,
            len_ym=self._len_ym,
            len_v=self._len_v,
            len_d=self._len_d,
            len_g=self._len_g,
            len_lb=self._len_lb,
            lb=self._lb0,
            feedback=self._feedback,
            load=None if load is None else load.structure(self._n_base,
                                                          self.estimator.load_gain),
            bumpless=self._bumpless,
            bias_index=self._bias_index,
            estimator=self.estimator,
            rls=None if self.rls is None else self.rls.structure(),
        )

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Initial estimates, zero signal history."""
        n = self.n
        if self.rls is not None:
            self.rls.reset()
        self._y = [0.0] * self._len_y
        self._ym = [0.0] * self._len_ym
        self._v = [0.0] * self._len_v
        self._u = [[0.0] * self._len_u for _ in range(n)]
        self._w = [[0.0] * self._len_w for _ in range(n)]
        self._pending: list[float] | None = None
        if self.load is not None:
            self.load.reset()
        self._started = False
        self._ctrl_theta = list(self._theta0)
        self._est_seen: list[float] | None = self.rls.theta if self.rls is not None else None
        self._theta_cur = list(self._theta0)
        self._theta_lag = [list(self._theta0) for _ in range(self.d_c)]
        self.v = 0.0
        self.u = [0.0] * n
        self.mr_error = 0.0
        self.prediction_error = 0.0
        self.saturated = False
        self.unstable_zero = False
        self.unstable_zero_events = 0
        self.nonfinite_inputs = 0
        self.periods = 0
        self._skip_updates = 0  # estimator updates still to skip after a predicted sample
        #: True holds the estimates (no estimator update; a live change, ``hil ctl``).
        self.hold_adaptation = False
        self.predicted_steps = 0  # periods run on a predicted measurement (lost Feedback)
        self._fd_src = None
        self._update_controller(list(self._theta0))
        self._tau_b = self._bias_torque(self._theta0) if self._bumpless else 0.0

    def _feedback_design(
        self, observer: Coeffs, rolloff: int, integral: bool
    ) -> FeedbackStructure | None:
        """Check the observer and fixed parts, set the history lengths they need; None when
        they are all at their defaults (eq. 44 as printed)."""
        a_o = [float(x) for x in observer]
        if not a_o or abs(a_o[0] - 1.0) > 1e-12 or not all(math.isfinite(x) for x in a_o):
            raise ConfigError(f"observer: must be monic and finite, got {list(observer)}")
        if len(a_o) > 1 and max_zero_radius(a_o) >= 1.0:
            raise ConfigError(f"observer: must be stable (roots inside the unit circle), "
                              f"got {a_o}")
        if int(rolloff) != rolloff or not 0 <= rolloff <= 2:
            raise ConfigError(f"rolloff: must be 0, 1 or 2, got {rolloff}")
        while len(a_o) > 1 and a_o[-1] == 0.0:
            a_o.pop()
        if len(a_o) == 1 and rolloff == 0 and not integral:
            return None
        nd, d = self.nd, self.delay_periods
        h_r = [1.0, -1.0] if integral else [1.0]
        h_s = [1.0]
        for _ in range(int(rolloff)):
            h_s = pmul_floats(h_s, [1.0, 1.0])
        poly = pmul_floats(self.a_star, a_o)
        while len(poly) > 1 and poly[-1] == 0.0:
            poly.pop()
        n_l = d + len(h_s) - 1  # coefficients of L' and D' (the minimal solution)
        n_d = nd + len(h_r) - 1
        size = n_l + n_d
        if len(poly) > size:
            raise ConfigError(
                f"a_star/observer: A* A_o has degree {len(poly) - 1}, at most {size - 1} "
                f"with nd = {nd}, d = {d}, rolloff = {rolloff}, integral = {bool(integral)}")
        self._ref_poly = poly
        self._len_d = max(self._len_d, n_d + len(h_s) - 1)
        self._len_lb = n_l + len(h_r) - 1 + len(self.b_star) - 1
        return FeedbackStructure(h_r=tuple(h_r), h_s=tuple(h_s), n_l=n_l, n_d=n_d,
                                 poly=tuple(poly))

    def _solve_feedback(self, a: list[float]) -> tuple[list[float], list[float]]:
        """L = H_R L', D̂ = H_S D' of ``Â H_R L' + z^-d H_S D' = A* A_o`` (see the class).

        Solved in closed form, in three steps (the generated step of
        :mod:`hil.adaptive.mracs_codegen` performs the same operations in the same order,
        so both give identical floats; keep them in step):

        1. L'_0..L'_{d-1}: power-series division of A* A_o by Â_r = Â H_R (Â_r(0) = 1),
           leaving the remainder z^-d R.
        2. the k = deg H_S further coefficients L'_hi of L' make R − Â_r L'_hi divisible by
           H_S = (1 + z^-1)^k, i.e. vanish (k = 1) or vanish with its derivative (k = 2) at
           z^-1 = −1: from Â_r(−1), Â_r'(−1), R(−1), R'(−1).
        3. D' = (R − Â_r L'_hi) / H_S by division from the lowest power.

        When Â_r(−1) is 0 or not finite (Â shares a root with H_S: no solution) the last
        design is kept.
        """
        fb = self._feedback
        assert fb is not None
        h_r, h_s, n_l, n_d = fb.h_r, fb.h_s, fb.n_l, fb.n_d
        d = self.delay_periods
        k_s = len(h_s) - 1
        size = n_l + n_d
        a_r = pmul_floats([1.0, *a], h_r)
        na = len(a_r)
        rem = list(fb.poly) + [0.0] * (size - len(fb.poly))
        ell = [0.0] * n_l
        for k in range(d):  # 1.
            lk = rem[k]
            ell[k] = lk
            for j in range(1, na):
                if k + j < size:
                    rem[k + j] = rem[k + j] - lk * a_r[j]
        q = rem[d:size]
        if k_s:  # 2.
            a_m1 = _at_minus_one(a_r)
            if a_m1 == 0.0 or a_m1 - a_m1 != 0.0:
                return self._fb_good
            s = _at_minus_one(q) / a_m1
            if k_s == 1:
                hi = [s]
            else:
                l1 = (_slope_at_minus_one(q) - _slope_at_minus_one(a_r) * s) / a_m1
                hi = [s + l1, l1]
            for t, lt in enumerate(hi):
                ell[d + t] = lt
                for j in range(na):
                    q[t + j] = q[t + j] - lt * a_r[j]
        dp = [0.0] * n_d
        for i in range(n_d):  # 3.
            acc = q[i]
            for t in range(1, k_s + 1):
                if i - t >= 0:
                    acc = acc - h_s[t] * dp[i - t]
            dp[i] = acc
        ell = pmul_floats(ell, h_r)
        dd = pmul_floats(dp, h_s)
        self._fb_good = (ell, dd)
        return ell, dd

    def _update_controller(self, theta: list[float]) -> None:
        """L, D̂ (eq. 44), L B*, G_j and B̂_jN from the parameters the law uses."""
        nd = self.nd
        a = theta[:nd]
        b_n = self._split_b(theta)
        d = self.delay_periods
        a_st = self._a_star_pad
        if self._feedback is not None:  # observer / fixed parts: the general Diophantine
            ell, dd = self._solve_feedback(a)
            self._lb = pmul_floats(ell, self.b_star)
            self._lb_tail = self._lb[1:]
        elif d == 1:  # L = 1, D = z (A* - Â): d_k = a*_{k+1} - â_{k+1}
            ell = [1.0]
            dd = [x - y for x, y in zip(a_st[1:], a + self._zeros_d, strict=False)]
        else:
            # power-series division A*/Â: l_0 = 1, l_k = a*_k - sum_j â_j l_{k-j}
            size = d + self._len_d
            rem = list(a_st)
            ell = [0.0] * d
            for k in range(d):
                lk = rem[k]
                ell[k] = lk
                if lk != 0.0:
                    for j in range(min(nd, size - k - 1)):
                        rem[k + 1 + j] -= lk * a[j]
            dd = rem[d:size]
            self._lb = pmul_floats(ell, self.b_star)
            self._lb_tail = self._lb[1:]
        self._L = ell
        self._D = dd
        self._bn = b_n
        self._g = self.omega_design.compensators(b_n)
        self._design_stale = False

    def _sync_design(self) -> None:
        """Bring L, D̂, G_j, B̂_jN up to date after fast steps (they follow ``_ctrl_theta``)."""
        if self._design_stale:
            self._update_controller(self._ctrl_theta)

    def _split_b(self, theta: list[float]) -> list[list[float]]:
        """B̂_1N..B̂_nN from θ (the same list n times with ``shared_b_n``)."""
        nd = self.nd
        m1 = self.m + 1
        if self.shared_b_n:
            return [theta[nd : nd + m1]] * self.n
        return [theta[nd + j * m1 : nd + (j + 1) * m1] for j in range(self.n)]

    def _guard(self, theta: list[float]) -> bool:
        """True if the B̂_jN of θ are safe to cancel (zeros inside zero_radius_max, b_j0 != 0)."""
        nd = self.nd
        m1 = self.m + 1
        if m1 == 1:
            bs = theta[nd : self._n_base]
            return 0.0 not in bs and math.isfinite(sum(bs))
        for bn in self._split_b(theta):
            if bn[0] == 0.0 or not math.isfinite(bn[0]):
                return False
            if m1 > 1 and max_zero_radius(bn) >= self.zero_radius_max:
                return False
        return True

    # ------------------------------------------------------------------ one period
    def step(self, y: float, y_m_ahead: float) -> FloatArray:
        """One period: estimate (38)-(41), redesign (44), then (43) and (42).

        Takes y(i) and y_m(i + d) (output units); returns u_1(i)..u_n(i), limited to
        ``input_limit``, as an array of shape (n,).
        """
        return np.array(self.step_list(y, y_m_ahead))

    def step_list(self, y: float, y_m_ahead: float) -> list[float]:
        """:meth:`step` returning a list of floats (no numpy conversion; do not mutate it).

        Runs the generated straight-line step when this law's structure has one (see
        :mod:`hil.adaptive.mracs_codegen`), otherwise the generic code; both give identical
        floats.
        """
        fast = self._fast
        if fast is not None:
            return fast(self, y, y_m_ahead)
        return self._step_generic(y, y_m_ahead)

    def step_missing(self, y_extrapolated: float, y_m_ahead: float) -> list[float]:
        """A period whose measurement was lost (see :meth:`hil.adaptive.base.ControlLaw.
        step_missing`): y(i) is predicted by the model, ŷ(i) = θ̂ᵀξ(i − 1) (eq. 38, with the
        inputs really applied), and the estimator skips this update and the next ``nd``,
        whose regressors hold the predicted sample; the control law runs as usual, so the
        histories and the delay bookkeeping stay on the drive's period grid. Fixed cost, no
        allocation beyond an ordinary step. ``y_extrapolated`` is used only before the first
        period or if the prediction is not finite."""
        return self._step_generic(y_extrapolated, y_m_ahead, predicted=True)

    def _step_generic(self, y: float, y_m_ahead: float, predicted: bool = False) -> list[float]:
        """The reference implementation of :meth:`step_list` (any structure); with
        ``predicted`` the measurement is replaced by the model's prediction
        (:meth:`step_missing`)."""
        self._sync_design()
        n = self.n
        nd = self.nd
        m1 = self.m + 1
        d = self.delay_periods
        y = float(y)  # numpy scalars would make every later operation several times slower
        y_m_ahead = float(y_m_ahead)
        if not (math.isfinite(y) and math.isfinite(y_m_ahead)):
            return self._nonfinite_input()
        # 1. commit the inputs applied in the previous period and filter them by B_jL
        pend = self._pending
        if pend is not None:
            for j in range(n):
                uh = self._u[j]
                uh.insert(0, pend[j])
                uh.pop()
                wh = self._w[j]
                wh.insert(0, sum(map(mul, self._bl_norm[j], uh)))
                wh.pop()
            if self.load is not None:
                self.load.commit()
        # 2. regressor ξ(i-1) (eq. 37 with -y) and prediction error
        yh = self._y
        xi = [-x for x in yh[:nd]]
        if self.shared_b_n:  # one B_N for all j: the regressor sums the filtered inputs
            for k in range(d - 1, d - 1 + m1):
                xi.append(sum(wh[k] for wh in self._w))
        else:
            for wh in self._w:
                xi += wh[d - 1 : d - 1 + m1]
        load = self.load
        if load is not None:
            xi += load.regressor()
        rls = self.rls
        redesign = False
        skip = self._skip_updates
        if predicted:
            if self._started:
                if rls is not None:
                    y_hat = rls.predict(xi)
                else:
                    y_hat = sum(map(mul, self._theta0,
                                    [x * c for x, c in zip(xi, self._to_est, strict=True)]))
                if math.isfinite(y_hat):
                    y = y_hat
            self._skip_updates = nd  # ξ(i)..ξ(i + nd - 1) hold the predicted y(i)
            self.predicted_steps += 1
        elif skip:
            self._skip_updates = skip - 1
        if rls is not None:
            if predicted or skip or self.hold_adaptation:  # no update on a predicted sample
                if self._started:
                    rls.filtered(y, xi)  # a regressor filter still sees every period
                    self.prediction_error = y - rls.predict(xi)
            elif self._started and (load is None or load.sliding(y, yh)):
                # poorly exciting data move only the load terms, P stays (estimator options)
                free = None if load is None else load.free_entries(self._n_base)
                if free is not None and (self._bumpless or not free):
                    # integral action in the feedback: the rest is its job. A load-only
                    # update here would teach the bias the torque that stiction holds (a
                    # stuck shaft is explained by any torque in the stiction band), wrong
                    # at the next move; so no update on poorly exciting data at all
                    # (nor, with or without it, in the velocity gate: free == [])
                    rls.filtered(y, xi)
                    self.prediction_error = y - rls.predict(xi)
                else:
                    self.prediction_error = rls.update(y, xi, free, self.estimator.load_gain)
            elif self._started:  # sticking: the friction model does not hold, no update
                rls.filtered(y, xi)  # (a regressor filter still sees the period)
                self.prediction_error = y - rls.predict(xi)
            est = rls.theta
            if est is not self._est_seen:  # a new estimate (none inside the dead zone)
                self._est_seen = est
                self._theta_cur = list(map(mul, est, self._from_est))
                redesign = True
            theta = self._theta_cur
        else:
            theta = self._theta0
            xi_raw = [x * c for x, c in zip(xi, self._to_est, strict=True)]
            self.prediction_error = y - sum(map(mul, theta, xi_raw))
        self._started = True
        yh.insert(0, y)
        yh.pop()
        ymh = self._ym
        ymh.insert(0, y_m_ahead)
        ymh.pop()
        self.mr_error = y - ymh[d]
        # 3. controller parameters: lag by d_c, guard the cancelled zeros, re-solve (44)
        if rls is not None and (redesign or self.d_c > 0):
            if self.d_c > 0:
                lag = self._theta_lag
                lag.insert(0, theta)
                theta_c = lag.pop()
            else:
                theta_c = theta
            ok = self._guard(theta_c)
            self.unstable_zero = not ok
            if not ok:
                self.unstable_zero_events += 1
            if ok or self.on_unstable_zero == "flag":
                self._ctrl_theta = theta_c
                self._update_controller(theta_c)
        # 4. model reference law (43): L B* v(i) = A* y_m(i+d) - D̂ y(i)
        vh = self._v
        if self._bumpless:
            self._transfer_bias(theta, vh)
        acc = sum(map(mul, self._ref_poly, ymh)) - sum(map(mul, self._D, yh))
        if self._lb_tail:
            acc -= sum(map(mul, self._lb_tail, vh))
        v = acc / self._lb[0]
        vh.insert(0, v)
        vh.pop()
        self.v = v
        # 5. feedforward zero assignment (42): B̂_jN u_j(i) = G_j v(i)
        lim = self.input_limit
        u = [0.0] * n
        sat = False
        comp = 0.0 if load is None else load.torque(theta, nd, self._n_base, self.shared_b_n, ymh)
        for j in range(n):
            s = sum(map(mul, self._g[j], vh))
            bn = self._bn[j]
            if m1 > 1:
                s -= sum(map(mul, bn[1:], self._u[j]))
            uj = s / bn[0] + comp
            if uj > lim:
                uj = lim
                sat = True
            elif uj < -lim:
                uj = -lim
                sat = True
            elif uj != uj:  # NaN from a degenerate estimate: apply nothing
                uj = 0.0
                sat = True
            u[j] = uj
        self.saturated = sat
        self.u = u
        self._pending = u
        self.periods += 1
        return u

    def _bias_torque(self, theta: list[float]) -> float:
        """τ̂_b (N·m) of θ (eq. 36 units), 0 if the gain is degenerate."""
        assert self.load is not None
        beta = self.load.beta(theta[self.nd : self._n_base], self.shared_b_n)
        tau = theta[self._bias_index] / beta if beta != 0.0 else 0.0
        return tau if math.isfinite(tau) else 0.0

    def _transfer_bias(self, theta: list[float], vh: list[float]) -> None:
        """Bumpless transfer between the bias estimate and the feedback's integrator: when
        τ̂_b moves by Δ (the law's cancelling torque by −Δ), the integrator's state (a
        constant in the v history: L(1) = 0, so L B* v is unchanged) moves by Δ in torque.
        Without it the two integral actions add up: a load torque the integrator holds at
        rest is cancelled twice when the first exciting samples teach it to the bias."""
        tau = self._bias_torque(theta)
        delta = tau - self._tau_b
        if delta == 0.0:
            return
        self._tau_b = tau
        gain = sum(sum(g) / bn[0] for g, bn in zip(self._g, self._bn, strict=True)) / self.n
        shift = delta / gain if gain != 0.0 else math.nan
        if math.isfinite(shift):
            for k in range(len(vh)):
                vh[k] += shift

    def _nonfinite_input(self) -> list[float]:
        """A NaN/inf measurement or reference: zero input, histories untouched, estimator frozen.

        With ``on_nonfinite="raise"`` raises :class:`hil.errors.EstimatorError` instead so the
        loop turns the torque off.
        """
        self.nonfinite_inputs += 1
        if self.rls is not None:
            self.rls.frozen = True
            if self.rls.on_nonfinite == "raise":
                raise EstimatorError("non-finite measurement or reference given to the law")
        elif self._raise_nonfinite:
            raise EstimatorError("non-finite measurement or reference given to the law")
        u = [0.0] * self.n
        self.u = u
        self._pending = u
        self.saturated = True
        return list(u)

    def record_applied(self, u_applied: Sequence[float] | FloatArray) -> None:
        """Replace the inputs last returned by :meth:`step` with what the plant really got.

        Call it before the next :meth:`step` (the inputs of period i enter the regressor and
        the B̂_jN recursion at the start of period i + 1), e.g. with the drive's clamped
        values or, after a missed setpoint, the held last sub-period value.
        """
        if len(u_applied) != self.n:
            raise ConfigError(f"record_applied: need {self.n} values, got {len(u_applied)}")
        vals = list(map(float, u_applied))
        self._pending = vals
        self.u = vals

    # ------------------------------------------------------------------ observation
    @property
    def generated(self) -> bool:
        """True when :meth:`step_list` runs the generated straight-line code."""
        return self._fast is not None

    def __getstate__(self) -> dict[str, object]:
        """Pickle without the generated step (compiled code, rebuilt on unpickling)."""
        state = dict(self.__dict__)
        state["_fast"] = None
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        if self.generated_refusal is None:  # (a refused law keeps its reason)
            self.use_generated(True)

    def use_generated(self, on: bool) -> None:
        """Run the generated step (where the structure has one) or the generic code only,
        from the next period on; both give identical floats (:attr:`generated_refusal`
        says why a law has none)."""
        if not on:
            self._fast = None
            self.generated_refusal = "generated=False"
            return
        st = self.structure()
        self.generated_refusal = refusal(st)
        self._fast = generate_step(st) if self.generated_refusal is None else None

    @property
    def theta(self) -> list[float]:
        """Current estimate θ̂ in the units of eq. (36) (a copy)."""
        if self.rls is None:
            return list(self._theta0)
        return list(map(mul, self.rls.theta, self._from_est))

    @property
    def parameter_names(self) -> list[str]:
        """Names of the entries of θ (eq. 36 order), as the viewer, the summaries and
        ``--json`` show them: ``a1..a_nd``, then ``b0..b_m`` (one shared B_N) or
        ``b1_0..b_n_m`` (per sub-period input j), then the load terms' entries."""
        m1 = self.m + 1
        names = [f"a{k + 1}" for k in range(self.nd)]
        if self.shared_b_n:
            names += [f"b{k}" for k in range(m1)]
        else:
            names += [f"b{j + 1}_{k}" for j in range(self.n) for k in range(m1)]
        if self.load is not None:
            names += list(self.load.terms)
        return names

    @property
    def parameter_units(self) -> list[str]:
        """Units of the entries of θ, aligned with :attr:`parameter_names`, in the law's own
        symbols: ``1`` (the a_k), ``y/u`` (a b-entry: output per input unit, rad/(N·m) for
        the motor), ``y`` (a load entry β·c_k, output units)."""
        n_b = (1 if self.shared_b_n else self.n) * (self.m + 1)
        n_load = 0 if self.load is None else self.load.size
        return ["1"] * self.nd + ["y/u"] * n_b + ["y"] * n_load

    @property
    def estimate_scale(self) -> list[float]:
        """Factors from the estimator's coordinates to eq. (36): θ = rls.theta ⊙ scale, a copy.

        ``rls.theta`` is replaced (never mutated) on every update, so a recorder may keep a
        reference per period and scale after the run (what :func:`hil.offline.sim.simulate` does).
        """
        return list(self._from_est)

    @property
    def controller_theta(self) -> list[float]:
        """The parameters the control law is currently designed from (eq. 36 units), a copy.

        Differs from :attr:`theta` while the zero guard holds a safe design, or with d_c > 0.
        """
        return list(self._ctrl_theta)

    @property
    def compensators(self) -> list[list[float]]:
        """The G_j in use (ascending powers of z^-1), a copy."""
        self._sync_design()
        return [list(g) for g in self._g]

    @property
    def diophantine(self) -> tuple[list[float], list[float]]:
        """(L, D̂) in use (eq. 44), copies."""
        self._sync_design()
        return list(self._L), list(self._D)

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """theta, trace_p, v, u, mr_error (y - y_m), prediction_error, flags.

        Vectors are new arrays; the scalars are Python floats (the law only ever stores
        floats in them).
        """
        rls = self.rls
        if rls is None:
            theta = np.array(self._theta0)
            trace_p = 0.0
            frozen = 0.0
        else:
            theta = np.array(list(map(mul, rls.theta, self._from_est)))
            trace_p = rls.trace_p
            frozen = 1.0 if rls.frozen else 0.0
        return {
            "theta": theta,
            "trace_p": trace_p,
            "v": self.v,
            "u": np.array(self.u),
            "mr_error": self.mr_error,
            "prediction_error": self.prediction_error,
            "frozen": frozen,
            "saturated": 1.0 if self.saturated else 0.0,
            "unstable_zero": 1.0 if self.unstable_zero else 0.0,
        }


def _at_minus_one(p: Sequence[float]) -> float:
    """p(z^-1 = −1) = ((0 + p_0) − p_1) + p_2 − ..., in this order (the generated step's)."""
    acc = 0.0
    for i, c in enumerate(p):
        acc = acc - c if i % 2 else acc + c
    return acc


def _slope_at_minus_one(p: Sequence[float]) -> float:
    """dp/dx at x = z^-1 = −1: Σ_i i p_i (−1)^(i−1), ascending i, in this order."""
    acc = 0.0
    for i in range(1, len(p)):
        term = i * p[i]
        acc = acc - term if i % 2 == 0 else acc + term
    return acc
