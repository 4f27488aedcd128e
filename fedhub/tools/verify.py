"""`fedhub verify`: check a run dir's invariants, the promise the reliability work makes.

Whatever was killed or frozen during a run, its run dir must show:

- every round once: global rows for rounds 0..n-1, each exactly once, in order, and one cluster
  row per cluster and round;
- the experience budget exact: every cluster row has `budget_used == budget == B`;
- the experience log complete and consistent with the metrics: per cluster, each completed round
  has exactly one `collected` record of B transitions and one `committed` record, and the UCR
  recomputed from the logged minibatch indices equals the row's `ucr`;
- no transition counted twice: the transition ids (`episode_id`, `slot`, `t`: the explorer's
  episode, the UAV's env slot in it, the step) of a cluster's log are unique;
- every record counted: the headline counts every transition of every `collected` record (a
  round logged twice counts twice) and every duplicate id; a damaged record is named (file,
  byte offset, round) and its transitions, unless logged again intact, are counted as lost;
- every durable generation complete: each checkpoint, each `state/` generation and each
  cluster snapshot matches its manifest (sizes and sha256);
- resumable: the run dir passes the same check the driver makes before `--resume`
  (`rundir.resume_check`), each log is of the format this version reads, and every folder
  and file of it can be read and written (a folder that cannot be listed would look empty).

`verify(run_dir)` returns a `Report`; the command prints it and exits 1 when anything is wrong.
"""

from __future__ import annotations

import collections
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fedhub.journal import experience, explog, rundir

__all__ = ["Report", "verify"]


@dataclass
class Report:
    """What was checked (`facts`) and what is wrong (`problems`, empty when the run is sound)."""

    run_dir: str
    problems: list[str] = field(default_factory=list)
    facts: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return {"run_dir": self.run_dir, "ok": self.ok, "problems": self.problems, **self.facts}


def _ucr(indices: np.ndarray) -> float:
    from fedhub.protocol import metrics

    return float(metrics.ucr(indices))


#: The fields each kind of metrics row must have as integers for the checks below to read it.
ROW_INTS = {"global": ("round",), "cluster": ("round", "cluster", "budget", "budget_used")}


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _readable_rows(rep: Report, rows: list[dict]) -> list[dict]:
    """The rows whose kind's fields are there and integers; the others are problems (named by
    their place among the rows and what is wrong), never an exception."""
    kept, bad = [], []
    for i, r in enumerate(rows):
        need = ROW_INTS.get(r.get("kind"))
        wrong = [k for k in need or () if not _is_int(r.get(k))]
        if wrong:
            bad.append((i + 1, r.get("kind"), r.get("round"), wrong))
        else:
            kept.append(r)
    if bad:
        i, kind, rnd, wrong = bad[0]
        rep.problems.append(f"metrics: {len(bad)} {kind} rows cannot be read (first: row {i}, round "
                            f"{rnd!r}: {', '.join(wrong)} missing or not an integer)")
    return kept


def _check_rows(rep: Report, rows: list[dict], n_clusters: int,
                budget: int) -> tuple[int, dict, list[dict]]:
    """Rounds once and in order, one row per cluster, budget exact; returns (rounds, ucr rows,
    the readable rows)."""
    rows = _readable_rows(rep, rows)
    glob = [r for r in rows if r.get("kind") == "global"]
    rounds = [int(r["round"]) for r in glob]
    dup = sorted(t for t, n in collections.Counter(rounds).items() if n > 1)
    if dup:
        rep.problems.append(f"metrics: rounds {dup[:10]} have more than one global row")
    if rounds != list(range(len(rounds))) and not dup:
        rep.problems.append(f"metrics: global rows are not rounds 0..{max(rounds)} in order "
                            f"(first gap near round {next(i for i, t in enumerate(rounds) if t != i)})")
    # Rounds are counted to the last global row, so a lost row in the middle leaves a gap
    # (named above and below), not a shift of every later round's checks.
    n = max(rounds) + 1 if rounds else 0
    per_round: dict[int, list[dict]] = collections.defaultdict(list)
    for r in rows:
        if r.get("kind") == "cluster":
            per_round[int(r["round"])].append(r)
    ucr_rows: dict[tuple[int, int], float | None] = {}
    bad_budget = []
    for t in range(n):
        cl = per_round.get(t, [])
        got = sorted(int(r["cluster"]) for r in cl)
        if got != list(range(n_clusters)):
            rep.problems.append(f"metrics: round {t} has cluster rows {got}, expected one per "
                                f"cluster 0..{n_clusters - 1}")
        for r in cl:
            if int(r["budget"]) != budget or int(r["budget_used"]) != budget:
                bad_budget.append((t, int(r["cluster"]), int(r["budget_used"])))
            ucr_rows[(t, int(r["cluster"]))] = r.get("ucr")
    missing = sorted(set(range(n)) - set(rounds))
    if missing:
        rep.problems.append(f"metrics: rounds {missing[:10]} have no global row")
    _check_ranges(rep, rows)
    extra = sorted(t for t in per_round if t >= n)
    if extra:
        rep.problems.append(f"metrics: cluster rows for rounds {extra[:10]} without a global row")
    if bad_budget:
        rep.problems.append(f"budget: {len(bad_budget)} cluster rounds did not use exactly B = "
                            f"{budget} (first: round {bad_budget[0][0]}, cluster {bad_budget[0][1]}, "
                            f"used {bad_budget[0][2]})")
    return n, ucr_rows, rows


