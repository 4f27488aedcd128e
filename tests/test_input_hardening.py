"""Hostile input to the YAML reader, configs and sweep specs: refused with exit 2 and a short
message naming the problem, never a traceback, a hang, a huge message or a write outside --out."""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

import pytest
import yaml
from support import SMOKE, TINY_SET, write_spec

from fedhub import cli, config
from fedhub.config.describe import MAX_SHOWN, shown
from fedhub.configs import MAX_DEPTH, MAX_INT_DIGITS, MAX_NODES, YamlLimitError, load_yaml
from fedhub.study import spec, sweep

_spec_file = write_spec


def _victim(tmp_path: Path) -> Path:
    """A folder outside every sweep's --out that must survive every test untouched."""
    v = tmp_path / "victim" / "data"
    v.mkdir(parents=True)
    (v / "precious.txt").write_text("keep me")
    return v


def _untouched(victim: Path) -> bool:
    return sorted(p.name for p in victim.iterdir()) == ["precious.txt"] and \
        (victim / "precious.txt").read_text() == "keep me"


def _bomb(levels: int, width: int = 9) -> str:
    """A billion laughs: `levels` lists of `width` aliases of the list before (width**levels)."""
    lines = [f"a0: &a0 [{', '.join(['lol'] * width)}]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


class _FakeEngine:
    """Runs nothing: every trial 'finishes' at once (the sweep's file handling, not training)."""

    def __init__(self, status="ok"):
        self.status = status
        self.run_dirs: list[str] = []

    def run(self, jobs, on_start, on_done):
        for trial, rd in jobs:
            on_start(trial)
            self.run_dirs.append(rd)
            Path(rd).mkdir(parents=True, exist_ok=True)  # as a trial's run dir would be
            (Path(rd) / "metrics.jsonl").write_text("")
            on_done(trial, {"status": self.status, "row": {}, "error": "fake"})


def _run(spec_obj, out, engine):
    return sweep.run_sweep(spec_obj, out, engine, progress=False, echo=lambda *a, **k: None)


# ---- 1. a sweep writes and deletes inside --out/trials only --------------------------------


@pytest.mark.parametrize("key", [
    "env.params./tmp/victim/data", "env.params...", "env.params.a\\b", "env.params.a\x00b",
    "env.params..hidden", "env.params.-rf", "env.params." + "a" * 65, "protocol./K",
])
def test_a_hostile_grid_or_set_key_is_refused_before_anything(tmp_path, key):
    # Prepare: the key as a grid key and as a set key, with and without trial validation
    for section in ("grid", "set"):
        data = {"base": str(SMOKE), section: {key: [1] if section == "grid" else 1}}
        # Execute / Assert
        for validate in (False, True):
            with pytest.raises(spec.SpecError, match="each part of a key is a name"):
                spec.parse_spec(data, tmp_path / "s.yaml", validate=validate)


def test_the_audits_hostile_key_exits_2_and_touches_nothing(tmp_path, capsys):
    # Prepare: the grid key names a folder outside --out by its absolute path
    victim = _victim(tmp_path)
    p = tmp_path / "s.yaml"
    p.write_text(f"name: evil\nbase: {SMOKE}\ngrid:\n  env.params.{victim}: [1]\n")
    # Execute
    rc = cli.main(["sweep", str(p), "--out", str(tmp_path / "out"), "--no-progress"])
    # Assert
    err = capsys.readouterr().err
    assert rc == 2 and "each part of a key is a name" in err and str(p) in err
    assert _untouched(victim) and not (tmp_path / "out").exists()


def test_every_config_field_and_env_parameter_name_is_a_plain_key():
    # The negative control: the key rule refuses no real key
    for path, *_ in config.iter_fields():
        assert spec.plain_key(path), path
    for key in ("env.params.size_m", "env.params.wind_dir_deg", "env.params.my-param2"):
        assert spec.valid_key(key)
    s = spec.parse_spec({"base": str(SMOKE), "set": dict(TINY_SET),
                         "grid": {"env.params.goal_radius_m": [20.0]}}, Path("s.yaml"))
    assert [t.id for t in s.trials()] == ["goal_radius_m20.0_s0"]


@pytest.mark.parametrize("value", ["../../x", "/etc", "..", ".", ".hidden", "a\x00b", "a\\b",
                                   "~/x", "x" * 5000, ["/", ".."], {"a": "/b"}, None, -1.5])
def test_a_trial_id_is_one_safe_file_name_whatever_the_values(value):
    for key in ("run.name", "env.params./tmp/victim/data", "a/../../b"):
        tid = spec.trial_id({key: value, "replay.kind": "per"}, 3)
        assert Path(tid).name == tid and tid not in (".", "..")
        assert not tid.startswith(".") and not set(tid) & set("/\\\x00")
        assert len(tid) <= spec.MAX_ID and tid.endswith("_s3")


def test_long_trial_ids_stay_unique_and_short_ones_keep_their_form():
    long_a, long_b = "a" * 300 + "1", "a" * 300 + "2"
    ids = {spec.trial_id({"run.name": v}, 0) for v in (long_a, long_b)}
    assert len(ids) == 2
    # The negative control: the ids of existing sweeps are unchanged (resume finds them)
    assert spec.trial_id({"protocol.K": 8, "protocol.b": 16, "replay.kind": "per"}, 0) == \
        "K8_b16_kind-per_s0"
    assert spec.trial_id({"base": "pd_chem", "dqn.lr": 0.001}, 2) == "base-pd-chem_lr0.001_s2"


def test_a_spec_built_with_a_hostile_key_stays_inside_out(tmp_path):
    # Prepare: a Spec made directly (no parse_spec), its grid key the victim's absolute path
    victim = _victim(tmp_path)
    out = tmp_path / "out"
    s = spec.Spec("evil", str(tmp_path / "s.yaml"), (str(SMOKE),), {},
                  {f"env.params.{victim}": [1]}, (0,))
    (tmp_path / "s.yaml").write_text("{}")
    # Execute: what the sweep deletes (pending) and writes (the fake engine's run dirs)
    engine = _FakeEngine(status="failed")
    sweep.pending(s, out)
    _run(s, out, engine)
    _run(s, out, engine)  # the failed trial's folder is cleared for its rerun
    # Assert
    assert _untouched(victim)
    trials = (out / "trials").resolve()
    assert engine.run_dirs and all(Path(rd).parent == trials for rd in engine.run_dirs)


def test_hostile_grid_values_of_a_valid_field_stay_inside_out(tmp_path):
    # Prepare: run.runs_root is any path, so these trials validate (a sweep gives each trial
    # its own run dir, so the field is not used as a path here)
    victim = _victim(tmp_path)
    names = ["../../victim/data", str(victim), "..", ".", "a/../../../victim"]
    p = _spec_file(tmp_path / "s.yaml", grid={"run.runs_root": names})
    s = spec.load_spec(p)
    out = tmp_path / "sweeps" / "out"
    # Execute
    engine = _FakeEngine(status="failed")
    _run(s, out, engine)
    _run(s, out, engine)
    # Assert
    assert _untouched(victim)
    assert len(engine.run_dirs) == 2 * len(names)
    assert all(Path(rd).parent == (out / "trials").resolve() for rd in engine.run_dirs)
    assert sorted(os.listdir(tmp_path)) == ["s.yaml", "sweeps", "victim"]


def test_a_trial_folder_that_resolves_outside_is_refused_never_deleted(tmp_path, capsys):
    # Prepare: a finished sweep dir whose trial folder was replaced by a link to the victim
    victim = _victim(tmp_path)
    p = _spec_file(tmp_path / "s.yaml")
    s = spec.load_spec(p)
    out = tmp_path / "out"
    (out / "trials").mkdir(parents=True)
    first = s.trials()[0]
    (out / "trials" / first.id).symlink_to(victim, target_is_directory=True)
    # Execute / Assert: the library refuses before deleting any trial folder ...
    with pytest.raises(sweep.TrialDirError, match="symbolic link"):
        sweep.pending(s, out)
    assert _untouched(victim)
    # ... and the command says so with exit 2 (no traceback)
    rc = cli.main(["sweep", str(p), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "symbolic link" in err and "nothing deleted" in err
    assert _untouched(victim)
    # A trial whose id is not one file name (made by hand) is refused too
    bad = spec.Trial("../../victim", str(SMOKE), {}, 0, ())
    with pytest.raises(sweep.TrialDirError, match="not a plain file name"):
        sweep.trial_dir(out, bad)


def test_a_torn_trial_folder_inside_out_is_still_cleared(tmp_path):
    # The negative control of the refusal: a real folder without result.json is a torn trial
    s = spec.load_spec(_spec_file(tmp_path / "s.yaml"))
    out = tmp_path / "out"
    torn = out / "trials" / s.trials()[0].id
    torn.mkdir(parents=True)
    (torn / "metrics.jsonl").write_text("{}\n")
    assert [t.id for t in sweep.pending(s, out)] == [t.id for t in s.trials()]
    assert not torn.exists()


# ---- 2. alias bombs and huge values --------------------------------------------------------


def test_an_alias_bomb_is_refused_at_once_naming_the_file_and_the_bound(tmp_path, capsys):
    # Prepare: half a kB that would expand to 9**10 (3.5 billion) values under run.name
    p = tmp_path / "bomb.yaml"
    p.write_text(_bomb(10) + "run:\n  name: *a9\n")
    assert p.stat().st_size < 1000
    # Execute
    t0 = time.monotonic()
    rc = cli.main(["validate", "-q", str(p)])
    elapsed = time.monotonic() - t0
    # Assert
    err = capsys.readouterr().err
    assert rc == 2 and elapsed < 5, elapsed
    assert str(p) in err and f"{MAX_NODES:,}" in err and "alias" in err
    assert len(err) < 1000


def test_an_alias_bomb_in_a_sweep_spec_is_refused(tmp_path, capsys):
    p = tmp_path / "s.yaml"
    p.write_text(_bomb(10) + f"base: {SMOKE}\nseeds: *a9\n")
    t0 = time.monotonic()
    rc = cli.main(["sweep", str(p), "--estimate"])
    err = capsys.readouterr().err
    assert rc == 2 and time.monotonic() - t0 < 5
    assert str(p) in err and f"{MAX_NODES:,}" in err


def test_an_alias_that_contains_itself_is_refused():
    with pytest.raises(YamlLimitError, match="expand forever"):
        load_yaml("a: &a [1, *a]\n")


def test_the_bound_counts_aliases_expanded_and_legit_aliases_still_load():
    # The negative control: anchors, aliases and merge keys of a real config
    data = load_yaml("hidden: &h [64, 64]\ndqn: {hidden: *h}\nbase: &b {rounds: 2}\n"
                     "run: {<<: *b, seed: 1}\n")
    assert data["dqn"]["hidden"] == [64, 64] and data["run"] == {"rounds": 2, "seed": 1}
    # At the bound and one past it, with aliases: a list of n values three times is
    # 1 + 3 * (1 + n) values
    n, rest = divmod(MAX_NODES - 4, 3)
    assert rest == 0
    at = f"[&a [{', '.join(['0'] * n)}], *a, *a]"
    assert len(load_yaml(at)) == 3
    with pytest.raises(YamlLimitError, match=f"more than {MAX_NODES:,} values"):
        load_yaml(at[:-1] + ", 0]")


def test_a_config_with_aliases_still_validates(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("run: {name: &n aliased, rounds: 2}\nlogging: {tensorboard: false}\n"
                 "env: {params: {}}\nx: &unused 1\n".replace("x: &unused 1\n", "") +
                 "topology: &t {clusters: 2}\n")
    cfg = config.load(p)
    assert cfg.run.name == "aliased" and cfg.topology.clusters == 2


@pytest.mark.parametrize("text", [
    "run:\n  name: [" + ", ".join(["1"] * 90_000) + "]\n",           # a long list
    "run:\n  seed: '" + "x" * 500_000 + "'\n",                         # a long string
    "env:\n  params:\n    ? " + "k" * 200_000 + "\n    : 1\n",         # a long unknown key
    "run:\n  ? " + "k" * 200_000 + "\n  : 1\n",                       # (YAML's explicit key)
    "aggregation:\n  cluster: {name: '" + "x" * 200_000 + "'}\n",       # a rule's message
])
def test_error_messages_quote_user_values_briefly(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(config.ConfigError) as info:
        config.load(p)
    assert len(str(info.value)) < 3000, len(str(info.value))


def test_short_values_are_still_quoted_whole():
    # The negative control: what the messages always said
    assert "dqn.lr: got 0, out of range" in str(_load_error(["dqn.lr=0"]))
    assert "run.seed: got 'abc'" in str(_load_error(["run.seed=abc"]))
    assert shown([1, "a", {"k": None}]) == "[1, 'a', {'k': None}]"
    assert len(shown("x" * 10**6)) < 2 * MAX_SHOWN and len(shown(list(range(10**6)))) < MAX_SHOWN


def test_an_override_and_the_resume_check_quote_briefly():
    err = _load_error(["run.name=x", "run.name.sub" + "x" * 10**5 + "=1"])
    assert "not a mapping" in str(err) and len(str(err)) < 1000
    assert len(str(_load_error(["run.seed=" + "x" * 10**5]))) < 1000
    assert len(str(_load_error(["x" * 10**5]))) < 1000  # no '='
    a, b = config.load(None), config.load(None)
    b.env.params = {"size_m": list(range(10**5))}
    (change,) = config.resume_changes(a, b)
    assert change.startswith("env.params.size_m: '(unset)' -> [0, 1, 2") and len(change) < 1000


def _load_error(overrides) -> config.ConfigError:
    with pytest.raises(config.ConfigError) as info:
        config.load("smoke", overrides)
    return info.value


# ---- 3. input that used to end in a traceback: exit 2 with a message ------------------------


@pytest.mark.parametrize("text, needle", [
    ("run:\n  name: " + _nested(5000) + "\n", "nested more than"),
    ("run:\n  name: " + "[" * 5000 + "\n", "nested more than"),
    ("run:\n  seed: " + "9" * 5000 + "\n", f"more than {MAX_INT_DIGITS:,} digits"),
    ("run:\n  seed: 0x" + "f" * 5000 + "\n", f"more than {MAX_INT_DIGITS:,} digits"),
    ("run:\n  name: 2001-02-30\n", "day is out of range"),
], ids=["deep", "deep_unclosed", "long_int", "long_hex", "bad_date"])
def test_bad_yaml_in_a_config_file_exits_2(tmp_path, capsys, text, needle):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    rc = cli.main(["validate", "-q", str(p)])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and str(p) in err and len(err) < 1000


@pytest.mark.parametrize("override, needle", [
    ("run.name=" + _nested(3000), "nested more than"),
    ("run.name=" + "[" * 3000, "nested more than"),
    ("run.seed=" + "9" * 5000, f"more than {MAX_INT_DIGITS:,} digits"),
    ("run.name={a: 1, a: 2}", "given twice"),
], ids=["deep", "deep_unclosed", "long_int", "duplicate"])
def test_bad_yaml_in_a_set_value_exits_2(capsys, override, needle):
    rc = cli.main(["validate", "-q", "smoke", "--set", override])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err) < 1000


def test_the_depth_and_integer_bounds_are_where_they_say():
    # The negative controls: at the bound it loads, one past it is refused
    assert load_yaml(_nested(MAX_DEPTH - 1)) is not None  # MAX_DEPTH - 1 lists and a scalar ...
    assert load_yaml("[" * (MAX_DEPTH - 1) + "1" + "]" * (MAX_DEPTH - 1)) is not None
    with pytest.raises(YamlLimitError, match="nested more than"):
        load_yaml("[" * MAX_DEPTH + "1" + "]" * MAX_DEPTH)
    # ... and with aliases expanded: each level in its own anchor
    chain = "a0: &a0 " + _nested(40) + "\n" + "a1: &a1 [" + "[" * 30 + "*a0" + "]" * 30 + "]\n"
    with pytest.raises(YamlLimitError, match="with its aliases"):
        load_yaml(chain)
    assert load_yaml("x: " + "9" * MAX_INT_DIGITS)["x"] == int("9" * MAX_INT_DIGITS)
    with pytest.raises(YamlLimitError):
        load_yaml("x: 1" + "0" * MAX_INT_DIGITS)
    assert config.load("smoke", ["run.seed=7", "dqn.hidden=[16, 16]"]).dqn.hidden == (16, 16)


@pytest.mark.parametrize("content, needle", [
    (b"name: s\nbase: smoke\n\xff\xfe: 1\n", "not UTF-8"),
    (b"name: s\x00\nbase: smoke\n", "binary"),
    (b"name: s\nbase: smoke\nseeds: " + _nested(5000).encode() + b"\n", "nested more than"),
    (b"name: s\nbase: smoke\nseeds: [" + b"9" * 5000 + b"]\n", "digits"),
    (b"base: smoke\nseeds: [0]\n" + b"#" * (config.MAX_FILE_BYTES + 1), "bytes"),
    (b"base: [\n", "not valid YAML"),
], ids=["latin1", "binary", "deep", "long_int", "too_big", "broken"])
def test_a_bad_spec_file_exits_2_naming_it(tmp_path, capsys, content, needle):
    p = tmp_path / "s.yaml"
    p.write_bytes(content)
    rc = cli.main(["sweep", str(p), "--estimate"])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and str(p) in err and len(err) < 1000


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_an_endless_file_is_read_no_further_than_the_bound(capsys):
    # /dev/zero has no size to check first: the read itself is bounded
    with pytest.raises(config.ConfigError, match="more than 1,048,576 bytes"):
        config.load("/dev/zero")
    assert cli.main(["sweep", "/dev/zero", "--estimate"]) == 2
    assert "a sweep spec file is at most" in capsys.readouterr().err


def test_a_file_at_the_size_bound_is_read(tmp_path):
    # The negative control of the size bound
    p = tmp_path / "c.yaml"
    body = "run: {rounds: 2}\n"
    p.write_text(body + "#" * (config.MAX_FILE_BYTES - len(body) - 1) + "\n")
    assert p.stat().st_size == config.MAX_FILE_BYTES
    assert config.load(p).run.rounds == 2


def test_a_spec_that_is_a_directory_or_missing_exits_2(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path), "--estimate"]) == 2
    assert "directory" in capsys.readouterr().err
    assert cli.main(["sweep", str(tmp_path / "none.yaml"), "--estimate"]) == 2
    assert "cannot read sweep spec" in capsys.readouterr().err


# ---- 4. the number of trials is bounded before any is built --------------------------------


def test_a_million_trial_grid_is_refused_at_once(tmp_path, capsys):
    # Prepare: 0.4 kB, 6 keys x 10 values = 10**6 trials
    grid = {k: list(range(1, 11)) for k in ("protocol.K", "protocol.b", "run.rounds",
                                            "protocol.eval_every", "protocol.diag_every",
                                            "run.checkpoint_every")}
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"base": str(SMOKE), "grid": grid}, default_flow_style=True,
                                width=10**4))
    assert p.stat().st_size < 500
    # Execute
    t0 = time.monotonic()
    rc = cli.main(["sweep", str(p), "--estimate"])
    # Assert
    err = capsys.readouterr().err
    assert rc == 2 and time.monotonic() - t0 < 5
    assert "1,000,000 trials" in err and f"at most {spec.MAX_TRIALS:,}" in err and str(p) in err


