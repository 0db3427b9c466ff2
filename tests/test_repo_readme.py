"""The README stays true: its two commands are what CI runs, and every ``hil`` command line it
shows names a real subcommand and real options."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")

DEMO = "python3 -m venv .venv && .venv/bin/pip install -q -e . && .venv/bin/hil demo"
TESTS = ("python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]' && "
         ".venv/bin/python -m pytest -q")


def test_the_two_commands_are_there_and_ci_runs_the_second() -> None:
    blocks = re.findall(r"```sh\n(.*?)```", README, re.S)
    assert DEMO in blocks[0] and TESTS in blocks[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -q -e '.[test]'" in ci
    assert "run_in_group .venv/bin/python -m pytest -q " in ci


def _hil_command_lines() -> list[str]:
    """``hil ...`` as the README shows them: code spans, shell blocks, ``$ hil`` examples."""
    found = []
    candidates = re.findall(r"`([^`\n]+)`", README)
    for block in re.findall(r"```(?:sh)?\n(.*?)```", README, re.S):
        candidates += block.splitlines()
    for text in candidates:
        text = text.split("#", 1)[0].strip().removeprefix("$ ")
        for part in text.split("&&"):
            part = part.strip().removeprefix(".venv/bin/")
            if part.startswith("hil ") or part == "hil":
                found.append(part)
    return found


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _check(line: str) -> list[str]:
    """Problems with one README command line (unknown subcommand or option)."""
    # "[--rrd FILE | --spawn]" and "pty\|socketcand": keep the words, drop the grammar
    cleaned = re.sub(r"\\\||[\[\]|]", " ", line)
    try:
        tokens = shlex.split(cleaned)
    except ValueError:
        tokens = cleaned.split()
    parser = build_parser()
    path = ["hil"]
    for tok in tokens[1:]:
        subs = _subparsers(parser)
        if tok.startswith("-") or not subs:
            break
        if tok in subs:
            parser = subs[tok]
            path.append(tok)
        elif tok.isupper() or tok.endswith((".toml", "...")) or tok == "...":
            break  # a placeholder (CONFIG.toml) or an ellipsis
        else:
            return [f"{' '.join(path)}: no subcommand {tok!r}"]
    known = {s for a in parser._actions for s in a.option_strings}
    known |= {s for a in build_parser()._actions for s in a.option_strings}
    return [f"{' '.join(path)}: no option {t}" for t in tokens
            if t.startswith("-") and t.split("=")[0] not in known and t != "-"]


def test_readme_shows_hil_command_lines() -> None:
    lines = _hil_command_lines()
    assert len(lines) > 15
    assert any(ln.startswith("hil run ") and "--host" in ln for ln in lines)


@pytest.mark.parametrize("line", sorted(set(_hil_command_lines())))
def test_every_hil_command_line_is_real(line: str) -> None:
    assert not _check(line), _check(line)


def test_the_checker_catches_a_wrong_option() -> None:
    assert _check("hil run CONFIG.toml --hots 127.0.0.1") == ["hil run: no option --hots"]
    assert _check("hil emulte --transport pty") == ["hil: no subcommand 'emulte'"]
    assert not _check("hil design limiting-zeros --relative-degree 3 --n 3")
