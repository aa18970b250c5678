"""The fuzzy engine of the FSMC (docs/fuzzy.md): exact inference, its fast path, its config."""
import copy
import re

import numpy as np
import pytest

from fivebar_rt.config import ConfigError, load_yaml
from fivebar_rt.control.fuzzy import PAPER_CONFIG, FuzzySurface, FuzzySystem, paper_fuzzy

# The paper's Table 2 (docs/fuzzy.md), typed in again here so the config is checked against it.
LABELS = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
PAPER_RULES = (  # rows ṡ, columns s
    ("PB", "PB", "PB", "ZE", "ZE", "ZE", "ZE"),
    ("PB", "PB", "PB", "ZE", "ZE", "ZE", "NS"),
    ("PB", "PB", "PM", "ZE", "ZE", "NS", "NM"),
    ("PB", "PM", "PS", "ZE", "NS", "NM", "NB"),
    ("PM", "PS", "ZE", "ZE", "NM", "NB", "NB"),
    ("PS", "ZE", "ZE", "ZE", "NB", "NB", "NB"),
    ("ZE", "ZE", "ZE", "ZE", "NB", "NB", "NB"),
)
PAPER_PEAKS = tuple(k / 3 for k in range(-3, 4))

# A second system, uneven and asymmetric, so nothing can lean on the paper's even spacing.
UNEVEN = FuzzySystem(
    ("N", "n", "Z", "p", "P"),
    (-1.0, -0.25, 0.0, 0.5, 1.0),
    (
        ("P", "P", "Z", "n", "N"),
        ("P", "p", "n", "N", "N"),
        ("p", "Z", "Z", "n", "N"),
        ("Z", "Z", "n", "N", "N"),
        ("Z", "n", "N", "N", "N"),
    ),
)

# skfuzzy samples the aggregate on its universe and integrates the samples' piecewise-linear
# interpolant exactly (skfuzzy.defuzzify.centroid). With every peak on a sample (step
# δ = 1/1200), its sets and input memberships are exact, and it errs only in the sample
# intervals holding a breakpoint of the aggregate: a clip point or a crossing of two edges, at
# most 12 with at most 4 rules firing. There the slope changes by at most Δ (6 for the paper,
# whose edges rise by 1 over 1/3; 8 for UNEVEN, over 1/4), so each costs at most Δ·δ²/8 of
# area, and of moment since |y| <= 1. The centroid then moves by at most 2·12·Δ·δ²/8 over the
# smallest aggregate area (1/8 for the paper, 0.1875 for UNEVEN): 1.0e-4 and 8.9e-5.
# Observed: a few 1e-7.
SKFUZZY_UNIVERSE = np.linspace(-1.0, 1.0, 2401)
SKFUZZY_TOLERANCE = 1.0e-4

FAST_PATH_BUDGET = 1e-3  # of full scale (issue 2)


def paper_data():
    return copy.deepcopy(load_yaml(PAPER_CONFIG))


def test_config_holds_the_papers_sets_and_rules():
    system = paper_fuzzy()
    assert system.labels == LABELS
    assert system.peaks == pytest.approx(PAPER_PEAKS, abs=1e-15)
    assert system.rules == PAPER_RULES
    assert paper_fuzzy() is system  # built once


@pytest.mark.parametrize(
    "s, sdot, expected",
    [
        # Only "ṡ ZE, s PB -> NB" fires, fully: NB is the half-triangle on [-1, -2/3], whose
        # centroid is a third of the way in: -1 + (1/3)/3 = -8/9.
        (1.0, 0.0, -8 / 9),
        (-1.0, 0.0, 8 / 9),  # the mirror rule, "ṡ ZE, s NB -> PB"
        (0.0, 0.0, 0.0),  # "ZE, ZE -> ZE": a whole triangle centred on 0
        (1 / 3, 0.0, -1 / 3),  # "ZE, PS -> NS": a whole triangle centred on -1/3
        (1.0, 1.0, -8 / 9),  # "PB, PB -> NB"
        (1.0, -1.0, 0.0),  # "NB, PB -> ZE"
        # s = 1/6 is half ZE, half PS: "ZE,ZE -> ZE" and "ZE,PS -> NS" both fire at 1/2. The
        # aggregate rises from 0 at -2/3 to 1/2 at -1/2, stays there to 1/6, and falls to 0 at
        # 1/3: a trapezoid symmetric about the middle of [-2/3, 1/3], so its centroid is -1/6.
        (1 / 6, 0.0, -1 / 6),
        # s = 5/6 is half PM, half PB: NM and NB fire at 1/2. The aggregate is 1/2 on [-1, -1/2]
        # (area 1/4, centroid -3/4), then falls to 0 at -1/3 (area 1/24, centroid -4/9):
        # (1/4·(-3/4) + 1/24·(-4/9)) / (1/4 + 1/24) = -89/126.
        (5 / 6, 0.0, -89 / 126),
        # In column s = ZE every rule gives ZE, so T_f(0, ṡ) is a ZE triangle clipped at some
        # height: symmetric about 0 whatever ṡ is.
        (0.0, 0.37, 0.0),
        (0.0, -0.81, 0.0),
    ],
)
def test_known_values(s, sdot, expected):
    assert paper_fuzzy().infer(s, sdot) == pytest.approx(expected, abs=1e-9)


