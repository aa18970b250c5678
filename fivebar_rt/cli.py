"""`fivebar-rt` subcommands. User mistakes end in one line on stderr and exit 2."""
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from . import console
from .config import CONFIG_DIR, ConfigError

# safety.FaultClass.USAGE; not imported here so that `status`, `stop` and `estop` start without the model
# (tests/test_operator.py holds the two equal)
EXIT_USAGE = 2
EXIT_FAILED = 1       # the command ran and the answer is no: not reproduced, unreachable daemon, diverged
EXIT_BROKEN_PIPE = 141      # 128 + SIGPIPE: what the shell shows for a tool whose reader went away


class OneLineParser(argparse.ArgumentParser):
    """Usage mistakes as one line (the full usage is a --help away)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class UserError(Exception):
    """A mistake in what the user asked for: one line, no traceback."""


def _need_plot(args) -> None:
    """--plot: matplotlib (the `plot` extra) is checked before any work, not after it."""
    if getattr(args, "plot", None):
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise UserError("--plot needs matplotlib, which is not installed: pip install 'fivebar_rt[plot]'") from None


def _output_file(flag: str, text: str, *, log: bool = False) -> Path:
    """An output file named on the command line, checked before any work: no directory, in a directory
    that exists, and it can be opened for writing (tried: a new file is removed again). A log must not
    exist (the log writer never overwrites); a figure or a CSV may replace a file, never an MCAP log.
    A problem is a UserError naming `flag`."""
    import os

    target = Path(text)
    if target.is_dir():
        raise UserError(f"{flag} {text}: is a directory: expected a file name in it")
    if text.endswith(("/", os.sep)):
        raise UserError(f"{flag} {text}: ends in {text[-1]}, a directory's name: expected a file name")
    parent = target.parent
    if not parent.is_dir():
        raise UserError(f"{flag} {text}: directory {parent} " + ("is not a directory" if parent.exists()
                                                                 else "does not exist"))
    if log:
        from .log.sink import part_path
        for p in (target, part_path(target, 1)):       # the log writer's own refusal, before the work
            if p.exists():
                raise UserError(f"{flag} {p}: file exists; a log is never overwritten: choose another path or "
                                "move the old run away")
    elif target.exists():
        if not target.is_file():
            raise UserError(f"{flag} {text}: not a regular file: expected a file to write")
        with open(target, "rb") as f:
            if f.read(5) == b"\x89MCAP":
                raise UserError(f"{flag} {text}: is an MCAP log: not overwriting what was recorded")
    existed = target.exists()
    try:                    # the one true test of "can be written": open it (a new file is removed again)
        with open(target, "ab" if existed else "xb"):
            pass
        if not existed:
            target.unlink()
    except OSError as exc:
        raise UserError(f"{flag} {text}: cannot write the file ({exc.strerror or exc})") from None
    return target


@contextlib.contextmanager
def _writing(flag: str, target: Path):
    """A write that fails after the work (disk full, ...): one line naming the flag, not a traceback."""
    try:
        yield
    except OSError as exc:
        raise UserError(f"{flag} {target}: cannot write the file ({exc.strerror or exc})") from None


def _plot_file(text: str, flag: str = "--plot") -> Path:
    """A --plot target: a format matplotlib writes (no suffix: .png, the file written says so)."""
    from matplotlib.figure import Figure

    target = _output_file(flag, text)
    formats = Figure().canvas.get_supported_filetypes()
    suffix = target.suffix[1:].lower()
    if not suffix:
        return _output_file(flag, str(target.with_name(target.name + ".png")))
    if suffix not in formats:
        raise UserError(f"{flag} {text}: unsupported format .{suffix}: expected a file name ending in one of "
                        f"{', '.join('.' + f for f in sorted(formats))}")
    return target


def _progress(label: str):
    """A one-line progress indicator on stderr, only when stderr is a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(fraction: float) -> None:
        sys.stderr.write(f"\r{label} {fraction * 100:5.1f} %")
        if fraction >= 1.0:
            sys.stderr.write("\r" + " " * (len(label) + 8) + "\r")
        sys.stderr.flush()
    return show


