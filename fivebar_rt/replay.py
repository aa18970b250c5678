"""Metrics and plots of a run (simulated or logged), and re-runs of a log.

All functions work on whole arrays (numpy): this is offline work, not the loop
-- except the re-run, which is the real control step, once per logged cycle.

    log = load_log(["run.mcap"])                 # rotated parts joined, salvage report in log.salvage
    print(summary_text(summarize(log)))
    config = run_config(log)                     # from the config.yaml attachment
    result = rerun(log, config)                  # the logged controller: max_difference(log) == 0.0
    whatif = rerun(log, config, "smc", {"k_nm": "3"})
    print(what_if_table(what_if_columns(log, [result, whatif])[0]))

See docs/replay.md.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .log import Flag, Log, LogError, Phase, log_parts, phase_of, read_log

if TYPE_CHECKING:   # annotations only: replay imports these lazily, per command
    from .control.build import ControllersConfig
    from .control.fuzzy import FuzzySystem
    from .model.params import RobotConfig
    from .trajectory import PathConfig

CONVERGED_TOL_M = 1e-3   # "within 1 mm and stays"


@dataclass(frozen=True)
class TrackingMetrics:
    converged_rms_mm: float     # RMS task-space error over the converged window
    converged_max_mm: float
    time_to_1mm_s: float        # s from the first sample until the error stays ≤ 1 mm (inf: never)
    peak_torque_nm: float
    chattering_nm_per_s: float  # torque total variation per second over the converged window
    saturated_pct: float        # % of cycles with either torque at its limit
    converged_from_s: float

    ROWS = (("converged RMS error", "converged_rms_mm", "mm", "{:.4f}"),
            ("converged max error", "converged_max_mm", "mm", "{:.4f}"),
            ("time to within 1 mm and stay", "time_to_1mm_s", "s", "{:.3f}"),
            ("peak torque", "peak_torque_nm", "N·m", "{:.3f}"),
            ("torque total variation", "chattering_nm_per_s", "N·m/s", "{:.2f}"),
            ("cycles saturated", "saturated_pct", "%", "{:.2f}"))


def task_error_m(data) -> np.ndarray:
    return np.hypot(np.asarray(data["x"]) - data["x_ref"], np.asarray(data["y"]) - data["y_ref"])


def tracking_metrics(data, converged_from_s: float | None = None) -> TrackingMetrics:
    """Metrics of a run; the converged window is the second half unless given."""
    t = np.asarray(data["t"])
    err = task_error_m(data)
    if converged_from_s is None:
        converged_from_s = t[0] + 0.5 * (t[-1] - t[0])
    window = t >= converged_from_s
    outside = np.nonzero(err > CONVERGED_TOL_M)[0]
    if outside.size == 0:
        settle = 0.0                 # a duration from the run's first sample, as below
    elif outside[-1] == len(t) - 1:
        settle = float("inf")
    else:
        settle = float(t[outside[-1] + 1] - t[0])
    tau = np.stack([data["tau2"], data["tau5"]])
    variation = np.abs(np.diff(tau[:, window], axis=1)).sum()
    span = max(t[window][-1] - t[window][0], 1e-9)
    return TrackingMetrics(
        converged_rms_mm=float(np.sqrt(np.mean(err[window] ** 2)) * 1e3),
        converged_max_mm=float(err[window].max() * 1e3),
        time_to_1mm_s=settle,
        peak_torque_nm=float(np.abs(tau).max()),
        chattering_nm_per_s=float(variation / span),
        saturated_pct=float(100.0 * np.mean(np.asarray(data["saturated"]) != 0)),
        converged_from_s=float(converged_from_s),
    )


def metrics_table(columns: dict[str, TrackingMetrics]) -> str:
    """A plain-text table: one row per metric, one column per run."""
    names = list(columns)
    width = max(len(label) + len(unit) + 3 for label, _, unit, _ in TrackingMetrics.ROWS)
    lines = [" " * width + "".join(f"{n:>14}" for n in names)]
    for label, attr, unit, fmt in TrackingMetrics.ROWS:
        cells = "".join(f"{fmt.format(getattr(columns[n], attr)):>14}" for n in names)
        lines.append(f"{label} ({unit})".ljust(width) + cells)
    return "\n".join(lines)


def plot_run(data, path, title: str = "") -> None:
    """The paper's figure style: XY path, task error vs time, both torques vs time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(data["t"])
    fig, (ax_xy, ax_err, ax_tau) = plt.subplots(1, 3, figsize=(15, 4.5))
    # "desired" on top of "actual" (which covers it once tracking converges), dashed so both show
    ax_xy.plot(np.asarray(data["x"]) * 1e3, np.asarray(data["y"]) * 1e3, "C0", lw=1.6, label="actual", zorder=2)
    ax_xy.plot(np.asarray(data["x_ref"]) * 1e3, np.asarray(data["y_ref"]) * 1e3, "k--", lw=1, label="desired",
               zorder=3)
    ax_xy.set(xlabel="x (mm)", ylabel="y (mm)", aspect="equal", title="path")
    ax_xy.legend(loc="best")
    ax_err.semilogy(t, np.maximum(task_error_m(data) * 1e3, 1e-4), "C3", lw=1, label="error")
    ax_err.axhline(CONVERGED_TOL_M * 1e3, color="0.5", lw=0.8, ls=":",
                   label=f"{CONVERGED_TOL_M * 1e3:g} mm (the \"time to within 1 mm\" threshold)")
    ax_err.legend(loc="best")
    ax_err.set(xlabel="t (s)", ylabel="task-space error (mm)", title="error")
    ax_tau.plot(t, data["tau2"], lw=0.8, label="T2")
    ax_tau.plot(t, data["tau5"], lw=0.8, label="T5")
    ax_tau.set(xlabel="t (s)", ylabel="torque (N·m)", title="motor torques")
    ax_tau.legend(loc="best")
    for ax in (ax_xy, ax_err, ax_tau):
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# =============================================================================== logs
# `fivebar-rt replay`: summary, re-run and what-if of a logged run (daemon or simulate).
# Everything below works on whole numpy arrays except the re-run, which is the
# real control step (pure Python, one call per logged cycle, as in the loop).

