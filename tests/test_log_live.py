"""The live view: a Foxglove WebSocket client receives the file's channels, schemas and bytes, decimated."""
import threading

import pytest
from live_client import collect

from fivebar_rt.log import Phase, phase_of
from fivebar_rt.log.live import LiveView, LiveViewError
from fivebar_rt.log.record import (
    CYCLE_FIELD_NAMES,
    CYCLE_SCHEMA,
    CYCLE_SCHEMA_NAME,
    CYCLE_TOPIC,
    EVENT_TOPIC,
    decode_event,
    encode_event,
    pack_cycle,
    unpack_cycle,
)
from fivebar_rt.log.scene import SCENE_TOPIC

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
                                    until=lambda got: sum(t == EVENT_TOPIC for t, _, _ in got) >= 5
                                    and sum(t == CYCLE_TOPIC for t, _, _ in got) >= 20)   # what is asserted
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
    for (cycle, _t, kind, text, _code), ns in events:
        assert kind == "state" and text == f"at {cycle}" and ns == 10**9 + cycle * 10**6


def test_an_address_in_use_is_one_line():
    first = LiveView("127.0.0.1", 0, live_hz=10.0, rate_hz=1000.0)
    try:
        with pytest.raises(LiveViewError, match=f"127.0.0.1:{first.port}"):
            LiveView("127.0.0.1", first.port, live_hz=10.0, rate_hz=1000.0)
    finally:
        first.close()


def test_a_running_daemon_is_watched_live_with_the_files_messages(tmp_path):
    """`run --sim --log --live 0`: a client connects to the URL the daemon prints, receives decimated cycles,
    the linkage and the stop event while it runs; each live cycle is byte for byte the file's record."""
    import json
    import signal

    from mcap.reader import make_reader
    from test_log_daemon import finish, start, test_config, wait_for_line

    path = tmp_path / "run.mcap"
    daemon = start("run", "--sim", "--config", test_config(tmp_path, live_hz=50.0), "--duration", "120",
                   "--log", path, "--live", "0")
    lines: list[str] = []
    try:
        url = wait_for_line(daemon, r"live view: ws://", lines).split("live view: ")[1].split()[0]
        assert url.startswith("ws://127.0.0.1:")
        sent = {}

        def enough(got):   # tracked a while: ask for the stop, then wait for its event
            tracked = [d for t, _, d in got if t == CYCLE_TOPIC and phase_of(unpack_cycle(d)[-1]) == Phase.TRACK]
            if len(tracked) >= 20 and sum(t == SCENE_TOPIC for t, _, _ in got) >= 3 and not sent:
                daemon.send_signal(signal.SIGTERM)
                sent["at"] = len(got)
            return any(t == EVENT_TOPIC and "stopping: signal SIGTERM" in decode_event(d)[3] for t, _, d in got)
        channels, got = collect(url, {CYCLE_TOPIC, EVENT_TOPIC, SCENE_TOPIC}, enough, timeout_s=120)
        out, err = finish(daemon)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(10)
    assert daemon.returncode == 0, "".join(lines) + err
    assert sent, "the live view never showed the robot tracking"
    live = {int(unpack_cycle(d)[0]): d for t, _, d in got if t == CYCLE_TOPIC}
    assert all(k % 20 == 0 for k in live)                              # 1 kHz decimated to 50 Hz
    with open(path, "rb") as f:
        in_file = {int(unpack_cycle(m.data)[0]): m.data for _, c, m in make_reader(f).iter_messages()
                   if c.topic == CYCLE_TOPIC}
    assert live and all(in_file[k] == d for k, d in live.items())       # the file's own bytes
    scenes = [json.loads(d) for t, _, d in got if t == SCENE_TOPIC]
    assert all(s["entities"][0]["frame_id"] == "fivebar" for s in scenes)
    assert channels[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
