"""Least-squares identification of the five-bar's dynamics from logged runs (`fivebar-rt identify`).

    samples = samples_from_log(log)             # zero-phase filtered q̇, q̈; the torque that acted
    result = fit([samples], robot)               # base parameters + friction, errors, residuals
    problem = excitation_problem(result)         # None, or why the logs cannot fix the parameters
    config = identified_config(result, prior)    # a RobotConfig with these dynamics and friction

The model is τ = Y(q, q̇, q̈)·β + F(q̇)·φ (`model.regressor`): five base parameters β (seven with
gravity) and viscous and Coulomb friction φ per motor. Offline work on whole arrays; needs
scipy (the `identify` extra) for the Savitzky–Golay filter. See docs/identification.md.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .log import Flag, Log, LogError, Phase, phase_of
from .model import FiveBar, MotorFriction, RobotConfig
from .model import regressor as reg

FRICTION_NAMES = ("viscous2_nms", "viscous5_nms", "coulomb2_nm", "coulomb5_nm")
FILTER_WINDOW_S = 0.101      # Savitzky–Golay window for angles and speeds: ±50 ms (order 4)
FILTER_ORDER = 4
MIN_SPEED_RADPS = 0.05       # windows with a slower motor are dropped: friction is ill-defined there
ROW_WINDOW_S = 0.05          # each regression row integrates the dynamics over this long
HOLDOUT = 0.2                # the last fifth of each log is the cross-validation part
COND_LIMIT = 30.0            # refuse above this (column-scaled regressor): a circle is 46, excite 5.6 (docs/identification.md)
MIN_ROWS = 200                # windows


class IdentificationError(LogError):
    """A log that cannot identify the robot (too short, not exciting): one line, exit 2."""


@dataclass
class Samples:
    """One log's motion as the regression reads it: per contiguous run of moving cycles, the
    filtered angles and speeds at each sample and the torque that acted over each period."""
    source: str
    dt: float
    runs: list = field(default_factory=list)    # dicts: th2, th5, w2, w5 (n), u2, u5 (n − 1)
    torque_source: str = "commanded"

    def __len__(self) -> int:
        return sum(len(r["th2"]) for r in self.runs)


def _savgol():
    try:
        from scipy.signal import savgol_filter
    except ImportError:
        raise IdentificationError("identify needs scipy: pip install 'fivebar_rt[identify]'") from None
    return savgol_filter


def samples_from_log(log: Log, window_s: float = FILTER_WINDOW_S) -> Samples:
    """The moving cycles of `log` (approach and tracking, no fault) as regression samples.

    Angles and speeds: Savitzky–Golay smoothing and derivative (zero phase) of the logged angles.
    Torque: the one logged at cycle k acts from k+1 to k+2 (one period of transport delay); where
    the drives report theirs (tau*_actual: the torque of the period that ended at that sample) that
    is used instead. No accelerations: `fit` uses the integrated form of the dynamics.
    """
    savgol = _savgol()
    name = str(log.paths[0]) if log.paths else "log"
    rate = log.rate_hz
    if not rate or not math.isfinite(rate):
        t = np.asarray(log["t"], dtype=float)
        rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else math.nan
    if not math.isfinite(rate) or rate <= 0:
        raise IdentificationError(f"{name}: cannot tell the control period (no rate_hz, no usable t)")
    dt = 1.0 / rate
    flags = np.asarray(log["flags"]).astype(np.int64)
    phase = phase_of(flags)
    moving = ((phase == int(Phase.APPROACH)) | (phase == int(Phase.TRACK))) & ((flags & int(Flag.FAULT)) == 0)
    cycle = np.asarray(log["cycle"]).astype(np.int64)
    window = max(FILTER_ORDER + 3, int(round(window_s / dt)) | 1)
    half = window // 2
    # contiguous runs of moving cycles with consecutive cycle numbers
    breaks = np.flatnonzero(~moving[1:] | ~moving[:-1] | (np.diff(cycle) != 1)) + 1
    parts = [s for s in np.split(np.arange(len(cycle)), breaks) if len(s) and moving[s[0]]]
    actual = all(f in log.fields for f in ("tau2_actual", "tau5_actual"))
    result = Samples(name, dt)
    for idx in parts:
        if len(idx) < 2 * window + 4:
            continue
        run = {}
        for axis in ("2", "5"):
            q = np.asarray(log["th" + axis], dtype=float)[idx]
            commanded = np.asarray(log["tau" + axis], dtype=float)[idx]
            u = commanded[:-2]            # u[j] acts over [t_(j+1), t_(j+2)]
            if actual:
                reported = np.asarray(log[f"tau{axis}_actual"], dtype=float)[idx]
                if np.isfinite(reported[2:]).all() and np.any(reported[2:] != 0.0):
                    u, result.torque_source = reported[2:], "drive-reported"
            # samples 1 .. n-2 have the torque of the period after them known; the filter's ends
            # (where it extrapolates) are dropped
            th, w = savgol(q, window, FILTER_ORDER), savgol(q, window, FILTER_ORDER, deriv=1, delta=dt)
            keep = slice(1 + half, len(q) - 1 - half)
            run["th" + axis], run["w" + axis] = th[keep], w[keep]
            run["u" + axis] = u[half:len(q) - 2 - half]
        result.runs.append(run)
    if not result.runs:
        raise IdentificationError(f"{name}: no stretch of moving cycles longer than twice the {window}-sample filter "
                                  "window: nothing to identify (record a run with `--scenario excite`)")
    return result


@dataclass
class Identification:
    names: tuple[str, ...]
    values: np.ndarray
    std_errors: np.ndarray
    condition: float            # of the column-scaled regressor of the rows used
    rms_residual_nm: float      # fit part
    cv_rms_residual_nm: float   # held-out part, predicted by the fit part's parameters
    rms_torque_nm: float
    rows: int
    cv_rows: int
    seconds: float              # motion used, summed over the logs
    gravity: bool
    smoothing_radps: float
    torque_source: str
    notes: list[str] = field(default_factory=list)

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    @property
    def base(self) -> np.ndarray:
        return self.values[:len(self.names) - len(FRICTION_NAMES)]

    @property
    def friction(self) -> MotorFriction:
        v = dict(zip(self.names, self.values))
        return MotorFriction(viscous_nms=(max(0.0, float(v["viscous2_nms"])), max(0.0, float(v["viscous5_nms"]))),
                             coulomb_nm=(max(0.0, float(v["coulomb2_nm"])), max(0.0, float(v["coulomb5_nm"]))),
                             coulomb_smoothing_radps=self.smoothing_radps)


def design_matrix(robot: FiveBar, s: Samples, smoothing_radps: float, window_s: float = ROW_WINDOW_S):
    """(A, b): rows of ∫τ dt = [Y F]·θ over windows of `window_s` (half overlapping), motor 2's then
    motor 5's row per window; windows where a motor reverses (Coulomb friction flips) are left out."""
    gravity = robot.params.gravity_mps2
    dt = s.dt
    L = max(2, int(round(window_s / dt)))
    rows, rhs = [], []
    for run in s.runs:
        G, K = reg.momentum_columns(robot.geometry, robot.assembly, run["th2"], run["th5"], run["w2"], run["w5"],
                                    dt, gravity)
        n = len(run["th2"])
        if n < L + 1:
            continue
        CK = _integral(K, dt)
        u = np.stack([run["u2"][:n - 1], run["u5"][:n - 1]], axis=1)
        Cu = np.concatenate([np.zeros((1, 2)), np.cumsum(dt * u, axis=0)])
        w = np.stack([run["w2"], run["w5"]], axis=1)
        q = np.stack([run["th2"], run["th5"]], axis=1)
        sg = np.tanh(w / smoothing_radps)
        Csg = _integral(sg, dt)
        sign = np.signbit(w)
        flips = np.concatenate([np.zeros((1, 2), dtype=int), np.cumsum(sign[1:] != sign[:-1], axis=0)])
        slow = np.concatenate([[0], np.cumsum(np.any(np.abs(w) < MIN_SPEED_RADPS, axis=1))])
        a = np.arange(2, n - L - 2, max(1, L // 2))   # not the ends, where `derivative` is second order
        bb = a + L
        ok = np.all(flips[bb] == flips[a], axis=1) & (slow[bb] == slow[a])
        a, bb = a[ok], bb[ok]
        Yw = G[bb] - G[a] - (CK[bb] - CK[a])                        # (m, 2, p)
        dq, dsg = q[bb] - q[a], Csg[bb] - Csg[a]                    # ∫w dt, ∫tanh(w/ε) dt
        zero = np.zeros(len(a))
        Fw = np.stack([np.stack([dq[:, 0], zero, dsg[:, 0], zero], axis=-1),
                       np.stack([zero, dq[:, 1], zero, dsg[:, 1]], axis=-1)], axis=1)
        span = L * dt     # rows as mean torques over their window (N·m)
        rows.append(np.concatenate([Yw, Fw], axis=2).reshape(-1, Yw.shape[2] + 4) / span)
        rhs.append((Cu[bb] - Cu[a]).reshape(-1) / span)
    p = len(reg.BASE_NAMES) + (len(reg.GRAVITY_NAMES) if reg.has_gravity(robot.params) else 0) + 4
    if not rows:
        return np.zeros((0, p)), np.zeros(0)
    return np.concatenate(rows), np.concatenate(rhs)


def _integral(x, dt: float) -> np.ndarray:
    """∫x dt from the first sample to each one, along axis 0: the trapezoid rule with its end
    correction −dt²/12·ẋ (Gregory), which telescopes over a window: fourth order."""
    trapezoid = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(0.5 * dt * (x[1:] + x[:-1]), axis=0)])
    return trapezoid - dt * dt / 12.0 * reg.derivative(x, dt)


