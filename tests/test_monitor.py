"""The live monitor rendered to a recording console from a scripted run dir.

The run dir is written the way `fedhub up` and the runtime write it: rows are built from the
real row types of `fedhub.journal.rundir` (a field the system stops writing breaks these fixtures) and
written by its writer; the screen must show the values it was fed.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time

import pytest
from rich.console import Console
from support import SMOKE

from fedhub import cli, monitor
from fedhub.journal import rundir

T0 = 1_700_000_000.0


def _energy(fly, train, comm, agg):
    return rundir.energy({"fly": fly, "train": train, "comm": comm, "agg": agg})


def cluster_row(rnd, cluster, ucr, **kw):
    fields = dict(round=rnd, cluster=cluster, cluster_head=3 + cluster, K=4, b=16, budget=96,
                  budget_used=96, buffer_size=96 * (rnd + 1), ucr=ucr, td_loss=0.0421,
                  energy=_energy(812.5, 20.0, 6.0, 1.5), t=T0 + rnd, active_learners=[0, 1, 2, 3],
                  explorers=[4, 5])
    return rundir.ClusterRow(**{**fields, **kw}).to_row()


def global_row(rnd, success, total=10, energy=None, **kw):
    fields = dict(round=rnd, rounds_total=total, round_time_s=0.5, success_rate=success,
                  random_baseline=0.0312, ker=None, ktc=None, stage="discovery", epsilon=0.8,
                  t=T0 + rnd, energy_total=energy or _energy(1000.0 * (rnd + 1), 40.0, 12.0, 3.0))
    return rundir.GlobalRow(**{**fields, **kw}).to_row()


def append_jsonl(path, rows):
    with rundir.JsonlWriter(path) as w:
        for r in rows:
            w.write(r)


def actor(name, role, pid, state, restarts=0, hb=None, cluster=None):
    """An actors.json row as the runtime writes it: role and cluster as generic labels."""
    labels = {"role": role, **({"cluster": cluster} if cluster is not None else {})}
    return {"name": name, "labels": labels, "pid": pid, "state": state,
            "restarts": restarts, "last_heartbeat": hb if hb is not None else time.time()}


def dead_pid():
    """A pid that certainly existed and is gone (reaped) now."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def screen(mon, now=None):
    mon.console.print(mon.render(now=now))
    return mon.console.export_text()


def recording_console(width=140, height=48):
    return Console(record=True, width=width, height=height, file=io.StringIO(),
                   color_system="truecolor")


@pytest.fixture
def run_dir(tmp_path):
    d = tmp_path / "run-smoke"
    d.mkdir()
    return d


def write_running_job(d):
    me = os.getpid()
    append_jsonl(d / "events.jsonl", [
        {"t": T0, "kind": "run_started", "pid": me},
        {"t": T0 + 1, "kind": "actor_died", "name": "explorer-c1-0", "exitcode": -9},
        {"t": T0 + 2, "kind": "actor_restarted", "name": "explorer-c1-0", "restarts": 1},
        {"t": T0 + 2, "kind": "ch_rotated", "round": 2, "cluster": 0, "from_uav": 3, "to_uav": 5},
        {"t": T0 + 3, "kind": "rejected_input", "actor": "learner-c0-1", "reason": "oversized"},
    ])
    append_jsonl(d / "metrics.jsonl", [
        cluster_row(0, 0, 0.875), cluster_row(0, 1, 0.8125),
        global_row(0, 0.25),
        cluster_row(1, 0, 0.734, buffer_size=4242), cluster_row(1, 1, 0.6875),
        global_row(1, None),
        cluster_row(2, 0, 0.5, budget_used=90), cluster_row(2, 1, 0.625),
        global_row(2, 0.625),
    ])
    (d / "actors.json").write_text(json.dumps([
        actor("global", "global_server", me, "alive"),
        actor("explorer-c1-0", "explorer", me, "restarting", restarts=1, cluster="1"),
        actor("learner-c0-1", "learner", me, "alive", cluster="0"),
    ]))


