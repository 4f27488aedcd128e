"""PER and uniform replay against hand-computed buffers."""

from __future__ import annotations

import io

import numpy as np
import pytest

from fedhub.rl import replay

SCHEMA = {
    "x": ((), np.float32),
    "obs": ((2,), np.float32),
    "episode_id": ((), np.int64),
    "ep_outcome": ((), np.int8),
    "ep_closest": ((), np.float32),
}


def rows(n, start=0, episode=None):
    x = np.arange(start, start + n, dtype=np.float32)
    return {
        "x": x,
        "obs": np.stack([x, -x], axis=1),
        "episode_id": np.full(n, 0) if episode is None else np.asarray(episode),
    }


def hand_built_per(beta=1.0):
    """4 slots with α = 0.5, ε = 0.5 and |δ| chosen so q = p^α = [1, 2, 4, 2]: P = [1, 2, 4, 2] / 9."""
    buf = replay.make_replay("per", 4, SCHEMA, alpha=0.5, beta=beta, eps=0.5)
    idx = buf.add(rows(4))
    buf.update_priorities(idx, [0.5, 3.5, 15.5, 3.5])  # p = [1, 4, 16, 4]
    return buf


def test_per_probabilities_and_is_weights_are_the_hand_computed_ones():
    # Prepare
    buf = hand_built_per(beta=0.5)
    # Execute
    probs = buf.probabilities()
    s = buf.sample(9, np.random.default_rng(0), k=3)
    # Assert: w_i = (N P(i))^-β / max w = (q_i / q_min)^-β
    np.testing.assert_allclose(probs, np.array([1, 2, 4, 2]) / 9)
    expected_w = {0: 1.0, 1: 2**-0.5, 2: 0.5, 3: 2**-0.5}
    np.testing.assert_allclose(s.weights, np.vectorize(expected_w.get)(s.indices), rtol=1e-6)
    assert s.weights.dtype == np.float32 and s.indices.dtype == np.int64


def test_per_stratified_draw_visits_each_slice_of_the_mass():
    # Prepare: cumulative q = [1, 3, 7, 9]; b = 9 strata of width 1 each hit one known slot.
    buf = hand_built_per()
    # Execute
    s = buf.sample(9, np.random.default_rng(1), k=5)
    # Assert
    assert s.indices.shape == (5, 9)
    np.testing.assert_array_equal(s.indices, np.tile([0, 1, 1, 2, 2, 2, 2, 3, 3], (5, 1)))
    np.testing.assert_array_equal(s.data["x"], s.indices.astype(np.float32))
    assert s.data["obs"].shape == (5, 9, 2)


def test_per_sampling_frequencies_match_p_chi_square():
    # Prepare: b = 1 removes the stratification, so this checks the sum-tree search itself.
    buf = hand_built_per()
    n = 20_000
    # Execute
    s = buf.sample(1, np.random.default_rng(2), k=n)
    counts = np.bincount(s.indices.ravel(), minlength=4)
    # Assert: chi-square with 3 dof, 0.1 % critical value 16.27; uniform sampling scores ~ 4000.
    expected = n * np.array([1, 2, 4, 2]) / 9
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 16.27, (counts, chi2)


def test_new_transitions_enter_at_max_priority_and_fifo_overwrites_oldest():
    # Prepare
    buf = hand_built_per()
    # Execute: a fifth row overwrites slot 0 (FIFO) at the max priority p = 16 -> q = 4.
    idx = buf.add(rows(1, start=10))
    # Assert
    np.testing.assert_array_equal(idx, [0])
    assert len(buf) == 4
    np.testing.assert_allclose(buf.probabilities(), np.array([4, 2, 4, 2]) / 12)
    assert buf.gather(np.array([0, 1]))["x"].tolist() == [10.0, 1.0]


def test_repeated_indices_in_a_priority_update_keep_one_value_and_tree_sums_stay_exact():
    # Prepare
    buf = replay.make_replay("per", 5, SCHEMA, alpha=1.0, eps=1e-6)
    buf.add(rows(5))
    # Execute: slot 3 twice with the same |δ| (as K learners scoring from one θ would)
    buf.update_priorities(np.array([[3, 1], [3, 4]]), np.array([[2.0, 1.0], [2.0, 0.5]]))
    # Assert: untouched slots keep the initial max priority 1, total is the exact sum.
    expected = np.array([1.0, 1.0 + 1e-6, 1.0, 2.0 + 1e-6, 0.5 + 1e-6])
    np.testing.assert_allclose(buf.probabilities(), expected / expected.sum())
    assert buf._tree.total == pytest.approx(expected.sum())


