"""The `fedhub` command line: one module per subcommand under `fedhub/commands/`.

Each command module defines `HELP` (one line), `add_arguments(parser)` and `run(args) -> int`.
Modules import their heavy dependencies inside `run`, so `fedhub --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fedhub import __version__

# Order is the order shown by `fedhub --help`.
COMMANDS = ("up", "monitor", "ps", "init", "validate", "schema", "plot", "render", "export", "eval",
            "verify", "chaos", "sweep", "report", "advise", "keys")


def _load(name: str):
    return importlib.import_module(f"fedhub.commands.{name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fedhub",
        description="Experience-constrained hierarchical federated RL for UAV teams.",
    )
    parser.add_argument("--version", action="version", version=f"fedhub {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = _load(name)
        except ModuleNotFoundError as exc:
            if exc.name != f"fedhub.commands.{name}":
                raise
            continue  # command not built yet
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
