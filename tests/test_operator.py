"""The operator socket: protocol, server, and `status`/`stop`/`estop` against a real daemon process."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from support import daemon_config_copy

from fivebar_rt.ops.client import OperatorError, request
from fivebar_rt.ops.protocol import MAX_REQUEST_BYTES, RequestError, encode_reply, parse_request
from fivebar_rt.ops.server import ControlServer, OperatorSocketError
from fivebar_rt.safety import FaultClass

REPO = Path(__file__).resolve().parent.parent
NOBODY = 65534
# Become nobody inside an interpreter that has started (this Python may live where nobody cannot read it: the
# modules a command needs are imported first). The groups to keep come from FIVEBAR_TEST_GROUPS.
DROP_TO_NOBODY = ("os.setgroups([int(g) for g in os.environ.get('FIVEBAR_TEST_GROUPS', '').split()])\n"
                  "os.setgid(65534)\nos.setuid(65534)\n")


@pytest.fixture
def short_dir():
    """A short folder for sockets (UNIX socket paths are limited to 107 bytes)."""
    path = tempfile.mkdtemp(prefix="fbops-", dir="/tmp")
    yield Path(path)
    shutil.rmtree(path, ignore_errors=True)


def raw_exchange(path, data: bytes, timeout=2.0) -> dict:
    """Send raw bytes, half-close, read the whole reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(str(path))
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := sock.recv(65536):
            reply += chunk
    return json.loads(reply)


# --- protocol ----------------------------------------------------------------------------
@pytest.mark.parametrize("line, cmd", [(b"status\n", "status"), (b'{"cmd": "estop", "by": "me"}', "estop"),
                                       (b"  stop  ", "stop")])
def test_requests_parse(line, cmd):
    assert parse_request(line)[0] == cmd


@pytest.mark.parametrize("line, message", [
    (b"", "empty request"), (b"reboot", "unknown command 'reboot'"), (b"{", "not valid JSON"),
    (b"[1]", "unknown command"), (b'{"cmd": 1}', 'no string field "cmd"'), (b'"status"', "unknown command"),
    (b"\xff\xfe", "not UTF-8"), (b'{"cmd": "stop", "by": 3}', '"by" must be a string'),
    (b"x" * 500, "unknown command 'xxxx"),
])
def test_bad_requests_are_request_errors(line, message):
    with pytest.raises(RequestError, match=message.replace("(", r"\(").replace("[", r"\[")):
        parse_request(line)


def test_replies_are_strict_json():
    text = encode_reply({"a": float("nan"), "b": [float("inf"), 1.5], "c": {"d": None}})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}")) == \
        {"a": None, "b": [None, 1.5], "c": {"d": None}}


@pytest.mark.parametrize("capacity, recorded, window", [(100, 250, 50), (100, 60, 50), (100, 30, 50), (10, 1, 5),
                                                      (1000, 5000, 1000)])
def test_recent_timing_summary_equals_numpy_percentiles(capacity, recorded, window):
    import numpy as np

    from fivebar_rt.rt import METRICS, TimingStats, percentiles

    stats = TimingStats(0.001, capacity=capacity)
    assert stats.recent_summary(window) == {}
    rng = np.random.default_rng(capacity + recorded)
    for _ in range(recorded):
        stats.record(*(int(v) for v in rng.integers(0, 10**6, 4)))
    summary = stats.recent_summary(window)
    for metric in METRICS:
        expected = percentiles(stats.recent(metric, window))
        assert summary[metric] == pytest.approx({k: expected[k] for k in ("median", "p99", "max")})
    assert len(stats.recent("total", window)) == min(window, recorded, capacity)


# --- the server on its own -----------------------------------------------------------------
def serving(path, handler=None, **kwargs):
    server = ControlServer(str(path), **kwargs)
    server.start_thread(handler or (lambda cmd, request, peer: {"echo": cmd, "uid": peer.uid}))
    return server


def test_server_answers_and_reports_the_peer(short_dir):
    path = short_dir / "c.sock"
    with serving(path) as server:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        assert request(str(path), "status") == {"ok": True, "cmd": "status", "echo": "status", "uid": os.getuid()}
        assert server.requests == 1
    assert not path.exists()                          # removed when closed