#: fields the summary reads (the rest of the record is not loaded unless needed)
SUMMARY_FIELDS = ("cycle", "t", "th2", "th5", "th2_ref", "th5_ref", "x", "y", "x_ref", "y_ref",
                  "tau2", "tau5", "wake_late_us", "wait_us", "compute_us", "cycle_us", "flags")
#: what a re-run or what-if needs in addition
RERUN_FIELDS = SUMMARY_FIELDS
TIMING_FIELDS = ("wake_late_us", "wait_us", "compute_us", "cycle_us")
EXACT_TOL_NM = 1e-12     # a re-run "reproduces" the log when max |Δτ| is at most this
_MOVING = (int(Phase.APPROACH), int(Phase.TRACK))


def load_log(paths: Sequence[str | os.PathLike], fields: Sequence[str] | None = None) -> Log:
    """The cycles of one run: the files given, in order (the parts of a rotated run),
    or one file — then with its rotated parts (run.001.mcap, ...) when they exist.
    Unfinalised files are salvaged by the reader (`log.salvage` says what was lost)."""
    files = [Path(p) for p in paths]
    if not files:
        raise LogError("no log file given")
    for p in files:
        if not p.exists():
            raise LogError(f"{p}: no such file")
        if p.is_dir():
            raise LogError(f"{p}: is a directory, not an MCAP log")
    if len(files) == 1:
        parts = log_parts(files[0])
        log = read_log(parts if len(parts) > 1 else files[0], fields=fields)
    else:
        log = read_log(files, fields=fields)
    if len(log) == 0:   # a file cut before its first chunk, like one cut inside its header: nothing to replay
        raise LogError(f"{log.salvage.path}: no cycle data recoverable: {log.salvage.text}")
    return log


def _period_s(log: Log) -> float | None:
    rate = log.rate_hz
    return 1.0 / rate if rate and rate > 0 and math.isfinite(rate) else None


def tracking_mask(log: Log) -> np.ndarray:
    """Cycles the daemon counts as tracking: phase TRACK without an active fault."""
    flags = log["flags"]
    return (phase_of(flags) == int(Phase.TRACK)) & ((flags & int(Flag.FAULT)) == 0)


def _selector(mask: np.ndarray):
    """`mask` as a slice when its True cycles are one contiguous block (a view, no copy:
    the usual case, the tracking phase), else the mask itself."""
    where = np.flatnonzero(mask)
    if len(where) == 0:
        return slice(0, 0)
    if where[-1] - where[0] + 1 == len(where):
        return slice(int(where[0]), int(where[-1]) + 1)
    return mask


def tracking_data(log: Log, mask=None) -> dict[str, np.ndarray]:
    """The columns `tracking_metrics` and `plot_run` read, for the cycles in `mask`
    (a boolean array or a slice; default: the tracking phase)."""
    mask = _selector(tracking_mask(log)) if mask is None else mask
    data = {name: log[name][mask] for name in ("t", "x", "y", "x_ref", "y_ref", "tau2", "tau5")}
    data["saturated"] = log["flags"][mask] & int(Flag.SATURATED_2 | Flag.SATURATED_5)
    return data


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if len(a) else math.nan


def _max_abs(a) -> float:
    return float(np.max(np.abs(a))) if len(a) else math.nan


def _variation_per_s(tau: np.ndarray, t: np.ndarray) -> float:
    if len(tau) < 2:
        return math.nan
    return float(np.abs(np.diff(tau)).sum() / max(t[-1] - t[0], 1e-9))


@dataclass
class LogSummary:
    """The figures `fivebar-rt replay` prints (angles rad, lengths m, torques N·m, times s/µs)."""

    salvage: str
    paths: list[str]
    meta: dict[str, str]
    period_s: float | None
    cycles: int
    first_cycle: int | None
    last_cycle: int | None
    gaps: int
    missing_cycles: int
    t_first: float | None
    t_last: float | None
    duration_s: float | None              # cycles × period (t_last − t_first + period when no gaps)
    phases: dict[str, int]
    overruns_late_wake: int
    overruns_slow_cycle: int
    late_by_a_period: int                 # from the timing field: wake_late_us ≥ one period
    tpdo_missing: tuple[int, int]
    fault_cycles: int
    log_overflow: bool
    timing: dict[str, tuple[float, float, float, float]]   # field -> (median, p99, p99.9, max) µs
    events: list
    tracking_cycles: int
    tracking_s: float
    joint_rms_rad: tuple[float, float]
    joint_max_rad: tuple[float, float]
    task_rms_m: float
    task_max_m: float
    tau_rms_nm: tuple[float, float]       # tracking phase
    tau_peak_track_nm: tuple[float, float]
    tau_peak_nm: tuple[float, float]      # every cycle
    variation_nm_per_s: tuple[float, float]   # tracking phase, per axis
    saturated_pct: float                  # tracking phase, either axis
    saturated_all_pct: float              # every cycle
    metrics: TrackingMetrics | None = None    # `simulate`'s table over the tracking phase
    notes: list[str] = field(default_factory=list)
    ending: str = ""                      # how the run ended (run_ending)

    @property
    def faults(self) -> list:
        return [e for e in self.events if e.kind in ("fault", "emcy", "log_overflow")]

    @property
    def state_changes(self) -> list:
        return [e for e in self.events if e.kind == "state"]