# --- simulate ------------------------------------------------------------------------------
def cmd_simulate(args) -> int:
    from .control.build import CONTROLLER_NAMES, load_controllers
    from .model import load_robot_config
    from .replay import metrics_table, plot_run, tracking_metrics
    from .scenario import load_scenario, scenario_names, shipped_scenarios
    from .simulate import simulate

    if args.list:
        print("\n".join(scenario_names() + shipped_scenarios()))
        return 0
    _need_plot(args)
    asked = CONTROLLER_NAMES if args.controller == "all" else (args.controller,)   # None: the file's default
    logs, plots = {}, {}            # every output checked before the simulation runs
    for name in asked:
        if args.log:
            logs[name] = _output_file("--log", args.log if len(asked) == 1 else
                                      str(Path(args.log).with_suffix(f".{name}.mcap")), log=True)
        if args.plot:
            plots[name] = _plot_file(args.plot if len(asked) == 1 else _per_run(args.plot, name))
    clash = {p.resolve() for p in logs.values()} & {p.resolve() for p in plots.values()}
    if clash:
        raise UserError(f"--log and --plot both name {clash.pop()}: the figure would replace the log")
    robot = load_robot_config(args.robot)
    model = load_robot_config(args.model) if args.model else None
    controllers = load_controllers(args.controllers)
    scenario = load_scenario(args.scenario)
    names = [name or controllers.default for name in asked]
    logs = {n or controllers.default: p for n, p in logs.items()}
    plots = {n or controllers.default: p for n, p in plots.items()}
    columns, runs = {}, {}
    for name in names:
        run = simulate(robot, controllers, scenario, name, progress=_progress(f"{scenario.name} {name}"),
                       model_config=model)
        runs[name], columns[name] = run, tracking_metrics(run.data)
    print(f"scenario {scenario.name}: {scenario.description or scenario.path.kind}; "
          f"dt = {scenario.dt_s * 1e3:g} ms, {scenario.duration_s:g} s simulated")
    print(metrics_table(columns))
    print("simulation speed: " + ", ".join(f"{n} {r.realtime_factor:.0f}× real time" for n, r in runs.items()))
    if logs:
        from .simulate import write_log
        for name, run in runs.items():
            write_log(run, model or robot, controllers, logs[name], plant_robot=robot if model else None)
            print(f"log written to {logs[name]}")
    for name, run in runs.items():
        if name in plots:
            with _writing("--plot", plots[name]):
                plot_run(run.data, plots[name], title=f"{scenario.name} — {name}")
            print(f"plot written to {plots[name]}")
    return 0


def _per_run(text: str, name: str) -> str:
    """`--controller all`: out.png -> out.ctc.png (the format asked kept; no suffix: .png)."""
    path = Path(text)
    return str(path.with_suffix(f".{name}{path.suffix or '.png'}"))


def add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="closed loop on the simulated robot, no bus; prints a metrics table")
    p.add_argument("--controller", choices=("ctc", "smc", "fsmc", "all"),
                   help="control law (default: the one config/controllers.yaml names)")
    p.add_argument("--scenario", default="fig5-circle", help="scenario name or YAML file (default: fig5-circle)")
    p.add_argument("--list", action="store_true", help="print the scenario names and exit")
    p.add_argument("--plot", metavar="PNG", help="write the paper-style figure here")
    p.add_argument("--log", metavar="MCAP", help="log every cycle to this MCAP file")
    p.add_argument("--robot", default=str(CONFIG_DIR / "robot.yaml"), help="robot YAML")
    p.add_argument("--controllers", default=str(CONFIG_DIR / "controllers.yaml"), help="controllers YAML")
    p.add_argument("--model", metavar="ROBOT.yaml",
                   help="the robot the controllers' model is, e.g. `identify --out`'s, with its friction "
                        "(default: --robot, the plant's nominal robot)")
    p.set_defaults(func=cmd_simulate)


