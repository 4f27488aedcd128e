"""The calls in flight of a caller (`client.Client`, `ray_actor.RayClient`), and how they all
end: the supervisor (or Ray's watcher) failed, or the system closed."""

from __future__ import annotations

import threading

from fedhub.runtime.errors import ActorDiedError


class PendingCalls:
    """What every caller keeps of its calls in flight (`pending`: id or ref -> Future, under
    `lock`), and how they all end: the supervisor failed, or the system closed."""

    lock: threading.RLock
    pending: dict
    closed: bool
    failed: BaseException | None

    def fail_all(self, error: BaseException) -> None:
        """Every pending call and every later one fails with `error` (what watched the actors
        failed)."""
        with self.lock:
            self.failed = error
            for f in self.pending.values():
                f.set_error(error)
            self.pending.clear()

    def _close_pending(self) -> None:
        """Closed: every pending call fails as stopped (under the lock)."""
        self.closed = True
        for f in self.pending.values():
            f.set_error(ActorDiedError(f.actor, "was stopped (system closed)"))
        self.pending.clear()