def run_ending(log: Log) -> str:
    """How the run ended: clean stop, fault with its reason, killed, or not finalised — from the
    file's end record (written by the logger) and the daemon's fault and stop events."""
    rep = log.salvage
    if not rep.finalised:
        return ("not finalised: the file was never closed (logger killed, machine down or disk full); "
                f"{rep.cycles} cycles recovered")
    reason = rep.end_reason
    if reason == "producer died":
        return ("killed: the daemon died mid-run without closing the log (fivebar_rt.end reason: producer died); "
                "its logger finalised the file")
    if reason == "SIGTERM":
        return "cut short: the logger was sent SIGTERM before the daemon closed the log"
    if reason == "rotated":
        return "this part ends at a rotation: the run goes on in the next part (give all parts)"
    if reason not in (None, "closed"):
        return f"cut short: the logger ended the file itself ({reason})"
    faults = [e for e in log.events if e.kind == "fault"]
    if faults:
        e = faults[0]
        return f"fault: {e.text}" + (f" (exit code {e.code})" if e.code else "")
    stops = [e.text[len("stopping: "):] for e in log.events if e.kind == "state" and e.text.startswith("stopping: ")]
    return f"clean stop: {stops[-1]}" if stops else "clean stop: the writer closed the log"


def summarize(log: Log) -> LogSummary:
    """Every summary figure of a log, from whole arrays."""
    n = len(log)
    period = _period_s(log)
    flags = log["flags"]
    phase = phase_of(flags)
    cycle = log["cycle"].astype(np.int64)
    step = np.diff(cycle)
    bad = step != 1
    t = log["t"]
    bit = lambda b: int(np.count_nonzero(flags & int(b)))  # noqa: E731
    timing: dict[str, tuple[float, float, float, float]] = {}
    for name in TIMING_FIELDS:
        if name in log.fields:
            values = log[name]
            values = values[np.isfinite(values)]
            if len(values):
                q = np.percentile(values, [50.0, 99.0, 99.9, 100.0])
                median, p99, p999, top = (float(v) for v in q)
                timing[name] = (median, p99, p999, top)
    late = 0
    if period is not None and "wake_late_us" in log.fields:
        late = int(np.count_nonzero(log["wake_late_us"] >= period * 1e6))
    track_mask = tracking_mask(log)
    track = _selector(track_mask)
    tt = t[track]
    e2 = log["th2"][track] - log["th2_ref"][track]
    e5 = log["th5"][track] - log["th5_ref"][track]
    task = np.hypot(log["x"][track] - log["x_ref"][track], log["y"][track] - log["y_ref"][track])
    tau2, tau5 = log["tau2"], log["tau5"]
    sat_any = (flags & int(Flag.SATURATED_2 | Flag.SATURATED_5)) != 0
    metrics = None
    notes = []
    n_track = int(np.count_nonzero(track_mask))
    if n_track >= 2:
        try:
            metrics = tracking_metrics(tracking_data(log, track))
        except (ValueError, IndexError) as exc:   # a window with too few cycles
            notes.append(f"converged-window metrics not computed ({exc})")
    meta = dict(log.metadata.get("fivebar_rt", {}))
    finite = np.nonzero(np.isfinite(t))[0]   # the daemon's enable cycles have no path time (NaN)
    t_first, t_last = (float(t[finite[0]]), float(t[finite[-1]])) if len(finite) else (None, None)
    return LogSummary(
        salvage=str(log.salvage), paths=list(log.paths), meta=meta, period_s=period, cycles=n,
        first_cycle=int(cycle[0]) if n else None, last_cycle=int(cycle[-1]) if n else None,
        gaps=int(np.count_nonzero(bad)), missing_cycles=int(np.sum(step[bad & (step > 1)] - 1)),
        t_first=t_first, t_last=t_last,
        duration_s=n * period if period is not None else (t_last - t_first if t_first is not None
                                                          and t_last is not None else None),
        phases={p.name.lower(): int(np.count_nonzero(phase == int(p))) for p in Phase},
        overruns_late_wake=bit(Flag.OVERRUN_LATE_WAKE), overruns_slow_cycle=bit(Flag.OVERRUN_SLOW_CYCLE),
        late_by_a_period=late, tpdo_missing=(bit(Flag.TPDO_MISSING_2), bit(Flag.TPDO_MISSING_5)),
        fault_cycles=bit(Flag.FAULT), log_overflow=bool(bit(Flag.LOG_OVERFLOW)),
        timing=timing, events=list(log.events),
        tracking_cycles=n_track,
        tracking_s=float(n_track * period) if period else float(tt[-1] - tt[0]) if len(tt) else 0.0,
        joint_rms_rad=(_rms(e2), _rms(e5)), joint_max_rad=(_max_abs(e2), _max_abs(e5)),
        task_rms_m=_rms(task), task_max_m=_max_abs(task),
        tau_rms_nm=(_rms(tau2[track]), _rms(tau5[track])),
        tau_peak_track_nm=(_max_abs(tau2[track]), _max_abs(tau5[track])),
        tau_peak_nm=(_max_abs(tau2), _max_abs(tau5)),
        variation_nm_per_s=(_variation_per_s(tau2[track], tt), _variation_per_s(tau5[track], tt)),
        saturated_pct=float(100.0 * np.mean(sat_any[track])) if len(tt) else math.nan,
        saturated_all_pct=float(100.0 * np.mean(sat_any)) if n else math.nan,
        metrics=metrics, notes=notes, ending=run_ending(log),
    )


def _f(value, fmt="{:.4f}") -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else fmt.format(value)


