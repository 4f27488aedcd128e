"""A cluster's replay buffer backed by its durable experience log: every change is logged first.

The buffer of one cluster changes in exactly three ways per round: new transitions are added,
the episodes they end write their outcome back, and the learners' |δ| become priorities. An
`ExperienceStore` logs each change (`fedhub.journal.explog`) before it applies it, so the buffer is a
pure function of the log: a restarted cluster head rebuilds it (newest usable snapshot, then the
records after it) and continues where the dead one stopped, bit for bit.

Round protocol (t = the round a cluster head is asked to run):

- `store.pending(t)`: the round's transitions if they are already in the log (a cluster head
  died after logging them): they are reused, never flown again and never counted twice.
- `store.add(t, table, episodes)`: log the `collected` record, then apply it; returns the slots.
- `store.commit(t, arrays)`: log the `committed` record (slots, K minibatches' indices, |δ|),
  then apply the priorities. A round is complete once committed.
- `store.rewind(t - 1)`: rebuild the buffer as it was after round t - 1 (for a re-run of round
  t, which then finds its transitions pending and its commit already logged).

**Rewinds replay, never re-fly.** Every round the log holds after the point a store is rebuilt
to stays available: a re-run of round t, t + 1, ... (a global server that restored a state two
or more rounds older than the log) takes each round's transitions and commit from the log and
appends nothing; only a round the log does not hold is collected.

**Damage is contained.** A damaged record (`explog.Damage`) is skipped and named; the buffer is
rebuilt from the newest snapshot that matches its manifest plus every intact record. What that
costs is reported in `recovered`: `damage` (what and where), `lost_rounds` (rounds whose
transitions are unreadable and were after the snapshot, so the buffer lacks them) and
`priorities_lost` (rounds whose commit is unreadable: their transitions are kept, their
priorities are not updated). Buffer slots the lost rounds would have used are remapped, so the
later commits' priorities still reach the transitions they scored.

Snapshots are folder generations `snapshot-<t>/` (`buffer.npz` + manifest, committed through
`fedhub.journal.generations`), two kept.

Transition ids: `episode_id` (unique per explorer incarnation: it packs the explorer's uid and
the round the incarnation started), `slot` (the UAV's env slot) and `t` (the step in the
episode) identify a transition; `fedhub verify` checks that no id is logged twice.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fedhub.journal import explog, generations, rundir

__all__ = ["ExperienceStore", "LOG_NAME", "RoundLog", "load_round", "read_rounds",
           "read_rounds_damage"]

LOG_NAME = rundir.EXPERIENCE_LOG
SNAPSHOTS_KEPT = 2
SNAPSHOT_NPZ = rundir.SNAPSHOT_NPZ
#: Keys of a commit that identify the request (fencing), not its outcome: never compared.
ID_PREFIX = "id/"
_EP = "ep/"
#: The column of a `collected` record holding the |δ| its transitions were inserted with.
INSERT_TD = "insert_td_abs"


@dataclass
class RoundLog:
    """One round of a cluster's log: its transitions (`collected`) and its commit, if any."""

    round: int
    transitions: dict[str, np.ndarray]
    episodes: dict[str, np.ndarray]
    commit: dict[str, np.ndarray] | None


def _split_collected(arrays: dict[str, np.ndarray]) -> tuple[dict, dict]:
    table = {k: v for k, v in arrays.items() if not k.startswith(_EP)}
    eps = {k[len(_EP):]: v for k, v in arrays.items() if k.startswith(_EP)}
    return table, eps


def read_rounds_damage(directory: str | os.PathLike) -> tuple[list[RoundLog], list[explog.Damage]]:
    """Every round of a cluster's log in order (a re-logged round appears once: its first intact
    record of each kind counts, as the store reads it) and the damage met."""
    rounds: dict[int, RoundLog] = {}
    order: list[int] = []
    recs, damage, _torn = explog.read_log(Path(directory) / LOG_NAME)
    orphans: dict[int, dict] = {}  # commits whose collected record is damaged
    for rec in recs:
        if rec.kind == explog.COLLECTED and rec.round not in rounds:
            table, eps = _split_collected(rec.arrays)
            rounds[rec.round] = RoundLog(rec.round, table, eps, orphans.pop(rec.round, None))
            order.append(rec.round)
        elif rec.kind == explog.COMMITTED:
            if rec.round in rounds:
                if rounds[rec.round].commit is None:
                    rounds[rec.round].commit = rec.arrays
            else:
                orphans.setdefault(rec.round, rec.arrays)
    out = [rounds[t] for t in order]
    for t, commit in orphans.items():  # the round's transitions are unreadable: no table
        out.append(RoundLog(t, {}, {}, commit))
    out.sort(key=lambda r: r.round)
    return out, damage


