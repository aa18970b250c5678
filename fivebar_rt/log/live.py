"""A live view of the running daemon for Foxglove (app or browser), served by the logger process.

The logger process hands every message it writes to the file to `LiveView`
too: the same topics, schemas and CDR/JSON bytes as the MCAP file, so a
Foxglove layout made for a log works live. The server is the foxglove-sdk's
WebSocket server (Foxglove WebSocket protocol, Rust core: its sending runs
on the SDK's own threads, in the logger process, never in the daemon's).
Cycles are decimated to `live_hz`; events and the scene go out as written.
With no client connected, a message costs one `has_sinks` check.
"""
from __future__ import annotations

from .record import CYCLE_SCHEMA, CYCLE_SCHEMA_NAME, CYCLE_TOPIC, EVENT_SCHEMA, EVENT_SCHEMA_NAME, EVENT_TOPIC
from .scene import SCENE_SCHEMA, SCENE_SCHEMA_NAME, SCENE_TOPIC


class LiveViewError(Exception):
    """The live view could not start (SDK missing, address in use): one line."""


class LiveView:
    def __init__(self, host: str, port: int, live_hz: float, rate_hz: float, *, name: str = "fivebar_rt"):
        try:
            import foxglove
        except ImportError:
            raise LiveViewError("the live view needs the foxglove-sdk package "
                                "(pip install 'fivebar_rt[live]')") from None
        self._context = foxglove.Context()   # our own: nothing else in the process logs to these sinks
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        except Exception as exc:   # the SDK raises its own RuntimeError for a bind failure
            raise LiveViewError(f"live view on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self.host = host

        def channel(topic, schema_name, encoding, schema, message_encoding):
            data = schema if isinstance(schema, bytes) else schema.encode()
            return foxglove.Channel(topic, schema=foxglove.Schema(name=schema_name, encoding=encoding, data=data),
                                    message_encoding=message_encoding, context=self._context)
        self._cycle = channel(CYCLE_TOPIC, CYCLE_SCHEMA_NAME, "ros2msg", CYCLE_SCHEMA, "cdr")
        self._event = channel(EVENT_TOPIC, EVENT_SCHEMA_NAME, "ros2msg", EVENT_SCHEMA, "cdr")
        self._scene = channel(SCENE_TOPIC, SCENE_SCHEMA_NAME, "jsonschema", SCENE_SCHEMA, "json")
        self.every = max(1, round(rate_hz / live_hz)) if live_hz > 0 else 0   # 0: no cycles, events only
        self.cycles_sent = 0

    def cycle(self, data: bytes, cycle: int, log_time_ns: int) -> None:
        if self.every and cycle % self.every == 0 and self._cycle.has_sinks():
            self._cycle.log(data, log_time=log_time_ns)
            self.cycles_sent += 1

    def event(self, data: bytes, log_time_ns: int) -> None:
        if self._event.has_sinks():
            self._event.log(data, log_time=log_time_ns)

    def scene(self, data: bytes, log_time_ns: int) -> None:
        if self._scene.has_sinks():
            self._scene.log(data, log_time=log_time_ns)

    def close(self) -> None:
        self.server.stop()
