"""Experience replay for one cluster: proportional PER (Schaul et al. 2015) and uniform replay.

Both buffers share one interface (`add`, `sample`, `update_priorities`, `update_episodes`,
`set_beta`, `state_dict`), so the paper's PER-vs-uniform comparison changes one config value.
A cluster head draws all K learners' minibatches of size b in one `sample(b, rng, k=K)` call;
the returned buffer indices [K, b] are what UCR (paper eq. 5) counts.

Storage is a FIFO ring of typed numpy columns declared by a schema
``{name: (shape, dtype)}``, e.g. ``{"obs": ((obs_dim,), np.float32), "action": ((), np.int64)}``.
Buffer indices are ring slots, ``0 .. capacity-1``. The columns are fields of one record per slot
(`record_dtype`), so a draw of random slots reads each transition's few adjacent cache lines, not
one line per column; what `gather` returns is one contiguous array per column.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from fedhub.rl.sumtree import SumTree

__all__ = ["EPISODE_DEFAULTS", "REPLAY_KINDS", "INSERT_PRIORITIES", "Schema", "PrioritizedReplay", "UniformReplay", "Sample",
           "SumTree", "make_replay", "beta_at", "record_dtype", "transition_schema"]

Schema = dict[str, tuple[tuple[int, ...], Any]]

#: Episode-level columns (`envs.EPISODE_COLUMNS`) that are unknown when a transition is added and
#: are written back by `update_episodes` once the episode ends; the value they hold until then.
EPISODE_DEFAULTS: dict[str, float] = {"ep_outcome": 0, "ep_closest": np.nan}

REPLAY_KINDS = ("per", "uniform")
INSERT_PRIORITIES = ("max", "mean", "td")


class Sample(NamedTuple):
    """K minibatches of size b drawn in one call."""

    indices: np.ndarray  # int64 [K, b] buffer slots (what UCR counts)
    data: dict[str, np.ndarray]  # {column: [K, b, ...]}
    weights: np.ndarray  # float32 [K, b] importance-sampling weights (all ones for uniform)


def transition_schema(
    obs_dim: int, meta: dict[str, Any] | None = None, episode: dict[str, Any] | None = None,
    n_step: int = 1,
) -> Schema:
    """The standard transition schema plus the env's metadata and episode-level columns.

    ``meta`` / ``episode`` map column name -> dtype (``envs.META_COLUMNS`` / ``EPISODE_COLUMNS``).
    ``done`` means *terminated* (the bootstrap is cut), never merely truncated. With
    ``n_step > 1`` the n-step target columns of `fedhub.rl.nstep` are added.
    """
    schema: Schema = {
        "obs": ((obs_dim,), np.float32),
        "action": ((), np.int64),
        "reward": ((), np.float32),
        "next_obs": ((obs_dim,), np.float32),
        "done": ((), np.bool_),
    }
    if n_step > 1:
        from fedhub.rl import nstep

        schema.update(nstep.schema_columns(obs_dim))
    for name, dtype in {**(meta or {}), **(episode or {})}.items():
        schema[name] = ((), dtype)
    return schema


def record_dtype(schema: Schema) -> np.dtype:
    """One slot's record: every column a field at an offset aligned for its dtype (the most
    aligned first, so there is no padding between them), the record's size a multiple of 8 and
    of every alignment. Field views of an array of these records are aligned strided columns."""
    items = [(name, np.dtype(dtype), tuple(int(x) for x in shape)) for name, (shape, dtype) in schema.items()]
    offsets, at = {}, 0
    for name, dtype, shape in sorted(items, key=lambda it: -it[1].alignment):
        at = -(-at // dtype.alignment) * dtype.alignment
        offsets[name] = at
        at += dtype.itemsize * int(np.prod(shape, dtype=np.int64))
    align = max(8, *(it[1].alignment for it in items))
    return np.dtype({"names": [it[0] for it in items], "formats": [(it[1], it[2]) for it in items],
                     "offsets": [offsets[it[0]] for it in items], "itemsize": max(align, -(-at // align) * align)})


class _Replay:
    """FIFO ring of typed columns; the sampling distribution is left to subclasses."""

    kind = "base"

    def __init__(self, capacity: int, schema: Schema):
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        if not schema:
            raise ValueError("replay schema is empty: give {name: (shape, dtype)}")
        self.capacity = int(capacity)
        self.schema: Schema = {
            name: (tuple(int(s) for s in shape), np.dtype(dtype)) for name, (shape, dtype) in schema.items()
        }
        self._records = np.zeros(self.capacity, dtype=record_dtype(self.schema))
        self._cols = {name: self._records[name] for name in self.schema}  # views of the records
        for name, fill in EPISODE_DEFAULTS.items():
            if name in self._cols:
                self._cols[name][:] = fill
        self._ptr = 0  # next slot to write
        self._size = 0

    def __len__(self) -> int:
        return self._size

    # ---- writing -------------------------------------------------------------------------------
    def add(self, batch: dict[str, np.ndarray], td_abs=None) -> np.ndarray:
        """Append a transition table (FIFO: the oldest rows are overwritten); returns its slots.

        `td_abs` (PER with ``insert_priority="td"``): the rows' |δ| scored before insertion, used
        as their initial priority; ignored by uniform replay and the other insert rules."""
        unknown = sorted(set(batch) - set(self.schema))
        if unknown:
            raise KeyError(f"replay.add: unknown columns {unknown}; schema has {sorted(self.schema)}")
        missing = sorted(set(self.schema) - set(batch) - set(EPISODE_DEFAULTS))
        if missing:
            raise KeyError(f"replay.add: missing columns {missing}")
        lengths = {name: len(col) for name, col in batch.items()}
        n = next(iter(lengths.values())) if lengths else 0
        if any(v != n for v in lengths.values()):
            raise ValueError(f"replay.add: columns have different lengths {lengths}")
        if n > self.capacity:
            raise ValueError(f"replay.add: {n} rows exceed the capacity {self.capacity}")
        idx = (self._ptr + np.arange(n, dtype=np.int64)) % self.capacity
        if n == 0:
            return idx
        for name, (shape, dtype) in self.schema.items():
            if name in batch:
                col = np.asarray(batch[name])
                if col.shape[1:] != shape:
                    raise ValueError(
                        f"replay.add: column {name!r} has row shape {col.shape[1:]}, schema says {shape}"
                    )
                self._cols[name][idx] = col.astype(dtype, copy=False)
            else:  # an episode column: unknown until the episode ends
                self._cols[name][idx] = EPISODE_DEFAULTS[name]
        if td_abs is not None and np.shape(td_abs) != (n,):
            raise ValueError(f"replay.add: td_abs has shape {np.shape(td_abs)}, expected ({n},)")
        self._ptr = int((self._ptr + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        self._on_add(idx, td_abs)
        return idx

    def update_episodes(self, episode_ids, **columns) -> int:
        """Write episode-level values (e.g. ``ep_outcome``, ``ep_closest``) to every stored
        transition of the given episodes (matched on the ``episode_id`` column).

        Each keyword is an array aligned with ``episode_ids`` (or a scalar). Returns the number of
        rows written. Transitions of an episode already evicted by FIFO are simply not there.
        """
        if "episode_id" not in self._cols:
            raise KeyError("replay.update_episodes needs an 'episode_id' column in the schema")
        bad = sorted(set(columns) - set(self.schema))
        if bad:
            raise KeyError(f"replay.update_episodes: unknown columns {bad}")
        ids = np.asarray(episode_ids, dtype=self._cols["episode_id"].dtype).reshape(-1)
        if ids.size == 0 or self._size == 0:
            return 0
        order = np.argsort(ids, kind="stable")
        sorted_ids = ids[order]
        stored = self._cols["episode_id"][: self._size]
        pos = np.searchsorted(sorted_ids, stored)
        pos_c = np.minimum(pos, ids.size - 1)
        hit = sorted_ids[pos_c] == stored
        rows = np.nonzero(hit)[0]
        src = order[pos_c[hit]]  # which episode_ids entry each hit row belongs to
        for name, values in columns.items():
            v = np.broadcast_to(np.asarray(values), ids.shape)
            self._cols[name][rows] = v[src].astype(self.schema[name][1], copy=False)
        return int(rows.size)

    # ---- reading -------------------------------------------------------------------------------
    def gather(self, indices: np.ndarray, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The columns (all, or the named ones) at the given slots, shaped ``[*indices.shape, ...]``."""
        indices = np.asarray(indices, dtype=np.int64)
        names = self._names(columns)
        if indices.size and (indices.min() < 0 or indices.max() >= self.capacity):
            # numpy's own rules: a negative slot counts from the end, past the end raises.
            return self._columns(np.take(self._records, indices, axis=0), names)
        return self._gather_in_range(indices, names)

    def rows(self) -> dict[str, np.ndarray]:
        """Every stored row (slots ``0 .. len-1``), one new contiguous array per column."""
        return self._columns(self._records[: self._size], list(self.schema))

    def _gather_in_range(self, indices: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
        # One take of whole records (mode="clip", a no-op on slots known to be in range, is 2-3x
        # faster than the default "raise", which buffers the output to undo a partial write),
        # then a copy per column out of the gathered block, which is in cache by then.
        return self._columns(np.take(self._records, indices, axis=0, mode="clip"), names)

    @staticmethod
    def _columns(records: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
        return {name: np.ascontiguousarray(records[name]) for name in names}

    def _names(self, columns: Sequence[str] | None) -> list[str]:
        if columns is None:
            return list(self.schema)
        names = list(columns)
        unknown = sorted(set(names) - set(self.schema))
        if unknown:
            raise KeyError(f"replay: unknown columns {unknown}; schema has {sorted(self.schema)}")
        return names

    def sample(self, b: int, rng: np.random.Generator, k: int = 1,
               columns: Sequence[str] | None = None) -> Sample:
        """Draw k independent minibatches of size b (one per learner) in one call; the data holds
        every column, or only the named ones (the draw is the same either way)."""
        names = self._names(columns)
        indices, weights = self.sample_indices(b, rng, k)
        return Sample(indices, self._gather_in_range(indices, names), weights)

    def sample_indices(self, b: int, rng: np.random.Generator, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """`sample` without the data: (indices int64 [k, b], IS weights float32 [k, b])."""
        if self._size == 0:
            raise ValueError("replay.sample: the buffer is empty")
        if b <= 0 or k <= 0:
            raise ValueError(f"replay.sample: b and k must be positive, got b={b}, k={k}")
        return self._draw(int(b), int(k), rng)

    # ---- subclass hooks ------------------------------------------------------------------------
    def _on_add(self, idx: np.ndarray, td_abs=None) -> None:
        pass

    def _draw(self, b: int, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def update_priorities(self, indices, td_abs) -> None:
        """Set priorities from the learners' |δ| (PER); a no-op for uniform replay."""

    def set_beta(self, beta: float) -> None:
        """Set the IS-weight exponent β (PER); a no-op for uniform replay."""

    # ---- checkpoints (numpy arrays only: savez(..., allow_pickle=False) round-trips it) --------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to restore the buffer, as a flat dict of numpy arrays."""
        d = {f"col/{name}": col for name, col in self.rows().items()}
        d.update(
            kind=np.array(self.kind),
            capacity=np.array(self.capacity, dtype=np.int64),
            ptr=np.array(self._ptr, dtype=np.int64),
            size=np.array(self._size, dtype=np.int64),
        )
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore from `state_dict` output; the kind, capacity and schema must match."""
        if str(d["kind"]) != self.kind or int(d["capacity"]) != self.capacity:
            raise ValueError(
                f"replay state is kind={str(d['kind'])!r} capacity={int(d['capacity'])}, "
                f"this buffer is kind={self.kind!r} capacity={self.capacity}"
            )
        cols = {key[4:] for key in d if key.startswith("col/")}
        if cols != set(self.schema):
            raise ValueError(f"replay state columns {sorted(cols)} != schema {sorted(self.schema)}")
        size = int(d["size"])
        for name, (shape, dtype) in self.schema.items():
            arr = np.asarray(d[f"col/{name}"])
            if arr.shape != (size, *shape) or arr.dtype != dtype:
                raise ValueError(
                    f"replay state column {name!r} is {arr.dtype}{arr.shape}, expected {dtype}{(size, *shape)}"
                )
            self._cols[name][:size] = arr
        self._ptr, self._size = int(d["ptr"]), size


class UniformReplay(_Replay):
    """Uniform sampling with replacement; IS weights are all ones."""

    kind = "uniform"

    def _draw(self, b, k, rng):
        indices = rng.integers(0, self._size, size=(k, b), dtype=np.int64)
        return indices, np.ones((k, b), dtype=np.float32)


class PrioritizedReplay(_Replay):
    """Proportional prioritized replay: P(i) = p_i^α / Σ_j p_j^α with p_i = |δ_i| + ε.

    The priority a new transition enters with is `insert_priority`:

    - ``"max"`` (Schaul et al.): the largest priority seen so far, so each new transition is
      likely replayed before its |δ| is known. When the buffer holds about one round (capacity ≈ B)
      every stored transition is new each round, all priorities are equal and PER samples exactly
      like uniform replay (stratified, so without replacement inside one minibatch's segments).
    - ``"mean"``: the mean priority of the stored transitions (1 in an empty buffer): new data is
      neither favoured nor starved.
    - ``"td"``: its own |δ| + ε, scored by the caller with the current networks before insertion
      (`add(batch, td_abs=...)`; the cluster head does this); without scores it falls back to max.

    A minibatch is drawn stratified: the total mass is cut into b equal segments and one prefix
    value is drawn uniformly in each.
    """

    kind = "per"

    def __init__(self, capacity: int, schema: Schema, alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-6,
                 insert_priority: str = "max"):
        super().__init__(capacity, schema)
        if alpha < 0 or eps <= 0:
            raise ValueError(f"PER needs alpha >= 0 and eps > 0, got alpha={alpha}, eps={eps}")
        if insert_priority not in INSERT_PRIORITIES:
            raise ValueError(f"PER insert_priority {insert_priority!r} unknown; allowed: {INSERT_PRIORITIES}")
        self.insert_priority = insert_priority
        self.alpha, self.eps = float(alpha), float(eps)
        self.set_beta(beta)
        self.max_priority = 1.0  # running max of p = |δ| + ε (before the α power)
        self._tree = SumTree(self.capacity)

    def set_beta(self, beta: float) -> None:
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"PER beta must lie in [0, 1], got {beta}")
        self.beta = float(beta)

    def _on_add(self, idx, td_abs=None):
        if self.insert_priority == "td" and td_abs is not None:
            p = np.abs(np.asarray(td_abs, dtype=np.float64)) + self.eps
            if not np.isfinite(p).all():
                raise ValueError("replay.add: td_abs has non-finite values")
            self._tree.set(idx, p**self.alpha)
            self.max_priority = max(self.max_priority, float(p.max()) if p.size else 0.0)
            return
        if self.insert_priority == "mean":
            # Mean of the stored transitions' p (before α), excluding the slots being overwritten.
            old = np.setdiff1d(np.arange(self._size), idx, assume_unique=False)
            q = self._tree.leaves()[old]
            prio = float(np.mean(q ** (1.0 / self.alpha))) if q.size and self.alpha > 0 else 1.0
        else:
            prio = self.max_priority
        self._tree.set(idx, np.full(idx.shape, prio**self.alpha))

    def probabilities(self) -> np.ndarray:
        """P(i) of every stored slot (float64 [len(self)]), for tests and diagnostics."""
        leaves = self._tree.leaves()[: self._size]
        return leaves / leaves.sum()

    def _draw(self, b, k, rng):
        tree = self._tree
        total = tree.total
        seg = total / b
        # Stratified: learner k's j-th draw lies in the j-th of b equal slices of the mass.
        prefix = (np.arange(b, dtype=np.float64) + rng.random((k, b))) * seg
        np.minimum(prefix, np.nextafter(total, 0.0), out=prefix)
        # Descend stratum by stratum ([b, k] order): the K draws of one slice of the mass share
        # most of their path, so each level's gather reads neighbouring nodes.
        leaf, q = tree.find_values(np.ascontiguousarray(prefix.T))
        # Importance-sampling weights. Sampling from P instead of uniformly (1/N) biases the
        # expected gradient; weighting each sample by w_i = (1/N · 1/P(i))^β = (N·P(i))^-β undoes
        # the bias fully at β = 1 (E_P[w g] = E_uniform[g]) and partly for β < 1. Dividing by the
        # largest weight any stored transition could get, max_j w_j = (N · min_j P(j))^-β, keeps
        # every weight in (0, 1] (updates are only scaled down) and gives all K learners the same
        # scale. With P(i) = q_i / Σq (q = p^α) the Σq and N cancel:  w_i = (q_i / q_min)^-β.
        # q_min is a scan of the stored leaves: 0.03 ms at N = 100,000, where keeping a min tree
        # current costs 0.27 ms per batch of 16,384 updates (docs/benchmarks.md, "PER"). The
        # powers stay float64's: float32 exp/log is 4x cheaper but changes every PER run's draws
        # in the last bits, so no documented run would reproduce bit for bit (docs/benchmarks.md).
        q /= tree.leaves()[: self._size].min()
        q **= -self.beta
        indices = np.ascontiguousarray(leaf.T)
        return indices, q.T.astype(np.float32, order="C")

    def update_priorities(self, indices, td_abs) -> None:
        """p_i = |δ_i| + ε for the given slots (any shape, e.g. [K, b]); a repeated slot keeps its
        last value (in a round all K learners score from the same θ, so repeats agree)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        p = np.abs(np.asarray(td_abs, dtype=np.float64).reshape(-1)) + self.eps
        if idx.shape != p.shape:
            raise ValueError(f"update_priorities: {idx.size} indices but {p.size} td values")
        if idx.size == 0:
            return
        p_max = float(p.max())  # p >= eps > 0, so a NaN or an inf anywhere shows in the max
        if not np.isfinite(p_max):
            raise ValueError("update_priorities: td_abs has non-finite values")
        if idx.min() < 0 or idx.max() >= self._size:
            raise IndexError(f"update_priorities: indices outside the stored range [0, {self._size})")
        p **= self.alpha
        self._tree.set(idx, p)
        self.max_priority = max(self.max_priority, p_max)

    def state_dict(self):
        d = super().state_dict()
        d.update(
            priorities=self._tree.leaves()[: self._size].copy(),
            max_priority=np.array(self.max_priority),
            alpha=np.array(self.alpha),
            beta=np.array(self.beta),
            eps=np.array(self.eps),
        )
        return d

    def load_state_dict(self, d):
        super().load_state_dict(d)
        if float(d["alpha"]) != self.alpha:
            raise ValueError(f"replay state has alpha={float(d['alpha'])}, this buffer alpha={self.alpha}")
        self._tree.load(np.asarray(d["priorities"])[: self._size])
        self.max_priority = float(d["max_priority"])
        self.eps = float(d["eps"])
        self.set_beta(float(d["beta"]))


def make_replay(
    kind: str, capacity: int, schema: Schema, alpha: float = 0.6, beta: float = 0.4, eps: float = 1e-6,
    insert_priority: str = "max",
) -> _Replay:
    """A replay buffer by config name: ``"per"`` or ``"uniform"`` (α, β, ε, insert_priority are PER's)."""
    if kind == "per":
        return PrioritizedReplay(capacity, schema, alpha=alpha, beta=beta, eps=eps,
                                 insert_priority=insert_priority)
    if kind == "uniform":
        return UniformReplay(capacity, schema)
    raise ValueError(f"replay kind {kind!r} unknown; allowed: {REPLAY_KINDS}")


def beta_at(round: int, n_rounds: int, beta0: float = 0.4, beta_final: float = 1.0) -> float:
    """β annealed linearly from ``beta0`` at round 0 to ``beta_final`` at the last round."""
    if n_rounds <= 1:
        return float(beta_final)
    frac = min(max(round / (n_rounds - 1), 0.0), 1.0)
    return float(beta0 + frac * (beta_final - beta0))