# --- replay --------------------------------------------------------------------------------
def cmd_replay(args) -> int:
    """Exit 0; 1 (EXIT_FAILED) when --rerun does not reproduce the logged torques; 2 for bad input."""
    from .control.build import parse_override
    from .replay import (
        SUMMARY_FIELDS,
        load_log,
        plot_run,
        rerun,
        rerun_text,
        run_config,
        summarize,
        summary_text,
        tracking_data,
        tracking_mask,
        what_if_columns,
        what_if_table,
        write_csv,
    )

    if args.closed_loop and (args.plot or args.csv):   # it prints its metrics table only
        raise UserError(f"{'--plot' if args.plot else '--csv'} does not go with --closed-loop (it prints a table)")
    _need_plot(args)
    plot = _plot_file(args.plot) if args.plot else None       # before the log is read
    csv = _output_file("--csv", args.csv) if args.csv else None
    sets = [parse_override(text) for text in args.set or ()]
    names = list(dict.fromkeys(args.controller or ()))
    reading = _progress(f"reading {' '.join(map(str, args.files))}")   # the reader reports no progress:
    if reading is not None:                                              # a label, cleared when done
        reading(0.0)
    log = load_log(args.files, fields=None if args.csv else SUMMARY_FIELDS)
    if reading is not None:
        reading(1.0)
    if args.closed_loop:
        return _replay_closed_loop(args, log, sets, names)
    if args.model or args.plant:
        raise UserError("--model and --plant go with --closed-loop")
    config = run_config(log) if (args.rerun or names or sets) else None
    plans = []
    if config is not None:
        if sets and not names:
            names = [config.controller]         # --set alone: the logged controller with other gains
        for target, key, _ in sets:
            if target is not None and target not in names:
                raise UserError(f"--set {target}.{key}: {target} is not a what-if controller here "
                                f"(--controller given: {', '.join(args.controller or ()) or 'none'}; "
                                f"logged: {config.controller})")
        if names:
            from .control.build import with_overrides
            for name in names:
                overrides = {key: value for target, key, value in sets if target in (None, name)}
                with_overrides(config.controllers, name, overrides)   # an unknown key or bad value: exit 2 now
                plans.append((name, overrides))
    print(log.salvage)
    print(summary_text(summarize(log), args.events))
    code = 0
    results = []
    if config is not None:      # --rerun, --controller or --set
        if args.rerun:
            result = rerun(log, config, progress=_progress(f"re-run {config.controller}"))
            result.label = f"{config.controller} (re-run)"
            print(rerun_text(log, result, config))
            code = 0 if result.first_difference(log) is None else EXIT_FAILED
            results.append(result)
        if plans:
            for name, overrides in plans:
                label = name + "".join(f" {k}={v}" for k, v in overrides.items())
                results.append(rerun(log, config, name, overrides, progress=_progress(f"what-if {label}")))
            columns, window = what_if_columns(log, results)
            print(f"what-if, OPEN LOOP: the logged measurements (th2, th5) through each controller; its torques "
                  f"never acted on the robot, so this compares control effort on the same inputs, not closed-loop "
                  f"tracking ({window}):")
            print(what_if_table(columns))
    if plot is not None:
        mask = tracking_mask(log)
        if mask.sum() < 2:
            raise UserError(f"--plot: {log.paths[0]} has fewer than 2 tracking cycles: nothing to plot")
        title = f"{Path(log.paths[0]).name} — {log.metadata.get('fivebar_rt', {}).get('controller', '')}"
        with _writing("--plot", plot):
            plot_run(tracking_data(log, mask), plot, title=title)
        print(f"plot written to {plot}")
    if csv is not None:
        with _writing("--csv", csv):
            rows = write_csv(log, csv, progress=_progress("csv"))
        print(f"csv written to {csv} ({rows} rows, {len(log.fields)} fields)")
    return code


def add_replay(sub) -> None:
    p = sub.add_parser("replay", help="summary, re-run and what-if of a logged run (daemon or simulate MCAP)",
                       description="Summarise a log; --rerun checks the logged torques are reproduced (exit 1 if "
                                   "not); --controller/--set compare other controllers on the same logged inputs "
                                   "(open loop). See docs/replay.md.")
    p.add_argument("files", nargs="+", metavar="FILE.mcap",
                   help="one run: a log file (its rotated parts run.001.mcap, ... are joined) or its parts in order")
    p.add_argument("--rerun", action="store_true",
                   help="feed the logged measurements through the controller of the attached config; report max |Δτ|")
    p.add_argument("--controller", action="append", choices=("ctc", "smc", "fsmc"), metavar="NAME",
                   help="what-if: the same logged inputs through this controller (repeatable): ctc, smc, fsmc")
    p.add_argument("--set", action="append", metavar="[NAME.]KEY=VALUE",
                   help="what-if gain override (repeatable), e.g. k_nm=3 or smc.k_nm=3; alone: the logged controller")
    p.add_argument("--plot", metavar="PNG", help="the paper-style figure of the tracking phase")
    p.add_argument("--csv", metavar="CSV", help="every cycle field, header row, one row per cycle")
    p.add_argument("--events", type=_count, default=20, metavar="N",
                   help="events listed in the summary (default 20; 0: none, the count only)")
    p.add_argument("--closed-loop", action="store_true",
                   help="simulate each --controller (default: the logged one) on the plant identified from this log "
                        "(or --plant), from its initial state on its own reference; predicted beside logged tracking")
    p.add_argument("--model", metavar="ROBOT.yaml", help="--closed-loop: the controllers' model (default: the logged robot)")
    p.add_argument("--plant", metavar="ROBOT.yaml",
                   help="--closed-loop: the plant (default: `identify` of this log)")
    p.set_defaults(func=cmd_replay)


