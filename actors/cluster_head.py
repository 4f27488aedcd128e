"""ClusterHead: one cluster's replay, its exact experience budget, K minibatches and FedAvg.

The process is the *role*; LEACH decides which UAV of the cluster holds it each round, and that
UAV pays the aggregation energy. Per round (docs/internals.md, "One round"):

1. ask the explorers for exactly B transitions (the plan splits B over the Explorer processes
   and says which UAV flies which env slot), verify what comes back (never more; a shortfall is
   an event), log them durably, then add them to the replay with the outcomes of the episodes
   that ended;
2. draw the K minibatches of size b in one `sample` call (indices logged → UCR);
3. split them over the Learner processes, each serving many logical learners at once;
4. log the round's commit (indices, |δ|), priorities ← |δ|; cluster model = the cluster's
   strategy (`aggregation.cluster`, FedAvg by default) over the K updates that pass the check;
   energy ledger entries.

Recovery (docs/reliability.md): the buffer is a function of the experience log
(`fedhub.journal.experience`). A restarted cluster head rebuilds it in its constructor (newest snapshot
plus the log after it) and serves the round in flight again: transitions already logged are
reused, never flown again; a round it had already committed is answered from its cache, or
re-run from the rebuilt buffer and checked against the logged commit.
"""

from __future__ import annotations

import contextlib

import numpy as np

from fedhub.actors.learner import update_data, update_sources
from fedhub.actors.messages import (
    ClusterRound,
    Collected,
    Diagnosis,
    LocalUpdates,
    RoundPlan,
    UpdateRequest,
)
from fedhub.config import Config, section_of, study_digest
from fedhub.journal import rundir
from fedhub.protocol import rules
from fedhub.protocol.rules import shares
from fedhub.rl import optstate
from fedhub.runtime import emit, gather

_TAG_SAMPLE = 0x5A
_TAG_DIAG = 0xD1


def aggregator(cfg: Config, level: str):
    """The update check and the strategy of one aggregation level (`aggregation.<level>`)."""
    from fedhub.rl import strategies

    a = cfg.aggregation
    sc = a.cluster if level == "cluster" else a.global_
    ck = a.check
    return strategies.Aggregator(strategies.make(sc.name, **sc.params()),
                                 strategies.UpdateCheck(ck.enabled, float(ck.norm_factor),
                                                        float(ck.norm_floor), ck.min_updates))


class RequestRefused(ValueError):
    """A `run_round` this cluster head refuses: stale server incarnation, stale round, or a
    different request for a round already answered."""


def request_digest(plan: dict, theta: dict, target: dict, eps: float, beta: float,
                   moments: dict | None = None) -> bytes:
    """sha256 of a whole `run_round` request: the plan, θ, the target, the optimiser state
    (when there is one), ε and β."""
    import hashlib
    import json

    h = hashlib.sha256(json.dumps(plan, sort_keys=True, default=str).encode())
    for params in (theta, target) if moments is None else (theta, target, moments):
        for k in sorted(params):
            a = np.ascontiguousarray(params[k])
            h.update(k.encode())
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.reshape(-1).view(np.uint8))  # the bytes of tobytes(), not copied
    h.update(np.asarray([eps, beta], np.float64).tobytes())
    return h.digest()


