"""`fedhub sweep SPEC --out DIR`: run a sweep spec's trials (grid × seeds) and tabulate them."""

from __future__ import annotations

import argparse
import os
import sys

HELP = "run a sweep (a YAML spec: base config, grid of dotted keys, seeds) into one results table"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="sweep spec YAML (configs/sweeps/*.yaml)")
    parser.add_argument("--out", required=True, help="sweep directory (trials/, results.csv ...)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel trials in local mode (default: one per core)")
    parser.add_argument("--engine", choices=("local", "ray"), default="local",
                        help="local worker processes, or tasks on an existing Ray cluster")
    parser.add_argument("--ray-address", default=None,
                        help="Ray cluster address for --engine ray (default: auto)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _fail(msg: str) -> int:
    print(f"fedhub sweep: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fedhub.study import spec as spec_mod
    from fedhub.study import sweep

    try:
        spec = spec_mod.load_spec(args.spec)
    except spec_mod.SpecError as exc:
        return _fail(str(exc))
    if args.workers is not None and args.workers < 1:
        return _fail(f"--workers: got {args.workers}, need at least 1")
    if args.engine == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            return _fail("--engine ray needs Ray: pip install 'fedhub[ray]' (or pip install ray), "
                         "then start a cluster with `ray start --head` on the hosts")
        engine = sweep.RayEngine(args.ray_address)
    else:
        engine = sweep.LocalEngine(args.workers or os.cpu_count() or 1)
    stats = sweep.run_sweep(spec, Path(args.out), engine, progress=not args.no_progress)
    return 1 if stats["failed"] else 0
