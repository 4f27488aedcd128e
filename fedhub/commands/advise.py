"""`fedhub advise DIR`: the Pareto front of success against learning energy, and a recommendation."""

from __future__ import annotations

import sys

HELP = "recommend a (K, b) setting from a sweep: Pareto front of success against energy"


def add_arguments(parser) -> None:
    parser.add_argument("dir", help="sweep directory (holds results.jsonl)")
    parser.add_argument("--energy-budget", type=float, default=None, metavar="J",
                        help="learning energy budget of the whole run, joules")
    parser.add_argument("--target", type=float, default=None, metavar="SR",
                        help="success-rate target in [0, 1]")
    parser.add_argument("--out", default=None, help="directory for pareto.png (default: DIR)")


def run(args) -> int:
    from fedhub.study.table import unusable

    if args.energy_budget is not None and not args.energy_budget > 0:
        print(f"fedhub advise: --energy-budget is joules > 0, got {args.energy_budget:g}",
              file=sys.stderr)
        return 2
    if args.target is not None and not 0.0 <= args.target <= 1.0:
        print(f"fedhub advise: --target is a success rate in [0, 1], got {args.target}",
              file=sys.stderr)
        return 2
    why = unusable(args.dir)
    if why is not None:
        print(f"fedhub advise: {why[1]}", file=sys.stderr)
        return why[0]
    from fedhub.study.advise import advise, table

    res = advise(args.dir, args.energy_budget, args.target, out=args.out or args.dir)
    print(table(res))
    print(f"fedhub advise: figure {res['figure']}")
    return 0
