"""fivebar_rt.rt: deadline arithmetic, gc policy, timing stats, real-time settings.

No assertion here depends on how promptly this noisy VM wakes a thread: the
deadline grid is integer arithmetic, lateness is only checked for sign, and
the one test that blocks a cycle allows ±1 missed period. Settings that
change a thread's scheduling run in a child process, never in pytest's.
"""
from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from fivebar_rt import rt

CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23


def has_capabilities(*bits: int) -> bool:
    with open("/proc/self/status") as status:
        effective = next(int(line.split()[1], 16) for line in status if line.startswith("CapEff:"))
    return all(effective >> bit & 1 for bit in bits)


def run_child(code: str) -> dict:
    """Run `code` in a fresh interpreter; it prints one JSON object."""
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


# Starts from the default scheduler (a child inherits its parent's policy),
# lowers the limits that let an unprivileged process go real-time, then drops
# root (and with it every capability) when it has it. Imports come first:
# the unprivileged user may not read the interpreter's files.
DROP_PRIVILEGES = """
    import json, os, resource
    from fivebar_rt import rt
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 * 1024, 64 * 1024))
    if os.geteuid() == 0:
        os.setgroups([])
        os.setgid(65534)
        os.setuid(65534)
"""


@pytest.mark.parametrize("use_clock_nanosleep", [True, False], ids=["clock_nanosleep", "time.sleep"])
def test_deadlines_advance_by_exactly_one_period_and_never_wake_early(use_clock_nanosleep):
    clock = rt.DeadlineClock(0.002, use_clock_nanosleep=use_clock_nanosleep)
    t0 = time.monotonic_ns()
    clock.start(t0)
    assert clock.deadline_ns == t0 == clock.origin_ns
    for k in range(1, 21):
        late = clock.wait()
        assert late >= 0
        # one period per wait, plus the deadlines a host stall made us skip (none on a quiet machine)
        assert clock.deadline_ns == t0 + (k + clock.missed) * 2_000_000


def test_period_is_rounded_to_whole_nanoseconds():
    assert rt.DeadlineClock(1 / 3000).period_ns == 333_333
    with pytest.raises(ValueError, match="period must be positive"):
        rt.DeadlineClock(0.0)


def test_deadline_past_by_less_than_a_period_runs_at_once_and_misses_nothing():
    period = 1_000_000_000
    clock = rt.DeadlineClock(1.0)
    t0 = time.monotonic_ns() - period - period // 2   # next deadline: half a period ago
    clock.start(t0)
    late = clock.wait()
    assert period // 2 <= late < period                # returned without sleeping to the next one
    assert clock.deadline_ns == t0 + period
    assert clock.missed == 0


def test_deadlines_long_past_are_counted_not_run_and_the_grid_is_kept():
    period = 500_000_000
    clock = rt.DeadlineClock(0.5)
    t0 = time.monotonic_ns() - 10 * period - period // 50
    clock.start(t0)
    # Deadlines t0+1P .. t0+10P are past; t0+11P is 490 ms ahead: the margin a stall before wait() can take
    # (a stall only moves time on, so t0+10P being only just past is no risk).
    late = clock.wait()
    assert late >= 0
    assert clock.missed == 10
    assert clock.deadline_ns == t0 + 11 * period
    assert clock.wait() >= 0 and clock.deadline_ns == t0 + 12 * period


def test_a_cycle_blocked_for_3_5_periods_misses_3_and_stays_on_the_grid():
    period = 20_000_000
    clock = rt.DeadlineClock(0.02)
    clock.start()
    clock.wait()
    time.sleep(3.5 * period / 1e9)
    blocked_until = time.monotonic_ns()
    clock.wait()
    assert clock.missed >= 3                           # ≥ 2.5 periods behind: 3 deadlines gone (more if stalled)
    assert (clock.deadline_ns - clock.origin_ns) % period == 0
    assert clock.deadline_ns > blocked_until           # re-phased into the future, no burst
    assert clock.deadline_ns == clock.origin_ns + (1 + clock.missed + 1) * period


