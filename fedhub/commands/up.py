"""`fedhub up CONFIG [...]` / `fedhub up --resume RUN_DIR`: run a whole EC-HFRL training job.

Everything is validated before anything starts: a bad config exits with code 2 and a message
naming the field, leaving no run dir and no process behind. Ctrl-C or SIGTERM (or 'q' in the
live monitor) stops gracefully: the round in flight finishes, a checkpoint is written, every
actor is stopped; a second Ctrl-C abandons the round. SIGHUP (the terminal closed) stops the same
way, and output that has nowhere to go (a closed pipe, `| tee` killed by the same Ctrl-C, a
closed terminal) is dropped instead of ending the job: the checkpoint and summary still happen.

Output: a header line, then (`--no-tui`) one line per round with its ETA, then the summary once.
Rounds are shown counting from 1 (the files count from 0).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from pathlib import Path

from fedhub.journal import rundir

HELP = "run a training job (EC-HFRL actors as OS processes) from a config"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fedhub import configs

    parser.add_argument("config", nargs="?", help="YAML config file or a built-in name ("
                        f"{', '.join(configs.names())}); omit with --resume")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set protocol.K=32 (repeatable)")
    parser.add_argument("--rounds", type=int, metavar="N",
                        help="override run.rounds: the run's total; with --resume the new total "
                        "(rounds done count towards it; annealed lr and ε follow the new total)")
    parser.add_argument("--more", type=int, metavar="N",
                        help="with --resume: train N rounds beyond those done (run.rounds = done + N)")
    parser.add_argument("--seed", type=int, help="override run.seed (not with --resume)")
    parser.add_argument("--mode", choices=("process", "local", "ray"), help="override runtime.mode")
    parser.add_argument("--ray-address", metavar="auto|HOST:PORT",
                        help="ray mode: join this Ray cluster (default: start a local one)")
    parser.add_argument("--no-tui", action="store_true",
                        help="print one progress line per round instead of the live monitor")
    parser.add_argument("--run-dir", help="run directory (default: <run.runs_root>/<run.name>)")
    parser.add_argument("--tensorboard", action="store_true",
                        help="write TensorBoard event files to RUN_DIR/tensorboard (logging.tensorboard)")
    parser.add_argument("--chaos", metavar="SPEC",
                        help="inject faults while the rounds run, e.g. kill=1/s,roles=all or "
                             "stop=0.2/s,roles=cluster_head, or Byzantine updates, e.g. "
                             "byzantine=scale:50,who=learner:c0:1 (fedhub.job.chaos; each fault "
                             "is an event)")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue a stopped run from its newest complete state (its "
                        "config.yaml is used; --set may change only run.rounds, "
                        "run.checkpoint_every, runtime.*, logging.* and placement.*)")


class Output:
    """Prints that never take the job down: once a stream is gone (EPIPE, EIO), it is pointed at
    /dev/null and later lines to it are dropped; the job carries on to its checkpoint."""

    def __init__(self) -> None:
        self.lost: set[str] = set()

    def __call__(self, msg: str, err: bool = False) -> None:
        name = "stderr" if err else "stdout"
        if name in self.lost:
            return
        stream = sys.stderr if err else sys.stdout
        try:
            print(msg, file=stream, flush=True)
        except (BrokenPipeError, OSError, ValueError):
            self.lost.add(name)
            # Python flushes the stream again at exit: let that find /dev/null, not a dead pipe.
            with contextlib.suppress(OSError, ValueError, AttributeError):
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, stream.fileno())
                os.close(devnull)


def _fail(msg: str, out: Output | None = None) -> int:
    (out or Output())(f"fedhub up: {msg}", err=True)
    return 2


def header_line(cfg, run_dir: Path, resume: bool) -> str:
    """The first line of a job: what runs where."""
    t, p = cfg.topology, cfg.protocol
    verb = "resuming" if resume else "starting"
    return (f"fedhub up: {verb} {cfg.run.name or 'run'} · {cfg.env.name} · {cfg.run.rounds} rounds "
            f"· {t.clusters} clusters × {t.uavs_per_cluster} UAVs · {p.shape_text()} "
            f"· {cfg.runtime.mode} mode · run dir {run_dir}")


class Eta:
    """Time left from the rounds of this session (the first round is excluded: start-up)."""

    def __init__(self) -> None:
        self.first: tuple[int, float] | None = None

    def __call__(self, rep, now: float | None = None) -> float | None:
        now = time.monotonic() if now is None else now
        if self.first is None:
            self.first = (rep.round, now)
            return None
        r0, t0 = self.first
        done = rep.round - r0
        if done <= 0 or now <= t0:
            return None
        return (rep.rounds_total - 1 - rep.round) * (now - t0) / done


def progress_line(rep, eta_s: float | None = None) -> str:
    """One concise line per round for the non-TUI output (rounds from 1)."""
    from fedhub.monitor.widgets import fmt_duration, fmt_joules, fmt_round

    g = rep.global_row
    ucrs = [r["ucr"] for r in rep.cluster_rows if r.get("ucr") is not None]
    losses = [r["td_loss"] for r in rep.cluster_rows if r.get("td_loss") is not None]
    used = sum(r["budget_used"] for r in rep.cluster_rows)
    width = len(str(rep.rounds_total))
    parts = [f"round {fmt_round(rep.round):>{width}}/{rep.rounds_total}"]
    sr = g.get("success_rate")
    parts.append(f"success {sr:6.1%}" if sr is not None else "success    -  ")
    parts.append(f"random {g['random_baseline']:.1%}" if g.get("random_baseline") is not None else "")
    parts.append(f"ucr {sum(ucrs) / len(ucrs):.3f}" if ucrs else "ucr   -  ")
    parts.append(f"loss {sum(losses) / len(losses):.4f}" if losses else "loss    -   ")
    parts.append(f"exp {used}")
    parts.append(f"ε {g['epsilon']:.2f}")
    parts.append(f"E {fmt_joules(g['energy_total']['total'])}")
    parts.append(f"{g['round_time_s']:.2f} s")
    if g.get("ker") is not None:
        parts.append(f"KER {g['ker']:+.3f}")
    parts.append(f"ETA {fmt_duration(eta_s)}")
    n_ev = sum(1 for e in rep.events if e.get("kind") not in ("ch_rotated",))
    if n_ev:
        parts.append(f"({n_ev} event{'s' if n_ev > 1 else ''})")
    return "  ".join(p for p in parts if p)


def prepare_job(args: argparse.Namespace):
    """The job the arguments ask for (`fedhub.job.prepare`), or the exit code of a refusal."""
    from fedhub import config
    from fedhub.job import prepare

    overrides = prepare.session_overrides(
        args.overrides, rounds=args.rounds, seed=args.seed, mode=args.mode,
        tensorboard=True if args.tensorboard else None, ray_address=args.ray_address)
    if args.resume:
        if args.config or args.run_dir:
            return _fail("--resume RUN_DIR takes no CONFIG or --run-dir (the run dir has its config)")
        where = rundir.RunDir(args.resume).config_path
    elif not args.config:
        return _fail("give a CONFIG file (or --resume RUN_DIR)")
    else:
        where = args.config  # a path or a built-in name: prepare resolves it
    try:
        overrides += _more_override(args)
    except ValueError as exc:
        return _fail(str(exc))
    try:
        return prepare.prepare(args.config, run_dir=args.resume or args.run_dir,
                               resume=bool(args.resume), overrides=overrides, chaos=args.chaos)
    except config.ConfigError as exc:
        return _fail(f"invalid config {where}: {exc}")
    except prepare.PREPARE_ERRORS as exc:
        return _fail(str(exc))


def run(args: argparse.Namespace) -> int:
    # One BLAS thread per process, set before numpy loads here and in the forkserver (an
    # actor cannot change OpenBLAS' pool after numpy was imported; torch threads are separate).
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    out = Output()
    job = prepare_job(args)
    if isinstance(job, int):
        return job
    if job.finished:
        done = _rounds_done(job.run_dir)
        what = (f"has {done} rounds done, more than --rounds {job.cfg.run.rounds} (a run is not "
                f"cut back)" if done > job.cfg.run.rounds else
                f"already finished all {job.cfg.run.rounds} rounds")
        out(f"fedhub up: {job.run_dir} {what}; nothing to do (give --more N to train N rounds "
            f"further)")
        return _verified(Path(job.run_dir), out)
    if job.resume and (args.rounds is not None or args.more is not None):
        _say_new_total(out, job)
    return run_job(job, args, out)


def _rounds_done(run_dir) -> int:
    last = rundir.last_row(Path(run_dir) / rundir.METRICS, "global")
    return int(last["round"]) + 1 if last else 0


def _more_override(args: argparse.Namespace) -> list[str]:
    """`--more N` as the override run.rounds = rounds done + N; ValueError says what is wrong."""
    if args.more is None:
        return []
    if not args.resume:
        raise ValueError("--more N continues a run: give it with --resume RUN_DIR")
    if args.rounds is not None:
        raise ValueError("give --more N (rounds beyond those done) or --rounds N (the new "
                         "total), not both")
    if args.more < 1:
        raise ValueError(f"--more: got {args.more}, must be ≥ 1")
    return [f"run.rounds={_rounds_done(args.resume) + args.more}"]


def _say_new_total(out: Output, job) -> None:
    """On resume, a changed run.rounds is said before the rounds run (never silently); the
    run dir's config.yaml still holds the old total until the job starts."""
    was = rundir.RunDir(job.run_dir).config().run.rounds
    if was != job.cfg.run.rounds:
        out(f"fedhub up: the run's total changes from {was} to {job.cfg.run.rounds} rounds "
            f"({_rounds_done(job.run_dir)} done)")


