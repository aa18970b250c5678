"""The README's first command through host stalls: `run --sim --duration 10`, SIGSTOP/SIGCONT while it tracks.

    .venv/bin/python benchmarks/bench_stalls.py [--runs 10] [--stalls 3] [--stall-ms 150] [--burners 0]

Each run starts the daemon with the shipped config exactly as the README does
(plus `--socket` in a temporary folder, to know when it tracks), waits until
its status says `track`, then stops the whole process --stalls times for
--stall-ms each (0.3 s apart): what a host that deschedules the VM or the
process does to it. A stall of the whole process is invisible to the
in-process simulated drives (they run on simulated time) and the master does
not blame a drive for time it was not running itself, so every run should end
at its duration with exit 0 and the stalls counted as missed deadlines.
--burners starts that many CPU-bound processes beside it for the whole
measurement. Prints one Markdown row per run and the tally.
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fivebar_rt.ops.client import OperatorError, request


def burn():
    while True:
        pass


def wait_until_tracking(sock: str, proc: subprocess.Popen, timeout_s: float = 60.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        try:
            if request(sock, "status").get("state") == "track":
                return True
        except (OperatorError, OSError):
            pass
        time.sleep(0.02)
    return False


def figure(out: str, before: str, after: str = " ") -> str:
    return out.split(before)[1].split(after)[0] if before in out else "?"


def one_run(duration_s: float, stalls: int, stall_s: float) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        sock = str(Path(folder) / "s.sock")
        proc = subprocess.Popen([sys.executable, "-m", "fivebar_rt.cli", "run", "--sim", "--duration", str(duration_s),
                                 "--socket", sock], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        tracking = wait_until_tracking(sock, proc)
        if tracking:
            for _ in range(stalls):
                proc.send_signal(signal.SIGSTOP)
                time.sleep(stall_s)
                proc.send_signal(signal.SIGCONT)
                time.sleep(0.3)
        out, err = proc.communicate(timeout=120)
    return {"rc": proc.returncode, "tracking": tracking, "stopped": figure(out, "stopped: ", " (exit"),
            "missed": figure(out, "missed deadlines: ", "\n"), "late": figure(out, "overruns: ", " late"),
            "rms": figure(out, "tracking error: RMS ", " mm"), "err": err.strip().splitlines()[-1:]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--stalls", type=int, default=3)
    parser.add_argument("--stall-ms", type=float, default=150.0)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--burners", type=int, default=0, help="CPU-bound processes beside the daemon")
    args = parser.parse_args(argv)
    burners = [multiprocessing.Process(target=burn, daemon=True) for _ in range(args.burners)]
    for b in burners:
        b.start()
    try:
        print(f"{time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f}, {args.burners} burners; "
              f"`run --sim --duration {args.duration:g}`, {args.stalls} × SIGSTOP {args.stall_ms:g} ms while tracking\n")
        print("| run | exit | stopped | late wakes | missed deadlines | RMS (mm) |")
        print("|---|---|---|---|---|---|")
        ok = 0
        for k in range(args.runs):
            r = one_run(args.duration, args.stalls, args.stall_ms / 1e3)
            ok += r["rc"] == 0 and r["tracking"]
            print(f"| {k + 1} | {r['rc']} | {r['stopped']} | {r['late']} | {r['missed']} | {r['rms']} |"
                  + ("" if r["rc"] == 0 else f" {r['err']}"), flush=True)
        print(f"\n{ok} of {args.runs} runs ended at their duration with exit 0.")
        return 0 if ok == args.runs else 1
    finally:
        for b in burners:
            b.terminate()


if __name__ == "__main__":
    sys.exit(main())
