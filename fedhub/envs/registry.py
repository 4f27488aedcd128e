"""Worlds by name: the built-ins, an import path `package.module:factory`, or an entry point.

`env.name` is resolved here, once, for every caller (config validation, explorers, evaluation,
κ, policies). A third-party world is a *factory*: a callable that, given `env.params` as
keyword arguments, returns a Gymnasium `Env` or a PettingZoo `ParallelEnv`; an adapter
(`fedhub.envs.adapters`) turns it into the batched API the built-ins serve (`VecUAVEnv`'s
`reset` / `step` -> `VecStep`, `running`, `outcome`). Entry points: a package declares

    [project.entry-points."fedhub.envs"]
    my_world = "my_pkg.worlds:make_env"

and `env.name: my_world` finds it. What the study needs from a world that the world does not
say itself (success, κ, energy per step) is a `WorldOptions`: the config's `env.success`,
`env.kappa`, `env.energy_per_step_j`, else the factory's `fedhub_defaults` dict, else the
documented defaults (docs/worlds.md).
"""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import math
import os
import re
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: The worlds that ship with fedhub and run on their own vectorised path.
BUILTIN = ("pd_chem", "sd_fire")
#: The entry-point group a package registers its worlds in.
ENTRY_POINT_GROUP = "fedhub.envs"

_SUCCESS_RE = re.compile(r"^(auto|terminated|info:(?P<key>[A-Za-z_][\w.]*)|"
                         r"return>=(?P<thr>[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?))$")
SUCCESS_FORMS = "'auto', 'terminated', 'info:KEY' or 'return>=X'"
#: Steps after which an agent-episode is truncated when neither the env nor the config says.
EPISODE_GUARD = 10_000


class WorldError(ValueError):
    """A world that cannot be used: `field` is the env config field it concerns ('name',
    'params', 'success', 'kappa'), the message says what is wrong and what would fix it."""

    def __init__(self, field: str, message: str):
        self.field, self.reason = field, message
        super().__init__(message)


def is_builtin(name: str) -> bool:
    return name in BUILTIN


# ---------------------------------------------------------------------------------------------
# What the study needs from a world
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Success:
    """When a finished agent-episode counts as a success.

    auto: the Gymnasium/SB3 convention `info["is_success"]` when the env reports it, else the
    episode's return reaching the Gymnasium env's `spec.reward_threshold` (its "solved" level,
    given as `threshold` by `for_env`) when it has one, else termination without truncation;
    terminated: termination without truncation; info:KEY: the final step's `info[KEY]` is
    truthy; return>=X: the episode's return reached X."""

    kind: str = "auto"
    key: str | None = None
    threshold: float | None = None

    @classmethod
    def parse(cls, text: str) -> Success:
        m = _SUCCESS_RE.match(str(text).strip())
        if m is None:
            raise WorldError("success", f"got {text!r}; allowed: {SUCCESS_FORMS}")
        if m["key"]:
            return cls("info", key=m["key"])
        if m["thr"]:
            return cls("return", threshold=float(m["thr"]))
        return cls(m[1])

    @classmethod
    def for_env(cls, text: str, env: Any) -> Success:
        """The rule `text` for `env`: `auto` takes the env's `spec.reward_threshold` if any."""
        rule = cls.parse(text)
        thr = getattr(getattr(env, "spec", None), "reward_threshold", None)
        if rule.kind == "auto" and isinstance(thr, (int, float)) and math.isfinite(thr):
            return cls("auto", threshold=float(thr))
        return rule

    def describe(self) -> str:
        """The rule in words (for `fedhub init --world` and messages)."""
        if self.kind == "return":
            return f"the episode return reaches {self.threshold:g}"
        if self.kind == "info":
            return f"info[{self.key!r}] is true at the last step"
        if self.kind == "terminated":
            return "termination without truncation"
        then = (f"the episode return reaches {self.threshold:g} (the env's reward_threshold)"
                if self.threshold is not None else "termination without truncation")
        return f"info['is_success'] when the env reports it, else {then}"

    def __call__(self, terminated: bool, truncated: bool, ret: float, info: dict) -> bool:
        if self.kind == "return":
            return ret >= self.threshold
        if self.kind == "info" or (self.kind == "auto" and "is_success" in info):
            return bool(info.get(self.key or "is_success", False))
        if self.kind == "auto" and self.threshold is not None:
            return ret >= self.threshold
        return bool(terminated and not truncated)


