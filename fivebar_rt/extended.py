"""The extended scenario matrix: the ranges a case may take, its text form, and a deterministic sample.

A case is one point of these ranges (`Case`'s fields, each checked like a config key):

    path        circle | line | lemniscate | rectangle (a `polyline` of 4 corners, blended)
    x, y        the path's centre (mm), size: its half-extent (mm) — circle radius, line half-length,
                lemniscate and rectangle half-width; aspect: height / width (lemniscate, rectangle)
    angle       circle: where it starts; line: its direction; rectangle: its rotation (°)
    corner      rectangle: the corner blend, from each corner (mm); turn: ccw | cw
    start       fig4 (on the path at path speed) | fig5 | fig6 (13 cm off, at rest: paper.yaml's figures),
                dir: the direction of the 13 cm offset from the path's start (°)
    dt          the control period (ms); speed: × the path's rate at speed 1
    payload     kg at the end-effector the controllers do not know; mass, inertia: the plant's scale
                factors; coulomb (N·m), viscous (N·m·s/rad): the plant's friction at each motor

Its text form is `key=value` pairs joined by commas, units optional ("dt=7ms,speed=2.3,payload=1.7kg");
the canonical name (`case_name`) writes every key off its default, so names are stable and readable.
Keys a path kind or a start does not use must stay at their default (one name per case).

`sample(n, seed)` is a Latin hypercube over those ranges: every range cut into n strata and each stratum
drawn once (numpy's seeded generator), rounded to a readable grid. Which of the sample the motors can
carry, and the start directions the workspace allows, is `fivebar_rt.matrix`'s (it has the dynamics).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from .config import ConfigError, Invalid, Range, checked, from_mapping, parse_value, short

PathName = Literal["circle", "line", "lemniscate", "rectangle"]
StartName = Literal["fig4", "fig5", "fig6"]
OFFSET_M = 0.13                     # the paper's 13 cm start
PERIOD_S = {"circle": 2.0, "line": 2.0, "lemniscate": 3.0, "rectangle": 3.0}   # one lap at speed 1 (paper.yaml's)

@dataclass(frozen=True, kw_only=True)
class Case:
    path: PathName = "circle"
    x_mm: float = checked(155.0, Range(100.0, 210.0, "mm"), "a path centre x")
    y_mm: float = checked(365.0, Range(330.0, 400.0, "mm"), "a path centre y")
    size_mm: float = checked(50.0, Range(20.0, 70.0, "mm"), "a half-extent")
    aspect: float = checked(1.0, Range(0.5, 1.5), "a height/width ratio")
    angle_deg: float = checked(0.0, Range(0.0, 360.0, "°"), "an angle")
    corner_mm: float = checked(10.0, Range(5.0, 30.0, "mm"), "a corner blend")
    turn: Literal["ccw", "cw"] = "ccw"
    start: StartName = "fig4"
    dir_deg: float = checked(0.0, Range(0.0, 360.0, "°"), "a direction")
    dt_ms: float = checked(1.0, Range(1.0, 10.0, "ms"), "a control period")
    speed: float = checked(1.0, Range(1.0, 3.0, "×"), "a speed factor")
    payload_kg: float = checked(0.0, Range(0.0, 2.0, "kg"), "a payload")
    mass: float = checked(1.0, Range(0.8, 1.4, "×"), "a mass scale")
    inertia: float = checked(1.0, Range(0.8, 1.4, "×"), "an inertia scale")
    coulomb_nm: float = checked(0.0, Range(0.0, 0.15, "N·m"), "a Coulomb friction")
    viscous_nms: float = checked(0.0, Range(0.0, 0.02, "N·m·s/rad"), "a viscous friction")

    def __post_init__(self):
        for name in unused_fields(self.path, self.start):
            if getattr(self, name) != _DEFAULTS[name]:
                raise Invalid(name, f"not used by path={self.path}, start={self.start}: leave it out")
        if self.path == "rectangle" and self.corner_mm > min(self.size_mm, self.aspect * self.size_mm):
            raise Invalid("corner_mm", f"expected at most half the shorter side "
                                       f"({min(self.size_mm, self.aspect * self.size_mm):g} mm), got {self.corner_mm:g}")

    def path_data(self) -> dict:
        """The path as a `PathConfig` mapping (speed and ramp are the scenario's)."""
        c, s = (self.x_mm * 1e-3, self.y_mm * 1e-3), self.size_mm * 1e-3
        a = math.radians(self.angle_deg)
        data: dict = {"kind": self.path, "period_s": PERIOD_S[self.path], "speed": self.speed}
        if self.path == "circle":
            data.update(center_m=list(c), radius_m=s, start_angle_deg=self.angle_deg)
        elif self.path == "line":
            data.update(start_m=[c[0] - s * math.cos(a), c[1] - s * math.sin(a)],
                        end_m=[c[0] + s * math.cos(a), c[1] + s * math.sin(a)])
        elif self.path == "lemniscate":
            data.update(center_m=list(c), half_width_m=s, half_height_m=self.aspect * s)
        else:
            h = self.aspect * s
            corners = [(-s, -h), (s, -h), (s, h), (-s, h)]
            if self.turn == "cw":
                corners.reverse()
            data.update(kind="polyline", corner_blend_m=self.corner_mm * 1e-3,
                        waypoints_m=[[c[0] + u * math.cos(a) - v * math.sin(a), c[1] + u * math.sin(a) + v * math.cos(a)]
                                     for u, v in corners])
        return data

    def plant_data(self) -> dict:
        """The plant's departures from the model, as a `PlantConfig` mapping."""
        return {"mass_scale": self.mass, "inertia_scale": self.inertia, "payload_kg": self.payload_kg,
                "coulomb_nm": self.coulomb_nm, "viscous_nms": self.viscous_nms}

    def offset_m(self) -> tuple[float, float]:
        if self.start == "fig4":
            return 0.0, 0.0
        d = math.radians(self.dir_deg)
        return OFFSET_M * math.cos(d), OFFSET_M * math.sin(d)


def unused_fields(path: str, start: str) -> tuple[str, ...]:
    """The fields a case of this path kind and start does not read."""
    unused = {"circle": ("aspect", "corner_mm", "turn"), "line": ("aspect", "corner_mm", "turn"),
              "lemniscate": ("angle_deg", "corner_mm", "turn")}.get(path, ())
    return unused + ("dir_deg",) if start == "fig4" else unused


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Case)}
# text key -> (field, unit suffixes accepted after the number); the first suffix is the canonical one
KEYS = {"path": ("path", ()), "x": ("x_mm", ("mm",)), "y": ("y_mm", ("mm",)), "size": ("size_mm", ("mm",)),
        "aspect": ("aspect", ()), "angle": ("angle_deg", ("deg", "°")), "corner": ("corner_mm", ("mm",)),
        "turn": ("turn", ()), "start": ("start", ()), "dir": ("dir_deg", ("deg", "°")), "dt": ("dt_ms", ("ms",)),
        "speed": ("speed", ("x", "×")), "payload": ("payload_kg", ("kg",)), "mass": ("mass", ("x", "×")),
        "inertia": ("inertia", ("x", "×")), "coulomb": ("coulomb_nm", ("Nm", "N·m")),
        "viscous": ("viscous_nms", ("Nms", "N·m·s"))}
