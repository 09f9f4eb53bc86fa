"""An HDF5 feature store in hloc's layout, with atomic, rerunnable writes.

Layout (the one ``hloc.extract_features`` writes, so hloc and this store read each other's files):

* one group per image, named by the image's name; a ``/`` in the name nests groups (``db/0001.jpg``);
* ``keypoints`` ``(N, 2)`` -- OpenCV pixel convention, as hloc's (hloc adds 0.5 only when it exports to COLMAP);
* ``descriptors`` ``(D, N)`` -- TRANSPOSED, as hloc stores them; :meth:`FeatureStore.get` returns ``(N, D)``;
* ``scores`` ``(N,)``; ``image_size`` ``(2,)`` = ``(width, height)`` of the original image.

We write keypoints as float64 (hloc writes float32, or float16 with ``as_half``; both are read here) so that a round
trip is exact. Each group also carries attributes ``matcher`` and ``config`` (JSON) naming what produced it, so
:func:`extract_to_store` can refuse to mix features of different matchers in one cache.

Atomicity: HDF5 files are not crash-safe in place. Every write copies the store to a temporary file next to it,
writes there, fsyncs, and ``os.replace``-s it over the original: a crash leaves either the old store or the new one
(and at worst a stray ``.<name>.*.tmp`` file), never a half-written store. Batches (:meth:`FeatureStore.put_many`,
:func:`extract_to_store` with ``commit_every``) amortise the copy. One writer at a time: concurrent writers each
replace the file, and the last one wins.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from matchers.base import FeatureMatcher, Features, ImageLike
from matchers.errors import MatcherError

_REQUIRED = ("keypoints", "descriptors", "scores", "image_size")


def _check_name(name: Any) -> str:
    if not isinstance(name, str) or not name or name.startswith("/") or name.endswith("/") \
            or any(part in ("", ".", "..") for part in name.split("/")):
        raise MatcherError(f"feature store names must be non-empty relative paths like 'db/0001.jpg', got {name!r}")
    if name.split("/")[-1] in _REQUIRED:
        raise MatcherError(f"feature store name {name!r} ends in a reserved dataset name {_REQUIRED}")
    return name


class FeatureStore:
    """Features of many images in one HDF5 file (hloc layout). The file is created on the first write.

    >>> store = FeatureStore("outputs/features-sift.h5")
    >>> store.put("db/0001.jpg", features)      # atomic; skipped (returns False) if present, unless overwrite
    >>> "db/0001.jpg" in store, store.names(), store.get("db/0001.jpg")
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"FeatureStore({str(self.path)!r})"

    # --- reading --------------------------------------------------------------------------------------------------

    def _open_read(self) -> Any:
        import h5py

        try:
            return h5py.File(self.path, "r")
        except OSError as exc:
            raise MatcherError(f"feature store {self.path} is not a readable HDF5 file (corrupt or truncated?): "
                               f"{exc}. Delete it to rebuild the cache, or use another path") from exc

    def names(self) -> list[str]:
        """Every stored image name (groups holding a ``keypoints`` dataset), sorted."""
        if not self.path.exists():
            return []
        import h5py

        found: list[str] = []
        with self._open_read() as handle:
            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Group) and isinstance(obj.get("keypoints"), h5py.Dataset):
                    found.append(name)
            handle.visititems(visit)
        return sorted(found)

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str) or not self.path.exists():
            return False
        with self._open_read() as handle:
            group = handle.get(name)
            return group is not None and "keypoints" in group

    def __len__(self) -> int:
        return len(self.names())

    def get(self, name: str) -> Features:
        """The features of ``name`` (descriptors as ``(N, D)``). Raises KeyError when absent."""
        return self.get_many([name])[name]

    def get_many(self, names: Iterable[str]) -> dict[str, Features]:
        """Several entries with one file open."""
        names = list(names)
        if not self.path.exists():
            raise KeyError(f"no features for {names[0]!r}: feature store {self.path} does not exist yet")
        with self._open_read() as handle:
            return {name: self._read_group(handle, name) for name in names}

    def metadata(self, name: str) -> dict[str, Any]:
        """The ``matcher`` and ``config`` attributes of an entry (None for files written by hloc)."""
        return self.metadata_many([name])[name]

    def metadata_many(self, names: Iterable[str]) -> dict[str, dict[str, Any]]:
        """:meth:`metadata` of several entries with one file open."""
        out = {}
        with self._open_read() as handle:
            for name in names:
                if name not in handle:
                    raise KeyError(f"no features for {name!r} in feature store {self.path}")
                attrs = handle[name].attrs
                out[name] = {"matcher": attrs.get("matcher"),
                             "config": json.loads(attrs["config"]) if "config" in attrs else None}
        return out

    def _read_group(self, handle: Any, name: str) -> Features:
        group = handle.get(name)
        if group is None or "keypoints" not in group:
            raise KeyError(f"no features for {name!r} in feature store {self.path}")
        missing = [key for key in _REQUIRED if key not in group]
        if missing:
            raise MatcherError(f"feature store {self.path}: entry {name!r} lacks dataset(s) {missing} "
                               f"(hloc layout needs {list(_REQUIRED)})")
        keypoints = np.asarray(group["keypoints"][()], dtype=np.float64)
        descriptors = np.asarray(group["descriptors"][()])
        if descriptors.ndim != 2 or descriptors.shape[1] != len(keypoints):
            raise MatcherError(f"feature store {self.path}: {name!r} has descriptors {descriptors.shape}, expected "
                               f"(D, {len(keypoints)}) in hloc's transposed layout")
        if descriptors.dtype == np.float16:
            descriptors = descriptors.astype(np.float32)  # hloc's as_half; matchers want float32
        size = np.asarray(group["image_size"][()]).reshape(-1)
        try:
            return Features(keypoints, np.ascontiguousarray(descriptors.T), group["scores"][()], tuple(size))
        except MatcherError as exc:
            raise MatcherError(f"feature store {self.path}: entry {name!r} is invalid: {exc}") from exc

    # --- writing --------------------------------------------------------------------------------------------------

    def put(self, name: str, features: Features, overwrite: bool = False,
            meta: Mapping[str, Any] | None = None) -> bool:
        """Store one entry atomically. Returns False (and writes nothing) if present and not ``overwrite``."""
        return bool(self.put_many({name: features}, overwrite=overwrite, meta=meta))

    def put_many(self, entries: Mapping[str, Features], overwrite: bool = False,
                 meta: Mapping[str, Any] | None = None) -> list[str]:
        """Store several entries in ONE atomic replace. Returns the names written (present ones are skipped)."""
        for name, features in entries.items():
            _check_name(name)
            if not isinstance(features, Features):
                raise MatcherError(f"feature store entries must be matchers.Features, got {type(features).__name__} "
                                   f"for {name!r}")
        existing = set(self.names()) if self.path.exists() else set()  # also validates a present file
        todo = {name: f for name, f in entries.items() if overwrite or name not in existing}
        if not todo:
            return []
        self._atomic_write(todo, meta)
        return list(todo)

    def _atomic_write(self, entries: Mapping[str, Features], meta: Mapping[str, Any] | None) -> None:
        import h5py

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        os.close(fd)
        tmp = Path(tmp_name)
        current = None
        try:
            if self.path.exists():
                shutil.copyfile(self.path, tmp)
            with h5py.File(tmp, "a" if self.path.exists() else "w") as handle:
                for current, features in entries.items():
                    self._write_group(handle, current, features, meta)
            with open(tmp, "rb") as flushed:
                os.fsync(flushed.fileno())
            os.replace(tmp, self.path)
            _fsync_dir(self.path.parent)
        except BaseException as exc:
            tmp.unlink(missing_ok=True)
            if isinstance(exc, (MatcherError, KeyboardInterrupt, SystemExit)):
                raise
            raise MatcherError(f"writing {current!r} to feature store {self.path} failed "
                               f"({type(exc).__name__}: {exc}); the store is unchanged") from exc

    @staticmethod
    def _write_group(handle: Any, name: str, features: Features, meta: Mapping[str, Any] | None) -> None:
        if name in handle:
            del handle[name]
        group = handle.create_group(name)
        group.create_dataset("keypoints", data=features.keypoints)
        group.create_dataset("descriptors", data=np.ascontiguousarray(features.descriptors.T))  # hloc: (D, N)
        group.create_dataset("scores", data=features.scores)
        group.create_dataset("image_size", data=np.asarray(features.image_size, dtype=np.int64))
        for key, value in (meta or {}).items():
            group.attrs[key] = value if isinstance(value, str) else json.dumps(value, default=str, sort_keys=True)


