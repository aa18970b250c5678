"""Helpers shared by the tests that start real processes."""
import hashlib
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fivebar_rt.config import CONFIG_DIR


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PATIENT_HEARTBEAT_MS = 600

# a start at rest on a 2.8× circle with a 2 kg tool, heavier links, 8 ms: the robot falls 10–30 mm behind within 0.1 s
# and stays there, torque unclipped, outside the learning band (what approach_refit_s is for; docs/model.md)
STALLED_CASE = ("path=circle,x=135mm,y=382mm,size=34mm,angle=315deg,dt=8ms,speed=2.8x,payload=2kg,mass=1.35x,"
                "inertia=1.2x,coulomb=0.11Nm,viscous=0.014Nms")
# a start at rest on a 2.7× lemniscate with a 2 kg tool at 10 ms: the robot falls off its path and back several times,
# each excursion too short to fit alone (what approach_fit_carry is for; docs/model.md)
REPEATED_CASE = ("path=lemniscate,x=159mm,y=383mm,size=30mm,aspect=0.85,dt=10ms,speed=2.7x,payload=2kg,mass=1.2x,"
                 "inertia=1.1x,coulomb=0.1Nm,viscous=0.002Nms")


def patient_profile(source: Path, directory: Path) -> Path:
    """The drive profile `source` written into `directory` with 600 ms heartbeat consumers (its EDS path made
    absolute). On a busy host a process may be starved for 200 ms, which a real drive's 60 ms consumer times
    would (rightly) fault: tests about something else use this, tests of heartbeat loss the profile's own."""
    data = yaml.safe_load(source.read_text())
    data["eds"] = str((source.parent / data["eds"]).resolve())
    data["heartbeat"]["drive_consumer_ms"] = data["heartbeat"]["master_consumer_ms"] = PATIENT_HEARTBEAT_MS
    path = directory / "profile.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def wait_port(port: int, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listened on 127.0.0.1:{port} within {timeout} s")


def daemon_config_copy(directory: Path, *replacements: tuple[str, str]) -> Path:
    """config/fivebar.yaml written into `directory`, its file references made absolute and the
    given (old, new) text replacements applied (each must match)."""
    text = ((CONFIG_DIR / "fivebar.yaml").read_text()
            .replace("robot: robot.yaml", f"robot: {CONFIG_DIR / 'robot.yaml'}")
            .replace("controllers: controllers.yaml", f"controllers: {CONFIG_DIR / 'controllers.yaml'}")
            .replace("fuzzy: fuzzy.yaml", f"fuzzy: {CONFIG_DIR / 'fuzzy.yaml'}")
            .replace("drive_profile: ../drivers", f"drive_profile: {CONFIG_DIR.parent / 'drivers'}"))
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    path = directory / "fivebar.yaml"
    path.write_text(text)
    return path


def code_as_of(commit: str, directory: Path, what: str) -> Path:
    """The package and config/ of `commit` extracted into `directory`/before (skip when this checkout
    lacks the commit: `what` says which code it is, for the skip's reason)."""
    repo = CONFIG_DIR.parent
    git = shutil.which("git")
    if git is None or subprocess.run([git, "-C", str(repo), "cat-file", "-e", f"{commit}^{{commit}}"],
                                     capture_output=True).returncode != 0:
        pytest.skip(f"commit {commit} ({what}) is not in this checkout")
    before = directory / "before"
    before.mkdir()
    archive = subprocess.run([git, "-C", str(repo), "archive", commit, "fivebar_rt", "config"],
                             capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(before)], input=archive.stdout, check=True)
    return before


def run_code_of(source: Path, code: str, *args: str, cwd: Path) -> list[str]:
    """Run `code` in a fresh interpreter that imports fivebar_rt from `source`; its stdout's words."""
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=cwd,
                         env={"PYTHONPATH": str(source), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def torque_digest(data) -> str:
    """One sha256 of both torque columns of a run's data: equal digests are equal torques, bit for bit."""
    return hashlib.sha256(np.ascontiguousarray(np.stack([data["tau2"], data["tau5"]])).tobytes()).hexdigest()


# Run in the tree under test (its own fivebar_rt): the gains of the config directory argv[1], each case's
# gains changed where that tree's law has them (an option it lacks is off there), 1.5 s of the scenario.
_TORQUE_DIGESTS = """
import dataclasses, hashlib, sys
import numpy as np
from fivebar_rt.control.build import load_controllers
from fivebar_rt.model import load_robot_config
from fivebar_rt.scenario import load_scenario, with_changes
from fivebar_rt.simulate import simulate
base = load_controllers(sys.argv[1] + "/controllers.yaml")
robot = load_robot_config(sys.argv[1] + "/robot.yaml")
for name, law, changes in CASES:
    gains = getattr(base, law)
    gains = dataclasses.replace(gains, **{k: v for k, v in changes.items() if hasattr(gains, k)})
    run = simulate(robot, dataclasses.replace(base, **{law: gains}), with_changes(load_scenario(name), duration_s=1.5),
                   law, compiled=False)
    print(hashlib.sha256(np.ascontiguousarray(np.stack([run.data["tau2"], run.data["tau5"]])).tobytes()).hexdigest())
"""


def torque_digests(source: Path, config: Path, cases, cwd: Path) -> list[str]:
    """`torque_digest` of each (scenario, law, {gain: value}) run by the code in `source` on `config`'s gains."""
    return run_code_of(source, f"CASES = {cases!r}\n" + _TORQUE_DIGESTS, str(config), cwd=cwd)
