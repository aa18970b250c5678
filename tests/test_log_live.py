"""The live view: a Foxglove WebSocket client receives the file's channels, schemas and bytes, decimated."""
import threading

import pytest

from fivebar_rt.log.live import LiveView, LiveViewError
from fivebar_rt.log.record import (CYCLE_FIELD_NAMES, CYCLE_SCHEMA, CYCLE_SCHEMA_NAME, CYCLE_TOPIC, EVENT_TOPIC,
                                   decode_event, encode_event, pack_cycle, unpack_cycle)
from fivebar_rt.log.scene import SCENE_TOPIC

from live_client import collect

pytest.importorskip("foxglove")


def test_a_client_gets_every_nth_cycle_and_every_event_with_the_files_schemas():
    view = LiveView("127.0.0.1", 0, live_hz=50.0, rate_hz=1000.0)
    try:
        assert view.every == 20
        stop = threading.Event()

        def produce():   # like the logger: cycles at "1 kHz", an event every 100 cycles, until the client has enough
            row = [0] * len(CYCLE_FIELD_NAMES)
            k = 0
            while not stop.is_set() and k < 2_000_000:
                row[0], row[1] = k, k * 1e-3
                view.cycle(pack_cycle(row), k, 10**9 + k * 10**6)
                if k % 100 == 0:
                    view.event(encode_event(k, k * 1e-3, "state", f"at {k}"), 10**9 + k * 10**6)
                k += 1
                if k % 200 == 0:
                    stop.wait(0.001)
        producer = threading.Thread(target=produce)
        producer.start()
        try:
            channels, got = collect(f"ws://127.0.0.1:{view.port}", {CYCLE_TOPIC, EVENT_TOPIC},
                                    until=lambda got: sum(t == EVENT_TOPIC for t, _, _ in got) >= 5)
        finally:
            stop.set()
            producer.join(timeout=30)
    finally:
        view.close()
    assert {SCENE_TOPIC, CYCLE_TOPIC, EVENT_TOPIC} <= channels.keys()
    cycle_channel = channels[CYCLE_TOPIC]
    assert (cycle_channel["encoding"], cycle_channel["schemaName"], cycle_channel["schemaEncoding"]) == \
        ("cdr", CYCLE_SCHEMA_NAME, "ros2msg")
    assert cycle_channel["schema"] == CYCLE_SCHEMA
    cycles = [unpack_cycle(data) for topic, _, data in got if topic == CYCLE_TOPIC]
    events = [(decode_event(data), ns) for topic, ns, data in got if topic == EVENT_TOPIC]
    assert len(cycles) >= 20 and len(events) >= 5
    numbers = [int(c[0]) for c in cycles]
    assert all(n % 20 == 0 for n in numbers) and numbers == sorted(numbers)   # decimated 1000 -> 50 Hz, in order
    assert all(c[1] == pytest.approx(c[0] * 1e-3) for c in cycles)
    for (cycle, t, kind, text, _code), ns in events:
        assert kind == "state" and text == f"at {cycle}" and ns == 10**9 + cycle * 10**6


def test_an_address_in_use_is_one_line():
    first = LiveView("127.0.0.1", 0, live_hz=10.0, rate_hz=1000.0)
    try:
        with pytest.raises(LiveViewError, match=f"127.0.0.1:{first.port}"):
            LiveView("127.0.0.1", first.port, live_hz=10.0, rate_hz=1000.0)
    finally:
        first.close()