def _fsync_dir(directory: Path) -> None:
    """Persist the rename itself (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _matcher_meta(matcher: FeatureMatcher) -> dict[str, Any]:
    return {"matcher": matcher.name or type(matcher).__name__, "config": matcher.config.to_dict()}


def extract_to_store(matcher: FeatureMatcher, images: Mapping[str, ImageLike] | Iterable[str | os.PathLike],
                     store: FeatureStore | str | os.PathLike, image_root: str | os.PathLike | None = None,
                     overwrite: bool = False, commit_every: int = 64) -> dict[str, list[str]]:
    """Extract features for many images, using ``store`` as a cache. Safe to rerun: present entries are skipped.

    Args:
        matcher: a feature matcher (``get_matcher("sift")``).
        images: ``{name: image}`` (arrays or paths), or image paths; with ``image_root``, paths relative to it, which
            then are also the names (hloc's convention), otherwise each path as given is its name.
        store: a FeatureStore or its file path.
        overwrite: re-extract present entries.
        commit_every: entries per atomic commit (a crash loses at most this many extractions).

    Returns:
        ``{"extracted": [...names], "skipped": [...names]}``.

    Raises:
        MatcherError: the store holds an entry made by a different matcher or config (a stale cache), unless
            ``overwrite``; or an image cannot be read (the message names it).
    """
    if not isinstance(matcher, FeatureMatcher):
        raise MatcherError(f"extract_to_store needs a FeatureMatcher (with extract()), got {type(matcher).__name__}")
    if isinstance(commit_every, bool) or not isinstance(commit_every, int) or commit_every < 1:
        raise MatcherError(f"commit_every must be a positive integer, got {commit_every!r}")
    store = store if isinstance(store, FeatureStore) else FeatureStore(store)
    if isinstance(images, Mapping):
        named: dict[str, ImageLike] = {_check_name(name): image for name, image in images.items()}
    else:
        root = Path(image_root) if image_root is not None else None
        named = {}
        for item in images:
            name = Path(item).as_posix()
            named[_check_name(name)] = (root / name) if root is not None else Path(item)
    meta = _matcher_meta(matcher)
    present = set(store.names())
    skipped = [name for name in named if name in present and not overwrite]
    _check_same_producer(store, skipped, meta)
    extracted: list[str] = []
    pending: dict[str, Features] = {}
    for name, image in named.items():
        if name in skipped:
            continue
        pending[name] = matcher.extract(image)
        if len(pending) >= commit_every:
            extracted += store.put_many(pending, overwrite=True, meta=meta)
            pending = {}
    if pending:
        extracted += store.put_many(pending, overwrite=True, meta=meta)
    return {"extracted": extracted, "skipped": skipped}


def _check_same_producer(store: FeatureStore, names: list[str], meta: dict[str, Any]) -> None:
    """Refuse to reuse entries that a different matcher/config produced (hloc files without attributes pass)."""
    if not names:
        return
    wanted = json.loads(json.dumps(meta["config"], default=str, sort_keys=True))
    for name, stored in store.metadata_many(names).items():
        if stored["matcher"] is None:
            continue
        if stored["matcher"] != meta["matcher"] or stored["config"] != wanted:
            raise MatcherError(f"feature store {store.path} holds {name!r} from matcher {stored['matcher']!r} with "
                               f"config {stored['config']}, not {meta['matcher']!r} with {wanted}: use another "
                               "store file per matcher/config, or overwrite=True")


__all__ = ["FeatureStore", "extract_to_store"]
