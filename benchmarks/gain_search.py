"""A gain search for one controller over a scenario matrix: how its single gain set is found.

    .venv/bin/python benchmarks/gain_search.py --controller fsmc --matrix both --budget 40
    .venv/bin/python benchmarks/gain_search.py --controller smc --matrix extended --filter start=fig5 --budget 10
    .venv/bin/python benchmarks/gain_search.py --controller fsmc --gain kf_nm=2:3.8 --gain lambda_per_s=20:45 \\
        --case 'path=rectangle,dt=8ms,speed=2' --case 'dt=10ms,payload=1.8kg' --scheduler tcp://127.0.0.1:8786

Method: a compass (pattern) search in log space, deterministic. From the gains in config/controllers.yaml
(with any --set), every poll tries each searched gain × (1 + step) and ÷ (1 + step), clipped to its declared
range (defaults in RANGES, or --gain KEY=LOW:HIGH), all of them over every case in one sweep (cases × candidates
as independent tasks through fivebar_rt/sweep.py: local processes or --scheduler). The best candidate is taken
if it lowers the cost; otherwise the step halves. It stops when --budget gain sets have been evaluated or the
step is below --min-step. Values are rounded to 4 significant digits before they run, so the printed set is
exactly the one measured. `--grid KEY=V1,V2,...` (repeatable) evaluates every combination of the values
given instead, in one sweep: a search no local optimum stops.

Cost (lower is better), from issue 12's targets, each figure over all the cases:

    cases missing a per-case target (converged ≤ 1 mm, RMS ≤ 0.5 mm, within 1 mm in ≤ 1 s / ≤ 0.4 s for the
    paper's 13 cm starts, ≤ 2 % clipped after convergence)  +  worst RMS / 0.5 mm  +  worst time to 1 mm / 1 s
    +  worst % clipped after convergence / 2 %

a diverged case counting as RMS 50 mm and 4 s (the run's length). `--objective rms` takes the worst RMS
alone: over one case, the lowest RMS the law's own gains reach there (a floor no single gain set for a
matrix goes below on that case; docs/fuzzy.md compares the laws' floors). One full poll takes 2 × (gains searched)
evaluations: give --budget at least 1 + that. Prints the best gain set as YAML, ready for
config/controllers.yaml. Held-back cases come from the same ranges: tune on a matrix, then check on others.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import sys
import time

import yaml

from fivebar_rt import matrix, sweep
from fivebar_rt.config import ConfigError
from fivebar_rt.control.build import CONTROLLER_NAMES, parse_override, with_overrides
from fivebar_rt.extended import load_cases

# The gains searched by default and their ranges (log-space steps: every bound positive). Keys a law does
# not have (the fuzzy law is being redesigned) are skipped; --gain adds or replaces.
RANGES = {
    "ctc": {"lambda_per_s": (5.0, 120.0)},
    "smc": {"lambda_per_s": (10.0, 80.0), "k_nm": (0.5, 3.8), "phi_radps": (0.2, 6.0),
            "approach_speed_radps": (0.5, 6.0)},
    "fsmc": {"lambda_per_s": (10.0, 80.0), "kf_nm": (0.5, 3.8), "s_range_radps": (0.3, 10.0),
             "sdot_range_radps2": (10.0, 1e5), "sdot_filter_hz": (0.5, 100.0), "approach_speed_radps": (0.5, 6.0)},
}
DIVERGED_RMS_MM, DIVERGED_S = 50.0, 4.0


OBJECTIVES = ("targets", "rms")


def cost(results: list[matrix.CaseResult], objective: str = "targets") -> tuple[float, int]:
    """(the cost above, or the worst RMS in mm for objective "rms"; the number of cases missing a per-case
    target)."""
    misses = sum(bool(matrix.per_case_misses(r.scenario, r)) for r in results)
    rms = max(min(r.metrics.converged_rms_mm, DIVERGED_RMS_MM) if r.metrics else DIVERGED_RMS_MM for r in results)
    if objective == "rms":
        return rms, misses
    reach = max(min(r.metrics.time_to_1mm_s, DIVERGED_S) if r.metrics else DIVERGED_S for r in results)
    # over the runs that converge (one that never does is counted by the first two terms already)
    clipped = max((r.clipped_after_pct for r in results if r.clipped_after_pct is not None), default=0.0)
    return misses + rms / matrix.RMS_MM + reach / matrix.REACH_S + clipped / matrix.CLIPPED_PCT, misses


def _round(value: float) -> float:
    return float(f"{value:.4g}")


def _ranges(controller: str, gains, given: list[str]) -> dict[str, tuple[float, float]]:
    fields = {f.name: f for f in dataclasses.fields(gains)}
    ranges = {k: v for k, v in RANGES[controller].items() if k in fields}
    for text in given:
        key, _, span = text.partition("=")
        low, _, high = span.partition(":")
        if key not in fields:
            raise ConfigError("--gain", key, f"unknown gain of {controller} (expected one of: {', '.join(sorted(fields))})")
        try:
            lo, hi = float(low), float(high)
        except ValueError:
            raise ConfigError("--gain", key, f"expected KEY=LOW:HIGH with two numbers, got {span!r}") from None
        if not 0.0 < lo < hi or not math.isfinite(hi):
            raise ConfigError("--gain", key, f"expected 0 < LOW < HIGH (log-space steps), got {lo:g}:{hi:g}")
        value = getattr(gains, key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError("--gain", key, f"not a numeric gain (it is {value!r}): only numbers are searched")
        check = fields[key].metadata.get("check")
        if check is not None and not (check[0](lo) and check[0](hi)):
            raise ConfigError("--gain", key, f"{lo:g}:{hi:g} leaves the gain's declared range: expected {check[1]}")
        ranges[key] = (lo, hi)
    if not ranges:
        raise ConfigError("--gain", "", f"no gain of {controller} to search: give --gain KEY=LOW:HIGH")
    return ranges


def _grid(texts: list[str], controllers, controller: str, fixed: dict[str, str]) -> list[dict[str, float]]:
    """--grid KEY=V1,V2,...: every combination of the values, each value checked as --set checks it."""
    fields = {f.name for f in dataclasses.fields(getattr(controllers, controller))}
    axes = {}
    for text in texts:
        key, _, values = text.partition("=")
        if key not in fields:
            raise ConfigError("--grid", key, f"unknown gain of {controller} (expected one of: {', '.join(sorted(fields))})")
        if key in axes:
            raise ConfigError("--grid", key, "given twice: name each gain once, with all its values")
        try:
            axes[key] = [_round(float(v)) for v in values.split(",")]
        except ValueError:
            raise ConfigError("--grid", key, f"expected KEY=V1,V2,... with numbers, got {values!r}") from None
        if len(set(axes[key])) < len(axes[key]):
            raise ConfigError("--grid", key, f"a value given twice in {values!r}: it would run twice")
        for value in axes[key]:
            with_overrides(controllers, controller, {**fixed, key: repr(value)}, source="--grid")
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]


def _axes(points: list[dict[str, float]]) -> dict[str, list[float]]:
    """The grid's values per gain, in the order given."""
    return {k: list(dict.fromkeys(p[k] for p in points)) for k in points[0]}