def _replay_closed_loop(args, log, sets, names) -> int:
    """`replay --closed-loop`: predicted tracking of each controller beside the logged one."""
    from .control.build import with_overrides
    from .identify import identify_logs, report_text
    from .model import load_robot_config
    from .replay import closed_loop, logged_closed_loop_metrics, metrics_table, run_config

    config = run_config(log)
    names = names or [config.controller]
    for target, key, _ in sets:
        if target is not None and target not in names:
            raise UserError(f"--set {target}.{key}: {target} is not a closed-loop controller here "
                            f"(controllers: {', '.join(names)})")
    plans = []
    for name in names:
        overrides = {key: value for target, key, value in sets if target in (None, name)}
        with_overrides(config.controllers, name, overrides)    # an unknown key or bad value: exit 2 now
        plans.append((name, overrides))
    model = load_robot_config(args.model) if args.model else None
    if args.plant:
        plant = load_robot_config(args.plant)
        print(f"plant: {args.plant}")
    else:
        result, plant = identify_logs([args.files[0]], prior=config.robot_config)
        print("plant: identified from the log")
        print(report_text(result, plant))
    columns = {"logged": logged_closed_loop_metrics(log)}
    for name, overrides in plans:
        label = name + "".join(f" {k}={v}" for k, v in overrides.items())
        r = closed_loop(log, config, plant, name, overrides, model, progress=_progress(f"closed loop {label}"))
        columns[f"{label} (sim)"] = r.metrics
        for note in r.notes:
            print(f"  note: {note}")
    print("closed-loop what-if: each controller simulated on the plant from the log's first state, on its "
          "reference (tracking phase, converged window = its second half):")
    print(metrics_table(columns))
    return 0


# --- identify ------------------------------------------------------------------------------
def cmd_identify(args) -> int:
    """Exit 0; 2 for bad input, including a log that does not excite the robot enough."""
    from .identify import identify_logs, report_text, write_robot_yaml
    from .model import load_robot_config

    prior = load_robot_config(args.robot) if args.robot else None
    baseline = load_robot_config(args.baseline) if args.baseline else None
    result, config = identify_logs(args.files, prior=prior, baseline=baseline)   # IdentificationError: a LogError
    print(report_text(result, config, baseline))
    if args.out:
        write_robot_yaml(config, args.out, result, args.files)
        print(f"robot written to {args.out} (use it as --robot/--model, or as the daemon config's robot:)")
    return 0


def add_identify(sub) -> None:
    p = sub.add_parser("identify", help="least-squares identification of the dynamics and friction from logged runs",
                       description="Base parameters of the linkage, viscous and Coulomb friction per motor (and with "
                                   "--baseline the tool payload) from logged motion; record it with "
                                   "`run --scenario excite`. See docs/identification.md.")
    p.add_argument("files", nargs="+", metavar="LOG.mcap", help="logged runs of the same robot (each file one run)")
    p.add_argument("--out", metavar="FILE.yaml", help="write the identified robot here (robot, motors, friction)")
    p.add_argument("--baseline", metavar="ROBOT.yaml",
                   help="the robot identified without its tool: the payload is what the mass at P gained since")
    p.add_argument("--robot", metavar="ROBOT.yaml",
                   help="geometry, motors and the unidentifiable split (default: the robot the log's config names)")
    p.set_defaults(func=cmd_identify)


# --- check-config --------------------------------------------------------------------------
def cmd_check_config(args) -> int:
    """Every file checked, one line each; exit 2 if any is bad. A daemon file gets `run`'s own rules."""
    from .config import load_yaml
    from .control.build import inert_options, load_controllers
    from .daemon_config import check_path, load_daemon_config
    from .fieldbus.profile import load_profile
    from .model import load_robot_config
    from .scenario import load_scenario
    from .trajectory import TrajectoryError

    def daemon(file):
        config = load_daemon_config(file)       # runs check_daemon_config, as `run` does
        try:
            check_path(config)
        except TrajectoryError as exc:          # `run` refuses it with exit 4 before the drives are touched
            raise ConfigError(file, "trajectory.path", str(exc)) from None
        return inert_options(config.controllers)

    def controllers(file) -> list[str]:
        return inert_options(load_controllers(file))

    def checked(load):
        """A loader whose config has nothing to note."""
        def check(file) -> list[str]:
            load(file)
            return []
        return check

    # (keys any of which marks the kind, kind, loader returning its notes): the first match decides, so
    # that a file missing one of its keys is told which.
    loaders = (
        ({"drive_profile", "bus", "axes", "loop", "trajectory", "safety"},
         "daemon, with its robot, controllers and drive profile", daemon),
        ({"robot", "motors"}, "robot", checked(load_robot_config)),
        ({"ctc", "smc", "fsmc", "estimator"}, "controllers", controllers),
        ({"paths", "figures", "modifiers", "offsets_m"}, "scenario matrix", checked(_check_scenario_matrix)),
        ({"eds", "pdo", "startup_sdo", "mode_of_operation"}, "drive profile", checked(load_profile)),
        ({"name", "path"}, "scenario", checked(load_scenario)),
        ({"sets", "rules"}, "fuzzy system", checked(_load_fuzzy)),
    )
    bad = 0
    for file in args.files:
        try:
            data = load_yaml(file)
            keys = set(data) if isinstance(data, dict) else set()
            for marks, kind, loader in loaders:
                if marks & keys:
                    notes = loader(file)
                    print(f"{file}: ok ({kind})")
                    for line in notes:   # accepted, but a switch that does nothing is told
                        print(f"{file}: note: {line}")
                    break
            else:
                raise ConfigError(file, "(top level)", "cannot tell the kind of config: expected the keys of a "
                                  "daemon (drive_profile, bus, axes), robot (robot, motors), controllers (ctc, smc, "
                                  "fsmc), scenario (name, path), scenario matrix (paths, figures, modifiers), "
                                  "drive profile (eds, pdo) or fuzzy (sets, rules) file")
        except ConfigError as exc:
            bad += 1
            print(f"fivebar-rt: error: {exc}", file=sys.stderr)
    return EXIT_USAGE if bad else 0


