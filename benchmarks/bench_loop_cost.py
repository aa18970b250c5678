"""Where the daemon's compute span goes: the same control step in the loop, alone, after a sleep, after a spin.

    sudo .venv/bin/python benchmarks/bench_loop_cost.py [--seconds 5] [--controller fsmc] [--no-write]

The daemon's `compute` (loop.Daemon._cycle: from `read_ns`, when both TPDOs
are in, to `computed_ns`, before the RPDOs) holds the control step, the guard
and a few flags. One process, the daemon's real-time settings (SCHED_FIFO,
mlockall, the loop's CPU, /dev/cpu_dma_latency held), in this order:

  A. bare sleep loop: `rt.measure_wake_lateness` (the timer, nothing else);
  B. the daemon (`run --sim`: simulated drives answer inside read() on the
     loop's thread) with a copy of its cycle timed piece by piece, sleeping to
     each deadline and busy-waiting to it in alternate blocks of BLOCK cycles
     (no idle, no vCPU halt in the second: what is left of its extra is the
     drives' work in read()); and a twin of the control step run a second
     time on the same input right after the first (its code now hot);
  C. the daemon's own step, as it entered tracking, fed the tracking cycles'
     angles recorded in B: back to back (as benchmarks/bench_control.py times
     it), after a 1 ms DeadlineClock sleep, after a 1 ms busy-wait, after a
     clock_nanosleep to a past time (a hypervisor exit without idle time);
     and bench_control's bare-Python baseline back to back and after a sleep
     (tiny code and data: what a sleep costs any code); in alternate blocks.

Each figure is the median / p99 over the tracking cycles (the approach computes
its reference live, the tracked path reads a table). The machine is shared:
compare rows of one run, not runs. Writes its part of docs/loop-timing.md (from
its heading to END) unless --no-write.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import datetime
import os
import platform
import time
from pathlib import Path

import numpy as np

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.cycle import SATURATED_2, SATURATED_5
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import Master
from fivebar_rt.loop import _APPROACH, _NONE, _PHASE_BITS, _SAT2, _SAT5, _TRACK, Daemon, simulated_drives
from fivebar_rt.rt import DeadlineClock, apply_realtime, cpu_latency_limit, gc_frozen, measure_wake_lateness

DOC = Path(__file__).resolve().parent.parent / "docs" / "loop-timing.md"
SECTION = "## Where the compute span goes"
END = "<!-- end of bench_loop_cost.py's figures: the text below is kept -->"
BLOCK = 100          # cycles (or samples) per block; the cases alternate block by block, so drift hits all alike
PIECES = ("unpack", "step", "twin", "guard", "after")   # the span, in order; `twin` is the bench's, not the loop's


def spin_until(deadline_ns: int) -> None:
    while time.monotonic_ns() < deadline_ns:
        pass


class TimedDaemon(Daemon):
    """The daemon with `_cycle` copied and a timestamp between each piece of the compute span.

    Keep the copy in step with loop.Daemon._cycle from `read_ns` to `computed_ns`. After
    `computed_ns` it is the loop's code without the log hand-off (no log here), the twin's
    time taken out of what TimingStats records."""

    def __init__(self, *args, samples: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.sleeps = (self.clock._sleep_until, spin_until)
        self.mode = np.zeros(samples, dtype=np.int8)   # per tracking cycle: 0 slept, 1 busy-waited
        self.piece_ns = {name: np.zeros(samples, dtype=np.int64) for name in PIECES + ("span",)}
        self.inputs = np.zeros((samples, 3))      # (t, th2, th5) of each tracking cycle
        self.n = 0
        self.twin = self.twin_of = self.at_track = None

    def _cycle(self) -> None:
        hardware, seq = self.hardware, self.seq
        mode = (self.cycle // BLOCK) % 2
        self.clock._sleep_until = self.sleeps[mode]
        wake_late_ns = self.clock.wait()
        woke_ns = time.monotonic_ns()
        woke_cpu_ns = time.thread_time_ns()
        feedback = hardware.read(self.clock.deadline_ns + self.tpdo_wait_ns)
        read_ns = time.monotonic_ns()
        axis2, axis5 = feedback.axes
        th2, th5 = axis2.angle_rad, axis5.angle_rad
        if feedback.events:
            self._emcy_events()
        tau2 = tau5 = 0.0
        phase = seq.phase
        flags = _PHASE_BITS[phase]
        unpacked_ns = stepped_ns = twin_ns = guarded_ns = read_ns
        if phase == _APPROACH or phase == _TRACK:
            t = seq.t(self.cycle)
            unpacked_ns = time.monotonic_ns()
            out = self.step.compute(t, th2, th5)
            stepped_ns = time.monotonic_ns()
            if phase == _TRACK:
                if self.twin_of is not self.step.trajectory:     # the track began: the twin starts where the step is
                    self.at_track = copy.deepcopy(self.step)
                    self.twin, self.twin_of = copy.deepcopy(self.step), self.step.trajectory
                self.twin.compute(t, th2, th5)
            twin_ns = time.monotonic_ns()
            tau2, tau5 = out.tau2, out.tau5
            ref = self.step.ref
            if self.step.finite:
                fault = self.guard.check(hardware.health(), th2, th5, self.step.state.links, ref.x, ref.y,
                                         tau2, tau5, self.slow_streak)
            else:
                fault = self.guard.check_finite(th2, th5, ref, tau2, tau5)
            guarded_ns = time.monotonic_ns()
            if fault is not None:
                self._on_fault(fault)
                tau2 = tau5 = 0.0
            elif phase == _TRACK:
                self._accumulate_error()
            saturated = self.step.saturated
            flags |= (_SAT2 if saturated & SATURATED_2 else 0) | (_SAT5 if saturated & SATURATED_5 else 0)
        elif phase == _NONE:
            fault = self.guard.check_drives(hardware.health())
            if fault is not None:
                self._on_fault(fault)
        computed_ns = time.monotonic_ns()
        hardware.write(tau2, tau5)
        done_ns = time.monotonic_ns()
        self.tau2, self.tau5 = tau2, tau5
        # The twin is the bench's: it is left out of the span the daemon would record.
        twin = twin_ns - stepped_ns
        overrun = self.stats.record(wake_late_ns, read_ns - woke_ns, computed_ns - read_ns - twin,
                                    done_ns - self.clock.deadline_ns - twin)
        self.slow_streak = self.own_slowness.update(overrun == "slow_cycle", time.thread_time_ns() - woke_cpu_ns)
        if phase == _TRACK and self.n < len(self.inputs):
            i, p = self.n, self.piece_ns
            p["unpack"][i] = unpacked_ns - read_ns
            p["step"][i] = stepped_ns - unpacked_ns
            p["twin"][i] = twin
            p["guard"][i] = guarded_ns - twin_ns
            p["after"][i] = computed_ns - guarded_ns
            p["span"][i] = computed_ns - read_ns - twin
            self.inputs[i] = t, th2, th5
            self.mode[i] = mode
            self.n += 1
        self.cycle += 1


def daemon_case(config, seconds: float) -> TimedDaemon:
    period = 1.0 / config.loop.rate_hz
    bus, drives = simulated_drives(config, None, period)
    master = Master(bus, config.profile, (config.axes.motor2, config.axes.motor5), period, service=drives.poll)
    try:
        master.boot(3.0)
        master.configure()
        master.start()
        drives.stop_thread()
        daemon = TimedDaemon(config, master, duration_s=seconds, out=lambda text: None,
                             samples=round(seconds * config.loop.rate_hz) + 10)
        daemon.own_slowness.elsewhere_ns = lambda: drives.poll_ns
        daemon.run()
        return daemon
    finally:
        master.shutdown()
        drives.close()
        drives.bus.shutdown()
        bus.shutdown()


def bare_python(_t, _th2, _th5, a=1.0001, b=0.9999):
    """bench_control.py's baseline: 60 float multiply-adds, code and data a few cache lines.
    A slower clock after a sleep would slow it as much as the step; cold caches barely."""
    x = 0.0
    for _ in range(6):
        x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
        x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b; x = x * a + b  # noqa: E702
    return x


def isolated(cases, inputs: np.ndarray, period_ns: int) -> dict[str, np.ndarray]:
    """{name: ns per call} of each (name, compute, between) case: `compute(t, th2, th5)` over the
    recorded inputs, `between(deadline)` before each call (None: back to back), BLOCK calls of
    each case in turn."""
    out = {name: np.zeros(len(inputs), dtype=np.int64) for name, _, _ in cases}
    rows = inputs.tolist()
    clock = time.monotonic_ns
    with gc_frozen():
        for start in range(0, len(rows), BLOCK):
            for name, compute, between in cases:
                times = out[name]
                deadline = clock()
                for i in range(start, min(start + BLOCK, len(rows))):
                    t, th2, th5 = rows[i]
                    if between is not None:
                        deadline += period_ns
                        between(deadline)
                    t0 = clock()
                    compute(t, th2, th5)
                    times[i] = clock() - t0
    return out


def stats_us(ns) -> tuple[float, float]:
    ns = np.asarray(ns)
    return float(np.median(ns)) / 1e3, float(np.percentile(ns, 99)) / 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="tracking time of each daemon case")
    parser.add_argument("--controller", choices=("ctc", "smc", "fsmc"), help="default: the config's")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    config = config.replace(safety=dataclasses.replace(config.safety, overrun_streak=10**9))
    if args.controller:
        config = config.replace(controller=args.controller)
    warnings = apply_realtime(config.loop.rt_priority, config.loop.cpus, config.loop.lock_memory)
    period = 1.0 / config.loop.rate_hz
    period_ns = round(period * 1e9)
    rows = []
    with cpu_latency_limit(0) as refused:
        if refused:
            warnings.append(refused)
        bare = measure_wake_lateness(period, min(5.0, args.seconds)).lateness_ns
        daemon = daemon_case(config, 2 * args.seconds)
        inputs = daemon.inputs[:daemon.n]
        sleep = DeadlineClock(period)._sleep_until
        # each case its own copy of the step as it entered tracking
        cases = [(f"the same step alone, {how}", copy.deepcopy(daemon.at_track).compute, between)
                 for how, between in (("back to back", None), ("after a 1 ms sleep", sleep),
                                      ("after a 1 ms busy-wait", spin_until),
                                      ("after a VM exit with no wait (clock_nanosleep to a past time)",
                                       lambda deadline: sleep(0)))]
        cases += [(f"baseline: bare Python, 60 multiply-adds, {how}", bare_python, between)
                  for how, between in (("back to back", None), ("after a 1 ms sleep", sleep))]
        alone = isolated(cases, inputs, period_ns)
    rows.append(("bare sleep loop: wake lateness", *stats_us(bare)))
    n = daemon.n
    for mode, how in enumerate(("sleep", "busy-wait")):
        chosen = daemon.mode[:n] == mode
        p = {name: ns[:n][chosen] for name, ns in daemon.piece_ns.items()}
        rows.append((f"daemon ({how}): compute span (as `compute` in the summary)", *stats_us(p["span"])))
        for name, label in (("unpack", "feedback unpacked, phase, t"), ("step", "control step (ControlStep.compute)"),
                            ("guard", "health + guard"), ("after", "error, saturation flags")):
            rows.append((f"daemon ({how}): · {label}", *stats_us(p[name])))
        rows.append((f"daemon ({how}): the step's twin right after it (not in the span)", *stats_us(p["twin"])))
    for what, ns in alone.items():
        rows.append((what, *stats_us(ns)))
    lines = ["| what | median (µs) | p99 (µs) |", "|---|---|---|"]
    lines += [f"| {what} | {med:.1f} | {p99:.1f} |" for what, med, p99 in rows]
    table = "\n".join(lines)
    print(table)
    if not args.no_write:
        old = DOC.read_text() if DOC.exists() else ""
        before = old[:old.find(SECTION)].rstrip() if SECTION in old else old.rstrip()
        after = old[old.find(END) + len(END):] if END in old else "\n"
        command = f"sudo .venv/bin/python benchmarks/bench_loop_cost.py --seconds {args.seconds:g}" + \
            (f" --controller {args.controller}" if args.controller else "")
        DOC.write_text(before + "\n\n" + "\n".join([
            SECTION, "",
            (f"Measured {datetime.date.today()} on {platform.node()} ({os.cpu_count()} vCPUs, load average "
             f"{os.getloadavg()[0]:.1f} from other work), controller {config.controller}, "
             f"{n} tracking cycles, with"), "",
            f"    {command}", "",
            "Real-time settings: " + ("; ".join(warnings) if warnings else
                                      f"SCHED_FIFO {config.loop.rt_priority} on CPU {list(config.loop.cpus)}, "
                                      "mlockall, /dev/cpu_dma_latency 0, all applied") + ".", "",
            table, "", END]) + after)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
