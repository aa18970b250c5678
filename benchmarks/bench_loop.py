"""The daemon's cycle at 1 kHz against simulated drives, next to a bare timer loop in the same run.

    sudo .venv/bin/python benchmarks/bench_loop.py [--seconds 60] [--no-write]

Cases, in one process, one after the other:
  1. baseline: `rt.measure_wake_lateness`, a DeadlineClock loop doing nothing,
     with the same real-time settings the daemon applies (SCHED_FIFO, mlockall);
  2. the daemon tracking a circle, simulated drives answering on the loop's thread (`run --sim`);
  3. the same with the simulated drives served by their own thread in this process
     (what docs/architecture.md §5 warns about: a thread holding the GIL delays the loop's wake);
  4. the baseline again (the VM's jitter drifts; the mean of 1 and 4 is the reference).
Writes docs/loop-timing.md up to its "Where the compute span goes" section (bench_loop_cost.py's)
unless --no-write.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
from pathlib import Path

from fivebar_rt.config import CONFIG_DIR
from fivebar_rt.daemon_config import load_daemon_config
from fivebar_rt.fieldbus import Master
from fivebar_rt.loop import Daemon, simulated_drives
from fivebar_rt.rt import apply_realtime, measure_wake_lateness

DOC = Path(__file__).resolve().parent.parent / "docs" / "loop-timing.md"
COST_SECTION = "## Where the compute span goes"   # benchmarks/bench_loop_cost.py writes it; kept as it is


def daemon_case(config, seconds: float, drives_on_loop_thread: bool, log=None):
    """Boot simulated drives, run the daemon for `seconds` of tracking (logging to `log` if given)."""
    period = 1.0 / config.loop.rate_hz
    bus, drives = simulated_drives(config, None, period)
    master = Master(bus, config.profile, (config.axes.motor2, config.axes.motor5), period,
                    service=drives.poll if drives_on_loop_thread else None)
    try:
        master.boot(3.0)
        master.configure()
        master.start()
        if drives_on_loop_thread:
            drives.stop_thread()
        daemon = Daemon(config, master, duration_s=seconds, log=log, out=lambda text: None)
        outcome = daemon.run()
        return daemon, outcome
    finally:
        master.shutdown()        # on the loop thread, the service hook answers its frames
        drives.close()
        drives.bus.shutdown()
        bus.shutdown()


def us(ns_summary, key):
    return ns_summary[key] / 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="tracking time of the main daemon case")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    # Count overruns but don't stop on them: the point is to measure them.
    config = config.replace(safety=dataclasses.replace(config.safety, overrun_streak=10**9))
    warnings = apply_realtime(config.loop.rt_priority, config.loop.cpus, config.loop.lock_memory)
    period = 1.0 / config.loop.rate_hz
    baseline_s = min(20.0, args.seconds)

    before = measure_wake_lateness(period, baseline_s).summary()
    on_loop, outcome_loop = daemon_case(config, args.seconds, True)
    threaded, outcome_thread = daemon_case(config, min(20.0, args.seconds), False)
    after = measure_wake_lateness(period, baseline_s).summary()

    base = {k: (before[k] + after[k]) / 2 for k in before}
    rows = [("bare DeadlineClock loop, before", before, None), ("bare DeadlineClock loop, after", after, None)]
    lines = ["| case | wake late median (µs) | p99 (µs) | p99.9 (µs) | max (µs) | p99 − baseline p99 (µs) |",
             "|---|---|---|---|---|---|"]
    for name, s, _ in rows:
        lines.append(f"| {name} | {us(s, 'median'):.1f} | {us(s, 'p99'):.1f} | {us(s, 'p999'):.1f} | "
                     f"{us(s, 'max'):.1f} | |")
    detail = []
    for name, daemon, outcome in (("daemon, simulated drives on the loop thread (`run --sim`)", on_loop, outcome_loop),
                                  ("daemon, simulated drives on their own thread", threaded, outcome_thread)):
        s = daemon.stats.summary()
        w = s["wake_late"]
        lines.append(f"| {name} | {us(w, 'median'):.1f} | {us(w, 'p99'):.1f} | {us(w, 'p999'):.1f} | "
                     f"{us(w, 'max'):.1f} | {us(w, 'p99') - us(base, 'p99'):+.1f} |")
        detail.append((name, daemon, outcome, s))
    table = "\n".join(lines)
    print(table)
    parts = []
    for name, daemon, outcome, s in detail:
        part = [f"### {name}", "",
                f"{s['cycles']} cycles, tracked {daemon.tracked_s:.1f} s, RMS tracking error "
                f"{daemon.tracking_rms_mm:.4f} mm; overruns: {s['overruns']['late_wake']} late wake, "
                f"{s['overruns']['slow_cycle']} slow cycle; deadlines missed (skipped): {daemon.clock.missed}; "
                f"ended: {outcome.reason}.", "",
                "| per cycle (µs) | median | p99 | p99.9 | max |", "|---|---|---|---|---|"]
        for metric, label in (("wake_late", "wake lateness"), ("wait", "SYNC → both TPDOs (incl. simulated drives)"),
                              ("compute", "code: estimate + reference + law + guard"),
                              ("total", "deadline → end of cycle")):
            m = s[metric]
            part.append(f"| {label} | {us(m, 'median'):.1f} | {us(m, 'p99'):.1f} | {us(m, 'p999'):.1f} | "
                        f"{us(m, 'max'):.1f} |")
        parts += part + [""]
        print("\n".join(part))
    if not args.no_write:
        old = DOC.read_text() if DOC.exists() else ""
        kept = old[old.find(COST_SECTION):] if COST_SECTION in old else ""   # bench_loop_cost.py's part
        DOC.write_text("\n".join([
            "# Loop timing at 1 kHz (simulated drives)", "",
            f"Measured {datetime.date.today()} on {platform.node()} ({os.cpu_count()} vCPUs, kernel "
            f"{platform.release()}, Python {platform.python_version()}) with", "",
            f"    sudo .venv/bin/python benchmarks/bench_loop.py --seconds {args.seconds:g}", "",
            "Real-time settings: " + ("; ".join(warnings) if warnings else
                                      f"SCHED_FIFO {config.loop.rt_priority}, mlockall, timer slack 1 ns, all applied") + ".",
            "The baseline is a DeadlineClock loop doing nothing, with the same settings, measured before and after "
            "the daemon in the same process; the last column compares each case's p99 wake lateness with the mean "
            "of the two baselines (target: within 50 µs).", "",
            table, "", *parts,
            "Notes: on `virtual`, python-can deep-copies every frame a bus sends and hands it through a "
            "queue, so 'wait' and the send inside 'compute' are mostly python-can's in-process transport "
            "(and the simulated drives' physics). 'total' also holds the two RPDO sends. "
            "Overruns are attributed by `rt.TimingStats`: a late wake when the cycle would have fitted "
            "had it woken on time (the VM host pausing the vCPU, docs/architecture.md §5), else a slow cycle.", ""])
                       + ("\n" + kept if kept else ""))
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
