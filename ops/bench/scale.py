"""Benchmark: 1,024 UAVs on this machine, measured against its own pure compute.

One run on configs/scale_1024.yaml (16 clusters × 64 UAVs, K = 64; evaluation, diagnostics and
the durable log switched off so every round is a plain protocol round):
- the whole topology in process mode; `round_s` = median `GlobalServer.run_round` time;
- `pss_mb_per_uav`: peak PSS (psutil `memory_full_info().pss`, shared pages counted once)
  summed over this supervisor's process tree (itself, the forkserver, every actor), ÷ UAVs,
  sampled every 0.25 s during the round after the warm-up, before the replay allocates;
- the same rounds' pure compute, replayed in this process with no messaging, built from the
  library layers directly: per cluster the env steps that yield B transitions (fedhub.envs,
  ε-greedy from fedhub.rl.policy), the replay add / K-minibatch draw / priority update
  (fedhub.rl.replay), the batched K-learner update (fedhub.rl.dqn) and the cluster FedAvg, then
  the FedAvg over clusters (fedhub.rl.fedavg). System rounds and replay rounds alternate, so both
  see the same machine load; `round_over_compute` = median of the paired ratios (target
  ≤ 1.5). On a shared box the replay's wall time includes waiting for a core, so its CPU time
  (thread time) is reported too: `round_over_compute_cpu` = round time ÷ replay CPU time, and
  `cpu_over_compute` = CPU-seconds of all processes per system round ÷ replay CPU time;
- per role CPU-seconds per round (psutil cpu_times of each actor process) and the bytes of each
  link's messages per round (fedhub's codec, the exact frames sent), for docs/scale.md.
Prints one JSON object as the last line. `--quick`: two system rounds and one replay round of
warm-up, then one measured pair; a round of this config is 7-11 s here, so that is ~70 s, the
one benchmark over a minute. `--rounds N`: N measured pairs (docs/benchmarks.md used 2).

    .venv/bin/python ops/bench/scale.py [--quick] [--config configs/scale_1024.yaml]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: one BLAS thread per process

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import psutil  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fedhub import config  # noqa: E402
from fedhub.job import driver  # noqa: E402

OVERRIDES = ["protocol.eval_every=100000", "protocol.diag_every=0", "replay.log_experience=false",
             "run.rounds=100000"]


def tree_pss() -> int:
    """PSS bytes of this process and all its descendants."""
    me = psutil.Process()
    total = 0
    for p in [me, *me.children(recursive=True)]:
        try:
            total += p.memory_full_info().pss
        except psutil.Error:
            continue
    return total


class MonitorFeed:
    """The monitor's side of the run dir, live during the rounds: each round's rows are written
    as the driver writes them, and a thread polls the run dir every 0.5 s as `fedhub up`'s
    monitor does (`fedhub.monitor.files.RunFiles` into a `RunState`); its CPU is measured."""

    def __init__(self, run_dir: Path):
        from fedhub.journal import rundir
        from fedhub.monitor.files import RunFiles
        from fedhub.monitor.state import RunState

        self.writer = rundir.JsonlWriter(run_dir / rundir.METRICS)
        self.files, self.state = RunFiles(run_dir), RunState()
        self.cpu_s, self.polls = 0.0, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def rows(self, wire) -> None:
        from fedhub.actors.messages import RoundResult

        res = RoundResult.from_wire(wire)
        for row in res.clusters:
            self.writer.write(row)
        self.writer.write(res.global_row)

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            c0 = time.thread_time()
            self.files.poll(self.state)
            self.cpu_s += time.thread_time() - c0
            self.polls += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.writer.close()


class PssSampler:
    """Peak `tree_pss` sampled in a thread every 0.25 s, or 4x a sample's own time (reading the
    smaps of 300 processes takes a while) until `stop()`, which returns the peak (bytes)."""

    def __init__(self):
        self.peak = [tree_pss()]
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pause = 0.25
        while not self._done.wait(pause):
            t0 = time.perf_counter()
            self.peak.append(tree_pss())
            pause = max(0.25, 4 * (time.perf_counter() - t0))

    def stop(self) -> int:
        self._done.set()
        self._thread.join()
        return max(self.peak)


def cpu_by_role(system) -> dict[str, float]:
    """CPU seconds (user + system) so far of the actor processes, summed by role."""
    out: dict[str, float] = {}
    for row in system.actors():
        try:
            t = psutil.Process(row["pid"]).cpu_times()
        except (psutil.Error, TypeError):
            continue
        role = row["labels"].get("role", "?")
        out[role] = out.get(role, 0.0) + t.user + t.system
    return out


def wire_bytes(obj) -> int:
    """Bytes of one message as fedhub's codec sends it (header + array frames)."""
    from fedhub.runtime import codec

    header, bufs = codec.encode(obj)
    return len(header) + sum(memoryview(b).nbytes for b in bufs)


