"""The Q-network in pure numpy: its parameters, acting with it, and its TD errors. Explorers,
the global server (θ's initialisation) and the diagnostics import this and never pay for torch.

Params follow the fedhub convention (docs/internals.md): a flat dict of float32 arrays
``l{i}.weight`` [out, in] and ``l{i}.bias`` [out], layers Linear -> ReLU -> ... -> Linear.
A dueling network (Wang et al. 2016) adds a value head ``v.weight`` [1, h] / ``v.bias`` [1] on
the last hidden layer, next to the advantage head ``l{L-1}``:
Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a'). The keys say which kind a network is.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

Params = dict[str, np.ndarray]


#: The value-head keys of a dueling network.
VALUE_HEAD = ("v.weight", "v.bias")


def is_dueling(params: Params) -> bool:
    """Whether the params carry a dueling value head (``v.weight``/``v.bias``)."""
    return VALUE_HEAD[0] in params


def n_layers(params: Params) -> int:
    """How many Linear layers of the l-chain the params describe (checks the names are
    l0..l{L}, plus the value head of a dueling network)."""
    n = sum(1 for key in params if key.startswith("l") and key.endswith(".weight"))
    expected = {f"l{i}.{part}" for i in range(n) for part in ("weight", "bias")}
    if is_dueling(params):
        expected |= set(VALUE_HEAD)
    if n == 0 or set(params) != expected:
        raise KeyError(f"params keys {sorted(params)} are not l0..l{n - 1}.weight/.bias "
                       f"(+ {'/'.join(VALUE_HEAD)} for a dueling network)")
    return n


def q_values(params: Params, obs: np.ndarray) -> np.ndarray:
    """Q(s, ·) for a batch of observations [..., obs_dim] -> float32 [..., n_actions]."""
    h = np.asarray(obs, dtype=np.float32)
    last = n_layers(params) - 1
    for i in range(last):
        h = h @ params[f"l{i}.weight"].T + params[f"l{i}.bias"]
        np.maximum(h, 0.0, out=h)
    adv = h @ params[f"l{last}.weight"].T + params[f"l{last}.bias"]
    if not is_dueling(params):
        return adv
    value = h @ params["v.weight"].T + params["v.bias"]  # [..., 1]
    return (value + (adv - adv.mean(axis=-1, keepdims=True))).astype(np.float32, copy=False)


def greedy(params: Params, obs: np.ndarray) -> np.ndarray:
    """argmax_a Q(s, a) as int64 (ties go to the lowest action)."""
    return q_values(params, obs).argmax(axis=-1).astype(np.int64)


def epsilon_greedy(params: Params, obs: np.ndarray, eps, rng: np.random.Generator) -> np.ndarray:
    """The greedy action, replaced with probability ``eps`` by a uniformly random action.

    ``eps`` is a float or one value per observation row. A random action may coincide with the
    greedy one, so the greedy action is taken with probability 1 - eps + eps / n_actions.
    """
    q = q_values(params, obs)
    actions = q.argmax(axis=-1).astype(np.int64)
    explore = rng.random(actions.shape) < np.asarray(eps)
    random_actions = rng.integers(0, q.shape[-1], size=actions.shape, dtype=np.int64)
    return np.where(explore, random_actions, actions)


def greedy_policy(params: Params) -> Callable[[np.ndarray], np.ndarray]:
    """A callable ``obs -> actions`` for evaluation (e.g. `fedhub.envs.evaluate`). Row-wise (its
    `rowwise` attribute): each row's action depends on that row alone, so an evaluator may ask
    for the rows still running only."""

    def act(obs: np.ndarray) -> np.ndarray:
        return greedy(params, obs)

    act.rowwise = True
    return act


def linear_epsilon(round: int, start: float = 1.0, end: float = 0.05, decay_rounds: int = 100) -> float:
    """ε decayed linearly from ``start`` at round 0 to ``end`` at ``decay_rounds``, then held."""
    if decay_rounds <= 0:
        return float(end)
    frac = min(max(round / decay_rounds, 0.0), 1.0)
    return float(start + frac * (end - start))


# ---- parameters and TD errors ------------------------------------------------------------------


def layer_sizes(obs_dim: int, n_actions: int, hidden) -> list[int]:
    """The widths of the l-chain: obs_dim, the hidden layers, n_actions."""
    return [int(obs_dim), *(int(h) for h in hidden), int(n_actions)]


def init_params(obs_dim: int, n_actions: int, hidden=(128, 128), seed: int = 0,
                dueling: bool = False) -> Params:
    """Fresh Q-network parameters, U(-1/√fan_in, 1/√fan_in) like torch's nn.Linear default
    (a dueling value head is drawn after the l-chain, which is the same as without it)."""
    rng = np.random.default_rng(seed)
    sizes = layer_sizes(obs_dim, n_actions, hidden)
    params: Params = {}
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        bound = 1.0 / math.sqrt(fan_in)
        params[f"l{i}.weight"] = rng.uniform(-bound, bound, (fan_out, fan_in)).astype(np.float32)
        params[f"l{i}.bias"] = rng.uniform(-bound, bound, (fan_out,)).astype(np.float32)
    if dueling:
        bound = 1.0 / math.sqrt(sizes[-2])
        params["v.weight"] = rng.uniform(-bound, bound, (1, sizes[-2])).astype(np.float32)
        params["v.bias"] = rng.uniform(-bound, bound, (1,)).astype(np.float32)
    return params


def n_params(params: Params) -> int:
    """Scalar parameter count of one network (for E_train / E_comm)."""
    return int(sum(v.size for v in params.values()))


def td_abs(theta: Params, target: Params, data: dict[str, np.ndarray], gamma: float, double_dqn: bool = True) -> np.ndarray:
    """|δ| of transitions (any leading shape) under the current networks, numpy only (diagnostics:
    the high-TD subset T_p, KER, KTC)."""
    # One matrix product per layer over all rows: numpy runs a [R, b, d] batch as R small ones
    # (b = 8: twice the time of the same rows as one [R·b, d] matrix).
    lead = np.shape(data["action"])
    flat = {c: np.asarray(data[c]).reshape(-1, *np.shape(data[c])[len(lead):])
            for c in ("obs", "next_obs", "action", "reward", "done", "discount") if c in data}
    q = q_values(theta, flat["obs"])
    action = flat["action"].astype(np.int64, copy=False)
    q_sa = np.take_along_axis(q, action[:, None], axis=-1)[:, 0]
    q_next_target = q_values(target, flat["next_obs"])
    a_star = (q_values(theta, flat["next_obs"]) if double_dqn else q_next_target).argmax(-1)
    next_v = np.take_along_axis(q_next_target, a_star[:, None], axis=-1)[:, 0]
    not_done = 1.0 - flat["done"].astype(np.float32)
    discount = flat["discount"].astype(np.float32) if "discount" in flat else np.float32(gamma)
    y = flat["reward"].astype(np.float32) + discount * not_done * next_v
    return np.abs(q_sa - y).astype(np.float32).reshape(lead)
