"""What a new user's first mistakes meet: exit 2 and one line `fedhub <command>: ...` naming the
flag or path and what would be accepted, never a traceback (the commands run in-process, so an
uncaught exception fails the test by itself); each with a negative control where one makes sense.

One finished 2-round smoke run (local mode, a few seconds) serves the whole module; nothing here
writes into it.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from support import ROOT, SMOKE

import fedhub
from fedhub import cli, config, configs, envs
from fedhub.config import memory
from fedhub.envs import registry
from fedhub.study import advise
from fedhub.tools import plot as plot_tool
from fedhub.tools import policies

GiB = 2**30


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("polish") / "runs" / "smoke"
    fedhub.train(SMOKE, run_dir=d, mode="local", rounds=2)
    return d


def _cli(capsys, *argv) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `fedhub ARGV` in this process."""
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _help(command: str) -> str:
    """`fedhub COMMAND --help`, as one line of words."""
    sub = next(a for a in cli.build_parser()._actions if hasattr(a, "choices") and a.choices
               and command in a.choices).choices[command]
    return " ".join(sub.format_help().split())


def _one_line(err: str, command: str) -> str:
    """The error line: exactly one, of `fedhub COMMAND: ...`, no traceback."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fedhub {command}: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def ram(monkeypatch):
    """This machine's RAM as the memory rules see it: 8 GiB, whatever the box has."""
    monkeypatch.setattr(memory, "machine_ram", lambda: 8 * GiB)
    return 8 * GiB


# ---- 1. plot --dpi ----------------------------------------------------------------------------


@pytest.mark.parametrize("dpi", [0, -5, 100_000, 1201])  # (1200: MAX_DPI)
def test_plot_dpi_out_of_range_is_named(dpi, run_dir, tmp_path, capsys):
    rc, out, err = _cli(capsys, "plot", run_dir, "--dpi", dpi, "--out", tmp_path / "fig")
    line = _one_line(err, "plot")
    assert rc == 2 and f"--dpi must be between 1 and {plot_tool.MAX_DPI}" in line
    assert f"got {dpi}" in line and out == ""
    assert not (tmp_path / "fig").exists()  # checked before anything is made


def test_plot_dpi_in_range_draws_and_the_api_checks_it_too(run_dir, tmp_path, capsys):
    rc, out, _ = _cli(capsys, "plot", run_dir, "--dpi", 20, "--out", tmp_path / "fig")
    assert rc == 0 and len(out.split()) == len(plot_tool.FIGURES)
    with pytest.raises(plot_tool.PlotError, match="dpi must be between 1 and"):
        plot_tool.plot_run(run_dir, tmp_path / "api", dpi=0)
    assert f"1 to {plot_tool.MAX_DPI}" in _help("plot")


# ---- 2. memory bounds of render --n-uavs and eval --episodes x --uavs ---------------------------


