"""Learner: one process that serves any number of logical learners (UAVs) per call.

A cluster's K active learners are not K processes: the cluster head splits the K minibatches
over a small pool of Learner processes, and each computes its share with the batched K-learner
update (`fedhub.rl.dqn.BatchedLearner`). It holds no state across rounds, so any Learner of the
pool can serve any share, and a restarted one is as good as the one that died.
"""

from __future__ import annotations

import numpy as np

from fedhub.actors.messages import LocalUpdates

#: The columns an update needs; the cluster head sends only these.
UPDATE_COLUMNS = ("obs", "action", "reward", "next_obs", "done")
#: With n-step returns: the learner's column <- the replay's n-step column (`fedhub.rl.nstep`).
NSTEP_UPDATE_COLUMNS = {"obs": "obs", "action": "action", "reward": "ret_n", "next_obs": "next_obs_n",
                        "done": "done_n", "discount": "discount_n"}


def update_data(columns: dict, n_step: int) -> dict:
    """The update's input from sampled replay columns: the 1-step columns, or for n_step > 1
    the n-step return, bootstrap obs, done and per-transition discount γ^m under the 1-step
    names (plus ``discount``)."""
    if int(n_step) <= 1:
        return {c: columns[c] for c in UPDATE_COLUMNS}
    return {c: columns[src] for c, src in NSTEP_UPDATE_COLUMNS.items()}


def dqn_config(dqn: dict, local_steps: int, torch_threads: int):
    """`fedhub.rl.dqn.DQNConfig` from the config's `dqn` section (plain dict)."""
    from fedhub.rl import dqn as dqn_mod

    return dqn_mod.DQNConfig(
        hidden=tuple(dqn["hidden"]), lr=dqn["lr"], gamma=dqn["gamma"], optimizer=dqn["optimizer"],
        local_steps=int(local_steps), huber_delta=dqn["huber_delta"],
        grad_clip=(dqn["grad_clip"] or None), double_dqn=dqn["double_dqn"], backend=dqn["backend"],
        loss=dqn.get("loss", "huber"), dueling=bool(dqn.get("dueling", False)),
        n_step=int(dqn.get("n_step", 1)), torch_threads=int(torch_threads))


class Learner:
    """Batched local DQN updates for a share of a cluster's K active learners."""

    def __init__(self, obs_dim: int, n_actions: int, dqn: dict, local_steps: int, torch_threads: int = 1):
        from fedhub.rl import dqn as dqn_mod

        self.cfg = dqn_config(dqn, local_steps, torch_threads)
        self.learner = dqn_mod.BatchedLearner(int(obs_dim), int(n_actions), self.cfg)
        self.calls = 0

    def update(self, theta: dict, target: dict, data: dict, weights: np.ndarray,
               lr: float | None = None) -> dict:
        """k local updates from θ (data columns [k, b, ...], `update_data`) at learning rate `lr`
        (None: the config's) as a `LocalUpdates` message: stacked params, |δ| [k, b], loss [k]."""
        res = self.learner.update(theta, target, data, weights, lr)
        self.calls += 1
        return LocalUpdates(res.params, res.td_abs, res.loss).to_wire()

    def td_abs(self, theta: dict, target: dict, data: dict) -> np.ndarray:
        """|δ| of transitions under the current networks (the KER/KTC diagnostics)."""
        from fedhub.rl import dqn as dqn_mod

        return dqn_mod.td_abs(theta, target, data, self.cfg.gamma, self.cfg.double_dqn)

    def ping(self) -> int:
        return self.calls
