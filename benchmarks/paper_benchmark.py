"""The paper's claim as a benchmark: ONE gain set per controller over the whole scenario matrix.

    .venv/bin/python benchmarks/paper_benchmark.py            # all 216 scenarios × 3 controllers
    .venv/bin/python benchmarks/paper_benchmark.py --filter fig5 --controllers fsmc --set fsmc.kf_nm=3.5
    .venv/bin/python benchmarks/paper_benchmark.py --matrix both         # + the extended matrix: issue 12's targets
    .venv/bin/python benchmarks/paper_benchmark.py --case 'path=rectangle,dt=7ms,speed=2.3,payload=1.7kg'
    .venv/bin/python benchmarks/paper_benchmark.py --draw 1000 --seed 2027   # held-out cases of the same ranges
    .venv/bin/python benchmarks/paper_benchmark.py --matrix extended --scheduler tcp://127.0.0.1:8786

Cases run as independent tasks through fivebar_rt/sweep.py: local processes (--workers, default the CPU
count) or a Dask cluster (--scheduler). Writes docs/paper-benchmark.md (--matrix paper) or
docs/extended-benchmark.md (--matrix both), with plots in docs/img/, only from the run those docs describe:
the whole matrix, ctc, smc and fsmc, the shipped gains (no --filter, --case, --set or fewer --controllers, not
--matrix extended alone; another run says in one line that it writes nothing). --save keeps a run with how it was made (matrix,
controllers, filter or cases, overrides) as JSON; --load judges it again, taking those from the file (and refuses
--save, --workers and --scheduler: nothing runs; and a pickle, which older versions wrote: loading one can run code).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import extended_doc
import numpy as np

from fivebar_rt import matrix, sweep
from fivebar_rt.config import CONFIG_DIR, ConfigError
from fivebar_rt.control.build import CONTROLLER_NAMES, load_controllers, parse_override
from fivebar_rt.extended import load_cases
from fivebar_rt.model import load_robot_config
from fivebar_rt.replay import TrackingMetrics, plot_run
from fivebar_rt.scenario import load_scenario, named_scenario, scenario_names
from fivebar_rt.simulate import simulate

DOCS = Path(__file__).resolve().parent.parent / "docs"
PLOTS = ("fig5-circle-mismatch", "fig6-lemniscate-2x-dt5-mismatch-payload", "fig4-line-2x-mismatch")
DEFAULT_MATRIX, DEFAULT_CONTROLLERS = "paper", "ctc,smc,fsmc"
# a --save file: a JSON object with this "format" (JSON, not a pickle: loading a pickle can run any code in it)
SAVE_FORMAT = "fivebar_rt paper_benchmark results, format 3"
SAVE_KEYS = ("made", "labels", "done", "names", "left_out", "wall", "where", "load")


def _overrides(pairs, controllers):
    """--set CTL.KEY=VALUE, CTL one of --controllers: {CTL: {KEY: VALUE}}."""
    by_controller = {}
    for pair in pairs:
        name, gain, value = parse_override(pair, "CTL.KEY=VALUE, e.g. --set fsmc.kf_nm=3.5")
        if name is None:
            raise sweep.SweepError(f"--set {pair!r}: expected CTL.KEY=VALUE with CTL the controller "
                                   f"({', '.join(CONTROLLER_NAMES)}), e.g. --set fsmc.{gain}={value}")
        if name not in controllers:
            raise sweep.SweepError(f"--set {pair!r}: {name} is not among --controllers ({','.join(controllers)}): "
                                   "the override would go unused")
        by_controller.setdefault(name, {})[gain] = value
    return by_controller


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise ConfigError("--controllers", repr(text), f"expected a comma-separated list of {', '.join(CONTROLLER_NAMES)}")
    for c in names:
        if c not in CONTROLLER_NAMES:
            raise ConfigError("--controllers", c, f"unknown controller (expected one of: {', '.join(CONTROLLER_NAMES)})")
    if len(set(names)) != len(names):
        raise ConfigError("--controllers", text, "a controller is named twice")
    return names


def _median(values) -> float:
    return float(np.median(values)) if len(values) else math.nan


def is_offset(name):
    return not name.startswith("fig4")


def check_targets(results, torque_limit):
    """The issue's FSMC targets, each as (description, passed, detail)."""
    fsmc = {s: m for (s, c), m in results.items() if c == "fsmc"}
    smc = {s: m for (s, c), m in results.items() if c == "smc"}
    checks = []
    failed = [s for s, m in fsmc.items() if m is None or not math.isfinite(m.time_to_1mm_s)]
    checks.append(("every case converges (within 1 mm and stays)", not failed, f"{len(fsmc) - len(failed)}/{len(fsmc)}"))
    base = [m.converged_rms_mm for s, m in fsmc.items() if m and s.endswith("-mismatch") and "-2x" not in s and "-dt" not in s]
    checks.append(("converged RMS ≤ 0.2 mm, base speed, mismatched plant, 1 ms",
                   bool(base) and max(base) <= 0.2, f"worst {max(base, default=math.nan):.3f} mm"))
    rms = [m.converged_rms_mm for m in fsmc.values() if m]
    checks.append(("converged RMS ≤ 1 mm in every case", len(rms) == len(fsmc) and max(rms) <= 1.0,
                   f"worst {max(rms, default=math.nan):.3f} mm"))
    reach = [m.time_to_1mm_s for s, m in fsmc.items() if m and is_offset(s)]
    checks.append(("13 cm off the path → within 1 mm in ≤ 0.6 s", bool(reach) and max(reach) <= 0.6,
                   f"worst {max(reach, default=math.nan):.3f} s"))
    peak = [m.peak_torque_nm for m in fsmc.values() if m]
    checks.append((f"torque within the configured limit ({torque_limit} N·m)",
                   bool(peak) and max(peak) <= torque_limit + 1e-9, f"max {max(peak, default=math.nan):.3f} N·m"))
    ratios = [fsmc[s].chattering_nm_per_s / smc[s].chattering_nm_per_s
              for s in fsmc if fsmc[s] and smc.get(s) and smc[s].chattering_nm_per_s > 0]
    if ratios:
        checks.append(("chattering (torque total variation) no worse than SMC's",
                       float(np.median(ratios)) <= 1.0,
                       f"FSMC/SMC median {np.median(ratios):.2f}, worst {max(ratios):.2f}"))
    return checks


