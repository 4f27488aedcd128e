"""The config's schema: one pydantic model per section, a one-line doc under every field, the
cross-field rules as model validators (each rule's docstring is what docs/config.md prints) and
the memory estimate the last rule checks."""

from __future__ import annotations

from typing import Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fedhub.config.aggregation import AggregationConfig
from fedhub.config.base import ConfigError, FolderName, Num, RuleError, Section
from fedhub.config.memory import estimate_memory, gb, machine_ram
from fedhub.configs import MAX_FILE_BYTES  # noqa: F401 (re-exported: the largest file read)
from fedhub.protocol import rules
from fedhub.rl.dqn_config import DQNConfig
from fedhub.rl.replay import REPLAY_KINDS

__all__ = ["ConfigError", "Num", "RuleError", "Section"]  # re-exported: defined in config.base

#: A run whose estimated memory exceeds this fraction of the machine's RAM is refused.
MEMORY_FRACTION = 0.5
#: Seeds feed numpy's legacy and torch's seeding too: keep them in 32 bits.
MAX_SEED = 2**32 - 1


# ---------------------------------------------------------------------------------------------
# The schema. Field order is the order of `dump`, `fedhub init` and docs/config.md.
# ---------------------------------------------------------------------------------------------


class RunConfig(Section):
    """What this run is called, its seed and length."""

    name: FolderName = ""
    """run name; the run dir is runs/<name> (empty: the config file's stem)"""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    """master seed: scheduler, envs, network init and replay sampling derive from it"""
    rounds: int = Field(300, ge=1, le=10_000_000)
    """communication rounds to train"""
    checkpoint_every: int = Field(25, ge=1)
    """write a checkpoint every this many rounds (and at the end)"""
    runs_root: str = "runs"
    """parent directory of run dirs when --run-dir is not given"""


#: The EnvConfig fields that are a third-party world's options (`fedhub.envs.registry.WorldOptions`).
WORLD_OPTIONS = ("success", "kappa", "energy_per_step_j", "max_episode_steps")


class EnvConfig(Section):
    """Which world the UAVs fly in."""

    name: str = Field("pd_chem", min_length=1, json_schema_extra={
        "allowed": "a built-in ('pd_chem', 'sd_fire'), an import path 'package.module:factory' "
                   "or a name in the 'fedhub.envs' entry-point group (docs/worlds.md)"})
    """environment: a built-in world, or a factory returning a Gymnasium Env or PettingZoo
    ParallelEnv (docs/worlds.md)"""
    params: dict[str, Any] = Field(default_factory=dict)
    """overrides of the env's parameters (fields of fedhub.envs.params_class(name), docs/envs.md;
    a third-party world: the factory's keyword arguments)"""
    success: str | None = Field(None, json_schema_extra={
        "allowed": "'auto', 'terminated', 'info:KEY', 'return>=X' or null"})
    """third-party worlds: when an agent-episode succeeds: 'auto' (info is_success, else the
    Gymnasium env's reward_threshold as a return, else termination without truncation),
    'terminated', 'info:KEY' or 'return>=X'; null: the factory's default, else 'auto'"""
    kappa: str | None = Field(None, json_schema_extra={
        "allowed": "an import path 'package.module:fn' or null"})
    """import path 'package.module:fn' of κ(columns, stage) -> bool[n] (the key-experience
    indicator of KER/KTC); null: the world's own (third-party: transitions of successful episodes)"""
    energy_per_step_j: Num | None = Field(None, ge=0.0,
                                          json_schema_extra={"allowed": "a number ≥ 0 or null"})
    """third-party worlds: energy charged per agent and env step, J (E_fly's place); null: the
    factory's default, else 0"""

    max_episode_steps: int | None = Field(None, ge=1, json_schema_extra={
        "allowed": "an integer ≥ 1 or null"})
    """third-party worlds: truncate an agent-episode after this many steps; null: the env's own
    limit (guarded at 10,000 steps)"""

    def world_options(self) -> dict:
        """The set world options (success, kappa, energy_per_step_j, max_episode_steps) as
        plain data (what explorers, evaluation and κ get besides env.params)."""
        return {k: getattr(self, k) for k in WORLD_OPTIONS if getattr(self, k) is not None}

    @model_validator(mode="after")
    def _params_are_the_envs(self, info: ValidationInfo) -> EnvConfig:
        """`env.params` keys and values are checked by the env's own parameter model
        (`fedhub.envs.params_class(env.name)`, docs/envs.md); a third-party `env.name` is
        imported, built once with `env.params` and its spaces checked (Box or Discrete
        observations, Discrete actions) before any process starts; `env.success` and
        `env.energy_per_step_j`, `env.max_episode_steps` apply to third-party worlds only."""
        if _check_env(info):
            from fedhub.config import worlds

            worlds.check_env_section(self)
        return self


