"""``hil identify CONFIG.toml (--excite | --log-can TRACE | --rrd FILE) [--write OUT] [--json]``.

Identifies the DD motor (:mod:`hil.offline.identify`): inertia, viscous and Coulomb friction, a
constant load torque, the current lag or dead time, each with its 95 % interval.

* ``--excite`` runs the commissioning excitation (a sum of three sines, ``--duration`` s,
  default 5) in ``hil sim`` with the configuration's law, plant and noise;
* ``--write-excitation EXC.toml`` writes that commissioning run as a configuration (and its
  reference as EXC.csv beside it) for a drive: ``hil run EXC.toml --log-can run.blf``, then
  ``hil identify CONFIG.toml --log-can run.blf``;
* ``--log-can TRACE`` identifies from a ``hil run --log-can`` trace, ``--rrd FILE`` from a
  recording of ``hil run`` or ``hil sim --rrd``.

``--write OUT.toml`` writes the configuration with the identified ``[plant]`` and the law's
nominal model from it (:func:`hil.offline.identify.identified_config`); ``--json`` prints the
identification (what ``hil tune pid --from`` reads). Exit codes: 0 ok, 1 the data do not
allow an identification (the run did not move in both directions), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.build.config import load_config
from hil.cli import command_help
from hil.cli.progress import period_bar
from hil.config.run import RunConfig
from hil.errors import ConfigError

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``identify`` subcommand to the ``hil`` parser."""
    p = subparsers.add_parser(
        "identify",
        help=command_help("identify"),
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("config", metavar="CONFIG.toml", help="run configuration (TOML)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--excite", action="store_true",
                     help="run the commissioning excitation in hil sim and identify from it")
    src.add_argument("--log-can", metavar="TRACE", help="identify from a hil run --log-can trace")
    src.add_argument("--rrd", metavar="FILE", help="identify from a Rerun recording of the run")
    src.add_argument("--write-excitation", metavar="EXC.toml",
                     help="write the commissioning run for hil run on a drive (and EXC.csv)")
    p.add_argument("--duration", metavar="S", type=float, default=5.0,
                   help="length of the excitation, s (default 5)")
    p.add_argument("--excite-amplitude", metavar="A", type=float, default=1.0,
                   help="scale of the excitation (1: 0.8 + 0.25 + 0.08 rad sines, ~2.2 N·m "
                        "peak on the DMB1045; default 1)")
    p.add_argument("--delay-model", choices=["auto", "lag", "dead_time", "none"], default="auto",
                   help="how the torque reaches the shaft: current lag, dead time, none, or "
                        "the better fit (default auto)")
    p.add_argument("--write", metavar="OUT.toml",
                   help="write the configuration with the identified [plant] and law model")
    p.add_argument("--json", action="store_true", help="print the identification as JSON")
    p.set_defaults(func=run)


def _true_plant(cfg: RunConfig) -> dict[str, float]:
    """The simulated plant's parameters (what ``--excite`` should find)."""
    from hil.build.plant import plant_params

    prm = plant_params(cfg)
    lag = prm.current_lag_s if cfg.plant.current_lag else 0.0
    friction = cfg.plant.friction
    return {
        "inertia_kg_m2": prm.inertia_kgm2,
        "viscous_nm_s_per_rad": prm.viscous_nm_s_per_rad if friction else 0.0,
        "coulomb_nm": prm.coulomb_nm if friction else 0.0,
        "load_torque_nm": cfg.disturbance.torque_nm if cfg.disturbance.torque_at_s == 0 else 0.0,
        "current_lag_s": lag,
    }


def _write_excitation(cfg: RunConfig, out: Path, duration_s: float, amplitude: float) -> int:
    from hil.offline.identify import commissioning_config
    from hil.offline.tune import dump_toml

    csv = out.with_suffix(".csv")
    run_cfg = commissioning_config(cfg, csv, duration_s=duration_s, amplitude=amplitude)
    doc = run_cfg.to_dict()
    doc.pop("source", None)
    doc["reference"]["path"] = csv.name  # beside the TOML
    header = [f"Commissioning excitation of {cfg.source} (hil identify --write-excitation):",
              f"hil run {out.name} --log-can run.blf, then "
              f"hil identify {cfg.source} --log-can run.blf"]
    out.write_text(dump_toml(doc, header), encoding="utf-8")
    print(f"hil identify: wrote {out} and {csv}")
    return 0


def _fmt(name: str, est: Any, true: float | None, scale: float = 1.0, unit: str = "") -> str:
    unit = unit or est.unit
    text = (f"  {name:22s} {est.value * scale:.6g} {unit}  (95 %: {est.low * scale:.6g} .. "
            f"{est.high * scale:.6g})")
    if true is not None:
        ok = "inside" if est.covers(true) else "OUTSIDE"
        text += f"   simulated: {true * scale:.6g} ({ok})"
    return text


def run(args: argparse.Namespace) -> int:
    """Run ``hil identify``; returns the exit code."""
    from hil.offline.identify import data_from_rrd, data_from_trace, identified_config, identify

    cfg = load_config(args.config)
    if cfg.plant.preset is None:
        raise ConfigError("plant.preset: hil identify identifies a motor preset's rigid body")
    if args.write_excitation:
        return _write_excitation(cfg, Path(args.write_excitation), args.duration,
                                 args.excite_amplitude)
    true: dict[str, float] | None = None
    t0 = time.monotonic()

    def stage(text: str) -> None:  # a line per stage on stderr (also in --json mode)
        print(f"[{time.monotonic() - t0:5.1f} s] {text}", file=sys.stderr, flush=True)

    if args.excite:
        from hil.offline.identify import commission

        stage(f"commissioning run: {args.duration:g} s of excitation in hil sim")
        with (tempfile.TemporaryDirectory(prefix="hil-identify-") as tmp,
              period_bar("commissioning run") as progress):
            data, _res = commission(cfg, Path(tmp) / "excitation.csv",
                                    duration_s=args.duration, amplitude=args.excite_amplitude,
                                    progress=progress)
        true = _true_plant(cfg)
    elif args.log_can:
        data = data_from_trace(args.log_can, cfg)
    else:
        data = data_from_rrd(args.rrd, cfg)
    stage(f"fitting inertia, friction and load torque (delay model: {args.delay_model})")
    ident = identify(data, delay_model=args.delay_model)
    stage("done")
    out = ident.summary()
    if true is not None:
        out["simulated_plant"] = true
    if args.write:
        from hil.offline.tune import dump_toml

        doc = identified_config(cfg, ident)
        j = ident.inertia_kg_m2
        header = [
            f"Identified by `hil identify` from {ident.source}:",
            f"J = {j.value:.6g} ± {1.96 * j.std:.2g} kg·m², F_c = {ident.coulomb_nm.value:.4g} "
            f"N·m, b = {ident.viscous_nm_s_per_rad.value:.4g} N·m·s/rad, load torque "
            f"{ident.load_torque_nm.value:.3g} N·m, {ident.delay_model} "
            f"{(ident.lag_s + ident.delay_s) * 1e3:.4g} ms (95 % intervals: --json).",
        ]
        Path(args.write).write_text(dump_toml(doc, header), encoding="utf-8")
        out["written"] = args.write
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    t = true or {}
    print(f"hil identify {args.config}: {ident.source}, {ident.periods_used} of "
          f"{ident.periods_total} periods used, residual {ident.noise_counts_estimate:.3g} "
          "counts rms")
    print(_fmt("inertia", ident.inertia_kg_m2, t.get("inertia_kg_m2")))
    print(_fmt("Coulomb friction", ident.coulomb_nm, t.get("coulomb_nm")))
    print(_fmt("viscous friction", ident.viscous_nm_s_per_rad, t.get("viscous_nm_s_per_rad")))
    print(_fmt("load torque", ident.load_torque_nm, t.get("load_torque_nm")))
    tau = ident.current_lag_s or ident.dead_time_s
    if tau is not None:
        name = "current lag" if ident.current_lag_s is not None else "dead time"
        print(_fmt(name, tau, t.get("current_lag_s"), 1e3, "ms"))
    else:
        print("  no lag or dead time in the model")
    if ident.indistinct_models:
        print("  the data do not tell it from: " + ", ".join(ident.indistinct_models)
              + " (intervals widened to cover it)")
    if args.write:
        print(f"  written: {args.write}")
    sys.stdout.flush()
    return 0
