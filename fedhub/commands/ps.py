"""`fedhub ps [RUN_DIR] [--root DIR] [--json]`: the runs under ./runs, or one run's actors.

Without RUN_DIR, like `docker ps`: one line per run dir under `--root` (default `./runs`) with
its name, state, rounds done/total, latest test success, start time and wall time. With RUN_DIR,
its actor table (from its live actors.json). Both read the run dir only (through
`fedhub.rundir`): an actor whose supervisor process is gone is shown `stale`, never alive.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from fedhub import rundir

HELP = "list the runs under ./runs (name, state, rounds, success), or one run's actors"

COLUMNS = ("name", "role", "cluster", "pid", "state", "restarts", "heartbeat_age_s")
RUN_COLUMNS = ("name", "state", "rounds", "success", "started", "wall time")
STATE_STYLE = {"alive": "green", "starting": "yellow", "restarting": "yellow", "dead": "red",
               "gave_up": "bold red", "stopped": "dim", rundir.STALE: "bold red",
               "running": "green", "finished": "blue", "failed": "bold red", "created": "dim"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", nargs="?", default=None,
                        help="run directory (runs/<name>); omit to list the runs under --root")
    parser.add_argument("--root", default="runs", help="where the runs are (default ./runs)")
    parser.add_argument("--json", action="store_true", help="print a JSON list of objects")


def rows(run_dir: Path, now: float | None = None, pid_alive=rundir.pid_alive) -> list[dict]:
    """actors.json rows with the heartbeat age (s) instead of the heartbeat time, role and
    cluster from the labels, and `stale` for live states of a dead supervisor."""
    now = time.time() if now is None else now
    actors, _, sup_alive = rundir.read_actors(run_dir, pid_alive)
    out = []
    for a in actors:
        hb = a.get("last_heartbeat")
        age = round(now - hb, 3) if isinstance(hb, (int, float)) else None
        role, cluster = rundir.actor_role(a)
        out.append({"name": a.get("name"), "role": role or None, "cluster": cluster or None,
                    "pid": a.get("pid"), "state": rundir.actor_state(a, sup_alive),
                    "restarts": a.get("restarts", 0), "heartbeat_age_s": age})
    return out


def runs(root: Path, now: float | None = None, pid_alive=rundir.pid_alive) -> list[dict]:
    """One `rundir.RunInfo` (as a dict) per run dir under `root`, oldest start first."""
    now = time.time() if now is None else now
    infos = [rundir.run_info(d, now, pid_alive) for d in rundir.find_runs(root)]
    infos.sort(key=lambda i: (i.started is None, i.started or 0.0, i.name))
    return [dataclasses.asdict(i) for i in infos]


def _console():
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=200)  # piped: never truncate


def _styled(state: str) -> str:
    style = STATE_STYLE.get(state)
    return f"[{style}]{state}[/]" if style else state


def _list_runs(args: argparse.Namespace) -> int:
    from rich.table import Table

    from fedhub.monitor.widgets import fmt_duration, fmt_pct

    root = Path(args.root)
    table = runs(root)
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    if not table:
        print(f"fedhub ps: no runs under {root}/ (start one with `fedhub up CONFIG`)",
              file=sys.stderr)
        return 0
    t = Table(box=None, header_style="bold", pad_edge=False)
    for col in RUN_COLUMNS:
        t.add_column(col.upper(), no_wrap=True,
                     justify="right" if col in ("rounds", "success", "wall time") else "left")
    for r in table:
        total = r["rounds_total"] if r["rounds_total"] is not None else "?"
        started = ("-" if r["started"] is None else
                   time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r["started"])))
        t.add_row(r["name"], _styled(r["state"]), f"{r['round']}/{total}",
                  fmt_pct(r["success_rate"]), started, fmt_duration(r["wall_time_s"]))
    _console().print(t)
    return 0


def run(args: argparse.Namespace) -> int:
    if args.run_dir is None:
        return _list_runs(args)
    run_dir = Path(args.run_dir)
    try:
        table = rows(run_dir)
    except rundir.RunDirError as exc:
        print(f"fedhub ps: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(table, indent=2))
        return 0
    from rich.table import Table

    t = Table(title=str(run_dir), title_justify="left")
    for col in ("name", "role", "cluster", "pid", "state", "restarts", "heartbeat age"):
        t.add_column(col, justify="right" if col in ("pid", "restarts", "heartbeat age") else "left",
                     no_wrap=True)
    for r in table:
        age = "-" if r["heartbeat_age_s"] is None else f"{r['heartbeat_age_s']:.1f} s"
        t.add_row(str(r["name"]), str(r["role"] or ""), str(r["cluster"] or ""), str(r["pid"] or "-"),
                  _styled(str(r["state"])), str(r["restarts"]), age)
    _console().print(t)
    return 0
