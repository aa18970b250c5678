"""The command lines of benchmarks/paper_benchmark.py and benchmarks/gain_search.py (their sweeps through
fivebar_rt/sweep.py): a bad argument or file is one line naming it and exit 2, before anything runs; what
is given is used (never silently ignored); --save/--load keep how a run was made and never let a subset
rewrite the docs."""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CASE = "path=circle,dt=5ms"            # the tiniest run: 800 cycles, fsmc and fsmc-paper ≈ 1 s
TINY = ["--case", CASE, "--controllers", "fsmc", "--workers", "1"]
SCHEDULER_FORM = "expected a scheduler address such as tcp://127.0.0.1:8786"


def _run(script: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, f"benchmarks/{script}.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def _bench(*args: str) -> subprocess.CompletedProcess:
    return _run("paper_benchmark", *args)


def _search(*args: str) -> subprocess.CompletedProcess:
    return _run("gain_search", "--controller", "fsmc", "--case", CASE, "--workers", "1", *args)


def _refused(proc: subprocess.CompletedProcess, script: str, *words: str) -> str:
    """Exit 2 with one stderr line, `script: error: ...` holding every word, and nothing run."""
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"{script}: error: "), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert "runs" not in proc.stdout and "start:" not in proc.stdout, proc.stdout
    return lines[0]


