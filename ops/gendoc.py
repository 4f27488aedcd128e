"""The command line of the generated docs (ops/gen_config_docs.py, ops/gen_cli_docs.py): write
the page, or with --check fail when the page on disk differs from what the code gives."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path


def main(render: Callable[[], str], out: Path, root: Path, script: str, doc: str) -> int:
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help=f"fail if {out.relative_to(root)} is out of date")
    args = ap.parse_args()
    text = render()
    if args.check:
        if not out.exists() or out.read_text() != text:
            print(f"{out.relative_to(root)} is stale: run python ops/{script}", file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print(f"wrote {out.relative_to(root)}")
    return 0
