"""The fuzzy inference of the paper's fuzzy sliding-mode controller (docs/fuzzy.md).

`FuzzySystem` is the frozen description read from `config/fuzzy.yaml`: named
triangular sets that partition [-1, 1] (each set falls to zero at its
neighbours' peaks), shared by s, ṡ and T_f, and a complete rule table.
`infer` is exact Mamdani inference (AND = min, implication = min, aggregation
= max, centroid): the aggregate output membership is piecewise linear, and its
area and moment over each interval between peaks have closed forms, so nothing
is sampled.

`surface()` is the control loop's fast path: a precomputed table interpolated
in pure-Python floats, with its measured error against `infer` stored on it.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fivebar_rt.config import CONFIG_DIR, ConfigError, load_yaml
from fivebar_rt.config import from_mapping as config_from_mapping

PAPER_CONFIG = CONFIG_DIR / "fuzzy.yaml"
# Measured for the paper's sets: max_error 4.9e-4, half the loop's 1e-3 budget (docs/fuzzy.md).
DEFAULT_STEPS_BETWEEN_PEAKS = 32
ERROR_CHECK_SUBDIVISIONS = 4  # the error is measured on every cell cut 4x4 (corners, edges, interior) ...
ERROR_REFINE_SUBDIVISIONS = 32  # ... then on the cells around the worst point cut 32x32


@functools.cache
def paper_fuzzy() -> FuzzySystem:
    """The paper's fuzzy system (Fig. 2, Table 2), read once from config/fuzzy.yaml."""
    return FuzzySystem.from_yaml(PAPER_CONFIG)


@dataclass(frozen=True)
class _FuzzyFile:
    """The YAML layout; `FuzzySystem.from_mapping` checks what types cannot."""

    sets: dict[str, float]
    rules: dict[str, tuple[str, ...]]
    conjunction: Literal["min"]
    implication: Literal["min"]
    aggregation: Literal["max"]
    defuzzification: Literal["centroid"]