def test_many_seeds_are_refused_at_once(tmp_path, capsys):
    # 20,000 seeds x 10 values: 200,000 trials in 150 kB
    p = _spec_file(tmp_path / "s.yaml", grid={"protocol.b": list(range(8, 18))},
                   seeds=list(range(20_000)))
    t0 = time.monotonic()
    assert cli.main(["sweep", str(p), "--estimate"]) == 2
    err = capsys.readouterr().err
    assert "200,000 trials (10 protocol.b × 20000 seeds)" in err and time.monotonic() - t0 < 10


def test_the_trial_bound_is_exact(tmp_path, monkeypatch):
    # The negative control: a spec at the bound loads, one trial more is refused
    monkeypatch.setattr(spec, "MAX_TRIALS", 8)
    ok = spec.load_spec(_spec_file(tmp_path / "a.yaml", grid={"protocol.b": [8, 16]},
                                   seeds=[0, 1, 2, 3]))
    assert len(ok.trials()) == 8 == spec.trial_count(ok.bases, ok.grid, ok.seeds)
    with pytest.raises(spec.SpecError, match="9 trials"):
        spec.load_spec(_spec_file(tmp_path / "b.yaml", grid={"protocol.b": [8, 16, 32]},
                                  seeds=[0, 1, 2]))


