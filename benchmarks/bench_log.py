"""Benchmarks of the log path; docs/log-benchmarks.md quotes their output.

    .venv/bin/python benchmarks/bench_log.py encoding              # cost per record and MB/h per encoding x compression
    .venv/bin/python benchmarks/bench_log.py rt --seconds 60       # 1 kHz in real time through LogWriter
    .venv/bin/python benchmarks/bench_log.py cold --seconds 15     # any work right after a wake-up vs in a tight loop
    .venv/bin/python benchmarks/bench_log.py fast --minutes 10 --speed 5   # 10 min of records at 5x real time
    .venv/bin/python benchmarks/bench_log.py read --minutes 10     # read_log speed, and salvage of a cut copy
    .venv/bin/python benchmarks/bench_log.py wake --seconds 120     # wake lateness, logging on vs off, same run
    .venv/bin/python benchmarks/bench_log.py wake --seconds 120 --aa   # the same with no records at all: noise floor
    .venv/bin/python benchmarks/bench_log.py daemon --rounds 5 --seconds 30   # the daemon, log off/on alternating
    .venv/bin/python benchmarks/bench_log.py all

The signals are realistic, not constant: smooth joint references (incommensurate
sinusoids), encoder-quantised measured angles (2^20 counts/rev) with a tracking
error and noise, filtered speed estimates, a PD-like torque with noise, drive
torque in per mille of rated torque, sliding variables, and timing fields
with nanosecond resolution. Real time means SCHED_FIFO, mlockall, timer slack
1 ns and pinning when permitted (what was applied is printed); the logger
process is pinned to the other CPU(s).
"""
from __future__ import annotations

import argparse
import ctypes
import dataclasses
import datetime
import gc
import json
import math
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fivebar_rt.log import CYCLE_FIELDS, CYCLE_SIZE, LogWriter, Phase, phase_flags, read_log  # noqa: E402
from fivebar_rt.log.record import CDR_HEADER, CYCLE_STRUCT  # noqa: E402
from fivebar_rt.log.sink import LogSettings, McapSink  # noqa: E402

NAMES = [n for n, _ in CYCLE_FIELDS]
RATE = 1000.0
L1, L = 0.31, 0.25
COUNT = 2 * math.pi / 2**20
RATED = 1.27


# ------------------------------------------------------------------ signals

