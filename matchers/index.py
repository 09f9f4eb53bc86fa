"""One query image against many reference images with ONE nearest-neighbour search.

Matching a query to K references pair by pair costs K searches, and each of them builds a KD-tree over a reference
(``cv2.FlannBasedMatcher`` rebuilds it on every call). :class:`FeatureIndex` builds one FLANN index over the
features of all K references once (offline: it depends on the references alone), and answers each query with one
k-nearest-neighbour search whose cost is set by ``checks``, nearly independent of K.

Per reference, the result follows the pairwise rule of the OpenCV matchers (``matchers.opencv``) as closely as one
search allows:

* Lowe's ratio test between the nearest and the second-nearest feature OF THAT REFERENCE. When the second is not
  among the ``neighbours`` found, the farthest neighbour found is closer than it, so ``d1 < ratio * d_far`` is a
  sufficient test (conservative: a match that passes it passes the exact one); one that fails it is dropped.
* One-to-one instead of the mutual check (which would need a second index, over the query, built online): a
  reference feature claimed by several query features keeps the closest. The mutual check implies one-to-one;
  the converse does not hold, so a few more ambiguous pairs survive, for RANSAC to handle.

Float descriptors (SIFT, RootSIFT, learned) use randomised KD-trees, binary ones (ORB, AKAZE; packed uint8) LSH,
as in ``matchers.opencv``. FLANN's trees are drawn from OpenCV's RNG, seeded, so an index is repeatable.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from matchers.base import Features, Matches
from matchers.errors import MatcherError

#: FLANN's own default number of leaf checks per search (its speed/recall knob).
DEFAULT_CHECKS = 32


class FeatureIndex:
    """A FLANN index over the features of several images (the references), for matching query images to all of
    them with one search.

    Args:
        features: one :class:`Features` per reference image (an image may have none); descriptors of one width and
            one kind (float, or packed uint8 binary) throughout.
        checks: FLANN leaf checks per search (more: slower, closer to brute force).
        trees: randomised KD-trees (float descriptors).
        seed: OpenCV RNG seed for building the trees / LSH tables.

    Attributes:
        build_s: seconds the index took to build.
    """

    def __init__(self, features: Sequence[Features], checks: int = DEFAULT_CHECKS, trees: int = 4,
                 seed: int = 0) -> None:
        import cv2

        features = list(features)
        if not features:
            raise MatcherError("FeatureIndex needs the features of at least one reference image")
        for k, f in enumerate(features):
            if not isinstance(f, Features):
                raise MatcherError(f"features[{k}] must be a matchers.Features, got {type(f).__name__}")
        widths = {f.descriptors.shape[1] for f in features}
        kinds = {f.descriptors.dtype == np.uint8 for f in features}
        if len(widths) > 1 or len(kinds) > 1:
            raise MatcherError(f"FeatureIndex needs one descriptor kind and width, got widths {sorted(widths)} "
                               f"and {'binary and float' if len(kinds) > 1 else 'one kind'} descriptors")
        for name, value in (("checks", checks), ("trees", trees)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise MatcherError(f"{name} must be a positive integer, got {value!r}")
        self.features = features
        self.checks = int(checks)
        self.binary = kinds == {True}
        self.width = widths.pop()
        counts = [len(f) for f in features]
        #: for each indexed row: the image it came from and its index in that image's features
        self.owner = np.repeat(np.arange(len(features)), counts)
        self.local = np.concatenate([np.arange(n) for n in counts]).astype(np.int64)
        start = time.perf_counter()
        self._index = None
        if self.owner.size:
            stacked = np.concatenate([self._matchable(f.descriptors) for f in features])
            cv2.setRNGSeed(int(seed))
            params = ({"algorithm": 6, "table_number": 6, "key_size": 12, "multi_probe_level": 1} if self.binary
                      else {"algorithm": 1, "trees": int(trees)})
            self._index = cv2.flann_Index(stacked, params)
        self.build_s = time.perf_counter() - start

    def __len__(self) -> int:
        return len(self.features)

    def _matchable(self, descriptors: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(descriptors, dtype=np.uint8 if self.binary else np.float32)

    def search(self, descriptors: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``neighbours`` nearest indexed rows of each query descriptor (Q, D) -> (rows (Q, k) int64, -1 where
        FLANN found fewer; distances (Q, k): L2 for float descriptors, Hamming bits for binary ones; inf where
        missing), nearest first."""
        query = np.asarray(descriptors)
        if query.ndim != 2 or query.shape[1] != self.width:
            raise MatcherError(f"query descriptors must have shape (Q, {self.width}), got {query.shape}")
        if (query.dtype == np.uint8) != self.binary:
            raise MatcherError(f"query descriptors are {query.dtype}, the index holds "
                               f"{'binary uint8' if self.binary else 'float'} descriptors (features from "
                               "different matchers?)")
        k = min(int(neighbours), self.owner.size)
        if self._index is None or len(query) == 0 or k == 0:
            return np.full((len(query), max(k, 0)), -1, np.int64), np.full((len(query), max(k, 0)), np.inf)
        rows, dist = self._index.knnSearch(self._matchable(query), k, params={"checks": self.checks})
        rows = rows.astype(np.int64).reshape(len(query), k)
        dist = dist.astype(np.float64).reshape(len(query), k)
        if not self.binary:
            dist = np.sqrt(np.maximum(dist, 0.0))  # FLANN's L2 index reports squared distances
        missing = (rows < 0) | (rows >= self.owner.size)
        rows[missing] = -1
        dist[missing] = np.inf
        return rows, dist

    def match(self, query: Features, ratio: float | None = 0.8,
              neighbours: int | None = None) -> tuple[list[Matches], float]:
        """Match ``query`` to every indexed image with one search.

        Args:
            query: the query image's features (the same matcher as the index's).
            ratio: Lowe's ratio test threshold within each image (None: no test).
            neighbours: neighbours fetched per query feature; default 2 per indexed image (at least 2).

        Returns:
            (one :class:`Matches` per indexed image, query = image 0, with ``indices`` into the query's and that
            image's features and scores ``1 - d1 / d2`` (1 where no ratio test); seconds the search and the
            assignment took, shared by all of them).
        """
        if not isinstance(query, Features):
            raise MatcherError(f"query must be a matchers.Features, got {type(query).__name__}")
        if ratio is not None and not 0.0 < float(ratio) <= 1.0:
            raise MatcherError(f"ratio must be in (0, 1] or None, got {ratio!r}")
        start = time.perf_counter()
        k = max(2, 2 * len(self.features)) if neighbours is None else int(neighbours)
        if k < 1:
            raise MatcherError(f"neighbours must be positive, got {neighbours!r}")
        rows, dist = self.search(query.descriptors, k)
        owner = np.where(rows >= 0, self.owner[np.maximum(rows, 0)], -1)
        farthest = dist[:, -1] if dist.shape[1] else np.zeros(len(rows))
        found = [self._image_matches(v, rows, dist, owner, farthest, ratio) for v in range(len(self.features))]
        elapsed = time.perf_counter() - start
        return [Matches(query.keypoints[ij[:, 0]], f.keypoints[ij[:, 1]], scores, {"match_s": elapsed}, indices=ij)
                for f, (ij, scores) in zip(self.features, found)], elapsed

    def _image_matches(self, image: int, rows: np.ndarray, dist: np.ndarray, owner: np.ndarray,
                       farthest: np.ndarray, ratio: float | None) -> tuple[np.ndarray, np.ndarray]:
        """The query's matches to one indexed image from the shared neighbour lists (see the module notes) ->
        (indices (M, 2) int64 into the query's and the image's features, sorted by query feature; scores (M,))."""
        mine = owner == image                                       # (Q, k)
        if mine.shape[1] == 0:                                      # an index of no features at all
            return np.zeros((0, 2), np.int64), np.zeros(0)
        has = mine.any(axis=1)
        first = np.argmax(mine, axis=1)                             # nearest neighbour in this image
        rest = mine.copy()
        rest[np.arange(len(rest)), first] = False
        has_second = rest.any(axis=1)
        second = np.argmax(rest, axis=1)
        q = np.flatnonzero(has)
        d1 = dist[q, first[q]]
        # the image's second neighbour, or (not found) the farthest neighbour found: a lower bound on it
        d2 = np.where(has_second[q], dist[q, second[q]], farthest[q])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(d2 > 0, d1 / d2, 1.0)
        r = np.where(np.isfinite(r), r, 0.0)  # nothing else found at all: nothing to be confused with
        if ratio is not None:
            keep = r < ratio
            q, d1, r = q[keep], d1[keep], r[keep]
        ref = self.local[rows[q, first[q]]]
        order = np.lexsort((q, d1))                                 # closest first (ties: query order)
        q, ref, r = q[order], ref[order], r[order]
        _, unique = np.unique(ref, return_index=True)               # one-to-one: the closest query per feature
        q, ref, r = q[unique], ref[unique], r[unique]
        order = np.argsort(q)                                       # each query feature appears once: no ties
        q, ref, r = q[order], ref[order], r[order]
        scores = 1.0 - r if ratio is not None else np.ones(len(q))
        return np.stack([q, ref], axis=1).astype(np.int64), scores
