"""Run-dir names and types: every file name of `runs/<name>/` (declared here once), the
`metrics.jsonl` / `diagnostics.jsonl` row types, the event type and the summary. Reading and
writing the files is `fedhub.journal.rundir.files`; checkpoint folders are `checkpoints`; the
lock is `lock`; a whole run dir read as one object is `reader.RunDir`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypedDict

from fedhub.journal import generations
from fedhub.protocol import names
from fedhub.runtime import runlog

# ---- names ----------------------------------------------------------------------------------

CONFIG = "config.yaml"
METRICS = "metrics.jsonl"
EVENTS = runlog.EVENTS_FILE  # written by the actor runtime, which names its own files
DIAGNOSTICS = "diagnostics.jsonl"
ACTORS = runlog.ACTORS_FILE
SUMMARY = "summary.json"
CHECKPOINTS = "checkpoints"
LATEST = "latest.json"
DRIVER = "driver.json"
REPLAY = "replay"
#: The global server's files, in a checkpoint and in its per-round commit `state/`.
GLOBAL_NPZ = "global.npz"
GLOBAL_STATE = "global.json"
MANIFEST = generations.MANIFEST  # named by the commit protocol, which writes every manifest
#: The global server's per-round commit (θ, target, server state, the last round's result):
#: what a restarted server and `--resume` continue from.
STATE = "state"
EXPERIENCE_LOG = "experience.log"  # in replay/c<c>/ (fedhub.journal.explog's format)
SNAPSHOT_PREFIX = "snapshot-"       # in replay/c<c>/: `snapshot_name(t)`, a folder generation
SNAPSHOT_NPZ = "buffer.npz"        # the buffer's arrays inside a snapshot folder
LOCK = ".lock"

ENERGY_TERMS = names.ENERGY_TERMS  # the columns of an `Energy`, declared by the protocol
LEARNING_TERMS = names.LEARNING_TERMS
#: Actor states in which a process should exist (from the runtime's table).
LIVE_STATES = ("starting", "alive", "restarting")
#: Shown instead of a live state when the supervisor that owned the actor is gone.
STALE = "stale"

PathLike = str | os.PathLike


def numbered(name: str, prefix: str) -> int | None:
    """t of a folder name `<prefix><t>` (digits only, as `snapshot_name` and the checkpoints'
    names write it), else None: a copy such as `round-000007.bak` is not round 7."""
    rest = name[len(prefix):] if name.startswith(prefix) else ""
    return int(rest) if rest.isascii() and rest.isdigit() else None


def snapshot_name(t: int) -> str:
    """The folder name of a cluster's replay snapshot after round t (a generation with a
    manifest; `SNAPSHOT_NPZ` inside)."""
    return f"{SNAPSHOT_PREFIX}{int(t):06d}"


class RunDirError(RuntimeError):
    """A run dir's file is missing or unreadable where it must not be."""


# ---- row and event types --------------------------------------------------------------------


class Energy(TypedDict):
    """Joules per term, and their sum."""

    fly: float
    train: float
    comm: float
    agg: float
    total: float


def energy(d: Any = None) -> Energy:
    """An `Energy` from a (partial or None) mapping; total defaults to the sum; extra parts kept."""
    d = d if isinstance(d, dict) else {}
    out = {k: num(d.get(k)) or 0.0 for k in ENERGY_TERMS}
    total = num(d.get("total"))
    out["total"] = total if total is not None else sum(out[k] for k in ENERGY_TERMS)
    return Energy(**out, **{k: num(v) for k, v in d.items() if k not in out and num(v) is not None})


