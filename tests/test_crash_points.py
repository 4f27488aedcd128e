"""Exactly once at every crash point, damage named and contained, rewinds replayed, requests fenced.

The in-suite part of the crash-point suite (`fedhub.tools.crashpoints`; the whole enumeration,
every point of every durable write in both modes, is `ops/crash_points.py`): small jobs killed
at one step of a durable write each (by `os._exit` from the hook, or a SIGKILL from outside),
then recovered (in place, or `--resume` when the driver died) and verified: 0 lost, 0 twice.
Then the negative controls of `fedhub verify` (a run dir damaged in each way: BROKEN, named).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fedhub import config
from fedhub.job import driver
from fedhub.journal import experience, explog, generations, rundir
from fedhub.tools import crashpoints, verify

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"

pytestmark = pytest.mark.fault


def _events(d: Path) -> list[dict]:
    return [json.loads(x) for x in (d / rundir.EVENTS).read_text().splitlines() if x.strip()]


# ---- the crash points, system level -------------------------------------------------------------

CASES = [  # (mode, point, occurrence, action): one per durable thing, both ways of killing
    ("local", "state/rename", 2, "exit"),
    ("local", "explog/write header committed", 3, "sigkill"),
    ("local", "checkpoint/rename", 1, "sigkill"),
    ("local", "meta/rename", 2, "exit"),          # summary.json, the run's last write
    ("local", "run-id/write", 1, "sigkill"),      # the run's id, its first durable write
    ("local", "rows/cluster rows", 2, "sigkill"),  # a round's rows in part, its global row not
    ("local", "rows/diagnostics", 3, "exit"),
    ("process", "state/write global.npz", 2, "sigkill"),   # the server, restarted in place
    ("process", "explog/write payload collected", 2, "exit"),  # a cluster head, in place
]


@pytest.mark.parametrize(("mode", "point", "nth", "action"), CASES,
                         ids=[f"{m}-{a}-{p}" for m, p, _n, a in CASES])
def test_a_run_killed_at_a_crash_point_finishes_with_nothing_lost_or_twice(tmp_path, mode, point,
                                                                          nth, action):
    # Prepare
    cfg = crashpoints.job_config(SMOKE, mode)
    # Execute: the writer killed at the point; recovery; verify
    out = crashpoints.run_point(cfg, tmp_path, point, nth, action)
    # Assert: the kill happened there, and the run (or its resume) is whole
    assert out.fired and out.killed_pid is not None, out
    assert out.resumed == (mode == "local"), out  # in process mode the writer is an actor
    assert out.problems == [] and out.rounds == cfg.run.rounds, out
    assert out.transitions_lost == 0 and out.transitions_duplicated == 0, out
    assert out.ok


# ---- a finished small run to damage ---------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A local 4-round smoke run (checkpoints, and snapshots, after rounds 2 and 4)."""
    d = tmp_path_factory.mktemp("finished") / "run"
    d.mkdir()
    cfg = crashpoints.job_config(SMOKE, "local")
    driver.train(cfg, d)
    rep = verify.verify(d)
    assert rep.ok, rep.problems
    return d, cfg


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst, symlinks=True)
    (dst / rundir.LOCK).unlink(missing_ok=True)
    return dst


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


def _log(d: Path, c: int = 0) -> Path:
    return rundir.replay_dir(d, c) / experience.LOG_NAME


