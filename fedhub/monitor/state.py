"""The monitor's state model, pure: rows and events in, numbers out (no I/O, no clock)."""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fedhub.journal import rundir
from fedhub.journal.rundir import LIVE_STATES

ENERGY_TERMS = rundir.ENERGY_TERMS
ENDED_KINDS = ("run_finished", "run_stopped")
ROTATION = "ch_rotated"

# Heartbeat ages above these are shown yellow / red; a job counts as unreachable when every
# actor's heartbeat is older than STALE_AFTER_S *and* no run file changed for that long.
HEARTBEAT_WARN_S = 5.0
STALE_AFTER_S = 15.0


@dataclass
class ClusterView:
    """Latest metrics row of one cluster plus its UCR per round (a resumed run repeats rounds)."""

    cluster: Any
    row: dict[str, Any]
    ucr: dict[int, float] = field(default_factory=dict)

    @property
    def ucr_mean(self) -> float | None:
        return sum(self.ucr.values()) / len(self.ucr) if self.ucr else None


@dataclass
class Health:
    """What the monitor concludes about the job: one of waiting|running|stopping|ended|unreachable."""

    status: str
    reason: str = ""




@dataclass
class RunState:
    """Everything the view shows, built from metrics rows, events, actors.json and summary.json."""

    rounds_total: int | None = None
    rounds_done: set[int] = field(default_factory=set)
    last_round: int | None = None
    round_times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=32))
    last_global: dict[str, Any] | None = None
    success: dict[int, float] = field(default_factory=dict)  # round -> test success rate
    random_baseline: float | None = None
    energy_total: dict[str, float] | None = None  # cumulative, from the last global row
    clusters: dict[Any, ClusterView] = field(default_factory=dict)
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=500))
    event_counts: collections.Counter = field(default_factory=collections.Counter)
    n_events: int = 0  # events applied so far (the deque keeps only the newest)
    actors: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    started_t: float | None = None
    ended_t: float | None = None
    ended_kind: str | None = None
    supervisor_pid: int | None = None
    stop_requested: bool = False  # set by live_session when 'q' was pressed
    bad_lines: int = 0
    rotations: dict[int, int] = field(default_factory=dict)  # round -> CH rotations in it
    last_rotation: dict[str, Any] | None = None
    last_activity: float | None = None  # newest mtime of the run files
    run_info: dict[str, Any] = field(default_factory=dict)  # the run_started event: what runs

    # -- feeding ------------------------------------------------------------------------------

    def apply_metric(self, row: dict[str, Any]) -> None:
        kind = row.get("kind")
        t = rundir.num(row.get("t"))
        if self.started_t is None and t is not None:
            self.started_t = t
        rnd = row.get("round")
        rnd = int(rnd) if isinstance(rnd, (int, float)) else None
        if kind == "global":
            self._apply_global(row, rnd, t)
        elif kind == "cluster":
            key = row.get("cluster")
            view = self.clusters.get(key)
            if view is None:
                view = self.clusters[key] = ClusterView(key, row)
            view.row = row
            ucr = rundir.num(row.get("ucr"))
            if ucr is not None and rnd is not None:
                view.ucr[rnd] = ucr

    def _apply_global(self, row: dict[str, Any], rnd: int | None, t: float | None) -> None:
        self.last_global = row
        total = row.get("rounds_total")
        if isinstance(total, int):
            self.rounds_total = total
        if rnd is not None:
            if rnd not in self.rounds_done and t is not None:
                self.round_times.append(t)
            self.rounds_done.add(rnd)
            self.last_round = rnd if self.last_round is None else max(self.last_round, rnd)
            sr = rundir.num(row.get("success_rate"))
            if sr is not None:
                self.success[rnd] = sr
        base = rundir.num(row.get("random_baseline"))
        if base is not None:
            self.random_baseline = base
        if isinstance(row.get("energy_total"), dict):
            self.energy_total = rundir.energy(row["energy_total"])

    def apply_event(self, ev: dict[str, Any]) -> None:
        kind = str(ev.get("kind", "?"))
        self.events.append(ev)
        self.n_events += 1
        self.event_counts[kind] += 1
        t = rundir.num(ev.get("t"))
        if kind == ROTATION:
            rnd = ev.get("round")
            if isinstance(rnd, int):
                self.rotations[rnd] = self.rotations.get(rnd, 0) + 1
            self.last_rotation = ev
        elif kind == "run_started":
            if t is not None:
                self.started_t = t if self.started_t is None else min(self.started_t, t)
            pid = ev.get("supervisor_pid", ev.get("pid"))
            if isinstance(pid, int):
                self.supervisor_pid = pid
            self.run_info = ev
            self.ended_kind = self.ended_t = None  # a resumed job runs again
            self.round_times.clear()  # the rate must not span the pause before a resume
        elif kind in ENDED_KINDS:
            self.ended_kind = kind
            self.ended_t = t

    def describe(self) -> str:
        """What the run is, in one line: world, sizes, K, b, B, rounds, mode (from run_started)."""
        i = self.run_info
        parts = [str(i["world"])] if i.get("world") else []
        if i.get("clusters") is not None:
            parts.append(f"{i['clusters']} clusters × {i.get('uavs_per_cluster')} UAVs")
        if i.get("shape"):
            parts.append(str(i["shape"]))
        elif i.get("K") is not None:  # a run dir from before `shape`
            parts.append(f"K={i['K']} b={i.get('b')} B={i.get('budget')}")
        total = self.rounds_total if self.rounds_total is not None else i.get("rounds")
        if total is not None:
            parts.append(f"{total} rounds")
        if i.get("mode"):
            parts.append(f"{i['mode']} mode")
        return " · ".join(parts)

    def note(self, message: str, t: float) -> None:
        """A line from the supervisor itself into the event log (e.g. 'stopping: ...')."""
        self.apply_event({"t": t, "kind": "note", "message": message})

    def set_actors(self, actors: list[dict[str, Any]]) -> None:
        self.actors = actors

    def set_summary(self, summary: dict[str, Any] | None) -> None:
        self.summary = summary

    def reset_metrics(self) -> None:
        """Forget every metrics row (the file was rewritten); events and actors stay."""
        fresh = RunState()
        for name in ("rounds_total", "rounds_done", "last_round", "round_times", "last_global",
                     "success", "random_baseline", "energy_total", "clusters"):
            setattr(self, name, getattr(fresh, name))

    # -- derived numbers ----------------------------------------------------------------------

    @property
    def n_done(self) -> int:
        return len(self.rounds_done)

    @property
    def ended(self) -> bool:
        return self.summary is not None or self.ended_kind is not None

    def rate(self) -> float | None:
        """Rounds per second over the recent rounds (wall clock between global rows)."""
        ts = list(self.round_times)
        if len(ts) >= 2 and ts[-1] > ts[0]:
            return (len(ts) - 1) / (ts[-1] - ts[0])
        rt = rundir.num((self.last_global or {}).get("round_time_s"))
        return 1.0 / rt if rt else None

    def eta_s(self) -> float | None:
        rate = self.rate()
        if rate is None or self.rounds_total is None:
            return None
        return max(self.rounds_total - self.n_done, 0) / rate

    def success_now(self) -> float | None:
        return self.success[max(self.success)] if self.success else None

    def success_best(self) -> float | None:
        return max(self.success.values()) if self.success else None

    def current_cluster_round(self) -> int | None:
        rounds = [v.row.get("round") for v in self.clusters.values()]
        rounds = [r for r in rounds if isinstance(r, int)]
        return max(rounds) if rounds else None

    def round_energy(self) -> dict[str, float]:
        """Energy of the latest round, summed over the clusters that reported it."""
        cur = self.current_cluster_round()
        out = dict.fromkeys((*ENERGY_TERMS, "total"), 0.0)
        for v in self.clusters.values():
            if v.row.get("round") == cur:
                for k, x in rundir.energy(v.row.get("energy")).items():
                    out[k] = out.get(k, 0.0) + x  # agg_ch, agg_server too
        return out

    def heartbeat_age(self, actor: dict[str, Any], now: float) -> float | None:
        hb = rundir.num(actor.get("last_heartbeat"))
        return max(now - hb, 0.0) if hb is not None else None

    def health(self, now: float, pid_alive: Callable[[int], bool]) -> Health:
        if self.stop_requested and (self.supervisor_pid is None or pid_alive(self.supervisor_pid)):
            # Asked to stop (Ctrl-C, 'q') inside `fedhub up`, which is still at it: the round
            # finishes, the checkpoint and summary are written, then the actors are stopped.
            # All of that is STOPPING (first: stopped actors and the summary come before the end).
            return Health("stopping", "finishing the round, checkpointing, stopping actors")
        if self.ended:
            if self.summary is not None:
                return Health("ended", "summary.json written")
            return Health("ended", f"{self.ended_kind} event")
        if self.supervisor_pid is not None and not pid_alive(self.supervisor_pid):
            return Health("unreachable", f"supervisor pid {self.supervisor_pid} is gone and "
                          "the job wrote no summary.json (crashed or killed?)")
        expected = [a for a in self.actors if a.get("state") in LIVE_STATES]
        if self.actors and not expected:
            return Health("unreachable", "no actor is running and the job wrote no summary.json")
        if expected:
            pids = [a.get("pid") for a in expected if isinstance(a.get("pid"), int)]
            if pids and not any(pid_alive(p) for p in pids):
                return Health("unreachable", f"all {len(pids)} actor pids are gone "
                              "and the job wrote no summary.json")
            # Actors in the supervisor's own process (local mode) send no heartbeats.
            ages = [self.heartbeat_age(a, now) for a in expected
                    if self.supervisor_pid is None or a.get("pid") != self.supervisor_pid]
            ages = [a for a in ages if a is not None]
            quiet = self.last_activity is None or now - self.last_activity > STALE_AFTER_S
            if ages and min(ages) > STALE_AFTER_S and quiet:
                return Health("unreachable", f"no heartbeat for {min(ages):.0f}s and "
                              f"no run file changed for {STALE_AFTER_S:.0f}s")
        if not self.rounds_done and not self.clusters:
            return Health("waiting", "waiting for the first round")
        return Health("running")


