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

from fivebar_rt.ops.client import OperatorError, request
from fivebar_rt.ops.protocol import MAX_REQUEST_BYTES, RequestError, encode_reply, parse_request
from fivebar_rt.ops.server import ControlServer, OperatorSocketError
from fivebar_rt.safety import FaultClass
from support import daemon_config_copy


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


def test_silent_and_surplus_connections_are_answered_and_closed(short_dir):
    path = short_dir / "c.sock"
    with serving(path, max_clients=2, request_timeout_s=0.2):
        held = [socket.socket(socket.AF_UNIX) for _ in range(3)]
        try:
            for sock in held:
                sock.settimeout(3.0)
                sock.connect(str(path))
            time.sleep(0.1)
            assert "busy" in json.loads(held[2].recv(4096))["error"]
            for sock in held[:2]:                                          # said nothing: timed out
                assert "no complete request line" in json.loads(sock.recv(4096))["error"]
            assert request(str(path), "status")["ok"] is True
        finally:
            for sock in held:
                sock.close()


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
    server = ControlServer(str(path), min_interval_s=0.5)
    order = []

    def handler(cmd, request, peer):
        order.append(cmd)
        return {}
    try:
        done = {}
        clients = [threading.Thread(target=lambda c=c: done.setdefault(c, request(str(path), c, 3.0)))
                   for c in ("status", "status", "estop")]
        for client in clients:
            client.start()
            time.sleep(0.05)
        end = time.monotonic() + 5
        while len(done) < 2 and time.monotonic() < end:
            server.poll(handler, timeout_ms=10)
        assert order[:2] == ["status", "estop"]                        # the second status waits its turn
        while any(c.is_alive() for c in clients) and time.monotonic() < end:
            server.poll(handler, timeout_ms=10)
        assert order == ["status", "estop", "status"]
    finally:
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
    try:
        done = {}
        sent = time.monotonic()
        status = threading.Thread(target=lambda: done.setdefault("status", request(str(path), "status", 3.0)))
        status.start()
        end = time.monotonic() + 5
        while "status" not in answered_at and time.monotonic() < end:
            server.poll(handler, 0, slack_until_ns=0)                  # never any slack
            if time.monotonic() - sent > 0.1 and "estop" not in done:
                t0 = time.monotonic()
                estop = threading.Thread(target=lambda: done.setdefault("estop", request(str(path), "estop", 3.0)))
                estop.start()
                while "estop" not in answered_at and time.monotonic() < end:
                    server.poll(handler, 0, slack_until_ns=0)
                assert answered_at["estop"] - t0 < 0.2
            time.sleep(0.001)
        status.join(3)
        assert done["status"]["ok"] and 0.3 <= answered_at["status"] - sent < 1.0
        sent = time.monotonic()
        answered_at.clear()
        status = threading.Thread(target=lambda: request(str(path), "status", 3.0))
        status.start()
        while "status" not in answered_at and time.monotonic() < end:
            server.poll(handler, 0, slack_until_ns=time.monotonic_ns() + 10**9)   # plenty of slack
            time.sleep(0.001)
        status.join(3)
        assert answered_at["status"] - sent < 0.2
    finally:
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

    def finish(self, timeout: float = 20.0) -> tuple[int, str]:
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


def cli(*args, timeout=20.0, input=None):
    return subprocess.run([sys.executable, "-m", "fivebar_rt.cli", *args], capture_output=True, text=True,
                          timeout=timeout, input=input)


def wait_for_state(sock: str, state: str, timeout: float = 30.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            reply = request(sock, "status")
            if reply.get("state") == state:
                return reply
        except OperatorError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"the daemon never reached {state!r}")


