"""Configs as files: `--set` overrides, the built-in configs, loading YAML (size and syntax
checked) and writing it back (`dump`, the commented `fedhub init` file).

`read_text` is how a YAML file a user wrote is read (a config, a sweep spec: size, binary,
UTF-8), `load_yaml` (fedhub.configs) how its text and every `--set` value is parsed (a key
given twice, alias bombs, depth, huge integers), and `_yaml_error` how a refusal of either
becomes a `ConfigError` naming the file."""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import Any

import yaml

from fedhub.config.describe import allowed_text, file_fields, from_dict, shorten, shown
from fedhub.config.schema import DQN_DERIVED, Config, ConfigError
from fedhub.configs import (  # noqa: F401 (re-exported)
    DuplicateKeyError,
    UnreadableFile,
    YamlLimitError,
    load_yaml,
    read_user_text,
)

# ---------------------------------------------------------------------------------------------
# Overrides, built-in configs, loading, dumping
# ---------------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse `a.b=c` into (["a", "b"], c) with c read as a YAML scalar (1, 1e-3, true, [1, 2])."""
    if "=" not in text:
        raise ConfigError("", f"override {shown(text)} is not of the form key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(shorten(key), f"override {shown(text)}: empty key path")
    try:
        value = copy.deepcopy(_override_value(raw)) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(shorten(key), _yaml_error(exc, f"value {shown(raw)}")) from None
    return key.split("."), value


@functools.lru_cache(maxsize=1024)
def _override_value(raw: str) -> Any:
    """An override's value, parsed once per process (a sweep sets the same values in many
    trials; the caller copies it)."""
    return load_yaml(raw)


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Return a copy of `data` with every `a.b=c` override set (creating mappings as needed)."""
    return _apply(copy.deepcopy(data) if data else {}, overrides)


def _apply(data: dict, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """`apply_overrides` on `data` itself (a copy the caller owns)."""
    for text in overrides or ():
        parts, value = parse_override(text)
        node = data
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(shorten(".".join(parts[: i + 1])),
                                  f"is {shown(nxt)}, not a mapping; cannot set "
                                  f"{shorten('.'.join(parts))}")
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
    raise ConfigError("", f"no config file {shown(str(p))} and no built-in config of that name; "
                      f"built-in: {', '.join(builtins)}")


def _yaml_error(exc: yaml.YAMLError, what: str) -> str:
    """The message of YAML that `load_yaml` refused, about `what` (a file, a `--set` value):
    "<what>: <why>" when it broke one of the reader's rules (a key given twice, a bound),
    "<what> is not valid YAML: <why>" for the rest."""
    if isinstance(exc, (DuplicateKeyError, YamlLimitError)):
        return f"{what}: {exc}"
    return f"{what} is not valid YAML: {exc}"


def parse_yaml(text: str, source: str) -> Any:
    """YAML text as data (`load_yaml`); a refusal is a ConfigError naming `source`."""
    try:
        return load_yaml(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", _yaml_error(exc, source)) from None


def _read_yaml(text: str, source: str) -> dict:
    try:
        data = copy.deepcopy(_parsed(text))  # the caller may change it (overrides)
    except yaml.YAMLError as exc:
        raise ConfigError("", _yaml_error(exc, source)) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{source} must hold a mapping at the top level, got {type(data).__name__}")
    return data


@functools.lru_cache(maxsize=32)
def _parsed(text: str):
    """YAML text parsed once per process (a sweep worker loads the same base for every trial)."""
    return load_yaml(text)


def read_text(path: str | Path, what: str = "config") -> str:
    """The text of a YAML file a user wrote (`what`: a config, a sweep spec): a ConfigError
    naming the file when it cannot be read, is a folder, is larger than `MAX_FILE_BYTES`, is
    binary (NUL bytes) or is not UTF-8 (`fedhub.configs.read_user_text`, the one reader)."""
    try:
        return read_user_text(path, what, name=shown(str(path)))
    except UnreadableFile as exc:
        raise ConfigError("", str(exc)) from None


def read_yaml_file(path: str | Path, what: str = "config") -> Any:
    """A YAML file a user wrote, as data (`read_text`, then `parse_yaml`): every refusal a
    ConfigError naming the file."""
    return parse_yaml(read_text(path, what), str(path))


def _read_file(p: Path) -> str:
    text = read_text(p, "config")
    if _only_comments(text):
        raise ConfigError("", f"{shown(str(p))} is empty; write '{{}}' to run on the defaults, "
                              "or start from `fedhub init`")
    return text


def _only_comments(text: str) -> bool:
    return all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines())


def loads(text: str, overrides: list[str] | tuple[str, ...] = (), *, name: str = "",
          check_env: bool = True) -> Config:
    """Parse YAML text (plus overrides) into a validated Config."""
    data = _apply(_read_yaml(text, "config"), overrides)  # _read_yaml's data is a copy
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
    data = _apply(_read_yaml(_read_file(p), str(path)), overrides)  # _read_yaml's data is a copy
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
