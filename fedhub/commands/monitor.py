"""`fedhub monitor RUN_DIR [--once]`: attach read-only to a running or finished job."""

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
    if not live and not run_dir.is_dir():
        print(f"fedhub monitor: no such run dir: {run_dir}", file=sys.stderr)
        return 2
    if args.refresh <= 0:
        print("fedhub monitor: --refresh must be > 0", file=sys.stderr)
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
