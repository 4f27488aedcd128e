"""Ray mode, the actor side and the caller side: `_Host` (the body of every Ray actor), the
event sink, and `RayClient` (futures over Ray object refs, broadcasts put once). The system
(driver side) is `fedhub.runtime.ray_backend`; the design is described there."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import threading
import time
import traceback

import numpy as np

from fedhub.runtime import allocator, codec, pending, procs
from fedhub.runtime import client as client_mod
from fedhub.runtime.errors import ActorDiedError, ActorGaveUp, GetTimeout, RemoteError, root_type_of
from fedhub.runtime.handle import resolve_class

INSTALL_HINT = ("runtime.mode 'ray' needs Ray, which is not installed: "
                "pip install 'fedhub[ray]'  (or: pip install 'ray>=2.9')")
_KV_NS = "fedhub"  # Ray internal KV namespace of the restart counters
#: Ray's inline limit (100 KiB by default): an argument below it travels in the task itself,
#: so `pack` groups smaller buffers under it; a broadcast shares its buffers through one
#: object-store put from this size on.
INLINE_LIMIT_BYTES = 100 * 1024
#: How often a caller looks at the processes of its calls in flight (a /proc read each).
PROC_LOOK_S = 0.02
#: A death seen in /proc is news to Ray for a few tenths of a second: a probe sent before Ray
#: knows is held until well after the actor is back (measured: sent 0-0.31 s after a kill,
#: failed at 1.1-1.7 s; sent from 0.41 s on, answered once it was back, at 0.55 s), and
#: probing that early every 50 ms slowed the restarts themselves (the watcher, tried so: a
#: 6-round kill=1/s run 112 s, 28 s with this wait; docs/benchmarks.md, "Ray mode", ninth
#: session). So after such a death the first probe waits this long.
SEEN_DEATH_WAIT_S = 0.5
# `wait_alive`'s probes: the first gap between two probes is this, each next one doubled up
# to the max; the latest few stay outstanding (any may answer first).
_ALIVE_PROBE_S = 0.05
_ALIVE_PROBE_MAX_S = 0.2
_ALIVE_PROBES_KEPT = 8


class RayMissing(ImportError):
    """Ray is not installed (the message says how to install it)."""


def require_ray():
    """Import and return the `ray` module, or raise `RayMissing` with the install command."""
    try:
        import ray
    except ImportError as exc:
        raise RayMissing(f"{INSTALL_HINT} ({exc})") from None
    return ray


def buffers_of(bufs) -> list[np.ndarray]:
    """Codec buffers as flat uint8 arrays: the type Ray moves through its object store."""
    return [b if isinstance(b, np.ndarray) else np.frombuffer(b, np.uint8) for b in bufs]


def pack(bufs) -> list:
    """Codec buffers as Ray task arguments: each run of buffers that together stay under Ray's
    inline limit as one list (inlined in the task), each bigger buffer alone (through the object
    store, read zero-copy). Ray's cost per argument is about that of one empty call's side, so a
    message of twenty small arrays goes as one argument, not twenty."""
    out: list = []
    run: list[np.ndarray] = []
    size = 0
    for a in buffers_of(bufs):
        big = a.nbytes >= INLINE_LIMIT_BYTES
        if run and (big or size + a.nbytes >= INLINE_LIMIT_BYTES):  # in order: the run goes first
            out.append(run)
            run, size = [], 0
        if big:
            out.append(a)
            continue
        run.append(a)
        size += a.nbytes
    if run:
        out.append(run)
    return out


def unpack(args) -> list:
    """`pack`'s arguments (and a broadcast's one shared list) back into the codec's buffers."""
    bufs: list = []
    for a in args:
        if isinstance(a, list):
            bufs.extend(a)
        else:
            bufs.append(a)
    return bufs


def wait_any(ray, refs: list, timeout_s: float) -> list:
    """The refs that are ready: wait up to `timeout_s` for the first, then take every other
    one that is in already (`ray.wait` for all would sleep out the whole timeout)."""
    ready, _ = ray.wait(refs, num_returns=1, timeout=timeout_s)
    if ready:
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
    return ready


def unavailable_errors(ray) -> tuple:
    """Ray's "restarting, ask again" error (ActorUnavailableError, newer Rays only)."""
    e = getattr(ray.exceptions, "ActorUnavailableError", None)
    return (e,) if e is not None else ()


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


# ---------------------------------------------------------------------------------------------
# The actor side: one Ray actor per fedhub actor
# ---------------------------------------------------------------------------------------------


