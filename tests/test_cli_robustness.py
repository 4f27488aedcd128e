"""No command ends in a traceback on a closed pipe, a typo or a missing file.

Every subcommand of `fedhub.cli.COMMANDS` is run three ways: with its stdout closed before it
prints (a real pipe whose reader is gone, as `fedhub ps --json | head` leaves it), with a typo
(an unknown option, a misspelled value), and with a path that does not exist. The typo and
missing-file cases run in-process: an uncaught exception fails the test by itself.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from support import SMOKE

import fedhub
from fedhub import cli

NOPE = "/nonexistent-fedhub-test"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A finished 2-round smoke run (local mode, a few seconds) and a 1-trial sweep spec."""
    base = tmp_path_factory.mktemp("cli")
    run_dir = base / "runs" / "smoke"
    fedhub.train(SMOKE, run_dir=run_dir, mode="local", rounds=2,
                 overrides=["run.checkpoint_every=1", "protocol.eval_every=1"])
    spec = base / "spec.yaml"
    spec.write_text(yaml.safe_dump({
        "name": "t", "base": str(SMOKE), "seeds": [0], "grid": {"protocol.b": [16]},
        "set": {"run.rounds": 2, "protocol.eval_every": 2, "protocol.diag_every": 2,
                "replay.log_experience": False}}))
    return base, run_dir, spec


def _printing(base: Path, run_dir: Path, spec: Path) -> dict[str, list[str]]:
    """One invocation of every command that succeeds and prints (to stdout, mostly)."""
    out = base / "out"
    return {
        "up": ["up", str(SMOKE), "--mode", "local", "--no-tui", "--rounds", "1",
               "--run-dir", str(out / "up")],
        "monitor": ["monitor", str(run_dir), "--once", "--width", "100"],
        "ps": ["ps", "--root", str(run_dir.parent), "--json"],
        "init": ["init", "smoke", "--out", str(out / "init.yaml")],
        "validate": ["validate", "smoke"],
        "schema": ["schema"],
        "plot": ["plot", str(run_dir), "--out", str(out / "fig")],
        "render": ["render", "--out", str(out / "r.png")],
        "export": ["export", str(run_dir), "--out", str(out / "p.pt")],
        "eval": ["eval", str(run_dir), "--episodes", "2"],
        "verify": ["verify", str(run_dir)],
        "chaos": ["chaos", str(run_dir), "kill", "explorer"],  # finished run: an error line
        "sweep": ["sweep", str(spec), "--out", str(base / "sweep"), "--workers", "1",
                  "--no-progress"],  # runs first: report and advise read it
        "report": ["report", str(base / "sweep"), "--out", str(out / "report")],
        "advise": ["advise", str(base / "sweep"), "--out", str(out / "advise")],
        "keys": ["keys", str(out / "keys")],
    }


def test_every_command_is_covered(world):
    assert set(_printing(*world)) == set(cli.COMMANDS)


def test_a_closed_pipe_ends_no_command_in_a_traceback(world):
    # Prepare: the reader end is closed before the command can print anything
    cases = _printing(*world)
    env = {**os.environ, "COLUMNS": "100"}
    # Execute: a few at a time (2 cores)
    results = {}
    names = ["sweep", *[n for n in cases if n not in ("sweep", "report", "advise")],
             "report", "advise"]
    for i in range(0, len(names), 4):
        procs = {}
        for name in names[i:i + 4]:
            p = subprocess.Popen([sys.executable, "-m", "fedhub", *cases[name]], cwd=world[0],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                                 start_new_session=True)
            p.stdout.close()
            procs[name] = p
        for name, p in procs.items():
            try:
                err = p.stderr.read().decode()
                p.wait(timeout=180)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            results[name] = (p.returncode, err)
    # Assert
    for name, (rc, err) in results.items():
        assert "Traceback" not in err, f"fedhub {name}: {err}"
        # rich's console (monitor) ends a broken pipe with exit 1 itself, silently; chaos on a
        # finished run exits 1 ("no live actor matches")
        assert rc in ((0, 1, 141) if name in ("monitor", "chaos") else (0, 2, 141)), \
            f"fedhub {name}: exit {rc}: {err}"
    assert results["ps"][0] == 141 and results["schema"][0] == 141  # they did meet the closed pipe
    assert results["chaos"][0] == 1 and "no live actor" in results["chaos"][1]


