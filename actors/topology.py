"""The builder: spawns every actor of a run from its config, then connects them by handles.

Spawning and wiring live here, not in the actors (Acme's builder/components split). The env's
dimensions come from the config (`world_spec`), peers get each other's handles as constructor
arguments, and where the mode can make handles before the actors run every actor starts at once
(`build`).

Names: `explorer-c<c>-<i>`, `learner-c<c>-<i>`, `cluster-head-c<c>`, `global-server`; labels
carry `role` and `cluster` into actors.json.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fedhub.actors.cluster_head import ClusterHead
from fedhub.actors.explorer import Explorer
from fedhub.actors.global_server import GlobalServer
from fedhub.actors.learner import Learner
from fedhub.protocol import rules

#: The four role classes; their modules are what the forkserver preloads (derived, not retyped).
ROLES = (Explorer, Learner, ClusterHead, GlobalServer)


def role_modules() -> tuple[str, ...]:
    """Import paths of the role classes' modules (`fedhub.actors.<role>`)."""
    return tuple(cls.__module__ for cls in ROLES)


@dataclass
class Topology:
    """Handles of a running system, by role (lists are per cluster)."""

    global_server: object
    cluster_heads: list
    explorers: list[list] = field(default_factory=list)
    learners: list[list] = field(default_factory=list)
    spec: dict = field(default_factory=dict)

    def names(self) -> dict[str, list[str]]:
        """Actor names by role."""
        return {"global_server": [self.global_server.name],
                "cluster_head": [h.name for h in self.cluster_heads],
                "explorer": [h.name for hs in self.explorers for h in hs],
                "learner": [h.name for hs in self.learners for h in hs]}


def explorer_name(c: int, i: int) -> str:
    return f"explorer-c{c}-{i}"


def learner_name(c: int, i: int) -> str:
    return f"learner-c{c}-{i}"


#: How much of a node's custom resource one actor takes: any number of actors fit on the node.
RESOURCE_SHARE = 0.001


def placement(system, cfg, cluster: int | None) -> dict:
    """Spawn options that place cluster `cluster`'s actors (None: the global server), from the
    config's `placement:` section; ray mode only (other modes: none)."""
    if getattr(system, "mode", "") != "ray":
        return {}
    pl = cfg.placement
    out: dict = {"scheduling": pl.strategy}
    res = (pl.cluster_resources or {}).get(str(cluster)) if cluster is not None else pl.server_resource
    if res:
        out["resources"] = {res: RESOURCE_SHARE}
    return out


def build(system, cfg, run_dir: str | None) -> Topology:
    """Spawn the whole topology of `cfg` (a `fedhub.config.Config`, or its `model_dump()`) on
    `system` and connect it. Sections cross to the actors as `model_dump()` plain data and each
    constructor rebuilds its model (`config.section_of`): the codec carries no pickle.

    Where the mode knows an actor's address before it runs (`System.handle_ahead`: ipc, local,
    ray), every actor starts in one `spawn_all`, with its peers' handles as constructor
    arguments (no constructor calls a peer); otherwise (tcp) in three groups: explorers and
    learners, the cluster heads, the server."""
    from fedhub import config
    from fedhub import runtime as rt

    cfg = config.section_of(config.Config, cfg)
    rtc = cfg.runtime
    restart = rt.Restart(intensity=rtc.restart_intensity, period=rtc.restart_period_s)
    clusters = range(cfg.topology.clusters)
    spec = world_spec(cfg)
    starter = _Starter(system)
    n_exp = cfg.topology.explorer_procs
    exp_reqs = [r for c in clusters for r in explorer_requests(system, cfg, c, restart)]
    pool_reqs, layout = learner_requests(system, cfg, spec=spec, restart=restart)
    started = iter(starter.start([*exp_reqs, *pool_reqs]))
    explorers = [[next(started) for _ in range(n_exp)] for _ in clusters]
    pool = [next(started) for _ in pool_reqs]
    learners = [[pool[i] for i in order] for order in layout]
    # The cluster heads and the server hold the run's state (replay, θ). They rebuild it from the
    # run dir in their constructors (experience log; per-round commit), so they are restarted in
    # place like the others, and get their peers' handles as constructor arguments (a restart
    # reruns the constructor with them). Without a run dir (or with the experience log off) a
    # restart would lose that state: then they are never restarted and their death ends the run.
    durable = run_dir is not None and cfg.replay.log_experience
    stateful = restart if durable else rt.Restart(intensity=0)
    heads = starter.start([cluster_head_request(system, cfg, cluster=c, spec=spec,
                                                run_dir=run_dir, explorers=explorers[c],
                                                learners=learners[c], restart=stateful)
                           for c in clusters])
    server, = starter.start([global_server_request(system, cfg, spec=spec, cluster_heads=heads,
                                                   run_dir=run_dir, restart=stateful)])
    starter.finish()
    return Topology(server, heads, explorers, learners, spec)


