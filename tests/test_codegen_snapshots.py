"""The generated fast paths, as source: a change to an emitter shows up here as a diff.

:mod:`hil.adaptive.mracs_codegen` and :mod:`hil.adaptive.rls_codegen` write Python source
from a law's structure and constants and run it with ``exec``. tests/test_perf_equivalence.py
checks that the generated code computes the same floats as the generic code; this file keeps
the text itself under review, for a few representative structures, against the files in
tests/snapshots/. After a deliberate change to an emitter, regenerate them with

    UPDATE_SNAPSHOTS=1 python -m pytest -q tests/test_codegen_snapshots.py

and review the diff of tests/snapshots/ in the commit.
"""

from __future__ import annotations

import ast
import difflib
import os
from collections.abc import Callable
from pathlib import Path

import pytest

from hil.adaptive.mracs import NDelayMracs
from hil.adaptive.mracs_codegen import step_source
from hil.adaptive.rls_codegen import source_for, update_source
from hil.build.presets import dd_motor, mizuno_section6

SNAPSHOTS = Path(__file__).resolve().parent / "snapshots"
UPDATE = os.environ.get("UPDATE_SNAPSHOTS") == "1"


def _r1_n1_d3() -> NDelayMracs:
    # r = 1, n = 1, d = 3: the d >= 2 Diophantine (44) inline, no Ω design (n = 1)
    return NDelayMracs(
        n=1, delay_periods=3, nd=1, b_l=[[1.0]], a_star=[1.0, -0.5], theta0=[-0.9, 1.0]
    )


def _dd_motor_n2_d2() -> NDelayMracs:
    # Mizuno section 7 over the drive's double buffer: n = 2, r = 2, d = 2, Ω = 1 - z^-1
    return dd_motor(delay_periods=2)


def _dd_motor_n3_two_zero_omega() -> NDelayMracs:
    # n = 3 (prod_{k≠j} B_kL of degree 2) and an Ω with two real zeros
    return dd_motor(n=3, omega=(1.0, -1.5, 0.5))


def _demo_law() -> NDelayMracs:
    # the demo's robust law (hil/data/demo.toml): load terms with both gates, the robust
    # feedback (observer, rolloff 1, integral, bumpless bias), the filtered estimator
    from hil.build.law import build_law
    from hil.config.run import load_config

    law = build_law(load_config(Path(__file__).resolve().parent.parent / "hil/data/demo.toml"))
    assert isinstance(law, NDelayMracs)
    return law


def _fixed_gain_load_terms() -> NDelayMracs:
    # examples/compare/mracs_fixed_move.toml: fixed gains with load terms
    from hil.build.law import build_law
    from hil.config.run import load_config

    law = build_law(load_config(Path(__file__).resolve().parent.parent
                                / "examples/compare/mracs_fixed_move.toml"))
    assert isinstance(law, NDelayMracs)
    return law


MRACS_CASES: dict[str, Callable[[], NDelayMracs]] = {
    "mracs_demo_robust_law": _demo_law,
    "mracs_fixed_gain_load_terms": _fixed_gain_load_terms,
    "mracs_r1_n1_d3": _r1_n1_d3,
    "mracs_dd_motor_n2_d2": _dd_motor_n2_d2,
    "mracs_dd_motor_n3_two_zero_omega": _dd_motor_n3_two_zero_omega,
}


def _check(name: str, source: str) -> None:
    path = SNAPSHOTS / f"{name}.py.txt"
    if UPDATE:
        path.write_text(source + "\n", encoding="utf-8")
        return
    assert path.exists(), f"no snapshot {path}; create it with UPDATE_SNAPSHOTS=1"
    stored = path.read_text(encoding="utf-8").removesuffix("\n")
    if stored != source:
        diff = "\n".join(
            difflib.unified_diff(
                stored.splitlines(),
                source.splitlines(),
                fromfile=f"tests/snapshots/{path.name}",
                tofile="generated now",
                lineterm="",
            )
        )
        pytest.fail(
            f"the generated source of {name} changed:\n{diff}\n\nIf the change is intended, "
            "regenerate with UPDATE_SNAPSHOTS=1 python -m pytest -q "
            "tests/test_codegen_snapshots.py and commit the new snapshot.",
            pytrace=False,
        )


@pytest.mark.parametrize("name", sorted(MRACS_CASES))
def test_generated_mracs_step_source_matches_snapshot(name: str) -> None:
    law = MRACS_CASES[name]()
    source = step_source(law.structure())
    assert source is not None and law.generated
    _check(name, source)


def test_structures_without_a_generated_step_run_the_generic_code() -> None:
    # Mizuno section 6 (plant 49, r = 3, m = 1: B̂_jN is cancelled by a recursion) has no
    # straight-line step; its RLS update (10 parameters) is generated (snapshot below).
    law = mizuno_section6(3)
    assert step_source(law.structure()) is None and not law.generated
    assert law.rls is not None and law.rls.generated
    assert not dd_motor(generated=False).generated


@pytest.mark.parametrize(
    ("name", "size", "bounded"),
    [
        # the DD-motor law: a_1, a_2, b_10, b_20 with b_j0 projected (b0_min)
        ("rls_size4_bounded_2_3", 4, (2, 3)),
        # Mizuno section 6, n = 3: four a_k and 3 x (b_j0, b_j1), no projection
        ("rls_size10_unbounded", 10, ()),
    ],
)
def test_generated_rls_update_source_matches_snapshot(
    name: str, size: int, bounded: tuple[int, ...]
) -> None:
    _check(name, update_source(size, bounded))


def test_generated_rls_update_with_the_demo_options_matches_snapshot() -> None:
    # the demo's estimator: 6 parameters, regressor filter c = 0.5, forgetting, covariance
    # resetting to its P(0) (literals)
    rls = _demo_law().rls
    assert rls is not None and rls.generated
    source = source_for(rls.structure())
    assert source is not None
    _check("rls_demo_filter_reset", source)


def _imports(path: Path) -> set[str]:
    """Every module a file imports (``TYPE_CHECKING`` and in-function imports included)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
    return out


def test_the_generators_read_the_structure_and_hil_adaptive_has_no_import_circle() -> None:
    adaptive = Path(__file__).resolve().parent.parent / "hil" / "adaptive"
    graph = {f"hil.adaptive.{p.stem}": {m for m in _imports(p) if m.startswith("hil.adaptive.")}
             for p in adaptive.glob("*.py") if p.stem != "__init__"}
    # the generators know the laws only through hil.adaptive.structure
    assert "hil.adaptive.mracs" not in graph["hil.adaptive.mracs_codegen"]
    assert "hil.adaptive.rls" not in graph["hil.adaptive.rls_codegen"]
    assert "hil.adaptive.rls" not in graph["hil.adaptive.options"]
    for p in ("mracs_codegen.py", "rls_codegen.py"):
        assert "AttributeError" not in (adaptive / p).read_text(encoding="utf-8")

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph.get(todo.pop(), ()):
                if nxt == goal:
                    return True
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return False

    assert [m for m in graph if reaches(m, m)] == []
