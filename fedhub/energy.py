"""Energy of EC-HFRL's learning participation (paper eq. (1)) and the per-UAV energy ledger.

Energy is bookkeeping only: nothing here feeds back into rewards, sampling or aggregation.
For a UAV i in round t the ledger holds four terms, in joules:

- ``fly``   E_fly from the environment's rotary-wing model (`info["energy_fly"]`, summed per round);
- ``train`` E_train = FLOPs / effective FLOP/s × power, FLOPs ≈ 6 · params · samples · local_steps
  (forward 2 + backward 4 FLOPs per parameter and sample, Kaplan et al. 2020);
- ``comm``  E_comm: an active learner uploads its model to the cluster head and receives the
  broadcast model (`comm_energy`);
- ``agg``   E_agg at the cluster head: receiving the K uploads, averaging them (2·K·params FLOPs)
  and broadcasting the result once, at the farthest learner's distance (`agg_energy`).

Radio models (`radio.yaml`): LEACH's first-order model (Heinzelman et al. 2002) or a rate-based
model E = P · bits / R(d) with the Shannon rate R(d) = W log2(1 + SNR(d)) over log-distance path
loss. Compute profiles (`compute.yaml`) give power and effective FLOP/s. docs/energy.md lists
every parameter with unit, default and source.
"""

from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
)

__all__ = [
    "TERMS",
    "ComputeProfile",
    "EnergyLedger",
    "LearningEnergy",
    "EnergyProfileError",
    "FirstOrderRadio",
    "Profiles",
    "ShannonRadio",
    "agg_energy",
    "agg_flops",
    "available_profiles",
    "comm_energy",
    "load_profiles",
    "model_bytes",
    "rx_energy",
    "train_energy",
    "train_flops",
    "tx_energy",
]

TERMS = ("fly", "train", "comm", "agg")
"""Ledger terms, in the order of the ledger's last axis (eq. (1): E_fly + E_train + E_comm + E_agg)."""

TRAIN_FLOPS_PER_PARAM_SAMPLE = 6.0
"""Forward (2) + backward (4) FLOPs per parameter and sample of a dense network."""


class EnergyProfileError(ValueError):
    """A compute/radio profile is unknown, incomplete or has keys or values we do not accept."""


# ---------------------------------------------------------------------------- profiles


def _not_bool(value):
    if isinstance(value, bool):  # pydantic reads True as 1.0; a profile value never is a bool
        raise ValueError("expected a number")
    return value


Number = Annotated[float, BeforeValidator(_not_bool), Field(allow_inf_nan=False)]
"""A finite float; PyYAML leaves 1e-9 (no dot, no sign) a string, which pydantic parses."""
Positive = Annotated[Number, Field(gt=0)]
NonNegative = Annotated[Number, Field(ge=0)]


class _Profile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    description: str = ""
    source: str = ""


class ComputeProfile(_Profile):
    """An embedded computer that trains: power while busy and sustained FLOP/s."""

    power_w: Positive
    """Electrical power while training, W."""
    peak_flops_per_s: Positive
    """Peak FP32 throughput, FLOP/s."""
    utilization: Annotated[Number, Field(gt=0, le=1)]
    """Fraction of the peak a small-MLP training step sustains, in (0, 1]."""

    @property
    def effective_flops_per_s(self) -> float:
        """Sustained FLOP/s = peak × utilization."""
        return self.peak_flops_per_s * self.utilization

    def energy_of(self, flops: float | np.ndarray) -> float | np.ndarray:
        """Joules to execute `flops` FLOPs: time (s) = flops / effective FLOP/s, times power (W)."""
        return np.asarray(flops, dtype=np.float64) / self.effective_flops_per_s * self.power_w


