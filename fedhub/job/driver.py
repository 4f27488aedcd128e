"""The driver of a training job: run dir, actor system, rounds, checkpoints, resume, summary.

The process that calls `train` is the supervisor (it owns `rt.init`). Per round it asks the
GlobalServer for one EC-HFRL round and writes what comes back to the run dir through
`fedhub.journal.rundir`, which owns the format (file names, row types, writer, atomic writes; also
docs/internals.md "Run directory"). The summary is derived from the rows written
(`rundir.summarise`), at the end, on a graceful stop and on a failure alike.

A stop request (Ctrl-C, SIGTERM, the monitor's 'q') lets the current round finish, writes a
checkpoint and stops every actor; a second request abandons the round.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from fedhub import config as config_mod
from fedhub.job.signals import RoundReport, StopSignal
from fedhub.journal import generations, rundir

CHECKPOINTS_KEPT = 2

#: Modules the forkserver imports once; every actor (and every restart) starts with them loaded
#: (the role modules themselves are added from the classes, see `preload_modules`).
#: torch costs ~1-2 s to import in a fresh process (scipy too, but no actor needs it).
PRELOAD = ("numpy", "torch", "fedhub.envs", "fedhub.protocol.energy", "fedhub.protocol.metrics",
           "fedhub.protocol.scheduler", "fedhub.rl.dqn", "fedhub.rl.replay", "fedhub.rl.fedavg",
           "fedhub.rl.policy")


def preload_modules() -> tuple[str, ...]:
    """What the forkserver preloads: PRELOAD plus the modules of the four role classes."""
    from fedhub.actors import topology

    return PRELOAD + topology.role_modules()


class RunError(RuntimeError):
    """A run cannot start or continue (bad run dir, missing checkpoint)."""


# ---------------------------------------------------------------------------------------------
# The job
# ---------------------------------------------------------------------------------------------


def init_system(run_dir: Path, cfg: config_mod.Config):
    """`rt.init` with the config's runtime options (the forkserver preloads torch: restarts cost
    milliseconds), this process's allocator set as its actors' are (local mode: they run here)."""
    from fedhub import runtime as rt
    from fedhub.runtime import allocator

    r = cfg.runtime
    allocator.tune(r.allocator)
    options = {}
    if r.mode == "process":
        options = dict(transport=r.transport, host=r.host, curve_keys=r.curve_keys)
    elif r.mode == "ray":
        options = dict(ray_address=r.ray_address)
    return rt.init(str(run_dir), mode=r.mode, heartbeat_interval=r.heartbeat_interval_s,
                   heartbeat_liveness=r.liveness, start_method=r.start_method,
                   preload=preload_modules(), threads_per_actor=r.torch_threads,
                   allocator=r.allocator, **options)


def resume_point(cfg: config_mod.Config, run_dir: str | os.PathLike) -> dict:
    """Where a run continues: the newest complete global state (per-round commit or checkpoint)
    and the rows already written. Raises `RunError` naming the damaged files when the run dir
    has progress that cannot be continued, or the fields `cfg` changes that a resume may not
    (`config.resume_changes`); `finished` says the run has nothing left to do."""
    try:
        saved = config_mod.load(rundir.RunDir(run_dir).config_path, check_env=False)
    except config_mod.ConfigError as exc:
        raise RunError(f"cannot resume {str(run_dir)!r}: its {rundir.CONFIG} is not a valid "
                       f"config: {exc}") from None
    refused = config_mod.resume_refusal(saved, cfg)
    if refused:
        raise RunError(f"cannot resume {str(run_dir)!r} {refused}")
    try:
        return rundir.resume_check(run_dir, cfg.run.rounds,
                                   rundir.identity(config_mod.study_digest(cfg), run_dir))
    except rundir.RunDirError as exc:
        raise RunError(str(exc)) from None


def train(cfg: config_mod.Config, run_dir: str | os.PathLike, *, resume: bool = False,
          stop: StopSignal | threading.Event | None = None, on_round: Callable[[RoundReport], None] | None = None,
          on_dispatch: Callable[[int, object, object], None] | None = None,
          log: Callable[[str], None] | None = None, trackers: Sequence = (),
          chaos: str | None = None) -> dict:
    """Run (or resume) the job in `run_dir` (which must exist); returns the summary.

    `stop`: a `StopSignal` (or an Event): once set, the round in flight finishes, a checkpoint is
    written and the actors stop; a second request abandons the round.
    `on_round(report)`: called after every completed round (progress lines, tests).
    `on_dispatch(round, system, topology)`: called right after a round was sent (fault injection).
    `trackers`: `fedhub.job.tracking` backends (`tracking.from_config`); each gets `log_round(report)`
    after every round, before `on_round`; the caller closes them.
    `chaos`: a `fedhub.job.chaos` spec (e.g. "kill=1/s,roles=all") injected while the rounds run,
    or Byzantine updates ("byzantine=scale:50,who=learner:c0:1") for the whole session.

    One job per run dir: `rundir.RunDirLocked` if another process holds it. A run whose actors
    die is continued in place (the actors rebuild their state from the run dir); `resume`
    continues a stopped run from its newest complete state, and on a finished run returns its
    summary without starting any actor (`summary["already_finished"]`).
    """
    run_dir = Path(run_dir)
    # While the job runs, what this process creates is the run's alone (0600 / 0700), and a
    # little disk is held back so that a job stopped by a full disk can still say why.
    with rundir.private_umask(), rundir.RunDirLock(run_dir):
        from fedhub.job import chaos as chaos_mod

        rundir.reserve_space(run_dir)
        try:
            # Byzantine faults are in force for this session only (or until `fedhub chaos ... off`).
            rundir.write_faults(run_dir, chaos_mod.parse(chaos, cfg.topology.clusters)[1])
            return Driver(cfg, run_dir, resume=resume, stop=stop, on_round=on_round,
                          on_dispatch=on_dispatch, log=log, trackers=trackers, chaos=chaos).run()
        finally:
            rundir.release_space(run_dir)


class Driver:
    """One job in a locked run dir, as the steps of a round: `start` (the system and its actors),
    `drive(t)` (one round from the global server, surviving its death), `write(result, t)` (the
    round's rows, events and trackers), `checkpoint(t)`, and `finish` / `fail` (the summary).
    `run()` does them in order; `train` is the usual way in."""

    def __init__(self, cfg: config_mod.Config, run_dir: Path, *, resume: bool = False,
                 stop: StopSignal | threading.Event | None = None,
                 on_round: Callable[[RoundReport], None] | None = None,
                 on_dispatch: Callable[[int, object, object], None] | None = None,
                 log: Callable[[str], None] | None = None, trackers: Sequence = (),
                 chaos: str | None = None):
        from fedhub.job import chaos as chaos_mod

        if stop is None:
            stop = StopSignal()
        elif isinstance(stop, threading.Event):
            stop = StopSignal(stop)
        self.cfg, self.run_dir, self.stop = cfg, run_dir, stop
        self.on_round, self.on_dispatch, self.trackers = on_round, on_dispatch, trackers
        self.log = log or (lambda msg: None)
        self.rounds = cfg.run.rounds
        self.spec = chaos_mod.parse(chaos)[0]
        self.point = resume_point(cfg, run_dir) if resume else None
        self.t_start = time.time()
        self.prior_wall = 0.0
        self.completed = -1
        self.last_ckpt: int | None = None
        self.system = self.topo = None
        self.metrics = self.diagnostics = None
        # One retry policy, the actors' restart policy given at spawn: the driver re-sends and
        # re-drives while it brings the actor back, and stops once it gives the actor up (or a
        # restart budget's worth of call timeouts has passed for one call).
        self.timeout = cfg.runtime.call_timeout_s
        self.call_budget_s = self.timeout * (1 + cfg.runtime.restart_intensity)

    # -- the steps ------------------------------------------------------------------------------
    def run(self) -> dict:
        """The whole job; returns the summary."""
        if self.point is not None:
            for problem in self.point["damaged"]:
                self.log(f"skipping an incomplete or damaged state: {problem}")
            if self.point["finished"]:
                return self.already_finished()
        self.prepare_dir()
        with init_system(self.run_dir, self.cfg) as system:
            try:
                self.start(system)
            except BaseException as exc:  # e.g. an actor that cannot start: said in the run dir too
                self.fail(exc)
                raise
            stopped = self.rounds_loop()
            return self.finish(stopped)

    def already_finished(self) -> dict:
        """A resumed run with nothing left to do: its summary, without starting any actor."""
        summ = rundir.read_summary(self.run_dir)
        if summ is None or summ.get("stopped"):
            s2 = rundir.summary_from_metrics(self.run_dir, self.rounds)
            _finish(s2, self.cfg, False, (summ or {}).get("wall_time_s") or 0.0,
                    self.point["completed"])
            rundir.atomic_write_json(self.run_dir / rundir.SUMMARY, s2, indent=2)
            summ = s2.to_dict()
        return {**summ, "already_finished": True}

    def prepare_dir(self) -> None:
        """The run dir before the actors start: its config (on resume too: this session's
        overrides, e.g. more rounds, become the run's), and what a resume carries over."""
        rundir.atomic_write_text(self.run_dir / rundir.CONFIG, config_mod.dump(self.cfg))
        rundir.ensure_run_id(self.run_dir)  # before anything durable: what it makes carries it
        rundir.checkpoints_dir(self.run_dir).mkdir(exist_ok=True)
        if self.point is None:
            return
        if self.point["source"] is None:
            self.log("nothing to continue from: starting from the first round")
        ck = rundir.latest_checkpoint(self.run_dir)
        if ck is not None and (ck / rundir.DRIVER).exists():
            self.prior_wall = float(rundir.read_driver_state(ck).get("wall_time_s", 0.0))
        (self.run_dir / rundir.SUMMARY).unlink(missing_ok=True)

    def start(self, system) -> None:
        """The actors, where the rounds start, and the rows of a round the state already holds."""
        from fedhub.actors import topology
        from fedhub.actors.messages import RoundResult

        self.system = system
        src = self.point["source"] if self.point else None
        system.emit("run_started", supervisor_pid=os.getpid(), run=self.cfg.run.name,
                    mode=self.cfg.runtime.mode, rounds=self.rounds,
                    resumed_from=None if src is None else str(src.relative_to(self.run_dir)),
                    **_what(self.cfg))
        self.topo = topology.build(system, self.cfg, str(self.run_dir))
        status = self.ask(lambda: self.topo.global_server.status.remote())
        self.first = int(status["completed"]) + 1
        # Rows after the state we continue from are produced again (truncated); the rows of the
        # round the state holds may be missing, wholly or in part (the supervisor died between
        # the server's commit and its global row, the last of the round's rows): then all of
        # that round's rows go and are written again from the result the server kept.
        held_rows_missing = (self.point is not None and self.first >= 1
                             and self.point["rows_done"] == self.first - 2)
        keep_before = self.first - 1 if held_rows_missing else self.first
        for name in (rundir.METRICS, rundir.DIAGNOSTICS):
            rundir.truncate_rows(self.run_dir / name, keep_before)
        self.metrics = rundir.JsonlWriter(self.run_dir / rundir.METRICS)
        self.diagnostics = rundir.JsonlWriter(self.run_dir / rundir.DIAGNOSTICS)
        self.completed = self.first - 1
        ck = rundir.latest_checkpoint(self.run_dir)
        if ck is not None:
            self.last_ckpt = rundir.checkpoint_round(ck)
        if held_rows_missing:
            t = self.first - 1
            wire = self.ask(lambda: self.topo.global_server.run_round.remote(t))
            self.write(RoundResult.from_wire(wire), t)

    def rounds_loop(self) -> bool:
        """Drive, write and checkpoint every round left; True if a stop request ended it early."""
        from fedhub.actors.messages import RoundResult
        from fedhub.job import chaos as chaos_mod

        injector = None
        if self.spec is not None:
            system = self.system
            injector = chaos_mod.Injector(self.spec, lambda: _chaos_targets(system),
                                          lambda kind, **f: system.emit(kind, **f)).start()
        stopped = abandoned = False
        try:
            t = self.first
            while t < self.rounds:
                if self.stop.is_set():
                    stopped = True
                    break
                try:
                    wire = self.drive(t)
                except _ServerBehind as behind:  # the rounds after its state: from the logs
                    self.rewind(behind.completed)
                    t = behind.completed + 1
                    continue
                if wire is None:  # abandoned by a second stop request
                    stopped = abandoned = True
                    break
                self.write(RoundResult.from_wire(wire), t)
                if (t + 1) % self.cfg.run.checkpoint_every == 0 or t == self.rounds - 1:
                    self.checkpoint(t)
                t += 1
            if injector is not None:
                injector.stop()
            if self.stop.is_set() and self.completed < self.rounds - 1:
                stopped = True
            if not abandoned and stopped and self.completed >= 0 and self.last_ckpt != self.completed:
                self.checkpoint(self.completed)
            # An abandoned round leaves the server busy: the state of the last round it
            # committed is kept. Either way the summary comes from the rows written.
        except BaseException as exc:
            if injector is not None:
                injector.stop()
            self.fail(exc)
            raise
        finally:
            for w in (self.metrics, self.diagnostics):
                try:
                    w.close()
                except OSError as io:  # e.g. the disk is full: the error that ended the job stands
                    self.log(f"closing {w.path.name}: {io}")
        return stopped

    def ask(self, make_call):
        """A call that survives the death (and restart) of its actor."""
        from fedhub import runtime as rt

        return rt.retry(make_call, timeout=self.call_budget_s)

    def drive(self, t: int) -> dict | None:
        """Round t from the global server, surviving its death: the restarted server continues
        from its last commit, so the round is simply asked again (a round it had committed is
        answered from its commit, never run twice). None if a second stop request abandons it."""
        from fedhub import runtime as rt

        gs, system = self.topo.global_server, self.system
        for attempt in itertools.count():
            fut = gs.run_round.remote(t)
            if attempt == 0 and self.on_dispatch is not None:
                self.on_dispatch(t, system, self.topo)
            try:
                return _wait_round(rt, fut, self.stop, self.timeout * 4, self.log)
            except rt.ActorDiedError as exc:
                # The server died: its restart continues from its last commit.
                if isinstance(exc, rt.ActorGaveUp):
                    raise
                self.log(f"{exc.actor} died during round {t + 1}: asking again once it is back")
                system.emit("round_redriven", round=t, actor=exc.actor, reason=exc.reason)
                self.behind(t)
            except rt.RemoteError as exc:
                # The server is alive but an actor below it (a cluster head, or a cluster head's
                # learner or explorer) died more often than the re-sends allowed; every level
                # rolled the round back. Ask again, unless that actor gave up (or it was no death).
                if "rounds run in order" in exc.message:
                    self.behind(t)  # raises when the (restarted) server went back
                if exc.root_type != "ActorDiedError":
                    raise
                self.log(f"round {t + 1}: {exc.message}; asking again")
                system.emit("round_redriven", round=t, actor=exc.actor, reason=exc.message)
                time.sleep(min(2.0, 0.1 * 2 ** min(attempt, 5)))  # back off while it restarts
        raise AssertionError("unreachable")

    def behind(self, t: int) -> None:
        """Raise `_ServerBehind` when the server cannot serve round t: it restarted from an
        older state than the rows (its newest one was damaged, it fell back to a checkpoint)."""
        done = int(self.ask(lambda: self.topo.global_server.status.remote())["completed"])
        if done < t - 1:
            raise _ServerBehind(done)

    def rewind(self, server_round: int) -> None:
        """Rows after the server's round go; the rounds are driven again and the cluster heads
        rebuild them from their logs (never collected again: docs/reliability.md)."""
        self.log(f"the global server continues from round {server_round + 1}: rounds "
                 f"{server_round + 2}-{self.completed + 1} are rebuilt from the experience logs")
        self.system.emit("round_rewound", to_round=server_round, from_round=self.completed)
        for w in (self.metrics, self.diagnostics):
            w.close()
        for name in (rundir.METRICS, rundir.DIAGNOSTICS):
            rundir.truncate_rows(self.run_dir / name, server_round + 1)
        self.metrics = rundir.JsonlWriter(self.run_dir / rundir.METRICS)
        self.diagnostics = rundir.JsonlWriter(self.run_dir / rundir.DIAGNOSTICS)
        self.completed = server_round

    def write(self, res, t: int) -> None:
        """Round t's rows and events into the run dir, then the trackers and `on_round`. The
        global row goes last: a round whose global row is there has all its rows (a resume
        writes again every row of a round the server holds but whose global row is missing)."""
        with rundir.naming_errors(self.metrics.path):  # a failed write says which file
            for row in res.clusters:
                self.metrics.write(row)
        generations.crash_point("rows/cluster rows")
        with rundir.naming_errors(self.diagnostics.path):
            for row in res.diagnostics:
                self.diagnostics.write(row)
        generations.crash_point("rows/diagnostics")
        with rundir.naming_errors(self.metrics.path):
            self.metrics.write(res.global_row)
        generations.crash_point("rows/global row")
        for ev in res.events:
            ev = dict(ev)
            self.system.emit(ev.pop("kind"), **rundir.finite(ev))
        self.completed = t
        report = RoundReport(t, self.rounds, res.global_row, res.clusters, res.events)
        for tracker in self.trackers:
            tracker.log_round(report)
        if self.on_round is not None:
            self.on_round(report)

    def checkpoint(self, t: int) -> None:
        """A complete checkpoint of round t: every cluster head's snapshot, then the server's
        model and state with the driver's wall time, as one generation."""
        for h in self.topo.cluster_heads:
            self.ask(lambda h=h: h.snapshot.remote())
        # One generation written aside by the server, made current by one rename, then
        # latest.json (`rundir.write_checkpoint`).
        wall = self.wall_time()
        self.ask(lambda: self.topo.global_server.checkpoint.remote(t, wall, CHECKPOINTS_KEPT))
        d = rundir.checkpoint_dir(self.run_dir, t)
        self.last_ckpt = t
        self.system.emit("checkpoint", round=t, path=str(d.relative_to(self.run_dir)))

    def wall_time(self) -> float:
        return self.prior_wall + time.time() - self.t_start

    def fail(self, exc: BaseException) -> None:
        """The job cannot go on (an actor gave up, a timeout): say so in the run dir and keep
        the state for --resume; the system then stops every actor."""
        if isinstance(exc, KeyboardInterrupt):
            return
        err = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        # Said where possible: after an I/O error (disk full, read-only, permission) the reserve
        # is given back first, and a write that still fails is logged, never allowed to hide the
        # error that ended the job.
        rundir.release_space(self.run_dir)
        try:
            if self.metrics is not None:
                self.metrics.close()
            failed = rundir.summary_from_metrics(self.run_dir, self.rounds)
            failed.rounds = self.completed + 1
            _finish(failed, self.cfg, True, self.wall_time(), self.last_ckpt, err)
            rundir.atomic_write_json(self.run_dir / rundir.SUMMARY, failed, indent=2)
        except OSError as io:
            self.log(f"could not write {rundir.SUMMARY}: {io}")
        try:
            self.system.emit("run_failed", rounds=self.completed + 1, error=err)
        except OSError as io:
            self.log(f"could not record run_failed: {io}")

    def finish(self, stopped: bool) -> dict:
        """The summary, from the rows written."""
        summ = rundir.summary_from_metrics(self.run_dir, self.rounds)
        _finish(summ, self.cfg, stopped, self.wall_time(), self.last_ckpt)
        rundir.atomic_write_json(self.run_dir / rundir.SUMMARY, summ, indent=2)
        summary = summ.to_dict()
        self.system.emit("run_stopped" if stopped else "run_finished", rounds=summary["rounds"],
                         final_success_rate=summary["final_success_rate"])
        return summary


class _ServerBehind(Exception):
    """The (restarted) global server holds an older round than the one the driver asked."""

    def __init__(self, completed: int):
        super().__init__(f"the global server's last completed round is {completed}")
        self.completed = int(completed)


def _what(cfg) -> dict:
    """What the run is, for `run_started` (the monitor's header): world, sizes, K, b, B, and the
    round's shape as `fedhub up` words it (`shape`)."""
    t, p = cfg.topology, cfg.protocol
    return {"world": cfg.env.name, "clusters": t.clusters, "uavs_per_cluster": t.uavs_per_cluster,
            "K": p.K, "b": p.b, "budget": p.budget, "shape": p.shape_text()}


def _chaos_targets(system) -> list:
    """The actors a chaos spec may hit: alive, with their role label and pid."""
    from fedhub.job import chaos as chaos_mod

    out = []
    for row in system.actors():
        role, _ = rundir.actor_role(row)
        if row.get("state") == "alive" and row.get("pid"):
            out.append(chaos_mod.Target(str(row["name"]), role, int(row["pid"])))
    return out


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
        if stop.said < 2:
            log("second stop request: abandoning the round")
        return None
    while True:
        ready, _ = rt.wait([fut], timeout=0.2, num_returns=1)
        if ready:
            return rt.get(fut, timeout=1.0)
        n = stop.count()
        if n >= 2:
            if stop.said < 2:
                log("second stop request: abandoning the round")
            return None
        if n == 1 and told == 0:
            told = 1
            if stop.said < 1:
                log("stop requested: finishing this round, then checkpointing (again to "
                    "abandon it)")
        if time.monotonic() > deadline:
            raise rt.GetTimeout(f"round did not finish within {timeout:.0f}s")
