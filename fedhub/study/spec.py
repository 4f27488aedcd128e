"""A sweep spec: YAML with `name`, `base`, `set`, `grid`, `seeds`, expanded into trials.

    name: kb_quick
    base: configs/pd_chem.yaml        # a config path or a built-in config name (or a list: a grid axis)
    set: {run.rounds: 150}            # overrides for every trial
    grid:                             # dotted keys -> lists; the cartesian product is run
      protocol.K: [8, 16, 32, 64]
      protocol.b: [8, 32, 128, 256]
    seeds: [0, 1, 2]

Every error is a `SpecError` naming the spec file and the key path; every trial's config is
validated (`fedhub.config`) before anything runs.
"""

from __future__ import annotations

import dataclasses
import itertools
import re
from pathlib import Path
from typing import Any

import yaml

KEYS = ("name", "base", "set", "grid", "seeds")


class SpecError(ValueError):
    """A bad sweep spec; the message names the file and the key path."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """One run of the sweep: its id, base config, overrides (every `set` and grid value) and seed."""

    id: str
    base: str
    grid: dict  # {dotted key: value} of this trial's grid point (plus "base" when it is an axis)
    seed: int
    overrides: tuple[str, ...]

    def row_keys(self) -> dict:
        return {"trial": self.id, **self.grid, "seed": self.seed}


@dataclasses.dataclass(frozen=True)
class Spec:
    name: str
    path: str
    bases: tuple[str, ...]
    set: dict
    grid: dict
    seeds: tuple[int, ...]

    @property
    def grid_keys(self) -> list[str]:
        return (["base"] if len(self.bases) > 1 else []) + list(self.grid)

    def trials(self) -> list[Trial]:
        """The cartesian product base × grid × seeds, in a stable order."""
        out = []
        keys = list(self.grid)
        for base in self.bases:
            for values in itertools.product(*(self.grid[k] for k in keys)):
                point = dict(zip(keys, values, strict=True))
                for seed in self.seeds:
                    grid = ({"base": base_label(base)} if len(self.bases) > 1 else {}) | point
                    sets = {**self.set, **point, "run.seed": seed}
                    overrides = tuple(f"{k}={_yaml_scalar(v)}" for k, v in sets.items())
                    out.append(Trial(trial_id(grid, seed), base, grid, int(seed), overrides))
        return out


def base_label(base: str) -> str:
    """The short name of a base config (its file stem)."""
    return Path(str(base)).stem


def _yaml_scalar(v: Any) -> str:
    return yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()


def trial_id(grid: dict, seed: int) -> str:
    """A readable, filesystem-safe id: `K8_b16_kind-per_s0` (last key part, value)."""
    parts = []
    for k, v in grid.items():
        short = k.rsplit(".", 1)[-1]
        val = re.sub(r"[^A-Za-z0-9.+-]", "-", str(v))
        parts.append(f"{short}{val}" if isinstance(v, (int, float)) else f"{short}-{val}")
    parts.append(f"s{seed}")
    return "_".join(parts)


def resolve_base(base: str, spec_dir: Path) -> str:
    """A base config: an existing path (as given, or relative to the spec's folder), else a
    built-in config name (`fedhub.config.resolve`)."""
    for cand in (Path(base), spec_dir / base):
        if cand.is_file():
            return str(cand.resolve())  # absolute: workers (and Ray tasks) may run elsewhere
    from fedhub import config

    try:
        return str(config.resolve(base).resolve())
    except config.ConfigError:
        raise SpecError(f"base: {base!r} is neither a config file nor a built-in config name") \
            from None


def _valid_key(key: str) -> bool:
    from fedhub import config

    if key.startswith("env.params.") and len(key.split(".")) == 3:
        return True
    return key in {path for path, *_ in config.iter_fields()}


def load_spec(path: str | Path) -> Spec:
    """Parse and check a spec file; every trial's config is loaded once (validation)."""
    from fedhub import config

    p = Path(path)
    try:
        data = config.load_yaml(p.read_text())
    except OSError as exc:
        raise SpecError(f"{p}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise SpecError(f"{p}: not valid YAML: {exc}") from None
    return parse_spec(data, p)


def parse_spec(data: Any, path: Path, *, validate: bool = True) -> Spec:
    where = str(path)
    if not isinstance(data, dict):
        raise SpecError(f"{where}: a spec is a mapping with keys {', '.join(KEYS)}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        from fedhub import config

        raise SpecError(f"{where}: {unknown[0]}: unknown key{config.did_you_mean(str(unknown[0]), KEYS)}; "
                        f"allowed: {', '.join(KEYS)}")
    if data.get("base") in (None, "", []):
        raise SpecError(f"{where}: base: required (a config path or a built-in config name)")
    bases = data["base"] if isinstance(data["base"], list) else [data["base"]]
    try:
        bases = tuple(resolve_base(str(b), path.parent) for b in bases)
    except SpecError as exc:
        raise SpecError(f"{where}: {exc}") from None
    sets = data.get("set") or {}
    grid = data.get("grid") or {}
    for section, mapping in (("set", sets), ("grid", grid)):
        if not isinstance(mapping, dict):
            raise SpecError(f"{where}: {section}: expected a mapping of dotted keys")
        for key in mapping:
            if not isinstance(key, str) or not _valid_key(key):
                from fedhub import config

                hint = config.did_you_mean(str(key), [p for p, *_ in config.iter_fields()])
                raise SpecError(f"{where}: {section}.{key}: not a config field{hint or ' (e.g. protocol.K)'}")
            if key == "run.seed":
                raise SpecError(f"{where}: {section}.{key}: set by the sweep (use seeds:)")
            if key == "runtime.mode":
                raise SpecError(f"{where}: {section}.{key}: set by the sweep (its trials run in "
                                f"local mode in worker processes; `fedhub sweep --engine ray` "
                                f"spreads them over a Ray cluster)")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SpecError(f"{where}: grid.{key}: expected a non-empty list, got {values!r}")
    dup = sorted(set(sets) & set(grid))
    if dup:
        raise SpecError(f"{where}: set.{dup[0]}: also a grid key")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds):
        raise SpecError(f"{where}: seeds: expected a non-empty list of integers >= 0, got {seeds!r}")
    name = str(data.get("name") or path.stem)
    spec = Spec(name, str(path), bases, dict(sets), {k: list(v) for k, v in grid.items()},
                tuple(int(s) for s in seeds))
    if validate:
        check_trials(spec)
    return spec


def trial_config(base: str, overrides) -> object:
    """A trial's validated `fedhub.config.Config`: the base with its overrides, in local mode."""
    from fedhub import config

    return config.load(base, [*overrides, "runtime.mode=local"])


def check_trials(spec: Spec) -> None:
    """Load every trial's config; the first bad one is a SpecError naming the field."""
    from fedhub import config

    ids: dict[str, Trial] = {}
    for t in spec.trials():
        if t.id in ids:
            raise SpecError(f"{spec.path}: trials {t.grid} and {ids[t.id].grid} get the same id {t.id}")
        ids[t.id] = t
        try:
            trial_config(t.base, t.overrides)
        except config.ConfigError as exc:
            raise SpecError(f"{spec.path}: trial {t.id}: {exc}") from None
