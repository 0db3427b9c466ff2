"""Controller.warm_up: the law runs its first (rare, unspecialised) paths before the drive is
enabled, then resets, so a warmed run is bit for bit the run without a warm-up."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.build.config import load_config
from hil.build.law import build_law
from hil.realtime.controller import Controller
from hil.realtime.demo import DEMO_CONFIG

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted([DEMO_CONFIG, *(ROOT / "examples").glob("*.toml"),
                  *(ROOT / "examples" / "compare").glob("*.toml")], key=str)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: Path(p).stem)
def test_warm_up_leaves_the_run_bit_for_bit_unchanged(path: Path) -> None:
    cfg = load_config(path)
    rng = np.random.default_rng(11)
    ys = np.cumsum(rng.standard_normal(300)) * 1e-4
    ref = np.sin(np.arange(400) * 0.01)
    outs = []
    for warm in (False, True):
        ctrl = Controller(build_law(cfg), ref, torque_limit_nm=5.0, quantize_mnm=True)
        if warm:
            ctrl.warm_up()
        outs.append([list(ctrl.step_list(i, float(y))) for i, y in enumerate(ys)])
    assert outs[0] == outs[1]
    assert any(any(v != 0.0 for v in u) for u in outs[0])  # a real run, not zeros
