"""Third-party worlds through the whole product (issue 21): Gymnasium's CartPole-v1 and MPE2's
multi-agent simple_spread each train under `fedhub up` in process mode; `fedhub verify`,
`monitor --once`, `eval` and `export` work on the run; `fedhub sweep` runs trials of one.

Learning above random is the system's own evaluator (`fedhub eval --json`: the greedy policy
and the random policy on the same fresh-seed episodes, mean return). The control that makes
the margin meaningful: the same run with a learning rate of 1e-9 (computes everything, moves θ
by nothing measurable) must NOT pass it. Measured while writing this (the configs' seeds;
deterministic): CartPole 81.6 vs random 23.7 (lr = 1e-9: 9.5), simple_spread -25.7 vs random
-32.0 (lr = 1e-9: -71.3).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import fedhub
from fedhub import cli
from fedhub.tools import verify

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"cartpole": ROOT / "configs" / "cartpole.yaml",
           "simple_spread": ROOT / "configs" / "simple_spread.yaml"}
#: The greedy policy's mean evaluation return must exceed random's by this much (same episodes).
MARGINS = {"cartpole": 30.0, "simple_spread": 3.0}
EVAL_EPISODES = {"cartpole": 32, "simple_spread": 16}


def _fedhub(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """`python -m fedhub ARGS` in its own process group, killed with all its children if it
    outlives `timeout` or the test fails while it runs."""
    p = subprocess.Popen([sys.executable, "-m", "fedhub", *args], cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _eval(run_dir: Path, world: str) -> dict:
    res = _fedhub("eval", str(run_dir), "--episodes", str(EVAL_EPISODES[world]), "--json")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def _learned(ev: dict, world: str) -> bool:
    return ev["policy"]["mean_return"] >= ev["random"]["mean_return"] + MARGINS[world]


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def trained(request, tmp_path_factory):
    """One `fedhub up CONFIG --no-tui` (process mode) per world, shared by the checks below."""
    world = request.param
    run_dir = tmp_path_factory.mktemp(world) / "run"
    res = _fedhub("up", str(CONFIGS[world]), "--no-tui", "--run-dir", str(run_dir))
    return world, run_dir, res


@pytest.mark.slow
def test_a_third_party_world_trains_in_process_mode_and_verifies(trained):
    world, run_dir, res = trained
    # Assert: the run finished, every actor was a process, the books balance.
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mode"] == "process" and summary["rounds"] == summary["rounds_total"]
    verify = _fedhub("verify", str(run_dir))
    assert verify.returncode == 0 and "OK" in verify.stdout, verify.stdout + verify.stderr
    monitor = _fedhub("monitor", str(run_dir), "--once", "--width", "120")
    assert monitor.returncode == 0, monitor.stderr
    assert f"{summary['rounds_total']}/{summary['rounds_total']}" in monitor.stdout


@pytest.mark.slow
def test_a_third_party_world_learns_above_random(trained):
    world, run_dir, res = trained
    assert res.returncode == 0, res.stderr[-3000:]
    # Execute
    ev = _eval(run_dir, world)
    print(f"\n{world}: policy return {ev['policy']['mean_return']:.2f} vs random "
          f"{ev['random']['mean_return']:.2f}")
    # Assert
    assert "heuristic" not in ev  # a third-party world has no hand-written baseline
    assert _learned(ev, world), ev


@pytest.mark.slow
@pytest.mark.parametrize("world", sorted(CONFIGS))
def test_a_learner_that_does_not_move_theta_fails_the_same_check(world, tmp_path, capsys):
    # Prepare / Execute: the same run (local mode: same results, fewer processes), lr = 1e-9,
    # trained and evaluated in this process (the same code as `fedhub up` and `fedhub eval`,
    # whose own processes the tests above run; each would import torch again, ~2.5 CPU-s).
    run_dir = tmp_path / "run"
    summary = fedhub.train(CONFIGS[world], run_dir=run_dir, mode="local",
                           overrides=["dqn.lr=1e-9"])
    assert summary["rounds"] == summary["rounds_total"]
    rep = verify.verify(run_dir)  # what `fedhub up` checks before it exits 0
    assert rep.ok, rep.problems
    capsys.readouterr()
    assert cli.main(["eval", str(run_dir), "--episodes", str(EVAL_EPISODES[world]),
                     "--json"]) == 0
    ev = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    print(f"\n{world} lr=1e-9: policy return {ev['policy']['mean_return']:.2f} vs random "
          f"{ev['random']['mean_return']:.2f}")
    # Assert
    assert not _learned(ev, world), ev


@pytest.mark.slow
def test_export_writes_a_policy_that_acts_in_the_world(trained, tmp_path):
    from fedhub import envs
    from fedhub.tools import policies

    world, run_dir, res = trained
    assert res.returncode == 0, res.stderr[-3000:]
    # Execute
    out = tmp_path / "policy.pt"
    exp = _fedhub("export", str(run_dir), "--out", str(out))
    pol = policies.load_policy(out)
    # Assert: the sidecar names the world, its params and options; the policy flies it.
    assert exp.returncode == 0, exp.stderr
    cfg_env = json.loads(json.dumps(__import__("yaml").safe_load((run_dir / "config.yaml").read_text())["env"]))
    assert pol.world == cfg_env["name"] and pol.env_params == cfg_env["params"]
    assert pol.world_options["success"] == cfg_env["success"]
    vec = pol.make_vec(1, 3 if world == "simple_spread" else 1, seed=0)
    step = vec.step(pol.act(vec.reset(seed=0)))
    assert step.active.all()
    assert envs.baseline_names(pol.world) == ("random",)
    # The README's loops: the world's own env from make_env(), acted on by policy(obs)
    env, steps = pol.make_env(), 0
    obs, _info = env.reset(seed=0)
    if world == "cartpole":  # a Gymnasium Env: one observation -> an int
        done = False
        while not done and steps < 600:
            obs, _r, term, trunc, _info = env.step(pol(obs))
            done, steps = term or trunc, steps + 1
        assert done
    else:  # a PettingZoo ParallelEnv: obs dict -> action dict
        while env.agents and steps < 600:
            obs, *_ = env.step(pol(obs))
            steps += 1
        assert not env.agents


@pytest.mark.slow
def test_a_sweep_runs_trials_of_a_third_party_world(tmp_path):
    # Prepare
    spec = tmp_path / "sweep.yaml"
    spec.write_text(f"name: cartpole_k\nbase: [{CONFIGS['cartpole']}]\n"
                    "set:\n  run.rounds: 3\n  protocol.learn_starts: 256\n"
                    "  protocol.eval_every: 3\n  protocol.diag_every: 3\n"
                    "grid:\n  protocol.K: [1, 2]\nseeds: [0]\n")
    # Execute
    res = _fedhub("sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "1",
                  "--no-progress")
    # Assert
    assert res.returncode == 0, res.stderr[-3000:]
    rows = (tmp_path / "out" / "results.csv").read_text().splitlines()
    assert len(rows) == 3, rows  # header + one row per trial