def _check_scenario_matrix(path):
    """Every scenario the matrix names builds (config/scenarios/paper.yaml)."""
    from .scenario import named_scenario, scenario_names
    for name in scenario_names(path):
        named_scenario(name, path)


def _load_fuzzy(path):
    from .control.fuzzy import FuzzySystem
    return FuzzySystem.from_yaml(path)


def add_check_config(sub) -> None:
    p = sub.add_parser("check-config", help="validate config files; one line per problem")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.set_defaults(func=cmd_check_config)


# --- run -----------------------------------------------------------------------------------
def cmd_run(args) -> int:
    import dataclasses

    from .control.build import CONTROLLER_NAMES, inert_options
    from .daemon_config import check_daemon_config, load_daemon_config
    from .fieldbus import override_bus
    from .loop import CONFIGURED, run
    from .scenario import load_scenario

    if args.controller and args.controller not in CONTROLLER_NAMES:
        raise UserError(f"--controller: expected one of {', '.join(CONTROLLER_NAMES)}, got {args.controller!r}")
    # '' is a scenario name like any other (simulate refuses it too), not "no scenario"
    scenario = load_scenario(args.scenario) if args.scenario is not None else None
    # The overrides go in first and the daemon's rules are checked once, on what will run: a file's
    # rate outside its law's range is no reason to refuse `--rate` inside it.
    file_config = load_daemon_config(args.config, check=False)   # checked below, after the overrides
    config, plant = file_config, None
    # what the command line changed, for messages: (its name as the loop rate or None, its name,
    # a hint, the config without that change)
    undo: list = []
    if args.bus:
        config = config.replace(bus=override_bus(config.bus, args.bus))
    if scenario is not None:
        path = scenario.path
        if path.ramp_s < file_config.trajectory.path.ramp_s:     # the daemon starts tracking at rest
            path = dataclasses.replace(path, ramp_s=file_config.trajectory.path.ramp_s)
        undo.append((None, f"the path of --scenario {scenario.name}", "",
                     lambda c: c.replace(trajectory=file_config.trajectory)))
        config = config.replace(trajectory=dataclasses.replace(config.trajectory, path=path))
        plant = scenario.plant
    rate = None
    if args.rate:
        rate = args.rate
        undo.append((f"--rate {rate:g} (loop.rate_hz)", f"--rate {rate:g}", "", None))
    elif scenario is not None:      # the scenario's control period, as simulate runs it
        rate = 1.0 / scenario.dt_s
        dt = f"dt = {scenario.dt_s * 1e3:g} ms"
        undo.append((f"--scenario {scenario.name}: {dt}, loop.rate_hz {rate:g}",
                     f"--scenario {scenario.name}'s {dt} as the loop rate", "; --rate HZ sets another rate", None))
    if rate is not None:
        undo[-1] = (*undo[-1][:3], lambda c: c.replace(loop=file_config.loop))
        config = config.replace(loop=dataclasses.replace(config.loop, rate_hz=rate))
    if args.controller:
        undo.append((None, f"--controller {args.controller}", "",
                     lambda c: c.replace(controller=file_config.controller)))
        config = config.replace(controller=args.controller)
    if args.live is not None:
        if not (args.log or config.log.path):
            raise UserError("--live: the logger process serves the live view: give --log FILE (or log.path)")
        config = config.replace(log=dataclasses.replace(config.log, live_port=args.live))
    try:
        check_daemon_config(config)     # run() checks again: the same rules, the same answer
    except ConfigError as exc:
        raise _blamed(exc, config, undo, check_daemon_config) from None
    if scenario is not None:
        console.err(_scenario_note(scenario, config, args))
    for line in inert_options(config.controllers):
        if line.startswith(f"{config.controller}."):   # the law that runs: the journal tells what does nothing
            console.err(f"fivebar-rt: note: {line}")
    outcome, summary = run(config, sim=args.sim, plant=plant, duration_s=args.duration,
                           log_path=args.log or config.log.path, socket_path=args.socket or CONFIGURED)
    console.out(summary)        # a closed stdout costs the summary line, never the run's exit code
    return outcome.exit_code