class Signals:
    """Rows of realistic cycle values, generated block by block (state carried over)."""

    def __init__(self, seed: int = 1):
        self.rng = np.random.default_rng(seed)
        self.w_prev = [0.0, 0.0]
        self.th_prev = None
        self.sd = [0.0, 0.0]
        self.s_prev = None
        self.tau_prev = [0.0, 0.0]
        self.walk = np.zeros(2)

    def block(self, start: int, n: int) -> list[list]:
        dt = 1.0 / RATE
        rng = self.rng
        t = (start + np.arange(n)) * dt
        f1, f3, f4 = 2 * math.pi * 0.37, 2 * math.pi * 1.13, 2 * math.pi * 0.91
        th2r = 1.0 + 0.30 * np.sin(f1 * t) + 0.05 * np.sin(f3 * t)
        th5r = 2.1 + 0.30 * np.sin(f1 * t + 1.1) + 0.05 * np.sin(f4 * t + 0.4)
        w2r = 0.30 * f1 * np.cos(f1 * t) + 0.05 * f3 * np.cos(f3 * t)
        w5r = 0.30 * f1 * np.cos(f1 * t + 1.1) + 0.05 * f4 * np.cos(f4 * t + 0.4)
        a2r = -0.30 * f1**2 * np.sin(f1 * t) - 0.05 * f3**2 * np.sin(f3 * t)
        a5r = -0.30 * f1**2 * np.sin(f1 * t + 1.1) - 0.05 * f4**2 * np.sin(f4 * t + 0.4)
        walk = self.walk[:, None] + np.cumsum(rng.normal(0, 2e-6, (2, n)), axis=1)
        self.walk = walk[:, -1].copy()
        e2 = 3e-4 * np.sin(2.3 * t) + walk[0] + rng.normal(0, 3e-6, n)
        e5 = 3e-4 * np.sin(1.7 * t + 0.5) + walk[1] + rng.normal(0, 3e-6, n)
        th2 = np.round((th2r + e2) / COUNT) * COUNT
        th5 = np.round((th5r + e5) / COUNT) * COUNT
        # filtered speed, sliding variable and its filtered rate, delayed drive torque
        w2, w5, s2, s5, sd2, sd5, tau2, tau5, ta2, ta5 = (np.empty(n) for _ in range(10))
        noise = rng.normal(0, 0.005, (2, n))
        prev = self.th_prev if self.th_prev is not None else (th2[0], th5[0])
        wp = self.w_prev
        sp = self.s_prev
        sd = self.sd
        tp = self.tau_prev
        alpha = 0.3
        for i in range(n):
            for k, th, thr, wr, ar, w, s, sdv, tau, ta in (
                (0, th2, th2r, w2r, a2r, w2, s2, sd2, tau2, ta2),
                (1, th5, th5r, w5r, a5r, w5, s5, sd5, tau5, ta5),
            ):
                raw = (th[i] - prev[k]) * RATE
                wk = wp[k] + alpha * (raw - wp[k])
                w[i] = wk
                sk = (wk - wr[i]) + 20.0 * (th[i] - thr[i])
                s[i] = sk
                sdk = sd[k] + alpha * (((sk - sp[k]) * RATE if sp is not None else 0.0) - sd[k])
                sdv[i] = sdk
                tk = max(-3.8, min(3.8, 0.02 * ar[i] - 40.0 * (th[i] - thr[i]) - 3.0 * (wk - wr[i]) + noise[k, i]))
                tau[i] = tk
                ta[i] = round(tp[k] / RATED * 1000.0) * RATED / 1000.0
                wp[k], sd[k], tp[k] = wk, sdk, tk
                if sp is None:
                    sp = [0.0, 0.0]
                sp[k] = sk
            prev = (th2[i], th5[i])
        self.th_prev, self.w_prev, self.s_prev, self.sd, self.tau_prev = prev, wp, sp, sd, tp
        x, y = _fk(th2, th5)
        xr, yr = _fk(th2r, th5r)
        late = np.round(rng.lognormal(math.log(40e3), 0.5, n)) / 1e3
        wait = np.round(rng.normal(450e3, 40e3, n)) / 1e3
        comp = np.round(rng.normal(25e3, 5e3, n)) / 1e3
        cyc = 1000.0 + np.diff(np.concatenate([[late[0]], late]))
        sat = (np.abs(tau2) >= 3.8).astype(int) | ((np.abs(tau5) >= 3.8).astype(int) << 1)
        flags = (sat | phase_flags(Phase.TRACK)).tolist()
        floats = np.column_stack([t, th2, th5, w2, w5, th2r, th5r, w2r, w5r, a2r, a5r, x, y, xr, yr, tau2, tau5,
                                  ta2, ta5, s2, s5, sd2, sd5]).tolist()
        tail = np.column_stack([late, wait, comp, cyc]).tolist()
        return [[start + i, *floats[i], 0x1237, 0x1237, *tail[i], flags[i]] for i in range(n)]


def _fk(th2, th5):
    ax, ay = L * np.cos(th2), L * np.sin(th2)
    bx, by = L1 + L * np.cos(th5), L * np.sin(th5)
    dx, dy = bx - ax, by - ay
    d = np.hypot(dx, dy)
    h = np.sqrt(np.maximum(L * L - (d / 2) ** 2, 0.0))
    return (ax + bx) / 2 - h * dy / d, (ay + by) / 2 + h * dx / d


# -------------------------------------------------------------- real time

class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(None, use_errno=True)
_libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
_TS = _Timespec()
_TS_REF = ctypes.byref(_TS)
CLOCK_MONOTONIC, TIMER_ABSTIME = 1, 1


def sleep_until(deadline_ns: int) -> None:
    _TS.tv_sec, _TS.tv_nsec = divmod(deadline_ns, 1_000_000_000)
    while _libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, _TS_REF, None) == 4:  # EINTR
        pass


