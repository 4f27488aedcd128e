"""`fedhub sweep --engine ray` on a two-node Ray cluster started on this machine, whose second
node runs from another working directory with its own temp and scratch dirs: the trials get the
code and configs from the driver (runtime_env), run on both nodes, and come back into the sweep
dir; a second run resumes (nothing to do).

The test starts both nodes itself (`ray start --block`, each in its own session) and stops only
those processes (their process groups and every descendant, by pid; never `ray stop`).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml
from support import free_port, stop_node_groups

from fedhub import cli

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
#: `ray start` run by this interpreter (the `ray` script's own shebang may name another venv).
RAY = [sys.executable, "-c", "import sys; from ray.scripts.scripts import main; sys.exit(main())"]

pytestmark = pytest.mark.slow


def start_two_nodes(work: Path, log_dir: Path):
    """(address, procs, node dirs): a head and a second node, one CPU each, each started from
    its own working directory with its own Ray temp dir and sweep scratch dir."""
    port = free_port()
    procs: list[subprocess.Popen] = []
    nodes = {}
    for name in ("head", "second"):
        # Ray's unix socket paths must stay short: temp dirs right under /tmp.
        d = {"cwd": work / name, "temp": Path(tempfile.mkdtemp(prefix=f"fhs{name[0]}-")),
             "scratch": work / name / "scratch"}
        d["scratch"].mkdir(parents=True)
        nodes[name] = d
    try:
        for name, extra in (("head", ["--head", f"--port={port}", "--include-dashboard=false"]),
                            ("second", [f"--address=127.0.0.1:{port}"])):
            d = nodes[name]
            env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0",
                   "FEDHUB_SWEEP_SCRATCH": str(d["scratch"])}
            procs.append(subprocess.Popen(
                [*RAY, "start", *extra, "--node-ip-address=127.0.0.1", "--num-cpus=1",
                 f"--temp-dir={d['temp']}", "--disable-usage-stats", "--block"],
                cwd=d["cwd"], start_new_session=True, env=env,
                stdout=open(log_dir / f"{name}.log", "w"),  # noqa: SIM115
                stderr=subprocess.STDOUT))
        address = f"127.0.0.1:{port}"
        probe = subprocess.run(
            [sys.executable, "-c", "import ray, sys, time\n"
             f"ray.init(address={address!r}, log_to_driver=False)\n"
             "end = time.time() + 120\n"
             "while time.time() < end:\n"
             "    if len([n for n in ray.nodes() if n['Alive']]) == 2:\n"
             "        sys.exit(0)\n"
             "    time.sleep(0.3)\n"
             "sys.exit(1)\n"], timeout=180, capture_output=True, text=True,
            env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
        assert probe.returncode == 0, f"the two Ray nodes did not come up: {probe.stderr[-2000:]}"
    except BaseException:
        stop_node_groups(procs)
        for d in nodes.values():
            shutil.rmtree(d["temp"], ignore_errors=True)
        raise
    return address, procs, nodes


@pytest.fixture
def two_nodes(tmp_path):
    address, procs, nodes = start_two_nodes(tmp_path / "nodes", tmp_path)
    try:
        yield address, nodes
    finally:
        stop_node_groups(procs)
        for d in nodes.values():
            shutil.rmtree(d["temp"], ignore_errors=True)


def test_a_sweep_runs_on_two_nodes_with_the_code_shipped(two_nodes, tmp_path, capsys):
    import ray

    # Prepare: a base config that lives only in the driver's folder
    address, nodes = two_nodes
    cfgs = tmp_path / "driver_only"
    cfgs.mkdir()
    (cfgs / "tiny.yaml").write_text(SMOKE.read_text())
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({
        "name": "ray2", "base": str(cfgs / "tiny.yaml"),
        "set": {"run.rounds": 3, "protocol.eval_every": 3, "protocol.diag_every": 3,
                "replay.log_experience": False},
        "grid": {"protocol.b": [8, 16]}, "seeds": [0]}))
    out = tmp_path / "out"
    argv = ["sweep", str(spec), "--out", str(out), "--engine", "ray", "--ray-address", address,
            "--no-progress", "--trial-timeout", "900", "--trial-memory-mb", "1000"]
    # Execute
    try:
        rc = cli.main(argv)
    finally:
        ray.shutdown()
    # Assert: both trials finished, one on each node, importing the shipped package
    assert rc == 0, capsys.readouterr()
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert sorted(r["protocol.b"] for r in rows) == ["16", "8"]
    results = [json.loads((out / "trials" / r["trial"] / "result.json").read_text()) for r in rows]
    assert len({res["node"] for res in results}) == 2, [res["node"] for res in results]
    for res in results:
        assert not Path(res["code"]).is_relative_to(ROOT), res["code"]
        assert Path(res["code"]).parent == Path(res["cwd"])  # the job's shipped working_dir
    # ... their run dirs came back (without the replay logs), the nodes' scratch is clean ...
    for r in rows:
        rd = out / "trials" / r["trial"]
        assert (rd / "summary.json").is_file() and (rd / "metrics.jsonl").is_file()
        assert not (rd / "replay").exists()
    for d in nodes.values():
        assert not any(d["scratch"].glob("fedhub-sweep-*/*")), list(d["scratch"].rglob("*"))
    # ... and a restarted driver finds nothing left to run.
    capsys.readouterr()
    try:
        assert cli.main(argv) == 0
    finally:
        ray.shutdown()
    assert "all 2 trials finished" in capsys.readouterr().out
