"""The benchmark matrices as independent tasks, and what their results are judged by.

- `screen(case)`: whether the robot can run an extended case: its path and start in the workspace (a 13 cm
  start turned, in 15° steps, to the nearest direction the workspace allows) and the motors able to carry
  it: the reference's torque on the TRUE plant (inverse dynamics of the scaled robot with the payload, plus
  the plant's friction) peaking at ≤ `CARRY_FRACTION` of the torque limit.
- `drawn(sweep, n, seed)`: the cases of `extended.sample(n, seed)` that `screen` keeps.
- `extended_matrix(sweep)`: the public extended matrix: `drawn(sweep, CANDIDATES, SEED)`, plus
  `RATE_PAIRS` of its cases again at 1 ms and at 10 ms (the limit-cycle target compares them).
- `run_task((scenario, label, controller, overrides))`: one closed-loop run → `CaseResult`.
- `targets(...)`: issue 12's figures for FSMC, each PASS/FAIL.

Every function here is deterministic and module-level, so `fivebar_rt.sweep` can run it anywhere.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from .config import CONFIG_DIR, ConfigError
from .control.build import CONTROLLER_NAMES, ControllersConfig, load_controllers, with_overrides
from .extended import Case, case_name, parse_case, sample, with_values
from .model import FiveBar, RobotConfig, load_robot_config
from .replay import TrackingMetrics, tracking_metrics
from .scenario import ScenarioConfig, case_scenario, load_scenario, scenario_names
from .simulate import SimulationDiverged, simulate
from .trajectory import JointTrajectory, Path, TrajectoryError, check_point, check_workspace

SEED = 12                 # the number: the public sample; held-back cases come from the same ranges
CANDIDATES = 420          # drawn; those the workspace and motors allow are kept (docs/extended-benchmark.md)
RATE_PAIRS = 16           # kept cases also run at 1 ms and at 10 ms
CARRY_FRACTION = 0.8      # of the torque limit: the reference's peak on the true plant
CONVERGED_MM, RMS_MM, BASE_RMS_MM = 1.0, 0.5, 0.1
REACH_PAPER_S, REACH_S, CLIPPED_PCT, RATE_TV_RATIO = 0.4, 1.0, 2.0, 2.0
# The gains of the paper's own laws; every other option of a sliding law is an add-on, off at 0 / false.
PAPER_CORE = {"lambda_per_s", "kf_nm", "s_range_radps", "sdot_range_radps2", "sdot_filter_hz", "k_nm", "phi_radps",
              "payload_max_kg", "stable_rate_hz"}


@functools.cache
def robot_config(path: str = str(CONFIG_DIR / "robot.yaml")) -> RobotConfig:
    return load_robot_config(path)


@functools.cache
def controllers_config(path: str = str(CONFIG_DIR / "controllers.yaml")) -> ControllersConfig:
    return load_controllers(path)


# --- what the robot can run ------------------------------------------------------------------
def reference_torque_peak(robot: RobotConfig, scenario: ScenarioConfig, step_s: float = 0.002) -> tuple[float, float]:
    """(peak |T| in N·m over both motors, its time): the reference's inverse dynamics on the true plant
    (masses and inertias scaled, the payload added) plus the plant's viscous and Coulomb friction, every
    `step_s` over the ramp and one lap (the shortest corner blend at the top speed lasts ≥ 20 ms)."""
    p = scenario.plant
    nominal = FiveBar(robot.robot)
    true = FiveBar(nominal.params.scaled(p.mass_scale, p.inertia_scale, payload_kg=nominal.params.payload_kg + p.payload_kg))
    trajectory = JointTrajectory(true, Path(scenario.path))
    from .control.base import JointReference
    ref, peak, when = JointReference(), 0.0, 0.0
    c = scenario.path
    span = min(scenario.duration_s, c.ramp_s + c.period_s / c.speed)
    for k in range(int(math.ceil(span / step_s)) + 1):
        trajectory.reference(k * step_s, ref)
        m11, m12, m22, h2, h5 = true.mass_and_bias(ref.th2, ref.th5, ref.w2, ref.w5)
        eps = p.coulomb_smoothing_radps
        t2 = m11 * ref.a2 + m12 * ref.a5 + h2 + p.viscous_nms * ref.w2 + p.coulomb_nm * math.tanh(ref.w2 / eps)
        t5 = m12 * ref.a2 + m22 * ref.a5 + h5 + p.viscous_nms * ref.w5 + p.coulomb_nm * math.tanh(ref.w5 / eps)
        if max(abs(t2), abs(t5)) > peak:
            peak, when = max(abs(t2), abs(t5)), k * step_s
    return peak, when


def _start_reason(robot: FiveBar, scenario: ScenarioConfig) -> str | None:
    """Why the start (and the straight way from it to the path, in task and in joint space) is unsafe, or None."""
    x1, y1 = Path(scenario.path).sample(0.0)[:2]
    x0, y0 = x1 + scenario.start.offset_m[0], y1 + scenario.start.offset_m[1]
    reason = check_point(robot, x0, y0, scenario.singularity_margin)
    if reason or scenario.start.offset_m == (0.0, 0.0):
        return reason and f"start ({x0:.3f}, {y0:.3f}) m {reason}"
    (a2, a5), (b2, b5) = robot.inverse_kinematics(x0, y0), robot.inverse_kinematics(x1, y1)
    for u in np.linspace(0.0, 1.0, 14)[1:-1]:
        reason = check_point(robot, x0 + u * (x1 - x0), y0 + u * (y1 - y0), scenario.singularity_margin)
        if reason:
            return f"the straight way from the start is {reason}"
        th2, th5 = a2 + u * (b2 - a2), a5 + u * (b5 - a5)
        if min(robot.singularity_measures(th2, th5)) < scenario.singularity_margin:
            return "the joint-space way from the start nears a singularity"
    return None


@dataclass(frozen=True)
class Screened:
    name: str          # the case as kept (its start direction possibly turned)
    reason: str        # why it is left out; "" = kept
    peak_nm: float     # the reference's peak torque on the true plant (nan: not reached)


def screen(case: Case | str) -> Screened:
    """Whether the workspace and the motors allow this case (a sweep task)."""
    case = parse_case(case) if isinstance(case, str) else case
    config = robot_config()
    robot = FiveBar(config.robot)
    scenario = case_scenario(case)
    try:
        check_workspace(robot, Path(scenario.path), scenario.singularity_margin, scenario.duration_s)
    except TrajectoryError as exc:
        return Screened(case_name(case), f"workspace: {exc}", math.nan)
    reason = _start_reason(robot, scenario)
    if reason and case.start != "fig4":
        for turn in (s * k for k in range(1, 13) for s in (1, -1)):   # nearest allowed direction, 15° steps
            turned = with_values(case, dir_deg=(case.dir_deg + 15.0 * turn) % 360.0)
            if _start_reason(robot, case_scenario(turned)) is None:
                case, scenario, reason = turned, case_scenario(turned), None
                break
    if reason:
        return Screened(case_name(case), f"workspace: {reason}", math.nan)
    peak, when = reference_torque_peak(config, scenario)
    limit = CARRY_FRACTION * config.motors.torque_limit_nm
    if peak > limit:
        return Screened(case_name(case), f"motors: the reference needs {peak:.2f} N·m at t = {when:.2f} s "
                                         f"> {limit:.2f} N·m ({CARRY_FRACTION:.0%} of the limit)", peak)
    return Screened(case_name(case), "", peak)


def check_cases(texts, source: str = "--case") -> list[str]:
    """Canonical names of user-given cases: in the ranges (else ConfigError), and runnable (else ConfigError
    naming the reason: the workspace, or more torque than the motors carry), each once (a repeat would count
    twice in the medians and the worst-case ratios)."""
    names: list[str] = []
    for i, text in enumerate(texts):
        case = parse_case(text, source) if isinstance(text, str) else text
        result = screen(case)
        if result.reason:
            raise ConfigError(source, case_name(case), f"left out of the matrix: {result.reason}")
        if result.name in names:
            raise ConfigError(source, result.name, f"given twice (cases {names.index(result.name) + 1} and {i + 1}): "
                                                   "expected each case once")
        names.append(result.name)
    return names


def drawn(sweep, n: int, seed: int, desc: str | None = None) -> tuple[list[str], list[Screened]]:
    """(the names of the cases of `extended.sample(n, seed)` that `screen` keeps, each once; those it leaves out
    and why). With a seed of one's own: cases from the same ranges, held out of the public matrix."""
    screened = sweep.map(screen, sample(n, seed), desc=desc or f"screening {n} drawn cases")
    kept = list(dict.fromkeys(s.name for s in screened if not s.reason))   # (a turned start can meet another)
    return kept, [s for s in screened if s.reason]


