"""What the two adapters share: slot bookkeeping, outcomes, the metadata columns, space checks.

An adapter holds `n_agents` slots (env-major, like `VecUAVEnv`) and returns the same `VecStep`
the built-ins return, with the same `info` columns (`META_COLUMNS` + `energy_fly`), so the
explorer, the replay, evaluation and the energy ledger need no second path. A third-party world
knows no hazard, so `progress`, `exposure`, `exposure_change` and `closest` are 0; `outcome` is
SUCCESS when the world's success rule holds at the episode's end, else HAZARD_FAILURE for a
termination ("failed") and TIMEOUT for a truncation.

What a world returns is checked on the way in, so a broken world stops with its name, the slot
and the step instead of training on garbage: each observation against its declared space (a
`Box`'s or `MultiBinary`'s shape, a `Discrete`'s range) and each reward is a real number, in the
per-slot loop the adapter runs anyway; that rewards and observations are finite as float32,
vectorised on the batch (a non-finite one makes the learner reject every update, so the run would
report the success rate of a policy that never trained). A world that calls `sys.exit()` in its
`reset` or `step` is an error too (`registry.WorldCode`), not the end of the process.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

from fedhub.envs import power
from fedhub.envs.core import Outcome, VecStep
from fedhub.envs.registry import (
    EPISODE_GUARD,
    Success,
    WorldCode,
    WorldError,
    WorldOptions,
    close_quietly,
)

_FLATTEN_HINT = ("wrap the env in gymnasium.wrappers.FlattenObservation (PettingZoo: "
                 "supersuit.flatten_v0) so it becomes a flat Box")


#: The largest finite float32: a reward beyond it is inf once cast for the learner.
_F32_MAX = float(np.finfo(np.float32).max)
#: What a reward may be (the Gymnasium convention: int, float, a numpy integer or floating).
_REAL = (int, float, np.integer, np.floating)
_FINITE_FIX = ("fedhub's learner needs finite rewards and observations (it rejects every update "
               "that holds a non-finite one, so the policy would never train): fix the world, or "
               "scale or clip it (gymnasium.wrappers.TransformReward / TransformObservation)")


class ObsError(ValueError):
    """An observation that does not fit its declared space (the adapter adds world, slot, step)."""


def _shown(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _array_encoder(space) -> Callable[[object], np.ndarray]:
    """obs -> numeric [prod(shape)] for a `Box` or `MultiBinary` (the slot's float32 row casts
    it); an ObsError unless obs is numeric and of the space's shape."""
    shape = tuple(space.shape)
    flatten = len(shape) != 1

    def flat(o, shape=shape, space=space, flatten=flatten):
        try:
            a = np.asarray(o)
        except (TypeError, ValueError) as exc:  # e.g. a ragged list
            raise ObsError(f"the observation {_shown(o)} is not an array ({exc}); {space} "
                           f"needs shape {shape}") from None
        if a.dtype.kind not in "biuf":
            raise ObsError(f"the observation {_shown(o)} is not numeric (dtype {a.dtype}); "
                           f"{space} holds numbers")
        if a.shape != shape:
            raise ObsError(f"the observation has shape {a.shape}, but its space {space} has "
                           f"shape {shape}: {_shown(o)}")
        return a.reshape(-1) if flatten else a
    return flat


