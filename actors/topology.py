"""The builder: spawns every actor of a run from its config, then connects them by handles.

Spawning and wiring live here, not in the actors (Acme's builder/components split). Order:
explorers and learners first (one probe explorer tells the env's dimensions), then the cluster
heads and the global server; only when everything is up are the handles passed down
(`ClusterHead.connect`, `GlobalServer.connect`).

Names: `explorer-c<c>-<i>`, `learner-c<c>-<i>`, `cluster-head-c<c>`, `global-server`; labels
carry `role` and `cluster` into actors.json.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fedhub.actors.cluster_head import ClusterHead
from fedhub.actors.explorer import Explorer
from fedhub.actors.global_server import GlobalServer
from fedhub.actors.learner import Learner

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


def build(system, cfg: dict, run_dir: str | None, timeout: float = 120.0) -> Topology:
    """Spawn the whole topology of `cfg` (a `config.to_dict` mapping) on `system` and connect it."""
    from fedhub import runtime as rt

    top, rtc = cfg["topology"], cfg["runtime"]
    restart = rt.Restart(max_restarts=int(rtc["max_restarts"]))
    n_clusters = int(top["clusters"])
    n_exp = int(top["explorer_procs"])
    per_proc = int(top["explorer_uavs"]) // n_exp
    n_envs = int(top["envs_per_explorer"])
    uavs_per_env = per_proc // n_envs
    seed = int(cfg["run"]["seed"])
    env_name, env_params = cfg["env"]["name"], dict(cfg["env"]["params"])

    explorers: list[list] = []
    for c in range(n_clusters):
        row = []
        for i in range(n_exp):
            uid = c * n_exp + i
            row.append(system.spawn(Explorer, name=explorer_name(c, i),
                                    args=(env_name, env_params, n_envs, uavs_per_env, seed, uid,
                                          int(cfg["dqn"].get("n_step", 1)), float(cfg["dqn"]["gamma"])),
                                    restart=restart, labels={"role": "explorer", "cluster": str(c)}))
        explorers.append(row)
    spec = rt.get(explorers[0][0].spec.remote(), timeout=timeout)

    learners: list[list] = []
    for c in range(n_clusters):
        learners.append([
            system.spawn(Learner, name=learner_name(c, i),
                         args=(spec["obs_dim"], spec["n_actions"], cfg["dqn"],
                               int(cfg["protocol"]["local_steps"]), int(rtc["torch_threads"])),
                         restart=restart, labels={"role": "learner", "cluster": str(c)})
            for i in range(int(top["learner_procs"]))])
    # The cluster heads and the server hold the run's state (replay, θ): a restart would lose it,
    # so they are not restarted; the driver resumes from the last checkpoint instead.
    no_restart = rt.Restart(max_restarts=0)
    heads = [system.spawn(ClusterHead, name=f"cluster-head-c{c}", args=(c, cfg, spec, run_dir),
                          restart=no_restart, labels={"role": "cluster_head", "cluster": str(c)})
             for c in range(n_clusters)]
    server = system.spawn(GlobalServer, name="global-server", args=(cfg, spec), restart=no_restart,
                          labels={"role": "global_server", "cluster": ""})
    rt.get([h.connect.remote(explorers[c], learners[c]) for c, h in enumerate(heads)], timeout=timeout)
    rt.get(server.connect.remote(heads), timeout=timeout)
    return Topology(server, heads, explorers, learners, spec)