def extended_matrix(sweep) -> tuple[list[str], list[Screened]]:
    """(the public extended matrix's scenario names, the candidates left out and why)."""
    kept, left_out = drawn(sweep, CANDIDATES, SEED, "screening the extended sample")
    twins = []
    for name in kept[:RATE_PAIRS]:
        for dt in (1.0, 10.0):
            twin = case_name(with_values(parse_case(name), dt_ms=dt))
            if twin not in kept and twin not in twins:
                twins.append(twin)
    return kept + twins, left_out


def rate_pairs(names) -> list[tuple[str, str]]:
    """(1 ms, 10 ms) pairs of the same case among these names."""
    by_rest: dict[str, dict[float, str]] = {}
    for name in names:
        if "path=" in name:
            case = parse_case(name)
            by_rest.setdefault(case_name(with_values(case, dt_ms=1.0)), {})[case.dt_ms] = name
    return [(d[1.0], d[10.0]) for d in by_rest.values() if 1.0 in d and 10.0 in d]


# --- one run ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseResult:
    scenario: str
    label: str                          # the controller's label (ctc, smc, fsmc, fsmc-paper, …)
    metrics: TrackingMetrics | None     # None: diverged
    clipped_after_pct: float | None     # % of cycles with a clipped torque once within 1 mm for good (None: never)
    error: str = ""
    realtime: float = field(default=math.nan, compare=False)   # simulated / wall time: not a result

    @property
    def converged(self) -> bool:
        return self.metrics is not None and self.metrics.converged_max_mm <= CONVERGED_MM