def test_a_rewind_of_two_rounds_replays_the_logged_rounds_and_appends_nothing(finished_run, tmp_path):
    # Prepare: the server's per-round states damaged and the final checkpoint gone, so the
    # newest complete state is the checkpoint of round 2 while the logs hold rounds 1-4
    import shutil

    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    for _s, g in rundir.state_series(d).generations():
        _flip(g / rundir.GLOBAL_NPZ, 100)
    shutil.rmtree(rundir.checkpoint_dir(d, cfg.run.rounds - 1))
    (d / rundir.SUMMARY).unlink()
    assert rundir.global_round(rundir.newest_global(d)) == 1
    sizes = {c: _log(d, c).stat().st_size for c in range(cfg.topology.clusters)}
    # Execute
    summary = driver.train(cfg, d, resume=True)
    # Assert: rounds 3-4 were rebuilt from the logs (reused, not flown) and nothing was appended
    assert summary["rounds"] == cfg.run.rounds
    assert {c: _log(d, c).stat().st_size for c in sizes} == sizes
    reused = {(e["cluster"], e["round"]) for e in _events(d) if e["kind"] == "experience_reused"}
    assert reused >= {(c, t) for c in sizes for t in (2, 3)}
    # (the damaged state generations are named by verify; the run itself is whole)
    rep = verify.verify(d)
    assert rep.facts["transitions_duplicated"] == 0 and rep.facts["transitions_lost"] == 0
    assert all("global.npz: checksum differs" in p for p in rep.problems), rep.problems


def test_a_damaged_record_mid_log_is_named_contained_and_the_resume_finishes(finished_run, tmp_path):
    # Prepare: a byte of round 1's collected payload of cluster 0 flipped (a snapshot of round 1
    # exists, so the buffer loses nothing)
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    recs, _dmg, _torn = explog.read_log(_log(d))
    bad = next(r for r in recs if r.kind == explog.COLLECTED and r.round == 1)
    _flip(_log(d), bad.offset + 200)
    # Execute: verify, then a resume that trains two rounds more
    before = verify.verify(d)
    cfg6 = config.load(SMOKE, [*crashpoints.DEFAULT_OVERRIDES, "runtime.mode=local", "run.rounds=6"])
    summary = driver.train(cfg6, d, resume=True)
    after = verify.verify(d)
    # Assert: named (file, byte offset, round), never hidden; every later round kept; the run went on
    msg = f"damaged record at byte {bad.offset}, round 1 (collected record)"
    assert not before.ok and any(msg in p and "experience.log" in p for p in before.problems)
    assert summary["rounds"] == 6
    ev = [e for e in _events(d) if e["kind"] == "log_damaged"]
    assert ev and ev[0]["cluster"] == 0 and ev[0]["lost_rounds"] == []  # the snapshot held round 1
    assert any(msg in p for p in after.problems)
    assert after.facts["transitions_lost"] == cfg.protocol.budget  # round 1 of c0 in the log
    assert after.facts["rounds"] == 6 and after.facts["damaged_records"] == 1


@pytest.mark.parametrize("where", ["last commit header", "file magic"])
def test_a_damaged_last_commit_or_file_magic_is_named_and_the_resume_finishes(finished_run, tmp_path,
                                                                              where):
    # Prepare: the header of cluster 0's last commit (a round the server completed) flipped, or
    # a byte of its log's file magic
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    if where == "file magic":
        _flip(_log(d), 3)
        msg = "the file magic is damaged"
    else:
        recs, _dmg, _torn = explog.read_log(_log(d))
        last = max((r for r in recs if r.kind == explog.COMMITTED), key=lambda r: r.round)
        _flip(_log(d), last.offset + 29)
        msg = f"round {last.round} (committed record), its header is damaged"
    # Execute
    before = verify.verify(d)
    cfg6 = config.load(SMOKE, [*crashpoints.DEFAULT_OVERRIDES, "runtime.mode=local", "run.rounds=6"])
    summary = driver.train(cfg6, d, resume=True)
    after = verify.verify(d)
    # Assert: named before and after, and the resume trained on (no round refused, none lost)
    assert not before.ok and any(msg in p for p in before.problems), before.problems
    assert summary["rounds"] == 6
    assert [p for p in after.problems if msg not in p] == []
    assert after.facts["transitions_lost"] == 0 and after.facts["transitions_duplicated"] == 0


# ---- verify's negative controls ---------------------------------------------------------------


def _damage_state(d):
    _s, g = rundir.state_series(d).generations()[-1]
    _flip(g / rundir.GLOBAL_STATE, 5)
    return f"state/{g.name}: global.json"


def _damage_snapshot(d):
    snap = sorted(rundir.replay_dir(d, 1).glob("snapshot-*"))[-1]
    _flip(snap / experience.SNAPSHOT_NPZ, 300)
    return f"replay/c1/{snap.name}: buffer.npz: checksum differs"


