"""The two-joint DD arm: adaptive law vs identified-and-tuned PID vs fixed-gain MRACS (issue 19).

Per joint of ``examples/arm/arm_adaptive.toml`` (joint 2 sweeps 0 -> 149° -> 0 while joint 1
moves 1 rad back and forth; one count of encoder noise; over the wire) three controllers, the
same on every joint's plant (:mod:`hil.multiaxis.arm` says how each is made):

- ``adaptive``: the robust law of ``hil/data/demo.toml`` started from M_jj at the start pose;
- ``pid_auto``: the PID auto-tuned (gain margin >= 6 dB, phase margin >= 45°, integral
  action) on the plant ``hil identify`` identified at one pose (the arm stretched, the other
  joint braked); ``--write-pid FILE`` writes that group as a run file
  (``examples/arm/arm_pid.toml`` is one);
- ``mracs_fixed``: the adaptive law with adaptation off.

Prints per joint and controller: RMS error of the true position over the metric window and
at rest (from 0.2 s after each of the joint's own moves), in counts, the torque step RMS and
peak torque in N·m, and whether the group safety rule stopped the run (which axis, why); then
the issue's targets against the figures, and the modal gain spread of the arm
(:func:`hil.multiaxis.arm.modal_gain_spread`).

``--decoupling inertia|dynamics|computed_torque`` runs every controller's group with that
``[group] decoupling`` (:mod:`hil.multiaxis.config`): the host's model-based decoupler in
front of the joints' laws. ``--payload-kg KG`` has the simulated arm carry another payload
than the preset's (``[plant] payload_kg``): the model every controller was commissioned with,
and the decoupler's, stay the preset's.

Usage: .venv/bin/python tools/arm_compare.py [--duration 8] [--pid-from FILE.toml]
       [--evaluations 200] [--write-pid OUT.toml] [--decoupling MODE] [--payload-kg KG]
       [--seed S] [--arm-law] [--json]

``--arm-law`` runs the arm's adaptive law instead (:func:`hil.multiaxis.arm.controller_docs`):
the host learning the arm's base parameters (``"adaptive_computed_torque"``) with the joints'
law at fixed gains, against the PID and the fixed-gain law behind the commissioned computed
torque, the PID behind the learning decoupler, and the joints' own adaptation behind it.

``--pid-from`` takes the PIDs from a run file instead of commissioning them (the commissioning
and the auto-tune take a few minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.units import RAD_PER_COUNT  # noqa: E402
from hil.config.run import read_toml  # noqa: E402
from hil.multiaxis.arm import (  # noqa: E402
    commission_joint,
    controller_docs,
    dump_multi_toml,
    modal_gain_spread,
    pid_doc,
)
from hil.multiaxis.config import load_multi_config, parse_multi_config  # noqa: E402
from hil.multiaxis.sim import MultiSimResult, simulate_group  # noqa: E402

ARM = ROOT / "examples" / "arm" / "arm_adaptive.toml"
#: The issue's targets: adaptive RMS per joint >= 5x below the PID's, rest error <= 2 counts.
RMS_RATIO_TARGET = 5.0
#: ``--decoupling``: the values of ``[group] decoupling``.
DECOUPLINGS = ("none", "inertia", "dynamics", "computed_torque", "adaptive_computed_torque")
REST_TARGET_COUNTS = 2.0


def joint_rows(result: MultiSimResult) -> dict[str, dict[str, Any]]:
    """Per axis the figures of the table (true position where there is noise)."""
    out: dict[str, dict[str, Any]] = {}
    for a in result.config.axes:
        r = result.axes[a.name]
        true = r.true_position_figures(a.run)
        rms = true.get("rms_error_true", r.rms_error)
        rest = true.get("rest_max_abs_error_true_counts",
                        r.extra.get("rest_max_abs_error_counts"))
        out[a.name] = {
            "rms_error_counts": rms / RAD_PER_COUNT,
            "rest_max_abs_error_counts": rest,
            "torque_step_rms_nm": r.torque_step_rms,
            "peak_torque_nm": r.max_abs_u,
            "periods": r.periods,
        }
    return out


def run_all(doc: dict[str, Any], pids: dict[str, dict[str, Any]], *, source: str,
            duration_s: float | None, decoupling: str = "none",
            arm_law: bool = False) -> dict[str, Any]:
    """Every controller on the arm: {controller: {"group": ..., "joints": ...}}
    (:func:`hil.multiaxis.arm.controller_docs`)."""
    docs = controller_docs(doc, pids, decoupling=decoupling, arm_law=arm_law)
    out: dict[str, Any] = {}
    for name, d in docs.items():
        cfg = parse_multi_config(d, source=f"{source} ({name})", base_dir=str(ARM.parent))
        res = simulate_group(cfg, duration_s=duration_s)
        out[name] = {"group": res.group_summary(), "joints": joint_rows(res)}
    return out


def targets(rows: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets per joint against the figures."""
    out: dict[str, Any] = {}
    ada, pid = rows["adaptive"], rows["pid_auto"]
    for joint, a in ada["joints"].items():
        p = pid["joints"][joint]
        ratio = p["rms_error_counts"] / a["rms_error_counts"] if a["rms_error_counts"] else math.inf
        rest = a["rest_max_abs_error_counts"]
        out[joint] = {
            "pid_over_adaptive_rms": ratio,
            "rms_target_met": (not ada["group"]["faulted"]) and ratio >= RMS_RATIO_TARGET,
            "adaptive_rest_counts": rest,
            "rest_target_met": (not ada["group"]["faulted"]) and rest is not None
            and rest <= REST_TARGET_COUNTS,
        }
    return out


