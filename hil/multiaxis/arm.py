"""The arm comparison (issue 19): the controllers per joint, their commissioning, the figures.

Three controllers per joint of the coupled arm (``examples/arm/arm_adaptive.toml``), each a
multi-axis document derived from that file so that they differ in the law alone:

- ``adaptive``: the file as it is (the robust law of ``hil/data/demo.toml`` per joint);
- ``mracs_fixed``: the same law with adaptation off (``estimator.adaptive = false``), θ fixed
  at the same start;
- ``pid_auto``: per joint the PID a drive ships after commissioning, auto-tuned
  (:func:`hil.offline.autotune.auto_tune_pid`: gain margin >= 6 dB, phase margin >= 45°, integral
  action) on the plant ``hil identify`` identified at **one pose**: the arm stretched
  (q = 0) with the other joint braked, where each joint is the single DD motor with the
  inertia M_jj(0) (``firmware_sim.arm`` with a joint locked equals
  :class:`firmware_sim.motor.MotorPlant`, tests/test_arm.py); each axis's own configuration
  (:class:`hil.multiaxis.config.AxisConfig`) is exactly that single-axis plant.

:func:`modal_gain_spread` is the figure that explains what decentralized laws face on this
arm: with each joint's loop designed for M_jj (the other joint held), the two modes of the
coupled arm see loop gains λ_min..λ_max times the design's, the eigenvalues of
M(q)^-1 diag(M(q)).
"""

from __future__ import annotations

import copy
import json
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from firmware_sim.arm import ArmParams
from hil.multiaxis.config import AxisConfig

__all__ = [
    "ARM_LAW_CONTROLLERS",
    "ARM_LAW_MRACS",
    "CONTROLLERS",
    "commission_joint",
    "controller_docs",
    "dump_multi_toml",
    "fixed_gain_doc",
    "modal_gain_spread",
    "pid_doc",
    "with_decoupling",
    "with_mracs",
]

#: The controllers compared, in table order.
CONTROLLERS: tuple[str, ...] = ("adaptive", "pid_auto", "mracs_fixed")
#: With the arm's adaptive law (:func:`controller_docs` ``arm_law=True``): two more rows.
ARM_LAW_CONTROLLERS: tuple[str, ...] = (*CONTROLLERS, "pid_adaptive_ct", "joint_adaptive")


#: The joints' MRACS design in the arm's adaptive law (every MRACS row of ``arm_law``), the
#: ``[control.mracs]`` keys that replace the file's: A* = (1 − 0.7 z⁻¹)², the DD-motor design of
#: :func:`hil.build.presets.dd_motor`, and the observer (1 − 0.8 z⁻¹)³, each one step slower
#: than the demo's (1 − 0.6 z⁻¹)² and (1 − 0.7 z⁻¹)³: the margin for a payload the model does
#: not know yet, and less noise at rest (docs/multi_axis.md, "The arm's adaptive law").
ARM_LAW_MRACS: Mapping[str, tuple[float, ...]] = MappingProxyType({
    "a_star": (1.0, -1.4, 0.49),
    "observer": (1.0, -2.4, 1.92, -0.512),
})


def with_mracs(doc: Mapping[str, Any], design: Mapping[str, Sequence[float]]) -> dict[str, Any]:
    """``doc`` with these ``[control.mracs]`` keys (shared, and on every axis that sets
    one of them)."""
    out = copy.deepcopy(dict(doc))
    shared = out.setdefault("control", {}).setdefault("mracs", {})
    shared.update({k: list(v) for k, v in design.items()})
    for axis in out.get("axis", []):
        mracs = axis.get("control", {}).get("mracs")
        if isinstance(mracs, dict):
            mracs.update({k: list(v) for k, v in design.items() if k in mracs})
    return out


def with_decoupling(doc: Mapping[str, Any], decoupling: str) -> dict[str, Any]:
    """``doc`` with ``[group] decoupling = decoupling``."""
    out = copy.deepcopy(dict(doc))
    out["group"] = {**out.get("group", {}), "decoupling": decoupling}
    return out


def controller_docs(doc: Mapping[str, Any], pids: Mapping[str, Mapping[str, Any]], *,
                    decoupling: str = "none", arm_law: bool = False) -> dict[str, dict[str, Any]]:
    """The multi-axis documents of the comparison, by controller, in table order.

    Without ``arm_law``: :data:`CONTROLLERS`, each with ``[group] decoupling = decoupling``
    (the same decoupler for every controller). With ``arm_law`` (docs/multi_axis.md, "The
    arm's adaptive law"), :data:`ARM_LAW_CONTROLLERS`:

    Every MRACS row uses the design :data:`ARM_LAW_MRACS`.

    - ``adaptive``: the arm's adaptive law: the host learns the arm's base parameters and the
      joints' friction (``"adaptive_computed_torque"``, :mod:`hil.multiaxis.arm_law`: M̂, ĉ and
      the learned friction at the references' velocities) and each joint runs the
      law of ``doc`` with its own adaptation off (its plant is then the constant inertia of its
      configuration; its own estimator would read the other joint's reaction torques as its
      plant);
    - ``pid_auto``, ``mracs_fixed``: the commissioned PID and the fixed-gain law behind the
      machine's computed torque with the commissioned model (``"computed_torque"``): the same
      decoupler, without the learning;
    - ``pid_adaptive_ct``: the PID behind the learning decoupler (what the learning alone gives
      a PID), without its own friction feedforward (the decoupler adds the learned one);
    - ``joint_adaptive``: the law of ``doc`` with its own adaptation on, behind the learning
      decoupler.
    """
    if not arm_law:
        return {"adaptive": with_decoupling(doc, decoupling),
                "pid_auto": with_decoupling(pid_doc(doc, pids), decoupling),
                "mracs_fixed": with_decoupling(fixed_gain_doc(doc), decoupling)}
    learn, model = "adaptive_computed_torque", "computed_torque"
    doc = with_mracs(doc, ARM_LAW_MRACS)
    # the learning decoupler adds the learned friction: the PID's own friction feedforward goes
    no_ff = {k: {g: v for g, v in p.items() if g not in ("coulomb_ff_nm", "viscous_ff")}
             for k, p in pids.items()}
    return {"adaptive": with_decoupling(fixed_gain_doc(doc), learn),
            "pid_auto": with_decoupling(pid_doc(doc, pids), model),
            "mracs_fixed": with_decoupling(fixed_gain_doc(doc), model),
            "pid_adaptive_ct": with_decoupling(pid_doc(doc, no_ff), learn),
            "joint_adaptive": with_decoupling(doc, learn)}