#: Row fields that are shares (rates, ratios): null or within [0, 1].
SHARES = {"global": ("success_rate", "random_baseline"), "cluster": ("ucr",)}


def _check_ranges(rep: Report, rows: list[dict]) -> None:
    """Shares within [0, 1] (a damaged digit shows as a success of 900 %)."""
    bad = []
    for r in rows:
        for k in SHARES.get(r.get("kind"), ()):
            v = r.get(k)
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)
                                  or not 0.0 <= v <= 1.0):
                bad.append((r.get("kind"), r.get("round"), k, v))
        refs = r.get("references") if r.get("kind") == "global" else None
        for name, v in (refs.items() if isinstance(refs, dict) else ()):
            if v is not None and (not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0):
                bad.append(("global", r.get("round"), f"references.{name}", v))
    if bad:
        kind, rnd, k, v = bad[0]
        rep.problems.append(f"metrics: {len(bad)} values outside [0, 1] (first: {kind} row of "
                            f"round {rnd!r}: {k} = {str(v)[:40]})")


def _check_against_state(rep: Report, rows: list[dict], d: Path, digest: str) -> None:
    """The test success rates of the rows against the history the server committed with its
    state (`evals`: round, success), for the rounds both hold."""
    src = rundir.newest_global(d, digest)  # a complete folder: its manifest was checked
    state = None if src is None else rundir.read_json(src / rundir.GLOBAL_STATE)
    if not isinstance(state, dict):
        return
    by_round = {r["round"]: r.get("success_rate") for r in rows if r.get("kind") == "global"}
    off = []
    for item in state.get("evals") or ():
        try:
            t, sr = int(item[0]), float(item[1])
        except (TypeError, ValueError, IndexError):
            continue
        got = by_round.get(t, "absent")
        if got != "absent" and (not isinstance(got, (int, float)) or abs(float(got) - sr) > 1e-12):
            off.append((t, got, sr))
    if off:
        t, got, sr = off[0]
        rep.problems.append(f"metrics: the success rate of {len(off)} evaluated rounds differs from "
                            f"the server's committed history in {src.relative_to(d)} (first: "
                            f"round {t}: rows {str(got)[:40]}, state {sr})")


