"""PD-Chem and SD-Fire: vectorised numpy multi-UAV hazard worlds with a PettingZoo view, and
any Gymnasium or PettingZoo world by import path or entry point (`fedhub.envs.registry`).

    env = envs.make("pd_chem", n_uavs=4, seed=0, **overrides)      # PettingZoo ParallelEnv
    vec = envs.make_vec("sd_fire", n_envs, n_uavs, seed, **overrides)  # batched numpy API
    vec = envs.make_vec("gymnasium:make", 4, 1, 0, id="CartPole-v1")  # a third-party world

See docs/internals.md for the contract, docs/envs.md for the worlds, docs/worlds.md for your own.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from fedhub.envs import pd_chem, power, registry, sd_fire
from fedhub.envs.core import (
    ACTION_NAMES,
    EPISODE_COLUMNS,
    META_COLUMNS,
    CoreParams,
    Outcome,
    ParamsError,
    VecStep,
    VecUAVEnv,
    build_params,
    failure_probability,
)
from fedhub.envs.parallel import UAVParallelEnv
from fedhub.envs.pd_chem import PDChemParams, PDChemVec
from fedhub.envs.sd_fire import SDFireParams, SDFireVec

__all__ = [
    "ACTION_NAMES", "ENV_NAMES", "EPISODE_COLUMNS", "META_COLUMNS", "CoreParams", "Outcome",
    "BASELINES", "PDChemParams", "ParamsError", "SDFireParams", "UAVParallelEnv", "VecStep",
    "VecUAVEnv", "baseline_names", "baseline_policy", "evaluate", "strongest_baseline",
    "failure_probability", "heuristic_policy", "KEY_COLUMNS", "KeyLabels", "key_indicator",
    "key_labels", "key_rule", "make", "make_vec",
    "params_class", "power", "random_policy",
]

ENV_NAMES = ("pd_chem", "sd_fire")
_WORLDS: dict[str, tuple[type, type]] = {
    "pd_chem": (PDChemParams, PDChemVec),
    "sd_fire": (SDFireParams, SDFireVec),
}


def _world(name: str) -> tuple[type, type]:
    if name not in _WORLDS:
        raise ValueError(f"unknown env {name!r}; allowed: {list(ENV_NAMES)}")
    return _WORLDS[name]


def is_builtin(name: str) -> bool:
    """A world of fedhub's own (vectorised path); anything else goes through the registry."""
    return name in _WORLDS


def params_class(name: str) -> type:
    """The frozen pydantic model of `name`'s parameters (fields documented with units)."""
    return _world(name)[0]


def make_params(name: str, **overrides) -> CoreParams:
    """`name`'s parameters with `overrides` validated (unknown names, types, ranges): a pydantic
    `ValidationError` (a ValueError) names the parameter."""
    return build_params(_world(name)[0], overrides)


def make_vec(name: str, n_envs: int = 1, n_uavs: int = 1, seed: int | None = None,
             auto_reset: bool = True, world: dict | None = None, **overrides) -> VecUAVEnv:
    """Batched world: `n_envs` instances x `n_uavs` UAVs = `n_agents` slots (env-major).

    `name` not built in: `overrides` are the factory's `env.params` and `world` the
    `registry.WorldOptions` fields (success, kappa, energy_per_step_j); docs/worlds.md."""
    if not is_builtin(name):
        return registry.make_vec(name, n_envs, n_uavs, seed, auto_reset, overrides, world)
    params_cls, vec_cls = _world(name)
    vec = vec_cls(build_params(params_cls, overrides), n_envs, n_uavs, seed, auto_reset=auto_reset)
    return vec


def make(name: str, n_uavs: int = 4, seed: int | None = None, **overrides) -> UAVParallelEnv:
    """PettingZoo ParallelEnv of `n_uavs` UAVs (agents `uav_i`) over one batched instance (a
    third-party world: its own env from its factory, `n_uavs` and `seed` unused)."""
    if not is_builtin(name):
        return registry.build_env(name, overrides)[0]
    return UAVParallelEnv(make_vec(name, 1, n_uavs, seed, auto_reset=False, **overrides))


# ----- key-experience indicator kappa (analysis only; never visible to the agent) --------------

