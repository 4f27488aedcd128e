"""A Gymnasium `Env` behind the batched API: every UAV slot flies its own copy of the env.

Slot i is its own episode stream: when its episode ends it leaves (`running` False) and, with
`auto_reset`, starts a fresh episode at once (the step's `next_obs` is the final observation,
`obs` the first of the new episode, as the built-ins do). Observations: a `Box` (flattened) or
`Discrete` (one-hot); actions: `Discrete`. Copies are stepped in a loop: per-step costs of the
small classic-control worlds are microseconds, so a Gymnasium vector env would add a second
copy of the auto-reset logic for no measurable gain here (docs/worlds.md, "Limits").
"""

from __future__ import annotations

import numpy as np

from fedhub.envs.adapters.base import AdapterVec, action_count, obs_encoder


class GymnasiumVec(AdapterVec):
    """`n_envs * n_uavs` independent copies of one Gymnasium env."""

    kind = "gymnasium"

    @staticmethod
    def inspect(env, name: str) -> tuple[int, int, int]:
        """(obs_dim, n_actions, agents per instance = 1); a WorldError for unsupported spaces."""
        dim, _ = obs_encoder(env.observation_space, name)
        n, _ = action_count(env.action_space, name)
        return dim, n, 1

    def _setup(self, make_env, first_env) -> None:
        self.obs_dim, self._encode = obs_encoder(first_env.observation_space, self.name)
        self.n_actions, self._start = action_count(first_env.action_space, self.name)
        self.envs = [first_env] + [make_env() for _ in range(self.n_agents - 1)]

    def _restart(self, i: int, seed: int | None) -> None:
        o, _ = self.envs[i].reset(seed=seed)
        self._begin(i, self._new_episode())
        self._put(i, self._encode, o)

    def _step_units(self, actions, active, reward, term, trunc) -> list[int]:
        done = []
        for i in np.flatnonzero(active):
            o, r, te, tr, info = self.envs[i].step(int(actions[i]) + self._start)
            self._t[i] += 1
            self._put(i, self._encode, o)
            r = self._reward(r, i)
            reward[i] = r
            self._ret[i] += r
            tr = tr or self._t[i] >= self.max_episode_steps
            term[i], trunc[i] = bool(te), bool(tr)
            if te or tr:
                self._finish(i, bool(te), bool(tr), info)
                done.append(i)
        return done