class _Host:
    """Body of every Ray actor: builds the fedhub actor and runs its calls (turned into a Ray
    actor class by `host_class`)."""

    def __init__(self, spec: dict, header: bytes, *buffers):
        import ray

        ctx = ray.get_runtime_context()
        os.umask(0o077)  # what an actor writes is the run's alone (as in process mode)
        # Every reply names the process that made it, so a caller on the same node can tell
        # at once when that process is gone (`RayClient`: Ray itself fails a call in flight to
        # a killed actor only 1.1-1.7 s later, after the actor already serves again).
        self.ident = (os.getpid(), ctx.get_node_id())
        allocator.tune(spec.get("allocator", "reuse"))
        self.name = spec["name"]
        self.restarts = _count_start(spec, ctx.was_current_actor_reconstructed)
        threads = int(spec.get("threads", 1))
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))
        if "torch" in __import__("sys").modules:
            import torch

            torch.set_num_threads(threads)
        if not isinstance(client_mod.current_client(), RayClient):
            client_mod.set_client(RayClient(spec["namespace"]))
        client_mod.current_client().actor_name = self.name  # one actor per Ray worker process
        cls = resolve_class(spec["cls"])
        a, kw = codec.decode(header, unpack(buffers))
        self.obj = cls(*a, **kw)
        if self.restarts and spec.get("on_restart"):
            getattr(self.obj, spec["on_restart"])(self.restarts)

    def call(self, method: str, header: bytes, *buffers):
        """Run `method` with the codec-encoded arguments; ("ok", header, buffers) or
        ("error", type, message, traceback). The buffers come as `pack` sent them, or as one list
        (a broadcast's buffers, put in the object store once for all receivers)."""
        buffers = unpack(buffers)
        fn = getattr(self.obj, method, None) if not method.startswith("_") else None
        if fn is None or not callable(fn):
            return ("error", "AttributeError", f"{type(self.obj).__qualname__} has no public "
                    f"method {method!r}", "")
        try:
            a, kw = codec.decode(header, buffers)
            value = fn(*a, **kw)
            out, bufs = codec.encode(value)
        except Exception as exc:
            return ("error", type(exc).__name__, str(exc), traceback.format_exc(),
                    root_type_of(exc))
        return ("ok", out, buffers_of(bufs), self.ident)

    def _fedhub_info(self) -> dict:
        """Liveness probe of the driver's watcher: which process serves now."""
        import ray

        return {"pid": os.getpid(), "restarts": self.restarts,
                "node": ray.get_runtime_context().get_node_id()}


def _count_start(spec: dict, reconstructed: bool) -> int:
    """Restarts of this actor so far (for `on_restart`), kept in Ray's KV store across processes."""
    try:
        from ray.experimental import internal_kv as kv
    except ImportError:
        return int(bool(reconstructed))
    key = f"{spec['namespace']}/{spec['name']}/restarts".encode()
    n = int(kv._internal_kv_get(key, namespace=_KV_NS) or 0)
    if reconstructed:
        n += 1
        kv._internal_kv_put(key, str(n).encode(), overwrite=True, namespace=_KV_NS)
    return n


class EventSink:
    """Events that actors emit (`rt.emit` inside an actor), until the driver's watcher takes
    them and writes them to the run dir. An async Ray actor: `take` waits (up to `wait_s`) for
    an event to arrive while `put`s go on, so the watcher need not ask in a loop (asking every
    20 ms kept 0.2 of a core busy in the sink and the driver of an idle run)."""

    def __init__(self):
        self.events: list[dict] = []
        self.arrived = asyncio.Event()

    async def put(self, ev: dict) -> None:
        self.events.append(ev)
        self.arrived.set()

    async def wake(self) -> None:
        """End a waiting `take` now (the watcher is stopping)."""
        self.arrived.set()

    async def take(self, wait_s: float = 0.0) -> list[dict]:
        if not self.events and wait_s > 0:
            self.arrived.clear()
            try:
                await asyncio.wait_for(self.arrived.wait(), wait_s)
            except asyncio.TimeoutError:
                pass
        out, self.events = self.events, []
        return out


SINK_NAME = "fedhub-events"  # the sink's Ray actor name (not a valid fedhub name: cannot clash)


def emit_from_actor(kind: str, fields: dict) -> bool:
    """Send an application event to the driver if this process is a ray-mode actor."""
    c = client_mod.current_client()
    if not isinstance(c, RayClient) or c.driver:
        return False
    c.actor(SINK_NAME).put.remote({"kind": kind, "actor": c.actor_name, **fields})
    return True


_host_remote = None


