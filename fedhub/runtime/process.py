"""Process mode: every actor is its own OS process; the calling process supervises them.

A supervisor thread watches every child's process sentinel and liveness, restarts by policy
(`Restart`: at most N restarts in T seconds), writes `events.jsonl` and `actors.json`, and
publishes events on a PUB socket that every caller subscribes to, so pending calls to a dead
actor fail at once with `ActorDiedError`.

Liveness: the child's heartbeat thread beats every `heartbeat_interval`. An actor silent for
`interval x liveness` is declared frozen only if it also made no progress: when a beat is late
the supervisor samples the process's state and CPU time in /proc. A stopped process (SIGSTOP,
state T/t) is frozen; a silent one whose CPU time still advances is busy (a long C call holding
the GIL, a long decode) and is left alone (`actor_busy` event); a silent one with no CPU
progress (blocked holding the GIL, deadlocked) is hung and is killed. See docs/runtime.md.
"""

from __future__ import annotations

import atexit
import multiprocessing
import multiprocessing.connection
import os
import secrets
import shutil
import signal
import socket
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import zmq

from fedhub.runtime import allocator as allocator_mod
from fedhub.runtime import client as client_mod
from fedhub.runtime import protocol
from fedhub.runtime.actor import child_main
from fedhub.runtime.errors import SpawnError
from fedhub.runtime.handle import ActorHandle
from fedhub.runtime.keys import load_keys
from fedhub.runtime.procs import kill_pid
from fedhub.runtime.supervisor import MAX_MESSAGE_BYTES, Supervision
from fedhub.runtime.system import ActorRecord, Restart, System

_IPC_MAX = 107  # sun_path is 108 bytes, NUL included
_open_process_system: ProcessSystem | None = None
_forkserver_preload: tuple[str, ...] | None = None


def _forget_forkserver_after_fork() -> None:
    """A process forked from one that started the forkserver must start its own: the parent's
    server is not its child, and multiprocessing's liveness check of it (waitpid) fails with
    ECHILD. Only the stdlib's private fields can say so; absent ones are left alone."""
    global _forkserver_preload
    import multiprocessing.forkserver as fs

    server = getattr(fs, "_forkserver", None)
    for name in ("_forkserver_pid", "_forkserver_address", "_forkserver_alive_fd"):
        if server is not None and hasattr(server, name):
            setattr(server, name, None)
    _forkserver_preload = None


os.register_at_fork(after_in_child=_forget_forkserver_after_fork)


def current() -> ProcessSystem | None:
    """The open process-mode system of this process (the supervisor), if any."""
    s = _open_process_system
    return None if s is None or s.closed else s


def _sock_dir(run_dir: Path) -> tuple[Path, bool]:
    """ipc socket directory (0700): `run_dir/sock`, or a short temp dir if that path is long."""
    d = (run_dir / "sock").resolve()
    if len(str(d)) + 65 <= _IPC_MAX:  # "/" + a 64-char name
        d.mkdir(mode=0o700, exist_ok=True)
        os.chmod(d, 0o700)
        return d, False
    return Path(tempfile.mkdtemp(prefix="fedhub-")), True  # mkdtemp is 0700


def _mp_context(start_method: str, preload: tuple[str, ...]):
    """The multiprocessing context of the actors (public API only).

    forkserver: the server is started by the first actor's start with the preload list set
    here; it lives as long as this process. A later system asking for more modules does not
    restart it (that needs private API): its actors import those modules themselves."""
    global _forkserver_preload
    if start_method not in ("forkserver", "spawn"):
        raise ValueError(f"start_method must be 'forkserver' or 'spawn', got {start_method!r}")
    if start_method == "forkserver" and "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        mods = tuple(dict.fromkeys((*(_forkserver_preload or ()), "fedhub.runtime.actor",
                                    *preload)))
        if mods != _forkserver_preload:
            ctx.set_forkserver_preload(list(mods))  # effective if the server is not running yet
            _forkserver_preload = mods
        return ctx
    return multiprocessing.get_context("spawn")


