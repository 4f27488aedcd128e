"""The docs that are generated or enumerate the product stay true to the code."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from fedhub.config.files import builtin_configs

ROOT = Path(__file__).resolve().parents[1]


def test_cli_reference_doc_is_current():
    res = subprocess.run([sys.executable, "ops/gen_cli_docs.py", "--check"], capture_output=True,
                         text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr


def _readme_up_names() -> set[str]:
    row = next(line for line in (ROOT / "README.md").read_text().splitlines()
               if line.startswith("| `fedhub up CONFIG"))
    listed = re.search(r"`fedhub up --help` lists them: ([^)]*)\)", row)
    assert listed, "the README's `fedhub up` row no longer lists the built-in configs"
    return set(re.findall(r"`([a-z0-9_]+)`", listed.group(1)))


def test_readme_lists_every_builtin_config():
    assert _readme_up_names() == set(builtin_configs())


def test_the_api_doc_lists_every_builtin_config():
    line = next(x for x in (ROOT / "docs" / "api.md").read_text().split("\n\n")
                if "a built-in name (" in x)
    listed = re.search(r"a built-in name \(([^)]*)\)", line.replace("\n", " "))
    assert listed and set(re.findall(r"`([a-z0-9_]+)`", listed.group(1))) == set(builtin_configs())


def test_readme_lists_every_command():
    from fedhub import cli

    rows = {m.group(1) for m in re.finditer(r"^\| `fedhub ([a-z]+)", (ROOT / "README.md").read_text(),
                                            re.M)}
    assert set(cli.COMMANDS) <= rows, f"commands without a README row: {set(cli.COMMANDS) - rows}"