def test_screen_shows_the_values_it_was_fed(run_dir):
    # Prepare
    write_running_job(run_dir)
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert: progress, success now/best/baseline, per-cluster UCR (now and mean), energy.
    assert "RUNNING" in text
    assert "round 3/10" in text
    assert "test success 62.5%" in text and "best 62.5%" in text
    assert "random baseline 3.1%" in text
    assert "0.500" in text  # cluster 0's UCR in round 2
    assert f"{(0.875 + 0.734 + 0.5) / 3:.3f}" in text  # cluster 0's mean UCR
    assert "90/96" in text  # budget used / B, shown (and coloured) when short
    assert "1.68 kJ" in text  # energy of round 2 summed over both clusters: 2 * 840 J
    assert "3.00 kJ" in text and "40.0 J" in text  # cumulative fly and train
    assert "stage discovery" in text and "ε 0.800" in text
    # actors and their states
    for name in ("global", "explorer-c1-0", "learner-c0-1"):
        assert name in text
    assert "restarting" in text and "alive" in text
    # events; CH rotations summarised (rounds shown from 1), not an event line each
    for kind in ("actor_died", "actor_restarted", "rejected_input"):
        assert kind in text
    assert "1 died · 1 restarted · 1 rejected" in text
    assert "CH rotations: 1 in round 3 · 1 in all · latest c0 UAV 3→5" in text
    assert "clusters · round 3" in text  # the cluster rows of file round 2


def test_screen_follows_rows_appended_between_frames(run_dir):
    # Prepare
    write_running_job(run_dir)
    mon = monitor.Monitor(run_dir, console=recording_console())
    first = screen(mon)
    append_jsonl(run_dir / "metrics.jsonl", [
        cluster_row(3, 0, 0.9375), cluster_row(3, 1, 0.9),
        global_row(3, 0.8125, energy=_energy(7777.0, 41.0, 12.0, 3.0)),
    ])
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + 4, "kind": "actor_gave_up",
                                              "name": "learner-c0-1"}])
    # Execute
    second = screen(mon)
    # Assert
    assert "round 3/10" in first and "round 4/10" in second
    assert "test success 81.2%" in second and "0.938" in second
    assert "7.78 kJ" in second and "actor_gave_up" in second
    assert "7.78 kJ" not in first


def test_waiting_before_the_first_round(run_dir):
    # Prepare: the job has started its actors but no round finished yet
    append_jsonl(run_dir / "events.jsonl", [{"t": T0, "kind": "run_started", "pid": os.getpid()}])
    (run_dir / "actors.json").write_text(json.dumps([actor("global", "global_server",
                                                           os.getpid(), "starting")]))
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert
    assert "WAITING" in text and "waiting for the first round" in text
    assert "no evaluation yet" in text and "starting" in text


def test_run_dir_that_does_not_exist_yet_is_waiting(tmp_path):
    mon = monitor.Monitor(tmp_path / "not-yet", console=recording_console())
    text = screen(mon)
    assert "WAITING" in text and "does not exist yet" in text


def test_ended_job_shows_its_summary(run_dir):
    # Prepare
    write_running_job(run_dir)
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + 9, "kind": "run_finished"}])
    (run_dir / "summary.json").write_text(json.dumps({
        "rounds": 3, "final_success_rate": 0.625, "best_success_rate": 0.75,
        "random_baseline": 0.0312, "wall_time_s": 9.0}))
    # actors stopped and their pids gone: still "ended", not "unreachable"
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", dead_pid(), "stopped", hb=T0)]))
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert
    assert "JOB ENDED" in text and "UNREACHABLE" not in text
    assert "3 rounds" in text and "best 75.0%" in text and "wall time 0:00:09" in text


