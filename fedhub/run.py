"""The driver of a training job: run dir, actor system, rounds, checkpoints, resume, summary.

The process that calls `train` is the supervisor (it owns `rt.init`). Per round it asks the
GlobalServer for one EC-HFRL round and writes what comes back to the run dir (ARCHITECTURE.md §5,
formats in docs/internals.md "Run directory"):

    runs/<name>/config.yaml       resolved config        metrics.jsonl   cluster + global rows
    events.jsonl, actors.json     (runtime + our kinds)   diagnostics.jsonl  KER/KTC per cluster
    checkpoints/round-<t>/        θ, target, replay, state (npz + JSON, no pickle); latest.json
    replay/c<c>/round-<t>.npz     durable experience log: new transitions, slots, sampled indices
    summary.json                  at the end and on a graceful stop

A stop request (Ctrl-C, SIGTERM, the monitor's 'q') lets the current round finish, writes a
checkpoint and stops every actor; a second request abandons the round.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

from fedhub import config as config_mod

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


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The directory of the newest complete checkpoint of a run, or None."""
    p = Path(run_dir) / "checkpoints" / "latest.json"
    if not p.exists():
        return None
    rec = json.loads(p.read_text())
    d = Path(run_dir) / "checkpoints" / rec["dir"]
    return d if d.exists() else None


def _truncate_jsonl(path: Path, keep: Callable[[dict], bool]) -> None:
    """Drop rows written after the checkpoint we resume from (they will be produced again)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a torn last line from a crash
        if keep(row):
            kept.append(line)
    _atomic_write(path, "".join(x + "\n" for x in kept))


class _Jsonl:
    """Append-only JSON-lines file, one flushed line per row (readers tail it live)."""

    def __init__(self, path: Path):
        self.f = open(path, "a", buffering=1)  # noqa: SIM115 - closed in close()

    def write(self, row: dict) -> None:
        self.f.write(json.dumps(row, allow_nan=False, default=_json_default) + "\n")

    def close(self) -> None:
        self.f.close()


def _json_default(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite(x):
    """JSON has no NaN: non-finite floats become null."""
    import math

    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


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
    options = {}
    if r.mode == "process":
        options = dict(transport=r.transport, host=r.host, curve_keys=r.curve_keys)
    elif r.mode == "ray":
        options = dict(ray_address=r.ray_address)
    return rt.init(str(run_dir), mode=r.mode, heartbeat_interval=r.heartbeat_interval_s,
                   heartbeat_liveness=r.liveness, start_method=r.start_method,
                   preload=preload_modules(), threads_per_actor=r.torch_threads, **options)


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
    _atomic_write(run_dir / "config.yaml", config_mod.dump(cfg))
    (run_dir / "checkpoints").mkdir(exist_ok=True)
    start, prior_wall = 0, 0.0
    ckpt = latest_checkpoint(run_dir) if resume else None
    if resume:
        if ckpt is None:
            log("no checkpoint found: starting from round 0")
        (run_dir / "summary.json").unlink(missing_ok=True)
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
            drv = json.loads((ckpt / "driver.json").read_text())
            prior_wall = float(drv.get("wall_time_s", 0.0))
            start = done + 1
        for name in ("metrics.jsonl", "diagnostics.jsonl"):
            _truncate_jsonl(run_dir / name, lambda row, s=start: int(row.get("round", -1)) < s)
        metrics = _Jsonl(run_dir / "metrics.jsonl")
        diagnostics = _Jsonl(run_dir / "diagnostics.jsonl")
        completed = start - 1
        stopped = False
        last_ckpt = completed if ckpt is not None else None

        def checkpoint(t: int) -> None:
            nonlocal last_ckpt
            d = run_dir / "checkpoints" / f"round-{t:06d}"
            d.mkdir(parents=True, exist_ok=True)
            rt.get(gs.save.remote(str(d)), timeout=timeout)
            rt.get([h.save.remote(str(d / f"cluster-{c}.npz")) for c, h in enumerate(heads)],
                   timeout=timeout)
            _atomic_write(d / "driver.json", json.dumps(
                {"round": t, "wall_time_s": prior_wall + time.time() - t_start}))
            _atomic_write(run_dir / "checkpoints" / "latest.json", json.dumps({"round": t, "dir": d.name}))
            for old in sorted((run_dir / "checkpoints").glob("round-*"))[:-CHECKPOINTS_KEPT]:
                shutil.rmtree(old, ignore_errors=True)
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
                    metrics.write(_finite(row))
                metrics.write(_finite(res.global_row))
                for row in res.diagnostics:
                    diagnostics.write(_finite(row))
                for ev in res.events:
                    ev = dict(ev)
                    system.emit(ev.pop("kind"), **_finite(ev))
                completed = t
                if on_round is not None:
                    on_round(RoundReport(t, rounds, res.global_row, res.clusters, res.events))
                if (t + 1) % cfg.run.checkpoint_every == 0 or t == rounds - 1:
                    checkpoint(t)
            if stop.is_set() and completed < rounds - 1:
                stopped = True
            if abandoned:
                # The server is still busy with the abandoned round: keep the last checkpoint
                # (resume truncates the rows after it) and summarise from the rows written.
                metrics.close()
                summary = summary_from_metrics(run_dir / "metrics.jsonl", rounds)
            else:
                if stopped and completed >= 0 and last_ckpt != completed:
                    checkpoint(completed)
                summary = rt.get(gs.summary.remote(), timeout=timeout)
        except BaseException as exc:
            # The job cannot go on (e.g. a cluster head died): say so in the run dir, keep the
            # last checkpoint for --resume, and let the system stop every actor.
            if not isinstance(exc, KeyboardInterrupt):
                err = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                _atomic_write(run_dir / "summary.json", json.dumps(_finite({
                    "rounds": completed + 1, "rounds_total": rounds, "stopped": True,
                    "error": err, "last_checkpoint": last_ckpt, "run": cfg.run.name,
                    "wall_time_s": prior_wall + time.time() - t_start}), indent=2))
                system.emit("run_failed", rounds=completed + 1, error=err)
            raise
        finally:
            metrics.close()
            diagnostics.close()
        summary.update(run=cfg.run.name, mode=cfg.runtime.mode, stopped=bool(stopped),
                       wall_time_s=prior_wall + time.time() - t_start,
                       last_checkpoint=last_ckpt, seed=cfg.run.seed)
        _atomic_write(run_dir / "summary.json", json.dumps(_finite(summary), indent=2))
        system.emit("run_stopped" if stopped else "run_finished", rounds=summary["rounds"],
                    final_success_rate=_finite(summary["final_success_rate"]))
    return summary


def summary_from_metrics(path: Path, rounds_total: int) -> dict:
    """The summary's figures recomputed from metrics.jsonl's global rows."""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row.get("kind") == "global":
                rows.append(row)
    evals = [{"round": r["round"], "success_rate": r["success_rate"]} for r in rows
             if r.get("success_rate") is not None]
    srs = [e["success_rate"] for e in evals]
    last = rows[-1] if rows else {}
    return {"rounds": (last["round"] + 1) if rows else 0, "rounds_total": rounds_total,
            "final_success_rate": srs[-1] if srs else None,
            "best_success_rate": max(srs) if srs else None,
            "random_baseline": last.get("random_baseline"), "evaluations": evals,
            "energy_total": last.get("energy_total") or dict.fromkeys(
                ("fly", "train", "comm", "agg", "total"), 0.0)}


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
