"""fedhub's DQN beside Stable-Baselines3's on Gymnasium CartPole-v1 (issue 21, docs/benchmarks.md
"Peer DQN").

Three contenders, the same number of environment steps, the same seeds, one run:

- **sb3**: `stable_baselines3.DQN` with RL Baselines3 Zoo's CartPole-v1 hyperparameters
  (hyperparams/dqn.yml: lr 2.3e-3, batch 64, buffer 1e5, learning_starts 1000, gamma 0.99,
  target_update_interval 10, train_freq 256, gradient_steps 128, exploration_fraction 0.16,
  exploration_final_eps 0.04, net_arch [256, 256]; 5e4 steps).
- **fedhub_peer**: 1 cluster, K = 1, the zoo's values mapped onto the round: budget B =
  train_freq x n_envs = 256 transitions per round, b = batch_size, local_steps = gradient_steps
  with a fresh minibatch per local step (`protocol.minibatches=step`, as SB3 draws one per
  gradient step; the paper's protocol trains every local step on one minibatch),
  target sync every round (SB3 syncs every 10 env steps, i.e. the target equals θ at every train
  call), ε linear over 0.16 of the rounds to 0.04, learn_starts = learning_starts, uniform
  replay of 1e5, vanilla (not double) DQN, Huber loss, gradient clip 10, the same network, and
  Adam's state kept from round to round (`dqn.optimizer_state=federated`: with one cluster and
  K = 1 the one learner's Adam runs on across the rounds, as SB3's does).
  Runs in local mode (one process, like SB3) through the whole round protocol.
- **fedhub_echfrl**: the EC-HFRL defaults of the schema (PER, double DQN, local_steps 16,
  target_sync 10, ε to 0.2, 128x128) on 4 clusters of 4 UAVs with K = 4 and the same total
  environment steps per round (B = 64 per cluster): what the federation changes.

Each final greedy policy flies the same evaluation episodes (`fedhub.envs.evaluate`, fresh
seeds) for its mean return. Torch runs with one thread for every contender.

    .venv/bin/python ops/bench/peer_dqn.py [--quick] [--steps 50000] [--seeds 0 1 2]
    .venv/bin/python ops/bench/peer_dqn.py --merge out0.txt out1.txt out2.txt  # seeds run apart
    .venv/bin/python ops/bench/peer_dqn.py --curve 10 ...   # also the learning curves, compared

With `--curve N` both contenders' greedy policies are also evaluated every N rounds (10
episodes a point; the time it takes is not counted as training time) and the curves' means
are compared too (`auc_ratio_vs_sb3`, `vs_sb3_auc_test`): a less noisy measure than the last
point alone.

Last output line: one JSON object with `return_ratio_vs_sb3` (fedhub_peer's mean final
evaluation return / SB3's) and `time_ratio_vs_sb3` (fedhub_peer's training wall time / SB3's),
plus the per-contender figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

WORLD = "gymnasium:make"
PARAMS = {"id": "CartPole-v1"}
#: RL Baselines3 Zoo, hyperparams/dqn.yml, CartPole-v1 (the tuned entry).
ZOO = dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000,
           gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128,
           exploration_fraction=0.16, exploration_final_eps=0.04, net_arch=[256, 256])


def evaluate(policy_fn, episodes: int, seed: int) -> float:
    from fedhub import envs

    return envs.evaluate(WORLD, policy_fn, episodes, seed, 1, **PARAMS)["mean_return"]


class _Curve:
    """The learning curve: the greedy policy's mean return after every `every` rounds (of
    train_freq steps), `episodes` episodes on seeds fixed per point, and the time it took (not
    training time: subtracted from the contender's wall time)."""

    def __init__(self, every: int, episodes: int, eval_seed: int):
        self.every, self.episodes, self.eval_seed = int(every), int(episodes), int(eval_seed)
        self.points: dict[int, float] = {}  # env steps -> mean return
        self.seconds = 0.0

    def due(self, steps: int) -> bool:
        return self.every > 0 and steps > 0 and steps not in self.points and \
            steps % (self.every * ZOO["train_freq"]) == 0

    def add(self, steps: int, act) -> None:
        t = time.perf_counter()
        self.points[steps] = evaluate(act, self.episodes, self.eval_seed + 7919 * steps)
        self.seconds += time.perf_counter() - t

    def result(self) -> dict:
        if not self.points:
            return {}
        pts = sorted(self.points.items())
        return {"curve": [[k, round(v, 1)] for k, v in pts],
                "auc": statistics.mean(v for _, v in pts)}


def run_sb3(steps: int, seed: int, episodes: int, eval_seed: int, curve: _Curve | None = None) -> dict:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    z = dict(ZOO)
    net_arch = z.pop("net_arch")
    model = DQN("MlpPolicy", gym.make(PARAMS["id"]), seed=seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": net_arch}, **z)

    def act(obs):
        return model.predict(obs, deterministic=True)[0]

    class Points(BaseCallback):  # a rollout starts after the train call of the one before it
        def _on_rollout_start(self) -> None:
            if curve is not None and curve.due(self.num_timesteps):
                curve.add(self.num_timesteps, act)

        def _on_step(self) -> bool:
            return True

    t = time.perf_counter()
    model.learn(total_timesteps=steps, callback=Points())
    wall = time.perf_counter() - t
    out = {"return": evaluate(act, episodes, eval_seed), "time_s": wall}
    if curve is not None:
        if curve.due(steps):
            curve.add(steps, act)
        out["time_s"] = wall - curve.seconds
        out.update(curve.result())
    return out


def peer_overrides(steps: int) -> list[str]:
    """The zoo's CartPole-v1 values on fedhub's round (see the module docstring)."""
    rounds = max(1, steps // ZOO["train_freq"])
    return [
        f"run.rounds={rounds}", f"run.checkpoint_every={rounds}",
        "topology.clusters=1", "topology.uavs_per_cluster=1", "topology.explorer_uavs=1",
        "topology.explorer_procs=1", "topology.envs_per_explorer=1", "topology.learner_procs=1",
        f"protocol.budget={ZOO['train_freq']}", "protocol.K=1", f"protocol.b={ZOO['batch_size']}",
        f"protocol.local_steps={ZOO['gradient_steps']}", "protocol.minibatches=step",
        "protocol.target_sync=1",
        f"protocol.learn_starts={ZOO['learning_starts']}",
        f"protocol.eval_every={rounds}", "protocol.eval_episodes=1", "protocol.eval_uavs=1",
        "protocol.diag_every=0",
        "replay.kind=uniform", f"replay.capacity={ZOO['buffer_size']}", "replay.log_experience=false",
        f"dqn.hidden={ZOO['net_arch']}", f"dqn.lr={ZOO['learning_rate']}", f"dqn.gamma={ZOO['gamma']}",
        "dqn.double_dqn=false", "dqn.grad_clip=10", "dqn.huber_delta=1.0",
        "dqn.optimizer_state=federated",
        "explore.eps_start=1.0", f"explore.eps_end={ZOO['exploration_final_eps']}",
        f"explore.eps_decay_rounds={max(1, round(ZOO['exploration_fraction'] * rounds))}",
    ]


def echfrl_overrides(steps: int) -> list[str]:
    """The schema's EC-HFRL defaults on 4 clusters x K = 4, the same env steps per round."""
    rounds = max(1, steps // ZOO["train_freq"])
    return [
        f"run.rounds={rounds}", f"run.checkpoint_every={rounds}",
        "topology.clusters=4", "topology.uavs_per_cluster=4", "topology.explorer_uavs=4",
        "topology.explorer_procs=1", "topology.envs_per_explorer=4", "topology.learner_procs=1",
        f"protocol.budget={ZOO['train_freq'] // 4}", "protocol.K=4",
        f"protocol.eval_every={rounds}", "protocol.eval_episodes=1", "protocol.eval_uavs=1",
        "protocol.diag_every=0", "protocol.learn_starts=256", "replay.log_experience=false",
        f"explore.eps_decay_rounds={max(1, round(0.5 * rounds))}",
    ]


def run_fedhub(overrides: list[str], seed: int, episodes: int, eval_seed: int,
               curve: _Curve | None = None) -> dict:
    from fedhub import config
    from fedhub.job import driver
    from fedhub.journal import rundir
    from fedhub.tools import policies

    extra = [f"run.checkpoint_every={curve.every}"] if curve is not None else []
    data = config.apply_overrides({"env": {"name": WORLD, "params": PARAMS},
                                   "runtime": {"mode": "local"}},
                                  [f"run.seed={seed}", *overrides, *extra])
    cfg = config.from_dict(data)
    with tempfile.TemporaryDirectory(prefix="peer-dqn-") as tmp:
        run_dir = Path(tmp) / "run"
        run_dir.mkdir()

        def points(_report=None) -> None:  # a checkpoint of round r holds θ after (r+1)·B steps
            d = rundir.latest_checkpoint(run_dir)
            steps = None if d is None else (rundir.checkpoint_round(d) + 1) * ZOO["train_freq"]
            if steps is not None and curve.due(steps):
                curve.add(steps, policies.load_policy(d).act)

        t = time.perf_counter()
        driver.train(cfg, run_dir, on_round=points if curve is not None else None)
        wall = time.perf_counter() - t
        pol = policies.load_policy(run_dir)
        out = {"return": evaluate(pol.act, episodes, eval_seed), "time_s": wall}
        if curve is not None:
            points()
            out["time_s"] = wall - curve.seconds
            out.update(curve.result())
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2048 steps, 1 seed (< 1 min unloaded)")
    ap.add_argument("--steps", type=int, default=50_000, help="environment steps per training")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per policy")
    ap.add_argument("--no-echfrl", action="store_true", help="skip the EC-HFRL-defaults contender")
    ap.add_argument("--curve", type=int, default=0, metavar="ROUNDS",
                    help="also evaluate every ROUNDS rounds (of train_freq steps) and compare the "
                         "learning curves' means (10 episodes a point; 0: off)")
    ap.add_argument("--merge", nargs="+", metavar="OUT", default=None,
                    help="combine the outputs of earlier runs (e.g. one per seed, run side by side)")
    args = ap.parse_args()
    steps, seeds = (2048, [0]) if args.quick else (args.steps, args.seeds)
    steps = (steps // ZOO["train_freq"]) * ZOO["train_freq"]  # whole rounds on every side
    def curve(e):
        return _Curve(args.curve, 10, e) if args.curve else None
    contenders = {"sb3": lambda s, e: run_sb3(steps, s, args.episodes, e, curve(e)),
                  "fedhub_peer": lambda s, e: run_fedhub(peer_overrides(steps), s, args.episodes,
                                                         e, curve(e))}
    if not args.no_echfrl:
        contenders["fedhub_echfrl"] = lambda s, e: run_fedhub(echfrl_overrides(steps), s,
                                                              args.episodes, e, curve(e))
    if args.merge:
        runs: dict[str, list[dict]] = {}
        for path in args.merge:  # the last line of each earlier output
            last = json.loads(Path(path).read_text().strip().splitlines()[-1])
            for name, rs in last["runs"].items():
                runs.setdefault(name, []).extend(rs)
        print(json.dumps(figures(runs, last["steps"], last["episodes"])))
        return 0
    from fedhub.runtime import allocator

    # One allocator for both sides: a fedhub run sets this process's (fedhub.runtime.allocator)
    # at its first start, which would leave SB3's first seed alone on glibc's defaults.
    alloc = allocator.tune()
    runs = {k: [] for k in contenders}
    for seed in seeds:  # seed-major: load on the shared machine hits every contender alike
        for name, fn in contenders.items():
            r = {"seed": seed, **fn(seed, 10_000 + seed)}
            runs[name].append(r)
            print(f"{name:14s} seed {seed}: return {r['return']:7.1f}  train {r['time_s']:6.1f} s",
                  flush=True)
    print(json.dumps({**figures(runs, steps, args.episodes), "allocator": alloc}))
    return 0


def figures(runs: dict[str, list[dict]], steps: int, episodes: int) -> dict:
    """Means over seeds and the ratios against SB3 (time: fedhub's mean wall / SB3's)."""
    runs = {name: sorted(rs, key=lambda r: r["seed"]) for name, rs in runs.items()}
    out = {"steps": steps, "episodes": episodes,
           "seeds": sorted({r["seed"] for rs in runs.values() for r in rs})}
    for name, rs in runs.items():
        out[f"{name}_return"] = statistics.mean(r["return"] for r in rs)
        out[f"{name}_returns"] = [round(r["return"], 1) for r in rs]
        out[f"{name}_time_s"] = statistics.mean(r["time_s"] for r in rs)
    sb3_ret = out["sb3_return"]
    out["return_ratio_vs_sb3"] = out["fedhub_peer_return"] / sb3_ret if sb3_ret else None
    out["time_ratio_vs_sb3"] = out["fedhub_peer_time_s"] / out["sb3_time_s"]
    # Seeds run in one process both contenders one after the other: the per-seed time ratio
    # sees the same load on both sides, the ratio of means does not when seeds run apart.
    out["time_ratio_vs_sb3_median_per_seed"] = statistics.median(
        f["time_s"] / s["time_s"] for f, s in _by_seed(runs["fedhub_peer"], runs["sb3"]))
    out["vs_sb3_test"] = compare([r["return"] for r in runs["sb3"]],
                                 [r["return"] for r in runs["fedhub_peer"]])
    if all("auc" in r for name in ("sb3", "fedhub_peer") for r in runs[name]):
        # The learning curves' means: every point of training, not only the last, so one
        # seed's late collapse or lucky end weighs less.
        out["auc_ratio_vs_sb3"] = (statistics.mean(r["auc"] for r in runs["fedhub_peer"])
                                   / statistics.mean(r["auc"] for r in runs["sb3"]))
        out["vs_sb3_auc_test"] = compare([r["auc"] for r in runs["sb3"]],
                                         [r["auc"] for r in runs["fedhub_peer"]])
    if "fedhub_echfrl_return" in out:
        out["echfrl_return_ratio_vs_sb3"] = out["fedhub_echfrl_return"] / sb3_ret if sb3_ret else None
        out["echfrl_time_ratio_vs_sb3"] = out["fedhub_echfrl_time_s"] / out["sb3_time_s"]
    out["runs"] = runs
    return out


def _by_seed(a: list[dict], b: list[dict]) -> list[tuple[dict, dict]]:
    other = {r["seed"]: r for r in b}
    return [(r, other[r["seed"]]) for r in a if r["seed"] in other]


#: The return target: fedhub's mean final return at least this share of SB3's.
TARGET = 0.95


def compare(sb3: list[float], ours: list[float], n_boot: int = 10_000, seed: int = 0) -> dict:
    """Is fedhub's mean final return ≥ TARGET × SB3's? The ratio of means with a 95 % bootstrap
    interval (seeds resampled within each contender), the verdict that interval gives (`met`:
    above the target, `missed`: below, else `inconclusive`), Welch's t-test and the Mann-Whitney
    U test of equal returns (two-sided; returns pile up at CartPole's cap of 500, so the rank test
    is the safer one), and the power Welch's test had to see a gap of (1 − TARGET) × SB3's mean."""
    import numpy as np
    from scipy import stats as st

    from fedhub.study import stats

    a, b = np.asarray(sb3, float), np.asarray(ours, float)
    out: dict = {"n_sb3": int(a.size), "n_fedhub": int(b.size), "target": TARGET}
    if a.size < 2 or b.size < 2:
        return {**out, "verdict": "inconclusive (fewer than 2 seeds a side)"}
    rng = np.random.default_rng(seed)
    ra = a[rng.integers(0, a.size, (n_boot, a.size))].mean(1)
    rb = b[rng.integers(0, b.size, (n_boot, b.size))].mean(1)
    ratio = rb / np.where(ra > 0, ra, np.nan)
    lo, hi = (float(x) for x in np.nanquantile(ratio, [0.025, 0.975]))
    out.update(ratio=float(b.mean() / a.mean()), ratio_ci95=[round(lo, 3), round(hi, 3)],
               verdict="met" if lo >= TARGET else "missed" if hi < TARGET else "inconclusive")
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = float(np.sqrt(va + vb))
    df = int((va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))) if se > 0 else a.size + b.size - 2
    out["welch_p"] = stats.t_p(float(b.mean() - a.mean()), se, max(1, df))
    out["mannwhitney_p"] = float(st.mannwhitneyu(a, b, alternative="two-sided").pvalue)
    out["power_at_5pct_gap"] = stats.power_t((1 - TARGET) * float(a.mean()), se, max(1, df))
    return out


if __name__ == "__main__":
    sys.exit(main())
