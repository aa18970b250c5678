"""CANopen cyclic path: raw frames + struct vs the canopen library's PDO objects,
and where the simulated drives run (the loop's thread or a thread of their own).

    .venv/bin/python benchmarks/bench_canopen.py [--cycles 20000] [--duration 10] [--rt] [--doc]

Part 1, cost per cycle (same run, modes interleaved in blocks of 500 cycles,
cycles back to back): SYNC -> both TPDOs -> decode -> both RPDOs, two
simulated drives on python-can `virtual`, answering on the loop's thread
(`SimDriveSet.poll`, timed and subtracted, so what remains is the master's
share):

  raw               fivebar_rt.fieldbus.Master: raw can.Message + precompiled struct
  canopen_notifier  canopen Network + PdoMap objects, its Notifier thread reading the bus
                    (the library's normal use); wait on PdoMap.receive_condition
  canopen_inline    canopen PdoMap objects fed by network.notify() on the loop's
                    thread (no reader thread: the library's decode/encode cost alone)

Reported: master-side wall time per cycle (cycle minus the drives' poll) and
master-side CPU per cycle (process CPU of all threads minus the drives' poll),
median and p99, in µs.

Part 2, wake lateness at 1 kHz (rt.DeadlineClock, --duration s each):
  bare              rt.measure_wake_lateness: a loop that does nothing
  drives_on_loop    raw master, drives answer on the loop's thread (service hook)
  drives_in_thread  raw master, drives served by SimDriveSet.start_thread()

--rt applies rt.apply_realtime(80, None, True) first (SCHED_FIFO when
permitted; threads started later inherit it). --doc rewrites the block
between the bench_canopen:rt (with --rt) or bench_canopen:default markers in
docs/canopen.md with the tables, the command and the machine.
"""
from __future__ import annotations

import argparse
import datetime
import itertools
import math
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

import canopen  # noqa: E402

from fivebar_rt import rt  # noqa: E402
from fivebar_rt.fieldbus import AxisConfig, Master, load_profile, open_bus  # noqa: E402
from fivebar_rt.fieldbus.cia402 import CiA402State, Target, next_controlword, state_from_statusword  # noqa: E402
from fivebar_rt.hardware import Power  # noqa: E402
from fivebar_rt.sim.drives import SimDriveSet  # noqa: E402
from fivebar_rt.sim.plant import StandInPlant  # noqa: E402

PROFILE = load_profile(REPO_ROOT / "drivers/delta_asda/profile.yaml")
AXES = (AxisConfig(1, 1, math.radians(100)), AxisConfig(2, 1, math.radians(80)))
HB_NS = PROFILE.heartbeat.master_producer_ms * 1_000_000
BLOCK = 500
_ch = itertools.count()


class Rig:
    """Two simulated drives, configured and enabled by our master, ready for any cyclic mode."""

    def __init__(self, service_on_loop=True):
        channel = f"bench{next(_ch)}_{os.getpid()}"
        self.bus = open_bus({"interface": "virtual", "channel": channel})
        self.sbus = open_bus({"interface": "virtual", "channel": channel})
        self.sim = SimDriveSet(self.sbus, PROFILE, PROFILE.eds_path, AXES, StandInPlant())
        self.master = Master(self.bus, PROFILE, AXES, 0.001, service=self.sim.poll if service_on_loop else None)
        self.sim.start_thread()
        self.master.boot(2.0)
        self.master.configure()
        self.master.start()
        if service_on_loop:
            self.sim.stop_thread()
        self.master.enable()

    def close(self):
        self.master.shutdown(0.02)
        self.sim.close()
        self.bus.shutdown()
        self.sbus.shutdown()


class TimedPoll:
    """Wraps SimDriveSet.poll and adds up its wall and thread-CPU time."""

    def __init__(self, sim):
        self.sim, self.wall, self.cpu = sim, 0, 0

    def __call__(self):
        w, c = time.perf_counter_ns(), time.thread_time_ns()
        self.sim.poll()
        self.cpu += time.thread_time_ns() - c
        self.wall += time.perf_counter_ns() - w


class RawMode:
    name = "raw"

    def __init__(self):
        self.rig = Rig()
        self.poll = TimedPoll(self.rig.sim)
        self.rig.master._service = self.poll          # drives answer on this thread, timed
        for _ in range(20):
            self.cycle()
        assert self.rig.master.power() is Power.ENABLED, self.rig.master.states()

    def cycle(self):
        m = self.rig.master
        m.send_sync()
        fb = m.collect(time.monotonic_ns() + 2_000_000)
        m.command(0.01, -0.01)
        return fb.complete

    def close(self):
        self.rig.close()