def test_wait_sleeps_through_signals_to_its_deadline():
    received = []
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: received.append(signum))
    signal.setitimer(signal.ITIMER_REAL, 0.01, 0.01)
    try:
        clock = rt.DeadlineClock(0.5)                 # 50 SIGALRMs: a 200 ms stall merges some 20 of them into one
        clock.start()
        late = clock.wait()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0, 0)
        signal.signal(signal.SIGALRM, previous)
    assert len(received) >= 3                         # the sleep was interrupted, repeatedly
    assert late >= 0                                  # and still did not end before the deadline


def test_hot_paths_keep_nothing_per_cycle():
    stats = rt.TimingStats(0.001, capacity=100)
    clock = rt.DeadlineClock(1.0)
    clock.start()
    reached = clock.deadline_ns - clock.period_ns     # next deadline already reached: no sleep

    def cycles(n: int) -> None:
        for i in range(n):
            stats.record(100_000 + i, 200_000, 300_000, 1_200_000 if i % 2 else 500_000)
            clock.deadline_ns = reached
            clock.wait()

    with rt.gc_frozen():
        cycles(100)                                   # warm-up: specialising the bytecode allocates
        blocks, tracked = sys.getallocatedblocks(), gc.get_count()[0]
        cycles(10_000)
        # One object kept per cycle would be 10 000; a handful is the interpreter's own.
        assert sys.getallocatedblocks() - blocks < 20
        assert gc.get_count()[0] - tracked < 5


def test_gc_frozen_keeps_the_collector_out_and_restores_it():
    assert gc.isenabled()
    with rt.gc_frozen():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        collections = gc.get_stats()[0]["collections"]
        garbage = [[] for _ in range(20 * gc.get_threshold()[0])]
        assert gc.get_stats()[0]["collections"] == collections
        del garbage
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_gc_frozen_leaves_a_disabled_collector_disabled():
    gc.disable()
    try:
        with rt.gc_frozen():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_timing_stats_percentiles_match_numpy_over_the_last_capacity_cycles():
    capacity = 1000
    stats = rt.TimingStats(0.001, capacity=capacity)
    rng = np.random.default_rng(7)
    data = {metric: rng.integers(0, 900_000, size=1500) for metric in rt.METRICS}
    for i in range(1500):
        stats.record(*(int(data[metric][i]) for metric in rt.METRICS[:4]))
        stats.record_log(int(data["log"][i]))
    summary = stats.summary()
    assert summary["cycles"] == 1500 and summary["window"] == capacity
    for metric in rt.METRICS:
        recent = data[metric][-capacity:]
        np.testing.assert_array_equal(stats.window(metric), recent)
        expected = np.percentile(recent, [50, 99, 99.9])
        got = [summary[metric][key] for key in ("median", "p99", "p999")]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
        assert summary[metric]["max"] == recent.max()


def test_log_hand_off_time_belongs_to_the_cycle_recorded_last_and_is_zero_when_not_logged():
    stats = rt.TimingStats(0.001, capacity=3)
    for cycle in range(7):                       # wraps the ring twice
        stats.record(1, 2, 3, 4)
        if cycle % 2 == 0:
            stats.record_log(100 + cycle)
    # the last three cycles: 4 (logged), 5 (not), 6 (logged)
    np.testing.assert_array_equal(stats.window("log"), [104, 0, 106])
    assert stats.summary()["log"]["max"] == 106


def test_timing_stats_before_the_ring_fills():
    stats = rt.TimingStats(0.001, capacity=1000)
    for total in (100, 300, 200):
        stats.record(0, 0, 0, total)
    # Linear interpolation between ranks, as numpy.percentile: 200 + 0.98 * 100.
    assert stats.summary()["total"] == {"median": 200.0, "p99": pytest.approx(298.0),
                                        "p999": pytest.approx(299.8), "max": 300.0}