_PROBE_GROUP = "fedhub_probe"


def host_class():
    global _host_remote
    if _host_remote is None:
        ray = require_ray()
        # The liveness probe runs in its own thread (a concurrency group of one), so it answers
        # while a long call runs; calls stay in the default group: in order, one at a time.
        ray.method(concurrency_group=_PROBE_GROUP)(_Host._fedhub_info)
        _host_remote = ray.remote(concurrency_groups={_PROBE_GROUP: 1})(_Host)
    return _host_remote


# ---------------------------------------------------------------------------------------------
# The caller side: futures over Ray object refs
# ---------------------------------------------------------------------------------------------


class RayClient(pending.PendingCalls):
    """Process-wide caller of `ray://` handles; the `client.Client` interface `rt.get`, `rt.wait`
    and `rt.retry` poll (lock, poll, wait_alive, known, close)."""

    def __init__(self, namespace: str, driver: bool = False):
        self.namespace = namespace
        self.driver = driver
        self.actor_name: str | None = None  # in an actor's process: the actor it hosts
        self.lock = threading.RLock()
        self.pending: dict = {}          # ObjectRef -> Future
        self.known: dict[str, int] = {}  # (incarnations are not tracked in ray mode)
        self.actors: dict = {}           # name -> Ray actor handle
        self.ids = itertools.count(1)
        self.closed = False
        self._shared: dict | None = None  # inside a broadcast: buffers' key -> (ref, buffers)
        self.failed: BaseException | None = None
        # Deaths seen at once on this node: the process (pid, start time) of each actor's
        # incarnation last heard from here, and of each call in flight to such a process.
        self.procs: dict[str, tuple[int, int]] = {}
        self._sent_to: dict = {}         # ObjectRef -> (pid, start)
        self._node: str | None = None
        self._looked = 0.0               # when the processes of calls in flight were looked at
        self._seen_dead: dict[str, float] = {}  # name -> when its process was seen gone

    @contextlib.contextmanager
    def broadcast(self):
        """Calls sent inside share their buffers: the same arrays (e.g. θ sent to every
        receiver of a fan-out) are put in the object store once, and every call passes that
        one reference. Only for calls sent back to back (`rt.gather`'s send loop), when no
        array can change in between."""
        if self._shared is not None:
            yield
            return
        self._shared = {}
        try:
            yield
        finally:
            self._shared = None

    def _args(self, bufs: list) -> list:
        """The call's buffers as Ray arguments: one per buffer, or, inside a broadcast and
        above Ray's inline limit, one object-store reference shared by every call with the same
        buffers (keyed by their memory: the cache holds them, so no address is reused)."""
        arrays = buffers_of(bufs)
        shared = self._shared
        if shared is None or sum(a.nbytes for a in arrays) < INLINE_LIMIT_BYTES:
            return pack(arrays)
        key = tuple((a.__array_interface__["data"][0], a.nbytes) for a in arrays)
        hit = shared.get(key)
        if hit is None:
            import ray

            hit = shared[key] = (ray.put(arrays), arrays)
            self.puts += 1
        return [hit[0]]

    puts = 0  # object-store puts of broadcast buffers (tests, benchmarks)

    def actor(self, name: str):
        a = self.actors.get(name)
        if a is None:
            import ray

            a = self.actors[name] = ray.get_actor(name, namespace=self.namespace)
        return a

    def call(self, handle, method: str, args, kwargs, reply: bool):
        if self.closed:
            raise RuntimeError("the runtime system of this process is closed")
        if self.failed is not None:
            return client_mod.resolved(handle.name, error=self.failed) if reply else None
        header, bufs = codec.encode([list(args), kwargs])
        with self.lock:
            try:
                actor = self.actor(handle.name)
            except ValueError:
                err = ActorDiedError(handle.name, "is not running (no such Ray actor)")
                return client_mod.resolved(handle.name, error=err) if reply else None
            ref = actor.call.remote(method, header, *self._args(bufs))
            if not reply:
                return None
            fut = client_mod.Future(next(self.ids), handle.name, self)
            self.pending[ref] = fut
            proc = self.procs.get(handle.name)
            if proc is not None:
                if procs.proc_start(proc[0]) == proc[1]:
                    self._sent_to[ref] = proc
                else:  # gone already: the call went to its next incarnation, watched by Ray
                    del self.procs[handle.name]
            return fut

    def _node_id(self) -> str | None:
        if self._node is None:
            import ray

            self._node = ray.get_runtime_context().get_node_id()
        return self._node

    def heard_from(self, name: str, pid, node) -> None:
        """`name`'s current incarnation runs as process `pid` on `node` (from a reply or a
        probe): on this node, calls to it are watched by that process's identity."""
        if not procs.HAVE_PROC or not isinstance(pid, int) or node != self._node_id():
            return
        known = self.procs.get(name)
        if known is not None and known[0] == pid:
            return
        start = procs.proc_start(pid)
        if start is not None:
            self.procs[name] = (pid, start)

    def _fail_calls_to_dead(self) -> None:
        """Fail every call in flight to a process of this node that is gone (looked at once
        per `PROC_LOOK_S`): the caller learns of a death in milliseconds, not when Ray gives
        the call up, and its retry waits for the restart instead (`wait_alive`)."""
        now = time.monotonic()
        if not self._sent_to or now - self._looked < PROC_LOOK_S:
            return
        self._looked = now
        gone: dict = {}
        for ref, proc in list(self._sent_to.items()):
            fut = self.pending.get(ref)
            if fut is None:
                del self._sent_to[ref]
                continue
            dead = gone.get(proc)
            if dead is None:
                dead = gone[proc] = procs.proc_start(proc[0]) != proc[1]
            if dead:
                del self._sent_to[ref], self.pending[ref]
                fut.set_error(ActorDiedError(fut.actor, f"died (its process {proc[0]} is gone)"))
                self._seen_dead[fut.actor] = now
                if self.procs.get(fut.actor) == proc:
                    del self.procs[fut.actor]

    def poll(self, timeout_ms: int) -> None:
        """Wait up to `timeout_ms` for replies and resolve their futures (caller holds the lock)."""
        import ray

        if self.fail_pending():
            return
        if not self.pending:
            time.sleep(timeout_ms / 1000)
            return
        refs = list(self.pending)
        ready = wait_any(ray, refs, timeout_ms / 1000)
        for ref in ready:
            fut = self.pending.pop(ref)
            self._sent_to.pop(ref, None)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayActorError as exc:
                fut.set_error(ActorDiedError(fut.actor, f"died ({first_line(exc)})"))
                continue
            except Exception as exc:  # e.g. the object was lost with its node
                fut.set_error(RemoteError(type(exc).__name__, str(exc), "", fut.actor))
                continue
            if out[0] == "ok":
                if len(out) > 3:
                    self.heard_from(fut.actor, *out[3])
                try:
                    fut.set_value(codec.decode(out[1], out[2]))
                except Exception as exc:
                    fut.set_error(RemoteError(type(exc).__name__, str(exc), "", fut.actor))
            else:
                fut.set_error(RemoteError(out[1], out[2], out[3], fut.actor,
                                          out[4] if len(out) > 4 else ""))
        self._fail_calls_to_dead()

    def wait_alive(self, name: str, deadline: float | None) -> None:
        """Block until `name` serves again after a death; ActorDiedError if it is gone for good.

        Ray holds a call sent while the actor is down and fails it (ActorUnavailableError)
        0.5-1.5 s after the actor is back, but answers one sent once it is back at once
        (measured: docs/benchmarks.md, "Ray mode"). So probes go out every `_ALIVE_PROBE_S`
        at first (after `SEEN_DEATH_WAIT_S` when this client saw the death in /proc), less
        often later, and the first answer of any of them ends the wait."""
        import ray

        probes: list = []
        seen = self._seen_dead.pop(name, None)  # a death seen in /proc: Ray learns of it later
        every, due = _ALIVE_PROBE_S, 0.0 if seen is None else seen + SEEN_DEATH_WAIT_S
        while True:
            now = time.monotonic()
            left = None if deadline is None else deadline - now
            if left is not None and left <= 0:
                raise GetTimeout(f"actor {name!r} did not come back in time")
            if now >= due:
                probes.append(self.actor(name)._fedhub_info.remote())
                del probes[:-_ALIVE_PROBES_KEPT]
                due, every = now + every, min(2 * every, _ALIVE_PROBE_MAX_S)
            wait = max(0.0, due - time.monotonic())
            wait = wait if left is None else min(wait, left)
            if not probes:  # none sent yet, or every one so far held and failed
                time.sleep(wait)
                continue
            for ref in wait_any(ray, probes, wait):
                probes.remove(ref)
                try:
                    info = ray.get(ref)
                except unavailable_errors(ray):
                    continue  # held while it was down: a later probe tells
                except ray.exceptions.RayActorError:
                    raise ActorGaveUp(name) from None
                self.heard_from(name, info.get("pid"), info.get("node"))
                return

    def close(self) -> None:
        with self.lock:
            self._close_pending()
