"""A minimal Foxglove WebSocket client (the protocol Foxglove's app speaks), for the live-view tests."""
from __future__ import annotations

import asyncio
import json
import struct
import time

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01                  # binary opcode: subscription id (u32), log time (u64), payload
_HEADER = struct.Struct("<BIQ")


async def _collect(url: str, topics: set[str], until, timeout_s: float):
    """Subscribe to `topics`; collect (topic, log_time_ns, payload) until `until(messages)` or the timeout."""
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout_s) as ws:
        channels: dict[str, dict] = {}
        while not topics <= channels.keys():
            message = json.loads(await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic())))
            if message["op"] == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
        wanted = [channels[t] for t in sorted(topics)]
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in enumerate(wanted)]}))
        got: list[tuple[str, int, bytes]] = []
        while not until(got) and time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                _, sub, log_time = _HEADER.unpack_from(frame)
                got.append((wanted[sub]["topic"], log_time, frame[_HEADER.size:]))
        return channels, got


def collect(url: str, topics: set[str], until, timeout_s: float = 30.0):
    return asyncio.run(_collect(url, topics, until, timeout_s))