def summarise(results, controllers):
    rows = []
    for c in controllers:
        ms = {s: m for (s, cc), m in results.items() if cc == c}
        ok = [m for m in ms.values() if m and math.isfinite(m.time_to_1mm_s)]
        rms = [m.converged_rms_mm for m in ms.values() if m]
        reach = [m.time_to_1mm_s for s, m in ms.items() if m and is_offset(s)]
        chat = [m.chattering_nm_per_s for m in ms.values() if m]
        sat = [m.saturated_pct for m in ms.values() if m]
        rows.append(f"| {c} | {len(ok)}/{len(ms)} | {_median(rms):.3f} | {max(rms, default=math.nan):.3f} | "
                    f"{_median(reach):.3f} | {max(reach, default=math.nan):.3f} | {_median(chat):.1f} | "
                    f"{_median(sat):.2f} |")
    return ["| controller | converged | median RMS (mm) | worst RMS (mm) | median time to 1 mm (s) | "
            "worst time to 1 mm (s) | median torque TV (N·m/s) | median % saturated |",
            "|---|---|---|---|---|---|---|---|", *rows]


def shortfalls(results, controller):
    """Where a controller misses the FSMC targets with its single gain set."""
    out = []
    for (s, c), m in sorted(results.items()):
        if c != controller:
            continue
        if m is None:
            out.append(f"{s}: diverged")
        elif not math.isfinite(m.time_to_1mm_s):
            out.append(f"{s}: never stays within 1 mm (RMS {m.converged_rms_mm:.3f} mm)")
        elif m.converged_rms_mm > 1.0:
            out.append(f"{s}: RMS {m.converged_rms_mm:.3f} mm > 1 mm")
        elif is_offset(s) and m.time_to_1mm_s > 0.6:
            out.append(f"{s}: {m.time_to_1mm_s:.3f} s to within 1 mm > 0.6 s")
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matrix", choices=("paper", "extended", "both"), default=None,
                        help="the paper's 216 scenarios (the default), the extended matrix (fivebar_rt/extended.py), "
                             "or both")
    parser.add_argument("--filter", default=None, help="only scenarios whose name contains all these comma-separated parts")
    parser.add_argument("--case", action="append", default=[], metavar="KEY=VALUE,...",
                        help="run this extended case (any in the ranges, e.g. 'dt=7ms,speed=2.3,payload=1.7kg'); repeatable")
    parser.add_argument("--cases", metavar="FILE.yaml", help="run the extended cases listed in this YAML file")
    parser.add_argument("--draw", type=int, metavar="N",
                        help="run the cases of N drawn afresh from the extended ranges (extended.sample(N, --seed)) "
                             "that the workspace and motors allow: a held-out check beside the public matrix")
    parser.add_argument("--seed", type=int, metavar="S", help="the seed of --draw (a seed of one's own)")
    parser.add_argument("--controllers", default=None, help=f"comma-separated (default {DEFAULT_CONTROLLERS})")
    parser.add_argument("--set", action="append", default=[], metavar="CTL.KEY=VALUE",
                        help="gain override of a controller among --controllers, e.g. fsmc.kf_nm=3.5; repeatable")
    sweep.add_arguments(parser)
    parser.add_argument("--jobs", type=int, help="the same as --workers (kept for old scripts)")
    parser.add_argument("--no-write", action="store_true", help="print only; don't write docs/")
    parser.add_argument("--save", metavar="FILE.json",
                        help="keep the run's results and how it was made here (for --load); its directory is "
                             "checked before the run")
    parser.add_argument("--load", metavar="FILE.json",
                        help="judge the results --save kept, no run: matrix, controllers, filter or cases and --set "
                             "come from the file (given too, they must agree with it; not with --workers or "
                             "--scheduler)")
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, sweep.SweepError) as exc:
        print(f"paper_benchmark: error: {exc}", file=sys.stderr)
        return 2


