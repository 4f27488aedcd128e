"""fedhub's actor runtime: Ray-style actors as OS processes over ZeroMQ, msgpack on the wire.

    from fedhub import runtime as rt
    with rt.init(run_dir, mode="process") as system:
        h = system.spawn(Counter, name="c0", args=(1,), restart=rt.Restart(intensity=3))
        assert rt.get(h.add.remote(2), timeout=5) == 3

Domain-free: it knows nothing of RL or UAVs. See docs/runtime.md.
"""

from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING

# Errors are cheap (stdlib only) and always loaded; the rest is loaded on first use, so that
# reading a run dir (fedhub ps, the monitor) does not pay for numpy, zmq and the codec.
from fedhub.runtime.errors import (
    ActorDiedError,
    ActorGaveUp,
    ActorRuntimeError,
    CodecError,
    GetTimeout,
    ProtocolError,
    RemoteError,
    SpawnError,
    SupervisorError,
)

#: name -> the submodule that defines it (loaded at first access, PEP 562)
_LAZY = {
    "Future": "client", "gather": "client", "get": "client", "retry": "client", "wait": "client",
    "ActorHandle": "handle", "LocalSystem": "local", "ProcessSystem": "process",
    "Subscription": "runlog", "Restart": "system", "System": "system",
}
_SUBMODULES = ("actor", "client", "process", "local", "system", "handle", "codec", "protocol",
               "runlog", "keys", "errors")

if TYPE_CHECKING:
    from fedhub.runtime.client import Future, gather, get, retry, wait
    from fedhub.runtime.handle import ActorHandle
    from fedhub.runtime.local import LocalSystem
    from fedhub.runtime.process import ProcessSystem
    from fedhub.runtime.runlog import Subscription
    from fedhub.runtime.system import Restart, System


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def init(run_dir, mode: str = "process", **options) -> System:
    """Start a runtime system whose files live in `run_dir`; use it as a context manager.

    `mode="process"`: one OS process per actor, supervised by this process. Options:
    transport ("ipc"|"tcp"), host, curve_keys (dir from `fedhub keys`), heartbeat_interval (s),
    heartbeat_liveness (beats an actor may miss, without CPU progress, before it is declared
    stopped or hung), grace_period (s), start_timeout (s), max_message_bytes, preload (modules
    the forkserver imports once, e.g. ("torch",), so restarts are fast), start_method
    ("forkserver"|"spawn"), threads_per_actor, allocator ("reuse"|"system": the actor
    processes' `fedhub.runtime.allocator` mode), capture_output (child stdout/stderr to
    run_dir/logs/<name>.log), handle_signals.
    `mode="local"`: actors run in this process, same API (options ignored).
    `mode="ray"`: every actor a named Ray actor (ray_backend.py; needs `pip install
    'fedhub[ray]'`). Options: ray_address (None: start a local Ray instance, stopped at close;
    "auto" or "host:port": join a cluster), num_cpus, heartbeat_interval, start_timeout,
    threads_per_actor, allocator; the process-mode options are ignored.
    """
    if mode == "process":
        from fedhub.runtime.process import ProcessSystem

        return ProcessSystem(run_dir, **options)
    if mode == "local":
        from fedhub.runtime.local import LocalSystem

        return LocalSystem(run_dir, **options)
    if mode == "ray":
        from fedhub.runtime import ray_backend

        return ray_backend.RaySystem(run_dir, **options)
    raise ValueError(f"mode must be 'process', 'local' or 'ray', got {mode!r}")


def emit(kind: str, **fields) -> None:
    """Append an application event to the running system's events stream, from the supervisor
    process or from inside an actor."""
    from fedhub.runtime import actor, client, process

    if actor.emit_from_actor(kind, fields):
        return
    s = process.current()
    ray_backend = sys.modules.get("fedhub.runtime.ray_backend")  # loaded only in ray mode
    if s is None and ray_backend is not None:
        s = ray_backend.current()
    ray_actor = sys.modules.get("fedhub.runtime.ray_actor")  # in a ray-mode actor's process
    if s is None and ray_actor is not None and ray_actor.emit_from_actor(kind, fields):
        return
    if s is None and len(client.local_systems) == 1:
        s = next(iter(client.local_systems.values()))
    if s is None or s.closed:
        raise RuntimeError("rt.emit: no open runtime system in this process")
    s.emit(kind, **fields)


__all__ = [
    "ActorDiedError", "ActorGaveUp", "ActorHandle", "ActorRuntimeError", "CodecError", "Future", "GetTimeout",
    "LocalSystem", "ProcessSystem", "ProtocolError", "RemoteError", "Restart", "SpawnError",
    "Subscription", "SupervisorError", "System", "emit", "gather", "get", "init", "retry", "wait",
]