def _fixed(pairs: list[str], controller: str) -> dict[str, str]:
    """--set KEY=VALUE or NAME.KEY=VALUE, NAME the searched controller: {KEY: VALUE}."""
    fixed = {}
    for pair in pairs:
        name, key, value = parse_override(pair, f"KEY=VALUE or {controller}.KEY=VALUE, e.g. --set kf_nm=3")
        if name not in (None, controller):
            raise sweep.SweepError(f"--set {pair!r}: {name} is not the searched controller (--controller {controller})")
        fixed[key] = value
    return fixed


def _evaluate(pool, names, controller, fixed: dict[str, str], points: list[dict[str, float]], objective: str
              ) -> list[tuple[float, int, list]]:
    """(cost, cases missing a target, results) of each gain set, all of them over every case in one sweep."""
    labels = {f"#{i}": (controller, {**fixed, **{k: repr(v) for k, v in p.items()}}) for i, p in enumerate(points)}
    done = pool.map(matrix.run_task, matrix.tasks(names, labels), desc=f"{len(points)} gain sets × {len(names)} cases")
    return [(*cost(rs, objective), rs) for rs in ([r for r in done if r.label == label] for label in labels)]


def grid_search(pool, names, controller, fixed: dict[str, str], points: list[dict[str, float]], log=print,
                objective: str = "targets"):
    """(best gains, its cost, its results, evaluations) over every point of the grid."""
    scored = _evaluate(pool, names, controller, fixed, points, objective)
    i = min(range(len(points)), key=lambda j: scored[j][0])
    log(f"{len(points)} evaluated: best cost {scored[i][0]:.3f} ({scored[i][1]} miss) with {points[i]}")
    return points[i], scored[i][0], scored[i][2], len(points)


