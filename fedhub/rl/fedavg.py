"""Weighted federated averaging of parameter dicts (McMahan et al. 2017), pure numpy.

One function serves both aggregation levels of EC-HFRL: a cluster head averages its K active
learners' local models, the global server averages the cluster models. Aggregation is plain
FedAvg and never looks at replay statistics (paper §IV-A).

    theta = fedavg([p0, p1, p2])                    # list of Params, equal weights
    theta = fedavg(stacked, weights=[1, 2, 1])      # stacked Params: every array is [K, ...]
    theta = fedavg(cluster_models, names=["c0", "c1"])  # names appear in error messages
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

Params = dict[str, np.ndarray]

__all__ = ["FedAvgError", "Params", "fedavg"]


class FedAvgError(ValueError):
    """An update cannot be averaged: non-finite values, mismatched keys or shapes, bad weights."""


def fedavg(
    updates: Sequence[Mapping[str, np.ndarray]] | Mapping[str, np.ndarray],
    weights: Sequence[float] | np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> Params:
    """Return the weighted average Σ_k w_k θ_k / Σ_k w_k as float32 Params.

    `updates` is either a list of K Params or one *stacked* Params whose arrays all carry a
    leading axis of length K (a single dict is always read as stacked). `weights` (default
    equal) must be finite, non-negative and not all zero; they are normalised here. `names`
    labels the K contributors in error messages (default: "learner <k>").
    The average is accumulated in float64 so the result does not depend on the order of updates.
    """
    stacked = isinstance(updates, Mapping)
    if stacked:
        k = _stacked_count(updates)
    else:
        updates = list(updates)
        k = len(updates)
        if k == 0:
            raise FedAvgError("fedavg needs at least one update, got an empty list")
    labels = _labels(names, k)
    w = _weights(weights, k, labels)

    if stacked:
        return _average_stacked(updates, w, labels)
    return _average_list(updates, w, labels)


def _labels(names: Sequence[str] | None, k: int) -> list[str]:
    if names is None:
        return [f"learner {i}" for i in range(k)]
    names = [str(n) for n in names]
    if len(names) != k:
        raise FedAvgError(f"got {len(names)} names for {k} updates; pass one name per update")
    return names


def _weights(weights, k: int, labels: list[str]) -> np.ndarray:
    if weights is None:
        return np.full(k, 1.0 / k)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (k,):
        raise FedAvgError(f"weights must have shape ({k},) (one per update), got {w.shape}")
    bad = np.flatnonzero(~np.isfinite(w) | (w < 0))
    if bad.size:
        i = int(bad[0])
        raise FedAvgError(f"weight of {labels[i]} is {w[i]!r}; weights must be finite and >= 0")
    total = w.sum()
    if total <= 0:
        raise FedAvgError("all weights are zero; at least one update must have a positive weight")
    return w / total


def _stacked_count(updates: Mapping[str, np.ndarray]) -> int:
    if not updates:
        raise FedAvgError("fedavg needs at least one parameter, got an empty stacked dict")
    counts = {}
    for key, arr in updates.items():
        arr = np.asarray(arr)
        if arr.ndim == 0:
            raise FedAvgError(
                f"stacked params need a leading axis [K, ...]; {key!r} is a scalar. "
                "Pass a list of Params to average unstacked models."
            )
        counts[key] = arr.shape[0]
    ks = set(counts.values())
    if len(ks) != 1:
        raise FedAvgError(f"stacked params disagree on K (leading axis): {counts}")
    k = ks.pop()
    if k == 0:
        raise FedAvgError("stacked params have K = 0 updates")
    return k


def _average_stacked(updates: Mapping[str, np.ndarray], w: np.ndarray, labels: list[str]) -> Params:
    out: Params = {}
    for key, arr in updates.items():
        arr = np.asarray(arr)
        # np.dot of the weights and the [K, n] rows is what tensordot(w, arr, axes=1) calls,
        # without its axis bookkeeping (~20 µs a parameter): the same BLAS call, the same floats.
        flat = arr.astype(np.float64, copy=False).reshape(len(w), -1)
        avg = np.dot(w, flat).reshape(arr.shape[1:])
        if not np.isfinite(avg).all():
            _reject_non_finite(key, arr, labels)
        out[key] = avg.astype(np.float32)
    return out


def _reject_non_finite(key: str, stacked: np.ndarray, labels: list[str]) -> None:
    """Raise for the first update whose `key` holds a non-finite value.

    The averages are tested instead of every value: with finite weights >= 0 that sum to 1 and
    float32 values (|x| <= 3.4e38), every partial sum of the float64 average is bounded by the
    largest |x|, so an average is finite exactly when all the values averaged into it are (a
    NaN or inf, even times a weight of 0, makes it NaN or inf)."""
    rows = np.asarray(stacked).reshape(len(labels), -1)
    i = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
    raise FedAvgError(f"update of {labels[i]} has non-finite values in {key!r}; rejected")


def _average_list(
    updates: list[Mapping[str, np.ndarray]], w: np.ndarray, labels: list[str]
) -> Params:
    ref = updates[0]
    ref_keys = set(ref)
    if not ref_keys:
        raise FedAvgError(f"update of {labels[0]} has no parameters")
    shapes = {key: np.shape(ref[key]) for key in ref}
    # Names and shapes are validated before averaging; values by the averages they give.
    for i, upd in enumerate(updates):
        keys = set(upd)
        if keys != ref_keys:
            missing, extra = sorted(ref_keys - keys), sorted(keys - ref_keys)
            raise FedAvgError(
                f"update of {labels[i]} has different parameter names than {labels[0]}: "
                f"missing {missing}, unexpected {extra}"
            )
        for key in ref:
            arr = np.asarray(upd[key])
            if arr.shape != shapes[key]:
                raise FedAvgError(
                    f"update of {labels[i]}: {key!r} has shape {arr.shape}, "
                    f"expected {shapes[key]} (as in {labels[0]})"
                )
    out: Params = {}
    for key in ref:
        acc = np.zeros(shapes[key], dtype=np.float64)
        for wi, upd in zip(w, updates, strict=True):
            acc += wi * np.asarray(upd[key], dtype=np.float64)
        if not np.isfinite(acc).all():  # see _reject_non_finite: the sum tells
            _reject_non_finite(key, np.stack([np.asarray(u[key]) for u in updates]), labels)
        out[key] = acc.astype(np.float32)
    return out
