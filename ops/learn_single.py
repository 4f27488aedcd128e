"""EC-HFRL in one process, one cluster: the learning core end to end, without any actors.

Each round: explore exactly `budget` new transitions with θ (ε-greedy) -> replay (PER or uniform)
-> K minibatches of size b in one draw -> K local double-DQN updates in one batched computation
-> priorities from |δ| -> θ = FedAvg of the K -> target sync every `target_sync_rounds` rounds.
Success is measured with `fedhub.envs.evaluate` (greedy policy, fresh seeds) against the random
policy under the same evaluator. `tests/test_learns_single_process.py` runs a short version.

    .venv/bin/python ops/learn_single.py                      # 1000 rounds, PER, PD-Chem
    .venv/bin/python ops/learn_single.py --replay uniform --env sd_fire

The last output line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field

# One BLAS thread: on 2 shared cores a multi-threaded numpy forward runs ~10x slower (measured).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fedhub import envs  # noqa: E402
from fedhub.rl import dqn, nstep, policy, replay, schedules  # noqa: E402
from fedhub.rl.fedavg import fedavg  # noqa: E402


@dataclass
class SingleConfig:
    env: str = "pd_chem"
    """world name (envs.ENV_NAMES)"""
    replay: str = "per"
    """"per" or "uniform" """
    rounds: int = 1000
    """training rounds"""
    budget: int = 256
    """B: new transitions per round (fixed, independent of K)"""
    K: int = 8
    """active learners per round"""
    b: int = 64
    """minibatch size of each learner"""
    n_envs: int = 8
    """explorer instances stepped in parallel"""
    n_uavs: int = 4
    """UAVs per instance"""
    capacity: int = 50_000
    """replay capacity (FIFO)"""
    alpha: float = 0.6
    """PER priority exponent"""
    beta0: float = 0.4
    """PER IS exponent at round 0, annealed linearly to 1"""
    eps_start: float = 1.0
    """ε at round 0"""
    eps_end: float = 0.05
    """ε after the decay"""
    eps_decay_frac: float = 0.5
    """fraction of the rounds over which ε decays"""
    eps_schedule: str = "linear"
    """"linear" or "exponential" (fedhub.rl.schedules)"""
    lr_schedule: str = "constant"
    """"constant", "linear" or "cosine" from dqn.lr to lr_end"""
    lr_end: float = 1e-4
    """learning rate at the last round when annealed"""
    env_params: dict = field(default_factory=dict)
    """env parameter overrides (e.g. {"obs_kinematics": True} for SD-Fire)"""
    warmup: int = 1024
    """transitions collected before the first update"""
    eval_every: int = 50
    """evaluate the greedy policy every this many rounds (0: only at the end)"""
    eval_episodes: int = 200
    """UAV-episodes per evaluation"""
    seed: int = 0
    """run seed (env, init, sampling)"""
    dqn: dqn.DQNConfig = field(
        default_factory=lambda: dqn.DQNConfig(hidden=(64, 64), lr=1e-3, gamma=0.95, local_steps=4,
                                              grad_clip=10.0, target_sync_rounds=10)
    )


def transitions(obs, actions, step) -> dict[str, np.ndarray]:
    """The active rows of one vec-env step as a transition table (done = terminated only)."""
    a = step.active
    batch = {
        "obs": obs[a], "action": actions[a], "reward": step.reward[a], "next_obs": step.next_obs[a],
        "done": step.terminated[a], "slot": np.flatnonzero(a),
    }
    batch.update({name: step.info[name][a] for name in envs.META_COLUMNS})
    return batch


def train(cfg: SingleConfig, log=None) -> dict:
    """Run the loop; returns the final evaluation, the random baseline and per-round stats."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([cfg.seed, 7])
    vec = envs.make_vec(cfg.env, cfg.n_envs, cfg.n_uavs, seed=cfg.seed, **cfg.env_params)
    n = cfg.dqn.n_step
    schema = replay.transition_schema(vec.obs_dim, envs.META_COLUMNS, envs.EPISODE_COLUMNS, n)
    buf = replay.make_replay(cfg.replay, cfg.capacity, schema, alpha=cfg.alpha, beta=cfg.beta0)
    acc = nstep.NStepAccumulator(n, cfg.dqn.gamma, vec.n_agents) if n > 1 else None
    theta = dqn.init_params(vec.obs_dim, vec.n_actions, cfg.dqn.hidden, seed=cfg.seed, dueling=cfg.dqn.dueling)
    target = theta
    learner = dqn.BatchedLearner(vec.obs_dim, vec.n_actions, cfg.dqn)
    obs = vec.reset(seed=cfg.seed)
    pending: dict[str, list] = {}  # a round's leftover rows beyond the budget wait for the next
    decay = max(1, int(cfg.eps_decay_frac * cfg.rounds))
    history, losses = [], []
    explored = 0  # transitions handed to the replay (the budget actually spent)

    def evaluate(params):
        return envs.evaluate(cfg.env, policy.greedy_policy(params), cfg.eval_episodes,
                             seed=10_000 + cfg.seed, n_uavs=1, **cfg.env_params)

    for rnd in range(cfg.rounds):
        eps = schedules.epsilon_at(rnd, cfg.eps_start, cfg.eps_end, decay, cfg.eps_schedule)
        # ---- explore exactly B transitions (more in the warm-up round) -------------------------
        need = cfg.budget if len(buf) else max(cfg.budget, cfg.warmup)
        have = sum(len(x) for x in pending.get("action", []))
        while have < need:
            actions = policy.epsilon_greedy(theta, obs, eps, rng)
            step = vec.step(actions)
            rows = transitions(obs, actions, step)
            obs = step.obs
            if acc is not None:  # n-step targets: rows leave n - 1 env steps later, in order
                rows = acc.push(rows)
                if rows is None:
                    continue
            for name, col in rows.items():
                pending.setdefault(name, []).append(col)
            have += len(rows["action"])
        table = {name: np.concatenate(cols) for name, cols in pending.items()}
        batch = {name: col[:need] for name, col in table.items()}
        pending = {name: [col[need:]] for name, col in table.items()}
        buf.add({k: v for k, v in batch.items() if k in schema})
        explored += len(batch["action"])
        ended = batch["outcome"] != envs.Outcome.RUNNING
        buf.update_episodes(batch["episode_id"][ended], ep_outcome=batch["outcome"][ended],
                            ep_closest=batch["closest"][ended])
        # ---- K learners from θ, FedAvg -------------------------------------------------------
        buf.set_beta(replay.beta_at(rnd, cfg.rounds, cfg.beta0))
        s = buf.sample(cfg.b, rng, k=cfg.K)
        data = s.data if n <= 1 else {"obs": s.data["obs"], "action": s.data["action"],
                                      "reward": s.data["ret_n"], "next_obs": s.data["next_obs_n"],
                                      "done": s.data["done_n"], "discount": s.data["discount_n"]}
        lr = schedules.lr_at(rnd, cfg.rounds, cfg.dqn.lr, cfg.lr_end, cfg.lr_schedule)
        res = learner.update(theta, target, data, s.weights, lr)
        buf.update_priorities(s.indices, res.td_abs)
        theta = fedavg(res.params)
        if (rnd + 1) % cfg.dqn.target_sync_rounds == 0:
            target = theta
        losses.append(float(res.loss.mean()))
        if cfg.eval_every and (rnd + 1) % cfg.eval_every == 0 and rnd + 1 < cfg.rounds:
            row = {"round": rnd + 1, "epsilon": eps, "td_loss": float(np.mean(losses[-cfg.eval_every:])),
                   "success_rate": evaluate(theta)["success_rate"], "t": time.perf_counter() - t0}
            history.append(row)
            if log:
                log(row)
    final = evaluate(theta)
    random = envs.evaluate(cfg.env, "random", cfg.eval_episodes, seed=10_000 + cfg.seed, n_uavs=1,
                           **cfg.env_params)
    return {
        "env": cfg.env, "replay": cfg.replay, "rounds": cfg.rounds, "explored": explored, "transitions": len(buf),
        "success_rate": final["success_rate"], "random_success_rate": random["success_rate"],
        "final": final, "history": history, "td_loss_last": losses[-1], "elapsed_s": time.perf_counter() - t0,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="pd_chem", choices=envs.ENV_NAMES)
    p.add_argument("--replay", default="per", choices=replay.REPLAY_KINDS)
    p.add_argument("--rounds", type=int, default=1000)
    p.add_argument("--budget", type=int, default=256)
    p.add_argument("-K", type=int, default=8)
    p.add_argument("-b", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--n-step", type=int, default=1, help="n of n-step returns")
    p.add_argument("--dueling", action="store_true")
    p.add_argument("--loss", default="huber", choices=dqn.LOSSES)
    p.add_argument("--local-steps", type=int, default=4)
    p.add_argument("--lr-schedule", default="constant", choices=schedules.LR_SCHEDULES)
    p.add_argument("--eps-schedule", default="linear", choices=schedules.EPS_SCHEDULES)
    p.add_argument("--obs-kinematics", action="store_true", help="SD-Fire interception features")
    a = p.parse_args(argv)
    cfg = SingleConfig(env=a.env, replay=a.replay, rounds=a.rounds, budget=a.budget, K=a.K, b=a.b,
                       seed=a.seed, eval_every=a.eval_every, eps_schedule=a.eps_schedule,
                       lr_schedule=a.lr_schedule,
                       env_params={"obs_kinematics": True} if a.obs_kinematics else {})
    cfg.dqn.torch_threads = a.threads
    cfg.dqn.n_step, cfg.dqn.dueling, cfg.dqn.loss = a.n_step, a.dueling, a.loss
    cfg.dqn.local_steps = a.local_steps
    out = train(cfg, log=lambda row: print(json.dumps(row), flush=True))
    out["config"] = {k: v for k, v in asdict(cfg).items() if k != "dqn"} | {"dqn": asdict(cfg.dqn)}
    out.pop("history")
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
