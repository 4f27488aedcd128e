"""The monitor at small terminal sizes, the legend, the energy scales and stale actors.

Rendered to a recording rich Console of a fixed size from a run dir written with the real row
types (see test_monitor.py).
"""

from __future__ import annotations

import json
import os

import pytest
from test_monitor import (
    T0,
    _energy,
    actor,
    append_jsonl,
    cluster_row,
    dead_pid,
    global_row,
    recording_console,
    screen,
    write_running_job,
)

from fedhub import monitor


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run-pd_chem"
    d.mkdir()
    return d


def add_clusters(d, n):
    """Clusters 2..n-1 for round 2, so the job has n clusters (the default config has 4)."""
    append_jsonl(d / "metrics.jsonl", [cluster_row(2, c, 0.7) for c in range(2, n)])


@pytest.mark.parametrize("clusters", [2, 4])
def test_fits_80x24_with_success_ucr_energy_and_the_q_hint(run_dir, clusters):
    # Prepare
    write_running_job(run_dir)
    add_clusters(run_dir, clusters)
    mon = monitor.Monitor(run_dir, console=recording_console(width=80, height=24))
    # Execute
    lines = screen(mon).splitlines()
    text = "\n".join(lines)
    # Assert: one screen, nothing wider; the essentials visible, the q hint on the last line
    assert len(lines) == 24 and max(len(x) for x in lines) <= 80
    assert "test success 62.5%" in text
    assert "UCR" in text and "0.500" in text
    assert "energy" in text and "learning 55.0 J" in text
    assert lines[-1].startswith(" q ") and "quit" in lines[-1]
    for c in range(clusters):  # every cluster's row fits
        assert any(line.startswith(f"│ {c} ") for line in lines)


def test_a_tiny_terminal_still_keeps_the_footer(run_dir):
    write_running_job(run_dir)
    mon = monitor.Monitor(run_dir, console=recording_console(width=60, height=12))
    lines = screen(mon).splitlines()
    assert len(lines) == 12 and lines[-1].startswith(" q ")


def test_big_terminal_keeps_every_panel(run_dir):
    write_running_job(run_dir)
    text = screen(monitor.Monitor(run_dir, console=recording_console(width=150, height=50)))
    assert "actors · " in text and "explorer-c1-0" in text and "learning" in text


def test_question_mark_toggles_a_legend_of_the_terms(run_dir):
    # Prepare
    write_running_job(run_dir)
    mon = monitor.Monitor(run_dir, console=recording_console(width=80, height=24))
    assert "legend (" not in screen(mon)
    # Execute
    mon.key("?")
    lines = screen(mon).splitlines()
    # Assert: one whole line (no ellipsis) for each term, and still the q hint
    for term in ("UCR", "KER", "KTC", "stage", "ε"):
        [line] = [x for x in lines if x.startswith(f"│ {term} ")]
        assert "…" not in line
    assert lines[-1].startswith(" q ")
    mon.key("?")
    assert "legend (" not in screen(mon)


def test_learning_energy_has_its_own_scale(run_dir):
    # Prepare: flight 1,000× the learning terms, as in the real system
    write_running_job(run_dir)
    append_jsonl(run_dir / "metrics.jsonl", [
        cluster_row(3, 0, 0.9), cluster_row(3, 1, 0.9),
        global_row(3, 0.5, energy=_energy(1_000_000.0, 600.0, 300.0, 100.0))])
    mon = monitor.Monitor(run_dir, console=recording_console(width=100, height=60))
    # Execute
    text = screen(mon)
    # Assert: learning is 0.1 % of all, and its terms are shares of learning (60/30/10 %)
    def row(label):
        [line] = [x for x in text.splitlines() if f"│ {label} " in x]
        return line
    assert row("■ fly").rstrip(" │").endswith("99.90%")
    assert row("learning").rstrip(" │").endswith("0.1%")
    for term, share in (("train", "60.0%"), ("comm", "30.0%"), ("agg", "10.0%")):
        assert row(f"  ■ {term}").rstrip(" │").endswith(share)


def test_tiny_shares_are_not_shown_as_zero():
    assert monitor.fmt_share(0.00019) == "0.019%" and monitor.fmt_share(0.5) == "50.0%"
    assert monitor.fmt_share(0.0) == "0.0%" and monitor.fmt_share(None) == "—"
    assert monitor.fmt_share(0.99981) == "99.98%" and monitor.fmt_share(1.0) == "100.0%"


def test_actors_of_a_dead_supervisor_are_stale_not_alive(run_dir):
    # Prepare: the table still says alive, but the supervisor that wrote it is gone
    write_running_job(run_dir)
    (run_dir / "events.jsonl").write_text(json.dumps(
        {"t": T0, "kind": "run_started", "supervisor_pid": dead_pid()}) + "\n")
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", os.getpid(), "alive"),
        actor("learner-c0-1", "learner", os.getpid(), "alive", cluster="0")]))
    mon = monitor.Monitor(run_dir, console=recording_console(width=150, height=50))
    # Execute
    text = screen(mon)
    # Assert
    assert "actors · 2 stale" in text and " alive " not in text.split("actors · ")[1]
    assert "learner c0" in text  # role and cluster from the labels


def test_actors_rows_with_top_level_role_still_read(run_dir):
    write_running_job(run_dir)
    (run_dir / "actors.json").write_text(json.dumps([
        {"name": "learner-c1-0", "role": "learner", "cluster": "1", "pid": os.getpid(),
         "state": "alive", "restarts": 0, "last_heartbeat": T0}]))
    text = screen(monitor.Monitor(run_dir, console=recording_console(width=150, height=50)))
    assert "learner c1" in text
