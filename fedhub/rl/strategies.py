"""Aggregation strategies: one interface for both levels of EC-HFRL, the update check, faults.

A cluster head aggregates its K active learners' local models; the global server aggregates the
cluster models. Both go through the same `Aggregator`: first the update check (`UpdateCheck`:
non-finite values and outlying delta norms are rejected, the round goes on with the rest), then
a `Strategy`, which configures the round for the learners, aggregates what was accepted and may
evaluate the result. Pure numpy (pydantic for the parameters); nothing here knows processes.

    agg = Aggregator(make("trimmed_mean", trim=0.25), UpdateCheck())
    out = agg.aggregate(round_, theta, updates, weights=transitions, names=names)
    out.params      # the new model (None: every update was rejected)
    out.rejected    # [{"index", "name", "reason", "norm", "threshold"}] for `update_rejected` events

`updates` is a list of Params or one stacked Params (every array [n, ...]); `weights` are the
transitions each update really used (a learner's b, a cluster's delivered transitions).

Strategies and their references (docs/strategies.md has the formulas):

| name | rule | reference |
|---|---|---|
| `fedavg` | Σ w_k θ_k / Σ w_k (w = transitions used) | McMahan et al., AISTATS 2017 |
| `fedprox` | FedAvg; each learner adds μ/2 ‖w − θ_t‖² to its loss | Li et al., MLSys 2020 |
| `fedadam`, `fedyogi`, `fedadagrad` | server optimiser on the pseudo-gradient Δ = FedAvg − θ_t | Reddi et al., ICLR 2021 |
| `median` | coordinate-wise median | Yin et al., ICML 2018 |
| `trimmed_mean` | coordinate-wise mean without the `trim` fraction at each end | Yin et al., ICML 2018 |
| `krum` | the `m` updates with the lowest Krum score, averaged (m = 1: Krum) | Blanchard et al., NeurIPS 2017 |

A user's own strategy: `name: "pkg.mod:Class"`, a subclass of `Strategy` (its `Params` model
declares and checks its parameters).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from fedhub.rl import fedavg as fedavg_mod
from fedhub.rl import optstate

Params = dict[str, np.ndarray]
Updates = Sequence[Mapping[str, np.ndarray]] | Mapping[str, np.ndarray]

__all__ = ["Aggregated", "Aggregator", "Byzantine", "STRATEGIES", "Strategy", "StrategyError",
           "UpdateCheck", "corrupt", "make", "params_model", "resolve"]


class StrategyError(ValueError):
    """A strategy that cannot be built: unknown name, bad parameter (`key` names it)."""

    def __init__(self, message: str, key: str | None = None):
        self.key = key
        super().__init__(message)


class _NoParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ---- helpers on updates -------------------------------------------------------------------------


def count(updates: Updates) -> int:
    """Number of updates in a list or a stacked Params."""
    if isinstance(updates, Mapping):
        return int(np.shape(next(iter(updates.values())))[0]) if updates else 0
    return len(updates)


def subset(updates: Updates, idx: Sequence[int]) -> Updates:
    """The updates at positions `idx`, in the same form (all of them: the object itself)."""
    idx = [int(i) for i in idx]
    if idx == list(range(count(updates))):
        return updates
    if isinstance(updates, Mapping):
        return {k: np.asarray(v)[idx] for k, v in updates.items()}
    return [updates[i] for i in idx]


def stacked(updates: Updates, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """Stacked float64 arrays [n, ...] per parameter name."""
    if isinstance(updates, Mapping):
        return {k: np.asarray(updates[k], np.float64) for k in keys}
    return {k: np.stack([np.asarray(u[k], np.float64) for u in updates]) for k in keys}


def flat_deltas(reference: Mapping[str, np.ndarray], updates: Updates) -> np.ndarray:
    """[n, P] float64: every update minus the reference, flattened over all parameters."""
    keys = sorted(reference)
    s = stacked(updates, keys)
    n = count(updates)
    return np.concatenate([(s[k] - np.asarray(reference[k], np.float64)).reshape(n, -1)
                           for k in keys], axis=1)


def _unflatten(reference: Mapping[str, np.ndarray], flat: np.ndarray) -> Params:
    out, pos = {}, 0
    for k in sorted(reference):
        ref = np.asarray(reference[k])
        out[k] = (ref.astype(np.float64) + flat[pos:pos + ref.size].reshape(ref.shape)).astype(np.float32)
        pos += ref.size
    return {k: out[k] for k in reference}


# ---- the interface ------------------------------------------------------------------------------


class Strategy:
    """One aggregation rule (Flower's `Strategy`, reduced to what a round of EC-HFRL needs).

    `configure_round` says what the learners do differently this round (sent with every local
    update request); `aggregate` turns the accepted updates into the next model; `evaluate`
    decides whether (and may add to how) the new model is evaluated. A strategy that keeps state
    across rounds (`stateful = True`: the server optimisers) exposes it as arrays through
    `state_dict` / `load_state_dict`, which the global server commits with θ every round.
    """

    name: ClassVar[str] = ""
    stateful: ClassVar[bool] = False
    #: The next model is a weighted mean of the updates (or a server step on it); only then may
    #: optimiser moments be averaged beside it (`dqn.optimizer_state`). A user's says so itself.
    averages: ClassVar[bool] = False
    Params: ClassVar[type[BaseModel]] = _NoParams

    def __init__(self, **params: Any):
        try:
            self.params = self.Params.model_validate(params)
        except ValidationError as exc:
            err = exc.errors(include_url=False)[0]
            key = ".".join(str(x) for x in err["loc"]) or None
            allowed = ", ".join(self.Params.model_fields) or "none"
            raise StrategyError(f"{err['msg']} (got {err.get('input')!r}; parameters of "
                                f"{self.name or type(self).__name__}: {allowed})", key) from None

    def configure_round(self, round_: int) -> dict[str, float]:
        """Options for this round's local updates (FedProx: `{"prox_mu": μ}`)."""
        return {}

    def aggregate(self, round_: int, reference: Params, updates: Updates,
                  weights: np.ndarray) -> Params:
        """The next model from the accepted updates (n ≥ 1) and their weights (> 0)."""
        raise NotImplementedError

    def evaluate(self, round_: int, scheduled: bool) -> bool:
        """Whether the aggregated model is evaluated this round (default: the protocol's
        schedule, every E rounds and the last)."""
        return scheduled

    def state_dict(self) -> dict[str, np.ndarray]:
        return {}

    def load_state_dict(self, state: Mapping[str, np.ndarray]) -> None:
        return None


class FedAvg(Strategy):
    """Σ w_k θ_k / Σ w_k with w_k the transitions update k used (McMahan et al. 2017)."""

    name = "fedavg"
    averages = True

    def aggregate(self, round_, reference, updates, weights):
        return fedavg_mod.fedavg(updates, weights=weights)


class _ProxParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    mu: float = Field(0.01, ge=0.0)
    """μ of the proximal term μ/2 ‖w − θ_t‖² added to every learner's local loss"""


class FedProx(FedAvg):
    """FedAvg whose learners add μ/2 ‖w − θ_t‖² to their loss (Li et al. 2020)."""

    name = "fedprox"
    Params = _ProxParams

    def configure_round(self, round_):
        return {"prox_mu": float(self.params.mu)}


class _OptParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    eta: float = Field(0.01, gt=0.0, le=10.0)
    """server learning rate η"""
    beta1: float = Field(0.9, ge=0.0, lt=1.0)
    """momentum of the pseudo-gradient, β1"""
    beta2: float = Field(0.99, ge=0.0, lt=1.0)
    """decay of the second moment, β2 (FedAdam, FedYogi)"""
    tau: float = Field(1e-3, gt=0.0)
    """adaptivity τ: added to √v, and v starts at τ²"""


class _ServerOpt(Strategy):
    """Adaptive federated optimisation (Reddi et al. 2021, Algorithm 2): Δ_t = FedAvg(updates)
    − θ_t is a pseudo-gradient; m ← β1 m + (1−β1) Δ; v by the variant; θ ← θ + η m / (√v + τ).
    m starts at 0, v at τ²; no bias correction (as in the paper)."""

    stateful = True
    averages = True
    Params = _OptParams

    def __init__(self, **params):
        super().__init__(**params)
        self.m: dict[str, np.ndarray] = {}
        self.v: dict[str, np.ndarray] = {}
        self.steps = 0

    def _second_moment(self, v: np.ndarray, d2: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def aggregate(self, round_, reference, updates, weights):
        p = self.params
        avg = fedavg_mod.fedavg(updates, weights=weights)
        out, m_new, v_new = {}, {}, {}
        for k, ref in reference.items():
            ref64 = np.asarray(ref, np.float64)
            delta = np.asarray(avg[k], np.float64) - ref64
            m = self.m.get(k, np.zeros_like(ref64))
            v = self.v.get(k, np.full_like(ref64, p.tau ** 2))
            m = p.beta1 * m + (1.0 - p.beta1) * delta
            v = self._second_moment(v, delta * delta)
            out[k] = (ref64 + p.eta * m / (np.sqrt(v) + p.tau)).astype(np.float32)
            m_new[k], v_new[k] = m, v
        # New arrays, never written in place: a caller that kept the old state can roll back.
        self.m, self.v, self.steps = m_new, v_new, self.steps + 1
        return out

    def state_dict(self):
        out = {f"m/{k}": v for k, v in self.m.items()}
        out.update({f"v/{k}": v for k, v in self.v.items()})
        out["steps"] = np.asarray(self.steps, np.int64)
        return out

    def load_state_dict(self, state):
        self.m = {k[2:]: np.asarray(v, np.float64) for k, v in state.items() if k.startswith("m/")}
        self.v = {k[2:]: np.asarray(v, np.float64) for k, v in state.items() if k.startswith("v/")}
        self.steps = int(state.get("steps", 0))


class FedAdam(_ServerOpt):
    """v ← β2 v + (1−β2) Δ²."""

    name = "fedadam"

    def _second_moment(self, v, d2):
        b2 = self.params.beta2
        return b2 * v + (1.0 - b2) * d2


class FedYogi(_ServerOpt):
    """v ← v − (1−β2) Δ² sign(v − Δ²): v grows no faster than additively (Zaheer et al. 2018)."""

    name = "fedyogi"

    def _second_moment(self, v, d2):
        return v - (1.0 - self.params.beta2) * d2 * np.sign(v - d2)


class FedAdagrad(_ServerOpt):
    """v ← v + Δ²."""

    name = "fedadagrad"

    def _second_moment(self, v, d2):
        return v + d2


class Median(Strategy):
    """Coordinate-wise median of the updates, unweighted (Yin et al. 2018)."""

    name = "median"

    def aggregate(self, round_, reference, updates, weights):
        s = stacked(updates, list(reference))
        return {k: np.median(s[k], axis=0).astype(np.float32) for k in reference}


class _TrimParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    trim: float = Field(0.1, ge=0.0, lt=0.5)
    """fraction β of the updates cut at each end of every coordinate: ⌊β n⌋ lowest and highest"""


class TrimmedMean(Strategy):
    """Coordinate-wise mean after dropping the ⌊β n⌋ lowest and highest values (Yin et al. 2018);
    at least one value is always kept."""

    name = "trimmed_mean"
    Params = _TrimParams

    def aggregate(self, round_, reference, updates, weights):
        n = count(updates)
        cut = min(int(np.floor(self.params.trim * n)), (n - 1) // 2)
        s = stacked(updates, list(reference))
        out = {}
        for k in reference:
            srt = np.sort(s[k], axis=0)
            out[k] = srt[cut:n - cut].mean(axis=0).astype(np.float32)
        return out


class _KrumParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    f: int = Field(1, ge=0)
    """assumed number f of Byzantine updates: a score sums the n − f − 2 nearest distances"""
    m: int = Field(1, ge=1)
    """updates selected (lowest scores) and averaged with their weights; 1 is Krum"""


class Krum(Strategy):
    """(Multi-)Krum (Blanchard et al. 2017): score_i = Σ of the squared distances from update i
    to its n − f − 2 nearest others (at least 1); the m lowest-scored updates are averaged with
    their weights. The guarantee needs n > 2f + 2; with fewer updates the rule still runs with
    one neighbour (docs/strategies.md)."""

    name = "krum"
    Params = _KrumParams

    def select(self, reference: Params, updates: Updates) -> np.ndarray:
        """Indices of the selected updates, lowest score first."""
        n = count(updates)
        if n == 1:
            return np.zeros(1, np.int64)
        x = flat_deltas(reference, updates)
        sq = np.einsum("ij,ij->i", x, x)
        d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (x @ x.T), 0.0)
        np.fill_diagonal(d2, np.inf)
        nb = max(1, min(n - 1, n - self.params.f - 2))
        scores = np.sort(d2, axis=1)[:, :nb].sum(axis=1)
        return np.argsort(scores, kind="stable")[:min(self.params.m, n)]

    def aggregate(self, round_, reference, updates, weights):
        idx = self.select(reference, updates)
        return fedavg_mod.fedavg(subset(updates, idx), weights=np.asarray(weights)[idx])


STRATEGIES: dict[str, type[Strategy]] = {c.name: c for c in (
    FedAvg, FedProx, FedAdam, FedYogi, FedAdagrad, Median, TrimmedMean, Krum)}


def resolve(name: str) -> type[Strategy]:
    """The class of a built-in name or of an import path `pkg.mod:Class`."""
    if name in STRATEGIES:
        return STRATEGIES[name]
    if ":" not in name:
        raise StrategyError(f"unknown strategy {name!r}: allowed {', '.join(STRATEGIES)} or an "
                            "import path pkg.mod:Class", "name")
    mod, _, attr = name.partition(":")
    try:
        cls = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as exc:
        raise StrategyError(f"cannot import strategy {name!r}: {exc}", "name") from None
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise StrategyError(f"{name!r} is not a subclass of fedhub.rl.strategies.Strategy", "name")
    return cls


def params_model(name: str) -> type[BaseModel]:
    return resolve(name).Params


def make(name: str = "fedavg", **params: Any) -> Strategy:
    """A strategy by name (built-in or `pkg.mod:Class`) with its parameters checked."""
    return resolve(name)(**params)


# ---- the update check ---------------------------------------------------------------------------


@dataclass(frozen=True)
class UpdateCheck:
    """Which updates count. Rejected: any non-finite value; or, among the finite ones, when at
    least `min_updates` of them are there, a delta norm ‖θ_k − θ_t‖₂ above
    max(`norm_factor` × median of the round's finite delta norms, `norm_floor`)."""

    enabled: bool = True
    norm_factor: float = 10.0
    norm_floor: float = 1e-3
    min_updates: int = 3

    def check(self, reference: Params, updates: Updates, names: Sequence[str]) -> tuple[list[int], list[dict]]:
        """(accepted indices, rejected records)."""
        n = count(updates)
        if not self.enabled:
            return list(range(n)), []
        finite, sq = np.ones(n, bool), np.zeros(n)
        for k, ref in reference.items():  # per parameter, in float32: one pass, no big copies
            arr = updates[k] if isinstance(updates, Mapping) else np.stack([u[k] for u in updates])
            d = (np.asarray(arr, np.float32) - np.asarray(ref, np.float32)).reshape(n, -1)
            with np.errstate(invalid="ignore", over="ignore"):
                part = np.einsum("ij,ij->i", d, d)
            odd = np.flatnonzero(~np.isfinite(part))  # NaN/inf in it, or a square overflowed
            finite[odd] &= np.isfinite(d[odd]).all(axis=1)
            sq += part.astype(np.float64)
        rejected = [{"index": int(i), "name": names[i], "reason": "non_finite", "norm": None,
                     "threshold": None} for i in np.flatnonzero(~finite)]
        norms = np.where(finite, np.sqrt(np.where(finite, sq, 0.0)), np.nan)
        ok = np.flatnonzero(finite)
        if len(ok) >= self.min_updates:
            threshold = max(self.norm_factor * float(np.median(norms[ok])), self.norm_floor)
            rejected += [{"index": int(i), "name": names[i], "reason": "norm",
                          "norm": float(norms[i]), "threshold": threshold}
                         for i in ok if norms[i] > threshold]
        bad = {r["index"] for r in rejected}
        return [i for i in range(n) if i not in bad], sorted(rejected, key=lambda r: r["index"])


@dataclass
class Aggregated:
    params: Params | None
    accepted: list[int]
    rejected: list[dict] = field(default_factory=list)
    moments: Params | None = None
    """the accepted updates' optimiser moments averaged with their weights (given moments)"""


class Aggregator:
    """The update check, then the strategy, over one level's updates of a round."""

    def __init__(self, strategy: Strategy | None = None, check: UpdateCheck | None = None):
        self.strategy = strategy or FedAvg()
        self.check = check or UpdateCheck(enabled=False)

    def configure_round(self, round_: int) -> dict[str, float]:
        return self.strategy.configure_round(round_)

    def aggregate(self, round_: int, reference: Params, updates: Updates,
                  weights: Sequence[float] | np.ndarray | None = None,
                  names: Sequence[str] | None = None, moments: Updates | None = None) -> Aggregated:
        """The update check, then the strategy. `moments` (`dqn.optimizer_state: federated`):
        each update's optimiser moments, in the same form as `updates`; the accepted ones are
        averaged with the same weights (`fedhub.rl.optstate`)."""
        n = count(updates)
        if moments is not None and count(moments) != n:
            raise ValueError(f"aggregate: {count(moments)} moment sets for {n} updates")
        names = [str(s) for s in names] if names is not None else [f"update {i}" for i in range(n)]
        w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
        accepted, rejected = self.check.check(reference, updates, names)
        if moments is not None:  # an update whose moments cannot be averaged does not count
            ok = optstate.valid_rows(moments, n)
            rejected = sorted(rejected + [{"index": i, "name": names[i], "reason": "bad_moments",
                                           "norm": None, "threshold": None}
                                          for i in accepted if not ok[i]], key=lambda r: r["index"])
            accepted = [i for i in accepted if ok[i]]
        if not accepted:
            return Aggregated(None, [], rejected)
        wa = w[accepted]
        if not wa.sum() > 0:  # nobody reports what they used: count them alike
            wa = np.ones(len(accepted))
        params = self.strategy.aggregate(round_, reference, subset(updates, accepted), wa)
        avg = None if moments is None else fedavg_mod.fedavg(subset(moments, accepted), weights=wa)
        return Aggregated(params, accepted, rejected, avg)


# ---- Byzantine faults (fault injection for tests and the reliability figures) --------------------


@dataclass(frozen=True)
class Byzantine:
    """What a Byzantine contributor sends instead of its update θ_k (reference θ_t):
    `scale` θ_t + s (θ_k − θ_t); `signflip` θ_t − s (θ_k − θ_t); `nan` all NaN. `level` is
    "learner" (cluster `cluster`, the `index`-th of its K active learners) or "cluster"."""

    mode: str
    factor: float = 1.0
    level: str = "learner"
    cluster: int = 0
    index: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> Byzantine:
        return cls(str(d["mode"]), float(d.get("factor", 1.0)), str(d.get("level", "learner")),
                   int(d.get("cluster", 0)), int(d.get("index", 0)))


def corrupt(update: Mapping[str, np.ndarray], reference: Mapping[str, np.ndarray], mode: str,
            factor: float = 1.0) -> Params:
    """One Byzantine update (see `Byzantine`), float32."""
    out = {}
    for k, ref in reference.items():
        ref64 = np.asarray(ref, np.float64)
        delta = np.asarray(update[k], np.float64) - ref64
        if mode == "scale":
            v = ref64 + factor * delta
        elif mode == "signflip":
            v = ref64 - factor * delta
        elif mode == "nan":
            v = np.full_like(ref64, np.nan)
        else:
            raise ValueError(f"unknown Byzantine mode {mode!r}: allowed scale, signflip, nan")
        out[k] = v.astype(np.float32)
    return out