def _damage_header(d):
    recs, _dm, _t = explog.read_log(_log(d))
    r = next(r for r in recs if r.kind == explog.COMMITTED and r.round == 2)
    _flip(_log(d), r.offset + 8)  # the round field: the old format dropped such a round silently
    return f"damaged record at byte {r.offset}, round 2 (committed record), its header is damaged"


def _log_a_round_twice(d):
    recs, _dm, _t = explog.read_log(_log(d))
    r = next(r for r in recs if r.kind == explog.COLLECTED and r.round == 1)
    with explog.ExperienceLog(_log(d), fsync=False) as log:
        log.append(explog.COLLECTED, 1, r.arrays)
    return "transitions logged twice"


def _no_state_left(d):
    for g in rundir.global_folders(d):
        import shutil

        shutil.rmtree(g)
    return "not resumable"


def _old_log_format(d):
    p = _log(d)
    p.write_bytes(b"FHXLOG1\n" + p.read_bytes()[8:])
    return "format 1"


def _row_field_renamed(d):
    p = d / rundir.METRICS
    text = p.read_text()
    i = text.index('"budget_used"')
    p.write_text(text[:i] + '"budget_usef"' + text[i + len('"budget_used"'):])  # one byte
    return "budget_used missing or not an integer"


def _summary_garbage(d):
    (d / rundir.SUMMARY).write_bytes(b"\x00garbage{")
    return "not a readable summary"


def _config_seed_edited(d):
    p = d / rundir.CONFIG
    p.write_text(p.read_text().replace("seed: 7", "seed: 6", 1))  # one bit: '7' -> '6'
    return "made by another run or config"


def _config_emptied(d):
    (d / rundir.CONFIG).write_text("")
    return "config.yaml' is empty"


def _magic_and_last_commit_damaged(d):
    _flip(_log(d), 3)
    recs, _dm, _t = explog.read_log(_log(d))
    last = max((r for r in recs if r.kind == explog.COMMITTED), key=lambda r: r.round)
    _flip(_log(d), last.offset + 29)
    return f"round {last.round} (committed record), its header is damaged"


def _snapshot_under_another_round(d):
    snaps = sorted(rundir.replay_dir(d, 0).glob("snapshot-*"))
    old, new = snaps[0], snaps[-1]
    import shutil

    shutil.rmtree(new)
    old.rename(new)  # the round-2 snapshot under the newest round's name
    return "its manifest says round"


def _snapshot_of_another_cluster(d):
    import json as _json

    snap = sorted(rundir.replay_dir(d, 0).glob("snapshot-*"))[-1]
    man = snap / rundir.MANIFEST
    data = _json.loads(man.read_text())
    data["cluster"] = 1  # e.g. copied over from replay/c1
    man.write_text(_json.dumps(data))
    return "made by another run or cluster"


@pytest.mark.parametrize("damage", [_damage_state, _damage_snapshot, _damage_header,
                                    _log_a_round_twice, _no_state_left, _old_log_format,
                                    _row_field_renamed, _summary_garbage, _config_seed_edited,
                                    _snapshot_under_another_round, _snapshot_of_another_cluster,
                                    _config_emptied, _magic_and_last_commit_damaged],
                         ids=lambda f: f.__name__.strip("_"))
def test_verify_says_broken_and_names_each_kind_of_damage(finished_run, tmp_path, damage):
    # Prepare
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    # Execute
    what = damage(d)
    rep = verify.verify(d)
    # Assert
    assert not rep.ok and any(what in p for p in rep.problems), (what, rep.problems)


def test_a_config_edited_under_its_state_is_refused_before_any_actor_starts(finished_run, tmp_path):
    # Prepare: config.yaml no longer the one the state was made with (one flipped bit)
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    _config_seed_edited(d)
    edited = config.load(d / rundir.CONFIG)
    # Execute / Assert: the resume names the mismatch instead of failing in the server
    with pytest.raises(driver.RunError, match="made by another run or config"):
        driver.train(edited.model_copy(update={"run": edited.run.model_copy(
            update={"rounds": 6})}), d, resume=True)


