"""The paper's replay and learning diagnostics: UCR, the high-TD subset T_p, KER, KTC, success.

Definitions follow the paper (eq. (5), §V-B) as fedhub makes them measurable (docs/internals.md,
"The metrics fedhub defines"):

- UCR = |∪_k M_k| / (K b): distinct buffer indices over the K minibatches of one round.
- T_p: at a diagnostic checkpoint, pool R fresh minibatch draws (R·b ≥ 4096, `n_pool_draws`)
  from the training sampling distribution, score every distinct drawn transition's |δ| with the
  current networks, keep the top p (fraction; the paper uses 5 %, p = 0.05).
- KER = P(κ=1 | T_p) − P(κ=1 | D);  KTC = Σ_{T_p} κ|δ| / Σ_{T_p} |δ|.
- Two estimators of KER/KTC from the same R draws (`protocol.ker_estimator`, `ker_ktc`):
  ``per_minibatch`` (the default, the paper's "averaging over replay-resampled minibatches")
  takes the top p of each minibatch's distinct transitions (ceil(p·b) ≥ 1) and averages the R
  per-minibatch KER/KTC; ``pooled`` forms one T_p from the distinct transitions of all R·b
  pooled draws. T_p's share p is of *distinct* transitions (a transition drawn twice in one
  minibatch counts once there, with its mean |δ|); across minibatches the per-minibatch average
  is draws-weighted (a transition drawn in many minibatches enters many of the R subsets), as the
  paper's "average high-TD replay region induced by repeated resampling" is. Per minibatch, T_p
  is 1 transition at b ≤ 20 and 13 at b = 256: its granularity changes with b, which the pooled
  estimate (T_p ≈ p·4096 at every b) avoids.
- κ is defined only for transitions of finished UAV-episodes (`envs.key_labels`): transitions of
  an episode still in flight are left out of D and out of the draws until it ends (`resolved`).
- Stage (`protocol.stage`, `stage_at`): fixed for a whole study (discovery or refinement), a
  schedule (refinement from a given round), or auto: "discovery" while the rolling test success
  rate is below a threshold, "refinement" from the first evaluation at which it reaches it.

κ is computed post hoc by the environment (`envs.key_indicator`) and never used in training.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "MIN_POOLED_TRANSITIONS",
    "SUCCESS",
    "KER_ESTIMATORS",
    "baseline_seed",
    "eval_seed",
    "Spearman",
    "detect_stage",
    "high_td_subset",
    "ker",
    "ker_ktc",
    "ktc",
    "n_pool_draws",
    "spearman",
    "stage_at",
    "stage_series",
    "success_rate",
    "ucr",
]

SUCCESS = 1
"""Outcome code of a successful UAV episode; equals `fedhub.envs.Outcome.SUCCESS`."""

MIN_POOLED_TRANSITIONS = 4096
"""T_p is estimated from at least this many pooled draws (R·b)."""

STAGES = ("discovery", "refinement")


def ucr(indices) -> float:
    """Union coverage ratio (eq. 5): distinct buffer indices in the K minibatches / (K·b).

    `indices` is the int array [K, b] of one round's sampled buffer indices (replay.Sample.indices);
    with a minibatch per local step (`protocol.minibatches` = step) [K, local_steps·b], every
    draw of the round counted.
    """
    idx = np.asarray(indices)
    if idx.ndim != 2 or idx.size == 0:
        raise ValueError(f"ucr needs indices of shape [K, b] with K, b >= 1, got shape {idx.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"ucr needs integer buffer indices, got dtype {idx.dtype}")
    return np.unique(idx).size / idx.size


def n_pool_draws(b: int, min_transitions: int = MIN_POOLED_TRANSITIONS) -> int:
    """R, the number of fresh minibatch draws of size b to pool for T_p: smallest R with R·b ≥ 4096."""
    if b < 1 or min_transitions < 1:
        raise ValueError(
            f"b and min_transitions must be >= 1, got b={b}, min_transitions={min_transitions}"
        )
    return -(-int(min_transitions) // int(b))


def high_td_subset(indices, td_abs, p: float = 0.05, *, return_td: bool = False):
    """T_p: the distinct pooled buffer indices whose |δ| is in the top fraction p.

    `indices` and `td_abs` have the same shape (e.g. [R, b] pooled draws and their |δ| scored with
    the current networks). A transition drawn several times counts once, with the mean of its
    scores (identical when one network scored them). Keeps ceil(p · n_distinct) ≥ 1 transitions,
    ordered by decreasing |δ|; ties go to the lower buffer index. With `return_td=True` returns
    (indices, td_abs) of the subset, ready for `ktc`.
    """
    idx = np.asarray(indices).ravel()
    td = np.asarray(td_abs, dtype=np.float64).ravel()
    if np.shape(indices) != np.shape(td_abs):
        raise ValueError(
            f"indices {np.shape(indices)} and td_abs {np.shape(td_abs)} must have the same shape"
        )
    if idx.size == 0:
        raise ValueError("high_td_subset needs at least one pooled draw")
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"indices must be integer buffer indices, got dtype {idx.dtype}")
    if not np.isfinite(td).all() or (td < 0).any():
        raise ValueError("td_abs must be finite and >= 0 (absolute TD errors)")
    if not (0.0 < p <= 1.0):
        raise ValueError(f"p is a fraction in (0, 1] (5 % is p=0.05), got {p!r}")
    distinct, inverse, counts = np.unique(idx, return_inverse=True, return_counts=True)
    score = np.bincount(inverse, weights=td, minlength=distinct.size) / counts
    n_keep = max(1, math.ceil(p * distinct.size - 1e-9))
    # lexsort sorts by the last key first: decreasing score, then increasing index.
    order = np.lexsort((distinct, -score))[:n_keep]
    if return_td:
        return distinct[order], score[order]
    return distinct[order]


def _as_bool(name: str, values) -> np.ndarray:
    v = np.asarray(values)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {v.shape}")
    if v.dtype != bool:
        if not np.isin(v, (0, 1)).all():
            raise ValueError(f"{name} must hold key indicators κ in {{0, 1}}")
        v = v.astype(bool)
    return v


def ker(kappa_subset, kappa_all) -> float:
    """Key enrichment ratio P(κ=1 | T_p) − P(κ=1 | D); in [-1, 1], > 0 means key experiences are
    over-represented in the high-TD subset. `kappa_all` is κ over the whole replay buffer D."""
    return float(
        _as_bool("kappa_subset", kappa_subset).mean() - _as_bool("kappa_all", kappa_all).mean()
    )


def ktc(kappa_subset, td_abs_subset) -> float:
    """Key TD contribution Σ κ|δ| / Σ |δ| over T_p; NaN when the subset carries no TD mass."""
    k = _as_bool("kappa_subset", kappa_subset)
    td = np.asarray(td_abs_subset, dtype=np.float64)
    if td.shape != k.shape:
        raise ValueError(
            f"kappa_subset {k.shape} and td_abs_subset {td.shape} must have the same shape"
        )
    if not np.isfinite(td).all() or (td < 0).any():
        raise ValueError("td_abs_subset must be finite and >= 0")
    mass = td.sum()
    return float(td[k].sum() / mass) if mass > 0 else float("nan")


KER_ESTIMATORS = ("pooled", "per_minibatch")


def ker_ktc(indices, td_abs, kappa_all, p: float = 0.05, estimator: str = "per_minibatch",
            resolved=None):
    """(KER, KTC, |T_p|) from R minibatch draws `indices` [R, b] scored `td_abs` [R, b] and κ over
    the whole buffer (`kappa_all`, indexed by buffer slot). `estimator`: "per_minibatch" or
    "pooled" (see the module docstring). `resolved` (bool, like `kappa_all`) marks the
    transitions whose κ is defined: the others are dropped from D and from the draws (a
    minibatch left with none is skipped). |T_p| is the pooled subset's size, or the mean
    per-minibatch subset size. KER and KTC are NaN when no transition is resolved."""
    if estimator not in KER_ESTIMATORS:
        raise ValueError(f"ker estimator {estimator!r} unknown; allowed: {KER_ESTIMATORS}")
    idx = np.asarray(indices)
    td = np.asarray(td_abs, dtype=np.float64)
    kap = _as_bool("kappa_all", kappa_all)
    ok = np.ones(kap.shape, bool) if resolved is None else _as_bool("resolved", resolved)
    if ok.shape != kap.shape:
        raise ValueError(f"resolved {ok.shape} and kappa_all {kap.shape} must have the same shape")
    if idx.shape != td.shape:
        raise ValueError(f"indices {idx.shape} and td_abs {td.shape} must have the same shape")
    nan = float("nan")
    if not ok.any():
        return nan, nan, 0
    base = float(kap[ok].mean())
    if estimator == "pooled" or idx.ndim != 2:
        keep = ok[np.asarray(idx, np.int64).ravel()]
        if not keep.any():
            return nan, nan, 0
        sub, td_sub = high_td_subset(idx.ravel()[keep], td.ravel()[keep], p=p, return_td=True)
        k_sub = kap[np.asarray(sub, np.int64)]
        return float(k_sub.mean() - base), ktc(k_sub, td_sub), int(len(sub))
    kers, ktcs, sizes = per_minibatch_terms(idx, td, kap, ok, p)
    if not len(kers):
        return nan, nan, 0
    kers = kers - base
    return (float(np.mean(kers)), float(np.mean(ktcs)) if len(ktcs) else nan,
            int(round(float(np.mean(sizes)))))


#: Subsets of at most this many transitions are summed in draw order by the vectorised path
#: (numpy sums 8 or more elements pairwise, so larger ones take the row-by-row path, whose sums
#: are numpy's own: both paths give the same floats bit for bit, tests/test_metrics.py).
_SEQUENTIAL_SUM_MAX = 7


def per_minibatch_terms(idx, td, kap, ok, p, path: str = "auto"):
    """Per minibatch (row of `idx` [R, b], scored `td`) with a resolved draw (`ok` by slot):
    P(κ=1 | T_p), KTC where T_p carries TD mass, and |T_p|, as three arrays in row order.

    `path`: "rows" computes all rows at once (None where a subset is too large for its
    sequential sums, see `_SEQUENTIAL_SUM_MAX`), "loop" one row after another with
    `high_td_subset` and `ktc`, "auto" the first that answers; all give the same floats."""
    if path not in ("auto", "rows", "loop"):
        raise ValueError(f"path must be 'auto', 'rows' or 'loop', got {path!r}")
    out = None if path == "loop" else _all_rows(idx, td, kap, ok, p)
    if out is None and path != "rows":
        out = _row_by_row(idx, td, kap, ok, p)
    return out


def _all_rows(idx, td, kap, ok, p):
    """`per_minibatch_terms` over all rows at once, or None (see there)."""
    n_rows, width = idx.shape
    if 0.0 < p <= 1.0 and math.ceil(p * width - 1e-9) > _SEQUENTIAL_SUM_MAX:
        return None  # even the distinct draws of a full row could make T_p too large
    flat_i = np.asarray(idx, np.int64).ravel()
    keep = ok[flat_i]
    row = np.repeat(np.arange(n_rows, dtype=np.int64), width)[keep]
    slot, score_in = flat_i[keep], td.ravel()[keep]
    if slot.size == 0:
        return np.empty(0), np.empty(0), np.empty(0, np.int64)
    if not np.isfinite(score_in).all() or (score_in < 0).any():
        raise ValueError("td_abs must be finite and >= 0 (absolute TD errors)")
    if not (0.0 < p <= 1.0):
        raise ValueError(f"p is a fraction in (0, 1] (5 % is p=0.05), got {p!r}")
    # One (row, slot) key per distinct transition of a minibatch; its score is the mean of its
    # draws' |δ|, summed in draw order as `high_td_subset` does row by row.
    stride = int(flat_i.max()) + 1
    key = row * stride + slot
    distinct, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    score = np.bincount(inverse, weights=score_in, minlength=distinct.size) / counts
    d_row, d_slot = np.divmod(distinct, stride)
    n_distinct = np.bincount(d_row, minlength=n_rows)
    n_keep = np.maximum(1, np.ceil(p * n_distinct - 1e-9)).astype(np.int64)
    present = n_distinct > 0
    if n_keep[present].max() > _SEQUENTIAL_SUM_MAX:
        return None
    # Within each row: decreasing score, ties to the lower slot; the first n_keep are T_p.
    order = np.lexsort((d_slot, -score, d_row))
    o_row = d_row[order]
    starts = np.concatenate(([0], np.cumsum(n_distinct)[:-1]))
    rank = np.arange(order.size) - starts[o_row]
    chosen = order[rank < n_keep[o_row]]
    c_row, c_td = d_row[chosen], score[chosen]
    c_key = kap[d_slot[chosen]]
    sizes = n_keep[present]
    kers = np.bincount(c_row, weights=c_key.astype(np.float64), minlength=n_rows)[present] / sizes
    mass = np.bincount(c_row, weights=c_td, minlength=n_rows)[present]
    key_mass = np.bincount(c_row, weights=np.where(c_key, c_td, 0.0), minlength=n_rows)[present]
    pos = mass > 0
    return kers, key_mass[pos] / mass[pos], sizes


def _row_by_row(idx, td, kap, ok, p):
    """`per_minibatch_terms`, one minibatch after another (`high_td_subset`, `ktc`)."""
    kers, ktcs, sizes = [], [], []
    for row_i, row_td in zip(idx, td, strict=True):
        keep = ok[np.asarray(row_i, np.int64)]
        if not keep.any():
            continue
        sub, td_sub = high_td_subset(row_i[keep], row_td[keep], p=p, return_td=True)
        k_sub = kap[np.asarray(sub, np.int64)]
        kers.append(float(k_sub.mean()))
        v = ktc(k_sub, td_sub)
        if math.isfinite(v):
            ktcs.append(v)
        sizes.append(len(sub))
    return np.asarray(kers), np.asarray(ktcs), np.asarray(sizes, np.int64)


def success_rate(outcomes) -> float:
    """Fraction of UAV episodes whose outcome code is SUCCESS (1); `outcomes` from the env."""
    o = np.asarray(outcomes)
    if o.ndim != 1 or o.size == 0:
        raise ValueError(
            f"success_rate needs a non-empty 1-D array of outcome codes, got shape {o.shape}"
        )
    return float(np.mean(o == SUCCESS))


class Spearman(NamedTuple):
    """Spearman rank correlation ρ and its two-sided p-value (scipy.stats.spearmanr)."""

    rho: float
    pvalue: float


def spearman(x, y) -> Spearman:
    """Spearman ρ between run-level figures (e.g. final success rate vs KER across (K, b) runs).

    ρ and p are NaN when either input is constant (ranks undefined)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape or x.size < 3:
        raise ValueError(
            f"spearman needs two 1-D arrays of the same length >= 3, got {x.shape} and {y.shape}"
        )
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("spearman inputs must be finite")
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return Spearman(float("nan"), float("nan"))
    # scipy costs ~1-2 s to import; only the report and the sweep need it, never an actor.
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.ConstantInputWarning)
        res = stats.spearmanr(x, y)
    return Spearman(float(res.statistic), float(res.pvalue))