@pytest.mark.parametrize("data, message", [
    (b"garbage\n", "unknown command"), (b"{nope\n", "not valid JSON"), (b"\n", "empty request"),
    (b"x" * (4 * MAX_REQUEST_BYTES), f"longer than {MAX_REQUEST_BYTES}"), (b"\x00\x01\x02\n", "unknown command"),
])
def test_bad_request_gets_an_error_reply_and_the_server_goes_on(short_dir, data, message):
    path = short_dir / "c.sock"
    with serving(path) as server:
        reply = raw_exchange(path, data)
        assert reply["ok"] is False and message in reply["error"]
        assert request(str(path), "status")["ok"] is True
        assert server.errors == 1


def test_handler_bug_is_an_error_reply_not_a_crash(short_dir):
    def handler(cmd, request, peer):
        if cmd == "stop":
            raise RuntimeError("boom")
        return {}
    path = short_dir / "c.sock"
    with serving(path, handler) as server:
        reply = request(str(path), "stop")
        assert reply["ok"] is False and "internal error" in reply["error"] and "boom" in reply["error"]
        assert request(str(path), "status")["ok"] is True
        assert server.handler_errors == 1


def poll_until(server, handler, done, polls=5000, **kwargs):
    """Poll the server (1 ms apart) until done() holds; bounded, by polls, not by time."""
    for _ in range(polls):
        server.poll(handler, 0, **kwargs)
        if done():
            return
        time.sleep(0.001)
    raise AssertionError("the server never got there")


def held_connection(path, data: bytes = b""):
    sock = socket.socket(socket.AF_UNIX)
    sock.settimeout(10.0)
    sock.connect(str(path))
    if data:
        sock.sendall(data)
    return sock


def readable(sock) -> bool:
    import select
    return bool(select.select([sock], [], [], 0)[0])


def test_silent_and_surplus_connections_are_answered_and_closed(short_dir):
    """A full table closes its oldest silent connection for a newcomer; silent ones time out; a request sent at
    once is served whatever the table holds."""
    path = short_dir / "c.sock"
    handler = lambda cmd, request, peer: {}                                  # noqa: E731
    server = ControlServer(str(path), max_clients=2, request_timeout_s=5.0)
    held = []
    try:
        held = [held_connection(path, b"sta") for _ in range(3)]            # the third evicts the first
        poll_until(server, handler, lambda: server.evicted == 1)
        reply = json.loads(held[0].recv(4096))
        assert reply["ok"] is False and reply["retry"] is True and "closed to make room" in reply["error"]
        assert not readable(held[1]) and not readable(held[2])             # still open, still waiting
        answers = []
        status = held_connection(path, b"status\n")                        # complete: evicts the oldest silent one
        poll_until(server, lambda *a: answers.append(a) or {}, lambda: answers)
        assert json.loads(status.recv(4096))["ok"] is True and server.evicted == 2
        stop = held_connection(path, b"stop\n")                            # priority: needs no slot at all
        poll_until(server, handler, lambda: readable(stop))
        assert json.loads(stop.recv(4096))["ok"] is True and server.evicted == 2
        held[2].sendall(b"tus\n")                                          # the survivor completes its line
        poll_until(server, handler, lambda: readable(held[2]))
        assert json.loads(held[2].recv(4096))["ok"] is True
        held.append(status)
        held.append(stop)
    finally:
        for sock in held:
            sock.close()
        server.close()
    quiet = ControlServer(str(path), request_timeout_s=0.2)
    try:
        silent = held_connection(path)
        poll_until(quiet, handler, lambda: readable(silent))               # said nothing: timed out
        assert "no complete request line within 0.2 s" in json.loads(silent.recv(4096))["error"]
        silent.close()
    finally:
        quiet.close()


def test_a_second_daemon_on_the_same_socket_is_refused_and_a_stale_socket_replaced(short_dir):
    path = short_dir / "c.sock"
    with serving(path):
        with pytest.raises(OperatorSocketError, match="another fivebar-rt daemon answers there"):
            ControlServer(str(path))
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(path))                                              # bound, never listening: a dead daemon's
    stale.close()
    with serving(path):
        assert request(str(path), "status")["ok"] is True
    (short_dir / "file").write_text("x")
    with pytest.raises(OperatorSocketError, match="not a socket"):
        ControlServer(str(short_dir / "file"))
    with pytest.raises(OperatorSocketError, match="longer than 107 bytes"):
        ControlServer(str(short_dir / ("x" * 120)))


def test_client_errors_are_one_line(short_dir):
    with pytest.raises(OperatorError, match="does not exist"):
        request(str(short_dir / "none.sock"), "status")


