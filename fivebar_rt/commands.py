"""The operator's commands (`fivebar-rt status | stop | estop`), as the daemon answers them.

`OperatorCommands` is the handler the loop hands the socket server (ops/server.py), served on the loop's
thread between cycles; `setup_handler` answers while the drives are set up (a thread: no loop runs yet).
The socket, its framing and its bounds are ops/; what a command does to the run is here.
"""
from __future__ import annotations

import os
import time

from . import __version__
from .report import status
from .safety import Fault


class OperatorCommands:
    def __init__(self, daemon):
        self.daemon = daemon

    def __call__(self, cmd: str, request: dict, peer) -> dict:
        d = self.daemon
        if cmd == "status":
            return status(d)
        who = f"{request.get('by') or 'operator'} ({peer})"
        done = d.cycle - 1                         # the last cycle run; the next one sees the request
        if cmd == "estop":
            d._event("command", f"estop: {who}")
            if d.fault is None:
                d.guard.detail = f"{who}, over the control socket"
                d._on_fault(Fault.ESTOP)           # the stop sequence begins before the next cycle: torque 0
                note = "torque zero from the next cycle, then quick stop and disable"
            else:
                note = f"already stopping for {d.fault.name}"
            return {"accepted": "estop", "cycle": done, "torque_zero_from_cycle": done + 1, "pid": os.getpid(),
                    "note": note, "exit_code": int(d.fault.fault_class)}
        d._event("command", f"stop: {who}")
        d.stop_request = d.stop_request or f"operator stop: {who}"
        return {"accepted": "stop", "cycle": done, "pid": os.getpid(), "note": f"stopping: {d.stop_request}"}


def setup_handler(config, early: dict):
    """Requests while the drives are set up: status, or a stop/estop noted in `early` (never enabled then)."""
    started = time.monotonic()

    def handle(cmd: str, request: dict, peer) -> dict:
        if cmd == "status":
            return {"state": "setup", "pid": os.getpid(), "version": __version__,
                    "uptime_s": time.monotonic() - started, "config": config.source, "controller": config.controller,
                    "trajectory": {"kind": config.trajectory.path.kind}, "rate_hz": config.loop.rate_hz}
        early.setdefault(cmd, f"{request.get('by') or 'operator'} ({peer})")
        return {"accepted": cmd, "cycle": None, "pid": os.getpid(),
                "note": "during set-up: the drives will not be enabled"}
    return handle
