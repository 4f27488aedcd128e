"""The reliability tools from the command line: `fedhub up --chaos`, `fedhub chaos`, `fedhub verify`.

Real processes: every `fedhub up` here is a subprocess in its own session, killed with its whole
process group by the fixture's finalizer if a test fails half-way (conftest's net is the last
line). Each run that survives faults is checked through `fedhub verify`, and each fault is proved
to have happened (the `fault_injected`, `actor_died` and `actor_restarted` events).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
import support
from support import FEDHUB, ROOT, SMOKE

from fedhub import config
from fedhub.job import driver
from fedhub.journal import rundir

pytestmark = pytest.mark.fault


def _fedhub(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*FEDHUB, *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


@pytest.fixture
def start_up():
    """Start `fedhub up ...` as a subprocess (own session); killed with its group afterwards."""
    procs: list[subprocess.Popen] = []

    def start(*args: str, log: Path) -> subprocess.Popen:
        with open(log, "w") as out:
            p = subprocess.Popen([*FEDHUB, "up", *args], stdout=out, stderr=subprocess.STDOUT,
                                 cwd=ROOT, start_new_session=True)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(30)


def _wait_for_alive(run_dir: Path, proc: subprocess.Popen, role: str, timeout: float = 60.0):
    """Block until actors.json of the live supervisor shows an alive actor of `role`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "fedhub up ended before its actors were up"
        try:
            rows, _, sup_alive = rundir.read_actors(run_dir)
        except (rundir.RunDirError, FileNotFoundError):
            rows, sup_alive = [], False
        if sup_alive and any(r.get("state") == "alive" and rundir.actor_role(r)[0] == role
                             for r in rows):
            return
        time.sleep(0.1)
    raise AssertionError(f"no alive {role} in {run_dir}/actors.json within {timeout:.0f}s")


def test_up_with_chaos_finishes_and_verifies(tmp_path, start_up):
    # Prepare
    d = tmp_path / "run"
    # Execute: kills across all roles at 2 per second while the rounds run
    p = start_up("smoke", "--no-tui", "--rounds", "10", "--chaos", "kill=2/s,roles=all,seed=3",
                 "--run-dir", str(d), log=tmp_path / "up.log")
    rc = p.wait(150)
    # Assert: the same job finished, the faults happened, and its run dir is sound
    assert rc == 0, (tmp_path / "up.log").read_text()[-2000:]
    faults = support.events(d, "fault_injected")
    assert faults, "no fault was injected"
    died = {e["pid"] for e in support.events(d, "actor_died")}
    assert {f["pid"] for f in faults[:-1]} <= died  # the last may land while the system closes
    out = _fedhub("verify", str(d))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "OK" in out.stdout and "0 counted twice, 0 lost" in out.stdout


def test_chaos_command_kills_a_cluster_head_of_a_live_run(tmp_path, start_up):
    # Prepare: a live `fedhub up` with enough rounds to outlast the command
    d = tmp_path / "run"
    p = start_up("smoke", "--no-tui", "--rounds", "30", "--run-dir", str(d),
                 log=tmp_path / "up.log")
    _wait_for_alive(d, p, "cluster_head")
    # Execute: a name the run does not have (said, nothing injected), then one kill from
    # another process
    typo = _fedhub("chaos", str(d), "kill", "cluster-head-c9", timeout=60)
    out = _fedhub("chaos", str(d), "kill", "cluster_head", timeout=60)
    rc = p.wait(180)
    # Assert: the command said what it killed; the fault is an event with its source, and the
    # victim's death and restart follow it; the run finished and is sound
    # (a name the run has no actor of is a bad argument: exit 2; "no live actor" is exit 1)
    assert typo.returncode == 2 and "the run has no actor of that name" in typo.stderr, typo
    assert "cluster-head-c0" in typo.stderr  # the names it has
    assert out.returncode == 0, out.stderr
    assert "fedhub chaos: kill cluster-head-c" in out.stdout
    assert rc == 0, (tmp_path / "up.log").read_text()[-2000:]
    [fault] = support.events(d, "fault_injected")
    assert fault["source"] == "fedhub chaos" and fault["role"] == "cluster_head"
    died = [e for e in support.events(d, "actor_died") if e["pid"] == fault["pid"]]
    back = [e for e in support.events(d, "actor_restarted") if e["name"] == fault["actor"]]
    # (no order between the fault's t and the death's: two processes write them, and the
    # supervisor may record the death before `fedhub chaos` records its kill)
    assert len(died) == 1 and died[0]["name"] == fault["actor"]
    assert len(back) == 1 and back[0]["t"] >= died[0]["t"] and back[0]["pid"] != fault["pid"]
    ver = _fedhub("verify", str(d), "--json")
    assert ver.returncode == 0, ver.stdout


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished run dir (local mode: quick)."""
    d = tmp_path_factory.mktemp("finished")
    driver.train(config.load(SMOKE, ["runtime.mode=local", "run.rounds=2"]), d)
    return d


@pytest.mark.parametrize("target", ["all", "cluster-head-c0"])
def test_chaos_command_on_a_finished_run_finds_no_live_actor(finished_run, target):
    # Prepare
    before = len(rundir.read_jsonl(finished_run / rundir.EVENTS))
    # Execute
    out = _fedhub("chaos", str(finished_run), "kill", target)
    # Assert: exit 1, says why, injected nothing
    assert out.returncode == 1
    assert "no live actor" in out.stderr
    assert len(rundir.read_jsonl(finished_run / rundir.EVENTS)) == before


@pytest.mark.parametrize("args", [
    ["kill", "all", "--every", "0"],
    ["kill", "all", "--count", "0"],
    ["freeze", "all"],
    ["kill"],
])
def test_chaos_command_bad_arguments_exit_2(finished_run, args):
    out = _fedhub("chaos", str(finished_run), *args)
    assert out.returncode == 2, out.stdout + out.stderr


def test_chaos_and_verify_on_a_dir_that_is_no_run_dir_exit_2(tmp_path):
    for cmd in (["chaos", str(tmp_path), "kill", "all"], ["verify", str(tmp_path)]):
        out = _fedhub(*cmd)
        assert out.returncode == 2 and "not a run dir" in out.stderr, cmd


def test_up_with_a_bad_chaos_spec_exits_2_before_any_run_dir(tmp_path):
    d = tmp_path / "run"
    out = _fedhub("up", "smoke", "--no-tui", "--chaos", "kill=0/s", "--run-dir", str(d))
    assert out.returncode == 2 and "rate" in out.stderr
    assert not d.exists()