STAGES = ("discovery", "refinement")
KEY_COLUMNS = ("progress", "exposure", "exposure_change", "closest", "ep_outcome", "ep_closest")
"""The columns κ reads: per-step metadata and the outcome columns of the UAV-episode."""


class KeyLabels(NamedTuple):
    """κ over a set of transitions. `resolved` is False for transitions of an episode still in
    flight (its outcome is not known yet): they carry no κ and are left out of every diagnostic
    until their episode ends. `kappa` is False there."""

    kappa: np.ndarray
    resolved: np.ndarray

    def fraction(self) -> float:
        """P(κ = 1) among the resolved transitions (NaN when none is resolved)."""
        n = int(self.resolved.sum())
        return float(self.kappa[self.resolved].sum() / n) if n else float("nan")


def key_rule(name: str) -> Callable[[CoreParams, dict, str], np.ndarray]:
    """The world's κ rule `(params, columns, stage) -> bool [n]` over finished episodes (each
    world module's `key_rule`; docs/envs.md, "κ")."""
    _world(name)
    return {"pd_chem": pd_chem.key_rule, "sd_fire": sd_fire.key_rule}[name]


def key_labels(name: str, columns: dict, stage: str, world: dict | None = None,
               **overrides) -> KeyLabels:
    """κ and its resolution per transition, from the metadata and episode columns of a replay
    buffer (`columns` as `ReplayBuffer.gather` returns them; docs/envs.md, "κ"). Parameters
    (radii) come from the world's defaults unless overridden. A third-party world, or
    `world["kappa"]` set: `registry.key_indicator` (docs/worlds.md), resolved the same way."""
    resolved = np.asarray(columns["ep_outcome"]) != Outcome.RUNNING
    if not is_builtin(name) or (world or {}).get("kappa"):
        kappa = np.asarray(registry.key_indicator(name, columns, stage, world), bool)
        return KeyLabels(kappa & resolved, resolved)
    params = build_params(_world(name)[0], overrides)
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; allowed: {list(STAGES)}")
    missing = [c for c in KEY_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"key_labels needs columns {missing}")
    kappa = np.asarray(key_rule(name)(params, columns, stage), bool) & resolved
    return KeyLabels(kappa, resolved)


def key_indicator(name: str, columns: dict, stage: str, world: dict | None = None,
                  **overrides) -> np.ndarray:
    """κ per transition, bool [n] (`key_labels(...).kappa`: False for transitions of episodes
    still in flight; use `key_labels` to leave those out rather than count them as 0)."""
    return key_labels(name, columns, stage, world, **overrides).kappa


# ----- reference policies and evaluation --------------------------------------------------------

