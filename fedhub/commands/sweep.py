"""`fedhub sweep SPEC --out DIR`: run a sweep spec's trials (grid × seeds) and tabulate them.
`fedhub sweep SPEC --estimate`: what it would cost by the cost model (fedhub/study/cost.py)."""

from __future__ import annotations

import argparse
import os
import signal
import sys

HELP = "run a sweep (a YAML spec: base config, grid of dotted keys, seeds) into one results table"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="sweep spec YAML (configs/sweeps/*.yaml)")
    parser.add_argument("--out", default=None, help="sweep directory (trials/, results.csv ...)")
    parser.add_argument("--estimate", action="store_true",
                        help="print trials, CPU core-hours and the longest trial by the cost model "
                             "fitted on measured trials, and run nothing")
    parser.add_argument("--cores", type=int, default=None,
                        help="with --estimate: also the wall time on this many cores")
    parser.add_argument("--trial-timeout", type=float, default=None, metavar="S",
                        help="stop a trial after S seconds (after its round in flight): it fails")
    parser.add_argument("--trial-memory-mb", type=float, default=None, metavar="MB",
                        help="--engine ray: memory request per trial (default: the config's "
                             "estimate plus the interpreter's, +25 %%)")
    parser.add_argument("--ray-retries", type=int, default=2,
                        help="--engine ray: retries of a trial whose worker died (default 2)")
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
    if args.estimate:
        return _estimate(spec, args.cores)
    if args.out is None:
        return _fail("--out: required (the sweep directory), unless --estimate")
    if args.workers is not None and args.workers < 1:
        return _fail(f"--workers: got {args.workers}, need at least 1")
    if args.trial_timeout is not None and args.trial_timeout <= 0:
        return _fail(f"--trial-timeout: got {args.trial_timeout:g}, need a number of seconds > 0")
    if args.trial_memory_mb is not None and args.trial_memory_mb <= 0:
        return _fail(f"--trial-memory-mb: got {args.trial_memory_mb:g}, need MB > 0")
    if args.ray_retries < 0:
        return _fail(f"--ray-retries: got {args.ray_retries}, need 0 or more")
    if args.engine == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            return _fail("--engine ray needs Ray: pip install 'fedhub[ray]' (or pip install ray), "
                         "then start a cluster with `ray start --head` on the hosts")
        from fedhub.study import remote

        engine = remote.RayEngine(args.ray_address, timeout_s=args.trial_timeout,
                                 memory_mb=args.trial_memory_mb, retries=args.ray_retries)
    else:
        engine = sweep.LocalEngine(args.workers or os.cpu_count() or 1, timeout_s=args.trial_timeout)
    try:
        stats = sweep.run_sweep(spec, Path(args.out), engine, progress=not args.no_progress)
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up
        done = sum(1 for t in spec.trials() if sweep.read_result(Path(args.out), t) is not None)
        print(f"\nfedhub sweep: interrupted; {done} of {len(spec.trials())} trials have a result. "
              f"Run the same command again to go on (finished results are kept; the trials that "
              f"were in flight start again from their first round)", file=sys.stderr)
        return 130
    finally:
        getattr(engine, "close", lambda: None)()
    return 1 if stats["failed"] else 0


def _hms(s: float) -> str:
    h, rem = divmod(int(round(s)), 3600)
    return f"{h} h {rem // 60:02d} min" if h else f"{rem // 60} min {rem % 60:02d} s"


def _estimate(spec, cores: int | None) -> int:
    from fedhub.study import cost

    try:
        est = cost.estimate(spec)
    except (OSError, ValueError) as exc:
        return _fail(f"no cost model ({cost.MODEL_FILE}): {exc}")
    print(f"fedhub sweep: {spec.name}: {est['trials']} trials, {est['core_hours']:.1f} CPU "
          f"core-hours by the cost model")
    for world, d in sorted(est["worlds"].items()):
        print(f"  {world}: {d['trials']} trials, {d['core_hours']:.1f} core-hours")
    if est["longest"]:
        print(f"  longest trial: {est['longest']['trial']}, {_hms(est['longest']['cpu_s'])} of CPU")
    if est["unmodelled"]:
        print(f"  no coefficients for {', '.join(est['unmodelled'])}: "
              f"{est['trials'] - est['modelled']} trials not counted")
    if cores:
        # Longest first on `cores` workers: at least the total over cores, at least the longest.
        wall = max(est["core_hours"] * 3600 / cores, (est["longest"] or {}).get("cpu_s", 0.0))
        print(f"  on {cores} cores: at least {_hms(wall)} of wall time")
    m = est.get("measured") or {}
    if m:
        print(f"  model: {m.get('how', '')}")
    return 0
