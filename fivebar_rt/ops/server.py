"""The operator's control socket, served without blocking from the loop's thread.

Why not a server thread: a thread that holds the GIL delays the loop's wake
by up to the switch interval (docs/architecture.md §5), and a status reply (a few
percentiles, a JSON encoding) holds it for tens of µs at a time, at moments
the loop does not choose. Served here, all of it runs on the loop's thread
after the cycle's RPDOs are sent, so it can only use the cycle's slack, and
its cost per cycle has a fixed bound:

- one `poll(0)` on the listening socket and the open connections (≈ 1–2 µs,
  the whole cost of an idle cycle; docs/operator.md has the figure);
- at most `accepts_per_poll` `accept`s, each followed at once by one
  non-blocking `recv`, and one bounded `recv` per ready connection (at most
  `max_clients` of them), every socket non-blocking;
- at most one expensive request (`status`, ≈ 100–200 µs on the loop's
  thread, p99 ≈ 400 µs on the development VM) per call, none sooner than
  `min_interval_s` after the previous one, and only when the caller says
  the cycle left enough slack (`slack_until_ns`, the next deadline: the
  answer must fit `answer_budget_s` before it) or the request has waited
  `max_defer_s`; `stop` and `estop` are cheap and are handled at once,
  never queued behind status requests.

Why stop and estop get through a flood of connections: a client sends its
line right after `connect` returns (the connection is then in the listen
backlog, its bytes in its receive queue), so a request read on accept needs
no slot and a stop is acted upon in the same call. The backlog is large
(LISTEN_BACKLOG: more connections than a flood holds fit in it, so a new
client's connect does not wait) and drained `accepts_per_poll` per call, so
a stop behind N other connections is reached within N / accepts_per_poll
calls. A connection whose line is not complete takes a slot; with all
`max_clients` slots taken, the oldest that has not sent a complete line is
closed (with an error reply that says so) to make room: a flood churns
among its own connections and never holds the socket. (One socket, not a
second "priority" one: a flood could hold that one just as well.)

A connection that has not sent a complete line within `request_timeout_s`
is answered with an error and closed; so is one whose line is longer than
MAX_REQUEST_BYTES. Nothing a client sends can raise out of `poll`; a handler
that raises gets the client an error reply and is counted.

The socket's folder: created if missing (0750, or 0700 for the per-user
fallback, whose group is nobody else's business); one that exists must be
a real folder owned by this user or root and writable by nobody else, else
the daemon refuses it: a client trusts only such a folder (ops/client.py).

During the blocking set-up (boot, SDO configuration), before the loop runs,
`start_thread()` serves from a thread (no deadline to protect yet), exactly
like the simulated drives; `stop_thread()` hands it back to the loop.
"""
from __future__ import annotations

import collections
import errno
import os
import resource
import select
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from .protocol import (
    MAX_REQUEST_BYTES,
    PRIORITY_COMMANDS,
    SOCKET_MODE,
    RequestError,
    encode_reply,
    fallback_socket_path,
    parse_request,
)

_monotonic_ns = time.monotonic_ns
_PEERCRED = struct.Struct("3i")
_READABLE = select.EPOLLIN | select.EPOLLPRI | select.EPOLLHUP | select.EPOLLERR
_SWEEP_PER_POLL = 4        # timed-out connections closed per call (≈ 20 µs each): 4000/s, more than a flood can time out
_SPARE_FDS = 256           # file descriptors left to the rest of the daemon (bus, log, pipes) under RLIMIT_NOFILE
_UNIX_PATH_MAX = 107
LISTEN_BACKLOG = 1024      # capped by net.core.somaxconn (4096 on current kernels)


class OperatorSocketError(Exception):
    """The control socket cannot be created; one line."""


class Peer(NamedTuple):
    pid: int
    uid: int
    gid: int

    def __str__(self) -> str:
        return f"pid {self.pid}, uid {self.uid}"


Handler = Callable[[str, dict, Peer], dict]


class _Client:
    __slots__ = ("sock", "fd", "buf", "since_ns", "peer", "queued")

    def __init__(self, sock: socket.socket, peer: Peer, now_ns: int):
        self.sock, self.fd, self.buf, self.since_ns, self.peer = sock, sock.fileno(), b"", now_ns, peer
        self.queued = False        # its request is complete and waits in _pending