def _blamed(exc: ConfigError, config, undo, check) -> Exception:
    """The refusal of an overridden config, naming the command-line change it comes from (if one does).

    A change is to blame when the config without it does not fail the same way. A loop rate the command
    line set is named first (`--rate 50 (loop.rate_hz): expected ...`), any other change after the message.
    """
    for rate_name, label, hint, without in undo:
        if rate_name is not None and exc.key == "loop.rate_hz":     # the rate is the command line's
            return UserError(f"{rate_name}: {exc.expected}{hint}")
        try:
            check(without(config))
        except ConfigError as other:
            if str(other) == str(exc):
                continue                # fails the same way without it: not this change
        return UserError(f"{exc} (with {label}{hint})")
    return exc


def _scenario_note(scenario, config, args) -> str:
    """One line: what `run --scenario` took from the scenario, and what it did not."""
    path, asked = config.trajectory.path, scenario.path
    took = [f"its path ({path.kind}, speed {path.speed:g})"]
    kept = []
    if path.ramp_s > asked.ramp_s:
        kept.append(f"the config's ramp of {path.ramp_s:g} s (the scenario's {asked.ramp_s:g} s is shorter: "
                    "tracking starts at rest)")
    if args.rate:
        kept.append(f"--rate {args.rate:g} Hz (not the scenario's dt = {scenario.dt_s * 1e3:g} ms)")
    else:
        took.append(f"its dt = {scenario.dt_s * 1e3:g} ms as the loop rate ({config.loop.rate_hz:g} Hz)")
    not_taken = ["its start (the offline benchmark's; the daemon approaches the path's start itself)",
                 f"its duration ({scenario.duration_s:g} s: --duration sets the tracking time)"]
    if scenario.singularity_margin != config.trajectory.singularity_margin:
        not_taken.append(f"its singularity margin ({scenario.singularity_margin:g}: trajectory.singularity_margin "
                         f"{config.trajectory.singularity_margin:g} applies)")
    if args.sim:
        took.append("its plant")
    else:
        not_taken.append("its plant (simulated drives only)")
    text = f"fivebar-rt: scenario {scenario.name}: took {', '.join(took)}"
    if kept:
        text += f"; kept {', '.join(kept)}"
    return text + f"; not taken: {', '.join(not_taken)}"


def add_run(sub) -> None:
    p = sub.add_parser("run", help="the real-time daemon: drives over CANopen, one control cycle per period")
    p.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"), help="daemon YAML (default: %(default)s)")
    p.add_argument("--sim", action="store_true", help="against simulated CiA 402 drives in this process")
    p.add_argument("--bus", metavar="INTERFACE:CHANNEL", help="override the config's bus, e.g. socketcan:can0 (its bitrate is kept)")
    p.add_argument("--rate", type=_positive_float, metavar="HZ", help="control rate (default: the config's)")
    p.add_argument("--duration", type=_positive_float, metavar="S", help="tracking time, then stop (default: until SIGINT/SIGTERM)")
    p.add_argument("--scenario", metavar="NAME|FILE", help="take the path (and in --sim the plant) from a scenario")
    p.add_argument("--controller", metavar="NAME", help="ctc, smc or fsmc (default: the config's)")
    p.add_argument("--log", metavar="MCAP", help="log every cycle to this file (default: the config's log.path)")
    p.add_argument("--socket", metavar="PATH", help="operator socket (default: the config's operator.socket)")
    p.add_argument("--live", type=_port, metavar="PORT",
                   help="serve the live view for Foxglove on log.live_host:PORT (0: any free port; needs a log)")
    p.set_defaults(func=cmd_run)


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0..65535, got {text!r}")
    return port


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number ≥ 0, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


# --- operator: status, stop, estop (the running daemon's socket), calibrate ---------------
def _socket_path(args) -> str:
    from .daemon_config import load_operator_config
    from .ops.client import find_socket, socket_candidates

    configured = None if args.socket else load_operator_config(args.config).socket
    return find_socket(socket_candidates(configured, args.socket))


