"""One writer per output folder: an advisory, non-blocking ``flock`` on ``<folder>/.peng-geo.lock``.

Two ``peng-geo`` processes writing one reference store (or one ``evaluate --out`` folder) would each do all the work,
and two appenders to one results file write every record twice. :func:`exclusive_lock` makes the second writer fail
at once with a clear :class:`~peng_geo.errors.PengGeoError` naming the folder and the pid that holds it.

Why ``flock`` and not "a lock file exists": the kernel drops the lock when its holder dies (kill -9, power cut of a
worker), so a stale ``.peng-geo.lock`` left behind never blocks the next run; only a *live* holder does. The file
itself stays (it is tiny; deleting it would let two processes lock two different inodes of the same name). On network
file systems without working ``flock`` (old NFS) the lock is only as good as the server's; the store stays correct
either way (every task output is renamed into place once complete), the lock only saves duplicated work.

Locks are per open file, so the same process taking the same folder's lock twice is refused too: callers lock each
folder once, at the outermost place that writes it.
"""
from __future__ import annotations

import errno
import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from peng_geo.errors import LockedError, PengGeoError

LOCK_NAME = ".peng-geo.lock"


def _holder_pid(fd: int) -> int | None:
    """The pid the holder wrote into the lock file (None when unreadable: it may be writing it right now)."""
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


def _make_folder(folder: Path) -> list[Path]:
    """mkdir -p ``folder``; returns the folders it created, outermost first (to undo on failure)."""
    missing = []
    p = folder
    while not p.exists() and p.parent != p:
        missing.append(p)
        p = p.parent
    created = []
    for q in reversed(missing):
        try:
            q.mkdir()
            created.append(q)
        except FileExistsError:   # another process made it meanwhile: not ours to remove
            pass
    return created


@contextmanager
def exclusive_lock(folder: str | Path, what: str = "this folder", *, flag: str | None = None) -> Iterator[Path]:
    """Hold the write lock of ``folder`` (created if missing) for the ``with`` block; yields the lock file's path.

    ``what`` names the folder in the message (e.g. "the reference store"), ``flag`` the command-line option that
    chose it (e.g. "--store"), so the refusal reads "...; wait for it or choose another --store". Raises
    :class:`LockedError` at once (never waits) when a live process holds the lock.

    When the block fails and this call created ``folder`` (and its parents) and nothing but the lock file is in it,
    they are removed again: a command that fails before writing anything leaves nothing behind.
    """
    folder = Path(folder)
    created = _make_folder(folder)
    path = folder / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            pid = _holder_pid(fd)
            holder = f" (pid {pid})" if pid is not None else ""
            choose = f"choose another {flag}" if flag else "choose another folder"
            raise LockedError(f"{folder} ({what}) is being written by another peng-geo process{holder}; wait for it "
                              f"to finish or {choose}", folder=folder, pid=pid) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        ok = False
        try:
            yield path
            ok = True
        finally:
            if not ok and created:
                _undo(created, path)
    finally:
        os.close(fd)     # releases the flock


def _undo(created: list[Path], lock_file: Path) -> None:
    """Remove the lock file and the folders this call made, if the failed block left them otherwise empty."""
    try:
        if any(p != lock_file for p in created[-1].iterdir()):
            return
        lock_file.unlink(missing_ok=True)
        for q in reversed(created):
            q.rmdir()
    except OSError:     # someone else wrote there meanwhile: leave it
        return


def is_locked(folder: str | Path) -> int | None:
    """The pid holding ``folder``'s lock (0 when held by an unknown pid), or None when it is free. For messages and
    tests; the answer may be stale by the time it is read."""
    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _holder_pid(fd) or 0
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
