"""Layering rules of docs/architecture.md, checked on the import graph (issue 18).

The graph is read statically (``ast``), so imports under ``TYPE_CHECKING`` and inside
functions count too. Each rule is also run against a small tree with a deliberate
violation, so a rule that can no longer fail is noticed.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hil", "firmware_sim", "drivers")

#: Modules that run things (config, the loop, telemetry, sweeps, the command line...): the
#: math layers below them must not import them.
RUN_WINGS = ("hil.config.run", "hil.build.law", "hil.build.plant", "hil.realtime.drives", "hil.realtime.loop",
             "hil.realtime.period_log", "hil.realtime.runner", "hil.offline.sim", "hil.offline.replay", "hil.realtime.demo",
             "hil.offline.tune", "hil.realtime.live", "hil.telemetry", "hil.sweep", "hil.batch.simulate", "hil.cli")

#: (importer prefix, banned prefixes, why)
RULES: list[tuple[str, tuple[str, ...], str]] = [
    ("hil.design", ("firmware_sim", "drivers", "hil.adaptive", *RUN_WINGS),
     "the design math depends on numpy/scipy only"),
    ("hil.adaptive", ("drivers.client", "drivers.cia402", *RUN_WINGS),
     "a control law knows no bus, no run and no configuration file"),
    ("drivers", ("hil", "firmware_sim"), "the drive protocols are a library of their own"),
    ("firmware_sim", ("hil",), "the emulated drive knows nothing of the host"),
    ("hil.telemetry", ("hil.realtime.loop", "hil.realtime.runner", "hil.offline.sim", "hil.cli", "hil.sweep",
                       "hil.config.run", "hil.build.law"),
     "telemetry records what it is given"),
]


def _module(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_edges(root: Path, packages: Iterable[str]) -> list[tuple[str, str, str, int]]:
    """(importer, imported module or module.name, file, line) for every import."""
    out: list[tuple[str, str, str, int]] = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            mod = _module(path, root)
            is_pkg = path.name == "__init__.py"
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ImportFrom):
                    if node.level:
                        base = mod if is_pkg else mod.rsplit(".", 1)[0]
                        for _ in range(node.level - 1):
                            base = base.rsplit(".", 1)[0]
                        target = f"{base}.{node.module}" if node.module else base
                    else:
                        target = node.module or ""
                    for alias in node.names:
                        out.append((mod, f"{target}.{alias.name}", str(path), node.lineno))
                elif isinstance(node, ast.Import):
                    for alias in node.names:
                        out.append((mod, alias.name, str(path), node.lineno))
    return out


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def violations(edges: list[tuple[str, str, str, int]]) -> list[str]:
    found = []
    for importer, banned, why in RULES:
        for src, dst, path, line in edges:
            if _under(src, importer) and any(_under(dst, b) for b in banned):
                found.append(f"{path}:{line}: {src} imports {dst} ({importer}: {why})")
    for src, dst, path, line in edges:
        owner, _, name = dst.rpartition(".")
        if (name.startswith("_") and not name.startswith("__")
                and owner.split(".")[0] in PACKAGES and owner != src):
            found.append(f"{path}:{line}: {src} imports the private name {dst}")
    return found


def test_the_packages_follow_the_layering_rules() -> None:
    assert violations(import_edges(ROOT, PACKAGES)) == []


@pytest.mark.parametrize("importer, source, expected", [
    (("hil", "design", "x.py"), "from hil.config.run import RunConfig\n",
     "hil.design.x imports hil.config.run.RunConfig"),
    (("hil", "adaptive", "x.py"), "if TYPE_CHECKING:\n    from hil.realtime.loop import ControlLoop\n",
     "hil.adaptive.x imports hil.realtime.loop.ControlLoop"),
    (("drivers", "x.py"), "def f():\n    import hil.offline.sim\n", "drivers.x imports hil.offline.sim"),
    (("firmware_sim", "x.py"), "from hil import runner\n", "firmware_sim.x imports hil.realtime.runner"),
    (("hil", "loop.py"), "from hil.realtime.runner import _private\n", "private name hil.realtime.runner._private"),
    (("hil", "adaptive", "x.py"), "from ..cli import main\n",
     "hil.adaptive.x imports hil.cli.main"),
])
def test_each_rule_fails_on_a_deliberate_violation(tmp_path: Path, importer: tuple[str, ...],
                                                   source: str, expected: str) -> None:
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    path = tmp_path.joinpath(*importer)  # a file of the synthetic tree, not of the repo
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.parent / "__init__.py").touch()
    path.write_text(source)
    found = violations(import_edges(tmp_path, PACKAGES))
    assert any(expected in v for v in found), found
