"""`fedhub ps [RUN_DIR] [--root DIR] [--json]`: the runs under ./runs, or one run's actors.

Without RUN_DIR, like `docker ps`: one line per run dir under `--root` (default `./runs`) with
its name, state, rounds done/total, latest test success, start time and wall time. With RUN_DIR,
its actor table (from its live actors.json). Both read the run dir only (through
`fedhub.journal.rundir`): an actor whose supervisor process is gone is shown `stale`, never alive.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fedhub.journal import rundir

HELP = "list the runs under ./runs (name, state, rounds, success), or one run's actors"

COLUMNS = ("name", "role", "cluster", "pid", "state", "restarts", "heartbeat_age_s")
RUN_COLUMNS = ("name", "state", "rounds", "success", "started", "wall time")
DEFAULT_ROOT = "runs"  # where `fedhub up` puts runs (run.runs_root's default)
STATE_STYLE = {"alive": "green", "starting": "yellow", "restarting": "yellow", "dead": "red",
               "gave_up": "bold red", "stopped": "dim", rundir.STALE: "bold red",
               "running": "green", "finished": "blue", "failed": "bold red", "created": "dim"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", nargs="?", default=None,
                        help="run directory (runs/<name>); omit to list the runs under --root")
    parser.add_argument("--root", default=None,
                        help=f"where the runs are, a folder (default ./{DEFAULT_ROOT}; when that "
                        "does not exist yet: no runs)")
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
    """One `RunInfo` (as a dict) per run dir under `root`, oldest start first."""
    now = time.time() if now is None else now
    infos = [run_info(d, now, pid_alive) for d in find_runs(root)]
    infos.sort(key=lambda i: (i.started is None, i.started or 0.0, i.name))
    return [dataclasses.asdict(i) for i in infos]


# ---- the state of a run, from its files -------------------------------------------------------


@dataclass
class RunInfo:
    """One line of `fedhub ps`: where a run stands, from its files only."""

    name: str
    path: str
    state: str
    """running | finished | stopped | failed | dead (supervisor gone, no summary) | created"""
    round: int
    """rounds completed (a count: round 3/10 means three are done)"""
    rounds_total: int | None
    success_rate: float | None
    started: float | None
    wall_time_s: float | None


def run_info(run_dir: rundir.PathLike, now: float,
             pid_alive: Callable[[int], bool] = rundir.pid_alive) -> RunInfo:
    """Where a run stands, from its summary, its last global row and its events."""
    rd = rundir.RunDir(run_dir)
    run_dir = rd.path
    events = rd.events()
    starts = [e for e in events if e.get("kind") == "run_started"]
    started = rundir.num(starts[0].get("t")) if starts else None
    summary = rd.summary()
    g = rd.last_global_row() or {}
    done = rundir.int_or(g.get("round"), -1) + 1
    total = g.get("rounds_total")
    if summary is not None:
        state = "failed" if summary.get("error") else "stopped" if summary.get("stopped") \
            else "finished"
        return RunInfo(run_dir.name, str(run_dir), state, rundir.int_or(summary.get("rounds"), done),
                       summary.get("rounds_total", total), summary.get("final_success_rate"),
                       started, rundir.num(summary.get("wall_time_s")))
    sup = rundir.supervisor_pid_of(starts)
    if sup is None:
        state = "created"
    else:
        state = "running" if pid_alive(sup) else "dead"
    if total is None and starts:
        total = starts[-1].get("rounds")
    success = rundir.num(g.get("success_rate"))
    if success is None and g:  # not evaluated in the last round: the latest evaluation
        srs = [r["success_rate"] for r in rd.rows(rundir.GlobalRow.KIND)
               if rundir.num(r.get("success_rate")) is not None]
        success = srs[-1] if srs else None
    last_t = rundir.num(events[-1].get("t")) if events else None
    wall = None
    if started is not None:
        wall = (now if state == "running" else (last_t or started)) - started
    return RunInfo(run_dir.name, str(run_dir), state, max(done, 0), total, success, started, wall)


def find_runs(root: rundir.PathLike) -> list[Path]:
    """The run dirs directly under `root` (a folder with a config.yaml or an events.jsonl)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir()
                  if p.is_dir() and (rundir.RunDir(p).is_run_dir() or rundir.RunDir(p).events_path.is_file()))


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

    root = Path(args.root if args.root is not None else DEFAULT_ROOT)
    if args.root is not None and not root.is_dir():  # named, so meant to exist: a typo?
        what = "is a file" if root.exists() else "does not exist"
        print(f"fedhub ps: --root {root} {what}; give the folder the runs are in (default "
              f"./{DEFAULT_ROOT})", file=sys.stderr)
        return 2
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