def read_rounds(directory: str | os.PathLike) -> Iterator[RoundLog]:
    """Every round of a cluster's log in order (see `read_rounds_damage`)."""
    yield from read_rounds_damage(directory)[0]


def load_round(directory: str | os.PathLike, t: int) -> dict[str, np.ndarray]:
    """Round t of a cluster's log as one flat table: the commit's arrays (`slots`, `indices`
    [K, b], `td_abs`, `active_learners`, `explorers`) and the transitions as `tr/<column>`."""
    for r in read_rounds(directory):
        if r.round == int(t):
            return {**(r.commit or {}), **{f"tr/{k}": v for k, v in r.transitions.items()}}
    raise KeyError(f"round {t} is not in the experience log of {directory}")


def store_identity(config_digest: str, cluster: int) -> dict:
    """What a cluster's snapshots carry to be told apart: the run's config digest
    (`fedhub.config.study_digest`) and the cluster (the cluster head and `fedhub verify` agree
    through this)."""
    return {"config_digest": str(config_digest), "cluster": int(cluster)}


def snapshots_in(directory: Path) -> list[tuple[int, Path]]:
    """The snapshot folders of a cluster's directory with their rounds (from their names), oldest
    first."""
    return rundir.numbered_in(directory, rundir.SNAPSHOT_PREFIX)


def _not_ours(rnd: int, path: Path, identity: dict) -> list[str]:
    """Why a complete snapshot is not round `rnd` of the buffer `identity` names: its manifest
    says another round, or another identity (config digest, cluster)."""
    try:
        man = json.loads((path / generations.MANIFEST).read_text())
    except (OSError, ValueError):
        return ["its manifest cannot be read"]
    out = []
    if man.get("round", rnd) != rnd:
        out.append(f"its manifest says round {man.get('round')!r}, its name round {rnd}")
    for key, mine in identity.items():
        if key in man and man[key] != mine:
            out.append(f"made by another run or cluster ({key} {man[key]!r}, this one {mine!r})")
    return out


def snapshot_problems(directory: Path, identity: dict | None = None) -> list[tuple[Path, str]]:
    """Every snapshot of `directory` that does not match its manifest, or (`identity`: e.g. the
    run's config digest and the cluster) is not this buffer's: (folder, problem) pairs. The
    store skips such a snapshot on load; `fedhub verify` reports it."""
    return [(p, m) for r, p in snapshots_in(directory) if p.is_dir()
            for m in generations.check_manifest(p) or _not_ours(r, p, identity or {})]