class FirstOrderRadio(_Profile):
    """LEACH's first-order radio: electronics per bit plus a d² / d⁴ amplifier term."""

    model: Literal["first_order"] = "first_order"
    e_elec_j_per_bit: Positive
    """Electronics energy per bit, at the transmitter and at the receiver, J/bit."""
    eps_fs_j_per_bit_m2: Positive
    """Free-space amplifier energy, J/bit/m² (used for d < d0)."""
    eps_mp_j_per_bit_m4: Positive
    """Multipath amplifier energy, J/bit/m⁴ (used for d >= d0)."""

    @property
    def d0_m(self) -> float:
        """Crossover distance sqrt(eps_fs / eps_mp), m."""
        return math.sqrt(self.eps_fs_j_per_bit_m2 / self.eps_mp_j_per_bit_m4)

    def tx(self, bits: float, distance_m) -> np.ndarray:
        d = np.asarray(distance_m, dtype=np.float64)
        amp = np.where(
            d < self.d0_m, self.eps_fs_j_per_bit_m2 * d**2, self.eps_mp_j_per_bit_m4 * d**4
        )
        return bits * (self.e_elec_j_per_bit + amp)

    def rx(self, bits: float, distance_m) -> np.ndarray:
        d = np.asarray(distance_m, dtype=np.float64)
        return np.full(d.shape, bits * self.e_elec_j_per_bit)


class ShannonRadio(_Profile):
    """Rate-based radio: energy = power × airtime, airtime = bits / (W log2(1 + SNR(d)))."""

    model: Literal["shannon"] = "shannon"
    tx_power_w: Positive
    """Radiated power, W (sets the SNR)."""
    tx_circuit_w: NonNegative
    """Electronics power while transmitting, W (added to tx_power_w for the energy)."""
    rx_power_w: Positive
    """Power drawn while receiving, W."""
    bandwidth_hz: Positive
    """Channel bandwidth W, Hz."""
    ref_distance_m: Positive
    """Path-loss reference distance d_ref, m; shorter links are clamped to it."""
    path_loss_ref_db: Number
    """Path loss at d_ref, dB."""
    path_loss_exponent: Positive
    """Log-distance exponent α: PL(d) = PL(d_ref) + 10 α log10(d / d_ref)."""
    noise_psd_dbm_per_hz: Number
    """Noise power spectral density N0, dBm/Hz."""
    noise_figure_db: NonNegative
    """Receiver noise figure, dB."""

    def snr_db(self, distance_m) -> np.ndarray:
        """SNR(d) = P_tx − PL(d) − (N0 + 10 log10 W + NF), dB."""
        d = np.maximum(np.asarray(distance_m, dtype=np.float64), self.ref_distance_m)
        p_tx_dbm = 10.0 * math.log10(self.tx_power_w * 1e3)
        path_loss = self.path_loss_ref_db + 10.0 * self.path_loss_exponent * np.log10(
            d / self.ref_distance_m
        )
        noise_dbm = (
            self.noise_psd_dbm_per_hz + 10.0 * math.log10(self.bandwidth_hz) + self.noise_figure_db
        )
        return p_tx_dbm - path_loss - noise_dbm

    def rate_bps(self, distance_m) -> np.ndarray:
        """Shannon rate R(d) = W log2(1 + SNR(d)), bit/s."""
        return self.bandwidth_hz * np.log2(1.0 + 10.0 ** (self.snr_db(distance_m) / 10.0))

    def tx(self, bits: float, distance_m) -> np.ndarray:
        return (self.tx_power_w + self.tx_circuit_w) * bits / self.rate_bps(distance_m)

    def rx(self, bits: float, distance_m) -> np.ndarray:
        return self.rx_power_w * bits / self.rate_bps(distance_m)


RadioProfile = Annotated[FirstOrderRadio | ShannonRadio, Field(discriminator="model")]
_RADIO_MODELS = {"first_order": FirstOrderRadio, "shannon": ShannonRadio}
_KIND = {"compute": TypeAdapter(ComputeProfile), "radio": TypeAdapter(RadioProfile)}


class Profiles(BaseModel):
    """The compute and radio profile a run uses."""

    model_config = ConfigDict(frozen=True)

    compute: ComputeProfile
    radio: RadioProfile


class _Catalogue(BaseModel):
    """A packaged profile file: the default's name and the profiles by name."""

    model_config = ConfigDict(extra="forbid")

    default: str
    profiles: dict[str, Any]


