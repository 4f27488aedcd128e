"""What the two adapters share: slot bookkeeping, outcomes, the metadata columns, space checks.

An adapter holds `n_agents` slots (env-major, like `VecUAVEnv`) and returns the same `VecStep`
the built-ins return, with the same `info` columns (`META_COLUMNS` + `energy_fly`), so the
explorer, the replay, evaluation and the energy ledger need no second path. A third-party world
knows no hazard, so `progress`, `exposure`, `exposure_change` and `closest` are 0; `outcome` is
SUCCESS when the world's success rule holds at the episode's end, else HAZARD_FAILURE for a
termination ("failed") and TIMEOUT for a truncation.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

from fedhub.envs import power
from fedhub.envs.core import Outcome, VecStep
from fedhub.envs.registry import EPISODE_GUARD, Success, WorldError, WorldOptions

_FLATTEN_HINT = ("wrap the env in gymnasium.wrappers.FlattenObservation (PettingZoo: "
                 "supersuit.flatten_v0) so it becomes a flat Box")


def obs_encoder(space, where: str) -> tuple[int, Callable[[object], np.ndarray]]:
    """(length, obs -> float32 [length]) for a supported observation space: a `Box` of rank
    ≤ 2 (flattened) or a `Discrete` (one-hot). Anything else: a WorldError naming the space
    and what would make it work."""
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        image = len(space.shape) >= 3 or (len(space.shape) == 2 and space.dtype == np.uint8)
        if image:
            raise WorldError("name", f"{where}: observation space {space} looks like an image; "
                             "fedhub's Q-network is an MLP over a feature vector: give it "
                             "features (a wrapper that encodes the frame), or "
                             "gymnasium.wrappers.FlattenObservation for raw pixels")
        dim = int(np.prod(space.shape)) if space.shape else 1
        return dim, lambda o: np.asarray(o, dtype=np.float32).reshape(-1)
    if isinstance(space, spaces.Discrete):
        n, start = int(space.n), int(space.start)

        def one_hot(o, n=n, start=start):
            v = np.zeros(n, np.float32)
            v[int(o) - start] = 1.0
            return v
        return n, one_hot
    if isinstance(space, spaces.MultiBinary):
        dim = int(np.prod(space.shape))
        return dim, lambda o: np.asarray(o, dtype=np.float32).reshape(-1)
    raise WorldError("name", f"{where}: observation space {space} is not supported (a Box of "
                     f"rank ≤ 2, a Discrete or a MultiBinary is): {_FLATTEN_HINT}")


def action_count(space, where: str) -> tuple[int, int]:
    """(n, start) of a `Discrete` action space; anything else: a WorldError with the fix."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return int(space.n), int(space.start)
    if isinstance(space, spaces.Box):
        raise WorldError("name", f"{where}: continuous action space {space}; fedhub's DQN needs "
                         "Discrete actions: wrap the env in gymnasium.wrappers.DiscretizeAction(env, "
                         "bins=5) (PettingZoo: the env's own discrete option, e.g. "
                         "continuous_actions=False)")
    if isinstance(space, spaces.MultiDiscrete):
        raise WorldError("name", f"{where}: action space {space}; fedhub's DQN needs one Discrete: "
                         "wrap the env so the product of the choices is one Discrete action")
    raise WorldError("name", f"{where}: action space {space} is not supported; fedhub's DQN needs "
                     "a Discrete action space")


class AdapterVec:
    """Batched slots over third-party env copies; subclasses step the copies."""

    kind = ""
    n_extra_obs = 0

    def __init__(self, name: str, make_env: Callable, first_env, n_envs: int, n_uavs: int,
                 seed: int | None, auto_reset: bool, opts: WorldOptions, params: dict):
        if n_envs < 1 or n_uavs < 1:
            raise ValueError(f"n_envs and n_uavs must be >= 1, got {n_envs}, {n_uavs}")
        self.name, self.params, self.options = name, dict(params), opts
        self.n_envs, self.n_uavs = int(n_envs), int(n_uavs)
        self.n_agents = self.n_envs * self.n_uavs
        self.auto_reset = auto_reset
        self.success = Success.for_env(opts.success, first_env)
        self.energy_per_step_j = float(opts.energy_per_step_j)
        self.max_episode_steps = int(opts.max_episode_steps or EPISODE_GUARD)
        # A UAV battery for the residual-energy bookkeeping (LEACH); only energy_per_step_j
        # draws on it in a non-UAV world.
        self.profile = SimpleNamespace(battery_j=float(power.load_profile(name="default").battery_j))
        A = self.n_agents
        self.running = np.zeros(A, dtype=bool)
        self.outcome = np.zeros(A, dtype=np.int8)
        self._ret = np.zeros(A)
        self._t = np.zeros(A, dtype=np.int32)
        self._ep = np.zeros(A, dtype=np.int64)
        self._next_episode = 0
        self._seed = seed
        self._setup(make_env, first_env)
        self._obs = np.zeros((A, self.obs_dim), dtype=np.float32)

    # ----- what an adapter supplies ------------------------------------------------------------
    def _setup(self, make_env: Callable, first_env) -> None:
        raise NotImplementedError

    # ----- shared bookkeeping ----------------------------------------------------------------------
    def _seeds(self, n: int, seed: int | None) -> list[int | None]:
        if seed is None:
            return [None] * n
        return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(n)]

    def _begin(self, slots, episode: int) -> None:
        self.running[slots] = True
        self.outcome[slots] = Outcome.RUNNING
        self._ret[slots] = 0.0
        self._t[slots] = 0
        self._ep[slots] = episode

    def _new_episode(self) -> int:
        self._next_episode += 1
        return self._next_episode - 1

    def _finish(self, slot: int, terminated: bool, truncated: bool, info: dict) -> None:
        self.running[slot] = False
        if self.success(terminated, truncated, float(self._ret[slot]), info or {}):
            self.outcome[slot] = Outcome.SUCCESS
        elif terminated:
            self.outcome[slot] = Outcome.HAZARD_FAILURE
        else:
            self.outcome[slot] = Outcome.TIMEOUT

    def _check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        if actions.shape[0] != self.n_agents:
            raise ValueError(f"expected {self.n_agents} actions, got {actions.shape[0]}")
        if len(actions) and (actions.min() < 0 or actions.max() >= self.n_actions):
            raise ValueError(f"actions must be in [0, {self.n_actions}), got "
                             f"{actions.min()}..{actions.max()}")
        return actions

    def _result(self, next_obs, reward, terminated, truncated, active) -> VecStep:
        z = np.zeros(self.n_agents, np.float32)
        info = {
            "episode_id": self._ep.copy(),
            "t": self._t.copy(),
            "progress": z, "exposure": z.copy(), "exposure_change": z.copy(), "closest": z.copy(),
            "outcome": self.outcome.copy(),
            "energy_fly": (active * self.energy_per_step_j).astype(np.float32),
        }
        reward = np.where(active, reward, 0.0).astype(np.float32)
        return VecStep(next_obs, self._obs.copy(), reward, terminated, truncated & ~terminated,
                       active, info)

    def heuristic_actions(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError(f"{self.name} has no hand-written policy; baselines: random")

    def describe(self) -> dict:
        return {"world": self.name, "adapter": self.kind, "params": dict(self.params),
                "success": self.options.success, "kappa": self.options.kappa,
                "energy_per_step_j": self.energy_per_step_j}

    def close(self) -> None:
        for env in getattr(self, "envs", ()):
            try:
                env.close()
            except Exception:  # noqa: BLE001 - closing must not raise over a finished run
                pass
