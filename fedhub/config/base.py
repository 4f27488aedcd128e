"""The base of the config's models: the error types and `Section`, which every section
(schema, aggregation) derives from."""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict

from fedhub.rl.dqn_config import Real


class ConfigError(ValueError):
    """A bad config: `path` is the dotted key path, the message says what is allowed."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


class RuleError(ValueError):
    """Raised by a cross-field rule: `path` is relative to the model the rule is defined on."""

    def __init__(self, path: str, message: str):
        self.path = path
        self.message = message
        super().__init__(message)


Num = Real  # one float rule for the config and the learning core


class Section(BaseModel):
    """A config section: unknown keys rejected, strict types, one docstring per field."""

    model_config = ConfigDict(extra="forbid", strict=True, use_attribute_docstrings=True,
                              allow_inf_nan=False, validate_assignment=False)


def folder_name(v: str) -> str:
    """`v` if it is one folder name (the run dir is <runs_root>/<name>), else `RuleError`: never a
    path that leads elsewhere ("../x", "/tmp/x", "a/b")."""
    if v in (".", "..") or any(c in v for c in "/\\\0") or len(v) > 200:
        raise RuleError("", f"{v[:60]!r} is not a folder name: the run dir is runs/<name>; give a "
                        "name without '/', '\\' or NUL, not '.' or '..', at most 200 characters "
                        "(or --run-dir PATH for a run dir elsewhere)")
    return v


#: A config string that names one folder (`folder_name`).
FolderName = Annotated[str, AfterValidator(folder_name)]
