"""Where the data come from and where the result goes (:mod:`hil.offline.identify`): a simulated
run, a CAN trace, a recording, the commissioning excitation, the written configuration."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from drivers.units import RAD_PER_COUNT
from hil.adaptive.base import FloatArray
from hil.build.config import parse_config
from hil.config.run import RunConfig
from hil.errors import ConfigError, HilError
from hil.offline.identify.model import IdentData, Identification

__all__ = [
    "commission",
    "commissioned_law",
    "commissioning_config",
    "data_from_rrd",
    "data_from_sim",
    "data_from_trace",
    "excitation_reference",
    "identified_config",
]

#: Excitation: a sum of sines in position (rad, Hz), at ``amplitude`` = 1.
_EXCITE_SINES: tuple[tuple[float, float, float], ...] = (
    (0.8, 0.7, 0.0),
    (0.25, 1.9, 1.3),
    (0.08, 3.7, 2.9),
)
_EXCITE_RAMP_S = 0.25


# ------------------------------------------------------------------------------- inputs
def _drive_limit(cfg: RunConfig) -> float:
    return cfg.drive.torque_limit_nm if cfg.sim.wire else math.inf


def data_from_sim(result: Any, cfg: RunConfig) -> IdentData:
    """The samples of a :class:`hil.offline.sim.SimResult` of ``cfg`` (module docstring)."""
    from hil.offline.sim import input_transport_periods

    shift = input_transport_periods(cfg)
    u = np.asarray(result.u, dtype=float)
    applied = np.zeros_like(u)
    applied[shift:] = u[: len(u) - shift] if shift else u
    lim = _drive_limit(cfg)
    if math.isfinite(lim):
        applied = np.clip(applied, -lim, lim)
    return IdentData(cfg.control.period_s, cfg.control.n, np.asarray(result.y, dtype=float),
                     applied, source=f"hil sim {cfg.source}")


def data_from_trace(path: str | Path, cfg: RunConfig) -> IdentData:
    """The samples of a ``hil run --log-can`` trace of ``cfg``'s drive (module docstring).

    From the first Feedback the drive sent enabled to the last one before it was disabled:
    positions unwrapped from the int32 counts; the Setpoint answering Feedback i (same seq)
    plays over [(i+1)T, (i+2)T), unless Feedback i + 1 says MISSED (the drive latched none)
    or none is in the trace: then the period holds the last sub-period torque, as the drive
    does.
    """
    from drivers.protocol import Feedback, FeedbackFlags, Setpoint, decode
    from drivers.units import Unwrapper
    from hil.offline.replay import iter_trace, trace_parts

    n = cfg.control.n
    node = cfg.bus.node_id
    unwrap = Unwrapper()
    ys: list[float] = []
    seqs: list[int] = []
    missed: list[bool] = []
    answers: dict[int, list[float]] = {}  # period index -> torques, N·m
    try:
        frames: Iterable[Any] = iter_trace(trace_parts(path))
        for frame in frames:
            try:
                frame_node, msg = decode(frame)
            except HilError:
                continue
            if frame_node != node:
                continue
            if isinstance(msg, Feedback):
                if not msg.flags & FeedbackFlags.ENABLED:
                    if ys:
                        break  # torque off: the run is over
                    continue
                ys.append(unwrap.update(msg.position_counts) * RAD_PER_COUNT)
                seqs.append(msg.seq)
                missed.append(bool(msg.flags & FeedbackFlags.MISSED))
            elif isinstance(msg, Setpoint) and ys and msg.seq == seqs[-1]:
                answers[len(ys) - 1] = [v * 0.001 for v in msg.torques_mnm[:n]]  # 3 or 14 slots
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err}") from err
    if len(ys) < 3:
        raise ConfigError(f"{path}: no enabled run of node {node} in the trace")
    u = np.zeros((len(ys), n))
    hold = [0.0] * n
    for i in range(1, len(ys)):
        got = answers.get(i - 1)
        if got is not None and len(got) == n and not missed[i]:
            hold = got
        else:
            hold = [hold[-1]] * n
        u[i] = hold
    lim = cfg.drive.torque_limit_nm
    return IdentData(cfg.control.period_s, n, np.asarray(ys), np.clip(u, -lim, lim),
                     source=str(path))


def data_from_rrd(path: str | Path, cfg: RunConfig) -> IdentData:
    """The samples of a Rerun recording of ``cfg`` (``hil run`` / ``hil sim --rrd``).

    ``servo/position`` and the sub-period torques as computed, on the ``period`` timeline;
    the torque of period i plays over [(i + d')T, (i + d' + 1)T) with d' of
    :func:`hil.offline.sim.input_transport_periods` (1 over the wire): for a ``hil run`` recording
    give a configuration with ``[sim] wire = true`` (what the drive does). Misses are not in a
    recording (the torques are the law's): a run with misses is better read from its trace.
    """
    from hil.offline.sim import input_transport_periods
    from hil.telemetry import paths
    from hil.telemetry.readback import read_rrd

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: file not found")
    n = cfg.control.n
    try:
        back = read_rrd(p)
    except (ValueError, OSError) as err:
        raise ConfigError(f"{p}: not a readable Rerun recording: {err}") from err

    def values(entity: str) -> FloatArray:
        periods, _times, vals = back.series(entity)
        if len(vals) == 0:
            raise ConfigError(f"{p}: no {entity} in the recording")
        if np.any(np.diff(periods) != 1):
            raise ConfigError(f"{p}: {entity} is not recorded every period (a thinned "
                              "recording: --telemetry-every 1 for identification)")
        return vals

    y = values(paths.SERVO_POSITION)
    u = np.column_stack([values(paths.torque_path(j)) for j in range(1, n + 1)])
    if u.shape[0] != len(y):
        raise ConfigError(f"{p}: {len(y)} positions but {u.shape[0]} torques")
    shift = input_transport_periods(cfg)
    applied = np.zeros_like(u)
    applied[shift:] = u[: len(u) - shift] if shift else u
    lim = _drive_limit(cfg)
    if math.isfinite(lim):
        applied = np.clip(applied, -lim, lim)
    return IdentData(cfg.control.period_s, n, y, applied, source=str(p))


# ------------------------------------------------------------------------ commissioning
def excitation_reference(period_s: float, duration_s: float, amplitude: float = 1.0
                         ) -> tuple[FloatArray, FloatArray]:
    """(t, y_m) of the commissioning excitation: a sum of three sines in position.

    0.8 rad at 0.7 Hz, 0.25 rad at 1.9 Hz and 0.08 rad at 3.7 Hz, times ``amplitude``,
    faded in over 0.25 s (raised cosine): velocities up to ~8 rad/s in both directions,
    accelerations up to ~95 rad/s² (2.2 N·m on the DMB1045), reversals ~5 times a second.
    """
    n = round(duration_s / period_s) + 8
    t = np.arange(n, dtype=np.float64) * period_s
    y = np.zeros(n)
    for a, f, ph in _EXCITE_SINES:
        y += a * (np.sin(2.0 * math.pi * f * t + ph) - math.sin(ph))
    fade = np.where(t < _EXCITE_RAMP_S, 0.5 - 0.5 * np.cos(math.pi * t / _EXCITE_RAMP_S), 1.0)
    return t, np.asarray(amplitude * y * fade, dtype=float)


def commissioning_config(cfg: RunConfig, csv_path: str | Path, *, duration_s: float = 5.0,
                         amplitude: float = 1.0) -> RunConfig:
    """``cfg`` with the excitation of :func:`excitation_reference` as its reference.

    The excitation is written to ``csv_path`` (``time_s,value``); the law, the plant, its
    noise and the timing are the configuration's. The metric window is the whole run.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ConfigError(f"--duration: must be > 0 (got {duration_s!r})")
    if not (math.isfinite(amplitude) and amplitude > 0.0):
        raise ConfigError(f"--excite-amplitude: must be > 0 (got {amplitude!r})")
    t, y = excitation_reference(cfg.control.period_s, duration_s, amplitude)
    text = "time_s,value\n" + "".join(
        f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, y, strict=True))
    Path(csv_path).write_text(text, encoding="utf-8")
    doc = cfg.to_dict()
    doc.pop("source", None)
    units = doc.get("reference", {}).get("units", "rad")
    doc["reference"] = {"kind": "csv", "path": str(Path(csv_path).resolve()), "units": units}
    sim = dict(doc.get("sim", {}))
    sim.update(duration_s=duration_s, metric_start_s=0.0)
    sim.pop("metric_end_s", None)
    doc["sim"] = sim
    return parse_config(doc, source=f"{cfg.source} (commissioning excitation)",
                        base_dir=cfg.base_dir)