def test_overruns_are_attributed_to_late_wake_or_slow_cycle():
    us = 1000
    stats = rt.TimingStats(0.001)
    assert stats.record(100 * us, 200 * us, 300 * us, 900 * us) is None
    # 600 µs late, 500 µs of its own: it would have fitted had it woken on time.
    assert stats.record(600 * us, 300 * us, 200 * us, 1100 * us) == "late_wake"
    # On time, but the TPDO wait plus the code took 1.1 ms alone.
    assert stats.record(50 * us, 600 * us, 500 * us, 1150 * us) == "slow_cycle"
    assert stats.overrun_streak == 2
    assert stats.overruns == {"late_wake": 1, "slow_cycle": 1}
    assert stats.record(10 * us, 100 * us, 100 * us, 1000 * us) is None   # exactly the period fits
    assert stats.overrun_streak == 0
    stats.overrun("slow_cycle")
    assert stats.summary()["overruns"] == {"late_wake": 1, "slow_cycle": 2}
    with pytest.raises(ValueError, match="overrun kind must be"):
        stats.overrun("late")


def test_measure_wake_lateness_accounts_for_every_deadline():
    result = rt.measure_wake_lateness(0.01, 0.3)
    assert result.period_ns == 10_000_000
    assert result.lateness_ns.size + result.missed >= 30
    assert (result.lateness_ns >= 0).all()
    assert set(result.summary()) == {"median", "p99", "p999", "max"}


def test_impossible_cpu_set_is_a_warning_not_an_error():
    out = run_child("""
        import json
        from fivebar_rt import rt
        print(json.dumps(rt.apply_realtime(None, (4096,), False)))
    """)
    assert out == ["CPU affinity [4096] not applied: Invalid argument"]


def test_unprivileged_process_gets_warnings_and_keeps_its_scheduler():
    out = run_child(DROP_PRIVILEGES + """
        warnings = rt.apply_realtime(50, None, True)
        print(json.dumps({"warnings": warnings, "policy": os.sched_getscheduler(0),
                          "slack": int(open("/proc/self/timerslack_ns").read())}))
    """)
    assert out["policy"] == os.SCHED_OTHER
    assert len(out["warnings"]) == 2
    fifo, memory = sorted(out["warnings"], key=lambda w: not w.startswith("SCHED_FIFO"))
    assert fifo == ("SCHED_FIFO priority 50 not applied: Operation not permitted "
                    "(needs CAP_SYS_NICE or LimitRTPRIO)")
    assert memory.startswith("memory not locked (mlockall): ")
    assert memory.endswith("(needs CAP_IPC_LOCK or LimitMEMLOCK=infinity)")
    assert out["slack"] == 1                          # timer slack needs no privilege


@pytest.mark.skipif(not has_capabilities(CAP_SYS_NICE, CAP_IPC_LOCK),
                    reason="needs CAP_SYS_NICE and CAP_IPC_LOCK")
def test_privileged_process_gets_every_setting():
    out = run_child("""
        import json, os
        from fivebar_rt import rt
        warnings = rt.apply_realtime(10, (0,), True)
        locked_kb = next(int(line.split()[1]) for line in open("/proc/self/status")
                         if line.startswith("VmLck:"))
        print(json.dumps({"warnings": warnings, "policy": os.sched_getscheduler(0),
                          "priority": os.sched_getparam(0).sched_priority,
                          "cpus": sorted(os.sched_getaffinity(0)), "locked_kb": locked_kb,
                          "slack": int(open("/proc/self/timerslack_ns").read())}))
    """)
    assert out["warnings"] == []
    assert (out["policy"], out["priority"], out["cpus"]) == (os.SCHED_FIFO, 10, [0])
    assert out["slack"] in (0, 1)                     # Linux >= 6.7 gives real-time tasks no slack
    assert out["locked_kb"] > 1000                    # the interpreter's pages, at least


def test_cpu_latency_limit_without_access_is_a_warning():
    out = run_child(DROP_PRIVILEGES + """
        with rt.cpu_latency_limit(0) as warning:
            print(json.dumps(warning))
    """)
    assert out.startswith("CPU latency limit 0 µs not applied: /dev/cpu_dma_latency: ")


@pytest.mark.skipif(not os.access(rt.CPU_LATENCY_DEVICE, os.R_OK | os.W_OK),
                    reason="needs access to /dev/cpu_dma_latency")