def _solve(A, b):
    scale = np.sqrt(np.sum(A * A, axis=0))
    scale[scale == 0.0] = 1.0
    As = A / scale
    theta_s, *_ = np.linalg.lstsq(As, b, rcond=None)
    sv = np.linalg.svd(As, compute_uv=False)
    return theta_s / scale, As, scale, float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def fit(samples: Sequence[Samples], robot: FiveBar, smoothing_radps: float = 0.01,
        holdout: float = HOLDOUT) -> Identification:
    """Least squares over every log's samples; the last `holdout` of each log is held out for the
    cross-validation residual, then the reported parameters are refitted on all rows."""
    if not samples:
        raise IdentificationError("no samples")
    gravity = reg.has_gravity(robot.params)
    names = reg.BASE_NAMES + (reg.GRAVITY_NAMES if gravity else ()) + FRICTION_NAMES
    fit_parts, cv_parts, all_parts = [], [], []
    for s in samples:
        A, b = design_matrix(robot, s, smoothing_radps)
        cut = 2 * int(round((1.0 - holdout) * (len(b) // 2)))
        fit_parts.append((A[:cut], b[:cut]))
        cv_parts.append((A[cut:], b[cut:]))
        all_parts.append((A, b))
    A = np.concatenate([a for a, _ in all_parts])
    b = np.concatenate([v for _, v in all_parts])
    rows = len(b)
    if rows < 2 * MIN_ROWS:
        raise IdentificationError(
            f"{samples[0].source}: only {rows // 2} windows of {ROW_WINDOW_S * 1e3:g} ms with both motors faster than "
            f"{MIN_SPEED_RADPS} rad/s "
            f"(need {MIN_ROWS}): the log barely moves; record `fivebar-rt run --scenario excite` "
            "(or `simulate --scenario excite --log`) and identify that")
    theta, As, scale, cond = _solve(A, b)
    residual = b - A @ theta
    dof = max(1, rows - len(theta))
    sigma2 = float(residual @ residual) / dof
    cov_s = sigma2 * np.linalg.pinv(As.T @ As)
    std = np.sqrt(np.maximum(np.diag(cov_s), 0.0)) / scale
    Af = np.concatenate([a for a, _ in fit_parts])
    bf = np.concatenate([v for _, v in fit_parts])
    Ac = np.concatenate([a for a, _ in cv_parts])
    bc = np.concatenate([v for _, v in cv_parts])
    theta_f, *_ = _solve(Af, bf)
    cv = float(np.sqrt(np.mean((bc - Ac @ theta_f) ** 2))) if len(bc) else math.nan
    seconds = 0.0
    notes: list[str] = []
    sources = {s.torque_source for s in samples}
    return Identification(
        names=names, values=theta, std_errors=std, condition=cond,
        rms_residual_nm=float(np.sqrt(np.mean(residual ** 2))), cv_rms_residual_nm=cv,
        rms_torque_nm=float(np.sqrt(np.mean(b ** 2))), rows=rows // 2, cv_rows=len(bc) // 2,
        seconds=seconds, gravity=gravity, smoothing_radps=smoothing_radps,
        torque_source="/".join(sorted(sources)), notes=notes)


def excitation_problem(result: Identification) -> str | None:
    """Why the logs do not fix the parameters, or None."""
    if not math.isfinite(result.condition) or result.condition > COND_LIMIT:
        return (f"the logged motion does not excite the robot enough: condition number {result.condition:.3g} of "
                f"the scaled regressor (limit {COND_LIMIT:g}); record `fivebar-rt run --scenario excite` (or "
                "`simulate --scenario excite --log`) and identify that")
    return None


def identified_params(base: np.ndarray, prior, payload_kg: float | None = None):
    """A `RobotParams` whose base parameters are `base`: the unidentifiable split taken from `prior`.

    The base parameters fix the dynamics; what they leave free is taken from `prior`: the centres
    of mass lg3, lg4 and the link masses' ratio (both scaled so the mass at P comes out), and the
    payload (0 unless given: then it is what β₅ holds beyond the prior's links).
    """
    p = prior
    b = [float(v) for v in base]
    share3, share4 = p.m3_kg * p.lg3_m / p.l3_m, p.m4_kg * p.lg4_m / p.l4_m
    if payload_kg is None:
        mp, scale = 0.0, b[4] / (share3 + share4)
    else:
        mp, scale = payload_kg, 1.0
    m3, m4 = scale * p.m3_kg, scale * p.m4_kg
    values = dict(
        m3_kg=m3, m4_kg=m4, payload_kg=mp,
        jo2_kgm2=b[0] - m3 * (1.0 - p.lg3_m / p.l3_m) * p.l2_m ** 2,
        jo5_kgm2=b[1] - m4 * (1.0 - p.lg4_m / p.l4_m) * p.l5_m ** 2,
        j3_kgm2=b[2] + m3 * p.lg3_m * (p.l3_m - p.lg3_m),
        j4_kgm2=b[3] + m4 * p.lg4_m * (p.l4_m - p.lg4_m))
    if len(b) > 5:
        lg2, lg5 = p.lg2_m or 0.5 * p.l2_m, p.lg5_m or 0.5 * p.l5_m
        values.update(lg2_m=lg2, lg5_m=lg5,
                      m2_kg=(b[5] - m3 * (1.0 - p.lg3_m / p.l3_m) * p.l2_m) / lg2,
                      m5_kg=(b[6] - m4 * (1.0 - p.lg4_m / p.l4_m) * p.l5_m) / lg5)
    bad = [f"{k} = {v:.4g}" for k, v in values.items() if not v > 0.0 and k not in ("payload_kg", "m2_kg", "m5_kg")]
    bad += [f"{k} = {v:.4g}" for k, v in values.items() if v < 0.0 and k in ("payload_kg", "m2_kg", "m5_kg")]
    if bad:
        raise IdentificationError("the identified base parameters imply no physical robot with the prior's "
                                  f"centres of mass ({', '.join(bad)}): the log does not fix them; record "
                                  "`--scenario excite`")
    return dataclasses.replace(p, **values)


def payload_from_baseline(result: Identification, baseline) -> tuple[float, float]:
    """(payload kg, standard error): β₅ beyond the baseline robot's own mass at P (plus its payload)."""
    b5 = reg.base_parameters(baseline)[4]
    i = result.names.index("beta5_kg")
    return float(result.values[i] - b5 + baseline.payload_kg), float(result.std_errors[i])


def identified_config(result: Identification, prior: RobotConfig, baseline: RobotConfig | None = None) -> RobotConfig:
    """The robot file `identify --out` writes: the prior's geometry and motors, the identified
    dynamics and friction; with `baseline` (the robot without its tool) the payload separated."""
    if baseline is not None:
        mp, _ = payload_from_baseline(result, baseline.robot)
        params = identified_params(result.base, baseline.robot, payload_kg=max(0.0, mp))
    else:
        params = identified_params(result.base, prior.robot)
    return dataclasses.replace(prior, robot=params, friction=result.friction)


def log_robot_config(log: Log) -> RobotConfig:
    """The robot a log's config attachment names (geometry, motors, modes: the prior)."""
    from .config import ConfigError, from_mapping
    cfg = log.config if "config.yaml" in log.attachments else None
    if not isinstance(cfg, dict) or "robot" not in cfg:
        raise LogError(f"{log.paths[0]}: no robot in the config.yaml attachment: give --robot FILE "
                       "(the robot's geometry and motors)")
    try:
        return from_mapping(RobotConfig, cfg["robot"], f"{log.paths[0]}: config.yaml attachment", "robot")
    except ConfigError as exc:
        raise LogError(str(exc)) from None


IDENTIFY_FIELDS = ("cycle", "t", "th2", "th5", "tau2", "tau5", "tau2_actual", "tau5_actual", "flags")


def identify_logs(paths: Sequence, prior: RobotConfig | None = None, baseline: RobotConfig | None = None,
                  check: bool = True) -> tuple[Identification, RobotConfig]:
    """Identify from the logs at `paths` (each one run, rotated parts joined)."""
    from .replay import load_log
    samples, seconds, first_prior = [], 0.0, prior
    for path in paths:
        log = load_log([path], fields=IDENTIFY_FIELDS)
        if first_prior is None:
            first_prior = log_robot_config(log)
        s = samples_from_log(log)
        rate = log.rate_hz or 1000.0
        seconds += len(s) / rate
        samples.append(s)
    if first_prior is None:   # no paths and no prior
        raise IdentificationError("no log to identify from")
    robot = FiveBar(first_prior.robot)
    result = fit(samples, robot)
    result.seconds = seconds
    if check:
        problem = excitation_problem(result)
        if problem:
            raise IdentificationError(f"{paths[0]}: {problem}")
    return result, identified_config(result, first_prior, baseline)


def report_text(result: Identification, config: RobotConfig, baseline: RobotConfig | None = None) -> str:
    lines = [f"identified from {result.rows} windows of {ROW_WINDOW_S * 1e3:g} ms ({result.seconds:.1f} s of motion), "
             f"torque: {result.torque_source}",
             f"  condition number of the scaled regressor: {result.condition:.1f} (refused above {COND_LIMIT:g})",
             f"  fit residual: {result.rms_residual_nm:.4g} N·m RMS (torque RMS {result.rms_torque_nm:.3f} N·m); "
             f"cross-validation on the held-out last {HOLDOUT:.0%}: {result.cv_rms_residual_nm:.4g} N·m RMS "
             f"({result.cv_rows} windows)",
             "  parameter          value          std. error   meaning"]
    for name, v, se in zip(result.names, result.values, result.std_errors):
        meaning = reg.BASE_MEANING.get(name, "friction at the motor (v·w + c·tanh(w/ε), ε = "
                                             f"{result.smoothing_radps:g} rad/s)")
        lines.append(f"  {name:<16} {v:>12.6g}   {se:>12.3g}   {meaning}")
    if baseline is not None:
        mp, se = payload_from_baseline(result, baseline.robot)
        lines.append(f"  payload (β₅ beyond the baseline's links): {mp:.4f} kg ± {se:.2g}")
    else:
        lines.append("  payload: not separable from links 3 and 4 (it is part of β₅); give --baseline ROBOT.yaml "
                     "(the robot identified without its tool) to separate it")
    lines.append("  std. errors assume white residuals; the filter correlates neighbouring samples, so they are "
                 "optimistic (the cross-validation residual is the honest figure)")
    return "\n".join(lines)


def write_robot_yaml(config: RobotConfig, path, result: Identification, sources: Sequence) -> None:
    import yaml

    from .log.sink import plain
    head = [f"# Identified by `fivebar-rt identify` from {', '.join(map(str, sources))}",
            f"# {result.rows} windows, condition number {result.condition:.1f}, fit residual "
            f"{result.rms_residual_nm:.4g} N·m RMS, held-out {result.cv_rms_residual_nm:.4g} N·m RMS.",
            "# The dynamics depend only on the base parameters; lg3, lg4, the link masses' ratio and the",
            "# payload (without --baseline) are the prior's (docs/identification.md)."]
    body = yaml.safe_dump(plain(config), sort_keys=False, allow_unicode=True)
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(head) + "\n" + body)