class TopologyConfig(Section):
    """How many clusters, UAVs and processes."""

    clusters: int = Field(4, ge=1, le=1024)
    """number of clusters (federated learning entities); they never share experience"""
    uavs_per_cluster: int = Field(64, ge=1, le=4096)
    """UAVs per cluster (|C_c|); K active learners are drawn from them"""
    explorer_uavs: int = Field(16, ge=1, le=4096)
    """UAVs per cluster that fly and collect experience each round"""
    explorer_procs: int = Field(1, ge=1, le=64)
    """Explorer processes per cluster; the explorer UAVs are split among them"""
    learner_procs: int = Field(1, ge=1, le=64)
    """Learner processes per cluster; each serves many logical learners (UAVs)"""
    learner_pool: int = Field(0, ge=0, le=256)
    """0: learner_procs Learner processes per cluster; N > 0: one pool of N Learner processes
    shared by all clusters instead (a Learner keeps no state between calls, so any serves any
    cluster; fewer processes on few cores, the same results)"""
    envs_per_explorer: int = Field(4, ge=1, le=1024)
    """env instances per Explorer process (its explorer UAVs are split evenly)"""

    @model_validator(mode="after")
    def _explorers_fit(self) -> TopologyConfig:
        """`topology.explorer_uavs` ≤ `topology.uavs_per_cluster`, a multiple of
        `topology.explorer_procs`, and its share per process a multiple of
        `topology.envs_per_explorer` (every env instance flies the same number of UAVs)."""
        try:
            rules.check_shape(cluster_size=self.uavs_per_cluster, explorer_uavs=self.explorer_uavs,
                              explorer_procs=self.explorer_procs,
                              envs_per_explorer=self.envs_per_explorer)
        except rules.ShapeError as exc:
            raise RuleError(exc.field.removeprefix("topology."), exc.message) from None
        return self