def test_the_spec_check_loads_one_config_per_grid_point_not_per_seed(tmp_path, monkeypatch):
    # Prepare: count the configs loaded by the check
    calls = []
    real = spec.trial_config
    monkeypatch.setattr(spec, "trial_config", lambda b, o: calls.append(o) or real(b, o))
    # Execute
    s = spec.load_spec(_spec_file(tmp_path / "s.yaml", seeds=list(range(50))))
    # Assert: 2 grid points, 100 trials
    assert len(s.trials()) == 100 and len(calls) == 2
    # The negative controls: a bad value is still found, and so is a bad seed
    with pytest.raises(spec.SpecError, match="protocol.b"):
        spec.load_spec(_spec_file(tmp_path / "b.yaml", grid={"protocol.b": [8, 0]},
                                  seeds=list(range(5))))
    with pytest.raises(spec.SpecError, match="seeds:"):
        spec.load_spec(_spec_file(tmp_path / "c.yaml", seeds=[0, config.MAX_SEED + 1]))


# ---- 5. a sweep's files are private --------------------------------------------------------


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_a_sweeps_folders_and_files_are_private(tmp_path):
    # Prepare: a permissive umask, and an --out left group/world-readable by an older sweep
    old = os.umask(0o022)
    try:
        s = spec.load_spec(_spec_file(tmp_path / "s.yaml"))
        out = tmp_path / "out"
        out.mkdir(mode=0o755)
        os.chmod(out, 0o755)
        # Execute
        _run(s, out, _FakeEngine())
        made_after = tmp_path / "after.txt"
        made_after.write_text("")
    finally:
        os.umask(old)
    # Assert
    assert _mode(out) == 0o700 and _mode(out / "trials") == 0o700
    for t in s.trials():
        assert _mode(out / "trials" / t.id) == 0o700
        assert _mode(out / "trials" / t.id / "result.json") == 0o600
    for name in ("spec.yaml", "results.csv", "results.jsonl"):
        assert _mode(out / name) == 0o600, name
    assert _mode(made_after) == 0o644  # the sweep's umask ended with it
    # The negative control: the tables still hold every trial
    assert len((out / "results.jsonl").read_text().splitlines()) == len(s.trials())


