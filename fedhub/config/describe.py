"""What the schema says about itself: its fields, what each allows, its cross-field rules and its
JSON Schema (for docs/config.md, `fedhub init`, `fedhub schema`), and a `ConfigError` naming the
key path, the bad value and what is allowed, built from pydantic's errors."""

from __future__ import annotations

import reprlib
import typing
from collections.abc import Iterator
from typing import Any, Literal

import annotated_types as at
from pydantic import (
    BaseModel,
    ValidationError,
)
from pydantic.fields import FieldInfo

from fedhub.config.schema import DQN_DERIVED, Config, ConfigError, RuleError
from fedhub.rl.dqn_config import DQNConfig

# ---------------------------------------------------------------------------------------------
# Introspection: fields, what they allow, the rules (docs, errors, `fedhub init`)
# ---------------------------------------------------------------------------------------------


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def file_fields(cls: type[BaseModel]) -> Iterator[tuple[str, FieldInfo]]:
    for name, info in cls.model_fields.items():
        if cls is DQNConfig and name in DQN_DERIVED:
            continue
        yield info.alias or name, info  # a file spells a field by its alias (aggregation.global)


def iter_fields(cls: type[BaseModel] = Config, prefix: str = ""):
    """Yield (path, annotation, default, FieldInfo) of every leaf a config file may set, in order."""
    for name, info in file_fields(cls):
        path = f"{prefix}{name}"
        if _is_model(info.annotation):
            yield from iter_fields(info.annotation, path + ".")
            continue
        yield path, info.annotation, info.get_default(call_default_factory=True), info


def did_you_mean(name: str, candidates) -> str:
    """' (did you mean K?)' for a near miss of `name` among `candidates` (case first, then
    spelling), else ''. The one suggestion rule of config errors and sweep specs."""
    import difflib

    candidates = [str(c) for c in candidates]
    same_case = [c for c in candidates if c.lower() == name.lower()]
    close = same_case or difflib.get_close_matches(name, candidates, n=1, cutoff=0.75)
    return f" (did you mean {close[0]}?)" if close else ""


def _field_at(parts: list[str]) -> FieldInfo | None:
    cls: Any = Config
    info = None
    for part in parts:
        if not _is_model(cls):
            return None
        info = dict(file_fields(cls)).get(part) or cls.model_fields.get(part)
        if info is None:
            return None
        cls = info.annotation
    return info


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:  # Real = Annotated[float, ...]: name the type it wraps
        return _type_name(typing.get_args(tp)[0])
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        names = [_type_name(t) for t in typing.get_args(tp) if t is not type(None)]
        return " or ".join(names) + " or null"
    return {int: "integer", float: "number", str: "string", bool: "boolean", list: "list",
            dict: "mapping"}.get(tp, "mapping" if origin is dict else getattr(tp, "__name__", str(tp)))


def _range_text(info: FieldInfo) -> str:
    lo = hi = ""
    for m in info.metadata:
        if isinstance(m, at.Ge):
            lo = f"{m.ge} ≤ "
        elif isinstance(m, at.Gt):
            lo = f"{m.gt} < "
        elif isinstance(m, at.Le):
            hi = f" ≤ {m.le}"
        elif isinstance(m, at.Lt):
            hi = f" < {m.lt}"
    return f"{lo}x{hi}" if (lo or hi) else ""


def allowed_text(info: FieldInfo) -> str:
    """Human text for what a field allows (used in errors, docs and `fedhub init`)."""
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    if "allowed" in extra:
        return str(extra["allowed"])
    tp = info.annotation
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(c) for c in typing.get_args(tp))
    if tp is bool:
        return "true or false"
    return f"{_type_name(tp)} {_range_text(info)}".strip()


