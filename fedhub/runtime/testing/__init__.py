"""Actor classes used by the runtime's tests and benchmark (importable by child processes)."""

from __future__ import annotations

import os
import time

import numpy as np

from fedhub import runtime as rt


class Counter:
    """Adds numbers in call order; `log` shows the order calls were served in."""

    def __init__(self, start: int = 0):
        self.value = start
        self.log: list = []
        self.restarted_with = None

    def add(self, n: int = 1) -> int:
        self.value += n
        self.log.append(n)
        return self.value

    def note(self, x) -> None:
        self.log.append(x)

    def get_log(self) -> list:
        return self.log

    def get(self) -> int:
        return self.value

    def on_restart(self, restarts: int) -> None:
        self.restarted_with = restarts

    def restarted(self):
        return self.restarted_with

    def pid(self) -> int:
        return os.getpid()

    def fail(self, message: str):
        raise ValueError(message)

    def echo(self, x):
        return x

    def ping(self, payload=b""):
        return payload

    def sleep(self, seconds: float) -> float:
        time.sleep(seconds)
        return seconds

    def spin_holding_gil(self, n: int) -> int:
        """Burn CPU in one C call that never releases the GIL (the heartbeat thread starves)."""
        return sum(range(n))

    def sleep_holding_gil(self, seconds: int) -> int:
        """Block in C with the GIL held and no CPU used: a hung process (libc sleep via PyDLL,
        which, unlike CDLL, does not release the GIL)."""
        import ctypes

        return ctypes.PyDLL(None).sleep(int(seconds))

    def block(self, seconds: float) -> str:
        """Announce the call has started (an event), then block: for kill-mid-call tests."""
        rt.emit("call_started", pid=os.getpid())
        time.sleep(seconds)
        return "finished"

    def unencodable(self):
        return {1, 2, 3}

    def sum_array(self, a) -> float:
        return float(np.asarray(a).sum())

    def allocator_state(self) -> str | None:
        from fedhub.runtime import allocator

        return allocator.state()

    def import_torch(self) -> bool:
        import torch

        return torch.tensor([1.0]).item() == 1.0


class Relay:
    """Calls other actors while serving a call (actor -> actor, nested, fan-out)."""

    def __init__(self, peers=None):
        self.peers = list(peers or [])

    def add_via(self, peer, n: int) -> int:
        return rt.get(peer.add.remote(n), timeout=10)

    def fan_out(self, n: int) -> list:
        futs = [p.add.remote(n) for p in self.peers]
        return rt.get(futs, timeout=10)

    def chain(self, peer, n: int) -> int:
        """peer is another Relay: a two-hop nested call."""
        return rt.get(peer.fan_out.remote(n), timeout=10)[0]

    def call_and_report(self, peer, seconds: float) -> str:
        """Call peer.block and report how it ended (ActorDiedError expected if peer dies)."""
        fut = peer.block.remote(seconds)
        rt.emit("relay_sent", peer=peer.name)  # lets a test kill the peer only after this send
        try:
            return rt.get(fut, timeout=60)
        except rt.ActorDiedError as exc:
            return f"ActorDiedError: {exc}"


class BadInit:
    """Constructor that always raises."""

    def __init__(self):
        raise RuntimeError("constructor exploded")


class TorchActor:
    """Holds torch imported (the forkserver may have preloaded it)."""

    def __init__(self):
        import torch

        self.torch = torch

    def ping(self, payload=b""):
        return payload

    def double(self, t):
        return t * 2