@pytest.mark.parametrize("n", [1, 7, 1000])
def test_sum_tree_find_matches_searchsorted_on_random_priorities(n):
    # Prepare
    rng = np.random.default_rng(n)
    tree = replay.SumTree(n)
    values = rng.random(n) * (rng.random(n) < 0.8)  # some zero leaves
    values[0] = max(values[0], 0.1)
    tree.set(np.arange(n), values)
    prefix = rng.random(5000) * values.sum()
    # Execute
    found = tree.find(prefix)
    # Assert
    expected = np.searchsorted(np.cumsum(values), prefix, side="right")
    np.testing.assert_array_equal(found, expected)
    assert (values[found] > 0).all()


def test_uniform_replay_same_interface_ones_weights_uniform_frequencies():
    # Prepare
    buf = replay.make_replay("uniform", 8, SCHEMA)
    buf.add(rows(4))
    # Execute
    s = buf.sample(50, np.random.default_rng(3), k=40)
    buf.update_priorities(s.indices, np.ones(s.indices.shape))  # accepted, no effect
    counts = np.bincount(s.indices.ravel(), minlength=4)
    # Assert
    assert s.indices.shape == (40, 50) and s.indices.max() < 4
    np.testing.assert_array_equal(s.weights, 1.0)
    expected = 2000 / 4
    assert ((counts - expected) ** 2 / expected).sum() < 16.27


def test_update_episodes_writes_back_only_the_named_episodes():
    # Prepare
    buf = replay.make_replay("per", 10, SCHEMA)
    buf.add(rows(6, episode=[7, 7, 3, 9, 3, 7]))
    # Execute
    n = buf.update_episodes(np.array([7, 3]), ep_outcome=np.array([1, 2]), ep_closest=np.array([0.5, 8.0]))
    # Assert
    got = buf.gather(np.arange(6))
    assert n == 5
    assert got["ep_outcome"].tolist() == [1, 1, 2, 0, 2, 1]
    np.testing.assert_array_equal(got["ep_closest"][[0, 1, 2, 4, 5]], [0.5, 0.5, 8.0, 8.0, 0.5])
    assert np.isnan(got["ep_closest"][3])  # episode 9 still running


def test_state_dict_round_trips_through_npz_without_pickle():
    # Prepare
    buf = hand_built_per(beta=0.7)
    buf.update_episodes([0], ep_outcome=1)
    f = io.BytesIO()
    # Execute
    np.savez(f, **buf.state_dict())
    f.seek(0)
    with np.load(f, allow_pickle=False) as z:
        state = dict(z)
    other = replay.make_replay("per", 4, SCHEMA, alpha=0.5, eps=0.5)
    other.load_state_dict(state)
    # Assert
    a, b = buf.sample(3, np.random.default_rng(5), k=4), other.sample(3, np.random.default_rng(5), k=4)
    np.testing.assert_array_equal(a.indices, b.indices)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.data["ep_outcome"], b.data["ep_outcome"])
    assert other.beta == 0.7 and other.max_priority == buf.max_priority and len(other) == 4


def test_bad_input_is_rejected_with_names():
    # Prepare
    buf = replay.make_replay("per", 4, SCHEMA)
    # Execute / Assert
    with pytest.raises(ValueError, match="allowed"):
        replay.make_replay("prio", 4, SCHEMA)
    with pytest.raises(KeyError, match="missing columns \\['obs'\\]"):
        buf.add({"x": np.zeros(2), "episode_id": np.zeros(2)})
    with pytest.raises(KeyError, match="unknown columns \\['y'\\]"):
        buf.add({**rows(2), "y": np.zeros(2)})
    with pytest.raises(ValueError, match="empty"):
        buf.sample(2, np.random.default_rng(0))
    buf.add(rows(2))
    with pytest.raises(IndexError):
        buf.update_priorities([3], [1.0])  # slot 3 holds nothing yet
    with pytest.raises(ValueError):
        buf.set_beta(1.5)


def test_beta_anneals_linearly_to_one():
    assert replay.beta_at(0, 11, 0.4) == pytest.approx(0.4)
    assert replay.beta_at(5, 11, 0.4) == pytest.approx(0.7)
    assert replay.beta_at(10, 11, 0.4) == pytest.approx(1.0)
    assert replay.beta_at(50, 11, 0.4) == pytest.approx(1.0)


def test_sum_tree_sparse_updates_keep_every_inner_node_exact():
    # Prepare: few updates into a big tree exercise the per-node path, many the per-level path.
    rng = np.random.default_rng(9)
    tree = replay.SumTree(1000)
    tree.set(np.arange(1000), rng.random(1000))
    # Execute
    for m in (3, 10, 600):
        tree.set(rng.integers(0, 1000, m), rng.random(m))
    # Assert: identical to rebuilding every inner node from the leaves
    fresh = replay.SumTree(1000)
    fresh.leaves()[:] = tree.leaves()
    fresh.rebuild()
    np.testing.assert_array_equal(tree.tree, fresh.tree)


