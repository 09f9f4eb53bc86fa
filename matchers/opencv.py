"""OpenCV local features: ``sift``, ``rootsift``, ``orb``, ``akaze``, with nearest-neighbour matching.

Matching: k=2 nearest neighbours (brute force or FLANN), Lowe's ratio test, then an optional mutual check (the
match ``i -> j`` is kept only when ``i`` is also ``j``'s nearest neighbour). Float descriptors use L2 (FLANN: KD-trees),
binary ones Hamming (FLANN: LSH). The reverse search of the mutual check runs only on the candidates that passed the
ratio test, which roughly halves its cost.

Scores: ``1 - d1 / d2`` (the ratio-test margin, in ``[0, 1]``), so a stricter ratio keeps higher scores.

Measured on this machine (2 cores; fountain-P11 1536x1024 grey): SIFT 2.5k features ~0.4 s per image; matching
2.5k x 2.5k ~50 ms (BF or FLANN forward) + ~20 ms mutual check; 8k x 8k: FLANN ~0.2 s, BF ~0.9 s.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from matchers.base import FeatureMatcher, Features, MatcherConfig, check_positive_int, rgb_to_grey, set_option
from matchers.errors import MatcherError
from matchers.registry import register

_MATCHER_KINDS = ("bf", "flann")


def _check_number(config: MatcherConfig, key: str, low: float, high: float, allow_none: bool = False) -> None:
    value = getattr(config, key)
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low < value <= high):
        raise MatcherError(f"{key} must be a number in ({low}, {high}]{' or None' if allow_none else ''}, "
                           f"got {value!r}")
    set_option(config, key, float(value))


@dataclass(frozen=True)
class OpenCVConfig(MatcherConfig):
    """Options shared by the OpenCV detectors: ``resize_max`` (None: full resolution, best for pose accuracy),
    ``max_keypoints`` (keep the strongest N), ``matcher`` ("bf" | "flann"), ``ratio`` (Lowe's ratio test threshold,
    None to disable), ``mutual`` (keep only mutual nearest neighbours), ``flann_checks`` (FLANN leaf checks: 64 finds
    ~99% of the brute-force ratio-test matches), ``flann_seed`` (FLANN's randomised trees draw from OpenCV's RNG:
    seeded, results are repeatable)."""

    max_keypoints: int = 8000
    matcher: str = "flann"
    ratio: float | None = 0.8
    mutual: bool = True
    flann_checks: int = 64
    flann_seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive_int(self, "max_keypoints")
        check_positive_int(self, "flann_checks")
        if isinstance(self.flann_seed, bool) or not isinstance(self.flann_seed, (int, np.integer)):
            raise MatcherError(f"flann_seed must be an integer, got {self.flann_seed!r}")
        _check_number(self, "ratio", 0.0, 1.0, allow_none=True)
        if self.matcher not in _MATCHER_KINDS:
            raise MatcherError(f"matcher must be one of {_MATCHER_KINDS}, got {self.matcher!r}")
        if not isinstance(self.mutual, bool):
            raise MatcherError(f"mutual must be True or False, got {self.mutual!r}")


@dataclass(frozen=True)
class SIFTConfig(OpenCVConfig):
    """SIFT's detector options (OpenCV's names)."""

    contrast_threshold: float = 0.02
    edge_threshold: float = 10.0
    n_octave_layers: int = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_number(self, "contrast_threshold", 0.0, 1.0)
        _check_number(self, "edge_threshold", 0.0, 1e6)
        check_positive_int(self, "n_octave_layers")


@dataclass(frozen=True)
class ORBConfig(OpenCVConfig):
    """ORB's detector options; brute-force Hamming matching and 5000 keypoints by default."""

    max_keypoints: int = 5000
    matcher: str = "bf"
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_number(self, "scale_factor", 1.0, 4.0)  # (1, 4]: a factor of 1 would repeat one level
        check_positive_int(self, "n_levels")
        check_positive_int(self, "fast_threshold")


@dataclass(frozen=True)
class AKAZEConfig(OpenCVConfig):
    """AKAZE's detector threshold; brute-force Hamming matching by default."""

    matcher: str = "bf"
    threshold: float = 0.0005

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_number(self, "threshold", 0.0, 1.0)


