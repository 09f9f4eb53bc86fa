"""The matcher interface: value types, image loading, resizing with exact coordinate mapping, base classes.

Pixel convention (OpenCV, used throughout the project): the centre of the top-left pixel is ``(0, 0)``; an image of
width ``W`` spans ``[-0.5, W - 0.5]`` horizontally. Every keypoint a matcher returns is in this convention and in the
ORIGINAL image's pixels, whatever resizing happened inside.

Resizing rule: an image of width ``W`` resized to ``W'`` has scale ``s = W' / W`` and the pixel-centre rule
``x' = (x + 0.5) * s - 0.5``, i.e. ``x = (x' + 0.5) / s - 0.5``. This is the geometry ``cv2.resize`` implements
(both INTER_AREA and INTER_LINEAR align pixel *edges*, not pixel centres), so mapping back is exact, not approximate.
Width and height are rounded separately, so ``s_x`` and ``s_y`` can differ slightly; both are kept.

This module imports only numpy and OpenCV: a matcher's heavy dependencies (torch, kornia) load in its own module.
"""
from __future__ import annotations

import abc
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping, Union

import numpy as np

from matchers.errors import MatcherError

ImageLike = Union[np.ndarray, str, os.PathLike]
"""An image: a numpy ``(H, W)`` or ``(H, W, 3)`` uint8 array (RGB), or a path to an image file."""


# ---------------------------------------------------------------------------------------------------------------------
# Array validation helpers (shared by the value types)
# ---------------------------------------------------------------------------------------------------------------------

def _real_array(value: Any, name: str) -> np.ndarray:
    """``value`` as a numpy array of a real numeric dtype (bool, complex, object and strings are refused)."""
    array = np.asarray(value)
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise MatcherError(f"{name} must be a real numeric array, got dtype {array.dtype}")
    return array


