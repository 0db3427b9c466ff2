"""Which configurations the batched kernel runs, and their per-case settings (hil.batch.simulate).

:func:`batch_support` answers, per configuration, with the group it belongs to (cases of one
structure share a kernel) or the reason it runs on the scalar simulator. Two rules keep new
features from ever giving wrong results: a configuration field the kernel does not know must
sit at its default (:func:`unknown_fields`, checked per class once and then per case by
attribute), and the MRACS is read only through its public structure
(:class:`hil.adaptive.structure.MracsStructure`), whose every feature the kernel does not
reproduce means "scalar". The scalar laws built here are cached and only read, never stepped.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from hil.batch import jit as batch_jit
from hil.batch.laws import MracsCase
from hil.build.config import parse_config
from hil.build.law import build_law
from hil.config.run import RunConfig

__all__ = ["batch_support", "flat_config", "lti_plant", "unknown_fields"]


_KNOWN = {
    "plant": {"preset", "num", "den", "dead_time_s", "friction", "current_lag",
              "inertia_factor", "friction_factor"},
    "control": None,  # every field reaches the kernel through the scalar law built from it
    "estimator": None,
    "reference": None,  # through build_reference
    "disturbance": {
        "load_inertia_factor", "load_step_at_s", "output_noise_std", "torque_nm", "torque_at_s",
    },
    "sim": {
        "duration_s", "metric_start_s", "metric_end_s", "wire", "quantize_encoder", "max_abs_y",
        "max_abs_u", "seed",
    },
    "bus": None,
    "drive": None,
    "timing": None,
    "telemetry": None,
}
_CONTROL_KNOWN = {
    "period_s", "n", "delay_periods", "law", "torque_limit_nm",
    "mracs.on_unstable_zero", "mracs.a_star", "mracs.b_star", "mracs.omega",
    "mracs.input_difference", "mracs.relative_degree", "mracs.model_order",
    "mracs.shared_b_n", "mracs.load_terms", "mracs.friction_velocity",
    "pid.bandwidth_hz", "pid.zeta", "pid.ki_ratio", "pid.inertia_kg_m2",
    "pid.velocity_feedforward", "pid.anti_windup", "pid.kp", "pid.kd", "pid.ki",
    "pid.reference_timing", "pid.derivative_filter_s", "pid.inertia_ff_kg_m2", "pid.viscous_ff",
    "pid.coulomb_ff_nm", "pid.friction_velocity",
}
_ESTIMATOR_KNOWN = {
    "adaptive", "p0", "lambda1", "lambda2", "dead_zone", "trace_min", "trace_max",
    "band_policy", "on_nonfinite", "theta0", "theta0_scale", "load_theta0",
}


def _plain(cfg: RunConfig) -> dict[str, Any]:
    to_dict = getattr(cfg, "to_dict", None)
    data = to_dict() if to_dict is not None else cfg.model_dump()  # type: ignore[attr-defined]
    return dict(data)


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(data, dict):
        for k, v in data.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = data
    return out


def _fast_flat(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    fields = getattr(type(obj), "__dataclass_fields__", None)
    if fields is None:
        out[prefix[:-1]] = list(obj) if isinstance(obj, tuple) else obj
        return
    for name in fields:
        v = getattr(obj, name)
        if v is not None:
            _fast_flat(v, f"{prefix}{name}.", out)


def flat_config(cfg: RunConfig) -> dict[str, Any]:
    """Dotted name -> value of every set field (None left out, tuples as lists)."""
    if hasattr(type(cfg), "__dataclass_fields__"):
        out: dict[str, Any] = {}
        for name in type(cfg).__dataclass_fields__:
            if name not in ("source", "base_dir"):
                v = getattr(cfg, name)
                if v is not None:
                    _fast_flat(v, f"{name}.", out)
        return out
    flat = _flatten(_plain(cfg))
    flat.pop("source", None)
    return flat


_DEFAULTS: dict[str, dict[str, Any]] = {}


def _defaults(law: str) -> dict[str, Any]:
    d = _DEFAULTS.get(law)
    if d is None:
        d = {}
        for n in (2, 1):  # the MRACS on the motor needs n >= 2; AMF and naive MRAC n = 1
            base = {"plant": {"preset": "DMB1045"},
                    "control": {"period_s": 0.002, "law": law, "n": n}}
            try:
                d = flat_config(parse_config(base))
                break
            except Exception:
                continue
        _DEFAULTS[law] = d  # empty: every field the kernel does not know counts as set
    return d


def _known_names() -> set[str]:
    out = {f"control.{k}" for k in _CONTROL_KNOWN} | {f"estimator.{k}" for k in _ESTIMATOR_KNOWN}
    for section, names in _KNOWN.items():
        if names is not None:
            out |= {f"{section}.{k}" for k in names}
    return out


_KNOWN_FULL = _known_names()
_CHECKED = ("plant", "control", "estimator", "disturbance", "sim")  # the others: not simulated
_CLASS_FIELDS: dict[tuple[str, type], tuple[list[str], list[str]]] = {}


def _plain_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _odd(obj: Any, prefix: str, defaults: dict[str, Any], out: list[str]) -> None:
    cls = type(obj)
    entry = _CLASS_FIELDS.get((prefix, cls))
    if entry is None:  # per class, once: which fields the kernel does not know
        names = list(cls.__dataclass_fields__)
        nested = [n for n in names if any(k.startswith(f"{prefix}{n}.") for k in _KNOWN_FULL)]
        unknown = [n for n in names if n not in nested and f"{prefix}{n}" not in _KNOWN_FULL]
        entry = (unknown, nested)
        _CLASS_FIELDS[(prefix, cls)] = entry
    unknown, nested = entry
    for n in unknown:
        v = getattr(obj, n)
        name = f"{prefix}{n}"
        if hasattr(type(v), "__dataclass_fields__"):
            leaves: dict[str, Any] = {}
            _fast_flat(v, f"{name}.", leaves)
            out.extend(k for k, x in leaves.items() if defaults.get(k, _MISSING) != x)
        elif v is None:
            if name in _prefixes(defaults):
                out.append(name)
        elif defaults.get(name, _MISSING) != _plain_value(v):
            out.append(name)
    for n in nested:
        v = getattr(obj, n)
        if v is not None and hasattr(type(v), "__dataclass_fields__"):
            _odd(v, f"{prefix}{n}.", defaults, out)


_MISSING = object()
_PREFIXES: dict[int, set[str]] = {}


def _prefixes(defaults: dict[str, Any]) -> set[str]:
    """Every dotted name and dotted prefix that the defaults set (cached per defaults dict)."""
    got = _PREFIXES.get(id(defaults))
    if got is None:
        got = set()
        for k in defaults:
            parts = k.split(".")
            got |= {".".join(parts[: i + 1]) for i in range(len(parts))}
        _PREFIXES[id(defaults)] = got
    return got


def unknown_fields(cfg: RunConfig, flat: dict[str, Any] | None = None) -> list[str]:
    """Fields the kernel does not know that are set away from their defaults.

    With ``flat`` (:func:`flat_config` of ``cfg``, or a variant of it) the check runs on that
    mapping; otherwise on ``cfg`` itself, field by field (what a sweep does per case).
    """
    defaults = _defaults(cfg.control.law)
    odd: list[str] = []
    if flat is None:
        for section in _CHECKED:
            _odd(getattr(cfg, section), f"{section}.", defaults, odd)
        return odd
    for name, value in flat.items():
        if name.split(".", 1)[0] not in _CHECKED or name in _KNOWN_FULL:
            continue
        if defaults.get(name, _MISSING) != value:
            odd.append(name)
    return odd


_LAW_CACHE: OrderedDict[str, Any] = OrderedDict()
#: Estimator fields that vary per case inside one MRACS group (everything else is structure).
_CASE_EST = ("theta0", "theta0_scale", "p0", "lambda1", "lambda2", "dead_zone", "trace_min",
             "trace_max")


def _cached(key: str, build: Callable[[], Any]) -> Any:
    law = _LAW_CACHE.get(key)
    if law is None:
        law = build()
        _LAW_CACHE[key] = law
        if len(_LAW_CACHE) > 256:
            _LAW_CACHE.popitem(last=False)
    return law


def _law_key(cfg: RunConfig, skip: tuple[str, ...] = ()) -> str:
    """What build_law depends on (plant, control, estimator, the drive's limit, wire), without
    the estimator fields ``skip``."""
    est = cfg.estimator
    est_key = tuple((f, getattr(est, f)) for f in type(est).__dataclass_fields__ if f not in skip)
    return repr((cfg.plant, cfg.control, est_key, cfg.drive.torque_limit_nm, cfg.sim.wire))


def _replace(obj: Any, **kw: Any) -> Any:
    if hasattr(type(obj), "__dataclass_fields__"):
        return dataclasses.replace(obj, **kw)
    return obj.model_copy(update=kw)


def _mracs_case(cfg: RunConfig, proto: Any) -> MracsCase:
    """Per-case θ(0), P(0) and RLS options, as hil.build.law and NDelayMracs/Rls derive them.

    ``proto`` is the law of the case's structure built with ``theta0 = "ls_fit"`` (or
    ``"dc_matched"``): its θ(0) is the fitted θ that :func:`hil.build.law.initial_theta` starts
    from. Raises ValueError where the scalar build would raise (the scalar run records it).
    """
    from hil.build.law import initial_theta

    est = cfg.estimator
    st = proto.structure()
    th = [float(x) for x in initial_theta(cfg, [float(x) for x in st.theta0], st.nd)]
    if not all(math.isfinite(x) for x in th):
        raise ValueError("theta0: must be finite")
    size = len(th)
    if isinstance(est.p0, tuple | list):
        if len(est.p0) != size:
            raise ValueError("p0: wrong length")
        diag = [float(x) for x in est.p0]
        mat = [[diag[r] if r == c else 0.0 for c in range(size)] for r in range(size)]
    else:
        p0 = float(est.p0)
        mat = [[p0 * 1.0 if r == c else p0 * 0.0 for c in range(size)] for r in range(size)]
    trace0 = sum(mat[k][k] for k in range(size))
    tmin, tmax = float(est.trace_min), float(est.trace_max)
    if not tmin <= trace0 <= tmax:
        raise ValueError("p0: trace outside the band")
    return MracsCase(th, mat, trace0, float(est.lambda1), float(est.lambda2),
                     float(est.dead_zone), tmin, tmax)


def _mracs_case_from_law(law: Any) -> MracsCase:
    """The per-case settings of the scalar law ``law`` itself (its θ(0) and estimator)."""
    st = law.structure()
    th = [float(x) for x in st.theta0]
    if st.rls is None:
        size = len(th)
        return MracsCase(th, [[0.0] * size for _ in range(size)], 0.0, 1.0, 1.0, 0.0, 0.0,
                         math.inf)
    p0 = st.rls.p0
    rls = law.rls
    return MracsCase(th, [list(r) for r in p0], sum(p0[k][k] for k in range(st.rls.size)),
                     rls.lambda1, rls.lambda2, rls.dead_zone, rls.trace_min, rls.trace_max)


_LTI_CACHE: OrderedDict[str, tuple[Any, int, int, float]] = OrderedDict()


def lti_plant(cfg: RunConfig) -> tuple[Any, int, int, float]:
    """(period map, state order, dead-time sub-intervals, encoder counts per unit) of the
    coefficient plant :func:`hil.build.plant.build_plant` builds for ``cfg`` (cached)."""
    from firmware_sim.firmware import OutputEncoder
    from hil.build.plant import build_plant

    key = repr((cfg.plant, cfg.control.period_s, cfg.control.n))
    got = _LTI_CACHE.get(key)
    if got is None:
        lp = build_plant(cfg).plant  # type: ignore[attr-defined]
        if lp.input_hook is not None:
            raise ValueError("a plant with an input hook")
        got = (lp._big.copy(), lp.order, lp._dead_sub, OutputEncoder(lp).counts_per_unit)
        _LTI_CACHE[key] = got
        if len(_LTI_CACHE) > 256:
            _LTI_CACHE.popitem(last=False)
    return got


#: The design signature of a (cached, never stepped) scalar law: what makes a group.
_DESIGN: weakref.WeakKeyDictionary[Any, tuple[Any, ...]] = weakref.WeakKeyDictionary()


def batch_support(cfg: RunConfig) -> tuple[tuple[Any, ...] | None, str, Any]:
    """(group key, "", (law, per-case settings)) if the kernel runs ``cfg``, else
    (None, reason, None)."""
    from hil.adaptive.baselines import PidPositionLaw
    from hil.adaptive.mracs import NDelayMracs

    if not batch_jit.available():
        return None, "the compiled batch kernel is off (HIL_BATCH_JIT=0, or no numba)", None
    lti: tuple[Any, ...] = ()
    if cfg.plant.preset is None:
        if cfg.control.law != "mracs":
            return None, f"coefficient (LTI) plant under law {cfg.control.law}", None
        _, order, dead_sub, cpu = lti_plant(cfg)
        lti = ("lti", order, dead_sub, cpu)
    odd = unknown_fields(cfg)
    if odd:
        return None, "fields the batched kernel does not know: " + ", ".join(odd), None
    case: Any = None
    law: Any = None
    mr = cfg.control.mracs
    if cfg.control.law == "mracs" and not (mr is not None and mr.load_terms):
        fit = "dc_matched" if cfg.estimator.theta0 == "dc_matched" else "ls_fit"
        key = fit + _law_key(cfg, _CASE_EST)
        try:
            law = _cached("proto " + key, lambda: build_law(
                _replace(cfg, estimator=_replace(cfg.estimator, theta0=fit))))
        except Exception:
            law = None
        if law is not None and type(law) is NDelayMracs:
            case = _mracs_case(cfg, law)
    if law is None:  # (with load terms θ(0) is the case's own law's: β c_k rounds per case)
        law = _cached(_law_key(cfg), lambda: build_law(cfg))
    base: tuple[Any, ...] = (
        cfg.control.period_s, cfg.control.n, law.delay_periods, cfg.sim.wire,
        cfg.sim.wire or getattr(cfg.sim, "quantize_encoder", False), cfg.plant.preset,
        cfg.disturbance.output_noise_std > 0.0,  # noisy cases draw their noise up front
        *lti,
    )
    if type(law) is PidPositionLaw:
        return (*base, "pid", law.velocity_feedforward, law.anti_windup,
                law.torque_limit_nm is None, law.reference_timing), "", (law, law)
    if type(law) is not NDelayMracs:
        return None, f"law {cfg.control.law}", None
    st = law.structure()  # hil.adaptive.structure.MracsStructure: all the kernel reads
    if case is None:
        case = _mracs_case_from_law(law)
    load = st.load
    if st.m > 2 or st.computational_delay_periods != 0:
        return None, "MRACS structure (m > 2 or d_c)", None
    if st.feedback is not None:
        return None, "MRACS observer or fixed parts", None
    if load is not None and (
        load.excitation_acc != 0.0 or st.bumpless or (load.sliding_gate and st.len_y < 2)
    ):
        return None, "load terms with the excitation gate or integral action", None
    od = st.omega_design
    if od.active and not od.real:
        return None, "Ω with complex zeros", None
    rls = st.rls
    est = st.estimator
    if rls is not None and (
        law.rls is None or not law.rls.generated or rls.bounded
        or rls.dead_zone_freezes_covariance
        or rls.filtered or rls.walk or rls.reset_error != 0.0 or est.on_nonfinite != "freeze"
    ):
        return None, "RLS options (projection, filter, random walk, resetting, raise)", None
    design = _DESIGN.get(law)
    if design is None:
        design = (
            st.nd, st.len_u, st.len_w, st.len_y, st.len_ym, st.len_v, st.len_d, st.len_g,
            repr((st.b_l_norm, st.from_est, st.to_est, st.a_star, st.b_star, st.g0, st.lb)),
            law.input_limit, law.on_unstable_zero, est.band_policy if rls is not None else "",
            repr((od.rx, od.rinvp, od.rg0, od.rnum, od.g0_pad, od.rq_pad)) if od.active else "",
            st.shared_b_n, st.m, st.zero_radius_max,
            "" if load is None else repr((load.terms, load.friction_velocity, load.period_s,
                                          load.weights, load.kappa)),
        )
        _DESIGN[law] = design
    return (*base, "mracs", rls is not None, *design), "", (law, case)


