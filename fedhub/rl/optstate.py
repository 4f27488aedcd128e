"""The local optimiser's state from round to round (`dqn.optimizer_state`), pure numpy.

``fresh`` (the default, the paper's protocol): every local update starts Adam from zero
moments; a local update is a short run from θ_t and a logical learner keeps nothing between the
rounds it is drawn in.

``federated``: Adam's moments travel with θ. Every learner of a round starts from the same
moments (m, v and the step count), the cluster head averages its accepted learners' final
moments with the weights its strategy gives their models, the global server averages the
clusters' the same way (moment averaging, as local adaptive federated optimisers do: Wang et
al., "Local Adaptivity in Federated Learning", 2021), and the step count advances by
local_steps in every round in which some cluster learned. With one cluster and K = 1 this is
one Adam run across the whole training, as a centralised DQN keeps it (SB3's, for example).
The state is committed with θ every round, so a restart continues it exactly.

A state is flat Params: ``m/<name>`` and ``v/<name>`` for every parameter name of θ, float32,
and ``step`` (0-d int64): the number of local steps the moments have seen.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

Params = dict[str, np.ndarray]

KINDS = ("fresh", "federated")
STEP = "step"
_PARTS = ("m", "v")


def fresh(theta: Mapping[str, np.ndarray]) -> Params:
    """The state before the first local step: zero moments, step 0."""
    out: Params = {f"{part}/{k}": np.zeros(np.shape(v), np.float32)
                   for part in _PARTS for k, v in theta.items()}
    out[STEP] = np.asarray(0, np.int64)
    return out


def moments(state: Mapping[str, np.ndarray]) -> Params:
    """The averaged part of a state (every key but the step count)."""
    return {k: v for k, v in state.items() if k != STEP}


def step(state: Mapping[str, np.ndarray]) -> int:
    return int(np.asarray(state[STEP]))


def advanced(state: Mapping[str, np.ndarray], new_moments: Mapping[str, np.ndarray],
             steps: int) -> Params:
    """The state after a round: the averaged moments and the step count `steps` further."""
    out = {k: np.asarray(v, np.float32) for k, v in new_moments.items()}
    out[STEP] = np.asarray(step(state) + int(steps), np.int64)
    check(out, {k[2:]: v for k, v in out.items() if k.startswith("m/")})
    return out


def split(state: Mapping[str, np.ndarray], names) -> tuple[list[np.ndarray], list[np.ndarray], int]:
    """(first moments, second moments) in the order of `names`, and the step count."""
    return ([state[f"m/{n}"] for n in names], [state[f"v/{n}"] for n in names], step(state))


def join(names, m, v) -> Params:
    """Moments (lists in the order of `names`) as a state's averaged part."""
    return {**{f"m/{n}": np.asarray(a) for n, a in zip(names, m, strict=True)},
            **{f"v/{n}": np.asarray(a) for n, a in zip(names, v, strict=True)}}


def check(state: Mapping[str, np.ndarray], theta: Mapping[str, np.ndarray]) -> None:
    """Raise ValueError unless `state` is a state for parameters shaped like `theta`: every
    moment there with θ's shape, finite, second moments ≥ 0, a step count ≥ 0."""
    want = {f"{part}/{k}" for part in _PARTS for k in theta} | {STEP}
    if set(state) != want:
        missing, extra = sorted(want - set(state)), sorted(set(state) - want)
        raise ValueError(f"optimizer state: keys missing {missing}, unexpected {extra}")
    for part in _PARTS:
        for k, ref in theta.items():
            a = np.asarray(state[f"{part}/{k}"])
            if a.shape != np.shape(ref):
                raise ValueError(f"optimizer state: {part}/{k} has shape {a.shape}, the "
                                 f"parameter {np.shape(ref)}")
            if _bad_rows(f"{part}/{k}", a.reshape(1, -1))[0]:
                raise ValueError(f"optimizer state: {part}/{k} is not finite"
                                 + (" and non-negative" if part == "v" else ""))
    if np.ndim(state[STEP]) != 0 or step(state) < 0:
        raise ValueError(f"optimizer state: step must be a count >= 0, got {state[STEP]!r}")


def valid_rows(moments, n: int) -> np.ndarray:
    """bool [n]: which of n contributors' moments (a list of Params or one stacked Params, every
    array [n, ...]) can be averaged: every value finite and every second moment ≥ 0."""
    ok = np.ones(n, bool)
    if isinstance(moments, Mapping):
        for k, v in moments.items():
            ok &= ~_bad_rows(k, np.asarray(v).reshape(n, -1))
        return ok
    for i, row in enumerate(moments):
        ok[i] = bool(valid_rows({k: np.asarray(v)[None] for k, v in row.items()}, 1)[0])
    return ok


def _bad_rows(key: str, a: np.ndarray) -> np.ndarray:
    """bool [rows] of a 2-d array of moments `key`: a value not finite, or a second moment < 0."""
    bad = ~np.isfinite(a)
    if key.startswith("v/"):
        bad |= a < 0
    return bad.any(1)