def test_stop_and_estop_do_not_wait_behind_status_requests(short_dir):
    """Status replies are rate-limited (min_interval_s); priority commands are answered at once."""
    path = short_dir / "c.sock"
    # A generous accept budget: on a loaded host 200 µs may not cover three accepts, and the order is tested here.
    server = ControlServer(str(path), min_interval_s=0.5, accept_budget_s=5.0)
    order = []

    def handler(cmd, request, peer):
        order.append((cmd, time.monotonic()))
        return {}
    socks = []
    try:
        socks = [held_connection(path, f"{cmd}\n".encode()) for cmd in ("status", "status", "estop")]
        server.poll(handler, 0)                                        # one call: accepts all three
        assert [c for c, _ in order] == ["estop", "status"]            # the estop first, the second status waits
        poll_until(server, handler, lambda: len(order) == 3)
        assert order[2][0] == "status" and order[2][1] - order[1][1] >= 0.5
        assert all(json.loads(s.recv(4096))["ok"] for s in socks)
    finally:
        for sock in socks:
            sock.close()
        server.close()


def test_status_waits_for_the_cycle_slack_but_not_forever(short_dir):
    """The loop passes its next deadline: a status reply is built only when it fits before it, or when it has
    waited max_defer_s; an estop never waits."""
    path = short_dir / "c.sock"
    server = ControlServer(str(path), max_defer_s=0.3)
    answered_at = {}

    def handler(cmd, request, peer):
        answered_at[cmd] = time.monotonic()
        return {}
    socks = []
    try:
        sent = time.monotonic()
        socks.append(held_connection(path, b"status\n"))
        server.poll(handler, 0, slack_until_ns=0)                     # never any slack: the status waits
        assert answered_at == {}
        socks.append(held_connection(path, b"estop\n"))
        server.poll(handler, 0, slack_until_ns=0)                     # ... an estop does not
        assert list(answered_at) == ["estop"]
        poll_until(server, handler, lambda: "status" in answered_at, slack_until_ns=0)
        assert answered_at["status"] - sent >= 0.3                    # answered anyway after max_defer_s
        answered_at.clear()
        socks.append(held_connection(path, b"status\n"))
        polls = 0
        while "status" not in answered_at and polls < 5000:          # plenty of slack: answered as soon as the
            server.poll(handler, 1, slack_until_ns=time.monotonic_ns() + 10**9)   # 2 ms rate limit allows
            polls += 1
        assert "status" in answered_at and polls <= 10
        assert all(json.loads(s.recv(4096))["ok"] for s in socks)
    finally:
        for sock in socks:
            sock.close()
        server.close()


# --- against a real daemon process ------------------------------------------------------------
def write_config(tmp_path: Path, socket_path: Path, **replace) -> Path:
    return daemon_config_copy(
        tmp_path, ("overrun_streak: 5", "overrun_streak: 10000"),
        ("socket: /run/fivebar_rt/control.sock", f"socket: {socket_path}"),
        ("calibration_file: /var/lib/fivebar_rt/calibration.yaml", f"calibration_file: {tmp_path / 'calibration.yaml'}"),
        *replace.items())


class DaemonProcess:
    """`fivebar-rt run --sim` as a child process; stderr collected by a thread."""

    def __init__(self, config: Path, *args: str, env=None):
        self.proc = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "run", "--sim", "--config", str(config),
                                      *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.02)
        raise AssertionError(f"{text!r} not seen; stderr: {self.lines}")

    def finish(self, timeout: float = 60.0) -> tuple[int, str]:
        out, _ = self.proc.communicate(timeout=timeout)
        self._reader.join(5)
        return self.proc.returncode, out

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


@pytest.fixture
def daemon_process():
    started = []

    def start(config, *args, **kwargs):
        d = DaemonProcess(config, *args, **kwargs)
        started.append(d)
        return d
    yield start
    for d in started:
        d.kill()


def cli(*args, timeout=60.0, input=None):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *args], capture_output=True, text=True,
                          timeout=timeout, input=input)


def wait_for_state(sock: str, state: str, daemon: DaemonProcess | None = None, timeout: float = 90.0) -> dict:
    """Poll `status` until the daemon is in `state` (bounded generously: a busy machine boots slowly); a daemon
    that has ended fails at once, with what it said."""
    end = time.monotonic() + timeout
    seen = []
    while time.monotonic() < end:
        try:
            reply = request(sock, "status", 5.0)
            if reply.get("state") == state:
                return reply
            if not seen or seen[-1] != reply.get("state"):
                seen.append(reply.get("state"))
        except OperatorError as exc:
            if not seen or seen[-1] != str(exc):
                seen.append(str(exc))
        if daemon is not None and daemon.proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"the daemon never reached {state!r}; seen {seen}; "
                         f"exit {None if daemon is None else daemon.proc.poll()}; "
                         f"stderr {[] if daemon is None else daemon.lines[-10:]}")