def _use_tui(args: argparse.Namespace):
    """The monitor module when the live monitor is wanted and possible, else None."""
    if args.no_tui or not sys.stdout.isatty():
        return None
    try:
        from fedhub import monitor
    except ImportError:
        return None
    return monitor if hasattr(monitor, "live_session") else None


def run_job(job, args: argparse.Namespace, out: Output) -> int:
    """Run a prepared job under this terminal: signals, the monitor or progress lines, the end."""
    from fedhub.job import driver, tracking

    cfg, run_dir = job.cfg, job.run_dir
    stop = driver.StopSignal()
    monitor = _use_tui(args)
    live = {}  # the monitor session, once it runs: Ctrl-C must show up on its screen too

    def on_signal(signum, frame):
        stop.request()
        what = "abandoning the round" if stop.count() > 1 else \
            "finishing the round, then checkpointing (Ctrl-C again to abandon it)"
        msg = f"{signal.Signals(signum).name}: {what}"
        if live.get("session") is not None:
            live["session"].mark_stopping(msg)
        elif monitor is None:
            out(f"fedhub up: {msg}", err=True)
        stop.said = stop.count()  # said here: the driver does not say it again

    trackers = tracking.from_config(cfg, run_dir)
    # SIGHUP: the terminal closed; stop as gracefully as for Ctrl-C (its output is dropped).
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    out(header_line(cfg, run_dir, job.resume))
    eta = Eta()
    common = dict(resume=job.resume, stop=stop, chaos=args.chaos, trackers=trackers)
    try:
        if monitor is not None:
            with monitor.live_session(run_dir) as session:
                live["session"] = session
                stop.events.append(session.stop_requested)
                summary = driver.train(cfg, run_dir, log=getattr(session, "log", None), **common)
        else:
            summary = driver.train(cfg, run_dir, on_round=lambda rep: out(progress_line(rep, eta(rep))),
                                   log=lambda msg: out(f"fedhub up: {msg}", err=True), **common)
    except rundir.RunDirLocked as exc:
        return _fail(str(exc))
    except Exception as exc:  # the job failed: the run dir says why, and it can be resumed
        out(f"fedhub up: run failed: {type(exc).__name__}: {exc}", err=True)
        src = rundir.newest_global(run_dir)
        kept = ("no round was committed yet; once the cause is fixed, this starts it afresh"
                if src is None else f"its state after round {rundir.global_round(src) + 1} is "
                f"kept; once the cause is fixed, continue with")
        out(f"fedhub up: {kept}: fedhub up --resume {run_dir}", err=True)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for tracker in trackers:
            tracker.close()
    from fedhub import envs

    out(end_lines(summary, run_dir, film=envs.is_builtin(cfg.env.name)))
    return _verified(Path(run_dir), out, stopped=bool(summary.get("stopped")))


