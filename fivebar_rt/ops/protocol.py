"""The operator socket's protocol, shared by the server (daemon) and the client.

One request per connection: the client connects to the UNIX stream socket,
sends one line (UTF-8, at most MAX_REQUEST_BYTES including the newline) and
reads one line back; the server closes the connection after its reply.

Request: a JSON object `{"cmd": "status"}` (optional string field `"by"`,
who asks, reported with stop/estop), or just the command word (`status`,
`stop`, `estop`), so `echo status | socat - UNIX-CONNECT:PATH` works.

Reply: a JSON object, `{"ok": true, "cmd": ..., ...}` or
`{"ok": false, "error": "one line"}`. Numbers that are not finite are null.
"""
from __future__ import annotations

import json
import math
import os

MAX_REQUEST_BYTES = 1024
MAX_REPLY_BYTES = 1 << 20          # what a client reads at most
COMMANDS = ("status", "stop", "estop")
PRIORITY_COMMANDS = frozenset({"stop", "estop"})   # never wait behind status requests
DEFAULT_SOCKET = "/run/fivebar_rt/control.sock"
SOCKET_MODE = 0o660
SERVICE_USER = "fivebar"           # the account of the systemd unit (systemd/fivebar-rt.sysusers)


class RequestError(ValueError):
    """A request the server cannot act on; its text is the error reply."""


def parse_request(line: bytes) -> tuple[str, dict]:
    """(command, request fields) from one request line; RequestError otherwise."""
    try:
        text = line.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise RequestError("request is not UTF-8 text") from None
    if not text:
        raise RequestError("empty request: send one line, e.g. {\"cmd\": \"status\"}")
    if text.startswith("{"):
        try:
            request = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RequestError(f"request is not valid JSON ({exc.msg} at column {exc.colno})") from None
        except ValueError as exc:       # not a syntax error: e.g. an integer past Python's digit limit
            raise RequestError(f"request is not valid JSON ({exc})") from None
        if not isinstance(request, dict):
            raise RequestError("request must be a JSON object")
        cmd = request.get("cmd")
        if not isinstance(cmd, str):
            raise RequestError("request has no string field \"cmd\"")
        by = request.get("by")
        if by is not None and not isinstance(by, str):
            raise RequestError("field \"by\" must be a string")
    else:
        cmd, request = text, {}
    if cmd not in COMMANDS:
        shown = cmd if len(cmd) <= 40 else cmd[:40] + "…"
        raise RequestError(f"unknown command {shown!r}: expected one of {', '.join(COMMANDS)}")
    return cmd, request


def encode_request(cmd: str, **fields) -> bytes:
    return (json.dumps({"cmd": cmd, **fields}, separators=(",", ":")) + "\n").encode()


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False)   # built once


def encode_reply(reply: dict) -> bytes:
    try:                       # ≈ 30 µs for a status reply; the NaN pass doubles that, so only when needed
        text = _ENCODER.encode(reply)
    except ValueError:
        text = _ENCODER.encode(_finite(reply))
    return (text + "\n").encode()


def _finite(value):
    """NaN/inf → None, recursively (strict JSON for scripts: jq rejects NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def fallback_socket_path() -> str:
    """Where `run --sim` listens when the configured socket cannot be created
    (e.g. /run/fivebar_rt as a normal user); clients look here second."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = os.path.join(runtime, "fivebar_rt") if runtime else f"/tmp/fivebar_rt-{os.getuid()}"
    return os.path.join(base, "control.sock")


__all__ = ["COMMANDS", "DEFAULT_SOCKET", "SERVICE_USER", "MAX_REQUEST_BYTES", "RequestError", "encode_reply", "encode_request",
           "fallback_socket_path", "parse_request"]
