"""Files in and out. Atomic file writes (:func:`atomic_path`; :func:`atomic_write_bytes` and
:func:`atomic_write_json` on it): the one way peng-geo publishes a file, so that a crash, a power cut or two
concurrent writers never leave a half-written file under its final name (reruns trust what they find). Confined input
paths: :func:`resolve_inside`, the one way a path read from an input file (graph.json, a manifest, a positions file,
a training CSV) becomes a path to open -- inside the file's own folder, unless the user allows outside paths
(:data:`ALLOW_OUTSIDE_PATHS_ENV`, ``--allow-outside-paths``)."""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from peng_geo.errors import OutsidePathError


def atomic_path(path: str | Path) -> contextlib.AbstractContextManager[Path]:
    """The one atomic writer: ``with atomic_path(path) as tmp:`` write the file ``tmp`` (any way: ``open``, h5py, a
    :class:`matchers.FeatureStore`...); when the block ends normally the file is fsynced and ``os.replace``-d over
    ``path`` (and the folder fsynced), so ``path`` holds either its old content or the whole new file, never a part.
    When the block raises, ``tmp`` is removed and ``path`` is left as it was.

    ``tmp`` does not exist yet when the block starts: it is ``path``'s name inside a private folder
    ``.<name>.<random>.tmp/`` made by :func:`tempfile.mkdtemp` next to ``path`` (same file system, so the rename is
    atomic). Two concurrent writers of one path therefore never share a temporary file (the last rename wins, each
    rename is whole), and writers that refuse an existing empty file (HDF5 stores) work unchanged. The file gets the
    usual permissions (``0666`` less the umask), as ``open`` makes it."""
    return _atomic_path(Path(path))


@contextmanager
def _atomic_path(path: Path) -> Iterator[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    tmp = folder / path.name
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"atomic_path({path}): the block wrote no file at {tmp}")
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    _fsync_folder(path.parent)


def remove_stale_temporaries(folder: str | Path) -> int:
    """Remove the private folders :func:`atomic_path` left in ``folder`` when its writer was killed mid-write
    (``.<name>.<random>.tmp/``); returns how many. Only for a caller that holds the folder's writer lock
    (``peng_geo.locks``): a live writer's temporary would be removed too."""
    removed = 0
    for tmp in Path(folder).glob(".*.tmp"):
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
            removed += 1
    return removed


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: some file systems cannot open or fsync a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return path


def atomic_write_json(path: str | Path, obj: object, indent: int | None = None) -> Path:
    """Serialise ``obj`` as UTF-8 JSON and write it atomically (compact unless ``indent`` is given)."""
    separators = (",", ":") if indent is None else None
    return atomic_write_bytes(path, json.dumps(obj, indent=indent, separators=separators).encode("utf-8"))


# ---------------------------------------------------------------------------------------------- confined input paths
#: The one setting that lets input files name paths outside their own folder ("1", "true", "yes"; unset, "", "0",
#: "false", "no": refused). ``--allow-outside-paths`` on the command line sets it for the command's duration; an API
#: user sets it in ``os.environ`` or wraps the calls in :func:`allow_outside_paths`. An environment variable, not a
#: parameter, because it must reach every reader of such files (graph.json is read again by the reference store,
#: by dask workers in other processes, by refine's phases) without each API in between growing a flag.
ALLOW_OUTSIDE_PATHS_ENV = "PENG_GEO_ALLOW_OUTSIDE_PATHS"
OUTSIDE_PATHS_FLAG = "--allow-outside-paths"


def outside_paths_allowed() -> bool:
    """Whether :data:`ALLOW_OUTSIDE_PATHS_ENV` allows input files to name paths outside their own folder."""
    return os.environ.get(ALLOW_OUTSIDE_PATHS_ENV, "").strip().lower() not in ("", "0", "false", "no", "off")