def search(pool, names, controller, base: dict[str, float], fixed: dict[str, str], ranges, budget: int,
           step: float, min_step: float, log=print, objective: str = "targets"):
    """(best gains, its cost, its results, evaluations): the compass search described above."""
    def evaluate(points: list[dict[str, float]]) -> list[tuple[float, int, list]]:
        return _evaluate(pool, names, controller, fixed, points, objective)

    current = {k: _round(min(max(v, ranges[k][0]), ranges[k][1])) for k, v in base.items()}
    (best_cost, misses, best_results), = evaluate([current])
    used = 1
    log(f"start: cost {best_cost:.3f} ({misses} cases miss a target): {current}")
    while used < budget and step >= min_step:
        polls = []
        for key, (low, high) in ranges.items():
            for factor in (1.0 + step, 1.0 / (1.0 + step)):
                value = _round(min(max(current[key] * factor, low), high))
                if value != current[key] and {**current, key: value} not in polls:
                    polls.append({**current, key: value})
        polls = polls[:budget - used]
        if not polls:
            step /= 2.0
            continue
        scored = evaluate(polls)
        used += len(polls)
        i = min(range(len(polls)), key=lambda j: scored[j][0])
        if scored[i][0] < best_cost:
            changed = {k: v for k, v in polls[i].items() if v != current[k]}
            current, (best_cost, misses, best_results) = polls[i], scored[i]
            log(f"{used} evaluated: cost {best_cost:.3f} ({misses} miss) with {changed}")
        else:
            step /= 2.0
            log(f"{used} evaluated: no better neighbour, step → {step:.3g}")
    return current, best_cost, best_results, used


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", choices=CONTROLLER_NAMES, required=True)
    parser.add_argument("--matrix", choices=("paper", "extended", "both"), default=None, help="(default: paper)")
    parser.add_argument("--filter", default=None, help="only scenarios whose name contains all these comma-separated parts")
    parser.add_argument("--case", action="append", default=[], metavar="KEY=VALUE,...",
                        help="search over this extended case (instead of a matrix); repeatable")
    parser.add_argument("--cases", metavar="FILE.yaml", help="search over the extended cases of this YAML file")
    parser.add_argument("--gain", action="append", default=[], metavar="KEY=LOW:HIGH",
                        help="search this gain in this range (adds to or replaces the defaults)")
    parser.add_argument("--only", default="", help="search only these comma-separated gains")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="evaluate every combination of these values instead of the compass search; repeatable")
    parser.add_argument("--set", action="append", default=[], metavar="[NAME.]KEY=VALUE",
                        help="a fixed gain override of the searched controller, e.g. kf_nm=3 or fsmc.kf_nm=3")
    parser.add_argument("--objective", choices=OBJECTIVES, default="targets",
                        help="what the search lowers: the cost of issue 12's targets (default), or the worst RMS alone")
    parser.add_argument("--budget", type=int, default=30, help="gain sets the compass search evaluates, the start included (default 30)")
    parser.add_argument("--step", type=float, default=0.4, help="first relative step (default 0.4: ×1.4 and ÷1.4)")
    parser.add_argument("--min-step", type=float, default=0.05, help="stop below this step (default 0.05; > 0, ≤ --step)")
    sweep.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, sweep.SweepError) as exc:
        print(f"gain_search: error: {exc}", file=sys.stderr)
        return 2


