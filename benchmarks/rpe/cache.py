"""Matches between named images, cached once per matcher in an HDF5 file beside the matcher's FeatureStore.

Layout: one group per pair, named by a hash of the two image names (which may hold '/'); each has ``keypoints0``
(M, 2) and ``keypoints1`` (M, 2) float64 in original pixels, ``scores`` (M,), optionally ``indices`` (M, 2) int64
into the two images' stored features, and attributes ``name0``, ``name1``, ``match_s`` (seconds the match took).
A root attribute ``extract_s`` (JSON) holds the seconds each image's feature extraction took. Writes are atomic:
the whole file is written through :func:`peng_geo.fileio.atomic_path` (a crash leaves the old cache).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peng_geo.fileio import atomic_path


@dataclass(frozen=True)
class PairMatches:
    """Correspondences of images (name0, name1): keypoints (M, 2) each, scores (M,), feature indices (M, 2) or
    None (dense matchers), and the seconds the matching took."""

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    scores: np.ndarray
    indices: np.ndarray | None
    match_s: float

    def __len__(self) -> int:
        return len(self.keypoints0)


def pair_key(name0: str, name1: str) -> str:
    """The HDF5 group name of a pair (order matters)."""
    return hashlib.sha1(f"{name0}\n{name1}".encode()).hexdigest()


class MatchCache:
    """In-memory matches and extraction times, loaded from / saved to one HDF5 file."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.pairs: dict[tuple[str, str], PairMatches] = {}
        self.extract_s: dict[str, float] = {}
        self._dirty = False
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        import h5py
        with h5py.File(self.path, "r") as f:
            self.extract_s = json.loads(f.attrs.get("extract_s", "{}"))
            for g in f.values():
                idx = g["indices"][()] if "indices" in g else None
                self.pairs[(str(g.attrs["name0"]), str(g.attrs["name1"]))] = PairMatches(
                    g["keypoints0"][()], g["keypoints1"][()], g["scores"][()], idx, float(g.attrs["match_s"]))

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return pair in self.pairs

    def put(self, name0: str, name1: str, matches: PairMatches) -> None:
        self.pairs[(name0, name1)] = matches
        self._dirty = True

    def put_extract_time(self, name: str, seconds: float) -> None:
        self.extract_s[name] = float(seconds)
        self._dirty = True

    def save(self) -> None:
        """Write everything atomically (no-op when nothing changed)."""
        if not self._dirty:
            return
        import h5py
        with atomic_path(self.path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.attrs["extract_s"] = json.dumps(self.extract_s)
                for (n0, n1), m in self.pairs.items():
                    g = f.create_group(pair_key(n0, n1))
                    g.attrs.update(name0=n0, name1=n1, match_s=m.match_s)
                    g.create_dataset("keypoints0", data=np.asarray(m.keypoints0, np.float64))
                    g.create_dataset("keypoints1", data=np.asarray(m.keypoints1, np.float64))
                    g.create_dataset("scores", data=np.asarray(m.scores, np.float64))
                    if m.indices is not None:
                        g.create_dataset("indices", data=np.asarray(m.indices, np.int64))
        self._dirty = False
