"""The configs shipped with fedhub (package data `fedhub.configs`; see fedhub.config.resolve).

`names()` lists them without importing the schema (pydantic), so `fedhub up --help` stays fast.
`load_yaml` is how every YAML file a user writes is read (configs, sweep specs, energy profiles)
and every `--set` value: here, at the bottom of the map, so the energy model and the plots use it
without the config layer. It refuses, as a `yaml.YAMLError` naming the line, a key given twice and
a document past its bounds (`MAX_NODES` values or `MAX_DEPTH` levels with aliases expanded,
integers of more than `MAX_INT_DIGITS` digits): a 0.4 kB "billion laughs" is refused at once.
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


#: The largest YAML file a user writes that fedhub reads (a config is a few kB).
MAX_FILE_BYTES = 1 << 20


class UnreadableFile(ValueError):
    """A user's YAML file that cannot be read as text (`read_user_text`): the message names it."""


def read_user_text(path, what: str = "config", name: str | None = None) -> str:
    """The text of a YAML file a user wrote (`what`: a config, a sweep spec, an energy profile
    file): `UnreadableFile` naming it (`name`, else the path) when it cannot be read, is a
    folder, is larger than `MAX_FILE_BYTES`, is binary (NUL bytes) or is not UTF-8. The one
    reader of the files `load_yaml` parses."""
    from pathlib import Path

    p = Path(path)
    name = name or repr(str(p))
    try:
        if p.is_dir():
            raise UnreadableFile(f"{name} is a directory, not a {what} file")
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise UnreadableFile(f"{name} is {size:,} bytes; a {what} file is at most "
                                 f"{MAX_FILE_BYTES:,} (is it the right file?)")
        with open(p, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)  # bounded: a pipe or /dev/zero has no size
    except OSError as exc:
        raise UnreadableFile(f"cannot read {what} {name}: {exc.strerror}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise UnreadableFile(f"{name} is more than {MAX_FILE_BYTES:,} bytes; a {what} file is "
                             f"at most {MAX_FILE_BYTES:,} (is it the right file?)")
    if b"\x00" in raw:
        raise UnreadableFile(f"{name} is a binary file, not a YAML {what}")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UnreadableFile(f"{name} is not UTF-8 text ({exc.reason} at byte {exc.start}); "
                             f"a {what} is a YAML text file") from None


class YamlLimitError(yaml.YAMLError):
    """A YAML document past one of the reader's bounds: more than `MAX_NODES` values or deeper
    than `MAX_DEPTH` levels with its aliases expanded, an alias inside the node it names, or an
    integer longer than `MAX_INT_DIGITS` digits."""


#: The most values (scalars, lists and mappings) one YAML document may hold, counting every alias
#: (`*name`) as the values it stands for: the largest built-in config holds a few hundred, and a
#: "billion laughs" of nested aliases would otherwise expand, in whatever walks it (validation,
#: copies, error messages), to more than memory holds.
MAX_NODES = 100_000
#: The deepest nesting (lists and mappings in lists and mappings) of one YAML document, aliases
#: expanded: a config is about 4 levels deep; the readers (the YAML composer, copies, validation)
#: recurse once per level, so a deeper document would end in Python's RecursionError.
MAX_DEPTH = 64
#: Integers of more digits are refused (Python's own limit for turning digits into an integer).
MAX_INT_DIGITS = 4300
_INT_LIMIT = 10 ** MAX_INT_DIGITS