def summary_text(s: LogSummary, max_events: int = 20) -> str:
    m = s.meta
    lines = []
    who = ", ".join(f"{k} {m[k]}" for k in ("controller", "scenario", "version", "host", "start_time") if k in m)
    rate = f"{1.0 / s.period_s:g} Hz" if s.period_s else "rate unknown"
    lines.append(f"run: {who or 'no metadata'}; {rate}")
    if s.ending:
        lines.append(f"ended: {s.ending}")
    if s.cycles == 0:
        lines.append("cycles: 0 (nothing to summarise)")
        return "\n".join(lines)
    phases = ", ".join(f"{k} {v}" for k, v in s.phases.items() if v)
    lines.append(f"duration: {_f(s.duration_s, '{:.3f}')} s, {s.cycles} cycles ({s.first_cycle} .. {s.last_cycle}), "
                 f"t = {_f(s.t_first, '{:.3f}')} .. {_f(s.t_last, '{:.3f}')} s; phases: {phases}")
    lines.append(f"gaps in cycle: {s.gaps} ({s.missing_cycles} cycles missing)")
    lines.append(f"overruns (flags): {s.overruns_late_wake} late wake, {s.overruns_slow_cycle} slow cycle; "
                 f"woke ≥ 1 period late (wake_late_us): {s.late_by_a_period}; TPDO missing: "
                 f"{s.tpdo_missing[0]} axis 2, {s.tpdo_missing[1]} axis 5; fault active: {s.fault_cycles} cycles; "
                 f"log overflow: {'yes' if s.log_overflow else 'no'}")
    if s.timing:
        lines.append("timing (µs)        median      p99    p99.9      max")
        for name, (q50, q99, q999, qmax) in s.timing.items():
            lines.append(f"  {name:<14}{q50:9.1f}{q99:9.1f}{q999:9.1f}{qmax:9.1f}")
    else:
        lines.append("timing: not recorded (simulated run)")
    faults, states = s.faults, s.state_changes
    lines.append(f"events: {len(s.events)} ({len(faults)} faults/EMCY/overflow, {len(states)} state changes)")
    shown = [e for e in s.events if e.kind != "info"][:max_events]
    for e in shown:
        code = f" [code {e.code}]" if e.code else ""
        lines.append(f"  cycle {e.cycle:>8}  t {e.t:9.3f} s  {e.kind:<12} {e.text}{code}")
    hidden = len([e for e in s.events if e.kind != "info"]) - len(shown)
    if hidden > 0:
        lines.append(f"  ... {hidden} more (--events N shows more)")
    if s.tracking_cycles:
        mrad = lambda v: _f(v * 1e3 if math.isfinite(v) else v, "{:.4f}")  # noqa: E731
        lines.append(f"tracking phase: {s.tracking_cycles} cycles, {s.tracking_s:.3f} s")
        lines.append(f"  joint error RMS / max (mrad): th2 {mrad(s.joint_rms_rad[0])} / {mrad(s.joint_max_rad[0])}, "
                     f"th5 {mrad(s.joint_rms_rad[1])} / {mrad(s.joint_max_rad[1])}")
        lines.append(f"  task error RMS / max (mm): {_f(s.task_rms_m * 1e3)} / {_f(s.task_max_m * 1e3)}")
        lines.append(f"  torque RMS / peak (N·m): T2 {_f(s.tau_rms_nm[0], '{:.3f}')} / "
                     f"{_f(s.tau_peak_track_nm[0], '{:.3f}')}, T5 {_f(s.tau_rms_nm[1], '{:.3f}')} / "
                     f"{_f(s.tau_peak_track_nm[1], '{:.3f}')}")
        lines.append(f"  chattering, torque total variation (N·m/s): T2 {_f(s.variation_nm_per_s[0], '{:.2f}')}, "
                     f"T5 {_f(s.variation_nm_per_s[1], '{:.2f}')}; saturated: {_f(s.saturated_pct, '{:.2f}')} % of cycles")
    else:
        lines.append("tracking phase: none in this log")
    lines.append(f"whole log: peak torque T2 {_f(s.tau_peak_nm[0], '{:.3f}')}, T5 {_f(s.tau_peak_nm[1], '{:.3f}')} N·m; "
                 f"saturated {_f(s.saturated_all_pct, '{:.2f}')} % of cycles")
    if s.metrics is not None:
        lines.append("tracking phase, as `simulate` reports it (converged window = its second half):")
        lines.append(metrics_table({"log": s.metrics}))
    lines.extend(s.notes)
    return "\n".join(lines)


# ================================================================== re-run / what-if
@dataclass(frozen=True)
class RunConfig:
    """What a re-run needs, rebuilt from a log's `config.yaml` attachment."""

    kind: str                 # "daemon" | "simulate"
    robot_config: RobotConfig
    controllers: ControllersConfig
    controller: str
    period_s: float
    path_config: PathConfig   # of the tracked path
    approach_speed_mps: float | None = None   # daemon: the move to the path's start
    fuzzy: FuzzySystem | None = None   # from the attachment's `fuzzy`; None: config/fuzzy.yaml of this checkout

    def approach_speed(self) -> float:
        """A daemon run's approach speed (m/s); LogError for a config without one (a simulated run's)."""
        if self.approach_speed_mps is None:
            raise LogError(f"a {self.kind} run's config has no trajectory.approach_speed_mps: no approach to re-derive")
        return self.approach_speed_mps


