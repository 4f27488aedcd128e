"""ClusterHead: one cluster's replay, its exact experience budget, K minibatches and FedAvg.

The process is the *role*; LEACH decides which UAV of the cluster holds it each round, and that
UAV pays the aggregation energy. Per round (ARCHITECTURE.md §3):

1. ask the explorers for exactly B transitions (split over the Explorer processes), verify the
   count (never more; a shortfall is reported), write them to the replay with the outcomes of
   the episodes that ended, and to the durable log `replay/c<c>/round-<t>.npz`;
2. draw the K minibatches of size b in one `sample` call (indices logged → UCR);
3. split them over the Learner processes, each serving many logical learners at once;
4. priorities ← the returned |δ|; cluster model = FedAvg of the K; energy ledger entries.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fedhub.actors.calls import gather
from fedhub.actors.learner import update_data
from fedhub.actors.messages import ClusterRound, Collected, Diagnosis, LocalUpdates

_TAG_SAMPLE = 0x5A
_TAG_DIAG = 0xD1


def _savez_atomic(path: Path, arrays: dict) -> None:
    """Compressed .npz written under a temporary name, then renamed: readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def split(n: int, parts: int) -> list[int]:
    """n split into `parts` near-equal shares that sum to n (larger shares first)."""
    base, extra = divmod(int(n), int(parts))
    return [base + (1 if i < extra else 0) for i in range(int(parts))]


