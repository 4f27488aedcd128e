"""Compute and radio profiles of the energy model: pydantic models of the packaged
`fedhub/profiles/{compute,radio}.yaml` entries and of a user's profile file, and `load_profiles`.
docs/energy.md lists every parameter with unit, default and source."""

from __future__ import annotations

import functools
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


@functools.cache
def _packaged(kind: str) -> _Catalogue:
    """The packaged catalogue (read and validated once per process: a sweep worker builds many
    runs, and each run's cluster heads and config check asked for it again)."""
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
    from fedhub.configs import UnreadableFile, load_yaml, read_user_text

    try:
        doc = load_yaml(read_user_text(path, "profile")) or {}
    except UnreadableFile as exc:
        raise EnergyProfileError(str(exc)) from None
    except yaml.YAMLError as exc:
        raise EnergyProfileError(f"{path}: not valid YAML: {exc}") from None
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
