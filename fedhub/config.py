"""One typed schema for a fedhub run: dataclasses with defaults and a one-line doc per field.

`load(path, overrides)` reads YAML over the defaults and `--set a.b=c` overrides over the YAML
(values parsed as YAML scalars). Everything is checked here, before any process starts: unknown
keys (with the allowed keys listed), wrong types, out-of-range values (with the range) and
cross-field rules (K ≤ cluster size, ...). Every error is a `ConfigError` naming the key path.

Paper symbols: B = `protocol.budget` (new transitions per cluster per round, independent of K),
K = `protocol.K` (active learners per cluster per round), b = `protocol.b` (minibatch size).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = ["Config", "ConfigError", "load", "loads", "dump", "to_dict", "from_dict", "parse_override",
           "iter_fields"]


class ConfigError(ValueError):
    """A bad config: `path` is the dotted key path, the message says what is allowed."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


def F(default: Any = dataclasses.MISSING, doc: str = "", *, factory: Any = None, ge: float | None = None,
      gt: float | None = None, le: float | None = None, lt: float | None = None,
      choices: tuple | None = None) -> Any:
    """A schema field: default, one-line doc and the allowed range or choices."""
    meta = {"doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------------------------------------
# The schema. Field order is the order of `dump` and of docs/config.md.
# ---------------------------------------------------------------------------------------------


@dataclass
class RunConfig:
    """What this run is called, its seed and length."""

    name: str = F("", "run name; the run dir is runs/<name> (empty: the config file's stem)")
    seed: int = F(0, "master seed: scheduler, envs, network init and replay sampling derive from it", ge=0)
    rounds: int = F(100, "communication rounds to train", ge=1)
    checkpoint_every: int = F(10, "write a checkpoint every this many rounds (and at the end)", ge=1)
    runs_root: str = F("runs", "parent directory of run dirs when --run-dir is not given")


@dataclass
class EnvConfig:
    """Which world the UAVs fly in."""

    name: str = F("pd_chem", "environment", choices=("pd_chem", "sd_fire"))
    params: dict = F(doc="overrides of the env's parameters (fields of fedhub.envs.params_class(name))",
                     factory=dict)


@dataclass
class TopologyConfig:
    """How many clusters, UAVs and processes."""

    clusters: int = F(4, "number of clusters (federated learning entities); they never share experience",
                      ge=1, le=64)
    uavs_per_cluster: int = F(64, "UAVs per cluster (|C_c|); K active learners are drawn from them",
                              ge=1, le=4096)
    explorer_uavs: int = F(8, "UAVs per cluster that fly and collect experience each round", ge=1)
    explorer_procs: int = F(1, "Explorer processes per cluster; the explorer UAVs are split among them",
                            ge=1, le=64)
    learner_procs: int = F(1, "Learner processes per cluster; each serves many logical learners (UAVs)",
                           ge=1, le=64)
    envs_per_explorer: int = F(2, "env instances per Explorer process (its explorer UAVs are split evenly)",
                               ge=1, le=1024)


@dataclass
class ProtocolConfig:
    """The EC-HFRL round: budget, participation, minibatch, evaluation and diagnostics."""

    budget: int = F(512, "B: new transitions per cluster per round, fixed and independent of K", ge=1)
    K: int = F(16, "K: active learners per cluster per round (drawn uniformly from alive UAVs)", ge=1)
    b: int = F(64, "b: minibatch size of each active learner", ge=1, le=65536)
    local_steps: int = F(1, "local gradient steps of each active learner per round", ge=1, le=1000)
    target_sync: int = F(2, "copy the global model to the target network every this many rounds", ge=1)
    learn_starts: int = F(512, "a cluster's learners start updating once its buffer holds this many", ge=0)
    eval_every: int = F(10, "E: evaluate the greedy global policy every E rounds (and at the last)", ge=1)
    eval_episodes: int = F(8, "evaluation episodes (fresh seeds, greedy policy) per evaluation", ge=1)
    eval_uavs: int = F(8, "UAVs per evaluation episode", ge=1, le=1024)
    diag_every: int = F(10, "D: KER/KTC diagnostics every D rounds; 0 disables them", ge=0)
    diag_samples: int = F(4096, "transitions drawn (R·b, R minibatches) to form the high-TD subset T_p",
                          ge=64)
    high_td_p: float = F(0.05, "p: fraction of distinct drawn transitions with largest |δ| kept as T_p",
                         gt=0.0, le=1.0)
    stage_threshold: float = F(0.3, "test success rate at which κ switches from discovery to refinement",
                               ge=0.0, le=1.0)
    stage_window: int = F(3, "evaluations in the rolling success rate that decides the stage", ge=1)
    leach_p: float = F(0.1, "LEACH p: desired fraction of cluster heads; rotation period 1/p rounds",
                       gt=0.0, le=1.0)
    energy_aware_leach: bool = F(False, "weight the LEACH threshold by residual energy")


@dataclass
class ReplayConfig:
    """The cluster's replay buffer (one per cluster, never shared)."""

    kind: str = F("per", "prioritized (proportional PER) or uniform replay", choices=("per", "uniform"))
    capacity: int = F(50_000, "transitions kept per cluster (FIFO)", ge=1)
    alpha: float = F(0.6, "PER α: priority exponent, P(i) ∝ (|δ_i| + eps)^α", ge=0.0, le=1.0)
    beta0: float = F(0.4, "PER β at round 0 (importance-weight exponent)", ge=0.0, le=1.0)
    beta_final: float = F(1.0, "PER β at the last round (annealed linearly)", ge=0.0, le=1.0)
    eps: float = F(1e-6, "PER ε added to |δ| so no priority is zero", gt=0.0)
    log_experience: bool = F(True, "keep a durable per-round log of every cluster's new transitions "
                             "and sampled indices in replay/ (~35 KB per cluster and round at B=512, compressed)")


@dataclass
class DQNConfig:
    """The Q-network and its local update (double DQN, Huber loss weighted by IS weights)."""

    hidden: list = F(doc="hidden layer widths of the MLP Q-network", factory=lambda: [128, 128])
    lr: float = F(1e-3, "learning rate of each local update", gt=0.0, le=1.0)
    gamma: float = F(0.99, "discount factor", ge=0.0, le=1.0)
    optimizer: str = F("adam", "local optimizer (fresh state each round)", choices=("adam", "sgd"))
    grad_clip: float = F(10.0, "clip each learner's gradient norm to this; 0 disables", ge=0.0)
    huber_delta: float = F(1.0, "Huber loss δ", gt=0.0)
    double_dqn: bool = F(True, "double DQN target: online network picks the action, target values it")
    backend: str = F("bmm", "batched K-learner computation", choices=("bmm", "vmap"))
    n_step: int = F(1, "n of n-step returns (explorers compute them; 1: one-step TD)", ge=1, le=32)
    dueling: bool = F(False, "dueling heads: Q = V(s) + A(s, a) - mean_a A(s, a)")
    loss: str = F("huber", "TD loss: Huber (threshold huber_delta) or mse (½ δ²)", choices=("huber", "mse"))
    lr_schedule: str = F("constant", "learning rate over the run: constant, or annealed to lr_end",
                         choices=("constant", "linear", "cosine"))
    lr_end: float = F(1e-4, "learning rate at the last round when lr_schedule anneals", gt=0.0, le=1.0)


@dataclass
class ExploreConfig:
    """ε-greedy schedule of the explorers (linear in rounds)."""

    eps_start: float = F(1.0, "ε at round 0", ge=0.0, le=1.0)
    eps_end: float = F(0.05, "ε after eps_decay_rounds", ge=0.0, le=1.0)
    eps_decay_rounds: int = F(50, "rounds over which ε falls linearly from eps_start to eps_end", ge=1)
    eps_schedule: str = F("linear", "ε over rounds: linear to eps_end at eps_decay_rounds, or "
                          "exponential (gap to eps_end shrinks to 1 % at eps_decay_rounds)",
                          choices=("linear", "exponential"))


@dataclass
class EnergyConfig:
    """Post-hoc energy accounting (never enters the reward)."""

    profiles: str = F("default", "compute+radio profiles: packaged names joined by '+' "
                      "(e.g. orin_nano_7w+wifi_2g4_shannon), 'default', or a YAML file path")
    member_to_ch_m: float = F(100.0, "distance from a member UAV to its cluster head, m", gt=0.0)
    ch_to_server_m: float = F(500.0, "distance from a cluster head to the global server, m", gt=0.0)


@dataclass
class RuntimeConfig:
    """How the actors run."""

    mode: str = F("process", "process: one OS process per actor; local: all in this process",
                  choices=("process", "local"))
    heartbeat_interval_s: float = F(0.5, "actor heartbeat interval, s", gt=0.0, le=60.0)
    liveness: int = F(6, "missed heartbeats before an actor is declared dead", ge=1, le=1000)
    max_restarts: int = F(3, "restarts per actor before it is given up", ge=0, le=1000)
    torch_threads: int = F(1, "torch intra-op threads per actor (1 avoids oversubscribing cores)",
                           ge=1, le=64)
    start_method: str = F("forkserver", "how actor processes start (forkserver preloads torch)",
                          choices=("forkserver", "spawn"))
    call_timeout_s: float = F(120.0, "timeout of one actor call, s", gt=0.0)
    retry_attempts: int = F(3, "re-sends of a call whose actor died (after its restart)", ge=0, le=100)


@dataclass
class Config:
    """A whole fedhub run."""

    run: RunConfig = F(doc="run name, seed, rounds", factory=RunConfig)
    env: EnvConfig = F(doc="environment and its parameters", factory=EnvConfig)
    topology: TopologyConfig = F(doc="clusters, UAVs and processes", factory=TopologyConfig)
    protocol: ProtocolConfig = F(doc="the EC-HFRL round protocol", factory=ProtocolConfig)
    replay: ReplayConfig = F(doc="replay buffer per cluster", factory=ReplayConfig)
    dqn: DQNConfig = F(doc="Q-network and local update", factory=DQNConfig)
    explore: ExploreConfig = F(doc="ε-greedy exploration schedule", factory=ExploreConfig)
    energy: EnergyConfig = F(doc="energy profiles and distances", factory=EnergyConfig)
    runtime: RuntimeConfig = F(doc="actor runtime", factory=RuntimeConfig)


# ---------------------------------------------------------------------------------------------
# Introspection helpers
# ---------------------------------------------------------------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def iter_fields(cls: type = Config, prefix: str = ""):
    """Yield (path, type, default, metadata) of every leaf field, in schema order."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from iter_fields(tp, path + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        yield path, tp, default, dict(f.metadata)


def _type_name(tp: Any) -> str:
    return {int: "integer", float: "number", str: "string", bool: "boolean", list: "list",
            dict: "mapping"}.get(tp, getattr(tp, "__name__", str(tp)))


def _range_text(meta: dict) -> str:
    lo = f"{meta['ge']} ≤ " if meta.get("ge") is not None else (
        f"{meta['gt']} < " if meta.get("gt") is not None else "")
    hi = f" ≤ {meta['le']}" if meta.get("le") is not None else (
        f" < {meta['lt']}" if meta.get("lt") is not None else "")
    return f"{lo}x{hi}" if (lo or hi) else ""


def allowed_text(tp: Any, meta: dict) -> str:
    """Human text for what a field allows (used in errors and docs)."""
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    r = _range_text(meta)
    return f"{_type_name(tp)} {r}".strip()


# ---------------------------------------------------------------------------------------------
# Building a Config from plain data
# ---------------------------------------------------------------------------------------------


def _check_leaf(path: str, tp: Any, value: Any, meta: dict) -> Any:
    def bad(what: str) -> ConfigError:
        return ConfigError(path, f"got {value!r}, {what}")

    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        tp = next(t for t in typing.get_args(tp) if t is not type(None))
    if tp is bool:
        if not isinstance(value, bool):
            raise bad("expected true or false")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise bad(f"expected {allowed_text(tp, meta)}")
    elif tp is float:
        if isinstance(value, str):  # PyYAML (YAML 1.1) reads 1e-4 as a string: accept it
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad(f"expected {allowed_text(tp, meta)}")
        value = float(value)
        if not math.isfinite(value):
            raise bad("expected a finite number")
    elif tp is str:
        if not isinstance(value, str):
            raise bad(f"expected {allowed_text(tp, meta)}")
    elif tp is list:
        if not isinstance(value, (list, tuple)) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value) or not value:
            raise bad("expected a non-empty list of positive integers, e.g. [128, 128]")
        value = list(value)
    elif tp is dict:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise bad("expected a mapping")
        value = dict(value)
    if meta.get("choices") and value not in meta["choices"]:
        raise bad(f"allowed: {allowed_text(tp, meta)}")
    if tp in (int, float):
        ok = ((meta.get("ge") is None or value >= meta["ge"])
              and (meta.get("gt") is None or value > meta["gt"])
              and (meta.get("le") is None or value <= meta["le"])
              and (meta.get("lt") is None or value < meta["lt"]))
        if not ok:
            raise bad(f"out of range: allowed {_range_text(meta)}")
    return value


def _build(cls: type, data: Any, prefix: str) -> Any:
    where = prefix.rstrip(".") or "config"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(prefix.rstrip("."), f"got {data!r}, expected a mapping with keys "
                          + ", ".join(f.name for f in dataclasses.fields(cls)))
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            raise ConfigError(f"{prefix}{key}", f"unknown key in {where}; allowed keys: "
                              + ", ".join(names))
    kwargs = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _build(tp, data.get(f.name), path + ".")
        elif f.name in data:
            kwargs[f.name] = _check_leaf(path, tp, data[f.name], dict(f.metadata))
    return cls(**kwargs)


def _check_env_params(cfg: Config) -> None:
    """Validate env.params against the env's own parameter dataclass (when fedhub.envs exists)."""
    try:
        from fedhub import envs
    except ImportError:  # envs layer not installed: nothing to check against
        return
    if not hasattr(envs, "params_class"):  # envs layer not built yet
        return
    pcls = envs.params_class(cfg.env.name)
    allowed = [f.name for f in dataclasses.fields(pcls)]
    for key in cfg.env.params:
        if key not in allowed:
            raise ConfigError(f"env.params.{key}", f"unknown parameter of {cfg.env.name}; allowed: "
                              + ", ".join(allowed))
    try:
        envs.make_params(cfg.env.name, **cfg.env.params)
    except (TypeError, ValueError) as exc:
        keys = [k for k in cfg.env.params if k in str(exc)]
        path = f"env.params.{keys[0]}" if keys else "env.params"
        raise ConfigError(path, f"got {cfg.env.params.get(keys[0]) if keys else cfg.env.params!r}: "
                          f"{exc}") from None


def _check_energy(cfg: Config) -> None:
    """The energy profiles must exist (packaged names joined by '+', or a YAML file)."""
    try:
        from fedhub import energy
    except ImportError:
        return
    try:
        energy.load_profiles(cfg.energy.profiles)
    except (ValueError, OSError) as exc:
        raise ConfigError("energy.profiles", f"got {cfg.energy.profiles!r}: {exc}") from None


def _check_cross(cfg: Config) -> None:
    t, p, r, e = cfg.topology, cfg.protocol, cfg.replay, cfg.explore
    if t.explorer_uavs > t.uavs_per_cluster:
        raise ConfigError("topology.explorer_uavs", f"got {t.explorer_uavs}, must be ≤ "
                          f"topology.uavs_per_cluster = {t.uavs_per_cluster}")
    if t.explorer_uavs % t.explorer_procs:
        raise ConfigError("topology.explorer_uavs", f"got {t.explorer_uavs}, must be a multiple of "
                          f"topology.explorer_procs = {t.explorer_procs}")
    per_proc = t.explorer_uavs // t.explorer_procs
    if per_proc % t.envs_per_explorer:
        raise ConfigError("topology.envs_per_explorer", f"got {t.envs_per_explorer}, must divide the "
                          f"explorer UAVs per process = {per_proc}")
    if p.K > t.uavs_per_cluster:
        raise ConfigError("protocol.K", f"got {p.K}, must be ≤ topology.uavs_per_cluster = "
                          f"{t.uavs_per_cluster} (K distinct UAVs of the cluster)")
    if t.learner_procs > p.K:
        raise ConfigError("topology.learner_procs", f"got {t.learner_procs}, must be ≤ protocol.K = "
                          f"{p.K} (each learner process serves at least one logical learner)")
    if r.capacity < p.budget:
        raise ConfigError("replay.capacity", f"got {r.capacity}, must be ≥ protocol.budget = "
                          f"{p.budget} (a round's experience must fit)")
    if r.beta_final < r.beta0:
        raise ConfigError("replay.beta_final", f"got {r.beta_final}, must be ≥ replay.beta0 = {r.beta0}")
    if e.eps_end > e.eps_start:
        raise ConfigError("explore.eps_end", f"got {e.eps_end}, must be ≤ explore.eps_start = "
                          f"{e.eps_start}")
    if p.diag_samples < p.b:
        raise ConfigError("protocol.diag_samples", f"got {p.diag_samples}, must be ≥ protocol.b = {p.b}")


def from_dict(data: Any, *, check_env: bool = True) -> Config:
    """Build and validate a Config from plain data (a parsed YAML mapping)."""
    cfg = _build(Config, data, "")
    _check_cross(cfg)
    if check_env:
        _check_env_params(cfg)
        _check_energy(cfg)
    return cfg


def to_dict(cfg: Any) -> dict:
    """The config as plain data (nested dicts, lists, scalars)."""
    return dataclasses.asdict(cfg)


# ---------------------------------------------------------------------------------------------
# Overrides, loading, dumping
# ---------------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse `a.b=c` into (["a", "b"], c) with c read as a YAML scalar (1, 1e-3, true, [1, 2])."""
    if "=" not in text:
        raise ConfigError("", f"override {text!r} is not of the form key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(key, f"override {text!r}: empty key path")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(key, f"value {raw!r} is not valid YAML: {exc}") from None
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Return a copy of `data` with every `a.b=c` override set (creating mappings as needed)."""
    import copy

    data = copy.deepcopy(data) if data else {}
    for text in overrides or ():
        parts, value = parse_override(text)
        node = data
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(".".join(parts[: i + 1]), f"is {nxt!r}, not a mapping; cannot set "
                                  f"{'.'.join(parts)}")
            node = nxt
        node[parts[-1]] = value
    return data


def _read_yaml(text: str, source: str) -> dict:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{source} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{source} must hold a mapping at the top level, got {type(data).__name__}")
    return data


def loads(text: str, overrides: list[str] | tuple[str, ...] = (), *, name: str = "",
          check_env: bool = True) -> Config:
    """Parse YAML text (plus overrides) into a validated Config."""
    data = apply_overrides(_read_yaml(text, "config"), overrides)
    cfg = from_dict(data, check_env=check_env)
    if not cfg.run.name and name:
        cfg.run.name = name
    return cfg


def load(path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), *,
         check_env: bool = True) -> Config:
    """Read a YAML config file (None: defaults only), apply `a.b=c` overrides, validate."""
    if path is None:
        return loads("", overrides, name="default", check_env=check_env)
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {str(p)!r}: {exc.strerror}") from None
    data = apply_overrides(_read_yaml(text, str(p)), overrides)
    cfg = from_dict(data, check_env=check_env)
    if not cfg.run.name:
        cfg.run.name = p.stem
    return cfg


def dump(cfg: Config) -> str:
    """The resolved config as YAML (loads back to an equal Config)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=False, allow_unicode=True)