def _operator(fn):
    """Run a client command; a daemon that cannot be reached is one line and exit 1.

    A reader that went away (`status --json --follow | head -1`) ends the command quietly with exit 0:
    what was asked has been done (a stop is sent before anything is printed)."""
    def command(args) -> int:
        from .ops.client import OperatorError
        try:
            return fn(args)
        except OperatorError as exc:
            print(f"fivebar-rt: error: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except BrokenPipeError:
            import os
            # Python flushes stdout again at exit: point it at /dev/null so that flush cannot complain.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
            return 0
    return command


def _who(cmd: str) -> str:
    import getpass
    try:
        return f"fivebar-rt {cmd} by {getpass.getuser()}"
    except Exception:   # noqa: BLE001 - no user name in this environment
        return f"fivebar-rt {cmd}"


@_operator
def cmd_status(args) -> int:
    import json

    from .ops.client import OperatorError, follow, format_status, request

    path = _socket_path(args)
    if args.follow:
        return follow(path, interval_s=args.interval, count=args.count, as_json=args.json, timeout_s=args.timeout)
    reply = request(path, "status", args.timeout)
    if not reply.get("ok"):
        raise OperatorError(reply.get("error", "error reply"))
    print(json.dumps(reply, indent=2) if args.json else format_status(reply))
    return 0


@_operator
def cmd_stop(args) -> int:
    import json

    from .ops.client import OperatorError, request, wait_for_exit

    reply = request(_socket_path(args), args.command, args.timeout, by=_who(args.command))
    if not reply.get("ok"):
        raise OperatorError(reply.get("error", "error reply"))
    if args.json:
        print(json.dumps(reply))
    else:
        at = f" after cycle {reply['cycle']}" if reply.get("cycle") is not None else ""
        print(f"{args.command} accepted by the daemon (pid {reply.get('pid')}){at}: {reply.get('note', '')}")
    if args.wait:
        if not wait_for_exit(int(reply["pid"]), args.wait_timeout):
            raise OperatorError(f"daemon pid {reply['pid']} still running after {args.wait_timeout:g} s")
        if not args.json:
            print(f"daemon pid {reply['pid']} has exited")
    return 0


def _add_socket_options(p) -> None:
    p.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"),
                   help="daemon YAML whose operator.socket to use (default: %(default)s)")
    p.add_argument("--socket", metavar="PATH", help="the daemon's control socket (overrides the config)")
    p.add_argument("--timeout", type=_positive_float, default=1.0, metavar="S",
                   help="give up on an answer after S seconds (default: %(default)s)")


def add_status(sub) -> None:
    p = sub.add_parser("status", help="state, trajectory, cycles, overruns, timing, error and last fault of the "
                                      "running daemon")
    _add_socket_options(p)
    p.add_argument("--json", action="store_true", help="the daemon's reply as JSON (one line per refresh with --follow)")
    p.add_argument("--follow", action="store_true", help="a compact view refreshed until Ctrl-C")
    p.add_argument("--interval", type=_positive_float, default=0.25, metavar="S",
                   help="--follow refresh period (default: %(default)s s)")
    p.add_argument("--count", type=int, metavar="N", help="--follow: stop after N refreshes")
    p.set_defaults(func=cmd_status)


def add_stop(sub) -> None:
    for name, text in (("stop", "the normal safe stop of the running daemon (exit 0)"),
                       ("estop", "emergency stop: torque zero from the next cycle, then the safe stop (exit 14); "
                                 "not a safety function, see docs/operator.md")):
        p = sub.add_parser(name, help=text)
        _add_socket_options(p)
        p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
        p.add_argument("--wait", action="store_true", help="return only when the daemon process has exited")
        p.add_argument("--wait-timeout", type=_positive_float, default=10.0, metavar="S",
                       help="--wait at most S seconds (default: %(default)s)")
        p.set_defaults(func=cmd_stop)


