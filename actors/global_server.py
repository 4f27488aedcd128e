"""GlobalServer: the global model θ, round plans, the global strategy over clusters, commits.

Evaluation and κ's stage live in `fedhub.actors.evaluation`, the run's energy totals in
`fedhub.protocol.energy.EnergyTotals`; the server calls them.

One round (docs/internals.md, "One training round"): plan every cluster (scheduler),
broadcast θ_t to the cluster heads (they run in parallel), θ_{t+1} = the global strategy
(FedAvg by default) over the cluster models, target sync every `target_sync` rounds, greedy evaluation on fresh seeds every E rounds, KER/KTC every D rounds.
It returns the round's metrics rows; the driver (`fedhub.job.driver`) writes them to the run dir.

Recovery (docs/reliability.md): at the end of every round the server commits its whole state
(θ, target, the federated optimiser state if any, LEACH history, energy totals, evaluations and
the round's result) to `state/` in
the run dir, atomically and fsynced. Its constructor restores the newest complete commit (or
checkpoint), so a restarted server, or a resumed run, continues after the last committed round;
asked again for the round it committed last, it answers with the same result.
"""

from __future__ import annotations

import time

import numpy as np

from fedhub.actors.cluster_head import aggregator
from fedhub.actors.evaluation import TestEvaluation
from fedhub.actors.messages import ClusterRound, Diagnosis, RoundPlan, RoundResult
from fedhub.config import Config, section_of, study_digest
from fedhub.journal import rundir
from fedhub.protocol import rules
from fedhub.protocol.energy import EnergyTotals
from fedhub.rl import optstate
from fedhub.runtime import gather

_TAG_INIT = 0x17


