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
        failed). Called from another thread than the caller's: `failed` is set first, so a
        caller that holds the lock while it polls (`rt.get` re-takes it between 50 ms slices,
        and a waiting thread may not get it in for seconds) fails its calls at its next slice
        (`fail_pending`, from `poll`) instead of waiting for this thread."""
        self.failed = error
        with self.lock:
            self.fail_pending()

    def fail_pending(self) -> bool:
        """Once `failed` is set, every pending call fails with it (caller holds the lock);
        whether it was set."""
        if self.failed is None:
            return False
        for f in self.pending.values():
            f.set_error(self.failed)
        self.pending.clear()
        return True

    def _close_pending(self) -> None:
        """Closed: every pending call fails as stopped (under the lock)."""
        self.closed = True
        for f in self.pending.values():
            f.set_error(ActorDiedError(f.actor, "was stopped (system closed)"))
        self.pending.clear()