@pytest.mark.parametrize("name", cli.COMMANDS)
def test_an_unknown_option_is_a_usage_error(name, capsys, world):
    with pytest.raises(SystemExit) as exc:
        cli.main([*_printing(*world)[name], "--no-such-option"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --no-such-option" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [
    (["evl"], "invalid choice: 'evl'"),
    (["up", "smok"], "built-in: "),
    (["validate", "smoke", "--set", "protocol.k=8"], "did you mean K?"),
    (["validate", "smoke", "--set", "dqn.lr=0"], "dqn.lr: got 0"),
    (["validate", "smoke", "--set", "env.params.failure_penalt=3"], "(did you mean failure_penalty?)"),
    (["init", "smok"], "no built-in config 'smok'"),
    (["render", "--env", "pd_chm", "--out", "x.png"], "unknown env 'pd_chm'"),
    (["render", "--policy", "heuristc", "--out", "x.png"], "heuristc: no such file"),
    (["chaos", ".", "kil", "explorer"], "invalid choice: 'kil'"),
    (["up", "smoke", "--more", "3"], "--more N continues a run"),
    (["init", "--param", "id=CartPole-v1"], "--param sets a keyword argument of a --world"),
    (["advise", ".", "--energy-budget", "-5"], "--energy-budget is joules > 0"),
])
def test_a_typo_says_what_is_wrong(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


MISSING = {
    "up": ["up", f"{NOPE}.yaml"],
    "monitor": ["monitor", NOPE, "--once"],
    "ps": ["ps", NOPE],
    "init": ["init", NOPE],
    "validate": ["validate", f"{NOPE}.yaml"],
    "schema": ["schema", "--out", "/proc/no-such-dir/s.json"],  # a folder that cannot be made
    "plot": ["plot", NOPE],
    "render": ["render", f"{NOPE}.yaml", "--out", "x.png"],
    "export": ["export", NOPE, "--out", "p.pt"],
    "eval": ["eval", NOPE],
    "verify": ["verify", NOPE],
    "chaos": ["chaos", NOPE, "kill", "explorer"],
    "sweep": ["sweep", f"{NOPE}.yaml", "--out", "sw"],
    "report": ["report", NOPE, "--out", "rep"],
    "advise": ["advise", NOPE],
    "keys": ["keys", "/proc/no-such-dir/keys"],
}


def test_every_command_has_a_missing_file_case():
    assert set(MISSING) == set(cli.COMMANDS)


@pytest.mark.parametrize("name", cli.COMMANDS)
def test_a_missing_file_is_named(name, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = cli.main(MISSING[name])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "no-such-dir" in err or NOPE in err
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("name", ["report", "advise"])
@pytest.mark.parametrize("lines", [[], ['{"trial": "a", "status": "failed"}']], ids=["empty", "failed"])
def test_a_sweep_without_a_finished_trial_is_said_not_reported(name, lines, capsys, tmp_path):
    # Prepare: a sweep dir whose table holds no finished trial
    (tmp_path / "sw").mkdir()
    (tmp_path / "sw" / "results.jsonl").write_text("".join(f"{x}\n" for x in lines))
    # Execute
    rc = cli.main([name, str(tmp_path / "sw"), "--out", str(tmp_path / "out")])
    # Assert: exit 1 with what the table holds, and nothing written
    err = capsys.readouterr().err
    assert rc == 1 and "no finished trial" in err, err
    assert ("1 failed" if lines else "no trials") in err
    assert not (tmp_path / "out").exists()
