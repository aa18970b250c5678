"""YAML -> frozen dataclasses.

Every section of every config file is a frozen dataclass built by
`from_mapping`, which checks unknown keys, missing keys, types and value
ranges, and raises one `ConfigError` naming the file, the dotted key and
what was expected. The CLI turns that into one line on stderr and exit 2.

Each numeric key declares its range once, where its field is declared
(`checked(default, Range(...), ...)` or `required(Range(...), ...)`);
docs/config.md lists them. `load_yaml` refuses what a config never needs and
an attacker would use: files over a megabyte, aliases (no "billion laughs"),
nesting deeper than `MAX_DEPTH`, duplicate keys (the second would silently
replace the first). Messages quote values short and stay one bounded line.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import math
import os
import re
import reprlib
import stat
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

# The shipped config/ and drivers/ travel in the package as fivebar_rt/data/{config,drivers}: symlinks to the
# repository's top-level folders (the source of truth) in a checkout or an editable install, copies in a wheel.
# Both keep fivebar.yaml's `../drivers/...` pointing at the shipped drive profile.
DATA_DIR = Path(str(importlib.resources.files("fivebar_rt") / "data")).resolve()
CONFIG_DIR = (DATA_DIR / "config").resolve()
DRIVERS_DIR = (DATA_DIR / "drivers").resolve()
REPO_ROOT = Path(__file__).resolve().parent.parent     # a checkout's top level (tests, benchmarks); not in a wheel

MAX_FILE_BYTES = 1 << 20      # the shipped files are a few kB: a megabyte is not a config
MAX_DEPTH = 32                # the deepest shipped file nests 4 levels
_KEY_CHARS, _TEXT_CHARS = 160, 400   # a message's key and text: one line, two at most on a terminal


def _clip(text, limit: int) -> str:
    text = re.sub(r"[\r\n]+", " ", str(text))   # one line, whatever a key or a value held
    return text if len(text) <= limit else text[:limit - 1] + "…"


_repr = reprlib.Repr()
_repr.maxstring = _repr.maxother = 40
_repr.maxlist = _repr.maxtuple = _repr.maxdict = 4
_repr.maxlevel = 2


def short(value) -> str:
    """A value quoted for a message: its repr, bounded (a megabyte of YAML must not become the message)."""
    return _clip(_repr.repr(value), 60)


class ConfigError(Exception):
    """A user mistake in a config file: one line, no traceback."""

    def __init__(self, source: str, key: str, expected: str):
        self.source, self.key, self.expected = str(source), _clip(key, _KEY_CHARS), _clip(expected, _TEXT_CHARS)
        where = f"{self.source}: {self.key}" if key else self.source
        super().__init__(f"{where}: {self.expected}")

    def __reduce__(self):   # rebuilt from its three parts: raised in a sweep's worker, it reaches the caller
        return type(self), (self.source, self.key, self.expected)


class Invalid(ValueError):
    """A cross-key rule broken inside one dataclass (`__post_init__`), naming the key it blames."""

    def __init__(self, key: str, text: str):
        self.key = key
        super().__init__(text)

    def __reduce__(self):
        return type(self), (self.key, str(self))


class _Refused(Exception):
    def __init__(self, key: str, text: str):
        self.key, self.text = key, text


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader without aliases, deep nesting or duplicate keys; plain scalars typed as in YAML 1.2."""

    def __init__(self, stream):
        super().__init__(stream)
        self._keys: list[str | None] = []      # the key path being composed, for messages

    def _dotted(self, last: str | None = None) -> str:
        parts = [p for p in self._keys + [last] if p]
        return "".join(p if p.startswith("[") or i == 0 else "." + p for i, p in enumerate(parts))

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            anchor = self.peek_event().anchor
            raise _Refused(self._dotted(_key_name(index)),
                           f"alias *{_clip(anchor, 40)}: aliases are not accepted in a config (write the value out)")
        if len(self._keys) >= MAX_DEPTH:
            raise _Refused(self._dotted(), f"nested deeper than {MAX_DEPTH} levels")
        self._keys.append(_key_name(index))
        try:
            return super().compose_node(parent, index)
        finally:
            self._keys.pop()

    def compose_mapping_node(self, anchor):
        node = super().compose_mapping_node(anchor)
        first: dict = {}
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode):
                line = first.setdefault((key_node.tag, key_node.value), key_node.start_mark.line)
                if line != key_node.start_mark.line:
                    raise _Refused(self._dotted(_key_name(key_node)),
                                   f"duplicate key at lines {line + 1} and {key_node.start_mark.line + 1} "
                                   "(the second would silently replace the first)")
        return node