def test_dead_pids_are_reported_unreachable(run_dir):
    # Prepare: the job is mid-run (no summary), but every actor's process is gone
    write_running_job(run_dir)
    gone = dead_pid()
    (run_dir / "events.jsonl").unlink()  # no supervisor pid known: judge by the actors
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", gone, "alive"),
        actor("learner-c0-1", "learner", gone, "alive")]))
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert
    assert "ACTORS UNREACHABLE" in text and "all 2 actor pids are gone" in text
    assert "pid gone" in text


def test_gone_supervisor_is_reported_unreachable(run_dir):
    write_running_job(run_dir)
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + 5, "kind": "run_started",
                                              "pid": dead_pid()}])
    text = screen(monitor.Monitor(run_dir, console=recording_console()))
    assert "ACTORS UNREACHABLE" in text and "supervisor pid" in text


def test_stale_heartbeats_and_quiet_files_are_reported_unreachable(run_dir):
    # Prepare: pids alive (ours) but no heartbeat and no file change for a minute
    write_running_job(run_dir)
    (run_dir / "events.jsonl").unlink()
    old = time.time() - 60
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", os.getpid(), "alive", hb=old)]))
    for f in run_dir.iterdir():
        os.utime(f, (old, old))
    fresh = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    stale_text = screen(fresh)
    # Assert
    assert "ACTORS UNREACHABLE" in stale_text and "no heartbeat for 60s" in stale_text
    # ...whereas with the same heartbeats, a file written just now means the job is alive
    append_jsonl(run_dir / "metrics.jsonl", [global_row(3, None)])
    assert "RUNNING" in screen(fresh)


def test_layout_reflows_with_the_terminal_width(run_dir):
    # Prepare
    write_running_job(run_dir)
    wide = monitor.Monitor(run_dir, console=recording_console(width=150, height=48))
    narrow = monitor.Monitor(run_dir, console=recording_console(width=80, height=90))
    # Execute
    wide_text, narrow_text = screen(wide), screen(narrow)
    # Assert: side by side when wide, stacked when narrow; nothing lost in either
    def same_line(text, a, b):
        return any(a in line and b in line for line in text.splitlines())
    assert same_line(wide_text, "test success (", "energy (J")
    assert not same_line(narrow_text, "test success (", "energy (J")
    for text in (wide_text, narrow_text):
        assert "test success 62.5%" in text and "rejected_input" in text and "restarting" in text
    assert max(len(line) for line in narrow_text.splitlines()) <= 80


def test_event_log_scrolls_to_the_newest(run_dir):
    # Prepare: more events than fit the panel
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + i, "kind": "checkpoint", "seq": i}
                                            for i in range(300)])
    mon = monitor.Monitor(run_dir, console=recording_console(width=140, height=40))
    # Execute
    text = screen(mon)
    # Assert
    assert "seq=299" in text and "seq=0 " not in text


class TestTailer:
    def test_missing_file_then_partial_line_then_completed(self, tmp_path):
        path = tmp_path / "m.jsonl"
        tail = monitor.JsonlTailer(path)
        assert tail.read_new() == []  # not created yet
        path.write_bytes(b'{"a": 1}\n{"b": ')
        assert tail.read_new() == [{"a": 1}]  # the half-written line is held back
        with open(path, "ab") as f:
            f.write(b'2}\n')
        assert tail.read_new() == [{"b": 2}]
        assert tail.read_new() == []

    def test_reads_only_new_bytes(self, tmp_path):
        path = tmp_path / "m.jsonl"
        path.write_text('{"a": 1}\n')
        tail = monitor.JsonlTailer(path)
        tail.read_new()
        offset = tail.offset
        with open(path, "a") as f:
            f.write('{"a": 2}\n')
        assert tail.read_new() == [{"a": 2}]
        assert tail.offset == offset + len('{"a": 2}\n')

    def test_bad_lines_are_counted_and_skipped(self, tmp_path):
        path = tmp_path / "m.jsonl"
        path.write_text('{"a": 1}\nnot json\n[1, 2]\n\n{"a": 3}\n')
        tail = monitor.JsonlTailer(path)
        assert tail.read_new() == [{"a": 1}, {"a": 3}]
        assert tail.bad_lines == 2

    def test_truncated_file_is_read_again(self, tmp_path):
        path = tmp_path / "m.jsonl"
        path.write_text('{"a": 1}\n{"a": 2}\n')
        tail = monitor.JsonlTailer(path)
        tail.read_new()
        path.write_text('{"z": 9}\n')
        assert tail.read_new() == [{"z": 9}]

    def test_half_written_actors_json_keeps_the_previous_table(self, run_dir):
        write_running_job(run_dir)
        mon = monitor.Monitor(run_dir, console=recording_console())
        mon.poll()
        (run_dir / "actors.json").write_text('[{"name": "glo')
        mon.poll()
        assert [a["name"] for a in mon.state.actors][0] == "global"