def test_sum_tree_find_never_returns_an_empty_leaf_at_the_top_of_the_mass():
    # Prepare: the total is not exactly representable as a sum of the leaves' partial sums,
    # and the last leaves are empty (a buffer that is not full yet).
    tree = replay.SumTree(8)
    tree.set(np.arange(5), [0.1, 0.2, 0.3, 0.7, 0.1])
    prefix = np.array([np.nextafter(tree.total, 0.0), tree.total, 0.0])
    # Execute
    found = tree.find(prefix)
    # Assert
    assert found.tolist() == [4, 4, 0]


def _per_item_draw(tree_values: np.ndarray, n_leaves: int, v: float) -> int:
    """The textbook per-item descent (one draw, plain Python floats): the reference arithmetic."""
    node = 1
    while node < n_leaves:
        left = 2 * node
        if v >= tree_values[left]:
            v -= tree_values[left]
            node = left + 1
        else:
            node = left
    return node - n_leaves


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_per_batched_draws_and_weights_equal_the_per_item_reference_bit_for_bit(seed):
    # Prepare: a partly filled buffer with uneven priorities (the batched descent runs stratum by
    # stratum over all K·b draws at once; the reference walks each draw alone).
    rng = np.random.default_rng(seed)
    buf = replay.make_replay("per", 3000, SCHEMA, alpha=0.6, beta=0.4)
    buf.add(rows(2500))
    buf.update_priorities(np.arange(2500), rng.exponential(size=2500) * (rng.random(2500) < 0.95))
    k, b = 7, 33
    # Execute
    indices, weights = buf.sample_indices(b, np.random.default_rng(seed + 10), k=k)
    # Assert: the same uniforms, stratified, through the per-item descent give the same slots.
    tree, total = buf._tree, buf._tree.total
    u = np.random.default_rng(seed + 10).random((k, b))
    prefix = np.minimum((np.arange(b) + u) * (total / b), np.nextafter(total, 0.0))
    values = tree.tree.tolist()
    expected = np.array([[_per_item_draw(values, tree.n_leaves, float(x)) for x in row] for row in prefix])
    np.testing.assert_array_equal(indices, expected)
    q = tree.leaves()[expected]
    np.testing.assert_array_equal(weights, ((q / tree.leaves()[:2500].min()) ** -0.4).astype(np.float32))
    assert indices.flags.c_contiguous and weights.flags.c_contiguous


def test_the_descent_takes_the_textbook_branch_on_every_tie_and_tiny_gap():
    # Prepare: the cases where the batched descent's sign-bit choice could part from the
    # textbook's `v >= left`: prefix values exactly on a partial sum (ties), empty subtrees
    # (left sums of 0, v of 0), subnormal priorities (gaps below the smallest normal float),
    # and the top of the mass.
    tree = replay.SumTree(37)
    leaves = np.zeros(37)
    leaves[[3, 4, 9, 20, 21, 30]] = [0.5, 5e-324, 1e-310, 0.25, 2.5e-308, 1.0]
    tree.set(np.arange(37), leaves)
    values = tree.tree.tolist()
    partial = np.cumsum(leaves)
    prefix = np.concatenate([
        [0.0, 5e-324, 1e-310, np.nextafter(tree.total, 0.0)],
        partial[partial < tree.total],
        np.nextafter(partial, 0.0), np.nextafter(partial, 2.0),
        tree.tree[2:tree.n_leaves],  # every inner node's sum, as a residual-free prefix
    ])
    prefix = prefix[(prefix >= 0) & (prefix < tree.total)]
    # Execute
    found = tree.find(prefix)
    # Assert: the per-item reference's leaf on every one of them, and never an empty leaf
    expected = [_per_item_draw(values, tree.n_leaves, float(v)) for v in prefix]
    for v, e, f in zip(prefix, expected, found.tolist(), strict=True):
        if leaves[e] > 0:
            assert f == e, f"prefix {v!r}: leaf {f}, the textbook walk's {e}"
        else:  # rounding led the textbook into an empty leaf: the guarded redo stays left of it
            assert leaves[f] > 0 and f < e, f"prefix {v!r}: leaf {f}"
    assert sum(leaves[e] > 0 for e in expected) >= 20  # most cases are compared exactly