def end_lines(summary: dict, run_dir: Path, film: bool = True) -> str:
    """The summary once, then where to look next: the figures and (`film`: a built-in world,
    which `fedhub render` draws) a film of the policy."""
    import shlex

    from fedhub.monitor.widgets import summary_text

    lines = [f"fedhub up: {summary_text(summary)} · {run_dir / rundir.SUMMARY}"]
    q = shlex.quote(str(run_dir))  # the hints are commands to paste: a name with a space too
    if summary.get("stopped") and not summary.get("error"):
        lines.append(f"fedhub up: stopped on request; go on with: fedhub up --resume {q}")
    if summary.get("last_checkpoint") is not None:
        nxt = f"fedhub up: next: fedhub plot {q}"
        if film:
            nxt += (f" · a film of the policy: fedhub render --policy {q} --out "
                    f"{shlex.quote(str(run_dir / 'figures' / 'episode.gif'))}")
        lines.append(nxt)
    return "\n".join(lines)


def _verified(run_dir: Path, out, stopped: bool = False) -> int:
    """A run that finished, or stopped on request, exits 0 only if `fedhub verify` finds its run
    dir sound (with or without the experience log: what can be checked, is)."""
    from fedhub.tools import verify

    rep = verify.verify(run_dir)
    if rep.ok:
        return 0
    what = "stopped" if stopped else "finished"
    out(f"fedhub up: the run {what} but `fedhub verify` finds it BROKEN ({len(rep.problems)} "
        f"problem(s)):", err=True)
    for p in rep.problems[:20]:
        out(f"fedhub up:   {p}", err=True)
    return 1
