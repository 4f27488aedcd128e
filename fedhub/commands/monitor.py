"""`fedhub monitor RUN_DIR [--once]`: attach read-only to a running or finished job.

A run dir that has no round yet, or (live, on a terminal) does not exist yet, shows WAITING
(docs/monitor.md, "States"); a path that cannot become one (a file, or a folder of other things,
such as `runs/` itself) exits 2, as `fedhub verify` and `fedhub ps RUN_DIR` do.
"""

from __future__ import annotations

import argparse
import sys

HELP = "watch a running or finished job (read-only; q or Ctrl-C exits, the job keeps running)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="the job's run directory (runs/<name>)")
    parser.add_argument("--once", action="store_true",
                        help="print one frame and exit (also the behaviour without a terminal)")
    parser.add_argument("--refresh", type=float, default=4.0, metavar="HZ",
                        help="refreshes per second of the live view (default 4)")
    parser.add_argument("--width", type=int, default=None,
                        help="render width for --once (default: the terminal's)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console

    from fedhub import monitor

    run_dir = Path(args.run_dir)
    live = not args.once and sys.stdout.isatty()
    why = not_a_run_dir(run_dir, waiting=live)
    if why is not None:
        print(f"fedhub monitor: {why}", file=sys.stderr)
        return 2
    if not args.refresh > 0:
        print(f"fedhub monitor: --refresh must be > 0 refreshes per second, got {args.refresh:g}",
              file=sys.stderr)
        return 2
    if args.width is not None and args.width < 1:
        print(f"fedhub monitor: --width must be a positive number of columns, got {args.width}",
              file=sys.stderr)
        return 2
    console = Console(width=args.width) if args.width else Console()
    mon = monitor.Monitor(run_dir, console=console, refresh_per_second=args.refresh)
    if not live:
        console.print(mon.snapshot())
        return 0
    health = monitor.watch(mon)
    # Back on the normal screen: say where the job stands.
    console.print(mon.final_lines())
    if health.status == "running":
        console.print("[dim]monitor detached; the job keeps running[/dim]")
    return 0


def not_a_run_dir(path, waiting: bool = False) -> str | None:
    """Why `path` is no run dir to monitor, or None. A run dir just being made (empty, or only
    hidden entries: its lock, a file being written) is one, it shows WAITING, and with `waiting`
    (the live view) so is a path that does not exist yet. A folder holding none of a run's
    files but something else is not."""
    from fedhub.journal import rundir

    if not path.exists():
        return None if waiting else f"no such run dir: {path}"
    if not path.is_dir():
        return f"{path} is a file, not a run dir"
    run_files = (rundir.CONFIG, rundir.EVENTS, rundir.METRICS, rundir.ACTORS, rundir.SUMMARY)
    if any((path / name).exists() for name in run_files):
        return None
    if all(p.name.startswith(".") for p in path.iterdir()):
        return None  # made by `fedhub up`, its config not written yet (its lock, temporary files)
    from fedhub.commands.ps import find_runs

    runs = [p.name for p in find_runs(path)]
    hint = (f"; it holds runs ({', '.join(runs[:5])}{', ...' if len(runs) > 5 else ''}): "
            f"fedhub monitor {path / runs[0]}" if runs else "")
    return f"{path} is not a run dir (no {rundir.CONFIG}, {rundir.EVENTS} or {rundir.METRICS}){hint}"