def modal_gain_spread(params: ArmParams, q2_rad: float) -> tuple[float, float]:
    """(λ_min, λ_max) of M(q)^-1 diag(M(q)) at joint 2's angle ``q2_rad`` (module docstring)."""
    mass = np.array(params.mass_matrix(q2_rad))
    lam = np.linalg.eigvals(np.linalg.solve(mass, np.diag(np.diag(mass))))
    return float(np.min(lam.real)), float(np.max(lam.real))


def fixed_gain_doc(doc: Mapping[str, Any]) -> dict[str, Any]:
    """The multi-axis document ``doc`` with adaptation off on every axis."""
    out = copy.deepcopy(dict(doc))
    out.setdefault("estimator", {})["adaptive"] = False
    for axis in out.get("axis", []):
        est = axis.get("estimator")
        if isinstance(est, dict):
            est.pop("adaptive", None)
    return out


def pid_doc(doc: Mapping[str, Any], pids: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The multi-axis document ``doc`` with ``control.law = "pid"`` and axis ``name``'s gains
    ``pids[name]`` (a ``[control.pid]`` table); the adaptive law's sub-table and estimator
    settings are left out."""
    from hil.config.run import LAWS

    out = copy.deepcopy(dict(doc))
    out.pop("estimator", None)
    control = {k: v for k, v in out.get("control", {}).items() if k not in LAWS}
    out["control"] = {**control, "law": "pid"}
    for axis in out.get("axis", []):
        axis.pop("estimator", None)
        axis["control"] = {"pid": dict(pids[axis["name"]])}
    return out


#: The commissioning excitation's peak torque at the pose's inertia, N·m: the excitation of
#: ``hil identify`` (2.2 N·m at the rotor alone) scaled down to this for a joint that
#: carries the arm (its 95 rad/s² would ask 190 N·m of joint 1).
EXCITATION_TORQUE_NM = 10.0


def excitation_amplitude(axis: AxisConfig, duration_s: float = 5.0) -> float:
    """``hil identify --excite-amplitude`` for a joint: at most 1, the excitation's peak
    acceleration times the joint's inertia at the pose within :data:`EXCITATION_TORQUE_NM`."""
    from hil.build.plant import plant_params
    from hil.offline.identify import excitation_reference

    period = axis.run.control.period_s
    _, y = excitation_reference(period, duration_s)
    peak_acc = float(np.max(np.abs(np.diff(y, 2)))) / period**2
    inertia = plant_params(axis.run).inertia_kgm2
    return min(1.0, EXCITATION_TORQUE_NM / (inertia * peak_acc))


def commission_joint(axis: AxisConfig, *, duration_s: float = 5.0,
                     evaluations: int = 200) -> dict[str, Any]:
    """``hil identify --excite`` then ``hil tune pid --from`` for one joint at its pose
    (the excitation scaled by :func:`excitation_amplitude`).

    Returns ``{"ident": Identification.summary(), "auto": AutoTuneResult.summary(),
    "excitation_amplitude": a}``.
    """
    from hil.build.config import parse_config
    from hil.offline.autotune import auto_tune_pid
    from hil.offline.identify import commission, identify
    from hil.offline.tune import PidGains, with_pid

    amplitude = excitation_amplitude(axis, duration_s)
    with tempfile.TemporaryDirectory(prefix="hil-arm-commission-") as tmp:
        data, _ = commission(axis.run, Path(tmp) / "excitation.csv", duration_s=duration_s,
                             amplitude=amplitude)
    ident = identify(data)
    source = axis.run.to_dict()
    source.pop("source", None)
    placeholder = PidGains(1.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, "current")
    pid_cfg = parse_config(with_pid(source, placeholder),
                           source=f"{axis.run.source} (PID)", base_dir=axis.run.base_dir)
    auto = auto_tune_pid(pid_cfg, ident, max_evaluations=evaluations)
    return {"ident": ident.summary(), "auto": auto.summary(),
            "excitation_amplitude": amplitude}


def dump_multi_toml(doc: Mapping[str, Any], header: Sequence[str] = ()) -> str:
    """TOML text of a multi-axis document (:func:`hil.offline.tune.dump_toml` plus ``[[axis]]``)."""
    from hil.offline.tune import dump_toml

    shared = {k: v for k, v in doc.items() if k != "axis"}
    parts = [dump_toml(shared, header)]
    for axis in doc.get("axis", []):
        keys = {k: v for k, v in axis.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in axis.items() if isinstance(v, dict)}
        # name ([A-Za-z0-9_-]) and node_id (an integer): their JSON is their TOML
        lines = ["", "[[axis]]"] + [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
        parts.append("\n".join(lines) + "\n")
        if tables:
            parts.append(dump_toml({"axis": tables}))
    return "".join(parts)