class ClusterHead:
    """The cluster-head role of cluster `cluster` (state: replay buffer and energy ledger)."""

    def __init__(self, cluster: int, cfg: dict, spec: dict, run_dir: str | None = None):
        from fedhub import energy
        from fedhub.rl import replay

        self.cluster = int(cluster)
        self.cfg = cfg
        self.spec = spec
        self.run_dir = run_dir
        p, r = cfg["protocol"], cfg["replay"]
        self.seed = int(cfg["run"]["seed"])
        self.K, self.b, self.budget = int(p["K"]), int(p["b"]), int(p["budget"])
        meta = {k: np.dtype(v) for k, v in spec["meta"].items()}
        episode = {k: np.dtype(v) for k, v in spec["episode"].items()}
        self.n_step = int(cfg["dqn"].get("n_step", 1))
        self.schema = replay.transition_schema(int(spec["obs_dim"]), meta, episode, self.n_step)
        self.buffer = replay.make_replay(r["kind"], int(r["capacity"]), self.schema,
                                         alpha=r["alpha"], beta=r["beta0"], eps=r["eps"])
        self.ledger = energy.EnergyLedger(1 + self.cluster, int(cfg["topology"]["uavs_per_cluster"]))
        self.energy_model = EnergyModel(cfg)
        self.explorers: list = []
        self.learners: list = []
        self.log_dir = None
        if run_dir is not None and r.get("log_experience", True):
            self.log_dir = Path(run_dir) / "replay" / f"c{self.cluster}"
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.retries: list[dict] = []

    def connect(self, explorers: list, learners: list) -> int:
        """Wire this cluster's Explorer and Learner handles (built by fedhub.actors.topology)."""
        if not explorers or not learners:
            raise ValueError("a cluster head needs at least one explorer and one learner")
        self.explorers, self.learners = list(explorers), list(learners)
        return len(self.explorers) + len(self.learners)

    # ---- one round ---------------------------------------------------------------------------

    def _timeout(self) -> float:
        return float(self.cfg["runtime"]["call_timeout_s"])

    def _gather(self, calls, role: str, round_: int):
        def note(i, exc):
            self.retries.append({"round": round_, "cluster": self.cluster, "role": role, "index": i,
                                 "error": type(exc).__name__})
        return gather(calls, self._timeout(), int(self.cfg["runtime"]["retry_attempts"]), note)

    def _collect(self, plan: dict, theta: dict, eps: float) -> tuple[dict, dict, list[dict]]:
        """Exactly B transitions from the explorers, with the UAV id of each row."""
        t = int(plan["round"])
        shares = split(plan["budget"], len(self.explorers))
        calls = [(lambda h=h, n=n: h.collect.remote(t, theta, eps, n))
                 for h, n in zip(self.explorers, shares, strict=True)]
        replies = [Collected.from_wire(r) for r in self._gather(calls, "explorer", t)]
        events, tables, ends = [], [], []
        per_proc = len(plan["explorers"]) // len(self.explorers)
        for j, (rep, n) in enumerate(zip(replies, shares, strict=True)):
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
                # The plan names which UAVs explore this round; explorer j's env slots are flown
                # by plan.explorers[j*per_proc:(j+1)*per_proc], in order (E_fly goes to them).
                uav_of_slot = np.asarray(plan["explorers"][j * per_proc:(j + 1) * per_proc], np.int64)
                rows = dict(rows)
                rows["uav"] = uav_of_slot[rows["slot"] % len(uav_of_slot)]
                tables.append(rows)
            ends.append(rep.episodes)
        table = {k: np.concatenate([tb[k] for tb in tables]) for k in tables[0]} if tables else {}
        ep = {k: np.concatenate([e[k] for e in ends]) for k in ends[0]} if ends else {}
        return table, ep, events

    def run_round(self, plan: dict, theta: dict, target: dict, eps: float, beta: float) -> dict:
        """One EC-HFRL round of this cluster (plan: `scheduler.ClusterPlan.to_dict()`); returns a
        `ClusterRound` message."""
        from fedhub import metrics
        from fedhub.rl import fedavg, schedules

        t = int(plan["round"])
        self.retries = []
        table, ep, events = self._collect(plan, theta, eps)
        used = len(table["action"]) if table else 0
        slots = np.zeros(0, np.int64)
        if used:
            slots = self.buffer.add({k: table[k] for k in self.schema if k in table})
        if len(ep.get("episode_id", ())):
            self.buffer.update_episodes(ep["episode_id"], ep_outcome=ep["ep_outcome"],
                                        ep_closest=ep["ep_closest"])
        # E_fly: each explorer UAV's flight energy for the transitions it delivered.
        if used:
            uavs, inv = np.unique(table["uav"], return_inverse=True)
            self.ledger.add(t, self.cluster, uavs, "fly", np.bincount(inv, weights=table["energy_fly"]))

        learned = len(self.buffer) >= max(1, int(self.cfg["protocol"]["learn_starts"]))
        model = ucr = td_loss = indices = None
        if learned:
            learners = list(plan["active_learners"])
            if len(learners) != self.K or len(set(learners)) != self.K:
                raise ValueError(f"round {t}: plan has {len(learners)} learners "
                                 f"({len(set(learners))} distinct), K = {self.K}")
            self.buffer.set_beta(float(beta))
            rng = np.random.default_rng([self.seed, self.cluster, t, _TAG_SAMPLE])
            s = self.buffer.sample(self.b, rng, k=self.K)
            indices = s.indices
            shares = split(self.K, min(len(self.learners), self.K))
            bounds = np.cumsum([0, *shares])
            d = self.cfg["dqn"]
            lr = schedules.lr_at(t, int(self.cfg["run"]["rounds"]), d["lr"], d.get("lr_end", d["lr"]),
                                 d.get("lr_schedule", "constant"))
            cols = update_data(s.data, self.n_step)
            calls = []
            for h, lo, hi in zip(self.learners[:len(shares)], bounds[:-1], bounds[1:], strict=True):
                data = {c: v[lo:hi] for c, v in cols.items()}
                w = s.weights[lo:hi]
                calls.append(lambda h=h, data=data, w=w: h.update.remote(theta, target, data, w, lr))
            replies = [LocalUpdates.from_wire(r) for r in self._gather(calls, "learner", t)]
            stacked = {k: np.concatenate([r.params[k] for r in replies]) for k in theta}
            td_abs = np.concatenate([r.td_abs for r in replies])
            loss = np.concatenate([r.loss for r in replies])
            self.buffer.update_priorities(s.indices, td_abs)
            model = fedavg.fedavg(stacked, names=[f"cluster {self.cluster} UAV {u}" for u in learners])
            ucr, td_loss = float(metrics.ucr(s.indices)), float(np.mean(loss))
            self.energy_model.learning_round(self.ledger, t, self.cluster, learners,
                                             int(plan["cluster_head"]), theta)
        if self.log_dir is not None:
            self._log(t, plan, table, slots, indices)
        n_uavs = int(self.cfg["topology"]["uavs_per_cluster"])
        uav_energy = (self.ledger.array()[t, self.cluster].sum(-1) if t < self.ledger.shape[0]
                      else np.zeros(n_uavs))
        return ClusterRound(
            round=t, cluster=self.cluster, cluster_head=int(plan["cluster_head"]),
            budget=int(plan["budget"]), budget_used=int(used), buffer_size=len(self.buffer),
            active_learners=[int(u) for u in plan["active_learners"]], learned=bool(learned),
            ucr=ucr, td_loss=td_loss, model=model,
            energy={k: float(v) for k, v in self.ledger.round_terms(t, self.cluster).items()},
            uav_energy=np.asarray(uav_energy, np.float64), events=events,
            retries=list(self.retries)).to_wire()

    def _log(self, t: int, plan: dict, table: dict, slots: np.ndarray, indices) -> None:
        """Durable experience log: this round's new transitions, their buffer slots and the K
        minibatches' indices (UCR can be recomputed from it)."""
        arrays = {"slots": slots, "active_learners": np.asarray(plan["active_learners"], np.int64),
                  "explorers": np.asarray(plan["explorers"], np.int64),
                  "indices": indices if indices is not None else np.zeros((0, self.b), np.int64)}
        for k, v in (table or {}).items():
            arrays[f"tr/{k}"] = v
        _savez_atomic(self.log_dir / f"round-{t:06d}.npz", arrays)

    # ---- diagnostics ---------------------------------------------------------------------------

    def diagnose(self, round_: int, theta: dict, target: dict, stage: str) -> dict:
        """KER and KTC at this checkpoint (a `Diagnosis`): T_p from R fresh minibatch draws
        (R·b ≥ diag_samples) scored with the current networks; κ from the env, stage-dependent."""
        from fedhub import envs, metrics

        n = len(self.buffer)
        if n == 0:
            return Diagnosis(self.cluster, int(round_), stage, None, None, 0, 0.0).to_wire()
        p = self.cfg["protocol"]
        draws = metrics.n_pool_draws(self.b, int(p["diag_samples"]))
        rng = np.random.default_rng([self.seed, self.cluster, int(round_), _TAG_DIAG])
        s = self.buffer.sample(self.b, rng, k=draws)
        data = update_data(s.data, self.n_step)
        [td] = self._gather([lambda: self.learners[0].td_abs.remote(theta, target, data)], "learner",
                            int(round_))
        subset, td_sub = metrics.high_td_subset(s.indices, td, p=float(p["high_td_p"]), return_td=True)
        cols = self.buffer.gather(np.arange(n))
        kappa_all = np.asarray(envs.key_indicator(self.cfg["env"]["name"], cols, stage), bool)
        kappa_sub = kappa_all[np.asarray(subset, np.int64)]
        return Diagnosis(self.cluster, int(round_), stage, float(metrics.ker(kappa_sub, kappa_all)),
                         float(metrics.ktc(kappa_sub, td_sub)), int(len(subset)),
                         float(kappa_all.mean())).to_wire()

    # ---- checkpoints -----------------------------------------------------------------------------

    def save(self, path: str) -> str:
        """Write the replay buffer (numpy arrays only, no pickle) to `path` (.npz)."""
        _savez_atomic(Path(path), self.buffer.state_dict())
        return path

    def restore(self, path: str) -> int:
        """Load the replay buffer saved by `save`; returns its size."""
        with np.load(path, allow_pickle=False) as z:
            self.buffer.load_state_dict({k: z[k] for k in z.files})
        return len(self.buffer)

    def buffer_size(self) -> int:
        return len(self.buffer)