def _check_log(rep: Report, c: int, directory: Path, n_rounds: int, budget: int,
               ucr_rows: dict, digest: str) -> dict:
    """One cluster's log (and snapshots, of run `digest`) against the rows; returns its counts."""

    path = directory / rundir.EXPERIENCE_LOG
    if not path.exists():
        rep.problems.append(f"replay/c{c}: no experience log ({path.name})")
        return {}
    try:
        records, damage, torn = explog.read_log(path)
    except explog.LogDamaged as exc:
        rep.problems.append(f"replay/c{c}: {exc} (a resume would fail)")
        return {}
    for dmg in damage:
        rep.problems.append(f"replay/c{c}: {dmg}")
    seen: dict[tuple[int, int], int] = {}
    ids_total, dup_ids = 0, 0
    ids: set[tuple[int, int]] = set()
    for r in records:
        key = (r.kind, r.round)
        seen[key] = seen.get(key, 0) + 1
        if r.kind == explog.COLLECTED and r.round < n_rounds:
            ep, sl, st = (r.arrays.get(k) for k in ("episode_id", "slot", "t"))
            if ep is None or sl is None or st is None:
                rep.problems.append(f"replay/c{c}: round {r.round}: transitions without ids")
                continue
            n = len(ep)
            if n != budget:
                rep.problems.append(f"replay/c{c}: round {r.round} logged {n} transitions, B = {budget}")
            for pair in zip(ep.tolist(), sl.tolist(), st.tolist(), strict=True):
                if pair in ids:
                    dup_ids += 1
                ids.add(pair)
            ids_total += n
    twice = sorted({t for (k, t), m in seen.items() if m > 1})
    if twice:
        rep.problems.append(f"replay/c{c}: rounds {twice[:10]} logged more than once")
    if dup_ids:
        rep.problems.append(f"replay/c{c}: {dup_ids} transitions logged twice (same episode_id, slot, t)")
    named = {(d.kind, d.round) for d in damage if d.round is not None}  # problems above already
    for kind in (explog.COLLECTED, explog.COMMITTED):
        missing = [t for t in range(n_rounds) if (kind, t) not in seen and (kind, t) not in named]
        if missing:
            which = (f"round {missing[0]}" if len(missing) == 1 else
                     f"rounds {missing[0]}-{missing[-1]}" if missing[-1] - missing[0] == len(missing) - 1
                     else f"rounds {missing[:10]}{' ...' if len(missing) > 10 else ''}")
            rep.problems.append(f"replay/c{c}: {which} {'has' if len(missing) == 1 else 'have'} no "
                                f"{explog.KIND_NAMES[kind]} record")
    ucr_bad = []
    for r in records:
        if r.kind != explog.COMMITTED or r.round >= n_rounds:
            continue
        idx = r.arrays.get("indices")
        want = ucr_rows.get((r.round, c))
        got = _ucr(idx) if idx is not None and idx.size else None
        if (want is None) != (got is None) or (got is not None and abs(got - float(want)) > 1e-9):
            ucr_bad.append((r.round, want, got))
    if ucr_bad:
        t, want, got = ucr_bad[0]
        rep.problems.append(f"replay/c{c}: UCR from the logged indices differs from metrics in "
                            f"{len(ucr_bad)} rounds (first: round {t}: rows {want}, log {got})")
    beyond = sorted({t for (_k, t) in seen if t >= n_rounds})
    if len(beyond) > 1:
        rep.problems.append(f"replay/c{c}: rounds {beyond[:10]} logged beyond the last completed "
                            f"round {n_rounds - 1} (at most the round in flight may be)")
    size = path.stat().st_size
    lost_rounds = sorted({d.round for d in damage if d.round is not None and d.kind == explog.COLLECTED
                          and (explog.COLLECTED, d.round) not in seen})
    if lost_rounds:
        rep.problems.append(f"replay/c{c}: the transitions of rounds {lost_rounds[:10]} are lost "
                            f"(damaged records, never logged again)")
    rep.problems += [f"replay/c{c}/{p.name}: {m}"
                     for p, m in experience.snapshot_problems(
                         directory, experience.store_identity(digest, c))]
    return {"transitions": ids_total, "unique_ids": len(ids), "damaged_records": len(damage),
            "torn_tail_bytes": 0 if torn is None else size - torn}


def _check_access(rep: Report, d: Path, limit: int = 10) -> None:
    """Every folder of the run dir can be listed and written, every file read and written (a
    resume reads and appends to them): what cannot is a problem, since the checks below would
    pass over it unseen (a folder that cannot be listed looks empty) and a resume would fail.
    Sockets and the lock file's holder aside, nothing is opened for writing."""
    import stat

    bad: list[str] = []

    def note(path: str, what: str, exc: OSError | None = None) -> None:
        why = f" ({exc.strerror})" if exc is not None and exc.strerror else ""
        bad.append(f"{os.path.relpath(path, d) if path != str(d) else '.'}: {what}{why}")

    def walk_error(exc: OSError) -> None:
        note(exc.filename, "cannot be listed", exc)

    for root, _dirs, files in os.walk(d, onerror=walk_error):
        if not os.access(root, os.W_OK | os.X_OK):
            note(root, "cannot be written (a resume adds files here)")
        for name in files:
            path = os.path.join(root, name)
            try:
                st = os.lstat(path)
                if not stat.S_ISREG(st.st_mode):
                    continue  # sockets, links of a live run
                with open(path, "rb"):
                    pass
            except OSError as exc:
                note(path, "cannot be read", exc)
                continue
            if not os.access(path, os.W_OK):
                note(path, "cannot be written")
    if bad:
        more = f" (and {len(bad) - limit} more)" if len(bad) > limit else ""
        rep.problems += [f"{b}: a resume would fail" for b in bad[:limit]]
        if more:
            rep.problems[-1] += more


