"""Atomic file writes: the one way peng-geo publishes a file, so that a crash, a power cut or two concurrent writers
never leave a half-written file under its final name (reruns trust what they find)."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def _default_file_mode() -> int:
    """rw for everyone the umask allows (mkstemp would make the file owner-only, 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_file_mode()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a uniquely named temp file in the same folder, fsynced, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_json(path: str | Path, obj: object, indent: int | None = None) -> Path:
    """Serialise ``obj`` as UTF-8 JSON and write it atomically (compact unless ``indent`` is given)."""
    separators = (",", ":") if indent is None else None
    return atomic_write_bytes(path, json.dumps(obj, indent=indent, separators=separators).encode("utf-8"))