class ProcessSystem(Supervision, System):
    """Every actor is its own OS process; this process supervises them."""

    mode = "process"

    def __init__(self, run_dir, *, transport: str = "ipc", host: str = "127.0.0.1",
                 curve_keys: str | os.PathLike | None = None, heartbeat_interval: float = 0.5,
                 heartbeat_liveness: int = 6, grace_period: float = 3.0,
                 start_timeout: float = 60.0, max_message_bytes: int = 1 << 30,
                 preload: tuple[str, ...] | list[str] = (), start_method: str = "forkserver",
                 threads_per_actor: int = 1, allocator: str = "reuse", capture_output: bool = True,
                 handle_signals: bool = True, auth: bool = True):
        global _open_process_system
        if _open_process_system is not None and not _open_process_system.closed:
            raise RuntimeError("a process-mode system is already open in this process; close it "
                               "first (one supervisor per process)")
        if transport not in ("ipc", "tcp"):
            raise ValueError(f"transport must be 'ipc' or 'tcp', got {transport!r}")
        if curve_keys is not None and transport != "tcp":
            raise ValueError("curve_keys needs transport='tcp' (ipc is protected by the 0700 dir)")
        allocator_mod.checked(allocator)
        super().__init__(run_dir)
        # The run's secret: made here, handed to the actors only inside their start spec (the
        # multiprocessing pipe to the child, never argv, environ or a file); every call and
        # supervisor message must start with it. `auth=False` (measurement only) sends none.
        self.token = secrets.token_bytes(protocol.TOKEN_BYTES) if auth else b""
        self._sup_rejected = self._sup_reject_told = 0
        self._sup_reject_reported = 0.0
        self._sup_reject_reason = ""
        self.transport, self.host = transport, host
        self.heartbeat_interval = float(heartbeat_interval)
        self.heartbeat_liveness = int(heartbeat_liveness)
        self.grace_period = float(grace_period)
        self.start_timeout = float(start_timeout)
        self.max_message_bytes = int(max_message_bytes)
        self.threads_per_actor = int(threads_per_actor)
        self.allocator = allocator  # every actor process's `fedhub.runtime.allocator` mode
        self.log_dir = None
        if capture_output:
            self.log_dir = self.run_dir / "logs"
            self.log_dir.mkdir(mode=0o700, exist_ok=True)
        self._curve_server = self._curve_client = None
        if curve_keys is not None:
            k = load_keys(curve_keys)
            self._curve_server = {"server_public": k.server_public, "server_secret":
                                  k.server_secret, "authorized": list(k.authorized)}
            self._curve_client = {"public": k.client_public, "secret": k.client_secret,
                                  "server": k.server_public}
        self.sock_dir, self._tmp_sock_dir = _sock_dir(self.run_dir)
        self.mp = _mp_context(start_method, tuple(preload))
        self.ctx = zmq.Context()
        self.supervisor_address = f"ipc://{self.sock_dir}/_sup"
        self.events_address = f"ipc://{self.sock_dir}/_events"
        self._pull = self.ctx.socket(zmq.PULL)
        self._pull.linger = 0
        self._pull.maxmsgsize = MAX_MESSAGE_BYTES
        self._pull.bind(self.supervisor_address)
        self._pub = self.ctx.socket(zmq.PUB)
        self._pub.linger = 0
        self._pub.sndhwm = 100_000
        self._pub.bind(self.events_address)
        self.actors_at = (f"ipc://{self.sock_dir}/" if transport == "ipc"
                          else f"tcp://{host}:")
        self.client = client_mod.Client(self.ctx, self.events_address, self._curve_client,
                                        self.max_message_bytes, self.token, self.actors_at)
        client_mod.set_client(self.client)
        self._closing = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._pending_events: list[dict] = []
        self._table_dirty = False
        self._thread = threading.Thread(target=self._supervise, name="fedhub-supervisor",
                                        daemon=True)
        self._thread.start()
        self._old_handlers: dict = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM,):
                if signal.getsignal(sig) in (signal.SIG_DFL, None):
                    self._old_handlers[sig] = signal.signal(sig, _raise_system_exit)
        atexit.register(self.close)
        _open_process_system = self
        self._write_table()

    # -- spawning ----------------------------------------------------------------------
    def _address_ahead(self, name: str) -> str | None:
        return self._address_of(name) if self.transport == "ipc" else None

    def _address_of(self, name: str, port: int | None = None) -> str:
        if self.transport == "ipc":
            return f"ipc://{self.sock_dir}/{name}"
        return f"tcp://{self.host}:{port if port else '*'}"

    def spawn(self, cls, name: str, args=(), kwargs=None, restart: Restart | None = None,
              labels: dict | None = None, *, port: int | None = None) -> ActorHandle:
        """Start actor `cls(*args, **kwargs)` in its own process; returns once it serves.

        `SpawnError` if the class cannot be imported there or the constructor raises."""
        return self._await_start(self._begin(cls, name, args, kwargs, restart, labels, port),
                                 time.monotonic() + self.start_timeout)

    def spawn_all(self, requests) -> list[ActorHandle]:
        """Start every requested actor's process at once, then wait for all (see System)."""
        recs = []
        for r in requests:
            r = dict(r)
            recs.append(self._begin(r.pop("cls"), r.pop("name"), r.pop("args", ()),
                                    r.pop("kwargs", None), r.pop("restart", None),
                                    r.pop("labels", None), r.pop("port", None), **r))
        # A group of n starting at once shares the machine: each may take the time n started
        # one at a time would (n x start_timeout), here and in the supervisor's start check.
        budget = self.start_timeout * max(1, len(recs))
        for rec in recs:
            rec.start_budget = budget
        deadline = time.monotonic() + budget
        return [self._await_start(rec, deadline) for rec in recs]

    def _begin(self, cls, name, args, kwargs, restart, labels, port=None, **unknown) -> ActorRecord:
        if unknown:
            raise TypeError(f"spawn() got unexpected arguments {sorted(unknown)}")
        rec = self._new_record(cls, name, args, kwargs, restart, labels,
                               lambda n: self._address_of(n, port))
        with self._lock:
            self._start(rec)
        return rec

    def _await_start(self, rec: ActorRecord, deadline: float) -> ActorHandle:
        name = rec.name
        left = max(0.0, deadline - time.monotonic())
        if not rec.ready.wait(left) or rec.state != "alive":
            if rec.state == "starting":
                rec.kill_reason = "start timeout"
                kill_pid(rec.pid)
            with self._lock:
                rec.state = "dead"
            self._write_table()
            raise SpawnError(f"actor {name!r} ({rec.cls}) failed to start: "
                             f"{rec.start_error or 'no ready signal within start_timeout'}")
        return ActorHandle(rec.name, rec.address, rec.cls)

    def _spec(self, rec: ActorRecord) -> bytes:
        log = str(self.log_dir / f"{rec.name}.log") if self.log_dir else None
        return msgpack.packb({
            "name": rec.name, "cls": rec.cls, "args": rec.args, "incarnation": rec.incarnation,
            "address": rec.address, "supervisor": self.supervisor_address,
            "events": self.events_address, "actors_at": self.actors_at,
            "supervisor_pid": os.getpid(),
            "heartbeat_interval": self.heartbeat_interval,
            "max_message_bytes": self.max_message_bytes, "threads": self.threads_per_actor,
            "allocator": self.allocator,
            "log": log, "curve": self._curve_server, "client_curve": self._curve_client,
            "on_restart": rec.restart.on_restart, "restarts": rec.restarts,
            "token": self.token,
        }, use_bin_type=True)

    def _start(self, rec: ActorRecord) -> None:
        """Start a process for `rec` (caller holds the lock)."""
        rec.ready.clear()
        rec.start_error = None
        rec.state = "starting" if rec.incarnation == 0 else "restarting"
        proc = self.mp.Process(target=child_main, args=(self._spec(rec),),
                               name=f"fedhub-actor-{rec.name}", daemon=False)
        proc.start()
        rec.proc, rec.pid, rec.exited = proc, proc.pid, False
        self._procs_started += 1
        rec.started_at = time.monotonic()
        self._wake()
        self._table_dirty = True

    def kill(self, name: str) -> None:
        """SIGKILL the actor's process (fault injection); it is then handled as dead."""
        rec = self._record(name)
        with self._lock:
            if rec.proc is not None and not rec.exited:
                rec.kill_reason = "killed (system.kill)"
                kill_pid(rec.pid)

    # -- events ------------------------------------------------------------------------
    def _event(self, kind: str, **fields) -> dict:
        ev = self.log.event(kind, **fields)
        if threading.current_thread() is self._thread:
            self._publish(ev)
        else:  # the PUB socket belongs to the supervisor thread
            with self._lock:
                self._pending_events.append(ev)
            self._wake()
        return ev

    def _publish(self, ev: dict) -> None:
        try:
            self._pub.send_multipart([ev["kind"].encode(), msgpack.packb(ev, default=str)],
                                     zmq.NOBLOCK)
        except zmq.Again:
            pass

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except (BlockingIOError, OSError):
            pass

    # -- closing -----------------------------------------------------------------------
    def close(self) -> None:
        """Stop every actor (SIGTERM, then SIGKILL after `grace_period`), remove the sockets."""
        global _open_process_system
        with self._lock:
            if self.closed:
                return
            self.closed = self._closing = True
        # Stop the supervisor thread first: from here on only this thread touches processes.
        try:
            self._wake_w.send(b"q")
        except OSError:
            pass
        self._thread.join(timeout=10)
        procs = [r.proc for r in self._records.values() if r.proc is not None and not r.exited]
        for p in procs:
            kill_pid(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_period
        alive = list(procs)
        while alive and time.monotonic() < deadline:
            multiprocessing.connection.wait([p.sentinel for p in alive],
                                            timeout=max(0.0, deadline - time.monotonic()))
            alive = [p for p in alive if p.exitcode is None]
        for p in alive:
            kill_pid(p.pid)
        for p in procs:
            p.join(timeout=5)
        self._mark_stopped()
        self.client.close()
        client_mod.set_client(None)
        self._pull.close(0)
        self._pub.close(0)
        self.ctx.term()
        self._wake_r.close()
        self._wake_w.close()
        self.log.close()
        if self._tmp_sock_dir:
            shutil.rmtree(self.sock_dir, ignore_errors=True)
        else:
            for f in self.sock_dir.iterdir():
                f.unlink(missing_ok=True)
            try:
                self.sock_dir.rmdir()
            except OSError:
                pass
        for sig, old in self._old_handlers.items():
            if signal.getsignal(sig) is _raise_system_exit:
                signal.signal(sig, old)
        atexit.unregister(self.close)
        if _open_process_system is self:
            _open_process_system = None


def _raise_system_exit(signum, frame):
    raise SystemExit(128 + signum)