def cross_field_rules() -> list[tuple[str, str]]:
    """(model name, rule text) of every cross-field rule: the model validators' docstrings."""
    out = []
    for cls in (Config, *[f.annotation for f in Config.model_fields.values()]):
        for dec in cls.__pydantic_decorators__.model_validators.values():
            doc = " ".join((dec.func.__doc__ or "").split())
            if doc:
                out.append((cls.__name__, doc))
    return out


def json_schema() -> dict:
    """The JSON Schema of a config file (what `fedhub schema` prints; YAML editors read it)."""
    schema = Config.model_json_schema(mode="validation")
    dqn = schema.get("$defs", {}).get("DQNConfig", {})
    for name in DQN_DERIVED:
        dqn.get("properties", {}).pop(name, None)
    schema["title"] = "fedhub run config"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


# ---------------------------------------------------------------------------------------------
# Building a Config from plain data; errors with path, value and what is allowed
# ---------------------------------------------------------------------------------------------

#: An error message quotes a user's value (or key, or path) in at most this many characters:
#: a value may be a megabyte of YAML, and its message is read by a person.
MAX_SHOWN = 300


class _Shown(reprlib.Repr):
    def repr_int(self, x: int, level: int) -> str:
        try:
            return super().repr_int(x, level)
        except ValueError:  # past Python's digit limit for str(): hex/octal YAML has none
            return f"<an integer of {x.bit_length():,} bits>"


_REPR = _Shown()
_REPR.maxlevel = 4
_REPR.maxdict = _REPR.maxlist = _REPR.maxtuple = _REPR.maxset = _REPR.maxfrozenset = 12
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = MAX_SHOWN

#: A rule's whole message (`RuleError`, which may quote values itself) is cut to this length.
MAX_MESSAGE = 2000


def shorten(text: str, limit: int = MAX_SHOWN) -> str:
    """`text` cut to about `limit` characters for an error message: its start and its end (where
    a message says what would fix it), and how much was left out between them."""
    text = str(text)
    if len(text) <= limit:
        return text
    head, tail = (2 * limit) // 3, limit // 3
    return f"{text[:head]} ...[{len(text) - head - tail:,} characters]... {text[len(text) - tail:]}"


def shown(value: Any, limit: int = MAX_SHOWN) -> str:
    """repr(value) as an error message quotes a user's value: at most `limit` characters, and
    cheap whatever its size (reprlib: long lists, strings and deep nesting are elided as they
    are formatted, not after). The one rule of config and sweep-spec errors."""
    return shorten(_REPR.repr(value), limit)


def _clean(msg: str) -> str:
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    return msg


def _lookup(data: Any, parts: list[str]) -> Any:
    for part in parts:
        if not isinstance(data, dict) or part not in data:
            return None
        data = data[part]
    return data


def _config_error(exc: ValidationError, data: Any) -> ConfigError:
    path, message = _error_text(exc, data)
    return ConfigError(shorten(path), message)


def _error_text(exc: ValidationError, data: Any) -> tuple[str, str]:
    """(key path, message) of the first error: the value as `shown`, what is allowed."""
    err = exc.errors(include_url=False)[0]
    loc = [str(x) for x in err["loc"]]
    rule = (err.get("ctx") or {}).get("error")
    if isinstance(rule, RuleError):
        return (".".join([*loc, rule.path]) if rule.path else ".".join(loc),
                shorten(rule.message, MAX_MESSAGE))
    names = []  # the field path: stop at list indices and pydantic's union/function tags
    for part in loc:
        if part.isdigit() or "[" in part or part in ("function-after", "function-before"):
            break
        names.append(part)
    path = ".".join(names)
    if err["type"] == "extra_forbidden":
        parent = _field_at(names[:-1])
        cls = parent.annotation if parent is not None else Config
        keys = [n for n, _ in file_fields(cls)]
        where = ".".join(names[:-1]) or "config"
        hint = did_you_mean(names[-1], keys) if names and len(names[-1]) <= MAX_SHOWN else ""
        return (path, f"unknown key in {where}{hint}; allowed keys: {', '.join(keys)}")
    value = _lookup(data, names)
    info = _field_at(names)
    if info is not None and _is_model(info.annotation):
        allowed = ", ".join(n for n, _ in file_fields(info.annotation))
        return (path, f"got {shown(value)}, expected a mapping with keys {allowed}")
    allowed = allowed_text(info) if info is not None else shorten(_clean(err["msg"]), MAX_MESSAGE)
    extra = info.json_schema_extra if info is not None else None
    if err["type"] in ("greater_than", "greater_than_equal", "less_than", "less_than_equal") and \
            not (isinstance(extra, dict) and "allowed" in extra):
        return (path, f"got {shown(value)}, out of range: allowed {_range_text(info)}"
                if info is not None else f"got {shown(value)}: {allowed}")
    if err["type"] == "finite_number":
        return (path, f"got {shown(value)}, expected a finite number")
    if err["type"] == "literal_error":
        return (path, f"got {shown(value)}, allowed: {allowed}")
    return (path, f"got {shown(value)}, expected {allowed}")


