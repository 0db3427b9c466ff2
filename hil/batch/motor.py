"""K direct-drive motors advanced at once: :class:`firmware_sim.motor.MotorPlant` over a case axis.

Every case runs the very floating-point operations of the scalar plant, in the same order
(``th + c0·ω + c1·τ_m + c5·u + c8·f`` is evaluated left to right, as Python does), on numpy
arrays of shape (K,): elementwise IEEE-754 arithmetic is the same in numpy as in Python floats,
so a batched motor equals its scalar twin bit for bit. The branches of the scalar code
(friction direction, stiction at rest, a zero crossing of ω inside a sub-interval) become
masks; the rare ones (rest, crossing) are handled on the subset of cases they concern.

The sub-interval coefficients (the exact exponential of the linear part) come from a
:class:`MotorPlant` of the same structure (``_coeffs``), so the two cannot drift apart.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from firmware_sim.motor import MotorParams, MotorPlant
from hil.adaptive.base import FloatArray

__all__ = ["BatchMotor"]

_NOISE_BLOCK = 4096  # firmware_sim.motor draws encoder noise in blocks of this size
_PLANTS: dict[tuple[MotorParams, float, int, bool, bool], MotorPlant] = {}


def _uni(values: Sequence[float]) -> Any:
    arr = np.asarray(values, dtype=float)
    return float(arr[0]) if np.all(arr == arr[0]) else arr


def _sel(mask: Any, a: Any, b: Any) -> Any:
    """``a`` where ``mask`` (a Python bool or a per-case array), else ``b``."""
    if mask is True:
        return a
    if mask is False:
        return b
    return np.where(mask, a, b)


def _at(v: Any, idx: Any) -> Any:
    return v[idx] if isinstance(v, np.ndarray) else v


class BatchMotor:
    """K motors of one preset, n and T; per case friction, lag, load steps, torque and noise.

    Parameters
    ----------
    params : sequence of MotorParams
        Per case: the preset, scaled as the case's plant is (``plant.inertia_factor``...).
    period_s, n : float, int
        Control period and sub-period inputs (as :class:`MotorPlant`).
    friction, current_lag : sequences of bool
        Per case, as :class:`MotorPlant`.
    load_steps : sequence of (time_s or None, factor)
        Per case: the load-inertia step (None: none).
    noise_counts_std, seeds : sequences
        Per case encoder-noise standard deviation (counts) and the plant's seed.
    """

    def __init__(
        self,
        params: Sequence[MotorParams],
        *,
        period_s: float,
        n: int,
        friction: Sequence[bool],
        current_lag: Sequence[bool],
        load_steps: Sequence[tuple[float | None, float]],
        noise_counts_std: Sequence[float],
        seeds: Sequence[int],
    ) -> None:
        k = len(load_steps)
        self.k = k
        self.n = n
        self.inertia = np.array([p.inertia_kgm2 for p in params], dtype=float)
        refs = []
        for prm, fr, lg in zip(params, friction, current_lag, strict=True):
            key = (prm, float(period_s), int(n), bool(fr), bool(lg))
            ref = _PLANTS.get(key)
            if ref is None:  # kept per process: its coefficient cache outlives one batch
                ref = MotorPlant(prm, period_s=period_s, n=n, friction=fr, current_lag=lg)
                if len(_PLANTS) > 4096:
                    _PLANTS.clear()
                _PLANTS[key] = ref
            refs.append(ref)
        self._refs = refs
        r0 = refs[0]
        self.sub_s = r0._sub_s
        self.limit = r0._limit
        self.counts_per_rad = r0._counts_per_rad
        fr_arr = np.array([r._friction for r in refs])
        lag_arr = np.array([r._lag for r in refs])
        # per-case structure flags: a Python bool when the whole batch agrees (cheaper)
        self.friction: Any = bool(fr_arr[0]) if np.all(fr_arr == fr_arr[0]) else fr_arr
        self.lag: Any = bool(lag_arr[0]) if np.all(lag_arr == lag_arr[0]) else lag_arr
        self.coulomb: Any = _uni([r._coulomb for r in refs])
        self.stiction: Any = _uni([r._stiction for r in refs])
        c1 = [r._coeffs(1.0) for r in refs]
        self.c = [np.array([c[i] for c in c1]) for i in range(10)]
        self.inv_j = 1.0 / (self.inertia * 1.0)
        #: Set by the caller when every torque it passes is finite and within the limit.
        self.bounded = False
        self.th = np.zeros(k)
        self.om = np.zeros(k)
        self.tm = np.zeros(k)
        self.load = np.zeros(k)
        self.any_load = False
        self.sub_index = 0
        # load steps: sub-interval index at which each applies (the scalar's boundary test)
        self._events: dict[int, list[tuple[int, float]]] = {}
        h = self.sub_s
        for case, (t_s, factor) in enumerate(load_steps):
            if t_s is None:
                continue
            s = max(0, math.floor((t_s - 1e-12) / h) - 1)
            while not s * h >= t_s - 1e-12:
                s += 1
            self._events.setdefault(s, []).append((case, factor))
        # encoder noise, drawn per case as the scalar plant does (blocks of 4096 in order)
        self._noise_std = np.asarray(noise_counts_std, dtype=float)
        self._has_noise = bool(np.any(self._noise_std > 0.0))
        self._rngs = [np.random.default_rng(s) for s in seeds] if self._has_noise else []
        self._noise_block: FloatArray = np.zeros((0, k))
        self._noise_pos = 0
        self.noise = np.zeros(k)  # the reading at the start is exact (MotorPlant.restart_noise)

    # ------------------------------------------------------------------ state management
    def keep(self, idx: Any) -> None:
        """Keep only the cases ``idx`` (indices into the current case axis)."""
        self.c = [a[idx] for a in self.c]
        for name in ("inv_j", "inertia", "th", "om", "tm", "load", "noise", "_noise_std"):
            setattr(self, name, getattr(self, name)[idx])
        for name in ("friction", "lag", "coulomb", "stiction"):
            setattr(self, name, _at(getattr(self, name), idx))
        self._refs = [self._refs[int(i)] for i in idx]
        if self._has_noise:
            self._noise_block = self._noise_block[:, idx]
            self._rngs = [self._rngs[int(i)] for i in idx]
        remap = {int(old): new for new, old in enumerate(idx)}
        self._events = {
            s: [(remap[c], f) for c, f in ev if c in remap] for s, ev in self._events.items()
        }
        self.k = len(idx)

    def _next_noise(self) -> None:
        if self._noise_pos >= self._noise_block.shape[0]:
            cols = []
            for rng, std in zip(self._rngs, self._noise_std, strict=True):
                if std > 0.0:
                    cols.append(np.rint(rng.standard_normal(_NOISE_BLOCK) * std))
                else:
                    cols.append(np.zeros(_NOISE_BLOCK))
            self._noise_block = np.stack(cols, axis=1) if cols else np.zeros((_NOISE_BLOCK, 0))
            self._noise_pos = 0
        self.noise = self._noise_block[self._noise_pos]
        self._noise_pos += 1

    def set_load_torque(self, cases: Any, torque_nm: FloatArray) -> None:
        """External load torque for ``cases`` from the next sub-interval."""
        self.load[cases] = torque_nm
        self.any_load = True

    def encoder_counts(self) -> FloatArray:
        """floor(θ·counts/rad) + the period's noise draw, as floats (exact below 2^53)."""
        counts = np.floor(self.th * self.counts_per_rad)
        if self._has_noise:
            counts = counts + self.noise
        return counts

    # ------------------------------------------------------------------ stepping
    def _apply_steps(self, events: list[tuple[int, float]]) -> None:
        for case, factor in events:
            cf = self._refs[case]._coeffs(factor)
            for a, v in zip(self.c, cf, strict=True):
                a[case] = v
            self.inv_j[case] = 1.0 / (self.inertia[case] * factor)

    def advance(self, torques: Sequence[FloatArray]) -> Any:
        """Apply the n sub-period torques (each (K,)); returns the cases with a NaN torque.

        A case with a NaN torque is where the scalar plant raises: the caller reruns it
        through the scalar simulator (its state here is then meaningless).
        """
        lim = self.limit
        coulomb = self.coulomb
        stiction = self.stiction
        lag = self.lag
        th, om, tm = self.th, self.om, self.tm
        nan_cases = np.zeros(self.k, dtype=bool)
        for u_raw in torques:
            ev = self._events.get(self.sub_index)
            if ev:
                self._apply_steps(ev)
            c0, c1, c2, c3, c4, c5, c6, c7, c8, c9 = self.c
            if self.bounded:
                u = u_raw  # the caller guarantees finite |u| <= the limit: clamping is identity
            else:
                u = np.minimum(np.maximum(u_raw, -lim), lim)
                bad = u != u
                if bad.any():
                    nan_cases |= bad
                    u = np.where(bad, 0.0, u)
            load = self.load
            fr = self.friction
            moving = None
            if fr is False:
                f: Any = load if self.any_load else 0.0
            else:
                # f = load - τ_c (ω > 0), load + τ_c (ω < 0): sign(ω)·(−τ_c) is exactly ∓τ_c
                # and x + (−τ_c) is x − τ_c; ω = 0 is decided below (rest)
                f = np.sign(om) * (-coulomb)
                if self.any_load:
                    f = load + f
                any_rest = np.count_nonzero(om) != om.size
                rest = om == 0.0 if any_rest or fr is not True else None
                if fr is not True:
                    rest &= fr
                    f = np.where(fr, f, load)
                if rest is not None and rest.any():
                    drive = _sel(lag, tm, u) + load
                    up = rest & (drive > stiction)
                    down = rest & ~up & (drive < -stiction)
                    f = np.where(up, load - coulomb, np.where(down, load + coulomb, f))
                    moving = ~(rest & ~up & ~down)
            th1 = th + c0 * om + c1 * tm + c5 * u + c8 * f
            om1 = c2 * om + c3 * tm + c6 * u + c9 * f
            tm1 = u if lag is False else _sel(lag, c4 * tm + c7 * u, u)
            if fr is not False:
                cand = om * om1 <= 0.0  # superset of the sign changes (see below)
                if fr is not True:
                    cand &= fr
                if moving is not None:
                    cand &= moving
                if cand.any():
                    idx = np.flatnonzero(cand)
                    o, o1 = om[idx], om1[idx]
                    cross = ((o1 <= 0.0) & (0.0 < o)) | ((o1 >= 0.0) & (0.0 > o))
                    if cross.any():
                        idx, o, o1 = idx[cross], o[cross], o1[cross]
                        cou, sti = _at(coulomb, idx), _at(stiction, idx)
                        t_cross = self.sub_s * o / (o - o1)
                        drive_end = _sel(_at(lag, idx), tm1[idx], u[idx]) + load[idx]
                        stick = (-sti <= drive_end) & (drive_end <= sti)
                        rest_s = self.sub_s - t_cross
                        sgn = np.where(o > 0.0, 1.0, -1.0)
                        ij = self.inv_j[idx]
                        om_rev = o1 + sgn * 2.0 * cou * rest_s * ij
                        th_rev = th1[idx] + sgn * cou * rest_s * rest_s * ij
                        om_rev = np.where(sgn * om_rev > 0.0, 0.0, om_rev)
                        th_stick = th[idx] + 0.5 * o * t_cross
                        th1[idx] = np.where(stick, th_stick, th_rev)
                        om1[idx] = np.where(stick, 0.0, om_rev)
            if moving is not None:
                # stuck cases: only the current loop moves
                th1 = np.where(moving, th1, th)
                om1 = np.where(moving, om1, om)
            th, om, tm = th1, om1, tm1
            self.sub_index += 1
        self.th, self.om, self.tm = th, om, tm
        if self._has_noise:
            self._next_noise()
        return nan_cases
