"""The operator socket's cost to the loop: wake lateness idle vs a status client hammering, in the same run.

    sudo .venv/bin/python benchmarks/bench_operator.py [--seconds 20] [--clients 1]

One daemon run, as `run --sim` does it (1 kHz, simulated drives answering on
the loop's thread, the config's real-time settings), tracking a circle
through five windows of --seconds each:

  1. idle: the socket is open and polled every cycle, nobody connects;
  2. hammer: --clients processes send `status` requests back to back
     (each waits for its reply, then asks again), served by the loop's
     thread between cycles: what the daemon does;
  3. idle again;
  4. the same hammer, served instead by a thread of the daemon process that
     sleeps in poll() and answers with the same handler: the design the
     daemon rejects (docs/architecture.md §5: a thread holding the GIL delays the loop);
  5. idle again (the VM's jitter drifts: compare 2 and 4 with their neighbours).

The first 0.5 s of each window are left out (a window's start is a switch).
Prints, per window, the loop's wake lateness and cycle time; for window 2
the wake lateness of cycles that follow an answering poll; the cost of the
socket's poll on the loop's thread; the clients' round-trip times.
Markdown, for docs/operator.md.

    sudo .venv/bin/python benchmarks/bench_operator.py --flood 300 [--seconds 10]

The same daemon run, instead through three windows: idle; a flood (one
process holding --flood connections open, each trickling a byte of an
unfinished request every 0.3 s and reconnecting whenever dropped: issue 9
§2's attack) with a probe process sending `stop` every 100 ms through the
real client; and a last `estop` in the flood, which ends the run (exit 14).
The probes are answered by the benchmark's wrapper around the daemon's
handler, which records when it was called and does not stop (so one run
gives many samples); everything up to that call is the daemon's own path.
The act latency is from the probe's `connect` to the handler's call (one
CLOCK_MONOTONIC across processes); the torque is zero from the next cycle,
≤ 1 period later. Also the loop's wake lateness, the poll's cost and the
connections the flood made, per window.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from fivebar_rt.config import CONFIG_DIR  # noqa: E402
from fivebar_rt.daemon_config import load_daemon_config  # noqa: E402
from fivebar_rt.fieldbus import Master  # noqa: E402
from fivebar_rt.loop import Daemon, simulated_drives  # noqa: E402
from fivebar_rt.ops.server import ControlServer  # noqa: E402


def flood(path: str, connections: int, seconds: float, trickle_s: float = 0.3) -> None:
    """Client process: hold `connections` connections open to the socket, each sending one byte of a request line
    that never ends every trickle_s, reconnecting at once whenever the server drops one (the attack of issue 9 §2).
    One JSON line on stdout once `connections` connections were made ({"flooding": n, "open": held now}), one
    at the end (counts).
    Ends after `seconds`, on SIGTERM, or when stdin closes."""
    import selectors
    import signal

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    partial = b'{"cmd": "status", "by": "' + b"x" * 400       # never a newline; shorter than a request may be
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin, selectors.EVENT_READ, None)
    socks: dict[socket.socket, list] = {}                       # sock -> [bytes sent, next trickle time]
    made = drops = refused = 0
    announced = False
    end = time.monotonic() + seconds

    def connect() -> bool:
        nonlocal made, refused
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.setblocking(False)
        try:
            sock.connect(path)
        except OSError:                                          # EAGAIN: backlog full; try again next round
            sock.close()
            refused += 1
            return False
        made += 1
        socks[sock] = [0, time.monotonic() + trickle_s]
        sel.register(sock, selectors.EVENT_READ, sock)
        return True

    try:
        while time.monotonic() < end:
            for _ in range(connections - len(socks)):
                if not connect():
                    break
            if not announced and made >= connections:             # as many made as asked: the flood is on
                print(json.dumps({"flooding": connections, "open": len(socks)}), flush=True)
                announced = True
            now = time.monotonic()
            for sock, state in socks.items():
                if now >= state[1]:
                    try:
                        sock.send(partial[state[0] % len(partial):][:1])
                    except OSError:
                        pass                                     # dropped: its EOF shows up below
                    state[0] += 1
                    state[1] = now + trickle_s
            for key, _ in sel.select(0.01):
                if key.data is None:                             # stdin: closed or anything typed ends it
                    return
                sock = key.data
                sel.unregister(sock)
                del socks[sock]
                sock.close()
                drops += 1                                       # the server answered (busy / evicted) or closed
    finally:
        print(json.dumps({"connections_made": made, "dropped_by_server": drops, "backlog_full": refused}), flush=True)


def probe(path: str, start_ns: int, end_ns: int) -> None:
    """Client process: `stop` every 100 ms from start_ns, then one `estop` at end_ns; JSON (send/reply times)."""
    from fivebar_rt.ops.client import OperatorError, request

    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    while time.monotonic_ns() < start_ns:
        time.sleep(0.01)
    sent = []
    k = 0
    while time.monotonic_ns() < end_ns:
        t0 = time.monotonic_ns()
        try:
            ok = request(path, "stop", 5.0, by=f"bench-probe-{k}")["ok"]
        except OperatorError as exc:
            ok = str(exc)
        sent.append([f"bench-probe-{k}", t0, time.monotonic_ns(), ok])
        k += 1
        time.sleep(max(0.0, 0.1 - (time.monotonic_ns() - t0) / 1e9))
    t0 = time.monotonic_ns()
    try:
        ok = request(path, "estop", 5.0, by="bench-estop")["ok"]
    except OperatorError as exc:
        ok = str(exc)
    sent.append(["bench-estop", t0, time.monotonic_ns(), ok])
    print(json.dumps(sent))


def flood_main(args, config) -> None:
    """The flood run (see the module doc)."""
    window_ns = int(args.seconds * 1e9)
    lead_ns = 3_000_000_000
    period = 1.0 / config.loop.rate_hz
    folder = tempfile.mkdtemp(prefix="fbbench-", dir="/tmp")
    sock = os.path.join(folder, "c.sock")
    bus, drives = simulated_drives(config, None, period)
    master = Master(bus, config.profile, (config.axes.motor2, config.axes.motor5), period, service=drives.poll)
    server = ControlServer(sock)
    flooder = prober = None
    handled: dict[str, int] = {}
    try:
        master.boot(3.0)
        master.configure()
        master.start()
        drives.stop_thread()
        total_s = (lead_ns + 3 * window_ns) / 1e9 + 10.0
        daemon = Daemon(config, master, duration_s=total_s, out=lambda text: None, server=server)
        t0 = time.monotonic_ns()
        edge = [t0 + lead_ns + k * window_ns for k in range(3)]
        operator = daemon._operator

        def wrapped(cmd, request, peer):
            by = request.get("by") or ""
            if by.startswith("bench-"):
                handled[by] = time.monotonic_ns()
            if by.startswith("bench-probe-"):
                return {"accepted": "stop", "cycle": daemon.cycle - 1, "pid": os.getpid(), "note": "probe"}
            return operator(cmd, request, peer)
        daemon._operator = wrapped
        timed = TimedPoll(server, int((total_s + 5) * config.loop.rate_hz), 0, 0)
        server.poll = timed
        flooder = subprocess.Popen([sys.executable, __file__, "--flood-client", sock, str(args.flood),
                                    str(total_s + 10), "--start-ns", str(edge[1])], stdin=subprocess.PIPE,
                                   stdout=subprocess.PIPE, text=True)
        # The probes start 1 s into the flood window (the flood is held by then), the estop at its end.
        prober = subprocess.Popen([sys.executable, __file__, "--probe", sock, str(edge[1] + 1_000_000_000),
                                   str(edge[2])], stdout=subprocess.PIPE, text=True)
        outcome = daemon.run()
        probes = json.loads(prober.communicate(timeout=60)[0])
        flooder.stdin.close()
        flood_counts = json.loads(flooder.stdout.read().splitlines()[-1])
        flooder.wait(60)
        stop_cycle = daemon.seq.stop_started_cycle
    finally:
        for p in (flooder, prober):
            if p is not None and p.poll() is None:
                p.kill()
        server.close()
        drives.stop_thread()   # the master's shutdown polls them itself (its service), as the daemon's does
        master.shutdown()
        drives.close()
        drives.bus.shutdown()
        bus.shutdown()
        os.rmdir(folder) if os.path.isdir(folder) and not os.listdir(folder) else None

    n = min(timed.n, daemon.stats.cycles)
    at = np.frombuffer(timed.at, dtype=np.int64)[:n]
    took = np.frombuffer(timed.took, dtype=np.int64)[:n]
    wake = daemon.stats.window("wake_late")[-n:]
    total = daemon.stats.window("total")[-n:]
    print(f"# operator socket under a flood of {args.flood} connections, {platform.node()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"# policy of the loop thread: {os.sched_getscheduler(0)} (1 = SCHED_FIFO), outcome: {outcome.reason} "
          f"(exit code {outcome.exit_code}); flood: {flood_counts}; server evicted {server.evicted}")
    print()
    print("| window | cycles | wake late median (µs) | p99 (µs) | max (µs) | total p99 (µs) | poll() median (µs) "
          "| poll() p99 (µs) | poll() max (µs) |")
    print("|---|---|---|---|---|---|---|---|---|")
    skip_ns = 500_000_000
    for name, start, end in (("idle", edge[0], edge[1]),
                             (f"{args.flood} connections trickling, stop probes every 100 ms", edge[1], edge[2])):
        sel = (at >= start + skip_ns) & (at < end)
        w, t, p = wake[sel], total[sel], took[sel]
        print(f"| {name} | {sel.sum()} | {us(w, 50):.1f} | {us(w, 99):.1f} | {us(w, 100):.1f} | {us(t, 99):.1f} "
              f"| {us(p, 50):.1f} | {us(p, 99):.1f} | {us(p, 100):.1f} |")
    lat = np.array([handled[by] - t0 for by, t0, _, ok in probes if ok is True and by in handled], dtype=np.int64)
    rtt = np.array([t1 - t0 for by, t0, t1, ok in probes if ok is True], dtype=np.int64)
    failed = [ok for *_, ok in probes if ok is not True]
    print()
    print(f"stop probes through the flood: {len(rtt)} answered, {len(failed)} failed {failed[:3]}; connect → "
          f"handler (act) median {us(lat, 50) / 1e3:.2f} ms, p99 {us(lat, 99) / 1e3:.2f} ms, "
          f"max {us(lat, 100) / 1e3:.2f} ms; "
          f"round trip median {us(rtt, 50) / 1e3:.2f} ms, p99 {us(rtt, 99) / 1e3:.2f} ms, max {us(rtt, 100) / 1e3:.2f} ms")
    by, t0, t1, ok = probes[-1]
    if by in handled:
        print(f"estop through the flood: {'accepted' if ok is True else ok}; connect → handler "
              f"{(handled[by] - t0) / 1e6:.2f} ms (torque zero from the next cycle), reply after "
              f"{(t1 - t0) / 1e6:.2f} ms; stop sequence from cycle {stop_cycle}; outcome exit code {outcome.exit_code}")
    else:
        print(f"estop through the flood: never reached the handler ({ok})")


def hammer(path: str, start_ns: int, end_ns: int) -> None:
    """Client process: `status` back to back between start_ns and end_ns (CLOCK_MONOTONIC); JSON to stdout."""
    from fivebar_rt.ops.client import OperatorError, request

    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    while time.monotonic_ns() < start_ns:
        time.sleep(0.01)
    rtt, errors = [], 0
    while time.monotonic_ns() < end_ns:
        t0 = time.monotonic_ns()
        try:
            ok = request(path, "status", 1.0)["ok"]
        except OperatorError:
            ok = False
        rtt.append(time.monotonic_ns() - t0)
        errors += not ok
    print(json.dumps({"rtt_ns": rtt, "errors": errors}))


class TimedPoll:
    """Wraps ControlServer.poll, called once per cycle by the loop: per call, the time it started, how long it
    took and whether it answered. Between thread_from_ns and thread_until_ns the loop does not poll: a thread
    serves the socket instead."""

    def __init__(self, server: ControlServer, capacity: int, thread_from_ns: int, thread_until_ns: int):
        self.server, self.poll = server, server.poll
        self.at = array("q", bytes(8 * capacity))
        self.took = array("q", bytes(8 * capacity))
        self.answered = array("b", bytes(capacity))
        self.n = 0
        self.thread_from_ns, self.thread_until_ns = thread_from_ns, thread_until_ns
        self.thread = None
        self.stop = threading.Event()

    def __call__(self, handler, timeout_ms=0, slack_until_ns=None):
        t0 = time.monotonic_ns()
        if self.thread_from_ns <= t0 < self.thread_until_ns:
            if self.thread is None:
                self.thread = threading.Thread(target=self._serve, args=(handler,), daemon=True)
                self.thread.start()
            answered = 0
        else:
            if self.thread is not None and self.thread.is_alive():
                self.stop.set()
                self.thread.join()
            answered = self.poll(handler, timeout_ms, slack_until_ns)
        i = self.n
        if i < len(self.at):
            self.at[i], self.took[i], self.answered[i] = t0, time.monotonic_ns() - t0, answered
            self.n = i + 1
        return answered

    def _serve(self, handler):
        # Threads inherit the loop's SCHED_FIFO and CPU pinning: a server thread would drop both.
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, range(os.cpu_count()))
        while not self.stop.is_set():
            self.poll(handler, 50)


def us(values, q):
    return float(np.percentile(values, q)) / 1e3 if len(values) else float("nan")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each window (s)")
    parser.add_argument("--clients", type=int, default=1, help="client processes in the hammer window")
    parser.add_argument("--hammer", nargs=3, metavar=("PATH", "START_NS", "END_NS"), help=argparse.SUPPRESS)
    parser.add_argument("--flood", type=int, metavar="N", help="the flood run with N connections (module doc)")
    parser.add_argument("--flood-client", nargs=3, metavar=("PATH", "CONNECTIONS", "SECONDS"),
                        help="run only the flooding client (the tests use it)")
    parser.add_argument("--start-ns", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--probe", nargs=3, metavar=("PATH", "START_NS", "END_NS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.hammer:
        return hammer(args.hammer[0], int(args.hammer[1]), int(args.hammer[2]))
    if args.probe:
        return probe(args.probe[0], int(args.probe[1]), int(args.probe[2]))
    if args.flood_client:
        while time.monotonic_ns() < args.start_ns:
            time.sleep(0.01)
        return flood(args.flood_client[0], int(args.flood_client[1]), float(args.flood_client[2]))

    config = load_daemon_config(CONFIG_DIR / "fivebar.yaml")
    config = config.replace(safety=dataclasses.replace(config.safety, overrun_streak=10**9))   # count, don't stop
    if args.flood:
        return flood_main(args, config)
    window_ns = int(args.seconds * 1e9)
    lead_ns = 3_000_000_000                        # enabling + the approach (≈ 1.2 s) before window 1
    if 5 * args.seconds + 5 > 110:
        parser.error("5 × --seconds must stay within the loop's 120 s timing ring")
    period = 1.0 / config.loop.rate_hz
    folder = tempfile.mkdtemp(prefix="fbbench-", dir="/tmp")
    sock = os.path.join(folder, "c.sock")
    bus, drives = simulated_drives(config, None, period)
    master = Master(bus, config.profile, (config.axes.motor2, config.axes.motor5), period, service=drives.poll)
    server = ControlServer(sock)
    clients = []
    try:
        master.boot(3.0)
        master.configure()
        master.start()
        drives.stop_thread()
        total_s = (lead_ns + 5 * window_ns) / 1e9 + 1.0
        daemon = Daemon(config, master, duration_s=total_s, out=lambda text: None, server=server)
        t0 = time.monotonic_ns()
        edge = [t0 + lead_ns + k * window_ns for k in range(6)]
        who = f"{args.clients} client{'s' if args.clients > 1 else ''} hammering `status`"
        windows = [("idle", edge[0], edge[1]), (f"{who}, served by the loop's thread", edge[1], edge[2]),
                   ("idle", edge[2], edge[3]), (f"{who}, served by a thread (rejected design)", edge[3], edge[4]),
                   ("idle", edge[4], edge[5])]
        timed = TimedPoll(server, int((total_s + 5) * config.loop.rate_hz), edge[3], edge[4])
        server.poll = timed
        clients = [subprocess.Popen([sys.executable, __file__, "--hammer", sock, str(start), str(end)],
                                    stdout=subprocess.PIPE, text=True)
                   for _, start, end in (windows[1], windows[3]) for _ in range(args.clients)]
        outcome = daemon.run()                      # applies SCHED_FIFO/affinity/mlockall to this thread
        results = [json.loads(c.communicate(timeout=60)[0]) for c in clients]
    finally:
        for c in clients:
            if c.poll() is None:
                c.kill()
        server.close()
        master.shutdown()        # the service hook answers its frames
        drives.close()
        drives.bus.shutdown()
        bus.shutdown()
        os.rmdir(folder) if os.path.isdir(folder) and not os.listdir(folder) else None

    n = min(timed.n, daemon.stats.cycles)
    at = np.frombuffer(timed.at, dtype=np.int64)[:n]
    took = np.frombuffer(timed.took, dtype=np.int64)[:n]
    answered = np.frombuffer(timed.answered, dtype=np.int8)[:n]
    wake = daemon.stats.window("wake_late")[-n:]
    total = daemon.stats.window("total")[-n:]
    period_ns = daemon.stats.period_ns

    print(f"# operator socket vs loop, {platform.node()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    print(f"# policy of the loop thread: {os.sched_getscheduler(0)} (1 = SCHED_FIFO), outcome: {outcome.reason}")
    print()
    print("| window | cycles | wake late median (µs) | p99 (µs) | p99.9 (µs) | max (µs) | total p99 (µs) "
          "| overruns | requests answered |")
    print("|---|---|---|---|---|---|---|---|---|")
    skip_ns = 500_000_000
    for k, (name, start, end) in enumerate(windows):
        sel = (at >= start + skip_ns) & (at < end)
        w, t = wake[sel], total[sel]
        served = int(answered[sel].sum()) if k != 3 else sum(len(r["rtt_ns"]) for r in results[args.clients:])
        print(f"| {name} | {sel.sum()} | {us(w, 50):.1f} | {us(w, 99):.1f} | {us(w, 99.9):.1f} | "
              f"{w.max() / 1e3 if len(w) else float('nan'):.1f} | {us(t, 99):.1f} | {(t > period_ns).sum()} | "
              f"{served} |")
    # Window 2: the cycles right after a poll that answered, vs the others of the same window.
    _, start, end = windows[1]
    sel = (at >= start + skip_ns) & (at < end)
    idx = np.nonzero(sel)[0]
    idx = idx[idx + 1 < n]
    after = idx[answered[idx] > 0] + 1
    other = idx[answered[idx] == 0] + 1
    print()
    print(f"window 2, wake lateness of the cycle after a poll that answered: median {us(wake[after], 50):.1f} µs, "
          f"p99 {us(wake[after], 99):.1f} µs ({len(after)} cycles); after the other polls: median "
          f"{us(wake[other], 50):.1f} µs, p99 {us(wake[other], 99):.1f} µs ({len(other)} cycles)")
    looped = (at < windows[3][1]) | (at >= windows[3][2])
    idle = took[(answered == 0) & looped]
    busy = took[answered > 0]
    print(f"poll() on the loop's thread: idle (nothing ready) median {us(idle, 50):.2f} µs, p99 {us(idle, 99):.2f} µs "
          f"over {len(idle)} calls; answering a request median {us(busy, 50):.1f} µs, p99 {us(busy, 99):.1f} µs, "
          f"max {busy.max() / 1e3 if len(busy) else float('nan'):.1f} µs over {len(busy)} calls")
    for label, group in (("loop's thread", results[:args.clients]), ("thread", results[args.clients:])):
        rtt = np.concatenate([np.asarray(r["rtt_ns"], dtype=np.int64) for r in group])
        errors = sum(r["errors"] for r in group)
        print(f"clients, served by the {label}: {len(rtt)} status requests in {args.seconds:g} s "
              f"({len(rtt) / args.seconds:.0f}/s), {errors} errors; round trip (connect, request, reply; Python "
              f"client) median {us(rtt, 50) / 1e3:.2f} ms, p99 {us(rtt, 99) / 1e3:.2f} ms, "
              f"max {rtt.max() / 1e6 if len(rtt) else float('nan'):.2f} ms")


if __name__ == "__main__":
    main()
