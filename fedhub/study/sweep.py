"""Run a sweep: every trial of a spec in local mode, in parallel worker processes or Ray tasks.

Layout of DIR:

    DIR/spec.yaml                  the spec as run
    DIR/trials/<id>/               the trial's run dir (config.yaml, metrics.jsonl, summary.json ...)
    DIR/trials/<id>/result.json    written once the trial finished: its row and curves, or its error
    DIR/results.csv, results.jsonl one row per finished trial (the columns: `columns(spec)`)

DIR is the sweep's own, as a run dir is the run's: DIR and DIR/trials/ are 0700, every file the
sweep writes 0600 (`fedhub.journal.rundir`'s rules). A trial's folder is DIR/trials/<id> and
nowhere else (`trial_dir`: the id is one safe name, the folder no symbolic link): the sweep
deletes and writes trial folders, so one that would resolve elsewhere is refused
(`TrialDirError`, an OSError the command line reports with exit 2), never deleted.

Resuming: a trial whose result.json says "ok" and was made from the same trial (base config
path and content, overrides) is skipped; a failed trial, one whose spec or base config changed
since it ran (`stale`), or a run dir without result.json (torn: the sweep was killed while it
ran), is deleted and run again. result.json is
each trial's commit point: the tables are rebuilt from them when a sweep starts and at its end,
and in between each finished trial appends its row (O(1) per trial).

Order: the trials run longest first by the cost model (`fedhub.study.cost`), so the last ones
to finish are short. A trial may have a timeout (`timeout_s`: stop after the round in flight,
reported as failed) and, on Ray, a memory request.

Ray (`fedhub.study.remote.RayEngine`): the driver ships the code (the fedhub package with its actors and configs, as
the job's `runtime_env` working_dir) and each trial's base config as text, so no node needs the driver's
paths. A task runs its trial in a node-local scratch dir (`FEDHUB_SWEEP_SCRATCH` or the temp
dir), named by sweep and trial: when Ray retries a task whose worker died on that node, the trial
continues its own run dir (`driver.train(resume=True)`) or, if that cannot be continued, starts
it again. The task returns the result with the run dir (without replay logs) packed, and the
driver unpacks it into DIR/trials/<id>/ before writing result.json.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import errno
import hashlib
import io
import json
import multiprocessing as mp
import os
import resource
import shutil
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from fedhub.journal import rundir
from fedhub.study.results import COLUMNS, DESIGN
from fedhub.study.spec import Spec, Trial

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def columns(spec: Spec) -> list[str]:
    design = [k for k in DESIGN if k not in spec.grid_keys]
    return ["trial", *spec.grid_keys, *design, "seed", *COLUMNS, "status"]


class TrialTimeout(RuntimeError):
    """A trial ran past its timeout (it was stopped after the round in flight)."""


def _open_run_dir(run_mod, cfg, run_dir: str) -> tuple[Path, bool]:
    """The trial's run dir and whether to resume it: a non-empty one is this trial's own from an
    earlier attempt (Ray retried the task, or a worker died): continued when the driver can, else
    cleared and started again."""
    rd = Path(run_dir)
    if rd.is_dir() and any(rd.iterdir()):
        try:
            run_mod.resume_point(cfg, rd)
            return rd, True
        except (run_mod.RunError, OSError, ValueError):
            shutil.rmtree(rd)
    from fedhub.job import prepare

    return prepare.new_run_dir(cfg, rd), False


def execute_trial(base: str, overrides: list[str], run_dir: str,
                  timeout_s: float | None = None) -> dict:
    """Run one trial in this process (local mode) and return its result: {"status": "ok", "row",
    "curves", "wall_s", "cpu_s"} or {"status": "failed", "error", "traceback", ...}. Never
    raises. With `timeout_s` the run is asked to stop after that many seconds (the round in flight
    finishes; a second request 10 % + 30 s later abandons it) and the trial fails."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    t0, c0 = time.time(), time.process_time()
    timers: list[threading.Timer] = []
    resumed = False
    try:
        from fedhub.job import driver as run_mod
        from fedhub.study.results import design, reference_success, summarize, trial_rows
        from fedhub.study.spec import trial_config

        cfg = trial_config(base, overrides)
        rd, resumed = _open_run_dir(run_mod, cfg, run_dir)
        stop = run_mod.StopSignal()
        if timeout_s:
            timers = [threading.Timer(timeout_s, stop.request),
                      threading.Timer(1.1 * timeout_s + 30, stop.request)]
            for tm in timers:
                tm.daemon = True
                tm.start()
        summary = run_mod.train(cfg, rd, resume=resumed, stop=stop)
        for tm in timers:
            tm.cancel()
        if timeout_s and stop.is_set():
            raise TrialTimeout(f"timed out after {timeout_s:g} s, stopped at round "
                               f"{summary.get('rounds')} of {cfg.run.rounds}")
        row = summarize(trial_rows(rd), int(cfg.run.rounds), cfg.env.name)
        curves = row.pop("_curves")
        if summary.get("stopped"):
            raise RuntimeError(f"the run stopped after {summary.get('rounds')} rounds")
        row.update(reference_success(cfg, row.pop("_final_eval_round")))
        row.update(design(cfg))
        row["wall_s"] = float(summary.get("wall_time_s", time.time() - t0))
        row["cpu_s"] = time.process_time() - c0
        return {"status": "ok", "row": row, "curves": curves, "wall_s": time.time() - t0,
                "cpu_s": time.process_time() - c0, "max_rss_mb": _max_rss_mb(),
                "resumed": resumed}
    except BaseException as exc:  # noqa: BLE001 - a trial's failure is data, not a crash
        for tm in timers:
            tm.cancel()
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=8), "wall_s": time.time() - t0,
                "cpu_s": time.process_time() - c0, "resumed": resumed}