class OpenCVFeatureMatcher(FeatureMatcher):
    """Shared matching for OpenCV detectors. Subclasses set ``binary`` and implement :meth:`_create_detector`."""

    binary: ClassVar[bool] = False
    #: Images (after resizing) with a side shorter than this get no features, without calling the detector: OpenCV's
    #: ORB asserts on 1-pixel-high images and AKAZE corrupts the heap on them (the process aborts), and neither can
    #: place a keypoint in so small an image anyway (their descriptor patches need a border).
    min_image_side: ClassVar[int] = 1
    Config = OpenCVConfig

    def __init__(self, **config: Any) -> None:
        super().__init__(**config)
        self._detector = self._create_detector()

    # --- detection -------------------------------------------------------------------------------------------------

    def _create_detector(self) -> Any:
        raise NotImplementedError

    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        grey = rgb_to_grey(image)
        keypoints, descriptors = (), None
        if min(grey.shape) >= self.min_image_side:
            keypoints, descriptors = self._detector.detectAndCompute(grey, None)
        if descriptors is None or not keypoints:
            width = 32 if self.binary else 128
            return np.empty((0, 2)), np.empty((0, width), np.uint8 if self.binary else np.float32), np.empty(0)
        points = np.array([kp.pt for kp in keypoints], dtype=np.float64)
        scores = np.array([kp.response for kp in keypoints], dtype=np.float64)
        points = self._correct_positions(points, keypoints)
        points, descriptors, scores = self._strongest(points, descriptors, scores)
        return points, self._postprocess_descriptors(descriptors), scores

    def _correct_positions(self, points: np.ndarray, keypoints: Any) -> np.ndarray:
        """Hook for detectors whose reported positions are biased (see ORB)."""
        return points

    def _strongest(self, points: np.ndarray, descriptors: np.ndarray,
                   scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keep the ``max_keypoints`` highest responses (AKAZE has no cap of its own; SIFT's can overshoot on ties)."""
        limit = self.config.max_keypoints
        if len(scores) <= limit:
            return points, descriptors, scores
        keep = np.sort(np.argsort(-scores, kind="stable")[:limit])
        return points[keep], descriptors[keep], scores[keep]

    def _postprocess_descriptors(self, descriptors: np.ndarray) -> np.ndarray:
        return descriptors

    # --- matching --------------------------------------------------------------------------------------------------

    def _knn(self, query: np.ndarray, train: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``k`` nearest neighbours of each query row -> ``(indices (Q, k) int64, distances (Q, k))``.

        Missing neighbours (train smaller than k, or LSH buckets that came up short) get index -1, distance inf.
        """
        import cv2

        if self.config.matcher == "bf":
            matcher = cv2.BFMatcher(cv2.NORM_HAMMING if self.binary else cv2.NORM_L2)
        elif self.binary:
            # FLANN_INDEX_LSH = 6; 6 tables of 12-bit keys is the usual setting for 256-bit ORB descriptors.
            matcher = cv2.FlannBasedMatcher({"algorithm": 6, "table_number": 6, "key_size": 12,
                                             "multi_probe_level": 1}, {"checks": self.config.flann_checks})
        else:
            # FLANN_INDEX_KDTREE = 1
            matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": self.config.flann_checks})
        if self.config.matcher == "flann":
            # The index is built inside knnMatch from OpenCV's RNG (cv::theRNG of this thread): seed it, or the
            # randomised KD-trees / LSH tables give slightly different matches on every call.
            cv2.setRNGSeed(int(self.config.flann_seed))
        raw = matcher.knnMatch(query, train, k=min(k, len(train)))
        indices = np.full((len(query), k), -1, dtype=np.int64)
        distances = np.full((len(query), k), np.inf)
        for row, neighbours in enumerate(raw):
            for col, match in enumerate(neighbours[:k]):
                indices[row, col] = match.trainIdx
                distances[row, col] = match.distance
        return indices, distances

    def _match_descriptors(self, features0: Features, features1: Features) -> tuple[np.ndarray, np.ndarray]:
        desc0, desc1 = self._as_matchable(features0.descriptors), self._as_matchable(features1.descriptors)
        if desc0.shape[1] != desc1.shape[1]:
            raise MatcherError(f"descriptor widths differ: {desc0.shape[1]} vs {desc1.shape[1]} "
                               "(features from different matchers?)")
        nn, dist = self._knn(desc0, desc1, 2)
        query = np.flatnonzero(nn[:, 0] >= 0)
        target = nn[query, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            # A zero second distance means two identical descriptors: ambiguous, ratio 1 (rejected by any ratio test).
            ratio = np.where(dist[query, 1] > 0, dist[query, 0] / dist[query, 1], 1.0)
        ratio = np.where(np.isfinite(ratio), ratio, 0.0)  # no second neighbour: nothing to be confused with
        keep = ratio < self.config.ratio if self.config.ratio is not None else np.ones(len(query), bool)
        query, target, ratio = query[keep], target[keep], ratio[keep]
        if self.config.mutual and len(query):
            query, target, ratio = self._mutual(desc0, desc1, query, target, ratio)
        return np.stack([query, target], axis=1).astype(np.int64), 1.0 - ratio

    def _mutual(self, desc0: np.ndarray, desc1: np.ndarray, query: np.ndarray, target: np.ndarray,
                ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keep candidates ``query -> target`` whose target's nearest neighbour in image 0 is ``query``."""
        unique_targets, inverse = np.unique(target, return_inverse=True)
        back, _ = self._knn(desc1[unique_targets], desc0, 1)
        keep = back[inverse, 0] == query
        return query[keep], target[keep], ratio[keep]

    def _as_matchable(self, descriptors: np.ndarray) -> np.ndarray:
        """Descriptors in the dtype OpenCV's matchers need (uint8 for Hamming, float32 for L2)."""
        if self.binary:
            if descriptors.dtype != np.uint8:
                raise MatcherError(f"{self.name} needs uint8 binary descriptors, got {descriptors.dtype}")
            return np.ascontiguousarray(descriptors)
        return np.ascontiguousarray(descriptors, dtype=np.float32)


@register("sift")
class SIFTMatcher(OpenCVFeatureMatcher):
    """OpenCV SIFT (DoG + 128-D gradient histograms), L2 matching.

    ``contrast_threshold`` 0.02 (OpenCV's default 0.04) finds ~2x more features on low-texture street scenes, and
    ``enable_precise_upscale`` removes the quarter-pixel bias of OpenCV's doubled first octave.
    """

    Config = SIFTConfig

    def _create_detector(self) -> Any:
        import cv2

        return cv2.SIFT_create(nfeatures=self.config.max_keypoints, nOctaveLayers=self.config.n_octave_layers,
                               contrastThreshold=self.config.contrast_threshold,
                               edgeThreshold=self.config.edge_threshold, sigma=1.6, enable_precise_upscale=True)


@register("rootsift")
class RootSIFTMatcher(SIFTMatcher):
    """SIFT with RootSIFT descriptors (L1-normalise, square root): L2 on them is the Hellinger kernel, which matches
    histograms better than L2 on raw SIFT (Arandjelovic & Zisserman, CVPR 2012)."""

    def _postprocess_descriptors(self, descriptors: np.ndarray) -> np.ndarray:
        descriptors = descriptors.astype(np.float32)
        norms = np.abs(descriptors).sum(axis=1, keepdims=True)
        return np.sqrt(descriptors / np.maximum(norms, 1e-12)).astype(np.float32)


@register("orb")
class ORBMatcher(OpenCVFeatureMatcher):
    """OpenCV ORB (oriented FAST + rotated BRIEF, 256-bit), Hamming matching (brute force by default: at 5k
    features it takes ~80 ms and finds every neighbour, where LSH is approximate)."""

    binary: ClassVar[bool] = True
    min_image_side: ClassVar[int] = 16
    Config = ORBConfig

    def _create_detector(self) -> Any:
        import cv2

        return cv2.ORB_create(nfeatures=self.config.max_keypoints, scaleFactor=self.config.scale_factor,
                              nlevels=self.config.n_levels, edgeThreshold=31, patchSize=31,
                              fastThreshold=self.config.fast_threshold)

    def _correct_positions(self, points: np.ndarray, keypoints: Any) -> np.ndarray:
        # ORB reports a level-l keypoint as x_l * scale**l, which treats pixel corners as aligned; cv2.resize aligns
        # pixel edges, so the centre-rule position is (x_l + 0.5) * scale**l - 0.5 = reported + 0.5 * (scale**l - 1):
        # up to 1.3 px off at level 7 without this.
        levels = np.array([kp.octave for kp in keypoints], dtype=np.float64)
        level_scale = self.config.scale_factor ** levels
        return points + 0.5 * (level_scale - 1.0)[:, None]


@register("akaze")
class AKAZEMatcher(OpenCVFeatureMatcher):
    """OpenCV AKAZE (nonlinear scale space + binary M-LDB, 486 bits), Hamming matching.

    ``threshold`` 0.0005 (OpenCV's default 0.001) gives ~2x more features on real street images.
    """

    binary: ClassVar[bool] = True
    min_image_side: ClassVar[int] = 16
    Config = AKAZEConfig

    def _create_detector(self) -> Any:
        import cv2

        return cv2.AKAZE_create(threshold=self.config.threshold)


__all__ = ["OpenCVFeatureMatcher", "SIFTMatcher", "RootSIFTMatcher", "ORBMatcher", "AKAZEMatcher"]