def test_status_stop_and_bad_requests_against_a_running_daemon(tmp_path, short_dir, daemon_process):
    sock = short_dir / "c.sock"
    config = write_config(tmp_path, sock)
    daemon = daemon_process(config, "--duration", "120")
    daemon.wait_for("operator socket", 90)
    wait_for_state(str(sock), "track", daemon)
    assert stat.S_IMODE(os.stat(sock).st_mode) == 0o660

    first = cli("status", "--config", str(config), "--json", "--timeout", "10")   # via the config's operator.socket
    assert first.returncode == 0, first.stderr
    s1 = json.loads(first.stdout)
    assert s1["ok"] and s1["state"] == "track" and s1["controller"] == "fsmc"
    assert s1["trajectory"]["kind"] == "circle" and s1["trajectory"]["t_s"] >= 0
    assert set(s1["timing_us"]) == {"window_cycles", "wake_late", "wait", "compute", "total", "log"}
    assert all(set(s1["timing_us"][m]) == {"median", "p99", "max"} for m in ("wake_late", "compute", "total"))
    assert set(s1["overruns"]) == {"late_wake", "slow_cycle", "streak"}
    assert s1["tracking"]["error_mm"] is not None and s1["fault"] is None
    assert [d["state"] for d in s1["drives"]] == ["OPERATION_ENABLED"] * 2

    text = cli("status", "--socket", str(sock), "--timeout", "10")
    assert text.returncode == 0, text.stderr
    for label in ("state:       track", "trajectory:  circle", "controller:  fsmc", "cycles:", "overruns:",
                  "wake_late", "tracking:", "fault:       none"):
        assert label in text.stdout
    s2 = request(str(sock), "status")
    assert s2["cycles"] > s1["cycles"]
    # (How fast it answers is benchmarks/bench_operator.py's business, not a timed test's.)

    for data in (b"garbage\n", b"{\"cmd\": \"reboot\"}\n", b"x" * 5000, b"\xff\n"):
        reply = raw_exchange(sock, data)
        assert reply["ok"] is False and reply["error"]
    assert daemon.proc.poll() is None
    assert request(str(sock), "status")["state"] == "track"

    follow = cli("status", "--socket", str(sock), "--follow", "--count", "3", "--interval", "0.1",
                 "--timeout", "10")
    assert follow.returncode == 0, (follow.stderr, sock.exists(), os.listdir(sock.parent), daemon.proc.poll(), daemon.lines[-5:])
    assert follow.stdout.count("error ") == 3 and "torque  T2" in follow.stdout and "timing  p99" in follow.stdout

    stop = cli("stop", "--socket", str(sock), "--timeout", "10", "--wait", "--wait-timeout", "60")
    assert stop.returncode == 0, (stop.stderr, daemon.proc.poll(), daemon.lines[-8:])
    assert "stop accepted" in stop.stdout and "has exited" in stop.stdout
    code, out = daemon.finish()
    assert code == 0
    assert "stopped: operator stop: fivebar-rt stop by" in out and "(exit code 0)" in out
    assert any(line.startswith("fivebar-rt: stopping: operator stop") for line in daemon.lines)
    assert not sock.exists()
    gone = cli("status", "--socket", str(sock))
    assert gone.returncode == 1 and gone.stderr.startswith("fivebar-rt: error: no daemon")


def read_lines_until(stream, done, timeout: float = 60.0, context=lambda: "") -> list[str]:
    """Lines from a child's text stream until done(lines) holds (a reader thread; bounded by `timeout`)."""
    lines: list[str] = []

    def read():
        for line in stream:
            lines.append(line)
            if done(lines):
                return                                  # the rest is left to the caller
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    end = time.monotonic() + timeout
    while not done(lines) and reader.is_alive() and time.monotonic() < end:
        time.sleep(0.02)
    assert done(lines), f"only got {lines}; {context()}"
    return lines