def _workers(args) -> int | None:
    sweep.check_arguments(args)
    sweep.check_workers(args.jobs, "--jobs")
    if args.workers is not None and args.jobs is not None and args.workers != args.jobs:
        raise sweep.SweepError(f"--jobs {args.jobs} and --workers {args.workers}: give one (--jobs is --workers)")
    return args.workers if args.workers is not None else args.jobs


def _check_save(path: str) -> None:
    """Refuse a --save the run could not write, before the run: a directory, a missing or unwritable folder."""
    target = Path(path)
    if not path or target.is_dir():
        raise ConfigError("--save", repr(path), "expected a file name (FILE.json), not a directory")
    folder = target.parent
    if not folder.is_dir():
        raise ConfigError("--save", path, f"its directory {folder} " +
                          ("is not a directory" if folder.exists() else "does not exist"))
    try:        # what the save will do, tried now: a temporary file in the same directory
        fd, probe = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError("--save", path, f"its directory {folder} is not writable ({exc.strerror or exc})") from None
    if target.exists() and not os.access(target, os.W_OK):
        raise ConfigError("--save", path, "exists and is not writable")


def _save(path: str, record: dict) -> None:
    """Written whole or not at all: a temporary file in the same directory, renamed over `path`."""
    target = Path(path)
    fd, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(_as_json(record), f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)     # as open() would have made it (mkstemp's is 0600)
        os.replace(temporary, target)
    except BaseException:
        try:
            os.unlink(temporary)
        except OSError:
            pass
        raise


def _as_json(record: dict) -> dict:
    """A --save record in JSON's types (inf and nan as JSON's Infinity and NaN, which json reads back)."""
    return {**record, "labels": {label: list(law) for label, law in record["labels"].items()},
            "done": [dataclasses.asdict(r) for r in record["done"]],
            "left_out": [dataclasses.asdict(s) for s in record["left_out"]]}


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _from_json(data: dict):
    """The record of a --save file's object, its parts checked and made again; None if any has the wrong type."""
    fields = {f.name for f in dataclasses.fields(TrackingMetrics)}

    def result(r):
        if not (isinstance(r, dict) and set(r) == {f.name for f in dataclasses.fields(matrix.CaseResult)}
                and isinstance(r["scenario"], str) and isinstance(r["label"], str) and isinstance(r["error"], str)
                and (r["clipped_after_pct"] is None or _number(r["clipped_after_pct"])) and _number(r["realtime"])):
            return None
        m = r["metrics"]
        if m is not None and not (isinstance(m, dict) and set(m) == fields and all(_number(v) for v in m.values())):
            return None
        return matrix.CaseResult(**{**r, "metrics": None if m is None else TrackingMetrics(**m)})

    def screened(s):
        ok = (isinstance(s, dict) and set(s) == {f.name for f in dataclasses.fields(matrix.Screened)}
              and isinstance(s["name"], str)
              and isinstance(s["reason"], str) and _number(s["peak_nm"]))
        return matrix.Screened(**s) if ok else None
    labels, done, left_out = data["labels"], data["done"], data["left_out"]
    if not (isinstance(labels, dict) and all(isinstance(v, list) and len(v) == 2 and isinstance(v[0], str)
                                             and isinstance(v[1], dict) for v in labels.values())
            and isinstance(done, list) and isinstance(left_out, list)):
        return None
    done, left_out = [result(r) for r in done], [screened(s) for s in left_out]
    if None in done or None in left_out:
        return None
    return {**data, "labels": {label: tuple(law) for label, law in labels.items()}, "done": done, "left_out": left_out}