def _key_name(index) -> str | None:
    if isinstance(index, yaml.ScalarNode):
        return _clip(index.value, 40)
    if isinstance(index, int):
        return f"[{index}]"
    return None


# Plain scalars are typed by YAML 1.2's core schema, not PyYAML's YAML 1.1: there `1e6` is a string while
# `1:00` is 60 (base 60), `off`/`yes` are booleans and `010` is 8, each a silent surprise in a config.
# Digit-group underscores (`1_000`) are kept, as Python reads them: they are unambiguous.
_CORE_TAGS = {f"tag:yaml.org,2002:{t}" for t in ("bool", "int", "float", "null", "timestamp")}
_Loader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag not in _CORE_TAGS]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_DIGITS = r"[0-9](?:_?[0-9])*"   # an underscore only between two digits, as Python reads `1_000`
for _tag, _pattern, _first in (
        ("null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
        ("bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
        ("int", rf"^(?:[-+]?{_DIGITS}|0o[0-7](?:_?[0-7])*|0x[0-9a-fA-F](?:_?[0-9a-fA-F])*)$", list("-+0123456789")),
        ("float", rf"^(?:[-+]?(?:\.{_DIGITS}|{_DIGITS}(?:\.(?:{_DIGITS})?)?)(?:[eE][-+]?[0-9]+)?"
                  r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", list("-+.0123456789"))):
    _Loader.add_implicit_resolver(f"tag:yaml.org,2002:{_tag}", re.compile(_pattern), _first)


def _core_int(loader, node) -> int:
    """An int by YAML 1.2's core schema: decimal (leading zeros too), 0o octal, 0x hexadecimal."""
    text = loader.construct_scalar(node).replace("_", "")
    if text.startswith(("0o", "0x")):
        return int(text[2:], 8 if text[1] == "o" else 16)
    return int(text, 10)


_Loader.add_constructor("tag:yaml.org,2002:int", _core_int)


def _parse(text: str, source: str, key: str) -> Any:
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    except _Refused as exc:
        raise ConfigError(source, _join(key, exc.key) if exc.key else key, exc.text) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "syntax error"
        raise ConfigError(source, key, f"invalid YAML{at}: {problem}") from None
    finally:
        loader.dispose()


def load_yaml(path: str | Path) -> Any:
    """Read one YAML document; unreadable, oversized, unparsable or refused files are ConfigErrors."""
    path = Path(path)
    try:
        # a FIFO, device or socket is refused before it is opened: reading a FIFO blocks until a writer comes
        mode = os.stat(path).st_mode
        if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):   # (a directory: open() says so below)
            raise ConfigError(str(path), "", "not a regular file (a FIFO, device or socket): expected a YAML file")
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror or exc})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(str(path), "", f"larger than {MAX_FILE_BYTES // 1024} KiB: not a config file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(str(path), "", "expected UTF-8 text") from None
    return _parse(text, str(path), "")


def parse_value(text: str, source: str, key: str) -> Any:
    """One YAML value given on the command line (`replay --set k_nm=1e3`), under load_yaml's rules."""
    return _parse(text, source, key)


def positive(value: float) -> bool:
    return value > 0


def non_negative(value: float) -> bool:
    return value >= 0


def _number(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


@dataclasses.dataclass(frozen=True)
class Range:
    """The documented range of a key: [low, high] (or (low, high] with `low_open`), in `unit`.

    Every element of a list value (joint limits, a point) must lie in it;
    null passes only if `nullable`.
    """
    low: float
    high: float
    unit: str = ""
    low_open: bool = False
    nullable: bool = False

    def __call__(self, value) -> bool:
        if value is None:
            return self.nullable
        if isinstance(value, tuple):
            return all(self(v) for v in value)
        return (self.low < value if self.low_open else self.low <= value) and value <= self.high

    def __str__(self) -> str:
        text = f"{'(' if self.low_open else '['}{_number(self.low)}, {_number(self.high)}]"
        return text + (f" {self.unit}" if self.unit else "")


def _check(predicate, expected: str) -> dict:
    if isinstance(predicate, Range):
        expected = f"{expected} in {predicate}" + (" or null" if predicate.nullable else "")
    return {"check": (predicate, expected)}


def required(predicate, expected: str):
    """A field with no default whose value `from_mapping` checks (a `Range` adds itself to `expected`)."""
    return dataclasses.field(metadata=_check(predicate, expected))


def checked(default, predicate, expected: str):
    """A field with a default whose value `from_mapping` checks (a `Range` adds itself to `expected`)."""
    return dataclasses.field(default=default, metadata=_check(predicate, expected))


def declared(cls, name: str):
    """(predicate, expected) of field `name` of `cls`: its documented range, for cross-key rules and docs."""
    return next(f for f in dataclasses.fields(cls) if f.name == name).metadata["check"]



def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin in (tuple, list):
        return "a list"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if tp is type(None):
        return "null"
    if getattr(tp, "__name__", None) == "Literal" or origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(tp, value, source: str, key: str):
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _convert(arg, value, source, key)
            except ConfigError:
                continue
        raise ConfigError(source, key, f"expected {_type_name(tp)}, got {short(value)}")
    if tp is type(None):
        if value is None:
            return None
        raise ConfigError(source, key, f"expected null, got {short(value)}")
    if origin is typing.Literal:
        if value in typing.get_args(tp):
            return value
        raise ConfigError(source, key, f"expected {_type_name(tp)}, got {short(value)}")
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, source, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(source, key, f"expected a list, got {short(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, key, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, source, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"expected a mapping, got {short(value)}")
        return types.MappingProxyType(
            {_convert(kt, k, source, key): _convert(vt, v, source, f"{key}.{k}") for k, v in value.items()}
        )
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(source, key, f"expected a finite number, got {short(value)}")
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"unsupported config type {tp!r} at {key}")
    raise ConfigError(source, key, f"expected {_type_name(tp)}, got {short(value)}")


def from_mapping(cls, data: Any, source: str | Path, key: str = ""):
    """Build frozen dataclass `cls` from a YAML mapping, checking everything."""
    source = str(source)
    if not isinstance(data, Mapping):
        raise ConfigError(source, key or "(top level)", f"expected a mapping, got {short(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in data:
        if name not in fields:
            known = ", ".join(sorted(fields))
            shown = name if isinstance(name, str) and name.isprintable() and name.strip() == name else short(name)
            raise ConfigError(source, _join(key, shown), f"unknown key (expected one of: {known})")
    values = {}
    for name, field in fields.items():
        sub = _join(key, name)
        if name not in data:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(source, sub, f"missing key (expected {_type_name(hints[name])})")
            continue
        value = _convert(hints[name], data[name], source, sub)
        constraint = field.metadata.get("check")
        if constraint is not None and not constraint[0](value):
            raise ConfigError(source, sub, f"expected {constraint[1]}, got {short(data[name])}")
        values[name] = value
    try:
        return cls(**values)
    except ConfigError:
        raise
    except Invalid as exc:     # a cross-key rule that names its key
        raise ConfigError(source, _join(key, exc.key), str(exc)) from None
    except ValueError as exc:  # cross-field checks in __post_init__
        raise ConfigError(source, key or "(top level)", str(exc)) from None


def load(cls, path: str | Path, key: str = ""):
    """Load a whole YAML file (or one top-level section of it) into `cls`."""
    data = load_yaml(path)
    if key:
        if not isinstance(data, Mapping) or key not in data:
            raise ConfigError(str(path), key, "missing section")
        data = data[key]
    return from_mapping(cls, data, path, key)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else str(name)