def _fmt(x: Any, spec: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def table(rows: dict[str, Any]) -> str:
    """The comparison as a markdown table."""
    lines = ["| joint | controller | RMS (counts) | rest max (counts) | torque step RMS (N·m) "
             "| peak torque (N·m) | run |", "|---|---|---:|---:|---:|---:|---|"]
    joints = list(rows["adaptive"]["joints"])
    for joint in joints:
        for name in rows:
            g = rows[name]["group"]
            j = rows[name]["joints"][joint]
            run = (f"group stop at {g['periods'] * g['period_s']:g} s: axis {g['fault_axis']}: "
                   f"{g['fault_reason']}" if g["faulted"] else "complete")
            lines.append(f"| {joint} | {name} | {_fmt(j['rms_error_counts'])} | "
                         f"{_fmt(j['rest_max_abs_error_counts'])} | "
                         f"{_fmt(j['torque_step_rms_nm'])} | {_fmt(j['peak_torque_nm'])} | "
                         f"{run} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--duration", type=float, default=None, help="override sim.duration_s, s")
    ap.add_argument("--pid-from", metavar="FILE.toml",
                    help="take each joint's PID from this multi-axis run file")
    ap.add_argument("--evaluations", type=int, default=200,
                    help="auto-tune evaluations per reference timing (default 200)")
    ap.add_argument("--write-pid", metavar="OUT.toml", help="write the PID group as a run file")
    ap.add_argument("--decoupling", choices=DECOUPLINGS, default="none",
                    help="[group] decoupling of every controller's group (default none)")
    ap.add_argument("--payload-kg", type=float, default=None,
                    help="[plant] payload_kg: the payload the simulated arm carries (default "
                         "the preset's, the one every controller was commissioned with)")
    ap.add_argument("--seed", type=int, default=None,
                    help="[sim] seed of the group (the encoders' noise; default the file's)")
    ap.add_argument("--arm-law", action="store_true",
                    help="the arm's adaptive law (learned computed torque) against the "
                         "controllers behind the commissioned computed torque (--decoupling "
                         "is then not used)")
    ap.add_argument("--json", action="store_true", help="print everything as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    doc = read_toml(ARM)
    cfg = load_multi_config(ARM)
    commissioning: dict[str, Any] = {}
    if args.pid_from:
        pid_cfg = load_multi_config(args.pid_from)
        pids = {}
        for a in pid_cfg.axes:
            pid = a.run.control.pid
            if a.run.control.law != "pid" or pid is None:
                print(f"arm_compare: {args.pid_from}: axis {a.name} has no PID", file=sys.stderr)
                return 2
            pids[a.name] = {k: v for k, v in dataclasses.asdict(pid).items() if v is not None}
    else:
        pids = {}
        for a in cfg.axes:
            commissioning[a.name] = commission_joint(a, evaluations=args.evaluations)
            pids[a.name] = commissioning[a.name]["auto"]["gains"]
    if args.write_pid:
        header = ["The arm group of examples/arm/arm_adaptive.toml with each joint's PID "
                  "auto-tuned from hil identify at one pose",
                  "(the arm stretched, the other joint braked): written by "
                  "`.venv/bin/python tools/arm_compare.py --write-pid`."]
        for name, c in commissioning.items():
            m = c["auto"]["margins"]
            header.append(f"{name}: identified J = {c['ident']['inertia_kg_m2']['value']:.5g} "
                          f"kg·m²; gain margin {m['gain_margin_db']:.3g} dB, phase margin "
                          f"{m['phase_margin_deg']:.3g}° on the identified loop.")
        Path(args.write_pid).write_text(dump_multi_toml(pid_doc(doc, pids), header),
                                        encoding="utf-8")
    if args.payload_kg is not None:  # after the commissioning: a payload it did not see
        doc["plant"] = {**doc["plant"], "payload_kg": args.payload_kg}
    if args.seed is not None:
        doc["sim"] = {**doc["sim"], "seed": args.seed}
    rows = run_all(doc, pids, source=str(ARM.relative_to(ROOT)), duration_s=args.duration,
                   decoupling=args.decoupling, arm_law=args.arm_law)
    params = cfg.coupling.params if cfg.coupling is not None else None
    spread: dict[str, tuple[float, float]] = {}
    if params is not None:
        spread = {f"{deg:g}": modal_gain_spread(params, math.radians(deg))
                  for deg in (0.0, 90.0, 149.0)}
    out: dict[str, Any] = {"rows": rows, "targets": targets(rows), "commissioning": commissioning,
                           "pids": pids, "modal_gain_spread": spread,
                           "wall_time_s": time.perf_counter() - t0}
    if args.json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    print(table(rows))
    print()
    for joint, t in out["targets"].items():
        print(f"{joint}: PID RMS / adaptive RMS = {_fmt(t['pid_over_adaptive_rms'])} "
              f"(target >= {RMS_RATIO_TARGET:g}: {'met' if t['rms_target_met'] else 'NOT met'}); "
              f"adaptive rest max {_fmt(t['adaptive_rest_counts'])} counts (target <= "
              f"{REST_TARGET_COUNTS:g}: {'met' if t['rest_target_met'] else 'NOT met'})")
    for deg, (lo, hi) in spread.items():
        print(f"modal gain spread at q2 = {deg}°: {lo:.3g} .. {hi:.3g} times a loop designed "
              "for M_jj (eigenvalues of M^-1 diag M)")
    print(f"wall time {out['wall_time_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
