"""The client side of the operator socket: `fivebar-rt status|stop|estop`.

Every call is bounded: connect, send and read share one deadline
(`timeout_s`), and a reply is read up to MAX_REPLY_BYTES.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from typing import Callable, Sequence

from .protocol import MAX_REPLY_BYTES, encode_request, fallback_socket_path


class OperatorError(Exception):
    """The daemon cannot be reached or refused the request; one line."""


def socket_candidates(configured: str | None, override: str | None) -> list[str]:
    """Where to look for the daemon: --socket alone, else the config's path, then the `run --sim` fallback."""
    if override:
        return [override]
    paths = [configured] if configured else []
    fallback = fallback_socket_path()
    if fallback not in paths:
        paths.append(fallback)
    return paths


def find_socket(candidates: Sequence[str]) -> str:
    for path in candidates:
        if os.path.exists(path):
            return path
    shown = " or ".join(candidates) if candidates else "(none configured)"
    raise OperatorError(f"no daemon: no control socket at {shown} (is `fivebar-rt run` running with this --config?)")


def request(path: str, cmd: str, timeout_s: float = 1.0, **fields) -> dict:
    """Send one request, return the daemon's reply (a dict with "ok"); OperatorError when unreachable."""
    deadline = time.monotonic() + timeout_s
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    try:
        sock.settimeout(timeout_s)
        try:
            sock.connect(path)
        except FileNotFoundError:
            raise OperatorError(f"no daemon: {path} does not exist") from None
        except ConnectionRefusedError:
            raise OperatorError(f"no daemon answers on {path} (a stale socket: the daemon has ended)") from None
        except PermissionError:
            raise OperatorError(f"permission denied on {path}: operators must be in the daemon's group "
                                "(fivebar; see docs/operator.md)") from None
        sock.sendall(encode_request(cmd, **fields))
        data = b""
        while not data.endswith(b"\n") and len(data) < MAX_REPLY_BYTES:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise socket.timeout
            sock.settimeout(remaining)
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except socket.timeout:
        raise OperatorError(f"the daemon on {path} did not answer within {timeout_s:g} s") from None
    except OSError as exc:
        raise OperatorError(f"{path}: {exc.strerror or exc}") from None
    finally:
        sock.close()
    if not data:
        raise OperatorError(f"the daemon on {path} closed the connection without a reply")
    try:
        reply = json.loads(data)
    except ValueError:
        raise OperatorError(f"the daemon on {path} sent a reply that is not JSON") from None
    if not isinstance(reply, dict) or "ok" not in reply:
        raise OperatorError(f"the daemon on {path} sent an unexpected reply")
    return reply


def pid_alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for its parent to reap it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # alive, someone else's
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in (b"Z", b"X")


