"""`fedhub plot`: PNG figures from a scripted run dir."""

from __future__ import annotations

import json

import pytest

from fedhub import cli
from fedhub.tools import plot

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_metrics(run_dir, rounds=6, clusters=2, with_energy_total=True):
    run_dir.mkdir(parents=True, exist_ok=True)
    cum = dict.fromkeys(("fly", "train", "comm", "agg"), 0.0)
    with open(run_dir / "metrics.jsonl", "w") as f:
        for r in range(rounds):
            for c in range(clusters):
                e = {"fly": 800.0 + r, "train": 20.0 + c, "comm": 6.0, "agg": 1.5}
                for k in cum:
                    cum[k] += e[k]
                f.write(json.dumps({"kind": "cluster", "round": r, "cluster": c, "ucr": 0.9 - 0.05 * c,
                                    "energy": {**e, "total": sum(e.values())}, "K": 4, "b": 16}) + "\n")
            g = {"kind": "global", "round": r, "rounds_total": rounds,
                 "success_rate": 0.1 * r if r % 2 == 0 else None, "random_baseline": 0.03}
            if with_energy_total:
                g["energy_total"] = {**cum, "total": sum(cum.values())}
            f.write(json.dumps(g) + "\n")
        f.write('{"kind": "cluster", "round": ')  # a running job's half-written last line


def test_plot_writes_four_valid_pngs(tmp_path):
    # Prepare
    run_dir = tmp_path / "run"
    write_metrics(run_dir)
    # Execute
    paths = plot.plot_run(run_dir)
    # Assert
    assert sorted(p.name for p in paths) == sorted(plot.FIGURES)
    for p in paths:
        assert p.parent == run_dir / "figures"
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, p


def test_cli_plot_out_dir(tmp_path, capsys):
    # Prepare
    run_dir, out = tmp_path / "run", tmp_path / "figs"
    write_metrics(run_dir, with_energy_total=False)
    # Execute
    rc = cli.main(["plot", str(run_dir), "--out", str(out), "--dpi", "60"])
    # Assert
    assert rc == 0
    printed = capsys.readouterr().out.split()
    assert sorted(printed) == sorted(str(out / f) for f in plot.FIGURES)
    assert all((out / f).read_bytes()[:8] == PNG_MAGIC for f in plot.FIGURES)


def test_cumulative_energy_falls_back_to_the_running_sum_of_cluster_rows(tmp_path):
    # Prepare: the same run with and without the global rows' energy_total
    write_metrics(tmp_path / "a", with_energy_total=True)
    write_metrics(tmp_path / "b", with_energy_total=False)
    # Execute
    ra, ca = plot.cumulative_energy(plot.load_run(tmp_path / "a"))
    rb, cb = plot.cumulative_energy(plot.load_run(tmp_path / "b"))
    # Assert
    assert ra == rb == list(range(6))
    for k in plot.ENERGY_TERMS:
        assert ca[k] == pytest.approx(cb[k])
    assert ca["fly"][-1] == pytest.approx(2 * sum(800.0 + r for r in range(6)))


@pytest.mark.parametrize("setup, message", [
    (lambda d: None, "no such run dir"),
    (lambda d: d.mkdir(), "does not exist"),
    (lambda d: (d.mkdir(), (d / "metrics.jsonl").write_text("")), "no metrics rows"),
])
def test_plot_without_metrics_is_a_clear_error(tmp_path, capsys, setup, message):
    run_dir = tmp_path / "run"
    setup(run_dir)
    rc = cli.main(["plot", str(run_dir)])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (run_dir / "figures").exists()


def test_several_runs_give_mean_and_std_bands_with_the_reference_lines(tmp_path, capsys):
    # Prepare: two "seeds" whose success differs by 0.2 at every evaluated round
    a, b, out = tmp_path / "a", tmp_path / "b", tmp_path / "figs"
    write_metrics(a)
    write_metrics(b)
    rows = [json.loads(x) for x in (b / "metrics.jsonl").read_text().splitlines()[:-1]]
    for r in rows:
        if r["kind"] == "global":
            r["references"] = {"random": 0.03, "heuristic": 0.7, "plume_aware": 0.9}
            if r["success_rate"] is not None:
                r["success_rate"] += 0.2
    (b / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    # Execute
    datas = [plot.load_run(a), plot.load_run(b)]
    rounds, mean, std = plot.band([plot.success_of(d) for d in datas])
    rc = cli.main(["plot", str(a), str(b), "--out", str(out), "--dpi", "50"])
    # Assert: the band is the two runs' mean ± std; the references are those the rows carry
    assert rounds == [0, 2, 4]
    assert mean == pytest.approx([0.1, 0.3, 0.5]) and std == pytest.approx([0.1, 0.1, 0.1])
    assert plot.references_of(datas) == pytest.approx(
        {"random": 0.03, "heuristic": 0.7, "plume_aware": 0.9})
    assert rc == 0 and all((out / f).read_bytes()[:8] == PNG_MAGIC for f in plot.FIGURES)


def test_several_runs_need_an_out_dir(tmp_path, capsys):
    write_metrics(tmp_path / "a")
    assert cli.main(["plot", str(tmp_path / "a"), str(tmp_path / "a")]) == 2
    assert "--out DIR" in capsys.readouterr().err


def _world(run_dir, env: str) -> None:
    (run_dir / "config.yaml").write_text(env)


def test_runs_of_different_worlds_are_not_averaged(tmp_path, capsys):
    for name in ("a", "b", "c", "d"):
        write_metrics(tmp_path / name)
    _world(tmp_path / "a", "env: {name: pd_chem}\n")
    _world(tmp_path / "b", "env: {name: sd_fire}\n")
    _world(tmp_path / "c", "env: {name: 'gymnasium:make', params: {id: CartPole-v1}}\n")
    _world(tmp_path / "d", "env: {name: 'gymnasium:make', params: {id: Acrobot-v1}}\n")
    for pair in (("a", "b"), ("c", "d")):
        # Execute
        rc = cli.main(["plot", *(str(tmp_path / x) for x in pair), "--out", str(tmp_path / "f")])
        # Assert
        assert rc == 2
        assert "different worlds" in capsys.readouterr().err
    # The same world twice (seeds) is what bands are for
    _world(tmp_path / "b", "env: {name: pd_chem}\n")
    assert cli.main(["plot", str(tmp_path / "a"), str(tmp_path / "b"), "--out",
                     str(tmp_path / "f")]) == 0


def test_the_film_hint_is_only_for_worlds_render_draws(tmp_path, capsys, monkeypatch):
    from fedhub.tools import policies

    write_metrics(tmp_path / "a")
    write_metrics(tmp_path / "c")
    _world(tmp_path / "a", "env: {name: pd_chem}\n")
    _world(tmp_path / "c", "env: {name: 'gymnasium:make', params: {id: CartPole-v1}}\n")
    # These scripted runs have no checkpoint, which `fedhub render --policy` needs: no hint
    # (a real run's hint: tests/test_cli_polish.py); given one, only a built-in world has it
    assert cli.main(["plot", str(tmp_path / "a")]) == 0
    assert "fedhub render" not in capsys.readouterr().err
    monkeypatch.setattr(policies, "checkpoint_dir", lambda run_dir, round=None: run_dir)
    assert cli.main(["plot", str(tmp_path / "a")]) == 0
    assert "fedhub render" in capsys.readouterr().err
    assert cli.main(["plot", str(tmp_path / "c")]) == 0
    assert "fedhub render" not in capsys.readouterr().err
