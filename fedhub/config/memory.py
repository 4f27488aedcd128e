"""The memory estimate the config's last rule checks: bytes a run's size-dependent state needs."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fedhub.protocol import rules

if TYPE_CHECKING:
    from fedhub.config.schema import Config



def machine_ram() -> int:
    """Total RAM of this machine, bytes (0: unknown)."""
    try:
        import psutil

        return int(psutil.virtual_memory().total)
    except Exception:  # noqa: BLE001 - no estimate is better than a refused run
        return 0


def gb(n: float) -> str:
    """Bytes as GB (or MB below 128 MB), for messages."""
    return f"{n / 2**30:.2f} GB" if n >= 2**27 else f"{n / 2**20:.1f} MB"


def estimate_memory(cfg: Config, obs_dim: int | None = None, n_actions: int | None = None) -> dict:
    """Bytes the run's size-dependent state needs (an estimate; the interpreter, torch and the
    env code are not counted): replay per cluster, networks over all actors, evaluation."""
    if obs_dim is None or n_actions is None:
        from fedhub.envs import registry

        sp = registry.spec(cfg.env.name, cfg.env.params, cfg.env.world_options())
        obs_dim, n_actions = sp.obs_dim, sp.n_actions
    t, p = cfg.topology, cfg.protocol
    # A stored transition: obs and next_obs (float32), action, reward, done, ~12 metadata and
    # episode columns (≤ 8 bytes each); PER adds its sum and min trees (2 x 8 bytes per leaf, x2).
    row = 8 * obs_dim + 8 + 4 + 1 + 12 * 8 + (32 if cfg.replay.kind == "per" else 0)
    # x2: a checkpoint copies the buffer's arrays while it is written.
    replay = 2 * cfg.replay.capacity * row
    sizes = [obs_dim, *cfg.dqn.hidden, n_actions]
    n_params = sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))
    pb = 4 * n_params
    per_cluster = min(t.learner_pool, p.K) if t.learner_pool else t.learner_procs
    k_per_learner = rules.max_share(p.K, per_cluster)
    widest = max(sizes)
    draws = rules.draws_per_learner(p.b, p.local_steps, p.minibatches)  # rows per learner
    learner = (6 * k_per_learner * pb                       # θ, grads, Adam m, v, stacked out, target
               + 4 * k_per_learner * draws * widest * (len(sizes) + 2))   # activations
    head = (3 + p.K) * pb + p.K * draws * row + p.diag_samples * row
    server = (2 + t.clusters) * pb
    n_learners = t.learner_pool or t.clusters * t.learner_procs
    networks = t.clusters * head + n_learners * learner + server
    # An evaluation steps eval_episodes x eval_uavs UAVs at once (and, in a built-in world, the
    # collision pairs of every episode: quadratic in eval_uavs).
    from fedhub import envs
    from fedhub.envs import core

    evaluation = core.flight_bytes(p.eval_episodes, p.eval_uavs, obs_dim,
                                   pairs=envs.is_builtin(cfg.env.name))
    total = t.clusters * replay + networks + evaluation
    return {"total": int(total), "replay_per_cluster": int(replay), "networks": int(networks),
            "evaluation": int(evaluation), "n_params": int(n_params)}