_FIELD_KEY = {field: key for key, (field, _) in KEYS.items()}


def is_case(text: str) -> bool:
    """Whether a scenario argument is a case of this matrix (a scenario name never holds '=')."""
    return "=" in text and not text.endswith((".yaml", ".yml"))


def parse_case(text: str, source: str = "--case") -> Case:
    """A case from its text form; anything outside the ranges is one ConfigError naming the key."""
    data: dict = {}
    typed: dict[str, str] = {}   # field -> the key it was given as
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        key, sep, value = (s.strip() for s in part.partition("="))
        if not sep or key not in KEYS and key not in _FIELD_KEY:
            raise ConfigError(source, key or part, f"expected key=value with a key among {', '.join(KEYS)}")
        field, units = KEYS[key] if key in KEYS else (key, KEYS[_FIELD_KEY[key]][1])
        for unit in units:
            if value.endswith(unit) and value[:-len(unit)].strip():
                value = value[:-len(unit)].strip()
                break
        if field in data:
            raise ConfigError(source, key, "given twice")
        if not value:
            raise ConfigError(source, key, "expected a value after '='")
        data[field] = parse_value(value, source, key) if field not in ("path", "turn", "start") else value
        typed[field] = key
    # a key the path does not read is refused even at its default value: it was written for a reason
    path, start = data.get("path", _DEFAULTS["path"]), data.get("start", _DEFAULTS["start"])
    for field in unused_fields(path, start) if isinstance(path, str) and isinstance(start, str) else ():
        if field in data:
            raise ConfigError(source, typed[field], f"not used by path={path}, start={start}: leave it out")
    try:
        return case_from_mapping(data, source)
    except ConfigError as exc:   # named as typed (`dt`), not by the field it sets (`dt_ms`)
        raise ConfigError(source, typed.get(exc.key, exc.key), exc.expected) from None