def test_status_stop_and_bad_requests_against_a_running_daemon(tmp_path, short_dir, daemon_process):
    sock = short_dir / "c.sock"
    config = write_config(tmp_path, sock)
    daemon = daemon_process(config, "--duration", "30")
    daemon.wait_for("operator socket")
    wait_for_state(str(sock), "track")
    assert stat.S_IMODE(os.stat(sock).st_mode) == 0o660

    first = cli("status", "--config", str(config), "--json")       # found through the config's operator.socket
    assert first.returncode == 0, first.stderr
    s1 = json.loads(first.stdout)
    assert s1["ok"] and s1["state"] == "track" and s1["controller"] == "fsmc"
    assert s1["trajectory"]["kind"] == "circle" and s1["trajectory"]["t_s"] >= 0
    assert set(s1["timing_us"]) == {"window_cycles", "wake_late", "wait", "compute", "total", "log"}
    assert all(set(s1["timing_us"][m]) == {"median", "p99", "max"} for m in ("wake_late", "compute", "total"))
    assert set(s1["overruns"]) == {"late_wake", "slow_cycle", "streak"}
    assert s1["tracking"]["error_mm"] is not None and s1["fault"] is None
    assert [d["state"] for d in s1["drives"]] == ["OPERATION_ENABLED"] * 2

    text = cli("status", "--socket", str(sock))
    assert text.returncode == 0, text.stderr
    for label in ("state:       track", "trajectory:  circle", "controller:  fsmc", "cycles:", "overruns:",
                  "wake_late", "tracking:", "fault:       none"):
        assert label in text.stdout
    s2 = request(str(sock), "status")
    assert s2["cycles"] > s1["cycles"]

    # Answered well under 100 ms (the bound; the figure is in docs/operator.md).
    worst = 0.0
    for _ in range(20):
        t0 = time.perf_counter()
        assert request(str(sock), "status")["ok"]
        worst = max(worst, time.perf_counter() - t0)
    assert worst < 0.1

    for data in (b"garbage\n", b"{\"cmd\": \"reboot\"}\n", b"x" * 5000, b"\xff\n"):
        reply = raw_exchange(sock, data)
        assert reply["ok"] is False and reply["error"]
    assert daemon.proc.poll() is None
    assert request(str(sock), "status")["state"] == "track"

    follow = cli("status", "--socket", str(sock), "--follow", "--count", "3", "--interval", "0.1")
    assert follow.returncode == 0, follow.stderr
    assert follow.stdout.count("error ") == 3 and "torque  T2" in follow.stdout and "timing  p99" in follow.stdout

    stop = cli("stop", "--socket", str(sock), "--wait")
    assert stop.returncode == 0, stop.stderr
    assert "stop accepted" in stop.stdout and "has exited" in stop.stdout
    code, out = daemon.finish()
    assert code == 0
    assert "stopped: operator stop: fivebar-rt stop by" in out and "(exit code 0)" in out
    assert any(line.startswith("fivebar-rt: stopping: operator stop") for line in daemon.lines)
    assert not sock.exists()
    gone = cli("status", "--socket", str(sock))
    assert gone.returncode == 1 and gone.stderr.startswith("fivebar-rt: error: no daemon")


def test_follow_ends_cleanly_on_ctrl_c(tmp_path, short_dir, daemon_process):
    sock = short_dir / "c.sock"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "30")
    wait_for_state(str(sock), "approach")
    viewer = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "status", "--socket", str(sock), "--follow",
                               "--interval", "0.1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        viewer.send_signal(signal.SIGINT)
        out, err = viewer.communicate(timeout=10)
    finally:
        if viewer.poll() is None:
            viewer.kill()
    assert viewer.returncode == 0, err
    assert out.count("fivebar-rt ") >= 2 and "Traceback" not in err
    assert daemon.proc.poll() is None                                  # the viewer's exit does not touch the daemon
    assert cli("stop", "--socket", str(sock), "--wait").returncode == 0
    assert daemon.finish()[0] == 0


def test_estop_zeroes_torque_from_the_next_cycle_and_exits_14(tmp_path, short_dir, daemon_process):
    from fivebar_rt.log import Phase, phase_of, read_log

    sock = short_dir / "c.sock"
    log = tmp_path / "run.mcap"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "30", "--log", str(log))
    wait_for_state(str(sock), "track")
    time.sleep(0.3)
    estop = cli("estop", "--socket", str(sock), "--json")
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


def test_stop_during_set_up_does_not_enable(tmp_path, short_dir, daemon_process):
    """A request that arrives while the drives boot is answered (by a thread: no loop yet) and honoured."""
    sock = short_dir / "c.sock"
    daemon = daemon_process(write_config(tmp_path, sock), "--duration", "30")
    daemon.wait_for("operator socket")
    reply = request(str(sock), "estop", 2.0)
    assert reply["ok"] and reply["accepted"] == "estop"
    code, out = daemon.finish()
    if "during set-up" not in out:      # a slow start-up may have enabled first: then the loop took it
        assert code == 14 and "ESTOP" in out
        return
    assert code == 14 and "drives not enabled" in out
    assert not any("enabling drives" in line for line in daemon.lines)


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
            except socket.timeout:
                pass
        code, _ = daemon.finish()
        while True:
            try:
                messages.append(listener.recv(4096).decode())
            except (socket.timeout, BlockingIOError):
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


def test_the_cli_usage_exit_code_is_the_fault_class_one():
    from fivebar_rt import cli
    assert cli.EXIT_USAGE == FaultClass.USAGE == 2
