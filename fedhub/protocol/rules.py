"""The shape rules of an EC-HFRL round, each written once: how the experience budget B and the K
active learners are split over processes, how many UAVs an explorer process and an env slot
fly, which learner processes a cluster calls first, and which rounds evaluate, diagnose and
sync the target. The config's checks and memory estimate, the scheduler, the topology builder,
the actors and `ops/` call these; nobody re-derives them.

A rule that a shape breaks raises `ShapeError(field, message)`, `field` named as in the config
(`topology.explorer_uavs`), so the schema reports it at the right key and the scheduler with the
same words.
"""

from __future__ import annotations

import math

__all__ = [
    "ShapeError", "check_shape", "shares", "max_share", "explorers_per_process", "uavs_per_env",
    "rotated", "is_eval_round", "is_diag_round", "is_sync_round", "minibatches_per_update",
    "draws_per_learner",
]


class ShapeError(ValueError):
    """A topology or protocol shape that no round can have; `field` is the config key."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def shares(n: int, parts: int) -> tuple[int, ...]:
    """`n` split into `parts` near-equal shares that sum to exactly `n` (larger shares first):
    the one rule for splitting B over Explorer processes and K over Learner processes."""
    base, extra = divmod(int(n), int(parts))
    return tuple(base + (1 if i < extra else 0) for i in range(int(parts)))


def max_share(n: int, parts: int) -> int:
    """The largest of `shares(n, parts)` (what one process must hold at most)."""
    return math.ceil(int(n) / int(parts))


def explorers_per_process(explorer_uavs: int, explorer_procs: int) -> int:
    """Explorer UAVs each Explorer process flies (every process the same number)."""
    if explorer_uavs % explorer_procs:
        raise ShapeError("topology.explorer_uavs", f"got {explorer_uavs}, must be a multiple of "
                         f"topology.explorer_procs = {explorer_procs}")
    return explorer_uavs // explorer_procs


def uavs_per_env(explorer_uavs: int, explorer_procs: int, envs_per_explorer: int) -> int:
    """UAVs of one env instance (slot group) of an Explorer process."""
    per_proc = explorers_per_process(explorer_uavs, explorer_procs)
    if per_proc % envs_per_explorer:
        raise ShapeError("topology.envs_per_explorer", f"got {envs_per_explorer}, must divide the "
                         f"explorer UAVs per process = {per_proc}")
    return per_proc // envs_per_explorer


def check_shape(*, cluster_size: int, explorer_uavs: int, explorer_procs: int = 1,
                envs_per_explorer: int = 1, K: int | None = None,
                learner_procs: int | None = None) -> None:
    """Every shape rule of a cluster's round; `ShapeError` on the first that fails."""
    if explorer_uavs > cluster_size:
        raise ShapeError("topology.explorer_uavs", f"got {explorer_uavs}, must be ≤ "
                         f"topology.uavs_per_cluster = {cluster_size}")
    uavs_per_env(explorer_uavs, explorer_procs, envs_per_explorer)
    if K is not None and K > cluster_size:
        raise ShapeError("protocol.K", f"got {K}, must be ≤ topology.uavs_per_cluster = "
                         f"{cluster_size} (K distinct UAVs of the cluster)")
    if K is not None and learner_procs is not None and learner_procs > K:
        raise ShapeError("topology.learner_procs", f"got {learner_procs}, must be ≤ protocol.K = "
                         f"{K} (each learner process serves at least one logical learner)")


def minibatches_per_update(local_steps: int, minibatches: str) -> int:
    """Minibatches of b an active learner draws per round: one (`protocol.minibatches` = round,
    every local step on it) or one per local step (= step)."""
    if minibatches not in ("round", "step"):
        raise ShapeError("protocol.minibatches", f"got {minibatches!r}, expected round or step")
    return int(local_steps) if minibatches == "step" else 1


def draws_per_learner(b: int, local_steps: int, minibatches: str) -> int:
    """Replay draws of one active learner per round: b per minibatch it trains on."""
    return int(b) * minibatches_per_update(local_steps, minibatches)


def rotated(pool: list, cluster: int) -> list:
    """A shared learner pool in the order cluster `cluster` uses it: starting at a different
    member per cluster, so the clusters' first calls do not queue on the same process."""
    if not pool:
        return []
    i = int(cluster) % len(pool)
    return pool[i:] + pool[:i]


def is_eval_round(t: int, eval_every: int, rounds: int) -> bool:
    """Round t (0-based) evaluates the global policy: every E rounds and at the last round."""
    return (t + 1) % eval_every == 0 or t == rounds - 1


def is_diag_round(t: int, diag_every: int, rounds: int) -> bool:
    """Round t computes KER/KTC: every D rounds (D = 0: never) and at the last round."""
    return diag_every > 0 and ((t + 1) % diag_every == 0 or t == rounds - 1)


def is_sync_round(t: int, target_sync: int) -> bool:
    """Round t copies θ into the target network (every `target_sync` rounds)."""
    return (t + 1) % target_sync == 0