class ControlServer:
    def __init__(self, path: str, *, mode: int = SOCKET_MODE, max_clients: int = 512, request_timeout_s: float = 1.0,
                 min_interval_s: float = 0.002, answer_budget_s: float = 0.0005, max_defer_s: float = 0.05,
                 backlog: int = LISTEN_BACKLOG, accepts_per_poll: int = 16, accept_budget_s: float = 0.0002,
                 dir_mode: int | None = None):
        self.path = str(path)
        self.mode = mode
        soft_nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
        if soft_nofile != resource.RLIM_INFINITY:   # an accept that fails for want of a descriptor drains nothing
            max_clients = max(1, min(max_clients, soft_nofile - _SPARE_FDS))
        self.max_clients = max_clients
        self.accepts_per_poll = accepts_per_poll
        self.accept_budget_ns = int(accept_budget_s * 1e9)
        self.request_timeout_ns = int(request_timeout_s * 1e9)
        # Encoded once: under a flood these are sent thousands of times a second.
        self._timed_out = encode_reply({"ok": False, "error": f"no complete request line within "
                                                              f"{request_timeout_s:g} s"})
        self._evict = encode_reply({"ok": False, "retry": True, "error": "closed to make room: no complete request "
                                    f"line while {self.max_clients} connections were open; send the line at once"})
        self._busy = encode_reply({"ok": False, "retry": True, "error": f"busy: {self.max_clients} requests "
                                                                        "queued, try again"})
        self.min_interval_ns = int(min_interval_s * 1e9)
        self.answer_budget_ns = int(answer_budget_s * 1e9)
        self.max_defer_ns = int(max_defer_s * 1e9)
        if dir_mode is None:       # the per-user fallback is private; the configured folder is the operators' group's
            dir_mode = 0o700 if os.path.abspath(self.path) == os.path.abspath(fallback_socket_path()) else 0o750
        self._listener, self._inode = _bind(self.path, mode, backlog, dir_mode)
        self._lfd = self._listener.fileno()
        self._poller = select.epoll()          # not poll(): its cost grows with every idle connection held open
        self._poller.register(self._lfd, select.EPOLLIN)
        self._clients: dict[int, _Client] = {}
        self._drain = bytearray(65536)
        self._pending: collections.deque[tuple[_Client, str, dict, int]] = collections.deque()
        self._next_ok_ns = 0
        self._sweep_due_ns = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        # counters (status shows them)
        self.requests = 0          # requests answered (ok or not)
        self.errors = 0            # error replies (bad requests, timeouts, busy)
        self.handler_errors = 0    # the handler raised (a bug: the reply says so)
        self.last_error = ""
        self.busiest_ns = 0        # the longest poll() that had work, ns
        self.evicted = 0           # connections closed to make room for a newer one (a flood's churn)

    # --- serving ---------------------------------------------------------------------------
    def poll(self, handler: Handler, timeout_ms: int = 0, slack_until_ns: int | None = None) -> int:
        """Serve what is ready now (bounded; non-blocking with timeout_ms=0); return requests answered.

        slack_until_ns: when the caller must be done (the loop's next deadline);
        a status request is answered only if it fits before (see module doc).
        """
        if self._pending and timeout_ms:               # a queued request is due before any new event
            timeout_ms = max(0, min(timeout_ms, (self._next_ok_ns - _monotonic_ns()) // 1_000_000 + 1))
        events = self._poller.poll(timeout_ms / 1000)
        if not events and not self._pending:
            if self._clients and _monotonic_ns() >= self._sweep_due_ns:
                self._sweep(_monotonic_ns())
            return 0
        start = _monotonic_ns()
        answered = 0
        for fd, _ in events:
            if fd == self._lfd:
                answered += self._accept(start, handler)
            else:
                client = self._clients.get(fd)
                if client is not None:
                    answered += self._read(client, handler)
        if self._pending and start >= self._next_ok_ns:
            client, cmd, request, queued_ns = self._pending[0]
            if slack_until_ns is None or _monotonic_ns() + self.answer_budget_ns <= slack_until_ns \
                    or start - queued_ns >= self.max_defer_ns:
                self._pending.popleft()
                answered += self._answer(client, cmd, request, handler)
                self._next_ok_ns = _monotonic_ns() + self.min_interval_ns
        end = _monotonic_ns()
        if end >= self._sweep_due_ns:
            self._sweep(end)
        if end - start > self.busiest_ns:
            self.busiest_ns = end - start
        return answered

    def _accept(self, now_ns: int, handler: Handler) -> int:
        """Up to accepts_per_poll new connections (fewer once accept_budget_s is spent), each read at once: a
        complete request needs no slot."""
        answered = 0
        budget_end = now_ns + self.accept_budget_ns
        for i in range(self.accepts_per_poll):
            if i and _monotonic_ns() > budget_end:
                break
            try:
                sock, _ = self._listener.accept()
            except OSError:        # EAGAIN (drained, or another poller took it), EMFILE, ECONNABORTED ...
                break
            sock.setblocking(False)
            try:
                peer = Peer(*_PEERCRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                              _PEERCRED.size)))
            except OSError:
                peer = Peer(0, -1, -1)
            answered += self._read(_Client(sock, peer, now_ns), handler)
        return answered

    def _enroll(self, client: _Client) -> bool:
        """Give the client a slot (it must wait: incomplete line, or a queued status); False if refused."""
        if len(self._clients) >= self.max_clients:
            oldest = next((c for c in self._clients.values() if not c.queued), None)   # dicts keep insertion order
            if oldest is None:
                self._reply(client, self._busy, error=True)
                return False
            self.evicted += 1
            self._reply(oldest, self._evict, error=True)
        self._clients[client.fd] = client
        return True

    def _read(self, client: _Client, handler: Handler) -> int:
        fresh = client.fd not in self._clients
        try:
            data = client.sock.recv(MAX_REQUEST_BYTES + 1 - len(client.buf))
        except BlockingIOError:
            data = None
        except OSError:
            self._drop(client)
            return 0
        if data == b"":                                # EOF: the request is what came, if anything
            if not client.buf:
                self._drop(client)
                return 0
            line = client.buf
        else:
            if data:
                client.buf += data
            end = client.buf.find(b"\n")
            if end < 0:
                if len(client.buf) > MAX_REQUEST_BYTES:
                    return self._reply(client, {"ok": False, "error": f"request longer than {MAX_REQUEST_BYTES} "
                                                                      "bytes"}, error=True)
                if fresh and self._enroll(client):
                    self._poller.register(client.fd, _READABLE)
                return 0
            line = client.buf[:end]
        if not fresh:
            self._poller.unregister(client.fd)         # one request per connection: stop reading
        try:
            cmd, request = parse_request(line)
        except RequestError as exc:
            return self._reply(client, {"ok": False, "error": str(exc)}, error=True)
        if cmd in PRIORITY_COMMANDS:
            return self._answer(client, cmd, request, handler)
        if fresh and not self._enroll(client):
            return 1
        client.queued = True
        self._pending.append((client, cmd, request, _monotonic_ns()))
        return 0

    def _answer(self, client: _Client, cmd: str, request: dict, handler: Handler) -> int:
        try:
            reply = {"ok": True, "cmd": cmd, **handler(cmd, request, client.peer)}
        except Exception as exc:   # noqa: BLE001 - a bug in the handler must not end the loop
            self.handler_errors += 1
            return self._reply(client, {"ok": False, "cmd": cmd, "error": f"internal error: {exc!r}"}, error=True)
        return self._reply(client, reply, error=not reply.get("ok", True))

    def _reply(self, client: _Client, reply: dict | bytes, *, error: bool) -> int:
        self.requests += 1
        if error:
            self.errors += 1
            self.last_error = reply.decode() if isinstance(reply, bytes) else str(reply.get("error", ""))
        try:
            client.sock.send(reply if isinstance(reply, bytes) else encode_reply(reply))   # small: never blocks
            if error:
                # Unread bytes at close make the peer's recv fail (ECONNRESET) before it reads the
                # reply: drain what an oversized request left, bounded.
                for _ in range(4):
                    if not client.sock.recv_into(self._drain):
                        break
        except (OSError, ValueError):
            pass
        self._drop(client)
        return 1

    def _drop(self, client: _Client) -> None:
        if self._clients.pop(client.fd, None) is not None:
            try:
                self._poller.unregister(client.fd)
            except OSError:                            # already unregistered: its request was complete
                pass
        try:
            client.sock.close()
        except OSError:
            pass

    def _sweep(self, now_ns: int) -> None:
        """Answer and close connections that sent no complete request in time (checked ≈ every 100 ms; at most
        _SWEEP_PER_POLL per call, oldest first: the slots are in the order they were given)."""
        expired: list[_Client] = []
        for client in self._clients.values():
            if now_ns - client.since_ns <= self.request_timeout_ns or len(expired) >= _SWEEP_PER_POLL:
                break
            if not client.queued:
                expired.append(client)
        self._sweep_due_ns = now_ns + (0 if len(expired) >= _SWEEP_PER_POLL else 100_000_000)
        for client in expired:
            self._reply(client, self._timed_out, error=True)

    # --- set-up phase: served from a thread -------------------------------------------------
    def start_thread(self, handler: Handler) -> None:
        if self._thread is not None:
            return
        self._stop.clear()

        def serve():
            while not self._stop.is_set():
                self.poll(handler, timeout_ms=50)

        self._thread = threading.Thread(target=serve, name="control-socket", daemon=True)
        self._thread.start()

    def stop_thread(self, timeout_s: float = 2.0) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout_s)

    # --- end -------------------------------------------------------------------------------
    def close(self) -> None:
        """Close every connection and the listener; remove the socket file if it is still ours. Idempotent."""
        self.stop_thread()
        for client in list(self._clients.values()):
            self._drop(client)
        self._pending.clear()
        if self._listener.fileno() != -1:      # a closed socket's fileno() is -1
            self._listener.close()
            self._poller.close()
            try:
                if os.stat(self.path).st_ino == self._inode:
                    os.unlink(self.path)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _bind(path: str, mode: int, backlog: int, dir_mode: int) -> tuple[socket.socket, int]:
    if len(os.fsencode(path)) > _UNIX_PATH_MAX:
        raise OperatorSocketError(f"control socket {path}: path longer than {_UNIX_PATH_MAX} bytes (a UNIX socket "
                                  "limit); choose a shorter operator.socket or --socket")
    _safe_folder(path, os.path.dirname(os.path.abspath(path)), dir_mode)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise OperatorSocketError(f"control socket {path}: {exc.strerror}") from None
    else:
        if not stat.S_ISSOCK(st.st_mode):
            raise OperatorSocketError(f"control socket {path}: exists and is not a socket")
        _check_stale(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    old_umask = os.umask(0o777 & ~mode)
    try:
        sock.bind(path)
    except OSError as exc:
        sock.close()
        raise OperatorSocketError(f"control socket {path}: cannot bind ({exc.strerror})") from None
    finally:
        os.umask(old_umask)
    try:
        os.chmod(path, mode)
        inode = os.stat(path).st_ino
        sock.listen(backlog)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise OperatorSocketError(f"control socket {path}: {exc.strerror}") from None
    return sock, inode


def _safe_folder(path: str, parent: str, dir_mode: int) -> None:
    """Create the socket's folder (dir_mode), or accept an existing one only if it is a real folder of this user
    or root that nobody else can write: else another user could replace the socket under the daemon's name."""
    try:
        os.mkdir(parent, dir_mode)             # not makedirs: only the last level is ours to create
        os.chmod(parent, dir_mode)             # the umask may have taken bits the operators' group needs
        return
    except FileExistsError:
        pass
    except OSError as exc:
        raise OperatorSocketError(f"control socket {path}: cannot create {parent} ({exc.strerror})") from None
    try:
        st = os.lstat(parent)
    except OSError as exc:
        raise OperatorSocketError(f"control socket {path}: {parent}: {exc.strerror}") from None
    me = os.geteuid()
    if not stat.S_ISDIR(st.st_mode):
        raise OperatorSocketError(f"control socket {path}: {parent} is not a folder (a symlink or a file); "
                                  "remove it")
    private = dir_mode & 0o077 == 0
    if st.st_uid != me and (private or st.st_uid != 0):
        raise OperatorSocketError(f"control socket {path}: {parent} belongs to uid {st.st_uid}, not to this user "
                                  f"(uid {me}){'' if private else ' or root'}; remove it")
    if st.st_mode & (stat.S_ISVTX | 0o002):   # a shared folder (/tmp, /dev/shm): never ours to tighten
        raise OperatorSocketError(f"control socket {path}: {parent} is a shared folder "
                                  f"(mode {stat.S_IMODE(st.st_mode):04o}): give the socket a folder of its own, "
                                  f"e.g. {os.path.join(parent, 'fivebar_rt', os.path.basename(path))}")
    if st.st_mode & 0o022 or (private and st.st_mode & 0o077):
        if st.st_uid != me:
            raise OperatorSocketError(f"control socket {path}: {parent} is writable by others "
                                      f"(mode {stat.S_IMODE(st.st_mode):04o}); make it 0750 or remove it")
        try:
            os.chmod(parent, dir_mode)         # ours: take the others' access away rather than refuse
        except OSError as exc:
            raise OperatorSocketError(f"control socket {path}: cannot chmod {parent} ({exc.strerror})") from None


def _check_stale(path: str) -> None:
    """A socket file is there: another daemon listening is an error; a dead one's file is removed."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        try:
            os.unlink(path)                    # nobody listens: left by a daemon that died
        except OSError as exc:
            raise OperatorSocketError(f"control socket {path}: stale, cannot remove it ({exc.strerror})") from None
        return
    except FileNotFoundError:
        return
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM):
            raise OperatorSocketError(f"control socket {path}: permission denied") from None
        raise OperatorSocketError(f"control socket {path}: {exc.strerror or exc}") from None
    finally:
        probe.close()
    raise OperatorSocketError(f"control socket {path}: another fivebar-rt daemon answers there; stop it first "
                              "(`fivebar-rt stop`) or choose another --socket")


__all__ = ["ControlServer", "OperatorSocketError", "Peer"]