def run_config(log: Log) -> RunConfig:
    """The attached configuration as the objects a ControlStep is built from; LogError if the
    log has none, or one this version cannot rebuild a controller from."""
    from .config import ConfigError, from_mapping
    from .control.build import ControllersConfig
    from .model import RobotConfig

    where = f"{log.paths[0]}: config.yaml attachment"
    if "config.yaml" not in log.attachments:
        raise LogError(f"{log.paths[0]}: no config.yaml attachment: cannot rebuild the controller for a re-run")
    cfg = log.config
    if not isinstance(cfg, dict):
        raise LogError(f"{where}: expected a mapping, got {type(cfg).__name__}")
    try:
        robot = from_mapping(RobotConfig, cfg.get("robot"), where, "robot")
        controllers = from_mapping(ControllersConfig, cfg.get("controllers"), where, "controllers")
        name = cfg.get("controller")
        fuzzy = None
        if cfg.get("fuzzy") is not None:
            from .control.fuzzy import FuzzySystem
            fuzzy = FuzzySystem.from_mapping(cfg["fuzzy"], f"{where} (fuzzy)")
        if cfg.get("kind") == "simulate":
            from .scenario import ScenarioConfig
            scenario = from_mapping(ScenarioConfig, cfg.get("scenario"), where, "scenario")
            return RunConfig("simulate", robot, controllers, str(name), scenario.dt_s, scenario.path, fuzzy=fuzzy)
        if "loop" in cfg and "trajectory" in cfg:
            from .daemon_config import LoopConfig, TrajectoryConfig
            loop = from_mapping(LoopConfig, cfg["loop"], where, "loop")
            trajectory = from_mapping(TrajectoryConfig, cfg["trajectory"], where, "trajectory")
            return RunConfig("daemon", robot, controllers, str(name), 1.0 / loop.rate_hz, trajectory.path,
                             trajectory.approach_speed_mps, fuzzy=fuzzy)
    except ConfigError as exc:
        raise LogError(f"{exc} (cannot rebuild the logged run from it)") from None
    raise LogError(f"{where}: neither a daemon config (loop, trajectory) nor a simulate config (kind: simulate)")


class _LoggedTorques:
    """The controller as ControlStep sees it, except `torque_applied`: the re-run gives the
    controller the torques the log says were applied instead of the ones it computed."""

    def __init__(self, inner):
        self.inner = inner
        self.name = getattr(inner, "name", "")
        self.update, self.reset = inner.update, inner.reset
        self.reference_preview = getattr(inner, "reference_preview", False)
        self.observer_hold_mean = getattr(inner, "observer_hold_mean", False)
        if self.reference_preview:
            self.reference_ahead = inner.reference_ahead

    def torque_applied(self, tau2: float, tau5: float) -> None:
        pass


@dataclass
class RerunResult:
    label: str
    controller: str
    overrides: dict
    tau2: np.ndarray          # N·m, NaN where the daemon computed nothing (stop phase, after a gap)
    tau5: np.ndarray
    saturated: np.ndarray     # ControlStep.saturated bits per cycle
    computed: np.ndarray      # bool: a torque was computed in this cycle
    compare: np.ndarray       # bool: cycles where the computed torque is comparable to the logged one
    cycles: int               # cycles run through the control step
    wall_s: float
    notes: list[str] = field(default_factory=list)

    def max_difference(self, log: Log) -> float:
        m = self.compare
        if not np.any(m):
            return math.nan
        return float(max(np.max(np.abs(self.tau2[m] - log["tau2"][m])), np.max(np.abs(self.tau5[m] - log["tau5"][m]))))

    def first_difference(self, log: Log, tol: float = EXACT_TOL_NM) -> int | None:
        m = self.compare
        d = np.maximum(np.abs(self.tau2 - log["tau2"]), np.abs(self.tau5 - log["tau5"]))
        where = np.nonzero(m & (d > tol))[0]
        return int(where[0]) if len(where) else None