def _load(path: str) -> dict:
    """A --save file, checked whole: anything else is one ConfigError naming --load and the file."""
    expected = "expected a FILE.json written by --save"
    if not path:
        raise ConfigError("--load", "''", expected)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except IsADirectoryError:
        raise ConfigError("--load", path, f"is a directory: {expected}") from None
    except FileNotFoundError:
        raise ConfigError("--load", path, "no such file") from None
    except OSError as exc:
        raise ConfigError("--load", path, f"cannot read it ({exc.strerror or exc})") from None
    if raw[:1] == b"\x80":     # every pickle protocol from 2 on starts so
        raise ConfigError("--load", path, "is a pickle (an older --save): not read, as loading a pickle can run any "
                                          "code in it; run again with --save to get a FILE.json")
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:   # truncated, corrupt, not JSON
        raise ConfigError("--load", path, f"not a results file written by --save (unreadable: "
                                          f"{type(exc).__name__}: {str(exc)[:80]})") from None
    if not (isinstance(data, dict) and data.get("format") == SAVE_FORMAT and all(k in data for k in SAVE_KEYS)):
        raise ConfigError("--load", path, f"not a results file written by --save (a JSON {type(data).__name__} "
                                          "of another shape)")
    data = _from_json(data)
    ok = (data is not None and isinstance(data["names"], list) and all(isinstance(n, str) for n in data["names"])
          and isinstance(data["wall"], (int, float)) and isinstance(data["where"], str)
          and isinstance(data["load"], (int, float)) and isinstance(data["made"], dict))
    if ok:
        made = data["made"]
        ok = set(made) >= {"matrix", "controllers", "filter", "cases", "overrides"} \
            and made["matrix"] in ("paper", "extended", "both") \
            and isinstance(made["controllers"], list) and set(made["controllers"]) <= set(CONTROLLER_NAMES) \
            and isinstance(made["filter"], list) and all(isinstance(p, str) for p in made["filter"]) \
            and (made["cases"] is None or isinstance(made["cases"], list)) \
            and isinstance(made["overrides"], dict) and all(isinstance(v, dict) for v in made["overrides"].values())
    if not ok:
        raise ConfigError("--load", path, "not a results file written by --save (its parts have the wrong types)")
    return data


def _made(args, controllers, parts, overrides, names) -> dict:
    """How a run was made, as a --save file records it."""
    given = bool(args.case or args.cases or args.draw)
    return {"matrix": args.matrix or DEFAULT_MATRIX, "controllers": controllers, "filter": parts,
            "cases": names if given else None, "overrides": overrides}


def _from_file(args, data: dict):
    """(controllers, parts, overrides, given, matrix, labels) of a loaded run: from its record, any of them
    also given on the command line checked against it."""
    path, made = args.load, data["made"]

    def differs(flag, given_here, recorded):
        raise ConfigError("--load", path, f"was made with {flag} {recorded}, not {given_here} as given here "
                                          f"(leave {flag} out to take the file's)")
    recorded = ",".join(made["controllers"])
    if args.controllers is not None and set(_controllers(args.controllers)) != set(made["controllers"]):
        differs("--controllers", args.controllers, recorded)
    if args.matrix is not None and args.matrix != made["matrix"]:
        differs("--matrix", args.matrix, made["matrix"])
    if args.filter is not None and [p for p in args.filter.split(",") if p] != made["filter"]:
        differs("--filter", repr(args.filter), repr(",".join(made["filter"])))
    if args.set and _overrides(args.set, made["controllers"]) != made["overrides"]:
        shown = " ".join(f"{c}.{k}={v}" for c, kv in made["overrides"].items() for k, v in kv.items()) or "none"
        differs("--set", " ".join(args.set), shown)
    if args.case or args.cases:
        source = "--cases" if args.cases and not args.case else "--case"
        names = matrix.check_cases(list(args.case) + (load_cases(args.cases) if args.cases else []), source)
        if names != made["cases"]:
            differs(source, ", ".join(names), ", ".join(made["cases"] or ["none (a matrix)"]))
    given = made["cases"] or []
    return made["controllers"], made["filter"], made["overrides"], given, made["matrix"], data["labels"]


