"""The package as its users install it: a wheel built by `python -m build` (sdist, then the wheel from the
sdist, as a release is made) or a plain `pip install .`, each in a fresh venv, run from a directory that is
not the checkout with no --config: the shipped config and drive profile must come from the installed
package. Slow (a build and two installs), and run by CI like every other test."""
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest
import yaml

from fivebar_rt.config import REPO_ROOT

pytestmark = pytest.mark.slow
pytest.importorskip("build")


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}


def _run(cmd, cwd, timeout=600):
    result = subprocess.run([str(c) for c in cmd], cwd=cwd, env=_env(), capture_output=True, text=True,
                            timeout=timeout)
    assert result.returncode == 0, f"{cmd}: exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def _fresh_venv(path: Path) -> Path:
    venv.EnvBuilder(with_pip=True).create(path)
    return path / "bin"


def _check_installed(bindir: Path, workdir: Path) -> None:
    """From `workdir`: the package is the venv's, `run --sim` needs no --config, `config export` stands alone."""
    where = _run([bindir / "python", "-c", "import fivebar_rt.config as c; print(c.__file__); print(c.CONFIG_DIR)"],
                 workdir).stdout.split()
    assert all(Path(p).is_relative_to(bindir.parent) for p in where), where   # not the checkout
    headers = (Path(sysconfig.get_paths()["include"]) / "Python.h").is_file()
    if headers and (shutil.which("cc") or shutil.which("gcc")):   # the install built the C extensions, and uses them
        native = _run([bindir / "python", "-c", "import fivebar_rt.native as n; print(n.status())"], workdir)
        assert native.stdout.strip() == "compiled (Cython)" and native.stderr == "", native
    run = subprocess.run([str(bindir / "fivebar-rt"), "run", "--sim", "--duration", "2", "--socket",
                          str(workdir / "control.sock")], cwd=workdir, env=_env(), capture_output=True, text=True,
                         timeout=120)
    # Set-up passed (shipped config, profile and EDS found, drives enabled) and the loop ran: exit 0 with the
    # whole duration tracked, or a fault while moving (>= 10) that a stall of a busy host can still cause.
    assert "fivebar-rt: enabling drives" in run.stderr, run.stderr
    assert run.returncode == 0 or run.returncode >= 10, (run.returncode, run.stderr)
    assert run.stdout.startswith("stopped: "), run.stdout
    if run.returncode == 0:
        assert run.stdout.startswith("stopped: duration reached (exit code 0)") and "tracked 2.00 s" in run.stdout
    export = _run([bindir / "fivebar-rt", "config", "export", workdir / "site"], workdir)
    assert (workdir / "site/drivers/delta_asda/delta_asda.eds").is_file(), export.stdout
    data = yaml.safe_load((workdir / "site/fivebar.yaml").read_text())
    assert data["drive_profile"] == "drivers/delta_asda/profile.yaml"
    moved = workdir / "moved"
    (workdir / "site").rename(moved)                     # self-contained: works wherever it is put
    check = _run([bindir / "fivebar-rt", "check-config", moved / "fivebar.yaml"], workdir)
    assert check.stdout.startswith(f"{moved / 'fivebar.yaml'}: ok (daemon")


def test_built_wheel_runs_from_any_directory(tmp_path):
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "build", "--outdir", dist, REPO_ROOT], tmp_path)
    wheels = list(dist.glob("fivebar_rt-*.whl"))
    assert len(wheels) == 1, list(dist.iterdir())
    bindir = _fresh_venv(tmp_path / "venv")
    _run([bindir / "pip", "install", "--quiet", wheels[0]], tmp_path)
    work = tmp_path / "elsewhere"
    work.mkdir()
    _check_installed(bindir, work)


def test_plain_pip_install_runs_from_any_directory(tmp_path):
    bindir = _fresh_venv(tmp_path / "venv")
    _run([bindir / "pip", "install", "--quiet", REPO_ROOT], tmp_path)
    work = tmp_path / "elsewhere"
    work.mkdir()
    _check_installed(bindir, work)
