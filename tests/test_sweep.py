"""fivebar_rt.sweep: the same numbers in this process, in local worker processes and on a Dask LocalCluster;
a missing extra or a bad scheduler is one line and exit 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fivebar_rt import matrix, sweep

ROOT = Path(__file__).resolve().parents[1]
# Short runs (4 s at 5–10 ms: 400–800 cycles), two laws, a 13 cm start among them.
CASES = ["path=circle,dt=10ms,speed=1.5x,payload=0.8kg", "path=line,angle=30deg,dt=5ms,mass=1.2x,coulomb=0.1Nm",
         "path=rectangle,size=40mm,aspect=0.8,corner=12mm,start=fig5,dir=180deg,dt=8ms"]
TASKS = [(c, label, label, {}) for c in CASES for label in ("smc", "fsmc")]


def test_in_process_local_processes_and_a_local_cluster_give_the_same_numbers():
    distributed = pytest.importorskip("distributed")
    here = sweep.run(matrix.run_task, TASKS, workers=1, progress=False)
    local = sweep.run(matrix.run_task, TASKS, workers=2, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = sweep.run(matrix.run_task, TASKS, scheduler=cluster.scheduler_address, progress=False)
    assert [(r.scenario, r.label) for r in remote] == [(t[0], t[1]) for t in TASKS]   # task order
    assert all(r.metrics is not None for r in here)
    # CaseResult compares every metric exactly (wall-clock speed excluded): deterministic simulations
    assert here == local == remote
    assert len({r.metrics.converged_rms_mm for r in here}) == len(TASKS)   # six different runs, not one repeated


def test_a_scheduler_without_the_cluster_extra_is_one_line_naming_it():
    # `distributed` made unimportable, as where the extra is not installed
    code = ("import sys, runpy; sys.modules['distributed'] = None; sys.path.insert(0, 'benchmarks'); "
            "sys.argv = ['paper_benchmark.py', '--scheduler', 'tcp://127.0.0.1:8786', '--case', 'dt=5ms']; "
            "runpy.run_path('benchmarks/paper_benchmark.py', run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'fivebar_rt[cluster]'" in lines[0], proc.stderr


def test_a_malformed_scheduler_address_is_one_line_and_exit_2():
    pytest.importorskip("distributed")
    proc = subprocess.run([sys.executable, "benchmarks/paper_benchmark.py", "--scheduler", "127.0.0.1",
                           "--case", "dt=5ms"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "paper_benchmark: error: --scheduler '127.0.0.1': expected a scheduler address such as tcp://127.0.0.1:8786"]


def test_an_unreachable_scheduler_is_a_sweep_error_naming_it(monkeypatch):
    pytest.importorskip("distributed")
    from support import free_port
    monkeypatch.setattr(sweep, "CONNECT_TIMEOUT_S", 2.0)
    address = f"tcp://127.0.0.1:{free_port()}"      # nothing listens there
    with pytest.raises(sweep.SweepError, match=rf"--scheduler {address}: cannot reach a Dask scheduler there"):
        sweep.run(matrix.run_task, TASKS[:1], scheduler=address, progress=False)


def test_workers_below_one_are_refused():
    with pytest.raises(sweep.SweepError, match="--workers: expected at least 1, got 0"):
        sweep.Sweep(workers=0)


def test_a_config_error_in_a_worker_reaches_the_caller_as_itself():
    """A task whose gains are refused in a worker process: the ConfigError, naming the key, not a broken pool."""
    from fivebar_rt.config import ConfigError
    bad = [(CASES[0], "fsmc", "fsmc", {"sdot_range_radps2": "1e12"}), TASKS[0]]
    with pytest.raises(ConfigError, match=r"sdot_range_radps2: expected .*\(0, 1e\+06\]"):
        sweep.run(matrix.run_task, bad, workers=2, progress=False)