def run(args) -> int:
    workers = _workers(args)
    if args.load is not None:
        if args.save is not None:
            raise ConfigError("--save", args.save, "not with --load: nothing runs, the loaded file is the record")
        for flag, value in (("--workers", args.workers), ("--jobs", args.jobs), ("--scheduler", args.scheduler)):
            if value is not None:
                raise ConfigError(flag, str(value), "not with --load: nothing runs, the loaded results are judged")
        for flag, value in (("--draw", args.draw), ("--seed", args.seed)):
            if value is not None:
                raise ConfigError(flag, str(value), "not with --load: the loaded file names the cases it ran")
        data = _load(args.load)
        controllers, parts, overrides, given, which, labels = _from_file(args, data)
        done, names = data["done"], data["names"]
        expected = {(n, label) for n in names for label in labels}
        if len(done) != len(expected) or {(r.scenario, r.label) for r in done} != expected:
            raise ConfigError("--load", args.load, f"its {len(done)} results are not its {len(names)} scenarios × "
                                                   f"{', '.join(labels)}")
        return judge(args, labels, done, names, data["left_out"], data["wall"], data["where"], data["load"], parts,
                     given, which, controllers, overrides)
    if (args.case or args.cases) and (args.filter is not None or args.matrix is not None):
        raise ConfigError("--case" if args.case else "--cases", "", f"runs the cases it names: "
                          f"{'--filter' if args.filter is not None else '--matrix'} goes with a matrix, not with it")
    _check_draw(args)
    controllers = _controllers(args.controllers if args.controllers is not None else DEFAULT_CONTROLLERS)
    which = args.matrix or DEFAULT_MATRIX
    parts = [p for p in (args.filter or "").split(",") if p]
    overrides = _overrides(args.set, controllers)
    given = list(args.case) + (load_cases(args.cases) if args.cases else [])
    extended = which != "paper" or bool(given) or args.draw is not None
    labels = matrix.labels_for(controllers, overrides, paper_fsmc=extended and "fsmc" in controllers)
    if args.save is not None:
        _check_save(args.save)
    load = os.getloadavg()[0]
    with sweep.Sweep(workers, args.scheduler) as pool:
        left_out: list = []
        if given:
            names = matrix.check_cases(given, "--cases" if args.cases and not args.case else "--case")
        elif args.draw is not None:
            names, left_out = matrix.drawn(pool, args.draw, args.seed)
            if not names:
                raise ConfigError("--draw", str(args.draw), f"none of the cases drawn with --seed {args.seed} is "
                                                            "runnable (all left out by the workspace or the motors)")
            given = names
        else:
            names = matrix.paper_names(parts) if which in ("paper", "both") else []
            if which in ("extended", "both"):
                kept, left_out = matrix.extended_matrix(pool)
                names += [n for n in kept if all(p in n for p in parts)]
            if not names:
                raise ConfigError("--filter", args.filter, "no scenario matches")
        jobs = matrix.tasks(names, labels)
        started = time.perf_counter()
        done = pool.map(matrix.run_task, jobs, desc=f"{len(names)} scenarios × {len(labels)}")
        wall, where = time.perf_counter() - started, pool.where
    unsaved = None
    if args.save is not None:
        record = {"format": SAVE_FORMAT, "made": _made(args, controllers, parts, overrides, names), "labels": labels,
                  "done": done, "names": names, "left_out": left_out, "wall": wall, "where": where, "load": load}
        try:
            _save(args.save, record)
        except (OSError, TypeError, ValueError) as exc:
            unsaved = ConfigError("--save", args.save, f"could not write it ({getattr(exc, 'strerror', None) or exc}): "
                                                       "the results printed above are not kept")
    code = judge(args, labels, done, names, left_out, wall, where, load, parts, given, which, controllers, overrides)
    if unsaved is not None:
        raise unsaved
    if args.save is not None:
        print(f"saved to {args.save} (--load {args.save} judges it again)")
    return code


MAX_DRAW = 100_000   # cases: a typo of a few digits is refused, not screened for hours


