"""Scenarios: a path, a start condition, a control period, a plant.

Named scenarios compose from config/scenarios/paper.yaml:
fig{4,5,6}-{circle,line,lemniscate}[-2x][-dt2|-dt5][-mismatch][-payload]; the other files
of config/scenarios/ are scenarios by their own name (`excite`, for identification).
A scenario can also be a YAML file holding one `ScenarioConfig` mapping, or a case of the extended
matrix in its text form (`path=circle,dt=7ms,speed=2.3,...`: fivebar_rt/extended.py), whose start
follows paper.yaml's figures and whose duration and margin are paper.yaml's.
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Any

from .config import CONFIG_DIR, ConfigError, Range, checked, from_mapping, load_yaml
from .extended import Case, case_name, is_case, parse_case
from .sim.plant import PlantConfig
from .trajectory import PathConfig

PAPER_FILE = CONFIG_DIR / "scenarios" / "paper.yaml"
OPTIONAL_ORDER = (("2x",), ("dt2", "dt5"), ("mismatch",), ("payload",))


@dataclass(frozen=True, kw_only=True)
class StartConfig:
    offset_m: tuple[float, float] = (0.0, 0.0)   # robot start = path start + offset
    at_rest: bool = True                          # False: start with the path's velocity


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    name: str
    description: str = ""
    path: PathConfig
    start: StartConfig = StartConfig()
    # the simulation holds every cycle in memory: (duration_s / dt_s) rows, 6 M at most
    dt_s: float = checked(0.001, Range(1e-4, 0.01, "s"), "a control period")
    duration_s: float = checked(4.0, Range(0.0, 600.0, "s", low_open=True), "a positive duration")
    singularity_margin: float = checked(0.3, Range(0.0, 1.0, "|sin|", low_open=True), "a positive margin")
    plant: PlantConfig = PlantConfig()


@dataclass(frozen=True, kw_only=True)
class _Figure:
    description: str
    offset: bool
    at_rest: bool
    ramp_s: float


@dataclass(frozen=True, kw_only=True)
class _Modifier:
    speed: float | None = None
    dt_s: float | None = None
    plant: dict[str, float] | None = None


@dataclass(frozen=True, kw_only=True)
class _Matrix:
    duration_s: float
    singularity_margin: float
    paths: dict[str, dict[str, Any]]
    offsets_m: dict[str, tuple[float, float]]
    figures: dict[str, _Figure]
    modifiers: dict[str, _Modifier]


def _matrix(path=PAPER_FILE) -> _Matrix:
    return from_mapping(_Matrix, load_yaml(path), path)


def scenario_names(path=PAPER_FILE) -> list[str]:
    m = _matrix(path)
    names = []
    for figure, kind in itertools.product(m.figures, m.paths):
        for choice in itertools.product(*[(None, *group) for group in OPTIONAL_ORDER]):
            names.append("-".join([figure, kind, *[c for c in choice if c]]))
    return names


def named_scenario(name: str, path=PAPER_FILE) -> ScenarioConfig:
    m = _matrix(path)
    parts = name.split("-")
    if len(parts) < 2 or parts[0] not in m.figures or parts[1] not in m.paths:
        raise ConfigError("--scenario", "", f"unknown scenario {name!r} (expected fig4|fig5|fig6-circle|line|lemniscate"
                          "[-2x][-dt2|-dt5][-mismatch][-payload], or a YAML file; see `fivebar-rt simulate --list`)")
    figure, kind, rest = m.figures[parts[0]], parts[1], parts[2:]
    position = 0
    for token in rest:  # modifiers must come in the documented order, each at most once
        while position < len(OPTIONAL_ORDER) and token not in OPTIONAL_ORDER[position]:
            position += 1
        if position == len(OPTIONAL_ORDER):
            raise ConfigError("--scenario", "", f"in {name!r}: modifier {token!r} unknown or out of order "
                              "(order: -2x, -dt2|-dt5, -mismatch, -payload)")
        position += 1
    path_data = dict(m.paths[kind], ramp_s=figure.ramp_s)
    dt, plant = 0.001, {}
    for token in rest:
        mod = m.modifiers[token]
        if mod.speed is not None:
            path_data["speed"] = mod.speed
        if mod.dt_s is not None:
            dt = mod.dt_s
        plant.update(mod.plant or {})
    source = f"{path} (scenario {name})"
    return ScenarioConfig(
        name=name,
        description=figure.description,
        path=from_mapping(PathConfig, path_data, source, f"paths.{kind}"),
        start=StartConfig(offset_m=m.offsets_m[kind] if figure.offset else (0.0, 0.0), at_rest=figure.at_rest),
        dt_s=dt,
        duration_s=m.duration_s,
        singularity_margin=m.singularity_margin,
        plant=from_mapping(PlantConfig, plant, source, "modifiers.plant"),
    )


def case_scenario(case: Case, path=PAPER_FILE) -> ScenarioConfig:
    """The scenario of one extended-matrix case, named by its canonical text."""
    m = _matrix(path)
    figure, name = m.figures[case.start], case_name(case)
    source = f"{path} (case {name})"
    return ScenarioConfig(
        name=name,
        description=figure.description,
        path=from_mapping(PathConfig, dict(case.path_data(), ramp_s=figure.ramp_s), source, "path"),
        start=StartConfig(offset_m=case.offset_m(), at_rest=figure.at_rest),
        dt_s=case.dt_ms * 1e-3,
        duration_s=m.duration_s,
        singularity_margin=m.singularity_margin,
        plant=from_mapping(PlantConfig, case.plant_data(), source, "plant"),
    )


def shipped_scenarios() -> list[str]:
    """Scenarios shipped as their own file in config/scenarios/ (`excite`), besides paper.yaml's matrix."""
    return sorted(p.stem for p in PAPER_FILE.parent.glob("*.yaml") if p != PAPER_FILE)


def load_scenario(name_or_file: str) -> ScenarioConfig:
    """A named scenario, a YAML file (anything ending in .yaml/.yml or containing a '/'), or an extended case."""
    if is_case(name_or_file):
        return case_scenario(parse_case(name_or_file, "--scenario"))
    if name_or_file.endswith((".yaml", ".yml")) or "/" in name_or_file:
        return from_mapping(ScenarioConfig, load_yaml(name_or_file), name_or_file)
    if name_or_file in shipped_scenarios():
        path = PAPER_FILE.parent / f"{name_or_file}.yaml"
        return from_mapping(ScenarioConfig, load_yaml(path), path)
    return named_scenario(name_or_file)


def with_changes(scenario: ScenarioConfig, **changes) -> ScenarioConfig:
    return dataclasses.replace(scenario, **changes)
