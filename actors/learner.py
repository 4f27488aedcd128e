"""Learner: one process that serves any number of logical learners (UAVs) per call.

A cluster's K active learners are not K processes: the cluster head splits the K minibatches
over a small pool of Learner processes, and each computes its share with the batched K-learner
update (`fedhub.rl.dqn.BatchedLearner`). It holds no state across rounds (a federated optimiser
state comes with the request), so any Learner of the pool can serve any share, and a restarted
one is as good as the one that died.
"""

from __future__ import annotations

import time

import numpy as np

from fedhub.actors.messages import LocalUpdates, UpdateRequest
from fedhub.rl.dqn_config import DQNConfig

#: The columns an update needs; the cluster head sends only these.
UPDATE_COLUMNS = UpdateRequest.COLUMNS
#: With n-step returns: the learner's column <- the replay's n-step column (`fedhub.rl.nstep`).
NSTEP_UPDATE_COLUMNS = {"obs": "obs", "action": "action", "reward": "ret_n", "next_obs": "next_obs_n",
                        "done": "done_n", "discount": "discount_n"}


def update_sources(n_step: int) -> dict[str, str]:
    """The update's input name -> the replay column it is read from (`update_data`)."""
    return {c: c for c in UPDATE_COLUMNS} if int(n_step) <= 1 else dict(NSTEP_UPDATE_COLUMNS)


def update_data(columns: dict, n_step: int) -> dict:
    """The update's input from sampled replay columns: the 1-step columns, or for n_step > 1
    the n-step return, bootstrap obs, done and per-transition discount γ^m under the 1-step
    names (plus ``discount``)."""
    return {c: columns[src] for c, src in update_sources(n_step).items()}


class Learner:
    """Batched local DQN updates for a share of a cluster's K active learners."""

    def __init__(self, obs_dim: int, n_actions: int, dqn: DQNConfig | dict,
                 local_steps: int | None = None, torch_threads: int | None = None):
        """`dqn`: the run's `DQNConfig` (or its `model_dump()`, as it crosses the process
        boundary); `local_steps` / `torch_threads` override its fields when given."""
        from fedhub.config import section_of
        from fedhub.rl import dqn as dqn_mod

        self.cfg = section_of(DQNConfig, dqn)
        update = {k: v for k, v in (("local_steps", local_steps), ("torch_threads", torch_threads))
                  if v is not None}
        if update:
            self.cfg = DQNConfig.model_validate({**self.cfg.model_dump(), **update})
        self.learner = dqn_mod.BatchedLearner(int(obs_dim), int(n_actions), self.cfg)
        self.calls = 0

    def update(self, request: dict) -> dict:
        """k local updates from an `UpdateRequest` (wire form; data columns [k, batches·b, ...])
        as a `LocalUpdates` message (at the request's learning rate `lr`; None: the config's):
        stacked params, |δ| [k, batches·b], loss [k]."""
        req = UpdateRequest.from_wire(request)
        # The update's execution time, for E_train (energy.train_model = time): CPU seconds of
        # this process, so time spent waiting for a core on a loaded host is not counted.
        t0 = time.process_time()
        res = self.learner.update(req.theta, req.target, req.data, req.weights, req.lr,
                                  prox_mu=req.prox_mu, batches=req.batches, moments=req.moments)
        spent = time.process_time() - t0
        self.calls += 1
        return LocalUpdates(res.params, res.td_abs, res.loss, float(spent), res.moments).to_wire()

    def td_abs(self, theta: dict, target: dict, data: dict) -> np.ndarray:
        """|δ| of transitions under the current networks (the KER/KTC diagnostics)."""
        from fedhub.rl import dqn as dqn_mod

        return dqn_mod.td_abs(theta, target, data, self.cfg.gamma, self.cfg.double_dqn)

    def ping(self) -> int:
        return self.calls