def _check_draw(args) -> None:
    """--draw N and --seed S go together, and with no other choice of cases."""
    if args.draw is None and args.seed is None:
        return
    if args.seed is None or args.draw is None:
        flag, value, other = ("--draw", args.draw, "--seed S") if args.seed is None else ("--seed", args.seed, "--draw N")
        raise ConfigError(flag, str(value), f"goes with {other} (N cases drawn with seed S)")
    if not 1 <= args.draw <= MAX_DRAW:
        raise ConfigError("--draw", str(args.draw), f"expected a number of cases from 1 to {MAX_DRAW}")
    if args.seed < 0:
        raise ConfigError("--seed", str(args.seed), "expected a non-negative integer")
    for flag, value in (("--case", args.case or None), ("--cases", args.cases), ("--matrix", args.matrix),
                        ("--filter", args.filter)):
        if value is not None:   # (an empty --filter too: it goes with a matrix, as with --case)
            raise ConfigError("--draw", str(args.draw), f"runs the cases it draws: not with {flag}")


def _not_the_doc(which, controllers, parts, overrides, given, names) -> str | None:
    """Why this run is not the one docs/*.md describes (None: it is): the whole matrix, ctc, smc and fsmc,
    the shipped gains."""
    if given:
        return "a run of --case, --cases or --draw, not a matrix"
    why = []
    if parts:
        why.append(f"--filter {','.join(parts)}")
    if set(controllers) != set(CONTROLLER_NAMES):
        why.append(f"--controllers {','.join(controllers)}")
    if any(overrides.values()):
        why.append("--set " + " ".join(f"{c}.{k}={v}" for c, kv in overrides.items() for k, v in kv.items()))
    if not parts and which in ("paper", "both") and not set(scenario_names()) <= set(names):
        why.append("not every paper scenario")
    if which == "extended":   # docs/extended-benchmark.md describes both matrices (567 cases)
        why.append("--matrix extended (the doc is of --matrix both)")
    return ", ".join(why) or None


def judge(args, labels, done, names, left_out, wall, where, load, parts, given, which, controllers, overrides) -> int:
    extended = which != "paper" or bool(given)
    results = {(r.scenario, r.label): r for r in done}
    speeds = {c: [r.realtime for r in done if r.label == c and r.metrics and math.isfinite(r.realtime)
                  and load_scenario(r.scenario).dt_s == 0.001] for c in labels}
    doc = "docs/extended-benchmark.md" if extended else "docs/paper-benchmark.md"
    why_not = _not_the_doc(which, controllers, parts, overrides, given, names)
    write = not args.no_write and why_not is None
    if not args.no_write and why_not is not None:
        what = "the loaded run" if args.load is not None else "this run"
        note = f"not writing {doc}: {what} is not the one it describes ({why_not}), as with --no-write"

    if not extended:
        metrics = {k: r.metrics for k, r in results.items()}
        torque_limit = load_robot_config(CONFIG_DIR / "robot.yaml").motors.torque_limit_nm
        table = summarise(metrics, controllers)
        checks = check_targets(metrics, torque_limit) if {"fsmc", "smc"} <= set(controllers) else []
        print("\n".join(table))
        for text, ok, detail in checks:
            print(f"[{'PASS' if ok else 'FAIL'}] {text}: {detail}")
        for c in controllers:
            misses = shortfalls(metrics, c)
            print(f"{c}: {len(misses)} shortfalls" + "".join(f"\n    {m}" for m in misses[:8]))
        rates = ", ".join(f"{c} {np.median(v):.0f}×" for c, v in speeds.items() if v)
        print(f"{len(done)} runs in {wall:.0f} s on {where}; "
              + (f"1 ms runs at median {rates} real time per process" if rates else "no 1 ms runs"))
        if write:
            write_doc(metrics, controllers, table, checks, speeds, wall, where, load)
        elif not args.no_write:
            print(note)
        return 0

    checks = matrix.targets(results, names)
    extended_names = [n for n in names if "path=" in n]
    print("\n".join(matrix.summary(results, names, labels)))
    for text, ok, detail in checks:
        print(f"[{'n/a ' if ok is None else 'PASS' if ok else 'FAIL'}] {text}: {detail}")
    for label in labels:
        misses = [(n, matrix.per_case_misses(n, results[(n, label)])) for n in names]
        misses = [(n, m) for n, m in misses if m]
        print(f"{label}: misses a per-case target in {len(misses)} of {len(names)}"
              + "".join(f"\n    {n}: {'; '.join(m)}" for n, m in misses[:6]))
    print(f"{len(done)} runs ({len(extended_names)} extended, {len(names) - len(extended_names)} paper scenarios) "
          f"in {wall:.0f} s on {where}; {len(left_out)} candidates left out")
    if write:
        extended_doc.write(results, names, labels, checks, left_out, wall, where, load, which)
    elif not args.no_write:
        print(note)
    return 0