def rerun(log: Log, config: RunConfig, controller: str | None = None, overrides: dict | None = None,
          progress: Callable[[float], None] | None = None) -> RerunResult:
    """The logged measurements (th2, th5 of each cycle, in order) through a ControlStep built
    from `config` — the logged controller, or `controller` with gain `overrides` (what-if).

    Reproduces the daemon's phases: the approach from where the first approach cycle began
    (minimum-jerk to the path's start, filters reset), the switch to the path after
    ceil(approach time / period) cycles without a reset, nothing computed in the stop phase.
    A simulate log is one tracking phase from t = 0. Each cycle the controller is told the
    logged (post-limit) torques as applied. Open loop: the measurements are the logged ones
    whatever this controller computes.
    """
    from .control.build import build_controller, with_overrides
    from .cycle import ControlStep
    from .model import FiveBar, KinematicsError
    from .sequence import PhaseSequencer
    from .trajectory import JointTrajectory, approach_path, joint_trajectory, point_to_point
    from .trajectory import Path as TaskPath

    name = controller or config.controller
    overrides = dict(overrides or {})
    controllers = with_overrides(config.controllers, name, overrides) if overrides else config.controllers
    n_all = len(log)
    notes: list[str] = []
    label = name + "".join(f" {k}={v}" for k, v in overrides.items())
    if n_all == 0:
        raise LogError(f"{log.paths[0]}: no cycles to re-run")
    cycle = log["cycle"].astype(np.int64)
    if cycle[0] != 0:
        raise LogError(f"{log.paths[0]}: the log starts at cycle {cycle[0]}, not 0: a re-run needs every cycle "
                       "from the first (the filters' state is not logged)")
    gaps = np.nonzero(np.diff(cycle) != 1)[0]
    n = int(gaps[0]) + 1 if len(gaps) else n_all
    if n < n_all:
        notes.append(f"re-run stops at the first gap in cycle (after cycle {cycle[n - 1]}): "
                     f"{n_all - n} later cycles not re-run")
    robot = FiveBar.from_config(config.robot_config)   # with the model's friction, as the logged controller had it
    motors, period = config.robot_config.motors, config.period_s
    if name == "fsmc" and config.fuzzy is not None:   # the logged sets and rules, not this checkout's file
        from .control.smc import FuzzySlidingMode
        inner = FuzzySlidingMode(robot, controllers.fsmc, period, fuzzy=config.fuzzy)
    else:
        inner = build_controller(name, robot, controllers, period)
        if name == "fsmc":
            notes.append("the log has no fuzzy system: sets and rules from config/fuzzy.yaml of this checkout")
    path = TaskPath(config.path_config)
    track_path = joint_trajectory(robot, path, period)
    step = ControlStep(robot, _LoggedTorques(inner), track_path, period,
                       controllers.estimator.velocity_bandwidth_hz, motors.torque_limit_nm)
    flags = log["flags"][:n]
    phase = phase_of(flags).astype(np.int64)
    moving = (phase == int(Phase.APPROACH)) | (phase == int(Phase.TRACK))
    th2, th5 = log["th2"][:n].tolist(), log["th5"][:n].tolist()
    logged2, logged5 = log["tau2"][:n].tolist(), log["tau5"][:n].tolist()
    is_moving = moving.tolist()

    # The daemon's own phase sequence over the logged cycles: the switch to the path, and each cycle's t.
    seq = PhaseSequencer(period)
    start = 0                # index of the first approach cycle (the enable cycles before it: nothing computed)
    if config.kind == "daemon":
        first_move = np.nonzero(phase != int(Phase.NONE))[0]
        start = int(first_move[0]) if len(first_move) else n
        if start == n or phase[start] != int(Phase.APPROACH):
            what = "no cycle after enabling" if start == n else f"phase {Phase(int(phase[start])).name}"
            raise LogError(f"{log.paths[0]}: the first cycle after enabling is {what}, not APPROACH: "
                           "not a daemon run from its first cycle")
        # The daemon plans the approach from the angles of the last enable cycle (logs written before
        # the enable phase was logged start at the approach: its own angles, checked below).
        before = start - 1 if start else 0
        speed = config.approach_speed()
        approach = approach_path(robot, path, speed, th2[before], th5[before])
        logged_start = (float(log["x_ref"][start]), float(log["y_ref"][start]))
        stored = log["x_ref"].dtype.type   # format 2 stores references as float32: compare at that precision
        if tuple(float(stored(v)) for v in approach.config.start_m) != logged_start \
                and all(map(math.isfinite, logged_start)):
            # the first approach reference is exactly the start point the daemon planned from
            approach = point_to_point(logged_start, path.sample(0.0)[:2], speed)
            notes.append(f"approach start taken from the logged reference of cycle {int(cycle[start])} (the "
                         "motors moved between the enable cycle the daemon planned from and the approach)")
        seq.begin_approach(start, approach.duration_s)
        step.reset(JointTrajectory(robot, approach))
        logged_track = np.nonzero(phase == int(Phase.TRACK))[0]
        if len(logged_track) and int(logged_track[0]) != seq.track_start_cycle:
            notes.append(f"the log switches to tracking at cycle {int(logged_track[0])}, the re-run at "
                         f"{seq.track_start_cycle}: different approach (config or version)")
    else:
        seq.begin_tracking(0)

    out2, out5 = [math.nan] * n, [math.nan] * n
    sat = [0] * n
    compute, applied = step.compute, inner.torque_applied
    report_every = max(1, n // 200)
    started = time.perf_counter()
    k = 0
    try:
        for k in range(start, n):
            if is_moving[k]:
                out = compute(seq.t(k), th2[k], th5[k])
                out2[k], out5[k], sat[k] = out.tau2, out.tau5, step.saturated
                applied(logged2[k], logged5[k])
            if seq.approach_over(k + 1):              # decided after the cycle, for the next (as the daemon)
                seq.begin_tracking(k + 1)
                step.trajectory = track_path          # filters keep their state (as the daemon)
            if progress is not None and k % report_every == 0:
                progress(k / n)
    except (KinematicsError, ValueError, ZeroDivisionError) as exc:
        raise LogError(f"{log.paths[0]}: re-run failed at cycle {cycle[k]}: {exc}") from None
    wall = time.perf_counter() - started
    if progress is not None:
        progress(1.0)
    tau2 = np.full(n_all, math.nan)
    tau5 = np.full(n_all, math.nan)
    tau2[:n], tau5[:n] = out2, out5
    computed = np.zeros(n_all, dtype=bool)
    computed[:n] = moving
    guard_zeroed = np.zeros(n_all, dtype=bool)
    guard_zeroed[:n] = moving & ((flags & int(Flag.FAULT)) != 0)
    compare = computed & ~guard_zeroed
    if np.any(guard_zeroed):
        notes.append(f"{int(np.count_nonzero(guard_zeroed))} fault cycle(s) not compared: the guard sent zero torque")
    saturated = np.zeros(n_all, dtype=np.uint8)
    saturated[:n] = sat
    return RerunResult(label, name, overrides, tau2, tau5, saturated, computed, compare, int(np.count_nonzero(moving)),
                       wall, notes)


def rerun_text(log: Log, result: RerunResult, config: RunConfig) -> str:
    diff = result.max_difference(log)
    version = log.metadata.get("fivebar_rt", {}).get("version")
    from . import __version__
    lines = [f"re-run: {result.cycles} cycles through {result.controller} built from the attached {config.kind} "
             f"config, {result.wall_s:.2f} s ({_f(result.cycles * config.period_s / result.wall_s if result.wall_s else math.nan, '{:.0f}')}× real time)",
             f"  max |Δτ| against the logged tau2/tau5: {diff:.3g} N·m over {int(np.count_nonzero(result.compare))} cycles"]
    first = result.first_difference(log)
    if first is None:
        lines.append(f"  reproduced: every compared torque within {EXACT_TOL_NM:g} N·m")
    else:
        lines.append(f"  NOT reproduced: first |Δτ| > {EXACT_TOL_NM:g} N·m at cycle {int(log['cycle'][first])} "
                     f"(t = {float(log['t'][first]):.3f} s)"
                     + (f"; the log was written by version {version}, this is {__version__}"
                        if version and version != __version__ else ""))
    lines.extend(f"  note: {note}" for note in result.notes)
    return "\n".join(lines)


def torque_stats(tau2, tau5, t, logged2=None, logged5=None, saturated=None) -> dict[str, float]:
    """Per-axis RMS, peak, total variation per second (and RMS difference to the logged torques)."""
    stats = {"rms2": _rms(tau2), "rms5": _rms(tau5), "peak2": _max_abs(tau2), "peak5": _max_abs(tau5),
             "tv2": _variation_per_s(tau2, t), "tv5": _variation_per_s(tau5, t)}
    if logged2 is not None:
        stats["diff2"], stats["diff5"] = _rms(tau2 - logged2), _rms(tau5 - logged5)
    if saturated is not None:
        stats["sat"] = float(100.0 * np.mean(saturated != 0)) if len(saturated) else math.nan
    return stats


_WHATIF_ROWS = (("torque RMS T2", "rms2", "N·m", "{:.4f}"), ("torque RMS T5", "rms5", "N·m", "{:.4f}"),
                ("peak torque T2", "peak2", "N·m", "{:.4f}"), ("peak torque T5", "peak5", "N·m", "{:.4f}"),
                ("total variation T2", "tv2", "N·m/s", "{:.2f}"), ("total variation T5", "tv5", "N·m/s", "{:.2f}"),
                ("RMS diff to logged T2", "diff2", "N·m", "{:.3g}"), ("RMS diff to logged T5", "diff5", "N·m", "{:.3g}"),
                ("cycles saturated", "sat", "%", "{:.2f}"))


def what_if_columns(log: Log, results: Sequence[RerunResult]) -> tuple[dict[str, dict[str, float]], str]:
    """Torque statistics per controller over the tracking phase (or every computed cycle
    when the log has no tracking phase), with the logged torques as the first column."""
    window = tracking_mask(log)
    what = "tracking phase"
    if not np.any(window):
        window = results[0].computed if results else window
        what = "every computed cycle (no tracking phase)"
    for r in results:
        window = window & r.computed
    t = log["t"][window]
    l2, l5 = log["tau2"][window], log["tau5"][window]
    sat = log["flags"][window] & int(Flag.SATURATED_2 | Flag.SATURATED_5)
    columns = {"logged": torque_stats(l2, l5, t, l2, l5, sat)}
    for r in results:
        columns[r.label] = torque_stats(r.tau2[window], r.tau5[window], t, l2, l5, r.saturated[window])
    return columns, f"{what}, {int(np.count_nonzero(window))} cycles"


def what_if_table(columns: dict[str, dict[str, float]]) -> str:
    names = list(columns)
    widths = [max(12, len(n) + 2) for n in names]
    label_w = max(len(label) + len(unit) + 3 for label, _, unit, _ in _WHATIF_ROWS)
    lines = [" " * label_w + "".join(f"{n:>{w}}" for n, w in zip(names, widths))]
    for label, key, unit, fmt in _WHATIF_ROWS:
        cells = "".join(f"{_f(columns[n].get(key), fmt):>{w}}" for n, w in zip(names, widths))
        lines.append(f"{label} ({unit})".ljust(label_w) + cells)
    return "\n".join(lines)


def write_csv(log: Log, path, progress: Callable[[float], None] | None = None, block: int = 50_000) -> int:
    """Every cycle field, one row per cycle, header row first; floats written so they read
    back exactly (shortest round-trip repr; nan for NaN). Returns the number of rows."""
    names = log.fields
    cycles = log.cycles
    n = len(cycles)
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(names) + "\n")
        for start in range(0, n, block):
            rows = cycles[start:start + block]
            cols = [rows[name].tolist() for name in names]
            f.write("\n".join(",".join(map(repr, r)) for r in zip(*cols)))
            f.write("\n")
            if progress is not None:
                progress(min(1.0, (start + block) / n))
    return n