def from_dict(data: Any, *, check_env: bool = True) -> Config:
    """Build and validate a Config from plain data (a parsed YAML mapping)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("", f"a config must be a mapping at the top level, got "
                          f"{type(data).__name__}")
    try:
        return Config.model_validate(data, context={"check_env": check_env})
    except ValidationError as exc:
        raise _config_error(exc, data) from None


def to_dict(cfg: BaseModel) -> dict:
    """The config (or a section) as plain data: what crosses a process boundary."""
    return cfg.model_dump(mode="json")


#: The fields a resumed run may take from its session (`--rounds`, `--set runtime.mode=...`):
#: how long it runs, how it checkpoints, how its actors run and what it logs. Every other field
#: made the state it continues from (the seed, the world, the topology, the protocol, the
#: network, ...); changing one would continue a different run from this one's state.
RESUME_MAY_CHANGE = ("run.name", "run.rounds", "run.checkpoint_every", "run.runs_root",
                     "runtime.", "logging.", "placement.")


def _may_change(key: str) -> bool:
    return any(key == p or (p.endswith(".") and key.startswith(p)) for p in RESUME_MAY_CHANGE)


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(data, dict):
        return {prefix[:-1]: data}
    out: dict[str, Any] = {}
    for key, value in data.items():
        out.update(_flat(value, f"{prefix}{key}."))
    return out


def resume_changes(saved: Config, new: Config) -> list[str]:
    """What `new` changes of a run's `saved` config that a resume may not (`RESUME_MAY_CHANGE`),
    one "path: saved -> new" each."""
    a, b = _flat(to_dict(saved)), _flat(to_dict(new))

    missing = object()
    return [f"{key}: {shown(a.get(key, '(unset)'))} -> {shown(b.get(key, '(unset)'))}"
            for key in sorted(a.keys() | b.keys())
            if a.get(key, missing) != b.get(key, missing) and not _may_change(key)]


def resume_refusal(saved: Config, new: Config) -> str | None:
    """Why a run made with `saved` may not continue under `new` (the fields changed that a
    resume may not), or None."""
    changed = resume_changes(saved, new)
    if not changed:
        return None
    may = ", ".join(p + ("*" if p.endswith(".") else "") for p in RESUME_MAY_CHANGE)
    return (f"with a changed {'; '.join(changed)}: its state was made with the run's own "
            f"config; a resume may change only {may} (start a new run for the rest)")


def study_digest(cfg: Config) -> str:
    """A short fingerprint of what made a run's state: every field a resume may not change
    (`RESUME_MAY_CHANGE`). Stored with the server's state and the cluster heads' snapshots,
    so a state or a snapshot from another run (or under an edited config.yaml) is told apart."""
    import hashlib
    import json

    flat = {k: v for k, v in _flat(to_dict(cfg)).items() if not _may_change(k)}
    return hashlib.sha256(json.dumps(flat, sort_keys=True, default=str).encode()).hexdigest()[:16]