def test_cpu_latency_limit_holds_the_request_while_open():
    def current_limit_us() -> int:
        with open(rt.CPU_LATENCY_DEVICE, "rb") as device:
            return int.from_bytes(device.read(4), sys.byteorder, signed=True)

    before = current_limit_us()
    with rt.cpu_latency_limit(123) as warning:
        assert warning is None
        assert current_limit_us() == min(before, 123)   # the kernel keeps the lowest request
    assert current_limit_us() == before


def test_own_slowness_is_a_fault_only_when_sustained_over_the_window():
    period = 1_000_000
    judge = rt.OwnSlowness(period, window=100)
    own, off_cpu, fine = (True, 900_000), (True, 200_000), (False, 300_000)
    # a host pause: 20 slow cycles that used our CPU in a row, among fine ones: never a streak
    assert max(judge.update(*c) for c in [fine] * 200 + [own] * 20 + [fine] * 200) == 0
    # slow cycles spent off the CPU never count, however many
    assert max(judge.update(*off_cpu) for _ in range(500)) == 0
    # code too slow: every cycle slow on our CPU; the streak shows once half the window is such cycles
    streaks = [judge.update(*own) for _ in range(60)]
    assert streaks.index(next(s for s in streaks if s)) == 49 and streaks[49] == 50 and streaks[-1] == 60
    assert judge.update(*fine) == 0                    # one good cycle ends the streak
    with pytest.raises(ValueError):
        rt.OwnSlowness(period, window=0)


def test_own_slowness_leaves_out_work_done_elsewhere_on_the_thread():
    """The in-process simulated drives' share of a cycle (hardware on a robot) is not the loop's."""
    drives = {"ns": 0}
    judge = rt.OwnSlowness(1_000_000, window=10, elsewhere_ns=lambda: drives["ns"])
    streaks = []
    for _ in range(20):
        drives["ns"] += 700_000                     # 0.9 ms of CPU, 0.7 ms of it the drives'
        streaks.append(judge.update(True, 900_000))
    assert max(streaks) == 0
    judge.elsewhere_ns = None                       # the same cycles, all counted as ours
    assert max(judge.update(True, 900_000) for _ in range(20)) == 20


CAP_SYS_RESOURCE = 24


@pytest.mark.skipif(os.geteuid() != 0 or not has_capabilities(CAP_SYS_RESOURCE),
                    reason="needs root with CAP_SYS_RESOURCE to set the limits before dropping root")
def test_limits_without_capabilities_give_sched_fifo_clamped_to_rlimit_rtprio():
    # How the systemd unit runs the daemon: no capability, only LimitRTPRIO=.
    out = run_child(DROP_PRIVILEGES.replace("RLIMIT_RTPRIO, (0, 0))", "RLIMIT_RTPRIO, (20, 20))") + """
        warnings = rt.apply_realtime(50, None, False)
        print(json.dumps({"warnings": warnings, "policy": os.sched_getscheduler(0),
                          "priority": os.sched_getparam(0).sched_priority}))
    """)
    assert out["warnings"] == ["SCHED_FIFO priority 50 clamped to 20: RLIMIT_RTPRIO 20 (LimitRTPRIO=)"]
    assert (out["policy"], out["priority"]) == (os.SCHED_FIFO, 20)


@pytest.mark.skipif(not has_capabilities(CAP_SYS_NICE), reason="needs CAP_SYS_NICE")
@pytest.mark.parametrize("asked, applied", [(1000, 99), (0, 1), (-5, 1)])
def test_priority_outside_sched_fifo_range_is_clamped_with_a_warning(asked, applied):
    out = run_child(f"""
        import json, os, resource
        from fivebar_rt import rt
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, resource.getrlimit(resource.RLIMIT_RTPRIO)[1]))
        warnings = rt.apply_realtime({asked}, None, False)
        print(json.dumps({{"warnings": warnings, "priority": os.sched_getparam(0).sched_priority}}))
    """)
    assert out == {"warnings": [f"SCHED_FIFO priority {asked} clamped to {applied}: SCHED_FIFO's range 1..99"],
                   "priority": applied}
