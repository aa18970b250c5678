"""Drive profile, unit conversions, bus config, bus budget: numbers and one-line errors."""
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fivebar_rt.config import REPO_ROOT, ConfigError
from fivebar_rt.fieldbus import (
    FieldbusError,
    PdoLayout,
    check_bus_config,
    cycle_budget,
    frame_bits,
    load_profile,
    open_bus,
    override_bus,
    parse_bus_override,
    profile_budget,
)

PROFILE = REPO_ROOT / "drivers/delta_asda/profile.yaml"


@pytest.fixture(scope="module")
def profile():
    return load_profile(PROFILE)


def test_shipped_profile(profile):
    assert profile.position.counts_per_rev == 131072
    assert profile.torque.rated_nm == 1.27 and profile.torque.max_nm == 3.8
    assert profile.mode_of_operation == 10
    assert profile.rpdo_layout.entries == ("controlword", "target_torque") and profile.rpdo_layout.size == 4
    assert profile.tpdo_layout.entries == ("statusword", "position_actual", "torque_actual")
    assert profile.tpdo_layout.size == 8
    assert profile.rpdo_layout.mapping == (0x60400010, 0x60710010)
    assert profile.tpdo_layout.mapping == (0x60410010, 0x60640020, 0x60770010)
    assert profile.eds_path == (REPO_ROOT / "drivers/delta_asda/delta_asda.eds").resolve()
    assert profile.max_torque_units == 2992                    # round(3.8 / 1.27 * 1000)


def test_unit_conversions(profile):
    assert profile.counts_to_rad(131072) == pytest.approx(2 * math.pi)
    assert profile.rad_to_counts(math.pi / 2) == 32768
    assert profile.units_to_nm(1000) == pytest.approx(1.27)
    assert profile.nm_to_units(1.27) == 1000
    assert profile.nm_to_units(0.000634) == 0 and profile.nm_to_units(0.000636) == 1     # rounds to per mille
    assert profile.nm_to_units(100.0) == 2992 and profile.nm_to_units(-100.0) == -2992   # clamp to max torque
    assert profile.nm_to_units(float("nan")) == 0
    assert profile.nm_to_units(float("inf")) == 2992
    assert profile.rad_s_per_velocity_unit * 10 * 60 == pytest.approx(2 * math.pi)      # 0.1 rpm


def test_layout_packs_little_endian():
    layout = PdoLayout.of(["statusword", "position_actual", "torque_actual"])
    assert layout.struct.pack(0x1237, -2, -1000) == bytes.fromhex("3712feffffff18fc")
    with pytest.raises(ValueError, match="8"):
        PdoLayout.of(["position_actual", "velocity_actual", "statusword"])
    with pytest.raises(ValueError, match="unknown"):
        PdoLayout.of(["statusword", "nope"])


def _write_profile(tmp_path, **changes) -> Path:
    data = yaml.safe_load(PROFILE.read_text())
    data["eds"] = str(PROFILE.parent / "delta_asda.eds")
    for dotted, value in changes.items():
        node = data
        *parts, last = dotted.split(".")
        for p in parts:
            node = node[p]
        if value is None:
            del node[last]
        else:
            node[last] = value
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("changes, key, text", [
    ({"position.counts_per_rev": 0}, "position.counts_per_rev", "positive"),
    ({"mode_of_operation": 8}, "mode_of_operation", "10 (cyclic synchronous torque) or 4"),
    ({"pdo.tpdo.entries": ["statusword", "speed"]}, "pdo.tpdo.entries", "object names"),
    ({"pdo.rpdo.entries": ["controlword"]}, "pdo", "target_torque"),
    ({"pdo.tpdo.number": 3}, "pdo.tpdo.number", "no object 0x1802"),
    ({"pdo.tpdo.transmission_type": 255}, "pdo.tpdo.transmission_type", "synchronous"),
    ({"heartbeat.drive_consumer_ms": 30}, "heartbeat", "2 × master_producer_ms"),
    ({"torque.rated_nm": None}, "torque.rated_nm", "missing key"),
    ({"startup_sdo": [{"index": 0x6041, "value": 1}]}, "startup_sdo[0]", "read-only"),
    ({"startup_sdo": [{"index": 0x2300, "value": 1}]}, "startup_sdo[0]", "not in the EDS"),
    ({"eds": "missing.eds"}, "eds", "not found"),
    ({"colour": "red"}, "colour", "unknown key"),
])
def test_bad_profile_names_file_key_and_expectation(tmp_path, changes, key, text):
    path = _write_profile(tmp_path, **changes)
    with pytest.raises(ConfigError) as err:
        load_profile(path)
    assert err.value.key == key
    assert text in str(err.value)
    assert str(path) in str(err.value)