def test_follow_ends_cleanly_on_ctrl_c(tmp_path, short_dir, daemon_process):
    sock = short_dir / "c.sock"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "120")
    wait_for_state(str(sock), "approach", daemon)
    viewer = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "status", "--socket", str(sock), "--follow",
                               "--interval", "0.1", "--timeout", "10"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        shown = read_lines_until(viewer.stdout, lambda lines: sum(line.startswith("fivebar-rt ") for line in lines) >= 2,
                                 context=lambda: f"daemon exit {daemon.proc.poll()}: {daemon.lines[-4:]}")
        viewer.send_signal(signal.SIGINT)                              # after two refreshes were seen, not a time
        out, err = viewer.communicate(timeout=30)
    finally:
        if viewer.poll() is None:
            viewer.kill()
    assert viewer.returncode == 0, err
    assert sum(line.startswith("fivebar-rt ") for line in shown) >= 2 and "Traceback" not in err
    assert daemon.proc.poll() is None                                  # the viewer's exit does not touch the daemon
    stop = cli("stop", "--socket", str(sock), "--timeout", "10", "--wait", "--wait-timeout", "60")
    assert stop.returncode == 0, (stop.stderr, daemon.finish()[1], daemon.lines[-8:])
    assert daemon.finish()[0] == 0


def test_estop_zeroes_torque_from_the_next_cycle_and_exits_14(tmp_path, short_dir, daemon_process):
    from fivebar_rt.log import Phase, phase_of, read_log

    sock = short_dir / "c.sock"
    log = tmp_path / "run.mcap"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "120", "--log", str(log))
    wait_for_state(str(sock), "track", daemon)
    estop = cli("estop", "--socket", str(sock), "--json", "--timeout", "10")
    assert estop.returncode == 0, estop.stderr
    reply = json.loads(estop.stdout)
    assert reply["accepted"] == "estop" and reply["torque_zero_from_cycle"] == reply["cycle"] + 1
    code, out = daemon.finish()
    assert code == FaultClass.ESTOP == 14
    assert "stopped: ESTOP: operator emergency stop (fivebar-rt estop by" in out and "(exit code 14)" in out

    data = read_log(log)
    estop_events = [e for e in data.events if e.kind == "fault" and e.text.startswith("ESTOP")]
    assert len(estop_events) == 1 and estop_events[0].code == 14
    assert any(e.kind == "command" and e.text.startswith("estop: fivebar-rt estop by") for e in data.events)
    first_zero = estop_events[0].cycle                                 # the first cycle after the request
    cycles = data.cycles
    before = cycles[cycles["cycle"] < first_zero]
    after = cycles[cycles["cycle"] >= first_zero]
    assert phase_of(int(before["flags"][-1])) == Phase.TRACK
    assert abs(before["tau2"][-1]) + abs(before["tau5"][-1]) > 0     # torque was applied up to the request
    assert len(after) >= 1 and (after["tau2"] == 0).all() and (after["tau5"] == 0).all()
    assert phase_of(int(after["flags"][0])) == Phase.STOP
    assert len(after) <= 100 + 1                                       # safety.stop_timeout_cycles


def test_stop_during_set_up_does_not_enable(tmp_path, short_dir):
    """A request that arrives while the drives boot is answered (by a thread: no loop yet) and honoured.
    Drives that never answer keep the daemon in its boot (8 s) whatever the host's speed: no race."""
    sock = short_dir / "c.sock"
    config = daemon_config_copy(
        tmp_path, ("socket: /run/fivebar_rt/control.sock", f"socket: {sock}"),
        ("boot_timeout_s: 3.0", "boot_timeout_s: 8.0"),
        ("calibration_file: /var/lib/fivebar_rt/calibration.yaml", f"calibration_file: {tmp_path / 'cal.yaml'}"))
    proc = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "run", "--config", str(config),
                             "--bus", f"virtual:silent-{os.getpid()}"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for_state(str(sock), "setup")["state"] == "setup"
        reply = request(str(sock), "estop", 5.0)
        assert reply["ok"] and reply["accepted"] == "estop" and reply["cycle"] is None
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == FaultClass.ESTOP == 14, out + err
    assert "estop during set-up" in out + err and "drives not enabled" in out + err
    assert "enabling drives" not in err and "Traceback" not in err


