"""`fedhub up`'s output: header, per-round lines with an ETA, one summary; and a graceful stop
that keeps its checkpoint and summary when stdout/stderr are gone (a closed pipe, `| tee`
killed by the same Ctrl-C, a closed terminal)."""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time

import pytest
from support import SMOKE

import fedhub
from fedhub.commands import up
from fedhub.journal import rundir

TIMEOUT = 120


@pytest.fixture
def start():
    procs = []

    def _start(argv, **kw):
        p = subprocess.Popen(argv, start_new_session=True, **kw)
        procs.append(p)
        return p

    yield _start
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)


def read_until(stream, prefix: str, timeout: float = TIMEOUT) -> list[str]:
    """Lines of `stream` up to and including the first that starts with `prefix`."""
    sel = selectors.DefaultSelector()
    sel.register(stream, selectors.EVENT_READ)
    lines, buf = [], b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not sel.select(timeout=1.0):
            continue
        chunk = os.read(stream.fileno(), 4096)
        if not chunk:
            break
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            lines.append(line.decode())
            if lines[-1].startswith(prefix):
                return lines
    raise AssertionError(f"no line starting with {prefix!r} within {timeout}s: {lines}")


def fedhub_up(run_dir, *extra):
    return [sys.executable, "-m", "fedhub", "up", str(SMOKE), "--no-tui", "--mode", "local",
            "--run-dir", str(run_dir), *extra]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_graceful_stop_survives_closed_stdout_and_stderr(tmp_path, start, sig):
    # Prepare: a long job whose output pipes the reader closes after the first round
    run_dir = tmp_path / "run"
    p = start(fedhub_up(run_dir, "--rounds", "500"), stdout=subprocess.PIPE,
              stderr=subprocess.PIPE)
    read_until(p.stdout, "round ")
    p.stdout.close()
    p.stderr.close()
    # Execute
    p.send_signal(sig)
    rc = p.wait(timeout=TIMEOUT)
    # Assert: stopped cleanly, with a checkpoint of the last completed round and a summary
    assert rc == 0
    summary = rundir.read_summary(run_dir)
    assert summary is not None and summary["stopped"] and "error" not in summary
    assert 1 <= summary["rounds"] < 500
    ckpt = rundir.latest_checkpoint(run_dir)
    assert ckpt is not None
    assert rundir.read_driver_state(ckpt)["round"] == summary["rounds"] - 1
    assert summary["last_checkpoint"] == summary["rounds"] - 1


def test_no_tui_prints_a_header_rounds_with_eta_and_the_summary_once(tmp_path, start):
    run_dir = tmp_path / "run"
    p = start(fedhub_up(run_dir, "--rounds", "3"), stdout=subprocess.PIPE,
              stderr=subprocess.DEVNULL, text=True)
    out, _ = p.communicate(timeout=TIMEOUT)
    lines = out.splitlines()
    assert p.returncode == 0, out
    assert lines[0].startswith("fedhub up: starting") and "3 rounds" in lines[0]
    assert "2 clusters" in lines[0] and str(run_dir) in lines[0]
    rounds = [x for x in lines if x.startswith("round ")]
    assert [x.split()[1] for x in rounds] == ["1/3", "2/3", "3/3"]  # counted from 1
    assert all(" ETA " in x for x in rounds)
    summaries = [x for x in lines if "final success" in x]
    assert len(summaries) == 1 and "finished after 3/3 rounds" in summaries[0]
    assert " kJ" in summaries[0] and "learning" in summaries[0]


def test_eta_from_the_session_rounds():
    class Rep:
        def __init__(self, r):
            self.round, self.rounds_total = r, 11

    eta = up.Eta()
    assert eta(Rep(0), now=100.0) is None  # the first round includes start-up
    assert eta(Rep(2), now=104.0) == pytest.approx(8 * 2.0)  # 2 s a round, rounds 3..10 left


def test_output_drops_lines_once_the_stream_is_gone(monkeypatch):
    class Gone:
        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            raise ValueError("no fd")  # nothing to point at /dev/null

    monkeypatch.setattr(sys, "stdout", Gone())
    out = up.Output()
    out("one")  # must not raise
    out("two")
    assert out.lost == {"stdout"}


