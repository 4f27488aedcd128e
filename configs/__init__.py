"""The configs shipped with fedhub (package data `fedhub.configs`; see fedhub.config.resolve).

`names()` lists them without importing the schema (pydantic), so `fedhub up --help` stays fast.
`load_yaml` is how every YAML file a user writes is read (configs, sweep specs, energy profiles):
here, at the bottom of the map, so the energy model and the plots use it without the config layer.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import yaml


def names() -> dict[str, Path]:
    """The built-in configs: name (file stem) → file, sorted by name."""
    root = resources.files(__name__)
    return {Path(p.name).stem: Path(str(p)) for p in sorted(root.iterdir(), key=lambda p: p.name)
            if p.name.endswith(".yaml")}


class DuplicateKeyError(yaml.YAMLError):
    """A key given twice in one mapping of a YAML file."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, except that a key given twice in one mapping is an error (PyYAML
    keeps the last one silently: `rounds: 2` then `rounds: 3` would run 3 rounds unsaid)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _value in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # `<<: *base`: merged keys may be overridden, as YAML says
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:  # an unhashable key: the base loader names it
                continue
            if first is not key_node:
                raise DuplicateKeyError(f"the key {key!r} is given twice (lines "
                                        f"{first.start_mark.line + 1} and "
                                        f"{key_node.start_mark.line + 1}); give each key once")
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str):
    """YAML text as data, as `yaml.safe_load` reads it but refusing a key given twice
    (`DuplicateKeyError`, a `yaml.YAMLError`): every YAML file a user writes is read by this."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader)