def test_odd_symmetry():
    system, surface = paper_fuzzy(), paper_fuzzy().surface()
    grid = np.linspace(-1.0, 1.0, 37).tolist() + [0.123, -0.457, 0.999]
    for s in grid:
        for sdot in grid:
            assert system.infer(-s, -sdot) == pytest.approx(-system.infer(s, sdot), abs=1e-12)
            assert surface(-s, -sdot) == pytest.approx(-surface(s, sdot), abs=1e-12)


def test_inputs_are_clipped_to_the_universe():
    system, surface = paper_fuzzy(), paper_fuzzy().surface()
    for engine in (system.infer, surface):
        assert engine(5.0, 0.0) == engine(1.0, 0.0)
        assert engine(-3.0, 2.0) == engine(-1.0, 1.0)
        assert engine(0.4, -1e9) == engine(0.4, -1.0)
    assert system.infer_array([5.0, -3.0], [0.0, 2.0]).tolist() == [system.infer(1, 0), system.infer(-1, 1)]
    for engine in (system.infer, surface, system.infer_array):
        assert np.isnan(engine(float("nan"), 0.2)) and np.isnan(engine(0.2, float("nan")))


@pytest.mark.parametrize("system", [paper_fuzzy(), UNEVEN], ids=["paper", "uneven"])
def test_array_inference_matches_scalar(system):
    rng = np.random.default_rng(1)
    s, sdot = rng.uniform(-1.2, 1.2, (2, 500))
    scalar = [system.infer(a, b) for a, b in zip(s.tolist(), sdot.tolist())]
    np.testing.assert_allclose(system.infer_array(s, sdot), scalar, rtol=0, atol=1e-14)


def skfuzzy_engine(labels, peaks, rules):
    """The same sets and rules built in scikit-fuzzy (min AND/implication, max aggregation, centroid)."""
    skfuzzy = pytest.importorskip("skfuzzy")
    from skfuzzy import control

    def variable(var):
        for k, label in enumerate(labels):
            feet = (peaks[max(k - 1, 0)], peaks[k], peaks[min(k + 1, len(peaks) - 1)])
            var[label] = skfuzzy.trimf(SKFUZZY_UNIVERSE, list(feet))
        return var

    s = variable(control.Antecedent(SKFUZZY_UNIVERSE, "s"))
    sdot = variable(control.Antecedent(SKFUZZY_UNIVERSE, "sdot"))
    out = variable(control.Consequent(SKFUZZY_UNIVERSE, "tf", defuzzify_method="centroid"))
    rule_list = [
        control.Rule(sdot[labels[r]] & s[labels[c]], out[rules[r][c]])
        for r in range(len(labels))
        for c in range(len(labels))
    ]
    simulation = control.ControlSystemSimulation(control.ControlSystem(rule_list))

    def infer(s_value, sdot_value):
        simulation.input["s"], simulation.input["sdot"] = s_value, sdot_value
        simulation.compute()
        return simulation.output["tf"]

    return infer


@pytest.mark.parametrize(
    "system, literal, points",
    [
        (paper_fuzzy(), (LABELS, PAPER_PEAKS, PAPER_RULES), 40),
        (UNEVEN, (UNEVEN.labels, UNEVEN.peaks, UNEVEN.rules), 15),
    ],
    ids=["paper", "uneven"],
)
# skfuzzy 0.5 passes `out` to np.maximum positionally, which numpy 2 deprecates: its problem, not ours.
@pytest.mark.filterwarnings("ignore:Passing more than 2 positional arguments:DeprecationWarning")
def test_agrees_with_scikit_fuzzy(system, literal, points):
    reference = skfuzzy_engine(*literal)
    rng = np.random.default_rng(2)
    samples = [(1.0, 0.0), (-1.0, -1.0), (0.999, -0.999)] + rng.uniform(-1, 1, (points, 2)).tolist()
    for s, sdot in samples:
        assert system.infer(s, sdot) == pytest.approx(reference(s, sdot), abs=SKFUZZY_TOLERANCE), (s, sdot)


