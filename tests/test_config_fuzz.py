"""Random YAML at the config loaders: nothing but the documented ConfigError comes out."""
import copy

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fivebar_rt.config import CONFIG_DIR, ConfigError, from_mapping, load_yaml
from fivebar_rt.control.build import ControllersConfig
from fivebar_rt.control.fuzzy import FuzzySystem
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.model import RobotConfig
from fivebar_rt.scenario import ScenarioConfig

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                      max_leaves=12)

SHIPPED = {
    RobotConfig: load_yaml(CONFIG_DIR / "robot.yaml"),
    ControllersConfig: load_yaml(CONFIG_DIR / "controllers.yaml"),
    ScenarioConfig: {"name": "x", "path": {"kind": "circle"}},
}


def _paths(data, prefix=()):
    """Every key path of a nested mapping."""
    if isinstance(data, dict):
        for key, value in data.items():
            yield prefix + (key,)
            yield from _paths(value, prefix + (key,))


def _mutate(data, path, value):
    out = copy.deepcopy(data)
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


def _load(cls, data):
    try:
        from_mapping(cls, data, "fuzz.yaml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.yaml")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(list(SHIPPED)), st.data(), values)
def test_one_value_replaced_by_anything(cls, data, value):
    shipped = SHIPPED[cls]
    path = data.draw(st.sampled_from(list(_paths(shipped))))
    _load(cls, _mutate(shipped, path, value))


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(list(SHIPPED)), values)
def test_whole_document_replaced_by_anything(cls, value):
    _load(cls, value)


@settings(max_examples=60, deadline=None)
@given(values)
def test_fuzzy_system_from_anything(value):
    try:
        FuzzySystem.from_mapping(value, "fuzz.yaml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.yaml")


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data(), values)
def test_daemon_config_with_one_value_replaced(tmp_path_factory, data, value):
    shipped = yaml.safe_load((CONFIG_DIR / "fivebar.yaml").read_text())
    shipped = {k: v for k, v in shipped.items()}
    for key in ("robot", "controllers", "fuzzy"):
        shipped[key] = str(CONFIG_DIR / shipped[key])
    shipped["drive_profile"] = str((CONFIG_DIR / shipped["drive_profile"]).resolve())
    path = data.draw(st.sampled_from(list(_paths(shipped))))
    target = tmp_path_factory.mktemp("cfg") / "fivebar.yaml"
    target.write_text(yaml.safe_dump(_mutate(shipped, path, value)))
    try:
        load_daemon_config(target)
    except ConfigError as exc:
        # A value in the daemon file is blamed on the daemon file, even when it names another file
        # (Hypothesis found `robot: '0'` reported as ".../0: cannot read file"); one bounded line.
        assert str(exc).startswith(f"{target}: "), str(exc)
        assert "\n" not in str(exc) and len(str(exc)) < 700


def test_a_referenced_file_that_cannot_be_read_names_the_referencing_file_and_key(tmp_path):
    """What Hypothesis found on main: `robot: '0'` gave ".../config/0: cannot read file"."""
    import pytest
    for key, name in (("robot", "0"), ("controllers", "robt.yaml"), ("fuzzy", "."), ("drive_profile", "nope.yaml")):
        data = yaml.safe_load((CONFIG_DIR / "fivebar.yaml").read_text())
        for ref in ("robot", "controllers", "fuzzy"):
            data[ref] = str(CONFIG_DIR / data[ref])
        data["drive_profile"] = str((CONFIG_DIR / data["drive_profile"]).resolve())
        data[key] = name
        target = tmp_path / f"{key}.yaml"
        target.write_text(yaml.safe_dump(data))
        with pytest.raises(ConfigError) as err:
            load_daemon_config(target)
        assert str(err.value).startswith(f"{target}: {key}: {name!r}: cannot read file ("), str(err.value)


def test_garbage_bytes_are_a_config_error(tmp_path):
    import pytest
    f = tmp_path / "bad.yaml"
    for content, expected in ((b"\xff\xfe\x00garbage", "expected UTF-8 text"),
                              (b"robot: [1, 2", "invalid YAML at line 1")):
        f.write_bytes(content)
        with pytest.raises(ConfigError) as err:
            load_yaml(f)
        assert str(err.value).startswith(f"{f}: {expected}")


def test_an_empty_file_reference_names_the_key_not_the_directory(tmp_path):
    """What Hypothesis found: `robot: ''` used to fail on reading the config's directory."""
    import pytest
    for key in ("robot", "controllers", "fuzzy", "drive_profile"):
        data = yaml.safe_load((CONFIG_DIR / "fivebar.yaml").read_text())
        data[key] = "  "
        target = tmp_path / f"{key}.yaml"
        target.write_text(yaml.safe_dump(data))
        with pytest.raises(ConfigError) as err:
            load_daemon_config(target)
        assert str(err.value) == f"{target}: {key}: expected a file name (relative to this config, or absolute), got '  '"
