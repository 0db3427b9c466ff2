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

#: The wings of ``hil`` above the math, lowest first (docs/architecture.md): a wing imports
#: only the wings before it in this list, never one after it.
WINGS = ("hil.config", "hil.build", "hil.telemetry", "hil.realtime", "hil.offline",
         "hil.multiaxis", "hil.batch", "hil.sweep", "hil.cli")

#: Everything that runs things or reads a run file: the math layers below must not import them.
RUN_WINGS = WINGS

#: (importer prefix, banned prefixes, why)
RULES: list[tuple[str, tuple[str, ...], str]] = [
    ("hil.design", ("firmware_sim", "drivers", "hil.adaptive", "hil.reference", *RUN_WINGS),
     "the design math depends on numpy/scipy only"),
    ("hil.adaptive", ("firmware_sim", "drivers.client", "drivers.cia402", "hil.reference",
                      *RUN_WINGS),
     "a control law knows no drive, no bus, no run and no configuration file"),
    ("hil.reference", ("firmware_sim", "drivers", "hil.adaptive", *RUN_WINGS),
     "a reference is a signal, nothing more"),
    ("drivers", ("hil", "firmware_sim"), "the drive protocols are a library of their own"),
    ("firmware_sim", ("hil", "drivers.client", "drivers.cia402.client", "drivers.link"),
     "the emulated drive knows nothing of the host"),
    *[(wing, WINGS[i + 1:], f"{wing} is below {', '.join(WINGS[i + 1:])}")
      for i, wing in enumerate(WINGS[:-1])],
    ("hil.telemetry", ("hil.config", "hil.build"), "telemetry records what it is given"),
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
    (("hil", "adaptive", "x.py"),
     "if TYPE_CHECKING:\n    from hil.realtime.loop import ControlLoop\n",
     "hil.adaptive.x imports hil.realtime.loop.ControlLoop"),
    (("hil", "adaptive", "x.py"), "from firmware_sim.motor import DMB1045\n",
     "hil.adaptive.x imports firmware_sim.motor.DMB1045"),
    (("drivers", "x.py"), "def f():\n    import hil.offline.sim\n",
     "drivers.x imports hil.offline.sim"),
    (("firmware_sim", "x.py"), "from hil import realtime\n", "firmware_sim.x imports hil.realtime"),
    (("firmware_sim", "x.py"), "from drivers.cia402.client import Cia402Client\n",
     "firmware_sim.x imports drivers.cia402.client.Cia402Client"),
    (("hil", "config", "x.py"), "from hil.build.law import build_law\n",
     "hil.config.x imports hil.build.law.build_law"),
    (("hil", "realtime", "x.py"), "def f():\n    from hil.offline.sim import simulate\n",
     "hil.realtime.x imports hil.offline.sim.simulate"),
    (("hil", "offline", "x.py"), "from hil.batch import simulate\n",
     "hil.offline.x imports hil.batch.simulate"),
    (("hil", "realtime", "loop.py"), "from hil.realtime.runner import _private\n",
     "private name hil.realtime.runner._private"),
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


def modules(root: Path, packages: Iterable[str]) -> set[str]:
    return {_module(p, root) for pkg in packages for p in (root / pkg).rglob("*.py")}


def import_circles(root: Path, packages: Iterable[str]) -> list[list[str]]:
    """Every strongly connected set of two or more modules in the import graph.

    An edge goes from a module to the module it imports a name from (``from a.b import c``
    is an edge to ``a.b.c`` if that is a module, else to ``a.b``). A package's ``__init__``
    importing its own submodules, and a submodule importing its package, do not count: the
    package is not a module of its own here.
    """
    mods = modules(root, packages)
    graph: dict[str, set[str]] = {}
    for src, dst, _path, _line in import_edges(root, packages):
        t = dst
        while t and t not in mods:
            t = t.rpartition(".")[0]
        if t and t != src and not _under(src, t) and not _under(t, src):
            graph.setdefault(src, set()).add(t)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(mods):
        if v not in index:
            visit(v)
    return circles


def test_there_are_no_import_circles() -> None:
    assert import_circles(ROOT, PACKAGES) == []


def test_an_import_circle_is_found(tmp_path: Path) -> None:
    (tmp_path / "hil" / "w").mkdir(parents=True)
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "hil" / "w" / "__init__.py").write_text("")
    (tmp_path / "hil" / "w" / "a.py").write_text("from hil.w.b import x\n")
    (tmp_path / "hil" / "w" / "b.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from hil.w.c import y\n")
    (tmp_path / "hil" / "w" / "c.py").write_text("def f():\n    from hil.w import a\n")
    assert import_circles(tmp_path, PACKAGES) == [["hil.w.a", "hil.w.b", "hil.w.c"]]