class _ProfileFile(BaseModel):
    """A user's profile file: each section a packaged profile's name or an inline profile."""

    model_config = ConfigDict(extra="forbid")

    compute: str | dict[str, Any] = "default"
    radio: str | dict[str, Any] = "default"


def _explain(exc: ValidationError, where: str, cls: type[BaseModel]) -> EnergyProfileError:
    """One EnergyProfileError from pydantic's errors: where (file and section), the field, the bad
    value and what is allowed."""
    errs = exc.errors(include_url=False)
    tag = errs[0]["loc"][0] if errs[0]["loc"] else None
    if tag in _RADIO_MODELS:  # a discriminated union puts the radio model first in the path
        cls = _RADIO_MODELS[tag]
        errs = [{**e, "loc": e["loc"][1:]} for e in errs]
    allowed = sorted(set(cls.model_fields) - {"name"})
    unknown = sorted(str(e["loc"][-1]) for e in errs if e["type"] == "extra_forbidden")
    if unknown:
        return EnergyProfileError(f"{where}: unknown keys {unknown}; allowed: {allowed}")
    missing = [str(e["loc"][-1]) for e in errs if e["type"] == "missing"]
    if missing:
        return EnergyProfileError(f"{where}: missing keys {missing}")
    err = errs[0]
    value, kind, ctx = err.get("input"), err["type"], err.get("ctx") or {}
    if cls is _ProfileFile:  # a section that is neither a name nor a mapping
        return EnergyProfileError(f"{where}:{err['loc'][0]}: expected a packaged profile name "
                                  f"or a mapping of fields, got {value!r}")
    at = ".".join([where, *map(str, err["loc"])])
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return EnergyProfileError(f"{at}: expected a mapping of fields, got {type(value).__name__}")
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        model = value.get("model") if isinstance(value, dict) else None
        return EnergyProfileError(
            f"{at}.model: {model!r} is not a radio model; allowed: {sorted(_RADIO_MODELS)}"
        )
    bound = {"greater_than": ">", "greater_than_equal": ">=", "less_than_equal": "<="}
    if kind in bound:
        limit = next(iter(ctx.values()))
        return EnergyProfileError(f"{at}: must be {bound[kind]} {limit:g}, got {value!r}")
    if kind == "finite_number":
        return EnergyProfileError(f"{at}: must be finite, got {value!r}")
    if kind in ("float_parsing", "float_type", "value_error"):
        return EnergyProfileError(f"{at}: expected a number, got {value!r}")
    return EnergyProfileError(f"{at}: got {value!r}: {err['msg']}")


def _validate(cls: type[BaseModel], data, where: str, adapter: TypeAdapter | None = None):
    try:
        return (adapter or TypeAdapter(cls)).validate_python(data)
    except ValidationError as exc:
        raise _explain(exc, where, cls) from None


def _packaged(kind: str) -> _Catalogue:
    text = (
        resources.files("fedhub").joinpath("profiles", f"{kind}.yaml").read_text(encoding="utf-8")
    )
    return _validate(_Catalogue, yaml.safe_load(text) or {}, f"packaged {kind}.yaml")


def available_profiles() -> dict[str, tuple[str, ...]]:
    """Names of the packaged profiles: {"compute": (...), "radio": (...)}."""
    return {kind: tuple(_packaged(kind).profiles) for kind in ("compute", "radio")}


def _profile(kind: str, name: str, spec, where: str):
    """A compute (kind="compute") or radio profile named `name` from the mapping `spec`."""
    data = {**spec, "name": name} if isinstance(spec, dict) else spec
    cls = ComputeProfile if kind == "compute" else FirstOrderRadio
    return _validate(cls, data, where, _KIND[kind])


def _lookup(kind: str, name: str):
    doc = _packaged(kind)
    if name == "default":
        name = doc.default
    if name not in doc.profiles:
        return None
    return _profile(kind, name, doc.profiles[name], f"{kind}.yaml:profiles.{name}")


