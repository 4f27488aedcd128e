"""The package map of docs/internals.md, enforced: every fedhub import in fedhub/ and actors/
(at module level and inside functions) points where the map allows."""

from __future__ import annotations

import ast
from pathlib import Path

from support import ROOT  # a module global: the negative controls monkeypatch it

#: The packages that group modules of one layer: a unit there is `package.module`.
GROUPS = {"protocol", "journal", "job", "tools"}
JOURNAL = {"journal.generations", "journal.explog", "journal.experience", "journal.rundir"}
PROTOCOL = {"protocol.names", "protocol.rules", "protocol.scheduler", "protocol.energy",
            "protocol.metrics"}

#: What each unit may import from fedhub (docs/internals.md, "The map").
#: Missing here (commands, cli, the top-level package): may import anything.
MAY_IMPORT: dict[str, set[str]] = {
    "runtime": set(),
    "envs": set(),
    "rl": set(),
    "protocol.names": set(),
    "protocol.rules": set(),
    "protocol.scheduler": {"protocol.rules"},
    "protocol.energy": {"protocol.names", "configs"},  # configs.load_yaml: its profile files
    "protocol.metrics": set(),
    "journal.generations": {"runtime"},  # runtime.runlog.naming_errors: an I/O error names its file
    "journal.explog": {"journal.generations"},
    "journal.experience": {"journal.explog", "journal.generations", "journal.rundir"},
    # RunDir.config(): a typed Config; runtime: its files' names
    "journal.rundir": {"config", "runtime", "protocol.names", "journal.generations"},
    "configs": set(),  # the shipped YAML files (package data) and `names()` listing them
    "config": {"rl", "envs", "protocol.energy", "protocol.rules", "configs"},
    "actors": {"runtime", "envs", "rl", "config", *PROTOCOL, *JOURNAL},
    "job.chaos": set(),
    "job.signals": set(),
    "tools.verify": {"config", "protocol.metrics", *JOURNAL},
    "tools.crashpoints": {"config", "journal.generations", "journal.explog", "job.driver",
                          "tools.verify"},
    "job.driver": {"config", "journal.rundir", "runtime", "actors", "job.chaos", "job.signals",
                   "journal.generations"},  # the crash points of its rows
    "job.tracking": {"config", "protocol.names"},
    "job.prepare": {"config", "runtime", "journal.rundir", "job.driver", "job.chaos",
                    "job.tracking"},
    "tools.policies": {"envs", "rl", "protocol.metrics", "journal.rundir"},
    "study": {"config", "envs", "protocol.metrics", "protocol.names", "job.driver", "job.prepare",
              "journal.rundir"},
    "monitor": {"journal.rundir"},
    "tools.plot": {"journal.rundir", "configs", "envs"},  # a run's world, from its config.yaml
    "job.trainer": {"config", "job.driver", "job.prepare", "job.tracking", "tools.policies",
                    "journal.rundir"},
    "api": {"config", "job.driver", "job.tracking", "job.prepare", "job.trainer"},
}

#: Units installed under fedhub from top-level folders of the repository (pyproject's package-dir).
OUTSIDE = ("actors", "configs")

#: The package root holds only entry points (issue 18): everything else lives in a layer package.
ROOT_MODULES = {"__init__.py", "__main__.py", "cli.py", "api.py"}


def _unit(parts: list[str]) -> str:
    if parts[0] in GROUPS and len(parts) > 1:
        return f"{parts[0]}.{parts[1]}"
    return parts[0]


def _unit_of_file(path: Path) -> str:
    rel = path.relative_to(ROOT)
    if rel.parts[0] in OUTSIDE:
        return rel.parts[0]
    parts = [p.removesuffix(".py") for p in rel.parts[1:]]  # fedhub/<unit>.py or fedhub/<unit>/...
    if len(parts) > 1 and parts[-1] == "__init__":
        parts = parts[:-1]
    return _unit(parts)


def _unit_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "fedhub" or len(parts) == 1:
        return None
    return _unit(parts[1:])


def fedhub_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported unit) of every absolute fedhub import in `path`, wherever it stands."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            if node.module == "fedhub":
                out += [(node.lineno, a.name) for a in node.names]
            elif node.module.removeprefix("fedhub.") in GROUPS:  # from fedhub.protocol import metrics
                group = node.module.removeprefix("fedhub.")
                out += [(node.lineno, f"{group}.{a.name}") for a in node.names]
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
    files = sorted([*(ROOT / "fedhub").rglob("*.py"), *(ROOT / "actors").rglob("*.py"),
                    *(ROOT / "configs").rglob("*.py")])
    # Execute
    bad = violations(files)
    # Assert
    assert len(files) > 50
    assert bad == []


def test_the_check_sees_imports_inside_functions(tmp_path, monkeypatch):
    # Prepare: a metrics module that imports the runtime inside a function (negative control)
    pkg = tmp_path / "fedhub"
    (pkg / "protocol").mkdir(parents=True)
    bad = pkg / "protocol" / "metrics.py"
    bad.write_text("def f():\n    from fedhub.runtime import gather\n    from fedhub.journal import rundir\n"
                   "    return gather, rundir\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    # Execute / Assert
    assert violations([bad]) == [
        "fedhub/protocol/metrics.py:2: protocol.metrics imports runtime",
        "fedhub/protocol/metrics.py:3: protocol.metrics imports journal.rundir",
    ]


def test_the_package_root_holds_only_entry_points():
    # Prepare / Execute
    modules = {p.name for p in (ROOT / "fedhub").glob("*.py")}
    # Assert
    assert modules == ROOT_MODULES


def test_every_unit_of_the_map_exists():
    # Prepare: a unit of the map that names no module would make its rows vacuous
    def exists(unit: str) -> bool:
        base = ROOT / (unit if unit in OUTSIDE else "fedhub")
        rel = [] if unit in OUTSIDE else unit.split(".")
        path = base.joinpath(*rel)
        return path.is_dir() or path.with_suffix(".py").is_file()
    # Execute / Assert
    assert [u for u in MAY_IMPORT if not exists(u)] == []