@dataclass(frozen=True)
class WorldOptions:
    """Success, κ and energy of a third-party world (docs/worlds.md, "What the study needs")."""

    success: str = "auto"
    """when an agent-episode succeeds: 'auto', 'terminated', 'info:KEY' or 'return>=X'"""
    kappa: str | None = None
    """import path of κ(columns, stage) -> bool[n]; None: transitions of successful episodes"""
    energy_per_step_j: float = 0.0
    """energy charged to the acting agent per env step, J (the 'fly' term); 0: none"""
    max_episode_steps: int | None = None
    """truncate an agent-episode after this many steps; None: the env's own limit, guarded at
    `EPISODE_GUARD` steps (an env that never ends would hang the evaluation)"""

    @classmethod
    def from_config(cls, world: dict | None, factory: Callable | None = None) -> WorldOptions:
        """Config values (None = unset) over the factory's `fedhub_defaults` over the defaults."""
        base = dict(getattr(factory, "fedhub_defaults", None) or {})
        unknown = sorted(set(base) - set(cls.__dataclass_fields__))
        if unknown:
            raise WorldError("name", f"the factory's fedhub_defaults has unknown keys {unknown}; "
                             f"allowed: {sorted(cls.__dataclass_fields__)}")
        base.update({k: v for k, v in (world or {}).items() if v is not None})
        opts = cls(**base)
        Success.parse(opts.success)  # raises a WorldError naming the field
        if not float(opts.energy_per_step_j) >= 0.0:
            raise WorldError("energy_per_step_j", f"got {opts.energy_per_step_j!r}, must be ≥ 0")
        if opts.max_episode_steps is not None and int(opts.max_episode_steps) < 1:
            raise WorldError("max_episode_steps", f"got {opts.max_episode_steps!r}, must be ≥ 1")
        return opts


def _import_here_too(mod_name: str):
    """`importlib.import_module`, and if its top package is not found, again with the current
    folder on `sys.path` (as `python -m` has it, and the console script does not): a world in
    a package beside the config runs as docs/worlds.md shows. The folder stays on the path, so
    the actor processes started later (their forkserver takes this sys.path) import it too."""
    import sys

    try:
        return importlib.import_module(mod_name)
    except ModuleNotFoundError as exc:
        here = os.getcwd()
        if exc.name != mod_name.split(".")[0] or here in sys.path or "" in sys.path:
            raise
        sys.path.insert(0, here)
        try:
            return importlib.import_module(mod_name)
        except ModuleNotFoundError:
            sys.path.remove(here)
            raise


def describe_failure(exc: BaseException) -> str:
    """An exception raised by a world's own code, in words, with where it was raised."""
    if isinstance(exc, SystemExit):
        what = (f"it exited (SystemExit({exc.code!r}), what sys.exit() raises); a world must "
                "raise an exception, not end the process")
    else:
        what = f"{type(exc).__name__}: {exc}"
    if not isinstance(exc, SyntaxError):  # a SyntaxError's text names its file and line
        frames = traceback.extract_tb(exc.__traceback__)
        if frames:
            what += f" (at {frames[-1].filename}:{frames[-1].lineno})"
    return what


class WorldCode:
    """`with WorldCode(field, doing, fix):` around a world's own code (its import, factory,
    spaces, steps): what it raises becomes a `WorldError` on `field` saying that `doing` failed,
    why, and `fix`. SystemExit too: a world that calls `sys.exit(0)` must not end `fedhub
    validate` or `fedhub up` with that exit status as if all went well. A KeyboardInterrupt
    passes (it cannot be told from the user's Ctrl-C), and so does a WorldError (it already says
    what is wrong). `exits_only`: convert only what is not an `Exception` (SystemExit and kin),
    for code where an ordinary exception is already a loud error and may come from fedhub's
    own bookkeeping around the world's calls. Reusable (an adapter keeps one per call)."""

    def __init__(self, field: str, doing: str, fix: str = "", exits_only: bool = False):
        self.field, self.doing, self.fix, self.exits_only = field, doing, fix, exits_only

    def __enter__(self) -> WorldCode:
        return self

    def __exit__(self, kind, exc, tb) -> bool:
        if exc is None or isinstance(exc, (KeyboardInterrupt, WorldError)):
            return False
        if self.exits_only and isinstance(exc, Exception):
            return False
        raise WorldError(self.field, f"{self.doing} failed: {describe_failure(exc)}"
                         f"{'; ' + self.fix if self.fix else ''}") from exc


