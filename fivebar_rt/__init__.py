from . import native

native.install()   # before any module of the control path is imported: compiled, or its source (fivebar_rt/native.py)

__version__ = "0.1.0"