def _or_none(read):
    """`read()`, or None when its file cannot be read (`_check_access` names it)."""
    try:
        return read()
    except OSError:
        return None


def verify(run_dir: str | os.PathLike) -> Report:
    """Check every invariant of the run dir (see the module docstring)."""
    from fedhub import config as config_mod

    rd = rundir.RunDir(run_dir)
    d = rd.path
    rep = Report(str(d))
    if not rd.is_run_dir():
        rep.problems.append(f"{rd.config_path}: missing (not a run dir?)")
        return rep
    try:
        cfg = rd.config()
    except config_mod.ConfigError as exc:
        rep.problems.append(f"{rd.config_path}: {exc}")
        return rep
    n_clusters, budget = int(cfg.topology.clusters), int(cfg.protocol.budget)
    _check_access(rep, d)
    for name in (rundir.METRICS, rundir.DIAGNOSTICS, rundir.EVENTS):
        bad = rundir.damaged_lines(d / name)
        if bad:
            line, offset = bad[0]
            rep.problems.append(f"{name}: {len(bad)} damaged lines, not JSON objects (first: "
                                f"line {line}, byte {offset}); what they held is lost")
    rows = _or_none(rd.rows) or []
    n, ucr_rows, readable = _check_rows(rep, rows, n_clusters, budget)
    rep.facts.update(rounds=n, rounds_total=int(cfg.run.rounds), clusters=n_clusters, budget=budget)
    summ = _or_none(rd.summary)
    if summ is None and rd.summary_path.exists():
        rep.problems.append(f"{rd.summary_path}: not a readable summary (damaged?)")
    elif summ is not None and not summ.get("stopped") and n != int(cfg.run.rounds):
        rep.problems.append(f"summary says finished, but {n} of {cfg.run.rounds} rounds have rows")
    rep.facts["experience_log"] = bool(cfg.replay.log_experience)
    digest = config_mod.study_digest(cfg)
    try:
        why = rundir.lost_id(d, [x for x in map(rundir.stored_identity, rundir.global_folders(d))
                                 if x], digest)
        if why:
            rep.problems.append(why)
        digest = rundir.identity(digest, d)
    except rundir.RunDirError as exc:
        rep.problems.append(str(exc))
    _check_against_state(rep, readable, d, digest)
    if cfg.replay.log_experience:
        logs = {}
        for c in range(n_clusters):
            logs[c] = _check_log(rep, c, rd.replay_dir(c), n, budget, ucr_rows, digest)
        rep.facts["transitions"] = sum(x.get("transitions", 0) for x in logs.values())
        rep.facts["transitions_unique"] = sum(x.get("unique_ids", 0) for x in logs.values())
        rep.facts["transitions_duplicated"] = rep.facts["transitions"] - rep.facts["transitions_unique"]
        rep.facts["transitions_lost"] = max(0, n * n_clusters * budget - rep.facts["transitions_unique"])
        rep.facts["damaged_records"] = sum(x.get("damaged_records", 0) for x in logs.values())
    else:
        # replay.log_experience: false (e.g. learn_check) keeps no log: nothing to count from,
        # which is the config's choice, not a fault of the run.
        rep.facts.update(transitions=None, transitions_unique=None, transitions_duplicated=None,
                         transitions_lost=None, damaged_records=None)
    ck = [cdir.name for cdir in rd.checkpoints()]
    # Copies such as `round-000007.bak` are no checkpoints: every reader ignores them.
    rep.facts["ignored"] = [str(p.relative_to(d)) for p in rundir.stray_checkpoints(d)]
    for problem in rundir.damaged_globals(d, digest):  # incomplete, or made with another config
        rep.problems.append(problem.replace(f"{d}/", "", 1))
    rep.facts["checkpoints"] = ck
    rep.facts["state_generations"] = [p.name for _s, p in rundir.state_series(d).generations()]
    try:
        point = rundir.resume_check(d, int(cfg.run.rounds), digest)
        rep.facts["resumes_from"] = (None if point["source"] is None
                                     else str(Path(point["source"]).relative_to(d)))
    except rundir.RunDirError as exc:
        rep.problems.append(f"not resumable: {exc}")
    events = _or_none(rd.events) or []
    kinds = collections.Counter(e.get("kind") for e in events)
    rep.facts["faults_injected"] = kinds.get("fault_injected", 0)
    rep.facts["actor_deaths"] = kinds.get("actor_died", 0)
    rep.facts["actor_restarts"] = kinds.get("actor_restarted", 0)
    return rep