def test_monitor_once_prints_one_frame(run_dir, capsys):
    # Prepare
    write_running_job(run_dir)
    (run_dir / "summary.json").write_text(json.dumps({"rounds": 3}))
    # Execute
    rc = cli.main(["monitor", str(run_dir), "--once", "--width", "120"])
    out = capsys.readouterr().out
    # Assert
    assert rc == 0
    assert monitor.TITLE in out and "JOB ENDED" in out and "test success 62.5%" in out


def test_monitor_once_on_a_missing_run_dir_is_bad_input(tmp_path, capsys):
    rc = cli.main(["monitor", str(tmp_path / "nope"), "--once"])
    assert rc == 2 and "no such run dir" in capsys.readouterr().err


def test_sparkline_scales_to_blocks():
    assert monitor.sparkline([0.0, 0.5, 1.0]) == "▁▅█"


def test_resumed_job_rewrites_metrics_and_runs_again(run_dir):
    # Prepare: a finished job...
    write_running_job(run_dir)
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + 9, "kind": "run_finished"}])
    (run_dir / "summary.json").write_text(json.dumps({"rounds": 3}))
    mon = monitor.Monitor(run_dir, console=recording_console())
    assert "JOB ENDED" in screen(mon)
    # ...resumed from its round-1 checkpoint: summary removed, rows after round 1 cut, restarted
    (run_dir / "summary.json").unlink()
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    tmp = run_dir / "metrics.tmp"
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows if r["round"] <= 1))
    os.replace(tmp, run_dir / "metrics.jsonl")
    append_jsonl(run_dir / "events.jsonl", [{"t": T0 + 10, "kind": "run_started",
                                              "supervisor_pid": os.getpid()}])
    append_jsonl(run_dir / "metrics.jsonl", [cluster_row(2, 0, 0.25), cluster_row(2, 1, 0.25),
                                             global_row(2, 0.5)])
    # Execute
    text = screen(mon)
    # Assert: running again; round 2 counted once, its new UCR in the mean (not the old 0.5)
    assert "RUNNING" in text and "JOB ENDED" not in text and "round 3/10" in text
    assert mon.state.clusters[0].ucr_mean == pytest.approx((0.875 + 0.734 + 0.25) / 3)
    assert "test success 50.0%" in text


def test_local_mode_actors_without_heartbeats_are_not_unreachable(run_dir):
    # Prepare: local mode, every actor lives in the (alive) supervisor; heartbeats never move
    write_running_job(run_dir)
    old = time.time() - 600
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", os.getpid(), "alive", hb=old)]))
    for f in run_dir.iterdir():
        os.utime(f, (old, old))
    # Execute
    text = screen(monitor.Monitor(run_dir, console=recording_console()))
    # Assert
    assert "RUNNING" in text and "UNREACHABLE" not in text