@contextmanager
def allow_outside_paths(enabled: bool = True) -> Iterator[None]:
    """Allow outside paths inside the ``with`` block (``enabled=False``: change nothing, so a setting made in the
    environment still holds); the previous value is restored after, so nothing leaks into later calls."""
    if not enabled:
        yield
        return
    before = os.environ.get(ALLOW_OUTSIDE_PATHS_ENV)
    os.environ[ALLOW_OUTSIDE_PATHS_ENV] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(ALLOW_OUTSIDE_PATHS_ENV, None)
        else:
            os.environ[ALLOW_OUTSIDE_PATHS_ENV] = before


def resolve_inside(base_folder: str | Path, ref: str | os.PathLike, *, what: str,
                   allow_outside: bool | None = None) -> Path:
    """The path that ``ref``, read from a file in ``base_folder``, names; refused unless it lies inside that folder.

    ``ref`` may be relative to ``base_folder`` or absolute; either must land strictly inside the folder (``a/b.jpg``,
    ``./a/../b.jpg`` and ``/abs/path/of/base/a.jpg`` are fine; ``../x``, ``a/../../x`` and ``/etc/passwd`` are not).
    Anything else raises :class:`OutsidePathError` naming ``what`` (the file and the row or node that holds ``ref``,
    e.g. ``"city/graph.json: node 'n7' street_image"``), the path and the opt-in, unless ``allow_outside`` (None:
    :func:`outside_paths_allowed`) is true. Nothing is opened or stat'ed here: a refused path is never touched.

    The returned path is ``base_folder / ref`` normalised (``..`` and ``.`` folded away), and callers must open that
    one: it is exactly the path that was checked.

    Symlink policy: **lexical confinement**. The check is on the normalised joined path, not on its ``realpath``, so
    a symlink *inside* the folder is followed wherever it points. That is deliberate: the threat is the content of a
    file (a downloaded graph.json or CSV naming ``../../etc/passwd``), not the folder's layout; whoever can place a
    symlink in the folder can place any file there already. Realpath confinement would refuse the layouts people use
    on purpose -- images on another disk linked into the city, the ``source/`` links of a refined city
    (:func:`link_source_images`) -- and gain nothing against that threat. Returning the normalised path also closes
    the one gap of lexical checks: ``link/../x`` is opened as ``base/x`` (what was checked), never as the OS would
    resolve it through ``link``. (Archives: extract downloaded cities with a filter that refuses outside symlinks,
    e.g. ``tarfile``'s ``filter="data"``.)
    """
    text = os.fspath(ref)
    joined = os.path.normpath(os.path.join(os.fspath(base_folder), text))
    if "\0" in text:
        raise OutsidePathError(f"{what}: {text!r} is not a usable path (it holds a NUL character)")
    if allow_outside is None:
        allow_outside = outside_paths_allowed()
    if allow_outside:
        return Path(joined)
    base_abs = os.path.normpath(os.path.abspath(base_folder))
    target = os.path.normpath(os.path.abspath(joined))
    if target == base_abs or os.path.commonpath([base_abs, target]) != base_abs:
        why = (f"names the folder {base_folder} itself, not a file in it" if target == base_abs else
               f"is an absolute path outside the folder {base_folder}" if os.path.isabs(text) else
               f"climbs out of the folder {base_folder} with '..'")
        raise OutsidePathError(
            f"{what}: the path {text!r} {why}; paths read from input files must stay inside that folder",
            hint=f"if you trust this file, set {ALLOW_OUTSIDE_PATHS_ENV}=1 (or call inside "
                 "peng_geo.fileio.allow_outside_paths()) to allow outside paths",
            cli_hint=f"if you trust this file, pass {OUTSIDE_PATHS_FLAG} (or set {ALLOW_OUTSIDE_PATHS_ENV}=1)")
    return Path(joined)


def relative_inside(folder: str | Path, path: str | Path) -> str | None:
    """``path`` relative to ``folder`` in POSIX form (``a/b.jpg``), or None when it lies outside (an outside path
    the user allowed: :func:`resolve_inside` returns it as it is)."""
    rel = os.path.relpath(os.path.abspath(path), os.path.abspath(folder))
    return None if Path(rel).parts[:1] == ("..",) else Path(rel).as_posix()


