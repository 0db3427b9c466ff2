"""The identification itself: data, estimates, the least-squares fit
(:mod:`hil.offline.identify`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.signal import lfilter

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import FloatArray
from hil.errors import ConfigError, HilError

__all__ = ["DelayModel", "Estimate", "IdentData", "Identification", "identify"]

#: How the torque reaches the shaft: a first-order current lag, a dead time, or the better.
DelayModel = Literal["auto", "lag", "dead_time", "none"]
_MICRO = 32  # grid steps per sub-interval for K(i)
_Z95 = 1.959963984540054
_MIN_SEGMENT = 10  # shortest segment, periods
_CHI2_95 = 3.841458820694124


@dataclass(frozen=True)
class IdentData:
    """Samples of one run: what identification needs.

    Attributes
    ----------
    period_s, n : float, int
        T and the sub-period inputs per period.
    y : ndarray (N,)
        Measured position at iT, rad.
    u : ndarray (N, n)
        Torque the drive played over [iT, (i+1)T), u_j on the j-th T/n, N·m.
    source : str
        Where the data came from (for the report).
    """

    period_s: float
    n: int
    y: FloatArray
    u: FloatArray
    source: str = ""

    def __post_init__(self) -> None:
        if self.y.ndim != 1 or self.u.shape != (len(self.y), self.n):
            raise ConfigError(
                f"{self.source or 'data'}: need y (N,) and u (N, {self.n}), got "
                f"{self.y.shape} and {self.u.shape}"
            )
        if not (np.all(np.isfinite(self.y)) and np.all(np.isfinite(self.u))):
            raise ConfigError(f"{self.source or 'data'}: non-finite samples")


@dataclass(frozen=True)
class Estimate:
    """One identified parameter: value, standard error, 95 % interval, unit."""

    value: float
    std: float
    unit: str

    @property
    def low(self) -> float:
        """Lower end of the 95 % interval."""
        return self.value - _Z95 * self.std

    @property
    def high(self) -> float:
        """Upper end of the 95 % interval."""
        return self.value + _Z95 * self.std

    def covers(self, true: float) -> bool:
        """Whether ``true`` lies in the 95 % interval."""
        return self.low <= true <= self.high

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"value": self.value, "std": self.std, "ci95": [self.low, self.high],
                "unit": self.unit}


@dataclass
class Identification:
    """The identified plant (:func:`identify`)."""

    inertia_kg_m2: Estimate
    viscous_nm_s_per_rad: Estimate
    coulomb_nm: Estimate
    load_torque_nm: Estimate
    delay_model: str
    current_lag_s: Estimate | None
    dead_time_s: Estimate | None
    residual_rms_rad: float
    noise_counts_estimate: float
    periods_used: int
    periods_total: int
    period_s: float
    n: int
    source: str
    rss_by_model: dict[str, float] = field(default_factory=dict)
    indistinct_models: list[str] = field(default_factory=list)
    """Delay models whose fit is not significantly worse than the chosen one's (their
    estimates widen the intervals)."""

    def summary(self) -> dict[str, Any]:
        """JSON-ready (``hil identify --json``; ``hil tune pid --from`` reads it)."""
        return {
            "source": self.source,
            "period_s": self.period_s,
            "n": self.n,
            "inertia_kg_m2": self.inertia_kg_m2.as_dict(),
            "viscous_nm_s_per_rad": self.viscous_nm_s_per_rad.as_dict(),
            "coulomb_nm": self.coulomb_nm.as_dict(),
            "load_torque_nm": self.load_torque_nm.as_dict(),
            "delay_model": self.delay_model,
            "current_lag_s": None if self.current_lag_s is None else self.current_lag_s.as_dict(),
            "dead_time_s": None if self.dead_time_s is None else self.dead_time_s.as_dict(),
            "residual_rms_rad": self.residual_rms_rad,
            "noise_counts_estimate": self.noise_counts_estimate,
            "periods_used": self.periods_used,
            "periods_total": self.periods_total,
            "rss_by_model": self.rss_by_model,
            "indistinct_models": self.indistinct_models,
        }

    @classmethod
    def from_summary(cls, doc: Any, source: str = "JSON") -> Identification:
        """Read :meth:`summary` back (``hil identify --json`` output); ConfigError if bad."""
        def est(key: str, unit: str) -> Estimate:
            d = doc.get(key)
            try:
                value, std = float(d["value"]), float(d["std"])
            except (TypeError, KeyError, ValueError) as err:
                raise ConfigError(f"{source}: {key}: needs value and std ({err})") from err
            if not (math.isfinite(value) and math.isfinite(std) and std >= 0.0):
                raise ConfigError(f"{source}: {key}: value and std must be finite")
            return Estimate(value, std, unit)

        if not isinstance(doc, dict):
            raise ConfigError(f"{source}: not an identification (hil identify --json)")
        lag = est("current_lag_s", "s") if doc.get("current_lag_s") else None
        dead = est("dead_time_s", "s") if doc.get("dead_time_s") else None
        out = cls(
            inertia_kg_m2=est("inertia_kg_m2", "kg·m²"),
            viscous_nm_s_per_rad=est("viscous_nm_s_per_rad", "N·m·s/rad"),
            coulomb_nm=est("coulomb_nm", "N·m"),
            load_torque_nm=est("load_torque_nm", "N·m"),
            delay_model=str(doc.get("delay_model", "none")),
            current_lag_s=lag,
            dead_time_s=dead,
            residual_rms_rad=float(doc.get("residual_rms_rad", math.nan)),
            noise_counts_estimate=float(doc.get("noise_counts_estimate", math.nan)),
            periods_used=int(doc.get("periods_used", 0)),
            periods_total=int(doc.get("periods_total", 0)),
            period_s=float(doc.get("period_s", math.nan)),
            n=int(doc.get("n", 0)),
            source=str(doc.get("source", source)),
        )
        if not out.inertia_kg_m2.value > 0.0:
            raise ConfigError(f"{source}: inertia_kg_m2 must be > 0")
        if out.lag_s < 0.0 or out.delay_s < 0.0:
            raise ConfigError(f"{source}: the lag and the dead time must be >= 0")
        return out

    @property
    def lag_s(self) -> float:
        """The identified current lag, s (0 when the model is a dead time or none)."""
        return self.current_lag_s.value if self.current_lag_s is not None else 0.0

    @property
    def delay_s(self) -> float:
        """The identified dead time, s (0 when the model is a lag or none)."""
        return self.dead_time_s.value if self.dead_time_s is not None else 0.0


# ------------------------------------------------------------------------ the regression
def _micro_torque(u: FloatArray, sub_s: float, lag_s: float, delay_s: float) -> FloatArray:
    """Mean motor torque over each grid step (``_MICRO`` per sub-interval), exactly for held
    inputs through the lag ``lag_s`` and then the dead time ``delay_s``."""
    h = sub_s / _MICRO
    x = np.repeat(u.reshape(-1), _MICRO)
    if lag_s > 0.0:
        a = math.exp(-h / lag_s)
        # τ at the grid points: τ[k+1] = a τ[k] + (1 − a) x[k], τ[0] = 0 (at rest)
        tau = lfilter([0.0, 1.0 - a], [1.0, -a], x)
        mean = x + (tau - x) * (lag_s / h) * (1.0 - a)  # exact mean of the exponential
    else:
        mean = x
    if delay_s > 0.0:
        q, r = divmod(delay_s / h, 1.0)
        pad = np.concatenate([np.zeros(int(q) + 1), mean])
        # mean of x(t − L) over step k: (1 − r) x[k − q] + r x[k − q − 1]
        mean = (1.0 - r) * pad[1 : 1 + len(mean)] + r * pad[: len(mean)]
    return np.asarray(mean, dtype=float)


def _kk_column(data: IdentData, lag_s: float, delay_s: float) -> FloatArray:
    """KK(i) = t_i A(t_i) − B(t_i), A = ∫_0^t τ_m, B = ∫_0^t s τ_m ds: the double integral
    ∫_{t_0}^{t_i} (t_i − s) τ_m ds up to a part affine in t_i on each segment (the
    segment's initial position and velocity absorb it)."""
    t = data.period_s
    per = data.n * _MICRO
    h = t / per
    mean = _micro_torque(data.u, t / data.n, lag_s, delay_s)
    mids = (np.arange(len(mean)) + 0.5) * h
    a = np.concatenate([[0.0], np.cumsum(mean * h)])[::per]
    b = np.concatenate([[0.0], np.cumsum(mids * mean * h)])[::per]
    ti = np.arange(len(a)) * t
    return np.asarray((ti * a - b)[: len(data.y)], dtype=float)


@dataclass
class _Segments:
    """Runs of one velocity sign, away from rest: (start, stop) sample indices, and each
    sample's sign."""

    bounds: list[tuple[int, int]]
    sign: FloatArray
    rows: FloatArray  # the sample indices used, in segment order


def _segments(data: IdentData, min_velocity: float, max_len: int, min_len: int) -> _Segments:
    y, t = data.y, data.period_s
    v = np.zeros_like(y)
    v[1:-1] = (y[2:] - y[:-2]) / (2.0 * t)
    sgn = np.sign(v)
    ok = np.abs(v) > min_velocity
    ok[0] = ok[-1] = False
    bounds: list[tuple[int, int]] = []
    i, n = 0, len(y)
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and ok[j + 1] and sgn[j + 1] == sgn[i]:
            j += 1
        # keep one sample of margin to where the sign changes or the shaft slows down
        a, b = i + 1, j  # [a, b)
        while b - a >= min_len:
            stop = min(a + max_len, b)
            if b - stop < min_len:
                stop = b
            bounds.append((a, stop))
            a = stop
        i = j + 1
    rows = np.concatenate([np.arange(a, b) for a, b in bounds]) if bounds else np.zeros(0, int)
    return _Segments(bounds, sgn, rows.astype(float))


def _project(seg: _Segments, cols: FloatArray, t: float) -> FloatArray:
    """Each column minus its least-squares fit by a + b·t on every segment (the initial
    position and velocity of the segment, eliminated)."""
    out = np.empty((len(seg.rows), cols.shape[1]))
    k = 0
    for a, b in seg.bounds:
        m = b - a
        tl = np.arange(m) * t
        q, _ = np.linalg.qr(np.column_stack([np.ones(m), tl]))
        block = cols[a:b]
        out[k : k + m] = block - q @ (q.T @ block)
        k += m
    return out


@dataclass
class _Fit:
    beta: FloatArray
    resid: FloatArray
    rss: float
    x: FloatArray


class _Problem:
    """The projected regression y = β_0 KK − β_1 VV − β_2 SS + β_3 QQ (+ segment nuisances)."""

    def __init__(self, data: IdentData, seg: _Segments) -> None:
        self.data = data
        self.seg = seg
        t = data.period_s
        y = data.y
        # ∫_0^{t_i} θ ds by the trapezoid on the samples (the viscous term)
        vv = np.concatenate([[0.0], np.cumsum((y[1:] + y[:-1]) * 0.5 * t)])
        # per segment: sgn · (t − t_0)²/2 and (t − t_0)²/2 (Coulomb and load torque)
        ss = np.zeros_like(y)
        qq = np.zeros_like(y)
        for a, b in seg.bounds:
            tl = np.arange(b - a) * t
            qq[a:b] = 0.5 * tl * tl
            ss[a:b] = seg.sign[a] * qq[a:b]
        self.lhs = _project(seg, y[:, None], t)[:, 0]
        self.fixed = _project(seg, np.column_stack([-vv, -ss, qq]), t)
        self.dof_nuisance = 2 * len(seg.bounds)

    def kk(self, lag_s: float, delay_s: float) -> FloatArray:
        col = _kk_column(self.data, lag_s, delay_s)
        return _project(self.seg, col[:, None], self.data.period_s)[:, 0]

    def fit(self, lag_s: float, delay_s: float) -> _Fit:
        x = np.column_stack([self.kk(lag_s, delay_s), self.fixed])
        scale = np.max(np.abs(x), axis=0)
        scale[scale == 0.0] = 1.0
        beta_s, *_ = np.linalg.lstsq(x / scale, self.lhs, rcond=None)
        beta = beta_s / scale
        resid = self.lhs - x @ beta
        return _Fit(beta=beta, resid=resid, rss=float(resid @ resid), x=x)


def _covariance(jac: FloatArray, resid: FloatArray, dof: int, seg: _Segments) -> FloatArray:
    """The larger (per parameter) of the least-squares covariance σ̂² (JᵀJ)⁻¹ (σ̂² = RSS /
    dof: white measurement noise) and the cluster-robust sandwich with one cluster per
    segment (any correlation of the residuals within a segment: quantisation, the lag
    model's own error), with the small-sample factor G/(G − 1)."""
    scale = np.max(np.abs(jac), axis=0)
    scale[scale == 0.0] = 1.0
    js = jac / scale
    bread = np.linalg.pinv(js.T @ js)
    ols = bread * (float(resid @ resid) / max(dof, 1))
    meat = np.zeros_like(bread)
    k = 0
    for a, b in seg.bounds:
        m = b - a
        score = js[k : k + m].T @ resid[k : k + m]
        meat += np.outer(score, score)
        k += m
    groups = len(seg.bounds)
    robust = bread @ meat @ bread * (groups / max(groups - 1, 1))
    ratio = np.sqrt(np.maximum(np.diag(robust), np.diag(ols)) / np.maximum(np.diag(ols), 1e-300))
    cov = ols * np.outer(ratio, ratio)  # the OLS correlations, the larger variances
    return np.asarray(cov / np.outer(scale, scale), dtype=float)


def identify(
    data: IdentData,
    *,
    delay_model: DelayModel = "auto",
    min_velocity: float = 0.05,
    max_delay_s: float | None = None,
    segment_periods: int = 50,
) -> Identification:
    """Identify the rigid body, friction, load torque and lag/dead time from ``data``.

    Parameters
    ----------
    data : IdentData
        The run's samples.
    delay_model : {"auto", "lag", "dead_time", "none"}
        How the torque reaches the shaft (module docstring).
    min_velocity : float
        Samples whose measured velocity is within this of zero are left out, rad/s.
    max_delay_s : float, optional
        Upper bound of the lag / dead time search, s (default: one period T).
    segment_periods : int
        Longest segment (periods); each has its own initial position and velocity.

    Raises
    ------
    HilError
        Too few usable periods (the run did not move enough, or not in both directions).
    """
    if not (math.isfinite(min_velocity) and min_velocity >= 0.0):
        raise ConfigError(f"min_velocity: must be >= 0 (got {min_velocity!r})")
    if segment_periods < _MIN_SEGMENT:
        raise ConfigError(f"segment_periods: must be >= {_MIN_SEGMENT} (got {segment_periods})")
    t = data.period_s
    hi = t if max_delay_s is None else float(max_delay_s)
    seg = _segments(data, min_velocity, segment_periods, _MIN_SEGMENT)
    used = len(seg.rows)
    fwd = sum(b - a for a, b in seg.bounds if seg.sign[a] > 0)
    if used < 100 or fwd < 20 or used - fwd < 20:
        raise HilError(
            f"{data.source or 'data'}: {used} usable periods ({fwd} moving forward): the run "
            "must move in both directions, away from rest (use an excitation: --excite)"
        )
    prob = _Problem(data, seg)

    def fit(model: str, x: float) -> _Fit:
        return prob.fit(x, 0.0) if model == "lag" else prob.fit(0.0, x)

    models = ["lag", "dead_time"] if delay_model == "auto" else [delay_model]
    best: dict[str, tuple[float, _Fit]] = {}
    if delay_model in ("auto", "none"):
        best["none"] = (0.0, prob.fit(0.0, 0.0))
    for m in models:
        if m == "none":
            continue
        # a coarse scan first (the residual need not be unimodal), then a bounded refinement
        grid = np.linspace(0.0, hi, 17)
        vals = [fit(m, float(g)).rss for g in grid]
        j = int(np.argmin(vals))
        lo_b, hi_b = float(grid[max(j - 1, 0)]), float(grid[min(j + 1, len(grid) - 1)])
        res = minimize_scalar(lambda x, m=m: fit(m, float(x)).rss, bounds=(lo_b, hi_b),
                              method="bounded", options={"xatol": 1e-9})
        x = float(res.x) if float(res.fun) <= vals[j] else float(grid[j])
        best[m] = (x, fit(m, x))
    chosen = min(best, key=lambda m: best[m][1].rss)
    tau, f = best[chosen]

    # Jacobian of the prediction in (β, τ): the regressors, and β_0 ∂KK/∂τ for τ
    jac = f.x
    if chosen in ("lag", "dead_time"):
        step = max(1e-7, 1e-3 * max(tau, t / 100.0))
        lo_t, hi_t = max(tau - step, 0.0), tau + step
        if chosen == "lag":
            dk = (prob.kk(hi_t, 0.0) - prob.kk(lo_t, 0.0)) / (hi_t - lo_t)
        else:
            dk = (prob.kk(0.0, hi_t) - prob.kk(0.0, lo_t)) / (hi_t - lo_t)
        jac = np.column_stack([f.x, f.beta[0] * dk])
    dof = used - prob.dof_nuisance - jac.shape[1]
    cov = _covariance(jac, f.resid, dof, seg)
    b0, b1, b2, b3 = (float(v) for v in f.beta)
    if not b0 > 0.0:
        raise HilError(f"{data.source or 'data'}: the fit gives no positive inertia (1/J = "
                       f"{b0:.3g}): the torques do not explain the motion")
    # delta method: (J, b, F_c, τ_L) = (1/β0, β1/β0, β2/β0, β3/β0)
    g = np.zeros((4, jac.shape[1]))
    g[0, 0] = -1.0 / b0**2
    for row, bk in ((1, b1), (2, b2), (3, b3)):
        g[row, 0] = -bk / b0**2
        g[row, row] = 1.0 / b0
    pc = g @ cov @ g.T
    se = np.sqrt(np.clip(np.diag(pc), 0.0, None))
    # Models the data cannot tell apart (likelihood ratio below the 95 % point of χ²(1)):
    # each parameter's interval also covers the other model's estimate.
    rivals = [m for m in best if m != chosen
              and used * math.log(best[m][1].rss / f.rss) < _CHI2_95]
    for m in rivals:
        rb = best[m][1].beta
        other = np.array([1.0 / rb[0], rb[1] / rb[0], rb[2] / rb[0], rb[3] / rb[0]])
        mine = np.array([1.0 / b0, b1 / b0, b2 / b0, b3 / b0])
        se = np.sqrt(se**2 + (other - mine) ** 2)
    tau_est = None
    if chosen in ("lag", "dead_time"):
        tau_est = Estimate(tau, float(math.sqrt(max(cov[-1, -1], 0.0))), "s")
    sigma = math.sqrt(f.rss / max(dof, 1))
    return Identification(
        inertia_kg_m2=Estimate(1.0 / b0, float(se[0]), "kg·m²"),
        viscous_nm_s_per_rad=Estimate(b1 / b0, float(se[1]), "N·m·s/rad"),
        coulomb_nm=Estimate(b2 / b0, float(se[2]), "N·m"),
        load_torque_nm=Estimate(b3 / b0, float(se[3]), "N·m"),
        delay_model=chosen,
        current_lag_s=tau_est if chosen == "lag" else None,
        dead_time_s=tau_est if chosen == "dead_time" else None,
        residual_rms_rad=sigma,
        noise_counts_estimate=sigma / RAD_PER_COUNT,
        periods_used=used,
        periods_total=len(data.y),
        period_s=t,
        n=data.n,
        source=data.source,
        rss_by_model={m: v[1].rss for m, v in best.items()},
        indistinct_models=rivals,
    )
