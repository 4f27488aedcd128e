"""User-supplied worlds that misbehave are stopped with a message that names them.

1. A world module or factory that exits (`sys.exit`, SystemExit, any BaseException but a real
   Ctrl-C) or fails at import (RuntimeError, SyntaxError) is a config error on `env.name` /
   `env.params` (exit 2 from the CLI), not a silent exit 0 or a raw traceback.
2. A non-finite reward or observation (NaN, inf, or finite in float64 and inf as float32) stops
   the adapter's step, naming the world, the slot (its agent) and the step.
3. An observation outside its declared space (a Box's shape, a Discrete's range: -1 used to be
   one-hot encoded at the last index) or a reward that is not a real number: the same.
4. A Box observation space with no elements is refused by validation, naming the space.

Each fix has a negative control: the well-behaved version of the same world passes. The fake
worlds below are importable as `test_world_hardening:<factory>`.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from pettingzoo import ParallelEnv

from fedhub import config, envs
from fedhub.envs import registry
from fedhub.envs.adapters.base import ObsError, obs_encoder

NAME = "test_world_hardening:probe"
PZ_NAME = "test_world_hardening:pz_probe"
#: `bad_reward=NONE` / `bad_obs=NONE`: the probe returns None (None itself means "no override").
NONE = "<None>"
SPACES = {
    "box": lambda: spaces.Box(-1.0, 1.0, (3,)),
    "discrete": lambda: spaces.Discrete(4),
    "discrete_from_1": lambda: spaces.Discrete(4, start=1),
    "multibinary": lambda: spaces.MultiBinary(3),
    "empty": lambda: spaces.Box(0.0, 1.0, (0,)),
    "empty_2d": lambda: spaces.Box(0.0, 1.0, (3, 0)),
    "one": lambda: spaces.Box(0.0, 1.0, (1,)),
}


# ---- the fake worlds ---------------------------------------------------------------------------

class Probe(gym.Env):
    """A Gymnasium world that misbehaves on cue: action 1 returns `bad_obs` / `bad_reward`
    instead of a good observation and reward 1.0; `reset_obs` replaces the first observation.
    Episodes last `length` steps (terminated)."""

    metadata: dict = {}

    def __init__(self, space="box", bad_obs=None, bad_reward=None, reset_obs=None, length=5,
                 exit_in=None):
        self.observation_space = SPACES[space]()
        self.action_space = spaces.Discrete(2)
        self.spec = EnvSpec(id="Probe-v0")
        self.bad_obs, self.bad_reward, self.reset_obs = bad_obs, bad_reward, reset_obs
        self.length, self.exit_in = length, exit_in

    def _good(self):
        sp = self.observation_space
        if isinstance(sp, spaces.Discrete):
            return int(sp.start) + 1
        return np.zeros(sp.shape, sp.dtype)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        if self.exit_in == "reset":
            sys.exit(0)
        return (self._good() if self.reset_obs is None else self.reset_obs), {}

    def step(self, action):
        self.t += 1
        if self.exit_in == "step":
            sys.exit(0)
        if self.exit_in == "step_error":
            raise RuntimeError("the world's own bug")
        obs, reward = self._good(), 1.0
        if action == 1:
            if self.bad_obs is not None:
                obs = None if self.bad_obs is NONE else self.bad_obs
            if self.bad_reward is not None:
                reward = None if self.bad_reward is NONE else self.bad_reward
        return obs, reward, self.t >= self.length, False, {}


def probe(**kw):
    return Probe(**kw)


class PZProbe(ParallelEnv):
    """A 2-agent ParallelEnv ('a', 'b'); agent 'b' acting 1 returns `bad_obs` / `bad_reward`."""

    metadata = {"name": "pz_probe_v0"}

    def __init__(self, space="box", bad_obs=None, bad_reward=None, length=4):
        self.possible_agents = ["a", "b"]
        self.agents = []
        self._space = SPACES[space]()
        self.bad_obs, self.bad_reward, self.length = bad_obs, bad_reward, length

    def observation_space(self, agent):
        return self._space

    def action_space(self, agent):
        return spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        self.agents, self.t = list(self.possible_agents), 0
        return {a: np.zeros(3, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        obs = {a: np.full(3, 0.5, np.float32) for a in self.agents}
        rew = {a: 1.0 for a in self.agents}
        if actions.get("b") == 1:
            if self.bad_obs is not None:
                obs["b"] = self.bad_obs
            if self.bad_reward is not None:
                rew["b"] = self.bad_reward
        done = self.t >= self.length
        flags = {a: False for a in self.agents}
        trunc = {a: done for a in self.agents}
        infos = {a: {} for a in self.agents}
        if done:
            self.agents = []
        return obs, rew, flags, trunc, infos


def pz_probe(**kw):
    return PZProbe(**kw)


class _Calls:
    n = 0


def exits_on_second_copy():
    """A factory that works once (the probe) and exits when asked for a copy."""
    _Calls.n += 1
    if _Calls.n > 1:
        sys.exit(0)
    return Probe()


def interrupted():
    raise KeyboardInterrupt


class _NoObservationSpace(gym.Env):
    action_space = spaces.Discrete(2)


def no_observation_space():
    return _NoObservationSpace()


class _ExitsOnClose(Probe):
    def close(self):
        sys.exit(0)


def exits_on_close():
    return _ExitsOnClose()


def _validate(env: dict):
    return config.from_dict({"env": env})


def _gym_vec(**params):
    vec = envs.make_vec(NAME, 1, 2, seed=0, **params)
    vec.reset(seed=0)
    return vec


def _pz_vec(**params):
    vec = envs.make_vec(PZ_NAME, 2, 2, seed=0, **params)  # 2 copies: agents a, b of copy 1 = slots 2, 3
    vec.reset(seed=0)
    return vec


# ---- 1. a world module or factory that exits or fails ----------------------------------------------

@pytest.mark.parametrize("source, text", [
    ("import sys\nsys.exit(0)\n", "SystemExit(0)"),
    ("raise SystemExit\n", "SystemExit(None)"),
    ("raise SystemExit(3)\n", "SystemExit(3)"),
    ("class Halt(BaseException):\n    pass\nraise Halt('stop here')\n", "Halt: stop here"),
    ("raise RuntimeError('no GPU here')\n", "RuntimeError: no GPU here"),
    ("def make(:\n    pass\n", "SyntaxError"),
], ids=["sys_exit_0", "bare_system_exit", "system_exit_3", "base_exception", "runtime_error",
        "syntax_error"])
def test_a_world_module_that_exits_or_fails_at_import_is_a_config_error(source, text, tmp_path,
                                                                      monkeypatch, request):
    # Prepare: a module of its own name per case (a failed import is not cached, but be sure)
    mod = f"hardening_{request.node.callspec.id}"
    (tmp_path / f"{mod}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    # Execute
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": f"{mod}:make"})
    # Assert: the field, the world, what it raised and where
    assert exc.value.path == "env.name"
    assert f"importing {mod!r} failed" in str(exc.value) and text in str(exc.value)
    assert f"{mod}.py" in str(exc.value)


def test_the_same_folder_with_a_working_world_module_validates(tmp_path, monkeypatch):
    # Negative control of the test above: a module that imports cleanly is accepted.
    (tmp_path / "hardening_good.py").write_text(
        "from test_world_hardening import probe\n\ndef make():\n    return probe()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = _validate({"name": "hardening_good:make"})
    assert cfg.env.name == "hardening_good:make"


@pytest.mark.parametrize("params, field", [({}, "env.name"), ({"length": 3}, "env.params")])
def test_a_factory_that_exits_is_a_config_error(params, field, tmp_path, monkeypatch):
    # Prepare
    (tmp_path / "hardening_exit_factory.py").write_text(
        "import sys\n\ndef make(length=5):\n    sys.exit(0)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # Execute
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": "hardening_exit_factory:make", "params": params})
    # Assert: on env.params when there are params to blame, else on env.name
    assert exc.value.path == field
    assert "hardening_exit_factory:make(" in str(exc.value) and "SystemExit(0)" in str(exc.value)
    assert "hardening_exit_factory.py:4" in str(exc.value)


def test_an_entry_point_whose_module_exits_is_a_config_error(tmp_path, monkeypatch):
    # Prepare: an installed distribution (a dist-info folder) whose world module exits at import
    dist = tmp_path / "exit_world-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: exit-world\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[fedhub.envs]\nexit_world = hardening_ep_mod:make\n")
    (tmp_path / "hardening_ep_mod.py").write_text("raise SystemExit(0)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    # Execute
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": "exit_world"})
    # Assert
    assert exc.value.path == "env.name"
    assert "entry point 'exit_world'" in str(exc.value) and "SystemExit(0)" in str(exc.value)


def test_a_factory_that_exits_when_asked_for_a_copy_is_a_world_error():
    # Prepare
    _Calls.n = 0
    # Execute: the probe env is made, the second slot's copy exits
    with pytest.raises(registry.WorldError) as exc:
        envs.make_vec("test_world_hardening:exits_on_second_copy", 1, 2, seed=0)
    # Assert
    assert exc.value.field == "name" and "SystemExit(0)" in str(exc.value)
    _Calls.n = 0
    assert envs.make_vec("test_world_hardening:exits_on_second_copy", 1, 1, seed=0).n_agents == 1


def test_a_keyboard_interrupt_passes_as_the_users_ctrl_c():
    # A factory's KeyboardInterrupt cannot be told from Ctrl-C: it stops fedhub, unconverted.
    with pytest.raises(KeyboardInterrupt):
        registry.build_env("test_world_hardening:interrupted", {})


@pytest.mark.parametrize("where", ["reset", "step"])
def test_a_world_that_exits_in_reset_or_step_is_a_world_error(where):
    # Prepare
    vec = envs.make_vec(NAME, 1, 2, seed=0, exit_in=where)
    # Execute
    with pytest.raises(registry.WorldError) as exc:
        vec.reset(seed=0)
        vec.step([0, 0])
    # Assert
    assert f"env.{where}() failed" in str(exc.value) and "SystemExit(0)" in str(exc.value)
    assert "'Probe-v0'" in str(exc.value)


def test_an_ordinary_error_in_a_step_keeps_its_type_and_traceback():
    # Negative control of the exit rule at run time: only exits are converted.
    vec = _gym_vec(exit_in="step_error")
    with pytest.raises(RuntimeError, match="the world's own bug"):
        vec.step([0, 0])


def test_an_env_whose_spaces_cannot_be_read_is_a_config_error():
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": "test_world_hardening:no_observation_space"})
    assert exc.value.path == "env.name"
    assert "reading the env's spaces failed: AttributeError" in str(exc.value)
    assert "observation_space" in str(exc.value)


def test_a_probe_env_that_exits_on_close_does_not_end_validation():
    # Closing the probe must not mask the answer: the world is checked and accepted.
    assert registry.spec("test_world_hardening:exits_on_close", {}).obs_dim == 3
    envs.make_vec("test_world_hardening:exits_on_close", 1, 2, seed=0).close()


def _module_world(tmp_path, name: str, source: str) -> None:
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))


def test_the_cli_refuses_a_world_that_exits_or_fails_at_import_with_exit_2(tmp_path):
    # Prepare: three worlds beside their configs (the current folder is searched)
    _module_world(tmp_path, "exits_world", """
        import sys

        def make():
            sys.exit(0)
        """)
    _module_world(tmp_path, "broken_world", "raise RuntimeError('no GPU here')\n")
    _module_world(tmp_path, "fine_world", """
        import gymnasium as gym

        def make():
            return gym.make("CartPole-v1")
        """)
    for name in ("exits_world", "broken_world", "fine_world"):
        (tmp_path / f"{name}.yaml").write_text(f"env:\n  name: {name}:make\n"
                                               "  success: return>=475\n")

    def fedhub(*args):
        return subprocess.run([sys.executable, "-m", "fedhub", *args], cwd=tmp_path,
                              capture_output=True, text=True, timeout=180)

    # Execute
    exits_validate = fedhub("validate", "exits_world.yaml")
    exits_up = fedhub("up", "exits_world.yaml", "--run-dir", str(tmp_path / "run"))
    broken = fedhub("validate", "broken_world.yaml")
    fine = fedhub("validate", "fine_world.yaml")
    # Assert: exit 2 with the field and the exception, no traceback; the good world passes
    for res in (exits_validate, exits_up):
        assert res.returncode == 2, (res.stdout, res.stderr)
        assert "env.name" in res.stderr and "SystemExit(0)" in res.stderr
        assert "Traceback" not in res.stderr
    assert broken.returncode == 2 and "RuntimeError: no GPU here" in broken.stderr
    assert "env.name" in broken.stderr and "Traceback" not in broken.stderr
    assert fine.returncode == 0, fine.stderr


# ---- 2. non-finite rewards and observations --------------------------------------------------------

@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), 1e39])
def test_a_non_finite_reward_stops_the_step_naming_world_slot_and_step(value):
    # Prepare: slot 1 acts 1 at its second step
    vec = _gym_vec(bad_reward=value)
    vec.step([0, 0])
    # Execute
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 1])
    # Assert
    msg = str(exc.value)
    assert "env.name 'test_world_hardening:probe' (id 'Probe-v0')" in msg
    assert "UAV slot 1, at step 2 of its episode" in msg
    assert "reward" in msg and "not finite" in msg and repr(value) in msg


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e39])
def test_a_non_finite_observation_stops_the_step_naming_world_slot_and_step(value):
    vec = _gym_vec(bad_obs=np.array([0.0, value, 0.0]))
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 1])
    msg = str(exc.value)
    assert "'Probe-v0'" in msg and "UAV slot 1, at step 1" in msg
    assert "observation is not finite" in msg and "index 1" in msg


def test_a_non_finite_first_observation_stops_the_reset():
    vec = envs.make_vec(NAME, 1, 2, seed=0, reset_obs=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(registry.WorldError, match="UAV slot 0, at reset: the observation is not finite"):
        vec.reset(seed=0)


def test_finite_values_up_to_the_float32_limit_pass_across_episode_ends():
    # Negative control: the largest float32 reward and observation are finite; ten steps cross
    # two episode ends (length 4), so the auto-reset's first observations are checked too.
    big = float(np.finfo(np.float32).max)
    vec = _gym_vec(bad_reward=big, bad_obs=np.array([big, -big, 0.0]), length=4)
    rewards, ends = [], 0
    for _ in range(10):
        res = vec.step([0, 1])
        rewards.append(res.reward)
        ends += int(res.terminated.sum())
    assert ends == 4 and np.isfinite(np.array(rewards)).all()
    assert rewards[0].tolist() == [1.0, np.float32(big)]


@pytest.mark.parametrize("what", ["bad_reward", "bad_obs"])
def test_a_pettingzoo_world_names_the_agent(what):
    # Prepare: agent 'b' of copy 1 (slot 3) returns NaN
    vec = _pz_vec(**{what: np.full(3, np.nan) if what == "bad_obs" else float("nan")})
    # Execute
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 0, 0, 1])
    # Assert
    msg = str(exc.value)
    assert "(id 'pz_probe_v0')" in msg and "agent 'b' (UAV slot 3), at step 1" in msg
    assert "not finite" in msg


def test_a_well_behaved_pettingzoo_world_steps_through_its_episodes():
    # Negative control: finite values, nine steps over two episode ends of both copies.
    vec = _pz_vec(bad_reward=2.5, bad_obs=np.ones(3, np.float32))
    for _ in range(9):
        res = vec.step([1, 1, 1, 1])
    assert res.active.all() and res.reward.tolist() == [1.0, 2.5, 1.0, 2.5]


# ---- 3. observations outside their space, rewards that are not numbers --------------------------------

@pytest.mark.parametrize("bad, text", [
    ([0.0, 0.0], "has shape (2,), but its space Box(-1.0, 1.0, (3,), float32) has shape (3,)"),
    ([[0.0, 0.0, 0.0]], "has shape (1, 3)"),
    ([[0.0], [0.0, 0.0]], "is not an array"),
    (["a", "b", "c"], "is not numeric"),
    (NONE, "is not numeric"),
])
def test_a_box_observation_of_the_wrong_shape_or_kind_is_refused(bad, text):
    vec = _gym_vec(bad_obs=bad)
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 1])
    assert "'Probe-v0'" in str(exc.value) and "UAV slot 1, at step 1" in str(exc.value)
    assert text in str(exc.value)


@pytest.mark.parametrize("space, bad, text", [
    ("discrete", 99, "the observation 99 is outside its space Discrete(4) (0..3)"),
    ("discrete", -1, "the observation -1 is outside its space Discrete(4) (0..3)"),
    ("discrete", 4, "the observation 4 is outside"),
    ("discrete_from_1", 0, "the observation 0 is outside its space Discrete(4, start=1) (1..4)"),
    ("discrete_from_1", 5, "the observation 5 is outside"),
    ("discrete", 2.5, "the observation 2.5 (float) is not an integer"),
    ("multibinary", np.zeros(4, np.int8), "has shape (4,), but its space MultiBinary(3)"),
])
def test_an_observation_outside_its_space_is_refused(space, bad, text):
    vec = _gym_vec(space=space, bad_obs=bad)
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 1])
    assert "UAV slot 1, at step 1" in str(exc.value) and text in str(exc.value)


def test_discrete_observations_at_the_ends_of_their_space_are_one_hot_where_they_belong():
    # Negative control, and the bug: -1 used to be encoded at the last index without a word.
    _, enc = obs_encoder(spaces.Discrete(4), "w")
    _, enc1 = obs_encoder(spaces.Discrete(4, start=1), "w")
    assert enc(0).tolist() == [1, 0, 0, 0] and enc(np.int64(3)).tolist() == [0, 0, 0, 1]
    assert enc(np.array(2)).tolist() == [0, 0, 1, 0]
    assert enc1(1).tolist() == [1, 0, 0, 0] and enc1(4).tolist() == [0, 0, 0, 1]
    with pytest.raises(ObsError):
        enc(-1)
    vec = _gym_vec(space="discrete", bad_obs=3)
    res = vec.step([0, 1])
    assert res.next_obs.tolist() == [[0, 1, 0, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize("bad", ["1.0", NONE, [1.0], np.array([1.0]), 1j],
                         ids=["str", "none", "list", "array1", "complex"])
def test_a_reward_that_is_not_a_real_number_is_refused(bad):
    vec = _gym_vec(bad_reward=bad)
    with pytest.raises(registry.WorldError) as exc:
        vec.step([0, 1])
    assert "UAV slot 1, at step 1" in str(exc.value) and "is not a real number" in str(exc.value)


@pytest.mark.parametrize("good, value", [(3, 3.0), (np.float32(0.5), 0.5), (np.int64(-2), -2.0),
                                         (np.array(2.0), 2.0), (True, 1.0)])
def test_rewards_that_are_real_numbers_pass(good, value):
    # Negative control: ints, numpy scalars and 0-d arrays are real numbers.
    vec = _gym_vec(bad_reward=good)
    assert vec.step([0, 1]).reward.tolist() == [1.0, value]


def test_a_pettingzoo_observation_of_the_wrong_shape_names_the_agent():
    vec = _pz_vec(bad_obs=np.zeros(5, np.float32))
    with pytest.raises(registry.WorldError, match=r"agent 'b' \(UAV slot 3\), at step 1 of its "
                       r"episode: the observation has shape \(5,\)"):
        vec.step([0, 0, 0, 1])


# ---- 4. an observation space with no elements ---------------------------------------------------------

@pytest.mark.parametrize("space, shown", [("empty", "Box([], [], (0,), float32)"),
                                          ("empty_2d", "Box([], [], (3, 0), float32)")])
def test_an_observation_space_with_no_elements_is_refused_by_validation(space, shown):
    with pytest.raises(config.ConfigError) as exc:
        _validate({"name": NAME, "params": {"space": space}})
    assert exc.value.path == "env.name"
    assert shown in str(exc.value) and "has no elements" in str(exc.value)
    with pytest.raises(registry.WorldError, match="has no elements"):
        registry.spec(PZ_NAME, {"space": space})


def test_a_one_element_observation_space_validates():
    # Negative control: the smallest non-empty Box is accepted, and so is the probe's own.
    assert _validate({"name": NAME, "params": {"space": "one"}}).env.params == {"space": "one"}
    assert registry.spec(NAME, {"space": "one"}).obs_dim == 1
    assert registry.spec(PZ_NAME, {}).obs_dim == 3
