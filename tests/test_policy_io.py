"""A trained policy you can use: export -> torch.load(weights_only=True) -> eval reproduces the
run's own test success on the same episodes; load_policy acts in the PettingZoo and batched APIs;
render and eval take run dirs and exported files; bad sources exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from support import ROOT

import fedhub
from fedhub import cli, envs
from fedhub.protocol import metrics
from fedhub.rl import dqn
from fedhub.tools import policies

LEARN_CHECK = ROOT / "configs" / "learn_check.yaml"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """30 rounds of configs/learn_check.yaml (local mode, ~7 s): evaluated and checkpointed after
    rounds 10, 20, 30 (the last two kept); success is well above 0 by round 20."""
    run_dir = tmp_path_factory.mktemp("policy") / "run"
    summary = fedhub.train(LEARN_CHECK, run_dir=run_dir, mode="local", rounds=30,
                           overrides=["run.checkpoint_every=10", "protocol.eval_every=10"])
    evals = {e["round"]: e["success_rate"] for e in summary["evaluations"]}
    return run_dir, evals


def _eval_json(capsys, *argv) -> dict:
    capsys.readouterr()
    assert cli.main(["eval", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("round_", [20, 30])
def test_export_weights_only_then_eval_gives_the_runs_own_success(trained, tmp_path, capsys, round_):
    # Prepare
    run_dir, evals = trained
    run_success = evals[round_ - 1]  # files and summaries number rounds from 0
    assert run_success > 0.05  # a policy that learned: equality below is not 0 == 0
    out = tmp_path / "policy.pt"
    # Execute
    assert cli.main(["export", str(run_dir), "--round", str(round_), "--out", str(out)]) == 0
    state = torch.load(out, weights_only=True)
    side = json.loads((tmp_path / "policy.json").read_text())
    res = _eval_json(capsys, str(out))
    # Assert: a plain state_dict of QNet with the sidecar's architecture
    sizes = side["architecture"]["layer_sizes"]
    assert sizes == [12, 64, 64, 11]
    net = dqn.QNet(sizes)
    net.load_state_dict(state)
    with np.load(run_dir / "checkpoints" / f"round-{round_ - 1:06d}" / "global.npz") as z:
        np.testing.assert_array_equal(state["l0.weight"].numpy(), z["theta/l0.weight"])
    assert side["world"] == "pd_chem" and side["round"] == round_ - 1
    assert side["observation_space"]["shape"] == [12] and side["action_space"]["n"] == 11
    assert side["config_hash"] == policies.config_hash(run_dir)
    assert side["evaluation"]["seed"] == metrics.eval_seed(3, round_ - 1)
    # ... and the run's own evaluation, reproduced on the same episodes
    assert res["success_rate"] == run_success
    assert res["run_success_rate"] == run_success
    assert res["n_uav_episodes"] == 16 * 8
    assert set(res) >= {"policy", "random", "heuristic", "hazard_failure_rate", "timeout_rate"}
    assert res["random"]["success_rate"] < res["success_rate"]


def test_export_to_a_directory_or_a_failing_write_leaves_no_temporary_file(trained, tmp_path,
                                                                           capsys, monkeypatch):
    run_dir, _evals = trained
    # Execute / Assert: a directory as --out is named, nothing written in it
    (tmp_path / "d").mkdir()
    assert cli.main(["export", str(run_dir), "--out", str(tmp_path / "d")]) == 2
    assert "is a directory" in capsys.readouterr().err and list((tmp_path / "d").iterdir()) == []
    # ... and a write that fails midway (here torch.save) leaves neither the file nor its .tmp
    def broken_save(obj, f):
        Path(f).write_bytes(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", broken_save)
    assert cli.main(["export", str(run_dir), "--out", str(tmp_path / "p.pt")]) == 2
    assert "No space left" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_eval_of_the_run_dir_equals_eval_of_the_export(trained, tmp_path, capsys):
    run_dir, evals = trained
    out = tmp_path / "p.pt"
    assert cli.main(["export", str(run_dir), "--out", str(out)]) == 0
    capsys.readouterr()
    a = _eval_json(capsys, str(run_dir), "--episodes", "5", "--seed", "11")
    b = _eval_json(capsys, str(out), "--episodes", "5", "--seed", "11")
    for who in ("policy", "random", "heuristic"):
        assert a[who] == b[who]
    assert a["run_success_rate"] is None  # other episodes than the run's: no claim
    # The same episodes for the three policies: the heuristic's figure is that of envs.evaluate.
    assert a["heuristic"] == envs.evaluate("pd_chem", "heuristic", 5, 11, 8)


def test_load_policy_acts_in_pettingzoo_and_batched_apis(trained):
    run_dir, _ = trained
    pol = fedhub.load_policy(run_dir)
    # PettingZoo: obs dict -> action dict, for a whole episode
    env = pol.make_env(n_uavs=3, seed=5)
    obs, _ = env.reset(seed=5)
    steps = 0
    while env.agents:
        actions = pol(obs)
        assert set(actions) == set(obs) and all(isinstance(a, int) for a in actions.values())
        obs, *_ = env.step(actions)
        steps += 1
    assert 0 < steps <= 80
    # Batched: [n, obs_dim] -> int64 [n], the argmax of the torch network
    vec = pol.make_vec(n_envs=4, n_uavs=2, seed=1)
    o = vec.reset()
    acts = pol(o)
    assert acts.shape == (8,) and acts.dtype == np.int64
    with torch.no_grad():
        q = pol.to_torch()(torch.from_numpy(o)).numpy()
    np.testing.assert_array_equal(acts, q.argmax(1))
    assert pol(o[0]) == int(acts[0])  # one observation -> one int
    with pytest.raises(policies.PolicyError, match="takes"):
        pol(np.zeros((2, 13), np.float32))


def test_render_takes_run_dirs_and_exports(trained, tmp_path, capsys):
    run_dir, _ = trained
    pt = tmp_path / "policy.pt"
    assert cli.main(["export", str(run_dir), "--out", str(pt)]) == 0
    for src in (run_dir, pt, run_dir / "checkpoints" / "round-000029"):
        png = tmp_path / f"{Path(src).name}.png"
        assert cli.main(["render", "--policy", str(src), "--out", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A PD-Chem network in SD-Fire: refused with the spaces named, exit 2, no PNG
    bad = tmp_path / "bad.png"
    assert cli.main(["render", "--env", "sd_fire", "--policy", str(pt), "--out", str(bad)]) == 2
    assert "obs_dim 12" in capsys.readouterr().err and not bad.exists()


def test_bad_sources_exit_2(trained, tmp_path, capsys):
    run_dir, _ = trained
    assert cli.main(["export", str(run_dir), "--round", "5", "--out", str(tmp_path / "x.pt")]) == 2
    assert "kept: 20, 30" in capsys.readouterr().err
    assert cli.main(["eval", str(tmp_path / "missing.pt")]) == 2
    assert cli.main(["eval", str(run_dir), "--world", "sd_fire"]) == 2
    assert cli.main(["eval", str(run_dir), "--world", "nowhere"]) == 2
    pickled = tmp_path / "obj.pt"
    torch.save({"net": Path("x")}, pickled)  # an arbitrary object: refused by weights_only
    assert cli.main(["eval", str(pickled)]) == 2
    assert "weights_only" in capsys.readouterr().err
    empty = tmp_path / "empty_run"
    empty.mkdir()
    (empty / "config.yaml").write_text("{}\n")
    assert cli.main(["export", str(empty), "--out", str(tmp_path / "y.pt")]) == 2
    assert "no complete checkpoint" in capsys.readouterr().err
