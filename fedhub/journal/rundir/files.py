"""Reading and writing the run dir's files: JSON lines (written one flushed line a row, read
with a torn last line tolerated, tailed by the monitor), atomic whole-file writes, the summary,
and the actor table as `ps` and the monitor read it. The names and row types are `rows`."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from fedhub.journal import generations
from fedhub.journal.rundir.rows import (
    ACTORS,
    EVENTS,
    LIVE_STATES,
    METRICS,
    STALE,
    SUMMARY,
    PathLike,
    Row,
    RunDirError,
    Summary,
    int_or,
    summarise,
)

# ---- writing --------------------------------------------------------------------------------


def finite(x: Any) -> Any:
    """JSON has no NaN: non-finite floats become None (recursively); numpy scalars become Python."""
    if hasattr(x, "item") and type(x).__module__ == "numpy" and getattr(x, "ndim", 1) == 0:
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite(v) for v in x]
    return x


def _json_default(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.generic):
        return finite(x.item())
    if isinstance(x, np.ndarray):
        return finite(x.tolist())
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def dumps(obj: Any, **kw: Any) -> str:
    """JSON text of a row, summary or table (NaN → null, numpy → Python)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = obj.to_row() if isinstance(obj, Row) else obj.to_dict()
    return json.dumps(finite(obj), allow_nan=False, default=_json_default, **kw)


class JsonlWriter:
    """Append-only JSON-lines file, one flushed line per row (readers tail it live)."""

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.f = open(self.path, "a", buffering=1)  # noqa: SIM115 - closed in close()

    def write(self, row: dict[str, Any] | Row) -> None:
        self.f.write(dumps(row) + "\n")

    def close(self) -> None:
        self.f.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def atomic_write_bytes(path: PathLike, data: bytes, fsync: bool = True, thing: str = "meta") -> None:
    """Replace `path` by `data` as one generation (`generations.commit_file`: a temporary name,
    fsync, one rename, fsync of the folder). `fsync` is kept for callers; it is always durable."""
    generations.commit_file(path, data, thing=thing)


def atomic_write_text(path: PathLike, text: str, fsync: bool = True, thing: str = "meta") -> None:
    atomic_write_bytes(path, text.encode(), thing=thing)


def atomic_write_json(path: PathLike, obj: Any, fsync: bool = True, thing: str = "meta",
                      **kw: Any) -> None:
    atomic_write_text(path, dumps(obj, **kw), thing=thing)


def savez_atomic(path: PathLike, arrays: dict[str, Any], compressed: bool = True,
                 fsync: bool = True, thing: str = "meta") -> None:
    """An .npz (no pickle) committed as one file generation: readers never see half."""
    import numpy as np

    def write(f: Any) -> None:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    generations.commit_file(path, write, thing=thing)


def truncate_rows(path: PathLike, before_round: int) -> None:
    """Keep only the rows of rounds < `before_round` (resume: later rows are produced again).
    A torn last line from a crash goes too."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    torn = _torn_tail(data)
    # A damaged line before the end stays where it is (its round cannot be read, and what it
    # held is lost): `damaged_lines` and `fedhub verify` go on naming it.
    kept = [line for line, row in _lines(data[:torn])
            if row is None or int_or(row.get("round"), -1) < before_round]
    atomic_write_bytes(path, b"".join(line + b"\n" for line in kept), thing="rows")


def _torn_tail(data: bytes) -> int:
    """Where the complete lines of a JSON-lines file end: a last line without its newline
    that is no JSON object is a write cut short (a crash), not damage."""
    if data.endswith(b"\n") or not data:
        return len(data)
    start = data.rfind(b"\n") + 1
    return len(data) if _object(data[start:]) is not None else start


def damaged_lines(path: PathLike) -> list[tuple[int, int]]:
    """(line number from 1, byte offset) of every line of a JSON-lines file that is not a JSON
    object, a torn last line (`_torn_tail`) aside. A missing or unreadable file: [] (that it
    cannot be read is for the caller to say)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return []
    return [(number, offset) for number, offset, _line, obj in _numbered_lines(data[:_torn_tail(data)])
            if obj is None]


# ---- reading --------------------------------------------------------------------------------


def _object(line: bytes) -> dict[str, Any] | None:
    """The JSON object a line holds, else None."""
    try:
        obj = json.loads(line)
    except ValueError:
        return None
    return obj if isinstance(obj, dict) else None


def _numbered_lines(data: bytes) -> Iterator[tuple[int, int, bytes, dict[str, Any] | None]]:
    """(line number from 1, byte offset, line, its JSON object or None) of every non-blank line."""
    offset = 0
    for i, line in enumerate(data.split(b"\n")):
        if line.strip():
            yield i + 1, offset, line, _object(line)
        offset += len(line) + 1


def _lines(data: bytes) -> Iterator[tuple[bytes, dict[str, Any] | None]]:
    for _number, _offset, line, obj in _numbered_lines(data):
        yield line, obj


