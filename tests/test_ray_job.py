"""Ray mode as a job: a run with no Ray address starts its own local Ray instance, gives the
same metrics as local mode for the same seed and stops Ray at the end; `--mode ray` without Ray
installed exits 2; the placement section. (The runtime API on Ray actors: tests/test_ray.py,
which shares one Ray instance between its tests: a run here must find none running.)
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
import ray
from support import ROOT, SMOKE

from fedhub import config
from fedhub.job import driver
from fedhub.runtime import ray_backend

VOLATILE = {"t", "round_time_s"}


def _rows(run_dir: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k not in VOLATILE}
            for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_ray_mode_gives_the_same_metrics_as_local_mode(tmp_path, smoke_run):
    # Prepare: no ray address, so the run starts its own local Ray instance.
    assert not ray.is_initialized()
    cfg = config.load(SMOKE, ["runtime.mode=ray"])
    idle = []  # Ray workers started ahead that no actor uses (fedhub's own instance has none)

    def on_round(rep):
        if rep.round == 1:
            idle.extend(p.name() for p in psutil.Process().children(recursive=True)
                        if p.name().startswith("ray::IDLE"))

    # Execute
    summary = driver.train(cfg, tmp_path, on_round=on_round)
    # Assert: identical rows (wall-clock fields aside), and Ray was stopped at the end.
    assert summary["rounds"] == cfg.run.rounds and summary["mode"] == "ray"
    assert _rows(tmp_path) == _rows(smoke_run) and len(_rows(tmp_path)) > 0
    assert not ray.is_initialized()
    assert idle == [] and not set(ray_backend.RAY_ENV) & set(os.environ)
    started = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert {e["name"] for e in started if e["kind"] == "actor_started"} >= {
        "global-server", "cluster-head-c0", "cluster-head-c1", "explorer-c0-0", "learner-c1-1"}


def test_mode_ray_without_ray_installed_exits_2(tmp_path):
    # Prepare: a `ray` package that cannot be imported shadows the real one.
    fake = tmp_path / "fake"
    (fake / "ray").mkdir(parents=True)
    (fake / "ray" / "__init__.py").write_text("raise ImportError('No module named ray')\n")
    env = {**os.environ, "PYTHONPATH": str(fake)}
    # Execute
    p = subprocess.run([sys.executable, "-m", "fedhub", "up", str(SMOKE), "--mode", "ray",
                        "--no-tui", "--run-dir", str(tmp_path / "run")], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    # Assert: exit 2, the install command, no run dir left behind.
    assert p.returncode == 2, p.stderr
    assert "pip install 'fedhub[ray]'" in p.stderr
    assert not (tmp_path / "run").exists()


def test_placement_section_is_checked_and_reaches_spawn():
    from fedhub.actors import topology

    # Prepare
    cfg = config.load(SMOKE, ['placement.cluster_resources={"1": node_b}',
                              "placement.strategy=spread", "placement.server_resource=node_a"])
    d = cfg  # the typed config, as topology.build passes it

    class _Ray:
        mode = "ray"

    class _Proc:
        mode = "process"

    # Execute / Assert: cluster 1 needs node_b, cluster 0 nothing, the server node_a ...
    assert topology.placement(_Ray(), d, 1) == {"scheduling": "spread",
                                                 "resources": {"node_b": topology.RESOURCE_SHARE}}
    assert topology.placement(_Ray(), d, 0) == {"scheduling": "spread"}
    assert topology.placement(_Ray(), d, None)["resources"] == {"node_a": topology.RESOURCE_SHARE}
    # ... other modes get no placement options, and a cluster that does not exist is an error.
    assert topology.placement(_Proc(), d, 1) == {}
    with pytest.raises(config.ConfigError, match="placement.cluster_resources.5"):
        config.load(SMOKE, ['placement.cluster_resources={"5": node_b}'])