def wait_for_exit(pid: int, timeout_s: float) -> bool:
    """True when process `pid` is gone within timeout_s (polled every 50 ms)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if not pid_alive(pid):
            return True
        time.sleep(0.05)
    return not pid_alive(pid)


# --- formatting ---------------------------------------------------------------------------
def _f(value, fmt: str, none: str = "—") -> str:
    return none if value is None else format(value, fmt)


def format_status(s: dict) -> str:
    """The human-readable `fivebar-rt status`."""
    if s.get("state") == "setup":          # the drives are being booted and configured: no loop yet
        return "\n".join([
            "state:       setup (booting and configuring the drives; not enabled)",
            f"daemon:      pid {s.get('pid')}, up {_f(s.get('uptime_s'), '.1f')} s, {s.get('rate_hz')} Hz, "
            f"config {s.get('config')}",
            f"trajectory:  {s.get('trajectory', {}).get('kind')}",
            f"controller:  {s.get('controller')}",
        ])
    traj, tr, t, o = s.get("trajectory", {}), s.get("tracking", {}), s.get("timing_us", {}), s.get("overruns", {})
    j = s.get("joints", {})
    lines = [
        f"state:       {s.get('state')}" + (f" ({s['stop_request']})" if s.get("stop_request") else ""),
        f"daemon:      pid {s.get('pid')}, up {_f(s.get('uptime_s'), '.1f')} s, {s.get('rate_hz')} Hz, "
        f"config {s.get('config')}, bus {s.get('bus')}",
        f"trajectory:  {traj.get('kind')}, t = {_f(traj.get('t_s'), '.2f')} s"
        + (f" of {traj['duration_s']:g} s" if traj.get("duration_s") else " (until stopped)"),
        f"controller:  {s.get('controller')}",
        f"cycles:      {s.get('cycles')} ({s.get('cycle')} since start), tracked {_f(tr.get('tracked_s'), '.2f')} s",
        f"overruns:    {o.get('late_wake')} late wake, {o.get('slow_cycle')} slow cycle, streak {o.get('streak')}; "
        f"missed deadlines {s.get('missed_deadlines')}",
        f"timing:      µs over the last {t.get('window_cycles')} cycles",
        "               metric       median      p99      max",
    ]
    for metric in ("wake_late", "wait", "compute", "total") + (("log",) if s.get("log") else ()):
        m = t.get(metric, {})
        lines.append(f"               {metric:<10} {_f(m.get('median'), '8.1f'):>8} {_f(m.get('p99'), '8.1f'):>8} "
                     f"{_f(m.get('max'), '8.1f'):>8}")
    lines += [
        f"tracking:    error {_f(tr.get('error_mm'), '.4f')} mm now, RMS {_f(tr.get('rms_mm'), '.4f')} mm, "
        f"max {_f(tr.get('max_mm'), '.4f')} mm",
        f"joints:      th2 {_f(j.get('th2_deg'), '.3f')}°, th5 {_f(j.get('th5_deg'), '.3f')}°; "
        f"T2 {_f(j.get('tau2_nm'), '+.3f')} N·m, T5 {_f(j.get('tau5_nm'), '+.3f')} N·m",
        "drives:      " + ", ".join(f"node {d['node_id']} {d['state']} (0x{d['statusword']:04X})"
                                    for d in s.get("drives", [])),
        f"fault:       {_fault_text(s.get('fault'))}",
    ]
    cal = s.get("calibration")
    if cal:
        lines.append(f"calibration: {cal}")
    lines.append(f"socket:      {s.get('socket', {}).get('requests')} requests, {s.get('socket', {}).get('errors')} "
                 f"errors")
    return "\n".join(lines)


def _fault_text(fault) -> str:
    if not fault:
        return "none"
    return f"{fault['name']} (exit code {fault['exit_code']}): {fault['reason']}"


def format_follow(s: dict) -> str:
    """The compact view of `status --follow` (six lines)."""
    if s.get("state") == "setup":
        return f"fivebar-rt setup: booting and configuring the drives (pid {s.get('pid')})"
    tr, t, o, j = s.get("tracking", {}), s.get("timing_us", {}), s.get("overruns", {}), s.get("joints", {})
    p99 = lambda m: _f(t.get(m, {}).get("p99"), ".0f")  # noqa: E731
    return "\n".join([
        f"fivebar-rt {s.get('state'):<9} {s.get('trajectory', {}).get('kind')} / {s.get('controller')}   "
        f"cycle {s.get('cycle')}   t {_f(s.get('trajectory', {}).get('t_s'), '.2f')} s   pid {s.get('pid')}",
        f"error   {_f(tr.get('error_mm'), '7.4f')} mm   RMS {_f(tr.get('rms_mm'), '.4f')} mm   "
        f"max {_f(tr.get('max_mm'), '.4f')} mm",
        f"torque  T2 {_f(j.get('tau2_nm'), '+6.3f')} N·m   T5 {_f(j.get('tau5_nm'), '+6.3f')} N·m   "
        f"th2 {_f(j.get('th2_deg'), '7.2f')}°   th5 {_f(j.get('th5_deg'), '7.2f')}°",
        f"timing  p99 wake {p99('wake_late')} µs  compute {p99('compute')} µs  total {p99('total')} µs   "
        f"overruns {o.get('late_wake')} late / {o.get('slow_cycle')} slow",
        "drives  " + "   ".join(f"{d['node_id']}: {d['state']}" for d in s.get("drives", [])),
        f"fault   {_fault_text(s.get('fault'))}",
    ])


def follow(path: str, *, interval_s: float = 0.25, count: int | None = None, as_json: bool = False,
           out=None, timeout_s: float = 1.0, sleep: Callable[[float], None] = time.sleep) -> int:
    """Refresh the compact view every interval_s until Ctrl-C, `count` refreshes, or the daemon ends.

    On a terminal the view is redrawn in place; otherwise each refresh is a
    block (or one JSON line with as_json). Returns the exit code.
    """
    out = out or sys.stdout
    tty = out.isatty() and not as_json
    shown = 0
    try:
        while count is None or shown < count:
            started = time.monotonic()
            try:
                reply = request(path, "status", timeout_s)
            except OperatorError as exc:
                if shown == 0:
                    raise
                out.write(f"\ndaemon no longer answering ({exc})\n")
                return 0
            if not reply.get("ok"):
                raise OperatorError(reply.get("error", "error reply"))
            if as_json:
                out.write(json.dumps(reply) + "\n")
            elif tty:
                out.write("\x1b[H\x1b[2J" + format_follow(reply) + "\n(Ctrl-C to quit)\n")
            else:
                out.write(format_follow(reply) + "\n\n")
            out.flush()
            shown += 1
            if count is not None and shown >= count:
                break
            sleep(max(0.0, interval_s - (time.monotonic() - started)))
    except KeyboardInterrupt:
        out.write("\n")
        out.flush()
    return 0


__all__ = ["OperatorError", "find_socket", "follow", "format_follow", "format_status", "request",
           "socket_candidates", "wait_for_exit"]