def _line(node_or_mark) -> int:
    mark = getattr(node_or_mark, "start_mark", node_or_mark)
    return mark.line + 1


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, except that a key given twice in one mapping is an error (PyYAML
    keeps the last one silently: `rounds: 2` then `rounds: 3` would run 3 rounds unsaid), and
    that a document nested deeper than `MAX_DEPTH`, or a value Python cannot make (an integer of
    more than `MAX_INT_DIGITS` digits, February 30), is a `yaml.YAMLError` naming its line."""

    _depth = 0

    def compose_node(self, parent, index):
        # The composer recurses once per level: bounded here, before Python's recursion limit.
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise YamlLimitError(f"line {_line(self.peek_event())}: nested more than "
                                     f"{MAX_DEPTH} levels deep (lists and mappings in lists and "
                                     f"mappings); a YAML file here is at most {MAX_DEPTH} deep "
                                     f"(a config is about 4)")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node):
        try:
            value = super().construct_yaml_int(node)
        except ValueError:  # decimal digits past Python's int limit
            value = None
        if value is None or abs(value) >= _INT_LIMIT:  # (hex and octal have no limit of their own)
            raise YamlLimitError(f"line {_line(node)}: an integer of more than "
                                 f"{MAX_INT_DIGITS:,} digits; integers here have at most "
                                 f"{MAX_INT_DIGITS:,} (is it a typo?)")
        return value

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, OverflowError) as exc:  # a value Python cannot make: 2001-02-30
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read the value {_short(node)}: {exc}", node.start_mark) \
                from None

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
                raise DuplicateKeyError(f"the key {_short(key_node)} is given twice (lines "
                                        f"{_line(first)} and {_line(key_node)}); give each key "
                                        f"once")
        return super().construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor("tag:yaml.org,2002:int", _UniqueKeyLoader.construct_yaml_int)


def _short(node) -> str:
    """A scalar node's text as an error message quotes it: a few dozen characters at most."""
    text = node.value if isinstance(node, yaml.ScalarNode) else f"<a {node.id}>"
    return repr(text) if len(text) <= 60 else repr(text[:40]) + f"... ({len(text):,} characters)"


def _children(node) -> list:
    if isinstance(node, yaml.SequenceNode):
        return node.value
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def expanded_size(root) -> tuple[int, int]:
    """(values, depth) of a composed YAML document with every alias expanded, counted once per
    node (memoised: an alias costs a lookup, so a billion laughs costs its few dozen nodes).
    Raises `YamlLimitError` as soon as either passes its bound (`MAX_NODES`, `MAX_DEPTH`), or
    for an alias inside the node it names (it would expand forever)."""
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    open_: set[int] = set()  # the nodes on the current path: meeting one again is a cycle
    stack = [(root, False)]
    while stack:  # iterative: the graph may be deeper than Python's recursion limit
        node, closing = stack.pop()
        key = id(node)
        kids = _children(node)
        if closing:
            open_.discard(key)
            size[key] = n = 1 + sum(size[id(k)] for k in kids)
            depth[key] = d = 1 + max((depth[id(k)] for k in kids), default=0)
            if n > MAX_NODES:
                raise YamlLimitError(f"line {_line(node)}: holds more than {MAX_NODES:,} values "
                                     f"with its aliases (*name) expanded (an alias bomb?); a "
                                     f"YAML file here holds at most {MAX_NODES:,} (a config "
                                     f"holds a few hundred)")
            if d > MAX_DEPTH:
                raise YamlLimitError(f"line {_line(node)}: nested more than {MAX_DEPTH} levels "
                                     f"deep with its aliases (*name) expanded; a YAML file here is "
                                     f"at most {MAX_DEPTH} deep (a config is about 4)")
            continue
        if key in size:
            continue
        if key in open_:
            raise YamlLimitError(f"line {_line(node)}: an alias (*name) inside the node it "
                                 f"names, which would expand forever; give the values instead")
        open_.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in kids if id(k) not in size)
    return size[id(root)], depth[id(root)]


def load_yaml(text: str):
    """YAML text as data, as `yaml.safe_load` reads it but refusing (each a `yaml.YAMLError`
    naming its line) a key given twice (`DuplicateKeyError`), and a document past the reader's
    bounds (`YamlLimitError`: `MAX_NODES` values or `MAX_DEPTH` levels with its aliases
    expanded, checked on the composed graph before anything is built from it; integers of
    more than `MAX_INT_DIGITS` digits). Every YAML file a user writes is read by this, and so is
    every `--set` value."""
    loader = _UniqueKeyLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        expanded_size(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()
