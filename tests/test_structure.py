"""The house's size and privacy rules (issue 18), enforced on fedhub/ and actors/: no file over
500 lines, no function over 80 lines, no private name of one fedhub module used from another
(tests and ops/ included: what they need is public)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from support import ROOT  # a module global: the negative controls monkeypatch it

MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80

#: Known violations being worked off (line numbers left out): each entry must still be a
#: violation (a test says so when one is fixed), so the list only shrinks.
ALLOWED: set[str] = set()


def _key(violation: str) -> str:
    """A violation without its line number and size (those move with every edit)."""
    return re.sub(r"( is| :)? ?\d+ lines$", " too long", re.sub(r":\d+:", ":", violation))


def _sources(*tops: str) -> list[Path]:
    return sorted(p for top in tops for p in (ROOT / top).rglob("*.py"))


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "actors":
        parts = ["fedhub", *parts]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def size_violations(files) -> list[str]:
    out = []
    for path in files:
        src = path.read_text(encoding="utf-8")
        rel = path.relative_to(ROOT)
        if (n := src.count("\n")) > MAX_FILE_LINES:
            out.append(f"{rel}: {n} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    out.append(f"{rel}:{node.lineno}: {node.name}() is {length} lines")
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def privacy_violations(files) -> list[str]:
    """A private name reached across a module boundary: `from fedhub.x import _y`, or `m._y`
    where `m` was imported as a fedhub module other than the file's own."""
    out = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"))
        own = _module_name(path) if path.is_relative_to(ROOT / "fedhub") or \
            path.is_relative_to(ROOT / "actors") else None
        modules: dict[str, str] = {}  # local name -> fedhub module
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and not node.level \
                    and node.module.startswith("fedhub"):
                for a in node.names:
                    if _private(a.name) and node.module != own:
                        out.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports "
                                   f"{node.module}.{a.name}")
                    modules[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("fedhub"):
                        modules[a.asname or a.name.split(".")[0]] = a.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr) \
                    and isinstance(node.value, ast.Name) and node.value.id in modules \
                    and modules[node.value.id] != own:
                out.append(f"{path.relative_to(ROOT)}:{node.lineno}: uses "
                           f"{modules[node.value.id]}.{node.attr}")
    return out


@pytest.fixture(scope="module")
def violations() -> dict[str, set[str]]:
    """The live violations of the real tree, found once for the three tests below (parsing
    every file twice more was most of their time)."""
    files = _sources("fedhub", "actors")
    assert len(files) > 50
    return {"size": {_key(v) for v in size_violations(files)},
            "privacy": {_key(v) for v in privacy_violations(_sources("fedhub", "actors", "tests",
                                                                     "ops"))}}


def test_no_file_or_function_is_too_long(violations):
    # Prepare / Execute: every file of fedhub/ and actors/ (the fixture)
    bad = violations["size"]
    # Assert
    assert sorted(bad - ALLOWED) == []


def test_no_private_name_crosses_a_module(violations):
    # Prepare / Execute: fedhub/, actors/, tests/ and ops/ (the fixture)
    bad = violations["privacy"]
    # Assert
    assert sorted(bad - ALLOWED) == []


def test_the_allowances_are_still_needed(violations):
    # Prepare / Execute: every allowance must name a live violation, so the list only shrinks
    live = violations["size"] | violations["privacy"]
    # Assert
    assert sorted(ALLOWED - live) == []


def test_the_checks_see_what_they_forbid(tmp_path, monkeypatch):
    # Prepare: a module with a long function and a private import (negative control)
    pkg = tmp_path / "fedhub"
    pkg.mkdir()
    bad = pkg / "m.py"
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    bad.write_text("from fedhub.other import _hidden\nfrom fedhub import other\n"
                   f"def long():\n{body}\n    return other._secret\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    # Execute
    sizes, privacy = size_violations([bad]), privacy_violations([bad])
    # Assert
    assert sizes == [f"fedhub/m.py:3: long() is {MAX_FUNCTION_LINES + 2} lines"]
    assert privacy == ["fedhub/m.py:1: imports fedhub.other._hidden",
                       f"fedhub/m.py:{MAX_FUNCTION_LINES + 4}: uses fedhub.other._secret"]