def test_resume_with_more_trains_that_many_rounds_beyond_those_done(tmp_path, start):
    # Prepare: a finished 2-round run (in this process: what `fedhub up --mode local --rounds 2`
    # runs; the resume below is the command under test)
    run_dir = tmp_path / "run"
    fedhub.train(SMOKE, run_dir=run_dir, mode="local", rounds=2)
    # Execute: --more 2 on resume (not --rounds, which would be the new total)
    p = start([sys.executable, "-m", "fedhub", "up", "--resume", str(run_dir), "--more", "2",
               "--no-tui"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = p.communicate(timeout=TIMEOUT)
    # Assert: 4 rounds in all, said before they ran
    assert p.returncode == 0, out
    assert "the run's total changes from 2 to 4 rounds (2 done)" in out
    assert [x.split()[1] for x in out.splitlines() if x.startswith("round ")] == ["3/4", "4/4"]
    assert rundir.read_summary(run_dir)["rounds"] == 4


def test_resume_with_fewer_rounds_than_done_says_so_and_changes_nothing(tmp_path):
    # Prepare: a finished 3-round run
    run_dir = tmp_path / "run"
    fedhub.train(SMOKE, run_dir=run_dir, mode="local", rounds=3)
    before = (run_dir / rundir.CONFIG).read_bytes()
    # Execute
    res = subprocess.run([sys.executable, "-m", "fedhub", "up", "--resume", str(run_dir),
                          "--rounds", "2", "--no-tui"], capture_output=True, text=True,
                         timeout=TIMEOUT)
    # Assert: the rounds done, not the asked total, and the run as it was
    assert res.returncode == 0, res.stderr
    assert "has 3 rounds done, more than --rounds 2" in res.stdout, res.stdout
    assert (run_dir / rundir.CONFIG).read_bytes() == before
    assert rundir.read_summary(run_dir)["rounds"] == 3


def test_header_says_when_each_local_step_draws_its_own_minibatch(tmp_path):
    from fedhub import config
    from fedhub.commands.up import header_line

    # Prepare / Execute
    plain = header_line(config.load(SMOKE), tmp_path, resume=False)
    step = header_line(config.load(SMOKE, ["protocol.minibatches=step", "protocol.local_steps=3"]),
                       tmp_path, resume=True)
    # Assert
    assert " b=16 B=" in plain and "per step" not in plain and plain.startswith("fedhub up: starting")
    assert " b=16 per step ×3 B=" in step and step.startswith("fedhub up: resuming")


# ---- a resume continues the same run: only how it goes on may change ---------------------------


def _stopped_run_dir(tmp_path):
    """A run dir as `fedhub up` leaves it before its first round commits: its config only."""
    from fedhub import config

    d = tmp_path / "run"
    d.mkdir()
    (d / rundir.CONFIG).write_text(config.dump(config.load(SMOKE)))
    return d


@pytest.mark.parametrize("flags, field", [(["--seed", "99"], "run.seed: 7 -> 99"),
                                          (["--set", "topology.clusters=3"], "topology.clusters: 2 -> 3"),
                                          (["--set", "dqn.hidden=[16]"], "dqn.hidden"),
                                          (["--set", "protocol.K=2"], "protocol.K: 4 -> 2")])
def test_resume_refuses_a_changed_study_before_writing_anything(tmp_path, flags, field):
    d = _stopped_run_dir(tmp_path)
    def files():  # the lock file (an flock taken to look) aside
        return sorted(p.name for p in d.iterdir() if p.name != ".lock"), (d / rundir.CONFIG).read_bytes()

    before = files()
    # Execute
    res = subprocess.run([sys.executable, "-m", "fedhub", "up", "--resume", str(d), "--no-tui",
                          *flags], capture_output=True, text=True, timeout=TIMEOUT)
    # Assert: exit 2 naming the field, the run dir as it was
    assert res.returncode == 2, res.stderr
    assert field in res.stderr and "a resume may change only" in res.stderr
    assert "Traceback" not in res.stderr
    assert files() == before


def test_resume_takes_what_only_changes_how_the_run_goes_on(tmp_path):
    from fedhub.job import prepare

    d = _stopped_run_dir(tmp_path)
    # Execute
    job = prepare.prepare(run_dir=d, resume=True, overrides=[
        "run.rounds=9", "runtime.mode=local", "logging.tensorboard=true", "run.checkpoint_every=1"])
    # Assert
    assert (job.cfg.run.rounds, job.cfg.runtime.mode, job.cfg.logging.tensorboard) == (9, "local", True)


def test_the_driver_refuses_a_changed_config_on_resume_too(tmp_path):
    from fedhub import config
    from fedhub.job import driver

    d = _stopped_run_dir(tmp_path)
    before = (d / rundir.CONFIG).read_bytes()
    # Execute / Assert: the library path checks the same rule, before the config is rewritten
    with pytest.raises(driver.RunError, match=r"run.seed: 7 -> 8"):
        driver.train(config.load(SMOKE, ["run.seed=8"]), d, resume=True)
    assert (d / rundir.CONFIG).read_bytes() == before


def test_the_end_lines_offer_a_film_only_of_a_world_render_draws(tmp_path):
    summary = {"rounds": 3, "last_checkpoint": 2}
    assert "fedhub render" in up.end_lines(summary, tmp_path, film=True)
    assert "fedhub render" not in up.end_lines(summary, tmp_path, film=False)
    assert "fedhub plot" in up.end_lines(summary, tmp_path, film=False)


def test_the_end_lines_quote_the_run_dir_and_offer_the_resume_after_a_stop(tmp_path):
    import shlex

    from fedhub.commands import up

    d = tmp_path / "a b"
    stopped = up.end_lines({"rounds": 2, "stopped": True, "last_checkpoint": 1}, d)
    finished = up.end_lines({"rounds": 2, "last_checkpoint": 1}, d)
    failed = up.end_lines({"rounds": 2, "stopped": True, "error": "x", "last_checkpoint": 1}, d)
    assert f"go on with: fedhub up --resume {shlex.quote(str(d))}" in stopped
    assert "--resume" not in finished and "--resume" not in failed
    plot = next(x for x in finished.splitlines() if "fedhub plot" in x)
    assert shlex.split(plot.split("next: ", 1)[1].split(" · ")[0]) == ["fedhub", "plot", str(d)]


@pytest.mark.parametrize("name", ["../elsewhere", "a/b", "/tmp/x", ".", ".."])
def test_a_run_name_is_one_folder_name(tmp_path, name):
    from fedhub import config

    with pytest.raises(config.ConfigError, match="is not a folder name"):
        config.load(SMOKE, [f"run.name={name}"])
    assert config.load(SMOKE, ["run.name=a b-c_1"]).run.name == "a b-c_1"  # control


def test_one_stop_request_is_said_once(tmp_path, start):
    run_dir = tmp_path / "run"
    p = start(fedhub_up(run_dir, "--rounds", "500"), stdout=subprocess.PIPE,
              stderr=subprocess.PIPE)
    read_until(p.stdout, "round ")
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=TIMEOUT)
    assert p.returncode == 0, err
    said = [x for x in err.decode().splitlines() if "finishing" in x]
    assert len(said) == 1, err
    assert "go on with: fedhub up --resume" in out.decode()
