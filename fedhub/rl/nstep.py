"""n-step return targets, computed where one UAV's transitions are still in order: the explorer.

An explorer steps its vectorised env and sees, step after step, one transition per flying UAV
slot; episodes run across rounds. `NStepAccumulator` keeps the last n env steps and releases a
step's transitions once the n - 1 steps after it are known, each augmented with

    ret_n       Σ_{k<m} γ^k r_{t+k}                   (float32)
    next_obs_n  the observation after step t+m-1      (the bootstrap state)
    done_n      whether the episode terminated within those m steps (the bootstrap is cut)
    discount_n  γ^m                                   (float32)

where m ≤ n stops early at the end of the episode: termination (failure, success) cuts the
bootstrap, truncation (time-out) bootstraps from the last next_obs with γ^m. The DQN target is
then y = ret_n + discount_n · (1 - done_n) · Q_target(next_obs_n, a*). Rows keep their 1-step
columns (reward, next_obs, done) unchanged, and the release order is the order of the steps, so
the explorer's delivery stays in order and its budget exact; it runs n - 1 env steps ahead.
With n = 1 the columns equal the 1-step ones (discount_n = γ).
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: The columns the accumulator adds (name -> row shape is () except next_obs_n: (obs_dim,)).
NSTEP_COLUMNS = ("ret_n", "next_obs_n", "done_n", "discount_n")
#: The columns it needs in every step's table.
NEEDS = ("slot", "reward", "next_obs", "done", "outcome")


class NStepAccumulator:
    """n-step targets over a stream of env-step tables of one vectorised env with `n_slots` slots.

    Each pushed table holds the transitions of one env step (one row per slot that flew, with
    its `slot` index, `reward`, `next_obs`, `done` = terminated and `outcome`, nonzero when the
    UAV's episode ended in that step by termination or time-out). A slot whose episode is
    running flies in the next step too (the env only idles finished slots), so its next row is
    found by slot index in the next table.
    """

    def __init__(self, n: int, gamma: float, n_slots: int):
        if int(n) < 1:
            raise ValueError(f"n-step: n must be >= 1, got {n}")
        if not 0.0 <= float(gamma) <= 1.0:
            raise ValueError(f"n-step: gamma must lie in [0, 1], got {gamma}")
        self.n, self.gamma, self.n_slots = int(n), float(gamma), int(n_slots)
        self._steps: deque[tuple[dict, np.ndarray]] = deque()

    def __len__(self) -> int:
        """Env steps held back (at most n - 1 between pushes)."""
        return len(self._steps)

    def push(self, rows: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
        """Add one env step's table; returns the table of the step n - 1 steps earlier with the
        n-step columns added (None while fewer than n steps have been pushed)."""
        missing = [c for c in NEEDS if c not in rows]
        if missing:
            raise KeyError(f"n-step: step table lacks columns {missing}")
        slot_row = np.full(self.n_slots, -1, dtype=np.int64)
        slot_row[np.asarray(rows["slot"], dtype=np.int64)] = np.arange(len(rows["slot"]))
        self._steps.append((rows, slot_row))
        if len(self._steps) < self.n:
            return None
        front, _ = self._steps.popleft()
        return self._targets(front, list(self._steps))

    def _targets(self, front: dict, later: list[tuple[dict, np.ndarray]]) -> dict[str, np.ndarray]:
        g = self.gamma
        ret = np.asarray(front["reward"], dtype=np.float64).copy()
        next_obs = np.array(front["next_obs"], dtype=np.float32, copy=True)
        done = np.asarray(front["done"], dtype=bool).copy()
        discount = np.full(len(ret), g, dtype=np.float64)
        open_ = np.asarray(front["outcome"]) == 0  # the episode goes on after this row
        slots = np.asarray(front["slot"], dtype=np.int64)
        for k, (tab, slot_row) in enumerate(later, start=1):
            j = slot_row[slots]
            live = open_ & (j >= 0)
            idx, jj = live.nonzero()[0], j[live]
            ret[idx] += g**k * np.asarray(tab["reward"], dtype=np.float64)[jj]
            next_obs[idx] = np.asarray(tab["next_obs"])[jj]
            done[idx] = np.asarray(tab["done"], dtype=bool)[jj]
            discount[idx] = g ** (k + 1)
            open_ = live
            open_[idx] = np.asarray(tab["outcome"])[jj] == 0
        out = dict(front)
        out.update(ret_n=ret.astype(np.float32), next_obs_n=next_obs, done_n=done,
                   discount_n=discount.astype(np.float32))
        return out


def schema_columns(obs_dim: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """The replay schema entries of the n-step columns."""
    return {"ret_n": ((), np.float32), "next_obs_n": ((obs_dim,), np.float32),
            "done_n": ((), np.bool_), "discount_n": ((), np.float32)}
