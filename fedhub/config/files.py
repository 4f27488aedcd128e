"""Configs as files: `--set` overrides, the built-in configs, loading YAML (size and syntax
checked) and writing it back (`dump`, the commented `fedhub init` file)."""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import Any

import yaml

from fedhub.config.describe import allowed_text, file_fields, from_dict
from fedhub.config.schema import DQN_DERIVED, MAX_FILE_BYTES, Config, ConfigError
from fedhub.configs import DuplicateKeyError, load_yaml  # noqa: F401 (re-exported)

# ---------------------------------------------------------------------------------------------
# Overrides, built-in configs, loading, dumping
# ---------------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse `a.b=c` into (["a", "b"], c) with c read as a YAML scalar (1, 1e-3, true, [1, 2])."""
    if "=" not in text:
        raise ConfigError("", f"override {text!r} is not of the form key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(key, f"override {text!r}: empty key path")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(key, f"value {raw!r} is not valid YAML: {exc}") from None
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Return a copy of `data` with every `a.b=c` override set (creating mappings as needed)."""
    data = copy.deepcopy(data) if data else {}
    for text in overrides or ():
        parts, value = parse_override(text)
        node = data
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(".".join(parts[: i + 1]), f"is {nxt!r}, not a mapping; cannot set "
                                  f"{'.'.join(parts)}")
            node = nxt
        node[parts[-1]] = value
    return data


def builtin_configs() -> dict[str, Path]:
    """The configs shipped in the package (the repository's configs/ folder): name → file."""
    from fedhub import configs

    return configs.names()


def resolve(name_or_path: str | Path) -> Path:
    """The config file a command means: an existing path, else a built-in name (`smoke`)."""
    p = Path(name_or_path)
    if p.exists():
        return p
    builtins = builtin_configs()
    key = p.name[:-5] if p.name.endswith(".yaml") else p.name
    if str(name_or_path) in builtins or (p.parent == Path("configs") and key in builtins):
        return builtins[key]
    raise ConfigError("", f"no config file {str(p)!r} and no built-in config of that name; "
                      f"built-in: {', '.join(builtins)}")


def _read_yaml(text: str, source: str) -> dict:
    try:
        data = copy.deepcopy(_parsed(text))  # the caller may change it (overrides)
    except DuplicateKeyError as exc:
        raise ConfigError("", f"{source}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{source} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{source} must hold a mapping at the top level, got {type(data).__name__}")
    return data




@functools.lru_cache(maxsize=32)
def _parsed(text: str):
    """YAML text parsed once per process (a sweep worker loads the same base for every trial)."""
    return load_yaml(text)


def _read_file(p: Path) -> str:
    try:
        if p.is_dir():
            raise ConfigError("", f"{str(p)!r} is a directory, not a config file")
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ConfigError("", f"{str(p)!r} is {size:,} bytes; a config file is at most "
                              f"{MAX_FILE_BYTES:,} (is it the right file?)")
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError("", f"cannot read config {str(p)!r}: {exc.strerror}") from None
    if b"\x00" in raw:
        raise ConfigError("", f"{str(p)!r} is a binary file, not a YAML config")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"{str(p)!r} is not UTF-8 text ({exc.reason} at byte {exc.start}); "
                          "a config is a YAML text file") from None
    if _only_comments(text):
        raise ConfigError("", f"{str(p)!r} is empty; write '{{}}' to run on the defaults, or "
                              "start from `fedhub init`")
    return text


def _only_comments(text: str) -> bool:
    return all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines())


def loads(text: str, overrides: list[str] | tuple[str, ...] = (), *, name: str = "",
          check_env: bool = True) -> Config:
    """Parse YAML text (plus overrides) into a validated Config."""
    data = apply_overrides(_read_yaml(text, "config"), overrides)
    cfg = from_dict(data, check_env=check_env)
    if not cfg.run.name and name:
        cfg.run.name = name
    return cfg


def load(path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), *,
         check_env: bool = True) -> Config:
    """Read a YAML config file or built-in name (None: defaults only), apply `a.b=c` overrides,
    validate."""
    if path is None:
        return loads("", overrides, name="default", check_env=check_env)
    p = resolve(path)
    data = apply_overrides(_read_yaml(_read_file(p), str(path)), overrides)
    cfg = from_dict(data, check_env=check_env)
    if not cfg.run.name:
        cfg.run.name = p.stem
    return cfg


def _file_data(cfg: Config) -> dict:
    data = cfg.model_dump(mode="json")
    for name in DQN_DERIVED:
        data["dqn"].pop(name, None)
    return data


def dump(cfg: Config) -> str:
    """The resolved config as YAML (loads back to an equal Config)."""
    return yaml.safe_dump(_file_data(cfg), sort_keys=False, default_flow_style=None,
                          allow_unicode=True, width=100)


def commented(cfg: Config | None = None) -> str:
    """The config as YAML with every field's doc and allowed values as comments (`fedhub init`)."""
    cfg = cfg or Config()
    data = _file_data(cfg)
    lines = []
    for section, info in file_fields(Config):
        lines.append(f"# {info.description}")
        lines.append(f"{section}:")
        for name, finfo in file_fields(info.annotation):
            value = yaml.safe_dump({name: data[section][name]}, default_flow_style=True,
                                   allow_unicode=True, width=1000).strip()[1:-1]
            doc = " ".join((finfo.description or "").split())
            lines.append(f"  {value}  # {doc} [{allowed_text(finfo)}]")
    return "\n".join(lines) + "\n"
