"""The requests and replies the actors exchange, as small versioned dataclasses.

The runtime's codec carries plain data (dicts, lists, numpy arrays), so each message crosses a
process boundary as `msg.to_wire()` (a flat dict with a version `v`) and is rebuilt with
`Cls.from_wire(d)`, which rejects another version or missing fields with a clear error.
Requests whose arguments are more than θ and scalars are messages too (`RoundPlan`,
`UpdateRequest`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from fedhub.journal.rundir import DiagnosticsRow
from fedhub.protocol.scheduler import ClusterPlan


class MessageError(ValueError):
    """A message of the wrong kind or version, or missing a field."""


class _Message:
    V: ClassVar[int] = 1

    def to_wire(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["v"] = self.V
        d["msg"] = type(self).__name__
        return d

    @classmethod
    def from_wire(cls, d: dict):
        if not isinstance(d, dict) or d.get("msg") != cls.__name__:
            raise MessageError(f"expected a {cls.__name__} message, got {type(d).__name__} "
                               f"{d.get('msg') if isinstance(d, dict) else ''!r}")
        if d.get("v") != cls.V:
            raise MessageError(f"{cls.__name__} version {d.get('v')!r}, this side speaks {cls.V}")
        names = [f.name for f in dataclasses.fields(cls)]
        missing = [n for n in names if n not in d]
        if missing:
            raise MessageError(f"{cls.__name__} message lacks {missing}")
        return cls(**{n: d[n] for n in names})


@dataclass(frozen=True)
class RoundPlan(ClusterPlan, _Message):
    """GlobalServer → ClusterHead: what cluster `cluster` does in round `round`. Its fields (and
    rules: budget shares, who flies which slot) are the scheduler's `ClusterPlan`, declared once
    there; lists arrive where the plan has tuples."""

    @classmethod
    def of(cls, plan: ClusterPlan) -> RoundPlan:
        """The wire form of a scheduler's plan."""
        return cls(**{f.name: getattr(plan, f.name) for f in dataclasses.fields(ClusterPlan)})

    def cluster_plan(self) -> ClusterPlan:
        """The scheduler's `ClusterPlan` of this message (tuples again)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(ClusterPlan)}
        return ClusterPlan(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass
class Collected(_Message):
    """Explorer → ClusterHead: exactly the transitions asked for, and the episodes they end."""

    transitions: dict[str, np.ndarray]
    """columns of the n transitions (obs, action, reward, next_obs, done, metadata, slot, energy_fly)"""
    episodes: dict[str, np.ndarray]
    """episode_id, ep_outcome, ep_closest of episodes whose final transition is among them"""
    carried_in: int = 0
    """rows that came from the previous call's surplus"""
    carried_out: int = 0
    """surplus rows kept for the next call"""
    env_steps: int = 0
    """env steps this explorer has taken so far"""


@dataclass
class UpdateRequest(_Message):
    """ClusterHead → Learner: k minibatches to update from θ_t (one per logical learner)."""

    COLUMNS: ClassVar[tuple[str, ...]] = ("obs", "action", "reward", "next_obs", "done")
    """The transition columns an update needs; the cluster head sends only these."""

    theta: dict[str, np.ndarray]
    """θ_t, the cluster model every local update starts from"""
    target: dict[str, np.ndarray]
    """the target network's parameters"""
    data: dict[str, np.ndarray]
    """each learner's draws, COLUMNS each [k, batches·b, ...]"""
    weights: np.ndarray
    """importance-sampling weights, [k, batches·b]"""
    lr: float | None = None
    """this round's learning rate (`dqn.lr_schedule`); None: the learner's configured one"""
    prox_mu: float = 0.0
    """FedProx's μ: each local loss adds μ/2 ‖w − θ_t‖² (0: plain local updates)"""
    batches: int = 1
    """minibatches per learner in `data` (`protocol.minibatches`): 1, every local step on it, or
    local_steps, step s on the s-th b of the draws"""
    moments: dict[str, np.ndarray] | None = None
    """the round's optimiser state every learner starts from (`dqn.optimizer_state: federated`,
    `fedhub.rl.optstate`); None: fresh"""

    def __post_init__(self):
        missing = [c for c in self.COLUMNS if c not in self.data]
        if missing:
            raise MessageError(f"UpdateRequest data lacks columns {missing}")
        n = np.shape(self.weights)[1] if np.ndim(self.weights) == 2 else None
        if int(self.batches) < 1 or n is None or n % int(self.batches):
            raise MessageError(f"UpdateRequest: weights of shape {np.shape(self.weights)} do not "
                               f"split into {self.batches} minibatches per learner")


@dataclass
class LocalUpdates(_Message):
    """Learner → ClusterHead: k local updates from θ_t."""

    params: dict[str, np.ndarray]
    """stacked parameters [k, ...]"""
    td_abs: np.ndarray
    """|δ| of every drawn transition under the local model before the step that used it (θ_t
    for the one minibatch of `protocol.minibatches` = round), [k, batches·b]"""
    loss: np.ndarray
    """each learner's loss before its step(s), averaged over its minibatches, [k]"""
    compute_s: float = 0.0
    """CPU seconds the Learner process spent on the k updates (E_train by measured time)"""
    moments: dict[str, np.ndarray] | None = None
    """each learner's optimiser moments after its last step, stacked [k, ...] (given a state)"""


@dataclass
class ClusterRound(_Message):
    """ClusterHead → GlobalServer: one cluster's round."""

    round: int
    cluster: int
    cluster_head: int
    budget: int
    budget_used: int
    buffer_size: int
    active_learners: list[int]
    learned: bool
    ucr: float | None
    td_loss: float | None
    model: dict[str, np.ndarray] | None
    """the cluster model (the cluster strategy over the K accepted updates), None before
    learning starts or when every update was rejected"""
    energy: dict[str, float]
    """this round's {fly, train, comm, agg, total} of the cluster, J"""
    uav_energy: np.ndarray
    """this round's joules per UAV of the cluster"""
    events: list[dict] = field(default_factory=list)
    retries: list[dict] = field(default_factory=list)
    moments: dict[str, np.ndarray] | None = None
    """the accepted learners' optimiser moments averaged like the model (`dqn.optimizer_state:
    federated`); None otherwise"""

    def row(self, *, K: int, b: int, explorers: list[int], t: float) -> dict[str, Any]:
        """The `metrics.jsonl` cluster row of this round (`fedhub.journal.rundir.ClusterRow`;
        the plan's K, b and explorers, written at time t)."""
        from fedhub.journal import rundir

        return rundir.ClusterRow(
            round=self.round, cluster=self.cluster, cluster_head=self.cluster_head, K=int(K),
            b=int(b), budget=self.budget, budget_used=self.budget_used,
            buffer_size=self.buffer_size, ucr=self.ucr, td_loss=self.td_loss,
            energy=rundir.energy(self.energy), t=t, active_learners=list(self.active_learners),
            explorers=list(explorers)).to_row()


@dataclass
class Diagnosis(DiagnosticsRow, _Message):
    """ClusterHead → GlobalServer: KER/KTC of one cluster at a diagnostic checkpoint; its fields
    are the `diagnostics.jsonl` row's (`fedhub.journal.rundir.DiagnosticsRow`), declared once there."""

    def row(self) -> dict[str, Any]:
        """The diagnostics.jsonl row."""
        return self.to_row()


@dataclass
class RoundResult(_Message):
    """GlobalServer → driver: the round's metrics rows, events and diagnostics."""

    clusters: list[dict]
    global_row: dict
    events: list[dict]
    diagnostics: list[dict]