def test_daemon_pets_systemd_and_reports_its_state(tmp_path, short_dir, daemon_process):
    notify_path = short_dir / "notify"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(notify_path))
    listener.settimeout(0.2)
    sock = short_dir / "c.sock"
    env = dict(os.environ, NOTIFY_SOCKET=str(notify_path), WATCHDOG_USEC="2000000")
    env.pop("WATCHDOG_PID", None)
    try:
        daemon = daemon_process(write_config(tmp_path, sock), "--duration", "1", env=env)
        messages = []
        end = time.monotonic() + 40
        while time.monotonic() < end and daemon.proc.poll() is None:
            try:
                messages.append(listener.recv(4096).decode())
            except TimeoutError:
                pass
        code, _ = daemon.finish()
        while True:
            try:
                messages.append(listener.recv(4096).decode())
            except (TimeoutError, BlockingIOError):
                break
    finally:
        listener.close()
    assert code == 0
    assert messages.count("READY=1") == 1
    ready = messages.index("READY=1")
    assert any(m.startswith("STATUS=") and "enabling drives" in m for m in messages[:ready])
    assert any(m == "STATUS=tracking circle" for m in messages[ready:])
    pets = messages.count("WATCHDOG=1")
    assert pets >= 10                                  # every 100 cycles for ≈ 2 s of approach and tracking
    assert "STOPPING=1" in messages and messages.index("STOPPING=1") > ready


# --- the operator's stop gets through a flood of connections ---------------------------------
def flood_client(sock, connections: int = 300, seconds: float = 300.0):
    """benchmarks/bench_operator.py's flooding client: `connections` open at once, each trickling a byte of an
    unfinished request every 0.3 s, reconnecting whenever dropped. Ends when its stdin closes."""
    return subprocess.Popen([sys.executable, str(REPO / "benchmarks" / "bench_operator.py"), "--flood-client",
                             str(sock), str(connections), str(seconds)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def end_flood(flooder) -> dict:
    flooder.stdin.close()
    out = flooder.stdout.read()                        # its last line, written as it ends
    flooder.wait(60)
    return json.loads(out.splitlines()[-1])


def test_estop_gets_through_a_flood_of_connections(tmp_path, short_dir, daemon_process):
    """Issue 9 §2: 300 connections trickling unfinished requests must not keep `fivebar-rt estop` from the
    daemon (it used to get "busy: 8 connections open" every time). The latency figure is the benchmark's;
    here generous bounds, and the measured times printed."""
    sock = short_dir / "c.sock"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "120")
    wait_for_state(str(sock), "track", daemon)
    flooder = flood_client(sock)
    try:
        first = read_lines_until(flooder.stdout, lambda lines: bool(lines),
                                 context=lambda: f"daemon exit {daemon.proc.poll()}: {daemon.lines[-3:]}")
        assert json.loads(first[0])["flooding"] == 300
        # status still answers through the flood too (a complete line needs no slot).
        assert request(str(sock), "status", 10.0)["state"] == "track"
        t0 = time.monotonic()
        estop = cli("estop", "--socket", str(sock), "--json", "--timeout", "10")
        replied = time.monotonic() - t0
        code, out = daemon.finish()
        exited = time.monotonic() - t0
    finally:
        counts = end_flood(flooder) if flooder.poll() is None else {}
    print(f"\nestop under a 300-connection flood: reply {replied * 1e3:.0f} ms after the command started "
          f"(Python start-up included), daemon exit {code} after {exited * 1e3:.0f} ms; flood {counts}")
    assert estop.returncode == 0, (estop.stderr, f"daemon exit {code}", out.splitlines()[:2], daemon.lines[-3:])
    reply = json.loads(estop.stdout)
    assert reply["accepted"] == "estop" and reply["torque_zero_from_cycle"] == reply["cycle"] + 1
    assert code == FaultClass.ESTOP == 14 and "stopped: ESTOP: operator emergency stop" in out
    assert counts["connections_made"] >= 300
    assert replied < 30 and exited < 60                                 # generous: a busy machine


def test_estop_gets_through_when_the_flood_outnumbers_the_slots(short_dir):
    """More trickling connections than the server has slots: it closes the oldest silent one for each newcomer,
    and a request sent at once still reaches the handler (real sockets, the flooding client of the benchmark)."""
    path = short_dir / "c.sock"
    server = ControlServer(str(path), max_clients=8)
    acted = []
    flooder = flood_client(path, connections=100)
    try:
        for _ in range(20000):                                          # until the flood holds (bounded)
            server.poll(lambda *a: {}, 0)
            if server.evicted >= 100:
                break
            time.sleep(0.0005)
        assert server.evicted >= 100                                   # the flood churns: it outnumbers the slots
        done = {}
        estop = threading.Thread(target=lambda: done.setdefault("reply", request(str(path), "estop", 20.0)))
        estop.start()
        polls = 0
        while estop.is_alive() and polls < 100000:
            server.poll(lambda cmd, request, peer: acted.append(cmd) or {"pid": os.getpid()}, 0)
            polls += 1
            time.sleep(0.0005)
        estop.join(1)
    finally:
        counts = end_flood(flooder)
        server.close()
    assert done["reply"]["ok"] is True and acted == ["estop"]
    assert counts["dropped_by_server"] >= 100


# --- the client believes only the daemon ------------------------------------------------------
class FakeServer:
    """A server that says yes to everything, like the spoof of issue 9 §2: `pid` in its reply is a lie."""

    def __init__(self, path: Path, pid: int = 1):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(str(path))
        self.sock.listen(8)
        self.sock.settimeout(0.1)
        self.reply = json.dumps({"ok": True, "cmd": "estop", "accepted": "estop", "cycle": 5, "pid": pid,
                                 "note": "sure"}).encode() + b"\n"
        self.served = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(2)
                try:
                    conn.recv(4096)
                    conn.sendall(self.reply)
                    self.served += 1
                except OSError:
                    pass

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


@pytest.fixture
def no_daemon(tmp_path, short_dir):
    """A config whose operator.socket does not exist, and XDG_RUNTIME_DIR pointing at a private folder: the
    client's second place to look is RUNTIME/fivebar_rt/control.sock (the `run --sim` fallback)."""
    runtime = short_dir / "runtime"
    runtime.mkdir(mode=0o700)
    config = write_config(tmp_path, short_dir / "none" / "c.sock")
    env = dict(os.environ, XDG_RUNTIME_DIR=str(runtime))
    return config, runtime / "fivebar_rt", env


def estop_cli(config, env, *more):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", "estop", "--config", str(config), *more],
                          capture_output=True, text=True, timeout=60, env=env)