def random_policy(vec: VecUAVEnv, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """Uniform random actions."""
    n = vec.n_actions
    return lambda obs: rng.integers(0, n, len(obs))


def heuristic_policy(vec: VecUAVEnv) -> Callable[[np.ndarray], np.ndarray]:
    """Hazard-blind straight-to-goal (PD-Chem) / straight-at-the-head (SD-Fire), from obs only."""
    return vec.heuristic_actions


#: Hand-written reference policies by name, per world: name -> the vec method computing them.
#: "heuristic" is hazard-blind; "lead_pursuit" (SD-Fire) and "plume_aware" (PD-Chem) are the
#: stronger controllers of docs/envs.md, "Reference policies" (they know what the learner senses
#: only partly: the fire head's velocity, the plume's field).
BASELINES: dict[str, dict[str, str]] = {
    "pd_chem": {"heuristic": "heuristic_actions", "plume_aware": "plume_aware_actions"},
    "sd_fire": {"heuristic": "heuristic_actions", "lead_pursuit": "lead_pursuit_actions"},
}


def baseline_names(name: str) -> tuple[str, ...]:
    """The policy names `evaluate(name, <policy>, ...)` accepts for world `name`."""
    if not is_builtin(name):
        return ("random",)
    _world(name)
    return ("random", *BASELINES[name])


def strongest_baseline(name: str) -> str:
    """The strongest hand-written policy of a world (measured in docs/envs.md)."""
    if not is_builtin(name):
        return "random"
    _world(name)
    return {"pd_chem": "plume_aware", "sd_fire": "lead_pursuit"}[name]


def baseline_policy(vec: VecUAVEnv, policy: str, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """The named reference policy (`baseline_names(vec.name)`) acting on `vec`'s observations."""
    names = baseline_names(vec.name)
    if policy not in names:
        raise ValueError(f"unknown policy {policy!r} for {vec.name}; allowed: {list(names)} or a callable")
    if policy == "random":
        return random_policy(vec, np.random.default_rng([seed, 1]))
    return getattr(vec, BASELINES[vec.name][policy])


def evaluate(name: str, policy, n_episodes: int, seed: int, n_uavs: int = 1,
             world: dict | None = None, **overrides) -> dict:
    """Run `n_episodes` episodes (one per instance, fresh hazards) of `n_uavs` UAVs under `policy`.

    `policy` is `obs -> actions` (e.g. `heuristic_policy(make_vec(name))`, a Q-network's greedy
    policy), or a name of `baseline_names(name)`: "random", "heuristic", "lead_pursuit"
    (SD-Fire), "plume_aware" (PD-Chem). Rates are over UAV-episodes; the same (name, n_episodes,
    seed, n_uavs, overrides) give the same episodes whatever the policy. A third-party world
    (`world`: its success/energy options) is flown by its adapter: outcomes per its success rule.

    A reference controller (`policy` a name) on a built-in world is a function of the arguments
    alone, so its result is kept for the process (`REFERENCE_MEMO_SIZE` results, least recently
    used dropped): the trials of a sweep worker fly each seed's references once, not per trial.
    """
    key = None
    if isinstance(policy, str) and is_builtin(name):
        key = json.dumps([name, policy, int(n_episodes), int(seed), int(n_uavs), world, overrides],
                         sort_keys=True, default=str)
        if key in _REFERENCE_MEMO:
            _REFERENCE_MEMO.move_to_end(key)
            return dict(_REFERENCE_MEMO[key])
    out = _fly(name, policy, n_episodes, seed, n_uavs, world, overrides)
    if key is not None:
        _REFERENCE_MEMO[key] = dict(out)
        while len(_REFERENCE_MEMO) > REFERENCE_MEMO_SIZE:
            _REFERENCE_MEMO.popitem(last=False)
    return out


#: Reference-controller evaluations kept per process (`evaluate`).
REFERENCE_MEMO_SIZE = 256
_REFERENCE_MEMO: OrderedDict[str, dict] = OrderedDict()


def _fly(name: str, policy, n_episodes: int, seed: int, n_uavs: int, world, overrides) -> dict:
    """`evaluate`'s episodes, flown."""
    vec = make_vec(name, n_episodes, n_uavs, seed, auto_reset=False, world=world, **overrides)
    obs = vec.reset(seed=seed)
    act = baseline_policy(vec, policy, seed) if isinstance(policy, str) else policy
    ret = np.zeros(vec.n_agents)
    e_fly = np.zeros(vec.n_agents)
    # A row-wise policy (each UAV's action from its own observation alone, e.g. a Q-network's
    # greedy one: `rowwise = True`) is asked only for the UAVs still flying.
    rowwise = bool(getattr(act, "rowwise", False))
    while vec.running.any():
        if rowwise:
            running = vec.running
            actions = np.zeros(vec.n_agents, np.int64)
            actions[running] = act(obs[running])
        else:
            actions = act(obs)
        res = vec.step(actions)
        obs = res.obs
        ret += res.reward
        e_fly += res.info["energy_fly"]
    if not is_builtin(name):
        vec.close()
    out = vec.outcome
    n = float(vec.n_agents)
    return {
        "success_rate": float((out == Outcome.SUCCESS).sum() / n),
        "hazard_failure_rate": float((out == Outcome.HAZARD_FAILURE).sum() / n),
        "timeout_rate": float((out == Outcome.TIMEOUT).sum() / n),
        "out_of_bounds_rate": float((out == Outcome.OUT_OF_BOUNDS).sum() / n),
        "collision_rate": float((out == Outcome.COLLISION).sum() / n),
        "mean_return": float(ret.mean()),
        "energy_fly_j": float(e_fly.mean()),
        "n_uav_episodes": int(n),
    }
