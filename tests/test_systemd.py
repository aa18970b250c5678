"""systemd units (systemd/) and the sd_notify client (fivebar_rt/notify.py)."""
from __future__ import annotations

import configparser
import os
import shutil
import signal
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from fivebar_rt import notify

SYSTEMD_DIR = Path(__file__).resolve().parent.parent / "systemd"
INSTALLED_DAEMON = "/opt/fivebar_rt/.venv/bin/fivebar-rt"
needs_systemd_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                           reason="systemd-analyze not installed")


def unit_settings(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str                          # keys are case-sensitive
    parser.read(SYSTEMD_DIR / name)
    return parser


@needs_systemd_analyze
@pytest.mark.parametrize("unit", ["fivebar-rt.service", "fivebar-vcan.service"])
def test_unit_passes_systemd_analyze_verify_without_diagnostics(unit, tmp_path):
    text = (SYSTEMD_DIR / unit).read_text()
    if unit == "fivebar-rt.service":
        # Not installed under /opt here: verify a copy whose ExecStart exists.
        assert f"ExecStart={INSTALLED_DAEMON} " in text
        text = text.replace(INSTALLED_DAEMON, sys.executable)
    for line in text.splitlines():
        if line.startswith(("ExecStart=", "ExecStop=")):
            binary = line.split("=", 1)[1].lstrip("-").split()[0]
            if not os.access(binary, os.X_OK):
                pytest.skip(f"{binary} not installed")
    copy = tmp_path / unit                            # same name: units refer to each other
    copy.write_text(text)
    done = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True)
    assert (done.returncode, done.stdout + done.stderr) == (0, "")


def test_service_keeps_its_safety_settings():
    service = unit_settings("fivebar-rt.service")["Service"]
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["Restart"] == "no"                 # never back into motion by itself
    assert service["User"] == "fivebar" and service["NoNewPrivileges"] == "yes"
    # SCHED_FIFO and mlockall from the limits alone, which the kernel then holds the daemon to
    assert service["CapabilityBoundingSet"] == "" and "AmbientCapabilities" not in service
    assert service["LimitMEMLOCK"] == "infinity" and service["LimitRTPRIO"] == "90"
    assert "RestrictRealtime" not in service          # it would forbid SCHED_FIFO
    assert "PrivateUsers" not in service              # the limits must hold in the host's user namespace


def _exposure(unit: Path) -> float:
    done = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    line = next(line for line in done.stdout.splitlines() if "Overall exposure level" in line)
    return float(line.split(":")[1].split()[0])


def _installed_copy(tmp_path: Path, *dropins: str) -> Path:
    tmp_path.mkdir(exist_ok=True)
    unit = tmp_path / "fivebar-rt.service"
    unit.write_text((SYSTEMD_DIR / "fivebar-rt.service").read_text())
    if dropins:
        (tmp_path / "fivebar-rt.service.d").mkdir()
        for name in dropins:
            (tmp_path / "fivebar-rt.service.d" / name).write_text((SYSTEMD_DIR / "dropins" / name).read_text())
    return unit


@needs_systemd_analyze
def test_service_exposure_is_at_most_2_5(tmp_path):
    # 3.9 before the system call filter, the device list, ProtectProc= and dropping AF_INET and the capabilities
    assert _exposure(_installed_copy(tmp_path)) <= 2.5


@needs_systemd_analyze
def test_development_dropin_adds_only_localhost_ip(tmp_path):
    dropin = unit_settings("dropins/development-remote-bus.conf")["Service"]
    assert dict(dropin) == {"RestrictAddressFamilies": "AF_INET AF_INET6", "IPAddressAllow": "localhost"}
    production = _exposure(_installed_copy(tmp_path / "a"))
    development = _exposure(_installed_copy(tmp_path / "b", "development-remote-bus.conf"))
    assert production < development <= 2.5


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers not installed")
def test_sysusers_creates_the_service_user(tmp_path):
    done = subprocess.run(["systemd-sysusers", "--dry-run", f"--root={tmp_path}",
                           str(SYSTEMD_DIR / "fivebar-rt.sysusers")], capture_output=True, text=True)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "Creating user 'fivebar'" in output and "ignoring" not in output


def test_networkd_files_create_and_raise_vcan0():
    # systemd-analyze verifies units only; these are networkd's files.
    assert dict(unit_settings("vcan0.netdev")["NetDev"]) == {"Name": "vcan0", "Kind": "vcan"}
    network = unit_settings("vcan0.network")
    assert network["Match"]["Name"] == "vcan0"
    assert network["Link"]["ActivationPolicy"] == "up"


@pytest.fixture
def listener(tmp_path, monkeypatch):
    """A datagram socket standing in for systemd's, named in NOTIFY_SOCKET."""
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        yield sock


def test_notify_sends_one_exact_datagram_per_call(listener):
    assert notify.ready()
    assert notify.status("tracking circle\nlap 2")
    assert notify.watchdog()
    assert notify.stopping()
    assert notify.notify(READY=1, STATUS="enabled")
    received = [listener.recv(4096) for _ in range(5)]
    assert received == [b"READY=1", b"STATUS=tracking circle lap 2", b"WATCHDOG=1", b"STOPPING=1",
                        b"READY=1\nSTATUS=enabled"]


def test_notify_reaches_an_abstract_socket(monkeypatch):
    name = f"fivebar-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert notify.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"


def test_notify_is_a_no_op_outside_systemd(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert notify.ready() is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone"))
    assert notify.watchdog() is False                 # no receiver: dropped, not raised


def test_notify_never_blocks_on_a_full_socket(listener):
    def hung(signum, frame):
        raise TimeoutError("notify blocked on a full socket")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.setitimer(signal.ITIMER_REAL, 5.0)
    try:
        sent = [notify.watchdog() for _ in range(1000)]   # nobody reads: the queue fills
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert sent[0] is True and sent[-1] is False


def test_notify_rejects_a_field_that_would_split_into_two(listener):
    with pytest.raises(ValueError, match="must be one line"):
        notify.notify(STATUS="a\nREADY=1")


def test_watchdog_interval_is_ours_only(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert notify.watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert notify.watchdog_interval_s() == 2.0
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))   # inherited from a parent
    assert notify.watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert notify.watchdog_interval_s() is None