class ExperienceStore:
    """The buffer (from `make_buffer()`) and its log in `directory` (None: nothing on disk).

    `log=False` keeps only the snapshots in `directory` (no experience log): the buffer can then
    be rebuilt only as of a round that has a snapshot (a checkpoint), not in place after a crash.
    """

    def __init__(self, make_buffer: Callable[[], object], directory: str | os.PathLike | None,
                 fsync: bool = True, log: bool = True, identity: dict | None = None):
        self.make_buffer = make_buffer
        # Written into every snapshot's manifest and checked on load (e.g. the run's config
        # digest and the cluster): a snapshot of another run or cluster is not this buffer's.
        self.identity = dict(identity or {})
        self.buffer = make_buffer()
        self.dir = Path(directory) if directory is not None else None
        self.log = bool(log) and self.dir is not None
        self.fsync = fsync
        self.last_round = -1  # last committed round applied to the buffer
        self._log: explog.ExperienceLog | None = None
        self._ahead: dict[int, RoundLog] = {}  # logged, not yet applied: rounds > last_round
        self._logged_commit: dict[str, np.ndarray] | None = None  # a re-run's commit, logged before
        self.recovered: dict = {}
        self.logged_ids: dict[int, dict[str, np.ndarray]] = {}  # round -> its commit's `id/...`

    @property
    def durable(self) -> bool:
        """Whether the buffer can be rebuilt after any round (the log is kept)."""
        return self.log

    # ---- opening and rebuilding ------------------------------------------------------------------

    def open(self) -> dict:
        """Rebuild from the directory (empty on a first start); returns what was recovered:
        `last_round`, `snapshot` (its round or None), `replayed` rounds, `pending` round or None,
        `truncated_bytes` of a torn tail."""
        if self.dir is None:
            return {"last_round": -1}
        self.dir.mkdir(parents=True, exist_ok=True)
        if not self.log:
            snap = self._load_snapshot(None)
            self.last_round = -1 if snap is None else snap
            self.recovered = {"last_round": self.last_round, "snapshot": snap}
            return self.recovered
        self._log = explog.ExperienceLog(self.dir / LOG_NAME, fsync=self.fsync)
        info = self._rebuild(None)
        info["truncated_bytes"] = self._log.truncated_bytes
        self.recovered = info
        return info

    def rewind(self, upto: int) -> dict:
        """Rebuild the buffer as it stood after round `upto` (for a re-run of round upto + 1)."""
        upto = int(upto)
        if self.log:
            return self._rebuild(upto)
        snap = self._load_snapshot(upto) if self.dir is not None else None
        if snap != upto and upto >= 0:
            raise ValueError(f"cannot rebuild the buffer as of round {upto}: there is no experience "
                             f"log (replay.log_experience is false) and no snapshot of that round")
        self.last_round = upto
        self._ahead, self._logged_commit = {}, None
        return {"last_round": upto, "snapshot": snap}

    def _rebuild(self, upto: int | None) -> dict:
        rounds, damage = read_rounds_damage(self.dir)
        dmg_commit = {d.round for d in damage if d.kind == explog.COMMITTED and d.round is not None}
        # A round is committed when its commit record is intact, or damaged (its header named
        # the round), or unreadable but followed by a later committed round.
        committed = {r.round for r in rounds if r.commit is not None} | dmg_commit
        if upto is not None:
            committed = {t for t in committed if t <= upto}
        last = max(committed) if committed else -1
        # The newest complete snapshot the rebuild may use: one after the log's last commit too,
        # when the log lost its end (cut short, or not yet on disk when the machine went down:
        # replay.log_fsync off) while the snapshot, committed whole, survived. The buffer goes
        # on from it; the log's records of those rounds are lost, and said so.
        snap = self._load_snapshot(upto)
        start = snap if snap is not None else -1
        cut = list(range(last + 1, start + 1))
        if cut:
            damage = [*damage, f"{self.dir / LOG_NAME}: rounds {cut[0]}-{cut[-1]} are missing from "
                      f"the log (cut short?) but held by {rundir.snapshot_name(start)}: the buffer "
                      f"goes on from it; the log's records of those rounds are lost"]
            last = start
        by_round = {r.round: r for r in rounds}
        replayed, lost, prio_lost = 0, [], []
        remap: np.ndarray | None = None  # logged slot -> rebuilt slot, once a round is lost
        for t in range(start + 1, last + 1):
            r = by_round.get(t)
            if r is None or not r.transitions:
                lost.append(t)
                if r is not None and r.commit is not None and "slots" in r.commit:
                    remap = self._remap(remap)
                    remap[np.asarray(r.commit["slots"], np.int64)] = -1
                continue
            slots = self._apply_collected(r)
            logged = None if r.commit is None else r.commit.get("slots")
            if remap is not None or (logged is not None and not np.array_equal(logged, slots)):
                if logged is not None and len(logged) == len(slots):
                    remap = self._remap(remap)
                    remap[np.asarray(logged, np.int64)] = slots
            if r.commit is None:
                prio_lost.append(t)
            else:
                self._apply_commit(r.commit, remap)
            replayed += 1
        self.last_round = last
        self._ahead = {r.round: r for r in rounds if r.round > last and r.transitions}
        self._logged_commit = None
        self.logged_ids = {r.round: {k: v for k, v in r.commit.items() if k.startswith(ID_PREFIX)}
                           for r in rounds if r.commit is not None}
        nxt = self._ahead.get(last + 1)
        return {"last_round": last, "snapshot": snap, "replayed": replayed,
                "pending": None if nxt is None else nxt.round,
                "logged_ahead": sorted(self._ahead), "damage": [str(d) for d in damage],
                "lost_rounds": lost, "priorities_lost": prio_lost}

    def _remap(self, remap: np.ndarray | None) -> np.ndarray:
        if remap is None:
            remap = np.arange(int(getattr(self.buffer, "capacity", 0)), dtype=np.int64)
        return remap

    def _snapshots(self) -> list[tuple[int, Path]]:
        return snapshots_in(self.dir)

    def snapshot_problems(self) -> list[str]:
        """Snapshots that do not match their manifest, or are not this buffer's (messages)."""
        return [f"{p}: {m}" for p, m in snapshot_problems(self.dir, self.identity)]

    def _load_snapshot(self, upto: int | None) -> int | None:
        """Load the newest complete snapshot of a round <= upto (None: any) into a fresh buffer;
        its round. A snapshot that fails its manifest or does not load is skipped."""
        self.buffer = self.make_buffer()
        for rnd, path in reversed(self._snapshots()):
            if (upto is not None and rnd > upto) or not path.is_dir():
                continue
            if generations.check_manifest(path) or _not_ours(rnd, path, self.identity):
                continue
            try:
                with np.load(path / SNAPSHOT_NPZ, allow_pickle=False) as z:
                    self.buffer.load_state_dict({k: z[k] for k in z.files})
                return rnd
            except Exception:  # a damaged snapshot: an older one, or the log from round 0
                self.buffer = self.make_buffer()
        return None

    # ---- applying ------------------------------------------------------------------------------

    def _apply_collected(self, r: RoundLog) -> np.ndarray:
        slots = np.zeros(0, np.int64)
        if len(r.transitions.get("action", ())):
            schema = self.buffer.schema
            slots = self.buffer.add({k: v for k, v in r.transitions.items() if k in schema},
                                    td_abs=r.transitions.get(INSERT_TD))
        if len(r.episodes.get("episode_id", ())):
            cols = {k: v for k, v in r.episodes.items() if k != "episode_id"}
            self.buffer.update_episodes(r.episodes["episode_id"], **cols)
        return slots

    def _apply_commit(self, commit: dict[str, np.ndarray], remap: np.ndarray | None = None) -> None:
        idx = commit.get("indices")
        if idx is not None and idx.size:
            td = commit["td_abs"]
            if remap is not None:  # after a lost round: slots moved, some transitions are gone
                idx = remap[np.asarray(idx, np.int64).reshape(-1)]
                td = np.asarray(td).reshape(-1)
                keep = (idx >= 0) & (idx < len(self.buffer))
                idx, td = idx[keep], td[keep]
            self.buffer.update_priorities(idx, td)

    # ---- the round protocol --------------------------------------------------------------------

    def pending(self, t: int) -> RoundLog | None:
        """Round t's transitions if they are logged but not applied yet (reuse them): the round
        after a crash, or any logged round after a rewind."""
        if int(t) == self.last_round + 1:
            return self._ahead.get(int(t))
        return None

    def logged_commit(self, t: int) -> dict[str, np.ndarray] | None:
        """Round t's commit if the log holds it and the buffer is not past it yet."""
        r = self._ahead.get(int(t))
        return None if r is None else r.commit

    def add(self, t: int, table: dict[str, np.ndarray], episodes: dict[str, np.ndarray],
            insert_td: np.ndarray | None = None) -> np.ndarray:
        """Log round t's transitions (unless they are the pending, logged ones) and apply them.
        `insert_td`: the |δ| that sets their priorities at insertion (`insert_priority: td`),
        logged with them."""
        t = int(t)
        if t != self.last_round + 1:
            raise ValueError(f"round {t} after committed round {self.last_round}: rounds run in order")
        pend = self.pending(t)
        if pend is None:
            if insert_td is not None:
                table = {**table, INSERT_TD: np.asarray(insert_td, np.float64)}
            if self._log is not None:
                self._log.append(explog.COLLECTED, t, {**table, **{_EP + k: v for k, v in episodes.items()}})
            pend = RoundLog(t, dict(table), dict(episodes), None)
            old = self._ahead.pop(t, None)  # a commit logged without readable transitions
            self._logged_commit = None if old is None else old.commit
        else:
            self._ahead.pop(t, None)
            self._logged_commit = pend.commit
        return self._apply_collected(pend)

    def commit(self, t: int, arrays: dict[str, np.ndarray]) -> bool:
        """Log round t's commit (slots, indices [K, b], td_abs [K, b], ...; `id/...` keys name
        the request), then apply the priorities. For a re-run whose commit was logged before,
        the logged one is kept and applied (the buffer stays equal to the log) and nothing is
        appended; returns whether the re-run's outcome agreed."""
        t = int(t)
        agreed = True
        commit = {k: np.asarray(v) for k, v in arrays.items()}
        if self._logged_commit is not None:
            old = self._logged_commit
            agreed = all(k in old and np.array_equal(old[k], commit[k]) for k in commit
                         if not k.startswith(ID_PREFIX))
            commit = old
        elif self._log is not None:
            self._log.append(explog.COMMITTED, t, commit)
        self._logged_commit = None
        self._apply_commit(commit)
        self.last_round = t
        self.logged_ids[t] = {k: v for k, v in commit.items() if k.startswith(ID_PREFIX)}
        return agreed

    def snapshot(self) -> Path | None:
        """Commit the buffer after `last_round` as the generation `snapshot-<round>/`
        (`buffer.npz` + manifest, through `fedhub.journal.generations`); keeps the newest
        SNAPSHOTS_KEPT."""
        if self.dir is None or self.last_round < 0:
            return None
        state = self.buffer.state_dict()

        def write(f) -> None:
            np.savez(f, **state)
        path = generations.commit_dir(self.dir / rundir.snapshot_name(self.last_round),
                                      {SNAPSHOT_NPZ: write}, thing="snapshot",
                                      extra={"round": self.last_round, **self.identity})
        for _, old in self._snapshots()[:-SNAPSHOTS_KEPT]:
            generations.remove(old)
        generations.crash_point("snapshot/prune")
        return path

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
