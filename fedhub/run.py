"""The driver of a training job: run dir, actor system, rounds, checkpoints, resume, summary.

The process that calls `train` is the supervisor (it owns `rt.init`). Per round it asks the
GlobalServer for one EC-HFRL round and writes what comes back to the run dir through
`fedhub.rundir`, which owns the format (file names, row types, writer, atomic writes; also
docs/internals.md "Run directory"). The summary is derived from the rows written
(`rundir.summarise`), at the end, on a graceful stop and on a failure alike.

A stop request (Ctrl-C, SIGTERM, the monitor's 'q') lets the current round finish, writes a
checkpoint and stops every actor; a second request abandons the round.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from fedhub import config as config_mod
from fedhub import rundir

CHECKPOINTS_KEPT = 2

#: Modules the forkserver imports once; every actor (and every restart) starts with them loaded
#: (the role modules themselves are added from the classes, see `preload_modules`).
#: scipy (via fedhub.metrics) and torch each cost ~1-2 s to import in a fresh process.
PRELOAD = ("numpy", "torch", "scipy.stats", "fedhub.envs", "fedhub.energy", "fedhub.metrics",
           "fedhub.scheduler", "fedhub.rl.dqn", "fedhub.rl.replay", "fedhub.rl.fedavg",
           "fedhub.rl.policy")


def preload_modules() -> tuple[str, ...]:
    """What the forkserver preloads: PRELOAD plus the modules of the four role classes."""
    from fedhub.actors import topology

    return PRELOAD + topology.role_modules()


class RunError(RuntimeError):
    """A run cannot start or continue (bad run dir, missing checkpoint)."""


# ---------------------------------------------------------------------------------------------
# Run directory
# ---------------------------------------------------------------------------------------------


def new_run_dir(cfg: config_mod.Config, run_dir: str | os.PathLike | None = None) -> Path:
    """Create the run dir: `run_dir` if given (must be empty or absent), else
    `<runs_root>/<name>` with `-2`, `-3`, ... appended when taken."""
    if run_dir is not None:
        d = Path(run_dir)
        if d.exists() and any(d.iterdir()):
            raise RunError(f"run dir {str(d)!r} exists and is not empty (use --resume to continue it)")
        d.mkdir(parents=True, exist_ok=True)
        return d
    root = Path(cfg.run.runs_root)
    root.mkdir(parents=True, exist_ok=True)
    base = cfg.run.name or "run"
    for i in range(1, 10_000):
        d = root / (base if i == 1 else f"{base}-{i}")
        try:
            d.mkdir()
            return d
        except FileExistsError:
            continue
    raise RunError(f"no free run dir name under {str(root)!r} for {base!r}")


latest_checkpoint = rundir.latest_checkpoint


# ---------------------------------------------------------------------------------------------
# The job
# ---------------------------------------------------------------------------------------------


class StopSignal:
    """Stop requests from signal handlers and UI events (e.g. the monitor's 'q').

    `request()` is safe to call from a signal handler. One request stops after the round in
    flight; two abandon it.
    """

    def __init__(self, *events: threading.Event):
        self._n = 0
        self.events = list(events)

    def request(self) -> None:
        self._n += 1

    def count(self) -> int:
        return self._n + sum(1 for e in self.events if e.is_set())

    def is_set(self) -> bool:
        return self.count() > 0


@dataclasses.dataclass
class RoundReport:
    """What `on_round` receives after each completed round."""

    round: int
    rounds_total: int
    global_row: dict
    cluster_rows: list[dict]
    events: list[dict]


def _init_system(run_dir: Path, cfg: config_mod.Config):
    """`rt.init` with the config's runtime options. The forkserver preloads torch, so actor
    start-up and restarts cost milliseconds instead of a second of importing torch."""
    from fedhub import runtime as rt

    r = cfg.runtime
    return rt.init(str(run_dir), mode=r.mode, heartbeat_interval=r.heartbeat_interval_s,
                   heartbeat_liveness=r.liveness, start_method=r.start_method,
                   preload=preload_modules(),
                   threads_per_actor=r.torch_threads)


def train(cfg: config_mod.Config, run_dir: str | os.PathLike, *, resume: bool = False,
          stop: StopSignal | threading.Event | None = None, on_round: Callable[[RoundReport], None] | None = None,
          on_dispatch: Callable[[int, object, object], None] | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Run (or resume) the job in `run_dir` (which must exist); returns the summary.

    `stop`: a `StopSignal` (or an Event): once set, the round in flight finishes, a checkpoint is
    written and the actors stop; a second request abandons the round.
    `on_round(report)`: called after every completed round (progress lines, tests).
    `on_dispatch(round, system, topology)`: called right after a round was sent (fault injection).
    """
    from fedhub import runtime as rt
    from fedhub.actors import topology
    from fedhub.actors.messages import RoundResult

    run_dir = Path(run_dir)
    if stop is None:
        stop = StopSignal()
    elif isinstance(stop, threading.Event):
        stop = StopSignal(stop)
    log = log or (lambda msg: None)
    t_start = time.time()
    cfgd = config_mod.to_dict(cfg)
    rounds = cfg.run.rounds
    # On resume too: overrides of this session (e.g. more rounds) become the run's config.
    rundir.atomic_write_text(run_dir / rundir.CONFIG, config_mod.dump(cfg))
    rundir.checkpoints_dir(run_dir).mkdir(exist_ok=True)
    start, prior_wall = 0, 0.0
    ckpt = latest_checkpoint(run_dir) if resume else None
    if resume:
        if ckpt is None:
            log("no checkpoint found: starting from the first round")
        (run_dir / rundir.SUMMARY).unlink(missing_ok=True)
    with _init_system(run_dir, cfg) as system:
        system.emit("run_started", supervisor_pid=os.getpid(), run=cfg.run.name, mode=cfg.runtime.mode,
                    rounds=rounds, resumed_from=None if ckpt is None else ckpt.name)
        topo = topology.build(system, cfgd, str(run_dir), timeout=cfg.runtime.call_timeout_s)
        gs, heads = topo.global_server, topo.cluster_heads
        timeout = cfg.runtime.call_timeout_s
        if ckpt is not None:
            done = rt.get(gs.restore.remote(str(ckpt)), timeout=timeout)
            rt.get([h.restore.remote(str(ckpt / f"cluster-{c}.npz")) for c, h in enumerate(heads)],
                   timeout=timeout)
            prior_wall = float(rundir.read_driver_state(ckpt).get("wall_time_s", 0.0))
            start = done + 1
        for name in (rundir.METRICS, rundir.DIAGNOSTICS):
            rundir.truncate_rows(run_dir / name, start)
        metrics = rundir.JsonlWriter(run_dir / rundir.METRICS)
        diagnostics = rundir.JsonlWriter(run_dir / rundir.DIAGNOSTICS)
        completed = start - 1
        stopped = False
        last_ckpt = completed if ckpt is not None else None

        def checkpoint(t: int) -> None:
            nonlocal last_ckpt
            d = rundir.checkpoint_dir(run_dir, t)
            d.mkdir(parents=True, exist_ok=True)
            rt.get(gs.save.remote(str(d)), timeout=timeout)
            rt.get([h.save.remote(str(d / f"cluster-{c}.npz")) for c, h in enumerate(heads)],
                   timeout=timeout)
            rundir.write_driver_state(d, t, prior_wall + time.time() - t_start)
            rundir.mark_latest(run_dir, d, t, keep=CHECKPOINTS_KEPT)
            last_ckpt = t
            system.emit("checkpoint", round=t, path=str(d.relative_to(run_dir)))

        abandoned = False
        try:
            for t in range(start, rounds):
                if stop.is_set():
                    stopped = True
                    break
                fut = gs.run_round.remote(t)
                if on_dispatch is not None:
                    on_dispatch(t, system, topo)
                wire = _wait_round(rt, fut, stop, timeout * (2 + cfg.runtime.retry_attempts), log)
                if wire is None:  # abandoned by a second stop request
                    stopped = abandoned = True
                    break
                res = RoundResult.from_wire(wire)
                for row in res.clusters:
                    metrics.write(row)
                metrics.write(res.global_row)
                for row in res.diagnostics:
                    diagnostics.write(row)
                for ev in res.events:
                    ev = dict(ev)
                    system.emit(ev.pop("kind"), **rundir.finite(ev))
                completed = t
                if on_round is not None:
                    on_round(RoundReport(t, rounds, res.global_row, res.clusters, res.events))
                if (t + 1) % cfg.run.checkpoint_every == 0 or t == rounds - 1:
                    checkpoint(t)
            if stop.is_set() and completed < rounds - 1:
                stopped = True
            if not abandoned and stopped and completed >= 0 and last_ckpt != completed:
                checkpoint(completed)
            # An abandoned round leaves the server busy: the last checkpoint is kept (resume
            # truncates the rows after it). Either way the summary comes from the rows written.
        except BaseException as exc:
            # The job cannot go on (e.g. a cluster head died): say so in the run dir, keep the
            # last checkpoint for --resume, and let the system stop every actor.
            if not isinstance(exc, KeyboardInterrupt):
                metrics.close()
                err = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                failed = rundir.summary_from_metrics(run_dir, rounds)
                failed.rounds = completed + 1
                _finish(failed, cfg, True, prior_wall + time.time() - t_start, last_ckpt, err)
                rundir.atomic_write_json(run_dir / rundir.SUMMARY, failed, indent=2)
                system.emit("run_failed", rounds=completed + 1, error=err)
            raise
        finally:
            metrics.close()
            diagnostics.close()
        summ = rundir.summary_from_metrics(run_dir, rounds)
        _finish(summ, cfg, stopped, prior_wall + time.time() - t_start, last_ckpt)
        rundir.atomic_write_json(run_dir / rundir.SUMMARY, summ, indent=2)
        summary = summ.to_dict()
        system.emit("run_stopped" if stopped else "run_finished", rounds=summary["rounds"],
                    final_success_rate=summary["final_success_rate"])
    return summary


def _finish(summ: rundir.Summary, cfg: config_mod.Config, stopped: bool, wall_time_s: float,
            last_ckpt: int | None, error: str | None = None) -> None:
    """The run's facts that the rows do not hold."""
    summ.run, summ.mode, summ.seed = cfg.run.name, cfg.runtime.mode, cfg.run.seed
    summ.stopped, summ.wall_time_s = bool(stopped or error), wall_time_s
    summ.last_checkpoint, summ.error = last_ckpt, error


def _wait_round(rt, fut, stop: StopSignal, timeout: float, log) -> dict | None:
    """Wait for a round, watching `stop`: one request lets the round finish, a second abandons
    it (returns None)."""
    deadline = time.monotonic() + timeout
    told = stop.count()
    if told >= 2:
        log("second stop request: abandoning the round")
        return None
    while True:
        ready, _ = rt.wait([fut], timeout=0.2, num_returns=1)
        if ready:
            return rt.get(fut, timeout=1.0)
        n = stop.count()
        if n >= 2:
            log("second stop request: abandoning the round")
            return None
        if n == 1 and told == 0:
            told = 1
            log("stop requested: finishing this round, then checkpointing (again to abandon it)")
        if time.monotonic() > deadline:
            raise rt.GetTimeout(f"round did not finish within {timeout:.0f}s")
