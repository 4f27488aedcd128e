"""Experiment tracking: `fedhub up --tensorboard` writes event files that TensorBoard's own reader
reads back with the documented tags, one step per round; a missing package or an unknown backend
exits 2 before any run dir exists."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from support import SMOKE, run_fedhub
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from fedhub import cli, config
from fedhub.job import driver, tracking


def _global_rows(run_dir: Path) -> list[dict]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["kind"] == "global"]


def test_tensorboard_event_files_read_back(tmp_path, capsys):
    # Prepare
    run_dir = tmp_path / "run"
    # Execute
    rc = cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--tensorboard",
                   "--run-dir", str(run_dir)])
    # Assert
    assert rc == 0, capsys.readouterr().err
    acc = EventAccumulator(str(run_dir / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    every_round = {"charts/ucr", "charts/ucr/cluster_0", "charts/ucr/cluster_1", "charts/epsilon",
                   "charts/budget_used", "charts/round_time_s", "charts/random_baseline",
                   "losses/td_loss", "losses/td_loss/cluster_0", "losses/td_loss/cluster_1",
                   *(f"energy/{t}_j" for t in ("fly", "train", "comm", "agg", "total")),
                   "energy/cumulative_total_j"}
    eval_rounds = {"charts/success_rate", "charts/ker", "charts/ktc"}
    assert every_round | eval_rounds <= tags
    for tag in every_round:
        assert [e.step for e in acc.Scalars(tag)] == [1, 2, 3, 4, 5, 6], tag
    for tag in eval_rounds:  # success only where the run evaluated (rounds 3 and 6), never a fake 0
        assert [e.step for e in acc.Scalars(tag)] == [3, 6], tag
    rows = _global_rows(run_dir)
    assert [e.value for e in acc.Scalars("charts/success_rate")] == pytest.approx(
        [r["success_rate"] for r in rows if r["success_rate"] is not None])
    assert acc.Scalars("energy/cumulative_total_j")[-1].value == pytest.approx(
        rows[-1]["energy_total"]["total"], rel=1e-6)
    hp = acc.PluginTagToContent("hparams")
    assert "_hparams_/session_start_info" in hp and "_hparams_/experiment" in hp
    assert b"protocol.K" in hp["_hparams_/session_start_info"]


def test_tensorboard_off_by_default_writes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    assert cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--rounds", "1",
                     "--run-dir", str(run_dir)]) == 0
    assert (run_dir / "summary.json").is_file()
    assert not (run_dir / "tensorboard").exists()


def test_missing_tensorboard_package_exits_2_before_the_run_dir(tmp_path, monkeypatch, capsys):
    # Prepare: make `import torch.utils.tensorboard` fail as it does without the package.
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    run_dir = tmp_path / "run"
    # Execute
    rc = cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--tensorboard",
                   "--run-dir", str(run_dir)])
    # Assert
    err = capsys.readouterr().err
    assert rc == 2
    assert "pip install 'fedhub[tensorboard]'" in err
    assert not run_dir.exists()


def test_mlflow_switch_is_refused_with_the_available_backends(tmp_path, capsys):
    run_dir = tmp_path / "run"
    rc = cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--set", "logging.mlflow=true",
                   "--run-dir", str(run_dir)])
    assert rc == 2
    assert "logging.mlflow" in capsys.readouterr().err
    assert not run_dir.exists()


def test_round_scalars_leave_missing_values_out():
    rep = driver.RoundReport(
        round=0, rounds_total=1,
        global_row={"success_rate": None, "ker": None, "ktc": float("nan"), "epsilon": 0.5,
                    "random_baseline": 0.0, "round_time_s": 0.1, "energy_total": {"total": 30.0}},
        cluster_rows=[{"cluster": 0, "ucr": 0.5, "td_loss": None, "budget_used": 8,
                       "energy": {"fly": 10.0, "total": 10.0}},
                      {"cluster": 1, "ucr": 1.0, "td_loss": 0.2, "budget_used": 8,
                       "energy": {"fly": 20.0, "total": 20.0}}],
        events=[])
    s = tracking.round_scalars(rep)
    assert "charts/success_rate" not in s and "charts/ker" not in s and "charts/ktc" not in s
    assert "losses/td_loss/cluster_0" not in s
    assert s["charts/ucr"] == pytest.approx(0.75)
    assert s["losses/td_loss"] == pytest.approx(0.2)  # the mean over clusters that learned
    assert s["energy/fly_j"] == 30.0 and s["energy/train_j"] == 0.0
    assert s["charts/budget_used"] == 16


def test_from_config_builds_enabled_backends_only(tmp_path):
    off = config.load(SMOKE)
    on = config.load(SMOKE, ["logging.tensorboard=true"])
    assert tracking.from_config(off, tmp_path) == []
    (tb,) = tracking.from_config(on, tmp_path)
    assert isinstance(tb, tracking.TensorBoardTracker)
    tb.close()
    assert not (tmp_path / "tensorboard").exists()  # nothing written before the first round


def _wandb_records(path: Path) -> list:
    """The records of a W&B run file (`run-<id>.wandb`): a 7-byte header (":W&B", magic,
    version), then LevelDB-log blocks of 32 KiB holding protobuf `Record`s, possibly in pieces."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, out, buf = 7, 32768, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        if left < 7 or (length == 0 and kind == 0):  # the rest of the block is padding
            pos += left
            continue
        buf += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # a whole record, or its last piece
            rec = pb.Record()
            rec.ParseFromString(buf)
            out.append(rec)
            buf = b""
    return out