@dataclass(frozen=True)
class FuzzySystem:
    """Sets and rules of a Mamdani system whose inputs and output live on [-1, 1].

    Set k is named labels[k] and peaks at peaks[k]; it rises from the previous
    peak and falls to zero at the next one (the first and last are the half
    triangles at the ends). rules[r][c] names the output set of the rule
    "ṡ is labels[r] and s is labels[c]". Build it with `from_yaml` or
    `from_mapping` to get config errors that name the file and key.
    """

    labels: tuple[str, ...]
    peaks: tuple[float, ...]
    rules: tuple[tuple[str, ...], ...]
    _outputs: tuple[tuple[int, ...], ...] = dataclasses.field(init=False, repr=False, compare=False)
    _widths: tuple[float, ...] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # Tuples throughout, so the system is hashable and surfaces can be cached per system.
        object.__setattr__(self, "labels", tuple(self.labels))
        object.__setattr__(self, "peaks", tuple(float(p) for p in self.peaks))
        object.__setattr__(self, "rules", tuple(tuple(row) for row in self.rules))
        problem = _sets_problem(self.labels, self.peaks) or _rules_problem(self.labels, self.rules)
        if problem:
            raise ValueError("{}: {}".format(*problem))
        index = {label: k for k, label in enumerate(self.labels)}
        object.__setattr__(self, "_outputs", tuple(tuple(index[out] for out in row) for row in self.rules))
        object.__setattr__(self, "_widths", tuple(b - a for a, b in zip(self.peaks, self.peaks[1:])))

    @classmethod
    def from_yaml(cls, path: str | Path) -> FuzzySystem:
        """Load a file shaped like config/fuzzy.yaml; mistakes are ConfigErrors naming it and the key."""
        return cls.from_mapping(load_yaml(path), path)

    @classmethod
    def from_mapping(cls, data: Any, source: str | Path) -> FuzzySystem:
        """Build from a YAML mapping; any mistake is a ConfigError naming `source` and the key."""
        source = str(source)
        raw = config_from_mapping(_FuzzyFile, data, source)
        labels, peaks = tuple(raw.sets), tuple(raw.sets.values())
        rules = tuple(raw.rules.get(label, ()) for label in labels)
        problem = (
            _sets_problem(labels, peaks) or _row_labels_problem(labels, raw.rules) or _rules_problem(labels, rules)
        )
        if problem:
            raise ConfigError(source, *problem)
        return cls(labels, peaks, rules)

    def infer(self, s: float, sdot: float) -> float:
        """T_f(s, ṡ) by exact Mamdani centroid; inputs are clipped to [-1, 1]."""
        if s != s or sdot != sdot:  # NaN fails every comparison below and would pass for a number
            return math.nan
        moment, area = self._moment_area(s, sdot)
        return moment / area

    def infer_array(self, s, sdot) -> np.ndarray:
        """`infer` over arrays (broadcast together): for batches such as replay and plots."""
        moment, area = self.moment_and_area_array(s, sdot)
        return moment / area

    def moment_and_area_array(self, s, sdot) -> tuple[np.ndarray, np.ndarray]:
        """The aggregate's moment ∫y·μ dy and area ∫μ dy over arrays; `infer` is their ratio.

        The same steps as the scalar `_moment_area`, each one numpy operation over all points.
        """
        peaks = np.asarray(self.peaks)
        n = len(peaks)
        s, sdot = np.broadcast_arrays(np.clip(np.asarray(s, float), -1, 1), np.clip(np.asarray(sdot, float), -1, 1))
        shape, s, sdot = s.shape, s.ravel(), sdot.ravel()
        col = np.minimum(np.searchsorted(peaks, s, side="right") - 1, n - 2)
        row = np.minimum(np.searchsorted(peaks, sdot, side="right") - 1, n - 2)
        u = (s - peaks[col]) / (peaks[col + 1] - peaks[col])
        v = (sdot - peaks[row]) / (peaks[row + 1] - peaks[row])
        outputs = np.asarray(self._outputs)
        strength = np.zeros((s.size, n))
        points = np.arange(s.size)
        for r, mu_sdot in ((row, 1.0 - v), (row + 1, v)):
            for c, mu_s in ((col, 1.0 - u), (col + 1, u)):
                out = outputs[r, c]
                strength[points, out] = np.maximum(strength[points, out], np.minimum(mu_sdot, mu_s))
        clip_left, clip_right = strength[:, :-1], strength[:, 1:]
        clip_both = np.minimum(np.minimum(clip_left, clip_right), 0.5)
        area_t, moment_t = _interval_integrals(clip_left, clip_right, clip_both)
        widths, lefts = np.diff(peaks), peaks[:-1]
        area = (widths * area_t).sum(axis=1)
        moment = (widths * (lefts * area_t + widths * moment_t)).sum(axis=1)
        return moment.reshape(shape), area.reshape(shape)

    def surface(self, steps_between_peaks: int = DEFAULT_STEPS_BETWEEN_PEAKS) -> FuzzySurface:
        """The loop's fast path (built once per system and step count; see `FuzzySurface`)."""
        return _cached_surface(self, steps_between_peaks)

    def _locate(self, x: float) -> tuple[int, float]:
        """Clip x to [-1, 1]; return the interval k between peaks k and k+1, and x's fraction of it.

        Sets k and k+1 are the only ones containing x: their memberships are 1 - fraction, fraction.
        """
        x = -1.0 if x < -1.0 else 1.0 if x > 1.0 else x
        k = min(bisect_right(self.peaks, x) - 1, len(self.peaks) - 2)
        return k, (x - self.peaks[k]) / self._widths[k]

    def _moment_area(self, s: float, sdot: float) -> tuple[float, float]:
        """The aggregate's moment and area. Each input lies in at most two sets, so at most
        four rules fire; each output set is clipped at its strength (implication = min)."""
        col, u = self._locate(s)
        row, v = self._locate(sdot)
        outputs = self._outputs
        strength = [0.0] * len(self.peaks)  # per output set: max over rules (aggregation = max)
        for r, mu_sdot in ((row, 1.0 - v), (row + 1, v)):
            for c, mu_s in ((col, 1.0 - u), (col + 1, u)):
                out = outputs[r][c]
                fired = mu_sdot if mu_sdot < mu_s else mu_s  # AND = min
                if fired > strength[out]:
                    strength[out] = fired
        moment = area = 0.0
        for k, width in enumerate(self._widths):
            clip_left, clip_right = strength[k], strength[k + 1]
            if clip_left or clip_right:
                clip_both = min(clip_left, clip_right, 0.5)
                area_t, moment_t = _interval_integrals(clip_left, clip_right, clip_both)
                area += width * area_t
                moment += width * (self.peaks[k] * area_t + width * moment_t)
        return moment, area