def _import_path(path: str, field: str) -> Any:
    mod_name, _, attr = path.partition(":")
    if not mod_name or not attr:
        raise WorldError(field, f"got {path!r}: an import path is 'package.module:name'")
    with WorldCode(field, f"got {path!r}: importing {mod_name!r}",
                   "fix the module so that importing it succeeds"):
        try:
            obj = _import_here_too(mod_name)
        except ImportError as exc:
            top = isinstance(exc, ModuleNotFoundError) and exc.name == mod_name.split(".")[0]
            raise WorldError(field, f"got {path!r}: cannot import {mod_name!r} ({exc}"
                             f"{'; the current folder was searched too' if top else ''}); "
                             "install the package that provides it or fix the path") from None
    with WorldCode(field, f"got {path!r}: looking up {attr!r} in {mod_name!r}",
                   "fix the module or the path"):
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise WorldError(field, f"got {path!r}: module {mod_name!r} has no {attr!r}")
            obj = getattr(obj, part)
    return obj


def check_kappa(path: str) -> Callable:
    """The κ callable an `env.kappa` import path names (a WorldError if it is not one)."""
    fn = _import_path(path, "kappa")
    if not callable(fn):
        raise WorldError("kappa", f"got {path!r}: {type(fn).__name__} is not callable "
                         "(need fn(columns, stage) -> bool[n])")
    return fn


def entry_point_names() -> list[str]:
    """Names registered in the `fedhub.envs` entry-point group by installed packages."""
    from importlib.metadata import entry_points

    return sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)})


def factory_of(name: str) -> Callable:
    """The callable behind a non-built-in `env.name` (import path or entry point)."""
    if ":" in name:
        fn = _import_path(name, "name")
    else:
        from importlib.metadata import entry_points

        eps = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not eps:
            raise WorldError("name", (
                f"unknown env {name!r}; allowed: a built-in ({', '.join(BUILTIN)}), an import path "
                f"'package.module:factory', or a name in the {ENTRY_POINT_GROUP!r} entry-point "
                f"group (installed: {entry_point_names() or 'none'})"))
        with WorldCode("name", f"entry point {name!r} ({eps[0].value}): loading it",
                       "fix the package that registers it"):
            fn = eps[0].load()
    if not callable(fn):
        raise WorldError("name", f"{name!r} is {type(fn).__name__}, not a callable returning an env")
    return fn


def build_env(name: str, params: dict) -> tuple[Any, Callable]:
    """One raw third-party env from its factory and `env.params` (errors name the field)."""
    fn = factory_of(name)
    try:
        inspect.signature(fn).bind(**params)
    except TypeError as exc:
        raise WorldError("params", f"{name} does not take {sorted(params)}: {exc}") from None
    except ValueError:  # no signature (a builtin): let the call tell
        pass
    return call_factory(name, fn, params), fn


def call_factory(name: str, fn: Callable, params: dict) -> Any:
    """`fn(**params)`, every env a world's factory makes (the probe and each copy): whatever it
    raises, SystemExit included, is a WorldError on `env.params` (on `env.name` when there are
    no params to blame)."""
    call = f"{name}({', '.join(f'{k}={v!r}' for k, v in params.items())})"
    with WorldCode("params" if params else "name", call,
                   "fix the factory or env.params" if params else "fix the factory"):
        return fn(**params)


