"""The control path's C extensions (fivebar_rt/native.py); everything else is in pyproject.toml.

Each module of native.COMPILED is compiled by Cython from its own `.py` with the types of its `.pxd`.
The extensions are optional: without a C compiler the build goes on, and the package runs from source.
A build that made every extension records its sources' digest (native.MANIFEST) beside them."""
import importlib.util
import json
import os
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

ROOT = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("_fivebar_native", ROOT / "fivebar_rt" / "native.py")
native = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(native)


class BuildNative(build_ext):
    """build_ext on every core, that writes the manifest when every extension was built, and says so when not."""

    def finalize_options(self):
        super().finalize_options()
        if not self.parallel:
            self.parallel = os.cpu_count() or 1

    def run(self):
        super().run()
        outputs = [Path(self.get_ext_fullpath(ext.name)) for ext in self.extensions]
        if not all(p.is_file() for p in outputs):
            print("fivebar_rt: C extensions not built; the control path will run from its Python source",
                  file=sys.stderr)
            return
        self._manifest().write_text(json.dumps({"sources_sha256": native.sources_digest(ROOT / "fivebar_rt")}) + "\n")

    def _manifest(self) -> Path:
        return Path(self.get_ext_fullpath("fivebar_rt.cycle")).parent / native.MANIFEST

    def get_outputs(self):
        return [*super().get_outputs(), str(self._manifest())]


def extensions():
    try:
        from Cython.Build import cythonize
    except ImportError:
        print("fivebar_rt: Cython not installed; the control path will run from its Python source", file=sys.stderr)
        return []
    from setuptools import Extension
    modules = [Extension(m, [str(native.source_path(m, Path("fivebar_rt")))], optional=True)
               for m in native.COMPILED]
    # annotation_typing off: the .pxd alone gives C types (a `steps: int` annotation would refuse 2.0 with a
    # TypeError before the module's own check). force: a changed directive here regenerates the C as well.
    directives = {"language_level": 3, "infer_types": True, "annotation_typing": False}
    return cythonize(modules, compiler_directives=directives, quiet=True, force=True)


setup(ext_modules=extensions(), cmdclass={"build_ext": BuildNative})
