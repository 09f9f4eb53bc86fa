"""OpenCV matchers against independent ground truth: known homographies (cv2.warpPerspective), the same image at two
scales, and the laser-measured cameras of Strecha fountain-P11 (epipolar distances)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import matchers
from matchers import Features, MatcherError

# A mild perspective warp: image 0 is 471 wide x 313 high, image 1 401 x 355 (odd sizes on purpose).
HOMOGRAPHY = np.array([[0.8, 0.05, 12.3], [-0.03, 0.85, 7.7], [1e-4, -5e-5, 1.0]])
SIZE0, SIZE1 = (471, 313), (401, 355)


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A deterministic RGB texture with structure at several scales (noise octaves + discs)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width, 3), np.float32)
    for cell in (4, 11, 29):
        small = rng.random((height // cell + 2, width // cell + 2, 3)).astype(np.float32)
        image += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(60):
        colour = [float(v) for v in rng.random(3) * 3]
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(image, centre, int(rng.integers(3, 25)), colour, -1)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    image = (image - image.min()) / (image.max() - image.min()) * 255
    return image.astype(np.uint8)


def project(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    q = np.c_[points, np.ones(len(points))] @ homography.T
    return q[:, :2] / q[:, 2:]


@pytest.fixture(scope="module")
def warped_pair() -> tuple[np.ndarray, np.ndarray]:
    image0 = texture(SIZE0[1], SIZE0[0])
    # warpPerspective samples dst pixel centres (OpenCV convention): the ground truth needs no half-pixel fix-ups.
    image1 = cv2.warpPerspective(image0, HOMOGRAPHY, SIZE1, flags=cv2.INTER_LINEAR)
    return image0, image1


# Per matcher: (max median error px, min fraction within 2 px, max |mean residual| px). ORB's FAST corners at
# pyramid levels are coarser than SIFT's sub-pixel DoG extrema, hence looser bounds.
TOLERANCES = {"sift": (0.3, 0.95, 0.06), "rootsift": (0.3, 0.95, 0.06),
              "orb": (1.3, 0.8, 0.25), "akaze": (0.8, 0.85, 0.2)}


@pytest.mark.parametrize("resize_max", [None, 200])
@pytest.mark.parametrize("name", sorted(TOLERANCES))
def test_matches_follow_a_known_homography_at_odd_sizes(name: str, resize_max: int | None,
                                                         warped_pair: tuple[np.ndarray, np.ndarray]) -> None:
    image0, image1 = warped_pair
    result = matchers.get_matcher(name, resize_max=resize_max).match(image0, image1)
    assert len(result) >= (40 if resize_max else 150)
    residual = project(HOMOGRAPHY, result.keypoints0) - result.keypoints1
    error = np.linalg.norm(residual, axis=1)
    max_median, min_fraction, max_bias = TOLERANCES[name]
    assert np.median(error) < max_median
    assert np.mean(error < 2.0) >= min_fraction
    assert np.all(np.abs(residual[error < 3].mean(axis=0)) < max_bias)  # no systematic half-pixel shift
    # Keypoints are in the ORIGINAL frames, whatever the resize.
    assert result.keypoints0.min() >= -0.5 and np.all(result.keypoints0.max(axis=0) <= np.array(SIZE0) - 0.5)
    assert result.keypoints1.min() >= -0.5 and np.all(result.keypoints1.max(axis=0) <= np.array(SIZE1) - 0.5)


def test_resized_extraction_lands_on_full_resolution_keypoints(warped_pair: tuple[np.ndarray, np.ndarray]) -> None:
    """The same image at full size and at ~half size: matched SIFT keypoints (sub-pixel) must coincide in the original
    frame. A corner-aligned mapping (x / s) would be off by 0.5 / s - 0.5 ~ 0.5 px here. (Integer-pixel detectors
    such as ORB's FAST differ by up to half a pixel between scales by quantisation alone, so they are not used.)"""
    image = warped_pair[0]
    full = matchers.get_matcher("sift")
    half = matchers.get_matcher("sift", resize_max=236)  # s = 236 / 471
    result = full.match_features(full.extract(image), half.extract(image))
    residual = result.keypoints1 - result.keypoints0
    close = np.linalg.norm(residual, axis=1) < 2.0
    assert close.sum() >= 50
    assert np.all(np.abs(np.median(residual[close], axis=0)) < 0.05)


def test_orb_positions_agree_across_pyramid_levels() -> None:
    """ORB finds a texture's features at pyramid level l in the full image and near level l - 4 in the image at
    exactly half size (1.2^4 ~ 2), so matched keypoints compare positions across levels. Mapped to full-size pixels
    with the pixel-centre rule, here in the test, they must agree. Without ORB's level-position correction
    (reported x_l * 1.2^l instead of (x_l + 0.5) * 1.2^l - 0.5) the median offset is 0.82 px; measured with it:
    0.16 px (FAST's integer corners at two scales do not quantise alike, so not 0)."""
    image = texture(480, 640)
    half = cv2.resize(image, (320, 240), interpolation=cv2.INTER_AREA)  # exactly 0.5 on both axes
    orb = matchers.get_matcher("orb")
    result = orb.match_features(orb.extract(image), orb.extract(half))
    in_full_pixels = (result.keypoints1 + 0.5) * 2.0 - 0.5
    residual = in_full_pixels - result.keypoints0
    close = np.linalg.norm(residual, axis=1) < 3.0  # the correct matches (measured: 1080 of 1164)
    assert close.sum() >= 500
    assert np.linalg.norm(np.median(residual[close], axis=0)) < 0.3


def test_match_equals_extract_then_match_features(warped_pair: tuple[np.ndarray, np.ndarray]) -> None:
    image0, image1 = warped_pair
    sift = matchers.get_matcher("sift", max_keypoints=1000)
    direct = sift.match(image0, image1)
    f0, f1 = sift.extract(image0), sift.extract(image1)
    assert isinstance(f0, Features) and len(f0) <= 1000 and f0.descriptors.shape[1] == 128
    assert f0.image_size == SIZE0 and f1.image_size == SIZE1
    staged = sift.match_features(f0, f1)
    assert np.array_equal(direct.keypoints0, staged.keypoints0) and np.array_equal(direct.scores, staged.scores)
    assert np.array_equal(staged.keypoints0, f0.keypoints[staged.indices[:, 0]])
    assert set(direct.timings) == {"extract_s", "match_s", "total_s"}
    assert np.all((direct.scores > 0.2 - 1e-12) & (direct.scores <= 1.0))  # 1 - ratio with ratio < 0.8
    # The mutual check makes the correspondence one-to-one.
    assert len(np.unique(staged.indices[:, 0])) == len(staged) == len(np.unique(staged.indices[:, 1]))


def test_matching_options_change_behaviour(warped_pair: tuple[np.ndarray, np.ndarray]) -> None:
    image0, image1 = warped_pair
    base = dict(max_keypoints=1500, resize_max=None)
    f0 = matchers.get_matcher("sift", **base).extract(image0)
    f1 = matchers.get_matcher("sift", **base).extract(image1)

    def count(**options: object) -> int:
        return len(matchers.get_matcher("sift", **base, **options).match_features(f0, f1))

    strict, loose, no_mutual = count(ratio=0.6), count(ratio=0.9), count(mutual=False)
    bf, flann = count(matcher="bf"), count(matcher="flann")
    assert strict < count() < loose and count() <= no_mutual
    assert abs(bf - flann) <= 0.05 * bf  # FLANN finds (almost) the exact neighbours
    # Binary descriptors through LSH FLANN work too.
    orb_lsh = matchers.get_matcher("orb", matcher="flann").match(image0, image1)
    assert len(orb_lsh) > 100


def test_textureless_images_give_zero_matches_not_errors() -> None:
    flat = np.full((120, 160), 128, np.uint8)
    for name in ("sift", "rootsift", "orb", "akaze"):
        result = matchers.get_matcher(name).match(flat, flat)
        assert len(result) == 0 and result.keypoints0.shape == (0, 2)


@pytest.mark.parametrize("shape", [(1, 1), (1, 100), (100, 1), (3, 3, 3)])
def test_tiny_images_give_zero_matches_not_crashes(shape: tuple[int, ...]) -> None:
    # ORB raised cv2.error on 1-pixel-high images and AKAZE corrupted the heap (the interpreter aborted) on 1 x N.
    image = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    big = texture(120, 160)
    for name in ("sift", "rootsift", "orb", "akaze"):
        matcher = matchers.get_matcher(name)
        assert len(matcher.match(image, image)) == 0
        assert len(matcher.match(image, big)) == 0 and len(matcher.match(big, image)) == 0


def test_match_features_rejects_mismatched_inputs(warped_pair: tuple[np.ndarray, np.ndarray]) -> None:
    sift, orb = matchers.get_matcher("sift"), matchers.get_matcher("orb")
    f_sift, f_orb = sift.extract(warped_pair[0]), orb.extract(warped_pair[0])
    with pytest.raises(MatcherError, match="descriptor widths differ"):
        sift.match_features(f_sift, f_orb)
    with pytest.raises(MatcherError, match="needs uint8 binary descriptors"):
        orb.match_features(f_sift, f_sift)
    with pytest.raises(MatcherError, match="matchers.Features"):
        sift.match_features(f_sift, "not features")  # type: ignore[arg-type]


def test_match_rejects_bad_images(tmp_path: Path) -> None:
    sift = matchers.get_matcher("sift")
    good = np.zeros((32, 32), np.uint8)
    corrupt = tmp_path / "broken.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(MatcherError, match="broken.png"):
        sift.match(corrupt, good)
    with pytest.raises(MatcherError, match="empty"):
        sift.match(good, np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(MatcherError, match="dtype"):
        sift.match(good.astype(np.float64), good)
    with pytest.raises(MatcherError, match="shape"):
        sift.match(np.zeros((1, 32, 32, 3), np.uint8), good)


# --- real images -------------------------------------------------------------------------------------------------------

def _fountain_camera(root: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K, R (camera-to-world), C from fountain-P11's camera file (format in its SOURCE.md)."""
    rows = [[float(v) for v in line.split()] for line in
            (root / "cameras" / f"{index:04d}.jpg.camera").read_text().splitlines() if line.strip()]
    return np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])


def _fundamental(root: Path, i: int, j: int) -> np.ndarray:
    k0, r0, c0 = _fountain_camera(root, i)
    k1, r1, c1 = _fountain_camera(root, j)
    rotation, translation = r1.T @ r0, r1.T @ (c0 - c1)
    tx = np.array([[0, -translation[2], translation[1]], [translation[2], 0, -translation[0]],
                   [-translation[1], translation[0], 0]])
    return np.linalg.inv(k1).T @ tx @ rotation @ np.linalg.inv(k0)


def _epipolar_distance(fundamental: np.ndarray, points0: np.ndarray, points1: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels."""
    x0, x1 = np.c_[points0, np.ones(len(points0))], np.c_[points1, np.ones(len(points1))]
    line1, line0 = x0 @ fundamental.T, x1 @ fundamental
    algebraic = np.abs((x1 * line1).sum(axis=1))
    return 0.5 * (algebraic / np.hypot(*line1[:, :2].T) + algebraic / np.hypot(*line0[:, :2].T))


@pytest.mark.realdata
@pytest.mark.parametrize("name, resize_max, min_matches, max_median, min_fraction", [
    ("sift", 800, 1000, 0.3, 0.9),
    ("orb", 640, 300, 1.5, 0.5),
])
def test_real_pair_matches_agree_with_measured_cameras(data_root: Path, name: str, resize_max: int, min_matches: int,
                                                       max_median: float, min_fraction: float) -> None:
    root = data_root / "strecha-fountain-p11"
    if not root.is_dir():
        pytest.skip(f"{root} is absent")
    result = matchers.get_matcher(name, resize_max=resize_max).match(root / "images/0003.jpg",
                                                                     root / "images/0004.jpg")
    assert len(result) >= min_matches
    distance = _epipolar_distance(_fundamental(root, 3, 4), result.keypoints0, result.keypoints1)
    assert np.median(distance) < max_median
    assert np.mean(distance < 1.0) >= min_fraction