def _row(stdout: str, label: str) -> list[str]:
    """The summary table's cells of one controller."""
    line = next(line for line in stdout.splitlines() if line.startswith(f"| {label} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


# --- 1. paper_benchmark --set ---------------------------------------------------------------------------
@pytest.mark.parametrize("pair, words", [
    ("kf_nm=0.5", ["--set 'kf_nm=0.5'", "expected CTL.KEY=VALUE", "fsmc.kf_nm=0.5"]),
    ("pid.k=2", ["--set 'pid.k=2'", "'pid' is not a controller (ctc, smc, fsmc)"]),
    ("FSMC.kf_nm=0.5", ["--set 'FSMC.kf_nm=0.5'", "'FSMC' is not a controller"]),
    ("smc.k_nm=3", ["--set 'smc.k_nm=3'", "smc is not among --controllers (fsmc)", "unused"]),
    ("fsmc.kf_nm", ["--set 'fsmc.kf_nm'", "expected CTL.KEY=VALUE"]),
    ("fsmc.KF_NM=0.5", ["--set", "fsmc.KF_NM", "unknown gain"]),
])
def test_paper_benchmark_refuses_a_set_it_would_not_use(pair, words):
    _refused(_bench(*TINY, "--no-write", "--set", pair), "paper_benchmark", *words)


def test_paper_benchmark_a_valid_set_changes_the_result():
    cmd = [sys.executable, "benchmarks/paper_benchmark.py", *TINY, "--no-write"]
    procs = [subprocess.Popen(cmd + extra, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for extra in ([], ["--set", "fsmc.kf_nm=0.5"])]        # both at once: 2 cores
    (shipped, _), (changed, err) = (p.communicate(timeout=60) for p in procs)
    assert [p.returncode for p in procs] == [0, 0], err
    a, b = _row(shipped, "fsmc"), _row(changed, "fsmc")
    tv_shipped, tv_changed = float(a[5]), float(b[5])      # median torque TV (N·m/s)
    assert tv_changed < 0.8 * tv_shipped, (a, b)          # kf 3.8 → 0.5 N·m: a much gentler fuzzy term
    assert float(_row(changed, "fsmc-paper")[2]) != float(_row(shipped, "fsmc-paper")[2])   # fsmc's set reaches it


# --- 2. gain_search --set, --step, --min-step, --gain ----------------------------------------------------
def test_gain_search_takes_a_set_named_for_the_searched_controller():
    proc = _search("--set", "fsmc.kf_nm=2", "--only", "kf_nm", "--budget", "1")
    assert proc.returncode == 0, proc.stderr
    assert "start: cost" in proc.stdout and "{'kf_nm': 2.0}" in proc.stdout
    assert "\n  kf_nm: 2.0\n" in proc.stdout


@pytest.mark.parametrize("args, words", [
    (["--set", "smc.k_nm=2"], ["--set 'smc.k_nm=2'", "not the searched controller (--controller fsmc)"]),
    (["--set", "pid.k=2"], ["--set 'pid.k=2'", "'pid' is not a controller"]),
    (["--step", "0"], ["--step", "expected a relative step > 0", "got 0"]),
    (["--step", "-0.2"], ["--step", "got -0.2"]),
    (["--min-step", "0.5"], ["--min-step", "at most --step (0.4)", "got 0.5"]),
    (["--min-step", "0"], ["--min-step", "got 0"]),
    (["--gain", "lambda_per_s=600:800", "--only", "lambda_per_s"],
     ["--gain: lambda_per_s: 600:800 leaves the gain's declared range", "(0, 500] 1/s"]),
    (["--gain", "kf_nm=1:200"], ["--gain: kf_nm", "(0, 100] N·m"]),
    (["--gain", "approach_fit=1:2"], ["--gain: approach_fit", "not a numeric gain"]),
])
def test_gain_search_refuses_bad_arguments_at_start(args, words):
    _refused(_search(*args), "gain_search", *words)


# --- 3. paper_benchmark --save / --load ----------------------------------------------------------------
@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, str]:
    """A tiny run with an override, saved: (the file, its printed output)."""
    path = tmp_path_factory.mktemp("saved") / "run.json"
    proc = _bench(*TINY, "--set", "fsmc.kf_nm=0.5", "--save", str(path))
    assert proc.returncode == 0, proc.stderr
    assert f"saved to {path}" in proc.stdout
    return path, proc.stdout


def test_save_refuses_a_place_it_cannot_write_before_the_run(tmp_path):
    started = time.monotonic()
    _refused(_bench(*TINY, "--save", str(tmp_path / "nope" / "run.json")), "paper_benchmark",
             "--save", "nope/run.json", "does not exist")
    _refused(_bench(*TINY, "--save", str(tmp_path)), "paper_benchmark", "--save", "not a directory")
    (tmp_path / "file").write_text("")
    _refused(_bench(*TINY, "--save", str(tmp_path / "file" / "run.json")), "paper_benchmark",
             "--save", "is not a directory")
    assert time.monotonic() - started < 5.0        # refused before the run, not after it
    assert not list(tmp_path.glob("**/*.json"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_save_refuses_an_unwritable_directory(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        _refused(_bench(*TINY, "--save", str(folder / "run.json")), "paper_benchmark", "--save", "not writable")
    finally:
        folder.chmod(0o755)


def test_load_judges_the_saved_run_as_it_was_made_and_writes_no_doc(saved):
    path, printed = saved
    docs = {p: p.read_bytes() for p in (ROOT / "docs").glob("*-benchmark.md")}
    proc = _bench("--load", str(path))          # no --controllers, --set, --case: all from the file
    assert proc.returncode == 0, proc.stderr
    assert _row(proc.stdout, "fsmc") == _row(printed, "fsmc")
    assert _row(proc.stdout, "fsmc-paper") == _row(printed, "fsmc-paper")
    note = [line for line in proc.stdout.splitlines() if line.startswith("not writing docs/")]
    assert note == ["not writing docs/extended-benchmark.md: the loaded run is not the one it describes "
                    "(a run of --case, --cases or --draw, not a matrix), as with --no-write"]
    assert {p: p.read_bytes() for p in docs} == docs
    # what the file records, given again, agrees
    assert _bench("--load", str(path), "--controllers", "fsmc", "--set", "fsmc.kf_nm=0.5", "--case", CASE,
                  "--no-write").returncode == 0


@pytest.mark.parametrize("args, words", [
    (["--controllers", "ctc,smc,fsmc"], ["was made with --controllers fsmc, not ctc,smc,fsmc", "leave --controllers out"]),
    (["--matrix", "both"], ["--matrix"]),
    (["--set", "fsmc.kf_nm=0.6"], ["was made with --set fsmc.kf_nm=0.5, not fsmc.kf_nm=0.6"]),
    (["--case", "path=line,dt=5ms"], ["was made with --case path=circle,dt=5ms"]),
    (["--save", "again.json"], ["--save", "not with --load"]),
    (["--workers", "2"], ["--workers: 2: not with --load: nothing runs"]),
    (["--scheduler", "tcp://127.0.0.1:8786"], ["--scheduler: tcp://127.0.0.1:8786: not with --load"]),
])
def test_load_refuses_arguments_that_contradict_the_file(saved, args, words):
    path, _ = saved
    _refused(_bench("--load", str(path), "--no-write", *args), "paper_benchmark", *words)


def test_load_refuses_a_file_it_cannot_use_in_one_line(saved, tmp_path):
    path, _ = saved
    data = path.read_bytes()
    record = json.loads(data)
    (tmp_path / "truncated.json").write_bytes(data[:len(data) // 2])
    (tmp_path / "garbage.json").write_bytes(b"not JSON at all\n")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00")
    (tmp_path / "dict.json").write_text(json.dumps({"results": []}))
    (tmp_path / "list.json").write_text(json.dumps([record]))
    broken = {**record, "done": [{**record["done"][0], "metrics": {"converged_rms_mm": "0.1"}}] + record["done"][1:]}
    (tmp_path / "types.json").write_text(json.dumps(broken))
    (tmp_path / "short.json").write_text(json.dumps({**record, "done": record["done"][:1]}))   # a result missing
    # what --save wrote before it wrote JSON; loading it would run whatever it holds
    (tmp_path / "old.pickle").write_bytes(pickle.dumps({"format": "fivebar_rt paper_benchmark results, format 2"}))
    cases = [("missing.json", "no such file"), (".", "is a directory"),
             ("truncated.json", "not a results file written by --save"),
             ("garbage.json", "not a results file written by --save"),
             ("binary.json", "not a results file written by --save"),
             ("dict.json", "another shape"), ("list.json", "another shape"), ("types.json", "wrong types"),
             ("short.json", "its 1 results are not its 1 scenarios × fsmc, fsmc-paper"),
             ("old.pickle", "is a pickle (an older --save): not read")]
    procs = [(name, word, subprocess.Popen([sys.executable, "benchmarks/paper_benchmark.py", "--load",
                                            str(tmp_path / name)], cwd=ROOT, stdout=subprocess.PIPE,
                                           stderr=subprocess.PIPE, text=True)) for name, word in cases]
    for name, word, p in procs:
        out, err = p.communicate(timeout=60)
        proc = subprocess.CompletedProcess(p.args, p.returncode, out, err)
        _refused(proc, "paper_benchmark", "--load", str(tmp_path / name).rstrip("/."), word)


# --- 4. --filter matching nothing, or no 13 cm start --------------------------------------------------
def test_a_filter_matching_nothing_is_one_line():
    _refused(_bench("--filter", "nomatch", "--controllers", "fsmc", "--workers", "1", "--no-write"),
             "paper_benchmark", "--filter: nomatch: no scenario matches")


def test_a_filter_without_a_13cm_start_is_judged_not_a_traceback():
    proc = _bench("--filter", "fig4-circle-2x-dt5-mismatch-payload", "--controllers", "fsmc", "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    assert _row(proc.stdout, "fsmc")[4:6] == ["nan", "nan"]   # median, worst time to 1 mm: no 13 cm start here
    assert "not writing docs/paper-benchmark.md: this run is not the one it describes (--filter " in proc.stdout


# --- 5. --scheduler ----------------------------------------------------------------------------------
@pytest.mark.parametrize("script", ["paper_benchmark", "gain_search"])
@pytest.mark.parametrize("address, detail", [
    ("tcp://127.0.0.1:abc", "the port 'abc' is not a number in 1–65535"),
    ("http://127.0.0.1:8786", "SCHEME://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "the port '99999'"),
    ("tcp://127.0.0.1", "no port"),
    ("", ""),
])
def test_a_malformed_scheduler_is_refused_at_once(script, address, detail):
    pytest.importorskip("distributed")
    started = time.monotonic()
    run = _bench if script == "paper_benchmark" else _search
    args = [*TINY, "--no-write"] if script == "paper_benchmark" else []
    proc = run(*args, "--scheduler", address)
    assert time.monotonic() - started < 5.0           # no connect timeout waited out
    line = _refused(proc, script, f"--scheduler {address!r}: {SCHEDULER_FORM}", detail)
    assert "Exception ignored" not in proc.stderr, line


def test_a_refused_scheduler_connection_is_one_line_after_the_timeout():
    pytest.importorskip("distributed")
    code = ("import sys, runpy; sys.path.insert(0, 'benchmarks'); from fivebar_rt import sweep; "
            "sweep.CONNECT_TIMEOUT_S = 1.0; "
            f"sys.argv = ['paper_benchmark.py', '--scheduler', 'tcp://127.0.0.1:1', *{TINY!r}, '--no-write']; "
            "runpy.run_path('benchmarks/paper_benchmark.py', run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    _refused(proc, "paper_benchmark", "--scheduler tcp://127.0.0.1:1: cannot reach a Dask scheduler there within 1 s")


def test_a_scheduler_the_client_cannot_set_up_is_one_line_without_the_client_s_noise():
    pytest.importorskip("distributed")
    started = time.monotonic()
    proc = _bench(*TINY, "--no-write", "--scheduler", "tls://127.0.0.1:1")    # no TLS configured for Dask
    assert time.monotonic() - started < 5.0                                   # not the half-made Client's 20 s
    _refused(proc, "paper_benchmark", "--scheduler tls://127.0.0.1:1: cannot connect to a Dask scheduler there", "TLS")


# --- 6. --workers / --jobs -----------------------------------------------------------------------------
@pytest.mark.parametrize("args, words", [
    (["--workers", "0"], ["--workers: expected at least 1, got 0"]),
    (["--jobs", "0"], ["--jobs: expected at least 1, got 0"]),
    (["--workers", "100000"], ["--workers: expected at most", "got 100000"]),
    (["--jobs", "100000"], ["--jobs: expected at most", "got 100000"]),
    (["--workers", "1", "--jobs", "2"], ["--jobs 2 and --workers 1: give one"]),
])
def test_paper_benchmark_refuses_worker_counts_out_of_range(args, words):
    _refused(_bench("--case", CASE, "--controllers", "fsmc", "--no-write", *args), "paper_benchmark", *words)


def test_gain_search_refuses_absurd_worker_counts():
    from fivebar_rt import sweep
    line = _refused(_run("gain_search", "--controller", "fsmc", "--case", CASE, "--workers", "100000"), "gain_search",
                    "--workers: expected at most")
    assert f"at most {sweep.max_workers()} (8 × the {os.cpu_count()} CPUs)" in line


@pytest.mark.parametrize("script, args, words", [
    ("paper_benchmark", ["--controllers", "", "--no-write"], ["--controllers: ''"]),   # before: every controller ran
    ("paper_benchmark", ["--case", CASE, "--filter", "fig5", "--no-write"], ["--case: runs the cases", "--filter"]),
    ("paper_benchmark", ["--case", CASE, "--matrix", "both", "--no-write"], ["--case: runs the cases", "--matrix"]),
    ("gain_search", ["--controller", "fsmc", "--case", CASE, "--filter", "fig5"], ["--case: runs the cases", "--filter"]),
    ("gain_search", ["--controller", "fsmc", "--case", CASE, "--matrix", "both"], ["--case: runs the cases", "--matrix"]),
], ids=["bench-empty-controllers", "bench-case-filter", "bench-case-matrix", "search-case-filter", "search-case-matrix"])
def test_an_argument_that_would_go_unused_or_mean_everything_is_refused(script, args, words):
    _refused(_run(script, *args), script, *words)


def test_only_the_runs_the_docs_describe_write_them():
    """docs/paper-benchmark.md is of --matrix paper, docs/extended-benchmark.md of --matrix both: whole matrices,
    ctc, smc and fsmc, the shipped gains."""
    import importlib.util

    from fivebar_rt.scenario import scenario_names
    sys.path.insert(0, str(ROOT / "benchmarks"))   # the script imports its sibling extended_doc
    try:
        spec = importlib.util.spec_from_file_location("paper_benchmark", ROOT / "benchmarks" / "paper_benchmark.py")
        bench = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    every, paper = ["ctc", "smc", "fsmc"], scenario_names()
    assert bench._not_the_doc("paper", every, [], {}, [], paper) is None
    assert bench._not_the_doc("both", every, [], {}, [], paper + ["path=circle,dt=5ms"]) is None
    assert "--matrix extended" in bench._not_the_doc("extended", every, [], {}, [], ["path=circle,dt=5ms"])
    assert "--controllers fsmc" in bench._not_the_doc("paper", ["fsmc"], [], {}, [], paper)
    assert "--set fsmc.kf_nm=3" in bench._not_the_doc("paper", every, [], {"fsmc": {"kf_nm": "3"}}, [], paper)