def cmd_calibrate(args) -> int:
    from .daemon_config import check_daemon_config, load_daemon_config
    from .fieldbus import open_bus, override_bus
    from .ops.calibration import CalibrationError, calibrate_and_save, daemon_answering
    from .safety import FaultClass

    config = load_daemon_config(args.config, check=False)
    check_daemon_config(config, law=False)   # no control law runs: its stable rates do not apply
    if args.bus:
        config = config.replace(bus=override_bus(config.bus, args.bus))
    if not args.sim:
        problem = daemon_answering(config.operator.socket)
        if problem:
            raise UserError(problem)
    drives = None
    if args.sim:
        from .loop import simulated_drives
        bus, drives = simulated_drives(config, None, 1.0 / config.loop.rate_hz)
        source = "simulated drives"
    else:
        bus = open_bus(config.bus, config.source, "bus")
        source = str(dict(config.bus))
    try:
        calibrate_and_save(config, bus, source=source, simulated=args.sim, output=args.output)
    except CalibrationError as exc:
        print(f"fivebar-rt: error: {exc}", file=sys.stderr)
        return int(FaultClass.CALIBRATION)
    finally:
        if drives is not None:
            drives.close()
            drives.bus.shutdown()
        bus.shutdown()
    return 0


def add_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="record the encoder zero offsets with the robot held in the reference "
                                         "posture (drives booted and configured, never enabled)")
    p.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"), help="daemon YAML (default: %(default)s)")
    p.add_argument("--sim", action="store_true", help="against simulated drives in this process")
    p.add_argument("--bus", metavar="INTERFACE:CHANNEL", help="override the config's bus, e.g. socketcan:can0 (its bitrate is kept)")
    p.add_argument("--output", metavar="FILE", help="write here instead of the config's operator.calibration_file")
    p.set_defaults(func=cmd_calibrate)


# --- simdrive, bus-budget ------------------------------------------------------------------
def add_simdrive(sub) -> None:
    from .sim import simdrive
    p = sub.add_parser("simdrive", help="the simulated CiA 402 drives as their own process, on any python-can bus")
    simdrive.add_arguments(p)
    p.set_defaults(func=simdrive.run)


def cmd_bus_budget(args) -> int:
    from .daemon_config import check_daemon_config, load_daemon_config
    from .fieldbus import profile_budget

    config = load_daemon_config(args.config, check=False)
    check_daemon_config(config, law=False)   # a bus load at --rate, no control law: its stable rates do not apply
    rate = args.rate or config.loop.rate_hz
    bitrate = int(config.bus.get("bitrate", 1_000_000))
    p = config.profile
    print(f"{config.source}: {p.name}, RPDO {list(p.rpdo_layout.entries)} = {p.rpdo_layout.size} bytes, "
          f"TPDO {list(p.tpdo_layout.entries)} = {p.tpdo_layout.size} bytes, 2 axes, {bitrate} bit/s, {rate:g} Hz")
    print(profile_budget(p, 2, bitrate, rate).report())
    return 0


def add_bus_budget(sub) -> None:
    p = sub.add_parser("bus-budget", help="frames, bits and bus load of one cycle of the configured PDO layout")
    p.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"), help="daemon YAML (default: %(default)s)")
    p.add_argument("--rate", type=_positive_float, metavar="HZ", help="cycle rate (default: the config's)")
    p.set_defaults(func=cmd_bus_budget)


# --- config export ---------------------------------------------------------------------
def cmd_config_export(args) -> int:
    from .config_export import ExportError, export_config

    try:
        written = export_config(args.config, args.dir, force=args.force)
    except ExportError as exc:
        raise UserError(f"config export: {exc}") from None
    for path in written:
        print(f"wrote {path}")
    print(f"check it: fivebar-rt check-config {written[0]}; use it: fivebar-rt run --config {written[0]}")
    return 0


def add_config(sub) -> None:
    p = sub.add_parser("config", help="start a site config: `config export DIR`")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    e = actions.add_parser("export", help="write a self-contained copy of a daemon config (the shipped one by "
                                          "default) and the files it refers to into DIR")
    e.add_argument("dir", metavar="DIR", help="target directory (created if missing)")
    e.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"), help="daemon YAML to copy (default: %(default)s)")
    e.add_argument("--force", action="store_true", help="overwrite files that exist in DIR")
    e.set_defaults(func=cmd_config_export)


# --- entry point ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="fivebar-rt", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (add_simulate, add_run, add_calibrate, add_status, add_stop, add_simdrive, add_bus_budget, add_check_config, add_replay,
                add_identify, add_config):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .fieldbus import FieldbusError
    from .log import LogError
    from .safety import FaultClass
    from .simulate import SimulationDiverged
    from .trajectory import TrajectoryError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, UserError, TrajectoryError, LogError) as exc:
        console.err(f"fivebar-rt: error: {exc}")
        return EXIT_USAGE
    except FieldbusError as exc:
        console.err(f"fivebar-rt: error: {exc}")
        return int(FaultClass.SETUP)
    except SimulationDiverged as exc:
        console.err(f"fivebar-rt: {exc}")
        return EXIT_FAILED
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:     # `fivebar-rt simulate --list | head`: the reader has gone, end quietly
        console.silence(sys.stdout)
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