class PureCompute:
    """The compute of one EC-HFRL round of every cluster, back to back in this process."""

    def __init__(self, cfg: config.Config, clusters: int | None = None):
        from fedhub import envs
        from fedhub.rl import dqn, replay

        c = config.to_dict(cfg)
        t, p = c["topology"], c["protocol"]
        self.K, self.b, self.B = int(p["K"]), int(p["b"]), int(p["budget"])
        self.eps = 0.5
        n_envs = int(t["envs_per_explorer"])
        per_env = int(t["explorer_uavs"]) // int(t["explorer_procs"]) // n_envs
        self.clusters = []
        for k in range(clusters or int(t["clusters"])):
            vec = envs.make_vec(c["env"]["name"], n_envs=n_envs, n_uavs=per_env, seed=k,
                                **c["env"]["params"])
            schema = replay.transition_schema(vec.obs_dim, dict(envs.META_COLUMNS),
                                              dict(envs.EPISODE_COLUMNS))
            r = c["replay"]
            buf = replay.make_replay(r["kind"], int(r["capacity"]), schema, alpha=r["alpha"],
                                     beta=r["beta0"], eps=r["eps"])
            self.clusters.append({"vec": vec, "obs": vec.reset(seed=k), "buf": buf,
                                  "rng": np.random.default_rng(k)})
        vec = self.clusters[0]["vec"]
        self.meta = dict(envs.META_COLUMNS)
        # The run's DQNConfig, filled from the run config as the Learner actor gets it.
        self.learner = dqn.BatchedLearner(vec.obs_dim, vec.n_actions, cfg.dqn)
        self.theta = dqn.init_params(vec.obs_dim, vec.n_actions, c["dqn"]["hidden"], seed=0)
        self.target = {k: v.copy() for k, v in self.theta.items()}
        self.bytes: dict[str, int] = {}

    def _collect(self, cl: dict) -> dict:
        from fedhub.rl import policy

        got, parts = 0, []
        while got < self.B:
            obs = cl["obs"]
            actions = policy.epsilon_greedy(self.theta, obs, self.eps, cl["rng"])
            st = cl["vec"].step(actions)
            act = np.asarray(st.active, bool)
            rows = {"obs": obs[act], "action": actions[act],
                    "reward": np.asarray(st.reward, np.float32)[act],
                    "next_obs": np.asarray(st.next_obs, np.float32)[act],
                    "done": np.asarray(st.terminated, bool)[act]}
            for name, dtype in self.meta.items():
                rows[name] = np.asarray(st.info[name], dtype)[act]
            cl["obs"] = st.obs
            parts.append(rows)
            got += int(act.sum())
        return {k: np.concatenate([r[k] for r in parts])[:self.B] for k in parts[0]}

    def round(self) -> dict[str, float]:
        """One round; seconds by part (env, replay, learn, agg)."""
        from fedhub.actors.learner import UPDATE_COLUMNS
        from fedhub.rl import fedavg

        sec = dict.fromkeys(("env", "replay", "learn", "agg"), 0.0)
        models = []
        for cl in self.clusters:
            t0 = time.perf_counter()
            table = self._collect(cl)
            t1 = time.perf_counter()
            cl["buf"].add(table)
            s = cl["buf"].sample(self.b, cl["rng"], k=self.K)
            data = {k: s.data[k] for k in UPDATE_COLUMNS}
            t2 = time.perf_counter()
            res = self.learner.update(self.theta, self.target, data, s.weights)
            t3 = time.perf_counter()
            cl["buf"].update_priorities(s.indices, res.td_abs)
            t4 = time.perf_counter()
            models.append(fedavg.fedavg(res.params))
            t5 = time.perf_counter()
            sec["env"] += t1 - t0
            sec["replay"] += (t2 - t1) + (t4 - t3)
            sec["learn"] += t3 - t2
            sec["agg"] += t5 - t4
            if not self.bytes:  # message sizes per link, once (they do not change per round)
                theta = self.theta
                self.bytes = {
                    "server_to_head": wire_bytes([theta, self.target]),
                    "head_to_explorer": wire_bytes([theta]),
                    "explorer_to_head": wire_bytes(table),
                    "head_to_learner": wire_bytes([theta, self.target, data, s.weights]),
                    "learner_to_head": wire_bytes([res.params, res.td_abs, res.loss]),
                    "head_to_server": wire_bytes(models[-1]),
                }
        t0 = time.perf_counter()
        self.theta = fedavg.fedavg(models)
        sec["agg"] += time.perf_counter() - t0
        return sec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 measured round pair (~70 s)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "scale_1024.yaml"))
    ap.add_argument("--learner-pool", type=int, default=0, metavar="N",
                    help="N Learner processes shared by all clusters (topology.learner_pool; "
                         "default 0: the config's per-cluster learners)")
    ap.add_argument("--rounds", type=int, help="measured round pairs (default 1 quick, 6 full)")
    ap.add_argument("--uavs", type=int, metavar="N",
                    help="N UAVs: topology.clusters = N / uavs_per_cluster on the config (default "
                         "config with --uavs: configs/scale_10k.yaml, 64 UAVs per cluster, a "
                         "learner pool of 2), e.g. --uavs 2048 or --uavs 10048")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per round (default 600)")
    ap.add_argument("--compute-clusters", type=int, metavar="C",
                    help="replay the pure compute of C clusters only and scale it by clusters / C "
                         "(the clusters' compute is independent and alike; for --uavs 10048, "
                         "where replaying all 157 costs ~90 CPU-s per round twice)")
    args = ap.parse_args()
    sized = []
    if args.uavs:
        if args.config == ap.get_default("config"):
            args.config = str(ROOT / "configs" / "scale_10k.yaml")
        per = config.load(args.config, []).topology.uavs_per_cluster
        if args.uavs % per:
            ap.error(f"--uavs {args.uavs}: must be a multiple of topology.uavs_per_cluster = {per}")
        sized = [f"topology.clusters={args.uavs // per}"]
    rounds = args.rounds or (1 if args.quick else 6)
    from fedhub import runtime as rt
    from fedhub.actors import topology

    pool = [f"topology.learner_pool={args.learner_pool}"] if args.learner_pool else []
    cfg = config.load(args.config, [*OVERRIDES, "runtime.mode=process", *pool, *sized])
    uavs = cfg.topology.clusters * cfg.topology.uavs_per_cluster
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fedhub-scale-") as d, \
            driver.init_system(Path(d), cfg) as system:
        topo = topology.build(system, cfg, None)
        startup_s = time.perf_counter() - t_start
        print(json.dumps({"phase": "started", "uavs": uavs, "startup_s": round(startup_s, 1),
                          "processes": len(system.actors())}), flush=True)  # partial figures
        gs = topo.global_server
        feed = MonitorFeed(Path(d))
        t0, pss0 = time.perf_counter(), PssSampler()
        feed.rows(rt.get(gs.run_round.remote(0), timeout=args.timeout))  # warm-up (torch's first calls)
        print(json.dumps({"phase": "round0", "round0_s": round(time.perf_counter() - t0, 1),
                          "round0_pss_mb_per_uav": round(pss0.stop() / 2**20 / uavs, 3)}),
              flush=True)
        n_procs = len(system.actors())
        # Peak memory over one more round (round 0 does not reach it yet: the Learners' working
        # sets still grow), before the replay below allocates anything in this process; the
        # CPU of this round is not counted either (it is still above the steady state).
        sampler = PssSampler()
        feed.rows(rt.get(gs.run_round.remote(1), timeout=args.timeout))
        pss = sampler.stop()
        print(json.dumps({"phase": "warm", "pss_mb_per_uav": round(pss / 2**20 / uavs, 3),
                          "pss_mb_total": round(pss / 2**20, 1),
                          "elapsed_s": round(time.perf_counter() - t_start, 1)}), flush=True)
        n_pure = min(args.compute_clusters or cfg.topology.clusters, cfg.topology.clusters)
        scale = cfg.topology.clusters / n_pure  # 1 unless --compute-clusters
        pure = PureCompute(cfg, n_pure)
        pure.round()  # warm-up
        sys_s, comp_s, comp_cpu, parts, sup_cpu = [], [], [], [], 0.0
        cpu0 = cpu_by_role(system)
        mon_cpu = 0.0
        for t in range(2, 2 + rounds):  # alternate: system round, replay round
            c0, t0, m0 = time.process_time(), time.perf_counter(), feed.cpu_s
            feed.rows(rt.get(gs.run_round.remote(t), timeout=args.timeout))
            sys_s.append(time.perf_counter() - t0)
            mon_cpu += feed.cpu_s - m0
            sup_cpu += time.process_time() - c0 - (feed.cpu_s - m0)
            cpu1 = cpu_by_role(system)  # (before the replay round: actors are idle during it)
            t0, c0 = time.perf_counter(), time.thread_time()
            parts.append({k: v * scale for k, v in pure.round().items()})
            comp_s.append((time.perf_counter() - t0) * scale)
            comp_cpu.append((time.thread_time() - c0) * scale)
        feed.close()
        monitor_rows = len(feed.state.rounds_done)
    paired = [s / c for s, c in zip(sys_s, comp_s, strict=True)]
    cpu = {k: (cpu1.get(k, 0.0) - cpu0.get(k, 0.0)) / rounds for k in cpu1}
    cpu["supervisor"] = sup_cpu / rounds  # this process minus the monitor thread
    n_clusters = cfg.topology.clusters
    result = {
        "config": os.path.relpath(args.config, ROOT), "quick": args.quick, "rounds": rounds,
        "learner_pool": cfg.topology.learner_pool or None,
        "uavs": uavs, "clusters": n_clusters, "compute_clusters_replayed": n_pure, "K": cfg.protocol.K, "processes": n_procs,
        "startup_s": round(startup_s, 1),
        "round_s": round(statistics.median(sys_s), 3),
        "compute_s": round(statistics.median(comp_s), 3),
        "round_over_compute": round(statistics.median(paired), 3),
        # The replay's own CPU time (its thread): what it takes on a free core. On a shared box
        # the replay's wall time also counts waiting for a core; its CPU time does not.
        "compute_cpu_s": round(statistics.median(comp_cpu), 3),
        "round_over_compute_cpu": round(statistics.median(
            s / c for s, c in zip(sys_s, comp_cpu, strict=True)), 3),
        # All processes' CPU per round over the replay's CPU: the overhead in CPU, which the
        # wall-clock ratio hides when the actors use both cores at once.
        "cpu_over_compute": round(sum(cpu.values()) / statistics.median(comp_cpu), 3),
        "compute_parts_s": {k: round(statistics.median(p[k] for p in parts), 3)
                            for k in parts[0]},
        "pss_mb_per_uav": round(pss / 2**20 / uavs, 3), "pss_mb_total": round(pss / 2**20, 1),
        "cpu_s_per_round_by_role": {k: round(v, 3) for k, v in sorted(cpu.items())},
        "cpu_s_per_round_per_cluster": round(
            sum(v for k, v in cpu.items() if k not in ("global_server", "supervisor"))
            / n_clusters, 3),
        "bytes_per_message": pure.bytes,
        # The supervisor's (this process's) share of all CPU per round: heartbeats, the actor
        # table, events, the calls' client side, for every actor.
        "supervisor_cpu_share": round(cpu["supervisor"] / sum(cpu.values()), 4),
        "monitor_cpu_s_per_round": round(mon_cpu / rounds, 4),
        "monitor_rounds_seen": monitor_rows,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