def _max_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux: ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class TrialDirError(OSError):
    """A trial's folder that would not be its own folder inside DIR/trials/ (refused: the sweep
    deletes and writes trial folders). An OSError: `fedhub` reports it without a traceback."""

    def __str__(self) -> str:
        return f"{self.filename}: {self.strerror}"


def trial_dir(out: Path, trial: Trial) -> Path:
    """DIR/trials/<id>, the trial's folder: refused (`TrialDirError`) unless the id is one plain
    file name (`fedhub.study.spec.trial_id` makes one), the folder is not a symbolic link and it
    resolves directly inside DIR/trials/. The one rule of where a sweep deletes and writes."""
    root = Path(out) / "trials"
    tid = trial.id
    if (not isinstance(tid, str) or tid in ("", ".", "..") or any(c in tid for c in "/\\\0")
            or Path(tid).name != tid):
        raise TrialDirError(errno.EINVAL, f"trial id {str(tid)[:200]!r} is not a plain file name, "
                            f"so its folder would not be one of trials/; refused, nothing deleted",
                            str(root))
    d = root / tid
    if d.is_symlink():
        why = f"is a symbolic link (to {os.readlink(d)!r})"
    elif d.resolve().parent != root.resolve():
        why = f"resolves to {str(d.resolve())!r}, outside trials/"
    else:
        return d
    raise TrialDirError(errno.EEXIST, f"trial folder {why}; a trial's folder is a folder of its "
                        f"own in trials/ (refused, nothing deleted): remove it, or use another "
                        f"--out", str(d))


def _result_path(out: Path, trial: Trial) -> Path:
    return trial_dir(out, trial) / "result.json"


def _write_private(path: Path, text: str) -> None:
    """Write `path` anew as a 0600 file (a leftover of another mode is replaced, not reused)."""
    path.unlink(missing_ok=True)
    with open(path, "w", newline="", opener=rundir.private_opener) as f:
        f.write(text)