class EnergyModel:
    """The learning-side energy terms of one cluster round (E_train, E_comm, E_agg), post hoc."""

    def __init__(self, cfg: dict):
        from fedhub import energy

        e, p = cfg["energy"], cfg["protocol"]
        self.energy = energy
        self.profiles = energy.load_profiles(e["profiles"])
        self.b, self.local_steps = int(p["b"]), int(p["local_steps"])
        self.d_member, self.d_server = float(e["member_to_ch_m"]), float(e["ch_to_server_m"])

    def learning_round(self, ledger, t: int, cluster: int, learners: list[int], ch: int,
                       theta: dict) -> None:
        """E_train and E_comm for each active learner, E_agg for the CH UAV."""
        en, compute, radio = self.energy, self.profiles.compute, self.profiles.radio
        n_params = int(sum(v.size for v in theta.values()))
        n_bytes = int(sum(v.nbytes for v in theta.values()))
        learners = np.asarray(learners, np.int64)
        ledger.add(t, cluster, learners, "train",
                   en.train_energy(n_params, self.b, self.local_steps, compute))
        # Each active learner sends its local model to the CH and receives the broadcast.
        ledger.add(t, cluster, learners, "comm", en.comm_energy(n_bytes, self.d_member, radio))
        # The CH UAV receives the K uploads, averages them, broadcasts once, and exchanges the
        # cluster model with the global server (up and down).
        agg = en.agg_energy(len(learners), n_params, compute, radio=radio,
                            distances_m=np.full(len(learners), self.d_member), n_bytes=n_bytes)
        agg += en.comm_energy(n_bytes, self.d_server, radio)
        ledger.add(t, cluster, [int(ch)], "agg", agg)
