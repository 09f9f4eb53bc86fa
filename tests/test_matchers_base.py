"""matchers.base: value-type validation, image loading / normalisation, and the exact resize mapping."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from matchers import Features, MatcherError, Matches, load_image, plan_resize
from matchers.base import apply_resize


# --- Features / Matches validation ------------------------------------------------------------------------------------

def test_features_coerces_and_validates() -> None:
    f = Features(np.array([[1, 2], [3, 4]], np.int32), np.zeros((2, 128), np.float32), [0.5, 0.1], (640, 480))
    assert f.keypoints.dtype == np.float64 and f.scores.dtype == np.float64
    assert len(f) == 2 and f.image_size == (640, 480)
    assert f.descriptors.dtype == np.float32  # descriptors keep their dtype (uint8 for binary ones)


@pytest.mark.parametrize("kwargs, message", [
    (dict(keypoints=np.zeros((3, 3))), r"keypoints must have shape \(N, 2\)"),
    (dict(keypoints=np.array([[np.nan, 0.0]] * 3)), "NaN"),
    (dict(descriptors=np.zeros((2, 8))), r"descriptors must have shape \(3, D\)"),
    (dict(descriptors=np.full((3, 8), np.inf)), "NaN or infinite"),
    (dict(scores=np.zeros(4)), r"scores must have shape \(3,\)"),
    (dict(image_size=(0, 10)), "positive integers"),
    (dict(image_size=(10.5, 10)), "positive integers"),
    (dict(keypoints=np.zeros((3, 2), bool)), "real numeric"),
])
def test_features_rejects_bad_values(kwargs: dict, message: str) -> None:
    base = dict(keypoints=np.zeros((3, 2)), descriptors=np.zeros((3, 8), np.uint8), scores=np.zeros(3),
                image_size=(10, 10))
    with pytest.raises(MatcherError, match=message):
        Features(**{**base, **kwargs})


def test_matches_validates_rows_and_optional_fields() -> None:
    m = Matches(np.zeros((4, 2)), np.ones((4, 2)), np.ones(4), {"match_s": 0.1}, points3D=np.zeros((4, 3)),
                indices=np.arange(8).reshape(4, 2))
    assert len(m) == 4 and m.indices.dtype == np.int64 and m.points3D.shape == (4, 3)
    with pytest.raises(MatcherError, match="4 rows"):
        Matches(np.zeros((4, 2)), np.zeros((3, 2)), np.ones(4))
    with pytest.raises(MatcherError, match="points3D"):
        Matches(np.zeros((4, 2)), np.zeros((4, 2)), np.ones(4), points3D=np.zeros((4, 2)))
    with pytest.raises(MatcherError, match="timings"):
        Matches(np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1), {"match_s": float("nan")})
    with pytest.raises(MatcherError, match="indices"):
        Matches(np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1), indices=np.array([[0.5, 1.0]]))
    empty = Matches(np.empty((0, 2)), np.empty((0, 2)), np.empty(0))
    assert len(empty) == 0


# --- image loading ----------------------------------------------------------------------------------------------------

def test_load_image_normalises_layouts(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    grey = rgb[:, :, 0].copy()
    assert np.array_equal(load_image(rgb), rgb)
    assert np.array_equal(load_image(grey), np.repeat(grey[:, :, None], 3, axis=2))
    rgba = np.concatenate([rgb, np.full((7, 9, 1), 7, np.uint8)], axis=2)
    assert np.array_equal(load_image(rgba), rgb)
    wide = rgb.astype(np.uint16) * 257  # exact 8 -> 16 bit expansion: must come back unchanged
    assert np.array_equal(load_image(wide), rgb)

    # Files: OpenCV stores BGR(A); the loader must hand back RGB.
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert np.array_equal(load_image(tmp_path / "rgb.png"), rgb)
    cv2.imwrite(str(tmp_path / "rgba.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    assert np.array_equal(load_image(str(tmp_path / "rgba.png")), rgb)
    cv2.imwrite(str(tmp_path / "grey16.png"), grey.astype(np.uint16) * 257)
    assert np.array_equal(load_image(tmp_path / "grey16.png")[:, :, 1], grey)


@pytest.mark.parametrize("array, message", [
    (np.zeros((0, 5), np.uint8), "empty"),
    (np.zeros((4, 5), np.float32), "expected dtype uint8"),
    (np.zeros((2, 4, 5, 3), np.uint8), r"expected shape \(H, W\)"),
    (np.zeros((4, 5, 2), np.uint8), r"expected shape \(H, W\)"),
    (np.zeros(5, np.uint8), r"expected shape \(H, W\)"),
    ([[1, 2], [3, 4]], "expected a numpy array or a path"),
])
def test_load_image_rejects_bad_arrays(array: object, message: str) -> None:
    with pytest.raises(MatcherError, match=message):
        load_image(array)  # type: ignore[arg-type]


def test_load_image_names_missing_and_corrupt_files(tmp_path: Path) -> None:
    missing = tmp_path / "nope.jpg"
    with pytest.raises(MatcherError, match=r"nope\.jpg does not exist"):
        load_image(missing)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg")
    with pytest.raises(MatcherError, match=r"corrupt\.jpg is empty, corrupt"):
        load_image(corrupt)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(MatcherError, match=r"empty\.png is empty"):
        load_image(str(empty))
    with pytest.raises(MatcherError, match="not a file"):
        load_image(tmp_path)


# --- resizing ----------------------------------------------------------------------------------------------------------

def test_plan_resize_sizes() -> None:
    assert plan_resize(471, 313, None).identity
    assert plan_resize(471, 313, 1000).identity  # only shrinks
    plan = plan_resize(471, 313, 200)
    assert plan.new_size == (200, 133)
    assert plan_resize(471, 313, None, multiple=8).new_size == (472, 312)


def test_resize_mapping_round_trips() -> None:
    plan = plan_resize(471, 313, 200)
    points = np.array([[0.0, 0.0], [470.0, 312.0], [123.4, 56.7], [-0.5, -0.5]])
    assert np.allclose(plan.to_original(plan.to_resized(points)), points, atol=1e-12)
    # Image edges map to image edges (pixel-centre rule): -0.5 -> -0.5 and W - 0.5 -> W' - 0.5.
    assert np.allclose(plan.to_resized(np.array([[-0.5, -0.5], [470.5, 312.5]])), [[-0.5, -0.5], [199.5, 132.5]])


def _coordinate_ramps(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return xs, ys


def _mapped_grid(plan) -> np.ndarray:  # type: ignore[no-untyped-def]
    new_w, new_h = plan.new_size
    grid = np.stack(np.meshgrid(np.arange(new_w, dtype=np.float64), np.arange(new_h, dtype=np.float64)), axis=-1)
    return plan.to_original(grid.reshape(-1, 2)).reshape(new_h, new_w, 2)


@pytest.mark.parametrize("new_max", [200, 377, 900])
def test_resize_mapping_is_exact_for_bilinear_resampling(new_max: int) -> None:
    """Independent check of x = (x' + 0.5) / s - 0.5: resample coordinate ramps with cv2.resize INTER_LINEAR, which
    reproduces a linear function exactly, so the value at resized pixel (x', y') IS the original coordinate it
    samples. Border pixels are excluded (OpenCV replicates the border there)."""
    from matchers.base import Resize

    width, height = 471, 313
    plan = Resize((width, height), (new_max, round(height * new_max / width)))
    xs, ys = _coordinate_ramps(width, height)
    mapped = _mapped_grid(plan)
    inner = (slice(3, -3), slice(3, -3))
    for ramp, axis in ((xs, 0), (ys, 1)):
        resampled = cv2.resize(ramp, plan.new_size, interpolation=cv2.INTER_LINEAR)
        assert np.abs(resampled[inner] - mapped[..., axis][inner]).max() < 1e-3


@pytest.mark.parametrize("new_max", [200, 377])
def test_area_downsampling_is_centred(new_max: int) -> None:
    """apply_resize shrinks with INTER_AREA (anti-aliased). Box-averaging point samples wobbles by < 0.1 px around the
    pixel-centre rule with zero mean: no systematic shift."""
    width, height = 471, 313
    plan = plan_resize(width, height, new_max)
    xs, ys = _coordinate_ramps(width, height)
    mapped = _mapped_grid(plan)
    inner = (slice(3, -3), slice(3, -3))
    for ramp, axis in ((xs, 0), (ys, 1)):
        error = apply_resize(ramp, plan)[inner] - mapped[..., axis][inner]
        assert abs(error.mean()) < 1e-3 and np.abs(error).max() < 0.1