def read_result(out: Path, trial: Trial) -> dict | None:
    p = _result_path(out, trial)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def write_result(out: Path, trial: Trial, res: dict) -> None:
    """DIR/trials/<id>/result.json, atomically (a crash leaves the old one or none): the trial's
    result as `execute_trial` returns it, with the trial's identity."""
    p = _result_path(out, trial)
    rundir.make_private_dir(p.parent)
    tmp = p.with_name(p.name + ".tmp")
    _write_private(tmp, json.dumps({"trial": trial.id, "grid": trial.grid, "seed": trial.seed,
                                    "base": trial.base, "overrides": list(trial.overrides),
                                    "base_sha256": _base_sha(trial.base), **res}, default=str))
    os.replace(tmp, p)


def _base_sha(base: str) -> str | None:
    """sha256 of a trial's base config file as it is now (None: it cannot be read)."""
    try:
        return hashlib.sha256(Path(base).read_bytes()).hexdigest()
    except OSError:
        return None


def stale(res: dict, trial: Trial, base_sha: str | None = None) -> str | None:
    """Why a finished result is not this trial's any more (its spec's overrides or its base
    config changed since it ran), or None; `base_sha`: the base's hash now, if the caller has
    it (`_base_sha`). A result from before the base's hash was kept is judged by its overrides
    alone."""
    if res.get("overrides") is not None and list(res["overrides"]) != list(trial.overrides):
        return "its overrides changed"
    if res.get("base") is not None and str(res["base"]) != str(trial.base):
        return "its base config changed"
    sha = res.get("base_sha256")
    if sha is not None and sha != (base_sha if base_sha is not None else _base_sha(trial.base)):
        return f"its base config {trial.base} was edited"
    return None


def pending(spec: Spec, out: Path, changed: list | None = None) -> list[Trial]:
    """The trials still to run; failed, torn or stale (`stale`: appended to `changed` as
    (trial id, why)) run dirs are cleared for their rerun. Every trial's folder is checked
    (`trial_dir`) before any is deleted."""
    dirs = [(t, trial_dir(out, t)) for t in spec.trials()]
    shas = {base: _base_sha(base) for base in {t.base for t, _rd in dirs}}  # each read once
    todo = []
    for t, rd in dirs:
        res = read_result(out, t)
        if res is not None and res.get("status") == "ok":
            why = stale(res, t, shas[t.base])
            if why is None:
                continue
            if changed is not None:
                changed.append((t.id, why))
        if rd.exists():
            shutil.rmtree(rd)
        todo.append(t)
    return todo


def result_rows(spec: Spec, out: Path) -> list[dict]:
    """One row per trial with a result (finished or failed), in spec order."""
    rows = []
    for t in spec.trials():
        res = read_result(out, t)
        if res is None:
            continue
        row = {"trial": t.id, **t.grid, "seed": t.seed, **dict.fromkeys(COLUMNS),
               **(res.get("row") or {}), "status": res["status"]}
        rows.append(row)
    return rows


def _cells(r: dict, cols: list[str]) -> dict:
    return {k: ("" if r.get(k) is None else r.get(k)) for k in cols}


def write_tables(spec: Spec, out: Path) -> list[dict]:
    """DIR/results.csv and DIR/results.jsonl from the trials' results (in spec order)."""
    rows = result_rows(spec, out)
    cols = columns(spec)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow(_cells(r, cols))
    tmp = out / "results.csv.tmp"
    _write_private(tmp, buf.getvalue())
    os.replace(tmp, out / "results.csv")
    tmp = out / "results.jsonl.tmp"
    _write_private(tmp, "".join(json.dumps({k: r.get(k) for k in cols}) + "\n" for r in rows))
    os.replace(tmp, out / "results.jsonl")
    return rows