class CanopenMode:
    """canopen PdoMap objects for both TPDOs and RPDOs; drives configured by the raw master first."""

    def __init__(self, notifier: bool):
        self.name = "canopen_notifier" if notifier else "canopen_inline"
        self.rig = Rig()
        rig = self.rig
        rig.master._service = None
        self.poll = TimedPoll(rig.sim)
        self.bus = rig.bus
        self.net = canopen.Network(self.bus)
        self.tpdos, self.rpdos, self.last_cw = [], [], [0, 0]
        for a in AXES:
            node = canopen.RemoteNode(a.node_id, canopen.import_od(str(PROFILE.eds_path), a.node_id))
            self.net.add_node(node)
            tp = node.tpdo[1]
            tp.clear()
            for index in (0x6041, 0x6064, 0x6077):
                tp.add_variable(index)
            tp.cob_id, tp.enabled, tp.trans_type = 0x180 + a.node_id, True, 1
            tp.subscribe()
            rp = node.rpdo[1]
            rp.clear()
            for index in (0x6040, 0x6071):
                rp.add_variable(index)
            rp.cob_id, rp.enabled, rp.trans_type = 0x200 + a.node_id, True, 1
            self.tpdos.append(tp)
            self.rpdos.append(rp)
        self.notifier = notifier
        if notifier:
            self.net.connect()                          # starts the Notifier thread on self.bus
        self.hb_next = time.monotonic_ns()
        self.nm = PROFILE.nm_per_unit
        for _ in range(20):
            self.cycle()
        assert all(s == CiA402State.OPERATION_ENABLED for s in self.states), self.states

    def cycle(self):
        now = time.monotonic_ns()
        if now >= self.hb_next:
            self.net.send_message(0x77F, b"\x05")
            self.hb_next = now + HB_NS
        for tp in self.tpdos:
            with tp.receive_condition:
                tp.is_received = False
        self.net.sync.transmit()
        self.poll()
        deadline = time.monotonic() + 0.002
        if self.notifier:
            for tp in self.tpdos:
                with tp.receive_condition:
                    while not tp.is_received:
                        left = deadline - time.monotonic()
                        if left <= 0 or not tp.receive_condition.wait(left):
                            break
        else:
            while not all(tp.is_received for tp in self.tpdos) and time.monotonic() < deadline:
                msg = self.bus.recv(0.0)
                if msg is None:
                    continue
                self.net.notify(msg.arbitration_id, msg.data, msg.timestamp)
        complete = all(tp.is_received for tp in self.tpdos)
        self.states = []
        for i, (tp, rp, a) in enumerate(zip(self.tpdos, self.rpdos, AXES)):
            sw = tp["Statusword"].raw
            state = state_from_statusword(sw)
            self.states.append(state)
            _angle = a.zero_offset_rad + a.direction * tp["Position actual value"].raw * PROFILE.rad_per_count
            _torque = tp["Torque actual value"].raw * self.nm
            cw = next_controlword(Target.ENABLED, state, self.last_cw[i])
            self.last_cw[i] = cw
            rp["Controlword"].raw = cw
            rp["Target torque"].raw = round(0.01 / self.nm) if state == CiA402State.OPERATION_ENABLED else 0
            rp.transmit()
        return complete

    def close(self):
        if self.notifier and self.net.notifier is not None:
            self.net.notifier.stop(2.0)
        self.rig.close()