def test_render_of_more_uavs_than_memory_holds_names_the_bound(run_dir, tmp_path, capsys, ram,
                                                               monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, _, err = _cli(capsys, "render", "--env", "pd_chem", "--n-uavs", 100_000, "--out", "big.png")
    line = _one_line(err, "render")
    assert rc == 2 and "--n-uavs 100,000" in line and "RAM" in line
    bound = int(re.search(r"--n-uavs must be between 1 and ([\d,]+)", line)[1].replace(",", ""))
    assert list(tmp_path.iterdir()) == []
    # the bound is the rule's own: it fits, one more does not
    steps, obs_dim = envs.make_params("pd_chem").max_steps + 1, registry.spec("pd_chem").obs_dim
    rule = {"steps": steps, "ram": ram, "share": config.MEMORY_FRACTION, "flags": {"episodes": None}}
    policies.check_flight(1, bound, 0, obs_dim, **rule)
    with pytest.raises(policies.PolicyError):
        policies.check_flight(1, bound + 1, 0, obs_dim, **rule)


def test_eval_of_more_episodes_than_memory_holds_names_the_bound(run_dir, capsys, ram):
    rc, out, err = _cli(capsys, "eval", run_dir, "--episodes", 100_000_000, "--uavs", 1000,
                        "--json")
    line = _one_line(err, "eval")
    assert rc == 2 and out == "" and "--episodes 100,000,000 x --uavs 1,000" in line
    bound = int(re.search(r"--episodes must be between 1 and ([\d,]+)", line)[1].replace(",", ""))
    rule = {"ram": ram, "share": config.MEMORY_FRACTION}
    obs_dim = policies.load_policy(run_dir).obs_dim
    policies.check_flight(bound, 1000, 0, obs_dim, **rule)
    with pytest.raises(policies.PolicyError):
        policies.check_flight(bound + 1, 1000, 0, obs_dim, **rule)
    # one episode too big: the UAVs are named
    rc, _, err = _cli(capsys, "eval", run_dir, "--episodes", 1, "--uavs", 10**6)
    assert rc == 2 and "--uavs must be between 1 and" in _one_line(err, "eval")


def test_flights_that_fit_or_an_unknown_ram_are_not_refused(run_dir, tmp_path, capsys, ram):
    # Negative controls: the run's own evaluation, and no RAM figure (as the config's rule)
    rc, out, _ = _cli(capsys, "eval", run_dir, "--json")
    assert rc == 0 and json.loads(out)["episodes"] >= 1
    policies.check_flight(10**6, 10**3, 0, 12, ram=0)  # RAM unknown
    rc, _, _ = _cli(capsys, "render", "--env", "sd_fire", "--n-uavs", 64, "--out",
                    tmp_path / "many.png")
    assert rc == 0


# ---- 3. render --out suffix ------------------------------------------------------------------


@pytest.mark.parametrize("out", ["noext2/episode", "p.jpg", "p.txt", "p.PNG.bak"])
def test_render_out_suffix_is_checked_up_front(out, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "noext2").mkdir()
    rc, stdout, err = _cli(capsys, "render", "--env", "pd_chem", "--out", out)
    line = _one_line(err, "render")
    assert rc == 2 and stdout == "" and f"--out {out}" in line
    assert all(s in line for s in (".png", ".gif", ".mp4"))
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == []


def test_render_says_the_file_it_wrote(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, _ = _cli(capsys, "render", "--env", "pd_chem", "--out", "sub.png")
    assert rc == 0 and out.startswith("wrote sub.png:")
    assert [p.name for p in tmp_path.iterdir()] == ["sub.png"]


# ---- 4. export --out and the .npz loader ------------------------------------------------------


def test_export_refuses_a_name_the_loader_would_misread(run_dir, tmp_path, capsys):
    rc, _, err = _cli(capsys, "export", run_dir, "--out", tmp_path / "x2.npz")
    line = _one_line(err, "export")
    assert rc == 2 and "ending in .pt" in line and list(tmp_path.iterdir()) == []
    # negative control: a .pt is written and read back
    rc, _, _ = _cli(capsys, "export", run_dir, "--out", tmp_path / "x2.pt")
    assert rc == 0 and policies.load_policy(tmp_path / "x2.pt").world == "pd_chem"


@pytest.mark.parametrize("content", ["torch", "garbage", "ints"])
def test_an_npz_that_is_no_params_is_one_short_line(content, run_dir, tmp_path, capsys):
    npz = tmp_path / "x2.npz"
    if content == "torch":  # what `fedhub export --out x2.npz` used to write
        torch.save(policies.load_policy(run_dir).state_dict(), npz)
    elif content == "garbage":
        npz.write_bytes(b"\x80\x02" + bytes(range(256)) * 40)
    else:
        np.savez(npz, **{"l0.weight": np.array(["a", "b"])})
    rc, _, err = _cli(capsys, "eval", npz)
    line = _one_line(err, "eval")
    assert rc == 2 and "not an .npz of Params" in line and len(line) < 400, line
    assert "\\x" not in line


def test_a_plain_npz_of_params_still_loads(run_dir, tmp_path):
    pol = policies.load_policy(run_dir)
    np.savez(tmp_path / "p.npz", **pol.params)
    assert policies.load_policy(tmp_path / "p.npz").layer_sizes == pol.layer_sizes


# ---- 5. keys into a file ---------------------------------------------------------------------


@pytest.mark.parametrize("target", ["afile", "afile/sub", "afile/"])
def test_keys_into_a_file_says_it_is_not_a_directory(target, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").touch()
    rc, _, err = _cli(capsys, "keys", target)
    line = _one_line(err, "keys")
    assert rc == 2 and "afile" in line and "not a directory" in line
    assert "already holds keys" not in line


def test_keys_twice_still_says_they_exist(tmp_path, capsys):
    assert _cli(capsys, "keys", tmp_path / "k")[0] == 0
    rc, _, err = _cli(capsys, "keys", tmp_path / "k")
    assert rc == 2 and "already holds keys" in _one_line(err, "keys")


# ---- 6. monitor of a folder that is no run dir, --width ---------------------------------------


def test_monitor_of_a_folder_of_runs_exits_2_naming_a_run(run_dir, capsys):
    rc, out, err = _cli(capsys, "monitor", run_dir.parent, "--once")
    line = _one_line(err, "monitor")
    assert rc == 2 and out == "" and "not a run dir" in line
    assert f"fedhub monitor {run_dir}" in line


def test_monitor_of_a_file_exits_2(tmp_path, capsys):
    (tmp_path / "afile").touch()
    rc, _, err = _cli(capsys, "monitor", tmp_path / "afile", "--once")
    assert rc == 2 and "not a run dir" in _one_line(err, "monitor")


@pytest.mark.parametrize("files", [[], [".lock"], ["config.yaml"]],
                         ids=["being-made", "locked", "config-only"])
def test_monitor_of_a_run_with_no_round_yet_is_waiting(files, tmp_path, capsys):
    # Negative control (docs/monitor.md, States: "no round has finished yet" is waiting)
    d = tmp_path / "run"
    d.mkdir()
    for name in files:
        (d / name).write_text("run: {}\n")
    rc, out, _ = _cli(capsys, "monitor", d, "--once", "--width", 100)
    assert rc == 0 and "WAITING" in out


@pytest.mark.parametrize("width", [-5, 0])
def test_monitor_width_must_be_positive(width, run_dir, capsys):
    rc, out, err = _cli(capsys, "monitor", run_dir, "--once", "--width", width)
    assert rc == 2 and out == "" and "--width must be a positive" in _one_line(err, "monitor")


def test_monitor_of_the_finished_run_still_renders(run_dir, capsys):
    rc, out, _ = _cli(capsys, "monitor", run_dir, "--once", "--width", 100)
    assert rc == 0 and "JOB ENDED" in out


# ---- 7. lists of the built-in configs ---------------------------------------------------------


def test_validate_help_lists_every_builtin_config_and_each_works(capsys):
    listed = re.search(r"a built-in name \(([^)]*)\)", _help("validate"))[1]
    assert [n.strip() for n in listed.split(",")] == list(configs.names())
    assert _cli(capsys, "validate", "cartpole", "-q")[0] == 0


def test_every_doc_list_of_the_builtin_configs_is_complete():
    found = 0
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = " ".join(page.read_text().split())
        for m in re.finditer(r"a built-in name \(([^)]*)\)", text):
            names = re.findall(r"`([a-z0-9_]+)`", m[1]) or [n.strip() for n in m[1].split(",")]
            if page.name == "cli.md" or names:
                found += 1
                assert set(names) == set(configs.names()), f"{page.name}: {m[0]}"
    assert found >= 3  # README's Python API, docs/api.md, docs/cli.md (validate)


# ---- 8. plot's film hint ----------------------------------------------------------------------


def test_plot_suggests_render_only_when_the_run_has_a_checkpoint(run_dir, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(run_dir, bare)
    shutil.rmtree(bare / "checkpoints")
    rc, _, err = _cli(capsys, "plot", bare, "--dpi", 20)
    assert rc == 0 and "fedhub render" not in err
    rc, _, err = _cli(capsys, "render", "--policy", bare, "--out", tmp_path / "x.png")
    assert rc == 2 and "no complete checkpoint" in err  # what the hint would have led to
    # negative control: with its checkpoint, the hint is given and names a policy that loads
    rc, _, err = _cli(capsys, "plot", run_dir, "--dpi", 20, "--out", tmp_path / "fig")
    assert rc == 0 and f"fedhub render --policy {run_dir}" in err
    policies.load_policy(run_dir)


# ---- 9. advise energies -----------------------------------------------------------------------


def _sweep(d: Path, energies_kj: list[float]) -> Path:
    d.mkdir()
    rows = [{"trial": f"t{i}", "status": "ok", "env": "pd_chem", "protocol.K": 4,
             "protocol.b": 8 * (i + 1), "final_success": 0.5 + 0.1 * i, "energy_learn_kj": e,
             "ucr_mean": 0.8} for i, e in enumerate(energies_kj)]
    (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d


def test_advise_prints_energies_a_budget_can_be_read_from(tmp_path, capsys):
    d = _sweep(tmp_path / "sw", [0.0289, 0.0412])
    rc, out, err = _cli(capsys, "advise", d, "--energy-budget", 0.05)
    assert rc == 0, err
    assert "energy J" in out and "28.9" in out and "41.2" in out
    assert " 0.0 " not in out
    assert "recommended: none (no configuration fits the energy budget of 0.05 J; the cheapest " \
           "needs a budget of 28.9 J)" in out
    # negative control: the budget read off the table takes that configuration
    rc, out, _ = _cli(capsys, "advise", d, "--energy-budget", 28.9)
    assert rc == 0 and re.search(r"recommended: .*protocol\.b=8\b.*for 28\.9 J", out), out


@pytest.mark.parametrize("kj, shown", [(0.0289, "28.9"), (25.0, "25,000"), (1.2e-6, "0.00120"),
                                       (0.12345, "123"), (0.0, "0")])
def test_joules_keeps_three_significant_figures(kj, shown):
    assert advise.joules(kj) == shown


# ---- 10. messages that name their flag; exit codes --------------------------------------------


def test_a_negative_seed_names_the_flag(run_dir, tmp_path, capsys):
    for argv, command in ((["eval", run_dir, "--seed", -1], "eval"),
                          (["render", "--env", "pd_chem", "--seed", -1, "--out",
                            tmp_path / "s.png"], "render"),
                          (["chaos", run_dir, "kill", "all", "--seed", -1], "chaos")):
        rc, _, err = _cli(capsys, *argv)
        assert rc == 2 and "--seed must be an integer ≥ 0" in _one_line(err, command)
    assert not (tmp_path / "s.png").exists()


def test_render_counts_name_their_flags(tmp_path, capsys):
    for flag in ("--n-uavs", "--fps", "--every"):
        rc, _, err = _cli(capsys, "render", "--env", "pd_chem", flag, 0, "--out",
                          tmp_path / "w.gif")
        line = _one_line(err, "render")
        assert rc == 2 and f"{flag} must be ≥ 1, got 0" in line and "n_envs" not in line


def test_eval_counts_name_their_flags(run_dir, capsys):
    for flag in ("--episodes", "--uavs"):
        rc, _, err = _cli(capsys, "eval", run_dir, flag, 0)
        assert rc == 2 and f"{flag} must be ≥ 1, got 0" in _one_line(err, "eval")


def test_render_unknown_policy_lists_the_names(tmp_path, capsys):
    rc, _, err = _cli(capsys, "render", "--env", "pd_chem", "--policy", "randomm", "--out",
                      tmp_path / "p.png")
    line = _one_line(err, "render")
    assert rc == 2 and "randomm: no such file or directory" in line
    assert all(n in line for n in ("heuristic", "random", "plume_aware", "lead_pursuit"))
    assert "did you mean random?" in line


@pytest.mark.parametrize("command", ["eval", "render"])
def test_a_set_value_that_is_no_yaml_is_an_error_not_a_traceback(command, run_dir, tmp_path,
                                                                 capsys):
    argv = ["eval", run_dir] if command == "eval" else ["render", "--out", tmp_path / "y.png"]
    rc, _, err = _cli(capsys, *argv, "--set", "wind_speed_mps=[")
    assert rc == 2 and err.startswith(f"fedhub {command}: --set: ") and "Traceback" not in err


def test_chaos_unknown_name_is_a_usage_error_and_no_live_actor_a_state(run_dir, capsys):
    # docs/reliability.md: a finished run exits 1 ("no live actor"); bad arguments exit 2
    rc, _, err = _cli(capsys, "chaos", run_dir, "kill", "nobody")
    line = _one_line(err, "chaos")
    assert rc == 2 and "no actor of that name" in line and "cluster-head-c0" in line
    rc, _, err = _cli(capsys, "chaos", run_dir, "kill", "cluster-head-c9")
    assert rc == 2 and "did you mean cluster-head-c" in err
    for target in ("explorer", "cluster-head-c0"):  # negative controls: real names, none live
        rc, _, err = _cli(capsys, "chaos", run_dir, "kill", target)
        assert rc == 1 and "no live actor" in err


def test_ps_of_a_root_that_does_not_exist(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").touch()
    for root in ("nowhere", "afile"):
        for extra in ([], ["--json"]):
            rc, out, err = _cli(capsys, "ps", "--root", root, *extra)
            assert rc == 2 and out == "" and f"--root {root}" in _one_line(err, "ps")
    # negative controls: no ./runs yet is no runs; an empty folder has none
    rc, _, err = _cli(capsys, "ps")
    assert rc == 0 and "no runs under" in err
    (tmp_path / "empty").mkdir()
    assert _cli(capsys, "ps", "--root", "empty", "--json")[:2] == (0, "[]\n")
