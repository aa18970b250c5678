"""The control path's C extensions (fivebar_rt/native.py): the same runs as its Python source, bit for bit, and the
source wherever the extensions were not built from the sources beside them."""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

import pytest
from support import REPEATED_CASE, STALLED_CASE

from fivebar_rt import native

BUILT = native.USED
needs_build = pytest.mark.skipif(not BUILT, reason=f"the C extensions are not in use: {native.WHY_NOT}")

# Every law, on the path and on approaches: the estimates, the approach fit (taken, refitted, carried), the
# predictor, the preview, the hold model, clipped torques at 10 ms; and the paper's FSMC, every add-on off.
_RUNS = """
import dataclasses, hashlib, sys
import numpy as np
from fivebar_rt import native
from fivebar_rt.extended import parse_case
from fivebar_rt.matrix import controllers_config, paper_law_overrides, robot_config
from fivebar_rt.scenario import case_scenario, named_scenario, with_changes
from fivebar_rt.simulate import simulate
from fivebar_rt.control.build import with_overrides
print(native.status().split(" ")[0])
shipped = controllers_config()
paper = with_overrides(shipped, "fsmc", paper_law_overrides(shipped))
for name, law, duration in CASES:
    scenario = case_scenario(parse_case(name)) if name.startswith("path=") else named_scenario(name)
    controllers = paper if law == "fsmc-paper" else shipped
    run = simulate(robot_config(), controllers, with_changes(scenario, duration_s=duration), law.split("-")[0],
                   compiled=False)
    digest = hashlib.sha256()
    for column in sorted(run.data):
        digest.update(column.encode() + np.ascontiguousarray(run.data[column]).tobytes())
    print(digest.hexdigest())
"""
CASES = [("fig4-circle-mismatch", law, 2.0) for law in ("ctc", "smc", "fsmc", "fsmc-paper")] + [
    ("fig5-circle-dt5-mismatch-payload", "fsmc", 2.0), ("fig5-circle-dt5-mismatch-payload", "smc", 2.0),
    ("fig6-lemniscate-2x-mismatch", "ctc", 2.0), (REPEATED_CASE, "fsmc", 2.0), (STALLED_CASE, "smc", 1.5)]


def _runs(pure: bool, cwd: Path) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != native.PURE_ENV}
    if pure:
        env[native.PURE_ENV] = "1"
    out = subprocess.run([sys.executable, "-c", f"CASES = {CASES!r}\n" + _RUNS], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.split()


def test_where_a_c_compiler_is_the_control_path_runs_compiled():
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler: the package runs from source")
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").is_file():
        pytest.skip("no Python headers (python3-dev): the package runs from source")
    assert BUILT, native.WHY_NOT
    from fivebar_rt.control import smc
    assert any(smc.__file__.endswith(suffix) for suffix in EXTENSION_SUFFIXES), smc.__file__


@needs_build
def test_compiled_and_source_give_the_same_runs_bit_for_bit(tmp_path):
    compiled, source = _runs(False, tmp_path), _runs(True, tmp_path)
    assert compiled[0] == "compiled" and source[0] == "Python"
    assert len(compiled) == len(CASES) + 1
    different = [case[:2] for case, a, b in zip(CASES, compiled[1:], source[1:]) if a != b]
    assert not different, different


def _package_copy(root: Path) -> Path:
    """The compiled modules' sources, an empty file named as each one's extension, and a manifest of these sources."""
    package = root / "fivebar_rt"
    for module in native.COMPILED:
        for suffix in (".py", ".pxd"):
            target = native.source_path(module, package, suffix)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(native.source_path(module, suffix=suffix), target)
        native.source_path(module, package, EXTENSION_SUFFIXES[0]).touch()
    (package / native.MANIFEST).write_text(json.dumps({"sources_sha256": native.sources_digest(package)}))
    return package


def test_the_extensions_are_used_only_while_they_match_their_sources(tmp_path):
    package = _package_copy(tmp_path)
    assert native.choose(package, {}) == (True, "")
    used, why = native.choose(package, {native.PURE_ENV: "1"})
    assert not used and native.PURE_ENV in why
    assert native.choose(package, {native.PURE_ENV: "0"}) == (True, "")

    smc = native.source_path("fivebar_rt.control.smc", package)
    smc.write_text(smc.read_text() + "\n# edited after the build\n")
    used, why = native.choose(package, {})
    assert not used and "sources changed" in why and "pip install -e ." in why

    (package / native.MANIFEST).unlink()
    used, why = native.choose(package, {})
    assert not used and native.MANIFEST in why

    _package_copy(tmp_path)   # a build again, then one extension gone: all run from source, never some of each
    native.source_path("fivebar_rt.control.adapt", package, EXTENSION_SUFFIXES[0]).unlink()
    used, why = native.choose(package, {})
    assert not used and "no C extension" in why


@needs_build
def test_a_tree_edited_after_its_build_runs_its_source_and_says_so(tmp_path):
    tree = tmp_path / "tree"
    shutil.copytree(native.PACKAGE_DIR, tree / "fivebar_rt", ignore=shutil.ignore_patterns("__pycache__"))
    probe = "import fivebar_rt.cycle as c, fivebar_rt.native as n; print(n.USED, c.__file__)"
    env = {"PYTHONPATH": str(tree), "PATH": os.environ.get("PATH", "/usr/bin:/bin")}
    fresh = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=120)
    assert fresh.returncode == 0 and fresh.stdout.startswith("True ") and fresh.stderr == "", fresh
    cycle = tree / "fivebar_rt" / "cycle.py"
    cycle.write_text(cycle.read_text() + "\n# edited after the build\n")
    stale = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=120)
    assert stale.returncode == 0, stale.stderr
    assert stale.stdout.split() == ["False", str(cycle)]
    assert stale.stderr.count("running the control path from its Python source") == 1, stale.stderr
    assert "sources changed" in stale.stderr