class ProtocolConfig(Section):
    """The EC-HFRL round: budget, participation, minibatch, evaluation and diagnostics."""

    budget: int = Field(512, ge=1, le=1_000_000)
    """B: new transitions per cluster per round, fixed and independent of K"""
    K: int = Field(16, ge=1, le=4096)
    """K: active learners per cluster per round (drawn uniformly from alive UAVs)"""
    b: int = Field(64, ge=1, le=65536)
    """b: minibatch size of each active learner"""
    local_steps: int = Field(16, ge=1, le=1000)
    """local gradient steps of each active learner per round (with a fresh Adam state, 1 step ≈ lr·sign(g); see dqn.optimizer_state)"""
    minibatches: Literal["round", "step"] = "round"
    """round: each active learner draws one minibatch of b per round and takes all its local steps
    on it (the paper's protocol); step: a fresh minibatch of b for every local step (local_steps·b
    draws per learner and round, as single-agent DQN libraries train)"""
    target_sync: int = Field(10, ge=1)
    """copy the global model to the target network every this many rounds"""
    learn_starts: int = Field(1024, ge=0)
    """a cluster's learners start updating once its buffer holds this many"""
    eval_every: int = Field(10, ge=1)
    """E: evaluate the greedy global policy every E rounds (and at the last)"""
    eval_episodes: int = Field(64, ge=1, le=100_000)
    """evaluation episodes (fresh seeds, greedy policy) per evaluation"""
    eval_uavs: int = Field(8, ge=1, le=1024)
    """UAVs per evaluation episode"""
    diag_every: int = Field(25, ge=0)
    """D: KER/KTC diagnostics every D rounds; 0 disables them"""
    diag_samples: int = Field(4096, ge=64, le=10_000_000)
    """transitions drawn (R·b, R minibatches) to form the high-TD subset T_p"""
    high_td_p: Num = Field(0.05, gt=0.0, le=1.0)
    """p: fraction of distinct drawn transitions with largest |δ| kept as T_p"""
    ker_estimator: Literal["pooled", "per_minibatch"] = "per_minibatch"
    """how KER forms T_p: the top-p of each minibatch, averaged (the paper's), or one pool of R·b draws"""
    stage: Literal["auto", "discovery", "refinement", "schedule"] = "refinement"
    """κ's stage: fixed for the run (one criterion for every cell of a study), schedule (refinement
    from `stage_switch_round`) or auto (from the run's test success rate, which it then couples to)"""
    stage_switch_round: int = Field(0, ge=0)
    """stage = schedule: the first round diagnosed as refinement (earlier ones: discovery)"""

    def shape_text(self) -> str:
        """The round's shape in one phrase, as `fedhub up` and the monitor show it:
        "K=16 b=64 B=512", "K=16 b=64 per step ×16 B=512" with a minibatch per local step."""
        step = f" per step ×{self.local_steps}" if self.minibatches == "step" else ""
        return f"K={self.K} b={self.b}{step} B={self.budget}"

    @field_validator("stage_switch_round", mode="before")
    @classmethod
    def _unset_switch_round(cls, v):
        """null, as run dirs written before this field had a default store it (then only legal
        for a stage other than schedule, where the round is not read), reads as 0."""
        return 0 if v is None else v
    stage_threshold: Num = Field(0.3, ge=0.0, le=1.0)
    """stage = auto: test success rate at which κ switches from discovery to refinement"""
    stage_window: int = Field(3, ge=1)
    """stage = auto: evaluations in the rolling success rate that decides the stage"""
    leach_p: Num = Field(0.1, gt=0.0, le=1.0)
    """LEACH p: desired fraction of cluster heads; rotation period 1/p rounds"""
    energy_aware_leach: bool = False
    """weight the LEACH threshold by residual energy"""

    @model_validator(mode="after")
    def _diag_draws_whole_minibatches(self) -> ProtocolConfig:
        """`protocol.diag_samples` ≥ `protocol.b` (T_p is drawn as whole minibatches)."""
        if self.diag_samples < self.b:
            raise RuleError("diag_samples", f"got {self.diag_samples}, must be ≥ protocol.b = "
                            f"{self.b}")
        return self


class ReplayConfig(Section):
    """The cluster's replay buffer (one per cluster, never shared)."""

    kind: Literal[REPLAY_KINDS] = "per"
    """prioritized (proportional PER) or uniform replay"""
    capacity: int = Field(50_000, ge=1, le=100_000_000)
    """transitions kept per cluster (FIFO)"""
    alpha: Num = Field(0.6, ge=0.0, le=1.0)
    """PER α: priority exponent, P(i) ∝ (|δ_i| + eps)^α"""
    beta0: Num = Field(0.4, ge=0.0, le=1.0)
    """PER β at round 0 (importance-weight exponent)"""
    beta_final: Num = Field(1.0, ge=0.0, le=1.0)
    """PER β at the last round (annealed linearly)"""
    eps: Num = Field(1e-6, gt=0.0)
    """PER ε added to |δ| so no priority is zero"""
    insert_priority: Literal["max", "mean", "td"] = "max"
    """priority of a new transition: the buffer's max, its mean, or its own |δ| under θ_t"""
    log_experience: bool = True
    """keep a durable per-round log of every cluster's new transitions and sampled indices in
    replay/ (~35 KB per cluster and round at B=512, compressed)"""
    log_fsync: bool = True
    """fsync each experience-log append before the round counts (durable across power loss)"""

    @model_validator(mode="after")
    def _beta_anneals_up(self) -> ReplayConfig:
        """`replay.beta_final` ≥ `replay.beta0` (β is annealed upwards)."""
        if self.beta_final < self.beta0:
            raise RuleError("beta_final", f"got {self.beta_final}, must be ≥ replay.beta0 = "
                            f"{self.beta0}")
        return self


