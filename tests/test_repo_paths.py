"""A clone of the repository stands alone: every file its text names is in the clone.

Scanned: every ``*.md``, ``*.py``, ``*.toml``, ``*.dbc`` and ``*.eds`` file and ``.ci/run``
(build output, virtual environments and ``out/`` excluded). Checked:

- every relative path with a directory part and a file extension (``drivers/PROTOCOL.md``,
  ``../docs/architecture.md``) resolves, against the naming file's directory or the repository
  root;
- every ``*.md`` file named without a directory resolves the same way, or is the only file of
  that name in the repository (``PROTOCOL.md`` for ``drivers/PROTOCOL.md``);
- a path into an installed dependency (``can/interfaces/slcan.py``) names a file of it;
- an anchor (``docs/architecture.md#timing-model``) names a heading that exists in that file
  (GitHub's anchor rule);
- no text names the files a clone does not have (the design notes and papers the project was
  started from live outside it).

Generated output (``out/...``, git-ignored) is not part of a clone and may be named.
"""

from __future__ import annotations

import importlib.util
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCANNED_SUFFIXES = {".md", ".py", ".toml", ".dbc", ".eds"}
SKIP_DIRS = {".git", ".venv", "venv", "out", "build", "dist", "node_modules", "__pycache__"}
EXTENSIONS = "py|md|toml|dbc|eds|txt|csv|json|sh|cfg|ini|yml|yaml"

#: A relative path with at least one directory part, not inside a URL or an absolute path.
PATH_RE = re.compile(
    rf"(?<![\w/.:~$-])((?:\.\.?/)*(?:[\w.-]+/)+[\w.-]+\.(?:{EXTENSIONS}))(?:#([\w%-]+))?(?![\w/])"
)
#: Files that tools write into the git-ignored ``out/``.
GENERATED = {"results.md", "robustness.md", "commissioned.md"}  # tools/reproduce_papers.py,
# tools/robustness.py (and its --commissioned)
#: A bare markdown file name (optionally with an anchor).
BARE_MD_RE = re.compile(r"(?<![\w/.:~$-])([\w-]+\.md)(?:#([\w%-]+))?(?![\w/])")
#: Names of files outside the repository that must never be cited.
#: (Spelled in pieces so that this file does not name them itself.)
FORBIDDEN = tuple(a + b for a, b in (("../", "shared"), ("DESIGN", ".md"), ("COMMON", ".md"),
                                      ("STYLE", ".md")))


def _scanned_files() -> list[Path]:
    out: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [
            d for d in dirnames
            if (d not in SKIP_DIRS and not d.endswith(".egg-info") and not d.startswith("."))
            or d == ".ci"
        ]
        for name in filenames:
            p = Path(dirpath) / name
            if p.suffix in SCANNED_SUFFIXES or p.relative_to(ROOT).as_posix() == ".ci/run":
                out.append(p)
    return sorted(out)


FILES = _scanned_files()


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


def _slug(heading: str) -> str:
    """GitHub's anchor for a markdown heading: lower case, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    anchors = set()
    in_code = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and line.startswith("#"):
            anchors.add(_slug(line.lstrip("#")))
    return anchors


BASENAMES: dict[str, list[Path]] = {}
for _p in FILES:
    BASENAMES.setdefault(_p.name, []).append(_p)


def _dependency_file(name: str) -> Path | None:
    """``can/interfaces/slcan.py`` -> that file of the installed ``can`` package, if it exists."""
    top = name.split("/", 1)[0]
    if not top.isidentifier() or (ROOT / top).exists():
        return None
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        candidate = Path(location).parent / name
        if candidate.is_file():
            return candidate
    return None


def _resolve(name: str, source: Path) -> Path | None:
    for base in (source.parent, ROOT):
        candidate = (base / name).resolve()
        if candidate.is_file() and candidate.is_relative_to(ROOT):
            return candidate
    if "/" not in name and len(BASENAMES.get(name, [])) == 1:
        return BASENAMES[name][0]
    return _dependency_file(name)


def _references(source: Path) -> list[tuple[str, str | None]]:
    text = source.read_text(encoding="utf-8", errors="replace")
    refs = [(m.group(1), m.group(2)) for m in PATH_RE.finditer(text)]
    refs += [(m.group(1), m.group(2)) for m in BARE_MD_RE.finditer(text)]
    return refs


def test_scan_covers_the_repository() -> None:
    names = {_rel(p) for p in FILES}
    # the scan sees the files that cite others the most (a broken walk would pass vacuously)
    assert {"README.md", "drivers/PROTOCOL.md", "docs/architecture.md", "docs/papers.md",
            "hil/config/run.py", "hil/data/demo.toml", ".ci/run",
            "tests/test_repo_paths.py"} <= names
    assert any(n.startswith("examples/") for n in names)


@pytest.mark.parametrize("source", FILES, ids=_rel)
def test_named_files_resolve_inside_the_repo(source: Path) -> None:
    bad = []
    for name, anchor in _references(source):
        if name.startswith("out/") or "/out/" in name or name in GENERATED:
            continue  # generated, git-ignored output (tools/reproduce_papers.py)
        target = _resolve(name, source)
        if target is None:
            bad.append(f"{name}: no such file in the repository")
        elif (anchor is not None and target.suffix == ".md" and target.is_relative_to(ROOT)
              and anchor not in _anchors(target)):
            bad.append(f"{name}#{anchor}: no such heading in {_rel(target)}")
    assert not bad, f"{_rel(source)} names files a clone lacks:\n  " + "\n  ".join(bad)


@pytest.mark.parametrize("source", FILES, ids=_rel)
def test_no_reference_outside_the_repo(source: Path) -> None:
    text = source.read_text(encoding="utf-8", errors="replace")
    found = [name for name in FORBIDDEN if name in text]
    assert not found, f"{_rel(source)} cites {found}, which a clone does not have"


def test_the_checker_catches_a_missing_file(tmp_path: Path) -> None:
    """The regexes find the forms the repo uses (a guard against a checker that finds nothing)."""
    text = (
        "see [arch](../docs/architecture.md#timing-model), `drivers/PROTOCOL.md`, "
        "README.md, examples/sogo_with_filter.toml and https://example.org/x/y.md"
    )
    found = [m.group(1) for m in PATH_RE.finditer(text)]
    assert found == ["../docs/architecture.md", "drivers/PROTOCOL.md",
                     "examples/sogo_with_filter.toml"]
    assert next(m.group(2) for m in PATH_RE.finditer(text)) == "timing-model"
    assert [m.group(1) for m in BARE_MD_RE.finditer(text)] == ["README.md"]
    assert _slug("Units of δ and P(0)") == "units-of-δ-and-p0"