def obs_encoder(space, where: str) -> tuple[int, Callable[[object], np.ndarray]]:
    """(length, obs -> float32 [length]) for a supported observation space: a `Box` of rank
    ≤ 2 (flattened), a `Discrete` (one-hot) or a `MultiBinary`, with at least one element. The
    encoder raises an `ObsError` for an observation outside the space (wrong shape, not
    numeric, an integer out of range). Anything else: a WorldError naming the space and what
    would make it work."""
    from gymnasium import spaces

    if isinstance(space, spaces.Box):
        image = len(space.shape) >= 3 or (len(space.shape) == 2 and space.dtype == np.uint8)
        if image:
            raise WorldError("name", f"{where}: observation space {space} looks like an image; "
                             "fedhub's Q-network is an MLP over a feature vector: give it "
                             "features (a wrapper that encodes the frame), or "
                             "gymnasium.wrappers.FlattenObservation for raw pixels")
        dim, encode = (int(np.prod(space.shape)) if space.shape else 1), _array_encoder(space)
    elif isinstance(space, spaces.Discrete):
        n, start = int(space.n), int(space.start)

        def one_hot(o, n=n, start=start, space=space):
            try:
                k = operator.index(o) - start
            except TypeError:
                raise ObsError(f"the observation {_shown(o)} ({type(o).__name__}) is not an "
                               f"integer; {space} holds {start}..{start + n - 1}") from None
            if not 0 <= k < n:
                raise ObsError(f"the observation {o!r} is outside its space {space} "
                               f"({start}..{start + n - 1})")
            v = np.zeros(n, np.float32)
            v[k] = 1.0
            return v
        dim, encode = n, one_hot
    elif isinstance(space, spaces.MultiBinary):
        dim, encode = int(np.prod(space.shape)), _array_encoder(space)
    else:
        raise WorldError("name", f"{where}: observation space {space} is not supported (a Box of "
                         f"rank ≤ 2, a Discrete or a MultiBinary is): {_FLATTEN_HINT}")
    if dim < 1:
        raise WorldError("name", f"{where}: observation space {space} has no elements; fedhub's "
                         "Q-network needs at least one observation feature: give the env a "
                         "non-empty observation (e.g. a constant feature)")
    return dim, encode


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
        self.label = world_label(name, first_env)
        self._guards: dict[str, WorldCode] = {}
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
        """Spaces (`obs_dim`, `n_actions`) and `self.envs`, the units that reset together."""
        raise NotImplementedError

    def _restart(self, unit: int, seed: int | None) -> None:
        """A fresh episode in `self.envs[unit]` and its slots (observations via `_put`)."""
        raise NotImplementedError

    def _step_units(self, actions, active, reward, term, trunc) -> list[int]:
        """Step the units with active slots, filling `reward`/`term`/`trunc` (and `_obs` via
        `_put`, rewards via `_reward`); the units whose episode ended."""
        raise NotImplementedError

    def _slot_name(self, slot: int) -> str:
        return f"UAV slot {slot}"

    # ----- the batched API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """A fresh episode in every unit (unit u seeded from (seed, u)); obs [n_agents, obs_dim]."""
        self._next_episode = 0
        self._obs[...] = 0.0
        with self._guard("reset"):
            for u, s in enumerate(self._seeds(len(self.envs), seed)):
                self._restart(u, s)
        self._check_obs(self._obs)
        return self._obs.copy()

    def step(self, actions) -> VecStep:
        """One step of every active slot; a unit whose episode ended starts the next at once
        (with `auto_reset`: `next_obs` holds the final observation, `obs` the new first one)."""
        actions = self._check_actions(actions)
        A = self.n_agents
        active = self.running.copy()
        reward = np.zeros(A)
        term = np.zeros(A, dtype=bool)
        trunc = np.zeros(A, dtype=bool)
        with self._guard("step"):
            ended = self._step_units(actions, active, reward, term, trunc)
        res = self._result(self._obs.copy(), reward, term, trunc, active)
        if self.auto_reset and ended:
            with self._guard("reset"):
                for u in ended:
                    self._restart(u, None)
            self._check_obs(self._obs)
            res = res._replace(obs=self._obs.copy())
        return res

    # ----- what the world returns, checked -------------------------------------------------------
    def _guard(self, call: str) -> WorldCode:
        """Around the world's `reset`/`step` calls: a sys.exit() in them is a WorldError, not an
        exit (made once per call name)."""
        guard = self._guards.get(call)
        if guard is None:
            guard = self._guards[call] = WorldCode("name", f"world {self.label}: env.{call}()",
                                                   exits_only=True)
        return guard

    def _bad(self, slot: int, what: str) -> WorldError:
        """A WorldError naming the world, the slot (its agent) and the step of its episode."""
        t = int(self._t[slot])
        when = f"at step {t} of its episode" if t else "at reset"
        return WorldError("name", f"world {self.label}, {self._slot_name(slot)}, {when}: {what}")

    def _put(self, slot: int, encode: Callable, o) -> None:
        """Observation `o` into slot `slot` (zero-padded), checked against its space."""
        try:
            v = encode(o)
        except ObsError as exc:
            raise self._bad(slot, str(exc)) from None
        if len(v) == self.obs_dim:
            self._obs[slot] = v  # cast to float32 here
        else:
            self._obs[slot, :len(v)] = v
            self._obs[slot, len(v):] = 0.0

    def _reward(self, r, slot: int):
        """`r` if it is a real number (a 0-d numeric array: its value), else a WorldError."""
        if isinstance(r, _REAL):
            return r
        if isinstance(r, np.ndarray) and r.shape == () and r.dtype.kind in "iuf":
            return r.item()
        raise self._bad(slot, f"the reward {_shown(r)} ({type(r).__name__}) is not a real number; "
                        "a world's step returns one int or float reward per agent")

    def _check_reward(self, reward: np.ndarray) -> None:
        """Every reward finite as float32 (a NaN makes the max NaN, which fails the comparison),
        one vectorised test."""
        if not np.abs(reward).max() <= _F32_MAX:
            s = int(np.flatnonzero(~(np.abs(reward) <= _F32_MAX))[0])
            raise self._bad(s, f"the reward {float(reward[s])!r} is not finite as a float32; "
                            f"{_FINITE_FIX}")

    def _check_obs(self, obs: np.ndarray) -> None:
        """Every observation finite (they are float32 already), one vectorised test."""
        fin = np.isfinite(obs)
        if not fin.all():
            s = int(np.flatnonzero(~fin.all(axis=1))[0])
            bad = np.flatnonzero(~fin[s])
            raise self._bad(s, f"the observation is not finite as float32 ({len(bad)} of "
                            f"{obs.shape[1]} values, e.g. index {int(bad[0])}: "
                            f"{float(obs[s, bad[0]])!r}); {_FINITE_FIX}")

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
        self._check_reward(reward)
        self._check_obs(next_obs)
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
            close_quietly(env)


def world_label(name: str, env) -> str:
    """The world in messages: its `env.name`, and the env's own id when it has one (a
    Gymnasium `spec.id`, a PettingZoo `metadata["name"]`)."""
    ident = getattr(getattr(env, "spec", None), "id", None)
    meta = getattr(env, "metadata", None)
    if not ident and isinstance(meta, dict):
        ident = meta.get("name")
    return f"env.name {name!r}" + (f" (id {ident!r})" if isinstance(ident, str) and ident else "")
