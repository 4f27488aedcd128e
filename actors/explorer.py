"""Explorer: flies a few env instances with the broadcast θ_t and hands back exactly n transitions.

Episodes continue across rounds (an env instance is not reset when a round ends), and the surplus
rows of the last env step are kept for the next call, so over the run every transition the env
produced is delivered exactly once, in order. A call returns exactly the number asked for.
An explorer that dies loses only what it never delivered (its episodes in flight and at most one
step's surplus); its restarted incarnation starts fresh episodes, and the budget stays exact.
"""

from __future__ import annotations

import numpy as np

from fedhub.actors.messages import Collected

#: Episode ids are made unique across explorers and restarts: explorer uid, the round the
#: incarnation first served, and the env's own episode number, packed in decimal digits.
_EP_UID = 10**15
_EP_ROUND = 10**9


def spec_of(vec) -> dict:
    """A world's spec as its explorers report it (`Explorer.spec`): what the cluster head needs
    to build its replay, dims and metadata column dtypes. The builder computes it from the
    config (`topology.world_spec`) so that no actor has to start first to tell it."""
    from fedhub import envs

    return {"obs_dim": int(vec.obs_dim), "n_actions": int(vec.n_actions),
            "n_agents": int(vec.n_agents), "battery_j": float(vec.profile.battery_j),
            "episode": {k: np.dtype(v).str for k, v in envs.EPISODE_COLUMNS.items()},
            "meta": {k: np.dtype(v).str for k, v in envs.META_COLUMNS.items()}}