class Row:
    """A row of a JSON-lines file: `to_row()` is what is written, `from_row()` parses strictly."""

    KIND: ClassVar[str | None] = None

    def to_row(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {"kind": self.KIND, **d} if self.KIND is not None else d

    @classmethod
    def from_row(cls, row: dict[str, Any]):
        """The row as its type; `RunDirError` if it is of another kind or has other fields."""
        row = dict(row)
        if cls.KIND is not None and row.pop("kind", None) != cls.KIND:
            raise RunDirError(f"not a {cls.KIND!r} row: {row!r:.200}")
        names = {f.name for f in dataclasses.fields(cls)}
        if set(row) != names:
            raise RunDirError(f"{cls.__name__} row: missing {sorted(names - set(row))}, "
                              f"unknown {sorted(set(row) - names)}")
        return cls(**row)


@dataclass
class ClusterRow(Row):
    """One cluster's round (`metrics.jsonl`, kind "cluster")."""

    KIND: ClassVar[str] = "cluster"
    round: int
    cluster: int
    cluster_head: int
    K: int
    b: int
    budget: int
    budget_used: int
    buffer_size: int
    ucr: float | None
    """null before learning starts"""
    td_loss: float | None
    energy: Energy
    """this round's joules of the cluster"""
    t: float
    active_learners: list[int] = field(default_factory=list)
    explorers: list[int] = field(default_factory=list)


@dataclass
class GlobalRow(Row):
    """The round as a whole (`metrics.jsonl`, kind "global"), written after its cluster rows."""

    KIND: ClassVar[str] = "global"
    round: int
    rounds_total: int
    round_time_s: float
    success_rate: float | None
    """null when not evaluated this round"""
    random_baseline: float | None
    ker: float | None
    """mean over clusters; null off the diagnostic rounds"""
    ktc: float | None
    stage: str
    epsilon: float
    energy_total: Energy
    """cumulative joules since round 0"""
    t: float
    references: dict[str, float] | None = None
    """success of the reference controllers (random, heuristic, ...) on the baseline episodes"""


@dataclass
class DiagnosticsRow(Row):
    """KER/KTC of one cluster at a diagnostic round (`diagnostics.jsonl`; docs/internals.md)."""
    cluster: int
    round: int
    stage: str
    ker: float | None
    ktc: float | None
    subset_size: int
    key_fraction: float
    resolved_fraction: float


class Event(TypedDict, total=False):
    """A line of `events.jsonl`: always `t` and `kind`, then the kind's fields (docs/internals.md).

    The driver's kinds: run_started (supervisor_pid, run, mode, rounds, resumed_from),
    run_finished / run_stopped (rounds, final_success_rate), run_failed (rounds, error),
    checkpoint (round, path); the global server's: ch_rotated (round, cluster, from_uav, to_uav).
    """

    t: float
    kind: str
    round: int
    supervisor_pid: int


@dataclass
class Summary:
    """`summary.json`. The figures come from the metrics rows (`summarise`); the driver adds
    the run's facts (run, mode, stopped, wall time, last checkpoint, seed, error)."""

    rounds: int
    """rounds completed"""
    rounds_total: int
    final_success_rate: float | None
    best_success_rate: float | None
    random_baseline: float | None
    evaluations: list[dict[str, Any]]
    """[{round (0-based), success_rate}]"""
    energy_total: Energy
    run: str | None = None
    mode: str | None = None
    stopped: bool = False
    wall_time_s: float | None = None
    last_checkpoint: int | None = None
    seed: int | None = None
    error: str | None = None
    """why the run could not go on (then stopped is true and --resume continues it)"""
    references: dict[str, float] | None = None
    """reference controllers' success on the random baseline's episodes (GlobalRow.references)"""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["error"] is None:
            del d["error"]
        return d


def summarise(rows: Iterable[dict[str, Any]], rounds_total: int) -> Summary:
    """The summary's figures from metrics rows (global rows; cluster rows are ignored). The one
    derivation of the summary: the driver uses it at the end, on a stop and on a failure."""
    glob = [r for r in rows if r.get("kind") == GlobalRow.KIND]
    evals = [{"round": int(r["round"]), "success_rate": float(r["success_rate"])}
             for r in glob if num(r.get("success_rate")) is not None]
    srs = [e["success_rate"] for e in evals]
    last = glob[-1] if glob else {}
    return Summary(rounds=int(last["round"]) + 1 if glob else 0, rounds_total=int(rounds_total),
                   final_success_rate=srs[-1] if srs else None,
                   best_success_rate=max(srs) if srs else None,
                   random_baseline=last.get("random_baseline"), evaluations=evals,
                   energy_total=energy(last.get("energy_total")), references=last.get("references"))


def num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def int_or(x: Any, default: int) -> int:
    return int(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else default
