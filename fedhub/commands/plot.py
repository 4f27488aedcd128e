"""`fedhub plot RUN_DIR [RUN_DIR ...] [--out DIR]`: PNG figures of a run's success (against the
reference controllers), UCR and energy; several run dirs (e.g. seeds) give mean ± std bands."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "write PNG figures of a run or several (success vs the reference controllers, UCR, energy split)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fedhub.tools.plot import MAX_DPI  # (matplotlib is imported when plotting only)

    parser.add_argument("run_dir", metavar="RUN_DIR", nargs="+",
                        help="a run directory (runs/<name>); several (e.g. seeds): bands")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output directory (default RUN_DIR/figures; needed with several runs)")
    parser.add_argument("--dpi", type=int, default=120,
                        help=f"resolution of the PNGs, 1 to {MAX_DPI} (default 120)")


def run(args: argparse.Namespace) -> int:
    from fedhub.tools import plot

    if len(args.run_dir) > 1 and args.out is None:
        print("fedhub plot: with several run dirs, say where the figures go: --out DIR",
              file=sys.stderr)
        return 2
    try:
        plot.check_dpi(args.dpi, "--dpi")
        paths = plot.plot_runs(args.run_dir, args.out or Path(args.run_dir[0]) / "figures",
                               dpi=args.dpi)
    except plot.PlotError as exc:
        print(f"fedhub plot: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    if len(args.run_dir) == 1 and plot.builtin_world(args.run_dir[0]) \
            and _has_checkpoint(args.run_dir[0]):  # what `fedhub render --policy` flies
        print(f"an episode of its policy as a film: fedhub render --policy {args.run_dir[0]} "
              f"--out {paths[0].parent / 'episode.gif'}", file=sys.stderr)  # stdout: the paths
    return 0


def _has_checkpoint(run_dir: str) -> bool:
    from fedhub.tools import policies

    try:
        policies.checkpoint_dir(run_dir)
    except policies.PolicyError:
        return False
    return True