def cost(cycles: int) -> list[dict]:
    modes = [RawMode(), CanopenMode(notifier=True), CanopenMode(notifier=False)]
    results = {m.name: {"wall": [], "cpu": [], "drives": [], "complete": 0} for m in modes}
    try:
        for _ in range(max(1, cycles // BLOCK)):
            for m in modes:
                r = results[m.name]
                for _ in range(BLOCK):
                    m.poll.wall = m.poll.cpu = 0
                    w, c = time.perf_counter_ns(), time.process_time_ns()
                    r["complete"] += m.cycle()
                    r["cpu"].append(time.process_time_ns() - c - m.poll.cpu)
                    r["wall"].append(time.perf_counter_ns() - w - m.poll.wall)
                    r["drives"].append(m.poll.wall)
    finally:
        for m in modes:
            m.close()
    rows = []
    for name, r in results.items():
        wall, cpu = np.array(r["wall"]) / 1e3, np.array(r["cpu"]) / 1e3
        rows.append({"mode": name, "cycles": len(wall), "complete": r["complete"],
                     "wall_median": float(np.median(wall)), "wall_p99": float(np.percentile(wall, 99)),
                     "cpu_median": float(np.median(cpu)), "cpu_p99": float(np.percentile(cpu, 99)),
                     "drives_median": float(np.median(r["drives"])) / 1e3})
    return rows


def lateness(duration_s: float) -> list[dict]:
    rows = []
    base = rt.measure_wake_lateness(0.001, duration_s)
    s = base.summary()
    rows.append({"case": "bare", "wakes": len(base.lateness_ns), "missed": base.missed, "complete": "",
                 **{k: s[k] / 1e3 for k in ("median", "p99", "p999", "max")}})
    for case, on_loop in (("drives_on_loop", True), ("drives_in_thread", False)):
        rig = Rig(service_on_loop=on_loop)
        clock = rt.DeadlineClock(0.001)
        n = int(duration_s * 1000)
        late = np.zeros(n, dtype=np.int64)
        complete = 0
        m = rig.master
        try:
            for _ in range(50):                         # enable
                m.send_sync()
                m.collect(time.monotonic_ns() + 600_000)
                m.command(0.0, 0.0)
                time.sleep(0.001)
            with rt.gc_frozen():
                clock.start()
                for k in range(n):
                    late[k] = clock.wait()
                    m.send_sync()
                    complete += m.collect(clock.deadline_ns + 600_000).complete
                    m.command(0.01, -0.01)
        finally:
            rig.close()
        s = rt.percentiles(late)
        rows.append({"case": case, "wakes": n, "missed": clock.missed, "complete": complete,
                     **{k: s[k] / 1e3 for k in ("median", "p99", "p999", "max")}})
    return rows


def machine() -> str:
    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor()
    return (f"{os.cpu_count()} CPUs ({model}), kernel {platform.release()}, Python {platform.python_version()}, "
            f"python-can {__import__('can').__version__}, canopen {canopen.__version__}, "
            f"load average before the run {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def render(cost_rows, late_rows, args, warnings) -> str:
    cmd = (("sudo " if args.rt else "") + ".venv/bin/python benchmarks/bench_canopen.py" + (" --rt" if args.rt else "")
           + f" --cycles {args.cycles} --duration {args.duration:g}")
    lines = [f"Generated by `{cmd}` on {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC.",
             f"Machine: {machine()}.", ""]
    if warnings:
        lines += [f"Real-time settings not applied: {'; '.join(warnings)}.", ""]
    lines += ["Master-side cost per cycle (SYNC, 2 TPDOs in and decoded, 2 RPDOs out; the simulated drives' "
              "poll time subtracted), cycles back to back, modes interleaved in blocks of "
              f"{BLOCK} cycles:", "",
              "| mode | cycles | complete | wall median µs | wall p99 µs | CPU median µs | CPU p99 µs "
              "| drives' poll median µs (subtracted) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in cost_rows:
        lines.append(f"| {r['mode']} | {r['cycles']} | {r['complete']} | {r['wall_median']:.1f} | "
                     f"{r['wall_p99']:.1f} | {r['cpu_median']:.1f} | {r['cpu_p99']:.1f} | {r['drives_median']:.1f} |")
    raw = cost_rows[0]
    lines.append("")
    for r in cost_rows[1:]:
        lines.append(f"- {r['mode']} / raw: wall median × {r['wall_median'] / raw['wall_median']:.1f}, "
                     f"p99 × {r['wall_p99'] / raw['wall_p99']:.1f}; CPU median × "
                     f"{r['cpu_median'] / raw['cpu_median']:.1f}")
    lines += ["", f"Wake lateness at 1 kHz, {args.duration:g} s per case (rt.DeadlineClock; complete = cycles "
                  "with both TPDOs before 0.6 ms):", "",
              "| case | wakes | missed periods | complete | median µs | p99 µs | p99.9 µs | max µs |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in late_rows:
        lines.append(f"| {r['case']} | {r['wakes']} | {r['missed']} | {r['complete']} | {r['median']:.0f} | "
                     f"{r['p99']:.0f} | {r['p999']:.0f} | {r['max']:.0f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cycles", type=int, default=20000, help="cycles per mode for the cost part")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per case for the lateness part")
    parser.add_argument("--rt", action="store_true", help="apply SCHED_FIFO etc. when permitted")
    parser.add_argument("--doc", action="store_true", help="rewrite the bench block in docs/canopen.md")
    args = parser.parse_args()
    warnings = rt.apply_realtime(80, None, True) if args.rt else []
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    cost_rows = cost(args.cycles)
    late_rows = lateness(args.duration) if args.duration > 0 else []
    text = render(cost_rows, late_rows, args, warnings)
    print(text)
    if args.doc:
        doc = REPO_ROOT / "docs/canopen.md"
        body = doc.read_text()
        tag = "rt" if args.rt else "default"
        new, n = re.subn(rf"(<!-- bench_canopen:{tag}:begin -->\n).*?(\n<!-- bench_canopen:{tag}:end -->)",
                         lambda m: m.group(1) + text + m.group(2), body, flags=re.S)
        if n != 1:
            print(f"docs/canopen.md has no bench_canopen:{tag} markers", file=sys.stderr)
            return 1
        doc.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
