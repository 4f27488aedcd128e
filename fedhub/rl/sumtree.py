"""The sum tree under proportional PER (`fedhub.rl.replay.PrioritizedReplay`): batched updates
and prefix-sum searches over all K·b draws at once, one numpy call per tree level."""

from __future__ import annotations

import numpy as np


class SumTree:
    """A complete binary tree of sums over ``n`` leaves in one flat float64 array (vectorised).

    Node 1 is the root, node i has children 2i and 2i+1, leaf j is node ``L + j`` with ``L`` the
    leaf count rounded up to a power of two. Every operation touches whole arrays per tree level,
    so a batch of m updates or m prefix-sum searches costs O(log n) numpy calls, not m Python loops.
    """

    #: A level is recomputed whole (two strided slices, no gathers) when it has at most this many
    #: nodes per update: measured at 16,384 updates into 131,072 leaves, even the level of 65,536
    #: nodes costs less whole than gathering its 16,384 touched nodes (docs/benchmarks.md, "PER").
    FULL_LEVEL_RATIO = 4

    def __init__(self, n: int):
        self.n = int(n)
        self.n_leaves = 1 << max(0, (self.n - 1).bit_length())
        self.depth = self.n_leaves.bit_length() - 1
        self.tree = np.zeros(2 * self.n_leaves, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def leaves(self) -> np.ndarray:
        """A view of the n leaf values."""
        return self.tree[self.n_leaves : self.n_leaves + self.n]

    def set(self, idx: np.ndarray, values: np.ndarray) -> None:
        """Set leaves ``idx`` to ``values`` (when an index repeats, its last value wins)."""
        node = np.asarray(idx, dtype=np.int64).reshape(-1) + self.n_leaves
        self.tree[node] = np.asarray(values, dtype=np.float64).reshape(-1)
        # Recompute the touched ancestors level by level from their two children: exact sums,
        # so no floating-point drift accumulates over millions of updates (unlike += deltas).
        # A node listed twice is just written twice with the same sum, so no np.unique (a sort:
        # 2.4 ms for 16,384 nodes, more than the whole update); once a level has at most
        # FULL_LEVEL_RATIO nodes per update, recomputing it whole from strided slices is cheaper.
        width = self.n_leaves
        while width > 1:
            width >>= 1
            if width <= self.FULL_LEVEL_RATIO * node.size:
                self._recompute(width)
                continue
            node >>= 1
            child = node << 1
            pair = np.take(self.tree, child, mode="wrap")  # nodes are in range: no checks
            child += 1
            pair += np.take(self.tree, child, mode="wrap")
            self.tree[node] = pair

    def _recompute(self, lo: int) -> None:
        """Recompute all inner nodes lo .. 2lo-1 (one tree level) from their children."""
        t = self.tree
        np.add(t[2 * lo : 4 * lo : 2], t[2 * lo + 1 : 4 * lo : 2], out=t[lo : 2 * lo])

    def load(self, values: np.ndarray) -> None:
        """Replace every leaf: ``values`` fill leaves 0 .. len-1, the rest are empty."""
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        self.tree[:] = 0.0
        self.tree[self.n_leaves : self.n_leaves + values.size] = values
        self.rebuild()

    def rebuild(self) -> None:
        """Recompute every inner node from the leaves (after a bulk load)."""
        lo = self.n_leaves
        while lo > 1:
            lo >>= 1
            self._recompute(lo)

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix value v in [0, total), the leaf j with cumsum[j-1] <= v < cumsum[j]."""
        return self.find_values(np.array(prefix, dtype=np.float64))[0]

    def find_values(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`find` on a float64 array (left unchanged); returns (leaves, their values).

        Draws whose prefix values are close lie on neighbouring paths, so ordering the batch by
        prefix (e.g. stratum by stratum) makes each level's gather nearly sequential."""
        leaf = self._descend(v.copy())
        q = np.take(self.tree, leaf + self.n_leaves, mode="wrap")
        # Rounding can push v a hair past a subtree's sum into an empty leaf (e.g. v just below
        # the total, with zero leaves at the end). Rare: redo those with the guarded descent.
        empty = q <= 0
        if empty.any():
            leaf[empty] = self._descend_guarded(v[empty])
            q[empty] = np.take(self.tree, leaf[empty] + self.n_leaves)
        return leaf, q

    def _descend(self, v: np.ndarray) -> np.ndarray:
        """The leaf each v falls in, one level of the whole batch at a time (v is consumed).

        Per level: the left child's sum; go right where v >= it, subtracting it there (v - 0 = v
        where going left, so this is exactly the per-item textbook arithmetic)."""
        # The choice is taken from the sign bit of d = v - left as an int64 mask, so no step
        # mixes dtypes (numpy casts a bool operand through a buffer: 2-3x the cost of the step).
        # With gradual underflow v - left is never 0 unless v == left, so the sign of d is set
        # exactly where v < left: the textbook's comparison, bit for bit.
        tree = self.tree
        node = np.ones(v.shape, dtype=np.int64)  # the root
        left = np.empty(v.shape, dtype=np.float64)
        d = np.empty(v.shape, dtype=np.float64)
        right = np.empty(v.shape, dtype=np.int64)
        left_bits, d_bits = left.view(np.int64), d.view(np.int64)
        for _ in range(self.depth):
            np.add(node, node, out=node)  # the left child
            np.take(tree, node, out=left, mode="wrap")  # nodes are in range: no checks
            np.subtract(v, left, out=d)
            np.invert(d_bits, out=right)
            np.right_shift(right, 63, out=right)  # -1 where v >= left (go right), else 0
            np.bitwise_and(left_bits, right, out=left_bits)  # left where going right, else +0.0
            np.subtract(v, left, out=v)
            np.subtract(node, right, out=node)  # the child taken
        return node - self.n_leaves

    def _descend_guarded(self, v: np.ndarray) -> np.ndarray:
        """`_descend` that never steps into an empty right subtree (the rare redo of draws that
        rounding pushed into an empty leaf)."""
        node = np.ones(v.shape, dtype=np.int64)
        left_sum = np.empty(v.shape, dtype=np.float64)
        right = np.empty(v.shape, dtype=np.bool_)
        for _ in range(self.depth):
            node <<= 1  # the left child
            np.take(self.tree, node, out=left_sum, mode="wrap")
            np.greater_equal(v, left_sum, out=right)
            right &= np.take(self.tree, node + 1) > 0
            left_sum *= right
            v -= left_sum
            node += right
        return node - self.n_leaves