def adapter_for(env: Any, name: str):
    """The adapter class for a raw env, or a WorldError saying what to return instead."""
    import gymnasium
    import pettingzoo

    from fedhub.envs.adapters import gymnasium as gym_adapter
    from fedhub.envs.adapters import pettingzoo as pz_adapter

    if isinstance(env, pettingzoo.ParallelEnv):
        return pz_adapter.PettingZooVec
    if isinstance(env, pettingzoo.AECEnv):
        raise WorldError("name", f"{name} returned a PettingZoo AECEnv; fedhub drives ParallelEnv: "
                         "return pettingzoo.utils.conversions.aec_to_parallel(env) (or the "
                         "package's parallel_env)")
    if isinstance(env, gymnasium.vector.VectorEnv):
        raise WorldError("name", f"{name} returned a Gymnasium VectorEnv; return one Env: fedhub "
                         "makes a copy per UAV slot")
    if isinstance(env, gymnasium.Env):
        return gym_adapter.GymnasiumVec
    raise WorldError("name", f"{name} returned {type(env).__name__}; a factory must return a "
                     "gymnasium.Env or a pettingzoo.ParallelEnv")


def close_quietly(env: Any) -> None:
    """`env.close()`, whatever it raises (SystemExit too) but Ctrl-C: closing must not mask the
    real answer or end a finished run."""
    try:
        env.close()
    except KeyboardInterrupt:
        raise
    except BaseException:  # noqa: BLE001 - see the docstring
        pass


@dataclass(frozen=True)
class Spec:
    """What a world looks like from outside: spaces, agents per instance, its adapter."""

    obs_dim: int
    n_actions: int
    agents_per_instance: int
    kind: str  # "builtin", "gymnasium" or "pettingzoo"
    success: str = ""  # the success rule in force, in words (Success.describe)


def _key(params: dict, world: dict | None) -> str:
    return json.dumps([params, world or {}], sort_keys=True, default=str)


@functools.lru_cache(maxsize=64)
def _spec_cached(name: str, key: str) -> Spec:
    params, world = json.loads(key)
    env, fn = build_env(name, params)
    opts = WorldOptions.from_config(world, fn)
    try:
        cls = adapter_for(env, name)
        with WorldCode("name", f"{name}: reading the env's spaces",
                       "the env needs observation_space and action_space (Gymnasium), or "
                       "possible_agents and observation_space(agent) / action_space(agent) "
                       "(PettingZoo)"):
            obs_dim, n_actions, m = cls.inspect(env, name)
            success = Success.for_env(opts.success, env).describe()
    finally:
        close_quietly(env)
    return Spec(obs_dim, n_actions, m, cls.kind, success)


def spec(name: str, params: dict | None = None, world: dict | None = None) -> Spec:
    """Check a world without running it: importable, params accepted, spaces supported.
    Built once per distinct (name, params, options) in this process; raises `WorldError`."""
    if is_builtin(name):
        from fedhub import envs

        vec = envs.make_vec(name, 1, 1, 0, **(params or {}))
        return Spec(int(vec.obs_dim), int(vec.n_actions), 1, "builtin")
    return _spec_cached(name, _key(params or {}, world))


def make_vec(name: str, n_envs: int, n_uavs: int, seed: int | None, auto_reset: bool,
             params: dict, world: dict | None):
    """The batched view of a third-party world: `n_envs` instances of `n_uavs` slots."""
    env, fn = build_env(name, params)
    opts = WorldOptions.from_config(world, fn)
    cls = adapter_for(env, name)
    return cls(name, lambda: call_factory(name, fn, params), env, n_envs, n_uavs, seed, auto_reset,
               opts, params)


def key_indicator(name: str, columns: dict, stage: str, world: dict | None) -> np.ndarray:
    """κ of a third-party world: the configured callable, else transitions of episodes that
    ended in success (both stages; docs/worlds.md)."""
    from fedhub.envs.core import Outcome

    fn = None
    opts = WorldOptions.from_config(world, None if is_builtin(name) else factory_of(name))
    if opts.kappa:
        fn = check_kappa(opts.kappa)
    if fn is not None:
        out = np.asarray(fn(columns, stage), dtype=bool).reshape(-1)
        n = len(np.asarray(columns["ep_outcome"]))
        if out.shape != (n,):
            raise WorldError("kappa", f"{opts.kappa} returned shape {out.shape}, need ({n},)")
        return out
    return np.asarray(columns["ep_outcome"]) == Outcome.SUCCESS