def load_profiles(name_or_path: str | os.PathLike = "default") -> Profiles:
    """Load the compute and radio profile of a run.

    `name_or_path` is either
    - a YAML file with `compute:` and/or `radio:` sections, each an inline profile (all fields,
      units in the key names as in the packaged files) or the name of a packaged profile;
    - or packaged profile names joined by "+", e.g. "orin_nano_7w+wifi_2g4_shannon",
      "orin_nano_7w" (radio stays the default) or "default".
    A section or name that is not given takes the packaged default.
    """
    text = os.fspath(name_or_path)
    if text.endswith((".yaml", ".yml")) or os.sep in text or Path(text).is_file():
        return _load_file(Path(text))
    compute = radio = None
    for part in text.split("+"):
        part = part.strip()
        if part == "default":
            continue
        c, r = _lookup("compute", part), _lookup("radio", part)
        if c is None and r is None:
            names = available_profiles()
            raise EnergyProfileError(
                f"unknown energy profile {part!r}; compute profiles: {list(names['compute'])}, "
                f"radio profiles: {list(names['radio'])} (or give a path to a YAML file)"
            )
        if c is not None:
            compute = c
        if r is not None:
            radio = r
    return Profiles(
        compute=compute if compute is not None else _lookup("compute", "default"),
        radio=radio if radio is not None else _lookup("radio", "default"),
    )


def _load_file(path: Path) -> Profiles:
    if not path.is_file():
        raise EnergyProfileError(f"energy profile file {str(path)!r} does not exist")
    doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    if not isinstance(doc, dict):
        raise EnergyProfileError(f"{path}: expected a mapping with 'compute' and/or 'radio'")
    sections = _validate(_ProfileFile, doc, str(path))
    out = {}
    for kind in ("compute", "radio"):
        spec = getattr(sections, kind)
        if isinstance(spec, str):
            prof = _lookup(kind, spec)
            if prof is None:
                raise EnergyProfileError(
                    f"{path}:{kind}: unknown {kind} profile {spec!r}; "
                    f"known: {list(available_profiles()[kind])}"
                )
        else:
            name = str(spec.get("name", f"{path.stem}.{kind}"))
            spec = {k: v for k, v in spec.items() if k != "name"}
            prof = _profile(kind, name, spec, f"{path}:{kind}")
        out[kind] = prof
    return Profiles(**out)


# ---------------------------------------------------------------------------- energy terms


def model_bytes(n_params: int, bytes_per_param: int = 4) -> int:
    """Bytes of a model with `n_params` parameters sent as float32 (default)."""
    return int(n_params) * int(bytes_per_param)


def train_flops(n_params: int, samples: int, local_steps: int) -> float:
    """FLOPs of one learner's local update: 6 · params · samples · local_steps."""
    return TRAIN_FLOPS_PER_PARAM_SAMPLE * float(n_params) * float(samples) * float(local_steps)


def train_energy(n_params: int, samples: int, local_steps: int, compute: ComputeProfile) -> float:
    """E_train, J: one learner's local update (`samples` = minibatch size b per step)."""
    _non_negative(n_params=n_params, samples=samples, local_steps=local_steps)
    return float(compute.energy_of(train_flops(n_params, samples, local_steps)))


def agg_flops(n_models: int, n_params: int) -> float:
    """FLOPs of a weighted average of `n_models` models: one multiply and one add per value."""
    return 2.0 * float(n_models) * float(n_params)


def tx_energy(n_bytes: int, distance_m, radio: FirstOrderRadio | ShannonRadio):
    """Transmit energy, J, of `n_bytes` over `distance_m` (scalar or array of metres)."""
    _non_negative(n_bytes=n_bytes)
    _distances(distance_m)
    out = radio.tx(8.0 * n_bytes, distance_m)
    return float(out) if np.ndim(out) == 0 else out