def append_row(spec: Spec, out: Path, trial: Trial, res: dict) -> None:
    """Append one finished trial's row to both tables (after its result.json was written, which
    stays the truth: a row torn by a crash is repaired by the rebuild of the next start)."""
    cols = columns(spec)
    row = {"trial": trial.id, **trial.grid, "seed": trial.seed, **dict.fromkeys(COLUMNS),
           **(res.get("row") or {}), "status": res["status"]}
    buf = io.StringIO()
    csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore").writerow(_cells(row, cols))
    for name, text in (("results.csv", buf.getvalue()),
                       ("results.jsonl", json.dumps({k: row.get(k) for k in cols}) + "\n")):
        with open(out / name, "a", newline="", opener=rundir.private_opener) as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


def longest_first(spec: Spec, trials: list[Trial]) -> list[Trial]:
    """`trials` by predicted CPU time, longest first (spec order where the model has no
    coefficients, after the modelled ones)."""
    from fedhub.study import cost

    try:
        model = cost.load_model()
    except (OSError, ValueError):
        return list(trials)
    # An unpredictable trial just runs in spec order (strict off).
    keyed = [(pred is None, -(pred or 0.0), i, t)
             for i, (t, _w, pred) in enumerate(cost.predictions(trials, model, strict=False))]
    return [t for *_, t in sorted(keyed, key=lambda k: k[:3])]


class LocalEngine:
    """Trials in a pool of worker processes (started once, each runs trials one after another)."""

    def __init__(self, workers: int, timeout_s: float | None = None):
        self.workers = max(1, int(workers))
        self.timeout_s = timeout_s

    def run(self, jobs: list[tuple[Trial, str]], on_start: Callable, on_done: Callable) -> None:
        for var in THREAD_VARS:  # inherited by the spawned workers before they import numpy
            os.environ.setdefault(var, "1")
        queue = list(jobs)
        # Workers fork from one forkserver that imported torch and the roles once (instead of
        # every worker importing them); no fork of this process, whose progress bar runs a thread.
        from fedhub.job import driver as run_mod

        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["fedhub.study.sweep", *run_mod.preload_modules()])
        while queue:
            with cf.ProcessPoolExecutor(max_workers=min(self.workers, len(queue)),
                                        mp_context=ctx) as pool:
                running: dict[cf.Future, Trial] = {}

                def submit(pool=pool, running=running):
                    while queue and len(running) < self.workers:
                        trial, rd = queue.pop(0)
                        running[pool.submit(execute_trial, trial.base, list(trial.overrides), rd,
                                            self.timeout_s)] = trial
                        on_start(trial)

                broken = False
                try:  # wherever an interrupt lands (a wait, a result, the progress bar)
                    submit()
                    while running:
                        done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                        for fut in done:
                            trial = running.pop(fut)
                            try:
                                res = fut.result()
                            except cf.process.BrokenProcessPool as exc:
                                res = {"status": "failed", "error": f"worker process died: {exc}"}
                                broken = True
                            on_done(trial, res)
                        if not broken:
                            submit()
                except BaseException:
                    # Not the pool's exit, which waits for every trial in flight: end the
                    # workers now (their trials run again from the start next time).
                    _stop_workers(pool)
                    raise
                if not broken:
                    return


def _stop_workers(pool: cf.ProcessPoolExecutor) -> None:
    """On an interrupt: end the workers now (a trial in flight is continued from its run dir by
    the next `fedhub sweep` of the same spec) instead of waiting for their trials to finish."""
    # The workers first: shutdown() forgets them (`_processes = None`), and a worker whose trial
    # did not see the Ctrl-C would run it to its end while the pool's exit thread waits for it.
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.kill()
    for proc in procs:
        proc.join(timeout=10)
    pool.shutdown(wait=False, cancel_futures=True)


def run_sweep(spec: Spec, out: Path, engine, *, progress: bool = True, echo=print) -> dict:
    """Run the spec's pending trials with `engine`; returns counts and the failures. What the
    sweep creates is private (DIR and DIR/trials/ 0700, files 0600: `rundir.private_umask`
    while it runs, which its local workers' forkserver inherits)."""
    with rundir.private_umask():
        return _run_sweep(spec, Path(out), engine, progress=progress, echo=echo)


