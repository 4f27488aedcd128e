"""`fedhub report DIR --out OUT`: the paper's findings tested on a sweep (each with its test, n,
effect and bootstrap CI, p, power and verdict), the Spearman table and the figures."""

from __future__ import annotations

import sys

HELP = "write a sweep's report: the paper's findings tested (verdict, p, CI, power), figures"


def add_arguments(parser) -> None:
    parser.add_argument("dir", help="sweep directory (holds results.jsonl)")
    parser.add_argument("--out", required=True, help="report directory (report.md, *.png)")


def run(args) -> int:
    from pathlib import Path

    from fedhub.study.table import unusable

    why = unusable(args.dir)
    if why is not None:
        print(f"fedhub report: {why[1]}", file=sys.stderr)
        return why[0]
    from fedhub.study.report import build_report

    res = build_report(args.dir, args.out)
    for f in res["findings"]:
        print(f"{f['verdict']:>15}  {f['world']:8} {f['regime']}: {f['paper']}: {f['measured']}")
    print(f"fedhub report: {Path(args.out) / 'report.md'} and {len(res['figures'])} figures")
    return 0
