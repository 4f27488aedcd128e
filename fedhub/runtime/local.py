"""Local mode: every actor lives in the calling process, with the process mode's API.

Calls run at `.remote()`, in order, and every argument and result goes through the codec
(private copies), as over the wire. Handles carry a `local://<system id>/<name>` address; the
caller side (client.py) routes them to the system registered under that id.
"""

from __future__ import annotations

import os
import time
import traceback

from fedhub.runtime import client as client_mod
from fedhub.runtime import codec
from fedhub.runtime.errors import ActorDiedError, ActorGaveUp, RemoteError, SpawnError, root_type_of
from fedhub.runtime.handle import ActorHandle, resolve_class
from fedhub.runtime.system import ActorRecord, Restart, System


class LocalSystem(System):
    """All actors live in the calling process; calls run at `.remote()`, in order."""

    mode = "local"

    def __init__(self, run_dir, **_ignored):
        super().__init__(run_dir)
        self.id = f"{os.getpid()}-{id(self):x}"
        client_mod.local_systems[self.id] = self
        self._write_table()

    def _address_ahead(self, name: str) -> str:
        return f"local://{self.id}/{name}"

    def spawn(self, cls, name: str, args=(), kwargs=None, restart: Restart | None = None,
              labels: dict | None = None, **_placement) -> ActorHandle:
        """Construct the actor here; `SpawnError` if its constructor raises."""
        rec = self._new_record(cls, name, args, kwargs, restart, labels, self._address_ahead)
        try:
            self._construct(rec)
        except SpawnError:
            rec.state = "dead"
            self._write_table()
            raise
        rec.state = "alive"
        rec.last_heartbeat = time.time()
        self._event("actor_started", name=name, pid=rec.pid, incarnation=0)
        self._write_table()
        return ActorHandle(rec.name, rec.address, rec.cls)

    def _construct(self, rec: ActorRecord) -> None:
        cls = resolve_class(rec.cls)
        try:
            a, kw = codec.decode(rec.args[0], [bytearray(b) for b in rec.args[1:]])
            obj = cls(*a, **kw)
            if rec.incarnation > 0 and rec.restart.on_restart:
                getattr(obj, rec.restart.on_restart)(rec.restarts)
        except Exception as exc:
            rec.start_error = traceback.format_exc()
            raise SpawnError(f"actor {rec.name!r} failed to start: {type(exc).__name__}: "
                             f"{exc}\n{rec.start_error}") from None
        rec.instance = obj
        rec.pid = os.getpid()

    def call(self, name: str, method: str, args, kwargs, reply: bool):
        rec = self._records.get(name)
        if rec is None or self.closed:
            err = ActorDiedError(name, "is not running (system closed or unknown)")
            return client_mod.resolved(name, error=err) if reply else None
        if rec.state != "alive":
            err = (ActorGaveUp(name) if rec.state == "gave_up"
                   else ActorDiedError(name, f"is {rec.state}"))
            return client_mod.resolved(name, error=err) if reply else None
        a, kw = codec.roundtrip([list(args), kwargs])  # CodecError in the caller, as over wire
        fn = getattr(rec.instance, method, None) if not method.startswith("_") else None
        if fn is None or not callable(fn):
            err = RemoteError("AttributeError", f"{type(rec.instance).__qualname__} has no "
                              f"public method {method!r}", "", name)
            return client_mod.resolved(name, error=err) if reply else None
        try:
            value = fn(*a, **kw)
            if reply:
                value = codec.roundtrip(value)
        except Exception as exc:
            if not reply:
                traceback.print_exc()
                return None
            err = RemoteError(type(exc).__name__, str(exc), traceback.format_exc(), name,
                              root_type_of(exc))
            return client_mod.resolved(name, error=err)
        return client_mod.resolved(name, value) if reply else None

    def kill(self, name: str) -> None:
        """Drop the actor's state as if its process had died, then restart it by policy."""
        rec = self._record(name)
        if rec.state != "alive":
            return
        rec.instance = None
        rec.state = "restarting"
        self._event("actor_died", name=name, pid=rec.pid, incarnation=rec.incarnation,
                    reason="killed (system.kill)", exitcode=None)
        self._after_death(rec)
        self._write_table()

    def _after_death(self, rec: ActorRecord) -> None:
        died_at = time.monotonic()
        while (why := self._give_up_reason(rec, time.monotonic())) is None:
            try:
                self._construct(rec)
            except SpawnError as exc:
                self._event("actor_died", name=rec.name, pid=rec.pid,
                            incarnation=rec.incarnation, reason=f"restart failed: {exc}",
                            exitcode=None)
                continue
            rec.state = "alive"
            self._event("actor_restarted", name=rec.name, pid=rec.pid,
                        incarnation=rec.incarnation, restarts=rec.restarts,
                        downtime_s=round(time.monotonic() - died_at, 4))
            return
        rec.state = "gave_up"
        self._event("actor_gave_up", name=rec.name, restarts=rec.restarts, reason=why)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for rec in self._records.values():
            if rec.state in ("alive", "starting", "restarting"):
                rec.state = "stopped"
            rec.instance = None
        client_mod.local_systems.pop(self.id, None)
        self._write_table()
        self.log.close()
