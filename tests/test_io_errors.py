"""I/O errors stop the run cleanly: a full disk or a read-only file system mid-run ends the job
with a message naming the path and the error, `summary.json` is still written, and once the
space is back `--resume` finishes the run with nothing lost. A supervisor thread that raises
ends the job with a clear error instead of dying silently.

The disk is a real one: a small tmpfs mounted inside the test's tmp dir (needs root; skipped
otherwise)."""

import errno
import gc
import subprocess
import threading
from pathlib import Path

import pytest

from fedhub import config
from fedhub import runtime as rt
from fedhub.job import driver
from fedhub.journal import rundir
from fedhub.runtime.testing import Counter
from fedhub.tools import verify

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"

pytestmark = pytest.mark.fault


@pytest.fixture
def small_disk(tmp_path, request):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.strip()}")
    request.addfinalizer(lambda: subprocess.run(["umount", "-l", str(mnt)], check=False))
    return mnt


def _open_files(mnt: Path) -> list[str]:
    """Files under `mnt` this process holds open (why a remount read-only is refused)."""
    import psutil

    return [f.path for f in psutil.Process().open_files() if f.path.startswith(str(mnt))]


def _fill(mnt: Path) -> Path:
    """Write a ballast file until the disk is full; returns it (delete it to free the space)."""
    ballast = mnt / "ballast"
    with open(ballast, "wb") as f:
        chunk = b"\0" * (1 << 16)
        try:
            while True:
                f.write(chunk)
                f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return ballast


def test_disk_full_mid_run_stops_cleanly_and_resume_finishes(small_disk):
    # Prepare: the run dir on the small disk; after round 3 (the checkpoint of round 2 is
    # complete) the disk fills up: round 4's first durable write fails. (A checkpoint torn by
    # the fault is the commit protocol's case, tested with it.)
    cfg = config.load(SMOKE, ["runtime.mode=process", "runtime.heartbeat_interval_s=0.2",
                              "runtime.liveness=5"])
    run_dir = small_disk / "run"
    run_dir.mkdir()
    ballast = []

    def on_round(rep):
        if rep.round == 3 and not ballast:
            ballast.append(_fill(small_disk))

    # Execute
    with pytest.raises(Exception) as info:
        driver.train(cfg, run_dir, on_round=on_round)
    # Assert: the error says what and where; the reserve made room for the summary
    text = str(info.value)
    assert ballast and "No space left on device" in text and str(small_disk) in text, text
    summary = rundir.read_summary(run_dir)
    assert summary is not None and "No space left on device" in summary["error"]
    assert summary["stopped"] and summary["rounds"] >= 4
    # Execute: the space is back; --resume continues
    ballast[0].unlink()
    summary = driver.train(cfg, run_dir, resume=True)
    # Assert: finished, nothing lost or counted twice, the reserve given back
    assert summary["rounds"] == cfg.run.rounds and not summary["stopped"]
    rep = verify.verify(run_dir)
    assert rep.ok, rep.problems
    assert rep.facts["transitions_lost"] == 0 and rep.facts["transitions_duplicated"] == 0
    assert not (run_dir / rundir.RESERVE).exists()
    # ... and a real run's dir is the run's own: the folder 0700, nothing readable by others
    loose = {str(p.relative_to(run_dir)): oct(p.stat().st_mode & 0o777)
             for p in [run_dir, *run_dir.rglob("*")] if p.stat().st_mode & 0o077}
    assert loose == {}


def test_resume_on_a_read_only_disk_says_where_then_resumes(small_disk, capsys):
    # Prepare: a run stopped after round 2, then its disk made read-only (a file system cannot
    # turn read-only under files open for writing, so this is the resume's case)
    from fedhub import cli

    cfg = config.load(SMOKE, ["runtime.mode=local"])
    run_dir = small_disk / "run"
    run_dir.mkdir()
    stop = driver.StopSignal()
    driver.train(cfg, run_dir, stop=stop, on_round=lambda rep: rep.round == 1 and stop.request())
    gc.collect()  # local mode: the stopped actors' open log files go with them
    r = subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], capture_output=True,
                       text=True)
    assert r.returncode == 0, (r.stderr, _open_files(small_disk))
    # Execute
    code = cli.main(["up", "--resume", str(run_dir), "--no-tui"])
    err = capsys.readouterr().err
    # Assert: refused with the error and the path, no traceback
    assert code != 0 and "Read-only file system" in err and str(run_dir) in err, err
    assert "Traceback" not in err
    # Execute: writable again; the resume finishes
    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
    assert cli.main(["up", "--resume", str(run_dir), "--no-tui"]) == 0
    assert rundir.read_summary(run_dir)["rounds"] == cfg.run.rounds
    assert verify.verify(run_dir).ok


def test_the_supervisor_failing_ends_a_wait_that_holds_the_callers_lock(tmp_path):
    # Prepare: this thread holds the client's lock (as rt.get does while it polls, re-taking it
    # between slices faster than a waiting thread gets it), a call pending
    s = rt.init(tmp_path / "run", mode="process")
    try:
        h = s.spawn(Counter, name="c0")
        c = s.client
        error = rt.SupervisorError("injected: the supervisor thread failed")
        with c.lock:
            pending = h.sleep.remote(30)
            failing = threading.Thread(target=c.fail_all, args=(error,), daemon=True)
            failing.start()
            marked = threading.Event()
            for _ in range(200):  # the other thread marks the failure before it takes the lock
                if c.failed is not None:
                    marked.set()
                    break
                failing.join(0.05)
            # Execute: the next poll slice of the waiting caller
            c.poll(50)
            # Assert: the pending call ended with the failure, the lock never given up
            assert marked.is_set() and pending.done()
        with pytest.raises(rt.SupervisorError, match="injected"):
            rt.get(pending, timeout=5)
        failing.join(10)
        assert not failing.is_alive()
    finally:
        s.close()


def test_a_supervisor_thread_that_raises_ends_the_job_with_a_clear_error(tmp_path):
    # Prepare: a pending call, then the supervisor's liveness check raises
    s = rt.init(tmp_path / "run", mode="process")
    try:
        h = s.spawn(Counter, name="c0")
        pending = h.sleep.remote(30)

        def broken():
            raise RuntimeError("injected fault in the supervisor thread")

        s._check_liveness = broken
        # Execute / Assert: the pending call and a new one fail at once, naming the cause
        with pytest.raises(rt.SupervisorError, match="injected fault"):
            rt.get(pending, timeout=20)
        with pytest.raises(rt.SupervisorError, match="injected fault"):
            rt.get(h.add.remote(1), timeout=20)
        s._thread.join(10)  # (the calls fail as soon as the failure is marked, just before it ends)
        assert not s._thread.is_alive() and "injected fault" in s.failure
    finally:
        s.close()
    events = rundir.read_jsonl(tmp_path / "run" / rundir.EVENTS)
    assert [e for e in events if e["kind"] == "supervisor_failed"]


def test_a_full_disk_in_a_generation_commit_names_the_file(tmp_path):
    # A write that fails without a file name (np.savez's zip writer, a flush) must still say
    # which durable file it stopped, for a folder generation and for one file.
    import errno

    from fedhub.journal import generations

    def full(_f):
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match=r"No space left on device.*buffer\.npz") as exc:
        generations.commit_dir(tmp_path / "snapshot-000005", {"a.json": b"{}", "buffer.npz": full},
                               thing="snapshot")
    assert exc.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match=r"summary\.json"):
        generations.commit_file(tmp_path / "summary.json", full)
    assert not (tmp_path / "snapshot-000005").exists() and not (tmp_path / "summary.json").exists()