@pytest.mark.parametrize("case", ["folder of another user", "folder writable by others", "reply names another pid"])
def test_a_spoofed_socket_is_refused(no_daemon, case):
    config, folder, env = no_daemon
    folder.mkdir(mode=0o700)
    fake = FakeServer(folder / "control.sock")
    try:
        if case == "folder of another user":
            os.chown(folder, NOBODY, NOBODY)
            expected = f"its folder {folder} belongs to nobody (uid {NOBODY}), not to root"
        elif case == "folder writable by others":
            os.chmod(folder, 0o777)
            expected = "is writable by others (mode 0777)"
        else:
            expected = f"its reply claims pid 1 but pid {os.getpid()} sent it"
        run = estop_cli(config, env)
    finally:
        fake.close()
    assert run.returncode == 1 and run.stdout == ""
    assert run.stderr.count("\n") == 1 and run.stderr.startswith("fivebar-rt: error: refusing ")
    assert expected in run.stderr, run.stderr
    assert "accepted" not in run.stderr


def test_a_socket_served_by_another_user_is_refused(no_daemon):
    """The socket file and its folder are root's, but the process listening runs as nobody: SO_PEERCRED says so."""
    config, folder, env = no_daemon
    folder.mkdir(mode=0o700)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(folder / "control.sock"))                      # root's file; listen() is the child's
    serve = ("import os, socket, sys\n" + DROP_TO_NOBODY +
             "s = socket.socket(fileno=int(sys.argv[1])); s.listen(4); print('listening', flush=True)\n"
             "c, _ = s.accept(); c.recv(4096)\n"
             "c.sendall(b'{\"ok\": true, \"accepted\": \"estop\", \"cycle\": 1, \"pid\": %d}\\n' % os.getpid())\n")
    child = subprocess.Popen([sys.executable, "-c", serve, str(listener.fileno())], pass_fds=[listener.fileno()],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "listening"
        run = estop_cli(config, env)
    finally:
        child.kill()
        child.wait(10)
        listener.close()
    assert run.returncode == 1 and run.stderr.count("\n") == 1
    assert "refusing" in run.stderr and f"served by nobody (uid {NOBODY}" in run.stderr, run.stderr


def test_with_no_daemon_the_client_says_so(no_daemon):
    config, folder, env = no_daemon
    run = estop_cli(config, env)
    assert run.returncode == 1 and run.stderr.startswith("fivebar-rt: error: no daemon: no control socket at ")


def test_an_operator_outside_the_group_is_told_what_gets_it_through(tmp_path):
    """The daemon's folder is 0750 root:root; nobody cannot enter it. It used to be told "no daemon" and sent on
    to the fallback; now it is told the socket is root's only (run as root, or the daemon as the service, whose
    group is fivebar), and with that group it gets through."""
    base = Path(tempfile.mkdtemp(prefix="fbgrp-", dir="/tmp"))
    try:
        os.chmod(base, 0o755)
        sock = base / "run" / "control.sock"
        config = write_config(base, sock)                             # base/fivebar.yaml, readable by nobody
        os.chmod(config, 0o644)
        server = serving(sock, lambda cmd, request, peer: {"state": "track", "pid": os.getpid()})
        assert stat.S_IMODE(os.stat(sock.parent).st_mode) == 0o750

        def run_as_nobody(groups):
            code = ("import os, sys, json, getpass, grp, pwd\n"
                    "import fivebar_rt.cli as cli, fivebar_rt.ops.client, fivebar_rt.daemon_config\n" + DROP_TO_NOBODY +
                    "sys.exit(cli.main(sys.argv[1:]))\n")
            env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"}
            env["FIVEBAR_TEST_GROUPS"] = " ".join(map(str, groups))
            return subprocess.run([sys.executable, "-c", code, "status", "--config", str(config), "--json"],
                                  capture_output=True, text=True, timeout=60, cwd=str(REPO), env=env)
        try:
            outside = run_as_nobody([])
            inside = run_as_nobody([0])                               # now in the socket's group (root)
        finally:
            server.close()
        assert outside.returncode == 1 and outside.stderr.count("\n") == 1, outside.stderr
        # the folder is root's: joining group root is no advice to give
        assert outside.stderr.startswith(f"fivebar-rt: error: permission denied on {sock}: the daemon's socket is "
                                         "for group root only"), outside.stderr
        assert "usermod" not in outside.stderr and "group fivebar" in outside.stderr
        assert inside.returncode == 0, inside.stderr
        assert json.loads(inside.stdout)["state"] == "track"
    finally:
        shutil.rmtree(base, ignore_errors=True)


# --- the daemon's own folder ----------------------------------------------------------------
def test_the_fallback_folder_is_private_and_a_foreign_one_refused(short_dir, monkeypatch):
    from fivebar_rt.ops.protocol import fallback_socket_path

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(short_dir))
    path = Path(fallback_socket_path())
    assert path == short_dir / "fivebar_rt" / "control.sock"
    with ControlServer(str(path)):
        assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    os.chmod(path.parent, 0o755)                                       # ours but open: made private again
    with ControlServer(str(path)):
        assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    os.chown(path.parent, NOBODY, NOBODY)                              # someone else's: refused
    with pytest.raises(OperatorSocketError, match=f"belongs to uid {NOBODY}, not to this user"):
        ControlServer(str(path))
    os.rmdir(path.parent)
    os.symlink(short_dir, path.parent)                                 # a symlink: refused
    with pytest.raises(OperatorSocketError, match="is not a folder"):
        ControlServer(str(path))
    os.unlink(path.parent)
    open_dir = short_dir / "open"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)
    os.chown(open_dir, NOBODY, NOBODY)
    with pytest.raises(OperatorSocketError, match="belongs to uid 65534, not to this user"):
        ControlServer(str(open_dir / "c.sock"))


