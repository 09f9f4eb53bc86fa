"""Following a fixed frame's points into the next frame (peng_geo.localise.follow), against exact geometry.

The scene is a textured plane 8-14 m ahead of a camera that moves 1.2 m forward and turns 2 degrees: the second
image is the first warped by the plane's homography between the two true poses, so the true pixel of every point
in the second image is its projection by the true pose (independent of the flow)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from peng_geo.errors import ConfigError
from peng_geo.localise.config import PipelineConfig
from peng_geo.localise.follow import FollowedPoints, flow_image, follow_min_points, follow_points, predicted_pose
from solvers import Camera, Pose, camera_rotation

CAMERA = Camera.from_fov(80.0, 640, 480)
POSE_A = Pose.from_center(camera_rotation(0.0, -1.0, 0.5), np.array([0.0, 0.0, 1.6]))
POSE_B = Pose.from_center(camera_rotation(2.0, -1.0, 0.5), np.array([0.1, 1.2, 1.6]))
WALL_Y = 12.0      # the plane y = WALL_Y (a facade across the road, facing the camera)


def _texture(seed: int = 0) -> np.ndarray:
    """A grey image (480, 640) of blobs at many scales: trackable everywhere."""
    rng = np.random.default_rng(seed)
    img = np.zeros((480, 640), np.float32)
    for sigma in (1.5, 3.0, 6.0):
        noise = rng.normal(0.0, 1.0, img.shape).astype(np.float32)
        img += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 255.0
    return img.astype(np.uint8)


def _plane_point(pose: Pose, pixels: np.ndarray) -> np.ndarray:
    """The points (N, 3) of the wall seen at ``pixels`` (N, 2) from ``pose``."""
    rays = CAMERA.unproject(pixels) @ pose.R          # camera rays in the world frame (N, 3)
    c = pose.center
    s = (WALL_Y - c[1]) / rays[:, 1]
    return c + rays * s[:, None]


def _homography_a_to_b() -> np.ndarray:
    corners = np.array([[0, 0], [639, 0], [639, 479], [0, 479], [320, 240]], float)
    X = _plane_point(POSE_A, corners)
    b = CAMERA.project(POSE_B.transform(X))
    return cv2.findHomography(corners.astype(np.float32), b.astype(np.float32))[0]


@pytest.fixture(scope="module")
def scene():
    grey_a = _texture()
    grey_b = cv2.warpPerspective(grey_a, _homography_a_to_b(), (640, 480), flags=cv2.INTER_CUBIC,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rng = np.random.default_rng(1)
    pixels_a = rng.uniform([40, 40], [600, 440], (300, 2))
    points = _plane_point(POSE_A, pixels_a)
    previous = FollowedPoints(flow_image(grey_a), pixels_a, points, POSE_A, 0, "forward", ("r0", "r1"), len(points),
                              np.zeros((2, 2)), "a")
    return previous, grey_b


def _true_pixels(points: np.ndarray) -> np.ndarray:
    return CAMERA.project(POSE_B.transform(points))


def test_followed_pixels_are_the_true_projections(scene):
    previous, grey_b = scene
    predicted = predicted_pose(previous, POSE_B.center[:2] + [0.05, -0.08], 3.0)   # 9 cm and a degree off
    idx, pixels = follow_points(previous, flow_image(grey_b), CAMERA, predicted, PipelineConfig())
    truth = _true_pixels(previous.points[idx])
    inside = np.all((truth > 25) & (truth < [615, 455]), axis=1)
    assert len(idx) >= 0.8 * inside.sum() >= 150
    err = np.linalg.norm(pixels - truth, axis=1)
    # (translation-only flow without the scale-compensated templates: 0.23 px median on this scene)
    assert np.median(err) < 0.06 and np.percentile(err, 95) < 0.15


def test_an_exposure_and_gamma_change_between_frames_is_followed_through(scene):
    """The second frame 0.5 EV brighter with gamma 0.9 (a camera's auto-exposure): on the raw grey images the flow
    loses or misplaces points; on flow_image's locally normalised ones it follows them as before."""
    previous, grey_b = scene
    brighter = np.clip(255.0 * np.clip(grey_b / 255.0 * 2 ** 0.5, 0, 1) ** 0.9, 0, 255).astype(np.uint8)
    predicted = predicted_pose(previous, POSE_B.center[:2], 2.0)
    idx, pixels = follow_points(previous, flow_image(brighter), CAMERA, predicted, PipelineConfig())
    err = np.linalg.norm(pixels - _true_pixels(previous.points[idx]), axis=1)
    assert len(idx) >= 200 and np.median(err) < 0.06
    raw = FollowedPoints(_texture(), previous.pixels, previous.points, POSE_A, 0, "forward", (), len(previous),
                         np.zeros((2, 2)), "a")
    idx_raw, pixels_raw = follow_points(raw, brighter, CAMERA, predicted, PipelineConfig())
    err_raw = np.linalg.norm(pixels_raw - _true_pixels(raw.points[idx_raw]), axis=1)
    assert len(idx_raw) < 0.8 * len(idx) or np.median(err_raw) > 2 * np.median(err)


def test_points_that_leave_the_view_or_are_covered_are_dropped(scene):
    previous, grey_b = scene
    covered = grey_b.copy()
    covered[:, :200] = 128          # a truck passing on the left: a flat grey panel
    predicted = predicted_pose(previous, POSE_B.center[:2], 2.0)
    idx, pixels = follow_points(previous, flow_image(covered), CAMERA, predicted, PipelineConfig())
    truth = _true_pixels(previous.points[idx])
    assert len(idx) > 50
    assert np.all(truth[:, 0] > 190), "a point under the panel was kept"
    assert np.all(np.linalg.norm(pixels - truth, axis=1) < 1.0)


def test_a_different_image_size_or_no_points_follows_nothing(scene):
    previous, grey_b = scene
    predicted = predicted_pose(previous, POSE_B.center[:2], 2.0)
    idx, pixels = follow_points(previous, flow_image(cv2.resize(grey_b, (320, 240))), CAMERA, predicted,
                                PipelineConfig())
    assert idx.shape == (0,) and pixels.shape == (0, 2)
    behind = predicted_pose(previous, POSE_B.center[:2], 182.0)        # facing away: every point behind it
    idx, _ = follow_points(previous, flow_image(grey_b), CAMERA, behind, PipelineConfig())
    assert len(idx) == 0


def test_predicted_pose_keeps_the_previous_height_pitch_and_roll():
    prev = FollowedPoints(np.zeros((4, 4), np.uint8), np.zeros((0, 2)), np.zeros((0, 3)), POSE_A, 0, "forward", (), 0,
                          np.zeros((2, 2)), "a")
    p = predicted_pose(prev, np.array([3.0, 4.0]), 10.0)
    assert np.allclose(p.center, [3.0, 4.0, 1.6])
    assert np.allclose(p.R, camera_rotation(10.0, -1.0, 0.5), atol=1e-9)


def test_the_fewest_points_a_follow_keeps():
    prev = FollowedPoints(np.zeros((4, 4), np.uint8), np.zeros((0, 2)), np.zeros((0, 3)), POSE_A, 0, "forward", (), 200,
                          np.zeros((2, 2)), "a")
    assert follow_min_points(prev, 0.5, PipelineConfig()) == 100
    assert follow_min_points(prev, 0.01, PipelineConfig()) == 12        # never below min_inliers


@pytest.mark.parametrize("bad", [dict(follow_min_fraction=1.5), dict(follow_max_gap_m=-1.0),
                                 dict(follow_min_fraction=math.inf)])
def test_tracker_follow_options_are_validated(bad):
    from peng_geo.sequential import TrackerOptions
    with pytest.raises(ConfigError, match=next(iter(bad))):
        TrackerOptions(**bad)


@pytest.mark.parametrize("bad", [dict(follow_window_px=20), dict(follow_window_px=1), dict(follow_levels=-1),
                                 dict(follow_max_fb_px=0.0), dict(follow_max_error_px=math.nan)])
def test_follow_options_are_validated(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        PipelineConfig(**bad)


# ---------------------------------------------------------------------------------------------------- real photographs
@pytest.fixture(scope="module")
def kitti_drive(data_root, tmp_path_factory):
    """The KITTI snippet as a drive (benchmarks.kitti_drive: references every 8th frame with exact metadata, built
    and precomputed through the CLI; per frame the KITTI ground truth, a compass 5 deg off, GNSS 20 m off and
    odometry simulated from the ground truth)."""
    from benchmarks.kitti_drive import build_city, drive
    from benchmarks.real.datasets import LOADERS
    from benchmarks.rpe.datasets import DatasetUnavailable
    from peng_geo.graph.io import load_graph
    try:
        ds = LOADERS["kitti"](data_root)
    except DatasetUnavailable as exc:
        pytest.skip(f"kitti-seq1: {exc}")
    city = build_city(ds, tmp_path_factory.mktemp("kitti-drive"), log=lambda s: None)
    assert city is not None
    return city, drive(ds, load_graph(city / "graph.json").frame)


def _error_m(fix, frame) -> float:
    return float(np.linalg.norm(fix.position[:2] - frame.query.truth.position[:2]))


@pytest.mark.slow
def test_kitti_frames_are_fixed_by_following_to_centimetres(kitti_drive):
    """On real photographs, most tracked frames are fixed by following the previous fixed frame's points (no
    feature extraction), and those fixes are as close to KITTI's ground truth as full stage 2's."""
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.sequential import Tracker, TrackerOptions
    city, frames = kitti_drive
    frames = frames[:17]
    single = PEnG(city, PipelineConfig(retrieval="gnss"))
    err_single = [_error_m(single.localise_query(f.query), f) for f in frames]
    tracker = Tracker(PEnG(city, PipelineConfig(retrieval="gnss")), TrackerOptions())
    out = list(tracker.track(frames))
    followed = [k for k, f in enumerate(out) if f.reason.startswith("followed")]
    full = [k for k, f in enumerate(out) if f.tracking == "fix" and k not in followed]
    assert all(f.tracking == "fix" for f in out)
    assert len(followed) >= 8 and tracker.summary()["followed"] == len(followed)
    assert all(out[k].timings["extract_s"] < out[full[0]].timings["extract_s"] for k in followed)   # no SIFT
    assert 1 in full              # the frame after a first fix is not followed: nothing has checked that fix yet
    err_followed = [_error_m(out[k], frames[k]) for k in followed]
    # a followed fix inherits the error of the fix it follows (KITTI frame 4's single fix is 5.7 cm off): within a
    # centimetre of the worst single-image fix of these frames, and as good as they are at the median
    assert max(err_followed) < max(err_single) + 0.01, (err_followed, err_single)
    assert np.median(err_followed) < 0.025 and np.median(err_followed) < 1.5 * np.median(err_single), \
        (err_followed, err_single)


@pytest.mark.slow
def test_kitti_a_noise_frame_is_bridged_and_a_frame_the_flow_cannot_follow_goes_to_full_stage_2(kitti_drive):
    """Frame 3 is noise (a dropped camera frame): neither the follow nor stage 2 fixes it, the prediction bridges
    it; frame 4 is fixed again (by following frame 2's points, 2.4 m back, when enough survive, else by full stage
    2) and frame 5 follows frame 4. Frame 6 has its left three quarters covered (a truck): the follow keeps too few
    of the points, so full stage 2 gets the frame (it fixes it, or fails or is gated out and the prediction bridges
    it); frame 7, whole again, is fixed to centimetres."""
    import dataclasses

    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    from peng_geo.sequential import Tracker, TrackerOptions
    from matchers import load_image
    city, frames = kitti_drive
    frames = list(frames[:8])
    rng = np.random.default_rng(0)
    shape = load_image(frames[3].query.image).shape
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    covered = load_image(frames[6].query.image).copy()
    covered[:, : 3 * shape[1] // 4] = 90
    for k, img in ((3, noise), (6, covered)):
        frames[k] = dataclasses.replace(frames[k], query=dataclasses.replace(frames[k].query, image=img))
    out = list(Tracker(PEnG(city, PipelineConfig(retrieval="gnss")), TrackerOptions()).track(frames))
    assert out[3].tracking == "predicted" and out[3].success and "bridged by the prediction" in out[3].reason
    assert out[4].tracking == "fix" and out[4].timings.get("follow_s", 0.0) + out[4].timings["stage2_s"] > 0
    assert out[5].tracking == "fix" and out[5].reason.startswith("followed"), out[5].reason   # following again
    assert _error_m(out[4], frames[4]) < 0.10 and _error_m(out[5], frames[5]) < 0.10
    assert not out[6].reason.startswith("followed") and out[6].timings.get("follow_s", 0.0) > 0   # tried first
    assert out[6].timings["extract_s"] > 10 * out[5].timings["extract_s"]             # then SIFT: full stage 2
    assert out[6].tracking == "fix" or (out[6].tracking == "predicted" and "bridged by the prediction" in out[6].reason)
    # frame 7 follows frame 5's points, which follow frame 4's fix (5.7 cm off as a single image): within 7 cm
    assert out[7].tracking == "fix" and _error_m(out[7], frames[7]) < 0.07


@pytest.mark.slow
def test_kitti_follow_of_a_bad_frame_is_a_failed_result_naming_the_problem(kitti_drive, tmp_path):
    import dataclasses

    from peng_geo.localisation import failed
    from peng_geo.localise.config import PipelineConfig
    from peng_geo.pipeline import PEnG
    city, frames = kitti_drive
    peng = PEnG(city, PipelineConfig(retrieval="gnss"))
    first = frames[0].query
    fix = peng.localise_query(first)
    points = peng.followable(first, fix)
    assert fix.success and points is not None and len(points) >= 50
    assert peng.followable(first, failed(first.id, "no fix")) is None
    predicted = predicted_pose(points, frames[1].query.truth.position[:2], 0.0)
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    cam = frames[1].query.camera
    cases = [(dataclasses.replace(frames[1].query, image=str(corrupt)), "corrupt.png"),
             (dataclasses.replace(frames[1].query, camera=Camera(cam.fx, cam.fy, 300.0, 100.0, 600, 200)),
              "camera is 600x200 but the image is")]
    for query, words in cases:
        out, following = peng.follow(query, points, predicted)
        assert not out.success and following is None and words in out.reason, out.reason
