"""Where a command may write: every output path checked before any work starts.

A command names its inputs, its output files and its output folders once (``check_outputs``); a
path that would clobber an input, that two outputs share, that cannot be written (a file where a
folder goes, a path under a file, a system folder, a read-only place, a name over the length limit)
or whose extension no writer knows is a ConfigError naming the option, before anything is read.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

from openlamp.errors import ConfigError

# matplotlib's savefig formats (FigureCanvasBase.get_supported_filetypes), for a --plot option
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")

# Kernel views: writing there is never what a user meant, and as root the probe below may pass.
_SYSTEM_FOLDERS = (Path("/proc"), Path("/sys"), Path("/dev"))

# Linux's limits (PATH_MAX, NAME_MAX): a longer path fails with ENAMETOOLONG after the work is done
_PATH_MAX, _NAME_MAX = 4096, 255

Named = Mapping[str, Path | None]


def check_outputs(
    inputs: Iterable[Path | None] = (),
    files: Named | None = None,
    folders: Named | None = None,
    suffixes: Mapping[str, tuple[str, ...]] | None = None,
) -> None:
    """Refuse (ConfigError, one line) outputs that clobber an input, share a path or cannot be written.

    ``files`` and ``folders`` map an option name (``-o``, ``--report``) to the path it gives (None
    when not given); ``suffixes`` gives the extensions an output file option may have. An output
    folder may lie inside an input folder (``lamp evaluate RUN -o RUN/eval``) but may neither be an
    input nor hold one, since it is replaced whole.
    """
    given_files = {k: v for k, v in (files or {}).items() if v is not None}
    given_folders = {k: v for k, v in (folders or {}).items() if v is not None}
    read = [(p, _resolved(p, "input")) for p in inputs if p is not None]
    for option, path in given_files.items():
        _check_suffix(option, path, (suffixes or {}).get(option))
        _check_writable(option, path, folder=False)
        for original, source in read:
            if _same(_resolved(path, option), source, path, original):
                raise ConfigError(f"{option} {path} is also an input ({original}): write it to another file")
    for option, path in given_folders.items():
        _check_writable(option, path, folder=True)
        target = _resolved(path, option)
        for original, source in read:
            if source == target or source.is_relative_to(target):
                raise ConfigError(
                    f"{option} {path} holds an input ({original}): write the results to another folder"
                )
    _check_shared(given_files, given_folders)


def _check_shared(files: dict[str, Path], folders: dict[str, Path]) -> None:
    """Two outputs on one path, or an output file inside an output folder (which is replaced whole)."""
    seen: dict[Path, str] = {}
    for option, path in [*files.items(), *folders.items()]:
        where = _resolved(path, option)
        if where in seen:
            raise ConfigError(f"{seen[where]} and {option} are the same path ({path}): give two paths")
        seen[where] = option
    for option, path in files.items():
        for folder_option, folder in folders.items():
            if _resolved(path, option).is_relative_to(_resolved(folder, folder_option)):
                raise ConfigError(
                    f"{option} {path} is inside {folder_option} {folder}, which is written whole: "
                    "put it elsewhere"
                )


def _resolved(path: Path, option: str) -> Path:
    """``path`` absolute with its symlinks followed; a name over the length limit is a ConfigError."""
    try:
        return path.resolve()
    except OSError as err:
        raise ConfigError(f"{option} {_short(path)}: {err.strerror}") from None


def _same(target: Path, source: Path, given: Path, original: Path) -> bool:
    """The two paths are one file (hard links too)."""
    if target == source:
        return True
    try:
        return given.exists() and original.exists() and os.path.samefile(given, original)
    except OSError:
        return False


def _check_suffix(option: str, path: Path, allowed: tuple[str, ...] | None) -> None:
    """An output whose extension its writer does not know."""
    if allowed is not None and path.suffix.lower() not in allowed:
        raise ConfigError(
            f"{option} {path}: unknown extension {path.suffix or '(none)'!r}; use one of {', '.join(allowed)}"
        )


def _check_writable(option: str, path: Path, folder: bool) -> None:
    """A ConfigError unless ``path`` (a file, or with ``folder`` a folder) can be created or replaced."""
    what = "folder" if folder else "file"
    name = _short(path)
    absolute = Path(os.path.abspath(path))
    if len(os.fsencode(absolute)) >= _PATH_MAX or any(
        len(os.fsencode(p)) > _NAME_MAX for p in absolute.parts
    ):
        raise ConfigError(f"{option} {name}: the path is over the length limit ({_NAME_MAX} bytes a name)")
    if absolute != Path(os.devnull) and any(absolute.is_relative_to(s) for s in _SYSTEM_FOLDERS):
        raise ConfigError(f"{option} {name}: a system folder is no place for a {what}")
    existing = _first_existing(option, absolute)
    if existing == absolute:
        if folder and not absolute.is_dir():
            raise ConfigError(f"{option} {name} is a file: give a folder for the results")
        if not folder and absolute.is_dir():
            raise ConfigError(f"{option} {name} is a folder: give a file name")
        if not folder and not absolute.is_file() and absolute != Path(os.devnull):
            raise ConfigError(f"{option} {name} is not a regular file: give a file name")
        parent = absolute.parent if not folder else absolute
    else:
        if not existing.is_dir():
            raise ConfigError(f"{option} {name}: {existing} is a file, not a folder")
        parent = existing
    if absolute == Path(os.devnull):
        return
    _probe(option, name, absolute if folder and existing == absolute else parent)


def _first_existing(option: str, path: Path) -> Path:
    """The path itself or its nearest ancestor that exists."""
    for candidate in (path, *path.parents):
        try:
            os.stat(candidate)
            return candidate
        except (FileNotFoundError, NotADirectoryError):
            continue
        except OSError as err:
            raise ConfigError(f"{option} {_short(path)}: {err.strerror}") from None
    return Path(path.anchor)


def _probe(option: str, name: str, folder: Path) -> None:
    """Create and remove a file in ``folder``: the one sure test of writing (root, read-only mounts)."""
    try:
        handle, probe = tempfile.mkstemp(prefix=".lamp-probe-", dir=folder)
    except OSError as err:
        reason = "the name is too long" if err.errno == errno.ENAMETOOLONG else err.strerror
        raise ConfigError(f"{option} {name}: cannot write in {folder}: {reason}") from None
    os.close(handle)
    os.unlink(probe)


def _short(path: Path) -> str:
    """A path for a one-line message: a very long one cut in the middle."""
    text = str(path)
    return text if len(text) <= 160 else f"{text[:70]}...{text[-70:]}"