def test_a_state_ahead_of_the_rows_names_its_folders_and_the_way_on(finished_run, tmp_path):
    # Prepare: metrics.jsonl cut after round 2 of 4 (damage: a crash leaves at most one round
    # without rows), so every state past round 3 is ahead of the rows
    import re
    import shutil

    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    lines = (d / rundir.METRICS).read_text().splitlines(keepends=True)
    (d / rundir.METRICS).write_text("".join(x for x in lines if json.loads(x)["round"] <= 1))
    (d / rundir.SUMMARY).unlink()
    # Execute: the refusal, then what it says to do
    with pytest.raises(driver.RunError) as exc:
        driver.train(cfg, d, resume=True)
    msg = str(exc.value)
    moved = re.search(r"move (.+?) out of the run dir", msg)
    assert moved, msg
    for name in moved.group(1).split(", "):
        shutil.move(str(d / name), str(tmp_path / name.replace("/", "_")))
    summary = driver.train(cfg, d, resume=True)
    # Assert: named (the state's folder, both readings), and the way on works: the rounds past
    # the rows are rebuilt from the logs, nothing logged twice
    assert "metrics.jsonl ends at round 2" in msg and "or that state is not this run's" in msg
    assert "state/" in moved.group(1) and "the resume continues from " in msg
    assert summary["rounds"] == cfg.run.rounds
    rep = verify.verify(d)
    assert rep.ok, rep.problems


def test_an_actor_that_cannot_start_ends_the_run_with_run_failed_and_a_summary(finished_run,
                                                                             tmp_path):
    # Prepare: cluster 0's log replaced by a file that is no experience log (its head cannot
    # even be constructed)
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    _log(d).write_bytes(b"this is not a log" * 8)
    cfg6 = config.load(SMOKE, [*crashpoints.DEFAULT_OVERRIDES, "runtime.mode=local", "run.rounds=6"])
    # Execute
    with pytest.raises(Exception, match="not an experience log"):
        driver.train(cfg6, d, resume=True)
    # Assert: said in the run dir as a failure in a round would be
    failed = [e for e in _events(d) if e["kind"] == "run_failed"]
    summary = json.loads((d / rundir.SUMMARY).read_text())
    assert failed and "not an experience log" in failed[-1]["error"]
    assert summary["stopped"] and "not an experience log" in summary["error"]


def test_a_snapshot_that_is_not_the_clusters_is_skipped_on_rebuild(finished_run, tmp_path):
    # Prepare: the newest snapshot of cluster 0 replaced by its round-2 one (under the newer
    # name): loaded, it would silently drop the rounds since
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    _snapshot_under_another_round(d)
    store = experience.ExperienceStore(lambda: None, rundir.replay_dir(d, 0), log=False,
                                       identity=experience.store_identity(
                                           config.study_digest(cfg), 0))
    # Execute / Assert
    assert any("its manifest says round" in p for p in store.snapshot_problems())
    assert store._load_snapshot(None) is None  # the misnamed one is not loaded


def test_the_headline_counts_every_logged_transition_and_every_duplicate(finished_run, tmp_path):
    # Prepare: round 1 of cluster 0 logged a second time
    src, cfg = finished_run
    d = _copy(src, tmp_path / "run")
    _log_a_round_twice(d)
    # Execute
    rep = verify.verify(d)
    # Assert: the extra copy is counted in the total and as duplicates
    B, n = cfg.protocol.budget, cfg.run.rounds * cfg.topology.clusters
    assert rep.facts["transitions"] == n * B + B
    assert rep.facts["transitions_duplicated"] == B


def test_up_exits_nonzero_on_a_finished_run_that_verify_calls_broken(finished_run, tmp_path):
    # Prepare: a finished run with a transition logged twice
    from fedhub import cli

    src, _cfg = finished_run
    d = _copy(src, tmp_path / "run")
    _log_a_round_twice(d)
    # Execute
    code = cli.main(["up", "--resume", str(d), "--no-tui"])
    # Assert
    assert code == 1


