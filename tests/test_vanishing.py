"""A camera's pitch and roll from the vertical lines it sees (``solvers.vanishing``), against known geometry: vertical
3-D edges projected through a known camera, with pixel noise and non-vertical clutter."""
from __future__ import annotations

import json

import numpy as np
import pytest

from solvers import Camera, SolverInputError, camera_rotation, vertical_attitude
from solvers.vanishing import segment_plane_normals, up_direction

CAMERA = Camera(700.0, 700.0, 530.0, 370.0, 1024, 768)


def project(points: np.ndarray, R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    cam = (points - centre) @ R.T
    return np.stack([CAMERA.fx * cam[:, 0] / cam[:, 2] + CAMERA.cx, CAMERA.fy * cam[:, 1] / cam[:, 2] + CAMERA.cy], 1)


def scene_segments(yaw: float, pitch: float, roll: float, rng: np.random.Generator, n_vertical: int = 40,
                   n_clutter: int = 60, noise_px: float = 0.5) -> np.ndarray:
    """Segments (N, 4) of a camera 2.5 m up: vertical edges 8-30 m ahead (building corners, poles, window frames,
    each 1-6 m tall), horizontal edges (sills, kerbs) and random short clutter, all inside the image."""
    R, centre = camera_rotation(yaw, pitch, roll), np.array([0.0, 0.0, 2.5])
    forward = R[2] * np.array([1, 1, 0])
    forward /= np.linalg.norm(forward)
    side = np.array([forward[1], -forward[0], 0.0])
    segs = []
    while len(segs) < n_vertical:
        base = centre + forward * rng.uniform(8, 30) + side * rng.uniform(-12, 12)
        z0 = rng.uniform(0, 8)
        ends = np.array([[base[0], base[1], z0], [base[0], base[1], z0 + rng.uniform(1, 6)]])
        uv = project(ends, R, centre)
        if np.all((uv[:, 0] > 0) & (uv[:, 0] < CAMERA.width) & (uv[:, 1] > 0) & (uv[:, 1] < CAMERA.height)):
            segs.append(uv.ravel() + rng.normal(0, noise_px, 4))
    while len(segs) < n_vertical + n_clutter // 2:
        base = centre + forward * rng.uniform(8, 30) + side * rng.uniform(-12, 12) + np.array([0, 0, rng.uniform(-2, 8)])
        ends = np.array([base, base + side * rng.uniform(1, 4)])
        uv = project(ends, R, centre)
        if np.all((uv[:, 0] > 0) & (uv[:, 0] < CAMERA.width) & (uv[:, 1] > 0) & (uv[:, 1] < CAMERA.height)):
            segs.append(uv.ravel())
    for _ in range(n_clutter - n_clutter // 2):      # short edges at any angle (texture, shadows)
        a = rng.uniform([0, 0], [CAMERA.width, CAMERA.height])
        ang = rng.uniform(0, np.pi)
        segs.append(np.concatenate([a, a + rng.uniform(20, 60) * np.array([np.cos(ang), np.sin(ang)])]))
    return np.array(segs)


def test_up_direction_is_the_world_up_axis_in_the_camera_frame_for_any_yaw():
    for yaw in (0.0, 73.0, 250.0):
        R = camera_rotation(yaw, 6.0, -3.0)
        assert np.allclose(R @ np.array([0.0, 0.0, 1.0]), up_direction(6.0, -3.0), atol=1e-12)


def test_the_plane_of_a_projected_vertical_edge_contains_the_up_direction():
    rng = np.random.default_rng(1)
    segs = scene_segments(40.0, 8.0, 2.0, rng, n_vertical=20, n_clutter=0, noise_px=0.0)
    normals, span = segment_plane_normals(segs, CAMERA)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert np.max(np.abs(normals @ up_direction(8.0, 2.0))) < 1e-9 and np.all(span > 0)


@pytest.mark.parametrize("pitch,roll", [(8.0, 2.0), (-4.0, -2.5), (14.0, 0.5)])
def test_pitch_and_roll_are_recovered_from_noisy_lines_among_clutter(pitch, roll):
    """The prior is 1.5 deg off in both; the lines bring the roll within a tenth of a degree and the pitch within a
    few tenths (the verticals of a near-level camera converge slowly: the pitch is the weaker direction), and the
    stated covariance covers the error."""
    rng = np.random.default_rng(int(abs(10 * pitch + roll)))
    segs = scene_segments(120.0, pitch, roll, rng)
    est = vertical_attitude(segs, CAMERA, pitch + 1.5, roll - 1.5, prior_sigma_deg=2.0)
    err = np.array([est.pitch_deg - pitch, est.roll_deg - roll])
    assert abs(err[0]) < 0.3 and abs(err[1]) < 0.1, err
    assert est.n_lines >= 40 and est.n_inliers >= 35
    assert np.all(np.abs(err) < 3 * np.array(est.sigma_deg) + 1e-9)
    assert max(est.sigma_deg) < 0.3 and est.sigma_deg[1] < est.sigma_deg[0]   # far tighter than the 2 deg prior


def test_without_vertical_structure_the_prior_is_returned_with_its_own_uncertainty():
    rng = np.random.default_rng(3)
    horizontal_only = scene_segments(10.0, 3.0, 1.0, rng, n_vertical=0, n_clutter=0)
    est = vertical_attitude(horizontal_only, CAMERA, 2.0, 0.0, prior_sigma_deg=2.0)
    assert est.n_lines == 0 and (est.pitch_deg, est.roll_deg) == (2.0, 0.0)
    assert np.allclose(est.sigma_deg, 2.0)
    empty = vertical_attitude(np.zeros((0, 4)), CAMERA, 2.0, 0.0, prior_sigma_deg=1.0)
    assert empty.n_lines == 0 and np.allclose(empty.sigma_deg, 1.0)


def test_one_vertical_line_fixes_one_direction_and_leaves_the_other_to_the_prior():
    """A single edge at the image centre fixes the roll (the line's image angle) but says nothing of the pitch (a
    vertical through the principal point stays one whatever the tilt): the covariance says exactly that."""
    R, centre = camera_rotation(0.0, 5.0, 2.0), np.zeros(3)
    # the edge through the optical axis, 10 m ahead
    ahead = centre + R[2] * 10
    ends = np.array([ahead - [0, 0, 1.5], ahead + [0, 0, 1.5]])
    est = vertical_attitude(project(ends, R, centre).reshape(1, 4), CAMERA, 4.0, 0.5, prior_sigma_deg=2.0)
    sp, sr = est.sigma_deg
    assert abs(est.roll_deg - 2.0) < 0.1 and sr < 0.5
    assert abs(est.pitch_deg - 4.0) < 0.2 and sp > 1.5


def test_bad_priors_and_options_are_named():
    segs = np.array([[500.0, 100.0, 502.0, 600.0]])
    with pytest.raises(SolverInputError, match="prior attitude"):
        vertical_attitude(segs, CAMERA, float("nan"), 0.0)
    with pytest.raises(SolverInputError, match="prior attitude"):
        vertical_attitude(segs, CAMERA, 0.0, 0.0, prior_sigma_deg=0.0)
    with pytest.raises(SolverInputError, match="sigma_px"):
        vertical_attitude(segs, CAMERA, 0.0, 0.0, sigma_px=-1.0)
    # non-finite segments are dropped, not propagated
    est = vertical_attitude(np.array([[np.nan, 1.0, 2.0, 3.0]]), CAMERA, 1.0, 0.0)
    assert est.n_lines == 0 and est.pitch_deg == 1.0


def test_a_photo_without_vertical_structure_keeps_its_stored_tilt_in_the_refined_graph():
    """refine's phase 1a on a photo that shows nothing vertical (a smooth gradient): the estimate is the prior,
    flagged uninformed, and the graph's camera stays as it was; an informed estimate replaces pitch and roll, adds
    its sigma and names its source, keeping the intrinsics."""
    from peng_geo.graph.camera import NodeCamera
    from peng_geo.graph.model import CityGraph
    from peng_geo.refine.attitude import PhotoAttitude, photo_attitude, with_line_attitudes

    stored = NodeCamera(pitch_deg=4.0, roll_deg=-1.0, fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    smooth = np.repeat(np.linspace(40, 200, 640, dtype=np.uint8)[None, :, None], 480, axis=0).repeat(3, axis=2)
    est = photo_attitude(smooth, stored, prior_sigma=2.0)
    assert not est.informed and (est.pitch_deg, est.roll_deg) == pytest.approx((4.0, -1.0))
    graph = CityGraph.from_chains(node_ids=["a", "b"], lat=np.array([48.0, 48.0001]), lon=np.array([11.0, 11.0]),
                                  chains=[[0, 1]], yaw_deg=np.zeros(2), cameras=[stored, stored])
    informed = PhotoAttitude(5.2, -0.3, 0.1, 40, 35, 4.0, -1.0, 2.0)
    out = with_line_attitudes(graph, {0: informed, 1: est})
    assert out.cameras[1] == stored
    assert (out.cameras[0].pitch_deg, out.cameras[0].roll_deg, out.cameras[0].attitude_sigma_deg) == (5.2, -0.3, 0.1)
    assert out.cameras[0].sources["pitch_deg"] == "lines" and out.cameras[0].fx == 500.0
    assert informed.change_deg == pytest.approx(1.2)


@pytest.mark.slow
def test_the_attitude_benchmark_measures_the_photo_citys_tilts_against_the_truth(photo_dir, tmp_path, capsys):
    """``python -m benchmarks.photo_attitude`` on every 12th photo of the photo city, without the registrations:
    the lines' tilt errors (against the manifest's truth) are a fraction of the stored ones, and the figures it
    prints are those it writes."""
    from benchmarks.photo_attitude import main

    out = tmp_path / "attitude.json"
    assert main(["--city", str(photo_dir), "--every", "12", "--no-registration", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["photos"] == 12 and "registration" not in r
    for axis in ("pitch", "roll"):
        assert r["attitude"]["lines"][axis]["median"] < 0.3 * r["attitude"]["stored"][axis]["median"], r
    assert f"{r['attitude']['lines']['pitch']['median']:.3f}" in capsys.readouterr().out


def _distorted(pinhole: np.ndarray, camera: Camera, k1: float) -> np.ndarray:
    """What a lens with radial distortion ``k1`` makes of the ideal pinhole image (H, W, 3) of ``camera``: each
    output pixel samples the pinhole image where its undistorted ray lands (OpenCV's model, inverted by
    ``cv2.undistortPoints``)."""
    import cv2

    h, w = pinhole.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pts, camera.K, np.array([k1, 0.0, 0.0, 0.0]), P=camera.K).reshape(h, w, 2)
    return cv2.remap(pinhole, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR, borderValue=(255, 255, 255))


def test_a_distorted_photos_tilt_is_read_from_its_undistorted_lines():
    """Vertical poles on one side of the street drawn through an ideal pinhole pitched 6 deg up and rolled -2 deg,
    then bent by a k1 = -0.1 lens: with its distortion stated (NodeCamera k1) the lines give the tilt the ideal
    image gives (itself within 0.35 deg of the truth: the drawn poles' own pixels); read as a pinhole, the curved
    edges give one more than a degree off."""
    import cv2

    from peng_geo.graph.camera import NodeCamera
    from peng_geo.refine.attitude import photo_attitude

    cam = Camera.from_fov(90.0, 800, 600)
    R = camera_rotation(0.0, 6.0, -2.0)
    image = np.full((600, 800, 3), 255, np.uint8)
    for x in np.linspace(3.0, 14.0, 8):                # poles 10 and 16 m ahead, 3-14 m to the right, 8.5 m tall
        for depth in (10.0, 16.0):
            pts = np.array([[x, depth, z] for z in np.linspace(-2.5, 6.0, 30)]) @ R.T
            px = cam.project(pts)
            ok = np.all(np.isfinite(px), axis=1) & (pts[:, 2] > 0)
            cv2.polylines(image, [np.round(px[ok]).astype(np.int32).reshape(-1, 1, 2)], False, (0, 0, 0), 3)
    given = dict(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=800, height=600, pitch_deg=0.0, roll_deg=0.0)
    ideal = photo_attitude(image, NodeCamera(**given), prior_sigma=5.0)
    bent = _distorted(image, cam, -0.1)
    stated = photo_attitude(bent, NodeCamera(**given, k1=-0.1), prior_sigma=5.0)
    ignored = photo_attitude(bent, NodeCamera(**given), prior_sigma=5.0)

    def error(a):
        return abs(a.pitch_deg - 6.0) + abs(a.roll_deg + 2.0)
    assert stated.informed and error(ideal) < 0.35 and error(stated) < 0.35, (ideal, stated)
    assert abs(stated.pitch_deg - ideal.pitch_deg) + abs(stated.roll_deg - ideal.roll_deg) < 0.1
    assert error(ignored) > 1.0, ignored
