"""benchmarks/gain_search.py: a tiny search prints a gain set that config/controllers.yaml accepts, never worse
than where it started; a grid takes its best point; a bad --gain or --grid is one line and exit 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from fivebar_rt import matrix
from fivebar_rt.config import from_mapping
from fivebar_rt.control.smc import SMCGains

ROOT = Path(__file__).resolve().parents[1]
CASE = "path=line,angle=60deg,dt=10ms,speed=2,payload=1kg"     # 400 cycles a run


def _search(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "benchmarks/gain_search.py", "--workers", "1", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def test_a_small_search_prints_a_section_controllers_yaml_accepts_and_never_worse():
    proc = _search("--controller", "smc", "--case", CASE, "--only", "lambda_per_s,k_nm", "--budget", "4")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    start = float(lines[0].split("cost ")[1].split()[0])
    header = next(line for line in lines if line.startswith("# gain_search.py"))
    best = float(header.split("cost ")[1].split()[0])
    assert best <= start
    assert "4 gain sets" in header and "over 1 cases" in header
    section = yaml.safe_load("\n".join(line for line in lines if not line.startswith(("#", "start:")) and
                                       "evaluated" not in line))
    gains = from_mapping(SMCGains, section["smc"], "printed")
    assert 10.0 <= gains.lambda_per_s <= 80.0 and 0.5 <= gains.k_nm <= 3.8
    assert gains.phi_radps == matrix.controllers_config().smc.phi_radps     # not searched: as configured


def test_a_bad_gain_range_is_one_line_and_exit_2():
    proc = _search("--controller", "smc", "--case", CASE, "--gain", "k_nm=3:1")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "gain_search: error: --gain: k_nm: expected 0 < LOW < HIGH (log-space steps), got 3:1"]


def test_a_grid_with_the_rms_objective_takes_the_set_of_lowest_rms_among_every_combination():
    proc = _search("--controller", "smc", "--case", CASE, "--objective", "rms",
                   "--grid", "lambda_per_s=15,45", "--grid", "k_nm=2,3.8")
    assert proc.returncode == 0, proc.stderr
    header = next(line for line in proc.stdout.splitlines() if line.startswith("# gain_search.py"))
    assert "4 gain sets" in header
    assert "# grid: lambda_per_s=15,45 k_nm=2,3.8" in proc.stdout
    printed = header.split("worst RMS (mm) ")[1].split()[0]
    # the same four sets run here, one by one
    name, = matrix.check_cases([CASE])
    rms = {(lam, k): matrix.run_task((name, "x", "smc", {"lambda_per_s": lam, "k_nm": k})).metrics.converged_rms_mm
           for lam in ("15.0", "45.0") for k in ("2.0", "3.8")}
    (lam, k), lowest = min(rms.items(), key=lambda item: item[1])
    assert printed == f"{lowest:.3f}"
    assert max(rms.values()) > 1.05 * lowest        # the grid's points differ: the choice is not a tie
    section = yaml.safe_load("\n".join(line for line in proc.stdout.splitlines()
                                       if not line.startswith("#") and "evaluated" not in line))
    assert (section["smc"]["lambda_per_s"], section["smc"]["k_nm"]) == (float(lam), float(k))


def test_a_grid_value_out_of_range_or_with_the_compass_flags_is_one_line_and_exit_2():
    proc = _search("--controller", "smc", "--case", CASE, "--grid", "lambda_per_s=30,600")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["gain_search: error: --grid: smc.lambda_per_s: expected a positive "
                                                "sliding-surface slope in (0, 500] 1/s, got 600.0"]
    proc = _search("--controller", "smc", "--case", CASE, "--grid", "k_nm=2,3", "--only", "k_nm")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "gain_search: error: --grid: names the values it evaluates: --only goes with the compass search, not with it"]
    proc = _search("--controller", "smc", "--case", CASE, "--grid", "k_nm=2", "--grid", "k_nm=3")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "gain_search: error: --grid: k_nm: given twice: name each gain once, with all its values"]
