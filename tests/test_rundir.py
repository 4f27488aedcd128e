"""`fedhub.journal.rundir`: the run-dir format as code (types, writer, reader, atomic writes,
checkpoints, summary), pinned against what a real run writes; and `fedhub ps` on top of it."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from support import ROOT

from fedhub import cli, config
from fedhub.journal import rundir

T0 = 1_700_000_000.0


def energy(fly=800.0, train=20.0, comm=6.0, agg=1.5):
    return rundir.energy({"fly": fly, "train": train, "comm": comm, "agg": agg})


def cluster(rnd, c, **kw):
    f = dict(round=rnd, cluster=c, cluster_head=c, K=4, b=16, budget=96, budget_used=96,
             buffer_size=96 * (rnd + 1), ucr=0.9, td_loss=0.05, energy=energy(), t=T0 + rnd,
             active_learners=[0, 1, 2, 3], explorers=[4, 5])
    return rundir.ClusterRow(**{**f, **kw})


def glob(rnd, success=None, total=5, **kw):
    f = dict(round=rnd, rounds_total=total, round_time_s=0.5, success_rate=success,
             random_baseline=0.03, ker=None, ktc=None, stage="discovery", epsilon=0.5,
             energy_total=energy(fly=800.0 * (rnd + 1)), t=T0 + rnd)
    return rundir.GlobalRow(**{**f, **kw})


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# ---- types ----------------------------------------------------------------------------------


def test_rows_round_trip_and_reject_other_fields():
    row = cluster(0, 1).to_row()
    assert row["kind"] == "cluster" and rundir.ClusterRow.from_row(row) == cluster(0, 1)
    with pytest.raises(rundir.RunDirError, match="unknown"):
        rundir.ClusterRow.from_row({**row, "extra": 1})
    with pytest.raises(rundir.RunDirError, match="missing"):
        rundir.GlobalRow.from_row({k: v for k, v in glob(0).to_row().items() if k != "stage"})
    with pytest.raises(rundir.RunDirError, match="not a 'global' row"):
        rundir.GlobalRow.from_row(row)


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    """Three rounds of the smoke config in local mode, written by the real driver."""
    from fedhub.job import driver

    d = tmp_path_factory.mktemp("real") / "run"
    d.mkdir()
    cfg = config.load(ROOT / "configs" / "smoke.yaml", ["run.rounds=3", "runtime.mode=local"])
    summary = driver.train(cfg, d)
    return d, cfg, summary


def test_what_the_system_writes_parses_strictly_with_the_types(real_run):
    # Drift guard: a field added to or dropped from the rows must be added to the types.
    d, cfg, _ = real_run
    rows = rundir.metrics_rows(d)
    kinds = [r["kind"] for r in rows]
    assert kinds.count("global") == 3 and kinds.count("cluster") == 3 * cfg.topology.clusters
    for r in rows:
        typ = rundir.GlobalRow if r["kind"] == "global" else rundir.ClusterRow
        assert typ.from_row(r).to_row() == r
    diags = rundir.read_jsonl(d / rundir.DIAGNOSTICS)
    assert diags and all(rundir.DiagnosticsRow.from_row(x).to_row() == x for x in diags)
    for ev in rundir.read_jsonl(d / rundir.EVENTS):
        assert isinstance(ev["t"], float) and isinstance(ev["kind"], str)


def test_the_summary_is_derived_from_the_rows(real_run):
    d, cfg, summary = real_run
    on_disk = rundir.read_summary(d)
    derived = rundir.summary_from_metrics(d, cfg.run.rounds).to_dict()
    facts = ("run", "mode", "stopped", "wall_time_s", "last_checkpoint", "seed")
    assert on_disk == summary
    assert {k: v for k, v in on_disk.items() if k not in facts} == \
        {k: v for k, v in derived.items() if k not in facts}
    assert on_disk["rounds"] == 3 and on_disk["last_checkpoint"] == 2 and not on_disk["stopped"]
    assert set(rundir.Summary.__dataclass_fields__) - {"error"} == set(on_disk)


def test_summarise_figures():
    rows = [cluster(0, 0).to_row(), glob(0, 0.25).to_row(), glob(1).to_row(),
            glob(2, 0.5).to_row(), glob(3, 0.375).to_row()]
    s = rundir.summarise(rows, 5)
    assert (s.rounds, s.rounds_total) == (4, 5)
    assert (s.final_success_rate, s.best_success_rate, s.random_baseline) == (0.375, 0.5, 0.03)
    assert [e["round"] for e in s.evaluations] == [0, 2, 3]
    assert s.energy_total["fly"] == 3200.0
    empty = rundir.summarise([], 5)
    assert empty.rounds == 0 and empty.final_success_rate is None
    assert empty.energy_total["total"] == 0.0


# ---- writer and reader ----------------------------------------------------------------------


def test_writer_flushes_each_line_and_writes_nan_as_null(tmp_path):
    path = tmp_path / rundir.METRICS
    with rundir.JsonlWriter(path) as w:
        w.write(glob(0, success=float("nan"), round_time_s=np.float32(0.25)))
        # readable before close: a live reader (the monitor) sees every completed row
        [row] = rundir.read_jsonl(path)
    assert row["success_rate"] is None and row["round_time_s"] == 0.25
    assert "NaN" not in path.read_text()


def test_reader_tolerates_a_torn_last_line(tmp_path):
    path = tmp_path / rundir.METRICS
    with rundir.JsonlWriter(path) as w:
        for t in range(3):
            w.write(glob(t))
    with open(path, "a") as f:
        f.write('{"kind": "global", "round": ')
    assert [r["round"] for r in rundir.read_jsonl(path)] == [0, 1, 2]
    assert rundir.last_row(path, "global")["round"] == 2


def test_last_row_reads_back_across_chunks(tmp_path):
    path = tmp_path / rundir.METRICS
    with rundir.JsonlWriter(path) as w:
        w.write(glob(0))
        for t in range(200):
            w.write(cluster(t, 0))
    assert rundir.last_row(path, "global", chunk=256)["round"] == 0
    assert rundir.last_row(path, "cluster", chunk=256)["round"] == 199
    assert rundir.last_row(tmp_path / "none.jsonl") is None


def test_truncate_keeps_rows_before_the_resume_round(tmp_path):
    path = tmp_path / rundir.METRICS
    with rundir.JsonlWriter(path) as w:
        for t in range(5):
            w.write(cluster(t, 0))
            w.write(glob(t))
    with open(path, "a") as f:
        f.write("{torn")
    rundir.truncate_rows(path, 3)
    assert sorted({r["round"] for r in rundir.read_jsonl(path)}) == [0, 1, 2]
    assert path.read_text().endswith("}\n")


def test_tailer_reads_only_what_is_new(tmp_path):
    path = tmp_path / rundir.EVENTS
    tail = rundir.JsonlTailer(path)
    assert tail.read_new() == []
    path.write_text('{"kind": "a"}\n{"kind": ')
    assert tail.read_new() == [{"kind": "a"}]
    with open(path, "a") as f:
        f.write('"b"}\n')
    assert tail.read_new() == [{"kind": "b"}]


# ---- atomic writes and checkpoints ----------------------------------------------------------


def test_atomic_writes_leave_the_old_file_on_failure(tmp_path):
    p = tmp_path / "x.npz"
    rundir.savez_atomic(p, {"a": np.arange(3)})

    class Boom:
        def __array__(self, *a, **k):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        rundir.savez_atomic(p, {"a": Boom()})
    with np.load(p, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    rundir.atomic_write_json(tmp_path / "s.json", {"x": math.inf}, fsync=True)
    assert json.loads((tmp_path / "s.json").read_text()) == {"x": None}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.json", "x.npz"]  # no temp debris


def test_checkpoints_latest_and_pruning(tmp_path):
    assert rundir.latest_checkpoint(tmp_path) is None
    for t in (2, 5, 8):
        d = rundir.checkpoint_dir(tmp_path, t)
        d.mkdir(parents=True)
        rundir.write_driver_state(d, t, 1.5 * t)
        rundir.write_manifest(d, (rundir.DRIVER,))
        rundir.mark_latest(tmp_path, d, t, keep=2)
    assert [d.name for d in rundir.list_checkpoints(tmp_path)] == ["round-000005", "round-000008"]
    assert rundir.latest_checkpoint(tmp_path) == rundir.checkpoint_dir(tmp_path, 8)
    assert rundir.read_driver_state(rundir.latest_checkpoint(tmp_path))["wall_time_s"] == 12.0
    # The newest complete one counts: a damaged file makes the checkpoint incomplete
    (rundir.checkpoint_dir(tmp_path, 8) / rundir.DRIVER).write_text('{"round": 8}')
    assert rundir.check_manifest(rundir.checkpoint_dir(tmp_path, 8))
    assert rundir.latest_checkpoint(tmp_path) == rundir.checkpoint_dir(tmp_path, 5)


@pytest.mark.parametrize("keep", [0, -100, True, 1.5, "2"])
def test_a_checkpoint_keeps_at_least_itself(tmp_path, keep):
    # A caller asking to keep fewer than one checkpoint (a negative count made the pruning
    # slice "all of them", the new one included) is refused before anything is written.
    theta = {"w": np.zeros(2, np.float32)}
    rundir.write_checkpoint(tmp_path, 3, theta, theta, {"round": 3}, 1.0, 2)
    before = [d.name for d in rundir.list_checkpoints(tmp_path)]
    with pytest.raises(ValueError, match="at least|>= 1"):
        rundir.write_checkpoint(tmp_path, 4, theta, theta, {"round": 4}, 1.0, keep)
    assert [d.name for d in rundir.list_checkpoints(tmp_path)] == before
    assert rundir.latest_checkpoint(tmp_path) == rundir.checkpoint_dir(tmp_path, 3)


RUN_FILE_NAMES = ("config.yaml", "metrics.jsonl", "events.jsonl", "diagnostics.jsonl",
                  "actors.json", "summary.json", "latest.json", "driver.json", "global.npz",
                  "global.json", "manifest.json", "experience.log", ".lock")


def _spelled_names(path) -> list[str]:
    """The run-dir file names that `path` spells as string literals (docstrings aside)."""
    import ast

    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            v = node.value
            if v in RUN_FILE_NAMES or (v.startswith("snapshot-") and "\n" not in v):
                out.append(v)
    return out


def test_each_run_dir_file_name_is_declared_once():
    # Prepare: every source file of the product and its scripts
    files = [p for top in ("fedhub", "actors", "ops") for p in (ROOT / top).rglob("*.py")]
    # Execute
    where: dict[str, list[str]] = {}
    for p in files:
        for name in _spelled_names(p):
            where.setdefault(name, []).append(str(p.relative_to(ROOT)))
    # Assert: one declaration each, in the run-dir format (the runtime names its own two files)
    # (and the commit protocol names the manifest it writes into every generation)
    owners = {"fedhub/journal/rundir/rows.py", "fedhub/runtime/runlog.py",
              "fedhub/journal/generations.py"}
    assert set(RUN_FILE_NAMES) <= set(where)  # each is declared somewhere
    assert {n: ps for n, ps in where.items() if len(ps) != 1 or ps[0] not in owners} == {}


def test_the_name_check_sees_a_second_spelling(tmp_path):
    # Negative control: a module that spells a run-dir file name is found
    bad = tmp_path / "m.py"
    bad.write_text('"""Reads metrics.jsonl."""\nPATH = "metrics.jsonl"\nX = f"snapshot-{1}.npz"\n')
    # Execute / Assert: the literal and the f-string part, not the docstring
    assert _spelled_names(bad) == ["metrics.jsonl", "snapshot-"]


# ---- fedhub ps --------------------------------------------------------------------------------


def make_run(root, name, *, rounds_done, total=5, supervisor=None, summary=None, success=0.5):
    d = root / name
    d.mkdir(parents=True)
    (d / rundir.CONFIG).write_text("run: {}\n")
    with rundir.JsonlWriter(d / rundir.EVENTS) as w:
        w.write({"t": T0, "kind": "run_started", "supervisor_pid": supervisor, "rounds": total})
    with rundir.JsonlWriter(d / rundir.METRICS) as w:
        for t in range(rounds_done):
            w.write(glob(t, success if t == rounds_done - 1 else None, total=total))
    (d / rundir.ACTORS).write_text(json.dumps([
        {"name": "global", "labels": {"role": "global_server"}, "pid": os.getpid(),
         "state": "alive", "restarts": 0, "last_heartbeat": T0}]))
    if summary is not None:
        rundir.atomic_write_json(d / rundir.SUMMARY, summary)
    return d


def test_ps_lists_the_runs_like_docker_ps(tmp_path, capsys, monkeypatch):
    # Prepare: a finished, a running (this process supervises it) and a dead run
    root = tmp_path / "runs"
    make_run(root, "done", rounds_done=5, summary={
        "rounds": 5, "rounds_total": 5, "final_success_rate": 0.75, "stopped": False,
        "wall_time_s": 65.0})
    make_run(root, "live", rounds_done=2, supervisor=os.getpid())
    make_run(root, "crashed", rounds_done=3, supervisor=dead_pid(), success=0.25)
    monkeypatch.chdir(tmp_path)
    # Execute
    rc = cli.main(["ps", "--json"])
    table = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    rc_text = cli.main(["ps"])
    text = capsys.readouterr().out
    # Assert
    assert rc == rc_text == 0
    assert {n: (r["state"], r["round"], r["rounds_total"]) for n, r in table.items()} == {
        "done": ("finished", 5, 5), "live": ("running", 2, 5), "crashed": ("dead", 3, 5)}
    assert table["done"]["success_rate"] == 0.75 and table["crashed"]["success_rate"] == 0.25
    assert table["done"]["wall_time_s"] == 65.0
    for header in ("NAME", "STATE", "ROUNDS", "SUCCESS", "STARTED", "WALL TIME"):
        assert header in text
    assert re.search(r"done\s+finished\s+5/5\s+75\.0%", text)
    assert re.search(r"crashed\s+dead\s+3/5", text) and "0:01:05" in text


def test_ps_of_a_dead_supervisors_run_shows_its_actors_stale(tmp_path, capsys):
    d = make_run(tmp_path, "crashed", rounds_done=1, supervisor=dead_pid())
    assert cli.main(["ps", str(d), "--json"]) == 0
    [row] = json.loads(capsys.readouterr().out)
    assert row["state"] == "stale" and row["role"] == "global_server"
    live = make_run(tmp_path, "live", rounds_done=1, supervisor=os.getpid())
    assert cli.main(["ps", str(live), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["state"] == "alive"


def test_ps_without_runs_or_of_a_non_run_dir(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["ps"]) == 0 and "no runs under" in capsys.readouterr().err
    assert cli.main(["ps", str(tmp_path)]) == 2 and "has no actors.json" in capsys.readouterr().err
