"""Paper metrics (fedhub/metrics.py) on hand-built buffers where every value is known."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
from scipy import stats

from fedhub.protocol import metrics


def test_ucr_hand_values():
    # Prepare: K = 2, b = 3; distinct {0, 1, 2, 3}
    idx = np.array([[0, 1, 2], [2, 3, 3]])
    # Execute / Assert
    assert metrics.ucr(idx) == pytest.approx(4 / 6)
    assert metrics.ucr(np.full((4, 8), 7)) == pytest.approx(1 / 32)  # everyone drew one transition
    assert metrics.ucr(np.arange(32).reshape(4, 8)) == 1.0
    with pytest.raises(ValueError, match=r"\[K, b\]"):
        metrics.ucr(np.arange(5))


@pytest.mark.parametrize(
    ("b", "R"), [(64, 64), (100, 41), (256, 16), (4096, 1), (5000, 1), (8, 512)]
)
def test_n_pool_draws_reaches_4096(b, R):
    # Execute / Assert: smallest R with R * b >= 4096
    assert metrics.n_pool_draws(b) == R


def _pool():
    indices = np.array([[5, 3, 9, 5], [1, 3, 7, 2]])
    td_abs = np.array([[0.9, 0.2, 0.5, 0.9], [0.1, 0.2, 0.8, 0.3]])
    return indices, td_abs  # distinct scores: 1:.1 2:.3 3:.2 5:.9 7:.8 9:.5


@pytest.mark.parametrize(
    ("p", "expected"), [(0.5, [5, 7, 9]), (0.05, [5]), (1.0, [5, 7, 9, 2, 3, 1])]
)
def test_high_td_subset_keeps_top_fraction_of_distinct(p, expected):
    # Prepare
    indices, td_abs = _pool()
    # Execute
    subset = metrics.high_td_subset(indices, td_abs, p=p)
    # Assert
    assert subset.tolist() == expected


def test_high_td_subset_scores_and_ties():
    # Prepare: index 5 drawn twice with different scores -> mean 0.6; 2 and 4 tie
    indices = np.array([5, 5, 2, 4, 0])
    td_abs = np.array([0.9, 0.3, 0.7, 0.7, 0.0])
    # Execute
    idx, td = metrics.high_td_subset(indices, td_abs, p=0.75, return_td=True)
    # Assert: ceil(0.75 * 4) = 3; the tie goes to the lower index first
    assert idx.tolist() == [2, 4, 5]
    np.testing.assert_allclose(td, [0.7, 0.7, 0.6])


def test_high_td_subset_five_percent_of_100_is_5():
    # Prepare: 100 distinct transitions with |δ| = index
    indices = np.arange(100)
    # Execute
    subset = metrics.high_td_subset(indices, indices.astype(float), p=0.05)
    # Assert
    assert subset.tolist() == [99, 98, 97, 96, 95]


def test_high_td_subset_rejects_bad_input():
    # Execute / Assert
    with pytest.raises(ValueError, match="fraction"):
        metrics.high_td_subset(np.arange(4), np.ones(4), p=5)
    with pytest.raises(ValueError, match="same shape"):
        metrics.high_td_subset(np.arange(4), np.ones(3))
    with pytest.raises(ValueError, match=">= 0"):
        metrics.high_td_subset(np.arange(2), np.array([1.0, -1.0]))


def test_ker_hand_value():
    # Prepare: P(κ | T_p) = 3/4, P(κ | D) = 2/8
    kappa_subset = np.array([True, True, False, True])
    kappa_all = np.array([1, 0, 0, 0, 0, 0, 0, 1])
    # Execute / Assert
    assert metrics.ker(kappa_subset, kappa_all) == pytest.approx(0.5)
    assert metrics.ker([0, 0], [1, 1, 0, 0]) == pytest.approx(-0.5)
    with pytest.raises(ValueError, match=r"\{0, 1\}"):
        metrics.ker([2], [1])


def test_ktc_hand_value():
    # Execute / Assert: (2 + 1) / (2 + 1 + 1)
    assert metrics.ktc([1, 0, 1], [2.0, 1.0, 1.0]) == pytest.approx(0.75)
    assert metrics.ktc([0, 0], [1.0, 3.0]) == 0.0
    assert math.isnan(metrics.ktc([1, 0], [0.0, 0.0]))
    with pytest.raises(ValueError, match="same shape"):
        metrics.ktc([1, 0], [1.0])


def test_ker_ktc_on_a_hand_built_buffer():
    # Prepare: buffer of 10; κ = 1 for 0..2; pooled draws over 0..9, |δ| = 10 - index (0 is largest)
    kappa = np.zeros(10, dtype=bool)
    kappa[:3] = True
    pooled = np.array([[0, 1, 4, 9], [2, 3, 4, 8], [0, 5, 6, 7]])
    # Execute: distinct 0..9 -> p = 0.4 keeps ceil(4) = {0, 1, 2, 3}
    subset, td = metrics.high_td_subset(pooled, 10.0 - pooled, p=0.4, return_td=True)
    # Assert: KER = 3/4 - 3/10; KTC = (10 + 9 + 8) / (10 + 9 + 8 + 7)
    assert subset.tolist() == [0, 1, 2, 3]
    assert metrics.ker(kappa[subset], kappa) == pytest.approx(0.45)
    assert metrics.ktc(kappa[subset], td) == pytest.approx(27 / 34)


def test_success_rate_uses_outcome_code_one():
    # Execute / Assert: codes 1 SUCCESS, 2 HAZARD_FAILURE, 4 TIMEOUT, 0 RUNNING
    assert metrics.success_rate(np.array([1, 2, 1, 4, 0], dtype=np.int8)) == pytest.approx(0.4)
    assert metrics.success_rate([2, 3]) == 0.0
    with pytest.raises(ValueError, match="non-empty"):
        metrics.success_rate([])


@pytest.mark.skipif(
    importlib.util.find_spec("fedhub.envs") is None, reason="fedhub.envs not built yet"
)
def test_success_code_matches_the_env():
    # Prepare
    envs = pytest.importorskip("fedhub.envs")
    outcome = getattr(envs, "Outcome", None)
    if outcome is None:
        pytest.skip("fedhub.envs has no Outcome yet")
    # Execute / Assert
    assert int(outcome.SUCCESS) == metrics.SUCCESS


def test_spearman_hand_value_and_p_value():
    # Prepare: rank differences d = (0, 1, -1, 0): ρ = 1 - 6 * 2 / (4 * (16 - 1)) = 0.8
    x, y = [1.0, 2.0, 3.0, 4.0], [10.0, 30.0, 20.0, 40.0]
    t = 0.8 * math.sqrt(2 / (1 - 0.64))
    # Execute
    res = metrics.spearman(x, y)
    # Assert: the p-value is the two-sided t-test of ρ with n - 2 degrees of freedom
    assert res.rho == pytest.approx(0.8)
    assert res.pvalue == pytest.approx(2 * stats.t.sf(t, df=2))
    assert metrics.spearman([1, 2, 3, 4, 5], [5, 4, 3, 2, 1]).rho == pytest.approx(-1.0)
    assert all(math.isnan(v) for v in metrics.spearman([1, 2, 3], [2, 2, 2]))


def test_stage_series_latches_refinement():
    # Prepare: window 2 -> rolling means .1 .2 .45 .75 .55 .15
    history = [0.1, 0.3, 0.6, 0.9, 0.2, 0.1]
    # Execute
    latched = metrics.stage_series(history, threshold=0.5, window=2)
    free = metrics.stage_series(history, threshold=0.5, window=2, latch=False)
    # Assert
    assert latched == ["discovery"] * 3 + ["refinement"] * 3
    assert free == ["discovery"] * 3 + ["refinement"] * 2 + ["discovery"]
    assert metrics.detect_stage(history, threshold=0.5, window=2) == "refinement"
    assert metrics.detect_stage([], threshold=0.5) == "discovery"
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metrics.stage_series([1.5])


def test_actors_and_metrics_do_not_import_scipy():
    # Prepare: a fresh interpreter, as an actor (or the forkserver preloading for actors) is
    import subprocess
    import sys

    code = ("import sys, importlib\n"
            "from fedhub.job import driver as run\n"
            "for m in run.preload_modules(): importlib.import_module(m)\n"
            "print('scipy' in sys.modules)")
    # Execute
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # Assert: scipy is imported where it is used (Spearman in the report), not by every actor
    assert out.stdout.strip() == "False"
    assert metrics.spearman([1, 2, 3], [1, 3, 2]).rho == pytest.approx(0.5)


def test_ker_ktc_leaves_unresolved_transitions_out():
    # Prepare: slots 0-3 resolved (one key), slots 4-7 of an episode still in flight; the
    # unresolved slot 4 has the largest |δ| of its minibatch.
    kappa = np.array([1, 0, 0, 0, 0, 0, 0, 0], bool)
    resolved = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)
    idx = np.array([[0, 1, 4, 5], [4, 1, 2, 3], [6, 7, 6, 7]])
    td = np.array([[3.0, 1.0, 9.0, 1.0], [9.0, 2.0, 1.0, 1.0], [5.0, 5.0, 5.0, 5.0]])
    # Execute
    k, c, size = metrics.ker_ktc(idx, td, kappa, p=0.25, estimator="per_minibatch",
                                 resolved=resolved)
    kp, _, _ = metrics.ker_ktc(idx, td, kappa, p=0.25, estimator="pooled", resolved=resolved)
    # Assert: P(κ | D) = 1/4 over the resolved four; row 0 keeps slot 0 (κ), row 1 slot 1 (not),
    # row 2 has no resolved draw and is skipped.
    assert k == pytest.approx(((1 - 0.25) + (0 - 0.25)) / 2) and size == 1
    assert c == pytest.approx(0.5)
    assert kp == pytest.approx(1 - 0.25)  # pooled over slots 0-3: ceil(0.25·4) = 1, slot 0
    # Negative control: counted as κ = 0 instead, the in-flight slots dilute P(κ | D) to 1/8 and
    # the top-|δ| slot 4 displaces slot 0.
    k0, _, _ = metrics.ker_ktc(idx, td, kappa, p=0.25, estimator="per_minibatch")
    assert k0 != pytest.approx(k)
    nothing = metrics.ker_ktc(idx, td, kappa, resolved=np.zeros(8, bool))
    assert np.isnan(nothing[0]) and nothing[2] == 0


def test_stage_at_fixed_schedule_and_auto():
    hist = [0.1, 0.9, 0.9]
    assert metrics.stage_at("refinement", 0, []) == "refinement"
    assert metrics.stage_at("discovery", 99, hist, threshold=0.5, window=2) == "discovery"
    assert metrics.stage_at("schedule", 49, hist, switch_round=50) == "discovery"
    assert metrics.stage_at("schedule", 50, [], switch_round=50) == "refinement"
    assert metrics.stage_at("auto", 10, hist, threshold=0.5, window=2) == "refinement"
    assert metrics.stage_at("auto", 10, hist[:1], threshold=0.5, window=2) == "discovery"
    with pytest.raises(ValueError, match="switch_round"):
        metrics.stage_at("schedule", 3, [])
    with pytest.raises(ValueError, match="stage mode"):
        metrics.stage_at("late", 3, [])


def test_per_minibatch_ker_all_rows_at_once_equals_row_by_row_bit_for_bit():
    # Prepare: draws with repeats, ties, zero |δ| rows and unresolved slots, many shapes
    rng = np.random.default_rng(7)
    vectorised = 0
    for _ in range(400):
        n, b, r = int(rng.integers(1, 200)), int(rng.choice([1, 2, 8, 16, 64, 140])), int(rng.integers(1, 30))
        idx = rng.integers(0, n, (r, b))
        td = np.round(rng.exponential(size=(r, b)), int(rng.integers(1, 4))) * (rng.random((r, b)) < 0.8)
        kap, ok = rng.random(n) < 0.3, rng.random(n) < 0.8
        p = float(rng.choice([0.01, 0.05, 0.2, 1.0]))
        # Execute: both paths
        fast = metrics.per_minibatch_terms(idx, td, kap, ok, p, path="rows")
        slow = metrics.per_minibatch_terms(idx, td, kap, ok, p, path="loop")
        if fast is None:  # a subset too large for the sequential sums: the loop answers
            continue
        vectorised += 1
        # Assert: the same floats, not merely close
        for a, c in zip(fast, slow, strict=True):
            assert a.shape == c.shape and np.array_equal(a, c)
    # Negative control: the comparison ran on most cases, not only on fallbacks
    assert vectorised > 200
    assert metrics.per_minibatch_terms(np.zeros((2, 256), np.int64), np.ones((2, 256)),
                                       np.ones(1, bool), np.ones(1, bool), 0.05, path="rows") is None
