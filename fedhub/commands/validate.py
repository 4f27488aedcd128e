"""`fedhub validate CONFIG [--set k=v ...]`: check a config against the schema, print it resolved."""

from __future__ import annotations

import argparse
import sys

HELP = "check a config file against the schema (exit 2 naming the bad field)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fedhub import configs  # the shipped configs, listed without the schema (fast --help)

    parser.add_argument("config", help="YAML config file, or a built-in name "
                        f"({', '.join(configs.names())})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field, e.g. --set protocol.K=32 (repeatable)")
    parser.add_argument("--quiet", "-q", action="store_true", help="print nothing when valid")


def run(args: argparse.Namespace) -> int:
    from fedhub import config

    try:
        cfg = config.load(args.config, args.overrides)
    except config.ConfigError as exc:
        print(f"fedhub validate: invalid config {args.config}: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        sys.stdout.write(config.dump(cfg))
        print(f"# {args.config}: valid", file=sys.stderr)
    return 0