@pytest.mark.parametrize("system", [paper_fuzzy(), UNEVEN], ids=["paper", "uneven"])
def test_fast_path_error_is_bounded(system):
    surface = system.surface()
    assert surface is system.surface()  # built once per system
    assert surface.max_error <= FAST_PATH_BUDGET
    # Independently of the surface's own measurement: random points, almost surely off the grid.
    rng = np.random.default_rng(3)
    s, sdot = rng.uniform(-1, 1, (2, 20000))
    fast = np.array([surface(a, b) for a, b in zip(s.tolist(), sdot.tolist())])
    error = np.abs(fast - system.infer_array(s, sdot)).max()
    assert error <= surface.max_error * 1.001
    assert surface.infer(0.3, -0.2) == surface(0.3, -0.2)


def test_fast_path_is_exact_on_its_nodes():
    surface = paper_fuzzy().surface()
    # The paper's peaks are evenly spaced, so its nodes are too: every 5th of them.
    nodes = np.linspace(-1, 1, 6 * surface.steps_between_peaks + 1)[::5].tolist()
    for s in nodes:
        for sdot in nodes:
            assert surface(s, sdot) == pytest.approx(paper_fuzzy().infer(s, sdot), abs=1e-12)


def test_fast_path_measures_its_error_only_when_asked():
    """Building a surface (every FSMC run and daemon start) skips the 600k-call error measurement."""
    calls = []

    class Counted(FuzzySurface):   # (a compiled class's methods cannot be patched; a subclass overrides them)
        def _measure_error(self):
            calls.append(1)
            return 1.23e-4
    surface = Counted(UNEVEN, 8)
    assert calls == [] and surface(0.3, -0.2) == pytest.approx(UNEVEN.infer(0.3, -0.2), abs=1e-2)
    assert surface.max_error == surface.max_error == 1.23e-4 and calls == [1]   # measured once


def test_fast_path_step_count_must_be_even():
    for steps in (0, 3, 2.0):
        with pytest.raises(ValueError, match="steps_between_peaks"):
            FuzzySurface(UNEVEN, steps)


def set_value(data, path, value):
    *parents, last = path
    for key in parents:
        data = data[key]
    if value is DELETE:
        del data[last]
    else:
        data[last] = value


DELETE = object()


@pytest.mark.parametrize(
    "path, value, message",
    [
        (("rules", "NM", 3), "XX", "f.yaml: rules.NM[3]: expected one of: NB, NM, NS, ZE, PS, PM, PB, got 'XX'"),
        (("rules", "XX"), ["ZE"] * 7, "f.yaml: rules.XX: unknown ṡ set"),
        (("rules", "PS"), DELETE, "f.yaml: rules.PS: missing row"),
        (("rules", "ZE"), ["ZE"] * 6, "f.yaml: rules.ZE: expected 7 output sets, one per s set"),
        (("rules", "ZE"), "ZE", "f.yaml: rules.ZE: expected a list"),
        (("sets", "PS"), -0.5, "f.yaml: sets.PS: expected a peak above ZE's 0.0, got -0.5"),
        (("sets", "ZE"), -0.3333333333333333, "f.yaml: sets.ZE: expected a peak above NS's"),
        (("sets", "NB"), -1.5, "f.yaml: sets.NB: expected the first peak at -1"),
        (("sets", "PB"), 0.9, "f.yaml: sets.PB: expected the last peak at 1"),
        (("sets", "PM"), "2/3", "f.yaml: sets.PM: expected a number"),
        (("sets",), {"ZE": 0.0}, "f.yaml: sets: expected 2..15 sets"),
        (("conjunction",), "product", "f.yaml: conjunction: expected one of 'min'"),
        (("defuzzification",), "mom", "f.yaml: defuzzification: expected one of 'centroid'"),
        (("aggregation",), DELETE, "f.yaml: aggregation: missing key"),
        (("hedges",), [], "f.yaml: hedges: unknown key"),
    ],
)
def test_bad_config_names_file_and_key(path, value, message):
    data = paper_data()
    set_value(data, path, value)
    with pytest.raises(ConfigError) as err:
        FuzzySystem.from_mapping(data, "f.yaml")
    assert str(err.value).startswith(message)


def test_bad_file_is_named(tmp_path):
    path = tmp_path / "fuzzy.yaml"
    path.write_text(PAPER_CONFIG.read_text().replace("PS: 0.3333333333333333", "PS: 0.0"))
    with pytest.raises(ConfigError, match="^" + re.escape(f"{path}: sets.PS: expected a peak above ZE's 0.0, got 0.0")):
        FuzzySystem.from_yaml(path)
    assert FuzzySystem.from_yaml(PAPER_CONFIG) == paper_fuzzy()


def test_direct_construction_is_checked_too():
    with pytest.raises(ValueError, match="rules.b: expected 2 output sets"):
        FuzzySystem(("a", "b"), (-1.0, 1.0), (("a", "b"), ("a",)))
