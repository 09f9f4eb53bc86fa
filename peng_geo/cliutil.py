"""Checks that ``peng-geo`` sub-commands run on their arguments before doing any work, so that a bad path or value
fails at once with one line naming the flag, and never after minutes of work or with a partial output left behind.

Every check raises :class:`peng_geo.errors.UsageError` (``cli.main`` prints it as one line, exit code 2); the
``*_type`` factories are argparse ``type=`` callables, whose errors argparse reports as
``argument --seed: must be an integer >= 0, got '-1'``. Nothing here creates or changes a file.
"""
from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from peng_geo.errors import UsageError

#: The exit codes of ``peng-geo`` (the module docstring of :mod:`peng_geo.cli` says when each is returned). Here, below
#: the sub-commands, so that a command returns one without importing the CLI that dispatches to it.
EXIT_USAGE, EXIT_INTERNAL, EXIT_PARTIAL, EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 2, 1, 3, 130, 141


# ---------------------------------------------------------------------------------------------- argparse types
def int_type(minimum: int | None = None) -> Callable[[str], int]:
    """An argparse ``type=`` for integers, optionally ``>= minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if minimum is not None and value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return value
    return parse


def float_type(minimum: float | None = None, *, exclusive: bool = False,
               maximum: float | None = None) -> Callable[[str], float]:
    """An argparse ``type=`` for finite floats, optionally ``>= minimum`` (``> minimum`` when ``exclusive``) and
    ``<= maximum``."""
    bound = "" if minimum is None else f" {'>' if exclusive else '>='} {minimum:g}"
    if maximum is not None:
        bound += f"{' and' if bound else ''} <= {maximum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        too_small = minimum is not None and (value <= minimum if exclusive else value < minimum)
        too_large = maximum is not None and value > maximum
        if not math.isfinite(value) or too_small or too_large:
            raise argparse.ArgumentTypeError(f"must be a finite number{bound}, got {text!r}")
        return value
    return parse


# ---------------------------------------------------------------------------------------------- paths
def _a(noun: str) -> str:
    return f"{'an' if noun[:1].lower() in 'aeio' or noun.startswith('OSM') else 'a'} {noun}"


def input_file(path: str | Path, flag: str, what: str = "file") -> Path:
    """``path`` as an existing, readable file, else UsageError naming ``flag`` (``what``: e.g. "graph file")."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{{name}} {path} is a folder; give {_a(what)}", flag=flag, argument=flag)
    if not path.is_file():
        raise UsageError(f"{{name}} {path}: {what} not found", flag=flag, argument=flag)
    if not os.access(path, os.R_OK):
        raise UsageError(f"{{name}} {path}: permission denied; make it readable", flag=flag, argument=flag)
    return path


def input_folder(path: str | Path, flag: str, what: str = "folder") -> Path:
    """``path`` as an existing folder, else UsageError naming ``flag`` (``what``: e.g. "image folder")."""
    path = Path(path)
    if path.is_file():
        raise UsageError(f"{{name}} {path} is a file; give {_a(what)}", flag=flag, argument=flag)
    if not path.is_dir():
        raise UsageError(f"{{name}} {path}: {what} not found", flag=flag, argument=flag)
    return path


def output_file(path: str | Path, flag: str, *, suffixes: Iterable[str] | None = None,
                example: str = "out.json") -> Path:
    """Check that a file can be written (atomically, later) at ``path``: not a folder, no file where a parent folder
    must be, a writable place, and (when ``suffixes`` is given) a known extension. Returns ``path``."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{{name}} {path} is a folder; give a file path such as {path / example}",
                         flag=flag, argument=flag)
    if suffixes is not None:
        allowed = sorted({s.lower() for s in suffixes})
        if path.suffix.lower() not in allowed:
            problem = f"{path.suffix!r} is not a known file type" if path.suffix else "the name has no extension"
            raise UsageError(f"{{name}} {path}: {problem}; use one of {', '.join(allowed)}", flag=flag, argument=flag)
    _check_writable_place(path.parent, path, flag)
    if path.exists() and not os.access(path, os.W_OK):
        raise UsageError(f"{{name}} {path}: the existing file is not writable (permission denied)",
                         flag=flag, argument=flag)
    return path


def output_folder(path: str | Path, flag: str) -> Path:
    """Check that ``path`` is, or can become, a writable folder (not an existing file). Returns ``path``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{{name}} {path} is a file, not a folder; give a folder path (it is created if missing)",
                         flag=flag, argument=flag)
    _check_writable_place(path if path.is_dir() else path.parent, path, flag)
    return path


def _check_writable_place(folder: Path, target: Path, flag: str) -> None:
    """The nearest existing ancestor of ``folder`` must be a folder in which a file can be created (tried, with a
    temp file removed at once: permission bits do not tell for root, read-only mounts or /proc)."""
    existing = folder
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise UsageError(f"{{name}} {target}: {existing} is a file, so no folder can be made there",
                         flag=flag, argument=flag)
    try:
        fd, probe = tempfile.mkstemp(dir=existing, prefix=".peng-geo-probe-")
    except OSError as exc:
        raise UsageError(f"{{name}} {target}: cannot write in {existing} ({exc.strerror or exc}); choose a writable "
                         "location", flag=flag, argument=flag) from None
    os.close(fd)
    os.unlink(probe)