@pytest.mark.parametrize("m", [1, 5, 40, 300, 5000])
def test_batched_priority_updates_equal_per_item_updates(m):
    # Prepare: m updates with repeats into a 1000-leaf tree: small m takes the gathered path for
    # the lower levels, large m recomputes whole levels (SumTree.FULL_LEVEL_RATIO).
    rng = np.random.default_rng(m)
    tree = replay.SumTree(1000)
    tree.set(np.arange(1000), rng.random(1000))
    idx = rng.integers(0, 1000, m)
    values = rng.random(m)
    reference = tree.tree.copy()
    # Execute
    tree.set(idx, values)
    # Assert: the textbook per-item update (leaf, then each ancestor from its two children), in
    # order, so a repeated slot keeps its last value.
    for i, val in zip(idx, values, strict=True):
        node = int(i) + tree.n_leaves
        reference[node] = val
        while node > 1:
            node //= 2
            reference[node] = reference[2 * node] + reference[2 * node + 1]
    np.testing.assert_array_equal(tree.tree, reference)


def test_gather_keeps_numpys_index_rules_outside_the_stored_range():
    # Prepare
    buf = replay.make_replay("uniform", 4, SCHEMA)
    buf.add(rows(4))
    # Execute / Assert: in range (the fast path), a negative slot (from the end), past the end.
    assert buf.gather(np.array([[1, 3]]))["x"].tolist() == [[1.0, 3.0]]
    assert buf.gather(np.array([-1]))["x"].tolist() == [3.0]
    with pytest.raises(IndexError):
        buf.gather(np.array([4]))


def test_a_record_holds_every_column_aligned_and_apart():
    # Prepare: columns of every item size, listed narrowest first
    schema = {"flag": ((), np.bool_), "small": ((3,), np.int8), "x": ((), np.float32),
              "obs": ((5,), np.float32), "id": ((), np.int64), "two": ((2,), np.float64),
              "wide": ((), np.longdouble)}
    # Act
    dt = replay.record_dtype(schema)
    # Assert: the schema's order, each field aligned, no two fields sharing a byte
    assert list(dt.names) == list(schema)
    taken = np.zeros(dt.itemsize, bool)
    for name, (shape, dtype) in schema.items():
        field, offset = dt.fields[name][:2]
        assert field == np.dtype((dtype, shape)) and offset % np.dtype(dtype).alignment == 0
        assert not taken[offset:offset + field.itemsize].any()
        taken[offset:offset + field.itemsize] = True
    align = max(8, *(np.dtype(d).alignment for _, d in schema.values()))
    assert dt.itemsize % align == 0 and dt.itemsize - taken.sum() < align  # padding: the tail's
    records = np.zeros(3, dt)
    assert all(records[name].flags.aligned for name in schema)


def test_a_gather_names_its_columns_and_draws_the_same_slots_either_way():
    # Prepare
    def filled():
        buf = replay.make_replay("per", 64, SCHEMA, alpha=0.6, beta=0.4)
        buf.add(rows(50))
        buf.update_priorities(np.arange(50), np.linspace(0.1, 3.0, 50))
        return buf
    whole, part = filled(), filled()
    # Act
    a = whole.sample(4, np.random.default_rng(3), k=3)
    b = part.sample(4, np.random.default_rng(3), k=3, columns=["obs", "x"])
    # Assert: the same draw, only the named columns, each its own contiguous array
    assert np.array_equal(a.indices, b.indices) and np.array_equal(a.weights, b.weights)
    assert sorted(b.data) == ["obs", "x"]
    for c in b.data:
        assert np.array_equal(a.data[c], b.data[c]) and b.data[c].flags.c_contiguous
        assert b.data[c].shape == (3, 4, *SCHEMA[c][0]) and b.data[c].base is None
    assert np.array_equal(a.data["obs"][..., 0], a.indices.astype(np.float32))  # slot i holds x = i
    with pytest.raises(KeyError, match="unknown columns"):
        part.sample(4, np.random.default_rng(3), columns=["nope"])
    with pytest.raises(KeyError, match="unknown columns"):
        part.gather(np.array([1]), columns=["obs", "nope"])


def test_rows_are_the_stored_slots_in_order_and_writing_them_changes_nothing():
    # Prepare: a ring that wrapped (slots 0-1 rewritten)
    buf = replay.make_replay("uniform", 6, SCHEMA)
    buf.add(rows(6))
    buf.add(rows(2, start=100))
    # Act
    got = buf.rows()
    got["x"][:] = -1.0
    # Assert
    assert buf.rows()["x"].tolist() == [100.0, 101.0, 2.0, 3.0, 4.0, 5.0]
    assert buf.rows()["obs"][:, 1].tolist() == [-100.0, -101.0, -2.0, -3.0, -4.0, -5.0]
    assert np.isnan(buf.rows()["ep_closest"]).all()  # the episode columns' default until written