def _interval_integrals(clip_left, clip_right, clip_both):
    """∫μ dt and ∫t·μ dt over t in [0, 1], for floats or arrays alike.

    μ is the aggregate between two adjacent peaks, in the fraction t of that
    interval: max(f, g) with f = min(clip_left, 1 - t), the left set's falling
    edge clipped at its strength, and g = min(clip_right, t), the right set's
    rising edge. Exactly, max(f, g) = f + g - min(f, g), and min(f, g) =
    min(clip_both, t, 1 - t) with clip_both = min(clip_left, clip_right, 1/2).
    Each of the three is a clipped ramp or tent whose integrals are closed
    forms, so no breakpoint needs locating and nothing is sampled.
    """
    overlap = clip_both - clip_both * clip_both  # ∫ min(clip_both, t, 1 - t); its moment is half (symmetric)
    area = clip_left - 0.5 * clip_left * clip_left + clip_right - 0.5 * clip_right * clip_right - overlap
    rest = 1.0 - clip_left
    moment = (1.0 - rest * rest * rest) / 6.0 + 0.5 * clip_right - clip_right * clip_right * clip_right / 6.0
    return area, moment - 0.5 * overlap


MAX_SETS = 15   # the paper uses 7; a fuzzy controller rarely more than 11


def _sets_problem(labels: tuple[str, ...], peaks: tuple[float, ...]) -> tuple[str, str] | None:
    """(key, expectation) for the first thing wrong with the sets, or None."""
    if not 2 <= len(labels) <= MAX_SETS:   # the fast path's surface grows with the square of the count
        return "sets", f"expected 2..{MAX_SETS} sets, got {len(labels)}"
    if len(set(labels)) != len(labels) or len(peaks) != len(labels):
        return "sets", "expected one peak per distinct label"
    if peaks[0] != -1.0:
        return f"sets.{labels[0]}", f"expected the first peak at -1 (the universe is [-1, 1]), got {peaks[0]!r}"
    for k in range(1, len(peaks)):
        if peaks[k] <= peaks[k - 1]:
            return f"sets.{labels[k]}", f"expected a peak above {labels[k - 1]}'s {peaks[k - 1]!r}, got {peaks[k]!r}"
    if peaks[-1] != 1.0:
        return f"sets.{labels[-1]}", f"expected the last peak at 1 (the universe is [-1, 1]), got {peaks[-1]!r}"
    return None


def _row_labels_problem(labels: tuple[str, ...], rows) -> tuple[str, str] | None:
    """(key, expectation) if the rule table's rows are not exactly one per ṡ set, or None."""
    names = ", ".join(labels)
    for row_label in rows:
        if row_label not in labels:
            return f"rules.{row_label}", f"unknown ṡ set (expected one of: {names})"
    for label in labels:
        if label not in rows:
            return f"rules.{label}", f"missing row (one per ṡ set: {names})"
    return None


def _rules_problem(labels: tuple[str, ...], rules: tuple[tuple[str, ...], ...]) -> tuple[str, str] | None:
    """(key, expectation) for the first thing wrong with the rule table, or None."""
    names = ", ".join(labels)
    if len(rules) != len(labels):
        return "rules", f"expected {len(labels)} rows, one per ṡ set ({names}), got {len(rules)}"
    for row_label, row in zip(labels, rules):
        if len(row) != len(labels):
            return f"rules.{row_label}", f"expected {len(labels)} output sets, one per s set ({names}), got {len(row)}"
        for c, out in enumerate(row):
            if out not in labels:
                return f"rules.{row_label}[{c}]", f"expected one of: {names}, got {out!r}"
    return None