def test_routine_events_do_not_hide_a_death(run_dir):
    # Prepare: a death, then many rounds of CH rotations (one event per cluster per round)
    append_jsonl(run_dir / "events.jsonl", [
        {"t": T0, "kind": "actor_died", "name": "explorer-c1-0", "exitcode": -9}] + [
        {"t": T0 + r, "kind": "ch_rotated", "round": r, "cluster": c, "from_uav": c, "to_uav": r % 8}
        for r in range(1, 60) for c in range(4)])
    mon = monitor.Monitor(run_dir, console=recording_console(width=200, height=40))
    # Execute
    text = screen(mon)
    # Assert: the death stays in view; the rotations are one summary line (rounds from 1)
    assert "actor_died" in text and "name=explorer-c1-0" in text
    assert "CH rotations: 4 in round 60 · 236 in all · latest c3 UAV 3→3" in text
    assert sum("ch_rotated" in line for line in text.splitlines()) == 0


def test_notes_from_the_supervisor_appear_in_the_event_log(run_dir):
    mon = monitor.Monitor(run_dir, console=recording_console())
    mon.note("stopping: checkpoint written")
    text = screen(mon)
    assert "note" in text and "stopping: checkpoint written" in text


def test_rejected_updates_are_counted_in_the_events_title(run_dir):
    # Prepare: a running job whose aggregation check refused two updates
    write_running_job(run_dir)
    append_jsonl(run_dir / "events.jsonl", [
        {"t": T0 + 4, "kind": "update_rejected", "round": 2, "level": "learner", "cluster": 0,
         "uav": 3, "reason": "norm", "norm": 47.5, "threshold": 9.6},
        {"t": T0 + 5, "kind": "update_rejected", "round": 2, "level": "cluster", "cluster": 1,
         "reason": "non_finite", "norm": None, "threshold": None}])
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert: the counter, and the events themselves in the log
    assert "2 updates rejected" in text
    assert "update_rejected" in text


def test_no_rejected_updates_no_counter(run_dir):
    write_running_job(run_dir)
    text = screen(monitor.Monitor(run_dir, console=recording_console()))
    assert "updates rejected" not in text


def test_clusters_sort_numerically(run_dir):
    # Prepare: 12 clusters, written out of order
    append_jsonl(run_dir / "events.jsonl", [{"t": T0, "kind": "run_started", "pid": os.getpid()}])
    append_jsonl(run_dir / "metrics.jsonl",
                 [cluster_row(0, c, 0.5) for c in (10, 2, 0, 11, 1, 9, 3, 4, 5, 6, 7, 8)]
                 + [global_row(0, 0.1)])
    mon = monitor.Monitor(run_dir, console=recording_console(height=80))
    # Execute
    text = screen(mon)
    # Assert: the cluster table's first column reads 0, 1, 2, ..., 11
    rows = [line.split()[1] for line in text.splitlines()
            if line.startswith("│ ") and len(line.split()) > 2 and line.split()[1].isdigit()
            and "96/96" in line]
    assert rows == [str(c) for c in range(12)]


def test_the_run_is_described_with_its_references_and_time_left(run_dir):
    # Prepare: what run_started says about the run; rows with the reference controllers
    me = os.getpid()
    append_jsonl(run_dir / "events.jsonl", [{
        "t": T0, "kind": "run_started", "supervisor_pid": me, "run": "q", "mode": "process",
        "rounds": 10, "world": "pd_chem", "clusters": 2, "uavs_per_cluster": 8, "K": 8, "b": 64,
        "budget": 256}])
    refs = {"random": 0.0, "heuristic": 0.766, "plume_aware": 0.947}
    append_jsonl(run_dir / "metrics.jsonl", [
        cluster_row(0, 0, 0.5), global_row(0, 0.25, references=refs),
        cluster_row(1, 0, 0.5), global_row(1, 0.5, references=refs)])
    (run_dir / "actors.json").write_text(json.dumps([actor("global", "global_server", me, "alive")]))
    mon = monitor.Monitor(run_dir, console=recording_console())
    # Execute
    text = screen(mon)
    # Assert
    assert "pd_chem · 2 clusters × 8 UAVs · K=8 b=64 B=256 · 10 rounds · process mode" in text
    assert "heuristic 76.6%" in text and "plume_aware 94.7%" in text
    assert monitor.summary_text({"rounds": 2, "references": refs}).endswith(
        "references heuristic 76.6%, plume_aware 94.7%")


