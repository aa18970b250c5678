"""The control path's C extensions: which modules setup.py builds with Cython, and when their Python source runs.

Each module in COMPILED is compiled from its own `.py` with the C types of the `.pxd` beside it (no second
source of the law: the `.pxd` only declares). Compiled, the FSMC control step takes about an eighth of the
time of its source (docs/performance.md); results are bit for bit the same (tests/test_native.py).

A build records the digest of the sources it compiled (MANIFEST). The extensions are used only while that
digest is the sources': `pip install -e .` builds them in place, where an edit or a checkout afterwards
would otherwise run stale code. Then, or with FIVEBAR_PURE_PYTHON=1, or where no extension was built (no C
compiler), every module of COMPILED runs from source; never some of each, as the extensions share C types.

Imports nothing of the package: `fivebar_rt/__init__.py` installs the choice before any of these modules
is imported, and setup.py loads this file alone.
"""
from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
COMPILED = ("fivebar_rt.model.kinematics", "fivebar_rt.model.dynamics", "fivebar_rt.control.base",
            "fivebar_rt.control.estimator", "fivebar_rt.control.predict", "fivebar_rt.control.adapt",
            "fivebar_rt.control.fuzzy", "fivebar_rt.control.smc", "fivebar_rt.control.ctc", "fivebar_rt.trajectory",
            "fivebar_rt.cycle", "fivebar_rt.simulate")
MANIFEST = "native.json"
PURE_ENV = "FIVEBAR_PURE_PYTHON"


def source_path(module: str, package_dir: Path = PACKAGE_DIR, suffix: str = ".py") -> Path:
    return package_dir.joinpath(*module.split(".")[1:]).with_suffix(suffix)


def sources_digest(package_dir: Path = PACKAGE_DIR) -> str:
    """sha256 over every compiled module's `.py` and `.pxd`, in COMPILED's order."""
    digest = hashlib.sha256()
    for module in COMPILED:
        for suffix in (".py", ".pxd"):
            digest.update(source_path(module, package_dir, suffix).read_bytes())
    return digest.hexdigest()


def _extension_built(module: str, package_dir: Path = PACKAGE_DIR) -> bool:
    stem = source_path(module, package_dir).with_suffix("")
    return any(stem.with_name(stem.name + suffix).is_file() for suffix in importlib.machinery.EXTENSION_SUFFIXES)


def _source_asked(environ) -> bool:
    return environ.get(PURE_ENV, "") not in ("", "0")


def choose(package_dir: Path = PACKAGE_DIR, environ=os.environ) -> tuple[bool, str]:
    """(the extensions are used, why not when they are not)."""
    if _source_asked(environ):
        return False, f"{PURE_ENV} is set"
    if not all(_extension_built(m, package_dir) for m in COMPILED):
        return False, "no C extension built (no C compiler at install, or a source checkout)"
    try:
        built = json.loads((package_dir / MANIFEST).read_text())["sources_sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return False, f"{MANIFEST}, the build's record of its sources, is missing or unreadable"
    if built != sources_digest(package_dir):
        return False, "the sources changed since the C extensions were built (rebuild: pip install -e .)"
    return True, ""


class _SourceFinder(importlib.abc.MetaPathFinder):
    """Finds COMPILED's modules as their `.py`, ahead of the extension beside it."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in COMPILED:
            return None
        return importlib.util.spec_from_file_location(fullname, source_path(fullname))


USED, WHY_NOT = choose()


def install() -> None:
    """Run COMPILED from source unless the extensions are used (called once, by fivebar_rt/__init__.py)."""
    if USED or any(isinstance(f, _SourceFinder) for f in sys.meta_path):
        return
    if any(_extension_built(m) for m in COMPILED) and not _source_asked(os.environ):
        warnings.warn(f"fivebar_rt: running the control path from its Python source: {WHY_NOT}",
                      RuntimeWarning, stacklevel=2)
    sys.meta_path.insert(0, _SourceFinder())


def status() -> str:
    """One line for reports: which form of the control path this process runs."""
    return "compiled (Cython)" if USED else f"Python source ({WHY_NOT})"