class FuzzySurface:
    """T_f for the control loop: `surface(s, sdot)` (or `.infer`), about 1 µs a call.

    Pure-Python floats in and out: numpy scalars as inputs make each call slower.

    Two things keep the table small for the 1e-3 budget (docs/fuzzy.md has the
    measurements):
    - It interpolates the aggregate's moment and area, then divides. T_f itself
      bends sharply where a rule starts to fire next to a large clipped set
      (e.g. near s = ±1/3, ṡ = ±5/6); the moment and area are piecewise
      polynomials, which linear interpolation follows far better.
    - The grid has `steps_between_peaks` equal steps between adjacent peaks, and
      each cell is split into two triangles along the diagonal parallel to the
      surface's creases. Those creases (where two memberships are equal, so a
      min or max switches) are the midlines and diagonals of each square
      between peaks; with them on triangle edges no interpolant crosses one,
      and the error falls with the square of the step. Bilinear cells would
      cut the diagonal creases and leave an error linear in the step.

    `max_error` is the largest |surface - infer| measured on every cell cut
    into ERROR_CHECK_SUBDIVISIONS steps per side, then on the 3x3 cells around
    the worst point cut into ERROR_REFINE_SUBDIVISIONS. It is measured when
    first read (≈ 1 s, 600k calls), not when the surface is built: every FSMC
    run, daemon start and benchmark worker builds one, and tests hold the bound.

    The cell holding an input is found without a search: a lookup table on a
    uniform grid at most half a cell wide gives the cell at or just below it,
    and one comparison with that cell's upper node settles it (the same cell
    as bisecting the nodes, for any peaks).
    """

    __slots__ = ("system", "steps_between_peaks", "_max_error", "_nodes", "_inv_steps", "_bins_per_unit",
                 "_cell_below", "_upper", "_stride", "_crease_parity", "_moment", "_area")

    def __init__(self, system: FuzzySystem, steps_between_peaks: int = DEFAULT_STEPS_BETWEEN_PEAKS):
        if not isinstance(steps_between_peaks, int) or steps_between_peaks < 2 or steps_between_peaks % 2:
            raise ValueError(f"steps_between_peaks: expected an even integer >= 2, got {steps_between_peaks!r}")
        self.system, self.steps_between_peaks = system, steps_between_peaks
        peaks = system.peaks
        nodes = np.concatenate(
            [np.linspace(a, b, steps_between_peaks + 1)[:-1] for a, b in zip(peaks, peaks[1:])] + [[peaks[-1]]]
        )
        sdot_grid, s_grid = np.meshgrid(nodes, nodes, indexing="ij")
        moment, area = system.moment_and_area_array(s_grid, sdot_grid)
        self._nodes = nodes.tolist()
        self._inv_steps = (1.0 / np.diff(nodes)).tolist()
        # Bins of half the narrowest cell, each mapped to the cell holding its left edge less a quarter
        # bin: an input then lies in that cell or the next (rounding of the bin index stays within the
        # quarter bin). Upper nodes, the last raised past 1 so the last cell takes s = 1.
        self._bins_per_unit = bins = math.ceil(2.0 / float(np.diff(nodes).min()))
        edges = -1.0 + (np.arange(2 * bins + 1) - 0.25) / bins
        self._cell_below = np.clip(np.searchsorted(nodes, edges, side="right") - 1, 0, len(nodes) - 2).tolist()
        self._upper = self._nodes[1:-1] + [math.inf]
        self._stride = len(nodes)
        # Half-intervals between peaks alternate the crease direction: cells whose s and ṡ
        # half-interval indices have equal parity hold a crease parallel to s = ṡ, the others
        # one parallel to s = -ṡ.
        half = steps_between_peaks // 2
        self._crease_parity = [(cell // half) & 1 for cell in range(len(nodes) - 1)]
        self._moment = moment.ravel().tolist()
        self._area = area.ravel().tolist()
        self._max_error: float | None = None

    @property
    def max_error(self) -> float:
        """Largest |surface - infer| (measured on first read, then kept)."""
        if self._max_error is None:
            self._max_error = self._measure_error()
        return self._max_error

    def __call__(self, s: float, sdot: float) -> float:
        """`infer` (the laws call that: compiled, a C call)."""
        return self.infer(s, sdot)

    def infer(self, s: float, sdot: float) -> float:
        """T_f(s, ṡ), inputs clipped to [-1, 1]."""
        nodes, below, upper, bins = self._nodes, self._cell_below, self._upper, self._bins_per_unit
        s = -1.0 if s < -1.0 else 1.0 if s > 1.0 else s
        sdot = -1.0 if sdot < -1.0 else 1.0 if sdot > 1.0 else sdot
        try:
            col, row = below[int((s + 1.0) * bins)], below[int((sdot + 1.0) * bins)]
        except ValueError:  # int(NaN): NaN passes the clipping, and gives NaN as every engine does
            return math.nan
        if s >= upper[col]:
            col += 1
        if sdot >= upper[row]:
            row += 1
        u = (s - nodes[col]) * self._inv_steps[col]
        v = (sdot - nodes[row]) * self._inv_steps[row]
        stride = self._stride
        k00 = row * stride + col
        k11 = k00 + stride + 1
        parity = self._crease_parity
        if parity[col] == parity[row]:  # crease parallel to s = ṡ: triangles on the (0,0)-(1,1) diagonal
            if u >= v:
                w_a, k_a, w_b, k_b, w_c, k_c = 1.0 - u, k00, u - v, k00 + 1, v, k11
            else:
                w_a, k_a, w_b, k_b, w_c, k_c = 1.0 - v, k00, v - u, k00 + stride, u, k11
        elif u + v <= 1.0:  # crease parallel to s = -ṡ: triangles on the (1,0)-(0,1) diagonal
            w_a, k_a, w_b, k_b, w_c, k_c = 1.0 - u - v, k00, u, k00 + 1, v, k00 + stride
        else:
            w_a, k_a, w_b, k_b, w_c, k_c = u + v - 1.0, k11, 1.0 - v, k00 + 1, 1.0 - u, k00 + stride
        moment, area = self._moment, self._area
        return (w_a * moment[k_a] + w_b * moment[k_b] + w_c * moment[k_c]) / (
            w_a * area[k_a] + w_b * area[k_b] + w_c * area[k_c]
        )

    def _measure_error(self) -> float:
        nodes = np.asarray(self._nodes)
        coarse = _subdivide(nodes, ERROR_CHECK_SUBDIVISIONS)
        error, s, sdot = self._worst_error(coarse, coarse)

        def cells_around(x):  # the cell holding x and its neighbours, cut finely
            cell = int(np.searchsorted(nodes, x, side="right")) - 1
            return _subdivide(nodes[max(cell - 1, 0) : cell + 3], ERROR_REFINE_SUBDIVISIONS)

        # The coarse points can straddle the true maximum: look closer where it was largest.
        fine_error, _, _ = self._worst_error(cells_around(s), cells_around(sdot))
        return max(error, fine_error)

    def _worst_error(self, s_points: np.ndarray, sdot_points: np.ndarray) -> tuple[float, float, float]:
        """Largest |surface - infer| over the grid s_points x sdot_points, and where it is."""
        worst = (0.0, 0.0, 0.0)
        s_list = s_points.tolist()
        for rows in np.array_split(sdot_points, max(1, sdot_points.size // 64)):  # row blocks bound memory
            exact = self.system.infer_array(s_points[None, :], rows[:, None])
            error = np.abs(np.array([[self(s, sdot) for s in s_list] for sdot in rows.tolist()]) - exact)
            row, col = np.unravel_index(np.argmax(error), error.shape)
            if error[row, col] > worst[0]:
                worst = (float(error[row, col]), s_list[col], float(rows[row]))
        return worst


def _subdivide(nodes: np.ndarray, parts: int) -> np.ndarray:
    """The nodes with each interval between them cut into `parts` equal steps."""
    cells = nodes.size - 1
    return np.interp(np.arange(parts * cells + 1) / parts, np.arange(cells + 1), nodes)


@functools.lru_cache(maxsize=16)
def _cached_surface(system: FuzzySystem, steps_between_peaks: int) -> FuzzySurface:
    return FuzzySurface(system, steps_between_peaks)