def read_jsonl(path: PathLike) -> list[dict[str, Any]]:
    """Every JSON object of a JSON-lines file (missing file: []); unreadable lines are skipped."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return []
    return [row for _, row in _lines(data) if row is not None]


def metrics_rows(run_dir: PathLike, kind: str | None = None) -> list[dict[str, Any]]:
    """The rows of `metrics.jsonl` (of one kind, "cluster" or "global", if given)."""
    rows = read_jsonl(Path(run_dir) / METRICS)
    return rows if kind is None else [r for r in rows if r.get("kind") == kind]


def last_row(path: PathLike, kind: str | None = None, chunk: int = 1 << 16) -> dict | None:
    """The last complete row (of `kind`) of a JSON-lines file, reading from the end."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        return None
    with f:
        end = f.seek(0, os.SEEK_END)
        pos, tail = end, b""
        while pos > 0:
            pos = max(pos - chunk, 0)
            f.seek(pos)
            tail = f.read(end - pos)
            rows = [r for _, r in _lines(tail if pos == 0 else tail.split(b"\n", 1)[-1])
                    if r is not None and (kind is None or r.get("kind") == kind)]
            if rows:
                return rows[-1]
            chunk *= 2
    return None


class JsonlTailer:
    """Incremental reader of a JSON-lines file that another process is appending to.

    `read_new()` returns the objects of the lines completed since the previous call. The file
    may not exist yet; a last line without its newline is kept back until it is completed (the
    writer may be mid-line); a line that is not a JSON object is counted in `bad_lines` and
    skipped. If the file shrinks or is replaced it is read again from the start (`restarted`).
    """

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self.offset = 0  # bytes consumed, including the partial tail kept in `_partial`
        self.bad_lines = 0
        self._partial = b""
        self._ino: int | None = None
        self.restarted = False  # the last read_new started the file over (truncated/replaced)

    def read_new(self) -> list[dict[str, Any]]:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return []
        self.restarted = False
        if st.st_size < self.offset or (self._ino is not None and st.st_ino != self._ino):
            self.offset, self._partial = 0, b""
            self.restarted = True
        self._ino = st.st_ino
        if st.st_size == self.offset:
            return []
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            chunk = f.read(st.st_size - self.offset)
        self.offset += len(chunk)
        *lines, self._partial = (self._partial + chunk).split(b"\n")
        out = []
        for _, obj in _lines(b"\n".join(lines)):
            if obj is None:
                self.bad_lines += 1
            else:
                out.append(obj)
        return out


class JsonFile:
    """A small JSON file replaced atomically by another process: parsed again only on change."""

    def __init__(self, path: PathLike):
        self.path = Path(path)
        self._sig: tuple[int, int] | None = None
        self.mtime: float | None = None

    def forget(self) -> None:
        self._sig = None

    def read_if_changed(self) -> tuple[bool, Any]:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False, None
        sig = (st.st_mtime_ns, st.st_size)
        if sig == self._sig:
            return False, None
        try:
            value = json.loads(self.path.read_bytes())
        except (ValueError, OSError):
            return False, None  # caught mid-write: keep the previous value, retry next poll
        self._sig, self.mtime = sig, st.st_mtime
        return True, value


def read_json(path: PathLike) -> Any:
    """A JSON file's value, or None if it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_bytes())
    except (OSError, ValueError):
        return None


def read_summary(run_dir: PathLike) -> dict[str, Any] | None:
    s = read_json(Path(run_dir) / SUMMARY)
    return s if isinstance(s, dict) else None


# ---- actors and the supervisor --------------------------------------------------------------


def pid_alive(pid: int) -> bool:
    """True if `pid` is a live process on this host (a zombie counts as gone)."""
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except (psutil.NoSuchProcess, psutil.ZombieProcess):
        return False
    except psutil.AccessDenied:
        return True


def supervisor_pid_of(events: Iterable[dict[str, Any]]) -> int | None:
    """The supervisor pid of the latest `run_started` event (a resumed run has several)."""
    pid = None
    for ev in events:
        if ev.get("kind") == "run_started":
            p = ev.get("supervisor_pid", ev.get("pid"))
            pid = p if isinstance(p, int) else pid
    return pid


def actor_role(row: dict[str, Any]) -> tuple[str, str]:
    """(role, cluster) of an actors.json row: from its `labels`, else the top-level keys."""
    labels = row.get("labels") if isinstance(row.get("labels"), dict) else row
    role, cluster = labels.get("role"), labels.get("cluster")
    return ("" if role is None else str(role)), ("" if cluster in (None, "") else str(cluster))


def actor_state(row: dict[str, Any], supervisor_alive: bool | None) -> str:
    """The state to show: a live state of a dead supervisor's actor is `stale`."""
    state = str(row.get("state", "?"))
    if supervisor_alive is False and state in LIVE_STATES:
        return STALE
    return state


def read_actors(run_dir: PathLike, pid_alive: Callable[[int], bool] = pid_alive
                ) -> tuple[list[dict[str, Any]], int | None, bool | None]:
    """(actors.json rows, supervisor pid, supervisor alive?) of a run. `RunDirError` if the
    table is missing or unreadable."""
    run_dir = Path(run_dir)
    path = run_dir / ACTORS
    if not path.is_file():
        raise RunDirError(f"{run_dir} has no {ACTORS} (not a run dir, or not started yet)")
    rows = read_json(path)
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise RunDirError(f"cannot read {path}: not a list of objects")
    sup = supervisor_pid_of(read_jsonl(run_dir / EVENTS))
    return rows, sup, (None if sup is None else pid_alive(sup))


def summary_from_metrics(run_dir: PathLike, rounds_total: int) -> Summary:
    """`summarise` over the run dir's `metrics.jsonl`."""
    return summarise(read_jsonl(Path(run_dir) / METRICS), rounds_total)
