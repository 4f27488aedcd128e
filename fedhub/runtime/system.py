"""The System: what `rt.init` returns, shared by both modes, and the restart policy.

A System owns the actor table (one `ActorRecord` per actor name, with generic string `labels`),
writes the run dir's live files through `RunLog` and checks what `spawn` is given. The two
modes subclass it: `LocalSystem` (local.py, actors in the calling process) and `ProcessSystem`
(process.py, one OS process per actor and a supervisor thread). It knows no domain: labels are
opaque strings the caller chooses (e.g. `{"role": "learner", "cluster": "0"}`).
"""

from __future__ import annotations

import inspect
import re
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedhub.runtime import codec
from fedhub.runtime.errors import SpawnError
from fedhub.runtime.handle import ActorHandle, class_path, resolve_class
from fedhub.runtime.runlog import RunLog, Subscription

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


@dataclass(frozen=True)
class Restart:
    """Restart policy of one actor, as an OTP supervisor's: at most `intensity` restarts within
    any `period` seconds; one more death inside that window gives the actor up. `intensity=0`
    never restarts. After a restart the constructor is rerun, then `on_restart` (a method name)
    is called with the actor's restart count so far, if given.

    The default (20 in 10 s) survives one death per second of the same actor indefinitely."""

    intensity: int = 20
    period: float = 10.0
    on_restart: str | None = None

    def __post_init__(self):
        if not isinstance(self.intensity, int) or self.intensity < 0:
            raise ValueError(f"Restart(intensity={self.intensity!r}): needs an int >= 0")
        if not self.period > 0:
            raise ValueError(f"Restart(period={self.period!r}): needs a number > 0 (seconds)")

    def refuse(self, recent: deque, now: float) -> str | None:
        """Why one more restart at monotonic time `now` is refused (None: allowed). `recent`
        holds the times of earlier restarts; entries older than `period` are dropped."""
        while recent and now - recent[0] > self.period:
            recent.popleft()
        if self.intensity == 0:
            return "restarts disabled (intensity 0)"
        if len(recent) >= self.intensity:
            return (f"intensity exceeded: {len(recent)} restarts in {self.period:g} s "
                    f"(at most {self.intensity} allowed)")
        return None


@dataclass
class ActorRecord:
    name: str
    cls: str
    args: list  # [header, *buffers] of the encoded constructor arguments
    restart: Restart
    labels: dict
    address: str
    state: str = "starting"
    pid: int | None = None
    restarts: int = 0
    incarnation: int = 0
    restart_times: deque = field(default_factory=deque)  # monotonic, within the policy window
    last_heartbeat: float | None = None      # unix time, for the table
    last_seen: float = 0.0                   # monotonic: last heartbeat (or ready)
    cpu_seen: float | None = None            # process CPU seconds at the last liveness sample
    progress_at: float = 0.0                 # monotonic: CPU time last seen advancing
    busy_since: float | None = None          # silent but burning CPU since (monotonic)
    started_at: float = 0.0                  # monotonic
    start_budget: float | None = None        # first start in a group of n: n x start_timeout
    died_at: float | None = None
    kill_reason: str | None = None
    start_error: str | None = None
    rejected: int = 0
    proc: Any = None
    exited: bool = True                      # its process was reaped by the supervisor
    instance: Any = None                     # local mode
    ready: threading.Event = field(default_factory=threading.Event)

    def row(self) -> dict:
        return {"name": self.name, "labels": dict(self.labels), "pid": self.pid,
                "state": self.state, "restarts": self.restarts,
                "incarnation": self.incarnation, "last_heartbeat": self.last_heartbeat,
                "address": self.address, "rejected": self.rejected}


def _check_class(cls) -> str:
    if not inspect.isclass(cls):
        raise SpawnError(f"spawn() needs an actor class, got {cls!r}")
    path = class_path(cls)
    if "<locals>" in cls.__qualname__ or cls.__module__ == "__main__":
        raise SpawnError(
            f"actor class {path} is not importable by path: define it at module level in an "
            "importable module (not __main__ or inside a function)"
        )
    try:
        found = resolve_class(path)
    except Exception as exc:
        raise SpawnError(f"actor class {path} cannot be imported: {exc}") from None
    if found is not cls:
        raise SpawnError(f"importing {path} gives a different object than the class given")
    return path


def _check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"bad actor name {name!r}: 1-64 chars of [A-Za-z0-9_.-], not starting "
                         "with '_', '.' or '-'")


