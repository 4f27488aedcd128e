"""Bring your own world (issue 21): `env.name` as a built-in, an import path or an entry point;
the Gymnasium and PettingZoo adapters behind the batched API; unsupported spaces refused with
the fix named; success, κ and energy pluggable. One process, real third-party envs (Gymnasium
CartPole-v1 / Pendulum-v1, MPE2 simple_spread)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from fedhub import config, envs
from fedhub.envs import registry
from fedhub.envs.core import Outcome

ROOT = Path(__file__).resolve().parents[1]
CARTPOLE = {"id": "CartPole-v1"}
SPREAD = "mpe2.simple_spread_v4:parallel_env"
SPREAD_PARAMS = {"N": 3, "max_cycles": 25, "continuous_actions": False}


# ---- factories the tests import by path (this module is importable as `test_worlds`) -----------

def pendulum_discrete(bins: int = 5):
    return gym.wrappers.DiscretizeAction(gym.make("Pendulum-v1"), bins=bins)


class _DictObs(gym.Env):
    observation_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Discrete(3)})
    action_space = spaces.Discrete(2)


class _ImageObs(gym.Env):
    observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    action_space = spaces.Discrete(2)


def dict_obs():
    return _DictObs()


def image_obs():
    return _ImageObs()


def not_an_env():
    return 42


def kappa_first_half(columns, stage):
    n = len(columns["ep_outcome"])
    return np.arange(n) < n // 2


def spread_with_defaults(**kw):
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env(**kw)


spread_with_defaults.fedhub_defaults = {"success": "return>=-15", "energy_per_step_j": 2.5}


def _validate(env: dict, **sections):
    return config.from_dict({"env": env, **sections})


# ---- names -------------------------------------------------------------------------------------

def test_an_import_path_resolves_and_validates_before_anything_runs():
    # Execute
    cfg = _validate({"name": "gymnasium:make", "params": CARTPOLE, "success": "return>=475"})
    sp = registry.spec("gymnasium:make", CARTPOLE)
    # Assert
    assert cfg.env.world_options() == {"success": "return>=475"}
    assert (sp.obs_dim, sp.n_actions, sp.agents_per_instance, sp.kind) == (4, 2, 1, "gymnasium")


@pytest.mark.parametrize("name, params, field, text", [
    ("no_such_world", {}, "env.name", "entry-point group"),
    ("no_such_module_xyz:make", {}, "env.name", "cannot import 'no_such_module_xyz'"),
    ("gymnasium:no_such_factory", {}, "env.name", "has no 'no_such_factory'"),
    ("test_worlds:not_an_env", {}, "env.name", "must return a gymnasium.Env or a pettingzoo"),
    ("gymnasium:make", {"id": "NoSuchEnv-v9"}, "env.params", "NoSuchEnv"),
    ("test_worlds:pendulum_discrete", {"colour": 3}, "env.params", "colour"),
])
def test_a_bad_world_is_refused_naming_the_field(name, params, field, text):
    # Execute / Assert
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": name, "params": params})
    assert exc.value.path == field
    assert text in str(exc.value)


def test_the_cli_refuses_a_bad_world_with_exit_2(tmp_path):
    # Prepare
    path = tmp_path / "bad.yaml"
    path.write_text("env:\n  name: gymnasium:make\n  params: {id: Pendulum-v1}\n")
    # Execute
    res = subprocess.run([sys.executable, "-m", "fedhub", "validate", str(path)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    # Assert
    assert res.returncode == 2
    assert "env.name" in res.stderr and "DiscretizeAction" in res.stderr


def test_an_entry_point_name_resolves(tmp_path, monkeypatch):
    # Prepare: an installed distribution is a dist-info folder on sys.path.
    dist = tmp_path / "demo_world-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: demo-world\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[fedhub.envs]\ndemo_cartpole = test_worlds:pendulum_discrete\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # Execute
    names = registry.entry_point_names()
    vec = envs.make_vec("demo_cartpole", 1, 2, seed=0, bins=3)
    # Assert
    assert "demo_cartpole" in names
    assert (vec.obs_dim, vec.n_actions, vec.n_agents) == (3, 3, 2)


# ---- unsupported spaces name the space and the fix -----------------------------------------------

@pytest.mark.parametrize("name, params, space, fix", [
    ("gymnasium:make", {"id": "Pendulum-v1"}, "Box(-2.0, 2.0, (1,), float32)", "DiscretizeAction"),
    ("test_worlds:dict_obs", {}, "Dict(", "FlattenObservation"),
    ("test_worlds:image_obs", {}, "Box(0, 255, (8, 8, 3), uint8)", "image"),
    (SPREAD, {"N": 3, "continuous_actions": True}, "Box(0.0, 1.0, (5,), float32)",
     "continuous_actions=False"),
])
def test_an_unsupported_space_is_refused_with_what_would_make_it_work(name, params, space, fix):
    with pytest.raises(registry.WorldError) as exc:
        registry.spec(name, params)
    assert space in str(exc.value) and fix in str(exc.value)


def test_the_suggested_wrapper_makes_the_world_work():
    # Negative control of the test above: Pendulum discretised is accepted and steps.
    vec = envs.make_vec("test_worlds:pendulum_discrete", 2, 1, seed=0, bins=5)
    vec.reset(seed=0)
    res = vec.step(np.array([0, 4]))
    assert vec.n_actions == 5 and res.obs.shape == (2, 3) and res.active.all()


# ---- the Gymnasium adapter ---------------------------------------------------------------------

def test_gymnasium_slots_fly_their_own_copies_and_reset_at_episode_end():
    # Prepare
    vec = envs.make_vec("gymnasium:make", 2, 2, seed=3, **CARTPOLE)
    obs = vec.reset(seed=3)
    ref = gym.make("CartPole-v1")
    # Execute: always push left; every copy falls within a few dozen steps.
    ends, rows = [], []
    for _ in range(60):
        res = vec.step(np.zeros(4, np.int64))
        rows.append(res)
        ends.extend((i, res) for i in np.flatnonzero(res.terminated))
    # Assert: 4 distinct, seeded copies; the step that ends an episode returns its final obs
    # in next_obs and the fresh episode's first obs in obs, with a new episode id.
    assert len({tuple(o) for o in obs}) == 4
    seeds = np.random.SeedSequence(3).generate_state(4)
    assert np.allclose(obs[1], ref.reset(seed=int(seeds[1]))[0])
    assert ends
    i, res = ends[0]
    assert not np.allclose(res.next_obs[i], res.obs[i])
    # 'auto' without info["is_success"]: CartPole's spec has a reward_threshold (475), so a fall
    # after a few dozen steps is a failure, not the success that termination alone would say.
    assert res.info["outcome"][i] == Outcome.HAZARD_FAILURE
    assert rows[-1].info["episode_id"].max() >= 4


def test_auto_success_takes_the_envs_reward_threshold_and_says_so():
    # Execute: the rule in force for CartPole (a threshold) and for a spec without one
    cart = registry.spec("gymnasium:make", CARTPOLE)
    rule = registry.Success.for_env("auto", type("E", (), {"spec": None})())
    # Assert
    assert "reaches 475" in cart.success and "reward_threshold" in cart.success
    assert rule.threshold is None and rule(True, False, 0.0, {}) is True  # termination, as before
    assert registry.Success.for_env("terminated", gym.make("CartPole-v1")).threshold is None


def test_success_rules_decide_the_outcome():
    always_left = lambda obs: np.zeros(len(obs), np.int64)  # noqa: E731
    # Execute: the same episodes under three success rules.
    term = envs.evaluate("gymnasium:make", always_left, 5, 1, world={"success": "terminated"}, **CARTPOLE)
    low = envs.evaluate("gymnasium:make", always_left, 5, 1, world={"success": "return>=5"}, **CARTPOLE)
    high = envs.evaluate("gymnasium:make", always_left, 5, 1, world={"success": "return>=475"}, **CARTPOLE)
    # Assert
    assert term["success_rate"] == 1.0 and low["success_rate"] == 1.0
    assert high["success_rate"] == 0.0 and high["hazard_failure_rate"] == 1.0
    assert term["mean_return"] == low["mean_return"] == high["mean_return"] > 0
    with pytest.raises(config.ConfigError, match="env.success"):
        _validate({"name": "gymnasium:make", "params": CARTPOLE, "success": "return>=lots"})
    with pytest.raises(config.ConfigError, match="env.success"):
        _validate({"name": "pd_chem", "success": "terminated"})


def test_energy_per_step_is_charged_to_the_acting_agent():
    # Execute
    none = envs.evaluate("gymnasium:make", "random", 4, 0, **CARTPOLE)
    some = envs.evaluate("gymnasium:make", "random", 4, 0, world={"energy_per_step_j": 2.0}, **CARTPOLE)
    # Assert: 2 J per step, so energy = 2 x the mean episode length (= mean return in CartPole).
    assert none["energy_fly_j"] == 0.0
    assert some["energy_fly_j"] == pytest.approx(2.0 * some["mean_return"])


# ---- the PettingZoo adapter --------------------------------------------------------------------

def test_pettingzoo_agents_fill_slots_and_copies_reset_when_all_have_left():
    # Prepare: 2 instances of 6 UAV slots = 4 copies of 3-agent simple_spread.
    vec = envs.make_vec(SPREAD, 2, 6, seed=0, **SPREAD_PARAMS)
    obs = vec.reset(seed=0)
    rng = np.random.default_rng(0)
    # Execute: one whole episode (25 cycles), and one step more.
    for _ in range(25):
        res = vec.step(rng.integers(0, vec.n_actions, vec.n_agents))
    after = vec.step(rng.integers(0, vec.n_actions, vec.n_agents))
    # Assert
    assert (vec.obs_dim, vec.n_actions, vec.n_agents) == (18, 5, 12) and obs.shape == (12, 18)
    assert res.truncated.all() and not res.terminated.any()
    assert (res.info["outcome"] == Outcome.TIMEOUT).all() | (res.info["outcome"] == Outcome.SUCCESS).all()
    ep = res.info["episode_id"]
    assert list(ep) == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]  # one episode per copy
    assert after.active.all() and (after.info["episode_id"] >= 4).all()  # fresh episodes


def test_a_multi_agent_world_needs_whole_copies_per_instance():
    with pytest.raises(registry.WorldError, match="multiple of 3"):
        envs.make_vec(SPREAD, 1, 4, seed=0, **SPREAD_PARAMS)
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": SPREAD, "params": SPREAD_PARAMS},
                  topology={"clusters": 1, "uavs_per_cluster": 4, "explorer_uavs": 4,
                            "envs_per_explorer": 1}, protocol={"K": 2, "eval_uavs": 3})
    assert exc.value.path == "topology.explorer_uavs" and "multiple of 3" in str(exc.value)
    ok = _validate({"name": SPREAD, "params": SPREAD_PARAMS},
                   topology={"clusters": 1, "uavs_per_cluster": 6, "explorer_uavs": 6,
                             "envs_per_explorer": 2}, protocol={"K": 2, "eval_uavs": 3})
    assert ok.env.name == SPREAD


def test_a_factory_supplies_its_defaults_and_the_config_overrides_them():
    name = "test_worlds:spread_with_defaults"
    own = envs.evaluate(name, "random", 2, 0, 3, **SPREAD_PARAMS)
    over = envs.evaluate(name, "random", 2, 0, 3, world={"energy_per_step_j": 0.0}, **SPREAD_PARAMS)
    assert own["energy_fly_j"] == pytest.approx(2.5 * 25)
    assert over["energy_fly_j"] == 0.0 and own["mean_return"] == over["mean_return"]


# ---- κ -----------------------------------------------------------------------------------------

def test_kappa_defaults_to_successful_episodes_and_is_pluggable():
    cols = {"ep_outcome": np.array([1, 0, 2, 1, 4], np.int8),
            "ep_closest": np.zeros(5, np.float32)}
    default = envs.key_indicator("gymnasium:make", cols, "discovery")
    custom = envs.key_indicator("gymnasium:make", cols, "refinement",
                                world={"kappa": "test_worlds:kappa_first_half"})
    assert default.tolist() == [True, False, False, True, False]
    # index 1 is an episode still in flight (outcome 0): unresolved, so it carries no κ (issue 20)
    assert custom.tolist() == [True, False, False, False, False]
    with pytest.raises(config.ConfigError, match="env.kappa"):
        _validate({"name": "gymnasium:make", "params": CARTPOLE, "kappa": "test_worlds:CARTPOLE"})


# ---- the built-ins stay on their own path ----------------------------------------------------------

def test_builtin_worlds_are_untouched_by_the_registry():
    vec = envs.make_vec("pd_chem", 2, 2, seed=0)
    assert type(vec).__name__ == "PDChemVec" and registry.spec("sd_fire").kind == "builtin"
    assert envs.baseline_names("gymnasium:make") == ("random",)


def test_init_world_writes_a_config_that_validates(tmp_path):
    # Execute
    out = tmp_path / "mine.yaml"
    res = subprocess.run([sys.executable, "-m", "fedhub", "init", "--world", "gymnasium:make",
                          "--param", "id=CartPole-v1", "--out", str(out)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    bad = subprocess.run([sys.executable, "-m", "fedhub", "init", "--world", "gymnasium:make",
                          "--param", "id=Pendulum-v1", "--out", str(tmp_path / "bad.yaml")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    # Assert
    assert res.returncode == 0, res.stderr
    cfg = config.load(out)
    assert cfg.env.name == "gymnasium:make" and cfg.env.params == CARTPOLE
    assert "env.success" in textwrap.dedent(out.read_text()) or "success:" in out.read_text()
    assert bad.returncode == 2 and "DiscretizeAction" in bad.stderr and not (tmp_path / "bad.yaml").exists()


def test_the_twenty_line_world_of_the_docs_trains(tmp_path, monkeypatch):
    # Prepare: docs/worlds.md's example, verbatim, as the package my_pkg.
    doc = (ROOT / "docs" / "worlds.md").read_text()
    code = doc.split("```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) <= 25
    (tmp_path / "my_pkg").mkdir()
    (tmp_path / "my_pkg" / "__init__.py").write_text("")
    (tmp_path / "my_pkg" / "worlds.py").write_text(code)
    monkeypatch.syspath_prepend(str(tmp_path))
    from fedhub.job import driver

    # Execute: validated, then a short local run through the whole round protocol.
    cfg = config.from_dict({
        "run": {"rounds": 4, "checkpoint_every": 4},
        "env": {"name": "my_pkg.worlds:make_env", "params": {"length": 4}, "max_episode_steps": 40},
        "topology": {"clusters": 1, "uavs_per_cluster": 2, "explorer_uavs": 2, "envs_per_explorer": 2},
        "protocol": {"budget": 64, "K": 2, "b": 16, "local_steps": 2, "learn_starts": 64,
                     "eval_every": 2, "eval_episodes": 4, "eval_uavs": 1, "diag_every": 2,
                     "diag_samples": 64},
        "replay": {"capacity": 1024, "log_experience": False}, "dqn": {"hidden": [16]},
        "runtime": {"mode": "local"}})
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    summary = driver.train(cfg, run_dir)
    # Assert: every round ran and the factory's own success rule was used (the corridor's
    # is_success): the random baseline walks to the end of a 4-cell corridor sometimes.
    assert summary["rounds"] == 4 and summary["final_success_rate"] is not None
    assert envs.evaluate("my_pkg.worlds:make_env", "random", 20, 0, length=2)["success_rate"] > 0


def test_the_docs_commands_find_a_world_package_in_the_current_folder(tmp_path):
    # Prepare: the docs' corridor as my_pkg beside the config, as a user follows the page
    doc = (ROOT / "docs" / "worlds.md").read_text()
    (tmp_path / "my_pkg").mkdir()
    (tmp_path / "my_pkg" / "__init__.py").write_text("")
    (tmp_path / "my_pkg" / "worlds.py").write_text(doc.split("```python\n", 1)[1].split("```", 1)[0])
    exe = Path(sys.executable).with_name("fedhub")  # the console script: no cwd on its sys.path
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # Execute
    init = subprocess.run([str(exe), "init", "--world", "my_pkg.worlds:make_env", "--param",
                           "length=12", "--out", "corridor.yaml"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    check = subprocess.run([str(exe), "validate", "corridor.yaml"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    elsewhere = subprocess.run([str(exe), "validate", str(tmp_path / "corridor.yaml")],
                               cwd=tmp_path.parent, env=env, capture_output=True, text=True,
                               timeout=120)
    # Assert: found from its folder; from another folder, the error says where it looked
    assert init.returncode == 0, init.stderr
    assert check.returncode == 0, check.stderr
    assert elsewhere.returncode == 2 and "the current folder was searched too" in elsewhere.stderr
