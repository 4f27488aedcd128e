"""Ray mode: the runtime's API (spawn, `.remote()`, get/wait, tell, kill, restarts, events)
backed by Ray actors, for runs that outgrow one machine.

Each fedhub actor is one named Ray actor (`_Host`, in the system's own Ray namespace) that wraps
an instance of the plain actor class. Handles stay fedhub handles (`ray://<namespace>/<name>`),
so they travel inside messages and work in any Ray worker of the cluster: the `RayClient` that
serves them is the process-wide client (`client.set_client`), in the driver and in every actor.

What travels how (no array is pickled into a message):
- a call's arguments and a reply are encoded by fedhub's codec into a msgpack header (bytes)
  plus one flat uint8 numpy buffer per array. The buffers go as *top-level* arguments of the
  Ray task (and a reply as a list of them), so Ray's own numpy path carries them: a buffer over
  Ray's inline limit (100 KiB) alone, through the shared-memory object store, read zero-copy
  (read-only) on the other side; smaller ones packed into lists that each stay under the limit,
  inlined in the task spec (`ray_actor.pack`: Ray's cost per argument is about that of an empty
  call's side, and a call's twenty small arrays went as twenty). Ray pickles only the small
  envelope (method name, header bytes, array metadata), never array bytes.
- the header keeps the message typed exactly as in process mode (same codec, same checks).

Restarts: a `Restart(intensity=N, period=T)` maps to Ray's `max_restarts=-1` (Ray restarts the
process; intensity 0: `max_restarts=0`) and `max_task_retries=0` (a call in flight when the
actor dies fails with `ActorDiedError`, as in process mode, and the caller decides: `rt.retry`,
`rt.gather(attempts=)`). The N-in-T window is enforced here: a watcher thread in the driver
notices every death (its outstanding `_fedhub_info` probe fails), emits `actor_died`, and either
counts the restart (`actor_restarted` once the new process answers) or kills the actor for good
with `ray.kill(no_restart=True)` and emits `actor_gave_up`.

Placement: `spawn(..., resources={"node_b": 0.001}, scheduling="spread")`; the builder derives
them from the config's `placement:` section (fedhub.actors.topology). Actors reserve no CPUs
(`num_cpus=0`): Ray's CPU accounting would otherwise cap actors per node at its core count.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import tempfile
import threading
import time
import traceback

from fedhub.runtime import allocator as allocator_mod
from fedhub.runtime import client as client_mod
from fedhub.runtime import runlog
from fedhub.runtime.errors import (
    SpawnError,
    SupervisorError,
)
from fedhub.runtime.handle import ActorHandle
from fedhub.runtime.procs import proc_state
from fedhub.runtime.ray_actor import (  # noqa: F401 - INSTALL_HINT, RayMissing: this module's API
    INSTALL_HINT,
    SINK_NAME,
    EventSink,
    RayClient,
    RayMissing,
    emit_from_actor,
    first_line,
    host_class,
    pack,
    require_ray,
    unavailable_errors,
    wait_any,
)
from fedhub.runtime.system import Restart, System

_CLOSE_WAIT_S = 5.0  # close(): how long a restarting actor may take to report back
_RESTART_PROBE_S = 0.05  # how often a restarting actor is probed afresh
_open_system: RaySystem | None = None

# ---------------------------------------------------------------------------------------------
# The system (driver side)
# ---------------------------------------------------------------------------------------------


#: Ray settings for a local Ray instance of fedhub's own, given as environment variables to the
#: processes `ray.init` starts (a user's own setting of the same name wins):
#: - no idle workers started ahead for the first driver: fedhub's actors never run on them (each
#:   gets a worker started for it), so on a 2-core box they only took CPU from the start-up
#:   (smoke's start-up 0.89x without them, paired over five runs each). Tried and left out:
#:   `RAY_timeout_ms_task_wait_for_death_info=100` fails a call in flight to a killed actor
#:   after ~0.5 s instead of ~1.5 s, but a 30-round kill=1/s chaos run then took 21.6x its clean
#:   run against 4.6x without it, one run each (docs/benchmarks.md, "Ray mode").
RAY_ENV = {"RAY_prestart_worker_first_driver": "0"}


@contextlib.contextmanager
def _ray_settings():
    """`RAY_ENV` in this process's environment while a local Ray instance starts. Environment
    variables rather than `_system_config`: a Ray release that does not know a setting ignores
    it, where an unknown `_system_config` key stops its GCS."""
    added = {k: v for k, v in RAY_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


class RaySystem(System):
    """Every actor is a named Ray actor; this process (the Ray driver) keeps the table and events.

    `ray_address`: None starts a local Ray instance (`num_cpus`, no dashboard) and stops it at
    close; "auto" or "host:port" joins a running cluster (left running). Process-mode options
    (transport, preload, ...) are accepted and ignored."""

    mode = "ray"

    def __init__(self, run_dir, *, ray_address: str | None = None, num_cpus: int | None = None,
                 heartbeat_interval: float = 0.5, heartbeat_liveness: int = 6,
                 start_timeout: float = 120.0, threads_per_actor: int = 1, allocator: str = "reuse",
                 namespace: str | None = None, **_process_options):
        ray = require_ray()
        allocator_mod.checked(allocator)
        super().__init__(run_dir)
        self.ray = ray
        self.namespace = namespace or f"fedhub-{os.getpid()}-{secrets.token_hex(3)}"
        self.heartbeat_interval = float(heartbeat_interval)
        self.heartbeat_liveness = int(heartbeat_liveness)
        self.start_timeout = float(start_timeout)
        self.failure: str | None = None
        self.threads_per_actor = int(threads_per_actor)
        self.allocator = allocator  # every actor host's `fedhub.runtime.allocator` mode
        self.owns_ray = not ray.is_initialized()
        self._ray_tmp: str | None = None
        if self.owns_ray:
            env = {k: os.environ.get(k, "1") for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                       "MKL_NUM_THREADS")}
            # No `preload` here (unlike the forkserver): every actor and every restart gets a
            # worker process of its own (started for it, or idle since shortly before), so a
            # module imported by every worker is paid for by each, also by those that never
            # need it (torch: ~1.5 CPU-s per worker, ~3.5 s of smoke's start-up on 2 cores;
            # restarts measured 0.14-1.79 s without it, 0.72-1.65 s with torch preloaded:
            # docs/benchmarks.md, "Ray mode on a quiet box").
            kw = dict(namespace=self.namespace, include_dashboard=False, log_to_driver=False,
                      runtime_env={"env_vars": env})
            if ray_address is None:
                # A private temp dir (short: Ray's unix socket paths live in it), removed at
                # close, so runs leave no session dirs behind in /tmp/ray.
                self._ray_tmp = tempfile.mkdtemp(prefix="fedhub-ray-")
                with _ray_settings():
                    ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1,
                             _temp_dir=self._ray_tmp, **kw)
            else:
                ray.init(address=ray_address, **kw)
        self.client = RayClient(self.namespace, driver=True)
        client_mod.set_client(self.client)
        self._sink = ray.remote(EventSink).options(name=SINK_NAME, namespace=self.namespace,
                                                    num_cpus=0).remote()
        self._actors: dict = {}           # name -> Ray actor handle
        self._nodes: dict[str, str] = {}  # name -> Ray node id
        self._stop = threading.Event()
        self._node = ray.get_runtime_context().get_node_id()
        self._watcher = threading.Thread(target=self._watch, name="fedhub-ray-watcher",
                                         daemon=True)
        self._watcher.start()
        global _open_system
        _open_system = self
        self._write_table()

    # -- spawning ----------------------------------------------------------------------
    def spawn(self, cls, name: str, args=(), kwargs=None, restart: Restart | None = None,
              labels: dict | None = None, *, resources: dict | None = None,
              scheduling: str | None = None) -> ActorHandle:
        """Start `cls(*args, **kwargs)` as a named Ray actor; returns once it serves.

        `resources`: Ray custom resources it needs (placement); `scheduling`: "spread" or None.
        `SpawnError` if the constructor raises or it does not start within `start_timeout`."""
        return self._await_start(*self._begin(cls, name, args, kwargs, restart, labels,
                                               resources, scheduling))

    def spawn_all(self, requests) -> list[ActorHandle]:
        """Create every requested Ray actor at once, then wait for all (see System)."""
        started = []
        for r in requests:
            r = dict(r)
            started.append(self._begin(r.pop("cls"), r.pop("name"), r.pop("args", ()),
                                       r.pop("kwargs", None), r.pop("restart", None),
                                       r.pop("labels", None), r.pop("resources", None),
                                       r.pop("scheduling", None), **r))
        # A group of n starting at once may take what n one at a time would (n x timeout).
        deadline = time.monotonic() + self.start_timeout * max(1, len(started))
        return [self._await_start(*s, deadline=deadline) for s in started]

    def _address_ahead(self, name: str) -> str:
        return f"ray://{self.namespace}/{name}"

    def _begin(self, cls, name, args, kwargs, restart, labels, resources, scheduling,
               **unknown):
        if unknown:
            raise TypeError(f"spawn() got unexpected arguments {sorted(unknown)}")
        rec = self._new_record(cls, name, args, kwargs, restart, labels, self._address_ahead)
        spec = {"name": name, "cls": rec.cls, "namespace": self.namespace,
                "threads": self.threads_per_actor, "allocator": self.allocator,
                "on_restart": rec.restart.on_restart}
        opts = dict(name=name, namespace=self.namespace, num_cpus=0, max_task_retries=0,
                    max_restarts=-1 if rec.restart.intensity > 0 else 0)
        if resources:
            opts["resources"] = {str(k): float(v) for k, v in resources.items()}
        if scheduling == "spread":
            opts["scheduling_strategy"] = "SPREAD"
        elif scheduling not in (None, "pack"):
            raise ValueError(f"scheduling must be 'pack', 'spread' or None, got {scheduling!r}")
        actor = host_class().options(**opts).remote(spec, rec.args[0], *pack(rec.args[1:]))
        return rec, actor, opts, actor._fedhub_info.remote()

    def _await_start(self, rec, actor, opts, probe, deadline: float | None = None) -> ActorHandle:
        ray, name = self.ray, rec.name
        left = self.start_timeout if deadline is None else max(1.0, deadline - time.monotonic())
        try:
            info = ray.get(probe, timeout=left)
        except Exception as exc:
            ray.kill(actor, no_restart=True)
            with self._lock:
                rec.state = "dead"
            self._write_table()
            if isinstance(exc, ray.exceptions.GetTimeoutError):
                why = (f"not started within start_timeout={self.start_timeout:g} s (are the "
                       f"resources {opts.get('resources')} offered by a node?)")
            else:
                why = str(getattr(exc, "error_msg", None) or exc)
            raise SpawnError(f"actor {name!r} ({rec.cls}) failed to start: {why}") from None
        with self._lock:
            self._actors[name] = actor
            self.client.actors[name] = actor
            rec.pid, rec.state, rec.last_heartbeat = info["pid"], "alive", time.time()
            self._nodes[name] = info["node"]
        self._event("actor_started", name=name, pid=rec.pid, incarnation=0, node=info["node"])
        self._write_table()
        return ActorHandle(rec.name, rec.address, rec.cls)

    def actors(self) -> list[dict]:
        """The actors table; ray mode adds each actor's Ray `node` id."""
        with self._lock:
            return [{**r.row(), "node": self._nodes.get(r.name)} for r in self._records.values()]

    def kill(self, name: str) -> None:
        """Kill the actor's process (fault injection, any node); it is restarted by policy."""
        rec = self._record(name)
        with self._lock:
            actor = self._actors.get(name)
            if actor is None or rec.state != "alive":
                return
            rec.kill_reason = "killed (system.kill)"
        self.ray.kill(actor, no_restart=False)

    # -- the watcher: deaths, restarts, the restart window, frozen actors ------------------
    def _watch(self) -> None:
        """The watcher thread; like the process mode's supervisor it must never die silently:
        an exception ends the job (every pending and later call fails with SupervisorError)."""
        try:
            self._watch_loop()
        except BaseException as exc:
            msg = f"the ray-mode watcher failed: {type(exc).__name__}: {exc}"
            self.failure = msg
            traceback.print_exception(exc)
            try:
                self.log.event("supervisor_failed", error=msg)
            except Exception:
                pass
            self.client.fail_all(SupervisorError(msg))

    def _watch_loop(self) -> None:
        ray = self.ray
        # ObjectRef -> (record name, restarts of the record when sent, sent while restarting);
        # None: the event sink's take.
        probes: dict = {}
        sent: dict[str, float] = {}
        limit = self.heartbeat_interval * self.heartbeat_liveness
        last_pass = time.monotonic()
        while not self._stop.wait(0.02):
            now = time.monotonic()
            # Names with a probe out that was sent to a live actor (the ones judged for
            # liveness; a probe left over from a restart neither delays nor condemns).
            waiting = {p[0] for p in probes.values() if p is not None and not p[2]}
            if now - last_pass > self.heartbeat_interval * 1.5 + 0.25:
                # The watcher itself was stalled: what it did not watch it does not judge.
                for name in list(sent):
                    if name in waiting:
                        sent[name] = now
            last_pass = now
            self._judge_probes(waiting, sent, now, limit)
            if None not in probes.values():  # the sink answers when an event arrives
                probes[self._sink.take.remote(self.heartbeat_interval)] = None
            restarting = False
            with self._lock:
                for name, actor in self._actors.items():
                    rec = self._records[name]
                    restarting |= rec.state == "restarting"
                    # A live actor has one probe out at a time. A restarting one gets a fresh
                    # probe every _RESTART_PROBE_S: Ray holds a call sent before the actor is
                    # back and fails it ~2 s later, while a call sent after it is back is
                    # answered at once (measured: back after 0.35-0.98 s, docs/benchmarks.md).
                    if rec.state == "alive":
                        due = name not in waiting and \
                            now - sent.get(name, 0.0) >= self.heartbeat_interval
                    elif rec.state == "restarting":
                        due = now - sent.get(name, 0.0) >= _RESTART_PROBE_S
                    else:
                        due = False
                    if due:
                        probes[actor._fedhub_info.remote()] = (name, rec.restarts,
                                                               rec.state == "restarting")
                        sent[name] = now
            # Awake at the first answer (a death, an event), then take every answer there is.
            ready = wait_any(ray, list(probes),
                             _RESTART_PROBE_S if restarting else self.heartbeat_interval)
            changed = False
            for ref in ready:
                probe = probes.pop(ref)
                if probe is None:
                    self._take_events(ref)
                    continue
                name, restarts, while_restarting = probe
                try:
                    info = ray.get(ref)
                except unavailable_errors(ray) as exc:
                    # Only a probe sent to the live incarnation tells of its death: one sent
                    # while it restarted, or to an incarnation since replaced, is stale.
                    if not while_restarting and restarts == self._records[name].restarts:
                        changed |= self._on_death(name, exc, permanent=False)
                except ray.exceptions.RayActorError as exc:
                    # (a probe to an incarnation since replaced tells nothing of the next one)
                    if restarts == self._records[name].restarts:
                        changed |= self._on_death(name, exc, permanent=True)
                except Exception:
                    continue
                else:
                    changed |= self._on_alive(name, info)
            if changed:
                self._write_table()

    def _judge_probes(self, waiting: set, sent: dict, now: float, limit: float) -> None:
        """A probe unanswered for `limit` s (interval x liveness) is a frozen actor, unless its
        process is on this node and still gains CPU time (busy in a call holding the GIL, as
        in process mode): then it is left alone. Frozen: killed, and restarted by policy.
        `waiting`: the names with a probe out."""
        for name, since in sent.items():
            if name not in waiting or now - since <= limit:
                continue
            with self._lock:
                rec = self._records.get(name)
                actor = self._actors.get(name)
                if rec is None or actor is None or rec.state != "alive" or rec.kill_reason:
                    continue
                local = self._nodes.get(name) == self._node
                state, cpu = proc_state(rec.pid) if local else (None, None)
                if cpu is not None and state not in ("T", "t"):
                    if rec.cpu_seen is None or cpu > rec.cpu_seen:
                        if rec.cpu_seen is not None and rec.busy_since is None:
                            rec.busy_since = now
                            self._event("actor_busy", name=name, pid=rec.pid,
                                        silent_s=round(now - since, 3))
                        rec.cpu_seen = cpu
                        continue  # computing (or first sample): judged again next pass
                silent = now - since
                rec.kill_reason = (f"liveness probe unanswered for {silent:.2f} s "
                                   f"(> {limit:.2f} s)" + (f", process state {state}" if state
                                                          else "") + ": frozen")
                pid = rec.pid
            if local and pid:
                try:
                    os.kill(pid, signal.SIGKILL)  # works on a stopped process too
                except ProcessLookupError:
                    pass
            else:
                self.ray.kill(actor, no_restart=False)

    def _take_events(self, ref) -> None:
        try:
            events = self.ray.get(ref)
        except Exception:
            return
        refused = []
        for ev in events:
            try:
                kind, fields = runlog.actor_event(ev)
            except ValueError as exc:
                refused.append(str(exc))
                continue
            self._event(kind, **fields)
        if refused:
            self._event("rejected_input", name="event_sink", reason=refused[-1],
                        since_last=len(refused))

    def _on_alive(self, name: str, info: dict) -> bool:
        with self._lock:
            rec = self._records[name]
            rec.last_heartbeat = time.time()
            rec.cpu_seen = rec.busy_since = None
            if rec.state != "restarting" or self.closed:
                return False
            rec.state, rec.pid = "alive", info["pid"]
            self._nodes[name] = info["node"]
        self._event("actor_restarted", name=name, pid=rec.pid, incarnation=rec.incarnation,
                    restarts=rec.restarts, node=info["node"],
                    downtime_s=round(time.monotonic() - (rec.died_at or 0.0), 4))
        return True

    def _on_death(self, name: str, exc: BaseException, permanent: bool) -> bool:
        """A probe failed: the actor died (restart counted, or given up by the N-in-T window),
        or, while restarting, Ray itself declared it dead for good."""
        with self._lock:
            rec = self._records[name]
            if self.closed or rec.state not in ("alive", "restarting"):
                return False
            if rec.state == "restarting":
                if not permanent:
                    return False  # still coming back: probed again
                rec.state, why, reason = "gave_up", f"Ray gave it up ({first_line(exc)})", None
            else:
                rec.died_at = time.monotonic()
                reason = rec.kill_reason or first_line(exc)
                rec.kill_reason = None
                why = self._give_up_reason(rec, rec.died_at)
                rec.state = "restarting" if why is None else "gave_up"
            pid, inc = rec.pid, rec.incarnation - (why is None)
        if reason is not None:
            self._event("actor_died", name=name, pid=pid, incarnation=inc, reason=reason,
                        exitcode=None)
        if why is not None:
            self.ray.kill(self._actors[name], no_restart=True)
            self._event("actor_gave_up", name=name, restarts=rec.restarts, reason=why,
                        died=reason)
        return True

    # -- closing -----------------------------------------------------------------------
    def close(self) -> None:
        """Kill every actor (no restart) and, if this system started Ray, stop it.

        An actor that is restarting gets up to `_CLOSE_WAIT_S` to answer first, so that its
        `actor_restarted` event is in the run dir before the system stops."""
        if self.closed:
            return
        deadline = time.monotonic() + _CLOSE_WAIT_S
        while time.monotonic() < deadline and self._watcher.is_alive() and any(
                r.state == "restarting" for r in list(self._records.values())):
            time.sleep(0.05)
        with self._lock:
            if self.closed:
                return
            self.closed = True
        self._stop.set()
        with contextlib.suppress(Exception):
            self._sink.wake.remote()  # the watcher may be waiting on the sink's take
        self._watcher.join(timeout=5)
        for actor in self._actors.values():
            try:
                self.ray.kill(actor, no_restart=True)
            except Exception:
                pass
        self._mark_stopped()
        self.client.close()
        if client_mod.current_client() is self.client:
            client_mod.set_client(None)
        if self.owns_ray:
            self.ray.shutdown()
        if self._ray_tmp is not None:
            shutil.rmtree(self._ray_tmp, ignore_errors=True)
        global _open_system
        if _open_system is self:
            _open_system = None
        self.log.close()


def current() -> RaySystem | None:
    """The open ray-mode system of this process (the driver), if any."""
    s = _open_system
    return None if s is None or s.closed else s


__all__ = ["INSTALL_HINT", "RayClient", "RayMissing", "RaySystem", "current", "require_ray"]
