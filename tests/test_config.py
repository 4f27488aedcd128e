"""The config schema: defaults, YAML over defaults, --set over YAML, and errors that name the key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fedhub import config

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


def _error(text: str = "", overrides=()) -> config.ConfigError:
    with pytest.raises(config.ConfigError) as info:
        config.loads(text, overrides)
    return info.value


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_are_valid_and_dump_round_trips(path):
    # Prepare / Execute
    cfg = config.load(path)
    again = config.loads(config.dump(cfg))
    # Assert
    assert again == cfg
    assert cfg.run.name == path.stem


def test_yaml_overrides_defaults_and_set_overrides_yaml():
    # Prepare
    text = "protocol:\n  K: 8\n  b: 32\nreplay:\n  kind: uniform\n"
    # Execute
    cfg = config.loads(text, ["protocol.K=32", "dqn.hidden=[64, 64, 64]", "dqn.lr=1e-4",
                              "protocol.energy_aware_leach=true", "env.params.max_steps=40"])
    # Assert
    assert cfg.protocol.K == 32 and cfg.protocol.b == 32          # --set beats YAML, YAML stays
    assert cfg.replay.kind == "uniform"
    assert cfg.protocol.budget == config.ProtocolConfig().budget  # untouched default
    assert cfg.dqn.hidden == (64, 64, 64) and cfg.dqn.lr == pytest.approx(1e-4)
    assert cfg.protocol.energy_aware_leach is True
    assert cfg.env.params == {"max_steps": 40}


def test_unknown_key_names_the_path_and_lists_the_allowed_keys():
    err = _error("protocol:\n  kay: 3\n")
    assert err.path == "protocol.kay"
    assert "allowed keys" in str(err) and "K" in str(err) and "budget" in str(err)
    top = _error("", ["rounds=3"])
    assert top.path == "rounds" and "run" in str(top)


@pytest.mark.parametrize("override, path, words", [
    ("protocol.b=0", "protocol.b", ["0", "1 ≤ x"]),
    ("replay.alpha=1.5", "replay.alpha", ["1.5", "≤ 1.0"]),
    ("protocol.leach_p=0", "protocol.leach_p", ["0.0 < x"]),
    ("replay.kind=rank", "replay.kind", ["'rank'", "'per'", "'uniform'"]),
    ("runtime.mode=thread", "runtime.mode", ["'process'", "'local'"]),
    ("run.seed=1.5", "run.seed", ["1.5", "integer"]),
    ("run.rounds=many", "run.rounds", ["'many'", "integer"]),
    ("dqn.hidden=[0]", "dqn.hidden", ["positive integers"]),
    ("protocol.energy_aware_leach=2", "protocol.energy_aware_leach", ["true or false"]),
])
def test_bad_values_name_the_field_the_value_and_what_is_allowed(override, path, words):
    err = _error("", [override])
    assert err.path == path
    for w in words:
        assert w in str(err), (w, str(err))


@pytest.mark.parametrize("overrides, path", [
    (["protocol.K=65"], "protocol.K"),                                   # K ≤ cluster size
    (["topology.explorer_uavs=100"], "topology.explorer_uavs"),
    (["topology.explorer_procs=3"], "topology.explorer_uavs"),           # 8 UAVs over 3 procs
    (["topology.learner_procs=17"], "topology.learner_procs"),           # more procs than K
    (["replay.capacity=100"], "replay.capacity"),                        # < one round's budget
    (["replay.beta0=0.9", "replay.beta_final=0.5"], "replay.beta_final"),
    (["explore.eps_end=0.9", "explore.eps_start=0.5"], "explore.eps_end"),
])
def test_cross_field_rules(overrides, path):
    err = _error("", overrides)
    assert err.path == path


def test_env_params_are_checked_against_the_env():
    err = _error("env:\n  name: sd_fire\n  params:\n    no_such_param: 1\n")
    assert err.path == "env.params.no_such_param" and "allowed" in str(err)
    err = _error("", ["env.params.max_steps=0"])
    assert err.path == "env.params.max_steps"


def test_energy_profiles_must_exist():
    err = _error("", ["energy.profiles=no_such_board"])
    assert err.path == "energy.profiles" and "orin_nano" in str(err)


def test_malformed_override_and_yaml():
    assert "key.path=value" in str(_error("", ["protocol.K"]))
    assert "not a mapping" in str(_error("", ["protocol.K=3", "protocol.K.x=1"]))
    assert "mapping" in str(_error("- a\n- b\n"))


def test_every_field_has_a_doc_and_a_valid_default():
    fields = list(config.iter_fields())
    assert len(fields) > 50
    for path, _tp, _default, info in fields:
        assert info.description, f"{path} has no doc"
    assert config.from_dict({}) == config.Config()


def test_validate_command_exit_codes(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("protocol:\n  K: 0\n")
    ok = subprocess.run([sys.executable, "-m", "fedhub", "validate", str(CONFIGS[0]), "-q"],
                        capture_output=True, text=True, cwd=ROOT)
    res = subprocess.run([sys.executable, "-m", "fedhub", "validate", str(bad)],
                         capture_output=True, text=True, cwd=ROOT)
    assert ok.returncode == 0, ok.stderr
    assert res.returncode == 2
    assert "protocol.K" in res.stderr and "got 0" in res.stderr


def test_config_reference_doc_is_current():
    res = subprocess.run([sys.executable, "ops/gen_config_docs.py", "--check"], capture_output=True,
                         text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
