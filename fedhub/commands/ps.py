"""`fedhub ps RUN_DIR [--json]`: the actor table of a run (from its live actors.json)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HELP = "show a run's actors: name, role, cluster, pid, state, restarts, heartbeat age"

COLUMNS = ("name", "role", "cluster", "pid", "state", "restarts", "heartbeat_age_s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="run directory (runs/<name>)")
    parser.add_argument("--json", action="store_true", help="print a JSON list of objects")


def rows(run_dir: Path, now: float | None = None) -> list[dict]:
    """actors.json rows with the heartbeat age (s) instead of the heartbeat time."""
    now = time.time() if now is None else now
    actors = json.loads((run_dir / "actors.json").read_text())
    out = []
    for a in actors:
        hb = a.get("last_heartbeat")
        age = round(now - hb, 3) if isinstance(hb, (int, float)) else None
        labels = a.get("labels") or {}
        out.append({"name": a.get("name"), "role": labels.get("role"),
                    "cluster": labels.get("cluster"),
                    "pid": a.get("pid"), "state": a.get("state"), "restarts": a.get("restarts", 0),
                    "heartbeat_age_s": age})
    return out


def run(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    path = run_dir / "actors.json"
    if not path.is_file():
        print(f"fedhub ps: {run_dir} has no actors.json (not a run dir, or not started yet)",
              file=sys.stderr)
        return 2
    try:
        table = rows(run_dir)
    except (json.JSONDecodeError, OSError, TypeError, AttributeError) as exc:
        print(f"fedhub ps: cannot read {path}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=str(run_dir), title_justify="left")
    for col in ("name", "role", "cluster", "pid", "state", "restarts", "heartbeat age"):
        t.add_column(col, justify="right" if col in ("pid", "restarts", "heartbeat age") else "left",
                     no_wrap=True)
    style = {"alive": "green", "starting": "yellow", "restarting": "yellow", "dead": "red",
             "gave_up": "bold red", "stopped": "dim"}
    for r in table:
        age = "-" if r["heartbeat_age_s"] is None else f"{r['heartbeat_age_s']:.1f} s"
        t.add_row(str(r["name"]), str(r["role"] or ""), str(r["cluster"] or ""), str(r["pid"] or "-"),
                  f"[{style.get(r['state'], '')}]{r['state']}[/]" if style.get(r["state"]) else
                  str(r["state"]), str(r["restarts"]), age)
    console = Console()
    if not console.is_terminal:  # piped: never truncate names to a default 80 columns
        console = Console(width=200)
    console.print(t)
    return 0