def run_task(task) -> CaseResult:
    """(scenario name, label, controller, {gain: value text}) → its result (a sweep task)."""
    scenario_name, label, controller, overrides = task
    controllers = controllers_config()
    if overrides:
        controllers = with_overrides(controllers, controller, overrides)
    scenario = load_scenario(scenario_name)
    try:
        run = simulate(robot_config(), controllers, scenario, controller)
    except SimulationDiverged as exc:
        return CaseResult(scenario_name, label, None, None, str(exc))
    metrics = tracking_metrics(run.data)
    t = run.data["t"]
    after = t >= metrics.time_to_1mm_s
    clipped = float(100.0 * np.mean(run.data["saturated"][after] != 0)) if after.any() else None
    return CaseResult(scenario_name, label, metrics, clipped, realtime=run.realtime_factor)


def paper_law_overrides(controllers: ControllersConfig, name: str = "fsmc") -> dict[str, str]:
    """The overrides that turn every add-on of a law off (0 / false), leaving `PAPER_CORE`: the paper's law."""
    gains = getattr(controllers, name)
    off = {}
    for f in dataclasses.fields(gains):
        if f.name in PAPER_CORE:
            continue
        value = getattr(gains, f.name)
        if isinstance(value, bool):
            off[f.name] = "false"
        elif isinstance(value, (int, float)):
            check = f.metadata.get("check")
            if check is None or check[0](0.0):
                off[f.name] = "0"
    return off


def tasks(names, labels: dict[str, tuple[str, dict[str, str]]]) -> list[tuple]:
    """Every scenario with every labelled controller: label -> (controller, gain overrides)."""
    return [(n, label, controller, overrides) for n in names for label, (controller, overrides) in labels.items()]


def labels_for(controllers: list[str], overrides: dict[str, dict[str, str]], paper_fsmc: bool) -> dict:
    for c in controllers:
        if c not in CONTROLLER_NAMES:
            raise ConfigError("--controllers", c, f"unknown controller (expected one of: {', '.join(CONTROLLER_NAMES)})")
    shipped = controllers_config()
    labels = {c: (c, overrides.get(c, {})) for c in controllers}
    if paper_fsmc:
        labels["fsmc-paper"] = ("fsmc", {**overrides.get("fsmc", {}), **paper_law_overrides(shipped)})
    for law, gains in labels.values():   # a bad override is refused here, before any task starts
        if gains:
            with_overrides(shipped, law, gains)
    return labels