def test_profile_object_not_mappable_in_eds(tmp_path):
    head, tail = (PROFILE.parent / "delta_asda.eds").read_text().split("[6077]")
    eds = head + "[6077]" + tail.replace("PDOMapping=1", "PDOMapping=0", 1)
    (tmp_path / "x.eds").write_text(eds)
    path = _write_profile(tmp_path, eds=str(tmp_path / "x.eds"))
    with pytest.raises(ConfigError, match="not PDO-mappable"):
        load_profile(path)


# --- bus config ------------------------------------------------------------------------
def test_bus_override_keeps_the_bitrate_and_same_interface_settings():
    config = {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000, "receive_own_messages": False}
    assert override_bus(config, "socketcan:can1") == {**config, "channel": "can1"}
    assert override_bus(config, "pcan:PCAN_USBBUS1") == {"interface": "pcan", "channel": "PCAN_USBBUS1",
                                                         "bitrate": 1_000_000}
    assert override_bus("not a mapping", "virtual:x") == {"interface": "virtual", "channel": "x"}


def test_bus_override_strings():
    assert parse_bus_override("socketcan:can0") == {"interface": "socketcan", "channel": "can0"}
    assert parse_bus_override("remote:ws://127.0.0.1:54701/") == {"interface": "remote",
                                                                  "channel": "ws://127.0.0.1:54701/"}
    assert parse_bus_override("kvaser:0") == {"interface": "kvaser", "channel": 0}
    assert parse_bus_override("pcan:PCAN_USBBUS1") == {"interface": "pcan", "channel": "PCAN_USBBUS1"}
    for bad in ("can0", "socketcan:", ":can0", "frob:can0"):
        with pytest.raises(ConfigError) as err:
            parse_bus_override(bad)
        assert "--bus" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("config, key, text", [
    ({"interface": "socketcn", "channel": "can0"}, "bus.interface", "expected one of"),
    ({"channel": "can0"}, "bus.interface", "missing key"),
    ({"interface": "virtual"}, "bus.channel", "missing key"),
    ({"interface": "virtual", "channel": [1]}, "bus.channel", "a string or an integer"),
    ({"interface": "virtual", "channel": "x", "bitrate": "1M"}, "bus.bitrate", "integer bit rate"),
    ({"interface": "virtual", "channel": "x", "bitrate": 2_000_000}, "bus.bitrate", "5000..1000000"),
    ({"interface": "virtual", "channel": "x", "bitrat": 1_000_000}, "bus.bitrat", "did you mean 'bitrate'"),
    ("socketcan", "bus", "expected a mapping"),
])
def test_bad_bus_config_is_one_clear_error(config, key, text):
    with pytest.raises(ConfigError) as err:
        open_bus(config, "fivebar.yaml", "bus")
    assert err.value.key == key and text in str(err.value)
    assert str(err.value).startswith("fivebar.yaml: ")


def test_bus_config_passes_any_python_can_keyword():
    kwargs = check_bus_config({"interface": "virtual", "channel": "kw", "bitrate": 1_000_000,
                               "receive_own_messages": True, "rx_queue_size": 100})
    bus = open_bus(kwargs)
    try:
        assert bus.receive_own_messages is True
    finally:
        bus.shutdown()


