"""The package map of docs/internals.md, enforced: every fedhub import in fedhub/ and actors/
(at module level and inside functions) points where the map allows."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: What each package or module may import from fedhub (docs/internals.md, "The map").
#: Missing here (commands, cli, the top-level package): may import anything.
MAY_IMPORT: dict[str, set[str]] = {
    "runtime": set(),
    "envs": set(),
    "rl": set(),
    "scheduler": set(),
    "energy": set(),
    "metrics": set(),
    "explog": set(),
    "experience": {"explog"},
    "rundir": set(),
    "config": {"rl", "envs", "energy"},
    "actors": {"runtime", "envs", "rl", "scheduler", "energy", "metrics", "experience", "rundir",
               "config"},
    "chaos": set(),
    "verify": {"config", "rundir", "experience", "explog", "metrics"},
    "run": {"config", "rundir", "runtime", "actors", "chaos"},
    "tracking": {"config"},
    "policy_io": {"envs", "rl", "metrics", "rundir"},
    "study": {"config", "metrics", "run", "rundir"},
    "monitor": {"rundir"},
    "plot": {"rundir"},
    "api": {"config", "run", "tracking"},
}


def _unit_of_file(path: Path) -> str:
    rel = path.relative_to(ROOT)
    if rel.parts[0] == "actors":
        return "actors"
    return rel.parts[1].removesuffix(".py")  # fedhub/<unit>.py or fedhub/<unit>/...


def _unit_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "fedhub" or len(parts) == 1:
        return None
    return parts[1]


def fedhub_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported unit) of every absolute fedhub import in `path`, wherever it stands."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            if node.module == "fedhub":
                out += [(node.lineno, a.name) for a in node.names]
            elif (unit := _unit_of_module(node.module)) is not None:
                out.append((node.lineno, unit))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, u) for a in node.names if (u := _unit_of_module(a.name))]
    return out


def violations(files) -> list[str]:
    bad = []
    for path in files:
        unit = _unit_of_file(path)
        allowed = MAY_IMPORT.get(unit)
        if allowed is None:
            continue
        for line, target in fedhub_imports(path):
            if target != unit and target in MAY_IMPORT and target not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {unit} imports {target}")
    return bad


def test_imports_follow_the_map():
    # Prepare
    files = sorted([*(ROOT / "fedhub").rglob("*.py"), *(ROOT / "actors").rglob("*.py")])
    # Execute
    bad = violations(files)
    # Assert
    assert len(files) > 50
    assert bad == []


def test_the_check_sees_imports_inside_functions(tmp_path, monkeypatch):
    # Prepare: a metrics module that imports the runtime inside a function (negative control)
    pkg = tmp_path / "fedhub"
    pkg.mkdir()
    bad = pkg / "metrics.py"
    bad.write_text("def f():\n    from fedhub.runtime import gather\n    return gather\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    # Execute / Assert
    assert violations([bad]) == ["fedhub/metrics.py:2: metrics imports runtime"]
