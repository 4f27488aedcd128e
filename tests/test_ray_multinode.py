"""Two Ray nodes on this machine: cluster 1 placed on the second node by a custom resource, its
explorer, learner and cluster head killed there mid-run, and the run still finishes every round
with the budget exact and nothing lost or counted twice (`fedhub verify`).

The test starts both nodes itself (`ray start --block`, each in its own session) and stops
only those processes: their process groups and every descendant, by pid (never `ray stop`).
The cluster head rebuilds its buffer from its experience log when Ray restarts it, as in
process mode.
"""

import json
import os
import signal
import subprocess
import sys
import tempfile

import psutil
import pytest
from support import SMOKE, free_port, stop_node_groups

from fedhub import config
from fedhub.job import driver
from fedhub.journal import experience

#: `ray start` run by this interpreter, as in test_sweep_ray.py: the `ray` script's shebang may
#: name another venv's Python (a venv copied from another checkout), whose nodes would then
#: import that checkout's code.
RAY = [sys.executable, "-c", "import sys; from ray.scripts.scripts import main; sys.exit(main())"]

pytestmark = [pytest.mark.slow, pytest.mark.fault]


@pytest.fixture
def two_nodes(tmp_path):
    """A Ray head (1 CPU, custom resource `node_a`) and a second node offering `node_b`."""
    import ray

    # Ray's unix socket paths must stay short: a temp dir right under /tmp, removed after.
    temp = tempfile.mkdtemp(prefix="fhray-")
    port = free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", f"--temp-dir={temp}",
              "--disable-usage-stats", "--block"]
    procs: list[subprocess.Popen] = []

    def start(*args: str, log: str) -> None:
        procs.append(subprocess.Popen([*RAY, "start", *args, *common], start_new_session=True,
                                      stdout=open(tmp_path / log, "w"),  # noqa: SIM115
                                      stderr=subprocess.STDOUT, env=env))

    try:
        start("--head", f"--port={port}", "--include-dashboard=false",
              '--resources={"node_a": 8}', log="head.log")
        address = f"127.0.0.1:{port}"
        start(f"--address={address}", '--resources={"node_b": 8}', log="node_b.log")
        # Wait (with a deadline) until both nodes are registered, through a probe driver.
        probe = subprocess.run(
            [sys.executable, "-c", "import ray, sys, time\n"
             f"ray.init(address={address!r}, log_to_driver=False)\n"
             "end = time.time() + 90\n"
             "while time.time() < end:\n"
             "    nodes = [n for n in ray.nodes() if n['Alive']]\n"
             "    if len(nodes) == 2 and any(n['Resources'].get('node_b') for n in nodes):\n"
             "        sys.exit(0)\n"
             "    time.sleep(0.3)\n"
             "sys.exit(1)\n"], env=env, timeout=150, capture_output=True, text=True)
        assert probe.returncode == 0, f"the two Ray nodes did not come up: {probe.stderr[-2000:]}"
        assert not ray.is_initialized()
        yield address
    finally:
        stop_node_groups(procs)
        import shutil

        shutil.rmtree(temp, ignore_errors=True)


def test_clusters_on_two_nodes_survive_killed_actors_on_the_second(two_nodes, tmp_path):
    # Prepare: cluster 1 needs `node_b` (only the second node offers it); cluster 0 and the
    # global server need `node_a` (the head's).
    cfg = config.load(SMOKE, ["runtime.mode=ray", f"runtime.ray_address={two_nodes}",
                              "runtime.heartbeat_interval_s=0.2",
                              'placement.cluster_resources={"0": node_a, "1": node_b}',
                              "placement.server_resource=node_a"])
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    killed: dict[str, int] = {}
    table: dict[str, dict] = {}

    def on_dispatch(t, system, topo):
        if t == 2:  # round 2 is in flight: kill cluster 1's actors on the second node, by pid
            table.update({r["name"]: r for r in system.actors()})
            for name in ("explorer-c1-0", "learner-c1-0", "cluster-head-c1"):
                killed[name] = table[name]["pid"]
                os.kill(table[name]["pid"], signal.SIGKILL)

    # Execute
    summary = driver.train(cfg, run_dir, on_dispatch=on_dispatch)

    # Assert: placement: each cluster's actors together, cluster 1 on the other node ...
    nodes = {name: row["node"] for name, row in table.items()}
    c1 = {nodes[n] for n in nodes if n.endswith("-c1") or "-c1-" in n}
    assert len(c1) == 1 and nodes["global-server"] not in c1
    assert nodes["cluster-head-c0"] == nodes["explorer-c0-0"] == nodes["global-server"]
    # ... the kills happened, were seen and restarted on the second node again ...
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text()
              .splitlines()]
    for name, pid in killed.items():
        died = [e for e in events if e["kind"] == "actor_died" and e["name"] == name]
        back = [e for e in events if e["kind"] == "actor_restarted" and e["name"] == name]
        assert [e["pid"] for e in died] == [pid], (name, died)
        assert len(back) == 1 and back[0]["pid"] != pid and back[0]["node"] in c1
        assert not psutil.pid_exists(pid)
    # ... and nothing was lost or counted twice: every round, exactly B new distinct transitions.
    assert summary["rounds"] == cfg.run.rounds and not summary["stopped"]
    rows = [r for r in map(json.loads,
                           (run_dir / "metrics.jsonl").read_text().splitlines())
            if r["kind"] == "cluster"]
    assert len(rows) == cfg.run.rounds * cfg.topology.clusters
    assert [r["budget_used"] for r in rows] == [cfg.protocol.budget] * len(rows)
    for r in rows:
        assert r["buffer_size"] == (r["round"] + 1) * cfg.protocol.budget
        log = experience.load_round(run_dir / "replay" / f"c{r['cluster']}", r["round"])
        keys = set(zip(log["tr/episode_id"].tolist(), log["tr/t"].tolist(),
                       log["tr/slot"].tolist(), strict=True))
        assert len(keys) == cfg.protocol.budget
        assert len(set(r["active_learners"])) == cfg.protocol.K and r["ucr"] is not None
    from fedhub.tools import verify

    rep = verify.verify(run_dir)
    assert rep.ok and rep.facts["transitions_duplicated"] == 0, rep.problems
