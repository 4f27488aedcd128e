"""FedAvg (fedhub/rl/fedavg.py): weighted means, both input layouts, and every rejection path."""

from __future__ import annotations

import numpy as np
import pytest

from fedhub.rl.fedavg import FedAvgError, fedavg


def _params(w: float, b: float) -> dict[str, np.ndarray]:
    return {
        "l0.weight": np.full((2, 3), w, dtype=np.float32),
        "l0.bias": np.full((2,), b, dtype=np.float32),
    }


def test_equal_weights_is_the_plain_mean():
    # Prepare
    updates = [_params(1.0, 10.0), _params(2.0, 20.0), _params(6.0, 0.0)]
    # Execute
    avg = fedavg(updates)
    # Assert: (1 + 2 + 6) / 3 = 3, (10 + 20 + 0) / 3 = 10
    np.testing.assert_array_equal(avg["l0.weight"], np.full((2, 3), 3.0, dtype=np.float32))
    np.testing.assert_array_equal(avg["l0.bias"], np.full((2,), 10.0, dtype=np.float32))
    assert all(v.dtype == np.float32 for v in avg.values())


def test_weights_are_normalised():
    # Prepare: weights 1 and 3 -> 0.25 and 0.75
    updates = [_params(4.0, 0.0), _params(8.0, 4.0)]
    # Execute
    avg = fedavg(updates, weights=[1, 3])
    # Assert
    np.testing.assert_allclose(avg["l0.weight"], 0.25 * 4 + 0.75 * 8)
    np.testing.assert_allclose(avg["l0.bias"], 3.0)


def test_stacked_equals_list_of_params():
    # Prepare
    rng = np.random.default_rng(0)
    updates = [
        {
            "l0.weight": rng.normal(size=(4, 3)).astype(np.float32),
            "l0.bias": rng.normal(size=4).astype(np.float32),
        }
        for _ in range(5)
    ]
    stacked = {k: np.stack([u[k] for u in updates]) for k in updates[0]}
    w = rng.uniform(0.1, 2.0, size=5)
    # Execute
    from_list, from_stack = fedavg(updates, weights=w), fedavg(stacked, weights=w)
    # Assert: same answer, and it matches a direct numpy weighted average
    for k in updates[0]:
        np.testing.assert_allclose(from_list[k], from_stack[k], rtol=1e-6)
        np.testing.assert_allclose(
            from_stack[k], np.average(stacked[k], axis=0, weights=w), rtol=1e-5
        )
        assert from_stack[k].shape == updates[0][k].shape


def test_single_update_is_returned_unchanged():
    # Prepare
    p = _params(1.5, -2.0)
    # Execute
    avg = fedavg([p])
    # Assert
    for k in p:
        np.testing.assert_array_equal(avg[k], p[k])


@pytest.mark.parametrize("stacked", [False, True])
def test_non_finite_update_is_rejected_naming_the_learner(stacked):
    # Prepare: learner 2 diverged
    updates = [_params(1.0, 1.0), _params(1.0, 1.0), _params(1.0, 1.0)]
    updates[2]["l0.bias"][1] = np.nan
    arg = {k: np.stack([u[k] for u in updates]) for k in updates[0]} if stacked else updates
    # Execute / Assert: default label, then the caller's names
    with pytest.raises(FedAvgError, match=r"learner 2 .*non-finite.*l0\.bias"):
        fedavg(arg)
    with pytest.raises(FedAvgError, match=r"uav-17"):
        fedavg(arg, names=["uav-3", "uav-9", "uav-17"])


def test_inf_is_rejected_too():
    # Prepare
    bad = _params(1.0, 1.0)
    bad["l0.weight"][0, 0] = np.inf
    # Execute / Assert
    with pytest.raises(FedAvgError, match="cluster 1"):
        fedavg([_params(0.0, 0.0), bad], names=["cluster 0", "cluster 1"])