def go_realtime(pin: bool) -> tuple[list[str], list[int] | None]:
    """SCHED_FIFO, mlockall, timer slack, pinning: what was applied. Returns the
    CPUs left for the logger (None: not pinned)."""
    done, other = [], None
    cpus = sorted(os.sched_getaffinity(0))
    if pin and len(cpus) >= 2:
        os.sched_setaffinity(0, [cpus[-1]])
        other = cpus[:-1]
        done.append(f"loop pinned to CPU {cpus[-1]}, logger to {other}")
    if _libc.prctl(29, 1, 0, 0, 0) == 0:
        done.append("timer slack 1 ns")
    if _libc.mlockall(3) == 0:
        done.append("mlockall")
    else:
        done.append(f"mlockall refused ({os.strerror(ctypes.get_errno())})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        done.append("SCHED_FIFO 80")
    except OSError as exc:
        done.append(f"SCHED_FIFO refused ({exc.strerror})")
    return done, other


class Grid:
    """Absolute 1 kHz deadlines; a wake-up more than a period late skips the
    deadlines already gone (counted in `missed`) instead of running them in a
    burst, as the daemon's clock does, so one host pause is one late sample."""

    def __init__(self, period_ns: int = 1_000_000):
        self.period = period_ns
        self.deadline = time.monotonic_ns() + 10_000_000
        self.missed = 0

    def wait(self) -> int:
        period = self.period
        deadline = self.deadline + period
        now = time.monotonic_ns()
        if now - deadline > period:
            skip = (now - deadline) // period
            self.missed += skip
            deadline += skip * period
        if now < deadline:  # entering clock_nanosleep for a past deadline costs ~30 us here
            sleep_until(deadline)
        self.deadline = deadline
        return time.monotonic_ns() - deadline


def other_rt_processes() -> list[str]:
    """User processes other than this one running SCHED_FIFO/RR (they share our CPUs)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        policy, rtprio = int(fields[38]), int(fields[37])
        if policy in (1, 2) and cmd:  # kernel threads have no command line
            found.append(f"{entry} prio {rtprio}: {cmd[:80]}")
    return found


def leave_realtime() -> None:
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    os.sched_setaffinity(0, range(os.cpu_count() or 1))
    _libc.munlockall()


def pct(values, unit=1e3) -> dict:
    a = np.asarray(values, dtype=np.float64) / unit
    if a.size == 0:
        return {}
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"median": round(float(p50), 2), "p99": round(float(p99), 2), "p99.9": round(float(p999), 2),
            "max": round(float(a.max()), 2), "n": int(a.size)}


def _writer(path, other, **kw) -> LogWriter:
    return LogWriter(path, {"benchmark": "bench_log"}, {"benchmark": "bench_log.py"}, RATE,
                     overwrite=True, cpu_affinity=other, **kw)


# ------------------------------------------------------------------ sections

def bench_encoding(args) -> dict:
    """RT-side cost of each encoding, and file size / chunk stall per compression."""
    n = int(args.seconds * RATE)
    rows = Signals(args.seed).block(0, n)
    buf = bytearray(4096)
    pack_into = CYCLE_STRUCT.pack_into
    vals = [0] * len(NAMES)
    cdr_ns, json_ns = [], []
    pc = time.perf_counter_ns
    for row in rows[:20000]:
        vals[:] = row
        a = pc()
        pack_into(buf, 64, CDR_HEADER, *vals)
        b = pc()
        cdr_ns.append(b - a)
    dumps = json.dumps
    for row in rows[:20000]:
        vals[:] = row
        a = pc()
        data = dumps(dict(zip(NAMES, vals))).encode()
        b = pc()
        json_ns.append(b - a)
    result = {"records": n, "cdr_pack_into_us": pct(cdr_ns), "json_dumps_us": pct(json_ns),
              "cdr_record_bytes": CYCLE_SIZE, "json_record_bytes_median": len(data)}
    sizes = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench_log_"))
    for enc in ("cdr", "json"):
        for comp in ("none", "lz4", "zstd"):
            path = tmp / f"{enc}_{comp}.mcap"
            stalls = []
            if enc == "cdr":
                sink = McapSink(path, config_yaml=b"{}\n", metadata={}, rate_hz=RATE,
                                settings=LogSettings(compression=comp), run_id="bench", overwrite=True)
                sink.open()
                t0 = time.perf_counter()
                for i, row in enumerate(rows):
                    sink.cycle(CYCLE_STRUCT.pack(CDR_HEADER, *row), row[0], row[1])
                    if i % 1000 == 999:  # the logger flushes once a second of records
                        a = pc()
                        sink.maybe_flush(float("inf"))
                        stalls.append(pc() - a)
                sink.close()
            else:
                t0 = time.perf_counter()
                stalls = _write_json(path, rows, comp)
            elapsed = time.perf_counter() - t0
            size = path.stat().st_size
            sizes[f"{enc}+{comp}"] = {"MB_per_h": round(size / n * RATE * 3600 / 1e6, 1),
                                      "bytes_per_record": round(size / n, 1),
                                      "flush_stall_ms": pct(stalls, 1e6),
                                      "logger_cpu_percent_at_1kHz": round(100 * elapsed / (n / RATE), 2)}
            path.unlink()
    result["files"] = sizes
    result["what_if_zstd_chunks"] = _what_if(rows)
    return result


def _what_if(rows) -> dict:
    """MB/h of other layouts/levels, from the same rows framed as MCAP chunk
    records (+16 B/record of message index, as in the real file): for the
    decision on the size target (docs/log-benchmarks.md §1.1), not formats this package writes."""
    import struct

    import zstandard

    def framed(packed):
        out = []
        for start in range(0, len(packed), 1000):
            buf = bytearray()
            for k, data in enumerate(packed[start:start + 1000]):
                ns = (start + k) * 1_000_000
                buf += struct.pack("<BQHIQQ", 5, 22 + len(data), 1, start + k, ns, ns) + data
            out.append(bytes(buf))
        return out

    def mb_h(chunks, level):
        c = zstandard.ZstdCompressor(level=level)
        total = sum(len(c.compress(ch)) for ch in chunks)
        return round((total / len(rows) + 16) * RATE * 3600 / 1e6, 1)

    spec = framed([CYCLE_STRUCT.pack(CDR_HEADER, *r) for r in rows])
    nan = math.nan
    ctc = framed([CYCLE_STRUCT.pack(CDR_HEADER, *r[:18], nan, nan, nan, nan, nan, nan, *r[24:]) for r in rows])
    # format 1 (before fivebar_rt.log/2): every float a float64, 240 bytes
    v1 = struct.Struct("<4sQ" + "d" * 23 + "HH4x" + "dddd" + "I")
    return {"as_written_zstd3": mb_h(spec, 3), "zstd9": mb_h(spec, 9), "zstd19": mb_h(spec, 19),
            "no_sliding_or_drive_torque_zstd3": mb_h(ctc, 3),
            "format1_all_float64_zstd3": mb_h(framed([v1.pack(CDR_HEADER, *r) for r in rows]), 3)}


def _write_json(path, rows, comp) -> list:
    from mcap.writer import CompressionType, Writer

    schema = json.dumps({"type": "object", "properties": {n: {"type": "number"} for n in NAMES}}).encode()
    ctype = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[comp]
    stalls = []
    with open(path, "wb") as f:
        w = Writer(f, compression=ctype)
        w.start()
        ch = w.register_channel("/fivebar/cycle", "json", w.register_schema("fivebar_rt.Cycle", "jsonschema", schema))
        for i, row in enumerate(rows):
            ns = int(row[1] * 1e9)
            # NaN is not JSON: a Foxglove-readable file needs null
            rec = {k: (None if isinstance(v, float) and v != v else v) for k, v in zip(NAMES, row)}
            w.add_message(ch, ns, json.dumps(rec).encode(), ns)
            if i % 1000 == 999:
                a = time.perf_counter_ns()
                w.flush()
                stalls.append(time.perf_counter_ns() - a)
        w.finish()
    return stalls


def bench_rt(args) -> dict:
    """1 kHz for `seconds` in real time, logging every cycle."""
    n = int(args.seconds * RATE)
    print(f"generating {n} rows of realistic signals ...", file=sys.stderr)
    rows = Signals(args.seed).block(0, n)
    path = Path(args.out or tempfile.mkdtemp(prefix="bench_log_")) / "rt.mcap"
    cpus = sorted(os.sched_getaffinity(0))
    other = cpus[:-1] if args.pin and len(cpus) >= 2 else None
    w = _writer(path, other)
    w.start()
    applied, _ = go_realtime(args.pin)
    cost = np.zeros(n, dtype=np.int64)
    late = np.zeros(n, dtype=np.int64)
    vals = [0] * len(NAMES)
    pc = time.perf_counter_ns
    write = w.write_cycle
    others = other_rt_processes()
    grid = Grid()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for i in range(n):
            lateness = grid.wait()
            late[i] = lateness
            row = rows[i]
            for j in range(31):  # fresh objects, as a loop that computes them each cycle has
                vals[j] = row[j] + 0
            vals[26] = lateness / 1e3
            a = pc()
            write(vals)
            cost[i] = pc() - a
    finally:
        gc.enable()
        leave_realtime()
    w.close()
    size = path.stat().st_size
    log = read_log(path, strict=True)
    assert np.array_equal(log["cycle"], np.arange(n)), "cycles missing"
    result = {"seconds": args.seconds, "applied": applied, "other_rt_processes": others,
              "write_cycle_us": pct(cost), "wake_late_us": pct(late), "missed_deadlines": grid.missed,
              "dropped": w.dropped, "cycles_in_file": len(log), "file_bytes": size,
              "MB_per_h": round(size / args.seconds * 3600 / 1e6, 1), "file": str(path)}
    if not args.keep:
        path.unlink()
    return result


def bench_cold(args) -> dict:
    """What any Python work costs right after a 1 kHz wake-up on this machine:
    write_cycle, a bare pack_into a local buffer, and building the 32-tuple of
    the same values, each timed on its own cycle (round robin), next to the
    same three back to back in a tight loop. Separates the hand-off's own cost
    from the machine's post-wake slowness."""
    n = int(args.seconds * RATE)
    rows = Signals(args.seed).block(0, min(n, 20_000))
    path = Path(args.out or tempfile.mkdtemp(prefix="bench_log_")) / "cold.mcap"
    cpus = sorted(os.sched_getaffinity(0))
    other = cpus[:-1] if args.pin and len(cpus) >= 2 else None
    w = _writer(path, other, capacity=65536)
    w.start()
    applied, _ = go_realtime(args.pin)
    buf = bytearray(4096)
    pack_into = CYCLE_STRUCT.pack_into
    pc = time.perf_counter_ns
    after = {"write_cycle": [], "pack_into_local": [], "tuple_of_values": []}
    tight = {k: [] for k in after}
    vals = [0] * len(NAMES)
    gc.collect()
    gc.disable()
    try:
        grid = Grid()
        for i in range(n):
            grid.wait()
            row = rows[i % len(rows)]
            for j in range(31):
                vals[j] = row[j] + 0
            vals[0] = i
            k = i % 3
            a = pc()
            if k == 0:
                w.write_cycle(vals)
            elif k == 1:
                pack_into(buf, 0, CDR_HEADER, *vals)
            else:
                t = (CDR_HEADER, *vals)  # noqa: F841
            after[("write_cycle", "pack_into_local", "tuple_of_values")[k]].append(pc() - a)
        for i in range(30_000):
            vals[0] = n + i
            a = pc()
            w.write_cycle(vals, block=True)
            b = pc()
            pack_into(buf, 0, CDR_HEADER, *vals)
            c = pc()
            t = (CDR_HEADER, *vals)  # noqa: F841
            d = pc()
            tight["write_cycle"].append(b - a)
            tight["pack_into_local"].append(c - b)
            tight["tuple_of_values"].append(d - c)
    finally:
        gc.enable()
        leave_realtime()
    w.close()
    path.unlink()
    return {"seconds": args.seconds, "applied": applied,
            "first_work_after_wake_us": {k: pct(v) for k, v in after.items()},
            "tight_loop_us": {k: pct(v) for k, v in tight.items()}}


def bench_fast(args) -> dict:
    """`minutes` of records at `speed` x real time, never blocking: drops, size."""
    n = int(args.minutes * 60 * RATE)
    path = Path(args.out or tempfile.mkdtemp(prefix="bench_log_")) / "fast.mcap"
    sig = Signals(args.seed)
    w = _writer(path, None)
    w.start()
    vals = [0] * len(NAMES)
    period = 1e9 / (RATE * args.speed)
    block = 10_000
    t0 = time.monotonic_ns()
    max_pending = 0
    for b0 in range(0, n, block):
        rows = sig.block(b0, min(block, n - b0))
        for j, row in enumerate(rows):
            i = b0 + j
            if i % 50 == 0:  # pace in bursts of 50 (clock_nanosleep per record costs ~30 us on this VM)
                sleep_until(t0 + int(i * period))
                max_pending = max(max_pending, w.pending)
            vals[:] = row
            w.write_cycle(vals)
    elapsed = (time.monotonic_ns() - t0) / 1e9
    w.close()
    size = path.stat().st_size
    log = read_log(path, strict=True, fields=["cycle"])
    result = {"records": n, "speed": args.speed, "elapsed_s": round(elapsed, 1), "dropped": w.dropped,
              "cycles_in_file": len(log), "gaps": log.salvage.cycle_gaps, "max_ring_fill": max_pending,
              "ring_capacity": w.capacity, "file_bytes": size, "MB_per_h": round(size / n * RATE * 3600 / 1e6, 1)}
    # unpaced, block=True: the logger's throughput
    m = min(n, 200_000)
    rows = Signals(args.seed + 1).block(0, 20_000)
    path2 = path.with_name("flat_out.mcap")
    w = _writer(path2, None)
    w.start()
    t0 = time.perf_counter()
    for i in range(m):
        vals[:] = rows[i % len(rows)]
        vals[0] = i
        w.write_cycle(vals, block=True)
    w.close()
    result["logger_throughput_records_per_s"] = round(m / (time.perf_counter() - t0))
    if not args.keep:
        path.unlink()
    path2.unlink()
    return result


def bench_read(args) -> dict:
    """read_log speed on `minutes` of records (written with block=True), all
    fields, six fields, and a copy cut at 2/3 (salvage path)."""
    n = int(args.minutes * 60 * RATE)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_log_"))
    path = out / "read.mcap"
    sig = Signals(args.seed)
    with _writer(path, None) as w:
        for b0 in range(0, n, 10_000):
            for row in sig.block(b0, min(10_000, n - b0)):
                w.write_cycle(row, block=True)
    result = {"records": n, "file_bytes": path.stat().st_size}
    for label, fields in (("all_fields", None), ("six_fields", ["cycle", "t", "th2", "th5", "tau2", "tau5"])):
        t0 = time.perf_counter()
        log = read_log(path, fields=fields, strict=True)
        dt = time.perf_counter() - t0
        assert len(log) == n
        result[label] = {"seconds": round(dt, 2), "x_real_time": round(n / RATE / dt)}
    cut = out / "read_cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    t0 = time.perf_counter()
    log = read_log(cut)
    result["cut_at_two_thirds"] = {"seconds": round(time.perf_counter() - t0, 2), "report": log.salvage.text}
    path.unlink()
    cut.unlink()
    return result


def bench_wake(args) -> dict:
    """Wake lateness of a 1 kHz clock_nanosleep loop; logging on/off alternating
    every `block` seconds in the same run (the logger process runs throughout)."""
    n = int(args.seconds * RATE)
    rows = Signals(args.seed).block(0, 20_000)
    path = Path(args.out or tempfile.mkdtemp(prefix="bench_log_")) / "wake.mcap"
    cpus = sorted(os.sched_getaffinity(0))
    other = cpus[:-1] if args.pin and len(cpus) >= 2 else None
    w = _writer(path, other)
    w.start()
    applied, _ = go_realtime(args.pin)
    late = np.zeros(n, dtype=np.int64)
    on = np.zeros(n, dtype=bool)
    per_block = int(args.block * RATE)
    vals = [0] * len(NAMES)
    write = w.write_cycle
    nrows = len(rows)
    others = other_rt_processes()
    grid = Grid()
    missed = [0, 0]
    gc.collect()
    gc.freeze()
    gc.disable()
    written = 0
    try:
        for i in range(n):
            before = grid.missed
            lateness = grid.wait()
            late[i] = lateness
            logging = (i // per_block) % 2 == 0
            missed[logging] += grid.missed - before
            on[i] = logging
            vals[:] = rows[i % nrows]  # same work in both modes; only the hand-off differs
            vals[0] = written
            vals[1] = i * 1e-3
            vals[26] = lateness / 1e3
            if logging and not args.aa:
                write(vals)
                written += 1
    finally:
        gc.enable()
        leave_realtime()
    w.close()
    on_s, off_s = pct(late[on]), pct(late[~on])
    # p99 within each block, then the median over blocks: robust to the
    # machine's bursts (a host pause or another job hits a few blocks, not all)
    blocks = [(bool(on[k]), float(np.percentile(late[k:k + per_block], 99)) / 1e3)
              for k in range(0, n - per_block + 1, per_block)]
    block_on = [p for flag, p in blocks if flag]
    block_off = [p for flag, p in blocks if not flag]
    result = {"seconds": args.seconds, "block_s": args.block, "aa_control": args.aa, "applied": applied,
              "other_rt_processes": others + [p for p in other_rt_processes() if p not in others],
              "missed_deadlines_on": missed[1], "missed_deadlines_off": missed[0],
              "wake_late_us_logging_on": on_s, "wake_late_us_logging_off": off_s,
              "p99_difference_us": round(on_s["p99"] - off_s["p99"], 2),
              "blocks_each": len(block_on),
              "median_of_block_p99_us_on": round(float(np.median(block_on)), 2),
              "median_of_block_p99_us_off": round(float(np.median(block_off)), 2),
              "median_of_block_p99_difference_us": round(float(np.median(block_on) - np.median(block_off)), 2),
              "over_1ms_on": int(np.count_nonzero(late[on] > 1_000_000)),
              "over_1ms_off": int(np.count_nonzero(late[~on] > 1_000_000)),
              "dropped": w.dropped}
    path.unlink()
    return result


def bench_daemon(args) -> dict:
    """The daemon itself (`run --sim`, 1 kHz), rounds alternating without and with its LogWriter.

    Each round boots the simulated drives and tracks for `seconds`; rounds go off, on, off, on, ...
    so the machine's drift hits both alike. Reported per round: wake lateness (the issue's figure),
    the log hand-off on the loop's thread (`log` in the daemon's timing), drops and file size.
    The on − off difference of p99 is taken per adjacent pair; off − off of consecutive off rounds
    is the A/A control (the noise floor of the comparison on this machine)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_loop import daemon_case

    from fivebar_rt.config import CONFIG_DIR
    from fivebar_rt.daemon_config import load_daemon_config
    from fivebar_rt.model import FiveBar
    from fivebar_rt.rt import apply_realtime

    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    config = config.replace(safety=dataclasses.replace(config.safety, overrun_streak=10**9))
    if args.cpu is not None:    # away from another real-time process (the loop's CPU in the config is 1)
        config = config.replace(loop=dataclasses.replace(config.loop, cpus=(args.cpu,)))
    applied = apply_realtime(config.loop.rt_priority, config.loop.cpus, config.loop.lock_memory) or ["all applied"]
    robot = FiveBar(config.robot.robot)
    directory = Path(args.out or tempfile.mkdtemp(prefix="bench_log_daemon_"))
    rounds = []
    for k in range(2 * args.rounds):
        # --live: every round logs; the "on" rounds also serve the live view to a subscribed client
        logging = k % 2 == 1 or args.live
        live = args.live and k % 2 == 1
        log = client = None
        if logging:   # as `run` does: the logger is not pinned with the loop, and runs SCHED_OTHER
            settings = config.log.writer_settings() | ({"live_port": 0} if live else {})
            log = LogWriter(directory / f"round{k}.mcap", config, {}, config.loop.rate_hz,
                            linkage=(robot.geometry, robot.assembly), cpu_affinity=range(os.cpu_count()),
                            **settings)
            log.start()
            if live:
                client = subprocess.Popen([sys.executable, __file__, "live-client", log.live_url],
                                          stdout=subprocess.PIPE, text=True)
                client.stdout.readline()   # "subscribed": the view is sending before the round starts
        try:
            daemon, outcome = daemon_case(config, args.seconds, True, log=log)
        finally:
            if client is not None:
                client.terminate()
                client.wait(30)
            if log is not None:
                log.close()
        s = daemon.stats.summary()
        row = {"logging": logging, "live": live, "ended": outcome.reason, "cycles": s["cycles"],
               "wake_late_us": {q: round(s["wake_late"][q] / 1e3, 1) for q in ("median", "p99", "p999", "max")},
               "compute_us": {q: round(s["compute"][q] / 1e3, 1) for q in ("median", "p99")},
               "missed_deadlines": daemon.clock.missed}
        if logging:
            size = sum(p.stat().st_size for p in log.paths)
            row.update({"log_handoff_us": {q: round(s["log"][q] / 1e3, 2) for q in ("median", "p99", "p999", "max")},
                        "dropped": log.dropped, "cycles_in_file": len(read_log(log.paths[0], all_parts=True)),
                        "MB_per_h": round(size / (s["cycles"] / config.loop.rate_hz) * 3600 / 1e6, 1)})
            if not args.keep:
                for p in log.paths:
                    p.unlink()
        rounds.append(row)
        print(f"round {k}: logging {'on ' if logging else 'off'}{' + live view' if live else ''} "
              f"wake p99 {row['wake_late_us']['p99']} µs, compute median {row['compute_us']['median']} µs"
              + (f", hand-off p99 {row['log_handoff_us']['p99']} µs, dropped {row['dropped']}" if logging else ""),
              file=sys.stderr)
    p99 = [r["wake_late_us"]["p99"] for r in rounds]
    on_off = [p99[k + 1] - p99[k] for k in range(0, len(p99), 2)]
    off_off = [p99[k + 2] - p99[k] for k in range(0, len(p99) - 2, 2)]
    handoff = [r["log_handoff_us"]["p99"] for r in rounds if r["logging"]]
    compute = [r["compute_us"]["median"] for r in rounds]
    return {"seconds_per_round": args.seconds, "pairs": args.rounds, "applied": applied,
            "compared": "live view on vs off (logging in every round)" if args.live else "logging on vs off",
            "compute_median_on_minus_off_us": [round(compute[k + 1] - compute[k], 1) for k in range(0, len(compute), 2)],
            "p99_on_minus_off_us": on_off, "median_on_minus_off_us": round(float(np.median(on_off)), 1),
            "p99_off_minus_off_us (A/A)": off_off,
            "median_off_minus_off_us (A/A)": round(float(np.median(off_off)), 1) if off_off else None,
            "log_handoff_p99_us_per_round": handoff, "median_log_handoff_p99_us": round(float(np.median(handoff)), 2),
            "dropped_total": sum(r.get("dropped", 0) for r in rounds), "rounds": rounds}


def live_client(url: str) -> int:
    """A Foxglove-protocol client subscribed to every channel, discarding what it gets (until SIGTERM)."""
    import asyncio

    import websockets

    async def watch():
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            channels = []
            while len(channels) < 3:
                message = json.loads(await ws.recv())
                if message["op"] == "advertise":
                    channels += message["channels"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]}))
            print("subscribed", flush=True)
            while True:
                await ws.recv()
    asyncio.run(watch())
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["encoding", "rt", "cold", "fast", "read", "wake", "daemon", "all", "live-client"])
    p.add_argument("url", nargs="?", help="live-client: the live view's ws:// URL")
    p.add_argument("--live", action="store_true",
                   help="daemon: compare the live view on (a client subscribed to every channel) against off")
    p.add_argument("--seconds", type=float, default=None, help="run length (encoding: 60, rt: 60, wake: 120, daemon: 30 per round)")
    p.add_argument("--minutes", type=float, default=10.0, help="fast, read: minutes of records")
    p.add_argument("--speed", type=float, default=5.0, help="fast: multiple of real time")
    p.add_argument("--block", type=float, default=2.0, help="wake: seconds per on/off block")
    p.add_argument("--aa", action="store_true",
                   help="wake: control run, no records in either block (the noise floor of the comparison)")
    p.add_argument("--no-pin", dest="pin", action="store_false", help="do not pin loop and logger to CPUs")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5, help="daemon: pairs of rounds, logging off then on")
    p.add_argument("--cpu", type=int, help="daemon: pin the loop to this CPU instead of the config's")
    p.add_argument("--out", help="directory for the files (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the rt/fast files")
    p.add_argument("--json", help="also write the results to this file")
    args = p.parse_args(argv)
    if args.what == "live-client":
        return live_client(args.url)
    header = {"command": " ".join([Path(sys.executable).name, *sys.argv]),
              "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
              "host": socket.gethostname(), "cpus": os.cpu_count(), "machine": platform.platform(),
              "python": platform.python_version(), "cpu": _cpu_model()}
    results = {"header": header}
    defaults = {"encoding": 60.0, "rt": 60.0, "wake": 120.0, "cold": 15.0, "daemon": 30.0}
    for what in (["encoding", "rt", "cold", "fast", "read", "wake"] if args.what == "all" else [args.what]):
        sub = argparse.Namespace(**vars(args))
        if sub.seconds is None:
            sub.seconds = defaults.get(what, 60.0)
        print(f"== {what}", file=sys.stderr)
        results[what] = {"encoding": bench_encoding, "rt": bench_rt, "cold": bench_cold, "fast": bench_fast,
                         "read": bench_read, "wake": bench_wake, "daemon": bench_daemon}[what](sub)
        _show(what, results[what])
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    _show("run", header)
    return 0


def _show(title: str, result: dict, indent: str = "") -> None:
    print(f"{indent}{title}:")
    for key, value in result.items():
        if isinstance(value, dict) and any(isinstance(v, dict) for v in value.values()):
            _show(key, value, indent + "  ")
        else:
            print(f"{indent}  {key}: {json.dumps(value)}")


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    sys.exit(main())