def _float_matrix(value: Any, name: str, columns: int, rows: int | None = None) -> np.ndarray:
    """``value`` as a finite float64 array of shape ``(rows, columns)`` (any number of rows when ``rows`` is None)."""
    array = _real_array(value, name)
    if array.ndim != 2 or array.shape[1] != columns:
        raise MatcherError(f"{name} must have shape (N, {columns}), got {array.shape}")
    if rows is not None and array.shape[0] != rows:
        raise MatcherError(f"{name} must have {rows} rows to match the keypoints, got shape {array.shape}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        raise MatcherError(f"{name} contains NaN or infinite values")
    return array


def _float_vector(value: Any, name: str, length: int) -> np.ndarray:
    """``value`` as a finite float64 array of shape ``(length,)``."""
    array = _real_array(value, name)
    if array.shape != (length,):
        raise MatcherError(f"{name} must have shape ({length},) to match the keypoints, got {array.shape}")
    array = array.astype(np.float64, copy=False)
    if not np.isfinite(array).all():
        raise MatcherError(f"{name} contains NaN or infinite values")
    return array


def _image_size(value: Any, name: str = "image_size") -> tuple[int, int]:
    """``value`` as a ``(width, height)`` tuple of positive ints."""
    try:
        width, height = (int(v) for v in value)
        exact = all(float(v) == int(v) for v in value)
    except (TypeError, ValueError):
        raise MatcherError(f"{name} must be (width, height), two positive integers, got {value!r}") from None
    if not exact or width <= 0 or height <= 0:
        raise MatcherError(f"{name} must be (width, height), two positive integers, got {value!r}")
    return width, height


# ---------------------------------------------------------------------------------------------------------------------
# Value types
# ---------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Features:
    """Local features of one image, in the ORIGINAL image's pixels (OpenCV convention).

    Attributes:
        keypoints: ``(N, 2)`` float64, ``(x, y)`` pixel positions.
        descriptors: ``(N, D)``; float32 for SIFT / learned features, uint8 (packed bits) for ORB / AKAZE.
        scores: ``(N,)`` float64 detector responses (larger is stronger).
        image_size: ``(width, height)`` of the original image.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        keypoints = _float_matrix(self.keypoints, "Features.keypoints", 2)
        n = keypoints.shape[0]
        descriptors = _real_array(self.descriptors, "Features.descriptors")
        if descriptors.ndim != 2 or descriptors.shape[0] != n:
            raise MatcherError(f"Features.descriptors must have shape ({n}, D) to match {n} keypoints, "
                               f"got {descriptors.shape}")
        if np.issubdtype(descriptors.dtype, np.floating) and not np.isfinite(descriptors).all():
            raise MatcherError("Features.descriptors contains NaN or infinite values")
        object.__setattr__(self, "keypoints", keypoints)
        object.__setattr__(self, "descriptors", descriptors)
        object.__setattr__(self, "scores", _float_vector(self.scores, "Features.scores", n))
        object.__setattr__(self, "image_size", _image_size(self.image_size, "Features.image_size"))

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def __repr__(self) -> str:
        return (f"Features(n={len(self)}, descriptors={self.descriptors.shape[1]}x{self.descriptors.dtype}, "
                f"image_size={self.image_size})")


@dataclass(frozen=True, eq=False)
class Matches:
    """Correspondences between two images, in each ORIGINAL image's pixels (OpenCV convention).

    Attributes:
        keypoints0: ``(N, 2)`` float64 positions in image 0.
        keypoints1: ``(N, 2)`` float64 positions in image 1; row ``i`` corresponds to ``keypoints0[i]``.
        scores: ``(N,)`` float64 match confidences in ``[0, 1]`` where the matcher defines them (larger is better).
        timings: seconds spent per step, e.g. ``{"extract_s": 0.07, "match_s": 0.02, "total_s": 0.09}``.
        points3D: ``(N, 3)`` float64 3D points of image 0's pixels in camera-0 coordinates, for pointmap matchers
            (MASt3R); ``None`` otherwise. Their scale is the model's, not metric.
        indices: ``(N, 2)`` int64 indices into ``Features`` of images 0 and 1 for feature matchers; ``None`` for dense
            matchers that have no keypoint lists.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    scores: np.ndarray
    timings: Mapping[str, float] = field(default_factory=dict)
    points3D: np.ndarray | None = None
    indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        keypoints0 = _float_matrix(self.keypoints0, "Matches.keypoints0", 2)
        n = keypoints0.shape[0]
        object.__setattr__(self, "keypoints0", keypoints0)
        object.__setattr__(self, "keypoints1", _float_matrix(self.keypoints1, "Matches.keypoints1", 2, rows=n))
        object.__setattr__(self, "scores", _float_vector(self.scores, "Matches.scores", n))
        object.__setattr__(self, "timings", self._check_timings(self.timings))
        if self.points3D is not None:
            object.__setattr__(self, "points3D", _float_matrix(self.points3D, "Matches.points3D", 3, rows=n))
        if self.indices is not None:
            object.__setattr__(self, "indices", self._check_indices(self.indices, n))

    @staticmethod
    def _check_timings(timings: Any) -> dict[str, float]:
        if not isinstance(timings, Mapping):
            raise MatcherError(f"Matches.timings must be a dict of name -> seconds, got {type(timings).__name__}")
        out: dict[str, float] = {}
        for key, value in timings.items():
            if not isinstance(key, str) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise MatcherError(f"Matches.timings must map str -> finite seconds, got {key!r}: {value!r}")
            out[key] = float(value)
        return out

    @staticmethod
    def _check_indices(indices: Any, n: int) -> np.ndarray:
        array = np.asarray(indices)
        if array.shape != (n, 2) or not np.issubdtype(array.dtype, np.integer):
            raise MatcherError(f"Matches.indices must be an integer array of shape ({n}, 2), "
                               f"got {array.dtype} {array.shape}")
        if n and array.min() < 0:
            raise MatcherError("Matches.indices must be non-negative")
        return array.astype(np.int64, copy=False)

    def __len__(self) -> int:
        return int(self.keypoints0.shape[0])

    def __repr__(self) -> str:
        extra = ", points3D" if self.points3D is not None else ""
        return f"Matches(n={len(self)}{extra}, timings={ {k: round(v, 4) for k, v in self.timings.items()} })"


# ---------------------------------------------------------------------------------------------------------------------
# Image loading
# ---------------------------------------------------------------------------------------------------------------------

def _read_file(path: Path) -> np.ndarray:
    """Decode an image file with OpenCV, keeping bit depth and alpha (converted later). Raises naming the file."""
    import cv2

    if not path.exists():
        raise MatcherError(f"image file {path} does not exist")
    if not path.is_file():
        raise MatcherError(f"image path {path} is not a file")
    # np.fromfile + imdecode instead of imread: works for non-ASCII paths and tells "missing" from "corrupt".
    data = np.fromfile(str(path), dtype=np.uint8)
    # IMREAD_UNCHANGED keeps 16-bit depth and alpha, and ignores EXIF orientation: keypoints stay in the stored
    # pixel grid, the one camera intrinsics refer to.
    decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if decoded is None or decoded.size == 0:
        raise MatcherError(f"image file {path} is empty, corrupt or not an image format OpenCV can read")
    if decoded.ndim == 3 and decoded.shape[2] == 3:
        decoded = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
    elif decoded.ndim == 3 and decoded.shape[2] == 4:
        decoded = cv2.cvtColor(decoded, cv2.COLOR_BGRA2RGBA)
    return decoded


def to_rgb_uint8(array: np.ndarray, source: str = "image array") -> np.ndarray:
    """Normalise an image array to ``(H, W, 3)`` uint8 RGB.

    Accepts ``(H, W)`` grey, ``(H, W, 1)``, ``(H, W, 3)`` RGB and ``(H, W, 4)`` RGBA (alpha dropped), in uint8 or
    uint16 (divided by 257, which maps 0..65535 onto 0..255). Float arrays are refused rather than guessed at
    (is 1.0 white or nearly black?): convert them to uint8 yourself.

    Raises:
        MatcherError: empty, 1-D or 4-D arrays, other channel counts, other dtypes; ``source`` names the image.
    """
    if not isinstance(array, np.ndarray):
        raise MatcherError(f"{source}: expected a numpy array or a path, got {type(array).__name__}")
    if array.size == 0:
        raise MatcherError(f"{source}: the image is empty (shape {array.shape})")
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (1, 3, 4)):
        raise MatcherError(f"{source}: expected shape (H, W), (H, W, 3) or (H, W, 4), got {array.shape}")
    if array.dtype == np.uint16:
        array = ((array.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif array.dtype != np.uint8:
        raise MatcherError(f"{source}: expected dtype uint8 (or uint16), got {array.dtype}; "
                           "convert with e.g. (img * 255).clip(0, 255).astype(np.uint8)")
    if array.ndim == 2:
        array = array[:, :, None]
    if array.shape[2] == 1:
        array = np.repeat(array, 3, axis=2)
    elif array.shape[2] == 4:
        array = array[:, :, :3]
    return np.ascontiguousarray(array)


def load_image(image: ImageLike) -> np.ndarray:
    """An image (array or file path) as ``(H, W, 3)`` uint8 RGB. Raises :class:`MatcherError` naming the input."""
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        return to_rgb_uint8(_read_file(path), source=f"image file {path}")
    return to_rgb_uint8(image)


def rgb_to_grey(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB -> ``(H, W)`` uint8 grey (ITU-R 601 weights, as OpenCV)."""
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


# ---------------------------------------------------------------------------------------------------------------------
# Resizing and the exact coordinate mapping
# ---------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Resize:
    """How an image was resized: original and new ``(width, height)``; per-axis scales ``new / original``."""

    original_size: tuple[int, int]
    new_size: tuple[int, int]

    @property
    def scale(self) -> tuple[float, float]:
        """``(s_x, s_y)`` with ``s = new / original`` per axis."""
        return (self.new_size[0] / self.original_size[0], self.new_size[1] / self.original_size[1])

    @property
    def identity(self) -> bool:
        return self.new_size == self.original_size

    def to_original(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` points in the resized image -> the original image: ``x = (x' + 0.5) / s - 0.5``."""
        points = np.asarray(points, dtype=np.float64)
        if self.identity:
            return points
        scale = np.asarray(self.scale)
        return (points + 0.5) / scale - 0.5

    def to_resized(self, points: np.ndarray) -> np.ndarray:
        """``(N, 2)`` points in the original image -> the resized image: ``x' = (x + 0.5) * s - 0.5``."""
        points = np.asarray(points, dtype=np.float64)
        if self.identity:
            return points
        scale = np.asarray(self.scale)
        return (points + 0.5) * scale - 0.5


def plan_resize(width: int, height: int, resize_max: int | None, multiple: int = 1) -> Resize:
    """The resize that makes the longest side at most ``resize_max`` (downscaling only; ``None`` keeps the size).

    ``multiple`` rounds each new side to a multiple of it (for networks with a stride, e.g. 8 for LoFTR, 16 for
    DISK); the per-axis scales then differ slightly, which :meth:`Resize.to_original` accounts for exactly.
    """
    scale = 1.0
    if resize_max is not None and max(width, height) > resize_max:
        scale = resize_max / max(width, height)
    new_w = max(multiple, int(round(width * scale / multiple)) * multiple)
    new_h = max(multiple, int(round(height * scale / multiple)) * multiple)
    return Resize((int(width), int(height)), (new_w, new_h))


def apply_resize(image: np.ndarray, plan: Resize) -> np.ndarray:
    """Resize ``image`` (H, W[, C]) to ``plan.new_size``: INTER_AREA to shrink (anti-aliased), INTER_LINEAR to grow."""
    import cv2

    if plan.identity:
        return image
    shrinking = plan.new_size[0] * plan.new_size[1] < plan.original_size[0] * plan.original_size[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, plan.new_size, interpolation=interpolation)


def check_positive_int(config: dict[str, Any], key: str, allow_none: bool = False) -> None:
    """Config validator: ``config[key]`` is a positive integer (or None when allowed); normalised to ``int``."""
    value = config[key]
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise MatcherError(f"{key} must be a positive integer{' or None' if allow_none else ''}, got {value!r}")
    config[key] = int(value)


def check_path(config: dict[str, Any], key: str) -> None:
    """Config validator: ``config[key]`` is a path (str or PathLike) or None."""
    value = config[key]
    if value is not None and not isinstance(value, (str, os.PathLike)):
        raise MatcherError(f"{key} must be a path (str or Path) or None, got {type(value).__name__}")


def _check_resize_max(value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 16:
        raise MatcherError(f"resize_max must be None or an integer >= 16 (the longest side in pixels), got {value!r}")
    return int(value)


# ---------------------------------------------------------------------------------------------------------------------
# Base classes
# ---------------------------------------------------------------------------------------------------------------------

class Matcher(abc.ABC):
    """An image-pair matcher: ``match(image0, image1) -> Matches``.

    Configuration is plain data: ``default_config`` (a class attribute, flat dict) lists every accepted key with its
    default; ``Matcher(**config)`` refuses unknown keys, and :meth:`validate_config` checks values. Subclasses that
    need optional packages or weights override :meth:`availability` (which must not import heavy packages) so that
    the registry can say why a matcher cannot run without constructing it.
    """

    name: ClassVar[str] = ""
    default_config: ClassVar[dict[str, Any]] = {"resize_max": None}

    def __init__(self, **config: Any) -> None:
        unknown = sorted(set(config) - set(self.default_config))
        if unknown:
            raise MatcherError(f"unknown config key(s) {unknown} for matcher {self.name or type(self).__name__!r}; "
                               f"valid keys: {sorted(self.default_config)}")
        merged = {**self.default_config, **config}
        merged["resize_max"] = _check_resize_max(merged.get("resize_max"))
        self.config: dict[str, Any] = self.validate_config(merged)

    def validate_config(self, config: dict[str, Any]) -> dict[str, Any]:
        """Check (and normalise) config values; raise :class:`MatcherError` on a bad one. Default: accept."""
        return config

    @classmethod
    def availability(cls, **config: Any) -> bool | str:
        """``True`` when the matcher can run with ``config``, else a reason saying how to fix it. Must stay cheap."""
        return True

    @abc.abstractmethod
    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        """Match two images (arrays or paths); coordinates in the original images' pixels."""

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.config.items() if self.default_config.get(k) != v}
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in changed.items())})"


