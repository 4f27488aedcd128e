"""GlobalServer: the global model θ, round plans, FedAvg over clusters, evaluation, diagnostics.

One round (ARCHITECTURE.md §3): plan every cluster (scheduler), broadcast θ_t to the cluster
heads (they run in parallel), θ_{t+1} = FedAvg of the cluster models, target sync every
`target_sync` rounds, greedy evaluation on fresh seeds every E rounds, KER/KTC every D rounds.
It returns the round's metrics rows; the driver (`fedhub.run`) writes them to the run dir.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from fedhub.actors.calls import gather
from fedhub.actors.messages import ClusterRound, Diagnosis, RoundResult

TERMS = ("fly", "train", "comm", "agg")
_TAG_EVAL = 0xE7
_TAG_BASELINE = 0xBA
_TAG_INIT = 0x17


class GlobalServer:
    """Holds θ and the target network; drives the cluster heads through one round per call."""

    def __init__(self, cfg: dict, spec: dict):
        from fedhub.rl import dqn
        from fedhub.scheduler import Scheduler

        self.cfg, self.spec = cfg, spec
        run, top, p = cfg["run"], cfg["topology"], cfg["protocol"]
        self.seed = int(run["seed"])
        self.rounds = int(run["rounds"])
        self.scheduler = Scheduler(int(top["clusters"]), int(top["uavs_per_cluster"]),
                                   int(top["explorer_uavs"]), int(p["budget"]), int(p["K"]), self.seed,
                                   leach_p=float(p["leach_p"]), energy_aware=bool(p["energy_aware_leach"]))
        seed = int(np.random.default_rng([self.seed, _TAG_INIT]).integers(2**31))
        self.theta = dqn.init_params(int(spec["obs_dim"]), int(spec["n_actions"]),
                                     tuple(cfg["dqn"]["hidden"]), seed,
                                     dueling=bool(cfg["dqn"].get("dueling", False)))
        self.target = {k: v.copy() for k, v in self.theta.items()}
        self.cluster_heads: list = []
        self.evals: list[tuple[int, float]] = []  # (round, test success rate)
        self.random_baseline: float | None = None
        self.energy_total = dict.fromkeys((*TERMS, "total"), 0.0)
        self.uav_energy = np.zeros((int(top["clusters"]), int(top["uavs_per_cluster"])))
        self.prev_heads: list[int] | None = None
        self.last_diag: dict | None = None
        self.completed = -1  # last completed round

    def connect(self, cluster_heads: list) -> int:
        """Wire the cluster heads' handles (built by fedhub.actors.topology)."""
        self.cluster_heads = list(cluster_heads)
        return len(self.cluster_heads)

    # ---- helpers ---------------------------------------------------------------------------

    def epsilon(self, t: int) -> float:
        from fedhub.rl import schedules

        e = self.cfg["explore"]
        return schedules.epsilon_at(t, e["eps_start"], e["eps_end"], int(e["eps_decay_rounds"]),
                                    e.get("eps_schedule", "linear"))

    def beta(self, t: int) -> float:
        from fedhub.rl import replay

        r = self.cfg["replay"]
        return replay.beta_at(t, self.rounds, r["beta0"], r["beta_final"])

    def stage(self) -> str:
        """κ's stage: discovery until the rolling test success rate (last `stage_window`
        evaluations) reaches `stage_threshold`, refinement from then on."""
        from fedhub import metrics

        p = self.cfg["protocol"]
        return metrics.detect_stage([sr for _, sr in self.evals], float(p["stage_threshold"]),
                                    int(p["stage_window"]))

    def _evaluate(self, policy_fn, seed: int) -> dict:
        from fedhub import envs

        p = self.cfg["protocol"]
        return envs.evaluate(self.cfg["env"]["name"], policy_fn, int(p["eval_episodes"]), int(seed),
                             int(p["eval_uavs"]), **self.cfg["env"]["params"])

    def baseline(self) -> float:
        """The random policy's test success rate, measured once by the same evaluator."""
        if self.random_baseline is None:
            seed = int(np.random.default_rng([self.seed, _TAG_BASELINE]).integers(2**31))
            self.random_baseline = float(self._evaluate("random", seed)["success_rate"])
        return self.random_baseline

    def evaluate(self, t: int) -> dict:
        """Greedy global policy on fresh seeds (never used in training)."""
        from fedhub.rl import policy

        seed = int(np.random.default_rng([self.seed, _TAG_EVAL, int(t)]).integers(2**31))
        return self._evaluate(policy.greedy_policy(self.theta), seed)

    # ---- one round ---------------------------------------------------------------------------

    def run_round(self, t: int) -> dict:
        """Round t for every cluster; returns a `RoundResult` message with the metrics rows
        (formats: docs/internals.md, "Run directory"), events and diagnostics."""
        from fedhub.rl import fedavg

        t0 = time.perf_counter()
        t = int(t)
        cfg, p = self.cfg, self.cfg["protocol"]
        baseline = self.baseline()
        residual = None
        if self.scheduler.energy_aware:
            # Residual energy relative to the least-used member of each cluster: a UAV that has
            # spent a full battery more than it is treated as empty.
            spent = self.uav_energy - self.uav_energy.min(axis=1, keepdims=True)
            residual = np.maximum(float(self.spec["battery_j"]) - spent, 0.0)
        plans = self.scheduler.plan(t, residual_energy=residual)
        eps, beta = self.epsilon(t), self.beta(t)
        theta, target = self.theta, self.target
        timeout = float(cfg["runtime"]["call_timeout_s"])
        calls = [(lambda h=h, pl=pl: h.run_round.remote(pl.to_dict(), theta, target, eps, beta))
                 for h, pl in zip(self.cluster_heads, plans, strict=True)]
        results = [ClusterRound.from_wire(r) for r in gather(calls, timeout, 0)]
        events = []
        heads = [pl.cluster_head for pl in plans]
        if self.prev_heads is not None:
            for c, (old, new) in enumerate(zip(self.prev_heads, heads, strict=True)):
                if old != new:
                    events.append({"kind": "ch_rotated", "round": t, "cluster": c, "from_uav": old,
                                   "to_uav": new})
        self.prev_heads = heads
        for res in results:
            e = np.asarray(res.uav_energy, np.float64)
            self.uav_energy[res.cluster, : e.size] += e
            events.extend(res.events)
            events.extend({"kind": "call_retried", **r} for r in res.retries)
        learned = [res for res in results if res.model is not None]
        models = [res.model for res in learned]
        if models:  # every cluster weighs the same: each contributed exactly B transitions
            self.theta = fedavg.fedavg(models, names=[f"cluster {res.cluster}" for res in learned])
        if (t + 1) % int(p["target_sync"]) == 0:
            self.target = {k: v.copy() for k, v in self.theta.items()}
        now = time.time()
        cluster_rows = []
        for pl, res in zip(plans, results, strict=True):
            e = res.energy
            for k in (*TERMS, "total"):
                self.energy_total[k] += float(e.get(k, 0.0))
            cluster_rows.append({
                "kind": "cluster", "round": t, "cluster": res.cluster,
                "cluster_head": res.cluster_head, "K": int(p["K"]), "b": int(p["b"]),
                "budget": res.budget, "budget_used": res.budget_used,
                "buffer_size": res.buffer_size, "ucr": res.ucr, "td_loss": res.td_loss,
                "energy": {k: float(e.get(k, 0.0)) for k in (*TERMS, "total")}, "t": now,
                "active_learners": res.active_learners, "explorers": list(pl.explorers),
            })
        self.completed = t
        last = t == self.rounds - 1
        success = None
        if (t + 1) % int(p["eval_every"]) == 0 or last:
            success = float(self.evaluate(t)["success_rate"])
            self.evals.append((t, success))
        diags = []
        ker = ktc = None
        d = int(p["diag_every"])
        if d > 0 and ((t + 1) % d == 0 or last) and models:
            stage = self.stage()
            theta, target = self.theta, self.target
            dcalls = [(lambda h=h: h.diagnose.remote(t, theta, target, stage)) for h in self.cluster_heads]
            diags = [Diagnosis.from_wire(x) for x in gather(dcalls, timeout, 0)]
            kers = [x.ker for x in diags if x.ker is not None]
            ktcs = [x.ktc for x in diags if x.ktc is not None and np.isfinite(x.ktc)]
            ker = float(np.mean(kers)) if kers else None
            ktc = float(np.mean(ktcs)) if ktcs else None
        glob = {
            "kind": "global", "round": t, "rounds_total": self.rounds,
            "round_time_s": time.perf_counter() - t0, "success_rate": success,
            "random_baseline": baseline, "ker": ker, "ktc": ktc, "stage": self.stage(),
            "epsilon": eps, "energy_total": dict(self.energy_total), "t": time.time(),
        }
        return RoundResult(cluster_rows, glob, events, [x.row() for x in diags]).to_wire()

    # ---- summary and checkpoints -----------------------------------------------------------------

    def summary(self) -> dict:
        """Figures for summary.json."""
        srs = [sr for _, sr in self.evals]
        return {"rounds": self.completed + 1, "rounds_total": self.rounds,
                "final_success_rate": srs[-1] if srs else None,
                "best_success_rate": max(srs) if srs else None,
                "random_baseline": self.random_baseline,
                "evaluations": [{"round": r, "success_rate": s} for r, s in self.evals],
                "energy_total": dict(self.energy_total)}

    def save(self, directory: str) -> dict:
        """Write θ, the target and the server's state to `directory` (npz + JSON, no pickle)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        np.savez(d / "global.npz", **{f"theta/{k}": v for k, v in self.theta.items()},
                 **{f"target/{k}": v for k, v in self.target.items()})
        sched = self.scheduler.state_dict()
        state = {"completed": self.completed, "evals": self.evals, "random_baseline": self.random_baseline,
                 "energy_total": self.energy_total, "prev_heads": self.prev_heads,
                 "uav_energy": self.uav_energy.tolist(),
                 "scheduler": {**sched, "cluster_heads": np.asarray(sched["cluster_heads"]).tolist()}}
        tmp = d / "global.json.tmp"
        tmp.write_text(json.dumps(state))
        os.replace(tmp, d / "global.json")
        return {"round": self.completed}

    def restore(self, directory: str) -> int:
        """Load what `save` wrote; returns the last completed round."""
        d = Path(directory)
        with np.load(d / "global.npz", allow_pickle=False) as z:
            self.theta = {k[6:]: z[k] for k in z.files if k.startswith("theta/")}
            self.target = {k[7:]: z[k] for k in z.files if k.startswith("target/")}
        state = json.loads((d / "global.json").read_text())
        self.completed = int(state["completed"])
        self.evals = [(int(r), float(s)) for r, s in state["evals"]]
        self.random_baseline = state["random_baseline"]
        self.energy_total = {k: float(v) for k, v in state["energy_total"].items()}
        self.prev_heads = state["prev_heads"]
        self.uav_energy = np.asarray(state["uav_energy"], dtype=np.float64)
        sched = dict(state["scheduler"])
        sched["cluster_heads"] = np.asarray(sched["cluster_heads"], dtype=np.int64)
        self.scheduler.load_state_dict(sched)
        return self.completed

    def params(self) -> dict:
        return self.theta
