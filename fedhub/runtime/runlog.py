"""The run directory's live files: `events.jsonl` (append-only) and `actors.json` (the table)."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import threading
import time
from pathlib import Path

from fedhub.runtime.errors import GetTimeout

#: The files the runtime keeps in its run dir (the run-dir format reads them under these names).
EVENTS_FILE = "events.jsonl"
ACTORS_FILE = "actors.json"

#: Events only the runtime (its supervisor) and the job's driver write: an actor's own events
#: (`rt.emit` inside an actor) may not take these kinds, so that no message on the supervisor
#: channel can make a death, a restart or a run's end appear in the record.
OWN_EVENTS = frozenset({
    "actor_started", "actor_died", "actor_restarted", "actor_gave_up", "actor_busy",
    "supervisor_stalled", "run_started", "run_failed", "run_stopped", "run_finished",
    "round_redriven", "round_rewound", "checkpoint", "fault_injected", "fault_injection_error",
})
MAX_EVENT_KIND = 64


def actor_event(ev) -> tuple[str, dict]:
    """An event as an actor sent it, checked: `(kind, fields)`, or ValueError saying why it is
    refused. The kind is a short snake_case name and not one of `OWN_EVENTS` (`rejected_input`
    may come from an actor: it counts what it refused); the fields are keyed by strings; the
    time is the log's own."""
    if not isinstance(ev, dict) or not all(isinstance(k, str) for k in ev):
        raise ValueError("an event is a mapping with string keys")
    fields = dict(ev)
    kind = fields.pop("kind", None)
    fields.pop("t", None)
    if not (isinstance(kind, str) and 0 < len(kind) <= MAX_EVENT_KIND and kind.isascii()
            and kind.replace("_", "").isalnum() and kind.islower()):
        raise ValueError(f"an event kind is a short snake_case name, got {str(kind)[:40]!r}")
    if kind in OWN_EVENTS:
        raise ValueError(f"an actor may not emit {kind!r} events (the runtime's own)")
    return kind, fields


@contextlib.contextmanager
def naming_errors(path: Path):
    """An OSError of a write, flush or fsync (which names no file) is re-raised naming `path`,
    so an I/O error (disk full, read-only, permission) always says where it happened."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from exc


def _private(path: str, flags: int) -> int:
    """Opener: the run's live files are created 0600 (the run dir's rule, fedhub.journal.rundir)."""
    return os.open(path, flags, 0o600)


class Subscription:
    """An in-process view of the events stream: `get(timeout)` or `wait_for(kind, ...)`."""

    def __init__(self, log: RunLog, kinds):
        self._log = log
        self.kinds = None if kinds is None else frozenset([kinds] if isinstance(kinds, str) else kinds)
        self._q: queue.SimpleQueue = queue.SimpleQueue()

    def _offer(self, ev: dict) -> None:
        if self.kinds is None or ev["kind"] in self.kinds:
            self._q.put(ev)

    def get(self, timeout: float | None = None) -> dict:
        """Next event; `GetTimeout` if none arrives in time."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            raise GetTimeout(f"no event within {timeout} s") from None

    def wait_for(self, kind: str, timeout: float, **match) -> dict:
        """Next event of `kind` whose fields equal `match` (others are skipped)."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise GetTimeout(f"no {kind!r} event matching {match} within {timeout} s")
            ev = self.get(timeout=left)
            if ev["kind"] == kind and all(ev.get(k) == v for k, v in match.items()):
                return ev

    def close(self) -> None:
        self._log.unsubscribe(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_ENCODER = json.JSONEncoder()


class RunLog:
    """Appends events (always with `t` and `kind`) and rewrites the actors table atomically."""

    def __init__(self, run_dir: Path):
        self.events_path = run_dir / EVENTS_FILE
        self.table_path = run_dir / ACTORS_FILE
        self._lock = threading.Lock()
        self._subs: list[Subscription] = []
        self._file = open(self.events_path, "a", buffering=1, opener=_private)
        if self._file.tell() > 0:
            with open(self.events_path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
            if torn:  # a line cut short (e.g. the disk filled up): later events start afresh
                self._file.write("\n")

    def event(self, kind: str, **fields) -> dict:
        ev = {"t": time.time(), "kind": kind, **fields}
        line = json.dumps(ev, default=str)
        with self._lock:
            if not self._file.closed:
                with naming_errors(self.events_path):
                    self._file.write(line + "\n")
            subs = list(self._subs)
        for s in subs:
            s._offer(ev)
        return ev

    def write_table(self, rows: list[dict]) -> None:
        tmp = self.table_path.with_suffix(".json.tmp")
        # One actor per line, each row by json's C encoder (`indent=` falls back to the
        # pure-Python one: 2x the CPU at 320 actors, and the table is rewritten every second).
        text = "[\n" + ",\n".join(map(_ENCODER.encode, rows)) + "\n]\n"
        with self._lock, naming_errors(tmp):
            with open(tmp, "w", opener=_private) as f:
                f.write(text)
            os.replace(tmp, self.table_path)

    def subscribe(self, kinds=None) -> Subscription:
        s = Subscription(self, kinds)
        with self._lock:
            self._subs.append(s)
        return s

    def unsubscribe(self, s: Subscription) -> None:
        with self._lock:
            if s in self._subs:
                self._subs.remove(s)

    def close(self) -> None:
        with self._lock:
            self._file.close()