# --- judging ------------------------------------------------------------------------------------
def is_offset(name: str) -> bool:
    """A 13 cm start (fig5, fig6 of either matrix)."""
    return ("start=fig5" in name or "start=fig6" in name) if "path=" in name else not name.startswith("fig4")


def per_case_misses(name: str, r: CaseResult) -> list[str]:
    """Where one run misses issue 12's per-case targets."""
    m = r.metrics
    if m is None:
        return ["diverged"]
    out = []
    if m.converged_max_mm > CONVERGED_MM:
        out.append(f"not converged (max {m.converged_max_mm:.2f} mm over the second half)")
    if m.converged_rms_mm > RMS_MM:
        out.append(f"RMS {m.converged_rms_mm:.3f} mm > {RMS_MM} mm")
    reach = REACH_PAPER_S if is_offset(name) and "path=" not in name else REACH_S
    if m.time_to_1mm_s > reach:
        out.append(f"{m.time_to_1mm_s:.3f} s to within 1 mm > {reach} s")
    if r.clipped_after_pct is not None and r.clipped_after_pct > CLIPPED_PCT:
        out.append(f"torque clipped in {r.clipped_after_pct:.1f} % of cycles after convergence")
    return out


def _rms(r: CaseResult) -> float:
    return r.metrics.converged_rms_mm if r.metrics is not None else math.inf


def _worst(values) -> float:
    values = list(values)
    return max(values) if values else math.nan


