"""YAML -> frozen dataclasses.

Every section of every config file is a frozen dataclass built by
`from_mapping`, which checks unknown keys, missing keys, types and value
ranges, and raises one `ConfigError` naming the file, the dotted key and
what was expected. The CLI turns that into one line on stderr and exit 2.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import math
import types
import typing
from pathlib import Path
from typing import Any, Mapping

import yaml

# The shipped config/ and drivers/ travel in the package as fivebar_rt/data/{config,drivers}: symlinks to the
# repository's top-level folders (the source of truth) in a checkout or an editable install, copies in a wheel.
# Both keep fivebar.yaml's `../drivers/...` pointing at the shipped drive profile.
DATA_DIR = Path(str(importlib.resources.files("fivebar_rt") / "data")).resolve()
CONFIG_DIR = (DATA_DIR / "config").resolve()
DRIVERS_DIR = (DATA_DIR / "drivers").resolve()
REPO_ROOT = Path(__file__).resolve().parent.parent     # a checkout's top level (tests, benchmarks); not in a wheel


class ConfigError(Exception):
    """A user mistake in a config file: one line, no traceback."""

    def __init__(self, source: str, key: str, expected: str):
        self.source, self.key, self.expected = str(source), key, expected
        where = f"{self.source}: {key}" if key else self.source
        super().__init__(f"{where}: {expected}")


def load_yaml(path: str | Path) -> Any:
    """Read one YAML document; unreadable or unparsable files are ConfigErrors."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "", "expected UTF-8 text") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "syntax error"
        raise ConfigError(str(path), "", f"invalid YAML{at}: {problem}") from None


def positive(value: float) -> bool:
    return value > 0


def non_negative(value: float) -> bool:
    return value >= 0


def required(predicate, expected: str):
    """A field with no default whose value `from_mapping` checks."""
    return dataclasses.field(metadata={"check": (predicate, expected)})


def checked(default, predicate, expected: str):
    """A field with a default whose value `from_mapping` checks."""
    return dataclasses.field(default=default, metadata={"check": (predicate, expected)})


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
        raise ConfigError(source, key, f"expected {_type_name(tp)}, got {value!r}")
    if tp is type(None):
        if value is None:
            return None
        raise ConfigError(source, key, f"expected null, got {value!r}")
    if origin is typing.Literal:
        if value in typing.get_args(tp):
            return value
        raise ConfigError(source, key, f"expected {_type_name(tp)}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, source, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(source, key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, key, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, source, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"expected a mapping, got {value!r}")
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
                raise ConfigError(source, key, f"expected a finite number, got {value!r}")
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"unsupported config type {tp!r} at {key}")
    raise ConfigError(source, key, f"expected {_type_name(tp)}, got {value!r}")


def from_mapping(cls, data: Any, source: str | Path, key: str = ""):
    """Build frozen dataclass `cls` from a YAML mapping, checking everything."""
    source = str(source)
    if not isinstance(data, Mapping):
        raise ConfigError(source, key or "(top level)", f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in data:
        if name not in fields:
            known = ", ".join(sorted(fields))
            shown = name if isinstance(name, str) and name.isprintable() and name.strip() == name else repr(name)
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
            raise ConfigError(source, sub, f"expected {constraint[1]}, got {data[name]!r}")
        values[name] = value
    try:
        return cls(**values)
    except ConfigError:
        raise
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
