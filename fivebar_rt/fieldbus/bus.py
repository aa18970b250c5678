"""Open a python-can bus from config.

The bus section of a config is passed to `can.Bus(**kwargs)` as it is:
`interface`, `channel`, `bitrate` and any other keyword the python-can
interface takes (`fd`, `data_bitrate`, `receive_own_messages`, `can_filters`,
`app_name` for vector, `host`/`port` for socketcand ...). So socketcan, pcan,
kvaser, virtual and remote (python-can-remote) work without code changes:

    bus: {interface: socketcan, channel: can0, bitrate: 1000000}
    bus: {interface: pcan, channel: PCAN_USBBUS1, bitrate: 1000000}
    bus: {interface: remote, channel: "ws://127.0.0.1:54701/", bitrate: 1000000}
    bus: {interface: virtual, channel: fivebar}

Mistakes are caught before python-can sees them where that is possible
(unknown interface, wrong types, a misspelt well-known key) and reported as
one `ConfigError` naming the key and what was expected; a bus that fails to
open (no such device, driver missing) is one `FieldbusError` naming the
interface and channel.
"""
from __future__ import annotations

import difflib
import importlib
import inspect
from collections.abc import Mapping
from typing import Any

import can

from fivebar_rt.config import ConfigError

from .errors import FieldbusError

#: Keys python-can itself understands for every interface.
COMMON_KEYS = ("interface", "channel", "bitrate", "data_bitrate", "fd", "receive_own_messages",
               "can_filters", "single_handle", "rx_queue_size", "preserve_timestamps", "context")

# Interfaces whose channel is an integer in python-can.
_INT_CHANNELS = {"kvaser", "vector", "ixxat", "neovi", "nican", "systec", "cantact"}


def valid_interfaces() -> frozenset[str]:
    from can.interfaces import VALID_INTERFACES

    return VALID_INTERFACES


def _interface_params(interface: str) -> tuple[set[str], bool] | None:
    """(parameter names, takes **kwargs) of the interface's bus class, or None if unknown."""
    from can.interfaces import BACKENDS

    try:
        module_name, class_name = BACKENDS[interface]
        cls = getattr(importlib.import_module(module_name), class_name)
        sig = inspect.signature(cls.__init__)
    except Exception:
        return None
    names = {p.name for p in sig.parameters.values() if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    return names - {"self"}, any(p.kind == p.VAR_KEYWORD for p in sig.parameters.values())


def check_bus_config(config: Any, source: str = "bus config", key: str = "bus") -> dict[str, Any]:
    """Validate a bus mapping; return the kwargs for `can.Bus`."""

    def sub(name: str) -> str:
        return f"{key}.{name}" if key else name

    if not isinstance(config, Mapping):
        raise ConfigError(source, key, f"expected a mapping with interface and channel, got {config!r}")
    kwargs = dict(config)
    interface = kwargs.get("interface")
    if interface is None:
        raise ConfigError(source, sub("interface"),
                          "missing key (expected a python-can interface name, e.g. socketcan, pcan, kvaser, virtual, remote)")
    if not isinstance(interface, str) or interface not in valid_interfaces():
        names = ", ".join(sorted(valid_interfaces()))
        raise ConfigError(source, sub("interface"), f"expected one of: {names}; got {interface!r}")
    if "channel" not in kwargs:
        raise ConfigError(source, sub("channel"), "missing key (expected the interface's channel, e.g. can0)")
    channel = kwargs["channel"]
    if isinstance(channel, bool) or not isinstance(channel, (str, int)):
        raise ConfigError(source, sub("channel"), f"expected a string or an integer, got {channel!r}")
    if "bitrate" in kwargs:
        b = kwargs["bitrate"]
        if isinstance(b, bool) or not isinstance(b, int) or not 5_000 <= b <= 1_000_000:
            raise ConfigError(source, sub("bitrate"), f"expected an integer bit rate 5000..1000000 (bit/s), got {b!r}")
    params = _interface_params(interface)
    for name in kwargs:
        if not isinstance(name, str):
            raise ConfigError(source, key, f"expected string keys, got {name!r}")
        if name in COMMON_KEYS or (params is not None and name in params[0]):
            continue
        close = difflib.get_close_matches(name, COMMON_KEYS + tuple(sorted(params[0] if params else ())), 1, 0.75)
        if close:
            raise ConfigError(source, sub(name), f"unknown key (did you mean {close[0]!r}?)")
        if params is not None and not params[1]:
            known = ", ".join(sorted(set(COMMON_KEYS) | params[0]))
            raise ConfigError(source, sub(name), f"unknown key for interface {interface!r} (expected one of: {known})")
    if interface in _INT_CHANNELS and isinstance(channel, str) and channel.isdigit():
        kwargs["channel"] = int(channel)
    return kwargs


def open_bus(config: Mapping[str, Any], source: str = "bus config", key: str = "bus") -> can.BusABC:
    """`can.Bus(**config)` after checking it; errors are one line, no traceback."""
    kwargs = check_bus_config(config, source, key)
    try:
        return can.Bus(**kwargs)
    except Exception as exc:  # python-can raises CanError, OSError, ImportError, ValueError, TypeError ...
        raise FieldbusError(
            f"cannot open CAN bus interface={kwargs['interface']!r} channel={kwargs['channel']!r}: "
            f"{type(exc).__name__}: {exc}"
        ) from None


def parse_bus_override(text: str, source: str = "--bus") -> dict[str, Any]:
    """"socketcan:can0" -> {"interface": "socketcan", "channel": "can0"}.

    Split at the first colon, so "remote:ws://127.0.0.1:54701/" keeps its URL;
    a channel of digits becomes an integer for interfaces that number channels
    (kvaser:0). Merge the result over the config's bus mapping.
    """
    if not isinstance(text, str) or ":" not in text:
        raise ConfigError(source, "", f"expected INTERFACE:CHANNEL (e.g. socketcan:can0, remote:ws://127.0.0.1:54701/), got {text!r}")
    interface, channel = text.split(":", 1)
    interface, channel = interface.strip(), channel.strip()
    if not interface or not channel:
        raise ConfigError(source, "", f"expected INTERFACE:CHANNEL with both parts non-empty, got {text!r}")
    if interface not in valid_interfaces():
        names = ", ".join(sorted(valid_interfaces()))
        raise ConfigError(source, "", f"unknown interface {interface!r} (expected one of: {names})")
    value: str | int = int(channel) if interface in _INT_CHANNELS and channel.isdigit() else channel
    return {"interface": interface, "channel": value}


# Settings of the bus itself, not of an interface: they survive `--bus` naming another interface.
_BUS_WIDE = ("bitrate", "fd", "data_bitrate")


def override_bus(bus, text: str, source: str = "--bus") -> dict[str, Any]:
    """The config's bus mapping with `--bus INTERFACE:CHANNEL` applied: the same interface keeps
    all its settings, another one keeps only the bus-wide ones (bitrate, fd, data_bitrate)."""
    override = parse_bus_override(text, source)
    base = dict(bus) if isinstance(bus, Mapping) else {}
    if base.get("interface") != override["interface"]:
        base = {k: v for k, v in base.items() if k in _BUS_WIDE}
    return base | override
