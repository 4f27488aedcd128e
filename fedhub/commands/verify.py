"""`fedhub verify RUN_DIR [--json]`: check a run dir's invariants (fedhub.tools.verify); exit 1 if broken."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = "check a run dir: every round once, budget exact, experience log complete, no duplicates"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a run directory (runs/<name>)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from fedhub.journal import rundir
    from fedhub.tools import verify

    d = Path(args.run_dir)
    try:
        rundir.RunDir(d).require()
    except rundir.RunDirError as exc:
        print(f"fedhub verify: {exc}", file=sys.stderr)
        return 2
    rep = verify.verify(d)
    if args.json:
        print(json.dumps(rep.to_dict(), default=str))
    else:
        f = rep.facts
        if f.get("rounds_total") is None:  # not even its config could be read: only problems
            print(f"{d}: its config cannot be read, so nothing else was checked")
            for p in rep.problems:
                print(f"  PROBLEM: {p}")
            print(f"BROKEN: {len(rep.problems)} problem(s)")
            return 1
        log = (f"{f.get('transitions')} transitions logged, {f.get('transitions_duplicated')} "
               f"counted twice, {f.get('transitions_lost')} lost, {f.get('damaged_records')} "
               f"damaged records" if f.get("experience_log", True)
               else "no experience log (replay.log_experience: false), transitions not checked")
        print(f"{d}: {f.get('rounds')} of {f.get('rounds_total')} rounds, {f.get('clusters')} "
              f"clusters, B = {f.get('budget')}; {log}; "
              f"{f.get('faults_injected')} faults injected, {f.get('actor_deaths')} deaths, "
              f"{f.get('actor_restarts')} restarts; checkpoints {_checkpoints(f.get('checkpoints', []))}")
        for name in f.get("ignored", []):
            print(f"  note: {name} is not a checkpoint folder (round-<t>): ignored")
        for p in rep.problems:
            print(f"  PROBLEM: {p}")
        print("OK" if rep.ok else f"BROKEN: {len(rep.problems)} problem(s)")
    return 0 if rep.ok else 1


def _checkpoints(names: list[str]) -> str:
    """`round-000299 (after round 300)`: folders count from 0, the rounds said from 1."""
    from fedhub.journal import rundir

    out = []
    for name in names:
        try:
            out.append(f"{name} (after round {rundir.checkpoint_round(name) + 1})")
        except ValueError:
            out.append(name)
    return ", ".join(out) or "none"
