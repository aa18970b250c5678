"""The client side of the operator socket: `fivebar-rt status|stop|estop`.

Every call is bounded: connect, send and read share one deadline
(`timeout_s`), and a reply is read up to MAX_REPLY_BYTES. A request the
daemon did not act on (a full listen backlog, a "retry" reply when it is
flooded with connections) is sent again until the deadline.

Whom it believes (a stop that reaches a fake server is a stop that did not
happen): the socket's folder must be a folder owned by root, by the user
running the client, or by the service account SERVICE_USER, and writable by
its owner only (anyone else could have put a socket there); the socket file
belongs to that owner or root; the process answering (SO_PEERCRED) runs as
that owner or as root, and a reply naming a pid must name the peer's own.
Anything else is refused with one line, and the client never looks further
(a daemon it may not reach is not a reason to ask another socket).
"""
from __future__ import annotations

import errno
import grp
import json
import os
import pwd
import socket
import stat
import struct
import sys
import time
from collections.abc import Callable, Sequence

from .protocol import MAX_REPLY_BYTES, SERVICE_USER, encode_request, fallback_socket_path

_PEERCRED = struct.Struct("3i")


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
    """The first candidate that exists; a permission error or an untrusted socket ends the search (one line)."""
    for path in candidates:
        try:
            os.lstat(path)
        except (FileNotFoundError, NotADirectoryError):
            continue
        except PermissionError:
            raise OperatorError(_permission_text(path)) from None
        except OSError as exc:
            raise OperatorError(f"{path}: {exc.strerror}") from None
        socket_owner(path)
        return path
    shown = " or ".join(candidates) if candidates else "(none configured)"
    raise OperatorError(f"no daemon: no control socket at {shown} (is `fivebar-rt run` running with this --config?)")


def _name(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def _trusted_uids() -> set[int]:
    uids = {0, os.geteuid()}
    try:
        uids.add(pwd.getpwnam(SERVICE_USER).pw_uid)
    except KeyError:
        pass
    return uids


def _permission_text(path: str) -> str:
    """Which group the operator lacks: the one of the folder it cannot enter, else of the socket itself."""
    folder = os.path.dirname(os.path.abspath(path))
    gid = None
    for where, need in ((folder, os.X_OK), (path, os.W_OK)):
        try:
            st = os.stat(where)
        except OSError:
            continue
        if not os.access(where, need):
            gid = st.st_gid
            break
    try:
        group = grp.getgrgid(gid).gr_name if gid is not None else SERVICE_USER
    except KeyError:
        group = f"gid {gid}"
    user = _name(os.geteuid())
    if gid == 0:   # a daemon started by hand as root: joining group root would give far more than the socket
        return (f"permission denied on {path}: the daemon's socket is for group root only (a daemon started by "
                f"hand as root); run this as root, or run the daemon as the service (systemd/fivebar-rt.service), "
                f"whose socket is for group {SERVICE_USER} (docs/operator.md §4)")
    return (f"permission denied on {path}: {user} is not in group {group}, which the daemon's socket is for; "
            f"ask an administrator for `sudo usermod -aG {group} {user}`, then log in again (docs/operator.md §4)")


def socket_owner(path: str) -> int:
    """The uid the daemon behind `path` must run as (its folder's owner); OperatorError if the place is not safe."""
    folder = os.path.dirname(os.path.realpath(path))
    try:
        st = os.lstat(folder)
        sock_st = os.lstat(path)
    except PermissionError:
        raise OperatorError(_permission_text(path)) from None
    except FileNotFoundError:
        raise OperatorError(f"no daemon: {path} does not exist") from None
    except OSError as exc:
        raise OperatorError(f"{path}: {exc.strerror}") from None
    refusing = f"refusing {path}:"
    if st.st_uid not in _trusted_uids():
        trusted = " or ".join(dict.fromkeys(("root", _name(os.geteuid()), SERVICE_USER)))
        raise OperatorError(f"{refusing} its folder {folder} belongs to {_name(st.st_uid)} (uid {st.st_uid}), not to "
                            f"{trusted}: not the daemon's socket; remove it")
    if st.st_mode & 0o022:
        raise OperatorError(f"{refusing} its folder {folder} is writable by others (mode "
                            f"{stat.S_IMODE(st.st_mode):04o}): anyone could have put a socket there")
    if not stat.S_ISSOCK(sock_st.st_mode):
        raise OperatorError(f"{refusing} not a socket")
    if sock_st.st_uid not in (st.st_uid, 0):
        raise OperatorError(f"{refusing} the socket belongs to {_name(sock_st.st_uid)} (uid {sock_st.st_uid}), its "
                            f"folder to {_name(st.st_uid)}: not the daemon's socket")
    return st.st_uid


def request(path: str, cmd: str, timeout_s: float = 1.0, **fields) -> dict:
    """Send one request, return the daemon's reply (a dict with "ok"); OperatorError when unreachable or untrusted.

    Sent again, until timeout_s, while the daemon says it did not act ("retry") or its backlog is full.
    """
    deadline = time.monotonic() + timeout_s
    owner = socket_owner(path)
    while True:
        reply = _exchange(path, cmd, timeout_s, deadline, owner, fields)
        if reply is not None and not reply.get("retry"):
            return reply
        if time.monotonic() + 0.002 >= deadline:
            if reply is not None:
                return reply
            raise OperatorError(f"the daemon on {path} did not accept a connection within {timeout_s:g} s "
                                "(its listen backlog stayed full)")
        time.sleep(0.001)


def _exchange(path: str, cmd: str, timeout_s: float, deadline: float, owner: int, fields: dict) -> dict | None:
    """One connection: the reply, or None when the connection was not accepted (backlog full)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    try:
        sock.settimeout(max(0.001, deadline - time.monotonic()))
        try:
            sock.connect(path)
        except FileNotFoundError:
            raise OperatorError(f"no daemon: {path} does not exist") from None
        except ConnectionRefusedError:
            raise OperatorError(f"no daemon answers on {path} (a stale socket: the daemon has ended)") from None
        except PermissionError:
            raise OperatorError(_permission_text(path)) from None
        except BlockingIOError:                       # EAGAIN: the listen backlog is full; nothing was sent
            return None
        pid, uid, _ = _PEERCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
        if uid not in (owner, 0):
            raise OperatorError(f"refusing {path}: it is served by {_name(uid)} (uid {uid}, pid {pid}), not by the "
                                f"owner of its folder ({_name(owner)}): not the daemon")
        sock.sendall(encode_request(cmd, **fields))
        data = b""
        while not data.endswith(b"\n") and len(data) < MAX_REPLY_BYTES:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            sock.settimeout(remaining)
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except TimeoutError:
        raise OperatorError(f"the daemon on {path} did not answer within {timeout_s:g} s") from None
    except OSError as exc:
        if exc.errno == errno.EAGAIN:
            return None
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
    if pid and "pid" in reply and reply["pid"] != pid:          # pid 0: the peer is outside our pid namespace
        raise OperatorError(f"refusing {path}: its reply claims pid {reply['pid']!r} but pid {pid} sent it: not the "
                            "daemon")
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
           "socket_candidates", "socket_owner", "wait_for_exit"]