class ClusterHead:
    """The cluster-head role of cluster `cluster` (state: replay buffer, from its log)."""

    def __init__(self, cluster: int, cfg: Config | dict, spec: dict, run_dir: str | None = None,
                 explorers: list | None = None, learners: list | None = None):
        from fedhub.journal import experience
        from fedhub.protocol import energy
        from fedhub.rl import replay

        self.cluster = int(cluster)
        self.cfg = cfg = section_of(Config, cfg)
        self.spec = spec
        p, r, e = cfg.protocol, cfg.replay, cfg.energy
        self.seed = cfg.run.seed
        self.K, self.b = p.K, p.b
        self.draws = rules.draws_per_learner(p.b, p.local_steps, p.minibatches)
        meta = {k: np.dtype(v) for k, v in spec["meta"].items()}
        episode = {k: np.dtype(v) for k, v in spec["episode"].items()}
        self.n_step = cfg.dqn.n_step
        self._update_columns = sorted(set(update_sources(self.n_step).values()))  # what a draw reads
        self.schema = replay.transition_schema(int(spec["obs_dim"]), meta, episode, self.n_step)

        def make_buffer():
            return replay.make_replay(r.kind, r.capacity, self.schema, alpha=r.alpha, beta=r.beta0,
                                      eps=r.eps, insert_priority=r.insert_priority)

        store_dir = rundir.replay_dir(run_dir, self.cluster) if run_dir else None
        self.store = experience.ExperienceStore(
            make_buffer, store_dir, fsync=r.log_fsync, log=r.log_experience,
            identity=experience.store_identity(rundir.identity(study_digest(self.cfg), run_dir),
                                               self.cluster))
        info = self.store.open()
        if info.get("last_round", -1) >= 0 or info.get("pending") is not None:
            with contextlib.suppress(RuntimeError):  # no runtime system: a bare object (tests)
                emit("cluster_head_recovered", cluster=self.cluster, **info)
        self.ledger = energy.EnergyLedger(1 + self.cluster, cfg.topology.uavs_per_cluster)
        self.learning_energy = energy.LearningEnergy(energy.load_profiles(e.profiles), p.b,
                                                     p.local_steps, e.member_to_ch_m,
                                                     e.ch_to_server_m, e.train_model)
        self.run_dir = run_dir
        self.aggregator = aggregator(cfg, "cluster")
        self.explorers: list = list(explorers or [])
        self.learners: list = list(learners or [])
        self.retries: list[dict] = []
        self._last: tuple[int, dict, bytes] | None = None  # (round, reply, request digest)
        self._digest = b""
        # Fencing: the newest server incarnation seen (from the log after a restart).
        ids = self.store.logged_ids
        self.epoch_seen = max((int(v["id/epoch"]) for v in ids.values() if "id/epoch" in v),
                              default=0)
        self.refused = 0
        if info.get("damage"):
            with contextlib.suppress(RuntimeError):
                emit("log_damaged", cluster=self.cluster, damage=info["damage"],
                     lost_rounds=info.get("lost_rounds", []),
                     priorities_lost=info.get("priorities_lost", []))

    @property
    def buffer(self):
        return self.store.buffer

    def connect(self, explorers: list, learners: list) -> int:
        """Wire this cluster's Explorer and Learner handles (when not given to the constructor)."""
        if not explorers or not learners:
            raise ValueError("a cluster head needs at least one explorer and one learner")
        self.explorers, self.learners = list(explorers), list(learners)
        return len(self.explorers) + len(self.learners)

    # ---- one round ---------------------------------------------------------------------------

    def _gather(self, calls, role: str, round_: int):
        def note(i, exc):
            self.retries.append({"round": round_, "cluster": self.cluster, "role": role, "index": i,
                                 "error": type(exc).__name__})
        rtc = self.cfg.runtime
        return gather(calls, rtc.call_timeout_s, rtc.retry_attempts, note)

    def _collect(self, plan, theta: dict, eps: float) -> tuple[dict, dict, list[dict]]:
        """Exactly B transitions from the explorers (the plan's shares), with each row's UAV."""
        t = plan.round
        budgets = plan.process_budgets()
        if len(budgets) != len(self.explorers):
            raise ValueError(f"round {t}: the plan splits B over {len(budgets)} explorer "
                             f"processes, this cluster has {len(self.explorers)}")
        calls = [(lambda h=h, n=n: h.collect.remote(t, theta, eps, n))
                 for h, n in zip(self.explorers, budgets, strict=True)]
        replies = [Collected.from_wire(r) for r in self._gather(calls, "explorer", t)]
        events, tables, ends = [], [], []
        for j, (rep, n) in enumerate(zip(replies, budgets, strict=True)):
            rows = rep.transitions
            got = len(rows["action"]) if rows else 0
            if got > n:  # the budget is a ceiling: never admit more than asked
                rows = {k: v[:n] for k, v in rows.items()}
                events.append({"kind": "budget_excess", "cluster": self.cluster, "round": t,
                               "explorer": j, "asked": n, "got": got})
                got = n
            if got < n:
                events.append({"kind": "budget_shortfall", "cluster": self.cluster, "round": t,
                               "explorer": j, "asked": n, "got": got})
            if got:
                flyers = np.asarray(plan.process_explorers(j), np.int64)
                if rows["slot"].max() >= len(flyers):
                    raise ValueError(f"round {t}: explorer {j} returned env slot "
                                     f"{int(rows['slot'].max())}, the plan has {len(flyers)} UAVs")
                rows = dict(rows)
                rows["uav"] = flyers[rows["slot"]]  # E_fly goes to the UAV that flew the slot
                tables.append(rows)
            ends.append(rep.episodes)
        table = {k: np.concatenate([tb[k] for tb in tables]) for k in tables[0]} if tables else {}
        ep = {k: np.concatenate([e[k] for e in ends]) for k in ends[0]} if ends else {}
        return table, ep, events

    def run_round(self, plan: dict, theta: dict, target: dict, eps: float, beta: float,
                  epoch: int = 0, moments: dict | None = None) -> dict:
        """One EC-HFRL round of this cluster (plan: a `RoundPlan` message); returns a
        `ClusterRound` message. `epoch`: the calling server incarnation's fencing token;
        `moments`: the round's optimiser state (`dqn.optimizer_state: federated`).

        Idempotent by the whole request: asked again for the round it answered last with the
        same request (round, plan, θ, target, ε, β), it answers the same. Refused (`RequestRefused`,
        event `request_refused`): a call from an older server incarnation than one already seen,
        a different request for a round already answered or committed, and a stale round of the
        same incarnation. A newer incarnation may ask for an older round (it restored an older
        state): the round is rebuilt from the log, never collected again."""
        msg = RoundPlan.from_wire(plan)
        if (moments is not None) != (self.cfg.dqn.optimizer_state == "federated"):
            raise ValueError(f"cluster head {self.cluster}: dqn.optimizer_state is "
                             f"{self.cfg.dqn.optimizer_state}, the request "
                             f"{'carries' if moments is not None else 'lacks'} an optimiser state")
        digest = request_digest(plan, theta, target, eps, beta, moments)
        if self._last is not None and self._last[0] == msg.round == self.store.last_round \
                and self._last[2] == digest and int(epoch) >= self.epoch_seen:
            self.epoch_seen = int(epoch)
            return self._last[1]
        self._fence(msg.round, digest, int(epoch))
        try:
            return self._round(msg, theta, target, eps, beta, moments)
        except BaseException:
            # A round that failed (a learner that could not be reached) is run again from the
            # log: its logged transitions become pending again, nothing is counted twice.
            if self.store.durable:
                self.store.rewind(self.store.last_round)
            raise

    def _fence(self, t: int, digest: bytes, epoch: int) -> None:
        """Refuse (and count) a request this cluster head must not serve (see `run_round`)."""
        reason = None
        last = self.store.last_round
        if epoch < self.epoch_seen:
            reason = (f"a call from server incarnation {epoch}, older than {self.epoch_seen} "
                      f"already seen (a stale server)")
        elif t > last + 1:
            reason = f"round {t} asked, the last committed round is {last}: rounds run in order"
        elif epoch == self.epoch_seen and t <= last:
            logged = self.store.logged_ids.get(t, {}).get("id/request")
            cached = self._last is not None and self._last[0] == t
            same = (logged is not None and bytes(np.asarray(logged, np.uint8)) == digest)
            if cached or (logged is not None and not same):
                reason = f"a different request for round {t}, already answered"
            elif t < last:
                reason = f"round {t} asked again by the same server incarnation (last round {last})"
        if reason is not None:
            self.refused += 1
            with contextlib.suppress(RuntimeError):
                emit("request_refused", cluster=self.cluster, round=int(t), epoch=int(epoch),
                     reason=reason)
            raise RequestRefused(f"cluster head {self.cluster}: refused: {reason}")
        self.epoch_seen = epoch
        self._digest = digest

    def _round(self, msg, theta: dict, target: dict, eps: float, beta: float,
               moments: dict | None) -> dict:
        plan, t = msg.cluster_plan(), msg.round
        self.ledger.clear_round(t, self.cluster)
        self.retries = []
        events: list[dict] = []
        if t <= self.store.last_round:  # committed before: rebuilt from the log, re-run
            self.store.rewind(t - 1)
            self._last = None
        used, slots = self._experience(t, plan, theta, target, eps, events)
        learned = len(self.buffer) >= max(1, self.cfg.protocol.learn_starts)
        out = self._learn(t, plan, theta, target, beta, events, moments) if learned else {
            "model": None, "moments": None, "ucr": None, "td_loss": None,
            "agg_parts": {"agg_ch": 0.0, "agg_server": 0.0},
            "indices": np.zeros((0, self.draws), np.int64),
            "td_abs": np.zeros((0, self.draws), np.float32)}
        agreed = self.store.commit(t, {
            "slots": slots, "indices": out["indices"],
            "td_abs": np.asarray(out["td_abs"], np.float32),
            "active_learners": np.asarray(plan.active_learners, np.int64),
            "explorers": np.asarray(plan.explorers, np.int64),
            "id/epoch": np.asarray(self.epoch_seen, np.int64),
            "id/request": np.frombuffer(self._digest, np.uint8)})
        if not agreed:
            events.append({"kind": "rerun_mismatch", "cluster": self.cluster, "round": t})
        n_uavs = self.cfg.topology.uavs_per_cluster
        uav_energy = (self.ledger.array()[t, self.cluster].sum(-1) if t < self.ledger.shape[0]
                      else np.zeros(n_uavs))
        reply = ClusterRound(
            round=t, cluster=self.cluster, cluster_head=plan.cluster_head,
            budget=plan.budget, budget_used=int(used), buffer_size=len(self.buffer),
            active_learners=list(plan.active_learners), learned=bool(learned),
            ucr=out["ucr"], td_loss=out["td_loss"], model=out["model"],
            energy={**{k: float(v) for k, v in self.ledger.round_terms(t, self.cluster).items()},
                    **out["agg_parts"]},
            uav_energy=np.asarray(uav_energy, np.float64), events=events,
            retries=list(self.retries), moments=out["moments"]).to_wire()
        self._last = (t, reply, self._digest)
        return reply

    def _experience(self, t: int, plan, theta: dict, target: dict, eps: float,
                    events: list[dict]) -> tuple[int, np.ndarray]:
        """Round t's B new transitions into the store (the logged ones when the round is run
        again, else flown now) and their E_fly; returns (transitions used, their slots)."""
        pend = self.store.pending(t)
        if pend is not None:
            table, ep = pend.transitions, pend.episodes
            events.append({"kind": "experience_reused", "cluster": self.cluster, "round": t,
                           "transitions": int(len(table.get("action", ())))})
        else:
            table, ep, collected_events = self._collect(plan, theta, eps)
            events.extend(collected_events)
        used = len(table["action"]) if table else 0
        insert_td = None
        if pend is None and used:
            insert_td = self._insert_td(table, theta, target, t)
        slots = self.store.add(t, table, ep, insert_td=insert_td)
        # E_fly: each explorer UAV's flight energy for the transitions it delivered.
        if used:
            uavs, inv = np.unique(table["uav"], return_inverse=True)
            self.ledger.add(t, self.cluster, uavs, "fly", np.bincount(inv, weights=table["energy_fly"]))
        return used, slots

    def _learn(self, t: int, plan, theta: dict, target: dict, beta: float,
               events: list[dict], moments: dict | None = None) -> dict:
        """The K minibatches of b, the K local updates on the Learner processes (from the
        round's optimiser state, if any), the cluster model (and moments), and the learning
        energy into the ledger."""
        from fedhub.protocol import metrics
        from fedhub.rl import schedules

        learners = list(plan.active_learners)
        self.buffer.set_beta(float(beta))
        rng = np.random.default_rng([self.seed, self.cluster, t, _TAG_SAMPLE])
        p = self.cfg.protocol
        per = rules.minibatches_per_update(p.local_steps, p.minibatches)
        s = self.buffer.sample(self.b, rng, k=self.K * per, columns=self._update_columns)
        # A learner's minibatches side by side: indices, weights and columns [K, per·b, ...].
        indices, is_weights = (a.reshape(self.K, per * self.b) for a in (s.indices, s.weights))
        bounds = np.cumsum([0, *shares(self.K, min(len(self.learners), self.K))])
        d = self.cfg.dqn
        lr = schedules.lr_at(t, self.cfg.run.rounds, d.lr, d.lr_end, d.lr_schedule)
        cols = {c: v.reshape(self.K, per * self.b, *v.shape[2:])
                for c, v in update_data(s.data, self.n_step).items()}
        prox_mu = float(self.aggregator.configure_round(t).get("prox_mu", 0.0))
        calls = []
        for h, lo, hi in zip(self.learners[:len(bounds) - 1], bounds[:-1], bounds[1:], strict=True):
            data = {c: v[lo:hi] for c, v in cols.items()}
            req = UpdateRequest(theta, target, data, is_weights[lo:hi], lr, prox_mu,
                                batches=per, moments=moments).to_wire()
            calls.append(lambda h=h, req=req: h.update.remote(req))
        replies = [LocalUpdates.from_wire(r) for r in self._gather(calls, "learner", t)]
        stacked = {k: np.concatenate([r.params[k] for r in replies]) for k in theta}
        kept = None if moments is None else {
            k: np.concatenate([r.moments[k] for r in replies]) for k in optstate.moments(moments)}
        loss = np.concatenate([r.loss for r in replies])
        model, model_moments = self._aggregate(t, theta, stacked, indices, learners, events, kept)
        # Each logical learner's share of its Learner process's measured compute time.
        seconds = np.concatenate([np.full(hi - lo, r.compute_s / max(1, hi - lo))
                                  for r, lo, hi in zip(replies, bounds[:-1], bounds[1:],
                                                       strict=True)])
        agg_parts = self.learning_energy.add_round(self.ledger, t, self.cluster, learners,
                                                   plan.cluster_head, theta, seconds,
                                                   carried=optstate.moments(moments or {}))
        return {"model": model, "moments": model_moments, "ucr": float(metrics.ucr(indices)),
                "td_loss": float(np.mean(loss)), "agg_parts": agg_parts, "indices": indices,
                "td_abs": np.concatenate([r.td_abs for r in replies])}

    def _aggregate(self, t: int, theta: dict, stacked: dict, indices: np.ndarray,
                   learners: list[int], events: list[dict],
                   moments: dict | None = None) -> tuple[dict | None, dict | None]:
        """The cluster model (and the accepted learners' averaged optimiser moments, given
        theirs) from the K local updates: the update check, then the cluster's strategy
        (`aggregation.cluster`), each learner weighted by the transitions it trained on (its
        minibatch, b). Rejected updates become `update_rejected` events."""
        from fedhub.rl import strategies

        for f in rundir.read_faults(self.run_dir):  # fault injection: a Byzantine learner
            bz = strategies.Byzantine.from_dict(f)
            if bz.level == "learner" and bz.cluster in (-1, self.cluster) and bz.index < len(learners):
                bad = strategies.corrupt({k: v[bz.index] for k, v in stacked.items()}, theta,
                                         bz.mode, bz.factor)
                stacked = {k: v.copy() for k, v in stacked.items()}
                for k, v in bad.items():
                    stacked[k][bz.index] = v
                events.append({"kind": "fault_injected", "action": "byzantine", "round": t,
                               **bz.to_dict(), "cluster": self.cluster,
                               "uav": int(learners[bz.index])})
        weights = np.full(len(learners), indices.shape[1], np.float64)
        out = self.aggregator.aggregate(t, theta, stacked, weights,
                                        names=[f"cluster {self.cluster} UAV {u}" for u in learners],
                                        moments=moments)
        for r in out.rejected:
            events.append({"kind": "update_rejected", "round": t, "level": "learner",
                           "cluster": self.cluster, "uav": int(learners[r["index"]]),
                           "reason": r["reason"], "norm": r["norm"], "threshold": r["threshold"]})
        return out.params, out.moments

    def _insert_td(self, table: dict, theta: dict, target: dict, t: int):
        """|δ| of the new transitions under the round's θ (replay.insert_priority = td, PER only;
        one extra learner call per round), else None. Logged with the transitions, so a rebuilt
        buffer inserts them at the same priorities."""
        if getattr(self.buffer, "insert_priority", None) != "td":
            return None
        data = {c: np.asarray(v)[None] for c, v in update_data(table, self.n_step).items()}
        [td] = self._gather([lambda: self.learners[0].td_abs.remote(theta, target, data)], "learner", t)
        return np.asarray(td, np.float64).reshape(-1)

    # ---- diagnostics ---------------------------------------------------------------------------

    def diagnose(self, round_: int, theta: dict, target: dict, stage: str) -> dict:
        """KER and KTC at this checkpoint (a `Diagnosis`): T_p from R fresh minibatch draws
        (R·b ≥ diag_samples) scored with the current networks; κ from the env, stage-dependent."""
        from fedhub import envs
        from fedhub.protocol import metrics

        n = len(self.buffer)
        if n == 0:
            return Diagnosis(self.cluster, int(round_), stage, None, None, 0, float("nan"),
                             0.0).to_wire()
        p = self.cfg.protocol
        draws = metrics.n_pool_draws(self.b, p.diag_samples)
        rng = np.random.default_rng([self.seed, self.cluster, int(round_), _TAG_DIAG])
        s = self.buffer.sample(self.b, rng, k=draws, columns=self._update_columns)
        data = update_data(s.data, self.n_step)
        [td] = self._gather([lambda: self.learners[0].td_abs.remote(theta, target, data)], "learner",
                            int(round_))
        cols = self.buffer.rows()
        labels = envs.key_labels(self.cfg.env.name, cols, stage,
                                 world=self.cfg.env.world_options(), **self.cfg.env.params)
        k, c, size = metrics.ker_ktc(s.indices, np.asarray(td).reshape(s.indices.shape),
                                     labels.kappa, p=p.high_td_p, estimator=p.ker_estimator,
                                     resolved=labels.resolved)
        fin = [float(v) if np.isfinite(v) else None for v in (k, c)]
        return Diagnosis(self.cluster, int(round_), stage, fin[0], fin[1], size,
                         labels.fraction(), float(labels.resolved.mean())).to_wire()

    # ---- snapshots -----------------------------------------------------------------------------

    def snapshot(self) -> str | None:
        """Write the buffer as it stands after the last committed round to the cluster's replay
        dir (the generation `snapshot-<round>/`, fsynced, one rename): a restart then replays only
        the log after it. Returns its path (None without a log)."""
        path = self.store.snapshot()
        return None if path is None else str(path)

    def status(self) -> dict:
        """The last committed round and the buffer size (tests, `fedhub ps`-style checks)."""
        return {"last_round": self.store.last_round, "buffer_size": len(self.buffer),
                "durable": self.store.durable, "recovered": self.store.recovered,
                "epoch_seen": self.epoch_seen, "refused": self.refused}

    def buffer_size(self) -> int:
        return len(self.buffer)