def run(args) -> int:
    if args.budget < 1:
        raise ConfigError("--budget", "", f"expected at least 1, got {args.budget}")
    if not (math.isfinite(args.step) and args.step > 0.0):
        raise ConfigError("--step", "", f"expected a relative step > 0 (0.4: ×1.4 and ÷1.4), got {args.step:g}")
    if not (math.isfinite(args.min_step) and 0.0 < args.min_step <= args.step):
        raise ConfigError("--min-step", "", f"expected a step > 0 and at most --step ({args.step:g}), got {args.min_step:g}")
    sweep.check_arguments(args)
    controllers = matrix.controllers_config()
    fixed = _fixed(args.set, args.controller)
    gains = getattr(with_overrides(controllers, args.controller, fixed), args.controller) if fixed else \
        getattr(controllers, args.controller)
    points = _grid(args.grid, controllers, args.controller, fixed) if args.grid else None
    if points is not None and (args.gain or args.only):
        raise ConfigError("--grid", "", f"names the values it evaluates: {'--gain' if args.gain else '--only'} goes "
                          "with the compass search, not with it")
    ranges = _ranges(args.controller, gains, args.gain)
    if args.only:
        keep = args.only.split(",")
        unknown = [k for k in keep if k not in ranges]
        if unknown:
            raise ConfigError("--only", ",".join(unknown), f"not among the searched gains ({', '.join(ranges)})")
        ranges = {k: ranges[k] for k in keep}
    if (args.case or args.cases) and (args.filter is not None or args.matrix is not None):
        raise ConfigError("--case" if args.case else "--cases", "", f"runs the cases it names: "
                          f"{'--filter' if args.filter is not None else '--matrix'} goes with a matrix, not with it")
    parts = [p for p in (args.filter or "").split(",") if p]
    given = list(args.case) + (load_cases(args.cases) if args.cases else [])
    which = args.matrix or "paper"
    started = time.perf_counter()
    with sweep.Sweep(args.workers, args.scheduler) as pool:
        if given:
            names = matrix.check_cases(given)
        else:
            names = matrix.paper_names(parts) if which in ("paper", "both") else []
            if which in ("extended", "both"):
                names += [n for n in matrix.extended_matrix(pool)[0] if all(p in n for p in parts)]
        if not names:
            raise ConfigError("--filter", args.filter, "no scenario matches")
        log = lambda text: print(text, flush=True)   # noqa: E731
        if points is not None:
            best, best_cost, results, used = grid_search(pool, names, args.controller, fixed, points, log, args.objective)
        else:
            base = {k: float(getattr(gains, k)) for k in ranges}
            best, best_cost, results, used = search(pool, names, args.controller, base, fixed, ranges, args.budget,
                                                    args.step, args.min_step, log, args.objective)
        where = pool.where
    tuned = with_overrides(controllers, args.controller, {**fixed, **{k: repr(v) for k, v in best.items()}})
    section = dataclasses.asdict(getattr(tuned, args.controller))
    section = {k: list(v) if isinstance(v, tuple) else v for k, v in section.items()}
    misses = [r for r in results if matrix.per_case_misses(r.scenario, r)]
    measure = "worst RMS (mm)" if args.objective == "rms" else "cost"
    print(f"# gain_search.py --controller {args.controller}: {measure} {best_cost:.3f} over {len(names)} cases "
          f"({len(misses)} miss a target), {used} gain sets in {time.perf_counter() - started:.0f} s on {where}")
    if points is not None:
        axes = ("{}={}".format(k, ",".join(f"{v:g}" for v in values)) for k, values in _axes(points).items())
        print(f"# grid: {' '.join(axes)}")
    else:
        print(f"# searched: {', '.join(f'{k} in [{lo:g}, {hi:g}]' for k, (lo, hi) in ranges.items())}")
    print(yaml.safe_dump({args.controller: section}, sort_keys=False, allow_unicode=True), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