def stage_series(
    success_history, threshold: float = 0.5, window: int = 5, latch: bool = True
) -> list[str]:
    """The stage after each evaluation: "discovery" while the rolling mean of the last `window`
    test success rates is below `threshold`, "refinement" once it reaches it (and, with `latch`,
    ever after: the bottleneck has shifted to refinement)."""
    s = np.asarray(success_history, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"success_history must be 1-D, got shape {s.shape}")
    if not np.isfinite(s).all() or (s < 0).any() or (s > 1).any():
        raise ValueError("success rates must be finite and in [0, 1]")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    csum = np.concatenate([[0.0], np.cumsum(s)])
    ends = np.arange(1, s.size + 1)
    starts = np.maximum(0, ends - window)
    rolling = (csum[ends] - csum[starts]) / (ends - starts)
    reached = rolling >= threshold
    if latch:
        reached = np.maximum.accumulate(reached) if reached.size else reached
    return [STAGES[int(r)] for r in reached]


def detect_stage(
    success_history, threshold: float = 0.5, window: int = 5, latch: bool = True
) -> str:
    """The current stage given all test success rates so far ("discovery" before any evaluation)."""
    series = stage_series(success_history, threshold, window, latch)
    return series[-1] if series else STAGES[0]


STAGE_MODES = ("auto", "discovery", "refinement", "schedule")