def _gain_text(value) -> str:
    """A gain as the YAML has it: numbers short, booleans and ranges (stable_rate_hz) as written."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return f"{value:g}"


def write_doc(results, controllers, table, checks, speeds, wall, where, load):
    img = DOCS / "img"
    img.mkdir(parents=True, exist_ok=True)
    robot = load_robot_config(CONFIG_DIR / "robot.yaml")
    gains = load_controllers(CONFIG_DIR / "controllers.yaml")
    for name in PLOTS:
        for c in controllers:
            run = simulate(robot, gains, named_scenario(name), c)
            plot_run(run.data, img / f"{name}.{c}.png", title=f"{name} — {c}")
    lines = [
        "# Paper benchmark: one gain set per controller over the whole scenario matrix",
        "",
        f"Generated {datetime.date.today()} on {platform.node()} ({os.cpu_count()} cores, Python "
        f"{platform.python_version()}) by",
        "",
        "    .venv/bin/python benchmarks/paper_benchmark.py",
        "",
        f"{len(results)} runs ({len(results) // len(controllers)} scenarios × {len(controllers)} controllers), "
        f"gains from `config/controllers.yaml`, {wall:.0f} s wall on {where}. Each run simulates "
        "4 s with the one-period torque delay, 17-bit encoder quantisation and velocity estimated from the "
        "quantised angles. Converged window: the second half of each run. Chattering: torque total variation "
        "per second over that window.",
        "",
        *table,
        "",
        "## The issue's FSMC targets",
        "",
        *[f"- {'PASS' if ok else 'FAIL'} — {text}: {detail}" for text, ok, detail in checks],
        "",
        "Offline simulation speed of these runs at 1 ms, real time per process, median (p10): "
        + ", ".join(f"{c} {np.median(v):.0f}× ({np.percentile(v, 10):.0f}×)" for c, v in speeds.items() if v)
        + f" (load average {load:.1f} when the runs began). The workers ({where}) share {os.cpu_count()} vCPUs "
        "with whatever else runs, so this is throughput under contention; the speed of one simulation on a core "
        "of its own is `benchmarks/bench_sim.py`'s (docs/performance.md, \"Offline simulation speed\").",
        "",
        "## The gain sets, and what the sweeps behind them showed",
        "",
        *[f"- {name}: " + ", ".join(f"{k} = {_gain_text(v)}" for k, v in dataclasses.asdict(getattr(gains, name)).items())
          for name in controllers],
        "",
        "Why the earlier gain set (λ = 40, disturbance observer at 4 Hz, no estimates) missed, from the "
        "error and torque traces of the worst cases:",
        "",
        "- Payload at 2× speed (lemniscate peaks of 2.3 mm, 3.6–3.9 s to stay within 1 mm): the 0.5 kg payload "
        "is ≈ 0.85 N·m the model does not know, varying with the path at 0.7–1.3 Hz; a 4 Hz low-pass of the "
        "residual lags it, and a boundary-layer gain that is stable at 5 ms cannot hold it under 1 mm. Fix: an "
        "adaptive payload mass (Slotine–Li, `payload_adaptation`): the payload torque is m·J(q_d)ᵀ·p̈_d, "
        "linear in m, so once m is learned it is fed forward with no lag. Worst payload RMS 1.15 → 0.27 mm. "
        "The regressor is on the reference pose and motion (desired compensation, tabulated with the path: "
        "≈ 1.6 µs less per cycle than with the Jacobian at the measured pose, which learned a better mass on "
        "the 13 cm approach: with the gains of 1d1133d the lemniscate at 2× with payload took 0.57 s instead of "
        "0.44 s; docs/model.md).",
        "- 13 cm off, the line (0.60 s): the disturbance observer slowed the approach (0.555 s without it), and "
        "with s = ė + λe the −Mλė term of T̂ brakes the robot to k/(Mλ) rad/s far from the path. Fix: the "
        "approach surface s = ė + v·tanh(λe/v) (`approach_speed_radps`; the paper's surface near the path), and "
        "the estimates freeze outside the boundary layer and while a clipped torque acts (the torque limit, not "
        "the model, then explains s: without the freeze the payload estimate overshot to 1.8 kg after an approach).",
        "- The 5 ms nominal cases limit-cycled (torque TV ≈ 88 N·m/s, 0.3 mm): the fuzzy surface's slope at s = 0 is "
        "1.44, so k_f/S = 1.52 was 2.2 N·m per rad/s there, with the observer's lagging difference of speeds in "
        "the loop. Without the observer and with λ = 30 they are gone (TV 4–6 N·m/s).",
        "- Without the observer the Coulomb friction of the mismatched plant (0.05 N·m) left 0.28 mm at base speed; "
        "an adaptive Coulomb term per motor (`friction_adaptation`, on the estimated speed, learning only on the "
        "path) brings it to 0.04 mm.",
        "- Chattering: FSMC and SMC share T̂ and the estimates; with SMC tuned for its own best on the same targets "
        "(λ = 30, k = 3.8, Φ = 1.9: all 216 pass) its torque TV is lower than FSMC's. At equal accuracy the fuzzy "
        "term is the noisier one: its small-signal slope is 1.44·k_f/S = 2.2 N·m per rad/s (SMC: k/Φ = 2.0), and "
        "its ṡ input adds the noise of a differenced s (a 10 Hz filter instead of 25 Hz took FSMC's median TV from "
        "8.4 to 7.9 N·m/s). With Ṡ = 1000 rad/s², that filter and the approach at 2 rad/s, larger S lowered it "
        "(S = 3.5: 6.7 N·m/s, below SMC) but then 9 cases (lemniscate at 2× with payload, 13 cm off) took 0.6–0.78 s "
        "to come within 1 mm. The gain set above (5cd4f2e) meets both: S = 3.0 (slope 1.5·k_f/S = 1.9 N·m per rad/s, "
        "below SMC's 2.0), Ṡ = 3000 rad/s², a 3 Hz ṡ filter, the approach at 3 rad/s and the payload estimate "
        "bounded at 1 kg (it overshot at the end of an approach).",
        "- Until issue 12, Ṡ ≤ 200 rad/s² amplified the noise of ṡ into torque (median TV ×1.8, and limit cycles at "
        "5 ms), so Ṡ stayed at 3000 rad/s² and |ṡ/Ṡ| under 1 % of its range: in effect the rule table's ṡ = 0 "
        "row. Since, `sdot_rate_scale` c normalises ṡ per axis by the reaching rate c·k_f/M_ii(q) (docs/fuzzy.md). "
        "With the estimate, the approach fit and the mass-scaled switching (docs/model.md), S = 2.5 and c = 4: "
        "with ṡ removed the worst approach here is 0.390 s instead of 0.402, the worst RMS 0.103 mm instead of "
        "0.095, and the torque variation 15 % lower (FSMC/SMC median 1.27 above); over both matrices ṡ does not "
        "pay at issue 12's limits (docs/fuzzy.md).",
        "- Payload up to 2 kg (issue 12 §3): the bound is 2.5 kg, and the payload estimate takes a normalised "
        "gradient step γ·dt·sᵀY/(1 + |Y|²/Y₀²) (γ = 150, Y₀ = 1 N·m/kg: the plain γ = 50's rate on the 2× paths, "
        "3× it on slow ones) and learns only on the path (docs/model.md).",
        "",
    ]
    for c in controllers:
        misses = shortfalls(results, c)
        groups = {"with payload and 2× speed": lambda m: "-payload" in m and "-2x" in m,
                  "with payload, base speed": lambda m: "-payload" in m and "-2x" not in m,
                  "2× speed, no payload": lambda m: "-payload" not in m and "-2x" in m,
                  "base speed, no payload": lambda m: "-payload" not in m and "-2x" not in m}
        counts = ", ".join(f"{sum(1 for m in misses if test(m.split(':')[0]))} {label}"
                           for label, test in groups.items())
        lines += [f"## Where {c} falls short ({len(misses)} of {len(results) // len(controllers)}: {counts})", ""]
        lines += [f"- {m}" for m in misses] or ["- nowhere"]
        lines.append("")
    lines += ["## Plots", ""]
    for name in PLOTS:
        for c in controllers:
            lines.append(f"![{name} {c}](img/{name}.{c}.png)")
        lines.append("")
    lines += ["## Every case", "", "| scenario | " + " | ".join(f"{c} RMS (mm) | {c} t→1 mm (s) | {c} TV" for c in controllers) + " |",
              "|---|" + "---|---|---|" * len(controllers)]
    for s in scenario_names():
        cells = []
        for c in controllers:
            m = results.get((s, c))
            cells += (["diverged", "", ""] if m is None else
                      [f"{m.converged_rms_mm:.3f}", f"{m.time_to_1mm_s:.3f}", f"{m.chattering_nm_per_s:.1f}"])
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    (DOCS / "paper-benchmark.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {DOCS / 'paper-benchmark.md'}")


if __name__ == "__main__":
    sys.exit(main())