class ExploreConfig(Section):
    """ε-greedy schedule of the explorers (linear in rounds)."""

    eps_start: Num = Field(1.0, ge=0.0, le=1.0)
    """ε at round 0"""
    eps_end: Num = Field(0.2, ge=0.0, le=1.0)
    """ε after eps_decay_rounds (0.2 keeps producing the off-line data refinement learns from)"""
    eps_decay_rounds: int = Field(100, ge=1)
    """rounds over which ε falls from eps_start to eps_end"""
    eps_schedule: Literal["linear", "exponential"] = "linear"
    """ε over rounds: linear to eps_end at eps_decay_rounds, or exponential (the gap to eps_end
    shrinks to 1 % at eps_decay_rounds)"""

    @model_validator(mode="after")
    def _eps_decays(self) -> ExploreConfig:
        """`explore.eps_end` ≤ `explore.eps_start` (ε decays)."""
        if self.eps_end > self.eps_start:
            raise RuleError("eps_end", f"got {self.eps_end}, must be ≤ explore.eps_start = "
                            f"{self.eps_start}")
        return self


class EnergyConfig(Section):
    """Post-hoc energy accounting (never enters the reward)."""

    profiles: str = "default"
    """compute+radio profiles: packaged names joined by '+' (e.g. orin_nano_7w+wifi_2g4_shannon),
    'default', or a YAML file path"""
    member_to_ch_m: Num = Field(100.0, gt=0.0)
    """distance from a member UAV to its cluster head, m"""
    ch_to_server_m: Num = Field(500.0, gt=0.0)
    """distance from a cluster head to the global server, m"""
    train_model: Literal["time", "flops"] = "time"
    """E_train = time × power: each learner's measured compute time, or FLOPs / FLOP/s (deterministic)"""

    @model_validator(mode="after")
    def _profiles_exist(self, info: ValidationInfo) -> EnergyConfig:
        """`energy.profiles` names packaged profiles or a YAML file of valid profiles."""
        if not _check_env(info):
            return self
        from fedhub.protocol import energy

        try:
            energy.load_profiles(self.profiles)
        except (ValueError, OSError) as exc:
            raise RuleError("profiles", f"got {self.profiles!r}: {exc}") from None
        return self


class RuntimeConfig(Section):
    """How the actors run."""

    mode: Literal["process", "local", "ray"] = "process"
    """process: one OS process per actor; local: all in this process; ray: Ray actors (fedhub[ray])"""
    ray_address: str | None = None
    """ray: the cluster to join ('auto' or host:port); null: a local Ray instance for the run"""
    heartbeat_interval_s: Num = Field(0.5, gt=0.0, le=60.0)
    """actor heartbeat interval, s"""
    liveness: int = Field(6, ge=1, le=1000)
    """missed heartbeats before an actor is declared dead"""
    restart_intensity: int = Field(20, ge=0, le=100_000)
    """restarts allowed per actor within restart_period_s (OTP-style intensity; 0: never restart)"""
    restart_period_s: Num = Field(10.0, gt=0.0)
    """the sliding window of restart_intensity, s"""
    torch_threads: int = Field(1, ge=1, le=64)
    """torch intra-op threads per actor (1 avoids oversubscribing cores)"""
    allocator: Literal["reuse", "system"] = "reuse"
    """glibc malloc: reuse keeps freed blocks <= 32 MiB (faster, holds peak memory); system: defaults"""
    start_method: Literal["forkserver", "spawn"] = "forkserver"
    """how actor processes start (forkserver preloads torch)"""
    call_timeout_s: Num = Field(120.0, gt=0.0)
    """timeout of one actor call, s"""
    retry_attempts: int | None = Field(None, ge=0, le=100_000)
    """cap on the actors' re-sends of a call whose callee died (the server's to cluster heads, a
    head's to explorers and learners), each after its restart; null (default): no cap of its
    own — the callee's restart policy (restart_intensity in restart_period_s, given at spawn)
    decides, and the re-sends end when it gives the callee up. The driver always re-drives a
    rolled-back round while the actors come back."""
    transport: Literal["ipc", "tcp"] = "ipc"
    """how actors talk: ipc sockets in the run dir, or tcp on runtime.host"""
    host: str = "127.0.0.1"
    """address the actors bind with transport tcp"""
    curve_keys: str | None = None
    """directory of CurveZMQ keys (from `fedhub keys`) to encrypt and authenticate tcp; null: off"""

    @model_validator(mode="after")
    def _curve_needs_tcp(self) -> RuntimeConfig:
        """`runtime.curve_keys` is only used with `runtime.transport` tcp."""
        if self.curve_keys is not None and self.transport != "tcp":
            raise RuleError("curve_keys", f"got {self.curve_keys!r}, needs runtime.transport = "
                            f"'tcp' (is {self.transport!r})")
        return self