class GlobalServer:
    """Holds θ and the target network; drives the cluster heads through one round per call."""

    def __init__(self, cfg: Config | dict, spec: dict, cluster_heads: list | None = None,
                 run_dir: str | None = None):
        from fedhub.protocol.scheduler import Scheduler
        from fedhub.rl import policy  # θ's initialisation without torch: the server never trains

        self.cfg = cfg = section_of(Config, cfg)
        self.spec = spec
        run, top, p = cfg.run, cfg.topology, cfg.protocol
        self.seed = run.seed
        self.rounds = run.rounds
        self.scheduler = Scheduler(top.clusters, top.uavs_per_cluster, top.explorer_uavs, p.budget,
                                   p.K, self.seed, leach_p=p.leach_p,
                                   energy_aware=p.energy_aware_leach,
                                   explorer_procs=top.explorer_procs)
        seed = int(np.random.default_rng([self.seed, _TAG_INIT]).integers(2**31))
        self.theta = policy.init_params(int(spec["obs_dim"]), int(spec["n_actions"]),
                                     cfg.dqn.hidden, seed, dueling=cfg.dqn.dueling)
        self.target = {k: v.copy() for k, v in self.theta.items()}
        # `dqn.optimizer_state: federated`: the learners' Adam state travels and is committed
        # with θ (`fedhub.rl.optstate`); None: every local update starts Adam fresh.
        self.moments = (optstate.fresh(self.theta) if cfg.dqn.optimizer_state == "federated"
                        else None)
        self.aggregator = aggregator(cfg, "global")
        self.cluster_heads: list = list(cluster_heads or [])
        self.testing = TestEvaluation(cfg)  # test success, reference controllers, κ's stage
        self.energy = EnergyTotals(top.clusters, top.uavs_per_cluster)
        self.prev_heads: list[int] | None = None
        self.completed = -1  # last completed round
        self.last_result: dict | None = None  # the RoundResult of round `completed`
        self.run_dir = run_dir
        self.restored_from: str | None = None
        # This incarnation's fencing token: cluster heads refuse calls from an older one. Wall
        # clock nanoseconds, so a later incarnation (a restart, a resume) always has a larger one.
        self.epoch = time.time_ns()
        # What made this run's state: a folder of another run or config is not restored.
        self.config_digest = rundir.identity(study_digest(self.cfg), run_dir)
        if run_dir is not None:
            src = rundir.newest_global(run_dir, self.config_digest)
            if src is not None:
                self._restore(str(src))
                self.restored_from = str(src)

    def connect(self, cluster_heads: list) -> int:
        """Wire the cluster heads' handles (built by fedhub.actors.topology)."""
        self.cluster_heads = list(cluster_heads)
        return len(self.cluster_heads)

    # ---- helpers ---------------------------------------------------------------------------

    def epsilon(self, t: int) -> float:
        from fedhub.rl import schedules

        e = self.cfg.explore
        return schedules.epsilon_at(t, e.eps_start, e.eps_end, e.eps_decay_rounds, e.eps_schedule)

    def beta(self, t: int) -> float:
        from fedhub.rl import replay

        r = self.cfg.replay
        return replay.beta_at(t, self.rounds, r.beta0, r.beta_final)

    def evaluate(self, t: int) -> dict:
        """Greedy global policy on round t's fresh seeds (never used in training)."""
        return self.testing.evaluate(t, self.theta)

    # ---- one round ---------------------------------------------------------------------------

    def run_round(self, t: int) -> dict:
        """Round t for every cluster; returns a `RoundResult` message with the metrics rows
        (formats: docs/internals.md, "Run directory"), events and diagnostics.

        Asked again for the round it committed last, it answers the same. A round that fails
        (a cluster head that could not be reached) leaves the server as it was before the round,
        so the driver can ask for it again."""
        t = int(t)
        last = self.last_result
        if last is not None and t == self.completed and last["global_row"]["round"] == t:
            return last  # a re-drive of the round committed last (a lost reply)
        if t != self.completed + 1:
            raise ValueError(f"round {t} asked, but the server's last completed round is "
                             f"{self.completed}: rounds run in order")
        before = (self.theta, self.target, rundir.finite(self.state_dict()), self.moments)
        strategy_before = self.aggregator.strategy.state_dict()
        try:
            return self._round(t)
        except BaseException:
            self._load(*before)  # θ arrays are replaced, never written in place
            self.aggregator.strategy.load_state_dict(strategy_before)  # so are a strategy's
            raise

    def _round(self, t: int) -> dict:
        t0 = time.perf_counter()
        cfg, p = self.cfg, self.cfg.protocol
        baseline = self.testing.baseline()
        residual = (self.energy.residual(float(self.spec["battery_j"]))
                    if self.scheduler.energy_aware else None)
        plans = self.scheduler.plan(t, residual_energy=residual)
        eps, beta = self.epsilon(t), self.beta(t)
        theta, target, moments = self.theta, self.target, self.moments
        timeout = cfg.runtime.call_timeout_s
        calls = [(lambda h=h, pl=pl: h.run_round.remote(RoundPlan.of(pl).to_wire(), theta, target,
                                                         eps, beta, self.epoch, moments))
                 for h, pl in zip(self.cluster_heads, plans, strict=True)]
        attempts = cfg.runtime.retry_attempts
        results = [ClusterRound.from_wire(r) for r in gather(calls, timeout, attempts)]
        events = []
        heads = [pl.cluster_head for pl in plans]
        if self.prev_heads is not None:
            for c, (old, new) in enumerate(zip(self.prev_heads, heads, strict=True)):
                if old != new:
                    events.append({"kind": "ch_rotated", "round": t, "cluster": c, "from_uav": old,
                                   "to_uav": new})
        self.prev_heads = heads
        for res in results:
            self.energy.add(res.cluster, res.energy, res.uav_energy)
            events.extend(res.events)
            events.extend({"kind": "call_retried", **r} for r in res.retries)
        learned = [res for res in results if res.model is not None]
        models = [res.model for res in learned]
        if models:
            self.theta, self.moments = self._aggregate(t, learned, events)
        if rules.is_sync_round(t, p.target_sync):
            self.target = {k: v.copy() for k, v in self.theta.items()}
        now = time.time()
        cluster_rows = [res.row(K=p.K, b=p.b, explorers=pl.explorers, t=now)
                        for pl, res in zip(plans, results, strict=True)]
        self.completed = t
        success = None
        if self.aggregator.strategy.evaluate(t, rules.is_eval_round(t, p.eval_every, self.rounds)):
            success = self.testing.test(t, self.theta)
        diags = self._diagnose(t) if rules.is_diag_round(t, p.diag_every, self.rounds) and models else []
        kers = [x.ker for x in diags if x.ker is not None and np.isfinite(x.ker)]
        ktcs = [x.ktc for x in diags if x.ktc is not None and np.isfinite(x.ktc)]
        glob = rundir.GlobalRow(
            round=t, rounds_total=self.rounds, round_time_s=time.perf_counter() - t0,
            success_rate=success, random_baseline=baseline, references=self.testing.references,
            ker=float(np.mean(kers)) if kers else None, ktc=float(np.mean(ktcs)) if ktcs else None,
            stage=self.testing.stage(t), epsilon=eps,
            energy_total=rundir.energy(self.energy.terms), t=time.time()).to_row()
        result = RoundResult(cluster_rows, glob, events, [x.row() for x in diags]).to_wire()
        self.last_result = rundir.finite(result)
        self._commit()
        return self.last_result

    def _diagnose(self, t: int) -> list[Diagnosis]:
        """KER/KTC of every cluster under θ_{t+1} at round t's stage."""
        stage, theta, target = self.testing.stage(t), self.theta, self.target
        rt = self.cfg.runtime
        calls = [(lambda h=h: h.diagnose.remote(t, theta, target, stage)) for h in self.cluster_heads]
        return [Diagnosis.from_wire(x) for x in gather(calls, rt.call_timeout_s, rt.retry_attempts)]

    def _commit(self) -> None:
        """The round's commit, a new generation of state/ made current by one rename: a restart
        continues after it. (Without the experience log the cluster heads can only go back to a
        checkpoint, so the server does too.)"""
        if self.run_dir is not None and self.cfg.replay.log_experience:
            rundir.commit_state(self.run_dir, self.theta, self.target,
                                rundir.finite(self.state_dict()),
                                strategy=self.aggregator.strategy.state_dict(),
                                moments=self.moments)

    def _aggregate(self, t: int, learned: list, events: list[dict]) -> tuple[dict, dict | None]:
        """θ_{t+1} (and the optimiser state, when federated) from the cluster models: the
        update check, then the global strategy (`aggregation.global`), each cluster weighted by
        the transitions it delivered this round (B unless it fell short); the accepted
        clusters' moments are averaged with the same weights and the step count advances by
        local_steps. θ and the state stay as they were when every model is rejected."""
        from fedhub.rl import strategies

        models = [res.model for res in learned]
        for f in rundir.read_faults(self.run_dir):  # fault injection: a Byzantine cluster
            bz = strategies.Byzantine.from_dict(f)
            for i, res in enumerate(learned):
                if bz.level == "cluster" and bz.cluster in (-1, res.cluster):
                    models[i] = strategies.corrupt(models[i], self.theta, bz.mode, bz.factor)
                    events.append({"kind": "fault_injected", "action": "byzantine", "round": t,
                                   **bz.to_dict(), "cluster": res.cluster})
        federated = self.moments is not None
        if federated and any(res.moments is None for res in learned):
            raise ValueError(f"round {t}: a cluster model came without its optimiser moments")
        out = self.aggregator.aggregate(t, self.theta, models,
                                        [res.budget_used for res in learned],
                                        names=[f"cluster {res.cluster}" for res in learned],
                                        moments=[res.moments for res in learned] if federated else None)
        for r in out.rejected:
            events.append({"kind": "update_rejected", "round": t, "level": "cluster",
                           "cluster": learned[r["index"]].cluster, "reason": r["reason"],
                           "norm": r["norm"], "threshold": r["threshold"]})
        if out.params is None:
            return self.theta, self.moments
        moments = (optstate.advanced(self.moments, out.moments, self.cfg.protocol.local_steps)
                   if federated else None)
        return out.params, moments

    # ---- checkpoints -----------------------------------------------------------------

    def state_dict(self) -> dict:
        """The server's state besides θ and the target, as JSON-ready data."""
        sched = self.scheduler.state_dict()
        return {"completed": self.completed, "config_digest": self.config_digest,
                **self.testing.state_dict(),
                **self.energy.state_dict(), "prev_heads": self.prev_heads,
                "scheduler": {**sched, "cluster_heads": np.asarray(sched["cluster_heads"]).tolist()},
                "last_result": self.last_result}

    def _save(self, directory: str) -> dict:
        """Write θ, the target and the server's state to `directory` (`rundir.write_global`:
        npz + JSON + manifest, atomic and fsynced, no pickle). Not on the wire (a path)."""
        rundir.write_global(directory, self.theta, self.target, rundir.finite(self.state_dict()),
                            strategy=self.aggregator.strategy.state_dict(), moments=self.moments)
        return {"round": self.completed}

    def checkpoint(self, t: int, wall_time_s: float, keep: int = 2) -> dict:
        """Checkpoint `checkpoints/round-<t>/` of the run dir (θ, target, the server's state and
        the driver's `wall_time_s`), committed as one generation; then `latest.json`. The folder
        comes from the run dir the server was built with: no method on the wire takes a path."""
        if self.run_dir is None:
            raise ValueError("a checkpoint needs the run dir (the server was built without one)")
        if int(t) != self.completed:
            raise ValueError(f"checkpoint of round {t} asked, the server holds round {self.completed}")
        d = rundir.write_checkpoint(self.run_dir, int(t), self.theta, self.target,
                                    rundir.finite(self.state_dict()), wall_time_s, keep,
                                    strategy=self.aggregator.strategy.state_dict(),
                                    moments=self.moments)
        return {"round": self.completed, "dir": d.name}

    def _restore(self, directory: str) -> int:
        """Load what `_save` (or a commit) wrote; returns the last completed round. Not on the
        wire (a path)."""
        self._load(*rundir.read_global(directory), self._restored_moments(directory))
        self.aggregator.strategy.load_state_dict(rundir.read_strategy_state(directory))
        return self.completed

    def _restored_moments(self, directory: str) -> dict | None:
        """The optimiser state a global-model folder holds, checked against this run's config
        (a folder written under the other `dqn.optimizer_state` cannot be continued)."""
        found = rundir.read_moments(directory) or None
        if (found is not None) != (self.moments is not None):
            raise rundir.RunDirError(
                f"{directory}: written with dqn.optimizer_state "
                f"{'federated' if found is not None else 'fresh'}, this run has "
                f"{self.cfg.dqn.optimizer_state}: continue it with the config it was written with")
        if found is not None:
            try:
                optstate.check(found, self.theta)
            except ValueError as exc:
                raise rundir.RunDirError(f"{directory}: {exc}") from None
        return found

    def _load(self, theta: dict, target: dict, state: dict, moments: dict | None) -> None:
        import copy

        state = copy.deepcopy(state)
        self.theta, self.target, self.moments = theta, target, moments
        self.completed = int(state["completed"])
        self.testing.load_state_dict(state)
        self.energy.load_state_dict(state)
        self.prev_heads = state["prev_heads"]
        sched = dict(state["scheduler"])
        sched["cluster_heads"] = np.asarray(sched["cluster_heads"], dtype=np.int64)
        self.scheduler.load_state_dict(sched)
        self.last_result = state.get("last_result")

    def status(self) -> dict:
        """The last completed round, and where the state came from (None: a fresh start)."""
        return {"completed": self.completed, "restored_from": self.restored_from,
                "epoch": self.epoch}

    def params(self) -> dict:
        return self.theta
