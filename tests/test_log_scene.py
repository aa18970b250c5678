"""/fivebar/scene: the linkage as a Foxglove SceneUpdate, checked against Foxglove's own schema."""
import json
import math

import numpy as np
import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import json_format
from mcap.reader import make_reader

from fivebar_rt.config import ConfigError
from fivebar_rt.log import CYCLE_FIELD_NAMES, DirectLogWriter, LogWriter, read_log
from fivebar_rt.log.scene import DIGITS, SCENE_SCHEMA_NAME, SCENE_TOPIC
from fivebar_rt.model import FiveBar

ROBOT = FiveBar.table1()
LINKAGE = (ROBOT.geometry, ROBOT.assembly)
INDEX = {name: i for i, name in enumerate(CYCLE_FIELD_NAMES)}


def moving_rows(n):
    """Cycle records of the robot swinging about the reference posture, reference = FK of the angles."""
    rows = []
    for k in range(n):
        th2 = math.radians(100.0 + 5.0 * math.sin(k * 2e-3))
        th5 = math.radians(80.0 + 5.0 * math.cos(k * 3e-3))
        x, y, _, _ = ROBOT.forward_kinematics(th2, th5)
        row = [0.0] * len(CYCLE_FIELD_NAMES)
        row[INDEX["cycle"]], row[INDEX["t"]] = k, k * 1e-3
        row[INDEX["th2"]], row[INDEX["th5"]] = th2, th5
        row[INDEX["x"]], row[INDEX["y"]], row[INDEX["x_ref"]], row[INDEX["y_ref"]] = x, y, x + 1e-3, y
        row[INDEX["statusword2"]] = row[INDEX["statusword5"]] = 0x1237
        row[INDEX["flags"]] = 0
        rows.append(row)
    return rows


def scene_messages(path):
    with open(path, "rb") as f:
        return [(schema, channel, message) for schema, channel, message in make_reader(f).iter_messages()
                if channel.topic == SCENE_TOPIC]


@pytest.mark.parametrize("writer", [LogWriter, DirectLogWriter])
def test_the_scene_draws_the_logged_linkage_at_the_configured_rate(tmp_path, writer):
    path = tmp_path / "scene.mcap"
    rows = moving_rows(3000)
    with writer(path, {"test": "scene"}, {}, 1000.0, scene_hz=20.0, linkage=LINKAGE) as w:
        for row in rows:
            assert w.write_cycle(row, block=True)
    found = scene_messages(path)
    assert len(found) == 3000 // 50                                  # every 50th cycle at 1 kHz
    log = read_log(path, strict=True)
    assert len(log) == 3000 and np.array_equal(log["cycle"], np.arange(3000))
    l1, l2, l3, l4, l5 = ROBOT.geometry
    tol = 1.5 * 10.0 ** -DIGITS
    for k, (schema, channel, message) in enumerate(found):
        assert (schema.name, schema.encoding, channel.message_encoding) == (SCENE_SCHEMA_NAME, "jsonschema", "json")
        data = json.loads(message.data)
        linkage, reference = data["entities"]
        assert linkage["timestamp"] == {"sec": message.log_time // 10**9, "nsec": message.log_time % 10**9}
        o2, a, p, b, o5 = [(q["x"], q["y"]) for q in linkage["lines"][0]["points"]]
        row = rows[50 * k]
        assert o2 == (0.0, 0.0) and o5 == (l1, 0.0)
        assert math.dist(o2, a) == pytest.approx(l2, abs=tol) and math.dist(a, p) == pytest.approx(l3, abs=tol)
        assert math.dist(p, b) == pytest.approx(l4, abs=tol) and math.dist(b, o5) == pytest.approx(l5, abs=tol)
        assert p == pytest.approx((row[INDEX["x"]], row[INDEX["y"]]), abs=tol)
        ref = reference["spheres"][0]["pose"]["position"]
        assert (ref["x"], ref["y"]) == pytest.approx((row[INDEX["x_ref"]], row[INDEX["y_ref"]]), abs=tol)
        # Foxglove's published SceneUpdate accepts every field name and type (its protobuf JSON form
        # writes times as strings, ours as {sec, nsec} as Foxglove's JSON schema has them: checked above)
        for entity in data["entities"]:
            entity.pop("timestamp"), entity.pop("lifetime")
        json_format.ParseDict(data, SceneUpdate())


def test_angles_that_do_not_close_the_linkage_draw_nothing(tmp_path):
    from fivebar_rt.log.scene import linkage_points
    assert linkage_points(*LINKAGE, math.nan, 1.0) is None
    assert linkage_points(*LINKAGE, math.radians(100.0), math.radians(-100.0)) is None   # links cannot meet
    rows = moving_rows(300)
    for row in rows[::20]:                                           # every other scene cycle (0, 20, ...)
        row[INDEX["th2"]] = math.nan
    with DirectLogWriter(tmp_path / "gaps.mcap", {}, {}, 1000.0, scene_hz=100.0, linkage=LINKAGE) as w:
        for row in rows:
            w.write_cycle(row)
    assert len(scene_messages(tmp_path / "gaps.mcap")) == len(range(10, 300, 20))        # 10, 30, ...
    assert len(read_log(tmp_path / "gaps.mcap", strict=True)) == 300


def test_no_scene_without_a_linkage_or_at_rate_zero(tmp_path):
    for name, options in (("none.mcap", {}), ("zero.mcap", {"scene_hz": 0.0, "linkage": LINKAGE})):
        with DirectLogWriter(tmp_path / name, {}, {}, 1000.0, **options) as w:
            for row in moving_rows(200):
                w.write_cycle(row)
        assert scene_messages(tmp_path / name) == []


def test_cycles_read_the_same_with_and_without_a_scene_between_them(tmp_path):
    rows = moving_rows(20_000)                                       # several chunks of 64 KiB
    logs = []
    for name, scene_hz in (("plain.mcap", 0.0), ("scene.mcap", 333.0)):
        with DirectLogWriter(tmp_path / name, {}, {}, 1000.0, chunk_kib=64, scene_hz=scene_hz, linkage=LINKAGE) as w:
            for k, row in enumerate(rows):
                w.write_cycle(row)
                if k % 777 == 0:
                    w.event(k, k * 1e-3, "info", f"event at {k}")
        logs.append(read_log(tmp_path / name, strict=True))
    plain, scene = logs
    assert len(scene_messages(tmp_path / "scene.mcap")) == len(range(0, 20_000, 3))
    assert plain.cycles.tobytes() == scene.cycles.tobytes()
    assert [e.text for e in scene.events] == [e.text for e in plain.events] == [f"event at {k}" for k in range(0, 20_000, 777)]


def test_a_negative_scene_rate_is_a_config_error():
    with pytest.raises(ConfigError, match="scene_hz"):
        DirectLogWriter("/tmp/never.mcap", {}, {}, 1000.0, scene_hz=-1.0)
