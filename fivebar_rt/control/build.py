"""Controller configuration (config/controllers.yaml) and construction by name."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ..config import ConfigError, from_mapping, load_yaml, parse_value
from ..model import FiveBar
from .ctc import ComputedTorque, CTCGains
from .estimator import EstimatorConfig
from .smc import FSMCGains, FuzzySlidingMode, SlidingMode, SMCGains

ControllerName = Literal["ctc", "smc", "fsmc"]
CONTROLLER_NAMES = ("ctc", "smc", "fsmc")


@dataclass(frozen=True, kw_only=True)
class ControllersConfig:
    default: ControllerName = "fsmc"
    estimator: EstimatorConfig
    ctc: CTCGains
    smc: SMCGains
    fsmc: FSMCGains


def load_controllers(path: str | Path) -> ControllersConfig:
    return from_mapping(ControllersConfig, load_yaml(path), path)


def inert_options(config: ControllersConfig) -> list[str]:
    """One line per option switched on that does nothing with the rest of its law's gains (SlidingGains.inert)."""
    return [line for name in ("smc", "fsmc") for line in getattr(config, name).inert(name)]


def parse_override(text: str, forms: str = "KEY=VALUE or NAME.KEY=VALUE, e.g. --set k_nm=3 or --set smc.k_nm=3"
                   ) -> tuple[str | None, str, str]:
    """`--set [NAME.]KEY=VALUE` -> (NAME or None, KEY, VALUE); NAME must be a controller as spelt in
    config/controllers.yaml (lower case). Anything else is one ConfigError naming the argument."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key or not value:
        raise ConfigError(f"--set {text!r}", "", f"expected {forms}")
    target, dot, rest = key.partition(".")
    if not dot:
        return None, key, value
    if target not in CONTROLLER_NAMES:
        raise ConfigError(f"--set {text!r}", "", f"{target!r} is not a controller ({', '.join(CONTROLLER_NAMES)})")
    if not rest:
        raise ConfigError(f"--set {text!r}", "", f"expected {forms}")
    return target, rest, value


def with_overrides(config: ControllersConfig, name: str, overrides: dict[str, str], source="--set"):
    """A copy with `key=value` overrides of one controller's gains (replay what-ifs)."""
    import dataclasses
    # as the YAML has them (lists, not tuples), so from_mapping checks the section as it would the file
    section = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(getattr(config, name)).items()}
    for key, text in overrides.items():
        if key not in section:
            raise ConfigError(source, f"{name}.{key}", f"unknown gain (expected one of: {', '.join(section)})")
        section[key] = parse_value(text, source, f"{name}.{key}")
    gains = from_mapping(type(getattr(config, name)), section, source, name)
    return dataclasses.replace(config, **{name: gains})


def build_controller(name: str, robot: FiveBar, config: ControllersConfig, dt: float, fuzzy=None):
    """The named law; `fuzzy` (a FuzzySystem) replaces the paper's for FSMC."""
    if name == "ctc":
        return ComputedTorque(robot, config.ctc, dt)
    if name == "smc":
        return SlidingMode(robot, config.smc, dt)
    if name == "fsmc":
        return FuzzySlidingMode(robot, config.fsmc, dt, fuzzy=fuzzy)
    raise ConfigError("--controller", "", f"unknown controller {name!r} (expected one of: {', '.join(CONTROLLER_NAMES)})")
