"""`fivebar-rt config export DIR`: a self-contained copy of a daemon config.

The copy holds the daemon YAML and every file it refers to (robot,
controllers, fuzzy, the drive profile and its EDS), laid out as

    DIR/fivebar.yaml  DIR/robot.yaml  DIR/controllers.yaml  DIR/fuzzy.yaml
    DIR/drivers/<profile folder>/profile.yaml  (+ its EDS beside it)

with the references rewritten to those relative paths, so DIR works on its
own wherever it is moved. Comments and layout are kept: only the value of a
rewritten key changes. The source is checked with the daemon's own loader
first and the copy is checked again after writing.
"""
from __future__ import annotations

import re
from pathlib import Path

from .config import load_yaml

FILE_KEYS = ("robot", "controllers", "fuzzy")     # top-level keys naming a file beside the daemon YAML


class ExportError(Exception):
    """Refused (a file exists, two sources share a name): one line, nothing written."""


def export_config(source: str | Path, target: str | Path, *, force: bool = False) -> list[Path]:
    """Write the copy; returns the files written (the daemon YAML first)."""
    from .daemon_config import load_daemon_config

    source, target = Path(source), Path(target)
    config = load_daemon_config(source)           # a broken source is its own ConfigError, before any write
    data = load_yaml(source)
    here = source.parent
    files: dict[Path, str] = {}                    # destination (relative to target) -> text
    sources: dict[Path, Path] = {}
    top = source.read_text(encoding="utf-8")
    for key in FILE_KEYS:
        value = data.get(key, "fuzzy.yaml" if key == "fuzzy" else None)
        origin = (here / value).resolve()
        _add(files, sources, Path(origin.name), origin)
        top = _rewrite(top, key, origin.name, source)
    profile_path = config.profile_path
    profile_dir = Path("drivers") / profile_path.parent.name
    profile_text = profile_path.read_text(encoding="utf-8")
    eds = config.profile.eds_path
    profile_text = _rewrite(profile_text, "eds", eds.name, profile_path)
    files[profile_dir / profile_path.name] = profile_text
    _add(files, sources, profile_dir / eds.name, eds)
    top = _rewrite(top, "drive_profile", (profile_dir / profile_path.name).as_posix(), source)
    files = {Path(source.name): top, **files}

    clashes = [str(target / rel) for rel in files if (target / rel).exists()]
    if clashes and not force:
        raise ExportError(f"{clashes[0]} exists{f' (and {len(clashes) - 1} more)' if len(clashes) > 1 else ''}: "
                          "not overwriting (--force to replace)")
    written = []
    for rel, text in files.items():
        dest = target / rel
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise ExportError(f"{dest}: cannot write ({exc.strerror or exc})") from None
        written.append(dest)
    load_daemon_config(target / source.name)      # the copy stands on its own
    return written


def _add(files: dict[Path, str], sources: dict[Path, Path], rel: Path, origin: Path) -> None:
    if rel in sources and sources[rel] != origin:
        raise ExportError(f"{origin} and {sources[rel]} would both be {rel}: rename one")
    sources[rel] = origin
    try:
        files[rel] = origin.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ExportError(f"{origin}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None


def _rewrite(text: str, key: str, value: str, where: Path) -> str:
    """`key: old  # comment` -> `key: value  # comment` on the top-level line."""
    pattern = re.compile(rf"^({re.escape(key)}:[ \t]*)(?:'[^'\n]*'|\"[^\"\n]*\"|[^#\n]*?)([ \t]*(?:#.*)?)$", re.M)
    found = pattern.findall(text)
    if len(found) > 1:
        raise ExportError(f"{where}: {key} appears {len(found)} times")
    if not found:
        if re.search(rf"^{re.escape(key)}\s*:", text, re.M):
            raise ExportError(f"{where}: {key}: write it as a plain `{key}: FILE` line to export it")
        return text          # absent: an optional key (fuzzy) whose default already names the file beside it
    return pattern.sub(lambda m: f"{m.group(1)}{value}{m.group(2)}", text, count=1)
