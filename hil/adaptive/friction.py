"""Load terms of the extended MRACS regressor: bias, Coulomb and viscous friction.

The n-delay limiting-zero model (Mizuno eq. 19) of a servo has no term for the torques the
load adds: a constant offset (gravity, cable pull, a current-sensor offset) and friction.
Left out, Coulomb friction alone (0.3 N·m on the DMB1045 preset) leaves tens of encoder
counts of error at rest and biases the gain estimate (the estimator explains the friction's
torque with a smaller b̂). Each term is an input-side torque
τ_k(i) = c_k φ_k(i) with a known signal φ_k and an unknown coefficient c_k:

=========  =====================  =========================================================
term       φ_k(i)                 c_k (torque the plant adds)
=========  =====================  =========================================================
bias       1                      τ_b, N·m
coulomb    sgn_ε(ẏ_m(i))          −F_c, N·m (friction opposes the motion)
viscous    ẏ_m(i)                 −b_v, N·m·s/rad
=========  =====================  =========================================================

ẏ_m(i) = (y_m(i + d) − y_m(i + d − 1)) / T is the reference velocity over the interval
[(i + d − 1)T, (i + d)T) on which the torque of period i acts (the law knows y_m(i + d)),
and sgn_ε(v) = clip(v / ε, −1, 1) a sign that is linear through zero (ε =
``friction_velocity``, output units per second).

Why the reference velocity, not the measured one: it is known ahead and exactly (the
measured velocity over the wire is d periods old and quantised to one encoder count per
period, 4.8e-3 rad/s at T = 2 ms), it adds no feedback path through the friction estimate
(no hunting or limit cycles at rest), and when the loop tracks (the point of the law) the
two have the same sign except within ε of a reversal, where sgn_ε is small anyway.

The torques enter the plant where u does, so the regression of eq. (35) gains, for each
term, the entry Σ_j (B_jL/s)(z^-1) φ_k(i − d) (the inputs' own filtering, see
:mod:`hil.adaptive.mracs`) with the coefficient β c_k, β the estimated gain of the b-entries
(normalized coordinates, mean over j weighted by B_jL(1)). The same RLS estimates the
coefficients, and the law adds the cancelling torque −Σ_k ĉ_k φ_k(i) to every u_j(i).

Sliding gate: Coulomb friction describes a sliding contact. When the reference moves but
the shaft still sticks (breakaway: static friction above the Coulomb level) the prediction
error says nothing about B or F_c, and one update there can move b̂ by tens of percent (the
estimator sees torque but no motion). With the coulomb term on, an update is skipped when
the reference moved during the regressor's window (its Coulomb entry is non-zero) while one
of the last two measured displacements |y(i) − y(i−1)|, |y(i−1) − y(i−2)| is below ε·T
(with ε·T below one encoder count: the encoder did not change). With the reference at rest
the estimator keeps learning, so a shaft held off target tells the bias term which torque
holds it there (the integral action a wrong bias estimate would otherwise lack).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from operator import mul
from typing import Literal, get_args

from hil.adaptive.structure import LoadStructure
from hil.errors import ConfigError

__all__ = [
    "LOAD_TERMS",
    "SLOWING",
    "LoadTerm",
    "LoadTerms",
    "LoadTheta0Mode",
    "implied_inertia",
    "smooth_sign",
]

#: The fall of |ẏ_m| in one period, as a fraction of ``friction_velocity``, above which the
#: reference counts as slowing down (:meth:`LoadTerms.coulomb_width`): a minimum-jerk move's
#: end falls by ~0.1 of it per period, a sampled creep's rounding jitter by ~1e-10.
SLOWING = 1e-3
#: A load term, and all of them in their order in θ.
LoadTerm = Literal["bias", "coulomb", "viscous"]
LOAD_TERMS: tuple[str, ...] = get_args(LoadTerm)
#: Initial load torques by name: the preset's nominal friction (no bias), or none at all.
LoadTheta0Mode = Literal["nominal", "zero"]


def smooth_sign(v: float, width: float) -> float:
    """v / width clipped to [−1, 1] (the plain sign for width 0)."""
    if width <= 0.0:
        return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    s = v / width
    return 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)


class LoadTerms:
    """Signals, regressor entries and compensation of the load terms of one law.

    Parameters
    ----------
    terms : sequence of str
        A subset of :data:`LOAD_TERMS` (kept in that order).
    period_s : float
        T, s (for the reference velocity).
    delay_periods : int
        d.
    bl_norm : sequence of sequences
        B_jL / s of the law (the inputs' regressor filter).
    friction_velocity : float
        ε of sgn_ε, output units per second (> 0).
    """

    def __init__(
        self,
        terms: Sequence[str],
        *,
        period_s: float,
        delay_periods: int,
        bl_norm: Sequence[Sequence[float]],
        friction_velocity: float,
        friction_stop_ratio: float = 1.0,
        excitation_acc: float = 0.0,
        excitation_velocity: float = 0.0,
        excitation_hold: int = 10,
    ) -> None:
        unknown = [t for t in terms if t not in LOAD_TERMS]
        if unknown:
            raise ConfigError(f"load_terms: unknown {unknown}, known {list(LOAD_TERMS)}")
        if len(set(terms)) != len(terms):
            raise ConfigError("load_terms: each term at most once")
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ConfigError(f"period_s: must be > 0, got {period_s}")
        if not (friction_velocity > 0 and math.isfinite(friction_velocity)):
            raise ConfigError(f"friction_velocity: must be > 0, got {friction_velocity}")
        self.terms = tuple(t for t in LOAD_TERMS if t in terms)
        self.size = len(self.terms)
        self.period_s = float(period_s)
        self.delay_periods = int(delay_periods)
        self.friction_velocity = float(friction_velocity)
        if not 0.0 < friction_stop_ratio <= 1.0:
            raise ConfigError(f"friction_stop_ratio: must be in (0, 1], got {friction_stop_ratio}")
        #: the smooth sign's width while the reference slows down / friction_velocity
        self.friction_stop_ratio = float(friction_stop_ratio)
        self._bl = [[float(x) for x in b] for b in bl_norm]
        self._weights = [sum(b) for b in self._bl]  # B_jL(1) / s
        self._kappa = sum(self._weights)
        self._len_phi = max(len(b) for b in self._bl)
        self.sliding_gate = "coulomb" in self.terms
        if not (excitation_acc >= 0.0 and math.isfinite(excitation_acc)):
            raise ConfigError(f"excitation_acc: must be finite and >= 0, got {excitation_acc}")
        self.excitation_acc = float(excitation_acc)
        if not (excitation_velocity >= 0.0 and math.isfinite(excitation_velocity)):
            raise ConfigError(
                f"excitation_velocity: must be finite and >= 0, got {excitation_velocity}")
        if int(excitation_hold) != excitation_hold or excitation_hold < 1:
            raise ConfigError(f"excitation_hold: must be an integer >= 1, got {excitation_hold}")
        #: the velocity gate (:meth:`_velocity_gate`): full updates only after
        #: |ẏ_m| >= excitation_velocity over the last excitation_hold periods
        self.excitation_velocity = float(excitation_velocity)
        self.excitation_hold = int(excitation_hold)
        self.reset()

    def reset(self) -> None:
        """Zero signal history."""
        k = self.size
        self._phi = [[0.0] * self._len_phi for _ in range(k)]  # φ_k(i-1), φ_k(i-2), ...
        self._reg = [[0.0] * self.delay_periods for _ in range(k)]  # filtered, (i-1).. (i-d)
        self._pending = [0.0] * k
        self._v_prev = 0.0  # the reference starts at rest (y_m(j) = 0 for j < d)
        self._acc = [0.0] * (self.delay_periods + 1)  # |ÿ_m| of periods i, i-1, .., i-d
        self._slow = 0  # periods left of the velocity gate (excitation_velocity)
        self._v_stop_prev = 0.0  # ẏ_m of the period before (friction_stop_ratio)

    def coulomb_width(self, v_ref: float) -> float:
        """The smooth sign's width for this period's reference velocity (remembered):
        ``friction_velocity``, times ``friction_stop_ratio`` while |ẏ_m| falls. At the end of
        a move the Coulomb compensation then stays on until the reference has stopped: with
        the full width it faded while the shaft still had the last counts to go, and
        friction stopped it short (5 counts after a 0.01 rad move; docs/robust_law.md). A
        creep or a start keeps the full width: "slows down" is a fall by more than
        :data:`SLOWING` × ``friction_velocity`` in one period, far above the rounding jitter
        of a sampled constant velocity (which would toggle the width every period)."""
        prev = self._v_stop_prev
        self._v_stop_prev = v_ref
        width = self.friction_velocity
        if self.friction_stop_ratio != 1.0 and abs(v_ref) < abs(prev) - SLOWING * width:
            return width * self.friction_stop_ratio
        return width

    def structure(self, first_index: int, load_gain: float) -> LoadStructure:
        """These terms' part of the law's :class:`hil.adaptive.structure.MracsStructure`
        (``first_index``: the index in θ of the first load entry)."""
        return LoadStructure(
            terms=self.terms,
            period_s=self.period_s,
            friction_velocity=self.friction_velocity,
            excitation_acc=self.excitation_acc,
            load_gain=float(load_gain),
            bl_norm=tuple(tuple(b) for b in self._bl),
            weights=tuple(self._weights),
            kappa=self._kappa,
            len_phi=self._len_phi,
            sliding_gate=self.sliding_gate,
            first_index=int(first_index),
            excitation_velocity=self.excitation_velocity,
            excitation_hold=self.excitation_hold,
            friction_stop_ratio=self.friction_stop_ratio,
            stop_threshold=SLOWING * self.friction_velocity,  # coulomb_width's own floats
            stop_width=self.friction_velocity * self.friction_stop_ratio,
        )

    def beta(self, b_part: Sequence[float], shared: bool) -> float:
        """β: the b-entries' gain, weighted by B_jL(1) (any common scale of θ cancels)."""
        if shared:
            return float(b_part[0])
        return sum(map(mul, b_part, self._weights)) / self._kappa

    def commit(self) -> None:
        """Enter the features of the period just applied into the regressor histories."""
        for k in range(self.size):
            ph = self._phi[k]
            ph.insert(0, self._pending[k])
            ph.pop()
            filt = 0.0
            for bl in self._bl:
                filt += sum(map(mul, bl, ph))
            reg = self._reg[k]
            reg.insert(0, filt)
            reg.pop()

    def regressor(self) -> list[float]:
        """The entries of ξ(i − 1): Σ_j (B_jL/s) φ_k(i − d)."""
        d = self.delay_periods
        return [reg[d - 1] for reg in self._reg]

    def sliding(self, y: float, y_hist: Sequence[float]) -> bool:
        """False while the shaft sticks (see the module docstring); always True without coulomb."""
        if not self.sliding_gate:
            return True
        step = self.friction_velocity * self.period_s
        if abs(y - y_hist[0]) >= step and abs(y_hist[0] - y_hist[1]) >= step:
            return True
        # stuck: learn only if the reference was at rest over the regressor's window
        return self._reg[self.terms.index("coulomb")][self.delay_periods - 1] == 0.0

    def free_entries(self, n_base: int) -> list[int] | None:
        """The entries of θ this period's update may move (None: all of them).

        While the reference's acceleration has stayed below ``excitation_acc`` over the
        regressor's window (rest, creep, small moves: the inertial torque is lost in friction,
        load torque and noise) the load terms only; else, within ``excitation_hold`` periods
        of |ẏ_m| below ``excitation_velocity`` (an accelerating start or reversal: neither
        the inertia nor the friction model holds), none (the empty list); otherwise, or
        without the gates, all.
        """
        if self.excitation_acc > 0.0 and max(self._acc) < self.excitation_acc:
            return [n_base + k for k in range(self.size)]
        if self._slow > 0:  # the velocity gate (excitation_velocity): no update at all
            return []
        return None

    def _velocity_gate(self, v_ref: float) -> None:
        """Restart, or count down, the velocity gate's window: while |ẏ_m| is below
        ``excitation_velocity`` (a start from rest, a reversal) the friction is stiction and
        a sign change that the smooth Coulomb term does not model, and at a step's start or a
        sine's reversal the acceleration is at its largest: a full update there teaches the
        inertia the friction's error."""
        if abs(v_ref) < self.excitation_velocity:
            self._slow = self.excitation_hold
        elif self._slow > 0:
            self._slow -= 1

    def torque(
        self, theta: Sequence[float], nd: int, n_base: int, shared: bool, ym: Sequence[float]
    ) -> float:
        """The cancelling torque −Σ_k ĉ_k φ_k(i), N·m, from θ (eq. 36 units, load entries
        after the first ``n_base``) and y_m(i + d), y_m(i + d − 1) (``ym[0]``, ``ym[1]``);
        remembers φ(i) for the regressor."""
        v_ref = (ym[0] - ym[1]) / self.period_s
        if self.excitation_velocity > 0.0:
            self._velocity_gate(v_ref)
        if self.excitation_acc > 0.0:  # |ÿ_m| history for the excitation gate
            acc = self._acc
            acc.pop()
            acc.insert(0, abs(v_ref - self._v_prev) / self.period_s)
            self._v_prev = v_ref
        phi = self._pending
        for k, term in enumerate(self.terms):
            if term == "bias":
                phi[k] = 1.0
            elif term == "coulomb":
                phi[k] = smooth_sign(v_ref, self.coulomb_width(v_ref))
            else:
                phi[k] = v_ref
        beta = self.beta(theta[nd:n_base], shared)
        if beta == 0.0 or not math.isfinite(beta):
            return 0.0
        return -sum(map(mul, theta[n_base:], phi)) / beta

    def coefficients(
        self, values: Sequence[float], b_part: Sequence[float], shared: bool
    ) -> list[float]:
        """θ entries β c_k (units of the b-entries) of physical values τ_b, F_c, b_v."""
        if len(values) != self.size:
            raise ConfigError(f"load_theta0: need {self.size} values ({', '.join(self.terms)})")
        beta = self.beta(b_part, shared)
        return [beta * (float(v) if t == "bias" else -float(v)) for t, v in
                zip(self.terms, values, strict=True)]

    def physical(self, theta: Sequence[float], nd: int, n_base: int, shared: bool) -> dict[
        str, float
    ]:
        """τ_b (N·m), F_c (N·m), b_v (N·m·s/rad) as θ (eq. 36 units) says."""
        names = {"bias": "bias_nm", "coulomb": "coulomb_nm", "viscous": "viscous_nm_s_per_rad"}
        beta = self.beta(theta[nd:n_base], shared)
        out: dict[str, float] = {}
        for term, c in zip(self.terms, theta[n_base:], strict=True):
            val = c / beta if beta != 0.0 else math.nan
            out[names[term]] = val if term == "bias" else -val
        return out


def implied_inertia(theta: Sequence[float], nd: int, n_b: int) -> float:
    """J = 1 / mean(b̂_j0) for the rigid-body model 1/(J s²) (m = 0: b_j0 = 1/J, eq. 36)."""
    b = list(theta[nd : nd + n_b])
    mean = sum(b) / len(b) if b else math.nan
    return 1.0 / mean if mean > 0.0 else math.nan