# ---- requests carry identity -------------------------------------------------------------------


def test_the_cluster_head_refuses_stale_and_forged_requests_and_counts_them(tmp_path):
    # Prepare: one cluster head wired to an explorer and a learner (local mode), round 0 served
    from fedhub import runtime as rt
    from fedhub.actors.cluster_head import ClusterHead
    from fedhub.actors.explorer import Explorer
    from fedhub.actors.learner import Learner
    from fedhub.actors.messages import RoundPlan
    from fedhub.protocol.scheduler import Scheduler
    from fedhub.rl import dqn

    cfgd = config.to_dict(config.load(SMOKE, ["runtime.mode=local", "topology.clusters=1",
                                              "topology.learner_procs=1"]))
    B, K = cfgd["protocol"]["budget"], cfgd["protocol"]["K"]
    sched = Scheduler(1, 8, 4, B, K, 0)
    with rt.init(str(tmp_path), mode="local") as system:
        ex = system.spawn(Explorer, name="ex", args=("pd_chem", {}, 2, 2, 0, 0))
        spec = rt.get(ex.spec.remote(), timeout=10)
        le = system.spawn(Learner, name="le", args=(spec["obs_dim"], spec["n_actions"],
                                                    cfgd["dqn"], 1, 1))
        ch = system.spawn(ClusterHead, name="ch", args=(0, cfgd, spec, str(tmp_path)))
        rt.get(ch.connect.remote([ex], [le]), timeout=10)
        theta = dqn.init_params(spec["obs_dim"], spec["n_actions"], tuple(cfgd["dqn"]["hidden"]), 0)
        plans = [RoundPlan.of(sched.plan(t)[0]).to_wire() for t in range(3)]

        def call(t, th, epoch):
            return rt.get(ch.run_round.remote(plans[t], th, th, 1.0, 0.4, epoch), timeout=60)

        first = call(0, theta, 100)
        again = call(0, theta, 100)  # a lost reply: the same request, the same answer
        call(1, theta, 100)
        forged = {k: 50 * v for k, v in theta.items()}
        refused = []
        for t, th, epoch in [(1, forged, 100),   # a different request for an answered round
                             (0, theta, 100),    # a stale round of the same incarnation
                             (2, theta, 99)]:    # an older server incarnation
            with pytest.raises(rt.RemoteError, match="refused") as exc:
                call(t, th, epoch)
            refused.append(str(exc.value))
        status = rt.get(ch.status.remote(), timeout=10)
        newer = call(2, theta, 101)  # a newer incarnation is served
    # Assert
    assert again["round"] == 0 and again["ucr"] == first["ucr"]
    assert all(np.array_equal(again["model"][k], first["model"][k]) for k in first["model"])
    assert "different request for round 1" in refused[0]
    assert "asked again by the same server incarnation" in refused[1]
    assert "older than 100" in refused[2]
    assert status["refused"] == 3 and status["last_round"] == 1
    assert newer["round"] == 2
    ev = [e for e in _events(tmp_path) if e["kind"] == "request_refused"]
    assert [e["round"] for e in ev] == [1, 0, 2]
    # the poisoned θ never reached the log: round 1's commit names the real request
    log = experience.load_round(rundir.replay_dir(tmp_path, 0), 1)
    assert log["id/epoch"] == 100


def test_generations_keep_the_previous_state_until_the_new_one_is_complete(tmp_path):
    # Prepare: the server's commit of round 1, then round 2 killed after its last step before
    # the rename (points are named for the step just done)
    theta = {"w": np.ones(3)}
    rundir.commit_state(tmp_path, theta, theta, {"completed": 1})
    prev = generations.set_hook(lambda p: (_ for _ in ()).throw(generations.CrashInjected(p))
                                if p == "state/fsync folder" else None)
    try:
        with pytest.raises(generations.CrashInjected):
            rundir.commit_state(tmp_path, theta, theta, {"completed": 2})
    finally:
        generations.set_hook(prev)
    # Assert: round 1 is what a restarted server continues from
    assert rundir.global_round(rundir.newest_global(tmp_path)) == 1