def test_a_socket_straight_in_a_shared_folder_is_refused_and_the_folder_left_alone(short_dir):
    """`--socket /tmp/x.sock` as root: /tmp is root's, but sticky and world-writable. Tightening "our" folder
    once turned this machine's /tmp into 0750 root:root; such a folder is refused and never touched."""
    shared = short_dir / "shared"
    shared.mkdir()
    os.chmod(shared, 0o1777)                                           # as /tmp
    with pytest.raises(OperatorSocketError, match=r"is a shared folder \(mode 1777\): give the socket a folder"):
        ControlServer(str(shared / "c.sock"))
    assert stat.S_IMODE(os.stat(shared).st_mode) == 0o1777 and not (shared / "c.sock").exists()


# --- a reader that goes away ----------------------------------------------------------------
def test_follow_into_a_closed_pipe_ends_quietly(short_dir):
    """`status --json --follow | head -1` (issue 9 §4): exit 0, nothing on stderr."""
    path = short_dir / "c.sock"
    with serving(path, lambda cmd, request, peer: {"state": "track", "pid": os.getpid()}):
        viewer = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "status", "--socket", str(path), "--json",
                                   "--follow", "--interval", "0.05", "--timeout", "10"], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE)
        try:
            first = viewer.stdout.readline()
            viewer.stdout.close()                                      # what `head -1` does after its line
            err = viewer.stderr.read().decode()
            viewer.wait(60)
        finally:
            if viewer.poll() is None:
                viewer.kill()
    assert json.loads(first)["state"] == "track"
    assert viewer.returncode == 0 and err == ""


def test_the_cli_usage_exit_code_is_the_fault_class_one():
    from fivebar_rt import cli
    assert cli.EXIT_USAGE == FaultClass.USAGE == 2