def targets(results: dict[tuple[str, str], CaseResult], names: list[str]) -> list[tuple[str, bool | None, str]]:
    """Issue 12's FSMC targets over these scenarios: (target, PASS / FAIL / None = not measurable here, figure)."""
    inf = math.inf
    get = {label: {n: results[(n, label)] for n in names if (n, label) in results}
           for label in ("fsmc", "smc", "fsmc-paper")}
    fsmc = get["fsmc"]
    rms = {n: _rms(r) for n, r in fsmc.items()}
    out: list[tuple[str, bool | None, str]] = []
    conv = sum(r.converged for r in fsmc.values())
    out.append(("every case converges (≤ 1 mm over the second half)", conv == len(fsmc), f"{conv}/{len(fsmc)}"))
    out.append((f"RMS ≤ {RMS_MM} mm in every case", _worst(rms.values()) <= RMS_MM,
                f"worst {_worst(rms.values()):.3f} mm"))
    base = [rms[n] for n in fsmc if "path=" not in n and n.endswith("-mismatch") and "-2x" not in n and "-dt" not in n]
    out.append((f"RMS ≤ {BASE_RMS_MM} mm at base speed, mismatched plant, 1 ms (paper matrix)",
                (_worst(base) <= BASE_RMS_MM) if base else None,
                f"worst {_worst(base):.3f} mm" if base else "no such case here"))
    reach = {n: r.metrics.time_to_1mm_s if r.metrics else inf for n, r in fsmc.items()}
    paper_reach = [reach[n] for n in fsmc if "path=" not in n and is_offset(n)]
    out.append((f"13 cm → within 1 mm in ≤ {REACH_PAPER_S} s (paper matrix)",
                (_worst(paper_reach) <= REACH_PAPER_S) if paper_reach else None,
                f"worst {_worst(paper_reach):.3f} s" if paper_reach else "no such case here"))
    never = sum(not math.isfinite(v) for v in reach.values())
    finite = [v for v in reach.values() if math.isfinite(v)]
    out.append((f"within 1 mm in ≤ {REACH_S} s in every case", _worst(reach.values()) <= REACH_S,
                f"worst {_worst(finite):.3f} s of the {len(finite)} runs that get there; {never} never stay within 1 mm"))
    # a run never within 1 mm for good has no "after convergence": it fails this target too
    clipped = [r.clipped_after_pct for r in fsmc.values() if r.clipped_after_pct is not None]
    out.append((f"torque clipped in ≤ {CLIPPED_PCT:g} % of cycles after convergence",
                _worst(clipped) <= CLIPPED_PCT and len(clipped) == len(fsmc),
                f"worst {_worst(clipped):.2f} % over the {len(clipped)} runs within 1 mm for good "
                f"({len(fsmc) - len(clipped)} never are: they fail it too)"))
    ratios = []
    for fast, slow in rate_pairs(fsmc):
        a, b = fsmc[fast].metrics, fsmc[slow].metrics
        ratios.append(inf if a is None or b is None else b.chattering_nm_per_s / max(a.chattering_nm_per_s, 1e-9))
    out.append((f"no limit cycle: torque variation at 10 ms ≤ {RATE_TV_RATIO:g}× that at 1 ms",
                (_worst(ratios) <= RATE_TV_RATIO) if ratios else None,
                f"worst {_worst(ratios):.2f}× over {len(ratios)} pairs" if ratios else "no 1 ms / 10 ms pair here"))
    smc = get["smc"]
    if smc:
        both = [n for n in fsmc if n in smc]
        srms = {n: _rms(smc[n]) for n in both}
        worst_ratio = _worst(rms[n] for n in both) / _worst(srms.values())
        med = float(np.median([rms[n] / srms[n] for n in both if srms[n] > 0])) if both else math.nan
        out.append(("worst-case RMS ≤ 0.8× SMC's", worst_ratio <= 0.8,
                    f"{_worst(rms[n] for n in both):.3f} / {_worst(srms.values()):.3f} mm = {worst_ratio:.2f}×"))
        out.append(("median FSMC/SMC RMS ratio ≤ 1.0", med <= 1.0, f"median {med:.2f}"))
    paper = get["fsmc-paper"]
    if paper:
        both = [n for n in fsmc if n in paper]
        prms = _worst(_rms(paper[n]) for n in both)
        w = _worst(rms[n] for n in both)
        diverged = sum(paper[n].metrics is None for n in both)
        ran = [n for n in both if paper[n].metrics is not None and fsmc[n].metrics is not None]
        w_ran, p_ran = _worst(rms[n] for n in ran), _worst(_rms(paper[n]) for n in ran)
        out.append(("worst-case RMS ≥ 30 % below the paper's FSMC (add-ons off)", w <= 0.7 * prms,
                    f"{w:.3f} mm vs {prms:.3f} mm" + (f" (the paper's FSMC diverges in {diverged}; where both run: "
                                                      f"{w_ran:.3f} vs {p_ran:.3f} mm, {(1 - w_ran / p_ran) * 100:.0f} % lower)"
                                                      if diverged else f", {(1 - w / prms) * 100:.0f} % lower")))
    return out


def summary(results: dict[tuple[str, str], CaseResult], names: list[str], labels) -> list[str]:
    """A markdown table: one row per controller label."""
    rows = ["| controller | converged | median RMS (mm) | worst RMS (mm) | median / worst time to 1 mm, 13 cm starts (s) "
            "| median torque TV (N·m/s) | worst % clipped after convergence | diverged | meets every per-case target |",
            "|---|---|---|---|---|---|---|---|---|"]
    for label in labels:
        rs = [results[(n, label)] for n in names if (n, label) in results]
        ok = [(r.scenario, r.metrics) for r in rs if r.metrics is not None]
        rms = [m.converged_rms_mm for _, m in ok]
        reach = [m.time_to_1mm_s for n, m in ok if is_offset(n)]
        tv = [m.chattering_nm_per_s for _, m in ok]
        clipped = [r.clipped_after_pct for r in rs if r.clipped_after_pct is not None]
        meets = sum(not per_case_misses(r.scenario, r) for r in rs)
        rows.append(f"| {label} | {sum(r.converged for r in rs)}/{len(rs)} | {_median(rms):.3f} | {_worst(rms):.3f} | "
                    f"{_median(reach):.3f} / {_worst(reach):.3f} | {_median(tv):.1f} | {_worst(clipped):.2f} | "
                    f"{len(rs) - len(ok)} | {meets}/{len(rs)} |")
    return rows


def _median(values) -> float:
    return float(np.median(values)) if len(values) else math.nan


def paper_names(filter_parts=()) -> list[str]:
    return [n for n in scenario_names() if all(p in n for p in filter_parts)]
