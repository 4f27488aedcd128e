"""The config schema: defaults, YAML over defaults, --set over YAML, and errors that name the key."""

from __future__ import annotations

import subprocess
import sys

import pytest
from support import ROOT, SMOKE

from fedhub import config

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


# ---- bad config files never start anything (exit 2, no run dir) -------------------------------


def _fedhub(*args, cwd=ROOT, timeout=120):
    return subprocess.run([sys.executable, "-m", "fedhub", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


@pytest.mark.parametrize("content, words", [
    (b"", ["empty", "{}"]),
    (b"# only a comment\n\n", ["empty"]),
    (b"- a\n- b\n", ["mapping", "list"]),
    (b"just a string\n", ["mapping", "str"]),
    (b"\x7fELF\x02\x01\x01\x00\x00\x00", ["binary"]),
    (b"run:\n  name: \xff\xfe\n", ["UTF-8"]),
    (b"protocol: [\n", ["not valid YAML"]),
], ids=["empty", "comments", "list", "scalar", "binary", "latin1", "broken_yaml"])
def test_bad_config_files_exit_2_before_any_run_dir(tmp_path, content, words):
    # Prepare
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(content)
    run_dir = tmp_path / "run"
    # Execute
    res = _fedhub("up", str(bad), "--run-dir", str(run_dir), "--no-tui", cwd=tmp_path)
    # Assert
    assert res.returncode == 2, res.stderr
    for w in words:
        assert w in res.stderr, (w, res.stderr)
    assert not run_dir.exists() and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("overrides, path, words", [
    (["replay.capacity=100000000"], "replay.capacity", ["needs about", "GB", "RAM"]),
    (["dqn.hidden=[65536, 65536, 65536, 65536, 65536, 65536, 65536, 65536]"], "dqn.hidden",
     ["needs about", "parameters"]),
    (["dqn.hidden=[70000]"], "dqn.hidden", ["65536"]),
    (["dqn.hidden=[8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 8]"], "dqn.hidden", ["16"]),
    (["protocol.eval_episodes=1000000"], "protocol.eval_episodes", ["1000000", "≤ 100000"]),
    (["run.seed=4294967296"], "run.seed", ["4294967296", "≤ 4294967295"]),
    (["run.seed=-1"], "run.seed", ["-1", "0 ≤ x"]),
    (["protocol.learn_starts=60000"], "protocol.learn_starts", ["60000", "replay.capacity = 50000"]),
    (["dqn.local_steps=3"], "dqn.local_steps", ["protocol.local_steps"]),
    (["runtime.curve_keys=keys"], "runtime.curve_keys", ["tcp"]),
    (["protocol.ker_estimator=median"], "protocol.ker_estimator", ["'pooled'", "'per_minibatch'"]),
    (["replay.insert_priority=min"], "replay.insert_priority", ["'max'", "'mean'", "'td'"]),
    (["protocol.stage=late"], "protocol.stage", ["'auto'", "'discovery'", "'schedule'"]),
    (["protocol.stage=schedule", "protocol.stage_switch_round=-1"], "protocol.stage_switch_round",
     ["-1", "0 ≤ x"]),
    (["energy.train_model=watts"], "energy.train_model", ["'time'", "'flops'"]),
])
def test_absurd_sizes_and_inconsistent_values_are_refused(overrides, path, words):
    err = _error("", overrides)
    assert err.path == path, str(err)
    for w in words:
        assert w in str(err), (w, str(err))


def test_memory_estimate_scales_with_the_sizes_and_passes_the_shipped_configs():
    # Prepare
    small = config.loads("", check_env=False)
    big = config.loads("", ["replay.capacity=100000", "dqn.hidden=[256, 256]"], check_env=False)
    # Execute
    e_small = config.estimate_memory(small, obs_dim=20, n_actions=7)
    e_big = config.estimate_memory(big, obs_dim=20, n_actions=7)
    # Assert: replay doubles with capacity, the network grows with its widths
    assert e_big["replay_per_cluster"] == 2 * e_small["replay_per_cluster"]
    assert e_big["n_params"] == (21 * 256 + 257 * 256 + 257 * 7)
    assert e_big["total"] > e_small["total"]
    for path in CONFIGS:  # negative control: what ships is far below the limit
        assert config.estimate_memory(config.load(path))["total"] < 2**31


def test_the_evaluation_estimate_counts_a_built_in_worlds_collision_pairs():
    # The pairs i < j of every evaluation episode grow with eval_uavs squared: 4,096 episodes of
    # 1,024 UAVs hold ~34 GB of them, which the estimate used to leave out (and the run died
    # in its first evaluation).
    from fedhub.envs import core

    small = config.load(SMOKE, ["protocol.eval_uavs=8"])
    big = config.load(SMOKE, ["protocol.eval_uavs=1024", "protocol.eval_episodes=4096"],
                      check_env=False)
    e = config.estimate_memory(big, obs_dim=20, n_actions=7)["evaluation"]
    assert e >= 8 * 4096 * 1024 * 1023
    assert e == core.flight_bytes(4096, 1024, 20, pairs=True)
    assert config.estimate_memory(small, obs_dim=20, n_actions=7)["evaluation"] < 2**20
    assert core.flight_bytes(16, 8, 20, pairs=False) < core.flight_bytes(16, 8, 20, pairs=True)


def test_validate_and_up_exit_2_on_a_memory_refusal(tmp_path):
    res = _fedhub("up", "smoke", "--set", "replay.capacity=100000000", "--run-dir",
                  str(tmp_path / "run"), "--no-tui", cwd=tmp_path)
    assert res.returncode == 2 and "replay.capacity" in res.stderr and "needs about" in res.stderr
    assert not (tmp_path / "run").exists()


# ---- one DQNConfig, typed sections across the process boundary --------------------------------


def test_one_dqn_config_with_the_run_fields_filled_in():
    from fedhub.rl import dqn

    cfg = config.loads("", ["protocol.local_steps=5", "runtime.torch_threads=2",
                            "protocol.target_sync=3"], check_env=False)
    assert config.DQNConfig is dqn.DQNConfig and isinstance(cfg.dqn, dqn.DQNConfig)
    assert (cfg.dqn.local_steps, cfg.dqn.torch_threads, cfg.dqn.target_sync_rounds) == (5, 2, 3)
    assert "local_steps" not in config.dump(cfg).split("dqn:")[1].split("explore:")[0]


def test_sections_round_trip_as_plain_data():
    # Prepare: what crosses the process boundary is plain data (no models, no tuples)
    cfg = config.load(CONFIGS[0])
    wire = config.to_dict(cfg)

    def plain(x):
        return isinstance(x, (str, int, float, bool, type(None))) or (
            isinstance(x, list) and all(map(plain, x))) or (
            isinstance(x, dict) and all(isinstance(k, str) and plain(v) for k, v in x.items()))

    # Execute / Assert
    assert plain(wire)
    assert config.section_of(config.Config, wire) == cfg
    assert config.section_of(config.DQNConfig, wire["dqn"]) == cfg.dqn
    assert config.section_of(config.Config, cfg) is cfg


def test_defaults_are_the_tuned_pd_chem_values():
    tuned = config.load(ROOT / "configs" / "pd_chem.yaml")
    default = config.Config()
    for section in ("topology", "protocol", "replay", "dqn", "explore", "energy"):
        assert getattr(default, section) == getattr(tuned, section), section
    assert default.run.rounds == tuned.run.rounds and default.protocol.local_steps == 16


def test_every_cross_field_rule_is_documented_in_the_reference():
    doc = (ROOT / "docs" / "config.md").read_text()
    rules = config.cross_field_rules()
    assert len(rules) >= 10
    for _model, text in rules:
        assert text in doc
    for cls in (config.Config, *[f.annotation for f in config.Config.model_fields.values()]):
        for name, dec in cls.__pydantic_decorators__.model_validators.items():
            assert dec.func.__doc__, f"{cls.__name__}.{name} has no rule text"


# ---- built-in configs, fedhub init, fedhub schema ---------------------------------------------


def test_builtin_names_resolve_to_the_shipped_configs(tmp_path):
    names = config.builtin_configs()
    assert {"pd_chem", "sd_fire", "smoke"} <= set(names)
    assert config.load("smoke") == config.load(ROOT / "configs" / "smoke.yaml")
    with pytest.raises(config.ConfigError, match="built-in: .*smoke"):
        config.resolve("no_such_config")
    res = _fedhub("validate", "sd_fire", "-q", cwd=tmp_path)
    assert res.returncode == 0, res.stderr


def test_init_writes_a_commented_config_that_loads_to_the_defaults(tmp_path):
    # Execute
    res = _fedhub("init", "--out", str(tmp_path / "mine.yaml"), cwd=tmp_path)
    again = _fedhub("init", "--out", str(tmp_path / "mine.yaml"), cwd=tmp_path)
    named = _fedhub("init", "smoke", cwd=tmp_path)
    # Assert
    assert res.returncode == 0, res.stderr
    text = (tmp_path / "mine.yaml").read_text()
    assert text.startswith("# yaml-language-server: $schema=")
    assert "# B: new transitions per cluster per round" in text
    cfg = config.load(tmp_path / "mine.yaml")
    assert cfg.model_copy(update={"run": cfg.run.model_copy(update={"name": ""})}) == config.Config()
    assert again.returncode == 2 and "exists" in again.stderr
    assert named.returncode == 0 and config.load(tmp_path / "smoke.yaml") == config.load("smoke")


def test_schema_command_prints_the_json_schema():
    import json

    res = _fedhub("schema")
    assert res.returncode == 0, res.stderr
    schema = json.loads(res.stdout)
    assert set(schema["properties"]) == set(config.Config.model_fields)
    defs = schema["$defs"]
    assert defs["ProtocolConfig"]["additionalProperties"] is False
    assert defs["ProtocolConfig"]["properties"]["K"]["minimum"] == 1
    assert "B:" in defs["ProtocolConfig"]["properties"]["budget"]["description"]
    assert "local_steps" not in defs["DQNConfig"]["properties"]  # set under protocol, not dqn


def test_up_a_builtin_config_from_an_empty_folder_with_a_seed(tmp_path):
    # Execute: a built-in name, a folder without configs/, the --seed override
    res = _fedhub("up", "smoke", "--mode", "local", "--rounds", "1", "--seed", "11", "--no-tui",
                  cwd=tmp_path, timeout=240)
    # Assert
    assert res.returncode == 0, res.stderr
    run_dir = tmp_path / "runs" / "smoke"
    assert (run_dir / "summary.json").is_file()
    cfg = config.load(run_dir / "config.yaml")
    assert cfg.run.seed == 11 and cfg.run.rounds == 1


def test_an_unknown_key_near_a_field_gets_a_suggestion():
    # Execute
    case = str(_error("", ["protocol.k=8"]))
    spelling = str(_error("", ["protocol.bugdet=8"]))
    far = str(_error("", ["protocol.zzz=8"]))
    # Assert: the same rule the sweep spec uses (config.did_you_mean)
    assert "(did you mean K?)" in case and "(did you mean budget?)" in spelling
    assert "did you mean" not in far and "allowed keys" in far
    assert config.did_you_mean("protocl.K", [p for p, *_ in config.iter_fields()]) == \
        " (did you mean protocol.K?)"


def test_a_learning_rate_of_zero_is_rejected():
    assert "dqn.lr: got 0, out of range: allowed 0.0 < x" in str(_error("", ["dqn.lr=0"]))


def test_the_reference_names_types_not_their_wrappers():
    for path, _tp, _default, info in config.iter_fields():
        assert "Annotated" not in config.allowed_text(info), path
    info = dict((p, i) for p, _t, _d, i in config.iter_fields())["dqn.grad_clip"]
    assert config.allowed_text(info).startswith("number or null")


def test_a_key_given_twice_is_refused_with_both_lines(tmp_path):
    p = tmp_path / "dup.yaml"
    p.write_text("run:\n  rounds: 2\n  seed: 1\n  rounds: 3\n")
    with pytest.raises(config.ConfigError, match=r"'rounds' is given twice \(lines 2 and 4\)"):
        config.load(p)
    # a YAML merge key may be overridden: that is YAML, not a duplicate
    merged = config.load_yaml("base: &b {rounds: 2, seed: 1}\nrun:\n  <<: *b\n  rounds: 3\n")
    assert merged["run"] == {"rounds": 3, "seed": 1}


def test_a_sweep_spec_with_a_key_given_twice_is_refused(tmp_path):
    from fedhub.study import spec

    p = tmp_path / "s.yaml"
    p.write_text("name: s\nbase: smoke\nbase: pd_chem\nseeds: [0]\n")
    with pytest.raises(spec.SpecError, match="'base' is given twice"):
        spec.load_spec(p)