def add_allow_outside_paths_flag(parser: argparse.ArgumentParser) -> None:
    """Give a sub-command ``--allow-outside-paths``. Call it after ``parser.set_defaults(func=...)``: the command's
    function is wrapped so that the flag sets :data:`ALLOW_OUTSIDE_PATHS_ENV` while it runs (and only then)."""
    parser.add_argument(OUTSIDE_PATHS_FLAG, action="store_true",
                        help="let graph.json, manifests, positions files and training CSVs name files outside their "
                             f"own folder (absolute paths, '..'); refused by default (same as {ALLOW_OUTSIDE_PATHS_ENV}"
                             "=1)")
    func = parser.get_default("func")
    if func is None:
        raise RuntimeError("add_allow_outside_paths_flag: call parser.set_defaults(func=...) first")

    @functools.wraps(func)
    def run(args: argparse.Namespace) -> int | None:
        with allow_outside_paths(bool(getattr(args, "allow_outside_paths", False))):
            return func(args)

    parser.set_defaults(func=run)


#: The folder of a derived city (a refined city, an exact-metadata city) through which it reaches its source's images.
SOURCE_LINK = "source"


def link_source_images(out_folder: str | Path, source_folder: str | Path, refs: Iterable[str | None], *, what: str,
                       name: str = SOURCE_LINK) -> dict[str, str]:
    """Make the images ``refs`` (paths read from a file in ``source_folder``: confined to it by
    :func:`resolve_inside`, else refused) reachable from ``out_folder`` as ``<name>/<ref>``; returns ``{ref: the path
    the new city's files write}``. For the commands that write a city using another one's images (``peng-geo
    refine``, the exact-metadata city of ``evaluate``), so that the new city's paths stay inside its own folder like
    any other city's. An outside path the user allowed maps to the absolute path it names (the new city then needs
    the same opt-in); None entries are skipped.

    How: ``OUT/<name>/<top>`` is a symlink to ``<source, absolute>/<top>`` for each first path component ``<top>``
    of the refs (``panoramas``, ``satellite``, ``photos``...). Nothing is copied, so it is instant for any city size.
    Per entry rather than one ``OUT/<name> -> source`` link because ``OUT`` is often *inside* the source (refine's
    default ``CITY/refined``): one link to the whole source would make a loop (``CITY/refined/source/refined/...``)
    for every tool that follows links (``cp -rL``, ``du -L``, backups). Absolute targets, so ``OUT`` can be moved or
    copied on its own. Where the file system refuses symlinks, each file is hard-linked instead, or copied where a
    hard link fails (another device). Reruns keep links that are right and replace those that point elsewhere (the
    source moved).
    """
    out, src = Path(out_folder), Path(os.path.abspath(source_folder))
    mapping: dict[str, str] = {}
    inside: set[str] = set()
    for ref in refs:
        if ref is None or ref in mapping:
            continue
        path = os.path.abspath(resolve_inside(src, ref, what=what))
        rel = relative_inside(src, path)
        if rel is None:
            mapping[ref] = path                       # an allowed outside path: it stays outside, by its full name
        else:
            inside.add(rel)
            mapping[ref] = f"{name}/{rel}"
    if inside:
        _link_entries(out / name, src, sorted(inside))
    return mapping


def _link_entries(root: Path, src: Path, refs: list[str]) -> None:
    """``root/<top>`` -> ``src/<top>`` for each first component of ``refs`` (:func:`link_source_images`)."""
    root.mkdir(parents=True, exist_ok=True)
    for top in sorted({r.split("/", 1)[0] for r in refs}):
        link, target = root / top, src / top
        if link.is_symlink() and os.readlink(link) == str(target):
            continue
        if link.is_symlink() or link.is_file():
            link.unlink()
        if not link.exists():
            tmp = root / f".{top}.{os.getpid()}.tmp"
            try:
                tmp.unlink(missing_ok=True)
                tmp.symlink_to(target, target_is_directory=target.is_dir())
                os.replace(tmp, link)
                continue
            except OSError:
                tmp.unlink(missing_ok=True)
        for ref in (r for r in refs if r.split("/", 1)[0] == top):   # no symlinks here: a real entry per file
            dest = root / ref
            if dest.is_file():
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src / ref, dest)
            except OSError:
                shutil.copy2(src / ref, dest)