class _Starter:
    """Starts groups of actors: queued, with handles made ahead, while the mode can make them;
    a group whose handles it cannot make first starts what is queued, then itself."""

    def __init__(self, system):
        self.system, self.queued = system, []

    def start(self, requests: list[dict]) -> list:
        ahead = [self.system.handle_ahead(r["cls"], r["name"]) for r in requests]
        if all(h is not None for h in ahead):
            self.queued.extend(requests)
            return ahead
        self.finish()
        return self.system.spawn_all(requests)

    def finish(self) -> None:
        """Start everything queued, all at once; `SpawnError` names the first that failed."""
        queued, self.queued = self.queued, []
        if queued:
            self.system.spawn_all(queued)


def world_spec(cfg) -> dict:
    """The world's spec as every Explorer of `cfg` reports it (`Explorer.spec`), computed here
    from the config: one env of an explorer's shape, built and dropped."""
    from fedhub import envs
    from fedhub.actors.explorer import spec_of

    top = cfg.topology
    n_envs = top.envs_per_explorer
    vec = envs.make_vec(cfg.env.name, n_envs=n_envs,
                        n_uavs=rules.uavs_per_env(top.explorer_uavs, top.explorer_procs, n_envs),
                        seed=int(cfg.run.seed), world=cfg.env.world_options(), **cfg.env.params)
    try:
        return spec_of(vec)
    finally:
        close = getattr(vec, "close", None)
        if callable(close):
            close()


def explorer_requests(system, cfg, cluster: int, restart) -> list[dict]:
    """`spawn` arguments of cluster `cluster`'s Explorers (for `system.spawn_all`)."""
    top = cfg.topology
    n_envs = top.envs_per_explorer
    uavs_per_env = rules.uavs_per_env(top.explorer_uavs, top.explorer_procs, n_envs)
    return [dict(cls=Explorer, name=explorer_name(cluster, i),
                 args=(cfg.env.name, dict(cfg.env.params), n_envs, uavs_per_env, cfg.run.seed,
                       cluster * top.explorer_procs + i, cfg.dqn.n_step, cfg.dqn.gamma,
                       cfg.env.world_options()),
                 restart=restart, labels={"role": "explorer", "cluster": str(cluster)},
                 **placement(system, cfg, cluster))
            for i in range(top.explorer_procs)]


def learner_requests(system, cfg, *, spec: dict, restart) -> tuple[list[dict], list[list[int]]]:
    """`spawn` arguments of every Learner process, and per cluster the order it calls them in
    (indices into the requests): its own `learner_procs`, or the one shared pool
    (`learner_pool`) rotated per cluster."""
    from fedhub import config

    top = cfg.topology
    dqn = config.to_dict(cfg)["dqn"]

    def learner(name: str, cluster: int | None) -> dict:
        return dict(cls=Learner, name=name, args=(spec["obs_dim"], spec["n_actions"], dqn),
                    restart=restart,
                    labels={"role": "learner",
                            "cluster": "pool" if cluster is None else str(cluster)},
                    **placement(system, cfg, cluster))

    if top.learner_pool:
        members = list(range(top.learner_pool))
        return ([learner(f"learner-pool-{i}", None) for i in members],
                [rules.rotated(members, c) for c in range(top.clusters)])
    n = top.learner_procs
    return ([learner(learner_name(c, i), c) for c in range(top.clusters) for i in range(n)],
            [[c * n + i for i in range(n)] for c in range(top.clusters)])


def cluster_head_request(system, cfg, *, cluster: int, spec: dict, run_dir: str | None,
                         explorers: list, learners: list, restart) -> dict:
    """`spawn` arguments of cluster `cluster`'s head (for `system.spawn_all`)."""
    from fedhub import config

    return dict(cls=ClusterHead, name=f"cluster-head-c{cluster}",
                args=(cluster, config.to_dict(cfg), spec, run_dir, explorers, learners),
                restart=restart, labels={"role": "cluster_head", "cluster": str(cluster)},
                **placement(system, cfg, cluster))


def global_server_request(system, cfg, *, spec: dict, cluster_heads: list, run_dir: str | None,
                          restart) -> dict:
    """`spawn` arguments of the global server (for `system.spawn_all`)."""
    from fedhub import config

    return dict(cls=GlobalServer, name="global-server",
                args=(config.to_dict(cfg), spec, cluster_heads, run_dir),
                restart=restart, labels={"role": "global_server", "cluster": ""},
                **placement(system, cfg, None))
