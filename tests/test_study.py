"""The study commands: sweep specs, the sweep runner (local and ray), report findings, advise."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps
from support import ROOT, SMOKE, TINY_SET, write_spec

from fedhub import cli
from fedhub.study import advise as advise_mod
from fedhub.study import report, spec, stats, sweep
from fedhub.study.results import COLUMNS, DESIGN, design, summarize

# ---- spec -----------------------------------------------------------------------------------


def test_spec_expands_the_cartesian_product_with_seeds(tmp_path):
    s = spec.load_spec(write_spec(tmp_path / "s.yaml", grid={"protocol.K": [2, 4],
                                                           "replay.kind": ["per", "uniform"]},
                                  seeds=[0, 1]))
    trials = s.trials()
    assert len(trials) == 8
    assert len({t.id for t in trials}) == 8
    assert trials[0].grid == {"protocol.K": 2, "replay.kind": "per"}
    assert "run.seed=1" in trials[1].overrides and "protocol.K=2" in trials[1].overrides
    assert s.grid_keys == ["protocol.K", "replay.kind"]


@pytest.mark.parametrize("over, needle", [
    ({"grdi": {"protocol.b": [8]}}, "grdi: unknown key"),
    ({"grid": {"protocol.b": 8}}, "grid.protocol.b: expected a non-empty list"),
    ({"grid": {"protocol.bb": [8]}}, "grid.protocol.bb: not a config field (did you mean protocol.b?)"),
    ({"set": {"replay.kindd": "per"}}, "set.replay.kindd: not a config field"),
    ({"grid": {"protocol.b": [0]}}, "protocol.b"),            # a bad value: the trial's config
    ({"seeds": "0"}, "seeds: expected a non-empty list"),
    ({"set": {"run.seed": 3}}, "set.run.seed: set by the sweep (use seeds:)"),
    ({"set": {"runtime.mode": "process"}}, "its trials run in local mode in worker processes"),
    ({"base": "no_such_config"}, "base: 'no_such_config'"),
])
def test_bad_spec_exits_2_naming_the_path(tmp_path, capsys, over, needle):
    p = write_spec(tmp_path / "s.yaml", **over)
    rc = cli.main(["sweep", str(p), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and str(p) in err
    assert not (tmp_path / "out").exists()


# ---- sweep end to end -----------------------------------------------------------------------


def test_sweep_runs_a_2x1_grid_and_resumes(tmp_path, capsys):
    p = write_spec(tmp_path / "s.yaml")
    out = tmp_path / "out"
    rc = cli.main(["sweep", str(p), "--out", str(out), "--workers", "2", "--no-progress"])
    assert rc == 0
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    # The grid's axis, then the design columns it does not vary (resolved from the config).
    assert list(rows[0]) == ["trial", "protocol.b", "protocol.K", "replay.kind", "seed", *COLUMNS,
                             "status"]
    assert [r["protocol.b"] for r in rows] == ["8", "16"]
    smoke = spec.trial_config(str(SMOKE), [])
    assert {(r["protocol.K"], r["replay.kind"]) for r in rows} == {(str(smoke.protocol.K),
                                                                    smoke.replay.kind)}
    assert all(r["status"] == "ok" and r["rounds"] == "3" and r["env"] == "pd_chem" for r in rows)
    assert all(0.0 < float(r["ucr_mean"]) <= 1.0 and float(r["energy_fly_kj"]) > 0 for r in rows)
    assert all(r["ker_converged"] != "" for r in rows)
    jl = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [r["trial"] for r in jl] == [r["trial"] for r in rows]
    for r in rows:  # each trial in its own run dir
        assert (out / "trials" / r["trial"] / "summary.json").is_file()

    # Resume, nothing to do: exits 0 at once, no trial re-run.
    res = {r["trial"]: (out / "trials" / r["trial"] / "result.json") for r in rows}
    mtimes = {k: v.stat().st_mtime_ns for k, v in res.items()}
    capsys.readouterr()
    assert cli.main(["sweep", str(p), "--out", str(out), "--no-progress"]) == 0
    assert "all 2 trials finished" in capsys.readouterr().out
    assert {k: v.stat().st_mtime_ns for k, v in res.items()} == mtimes

    # A torn trial (run dir without result.json) runs again; the finished one is skipped.
    torn, kept = rows[0]["trial"], rows[1]["trial"]
    res[torn].unlink()
    (out / "trials" / torn / "summary.json").unlink()
    assert cli.main(["sweep", str(p), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "1 of 2 trials to run" in capsys.readouterr().out
    assert res[torn].is_file() and (out / "trials" / torn / "summary.json").is_file()
    assert res[kept].stat().st_mtime_ns == mtimes[kept]
    with open(out / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == 2


def test_a_finished_trial_whose_spec_or_base_changed_runs_again(tmp_path, capsys):
    import shutil

    base = tmp_path / "base.yaml"
    shutil.copyfile(SMOKE, base)
    p = write_spec(tmp_path / "s.yaml", base=str(base))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(p), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    trials = sorted(d.name for d in (out / "trials").iterdir())

    def rounds() -> list[str]:
        with open(out / "results.csv") as f:
            return [r["rounds"] for r in csv.DictReader(f)]

    assert rounds() == ["3", "3"]
    # Execute 1: the spec's set changed (3 -> 4 rounds): every trial is another trial now
    capsys.readouterr()
    p4 = write_spec(tmp_path / "s4.yaml", base=str(base),
                    set={**TINY_SET, "run.rounds": 4, "protocol.eval_every": 4})
    assert cli.main(["sweep", str(p4), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    said = capsys.readouterr().out
    # Assert: run again, said so, the tables and the spec copy those of this spec
    assert "2 finished trials run again" in said and "overrides changed" in said
    assert rounds() == ["4", "4"]
    assert (out / "spec.yaml").read_text() == p4.read_text()
    # Execute 2: the base file edited under the same spec
    base.write_text(base.read_text().replace("seed: 7", "seed: 8", 1))
    assert cli.main(["sweep", str(p4), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert "was edited" in capsys.readouterr().out
    # Control: nothing changed, nothing runs again
    assert cli.main(["sweep", str(p4), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    again = capsys.readouterr().out
    assert "all 2 trials finished" in again and "run again" not in again
    assert sorted(d.name for d in (out / "trials").iterdir()) == trials


@pytest.mark.parametrize("to", ["group", "parent"])
def test_ctrl_c_stops_a_sweep_with_a_line_not_a_traceback_and_leaves_no_worker(tmp_path, to):
    # (to the parent only, as `kill -INT PID` does: its worker never sees the interrupt and
    # must be ended by the parent, not waited for)
    import os
    import signal
    import subprocess
    import sys
    import time

    p = write_spec(tmp_path / "s.yaml", set={**TINY_SET, "run.rounds": 100_000})  # endless here
    out = tmp_path / "out"
    # stderr to a file, and the parent's own exit waited for: a pipe stays open while any child
    # (the forkserver, a worker) holds it, so its EOF says nothing about the sweep's exit
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err_file:
        # SIGINT as a terminal has it: a job started with `&` by a non-interactive shell (a
        # CI script, `make test &`) inherits it ignored, and a Python started so keeps it so
        argv = [sys.executable, "-m", "fedhub", "sweep", str(p), "--out", str(out), "--workers",
                "1", "--no-progress"]
        reset = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                 "os.execv(sys.argv[1], sys.argv[1:])")
        proc = subprocess.Popen([sys.executable, "-c", reset, *argv],
                                start_new_session=True, stdout=subprocess.DEVNULL,
                                stderr=err_file, env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    try:
        deadline = time.monotonic() + 120
        while not list((out / "trials").glob("*/metrics.jsonl")) and time.monotonic() < deadline:
            time.sleep(0.2)  # a trial is under way
        assert time.monotonic() < deadline, "no trial started"
        # Execute: what a terminal's Ctrl-C does (SIGINT to the whole foreground group)
        (os.killpg if to == "group" else os.kill)(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:  # where it hangs: every thread's stack (faulthandler)
            proc.send_signal(signal.SIGABRT)
            proc.wait(timeout=30)
            raise AssertionError("the sweep did not end after Ctrl-C:\n"
                                 + err_path.read_text()[-8000:]) from None
    except BaseException:  # the whole group, whether or not the sweep itself is gone
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        raise
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    err = err_path.read_text()
    # Assert
    assert proc.returncode == 130, err
    assert "interrupted" in err and "run the same command again" in err.lower()
    assert "Traceback" not in err
    left = ""
    for _ in range(50):  # a forkserver notices its parent's exit at its next read
        left = subprocess.run(["ps", "-o", "pid,args", "-g", str(proc.pid), "--no-headers"],
                              capture_output=True, text=True).stdout.strip()
        if not left:
            break
        time.sleep(0.2)
    if left:
        os.killpg(proc.pid, signal.SIGKILL)  # clean up before failing
    assert not left, f"left running after the interrupted sweep: {left}"


def test_a_failing_trial_is_reported_and_the_others_finish(tmp_path):
    good = tmp_path / "good.yaml"
    bad = tmp_path / "bad.yaml"
    good.write_text(SMOKE.read_text())
    bad.write_text(SMOKE.read_text())
    s = spec.load_spec(write_spec(tmp_path / "s.yaml", base=[str(good), str(bad)],
                                  grid={"protocol.b": [8]}))
    bad.write_text("protocol: {K: 'not a number'}\n")  # breaks only that trial, at run time
    out = tmp_path / "out"
    msgs = []
    stats = sweep.run_sweep(s, out, sweep.LocalEngine(2), progress=False, echo=msgs.append)
    assert [tid for tid, _ in stats["failed"]] == ["base-bad_b8_s0"]
    assert "ConfigError" in stats["failed"][0][1] and "protocol.K" in stats["failed"][0][1]
    assert any("failed base-bad_b8_s0" in m for m in msgs)
    rows = sweep.result_rows(s, out)
    assert {r["trial"]: r["status"] for r in rows} == {"base-good_b8_s0": "ok",
                                                        "base-bad_b8_s0": "failed"}
    # The failed trial is run again next time (and fails again: exit code 1 from the command).
    assert [t.id for t in sweep.pending(s, out)] == ["base-bad_b8_s0"]


def test_ray_engine(tmp_path, capsys):
    p = write_spec(tmp_path / "s.yaml")
    try:
        import ray
    except ImportError:
        rc = cli.main(["sweep", str(p), "--out", str(tmp_path / "out"), "--engine", "ray"])
        assert rc == 2 and "pip install 'fedhub[ray]'" in capsys.readouterr().err
        return
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        rc = cli.main(["sweep", str(p), "--out", str(tmp_path / "out"), "--engine", "ray",
                       "--no-progress"])
    finally:
        ray.shutdown()
    assert rc == 0
    with open(tmp_path / "out" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert [r["protocol.b"] for r in rows] == ["8", "16"]


# ---- report on fabricated tables built with the real row functions ---------------------------

GRID = {"protocol.K": [8, 16, 32, 64], "protocol.b": [8, 32, 128, 256],
        "replay.kind": ["per", "uniform"]}


def _metrics_rows(ucr, sr, ker, e_learn, rounds=40):
    """The metrics.jsonl rows of a fabricated run with these final figures."""
    rows = []
    for t in range(rounds):
        rows.append({"kind": "cluster", "round": t, "cluster": 0, "ucr": ucr})
        g = {"kind": "global", "round": t, "success_rate": None, "ker": None, "ktc": None,
             "energy_total": {"fly": 1e5, "train": e_learn / 3, "comm": e_learn / 3,
                              "agg": e_learn / 3, "total": 1e5 + e_learn}}
        if (t + 1) % 10 == 0:
            g.update(success_rate=sr * (t + 1) / rounds, ker=ker, ktc=0.5 + ker)
        rows.append(g)
    return rows


def _paper_like(K, b, kind, env, rng, opposite=False):
    """Figures that follow the paper (or, `opposite`, invert it), with seed noise."""
    lb = math.log2(b / 8) / 5  # 0 at b = 8, 1 at b = 256
    if not opposite:
        ucr = 0.9 * 2 ** (-0.4 * math.log2(b / 8) - 0.08 * math.log2(K / 8))  # b: −75 %, K: −15 %
        sr = 0.30 + 0.14 * lb
        e_learn = 1e3 * K
    else:
        ucr = 0.3 + 0.5 * lb + 0.05 * math.log2(K / 8) / 3
        sr = 0.60 - 0.20 * lb
        e_learn = 1e3 * 64 / K
    weak = "uniform" if not opposite else "per"  # PER +0.1 on PD-Chem, 3x on SD-Fire
    if kind == weak:
        sr = sr - 0.1 if env == "pd_chem" else sr / 3
    sr = float(np.clip(sr + rng.normal(0, 0.01), 0, 1))
    ker = 0.05 + (0.3 if not opposite else -0.3) * sr + rng.normal(0, 0.002)
    return ucr * (1 + rng.normal(0, 0.01)), sr, ker, e_learn * (1 + rng.normal(0, 0.01))


def _noise(K, b, kind, env, rng):
    """Every cell the same up to seed noise."""
    return (0.5 + rng.normal(0, 0.03), float(np.clip(0.5 + rng.normal(0, 0.08), 0, 1)),
            0.1 + rng.normal(0, 0.03), 1e3 * (1 + rng.normal(0, 0.05)))


@pytest.fixture(scope="module")
def trial_configs() -> dict:
    """The fabricated sweeps' trial configs, loaded once for the module: the sweeps below share
    most of their 64-192 trials, and a trial's config (two YAML files, validated) is ~20 ms of
    pure-Python YAML; the report, not the loading, is what these tests check. Read only."""
    return {}


def _fabricated_sweep(tmp_path: Path, configs: dict, name: str, figures_of, seeds=(0, 1, 2),
                      noise_seed=0, grid=None, fixed=None, legacy=False) -> Path:
    """A sweep dir of fabricated trials. `fixed` sets config keys the grid does not vary; each
    row carries the design columns as `execute_trial` writes them, or (`legacy`) leaves them out
    as tables written before they existed did, with the trial's config.yaml in its run dir.
    `configs`: the `trial_configs` cache."""
    from fedhub import config

    data = {"name": "fab", "base": [str(ROOT / "configs" / "pd_chem.yaml"),
                                    str(ROOT / "configs" / "sd_fire.yaml")],
            "grid": grid or GRID, "set": dict(fixed or {}), "seeds": list(seeds)}
    s = spec.parse_spec(data, tmp_path / "fab.yaml", validate=False)
    out = tmp_path / name
    rng = np.random.default_rng(noise_seed)
    for t in s.trials():
        env = t.grid["base"]
        key = (t.base, tuple(t.overrides))
        if key not in configs:
            configs[key] = spec.trial_config(t.base, t.overrides)
        cfg = configs[key]
        figs = figures_of(cfg.protocol.K, cfg.protocol.b, cfg.replay.kind, env, rng)
        row = summarize(_metrics_rows(*figs), 40, env)
        curves = row.pop("_curves")
        row.pop("_final_eval_round")
        if legacy:
            (out / "trials" / t.id).mkdir(parents=True)
            (out / "trials" / t.id / "config.yaml").write_text(config.dump(cfg))
        else:
            row |= design(cfg)
        sweep.write_result(out, t, {"status": "ok", "row": row | {"wall_s": 1.0}, "curves": curves})
    sweep.write_tables(s, out)
    return out


def _verdicts(res) -> dict:
    return {(f["id"], f["world"]): f["verdict"] for f in res["findings"]}


def test_report_reproduces_findings_on_a_table_that_has_the_effects(tmp_path, trial_configs):
    # Prepare: the positive control: every effect of the paper, 3 seeds with noise
    d = _fabricated_sweep(tmp_path, trial_configs, "rep", _paper_like)
    # Execute
    res = report.build_report(d, tmp_path / "rep_out")
    # Assert: every finding a (K, b) grid can show is reproduced, with its statistics
    verdicts = _verdicts(res)
    for key in [("ucr_k", "pd_chem"), ("ucr_b", "sd_fire"), ("ucr_b_cut", "pd_chem"),
                ("per_chem", "pd_chem"), ("per_fire", "sd_fire"), ("rho_fire", "sd_fire"),
                ("b_success", "pd_chem"), ("b_success", "sd_fire"), ("energy_k", "sd_fire")]:
        assert verdicts[key] == report.REPRODUCED, (key, res["findings"])
    # ρ = 0.37 needs ~55 configurations for power 0.8: on 16 the strong ρ here is not enough.
    rho_chem = next(f for f in res["findings"] if f["id"] == "rho_chem")
    assert rho_chem["p"] < 0.001 and rho_chem["power"] < 0.8
    assert rho_chem["verdict"] == report.INCONCLUSIVE
    for f in res["findings"]:
        assert f["verdict"] in stats.VERDICTS and f["test"] and f["n"] > 0, f
        if f["verdict"] == report.REPRODUCED:
            assert f["p"] < 0.05 and f["power"] >= 0.8 and f["lo"] <= f["effect"] <= f["hi"], f
    # |ρ| < 0.05 by TOST needs thousands of configurations: a 16-cell grid cannot show it.
    assert verdicts[("rho_k", "pd_chem")] == report.INCONCLUSIVE
    assert ("rho_k", "sd_fire") not in verdicts  # the paper states it for PD-Chem only
    md = (tmp_path / "rep_out" / "report.md").read_text()
    assert "**reproduced**" in md and "TOST" in md and "power" in md
    for fig in ("ucr_heatmap.png", "ker_vs_ucr.png", "ktc_vs_ker.png", "success_energy_kb.png",
                "per_vs_uniform.png", "learning_curves.png"):
        assert (tmp_path / "rep_out" / fig).stat().st_size > 1000


@pytest.mark.parametrize("noise_seed", [0, 1, 2])
def test_report_never_reproduces_a_success_finding_on_pure_noise(tmp_path, trial_configs, noise_seed):
    # Prepare: every cell identical up to seed noise (the negative control)
    d = _fabricated_sweep(tmp_path, trial_configs, "noise", _noise, noise_seed=noise_seed)
    # Execute
    tested, _ = report.findings(report.load_rows(d))
    res = {"findings": tested}
    # Assert
    success = [f for f in res["findings"] if f["side"] == "success"]
    assert {f["id"] for f in success} == report.SUCCESS_SIDE
    assert all(f["verdict"] in (report.INCONCLUSIVE, report.CONTRADICTED) for f in success), success
    # The success-blind findings on noise are not reproduced either (no UCR or energy trend).
    assert all(f["verdict"] != report.REPRODUCED for f in res["findings"]), res["findings"]


def test_report_contradicts_the_opposite_and_omits_what_the_sweep_lacks(tmp_path, trial_configs):
    d = _fabricated_sweep(tmp_path, trial_configs, "opp", lambda *a: _paper_like(*a, opposite=True))
    res = report.build_report(d, tmp_path / "opp_out")
    verdicts = _verdicts(res)
    for key in [("ucr_k", "pd_chem"), ("ucr_b", "sd_fire"), ("ucr_b_cut", "pd_chem"),
                ("per_chem", "pd_chem"), ("per_fire", "sd_fire"), ("rho_chem", "pd_chem"),
                ("energy_k", "pd_chem")]:
        assert verdicts[key] == report.CONTRADICTED, (key, res["findings"])
    # Only PD-Chem rows with one b: the b findings are untested, SD-Fire's findings left out.
    rows = [r for r in report.load_rows(d) if r["env"] == "pd_chem" and r["protocol.b"] == 32]
    tested, untested = report.findings(rows)
    assert all(f["world"] == "pd_chem" for f in tested + untested)
    assert {f["id"] for f in untested} >= {"ucr_b", "ucr_b_cut", "b_success"}
    assert "per_chem" in {f["id"] for f in tested}


@pytest.mark.parametrize("legacy", [False, True], ids=["design-columns", "config-of-each-trial"])
def test_findings_are_tested_at_a_k_the_grid_does_not_vary(tmp_path, trial_configs, legacy):
    # Prepare: K fixed by the spec's `set` (the decisive PER sweep's design), b and replay kind
    # on the grid; rows with the design columns, or an older table without them
    d = _fabricated_sweep(tmp_path, trial_configs, "fixedk", _paper_like, fixed={"protocol.K": 16},
                          grid={"protocol.b": [8, 64, 256], "replay.kind": ["per", "uniform"]},
                          legacy=legacy)
    # Execute
    rows = report.load_rows(d)
    tested, untested = report.findings(rows)
    # Assert: every row knows its K; PER vs uniform is paired at (K = 16, b) and reproduced
    assert {r["protocol.K"] for r in rows} == {16} and all(r[k] is not None for r in rows
                                                            for k in DESIGN)
    verdicts = {(f["id"], f["world"]): f for f in tested}
    for key in [("per_chem", "pd_chem"), ("per_fire", "sd_fire"), ("ucr_b", "pd_chem")]:
        assert verdicts[key]["verdict"] == report.REPRODUCED, verdicts.get(key)
    assert verdicts[("per_chem", "pd_chem")]["n"] == 9  # 3 b x 3 seeds, paired
    # b's UCR cut is there, but "K 8→64 by less" has one K: half a claim does not reproduce it
    cut = verdicts[("ucr_b_cut", "pd_chem")]
    assert cut["verdict"] == report.INCONCLUSIVE and "K's cut not measured" in cut["measured"], cut
    # What a single K cannot show is said, not tested
    assert {"ucr_k", "energy_k", "b_success"} <= {f["id"] for f in untested}
    if legacy:  # a trial whose config this version cannot read: that row only goes without K
        bad = rows[0]["trial"]
        (d / "trials" / bad / "config.yaml").write_text("protocol: {K: -5}\n")
        again = {r["trial"]: r for r in report.load_rows(d)}
        assert again[bad]["protocol.K"] is None
        assert all(r["protocol.K"] == 16 for t, r in again.items() if t != bad)


def test_spearman_p_is_exact_for_few_configurations():
    # A perfect ranking of 3 configurations happens by chance in 2 of 6 pairings: p = 1/3, and
    # no 3-point test can reach 5 % (scipy's t approximation says p = 0 there).
    sp = stats.spearman([1, 2, 3], [0.1, 0.5, 0.9])
    assert sp["rho"] == 1.0 and sp["p"] == pytest.approx(1 / 3)
    assert stats.power_spearman(0.9, 3) == 0.0
    # 5 points: exact p of ρ = 1 is 2 / 120; with one swap ρ = 0.9, p = 2·(1 + 4) / 120
    assert stats.spearman(range(5), [0, 1, 2, 3, 4])["p"] == pytest.approx(2 / 120)
    assert stats.spearman(range(5), [0, 2, 1, 3, 4])["p"] == pytest.approx(10 / 120)
    # Above the exact range the test is scipy's, unchanged
    x = np.arange(12.0)
    y = x + np.random.default_rng(0).normal(0, 3, 12)
    assert stats.spearman(x, y)["p"] == pytest.approx(sps.spearmanr(x, y).pvalue)


def test_rho_reproduced_on_a_grid_large_enough_for_its_power():
    # Prepare: 8 x 8 configurations x 2 seeds where SR rises with KER (ρ near 0.6), PD-Chem
    rng = np.random.default_rng(0)
    rows = []
    for K in [2 ** i for i in range(1, 9)]:
        for b in [2 ** i for i in range(1, 9)]:
            q = rng.normal()
            for seed in (0, 1):
                rows.append({"env": "pd_chem", "protocol.K": K, "protocol.b": b, "seed": seed,
                             "final_success": 0.5 + 0.1 * q + rng.normal(0, 0.02),
                             "ker_converged": 0.2 + 0.05 * (q + rng.normal(0, 1.0)),
                             "ucr_mean": 0.5, "energy_learn_kj": 1.0})
    # Execute
    tested, _ = report.findings(rows)
    # Assert
    f = next(f for f in tested if f["id"] == "rho_chem")
    assert f["n"] == 64 and f["power"] >= 0.8 and f["lo"] > 0, f
    assert f["verdict"] == report.REPRODUCED


def test_per_vs_uniform_figure_is_omitted_without_uniform_runs(tmp_path, trial_configs):
    d = _fabricated_sweep(tmp_path, trial_configs, "rep", _paper_like, seeds=(0, 1))
    rows = [r for r in report.load_rows(d) if r["replay.kind"] == "per"]
    names = report.figures(rows, report.configurations(rows), d, tmp_path / "figs")
    assert "per_vs_uniform.png" not in names and not (tmp_path / "figs" / "per_vs_uniform.png").exists()
    assert "ucr_heatmap.png" in names


# ---- advise ---------------------------------------------------------------------------------


def test_pareto_front_and_recommendation_on_a_known_table():
    pts = [{"env": "w", "protocol.K": k, "protocol.b": b, "final_success": s,
            "energy_learn_kj": e, "ucr_mean": u}
           for k, b, s, e, u in [(8, 8, 0.50, 10.0, 0.9), (16, 8, 0.60, 20.0, 0.8),
                                 (32, 8, 0.55, 40.0, 0.7), (8, 64, 0.70, 30.0, 0.3),
                                 (64, 64, 0.70, 80.0, 0.2)]]
    front = advise_mod.pareto_front(pts)
    assert [(p["protocol.K"], p["protocol.b"]) for p in front] == [(8, 8), (16, 8), (8, 64)]
    rec, _ = advise_mod.recommend(front, target=0.6)
    assert (rec["protocol.K"], rec["protocol.b"]) == (16, 8)
    rec, _ = advise_mod.recommend(front, energy_budget=25_000.0)
    assert (rec["protocol.K"], rec["protocol.b"]) == (16, 8)
    rec, why = advise_mod.recommend(front, energy_budget=5_000.0)
    assert rec is None and "budget" in why
    front_u = advise_mod.pareto_front(pts, x="ucr_mean", minimize_x=False)
    assert [(p["protocol.K"], p["protocol.b"]) for p in front_u] == [(8, 8), (16, 8), (8, 64)]


def test_advise_command_on_a_sweep(tmp_path, trial_configs, capsys):
    d = _fabricated_sweep(tmp_path, trial_configs, "rep", _paper_like, seeds=(0,))
    assert cli.main(["advise", str(d), "--target", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "Pareto front" in out and "recommended:" in out
    assert (d / "pareto.png").stat().st_size > 1000
    assert cli.main(["advise", str(tmp_path / "nothing")]) == 2


# ---- trials: reference controllers, retries, timeouts; the cost model -------------------------

TINY = ["run.rounds=3", "protocol.eval_every=3", "protocol.diag_every=3",
        "replay.log_experience=false", "run.seed=0"]


def test_reference_controllers_fly_the_trained_policys_last_test_episodes(tmp_path):
    from fedhub import envs
    from fedhub.protocol import metrics
    from fedhub.tools import policies

    # Prepare / Execute
    res = sweep.execute_trial(str(SMOKE), TINY, str(tmp_path / "rd"))
    # Assert: the trained policy flown on (world, episodes, eval_seed(seed, last round), uavs)
    # scores the row's final success, so the references' episodes are the policy's
    assert res["status"] == "ok", res
    row = res["row"]
    cfg = spec.trial_config(str(SMOKE), TINY)
    p = cfg.protocol
    seed = metrics.eval_seed(0, 2)
    pol = policies.load_policy(tmp_path / "rd")
    again = envs.evaluate("pd_chem", pol.act, p.eval_episodes, seed, p.eval_uavs, **cfg.env.params)
    assert again["success_rate"] == row["final_success"]
    for name, col in (("random", "random_success"), ("heuristic", "heuristic_success"),
                      ("plume_aware", "reference_success")):
        ref = envs.evaluate("pd_chem", name, p.eval_episodes, seed, p.eval_uavs, **cfg.env.params)
        assert row[col] == ref["success_rate"], (name, row)
    assert row["reference_policy"] == "plume_aware"
    assert row["heuristic_success"] > row["random_success"]  # they are different controllers


def test_a_retried_trial_continues_its_own_run_dir(tmp_path):
    from fedhub.job import driver, prepare

    # Prepare: an attempt that stopped after round 2 of 4 left its run dir behind
    over = [o for o in TINY if not o.startswith("run.rounds")] + ["run.rounds=4",
                                                                  "run.checkpoint_every=1"]
    cfg = spec.trial_config(str(SMOKE), over)
    rd = prepare.new_run_dir(cfg, tmp_path / "rd")
    stop = driver.StopSignal()
    driver.train(cfg, rd, stop=stop, on_round=lambda rep: stop.request() if rep.round == 1 else None)
    assert driver.resume_point(cfg, rd)["completed"] == 1
    # Execute: the retry, on the same (non-empty) run dir
    res = sweep.execute_trial(str(SMOKE), over, str(rd))
    # Assert
    assert res["status"] == "ok" and res["resumed"] is True, res
    assert res["row"]["rounds"] == 4


def test_a_trial_past_its_timeout_fails_saying_so(tmp_path):
    res = sweep.execute_trial(str(SMOKE), TINY, str(tmp_path / "rd"), timeout_s=0.001)
    assert res["status"] == "failed" and "TrialTimeout: timed out after 0.001 s" in res["error"]
    res = sweep.execute_trial(str(SMOKE), TINY, str(tmp_path / "rd2"), timeout_s=3600)
    assert res["status"] == "ok"  # negative control: a generous timeout changes nothing


def test_rows_are_appended_one_per_trial_and_rebuilt_in_spec_order(tmp_path):
    s = spec.load_spec(write_spec(tmp_path / "s.yaml", grid={"protocol.b": [8, 16, 32]}))
    out = tmp_path / "out"
    t8, t16, t32 = s.trials()
    for t in (t32, t8):
        sweep.write_result(out, t, {"status": "ok", "row": {"env": "pd_chem", "rounds": 3}})
    sweep.write_tables(s, out)
    sweep.write_result(out, t16, {"status": "ok", "row": {"env": "pd_chem", "rounds": 3}})
    sweep.append_row(s, out, t16, {"status": "ok", "row": {"env": "pd_chem", "rounds": 3}})
    with open(out / "results.csv") as f:
        assert [r["protocol.b"] for r in csv.DictReader(f)] == ["8", "32", "16"]
    assert len((out / "results.jsonl").read_text().splitlines()) == 3
    sweep.write_tables(s, out)
    with open(out / "results.csv") as f:
        assert [r["protocol.b"] for r in csv.DictReader(f)] == ["8", "16", "32"]


def test_cost_model_fit_recovers_known_coefficients_and_orders_trials(tmp_path):
    from fedhub.study import cost

    # Prepare: trials whose CPU time follows the model exactly
    truth = (0.2, 0.01, 2e-4)
    samples = []
    for K in (2, 8):
        for b in (8, 64, 256):
            cfg = spec.trial_config(str(SMOKE), [f"protocol.K={K}", f"protocol.b={b}"])
            samples.append((cfg, cost.multiplier(cfg) * float(cost.features(cfg) @ truth)))
    # Execute
    fitted = cost.fit(samples)["pd_chem"]
    # Assert
    assert [fitted["coef"][f] for f in cost.FEATURES] == pytest.approx(truth, rel=1e-6)
    model = {"worlds": {"pd_chem": fitted}}
    s = spec.load_spec(write_spec(tmp_path / "s.yaml", grid={"protocol.b": [8, 256, 64]}))
    est = cost.estimate(s, model)
    preds = {t.id: cost.predict(spec.trial_config(t.base, t.overrides), model) for t in s.trials()}
    assert est["trials"] == 3 and est["longest"]["trial"] == "b256_s0"
    assert est["core_hours"] == pytest.approx(sum(preds.values()) / 3600)


def test_estimate_command_prints_trials_core_hours_and_the_longest(tmp_path, capsys):
    s = write_spec(tmp_path / "s.yaml", grid={"protocol.b": [8, 256]})
    assert cli.main(["sweep", str(s), "--estimate", "--cores", "64"]) == 0
    out = capsys.readouterr().out
    assert "2 trials" in out and "core-hours" in out and "longest trial: b256_s0" in out
    assert "on 64 cores" in out and "model:" in out
    assert cli.main(["sweep", str(s)]) == 2  # without --estimate, --out is required
    assert "--out: required" in capsys.readouterr().err


def test_cost_predictions_load_one_config_per_grid_point(tmp_path, monkeypatch):
    from fedhub.study import cost

    s = spec.load_spec(write_spec(tmp_path / "s.yaml", grid={"protocol.b": [8, 256]},
                                  seeds=[0, 1, 2]))
    loaded = []
    real = spec.trial_config
    monkeypatch.setattr(spec, "trial_config", lambda b, o: loaded.append(o) or real(b, o))
    got = cost.predictions(s.trials())
    # Assert: 2 points, 6 trials; a point's seeds predicted alike, as each alone would be
    assert len(loaded) == 2 and len(got) == 6
    by_b = {}
    for t, world, pred in got:
        by_b.setdefault(t.grid["protocol.b"], set()).add(pred)
        assert world == "pd_chem"
    assert all(len(v) == 1 for v in by_b.values())
    alone = cost.predict(real(s.trials()[-1].base, s.trials()[-1].overrides))
    assert by_b[256] == {alone} and alone > next(iter(by_b[8]))
    assert [t.grid["protocol.b"] for t in sweep.longest_first(s, s.trials())][:3] == [256] * 3
