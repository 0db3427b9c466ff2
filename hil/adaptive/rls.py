"""Recursive least squares with dead zone and real-loop safeguards (Mizuno eqs. 38-41).

The estimator identifies :math:`\\theta` in the linear regression

.. math::

    y(i) = \\theta^T \\xi(i-1)                                   \\quad (35)

    \\hat y(i) = \\hat\\theta^T(i-1)\\,\\xi(i-1)                  \\quad (38)

    \\varepsilon(i) = y(i) - \\hat y(i)                            \\quad (40)

    \\hat\\theta(i) = \\hat\\theta(i-1)
        + \\frac{P(i-1)\\xi(i-1)}{1 + \\xi^T(i-1)P(i-1)\\xi(i-1)}\\varepsilon(i)   \\quad (39)

    P(i) = \\frac{1}{\\lambda_1}\\Bigl(P(i-1) - \\frac{\\lambda_2 P(i-1)\\xi\\xi^T P(i-1)}
        {\\lambda_1 + \\lambda_2\\,\\xi^T P(i-1)\\xi}\\Bigr)        \\quad (41)

with :math:`0 < \\lambda_1 \\le 1`, :math:`0 \\le \\lambda_2 < 2` and the dead zone
:math:`|\\varepsilon| \\le \\delta \\Rightarrow \\varepsilon \\leftarrow 0`.

Units: ``dead_zone`` is in the units of the regressed output ``y`` (for the DD motor laws:
rad); ``p0`` is in (parameter units)^2. The hot path uses plain Python floats and lists (about
twice as fast as numpy for the 4-6 parameters of our laws).

Safeguards
----------
* **Covariance band**: after each update, if trace P leaves ``[trace_min, trace_max]`` the
  covariance is either rescaled onto the nearest band edge (``band_policy="clamp"``) or reset
  to P(0) (``band_policy="reset"``). Each event is counted in ``band_events``.
* **Non-finite values**: a non-finite measurement, regressor, estimate or covariance never
  reaches the stored state: the update is discarded, the estimator *freezes* (no further
  adaptation until :meth:`Rls.reset`) and ``frozen`` / ``nonfinite_events`` say so. With
  ``on_nonfinite="raise"`` it additionally raises :class:`hil.errors.EstimatorError`, so the
  loop can turn the torque off; with ``"freeze"`` (default) the law keeps running on the last
  good estimate and the loop decides from telemetry (``frozen``).
* **Projection**: optional per-parameter bounds ``theta_min`` / ``theta_max`` (e.g. keep a
  high-frequency gain b_0 >= b_min > 0 so a law never divides by ~0).

Robust options (docs/robust_law.md; each off by default, and off the update above is
unchanged bit for bit; on or off the update runs as generated code)
-------------------------------------------------------------------------------------------
* **Regressor filter** ``filter_pole`` c: y and ξ pass F(z^-1) = ((1 - c)/(1 - c z^-1))^2
  (unit DC gain) before the update; the dead zone then acts on the filtered error.
* **Partial updates** ``update(..., free=...)``: only the listed entries move, P stays (the
  law's excitation gate, :meth:`hil.adaptive.friction.LoadTerms.free_entries`), with the
  gain of their block of P or a fixed fraction of ε (``free_gain``).
* **Random walk** ``random_walk`` Q: P grows by diag(Q) after every update that moves P.
* **Covariance resetting** ``reset_error``: P back to P(0) when the running RMS of ε over
  about ``reset_periods`` full updates exceeds it (``covariance_resets`` counts).

The generated update (:mod:`hil.adaptive.rls_codegen`) mirrors the filter, the random walk
and covariance resetting; a partial update runs the list code. None of them is mirrored by
the compiled batch kernel (hil/batch/jit.py): a batch runs such a law on the scalar law (its
fields are unknown to hil/batch/support.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from itertools import repeat
from operator import add, mul, sub
from typing import get_args

import numpy as np

from hil.adaptive.base import FloatArray, TelemetryValue
from hil.adaptive.options import BandPolicy, EstimatorOptions, NonFinitePolicy
from hil.adaptive.rls_codegen import (
    UNROLL_MAX,
    FilterAdvance,
    GeneratedUpdate,
    generated_filter,
    refusal,
    update_for,
)
from hil.adaptive.structure import RlsStructure
from hil.errors import ConfigError, EstimatorError

__all__ = ["UNROLL_MAX", "BandPolicy", "NonFinitePolicy", "P0Like", "Rls"]


P0Like = float | Sequence[float] | Sequence[Sequence[float]] | FloatArray

def _as_matrix(p0: P0Like, size: int) -> list[list[float]]:
    """Build P(0) from a scalar (times identity), a diagonal or a full symmetric matrix."""
    arr = np.asarray(p0, dtype=float)
    if arr.ndim == 0:
        mat = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape[0] != size:
            raise ConfigError(f"p0: diagonal has {arr.shape[0]} entries, need {size}")
        mat = np.diag(arr)
    elif arr.ndim == 2:
        if arr.shape != (size, size):
            raise ConfigError(f"p0: matrix shape {arr.shape}, need ({size}, {size})")
        if not np.allclose(arr, arr.T):
            raise ConfigError("p0: must be symmetric")
        mat = arr
    else:
        raise ConfigError("p0: scalar, diagonal or matrix expected")
    if not np.all(np.isfinite(mat)):
        raise ConfigError("p0: must be finite")
    if np.any(np.linalg.eigvalsh(mat) <= 0.0):
        raise ConfigError("p0: must be positive definite")
    return [[float(x) for x in row] for row in mat]


class Rls:
    """RLS identifier of eqs. (38)-(41) with dead zone, covariance band, projection and freeze.

    Parameters
    ----------
    theta0 : sequence of float
        Initial estimate :math:`\\hat\\theta(0)`.
    p0 : float, sequence of float or 2-D sequence
        P(0): a scalar (times identity), a diagonal, or a symmetric positive-definite matrix.
    lambda1, lambda2 : float
        Forgetting weights of eq. (41): 0 < lambda1 <= 1, 0 <= lambda2 < 2. ``lambda2 = 0``
        keeps P constant (normalized gradient); ``lambda1 = lambda2 = 1`` is ordinary RLS.
    dead_zone : float
        δ >= 0 in output units: ``|ε| <= δ`` sets ε to 0 (no parameter update).
    dead_zone_freezes_covariance : bool
        If True, P is not updated either while inside the dead zone (avoids covariance
        wind-up with lambda1 < 1). The paper updates P regardless (default False).
    trace_min, trace_max : float
        Covariance band on trace P (0 and +inf disable the respective edge).
    band_policy : {"clamp", "reset"}
        What to do when trace P leaves the band: rescale P onto the band edge, or reset to P(0).
    theta_min, theta_max : sequence of float, optional
        Per-parameter projection bounds (use ``-inf``/``inf`` for unbounded entries).
    on_nonfinite : {"freeze", "raise"}
        Policy on non-finite data (see module docstring).
    unroll : bool
        Use generated straight-line code (:mod:`hil.adaptive.rls_codegen`) for up to
        ``UNROLL_MAX`` parameters (faster, same arithmetic); False forces the generic list
        code. :attr:`generated` says which one runs.

    Attributes
    ----------
    theta : list of float
        Current estimate :math:`\\hat\\theta(i)` (do not mutate).
    epsilon : float
        Last prediction error ε(i) before the dead zone.
    frozen : bool
        True after a non-finite event until :meth:`reset`.
    """

    @classmethod
    def from_options(
        cls,
        theta0: Sequence[float] | FloatArray,
        options: EstimatorOptions,
        *,
        theta_min: Sequence[float] | FloatArray | None = None,
        theta_max: Sequence[float] | FloatArray | None = None,
        dead_zone_freezes_covariance: bool = False,
    ) -> Rls:
        """The estimator with the options of :class:`hil.adaptive.options.EstimatorOptions`
        (every one of them) and what only the law knows (projection, dead-zone freeze)."""
        return cls(
            theta0,
            options.p0,
            lambda1=options.lambda1,
            lambda2=options.lambda2,
            dead_zone=options.dead_zone,
            dead_zone_freezes_covariance=dead_zone_freezes_covariance,
            trace_min=options.trace_min,
            trace_max=options.trace_max,
            band_policy=options.band_policy,
            theta_min=theta_min,
            theta_max=theta_max,
            on_nonfinite=options.on_nonfinite,
            filter_pole=options.filter_pole,
            random_walk=options.random_walk,
            reset_error=options.reset_error,
            reset_periods=options.reset_updates,
        )

    def __init__(
        self,
        theta0: Sequence[float] | FloatArray,
        p0: P0Like,
        *,
        lambda1: float = 1.0,
        lambda2: float = 1.0,
        dead_zone: float = 0.0,
        dead_zone_freezes_covariance: bool = False,
        trace_min: float = 0.0,
        trace_max: float = math.inf,
        band_policy: BandPolicy = "clamp",
        theta_min: Sequence[float] | FloatArray | None = None,
        theta_max: Sequence[float] | FloatArray | None = None,
        on_nonfinite: NonFinitePolicy = "freeze",
        unroll: bool = True,
        filter_pole: float = 0.0,
        random_walk: float | Sequence[float] = 0.0,
        reset_error: float = 0.0,
        reset_periods: int = 1,
    ) -> None:
        size = len(theta0)
        if size < 1:
            raise ConfigError("theta0: at least one parameter needed")
        if not all(math.isfinite(float(t)) for t in theta0):
            raise ConfigError("theta0: must be finite")
        if not 0.0 < lambda1 <= 1.0:
            raise ConfigError(f"lambda1: must be in (0, 1], got {lambda1}")
        if not 0.0 <= lambda2 < 2.0:
            raise ConfigError(f"lambda2: must be in [0, 2), got {lambda2}")
        if not (dead_zone >= 0.0 and math.isfinite(dead_zone)):
            raise ConfigError(f"dead_zone: must be finite and >= 0, got {dead_zone}")
        if not (0.0 <= trace_min < trace_max):
            raise ConfigError(
                f"trace band: need 0 <= trace_min < trace_max, got {trace_min}, {trace_max}"
            )
        if band_policy not in get_args(BandPolicy):
            raise ConfigError(f"band_policy: 'clamp' or 'reset', got {band_policy!r}")
        if on_nonfinite not in get_args(NonFinitePolicy):
            raise ConfigError(f"on_nonfinite: 'freeze' or 'raise', got {on_nonfinite!r}")
        if not 0.0 <= filter_pole < 1.0:
            raise ConfigError(f"filter_pole: must be in [0, 1), got {filter_pole}")
        self.size = size
        self._theta0 = [float(t) for t in theta0]
        self._p0 = _as_matrix(p0, size)
        self.lambda1 = float(lambda1)
        self.lambda2 = float(lambda2)
        self.dead_zone = float(dead_zone)
        self.dead_zone_freezes_covariance = bool(dead_zone_freezes_covariance)
        self.trace_min = float(trace_min)
        self.trace_max = float(trace_max)
        self.band_policy: BandPolicy = band_policy
        self.on_nonfinite: NonFinitePolicy = on_nonfinite
        lo = [-math.inf] * size if theta_min is None else [float(x) for x in theta_min]
        hi = [math.inf] * size if theta_max is None else [float(x) for x in theta_max]
        if len(lo) != size or len(hi) != size:
            raise ConfigError(f"theta_min/theta_max: need {size} entries")
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError("theta_min/theta_max: min > max")
        self._lo = lo
        self._hi = hi
        self._bounded = [k for k in range(size) if math.isfinite(lo[k]) or math.isfinite(hi[k])]
        self._project = bool(self._bounded)
        self._p_moves = self.lambda2 != 0.0 or self.lambda1 != 1.0
        rw = np.broadcast_to(np.asarray(random_walk, dtype=float), (size,))
        if rw.ndim != 1 or not np.all(np.isfinite(rw)) or np.any(rw < 0.0):
            raise ConfigError("random_walk: a finite value >= 0, or one per parameter")
        #: Q of the random-walk model θ(i) = θ(i-1) + w, cov w = diag(Q): added to P per update
        self.random_walk = [float(x) for x in rw]
        self._walk = [k for k in range(size) if self.random_walk[k] > 0.0]
        if self._walk and not self._p_moves:
            raise ConfigError("random_walk: P never moves with lambda1 = 1, lambda2 = 0")
        if not (reset_error >= 0.0 and math.isfinite(reset_error)):
            raise ConfigError(f"reset_error: must be finite and >= 0, got {reset_error}")
        if int(reset_periods) != reset_periods or reset_periods < 1:
            raise ConfigError(f"reset_periods: must be an integer >= 1, got {reset_periods}")
        #: covariance resetting: P back to P(0) when the mean ε² of the full updates (over
        #: about ``reset_periods`` of them) exceeds ``reset_error``² (0: never)
        self.reset_error = float(reset_error)
        self._reset_alpha = 1.0 / int(reset_periods)
        self.reset_periods = int(reset_periods)
        self.filter_pole = float(filter_pole)
        self._filter = self.filter_pole > 0.0
        self._unroll = bool(unroll)
        struct = self.structure()
        #: why :meth:`update` runs the generic list code (None: it runs the generated one)
        self.generated_refusal = refusal(struct)
        self._fused: GeneratedUpdate | None = update_for(struct)
        self._advance: FilterAdvance | None = (
            generated_filter(size, self.filter_pole)
            if self._fused is not None and self._filter
            else None
        )
        trace0 = sum(self._p0[k][k] for k in range(size))
        if not self.trace_min <= trace0 <= self.trace_max:
            raise ConfigError(f"p0: trace {trace0} outside the band [{trace_min}, {trace_max}]")
        self.theta: list[float] = []
        self.p: list[list[float]] = []
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to θ(0), P(0); clear the counters and the frozen flag."""
        self.theta = self._project_theta(list(self._theta0))
        self.p = [list(row) for row in self._p0]
        self.trace_p = sum(self.p[k][k] for k in range(self.size))
        self.epsilon = 0.0
        self.frozen = False
        self.updates = 0
        self.dead_zone_hits = 0
        self.band_events = 0
        self.nonfinite_events = 0
        self.projection_events = 0
        self.covariance_resets = 0
        self._err2 = 0.0  # running mean of ε² over the full updates (covariance resetting)
        self._f1 = [0.0] * (self.size + 1)  # regressor filter states: y, then ξ
        self._f2 = [0.0] * (self.size + 1)

    def set_forgetting(self, lambda1: float, lambda2: float) -> None:
        """Change the forgetting weights of eq. (41) (a live change, between updates)."""
        if not 0.0 < lambda1 <= 1.0:
            raise ConfigError(f"lambda1: must be in (0, 1], got {lambda1}")
        if not 0.0 <= lambda2 < 2.0:
            raise ConfigError(f"lambda2: must be in [0, 2), got {lambda2}")
        self.lambda1 = float(lambda1)
        self.lambda2 = float(lambda2)
        self._p_moves = self.lambda2 != 0.0 or self.lambda1 != 1.0

    def reset_covariance(self) -> None:
        """P back to P(0), the estimate kept (covariance resetting, a live change)."""
        self.p = [list(row) for row in self._p0]
        self.trace_p = sum(self.p[k][k] for k in range(self.size))

    def _project_theta(self, theta: list[float]) -> list[float]:
        lo = self._lo
        hi = self._hi
        for k in range(self.size):
            if theta[k] < lo[k]:
                theta[k] = lo[k]
            elif theta[k] > hi[k]:
                theta[k] = hi[k]
        return theta

    @property
    def generated(self) -> bool:
        """True when :meth:`update` runs the generated straight-line code."""
        return self._fused is not None

    def structure(self) -> RlsStructure:
        """What this estimator fixed at construction, for its fast paths
        (:class:`hil.adaptive.structure.RlsStructure`)."""
        return RlsStructure(
            size=self.size,
            p0=tuple(tuple(row) for row in self._p0),
            theta_min=tuple(self._lo),
            theta_max=tuple(self._hi),
            bounded=tuple(self._bounded),
            filter_pole=self.filter_pole,
            random_walk=tuple(self.random_walk),
            walk=tuple(self._walk),
            reset_error=self.reset_error,
            reset_periods=self.reset_periods,
            dead_zone_freezes_covariance=self.dead_zone_freezes_covariance,
            unroll=self._unroll,
        )

    def predict(self, xi: Sequence[float]) -> float:
        """ŷ = θ̂ᵀ ξ (eq. 38)."""
        th = self.theta
        return sum(th[k] * xi[k] for k in range(self.size))

    # ------------------------------------------------------------------ update
    def filtered(self, y: float, xi: Sequence[float]) -> tuple[float, list[float]]:
        """Advance the regressor filter F(z^-1) = ((1 - c) / (1 - c z^-1))^2 by one period
        and return F y(i), F ξ(i-1) (the inputs unchanged without a filter).

        :meth:`update` calls it; a law calls it itself in a period it skips the update, so
        the filter sees every period. A non-finite input leaves the filter untouched.
        """
        if not self._filter:
            return y, list(xi)
        vals = [y, *xi]
        if not math.isfinite(sum(vals)):
            return y, list(xi)
        c = self.filter_pole
        g = 1.0 - c
        f1 = [c * a + g * v for a, v in zip(self._f1, vals, strict=True)]
        f2 = [c * a + g * b for a, b in zip(self._f2, f1, strict=True)]
        self._f1 = f1
        self._f2 = f2
        return f2[0], f2[1:]

    def __getstate__(self) -> dict[str, object]:
        """Pickle without the generated functions (compiled code, rebuilt on unpickling)."""
        state = dict(self.__dict__)
        state["_fused"] = state["_advance"] = None
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        struct = self.structure()
        self._fused = update_for(struct)
        self._advance = (generated_filter(self.size, self.filter_pole)
                         if self._fused is not None and self._filter else None)

    def advance_filter(self, y: float, xi: Sequence[float]) -> None:
        """:meth:`filtered` without its result: the period a law skips the update (the
        filter sees every period); the generated step where the update is generated."""
        adv = self._advance
        if adv is not None:
            adv(self, y, xi)
        elif self._filter:
            self.filtered(y, xi)

    def update(
        self,
        y: float,
        xi: Sequence[float],
        free: Sequence[int] | None = None,
        free_gain: float = 0.0,
    ) -> float:
        """One step of eqs. (38)-(41) with the measurement y(i) and the regressor ξ(i-1).

        Parameters
        ----------
        y : float
            Output y(i), output units.
        xi : sequence of float
            Regressor ξ(i-1), length ``size``.
        free : sequence of int, optional
            Only these entries of θ may move, with the gain of their block of P, and P stays
            as it is (a poorly exciting period: only the directions it excites learn, and
            nothing winds the covariance up). None: the full update.
        free_gain : float
            With ``free``: 0 uses the block of P; g in (0, 1] instead takes the fraction g
            of ε up in this one step (normalized gradient, Δθ_f = g ε ξ_f / |ξ_f|², a fixed
            time constant T / g whatever P has become).

        Returns
        -------
        float
            The prediction error ε(i) (before the dead zone; NaN if the data were non-finite);
            with a regressor filter, of the filtered signals.

        Raises
        ------
        EstimatorError
            Only with ``on_nonfinite="raise"``, on non-finite data or results.
        """
        fused = self._fused
        if fused is not None and free is None:
            return fused(self, y, xi)
        if self._filter:
            y, xi = self.filtered(y, xi)
        if free is not None:
            return self._update_free(y, xi, free, free_gain)
        size = self.size
        theta = self.theta
        p = self.p
        eps = self._error(y, xi)
        if eps is None:
            return self.epsilon
        pxi = [sum(map(mul, row, xi)) for row in p]
        xpx = sum(map(mul, xi, pxi))
        if not math.isfinite(xpx):
            self._nonfinite("regressor too large: xi^T P xi overflows")
            return eps
        in_dead_zone = abs(eps) <= self.dead_zone
        new_theta = theta
        if in_dead_zone:
            self.dead_zone_hits += 1
        else:
            new_theta = list(map(add, theta, map(mul, pxi, repeat(eps / (1.0 + xpx)))))
            # a sum is non-finite iff an entry is (or the estimate overflows): one cheap test
            if not math.isfinite(sum(new_theta)):
                self._nonfinite("non-finite parameter estimate")
                return eps
        lam1 = self.lambda1
        lam2 = self.lambda2
        update_p = self._p_moves and not (in_dead_zone and self.dead_zone_freezes_covariance)
        if update_p:
            c = lam2 / (lam1 + lam2 * xpx)
            # row r of P - c (Pξ)(Pξ)ᵀ is row_r - (c q_r) q, all inner loops in C
            new_p = [
                list(map(sub, row, map(mul, pxi, repeat(c * qr))))
                for row, qr in zip(p, pxi, strict=True)
            ]
            if lam1 != 1.0:
                inv1 = 1.0 / lam1
                new_p = [list(map(mul, row, repeat(inv1))) for row in new_p]
            for k in self._walk:
                new_p[k][k] += self.random_walk[k]
            trace = 0.0
            for k in range(size):
                trace += new_p[k][k]
            if not math.isfinite(trace):
                self._nonfinite("non-finite covariance")
                return eps
            if trace > self.trace_max or trace < self.trace_min:
                new_p, trace = self._band(new_p, trace)
        else:
            new_p = p
            trace = self.trace_p
        if self._project and new_theta is not theta:
            lo = self._lo
            hi = self._hi
            for k in self._bounded:
                t = new_theta[k]
                if t < lo[k]:
                    new_theta[k] = lo[k]
                    self.projection_events += 1
                elif t > hi[k]:
                    new_theta[k] = hi[k]
                    self.projection_events += 1
        if self.reset_error > 0.0:
            a = self._reset_alpha
            self._err2 += a * (eps * eps - self._err2)
            if self._err2 > self.reset_error * self.reset_error:
                # a change the estimate does not explain: start P again (Åström-Wittenmark)
                self._err2 = 0.0
                self.covariance_resets += 1
                new_p = [list(row) for row in self._p0]
                trace = sum(new_p[k][k] for k in range(size))
        self.theta = new_theta
        self.p = new_p
        self.trace_p = trace
        self.updates += 1
        return eps

    def _error(self, y: float, xi: Sequence[float]) -> float | None:
        """ε = y − θᵀξ, kept in :attr:`epsilon`; None when no update may follow (the
        estimator is frozen, or ε is not finite: then it freezes)."""
        eps = y - sum(map(mul, self.theta, xi))
        self.epsilon = eps
        if self.frozen:
            return None
        if not math.isfinite(eps):
            self._nonfinite("non-finite measurement or regressor")
            return None
        return eps

    def _update_free(
        self, y: float, xi: Sequence[float], free: Sequence[int], free_gain: float
    ) -> float:
        """The update of the entries ``free`` only, P unchanged (see :meth:`update`)."""
        theta = self.theta
        eps = self._error(y, xi)
        if eps is None:
            return self.epsilon
        if abs(eps) <= self.dead_zone or not free:
            self.dead_zone_hits += 1
            return eps
        if free_gain > 0.0:
            q = [xi[r] for r in free]
            xx = sum(map(mul, q, q))
            if xx == 0.0:
                return eps
            gain = free_gain * eps / xx
        else:
            p = self.p
            q = [sum(p[r][c] * xi[c] for c in free) for r in free]
            xpx = sum(map(mul, (xi[r] for r in free), q))
            gain = eps / (1.0 + xpx)
        new_theta = list(theta)
        for r, qr in zip(free, q, strict=True):
            new_theta[r] += qr * gain
        if not math.isfinite(sum(new_theta)):
            self._nonfinite("non-finite parameter estimate")
            return eps
        if self._project:
            new_theta = self._project_theta(new_theta)
        self.theta = new_theta
        self.updates += 1
        return eps

    def _band(self, new_p: list[list[float]], trace: float) -> tuple[list[list[float]], float]:
        """Bring trace P back into [trace_min, trace_max] (clamp by scaling, or reset)."""
        self.band_events += 1
        if self.band_policy == "reset" or trace <= 0.0:
            # a non-positive trace cannot be rescaled: start again from P(0) as well
            p0 = [list(row) for row in self._p0]
            return p0, sum(p0[k][k] for k in range(self.size))
        edge = self.trace_max if trace > self.trace_max else self.trace_min
        scale = edge / trace
        return [[x * scale for x in row] for row in new_p], edge

    def _nonfinite(self, why: str) -> None:
        self.frozen = True
        self.nonfinite_events += 1
        if self.on_nonfinite == "raise":
            raise EstimatorError(f"RLS: {why}; estimator frozen at the last good estimate")

    # ------------------------------------------------------------------ observation
    def theta_array(self) -> FloatArray:
        """θ̂ as a float array (a copy)."""
        return np.array(self.theta, dtype=float)

    def p_array(self) -> FloatArray:
        """P as a float array (a copy)."""
        return np.array(self.p, dtype=float)

    def telemetry(self) -> Mapping[str, TelemetryValue]:
        """``theta``, ``trace_p``, ``prediction_error``, ``frozen`` (0/1) and event counters."""
        return {
            "theta": self.theta_array(),
            "trace_p": float(self.trace_p),
            "prediction_error": float(self.epsilon),
            "frozen": 1.0 if self.frozen else 0.0,
            "dead_zone_hits": float(self.dead_zone_hits),
            "band_events": float(self.band_events),
            "nonfinite_events": float(self.nonfinite_events),
            "covariance_resets": float(self.covariance_resets),
        }
