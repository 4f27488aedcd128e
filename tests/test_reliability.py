"""No single point of failure: any actor of any role killed or frozen, the same run goes on.

Every test runs real OS processes (process mode) and asserts the run's invariants through
`fedhub verify` (every round once, budget exact, experience log complete and consistent with
the metrics, no transition counted twice, checkpoints loadable), and that the fault really
happened (the death and the restart are in the events). Processes are cleaned up by the
runtime's context manager even when an assertion fails, and by conftest's net.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import support
from support import SMOKE

from fedhub import config
from fedhub.job import driver
from fedhub.journal import rundir
from fedhub.tools import verify

FAST = ["runtime.mode=process", "runtime.heartbeat_interval_s=0.2", "runtime.liveness=5"]

pytestmark = pytest.mark.fault


def _assert_sound(run_dir: Path, rounds: int) -> verify.Report:
    rep = verify.verify(run_dir)
    assert rep.ok, rep.problems
    assert rep.facts["rounds"] == rounds
    assert rep.facts["transitions_lost"] == 0 and rep.facts["transitions_duplicated"] == 0
    return rep


def _died_and_back(run_dir: Path, name: str) -> tuple[list[dict], list[dict]]:
    ev = support.events(run_dir)
    return ([e for e in ev if e["kind"] == "actor_died" and e["name"] == name],
            [e for e in ev if e["kind"] == "actor_restarted" and e["name"] == name])


@pytest.mark.parametrize("victim", ["cluster-head-c0", "global-server"])
def test_stateful_role_killed_mid_round_is_restarted_in_place(tmp_path, victim):
    # Prepare: SIGKILL the victim right after round 2 was dispatched (the round is in flight)
    cfg = config.load(SMOKE, FAST)
    pids = {}

    def on_dispatch(t, system, topo):
        if t == 2:
            pids[victim] = system.pid(victim)
            system.kill(victim)

    # Execute
    summary = driver.train(cfg, tmp_path, on_dispatch=on_dispatch)
    # Assert: the same run finished every round, the victim died once and came back once ...
    assert summary["rounds"] == cfg.run.rounds and not summary["stopped"]
    died, back = _died_and_back(tmp_path, victim)
    assert [e["pid"] for e in died] == [pids[victim]] and len(back) == 1
    assert back[0]["pid"] != pids[victim]
    # ... it rebuilt its state from the run dir ...
    ev = support.events(tmp_path)
    if victim == "global-server":
        assert any(e["kind"] == "round_redriven" and e["round"] == 2 for e in ev)
    else:
        rec = [e for e in ev if e["kind"] == "cluster_head_recovered" and e["cluster"] == 0]
        assert rec and rec[0]["last_round"] >= 1
    # ... and nothing was lost or counted twice.
    _assert_sound(tmp_path, cfg.run.rounds)


def test_every_role_frozen_is_detected_and_replaced(tmp_path):
    # Prepare: SIGSTOP the global server in round 1 and a cluster head in round 3
    cfg = config.load(SMOKE, FAST)
    frozen = {}

    def on_dispatch(t, system, topo):
        name = {1: "global-server", 3: "cluster-head-c1"}.get(t)
        if name:
            frozen[name] = system.pid(name)
            os.kill(frozen[name], signal.SIGSTOP)

    # Execute
    summary = driver.train(cfg, tmp_path, on_dispatch=on_dispatch)
    # Assert: each frozen process was declared dead by the supervisor and replaced
    assert summary["rounds"] == cfg.run.rounds
    for name, pid in frozen.items():
        died, back = _died_and_back(tmp_path, name)
        assert [e["pid"] for e in died] == [pid] and len(back) == 1, name
    _assert_sound(tmp_path, cfg.run.rounds)


def test_kills_during_a_checkpoint(tmp_path):
    # Prepare: round 2 is a checkpoint round (checkpoint_every 3): when its rows are written,
    # just before the checkpoint is taken, kill a cluster head and the global server
    cfg = config.load(SMOKE, FAST)
    system_box = {}

    def on_dispatch(t, system, topo):
        system_box["s"] = system

    def on_round(rep):
        if rep.round == 2:
            for name in ("cluster-head-c1", "global-server"):
                system_box["s"].kill(name)

    # Execute
    summary = driver.train(cfg, tmp_path, on_dispatch=on_dispatch, on_round=on_round)
    # Assert: both checkpoints exist and are complete; the run is sound
    assert summary["rounds"] == cfg.run.rounds
    rep = _assert_sound(tmp_path, cfg.run.rounds)
    assert rep.facts["checkpoints"] == ["round-000002", "round-000005"]
    for name in ("cluster-head-c1", "global-server"):
        assert len(_died_and_back(tmp_path, name)[1]) == 1


def test_chaos_run_with_the_shipped_restart_policy(tmp_path):
    # Prepare: many kills across all roles, at 4 per second, with the shipped restart policy;
    # at most 12 (about what a run on an idle box meets), so that on a loaded box, where a round
    # cannot finish between two kills, the chaos ends and the run does too
    cfg = config.load(SMOKE, FAST + ["run.rounds=24", "run.checkpoint_every=8"])
    assert cfg.runtime.restart_intensity == 20 and cfg.runtime.restart_period_s == 10.0
    # Execute
    summary = driver.train(cfg, tmp_path, chaos="kill=4/s,roles=all,seed=1,after=0.5,count=12")
    # Assert: every fault is an event, each killed actor came back, and the run is sound
    assert summary["rounds"] == 24 and not summary["stopped"]
    ev = support.events(tmp_path)
    faults = [e for e in ev if e["kind"] == "fault_injected"]
    assert len(faults) >= 5
    assert len({f["role"] for f in faults}) >= 2  # roles=all reached more than one role
    restarts = [e for e in ev if e["kind"] == "actor_restarted"]
    assert len(restarts) >= len(faults) - 1  # the last may land while the system closes
    rep = _assert_sound(tmp_path, 24)
    assert rep.facts["faults_injected"] == len(faults)


def test_resume_of_a_finished_run_starts_nothing(tmp_path):
    cfg = config.load(SMOKE, ["runtime.mode=local", "run.rounds=3"])
    driver.train(cfg, tmp_path)
    before = len(support.events(tmp_path))
    out = subprocess.run([sys.executable, "-m", "fedhub", "up", "--resume", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "already finished" in out.stdout
    assert len(support.events(tmp_path)) == before  # no actor was started, nothing was written


def test_resume_skips_a_damaged_state_and_continues_from_the_checkpoint(tmp_path):
    # Prepare: a stopped run (4 of 6 rounds) whose per-round state generations are then damaged
    cfg = config.load(SMOKE, ["runtime.mode=local"])
    stop = threading.Event()
    driver.train(cfg, tmp_path, stop=stop, on_round=lambda rep: rep.round == 3 and stop.set())
    for _seq, gen in rundir.state_series(tmp_path).generations():  # every kept generation
        npz = gen / rundir.GLOBAL_NPZ
        data = bytearray(npz.read_bytes())
        data[len(data) // 2] ^= 0xFF
        npz.write_bytes(bytes(data))
    # Execute: resume
    logs = []
    summary = driver.train(cfg, tmp_path, resume=True, log=logs.append)
    # Assert: it said which file was damaged, went back to the newest complete checkpoint
    # (round 3, index 2), and finished with a sound run dir: rounds once, logs consistent
    assert any("global.npz" in m for m in logs)
    started = [e for e in support.events(tmp_path) if e["kind"] == "run_started"][-1]
    assert started["resumed_from"] in ("checkpoints/round-000002", "checkpoints/round-000003")
    assert summary["rounds"] == 6
    _assert_sound(tmp_path, 6)


def test_resume_with_no_usable_state_names_the_damage_and_exits_2(tmp_path):
    cfg = config.load(SMOKE, ["runtime.mode=local", "run.rounds=3"])
    driver.train(cfg, tmp_path)
    for d in rundir.global_folders(tmp_path):
        (d / rundir.GLOBAL_STATE).write_text("{ torn")
    (tmp_path / rundir.SUMMARY).unlink()
    out = subprocess.run([sys.executable, "-m", "fedhub", "up", "--resume", str(tmp_path),
                          "--rounds", "5"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "global.json" in out.stderr and "cannot resume" in out.stderr


def test_second_job_on_a_run_dir_in_use_exits_2_naming_the_holder(tmp_path):
    # Prepare: a job holding the run dir (the lock the driver takes)
    cfg = config.load(SMOKE, ["runtime.mode=local", "run.rounds=2"])
    driver.train(cfg, tmp_path)
    hold = subprocess.Popen([sys.executable, "-c", "import sys, time; from fedhub.journal.rundir import "
                             "RunDirLock; RunDirLock(sys.argv[1]).acquire(); print('held', "
                             "flush=True); time.sleep(120)", str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert hold.stdout.readline().strip() == "held"
        # Execute
        out = subprocess.run([sys.executable, "-m", "fedhub", "up", "--resume", str(tmp_path),
                              "--rounds", "4"], capture_output=True, text=True, timeout=120)
        # Assert
        assert out.returncode == 2 and str(hold.pid) in out.stderr
    finally:
        hold.kill()
        hold.wait(10)


def test_verify_catches_a_duplicated_transition_and_a_budget_miss(tmp_path):
    # Negative control: a sound run dir, then the metrics are made to lie
    cfg = config.load(SMOKE, ["runtime.mode=local", "run.rounds=3"])
    driver.train(cfg, tmp_path)
    assert verify.verify(tmp_path).ok
    rows = rundir.read_jsonl(tmp_path / rundir.METRICS)
    rows[0]["budget_used"] -= 1
    rows.append(dict(rows[-1]))  # a global row twice
    (tmp_path / rundir.METRICS).write_text("".join(json.dumps(r) + "\n" for r in rows))
    rep = verify.verify(tmp_path)
    assert not rep.ok
    text = " ".join(rep.problems)
    assert "budget" in text and "more than one global row" in text
    out = subprocess.run([sys.executable, "-m", "fedhub", "verify", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "BROKEN" in out.stdout


def test_verify_catches_a_transition_logged_twice(tmp_path):
    from fedhub.journal import experience, explog

    cfg = config.load(SMOKE, ["runtime.mode=local", "run.rounds=2"])
    driver.train(cfg, tmp_path)
    # Append round 0's transitions again as if they were round 5's: the same ids twice
    d = rundir.replay_dir(tmp_path, 0)
    r0 = next(experience.read_rounds(d))
    with explog.ExperienceLog(d / experience.LOG_NAME, fsync=False) as log:
        log.append(explog.COLLECTED, 1, {**r0.transitions})
    rep = verify.verify(tmp_path)
    assert not rep.ok and any("more than once" in p for p in rep.problems)
    assert np.asarray(r0.transitions["episode_id"]).size == cfg.protocol.budget


def test_giving_up_ends_the_run_cleanly_naming_the_actor(tmp_path):
    # Prepare: no restarts allowed; kill a cluster head mid-round
    cfg = config.load(SMOKE, FAST + ["runtime.restart_intensity=0"])

    def on_dispatch(t, system, topo):
        if t == 1:
            system.kill("cluster-head-c1")

    # Execute
    with pytest.raises(Exception) as e:
        driver.train(cfg, tmp_path, on_dispatch=on_dispatch)
    # Assert: the error and the run dir say which actor gave up and why; the completed rounds
    # are kept (rows and state) for --resume
    assert "cluster-head-c1" in str(e.value) and "gave up" in str(e.value)
    summary = json.loads((tmp_path / rundir.SUMMARY).read_text())
    assert summary["stopped"] and "cluster-head-c1" in summary["error"]
    gave = [x for x in support.events(tmp_path) if x["kind"] == "actor_gave_up"]
    assert [x["name"] for x in gave] == ["cluster-head-c1"] and "intensity" in gave[0]["reason"]
    assert any(x["kind"] == "run_failed" for x in support.events(tmp_path))
    assert rundir.global_round(rundir.state_series(tmp_path).newest()) == 0


@pytest.mark.parametrize("victim", ["cluster-head-c0", "learner-c1-0"])
def test_a_round_that_fails_below_the_server_is_rolled_back_and_driven_again(tmp_path, victim):
    # Prepare: no re-sends, so the death fails the call chain up to the server (a cluster head:
    # the server's call; a learner: the cluster head's call, after it logged its transitions).
    # The victim is frozen, not killed, so that the call to it is certainly pending when the
    # supervisor kills it (a killed actor may be back before the call is sent).
    cfg = config.load(SMOKE, FAST + ["runtime.retry_attempts=0"])

    def on_dispatch(t, system, topo):
        if t == 2:
            os.kill(system.pid(victim), signal.SIGSTOP)

    # Execute
    summary = driver.train(cfg, tmp_path, on_dispatch=on_dispatch)
    # Assert: the driver asked for round 2 again; the run is whole and nothing counted twice
    assert summary["rounds"] == cfg.run.rounds
    ev = support.events(tmp_path)
    assert any(e["kind"] == "round_redriven" and e["round"] == 2 and victim in e["reason"]
               for e in ev)
    if victim.startswith("learner"):  # the cluster head reused what it had logged
        assert any(e["kind"] == "experience_reused" and e["cluster"] == 1 for e in ev)
    _assert_sound(tmp_path, cfg.run.rounds)