def test_stopping_shows_while_the_actors_are_being_stopped(run_dir):
    # Prepare: a stop was asked; the job is stopping its actors (none is alive any more)
    me = os.getpid()
    append_jsonl(run_dir / "events.jsonl", [{"t": T0, "kind": "run_started", "supervisor_pid": me}])
    append_jsonl(run_dir / "metrics.jsonl", [cluster_row(0, 0, 0.5), global_row(0, 0.25)])
    (run_dir / "actors.json").write_text(json.dumps([
        actor("global", "global_server", me, "stopped"), actor("c0", "cluster_head", me, "stopped")]))
    mon = monitor.Monitor(run_dir, console=recording_console())
    mon.poll()
    assert mon.health().status == "unreachable"  # without the stop request: the control
    # Execute
    mon.state.stop_requested = True
    # Assert
    assert mon.health().status == "stopping" and "STOPPING" in screen(mon)


def test_the_newest_round_label_sits_under_the_newest_bar():
    # Prepare: three bars of 4 columns: room for one label, not two
    chart = monitor.SuccessChart([(9, 0.5), (19, 0.6), (29, 0.7)], 0.0, height=4)
    console = Console(record=True, width=40, file=io.StringIO())
    # Execute
    console.print(chart)
    lines = console.export_text().splitlines()
    # Assert: "round 30" ends in the column of the last bar, not under the first
    bottom = lines[-2]  # every bar reaches the bottom row
    axis = lines[-1]
    assert "round 30" in axis and "round 10" not in axis
    assert axis.rstrip().endswith("round 30")
    assert len(axis.rstrip()) == len(bottom.rstrip().rstrip("┈")) == 6 + 12


def test_header_shows_the_rounds_shape_as_fedhub_up_words_it(tmp_path):
    from fedhub import config
    from fedhub.monitor.state import RunState

    # Prepare: the run_started event of a run with a minibatch per local step, and an older one
    p = config.load(SMOKE, ["protocol.minibatches=step", "protocol.local_steps=3"]).protocol
    new, old = RunState(), RunState()
    new.apply_event({"kind": "run_started", "t": 1.0, "world": "pd_chem", "K": p.K, "b": p.b,
                     "budget": p.budget, "shape": p.shape_text()})
    old.apply_event({"kind": "run_started", "t": 1.0, "world": "pd_chem", "K": 4, "b": 16,
                     "budget": 96})
    # Execute / Assert
    assert p.shape_text() == f"K={p.K} b={p.b} per step ×3 B={p.budget}"
    assert p.shape_text() in new.describe()
    assert "K=4 b=16 B=96" in old.describe()


def test_ctrl_c_stops_the_monitor_even_while_it_holds_its_stop_events_lock():
    # Prepare: the monitor's Ctrl-C handler installed; this thread holds the stop event's own
    # lock, as it does for an instant on entering and leaving every `Event.wait` of the loop.
    import signal
    import threading

    from fedhub.monitor import live

    event = threading.Event()
    stop = live.StopOrCtrlC(event)
    with live.sigint_stops(stop):
        with event._cond:  # CPython's Event keeps a Condition over a plain (non-reentrant) Lock
            # Execute: SIGINT lands now. A handler that set the event would wait for that lock
            # forever (this test would hang until its timeout); the handler only sets a flag.
            signal.raise_signal(signal.SIGINT)
        # Assert: the loop's next wait says stop at once, the event was never touched.
        t0 = time.monotonic()
        assert stop.hit and stop.wait(5.0) and time.monotonic() - t0 < 1.0
        assert not event.is_set()
    # Without Ctrl-C the wait lasts its timeout and says go on; the event still stops it.
    other = live.StopOrCtrlC(threading.Event())
    t0 = time.monotonic()
    assert not other.wait(0.3) and time.monotonic() - t0 >= 0.3
    other.event.set()
    assert other.wait(5.0)