# ================================================================== closed-loop what-if
@dataclass
class ClosedLoopResult:
    """One controller simulated on a plant from the log's initial state, on the log's reference."""
    label: str
    controller: str
    data: dict            # the columns `tracking_metrics` reads, every cycle of the simulated run
    metrics: TrackingMetrics
    wall_s: float
    notes: list[str] = field(default_factory=list)


def closed_loop_plant(plant_config, period_s: float, th2: float, th5: float, w2: float, w5: float):
    """A `Plant` that is the robot of `plant_config` (a RobotConfig: identified or given) with its
    friction. The plant models one friction for both motors: the mean of the two axes."""
    from .model import FiveBar
    from .sim.plant import Plant, PlantConfig
    f = plant_config.friction
    sim = PlantConfig(viscous_nms=0.5 * sum(f.viscous_nms), coulomb_nm=0.5 * sum(f.coulomb_nm),
                      coulomb_smoothing_radps=f.coulomb_smoothing_radps)
    motors = plant_config.motors
    plant = Plant(FiveBar(plant_config.robot), sim, period_s, motors.peak_torque_nm, motors.encoder_counts_per_rev,
                  th2, th5, w2, w5)
    notes = []
    for name in ("viscous_nms", "coulomb_nm"):
        a, b = getattr(f, name)
        if abs(a - b) > max(0.1 * max(abs(a), abs(b)), 1e-3):   # 1e-3: below what a fit resolves
            notes.append(f"the plant's {name} differs by axis ({a:.4g}, {b:.4g}); simulated with their mean")
    return plant, notes