class FeatureMatcher(Matcher):
    """A matcher with separable features: ``extract`` each image once, then ``match_features`` any pair.

    Subclasses implement :meth:`_detect` (on the resized RGB image) and :meth:`_match_descriptors`; this class does
    loading, resizing, mapping back to the original frame, validation and timing.
    """

    def extract(self, image: ImageLike) -> Features:
        """Detect and describe ``image``; keypoints in the ORIGINAL image's pixels."""
        rgb = load_image(image)
        height, width = rgb.shape[:2]
        plan = plan_resize(width, height, self.config["resize_max"])
        keypoints, descriptors, scores = self._detect(apply_resize(rgb, plan))
        return Features(plan.to_original(keypoints), descriptors, scores, (width, height))

    def match_features(self, features0: Features, features1: Features) -> Matches:
        """Match two feature sets (from :meth:`extract` or a :class:`~matchers.store.FeatureStore`)."""
        for label, features in (("features0", features0), ("features1", features1)):
            if not isinstance(features, Features):
                raise MatcherError(f"{label} must be a matchers.Features, got {type(features).__name__}")
        start = time.perf_counter()
        if len(features0) == 0 or len(features1) == 0:
            indices, scores = np.empty((0, 2), np.int64), np.empty(0)
        else:
            indices, scores = self._match_descriptors(features0, features1)
        elapsed = time.perf_counter() - start
        return Matches(features0.keypoints[indices[:, 0]], features1.keypoints[indices[:, 1]], scores,
                       {"match_s": elapsed}, indices=indices)

    def match(self, image0: ImageLike, image1: ImageLike) -> Matches:
        start = time.perf_counter()
        features0 = self.extract(image0)
        features1 = self.extract(image1)
        extracted = time.perf_counter()
        matches = self.match_features(features0, features1)
        timings = {"extract_s": extracted - start, "match_s": matches.timings["match_s"],
                   "total_s": time.perf_counter() - start}
        return Matches(matches.keypoints0, matches.keypoints1, matches.scores, timings, indices=matches.indices)

    @abc.abstractmethod
    def _detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Detect on ``(H, W, 3)`` uint8 RGB -> keypoints ``(N, 2)`` in THIS image's pixels, descriptors ``(N, D)``,
        scores ``(N,)``."""

    @abc.abstractmethod
    def _match_descriptors(self, features0: Features, features1: Features) -> tuple[np.ndarray, np.ndarray]:
        """Both feature sets non-empty -> ``(indices (M, 2) int64, scores (M,) float)``."""


__all__ = ["ImageLike", "Features", "Matches", "Matcher", "FeatureMatcher", "Resize", "plan_resize", "apply_resize",
           "load_image", "to_rgb_uint8", "rgb_to_grey"]