def test_a_real_sweep_trial_is_private_end_to_end(tmp_path):
    s = spec.load_spec(_spec_file(tmp_path / "s.yaml", grid={"protocol.b": [8]}))
    out = tmp_path / "out"
    stats = _run(s, out, sweep.LocalEngine(1))
    assert stats["ran"] == 1 and not stats["failed"], stats
    rd = out / "trials" / s.trials()[0].id
    assert _mode(out) == _mode(out / "trials") == _mode(rd) == 0o700
    assert _mode(rd / "result.json") == 0o600 and _mode(out / "results.csv") == 0o600
    assert all(_mode(p) & 0o077 == 0 for p in rd.rglob("*")), \
        [(str(p), oct(_mode(p))) for p in rd.rglob("*") if _mode(p) & 0o077]


def test_init_params_are_read_by_the_configs_yaml_reader(tmp_path, capsys):
    deep = "[" * 200 + "]" * 200
    rc = cli.main(["init", "--world", "gymnasium.envs.classic_control:CartPoleEnv",
                   "--param", f"x={deep}", "--out", str(tmp_path / "w.yaml")])
    err = capsys.readouterr().err
    assert rc == 2 and "nested more than" in err and "Traceback" not in err
    assert not (tmp_path / "w.yaml").exists()
    rc = cli.main(["init", "--world", "gymnasium.envs.classic_control:CartPoleEnv",
                   "--param", "render_mode=rgb_array", "--out", str(tmp_path / "ok.yaml")])
    assert rc == 0 and "render_mode: rgb_array" in (tmp_path / "ok.yaml").read_text()


@pytest.mark.parametrize("content, said", [(b"a" * 3_000_000, "is at most 1,048,576"),
                                           (b"compute: default\n\xff\n", "not UTF-8"),
                                           (b"compute: \x00", "binary file")])
def test_an_energy_profile_file_is_read_as_a_config_is(tmp_path, capsys, content, said):
    f = tmp_path / "profiles.yaml"
    f.write_bytes(content)
    rc = cli.main(["validate", str(SMOKE), "--set", f"energy.profiles={f}", "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and said in err and "energy.profiles" in err and "Traceback" not in err
    f.write_text("compute: default\nradio: default\n")  # control
    assert cli.main(["validate", str(SMOKE), "--set", f"energy.profiles={f}", "-q"]) == 0
