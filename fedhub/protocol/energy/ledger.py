"""The per-UAV energy ledger (joules per round, cluster, UAV and term) and `LearningEnergy`, which
books one cluster round's learning terms into it."""

from __future__ import annotations

import numpy as np

from fedhub.protocol.energy.terms import (
    AGG_PARTS,
    TERMS,
    TRAIN_MODELS,
    agg_energy,
    comm_energy,
    train_energy,
    train_energy_measured,
)

# ---------------------------------------------------------------------------- ledger


class EnergyLedger:
    """Joules per (round, cluster, UAV, term), stored as one dense float64 array.

    Shape [rounds, clusters, cluster_size, 4]: 8 bytes × 4 terms per UAV and round, e.g. 8 MB for
    4 clusters × 64 UAVs × 1000 rounds. The array grows as entries arrive (doubling along rounds),
    so `add` is a vectorised `np.add.at` with no Python object per entry, and every total is a
    sum over the same array, hence always equal to the sum of its parts.
    """

    AXES = ("round", "cluster", "uav", "term")

    def __init__(self, n_clusters: int | None = None, cluster_size: int | None = None):
        c = int(n_clusters or 1)
        u = int(cluster_size or 1)
        self._e = np.zeros((16, c, u, len(TERMS)), dtype=np.float64)
        self._extent = [0, 0, 0]  # rounds, clusters, uavs actually used

    # -- writing

    def add(self, round: int, cluster: int, uav_ids, term: str, joules) -> None:
        """Add `joules` (scalar or one per UAV) of `term` to each of `uav_ids` in (round, cluster).

        Repeated UAV ids accumulate. Joules must be finite and >= 0.
        """
        if term not in TERMS:
            raise ValueError(f"unknown energy term {term!r}; allowed: {list(TERMS)}")
        for name, v in (("round", round), ("cluster", cluster)):
            if not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
        ids = np.atleast_1d(np.asarray(uav_ids))
        if ids.size == 0:
            return
        if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0:
            raise ValueError(f"uav_ids must be a 1-D array of integers >= 0, got {uav_ids!r}")
        j = np.asarray(joules, dtype=np.float64)
        if j.ndim > 1 or (j.ndim == 1 and j.shape != ids.shape):
            raise ValueError(
                f"joules must be a scalar or have shape {ids.shape} (one per UAV), got {j.shape}"
            )
        if not np.isfinite(j).all() or (j < 0).any():
            raise ValueError(f"{term} energy must be finite and >= 0 J, got {joules!r}")
        self._grow(int(round) + 1, int(cluster) + 1, int(ids.max()) + 1)
        np.add.at(
            self._e[int(round), int(cluster), :, TERMS.index(term)],
            ids,
            np.broadcast_to(j, ids.shape),
        )

    def clear_round(self, round: int, cluster: int | None = None) -> None:
        """Forget every entry of `round` (of one cluster, or all): a round run again (after a
        failed attempt) books its energy once."""
        if 0 <= int(round) < self._e.shape[0]:
            if cluster is None:
                self._e[int(round)] = 0.0
            elif int(cluster) < self._e.shape[1]:
                self._e[int(round), int(cluster)] = 0.0

    def _grow(self, r: int, c: int, u: int) -> None:
        cap_r, cap_c, cap_u, _ = self._e.shape
        if r > cap_r or c > cap_c or u > cap_u:
            new_r = cap_r if r <= cap_r else max(r, 2 * cap_r)
            new = np.zeros((new_r, max(cap_c, c), max(cap_u, u), len(TERMS)))
            new[:cap_r, :cap_c, :cap_u] = self._e
            self._e = new
        self._extent = [max(self._extent[0], r), max(self._extent[1], c), max(self._extent[2], u)]

    # -- reading

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(rounds, clusters, UAVs per cluster, terms) covered by entries so far."""
        return (*self._extent, len(TERMS))

    def array(self) -> np.ndarray:
        """Read-only view [rounds, clusters, uav, term] of every entry, J."""
        r, c, u = self._extent
        view = self._e[:r, :c, :u]
        view = view.view()
        view.flags.writeable = False
        return view

    def totals_array(self, by=("term",)) -> np.ndarray:
        """Totals as an array whose axes are `by` (a subset of AXES, in the order given), J."""
        by = tuple(by)
        bad = [a for a in by if a not in self.AXES]
        if bad or len(set(by)) != len(by):
            raise ValueError(f"by must be distinct axes from {list(self.AXES)}, got {list(by)}")
        a = self.array()
        keep = [self.AXES.index(x) for x in by]
        summed = a.sum(axis=tuple(i for i in range(4) if i not in keep))
        # summed keeps the AXES order of the remaining axes; permute to the order of `by`.
        order = sorted(keep)
        return np.transpose(summed, [order.index(i) for i in keep]) if keep else summed

    def totals(self, by=("term",)):
        """Totals, J, grouped by `by` (subset of ("round", "cluster", "uav", "term")).

        Returns a float for `by=()`, else a dict: keys are the term name / integer index for one
        axis, tuples for several. "uav" alone sums the same local id over clusters; use
        ("cluster", "uav") for individual UAVs.
        """
        arr = self.totals_array(by)
        if not by:
            return float(arr)
        by = tuple(by)
        out = {}
        for idx in np.ndindex(arr.shape):
            key = tuple(
                TERMS[i] if axis == "term" else int(i) for axis, i in zip(by, idx, strict=True)
            )
            out[key[0] if len(key) == 1 else key] = float(arr[idx])
        return out

    def round_terms(self, round: int, cluster: int | None = None) -> dict[str, float]:
        """{"fly", "train", "comm", "agg", "total"} of one round, J, for one cluster or all (None)."""
        if not isinstance(round, (int, np.integer)) or round < 0:
            raise ValueError(f"round must be an integer >= 0, got {round!r}")
        return self._terms(slice(round, round + 1), cluster)

    def cumulative_terms(
        self, through_round: int | None = None, cluster: int | None = None
    ) -> dict[str, float]:
        """{"fly", "train", "comm", "agg", "total"} summed over rounds 0..through_round (default all), J."""
        stop = None if through_round is None else int(through_round) + 1
        return self._terms(slice(0, stop), cluster)

    def uav_totals(self) -> np.ndarray:
        """Cumulative joules per UAV over all rounds and terms, [clusters, cluster_size]."""
        return self.array().sum(axis=(0, 3))

    def _terms(self, rounds: slice, cluster: int | None) -> dict[str, float]:
        a = self.array()[rounds]
        if cluster is not None:
            if not isinstance(cluster, (int, np.integer)) or cluster < 0:
                raise ValueError(f"cluster must be an integer >= 0, got {cluster!r}")
            a = a[:, cluster : cluster + 1]
        per_term = a.sum(axis=(0, 1, 2)) if a.size else np.zeros(len(TERMS))
        out = {t: float(per_term[i]) for i, t in enumerate(TERMS)}
        out["total"] = float(per_term.sum())
        return out

    # -- checkpoints

    def state_dict(self) -> dict:
        """numpy/JSON-only state: the entries array and the term order."""
        return {"version": 1, "terms": list(TERMS), "energy_j": np.array(self.array())}

    def load_state_dict(self, state: dict) -> None:
        """Restore entries saved by `state_dict` (replaces everything in this ledger)."""
        if list(state.get("terms", [])) != list(TERMS):
            raise ValueError(
                f"ledger state has terms {state.get('terms')!r}, expected {list(TERMS)}"
            )
        e = np.asarray(state["energy_j"], dtype=np.float64)
        if e.ndim != 4 or e.shape[3] != len(TERMS):
            raise ValueError(
                f"ledger state energy_j must be [rounds, clusters, uavs, {len(TERMS)}], got {e.shape}"
            )
        if not np.isfinite(e).all() or (e < 0).any():
            raise ValueError("ledger state energy_j must be finite and >= 0")
        r, c, u, _ = e.shape
        self._e = np.zeros((max(16, r), max(1, c), max(1, u), len(TERMS)))
        self._e[:r, :c, :u] = e
        self._extent = [r, c, u]


class LearningEnergy:
    """The learning-side energy terms of one cluster round (E_train, E_comm, E_agg), post hoc.

    `profiles`: a `Profiles` (compute + radio); `b`, `local_steps`: the round's minibatch size and
    local gradient steps; `member_to_ch_m`, `ch_to_server_m`: link distances in metres;
    `train_model`: "time" (E_train = each learner's measured compute seconds × power, passed to
    `add_round`) or "flops" (the FLOP estimate, the same every round).
    """

    def __init__(self, profiles, b: int, local_steps: int, member_to_ch_m: float,
                 ch_to_server_m: float, train_model: str = "flops"):
        if train_model not in TRAIN_MODELS:
            raise ValueError(f"train_model {train_model!r} unknown; allowed: {list(TRAIN_MODELS)}")
        self.profiles = profiles
        self.b, self.local_steps = int(b), int(local_steps)
        self.d_member, self.d_server = float(member_to_ch_m), float(ch_to_server_m)
        self.train_model = train_model

    def add_round(self, ledger: EnergyLedger, t: int, cluster: int, learners, ch: int,
                  theta: dict, train_seconds=None, carried: dict | None = None) -> dict[str, float]:
        """E_train and E_comm for each active learner, E_agg for the CH UAV, into `ledger`.
        `train_seconds`: each learner's measured compute time (required with train_model =
        time). `carried`: arrays that travel and are averaged with θ (a federated optimiser
        state's moments): they add to what is sent and averaged, not to the training FLOPs.
        Returns E_agg's two parts {agg_ch, agg_server}, J (their sum is the agg booked)."""
        compute, radio = self.profiles.compute, self.profiles.radio
        n_params = int(sum(v.size for v in theta.values()))
        payload = [*theta.values(), *(carried or {}).values()]
        n_averaged = int(sum(np.size(v) for v in payload))
        n_bytes = int(sum(np.asarray(v).nbytes for v in payload))
        learners = np.asarray(learners, np.int64)
        if self.train_model == "time":
            if train_seconds is None or np.shape(train_seconds) not in ((), learners.shape):
                raise ValueError(f"train_model = time needs train_seconds, one per learner "
                                 f"({learners.size}), got {train_seconds!r}")
            e_train = train_energy_measured(train_seconds, compute)
        else:
            e_train = train_energy(n_params, self.b, self.local_steps, compute)
        ledger.add(t, cluster, learners, "train", e_train)
        # Each active learner sends its local model to the CH and receives the broadcast.
        ledger.add(t, cluster, learners, "comm", comm_energy(n_bytes, self.d_member, radio))
        # The CH UAV: the member link (receive the K uploads, average, broadcast once) and the
        # server link (send the cluster model up, receive the global model).
        parts = {
            "agg_ch": float(agg_energy(len(learners), n_averaged, compute, radio=radio,
                                       distances_m=np.full(len(learners), self.d_member),
                                       n_bytes=n_bytes)),
            "agg_server": float(comm_energy(n_bytes, self.d_server, radio)),
        }
        ledger.add(t, cluster, [int(ch)], "agg", parts["agg_ch"] + parts["agg_server"])
        return parts


# ---------------------------------------------------------------------------- run totals


class EnergyTotals:
    """The run's running energy as the global server keeps it: joules per term (`TERMS`, their
    total and the two aggregation links `AGG_PARTS`) summed over clusters and rounds, and joules
    per UAV (what energy-aware LEACH reads as spent battery)."""

    KEYS = (*TERMS, "total", *AGG_PARTS)

    def __init__(self, clusters: int, uavs_per_cluster: int):
        self.terms: dict[str, float] = dict.fromkeys(self.KEYS, 0.0)
        self.per_uav = np.zeros((int(clusters), int(uavs_per_cluster)))

    def add(self, cluster: int, terms: dict, uav_energy) -> None:
        """One cluster's round: its {term: J} and its joules per UAV."""
        for k in self.KEYS:
            self.terms[k] = self.terms.get(k, 0.0) + float(terms.get(k, 0.0))
        e = np.asarray(uav_energy, np.float64)
        self.per_uav[int(cluster), : e.size] += e

    def residual(self, battery_j: float) -> np.ndarray:
        """Each UAV's battery left, relative to the least-used member of its cluster: a UAV that
        has spent a full battery more than it counts as empty."""
        spent = self.per_uav - self.per_uav.min(axis=1, keepdims=True)
        return np.maximum(float(battery_j) - spent, 0.0)

    def state_dict(self) -> dict:
        return {"energy_total": dict(self.terms), "uav_energy": self.per_uav.tolist()}

    def load_state_dict(self, state: dict) -> None:
        self.terms = {k: float(v) for k, v in state["energy_total"].items()}
        self.per_uav = np.asarray(state["uav_energy"], dtype=np.float64)