class Explorer:
    """Steps `n_envs` instances of `n_uavs` UAVs each with ε-greedy actions from θ_t.

    `uid` is unique per explorer in the run (cluster * explorer_procs + index). Nothing here is
    seeded until the first `collect`: the env is reset with seeds derived from (seed, uid, round
    of that first call), so an explorer restarted after a crash does not replay the trajectories
    its previous incarnation already delivered.
    """

    def __init__(self, env_name: str, env_params: dict, n_envs: int, n_uavs: int, seed: int, uid: int,
                 n_step: int = 1, gamma: float = 0.99, world: dict | None = None):
        from fedhub import envs
        from fedhub.rl import nstep

        self.env_name, self.uid, self.seed = env_name, int(uid), int(seed)
        # `world`: a third-party world's success/κ/energy options (fedhub.envs.registry)
        self.vec = envs.make_vec(env_name, n_envs=n_envs, n_uavs=n_uavs, seed=int(seed),
                                 world=world, **env_params)
        self.meta_columns = dict(envs.META_COLUMNS)
        self.episode_columns = dict(envs.EPISODE_COLUMNS)
        self._first_round: int | None = None
        self._obs: np.ndarray | None = None
        self._rng: np.random.Generator | None = None
        self._pending: list[dict[str, np.ndarray]] = []  # surplus rows, oldest first
        self._n_pending = 0
        # n-step returns are computed here, where one UAV's transitions are still in order and
        # episodes run on across rounds; delivery lags n - 1 env steps behind the env.
        self._nstep = (nstep.NStepAccumulator(n_step, gamma, self.vec.n_agents) if int(n_step) > 1
                       else None)
        self.env_steps = 0
        self.produced = 0  # transitions (active rows) the env has produced
        self.delivered = 0
        self._last: tuple[int, int, dict] | None = None  # (round, n, reply) of the last collect

    def spec(self) -> dict:
        """What the cluster head needs to build its replay: dims and metadata column dtypes."""
        return spec_of(self.vec)

    def _start(self, round_: int) -> None:
        self._first_round = int(round_)
        ss = np.random.SeedSequence([self.seed, self.uid, self._first_round])
        env_seed, act_seed = ss.spawn(2)
        self._rng = np.random.default_rng(act_seed)
        self._obs = self.vec.reset(seed=int(env_seed.generate_state(1)[0]))

    def _step(self, params: dict, eps: float) -> dict[str, np.ndarray]:
        from fedhub.rl import policy

        obs = self._obs
        actions = policy.epsilon_greedy(params, obs, eps, self._rng)
        st = self.vec.step(actions)
        self.env_steps += 1
        act = np.asarray(st.active, dtype=bool)
        self.produced += int(act.sum())
        rows = {
            "obs": obs[act],
            "action": actions[act],
            "reward": np.asarray(st.reward, dtype=np.float32)[act],
            "next_obs": np.asarray(st.next_obs, dtype=np.float32)[act],
            # `done` is termination only: a timed-out (truncated) episode still bootstraps.
            "done": np.asarray(st.terminated, dtype=bool)[act],
            "slot": np.flatnonzero(act).astype(np.int64),
            "energy_fly": np.asarray(st.info["energy_fly"], dtype=np.float64)[act],
        }
        for name, dtype in self.meta_columns.items():
            rows[name] = np.asarray(st.info[name], dtype=dtype)[act]
        first = self._first_round if self._first_round is not None else 0
        # The env numbers episodes per instance; a UAV-episode id adds the UAV's place in its
        # instance, so each UAV's outcome labels only its own transitions (κ, docs/envs.md).
        n_uavs = self.vec.n_uavs
        rows["episode_id"] = (rows["episode_id"].astype(np.int64) * n_uavs
                              + rows["slot"] % n_uavs + self.uid * _EP_UID + first * _EP_ROUND)
        self._obs = st.obs
        if self._nstep is not None:
            ready = self._nstep.push(rows)
            return ready if ready is not None else {k: v[:0] for k, v in rows.items()}
        return rows

    def collect(self, round_: int, params: dict, eps: float, n: int) -> dict:
        """Exactly `n` transitions (surplus of the last step carried over) plus the outcomes of
        episodes whose final transition is among them, as a `Collected` message.

        Idempotent per round: asked again for the same round and n (a cluster head that died
        before it logged the reply asks again after its restart), it returns the same reply, so
        delivered transitions are never lost in transit nor flown twice."""
        n = int(n)
        if n < 0:
            raise ValueError(f"collect: n must be >= 0, got {n}")
        if self._last is not None and self._last[:2] == (int(round_), n):
            return self._last[2]
        if self._obs is None:
            self._start(round_)
        carried_in = self._n_pending
        while self._n_pending < n:
            rows = self._step(params, float(eps))
            if len(rows["action"]):
                self._pending.append(rows)
                self._n_pending += len(rows["action"])
        merged = _concat(self._pending) if self._pending else None
        if merged is None:
            out = {}
        else:
            out = {k: v[:n] for k, v in merged.items()}
            rest = {k: v[n:] for k, v in merged.items()}
            self._pending = [rest] if len(rest["action"]) else []
        self._n_pending -= n
        self.delivered += n
        reply = Collected(out, episode_ends(out), int(carried_in), int(self._n_pending),
                          int(self.env_steps)).to_wire()
        self._last = (int(round_), n, reply)
        return reply

    def stats(self) -> dict:
        """Counters for tests and `fedhub ps`-style introspection."""
        return {"uid": self.uid, "env_steps": self.env_steps, "produced": self.produced,
                "delivered": self.delivered, "pending": self._n_pending,
                "first_round": self._first_round}


def episode_ends(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The finished episodes among `rows`: id, outcome and closest approach of the final row."""
    if not rows or "outcome" not in rows:
        return {"episode_id": np.zeros(0, np.int64), "ep_outcome": np.zeros(0, np.int8),
                "ep_closest": np.zeros(0, np.float32)}
    end = rows["outcome"] != 0  # envs.Outcome.RUNNING == 0: any other value ends the episode
    return {"episode_id": rows["episode_id"][end].astype(np.int64),
            "ep_outcome": rows["outcome"][end].astype(np.int8),
            "ep_closest": rows["closest"][end].astype(np.float32)}


def _concat(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if len(tables) == 1:
        return tables[0]
    return {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