@pytest.mark.parametrize("stacked", [False, True])
def test_non_finite_values_are_found_whatever_their_weight_or_size(stacked):
    # The values are judged by the averages they give: a NaN under a zero weight, an inf
    # beside a -inf (whose sum is NaN), and the largest finite float32 values (no overflow in
    # float64) must all come out as before: the first two rejected, the third averaged.
    big = np.finfo(np.float32).max
    cases = [({"a": [1.0, np.nan], "b": [2.0, 3.0]}, [1.0, 0.0], "learner 1 .*'a'"),
             ({"a": [np.inf, -np.inf], "b": [0.0, 0.0]}, None, "learner 0 .*'a'"),
             ({"a": [1.0, 1.0], "b": [2.0, np.inf]}, [0.5, 0.5], "learner 1 .*'b'")]
    for values, weights, match in cases:
        ups = [{k: np.array([v[i]], np.float32) for k, v in values.items()} for i in range(2)]
        arg = {k: np.stack([u[k] for u in ups]) for k in ups[0]} if stacked else ups
        with pytest.raises(FedAvgError, match=match):
            fedavg(arg, weights=weights)
    ups = [{"a": np.array([big, -big], np.float32)}, {"a": np.array([big, -big], np.float32)}]
    arg = {"a": np.stack([u["a"] for u in ups])} if stacked else ups
    np.testing.assert_array_equal(fedavg(arg)["a"], [big, -big])


def test_mismatched_keys_are_rejected():
    # Prepare
    odd = _params(1.0, 1.0)
    odd["l1.bias"] = odd.pop("l0.bias")
    # Execute / Assert
    with pytest.raises(
        FedAvgError, match=r"learner 1 .*missing \['l0\.bias'\].*unexpected \['l1\.bias'\]"
    ):
        fedavg([_params(1.0, 1.0), odd])


def test_mismatched_shapes_are_rejected():
    # Prepare
    odd = _params(1.0, 1.0)
    odd["l0.weight"] = np.ones((3, 2), dtype=np.float32)
    # Execute / Assert
    with pytest.raises(
        FedAvgError, match=r"learner 1: 'l0\.weight' has shape \(3, 2\), expected \(2, 3\)"
    ):
        fedavg([_params(1.0, 1.0), odd])


def test_stacked_with_inconsistent_k_is_rejected():
    # Prepare
    stacked = {"l0.weight": np.ones((3, 2, 2), np.float32), "l0.bias": np.ones((2, 2), np.float32)}
    # Execute / Assert
    with pytest.raises(FedAvgError, match="disagree on K"):
        fedavg(stacked)


@pytest.mark.parametrize(
    ("weights", "match"),
    [
        ([1.0], r"shape \(2,\)"),
        ([1.0, -1.0], "learner 1"),
        ([0.0, 0.0], "all weights are zero"),
        ([1.0, np.nan], "finite"),
    ],
)
def test_bad_weights_are_rejected(weights, match):
    # Prepare
    updates = [_params(1.0, 1.0), _params(2.0, 2.0)]
    # Execute / Assert
    with pytest.raises(FedAvgError, match=match):
        fedavg(updates, weights=weights)


def test_empty_and_mismatched_names_are_rejected():
    # Execute / Assert
    with pytest.raises(FedAvgError, match="at least one"):
        fedavg([])
    with pytest.raises(FedAvgError, match="2 names for 1 updates"):
        fedavg([_params(1.0, 1.0)], names=["a", "b"])


def test_zero_weight_excludes_an_update():
    # Prepare
    updates = [_params(5.0, 5.0), _params(100.0, 100.0)]
    # Execute
    avg = fedavg(updates, weights=[1.0, 0.0])
    # Assert
    np.testing.assert_array_equal(avg["l0.weight"], updates[0]["l0.weight"])


def test_the_average_is_the_float64_weighted_sum_bit_for_bit():
    """FedAvg's average is Σ w_k θ_k in float64 as `np.tensordot(w, θ, axes=1)` computes it,
    then float32: bit for bit over random K, shapes (0-d parameters per update included)
    and magnitudes, stacked and as a list."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        k = int(rng.integers(1, 70))
        ups = {f"p{i}": (rng.standard_normal((k, *shape)) * 10.0 ** float(rng.integers(-3, 4)))
               .astype(np.float32)
               for i, shape in enumerate(tuple(int(x) for x in rng.integers(1, 40, size=int(n)))
                                         for n in rng.integers(0, 3, size=3))}
        w = rng.random(k)
        ref = {key: np.tensordot(w / w.sum(), v.astype(np.float64), axes=1).astype(np.float32)
               for key, v in ups.items()}
        for got in (fedavg(ups, weights=w),
                    fedavg([{key: v[i] for key, v in ups.items()} for i in range(k)], weights=w)):
            for key in ups:
                assert got[key].shape == ref[key].shape and got[key].dtype == np.float32
                assert np.array_equal(got[key], ref[key]), key
