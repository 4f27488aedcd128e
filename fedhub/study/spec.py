"""A sweep spec: YAML with `name`, `base`, `set`, `grid`, `seeds`, expanded into trials.

    name: kb_quick
    base: configs/pd_chem.yaml        # a config path or a built-in config name (or a list: a grid axis)
    set: {run.rounds: 150}            # overrides for every trial
    grid:                             # dotted keys -> lists; the cartesian product is run
      protocol.K: [8, 16, 32, 64]
      protocol.b: [8, 32, 128, 256]
    seeds: [0, 1, 2]

Every error is a `SpecError` naming the spec file and the key path; every trial's config is
validated (`fedhub.config`) before anything runs. The file is read as a config is
(`fedhub.config.files.read_yaml_file`: size, UTF-8, the YAML reader's bounds).

Bounds: a sweep has at most `MAX_TRIALS` (100,000) trials, counted from the sizes of `base`,
`grid` and `seeds` before any trial is built; each part of a `set` or `grid` key is a name of
letters, digits, '_' and '-' (`KEY_PART`); a trial's id (its folder under `trials/`) is one
safe file name whatever the grid's values (`trial_id`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
from pathlib import Path
from typing import Any

import yaml

KEYS = ("name", "base", "set", "grid", "seeds")
#: The most trials a sweep may have (base × grid × seeds), refused before any trial is built.
MAX_TRIALS = 100_000
#: One part of a dotted `set`/`grid` key: a name, as every config field and env parameter is.
KEY_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_-]{0,63}")
#: A trial id longer than this is cut, with a digest of the whole point to keep it unique.
MAX_ID = 150
_ID_UNSAFE = re.compile(r"[^A-Za-z0-9.+-]")  # in an id's values: '_' separates, '/' nests
_NAME_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")  # in an id's key names (KEY_PART already)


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

    @property
    def point(self) -> tuple:
        """The trial without its seed (base and every other override): trials of one grid point
        share their config but for `run.seed`, which no rule and no cost feature reads."""
        return (self.base, tuple(o for o in self.overrides if not o.startswith("run.seed=")))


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
    """A readable id, one safe file name whatever the grid's keys and values (the trial's
    folder is `trials/<id>`): `K8_b16_kind-per_s0` (last key part, value), every character but
    letters, digits and `.+-` made `-`, so no '/', '\\', NUL or leading '.'; an id longer than
    `MAX_ID` is cut and ends with a digest of the whole grid point."""
    parts = []
    for k, v in grid.items():
        short = _NAME_UNSAFE.sub("-", str(k).rsplit(".", 1)[-1])
        val = _ID_UNSAFE.sub("-", str(v))
        parts.append(f"{short}{val}" if isinstance(v, (int, float)) else f"{short}-{val}")
    tid = "_".join([*parts, f"s{int(seed)}"])
    if len(tid) > MAX_ID or tid.startswith("."):
        digest = hashlib.sha256(json.dumps([[str(k), repr(v)] for k, v in grid.items()])
                                .encode()).hexdigest()[:12]
        tid = f"{'_'.join(parts)[:MAX_ID - 40].lstrip('.')}-{digest}_s{int(seed)}"
    return tid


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


def plain_key(key: str) -> bool:
    """Every part of the dotted key is a name (`KEY_PART`): no '/', '\\', '..', NUL, leading
    '.', nothing a file path is made of."""
    return all(KEY_PART.fullmatch(part) for part in key.split("."))


def valid_key(key: str) -> bool:
    from fedhub import config

    if not plain_key(key):
        return False
    if key.startswith("env.params.") and len(key.split(".")) == 3:
        return True
    return key in {path for path, *_ in config.iter_fields()}


def trial_count(bases, grid: dict, seeds) -> int:
    """How many trials a spec has (base × grid × seeds), from the sizes alone."""
    return len(bases) * math.prod(len(v) for v in grid.values()) * len(seeds)


def load_spec(path: str | Path) -> Spec:
    """Parse and check a spec file; every trial's config is loaded once (validation)."""
    from fedhub import config
    from fedhub.config.files import read_yaml_file

    p = Path(path)
    try:  # the one reader of YAML files (size, UTF-8, NUL; the reader's bounds)
        data = read_yaml_file(p, "sweep spec")
    except config.ConfigError as exc:
        raise SpecError(str(exc)) from None
    return parse_spec(data, p)


def parse_spec(data: Any, path: Path, *, validate: bool = True) -> Spec:
    from fedhub.config.describe import shorten, shown

    where = str(path)
    if not isinstance(data, dict):
        raise SpecError(f"{where}: a spec is a mapping with keys {', '.join(KEYS)}")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        from fedhub import config

        raise SpecError(f"{where}: {shorten(unknown[0])}: unknown key"
                        f"{config.did_you_mean(shorten(unknown[0]), KEYS)}; allowed: {', '.join(KEYS)}")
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
            if isinstance(key, str) and not plain_key(key):
                raise SpecError(f"{where}: {section}.{shorten(key)}: each part of a key is a name "
                                f"of letters, digits, '_' and '-' (at most 64), as config fields "
                                f"and env parameters are (e.g. protocol.K, env.params.size_m)")
            if not isinstance(key, str) or not valid_key(key):
                from fedhub import config

                hint = config.did_you_mean(shorten(key), [p for p, *_ in config.iter_fields()])
                raise SpecError(f"{where}: {section}.{shorten(key)}: not a config field"
                                f"{hint or ' (e.g. protocol.K)'}")
            if key == "run.seed":
                raise SpecError(f"{where}: {section}.{key}: set by the sweep (use seeds:)")
            if key == "runtime.mode":
                raise SpecError(f"{where}: {section}.{key}: set by the sweep (its trials run in "
                                f"local mode in worker processes; `fedhub sweep --engine ray` "
                                f"spreads them over a Ray cluster)")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SpecError(f"{where}: grid.{key}: expected a non-empty list, got {shown(values)}")
    dup = sorted(set(sets) & set(grid))
    if dup:
        raise SpecError(f"{where}: set.{dup[0]}: also a grid key")
    from fedhub.config import MAX_SEED

    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_SEED for s in seeds):
        raise SpecError(f"{where}: seeds: expected a non-empty list of integers >= 0 (at most "
                        f"{MAX_SEED}), got {shown(seeds)}")
    n = trial_count(bases, grid, seeds)
    if n > MAX_TRIALS:
        sizes = " × ".join([*([f"{len(bases)} bases"] if len(bases) > 1 else []),
                            *(f"{len(v)} {shorten(k, 60)}" for k, v in grid.items()),
                            f"{len(seeds)} seeds"])
        raise SpecError(f"{where}: {n:,} trials ({sizes}); a sweep has at most {MAX_TRIALS:,}: "
                        f"make the grid smaller or split it into several specs")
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
    """Load every trial's config; the first bad one is a SpecError naming the field. Trials
    that differ in their seed alone differ in `run.seed` alone (which no rule reads; its range
    is checked by `parse_spec`): one config per base and grid point is loaded, the first seed's."""
    from fedhub import config
    from fedhub.config.describe import shown

    ids: dict[str, Trial] = {}
    points: set[tuple] = set()
    for t in spec.trials():
        if t.id in ids:
            raise SpecError(f"{spec.path}: trials {shown(t.grid)} and {shown(ids[t.id].grid)} get "
                            f"the same id {t.id}")
        ids[t.id] = t
        point = t.point
        if point in points:
            continue
        points.add(point)
        try:
            trial_config(t.base, t.overrides)
        except config.ConfigError as exc:
            raise SpecError(f"{spec.path}: trial {t.id}: {exc}") from None