def _initial_speeds(log: Log, period: float) -> tuple[float, float]:
    """Motor speeds at cycle 0 from the first logged angles (a quadratic over 20 ms)."""
    n = min(len(log), max(3, int(round(0.02 / period))))
    t = np.arange(n) * period
    w2, w5 = (float(np.polyfit(t, np.asarray(log[f][:n], dtype=float), 2)[1]) for f in ("th2", "th5"))
    return w2, w5


def closed_loop(log: Log, config: RunConfig, plant_config, controller: str | None = None,
                overrides: dict | None = None, model_config=None,
                progress: Callable[[float], None] | None = None) -> ClosedLoopResult:
    """`controller` (default: the logged one, with gain `overrides`) simulated in closed loop on
    `plant_config` (a RobotConfig with friction: e.g. `identify` of this log), from the log's first
    angles, on the log's own reference: a simulate log's path from t = 0, a daemon log's approach
    from its first cycle then its path. The controller's model is `model_config` (default: the
    logged robot). Timing as the daemon: the torque of cycle k acts during cycle k+1."""
    from .control.build import build_controller, with_overrides
    from .cycle import ControlStep
    from .model import FiveBar, KinematicsError
    from .trajectory import JointTrajectory, approach_path, joint_trajectory, point_to_point
    from .trajectory import Path as TaskPath

    name = controller or config.controller
    overrides = dict(overrides or {})
    controllers = with_overrides(config.controllers, name, overrides) if overrides else config.controllers
    label = name + "".join(f" {k}={v}" for k, v in overrides.items())
    n = len(log)
    if n < 2:
        raise LogError(f"{log.paths[0]}: fewer than 2 cycles: nothing to simulate")
    period = config.period_s
    model = FiveBar.from_config(model_config if model_config is not None else config.robot_config)
    motors = config.robot_config.motors
    if name == "fsmc" and config.fuzzy is not None:
        from .control.smc import FuzzySlidingMode
        law = FuzzySlidingMode(model, controllers.fsmc, period, fuzzy=config.fuzzy)
    else:
        law = build_controller(name, model, controllers, period)
    path = TaskPath(config.path_config)
    track = joint_trajectory(model, path, period)
    step = ControlStep(model, law, track, period, controllers.estimator.velocity_bandwidth_hz, motors.torque_limit_nm)
    th2_0, th5_0 = float(log["th2"][0]), float(log["th5"][0])
    w2_0, w5_0 = _initial_speeds(log, period)
    plant, notes = closed_loop_plant(plant_config, period, th2_0, th5_0, w2_0, w5_0)
    phase = phase_of(log["flags"]).astype(np.int64)
    moving = (phase == int(Phase.APPROACH)) | (phase == int(Phase.TRACK))
    cycles = int(np.flatnonzero(moving)[-1]) + 1 if np.any(moving) else n
    switch = 0
    if config.kind == "daemon":
        logged_start = (float(log["x_ref"][0]), float(log["y_ref"][0]))
        speed = config.approach_speed()
        if all(map(math.isfinite, logged_start)):
            approach = point_to_point(logged_start, path.sample(0.0)[:2], speed)
        else:
            approach = approach_path(model, path, speed, th2_0, th5_0)
        switch = math.ceil(approach.duration_s / period)
        step.reset(JointTrajectory(model, approach))
    rows = []
    th2, th5 = plant.encoder_angles()
    applied2 = applied5 = 0.0
    compute, advance, ref = step.compute, plant.step_and_read, step.ref
    started = time.perf_counter()
    k = 0
    report_every = max(1, cycles // 100)
    try:
        for k in range(cycles):
            if k == switch and switch:
                step.trajectory = track
            t = (k - switch) * period
            out = compute(t if k >= switch else k * period, th2, th5)
            rows.append((k * period, step.x, step.y, ref.x, ref.y, out.tau2, out.tau5, step.saturated,
                         float(k >= switch)))
            th2, th5 = advance(applied2, applied5)
            applied2, applied5 = out.tau2, out.tau5
            if progress is not None and k % report_every == 0:
                progress(k / cycles)
    except KinematicsError as exc:
        raise LogError(f"{log.paths[0]}: the closed-loop {label} left the workspace at cycle {k}: {exc}") from None
    wall = time.perf_counter() - started
    if progress is not None:
        progress(1.0)
    cols = np.array(rows, dtype=float).T
    data = dict(zip(("t", "x", "y", "x_ref", "y_ref", "tau2", "tau5", "saturated", "tracking"), cols))
    data["saturated"] = data["saturated"].astype(np.int64)
    return ClosedLoopResult(label, name, data, _closed_loop_metrics(data, data["tracking"] > 0), wall, notes)


def _closed_loop_metrics(data, tracking) -> TrackingMetrics:
    """`tracking_metrics` over the tracking cycles (converged window: their second half), times from
    the start of tracking (as the logged side's)."""
    part = {k: np.asarray(v)[tracking] for k, v in data.items()}
    part["t"] = part["t"] - part["t"][0]
    return tracking_metrics(part)


def logged_closed_loop_metrics(log: Log) -> TrackingMetrics:
    """The logged run's metrics on the same window a closed-loop what-if reports (tracking, second half)."""
    mask = tracking_mask(log)
    if not np.any(mask):
        raise LogError(f"{log.paths[0]}: no tracking phase to compare a closed-loop what-if with")
    data = tracking_data(log, _selector(mask))
    data["t"] = data["t"] - data["t"][0]
    return tracking_metrics(data)