def rx_energy(n_bytes: int, distance_m, radio: FirstOrderRadio | ShannonRadio):
    """Receive energy, J, of `n_bytes` sent over `distance_m` (scalar or array of metres)."""
    _non_negative(n_bytes=n_bytes)
    _distances(distance_m)
    out = radio.rx(8.0 * n_bytes, distance_m)
    return float(out) if np.ndim(out) == 0 else out


def comm_energy(n_bytes: int, distance_m, radio: FirstOrderRadio | ShannonRadio):
    """E_comm, J, of an active learner at `distance_m` from its CH: send `n_bytes` up, receive
    `n_bytes` back (tx + rx over the same distance). Vectorised over distances."""
    return _add(tx_energy(n_bytes, distance_m, radio), rx_energy(n_bytes, distance_m, radio))


def agg_energy(
    n_models: int,
    n_params: int,
    compute: ComputeProfile,
    *,
    radio: FirstOrderRadio | ShannonRadio | None = None,
    distances_m=None,
    n_bytes: int | None = None,
) -> float:
    """E_agg, J, at the cluster head: averaging `n_models` models of `n_params` parameters.

    With `radio` (and the learners' `distances_m`) it also counts receiving the n_models uploads
    and one broadcast of the result at the farthest distance; `n_bytes` defaults to float32
    parameters.
    """
    _non_negative(n_models=n_models, n_params=n_params)
    joules = float(compute.energy_of(agg_flops(n_models, n_params)))
    if radio is None:
        return joules
    if distances_m is None:
        raise ValueError("agg_energy with a radio needs distances_m (one per received model)")
    d = _distances(distances_m)
    if d.ndim != 1 or d.size != n_models:
        raise ValueError(
            f"distances_m must hold {n_models} distances (one per model), got shape {d.shape}"
        )
    nb = model_bytes(n_params) if n_bytes is None else int(n_bytes)
    receive = float(np.sum(radio.rx(8.0 * nb, d))) if d.size else 0.0
    broadcast = float(radio.tx(8.0 * nb, d.max())) if d.size else 0.0
    return joules + receive + broadcast


def _add(a, b):
    out = np.asarray(a) + np.asarray(b)
    return float(out) if out.ndim == 0 else out


def _non_negative(**values) -> None:
    for name, v in values.items():
        if not (
            isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) and v >= 0
        ):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


def _distances(distance_m) -> np.ndarray:
    d = np.asarray(distance_m, dtype=np.float64)
    if not np.isfinite(d).all() or (d < 0).any():
        raise ValueError(f"distances must be finite and >= 0 metres, got {distance_m!r}")
    return d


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
    local gradient steps; `member_to_ch_m`, `ch_to_server_m`: link distances in metres.
    """

    def __init__(self, profiles, b: int, local_steps: int, member_to_ch_m: float,
                 ch_to_server_m: float):
        self.profiles = profiles
        self.b, self.local_steps = int(b), int(local_steps)
        self.d_member, self.d_server = float(member_to_ch_m), float(ch_to_server_m)

    def add_round(self, ledger: EnergyLedger, t: int, cluster: int, learners, ch: int,
                  theta: dict) -> None:
        """E_train and E_comm for each active learner, E_agg for the CH UAV, into `ledger`."""
        compute, radio = self.profiles.compute, self.profiles.radio
        n_params = int(sum(v.size for v in theta.values()))
        n_bytes = int(sum(v.nbytes for v in theta.values()))
        learners = np.asarray(learners, np.int64)
        ledger.add(t, cluster, learners, "train",
                   train_energy(n_params, self.b, self.local_steps, compute))
        # Each active learner sends its local model to the CH and receives the broadcast.
        ledger.add(t, cluster, learners, "comm", comm_energy(n_bytes, self.d_member, radio))
        # The CH UAV receives the K uploads, averages them, broadcasts once, and exchanges the
        # cluster model with the global server (up and down).
        agg = agg_energy(len(learners), n_params, compute, radio=radio,
                         distances_m=np.full(len(learners), self.d_member), n_bytes=n_bytes)
        agg += comm_energy(n_bytes, self.d_server, radio)
        ledger.add(t, cluster, [int(ch)], "agg", agg)
