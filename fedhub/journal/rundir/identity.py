"""Which run made a durable thing: the run's identity, its config digest and its own id.

A resume may change how a run goes on (rounds, mode, logging) but not what it studies: that is
`fedhub.config.study_digest`. Two runs of one config differ by `run.rounds` or `--more`, so the
digest alone cannot tell their state apart; each run dir therefore gets an id of its own
(`run-id`, random, written once when the run dir holds nothing durable yet). The identity
that `state/` generations, checkpoints and cluster snapshots carry (their `config_digest`
field) is `<digest>-<id>`; one of another run, copied in, is skipped on restore and named by
`fedhub verify`. A run dir made before ids were kept has none: its identity is the digest
alone, as its state says.
"""

from __future__ import annotations

import re
import secrets
from pathlib import Path

from fedhub.journal.rundir.files import atomic_write_text
from fedhub.journal.rundir.rows import CHECKPOINTS, REPLAY, STATE, PathLike, RunDirError

RUN_ID = "run-id"
_ID = re.compile(r"[0-9a-f]{16}")


def run_id(run_dir: PathLike) -> str | None:
    """The run dir's id (None: a run dir made before ids were kept, or a new one). A file that
    is not an id is `RunDirError` (damage: the run's identity is lost)."""
    path = Path(run_dir) / RUN_ID
    try:
        text = path.read_text(encoding="ascii", errors="replace").strip()
    except FileNotFoundError:
        return None
    if not _ID.fullmatch(text):
        raise RunDirError(f"{path}: not a run id (16 hex digits): damaged")
    return text


def holds_durable_state(run_dir: PathLike) -> bool:
    """Has the run dir a server state, a checkpoint or an experience log or snapshot yet?"""
    d = Path(run_dir)
    return any(any(p.iterdir()) for p in (d / STATE, d / CHECKPOINTS, d / REPLAY) if p.is_dir())


def ensure_run_id(run_dir: PathLike) -> str | None:
    """The run dir's id, made now if it has none and nothing durable yet (a fresh run dir);
    an older run dir that already holds state keeps going without one."""
    rid = run_id(run_dir)
    if rid is None and not holds_durable_state(run_dir):
        rid = secrets.token_hex(8)
        atomic_write_text(Path(run_dir) / RUN_ID, rid + "\n", thing="run-id")
    return rid


def identity(digest: str, run_dir: PathLike | None) -> str:
    """What this run's durable things carry: `<digest>-<id>`, or the digest alone (no run dir,
    or one without an id)."""
    rid = None if run_dir is None else run_id(run_dir)
    return digest if rid is None else f"{digest}-{rid}"


def lost_id(run_dir: PathLike, stored: list[str], digest: str) -> str | None:
    """Why the run's identity is lost (its state carries an id but `run-id` is gone), or None."""
    if run_id(run_dir) is not None:
        return None
    ids = sorted({s[len(digest) + 1:] for s in stored if s.startswith(digest + "-")})
    if not ids:
        return None
    return (f"{Path(run_dir) / RUN_ID}: missing, though the run's state carries id "
            f"{', '.join(ids[:3])}: without it no state is the run's; restore the file (it holds "
            f"the id alone) if this is that run")