def case_from_mapping(data, source: str) -> Case:
    """A case from a YAML mapping of `Case`'s field names (a case file's entries)."""
    return from_mapping(Case, data, source)


def case_name(case: Case) -> str:
    """The canonical text form: path first, then every key off its default, in `KEYS`' order."""
    parts = [f"path={case.path}"]
    for key, (field, units) in KEYS.items():
        value = getattr(case, field)
        if field == "path" or value == _DEFAULTS[field]:
            continue
        parts.append(f"{key}={value:g}{units[0] if units else ''}" if isinstance(value, float) else f"{key}={value}")
    return ",".join(parts)


def load_cases(path) -> list[Case]:
    """A YAML file of cases: a list whose entries are case texts or mappings of `Case`'s fields."""
    from .config import load_yaml
    data = load_yaml(path)
    if not isinstance(data, list) or not data:
        raise ConfigError(str(path), "(top level)", f"expected a non-empty list of cases, got {short(data)}")
    return [parse_case(entry, f"{path}[{i}]") if isinstance(entry, str) else case_from_mapping(entry, f"{path}[{i}]")
            for i, entry in enumerate(data)]


# The sample's grid: (field, step) for the continuous ranges, rounded so the names stay short.
_GRID = (("x_mm", 1.0), ("y_mm", 1.0), ("size_mm", 1.0), ("aspect", 0.05), ("angle_deg", 15.0), ("corner_mm", 1.0),
         ("dir_deg", 15.0), ("dt_ms", 1.0), ("speed", 0.1), ("payload_kg", 0.1), ("mass", 0.05), ("inertia", 0.05),
         ("coulomb_nm", 0.01), ("viscous_nms", 0.002))
CHOICES = (("path", ("circle", "line", "lemniscate", "rectangle")), ("turn", ("ccw", "cw")),
            ("start", ("fig4", "fig5", "fig6")))


def sample(n: int, seed: int) -> list[Case]:
    """n cases of a Latin hypercube over the ranges (deterministic for a seed); keys a case does not use
    are left at their default."""
    import numpy as np
    rng = np.random.default_rng(seed)
    dims = [name for name, _ in CHOICES] + [name for name, _ in _GRID]
    strata = {name: (rng.permutation(n) + rng.random(n)) / n for name in dims}
    ranges = {f.name: f.metadata["check"][0] for f in dataclasses.fields(Case) if "check" in f.metadata}
    cases = []
    for i in range(n):
        values: dict = {name: options[int(strata[name][i] * len(options))] for name, options in CHOICES}
        for name, step in _GRID:
            r = ranges[name]
            value = round((r.low + strata[name][i] * (r.high - r.low)) / step) * step
            values[name] = float(min(max(round(value, 6), r.low), r.high))
        if values["angle_deg"] == 360.0:
            values["angle_deg"] = 0.0
        if values["dir_deg"] == 360.0:
            values["dir_deg"] = 0.0
        values["corner_mm"] = min(values["corner_mm"], values["size_mm"], float(math.floor(values["aspect"] * values["size_mm"])))
        cases.append(_applicable(values))
    return cases


def _applicable(values: dict) -> Case:
    """The case of these values with the keys its path kind and start do not use at their defaults."""
    path, start = values["path"], values["start"]
    keep = dict(values)
    if path != "rectangle":
        keep.update(corner_mm=_DEFAULTS["corner_mm"], turn=_DEFAULTS["turn"])
    if path in ("circle", "line"):
        keep["aspect"] = _DEFAULTS["aspect"]
    if path == "lemniscate":
        keep["angle_deg"] = _DEFAULTS["angle_deg"]
    if start == "fig4":
        keep["dir_deg"] = _DEFAULTS["dir_deg"]
    return Case(**keep)


def with_values(case: Case, **changes) -> Case:
    return dataclasses.replace(case, **changes)