def commission(cfg: RunConfig, csv_path: str | Path, *, duration_s: float = 5.0,
               amplitude: float = 1.0,
               progress: Callable[[int, int], None] | None = None) -> tuple[IdentData, Any]:
    """Run the excitation in ``hil sim``; (its samples, the SimResult). ``progress``: as
    :func:`hil.offline.sim.simulate` takes it."""
    from hil.offline.sim import simulate

    run = commissioning_config(cfg, csv_path, duration_s=duration_s, amplitude=amplitude)
    res = simulate(run, record_estimates=False, progress=progress)
    if res.diverged:
        raise HilError(f"commissioning run diverged: {res.divergence}")
    data = data_from_sim(res, run)
    return dataclasses.replace(data, source=f"hil sim excitation of {cfg.source}"), res


# ------------------------------------------------------------------------------ output
def identified_config(cfg: RunConfig, ident: Identification) -> dict[str, Any]:
    """``cfg`` as a TOML document with ``[plant]`` the identified plant and the law's
    nominal model from the identification.

    ``[plant]``: the preset with ``inertia_factor`` = Ĵ / J_preset, ``coulomb_nm``,
    ``viscous_nm_s_per_rad``, ``current_lag_s`` (a dead time is written as a lag of the same
    length: the preset has no dead time) and the identified load torque as
    ``[disturbance] torque_nm`` from t = 0. The law: the MRACS starts from the identified
    inertia (``theta0 = "scaled"``, ``theta0_scale`` = J_preset / Ĵ) and its load terms from
    the identified friction and load (``load_theta0``); the PID gets ``inertia_kg_m2`` and the
    friction feedforward (``hil tune pid --from`` designs its gains).
    """
    from hil.build.plant import motor_params

    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: the identified plant is written as a motor preset")
    prm = motor_params(cfg)
    doc = cfg.to_dict()
    doc.pop("source", None)
    j = ident.inertia_kg_m2.value
    plant = dict(doc.get("plant", {}))
    for key in ("inertia_factor", "friction_factor", "coulomb_nm", "viscous_nm_s_per_rad",
                "current_lag_s"):
        plant.pop(key, None)
    plant["inertia_factor"] = j / prm.inertia_kgm2
    plant["coulomb_nm"] = max(ident.coulomb_nm.value, 0.0)
    plant["viscous_nm_s_per_rad"] = max(ident.viscous_nm_s_per_rad.value, 0.0)
    tau = ident.lag_s + ident.delay_s
    if tau > 0.0:
        plant["current_lag"] = True
        plant["current_lag_s"] = tau
    else:
        plant["current_lag"] = False
    doc["plant"] = plant
    dist = dict(doc.get("disturbance", {}))
    dist.update(torque_nm=ident.load_torque_nm.value, torque_at_s=0.0)
    doc["disturbance"] = dist
    return commissioned_law(doc, ident, prm.inertia_kgm2)


