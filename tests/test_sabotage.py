"""A run dir damaged as a disk, a user or a tool damages one: what `fedhub verify` says and what
`fedhub up --resume` does. The rule under test: verify never says OK about a run dir it could not
check or that a resume cannot continue, and a resume never exits 0 on a run verify calls broken.

Each test copies a small finished local-mode run (made once per module), damages the copy, and
checks the verdicts; the undamaged copy is the negative control.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support import FEDHUB, ROOT, SMOKE

from fedhub.journal import rundir
from fedhub.tools import verify

ROUNDS = 4


def _fedhub(*args: str, timeout: float = 180, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, *FEDHUB, *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _made(root: Path, name: str, *sets: str, rounds: int = ROUNDS) -> Path:
    d = root / name
    res = _fedhub("up", str(SMOKE), "--mode", "local", "--no-tui", "--rounds", str(rounds),
                  "--run-dir", str(d), *(x for s in sets for x in ("--set", s)))
    assert res.returncode == 0, res.stderr
    return d


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sabotage")
    return {"log": _made(root, "log"), "nolog": _made(root, "nolog", "replay.log_experience=false"),
            # the same config as "log", one round more: the same digest, another run
            "twin": _made(root, "twin", rounds=ROUNDS + 1)}


@pytest.fixture
def run(made, tmp_path):
    """A private copy of a finished run: `run("log")` or `run("nolog")`."""
    def copy(kind: str = "log") -> Path:
        d = tmp_path / kind
        shutil.copytree(made[kind], d, symlinks=True)
        return d
    return copy


def _resume(d: Path, *extra: str) -> subprocess.CompletedProcess:
    return _fedhub("up", "--resume", str(d), "--no-tui", "--mode", "local", *extra)


def _flip(path: Path, offset: int, value: int) -> None:
    b = bytearray(path.read_bytes())
    b[offset] = value
    path.write_bytes(bytes(b))


# ---- names: only what the writers write is read -------------------------------------------------


def test_a_copied_checkpoint_folder_is_no_checkpoint(run):
    d = run()
    last = rundir.latest_checkpoint(d)
    shutil.copytree(last, last.with_name(last.name + ".bak"))
    # Execute
    rep = verify.verify(d)
    res = _resume(d, "--more", "1")
    # Assert: ignored (and said so), never read as the latest checkpoint; the resume finishes
    assert rep.ok, rep.problems
    assert rep.facts["ignored"] == [f"checkpoints/{last.name}.bak"]
    assert res.returncode == 0, res.stderr
    assert rundir.checkpoint_round(rundir.latest_checkpoint(d)) == ROUNDS
    assert verify.verify(d).ok


def test_a_copied_snapshot_folder_is_not_read_as_its_round(run):
    from fedhub.journal import experience

    d = run()
    snaps = experience.snapshots_in(rundir.replay_dir(d, 0))
    _t, newest = snaps[-1]
    shutil.copytree(newest, newest.with_name(newest.name + ".bak"))
    # Assert: the copy has no round
    assert experience.snapshots_in(rundir.replay_dir(d, 0)) == snaps
    assert [p.name for p in rundir.RunDir(d).snapshots(0)] == [p.name for _t, p in snaps]


# ---- what verify cannot read, it does not pass over ------------------------------------------


def _as_unprivileged() -> tuple[str, ...]:
    """A prefix that runs a command without root's licence to read what it may not (chmod then
    bites), or skip."""
    if os.geteuid() != 0:
        return ()
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: file modes do not restrict root")
    return ("setpriv", "--bounding-set=-dac_override,-dac_read_search")


@pytest.mark.parametrize("name", ["checkpoints", rundir.DIAGNOSTICS, rundir.EVENTS])
def test_verify_names_a_folder_or_file_it_cannot_read(run, name):
    prefix = _as_unprivileged()
    d = run()
    ok = _fedhub("verify", str(d), prefix=prefix)
    assert ok.returncode == 0 and ok.stdout.strip().endswith("OK"), ok.stdout  # negative control
    (d / name).chmod(0)
    try:
        # Execute
        res = _fedhub("verify", str(d), prefix=prefix)
    finally:
        (d / name).chmod(0o700)
    # Assert
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"PROBLEM: {name}: cannot be " in res.stdout and "a resume would fail" in res.stdout
    assert "Traceback" not in res.stderr


# ---- the rows: damage named, never dropped silently -------------------------------------------


def _global_line(d: Path, t: int) -> int:
    return (d / rundir.METRICS).read_bytes().find(b'{"kind": "global", "round": %d,' % t)


@pytest.mark.parametrize("new", [b"9", b"5"])  # 0.0 -> 9.0 (out of range), 0.5 (in range)
def test_a_changed_success_rate_is_found(run, new):
    d = run()
    data = (d / rundir.METRICS).read_bytes()
    at = data.find(b'"success_rate": 0.0')
    assert at > 0
    if new == b"5":
        (d / rundir.METRICS).write_bytes(data[:at] + b'"success_rate": 0.5' + data[at + 19:])
    else:
        _flip(d / rundir.METRICS, at + len(b'"success_rate": '), new[0])
    # Execute
    rep = verify.verify(d)
    # Assert: the server's committed history says otherwise (and 9.0 is no share at all)
    assert not rep.ok
    assert any("differs from the server's committed history" in p for p in rep.problems)
    assert (new == b"9") == any("outside [0, 1]" in p for p in rep.problems)


def test_a_damaged_row_is_named_and_kept_by_the_resume(run):
    d = run()
    at = _global_line(d, 1)
    _flip(d / rundir.METRICS, at + 1, 0)
    line = (d / rundir.METRICS).read_bytes()[:at].count(b"\n") + 1
    # Execute
    rep = verify.verify(d)
    res = _resume(d, "--more", "1")
    # Assert: named (line, byte), the later rounds still checked, the line left where it was,
    # and the resume, which finishes, does not exit 0
    assert any(f"line {line}, byte {at}" in p for p in rep.problems), rep.problems
    assert any("rounds [1] have no global row" in p for p in rep.problems)
    assert rep.facts["rounds"] == ROUNDS
    assert res.returncode == 1 and "finds it BROKEN" in res.stderr, res.stderr
    assert rundir.damaged_lines(d / rundir.METRICS) == [(line, at)]
    assert rundir.RunDir(d).summary()["rounds"] == ROUNDS + 1


def test_a_torn_last_row_is_cut_quietly(run):
    d = run()
    with open(d / rundir.METRICS, "ab") as f:
        f.write(b'{"kind": "global", "round": 9')  # a write cut short
    assert rundir.damaged_lines(d / rundir.METRICS) == []
    # Execute
    res = _resume(d, "--more", "1")
    # Assert
    assert res.returncode == 0, res.stderr
    assert verify.verify(d).ok
    assert not (d / rundir.METRICS).read_bytes().endswith(b"9")


# ---- a resume's exit code follows verify, with or without the experience log -----------------


def test_without_the_experience_log_a_resume_still_exits_by_verify(run):
    d = run("nolog")
    ok = _resume(d)
    assert ok.returncode == 0 and "nothing to do" in ok.stdout, ok.stderr  # negative control
    lines = (d / rundir.METRICS).read_bytes().splitlines(keepends=True)
    (d / rundir.METRICS).write_bytes(b"".join(x for x in lines
                                              if not x.startswith(b'{"kind": "global", "round": 1,')))
    # Execute
    res = _resume(d)
    # Assert
    assert res.returncode == 1, res.stdout + res.stderr
    assert "finds it BROKEN" in res.stderr and "rounds [1] have no global row" in res.stderr


def test_the_verify_json_names_what_was_ignored(run):
    d = run()
    (d / rundir.CHECKPOINTS / "notes.txt").write_text("mine")
    res = subprocess.run([sys.executable, "-m", "fedhub", "verify", str(d), "--json"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    out = json.loads(res.stdout)
    assert res.returncode == 0 and out["ok"]
    assert out["ignored"] == ["checkpoints/notes.txt"]


# ---- identity: another run of the same config is another run ------------------------------------


def test_state_and_snapshots_of_a_twin_run_are_not_taken_as_the_runs_own(run, made):
    from fedhub.journal import experience

    d, twin = run(), made["twin"]
    assert rundir.run_id(d) != rundir.run_id(twin) and rundir.run_id(d)
    t = ROUNDS - 2  # a round both runs checkpointed and snapshotted, with different bytes
    ours = rundir.checkpoint_dir(d, t)
    assert (ours / rundir.GLOBAL_NPZ).read_bytes() != (rundir.checkpoint_dir(twin, t)
                                                      / rundir.GLOBAL_NPZ).read_bytes()
    shutil.rmtree(d / rundir.STATE)
    for ck in rundir.list_checkpoints(d):
        shutil.rmtree(ck)
    shutil.copytree(rundir.checkpoint_dir(twin, t), ours)
    for c in (0, 1):
        for _r, snap in experience.snapshots_in(rundir.replay_dir(d, c)):
            shutil.rmtree(snap)
        name = rundir.snapshot_name(t)
        shutil.copytree(rundir.replay_dir(twin, c) / name, rundir.replay_dir(d, c) / name)
    # Execute
    rep = verify.verify(d)
    res = _resume(d, "--more", "1")
    # Assert: named as another run's, never restored
    assert not rep.ok
    assert any(p.startswith(f"checkpoints/{ours.name}: made by another run") for p in rep.problems)
    assert sum(p.startswith("replay/c") and "made by another run" in p for p in rep.problems) == 2
    assert res.returncode != 0
    assert not any(e.get("resumed_from") for e in rundir.RunDir(d).events("run_started")[1:])


def test_a_lost_run_id_is_named_and_its_state_not_taken(run):
    d = run()
    rid = rundir.run_id(d)
    (d / rundir.RUN_ID).unlink()
    # Execute
    rep = verify.verify(d)
    # Assert: named, with the id the state carries (restoring the file heals it)
    assert any("run-id: missing" in p and rid in p for p in rep.problems), rep.problems
    (d / rundir.RUN_ID).write_text(rid + "\n")
    assert verify.verify(d).ok


def test_a_run_dir_from_before_run_ids_still_resumes(run):
    # Made before run dirs had ids: its state carries the config digest alone.
    import json as _json

    from fedhub import config as config_mod
    from fedhub.journal import generations

    d = run()
    rid = rundir.run_id(d)
    (d / rundir.RUN_ID).unlink()
    for f in d.rglob("*.json"):
        text = f.read_text()
        if rid in text:
            f.write_text(text.replace(f"-{rid}", ""))
    for folder in {m.parent for m in d.rglob(rundir.MANIFEST)}:  # re-seal what was edited
        man = _json.loads((folder / rundir.MANIFEST).read_text())
        names = [n for n in man.get("files", {}) if (folder / n).exists()]
        generations.commit_file(folder / rundir.MANIFEST, generations.manifest_of(
            folder, names, {k: v for k, v in man.items() if k != "files"}), thing="manifest")
    digest = config_mod.study_digest(rundir.RunDir(d).config())
    assert rundir.identity(digest, d) == digest
    # Execute
    rep = verify.verify(d)
    res = _resume(d, "--more", "1")
    # Assert: the old run goes on, and gets no id half-way (its state has none)
    assert rep.ok, rep.problems
    assert res.returncode == 0, res.stderr
    assert rundir.run_id(d) is None and verify.verify(d).ok


# ---- a log cut short behind an intact snapshot ---------------------------------------------


def test_a_log_cut_short_goes_on_from_the_newer_snapshot_and_says_what_is_lost(run):
    from fedhub.journal import experience, explog

    d = run()
    log = rundir.replay_dir(d, 0) / rundir.EXPERIENCE_LOG
    snap, _p = experience.snapshots_in(rundir.replay_dir(d, 0))[-1]
    assert snap == ROUNDS - 1  # the final round's snapshot: the cut loses that round alone
    cut_at = next(r.offset for r in explog.read_records(log) if r.round == snap)
    with open(log, "r+b") as f:
        f.truncate(cut_at)  # the log ends after round snap - 1; the snapshot holds round snap
    # Execute
    before = verify.verify(d)
    res = _resume(d, "--more", "1")
    # Assert: the resume goes on from the snapshot (it used to refuse every round for ever),
    # the cut round named as lost by the event and by verify, and the exit code says broken
    assert any(f"round {snap} has no collected record" in p for p in before.problems), before.problems
    assert res.returncode == 1 and "finds it BROKEN" in res.stderr, res.stderr
    assert rundir.RunDir(d).summary()["rounds"] == ROUNDS + 1
    said = [e for e in rundir.RunDir(d).events("log_damaged") if e["cluster"] == 0]
    assert said and any(rundir.snapshot_name(snap) in x for x in said[-1]["damage"])
    after = verify.verify(d)
    assert after.facts["transitions_lost"] == after.facts["budget"]  # round snap's, no more
