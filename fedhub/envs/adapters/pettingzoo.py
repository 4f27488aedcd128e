"""A PettingZoo `ParallelEnv` behind the batched API: its agents fill UAV slots.

A world of m agents (`possible_agents`) fills m consecutive slots per copy, so an instance of
`n_uavs` slots holds `n_uavs / m` copies (`n_uavs` must be a multiple of m). An agent that
terminates or is truncated leaves (its slot stops acting); a copy whose agents have all left
starts a fresh episode (with `auto_reset`). Per-agent observations are flattened from `Box`
(or one-hot from `Discrete`) and zero-padded to the longest agent's; actions are `Discrete`,
the same n for every agent.
"""

from __future__ import annotations

from fedhub.envs.adapters.base import AdapterVec, action_count, obs_encoder
from fedhub.envs.registry import WorldError


class PettingZooVec(AdapterVec):
    """`n_envs * n_uavs / m` copies of an m-agent ParallelEnv, agent j of copy c in slot c*m + j."""

    kind = "pettingzoo"

    @staticmethod
    def inspect(env, name: str) -> tuple[int, int, int]:
        """(obs_dim, n_actions, m agents); a WorldError for unsupported or unequal spaces."""
        agents = list(env.possible_agents)
        if not agents:
            raise WorldError("name", f"{name}: the ParallelEnv has no possible_agents")
        dims, acts = [], set()
        for a in agents:
            dims.append(obs_encoder(env.observation_space(a), f"{name} agent {a!r}")[0])
            acts.add(action_count(env.action_space(a), f"{name} agent {a!r}"))
        if len(acts) > 1:
            raise WorldError("name", f"{name}: agents have different action spaces {sorted(acts)}; "
                             "one Q-network needs one Discrete(n) for all (pad them, e.g. "
                             "supersuit.pad_action_space_v0)")
        return max(dims), acts.pop()[0], len(agents)

    def _setup(self, make_env, first_env) -> None:
        self.obs_dim, self.n_actions, m = self.inspect(first_env, self.name)
        if self.n_uavs % m:
            raise WorldError("name", f"{self.name} has {m} agents per copy: UAVs per instance "
                             f"({self.n_uavs}) must be a multiple of {m}")
        self.m = m
        self.agents = list(first_env.possible_agents)
        self._enc = [obs_encoder(first_env.observation_space(a), a)[1] for a in self.agents]
        self._start = action_count(first_env.action_space(self.agents[0]), self.name)[1]
        self._index = {a: j for j, a in enumerate(self.agents)}
        self.envs = [first_env] + [make_env() for _ in range(self.n_agents // m - 1)]

    def _slot_name(self, slot: int) -> str:
        return f"agent {self.agents[slot % self.m]!r} (UAV slot {slot})"

    def _restart(self, c: int, seed: int | None) -> None:
        env = self.envs[c]
        obs, _ = env.reset(seed=seed)
        ep = self._new_episode()
        base = c * self.m
        self.running[base:base + self.m] = False
        for a in env.agents:
            j = self._index[a]
            self._begin(base + j, ep)
            self._put(base + j, self._enc[j], obs[a])
        if not env.agents:
            raise WorldError("name", f"{self.name}: reset() left no agents to act")

    def _step_units(self, actions, active, reward, term, trunc) -> list[int]:
        m = self.m
        ended = []
        for c, env in enumerate(self.envs):
            base = c * m
            acting = [a for a in env.agents if active[base + self._index[a]]]
            if not acting:
                continue
            obs, rew, te, tr, infos = env.step(
                {a: int(actions[base + self._index[a]]) + self._start for a in acting})
            still = set(env.agents)
            for a in acting:
                j = self._index[a]
                s = base + j
                self._t[s] += 1
                if a in obs:
                    self._put(s, self._enc[j], obs[a])
                r = self._reward(rew.get(a, 0.0), s)
                reward[s] = r
                self._ret[s] += r
                t_, u_ = bool(te.get(a, False)), bool(tr.get(a, False))
                u_ = u_ or bool(self._t[s] >= self.max_episode_steps)
                if a not in still and not (t_ or u_):
                    u_ = True  # removed without a flag: treated as truncated (it may bootstrap)
                term[s], trunc[s] = t_, u_
                if t_ or u_:
                    self._finish(s, t_, u_, infos.get(a, {}))
            if not self.running[base:base + m].any():
                ended.append(c)
        return ended