class PlacementConfig(Section):
    """Where actors go in ray mode (ignored by the other modes)."""

    strategy: Literal["pack", "spread"] = "pack"
    """pack: Ray's default (fill a node first); spread: across nodes"""
    cluster_resources: dict[str, str] = Field(default_factory=dict)
    """cluster index -> a Ray custom resource name: every actor of that cluster needs it, so the
    cluster lives on the node(s) that offer it (e.g. {'1': 'node_b'} with `ray start
    --resources`)"""
    server_resource: str | None = None
    """a Ray custom resource the global server needs (none: anywhere)"""


class LoggingConfig(Section):
    """Experiment tracking backends (optional extras), next to the run dir's own files."""

    tensorboard: bool = False
    """write TensorBoard event files under RUN_DIR/tensorboard/ (pip install fedhub[tensorboard])"""
    mlflow: bool = False
    """MLflow: not built in, a run with it true is refused before it starts (a tracking backend registered as 'mlflow' would take it)"""
    wandb: bool = False
    """log the round metrics to Weights & Biases under RUN_DIR/wandb/ (pip install 'fedhub[wandb]'; WANDB_MODE=offline keeps them local)"""


#: The DQNConfig fields the run config fills from another section (never set under `dqn:`).
DQN_DERIVED = {"local_steps": "protocol.local_steps", "target_sync_rounds": "protocol.target_sync",
               "torch_threads": "runtime.torch_threads"}