def test_wandb_offline_files_read_back(tmp_path):
    # Prepare: offline, so nothing leaves the machine; a subprocess, as a user runs it (wandb's
    # service does not survive pytest's capture of the test process's file descriptors)
    pytest.importorskip("wandb")
    run_dir = tmp_path / "run"
    # Execute
    res = run_fedhub("up", str(SMOKE), "--mode", "local", "--no-tui", "--rounds", "3",
                     "--set", "logging.wandb=true", "--run-dir", str(run_dir), timeout=300,
                     env={**os.environ, "WANDB_MODE": "offline"})
    # Assert: one history row per round, the same values as metrics.jsonl, the config attached
    assert res.returncode == 0, res.stderr
    [path] = (run_dir / "wandb").glob("offline-run-*/run-*.wandb")
    recs = _wandb_records(path)
    hist = [{i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in r.history.item}
            for r in recs if r.WhichOneof("record_type") == "history"]
    assert [h["round"] for h in hist] == [1, 2, 3]
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for h, t in zip(hist, range(3), strict=True):
        ucrs = [r["ucr"] for r in rows if r["kind"] == "cluster" and r["round"] == t]
        assert h["charts/ucr"] == pytest.approx(sum(ucrs) / len(ucrs))
    assert hist[-1]["charts/success_rate"] == pytest.approx(_global_rows(run_dir)[-1]["success_rate"])
    [run] = [r.run for r in recs if r.WhichOneof("record_type") == "run"]
    assert "protocol.K" in {i.key for i in run.config.update}


def test_missing_wandb_package_exits_2_before_the_run_dir(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)
    run_dir = tmp_path / "run"
    rc = cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--set", "logging.wandb=true",
                   "--run-dir", str(run_dir)])
    assert rc == 2 and "pip install 'fedhub[wandb]'" in capsys.readouterr().err
    assert not run_dir.exists()


def test_wandb_without_a_login_exits_2_before_the_run_dir(tmp_path, monkeypatch, capsys):
    # Online mode, no key, no netrc entry, no `wandb offline` setting: wandb would refuse only
    # once the actors run; the config check says it first.
    pytest.importorskip("wandb")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("NETRC", str(tmp_path / "netrc"))
    monkeypatch.chdir(tmp_path)
    for var in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_BASE_URL"):
        monkeypatch.delenv(var, raising=False)
    run_dir = tmp_path / "run"
    rc = cli.main(["up", str(SMOKE), "--mode", "local", "--no-tui", "--set", "logging.wandb=true",
                   "--run-dir", str(run_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and "wandb login" in err and "WANDB_MODE=offline" in err, err
    assert not run_dir.exists()
    # Control: each way wandb can log counts as a login
    from fedhub.job import tracking

    (tmp_path / "netrc").write_text("machine api.wandb.ai login user password k\n")
    assert tracking.wandb_can_log()
    (tmp_path / "netrc").unlink()
    assert not tracking.wandb_can_log()
    monkeypatch.setenv("WANDB_MODE", "offline")
    assert tracking.wandb_can_log()