def _run_sweep(spec: Spec, out: Path, engine, *, progress: bool, echo) -> dict:
    rundir.make_private_dir(out)
    rundir.make_private_dir(out / "trials")
    spec_copy = out / "spec.yaml"
    tmp = spec_copy.with_name(spec_copy.name + ".tmp")  # the spec as run: this one, now
    shutil.copyfile(spec.path, tmp)
    os.chmod(tmp, rundir.FILE_MODE)
    os.replace(tmp, spec_copy)
    total = len(spec.trials())
    changed: list[tuple[str, str]] = []
    todo = pending(spec, out, changed)
    if changed:
        tid, why = changed[0]
        echo(f"fedhub sweep: {len(changed)} finished trials run again: their trial changed since "
             f"they ran (first: {tid}: {why})")
    stats = {"total": total, "skipped": total - len(todo), "ran": 0, "failed": [], "wall_s": 0.0}
    if not todo:
        write_tables(spec, out)
        echo(f"fedhub sweep: {spec.name}: all {total} trials finished; tables in {out}")
        return stats
    echo(f"fedhub sweep: {spec.name}: {len(todo)} of {total} trials to run"
         + (f" ({stats['skipped']} already finished)" if stats["skipped"] else ""))
    write_tables(spec, out)  # the tables as the results say, once; then one append per trial
    t0 = time.time()
    jobs = [(t, str(trial_dir(out, t).resolve())) for t in longest_first(spec, todo)]
    bar = _Bar(total, stats["skipped"], enabled=progress)

    def on_start(trial):
        bar.start(trial)

    def on_done(trial, res):
        write_result(out, trial, res)
        stats["ran"] += 1
        if res["status"] != "ok":
            stats["failed"].append((trial.id, res.get("error")))
            bar.print(f"[red]FAILED[/red] {trial.id}: {res.get('error')}")
        bar.done(trial, res["status"] == "ok")
        append_row(spec, out, trial, res)

    with bar:
        engine.run(jobs, on_start, on_done)
    stats["wall_s"] = time.time() - t0
    write_tables(spec, out)
    ok = stats["ran"] - len(stats["failed"])
    echo(f"fedhub sweep: {spec.name}: {ok} trials finished, {len(stats['failed'])} failed in "
         f"{stats['wall_s']:.0f} s; tables {out / 'results.csv'}")
    for tid, err in stats["failed"]:
        echo(f"fedhub sweep: failed {tid}: {err} (see {out / 'trials' / tid / 'result.json'})")
    return stats


class _Bar:
    """The rich progress bar: trials done/total, running, failed, elapsed, ETA."""

    def __init__(self, total: int, done: int, enabled: bool = True):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.console = Console(stderr=True)
        self.enabled = enabled
        self.running: set[str] = set()
        self.failed = 0
        self.progress = Progress(
            TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[running]} running, {task.fields[failed]} failed"),
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=self.console, disable=not enabled)
        self.task = self.progress.add_task("sweep", total=total, completed=done, running=0, failed=0)

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def start(self, trial) -> None:
        self.running.add(trial.id)
        self.progress.update(self.task, running=len(self.running))

    def done(self, trial, ok: bool) -> None:
        self.running.discard(trial.id)
        self.failed += 0 if ok else 1
        self.progress.update(self.task, advance=1, running=len(self.running), failed=self.failed)
        if self.enabled and not self.console.is_terminal:
            task = self.progress.tasks[0]
            self.console.print(f"sweep: {task.completed:.0f}/{task.total:.0f} done ({trial.id}), "
                               f"{len(self.running)} running, {self.failed} failed", soft_wrap=True)

    def print(self, msg: str) -> None:
        self.console.print(msg, soft_wrap=True)