def commissioned_law(doc: dict[str, Any], ident: Identification,
                     preset_inertia_kg_m2: float) -> dict[str, Any]:
    """The TOML document ``doc`` with its law's nominal model from ``ident`` (its plant kept).

    MRACS: ``theta0 = "scaled"`` with ``theta0_scale`` = J_preset / Ĵ and ``load_theta0``
    from the identified load torque and friction (in ``load_terms`` order); PID:
    ``inertia_kg_m2`` and the feedforward of Ĵ, F̂_c and b̂. ``doc`` itself is not changed.
    """
    doc = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    j = ident.inertia_kg_m2.value
    control = dict(doc["control"])
    doc["control"] = control
    if control.get("law") == "mracs":
        est = dict(doc.get("estimator", {}))
        est["theta0"] = "scaled"
        est["theta0_scale"] = preset_inertia_kg_m2 / j
        terms = control.get("mracs", {}).get("load_terms", [])
        phys = {"bias": ident.load_torque_nm.value, "coulomb": max(ident.coulomb_nm.value, 0.0),
                "viscous": max(ident.viscous_nm_s_per_rad.value, 0.0)}
        if terms:
            est["load_theta0"] = [phys[t] for t in terms]
        doc["estimator"] = est
    elif control.get("law") == "pid":
        pid = dict(control.get("pid", {}))
        pid["inertia_kg_m2"] = j
        pid["inertia_ff_kg_m2"] = j
        pid["coulomb_ff_nm"] = max(ident.coulomb_nm.value, 0.0)
        pid["viscous_ff"] = max(ident.viscous_nm_s_per_rad.value, 0.0)
        control["pid"] = pid
    return doc