def test_bus_that_cannot_open_names_interface_and_channel():
    with pytest.raises(FieldbusError) as err:
        open_bus({"interface": "remote", "channel": "ws://127.0.0.1:9/"})
    assert "interface='remote'" in str(err.value) and "ws://127.0.0.1:9/" in str(err.value)


# --- bus budget -------------------------------------------------------------------------
def test_frame_bits_by_the_formula():
    assert frame_bits(0) == (47, 55)
    assert frame_bits(4) == (79, 95)
    assert frame_bits(8) == (111, 135)
    assert frame_bits(8, extended=True) == (131, 131 + (54 + 64 - 1) // 4)


def test_cycle_budget_reproduces_design_figures(profile):
    b = cycle_budget(4, 8, axes=2, bitrate=1_000_000, rate_hz=1000)
    assert b.frames == 5
    assert (b.bits_nominal, b.bits_worst) == (427, 515)
    assert b.time_nominal_us == pytest.approx(427) and b.time_worst_us == pytest.approx(515)
    assert b.load_nominal == pytest.approx(0.427) and b.load_worst == pytest.approx(0.515)
    p = profile_budget(profile)
    assert (p.bits_nominal, p.bits_worst) == (427, 515)
    # heartbeats: master + 2 drives every 20 ms, 55 bits each = 8250 bit/s
    assert p.heartbeat_bits_per_s[0] == pytest.approx(3 * 50 * 55)
    assert p.load_nominal == pytest.approx(0.427 + 0.00825)


def test_budget_command_prints_the_figures():
    out = subprocess.run([sys.executable, "-m", "fivebar_rt.fieldbus.budget"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert "427 µs nominal, 515 µs worst case" in out
    assert "bus load: 43.5 % nominal, 52.5 % worst case" in out


# --- random YAML at the profile loader and the bus check: only ConfigError comes out ------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**40, 2**40), st.floats(allow_nan=True),
                     st.text(max_size=12), st.lists(st.integers(-5, 5), max_size=3))
_values = st.recursive(_scalars, lambda inner: st.dictionaries(st.text(max_size=8), inner, max_size=3), max_leaves=6)
_KEYS = ["name", "eds", "mode_of_operation", "mode_timeout_s", "position.counts_per_rev", "velocity.units_per_rpm",
         "torque.rated_nm", "torque.max_nm", "torque.units_per_rated", "torque.check_rated_torque",
         "pdo.rpdo.number", "pdo.rpdo.entries", "pdo.tpdo.transmission_type", "pdo.tpdo.entries",
         "pdo.disable_unused", "heartbeat.drive_producer_ms", "heartbeat.master_consumer_ms", "startup_sdo",
         "pdo", "heartbeat", "torque", "extra"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(changes=st.dictionaries(st.sampled_from(_KEYS), _values, min_size=1, max_size=3))
def test_random_profile_yaml_gives_a_profile_or_one_config_error(tmp_path, changes):
    data = yaml.safe_load(PROFILE.read_text())
    data["eds"] = str(PROFILE.parent / "delta_asda.eds")
    for dotted, value in changes.items():
        node = data
        *parts, last = dotted.split(".")
        for p in parts:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[last] = value
    path = tmp_path / "random.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        p = load_profile(path)
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    else:
        assert p.tpdo_layout.size <= 8 and p.max_torque_units > 0


@settings(max_examples=200, deadline=None)
@given(config=st.dictionaries(st.sampled_from(["interface", "channel", "bitrate", "bitrat", "fd", "app_name", "x"]),
                              _scalars, max_size=4))
def test_random_bus_config_gives_kwargs_or_one_config_error(config):
    try:
        kwargs = check_bus_config(config, "f.yaml", "bus")
    except ConfigError as exc:
        assert str(exc).startswith("f.yaml: bus") and "\n" not in str(exc)
    else:
        assert kwargs["interface"] in config.values() and "channel" in kwargs