class Config(Section):
    """A whole fedhub run."""

    run: RunConfig = Field(default_factory=RunConfig)
    """run name, seed, rounds"""
    env: EnvConfig = Field(default_factory=EnvConfig)
    """environment and its parameters"""
    topology: TopologyConfig = Field(default_factory=TopologyConfig)
    """clusters, UAVs and processes"""
    protocol: ProtocolConfig = Field(default_factory=ProtocolConfig)
    """the EC-HFRL round protocol"""
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    """replay buffer per cluster"""
    dqn: DQNConfig = Field(default_factory=DQNConfig)
    """Q-network and local update"""
    explore: ExploreConfig = Field(default_factory=ExploreConfig)
    """ε-greedy exploration schedule"""
    energy: EnergyConfig = Field(default_factory=EnergyConfig)
    """energy profiles and distances"""
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    """actor runtime"""
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    """experiment tracking"""
    placement: PlacementConfig = Field(default_factory=PlacementConfig)
    """actor placement on a Ray cluster"""
    aggregation: AggregationConfig = Field(default_factory=AggregationConfig)
    """aggregation strategies and the update check"""

    @model_validator(mode="after")
    def _placement_names_clusters(self) -> Config:
        """`placement.cluster_resources` maps cluster indices 0..`topology.clusters`-1 to
        non-empty Ray resource names."""
        n = self.topology.clusters
        for key, res in self.placement.cluster_resources.items():
            if not key.isdigit() or int(key) >= n or not res:
                raise RuleError(f"placement.cluster_resources.{key}",
                                f"got {key!r}: {res!r}, need a cluster index 0..{n - 1} mapped to "
                                "a Ray custom resource name")
        return self

    @model_validator(mode="after")
    def _k_learners_fit(self) -> Config:
        """`protocol.K` ≤ `topology.uavs_per_cluster` (K distinct UAVs of the cluster) and
        `topology.learner_procs` ≤ `protocol.K` (each Learner process serves at least one)."""
        t, p = self.topology, self.protocol
        try:
            rules.check_shape(cluster_size=t.uavs_per_cluster, explorer_uavs=t.explorer_uavs,
                              explorer_procs=t.explorer_procs,
                              envs_per_explorer=t.envs_per_explorer, K=p.K,
                              learner_procs=t.learner_procs)
        except rules.ShapeError as exc:
            raise RuleError(exc.field, exc.message) from None
        return self

    @model_validator(mode="after")
    def _moments_are_averaged(self) -> Config:
        """`dqn.optimizer_state: federated` needs `dqn.optimizer: adam` (sgd keeps no state), and
        as it averages the learners' Adam moments with the weights of their models, both levels'
        strategies must average (`Strategy.averages`): a robust rule (median, trimmed mean,
        Krum) protects θ, not moments averaged beside it."""
        from fedhub.config import aggregation

        aggregation.check_moments_averaged(self)
        return self

    @model_validator(mode="after")
    def _buffer_holds_the_rounds(self) -> Config:
        """`replay.capacity` ≥ `protocol.budget` (a round's experience fits) and
        `protocol.learn_starts` ≤ `replay.capacity` (else learning never starts)."""
        r, p = self.replay, self.protocol
        if r.capacity < p.budget:
            raise RuleError("replay.capacity", f"got {r.capacity}, must be ≥ protocol.budget = "
                            f"{p.budget} (a round's experience must fit)")
        if p.learn_starts > r.capacity:
            raise RuleError("protocol.learn_starts", f"got {p.learn_starts}, must be ≤ "
                            f"replay.capacity = {r.capacity} (the buffer never holds more, so "
                            "learning would never start)")
        return self

    @model_validator(mode="after")
    def _dqn_derived_fields(self) -> Config:
        """`dqn.local_steps`, `dqn.target_sync_rounds` and `dqn.torch_threads` are taken from
        `protocol.local_steps`, `protocol.target_sync` and `runtime.torch_threads`; set those."""
        for name, source in DQN_DERIVED.items():
            section, key = source.split(".")
            want = getattr(getattr(self, section), key)
            if name in self.dqn.model_fields_set and getattr(self.dqn, name) != want:
                raise RuleError(f"dqn.{name}", f"got {getattr(self.dqn, name)!r}; it is set by "
                                f"{source} (= {want!r}): set that instead")
            setattr(self.dqn, name, want)
        return self

    @model_validator(mode="after")
    def _agents_fill_instances(self, info: ValidationInfo) -> Config:
        """A multi-agent third-party world of m agents fills m UAV slots per copy: the explorer
        UAVs per env instance (`topology.explorer_uavs` / `topology.explorer_procs` /
        `topology.envs_per_explorer`) and `protocol.eval_uavs` are multiples of m."""
        if _check_env(info):
            from fedhub.config import worlds

            worlds.check_agents_fill_instances(self)
        return self

    @model_validator(mode="after")
    def _fits_in_memory(self, info: ValidationInfo) -> Config:
        """The run's estimated memory (replay, networks, evaluation; `estimate_memory`) stays
        under half of this machine's RAM."""
        if not _check_env(info):
            return self
        est = estimate_memory(self)
        ram = machine_ram()
        if ram and est["total"] > MEMORY_FRACTION * ram:
            biggest = max(("replay.capacity", est["replay_per_cluster"] * self.topology.clusters),
                          ("dqn.hidden", est["networks"]),
                          ("protocol.eval_episodes", est["evaluation"]), key=lambda kv: kv[1])[0]
            raise RuleError(biggest, (
                f"the run needs about {gb(est['total'])} (replay {gb(est['replay_per_cluster'])}"
                f" per cluster, Q-network {est['n_params']:,} parameters, networks "
                f"{gb(est['networks'])}, evaluation {gb(est['evaluation'])}), more than "
                f"{MEMORY_FRACTION:.0%} of this machine's {gb(ram)} RAM; lower {biggest}"))
        return self


S = TypeVar("S", bound=BaseModel)


def section_of(model: type[S], value: S | dict) -> S:
    """A typed section from what crossed a process boundary (`model_dump()` output) or the model
    itself: the one place actors turn plain config data back into a model."""
    if isinstance(value, model):
        return value
    return model.model_validate(value, context={"check_env": False})


def _check_env(info: ValidationInfo) -> bool:
    return bool((info.context or {}).get("check_env", True))