class System:
    """What `rt.init` returns: spawn/kill actors, read their table, emit and subscribe to events."""

    mode = ""

    def __init__(self, run_dir):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log = RunLog(self.run_dir)
        self._records: dict[str, ActorRecord] = {}
        self._lock = threading.RLock()
        self.closed = False

    # -- shared API --------------------------------------------------------------------
    def actors(self) -> list[dict]:
        """The actors table (the rows of `actors.json`)."""
        with self._lock:
            return [r.row() for r in self._records.values()]

    def spawn_all(self, requests) -> list[ActorHandle]:
        """Start several actors at once; each request is a dict of `spawn`'s arguments (`cls`,
        `name`, `args`, ...). Returns their handles, in order, once every one serves; process
        and ray mode start them in parallel. `SpawnError` names the first that failed."""
        return [self.spawn(**r) for r in requests]

    def handle_ahead(self, cls, name: str) -> ActorHandle | None:
        """The handle actor `name` of class `cls` will have once spawned, made before it exists,
        or None where its address is only known once it runs (e.g. tcp on an ephemeral port).
        A builder uses it to hand peers each other's handles and start them all in one
        `spawn_all`; calls through it before the actor serves fail as calls to a dead actor."""
        address = self._address_ahead(name)
        return None if address is None else ActorHandle(name, address, _check_class(cls))

    def _address_ahead(self, name: str) -> str | None:
        return None

    def pid(self, name: str) -> int | None:
        """The current OS pid of actor `name`."""
        return self._record(name).pid

    def handle(self, name: str) -> ActorHandle:
        """A handle to an existing actor."""
        rec = self._record(name)
        return ActorHandle(rec.name, rec.address, rec.cls, rec.incarnation)

    def emit(self, kind: str, **fields) -> dict:
        """Append an application event to the events stream (and `events.jsonl`)."""
        if not isinstance(kind, str) or not kind:
            raise ValueError("event kind must be a non-empty string")
        return self._event(kind, **fields)

    def subscribe(self, kinds=None) -> Subscription:
        """Receive this system's events in-process (all, or only `kinds`)."""
        return self.log.subscribe(kinds)

    def _record(self, name: str) -> ActorRecord:
        try:
            return self._records[name]
        except KeyError:
            raise KeyError(f"no actor named {name!r} in this system") from None

    def _event(self, kind: str, **fields) -> dict:
        return self.log.event(kind, **fields)

    def _mark_stopped(self) -> None:
        """On close: every actor that was alive (or on its way) is `stopped` in the table."""
        with self._lock:
            for r in self._records.values():
                if r.state in ("alive", "starting", "restarting"):
                    r.state = "stopped"
        try:
            self._write_table()
        except OSError:
            pass  # closing after an I/O error (disk full): the table stays as last written

    def _write_table(self) -> None:
        self.log.write_table(self.actors())

    def _give_up_reason(self, rec: ActorRecord, now: float) -> str | None:
        """None and the restart counted if `rec` may restart now, else why it gives up."""
        why = rec.restart.refuse(rec.restart_times, now)
        if why is None:
            rec.restart_times.append(now)
            rec.restarts += 1
            rec.incarnation += 1
        return why

    def _new_record(self, cls, name, args, kwargs, restart, labels, address_of) -> ActorRecord:
        if self.closed:
            raise RuntimeError("this runtime system is closed")
        _check_name(name)
        path = _check_class(cls)
        kwargs = dict(kwargs or {})
        try:
            inspect.signature(cls).bind(*args, **kwargs)
        except TypeError as exc:
            raise TypeError(f"spawn({cls.__qualname__}, name={name!r}): {exc}") from None
        header, buffers = codec.encode([list(args), kwargs])
        restart = restart if restart is not None else Restart()
        if not isinstance(restart, Restart):
            raise TypeError(f"spawn(restart=...) needs an rt.Restart, got {restart!r}")
        if restart.on_restart is not None and not callable(getattr(cls, restart.on_restart, None)):
            raise SpawnError(f"on_restart={restart.on_restart!r} is not a method of {path}")
        labels = {str(k): str(v) for k, v in (labels or {}).items()}
        with self._lock:
            old = self._records.get(name)
            if old is not None and old.state not in ("dead", "gave_up", "stopped"):
                raise ValueError(f"an actor named {name!r} already exists ({old.state})")
            rec = ActorRecord(name, path, [header, *[bytes(memoryview(b).cast("B")) for b in buffers]],
                          restart, labels, address_of(name))
            self._records[name] = rec
        return rec

    def __enter__(self) -> System:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:  # overridden
        raise NotImplementedError