def stage_at(mode: str, round: int, success_history, *, threshold: float = 0.5, window: int = 5,
             switch_round: int | None = None) -> str:
    """κ's stage for the diagnostic after round `round` under `protocol.stage` = `mode`: the
    fixed stage, the schedule's (refinement from `switch_round` on), or auto (`detect_stage` on
    the test success rates so far)."""
    if mode in STAGES:
        return mode
    if mode == "schedule":
        if switch_round is None:
            raise ValueError("stage schedule needs switch_round")
        return STAGES[int(int(round) >= int(switch_round))]
    if mode == "auto":
        return detect_stage(success_history, threshold, window)
    raise ValueError(f"unknown stage mode {mode!r}; allowed: {STAGE_MODES}")


# ----- the test evaluation's episodes -------------------------------------------------------------

EVAL_SEED_TAG = 0xE7
BASELINE_SEED_TAG = 0xBA


def eval_seed(seed: int, round: int) -> int:
    """Seed of the greedy test evaluation after round `round` (0-based) of a run with master seed
    `seed`: `envs.evaluate(..., seed=eval_seed(seed, t))` flies the GlobalServer's episodes."""
    return int(np.random.default_rng([int(seed), EVAL_SEED_TAG, int(round)]).integers(2**31))


def baseline_seed(seed: int) -> int:
    """Seed of the random-policy baseline evaluation, measured once per run."""
    return int(np.random.default_rng([int(seed), BASELINE_SEED_TAG]).integers(2**31))
